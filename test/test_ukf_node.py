"""ukf_node in its own process, talked to over DDS on localhost."""

import math
import re
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import QuaternionStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosutil import NodeProcess, Spinner, diagnostics_values, imu_msg, stamp_of
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from orientrack_ros.core import quaternion as quat
from orientrack_ros.core.metrics import orientation_errors
from orientrack_ros.io.synth import SynthConfig, imu_samples


DEEP = QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE)


def peer_graph(peer, pub_depth):
    """The test side of a ukf_node graph: imu/data, orientation and /diagnostics
    collected (deep readers: the test process must not be the one that loses samples),
    and the imu/data_raw publisher (history ``pub_depth``)."""
    return {'peer': peer, 'imu': peer.collect(Imu, 'imu/data', DEEP),
            'q': peer.collect(QuaternionStamped, 'orientation', DEEP),
            'diag': peer.collect(DiagnosticArray, '/diagnostics'),
            'pub': peer.node.create_publisher(Imu, 'imu/data_raw', pub_depth)}


def start_reliable(tmp_path, *params):
    """ukf_node with reliable input (a loaded CI machine cannot lose samples at the DDS
    level) and ``params`` (``name:=value``), and the test side of its graph, once both
    are up (``g['node']``, ``g['peer']``: the caller stops and closes them)."""
    args = ['--ros-args', '-p', 'diagnostics_period:=0.2', '-p', 'input_reliability:=reliable',
            '-p', 'input_depth:=1000']
    for p in params:
        args += ['-p', p]
    node = NodeProcess('ukf_node', args, log_dir=str(tmp_path))
    peer = Spinner()
    g = {'node': node, **peer_graph(peer, 1000)}
    try:
        assert peer.wait_for_subscriber(g['pub']), node.output()
        assert peer.wait_for(lambda: g['diag'], 60), node.output()
    except BaseException:
        peer.close()
        raise
    return g


@pytest.fixture
def graph(tmp_path):
    g = start_reliable(tmp_path)
    yield g
    g['peer'].close()
    code = g['node'].stop()
    assert code == 0, g['node'].output()


def send(g, t, gyro, accel, pace=0.0015):
    for k in range(len(t)):
        g['pub'].publish(imu_msg(t[k], gyro[k], accel[k]))
        time.sleep(pace)


def diag(g):
    return diagnostics_values(g['diag'], 'orientation filter')


def test_orientation_over_dds_matches_truth(graph):
    g = graph
    d = imu_samples(SynthConfig(duration=12.0, imu_rate=200.0, seed=1))
    t = d['t'] + 1000.0
    # at the recording's own rate: the outputs' writers keep 100 (0.5 s), and a test
    # process that must also publish 3x faster than that fell behind under load (CI,
    # load 9: 3 of 2199 outputs overwritten before this reader took them)
    send(g, t, d['gyro'], d['accel'], pace=0.005)
    n_init = int(np.sum(t - t[0] < 1.0)) + 1
    expected = len(t) - n_init
    # every sample entered the filter and every one after the init window was published
    assert g['peer'].wait_for(lambda: diag(g).get('published') == str(expected), 60), \
        (diag(g), expected)
    assert diag(g)['received'] == str(len(t)), diag(g)
    assert g['peer'].wait_for(lambda: len(g['q']) >= expected, 60), (len(g['q']), expected)
    # same stamps as the input, in order, frame ids as documented
    stamps = np.array([stamp_of(m) for m in g['q']])
    assert np.all(np.diff(stamps) > 0)
    assert g['q'][0].header.frame_id == 'odom' and g['imu'][0].header.frame_id == 'imu_link'
    idx = np.searchsorted(t, stamps - 1e-7)
    q = np.array([[m.quaternion.x, m.quaternion.y, m.quaternion.z, m.quaternion.w]
                  for m in g['q']])
    err = orientation_errors(q, d['q'][idx])
    assert err.total < 2.0, err
    # imu/data: covariance present, symmetric, positive; angular velocity bias-corrected
    m = g['imu'][-1]
    cov = np.array(m.orientation_covariance).reshape(3, 3)
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    k = idx[-1]
    corrected = np.array([m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z])
    assert np.linalg.norm(corrected - (d['gyro'][k] - d['bias'][k])) < 0.01


