"""Wrong units (issue 11): the core check on real and synthetic data, ukf_node over DDS."""

import glob
import os

import numpy as np
import pytest
from conftest import DATA
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosutil import NodeProcess, Spinner, diagnostics_values
from sensor_msgs.msg import Imu
from test_ukf_node import send

from orientrack_ros.core.input_check import InputCheck
from orientrack_ros.io.synth import SynthConfig, imu_samples

G = 9.80665


def findings_seen(t, gyro, accel, every=200):
    """Names and messages of every finding at any point while the stream is fed."""
    c = InputCheck()
    seen = {}
    for k in range(0, len(t), every):
        c.add_batch(t[k:k + every], gyro[k:k + every], accel[k:k + every])
        for f in c.findings():
            seen.setdefault(f.name, f.message)
    return seen, c


@pytest.fixture(scope='module')
def synth():
    return imu_samples(SynthConfig(duration=30.0, seed=4))


def test_accelerometer_in_g_is_named_with_its_magnitude(synth):
    seen, c = findings_seen(synth['t'], synth['gyro'], synth['accel'] / G)
    assert list(seen) == ['accel_magnitude']
    msg = seen['accel_magnitude']
    assert 'in g' in msg and float(msg.split('|a| = ')[1].split()[0]) == pytest.approx(1.0, 0.02)


def test_gravity_removed_is_named(synth):
    seen, _ = findings_seen(synth['t'], synth['gyro'], synth['accel'] - [0.0, 0.0, G])
    assert 'gravity removed' in seen['accel_magnitude']


def test_wrong_accel_scale_suggests_the_factor(synth):
    seen, _ = findings_seen(synth['t'], synth['gyro'], synth['accel'] * 0.5)
    assert 'wrong accelerometer scale' in seen['accel_magnitude'] and '2' in seen[
        'accel_magnitude']


@pytest.mark.parametrize('factor, text', [(np.degrees(1.0), 'deg/s'),
                                          (2.0, 'wrong gyro sensitivity')])
def test_gyro_scale_factor_is_named(synth, factor, text):
    seen, c = findings_seen(synth['t'], synth['gyro'] * factor, synth['accel'])
    assert list(seen) == ['gyro_scale'] and text in seen['gyro_scale']
    assert c.gyro_factor == pytest.approx(factor, rel=0.15)


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_no_finding_on_correct_synthetic_streams(seed):
    d = imu_samples(SynthConfig(duration=40.0, seed=seed))
    seen, c = findings_seen(d['t'], d['gyro'], d['accel'])
    assert seen == {}
    assert c.rest_accel_magnitude == pytest.approx(G, rel=0.02)
    assert c.gyro_factor == pytest.approx(1.0, rel=0.15)


def at_rate(d, rate):
    """The synthetic stream resampled in time to ``rate`` Hz (same motion)."""
    t = np.arange(0.0, d['t'][-1], 1.0 / rate)
    return t, *(np.stack([np.interp(t, d['t'], d[k][:, j]) for j in range(3)], axis=1)
                for k in ('gyro', 'accel'))


@pytest.mark.parametrize('batch', [1, 150, 1000])
def test_no_gyro_scale_finding_on_correct_5_khz_input_in_large_batches(batch):
    # the node at 5 kHz, overloaded, feeds the check up to hundreds of samples at once:
    # correct data must give no finding however it is batched
    d = imu_samples(SynthConfig(duration=30.0, imu_rate=2000.0, seed=0))
    t, g, a = at_rate(d, 5000.0)
    seen, c = findings_seen(t, g, a, every=batch)
    assert seen == {}
    assert c.gyro_factor == pytest.approx(1.0, rel=0.15)