def test_bad_input_is_counted_by_reason_and_the_node_keeps_working(graph):
    g = graph
    d = imu_samples(SynthConfig(duration=4.0, imu_rate=100.0, seed=2))
    t = d['t'] + 50.0
    send(g, t[:200], d['gyro'][:200], d['accel'][:200], pace=0.003)
    assert g['peer'].wait_for(lambda: len(g['q']) > 50, 60)
    last = t[199]
    bad = []
    m = imu_msg(last + 0.01, [math.nan, 0, 0], [0, 0, 9.8])
    bad.append(m)
    bad.append(imu_msg(last + 0.02, [0, 0, 0], [math.inf, 0, 9.8]))
    bad.append(imu_msg(last + 0.03, [0, 0, 0], [0, 0, 0]))
    bad.append(imu_msg(last + 0.04, [0, 0, 0], [0, 0, 1e6]))
    bad.append(imu_msg(last, d['gyro'][199], d['accel'][199]))           # duplicate stamp
    bad.append(imu_msg(last - 0.05, d['gyro'][199], d['accel'][199]))    # slightly backwards
    m = imu_msg(last + 0.05, [0, 0, 0], [0, 0, 9.8])
    m.angular_velocity_covariance[0] = -1.0
    bad.append(m)
    bad.append(imu_msg(0.0, [0, 0, 0], [0, 0, 9.8]))                      # zero stamp
    for m in bad:
        g['pub'].publish(m)
        time.sleep(0.01)
    before = len(g['q'])
    # three samples lost upstream: the node infers them from the stamps
    keep = np.r_[200:250, 253:len(t)]
    send(g, t[keep], d['gyro'][keep], d['accel'][keep], pace=0.003)
    assert g['node'].alive(), g['node'].output()
    assert g['peer'].wait_for(lambda: len(g['q']) >= before + 187, 60)

    def counted():
        v = diag(g)
        return v if v.get('drops.non_finite') == '2' else None
    v = g['peer'].wait_for(counted, 5)
    assert v, diag(g)
    for reason in ('zero_accel', 'absurd_value', 'duplicate_stamp', 'stamp_backwards',
                   'field_not_provided', 'zero_stamp'):
        assert v.get(f'drops.{reason}') == '1', (reason, v)
    assert v['dropped'] == '8'
    assert v['missing_input_samples'] == '3', v
    q = g['q'][-1].quaternion
    assert all(math.isfinite(x) for x in (q.x, q.y, q.z, q.w))
    out = g['node'].output()
    assert 'dropped input (non_finite)' in out and 'dropped input (duplicate_stamp)' in out


def test_backward_time_jump_resets_like_a_bag_loop(graph):
    g = graph
    d = imu_samples(SynthConfig(duration=3.0, imu_rate=100.0, seed=4))
    send(g, d['t'] + 10.0, d['gyro'], d['accel'], pace=0.003)
    assert g['peer'].wait_for(lambda: len(g['q']) > 150, 60)
    n1 = len(g['q'])
    send(g, d['t'] + 10.0, d['gyro'], d['accel'], pace=0.003)   # the loop starts over
    assert g['peer'].wait_for(lambda: len(g['q']) > n1 + 150, 60)
    assert g['node'].wait_for_output('time jumped back', 5), g['node'].output()
    assert g['peer'].wait_for(lambda: diag(g).get('resets') == '1', 60), diag(g)
    stamps = [stamp_of(m) for m in g['q']]
    # the second pass was re-initialised: its first output comes after its init window
    second = stamps[n1:]
    assert second[0] >= 11.0 - 1e-6