def test_2_khz_samples_stamped_at_5_khz_are_a_gyro_scale_finding():
    # what node_rate's publisher did at 5 kHz before it resampled (2 kHz synthetic
    # samples reused with 5 kHz stamps: the motion runs 2.5 times faster than the gyro
    # says): the check is right to name that stream 'gyro_scale 2.5 would fix it'
    d = imu_samples(SynthConfig(duration=60.0, imu_rate=2000.0, seed=0))
    t = np.arange(d['t'].shape[0]) / 5000.0   # 24 s of stamps
    seen, c = findings_seen(t, d['gyro'], d['accel'], every=150)
    assert list(seen) == ['gyro_scale']
    assert 1.0 / c.gyro_factor == pytest.approx(2.5, rel=0.1)


def real_streams():
    """(name, t, gyro, accel) of the real recordings, as the importers write them."""
    from orientrack_ros.core.calibration import ImuCalibration
    from orientrack_ros.io.bags import BagSource, stamp_seconds
    from orientrack_ros.io.datasets import load_broad, load_ese650
    from orientrack_ros.io.importers import DEFAULT_CALIBRATION
    cal = ImuCalibration.from_json(DEFAULT_CALIBRATION)
    for p in sorted(glob.glob(os.path.join(DATA, 'ese650', 'imu', 'imuRaw*.mat'))):
        r = load_ese650(p, cal)
        yield os.path.basename(p), r.t, r.gyro, r.accel
    for p in sorted(glob.glob(os.path.join(DATA, 'broad', '*.mat'))):
        r = load_broad(p)
        yield os.path.basename(p), r.t + 1000.0, r.gyro, r.accel
    bag = os.path.join(DATA, 'bags', 'robot_localization_test2.bag')
    if os.path.isfile(bag):
        with BagSource(bag) as b:
            ms = [m for _, m in b.read_topic('/imu/data')]
        w = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z]
                      for m in ms])
        a = np.array([[m.linear_acceleration.x, m.linear_acceleration.y,
                       m.linear_acceleration.z] for m in ms])
        yield 'robot_localization_test2', np.array([stamp_seconds(m) for m in ms]), w, a


@pytest.mark.skipif(not os.path.isdir(DATA), reason=f'{DATA} not present')
def test_no_false_warning_on_the_real_recordings():
    names = []
    for name, t, gyro, accel in real_streams():
        seen, c = findings_seen(t, gyro, accel, every=500)
        assert seen == {}, (name, seen)
        assert c.rest_accel_magnitude == pytest.approx(G, rel=0.03), name
        names.append(name)
    assert len(names) >= 3, names


# ukf_node over DDS ------------------------------------------------------------------
DEEP = QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE)


def run_node(tmp_path, stream, *params):
    node = NodeProcess('ukf_node', ['--ros-args', '-p', 'diagnostics_period:=0.2',
                                    '-p', 'input_reliability:=reliable',
                                    '-p', 'input_depth:=1000', *params],
                       log_dir=str(tmp_path))
    peer = Spinner()
    try:
        g = {'peer': peer, 'diag': peer.collect(DiagnosticArray, '/diagnostics'),
             'imu': peer.collect(Imu, 'imu/data', DEEP),
             'pub': peer.node.create_publisher(Imu, 'imu/data_raw', DEEP)}   # none overwritten
        assert peer.wait_for_subscriber(g['pub']), node.output()
        t, gyro, accel = stream
        send(g, t, gyro, accel)
        n = len(t)
        assert peer.wait_for(lambda: int(diagnostics_values(
            g['diag'], 'orientation filter').get('received', 0)) == n, 60), (
            diagnostics_values(g['diag'], 'orientation filter'), n, node.output()[-3000:])
        peer.wait_for(lambda: False, 0.5)   # one more diagnostics period
        status = [st for arr in g['diag'] for st in arr.status if 'filter' in st.name][-1]
        out = dict(level=status.level, message=status.message,
                   values={kv.key: kv.value for kv in status.values}, imu=list(g['imu']))
    finally:
        peer.close()
    assert node.stop() == 0, node.output()
    out['log'] = node.output()
    return out