def test_reset_service_and_parameter_validation(graph):
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    g = graph
    peer = g['peer']
    cli = peer.node.create_client(Trigger, '/ukf_node/reset')
    assert cli.wait_for_service(10)
    fut = cli.call_async(Trigger.Request())
    res = peer.wait_for(lambda: fut.done() and fut.result(), 10)
    assert res.success and 'reset' in res.message
    assert g['node'].wait_for_output('~/reset service called', 5)
    pc = peer.node.create_client(SetParameters, '/ukf_node/set_parameters')
    assert pc.wait_for_service(10)

    def set_param(name, value):
        p = Parameter(name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                      double_value=value))
        f = pc.call_async(SetParameters.Request(parameters=[p]))
        return peer.wait_for(lambda: f.done() and f.result(), 10).results[0]

    r = set_param('accel_noise', -1.0)
    assert not r.successful
    r = set_param('accel_noise', 0.08)
    assert r.successful, r.reason
    assert g['node'].wait_for_output("parameters updated: ['accel_noise']", 5)


def test_sigterm_exits_zero(tmp_path):
    node = NodeProcess('ukf_node', log_dir=str(tmp_path))
    assert node.wait_for_output('subscribed', 20), node.output()
    import signal
    assert node.stop(signal.SIGTERM) == 0, node.output()


def test_relative_names_follow_namespace_and_remaps(tmp_path):
    node = NodeProcess('ukf_node', ['--ros-args', '-r', '__ns:=/robot1',
                                    '-r', 'imu/data_raw:=imu0/raw'], log_dir=str(tmp_path))
    try:
        assert node.wait_for_output('subscribed /robot1/imu0/raw', 20), node.output()
        assert '/robot1/imu/data, /robot1/orientation' in node.output()
    finally:
        assert node.stop() == 0


def test_quaternion_helper_consistency():
    # the node publishes x, y, z, w: the same order as the core
    q = quat.from_euler([0.1, 0.2, 0.3])
    assert q.shape == (4,) and abs(q[3]) > 0.9


def test_cold_numba_cache_publishes_from_the_first_inputs(tmp_path):
    """A fresh install (empty numba cache): outputs from the first samples, not after compiling.

    The node filters with the numpy reference while the kernel compiles in a
    subprocess, then hands its state over to the compiled kernel.
    """
    import os
    cache = tmp_path / 'numba_cache'
    cache.mkdir()
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    node = NodeProcess('ukf_node', ['--ros-args', '-p', 'diagnostics_period:=0.2',
                                    '-p', 'input_reliability:=reliable',
                                    '-p', 'input_depth:=1000'], log_dir=str(tmp_path), env=env)
    peer = Spinner()
    try:
        q_out = peer.collect(QuaternionStamped, 'orientation', DEEP)
        diags = peer.collect(DiagnosticArray, '/diagnostics')
        pub = peer.node.create_publisher(Imu, 'imu/data_raw', 1000)
        assert peer.wait_for_subscriber(pub, 60), node.output()
        d = imu_samples(SynthConfig(duration=16.0, imu_rate=200.0, seed=3))
        t = d['t'] + 500.0
        n_init = int(np.sum(t - t[0] < 1.0)) + 1
        first = np.nonzero(t - t[0] < 3.0)[0][-1] + 1     # the first 3 s of input
        for k in range(first):
            pub.publish(imu_msg(t[k], d['gyro'][k], d['accel'][k]))
            time.sleep(0.005)
        # every sample after the init window is published, whatever the kernel's state
        assert peer.wait_for(lambda: len(q_out) >= first - n_init, 30), (
            len(q_out), first - n_init, node.output())
        early = diagnostics_values(diags, 'orientation filter').get('kernel', '')
        # the compiled kernel takes over (compiled in the background into the cache)
        assert node.wait_for_output('filter kernel ready', 300), node.output()
        assert any(cache.rglob('*.nbi')), 'nothing was written to NUMBA_CACHE_DIR'
        assert peer.wait_for(
            lambda: diagnostics_values(diags, 'orientation filter').get('kernel') ==
            'compiled', 10), diagnostics_values(diags, 'orientation filter')
        for k in range(first, len(t)):
            pub.publish(imu_msg(t[k], d['gyro'][k], d['accel'][k]))
            time.sleep(0.002)
        assert peer.wait_for(lambda: len(q_out) >= len(t) - n_init, 30), (
            len(q_out), len(t) - n_init)
        stamps = np.array([stamp_of(m) for m in q_out])
        idx = np.searchsorted(t, stamps - 1e-7)
        q = np.array([[m.quaternion.x, m.quaternion.y, m.quaternion.z, m.quaternion.w]
                      for m in q_out])
        # same accuracy before and after the hand-over
        n_first = first - n_init
        for part in (slice(0, n_first), slice(n_first, None)):
            err = orientation_errors(q[part], d['q'][idx[part]])
            assert err.total < 2.0, (part, err, early)
    finally:
        peer.close()
        code = node.stop()
    assert code == 0, node.output()


def test_serialized_fast_path_matches_rclpy_messages():
    """ukf_node reads and writes CDR bytes itself: the same fields as rclpy's messages."""
    from rclpy.serialization import deserialize_message, serialize_message
    from orientrack_ros.nodes import conversions as conv
    for frame in ('', 'imu', 'imu_link', 'a_longer_frame_name_7'):
        m = imu_msg(1234.5678, [0.1, -0.2, 0.3], [1.0, 2.0, 9.5], frame_id=frame)
        m.angular_velocity_covariance[0] = 0.25
        m.linear_acceleration_covariance[8] = 0.5
        sec, nsec, fr, v, start, raw = conv.imu_from_cdr(serialize_message(m))
        assert (sec, nsec, fr) == (m.header.stamp.sec, m.header.stamp.nanosec, frame)
        assert list(v[conv.IMU_GYRO:conv.IMU_GYRO + 3]) == [0.1, -0.2, 0.3]
        assert list(v[conv.IMU_ACCEL:conv.IMU_ACCEL + 3]) == [1.0, 2.0, 9.5]
        assert v[conv.IMU_GYRO_COV] == 0.25 and v[conv.IMU_ACCEL_COV + 8] == 0.5
        q = quat.from_euler([0.1, 0.2, 0.3])
        cov = np.arange(9.0)
        out = deserialize_message(conv.imu_cdr_with(raw, start, q, cov, (1.0, 2.0, 3.0)), Imu)
        ref = conv.make_imu(m, q, cov.reshape(3, 3), np.array([1.0, 2.0, 3.0]))
        assert serialize_message(out) == serialize_message(ref)
        qs = conv.QuaternionStampedCdr(frame or 'odom')
        got = deserialize_message(qs.make(sec, nsec, q), QuaternionStamped)
        want = conv.make_quaternion_stamped(m.header.stamp, frame or 'odom', q)
        assert serialize_message(got) == serialize_message(want)


def test_input_rate_counts_the_last_window_only(monkeypatch):
    """/diagnostics' input_rate_hz: the samples of the last ``span`` s, at any input rate."""
    from orientrack_ros.nodes import common
    now = [100.0]
    monkeypatch.setattr(common.time, 'perf_counter', lambda: now[0])
    w = common.RateWindow(span=2.0)
    for _ in range(4000):            # 1 kHz for 4 s, in batches of 2
        w.add(2)
        now[0] += 0.002
    assert w.rate() == pytest.approx(1000.0, rel=0.01)
    now[0] += 1.0                    # input stops: half the window is empty
    assert w.rate() == pytest.approx(500.0, rel=0.01)
    now[0] += 1.5
    assert w.rate() == 0.0
    w.add(7)
    assert w.rate() == pytest.approx(3.5)


def stream(g, t, d, rate):
    """Publish the samples on a schedule of ``rate`` Hz (not faster when behind)."""
    start = time.monotonic()
    for k in range(len(t)):
        g['pub'].publish(imu_msg(t[k], d['gyro'][k], d['accel'][k]))
        rest = start + (k + 1) / rate - time.monotonic()
        if rest > 0:
            time.sleep(rest)


def assert_every_output_once(g, t):
    """Every published orientation once, in order, the last of them the last input."""
    assert int(diag(g).get('duplicate_stamp', 0)) == 0, diag(g)
    expected = int(diag(g)['published'])
    assert g['peer'].wait_for(lambda: len(g['q']) >= expected, 60), (len(g['q']), expected)
    stamps = np.array([stamp_of(m) for m in g['q']])
    assert np.all(np.diff(stamps) > 0)                  # once each, in order
    assert np.allclose(stamps, t[len(t) - len(stamps):], atol=1e-6)   # none left out