def resting(seconds=8.0, rate=200.0):
    n = int(seconds * rate)
    rng = np.random.default_rng(0)
    t = 1000.0 + np.arange(n) / rate
    return (t, 0.01 + rng.normal(0, 0.003, (n, 3)),
            np.array([0.0, 0.0, G]) + rng.normal(0, 0.03, (n, 3)))


def test_ukf_node_warns_about_an_accelerometer_in_g(tmp_path):
    t, w, a = resting()
    r = run_node(tmp_path, (t, w, a / G))
    assert r['level'] == DiagnosticStatus.WARN and 'in g' in r['message'], r
    assert r['values']['input_check.findings'] == 'accel_magnitude'
    assert float(r['values']['input_check.rest_accel_magnitude']) == pytest.approx(1.0, 0.02)
    assert 'wrong units? accelerometer reads |a| = ' in r['log']


def test_ukf_node_warns_about_a_gyro_in_degrees(tmp_path):
    d = imu_samples(SynthConfig(duration=16.0, seed=2))
    r = run_node(tmp_path, (d['t'] + 1000.0, np.degrees(d['gyro']), d['accel']))
    assert r['level'] == DiagnosticStatus.WARN and 'deg/s' in r['message'], r
    assert float(r['values']['input_check.gyro_factor']) == pytest.approx(57.3, rel=0.15)
    assert 'wrong units? gyro rotates' in r['log']


def test_ukf_node_scale_parameters_fix_known_units(tmp_path):
    d = imu_samples(SynthConfig(duration=16.0, seed=2))
    r = run_node(tmp_path, (d['t'] + 1000.0, np.degrees(d['gyro']), d['accel'] / G),
                 '-p', f'accel_scale:={G}', '-p', 'gyro_scale:=0.017453292519943295')
    assert r['values']['input_check.findings'] == 'none', r
    assert 'wrong units' not in r['message'] and 'wrong units' not in r['log']
    assert float(r['values']['input_check.gyro_factor']) == pytest.approx(1.0, rel=0.15)
    m = r['imu'][-1]      # imu/data carries the rescaled acceleration, in m/s^2
    acc = np.array([m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z])
    assert np.linalg.norm(acc) == pytest.approx(G, rel=0.15)


@pytest.mark.skipif(not os.path.isfile(os.path.join(DATA, 'bags',
                                                    'robot_localization_test2.bag')),
                    reason='robot_localization_test2.bag not present')
def test_no_warning_when_the_real_bag_is_replayed_to_ukf_node(tmp_path):
    """bag_replay -> ukf_node, two processes: the real robot IMU raises no unit warning."""
    bag = os.path.join(DATA, 'bags', 'robot_localization_test2.bag')
    ukf = NodeProcess('ukf_node', ['--ros-args', '-p', 'diagnostics_period:=0.2',
                                   '-p', 'input_reliability:=reliable',
                                   '-p', 'input_depth:=1000'], log_dir=str(tmp_path))
    peer = Spinner()
    try:
        d = peer.collect(DiagnosticArray, '/diagnostics')
        assert ukf.wait_for_output('subscribed', 60), ukf.output()
        player = NodeProcess('bag_replay', [
            '--ros-args', '-p', f'bag:={bag}', '-p', 'rate:=8.0', '-p', 'clock:=false',
            '-p', "topics:=['/imu/data']", '-p', "wait_for_subscribers:=['/imu/data']",
            '-r', '/imu/data:=/imu/data_raw'], log_dir=str(tmp_path))
        assert player.proc.wait(60) == 0, player.output()

        def values():
            return diagnostics_values(d, 'orientation filter')
        assert peer.wait_for(lambda: values().get('received') == '3061', 60), values()
        v = values()
        assert v['input_check.findings'] == 'none', v
        assert float(v['input_check.rest_accel_magnitude']) == pytest.approx(G, rel=0.03)
    finally:
        peer.close()
    assert ukf.stop() == 0
    assert 'wrong units' not in ukf.output()