def test_gyro_matrix_corrects_a_miscalibrated_gyro_and_bad_ones_are_refused(tmp_path):
    """gyro_matrix (e.g. from orientrack calibrate-gyro) is applied to every sample: a
    driver whose gyro reads 4-6 % off with cross-axis coupling publishes, through the
    node, the true rate minus the bias; a matrix that is no calibration stops the node
    with the reason."""
    K = np.array([[1.05, 0.03, 0.0], [0.0, 0.96, -0.02], [0.01, 0.0, 1.04]])
    g = start_reliable(tmp_path, 'gyro_matrix:=['
                       + ', '.join(repr(float(x)) for x in K.ravel()) + ']')
    node, peer = g['node'], g['peer']
    try:
        d = imu_samples(SynthConfig(duration=8.0, imu_rate=200.0, seed=2))
        t = d['t'] + 1000.0
        raw = d['gyro'] @ np.linalg.inv(K).T        # what the miscalibrated gyro reads
        assert np.median(np.linalg.norm(raw - d['gyro'], axis=1)) > 0.02   # visibly off
        send(g, t, raw, d['accel'], pace=0.005)
        expected = len(t) - (int(np.sum(t - t[0] < 1.0)) + 1)
        assert peer.wait_for(lambda: len(g['imu']) >= expected, 60), (len(g['imu']), expected)
        idx = np.searchsorted(t, np.array([stamp_of(m) for m in g['imu']]) - 1e-7)
        out = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z]
                        for m in g['imu']])
        err = np.linalg.norm(out - (d['gyro'][idx] - d['bias'][idx]), axis=1)
        assert np.median(err[len(err) // 2:]) < 0.005, np.median(err)   # bias converged
        q = np.array([[m.quaternion.x, m.quaternion.y, m.quaternion.z, m.quaternion.w]
                      for m in g['q']])
        assert orientation_errors(q, d['q'][idx]).total < 2.0
        assert 'gyro_matrix=' in node.output()           # the effective value is logged
    finally:
        peer.close()
        assert node.stop() == 0, node.output()
    for bad, why in (('[1.0, 0.0, 0.0]', '9 finite numbers'),
                     ('[0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.1]', 'determinant')):
        node = NodeProcess('ukf_node', ['--ros-args', '-p', f'gyro_matrix:={bad}'],
                           log_dir=str(tmp_path))
        assert node.wait_for_output(why, 60), node.output()
        end = time.monotonic() + 60
        while node.alive() and time.monotonic() < end:
            time.sleep(0.1)
        assert not node.alive(), node.output()
        assert node.stop() != 0, node.output()


def test_the_switch_to_reliable_mid_stream_loses_and_repeats_nothing(tmp_path):
    """'auto' input reliability: a reliable driver already streaming when the node sees it.

    The node starts best effort and switches once it sees the publisher; the new
    subscription overlaps the old one, so every sample is filtered once."""
    node = NodeProcess('ukf_node', ['--ros-args', '-p', 'diagnostics_period:=0.2',
                                    '-p', 'input_depth:=1000'], log_dir=str(tmp_path))
    peer = Spinner()
    try:
        g = peer_graph(peer, DEEP)
        # streaming from the moment the node's (best-effort) subscription matches: the
        # switch comes while samples flow
        assert peer.wait_for_subscriber(g['pub'], 60), node.output()
        d = imu_samples(SynthConfig(duration=5.0, imu_rate=500.0, seed=6))
        t = d['t'] + 2000.0
        stream(g, t, d, 500.0)
        assert node.wait_for_output('old subscription destroyed', 20), node.output()
        # samples sent before the node's reader had matched our writer never reach it
        # (no node can know of them); from its first sample on, nothing may be lost:
        # its first output follows the samples it initialised from
        n_init = int(re.search(r'initialised from (\d+) samples', node.output()).group(1))
        assert peer.wait_for(lambda: g['q'], 60)
        first = int(np.searchsorted(t, stamp_of(g['q'][0]) - 1e-7)) - n_init
        assert 0 <= first < 0.2 * len(t), (first, node.output())
        assert peer.wait_for(lambda: diag(g).get('received') == str(len(t) - first), 60), \
            (diag(g), len(t) - first, node.output())
        assert diag(g)['missing_input_samples'] == '0', diag(g)
        assert diag(g)['input_reliability'] == 'reliable', diag(g)
        assert diag(g)['reliability_switches'] == '1', diag(g)
        assert_every_output_once(g, t)
    finally:
        peer.close()
        assert node.stop() == 0, node.output()


def test_the_input_queue_grows_with_the_rate_and_loses_nothing_on_the_way(tmp_path):
    """input_queue_time: a queue of 20 samples is 40 ms at 500 Hz; the node re-creates
    its subscription to hold 0.2 s (100 samples) while the stream flows, overlapping
    the old one, so every sample is still filtered once, in order."""
    node = NodeProcess('ukf_node', ['--ros-args', '-p', 'diagnostics_period:=0.2',
                                    '-p', 'input_reliability:=reliable',
                                    '-p', 'input_depth:=20'], log_dir=str(tmp_path))
    peer = Spinner()
    try:
        g = peer_graph(peer, DEEP)
        assert peer.wait_for_subscriber(g['pub'], 60), node.output()
        assert peer.wait_for(lambda: g['diag'], 30), node.output()
        d = imu_samples(SynthConfig(duration=6.0, imu_rate=500.0, seed=8))
        t = d['t'] + 3000.0
        stream(g, t, d, 500.0)
        assert node.wait_for_output('old subscription destroyed', 20), node.output()
        assert 'a queue of' in node.output(), node.output()
        assert peer.wait_for(lambda: diag(g).get('received') == str(len(t)), 60), \
            (diag(g), len(t), node.output())
        assert int(diag(g)['input_queue_depth']) >= 90, diag(g)
        assert int(diag(g)['input_queue_resizes']) >= 1, diag(g)
        assert diag(g)['missing_input_samples'] == '0', diag(g)
        assert_every_output_once(g, t)
    finally:
        peer.close()
        assert node.stop() == 0, node.output()


def test_fast_input_is_taken_in_batches_and_every_sample_still_published(tmp_path):
    """Above input_batch_above_hz the node wakes once per input_batch_wait, loses nothing."""
    # a 200 Hz stream counts as fast here; 20 ms between wake-ups: about four samples
    # per wake-up
    g = start_reliable(tmp_path, 'input_batch_above_hz:=50.0', 'input_batch_wait:=0.02')
    node, peer = g['node'], g['peer']
    try:
        d = imu_samples(SynthConfig(duration=6.0, imu_rate=200.0, seed=4))
        t = d['t'] + 1000.0
        seen_on = False
        for k in range(len(t)):
            g['pub'].publish(imu_msg(t[k], d['gyro'][k], d['accel'][k]))
            time.sleep(0.005)
            if k % 100 == 0:
                seen_on = seen_on or diag(g).get('input_batching') == 'on'
        expected = len(t) - (int(np.sum(t - t[0] < 1.0)) + 1)
        assert peer.wait_for(lambda: diag(g).get('published') == str(expected), 60), \
            (diag(g), expected)
        assert seen_on, diag(g)
        assert float(diag(g)['batch_mean']) >= 2.0, diag(g)
        assert diag(g)['received'] == str(len(t)) and diag(g)['missing_input_samples'] == '0'
        assert peer.wait_for(lambda: len(g['q']) >= expected, 60), (len(g['q']), expected)
        stamps = np.array([stamp_of(m) for m in g['q']])
        assert np.all(np.diff(stamps) > 0)
        idx = np.searchsorted(t, stamps - 1e-7)
        q = np.array([[m.quaternion.x, m.quaternion.y, m.quaternion.z, m.quaternion.w]
                      for m in g['q']])
        assert orientation_errors(q, d['q'][idx]).total < 2.0
    finally:
        peer.close()
        assert node.stop() == 0, node.output()
