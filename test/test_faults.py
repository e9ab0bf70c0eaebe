"""Faults across processes: fuzzed input, a killed filter, bag loops, slow consumers, signals."""

import signal
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import QuaternionStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosutil import NodeProcess, Spinner, diagnostics_values, imu_msg
from sensor_msgs.msg import Image, Imu

from orientrack_ros.io import importers
from orientrack_ros.io.synth import SynthConfig

RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture
def peer():
    p = Spinner()
    yield p
    p.close()


def diag(msgs, name):
    return diagnostics_values(msgs, name)


def test_ukf_node_survives_thousands_of_malformed_messages(tmp_path, peer):
    node = NodeProcess('ukf_node', ['--ros-args', '-p', 'diagnostics_period:=0.2',
                                    '-p', 'input_reliability:=reliable', '-p',
                                    'input_depth:=5000'], log_dir=str(tmp_path))
    out = peer.collect(QuaternionStamped, 'orientation', RELIABLE)
    d = peer.collect(DiagnosticArray, '/diagnostics')
    pub = peer.node.create_publisher(Imu, 'imu/data_raw', RELIABLE)
    assert peer.wait_for_subscriber(pub) and peer.wait_for(lambda: d, 60), node.output()
    rng = np.random.default_rng(7)
    g0, a0 = np.zeros(3), np.array([0.0, 0.0, 9.81])
    t = 5000.0
    expected = {}
    for k in range(400):                      # good input to initialise
        t += 0.005
        pub.publish(imu_msg(t, g0 + rng.normal(0, 0.003, 3), a0 + rng.normal(0, 0.03, 3)))
    kinds = ['nan', 'inf', 'huge_gyro', 'huge_accel', 'zero_accel', 'cov_marker', 'zero_stamp',
             'duplicate', 'backwards', 'frame', 'good']
    reasons = {'nan': 'non_finite', 'inf': 'non_finite', 'huge_gyro': 'absurd_value',
               'huge_accel': 'absurd_value', 'zero_accel': 'zero_accel',
               'cov_marker': 'field_not_provided', 'zero_stamp': 'zero_stamp',
               'duplicate': 'duplicate_stamp', 'backwards': 'stamp_backwards'}
    last_ok = t
    for k in range(3000):
        kind = kinds[rng.integers(len(kinds))]
        g, a = g0 + rng.normal(0, 0.003, 3), a0 + rng.normal(0, 0.03, 3)
        t += 0.005
        if k == 1500:
            t += 3 * 3600.0           # the driver's clock jumps ahead by hours
        stamp = t
        if kind == 'nan':
            g[rng.integers(3)] = np.nan
        elif kind == 'inf':
            a[rng.integers(3)] = -np.inf
        elif kind == 'huge_gyro':
            g[rng.integers(3)] = 1e6
        elif kind == 'huge_accel':
            a[rng.integers(3)] = -1e5
        elif kind == 'zero_accel':
            a[:] = 0.0
        elif kind == 'zero_stamp':
            stamp = 0.0
        elif kind == 'duplicate':
            stamp = last_ok
        elif kind == 'backwards':
            stamp = last_ok - rng.uniform(0.0001, 0.004)
        m = imu_msg(stamp, g, a, frame_id='imu_link' if kind != 'frame' else 'other_link')
        if kind == 'cov_marker':
            m.linear_acceleration_covariance[0] = -1.0
        pub.publish(m)
        if kind in reasons:
            expected[reasons[kind]] = expected.get(reasons[kind], 0) + 1
        else:
            last_ok = stamp
        if k % 200 == 0:
            time.sleep(0.01)
    n_before = len(out)
    for k in range(400):                      # good input again (1 s to re-initialise)
        t += 0.005
        pub.publish(imu_msg(t, g0, a0))
        time.sleep(0.001)
    assert peer.wait_for(lambda: len(out) >= n_before + 200, 60), node.output()[-3000:]
    assert 'gap of 10800' in node.output()        # the jump ahead re-initialised the filter
    assert node.alive()
    q = np.array([[m.quaternion.x, m.quaternion.y, m.quaternion.z, m.quaternion.w]
                  for m in out[-200:]])
    assert np.all(np.isfinite(q)) and np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    tilt = np.degrees(2 * np.arcsin(np.linalg.norm(q[:, :2], axis=1)))
    assert tilt.max() < 2.0                   # still level: no bad sample got through
    want = sum(expected.values())
    v = peer.wait_for(lambda: diag(d, 'orientation filter') if diag(
        d, 'orientation filter').get('dropped') == str(want) else None, 5)
    got = diag(d, 'orientation filter')
    assert v, ({k: w for k, w in got.items() if 'drop' in k or k == 'resets'}, expected)
    for reason, n in expected.items():
        assert v[f'drops.{reason}'] == str(n), (reason, v)
    assert 'frame_id changed' in node.output()
    assert node.stop() == 0


def synth_bag(tmp_path, duration=8.0):
    bag = tmp_path / 'bag'
    importers.write_synth(bag, SynthConfig(duration=duration, still_time=1.5, seed=4,
                                           camera_rate=15.0))
    return str(bag)


def start_consumers(tmp_path, sim=True, mosaic_args=()):
    common = ['-p', 'diagnostics_period:=0.2'] + (['-p', 'use_sim_time:=true'] if sim else [])
    ukf = NodeProcess('ukf_node', ['--ros-args', *common], log_dir=str(tmp_path))
    mosaic = NodeProcess('mosaic_node', ['--ros-args', *common, '-p', 'width:=1024', '-p',
                                         'height:=512', *mosaic_args], log_dir=str(tmp_path))
    assert ukf.wait_for_output('subscribed', 60), ukf.output()
    assert mosaic.wait_for_output('subscribed', 60), mosaic.output()
    return ukf, mosaic


def test_bag_loop_resets_every_node_and_they_say_so(tmp_path, peer):
    bag = synth_bag(tmp_path, 4.0)
    ukf, mosaic = start_consumers(tmp_path)
    replay = NodeProcess('bag_replay', ['--ros-args', '-p', f'bag:={bag}', '-p', 'loop:=true',
                                        '-p', "wait_for_subscribers:=['/imu/data_raw']"],
                         log_dir=str(tmp_path))
    q = peer.collect(QuaternionStamped, 'orientation', RELIABLE)
    assert replay.wait_for_output('loop 2', 30), replay.output()
    time.sleep(2.0)
    for node in (ukf, mosaic):
        assert 'jumped back' in node.output(), node.output()[-2000:]
    stamps = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in q])
    assert np.sum(np.diff(stamps) < 0) >= 1       # orientation restarted with the bag
    assert all(n.stop() == 0 for n in (replay, ukf, mosaic))


def test_killed_filter_restarts_and_the_mosaic_resumes_within_a_second(tmp_path, peer):
    bag = synth_bag(tmp_path, 24.0)
    ukf, mosaic = start_consumers(tmp_path)
    d = peer.collect(DiagnosticArray, '/diagnostics')
    seen = []
    peer.node.create_subscription(QuaternionStamped, 'orientation',
                                  lambda m: seen.append(time.monotonic()), RELIABLE)
    replay = NodeProcess('bag_replay', ['--ros-args', '-p', f'bag:={bag}', '-p',
                                        "wait_for_subscribers:=['/imu/data_raw', "
                                        "'/camera/image_raw']"], log_dir=str(tmp_path))
    assert peer.wait_for(lambda: int(diag(d, 'panorama').get('frames_painted', 0)) > 20, 30)
    ukf.proc.send_signal(signal.SIGKILL)
    ukf.proc.wait(5)
    t_kill = time.monotonic()
    time.sleep(1.0)
    painted_dead = int(diag(d, 'panorama')['frames_painted'])
    (tmp_path / 'second_ukf_node').mkdir()
    ukf2 = NodeProcess('ukf_node', ['--ros-args', '-p', 'use_sim_time:=true'],
                       log_dir=str(tmp_path / 'second_ukf_node'))
    first = peer.wait_for(lambda: [s for s in seen if s > t_kill + 1.0], 30)
    assert first, ukf2.output()
    t_first = first[0]
    resumed = peer.wait_for(lambda: int(diag(d, 'panorama').get('frames_painted', 0))
                            > painted_dead + 2, 10)
    assert resumed
    t_resumed = time.monotonic()
    assert t_resumed - t_first < 1.0 + 0.4, (t_resumed - t_first)   # + diagnostics period
    out = mosaic.output()
    assert 'jumped back' not in out                # no time travel
    assert 'orientation stream resumed' in out
    assert replay.proc.wait(40) == 0
    assert all(n.stop() == 0 for n in (ukf2, mosaic))


def test_slow_mosaic_drops_frames_instead_of_queueing(tmp_path, peer):
    # a canvas this large makes every frame slow: the node must shed load, not queue it
    mosaic = NodeProcess('mosaic_node', ['--ros-args', '-p', 'width:=8192', '-p',
                                         'height:=4096', '-p', 'diagnostics_period:=0.5',
                                         '-p', 'publish_rate:=0.2'], log_dir=str(tmp_path))
    d = peer.collect(DiagnosticArray, '/diagnostics')
    pq = peer.node.create_publisher(QuaternionStamped, 'orientation', RELIABLE)
    pi = peer.node.create_publisher(Image, 'camera/image_raw', QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE))
    assert peer.wait_for_subscriber(pi, 60) and peer.wait_for_subscriber(pq), mosaic.output()
    # 'auto' reliability: the node switches to reliable once it sees our reliable publisher
    assert mosaic.wait_for_output('subscription now reliable', 10), mosaic.output()
    time.sleep(0.5)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8).tobytes()
    sent = []
    t0 = 7000.0
    start = time.monotonic()
    k = 0
    while time.monotonic() - start < 6.0:
        t = t0 + k * 0.005
        q = QuaternionStamped()
        q.header.stamp.sec, q.header.stamp.nanosec = int(t), int(round((t % 1) * 1e9))
        yaw = 0.3 * t
        q.quaternion.z, q.quaternion.w = np.sin(yaw / 2), np.cos(yaw / 2)
        pq.publish(q)
        # ~100 frames/s of 640x480: more than this node paints into the 8192x4096 canvas
        # (at ~30 frames/s a quiet 2-core machine painted 160 of 168 after the
        # registration's speed-ups)
        if k % 2 == 0:
            m = Image()
            m.header.stamp = q.header.stamp
            m.height, m.width, m.encoding, m.step = 480, 640, 'rgb8', 1920
            m.data = frame
            pi.publish(m)
            sent.append(t)
        k += 1
        time.sleep(0.0045)
    time.sleep(3.0)
    v = diag(d, 'panorama')
    assert mosaic.alive(), mosaic.output()[-2000:]
    painted, received = int(v['frames_painted']), int(v['frames_received'])
    lost = int(v['missing_input_frames'])
    assert painted < 0.9 * len(sent)              # it could not keep up ...
    assert int(v['dropped']) + lost > 0.1 * len(sent)   # ... so it shed frames, counted
    assert int(v['pending']) <= 10                # ... and did not queue
    # every frame up to the newest one it saw arrived or is counted as lost (losses
    # upstream of the node are inferred from stamp gaps: allow a little slack)
    upto = sum(1 for t in sent if t <= float(v['newest_frame_stamp']) + 1e-6)
    assert received + lost >= 0.9 * upto, (received, lost, upto, len(sent), v)
    assert int(v['dropped']) + painted <= received   # dropped frames are counted ...
    assert received - painted - int(v['dropped']) <= 10 + 3   # ... pending or backlog
    assert mosaic.stop() == 0


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_every_node_exits_zero_promptly(tmp_path, sig):
    bag = synth_bag(tmp_path, 4.0)
    nodes = [NodeProcess('ukf_node', [], log_dir=str(tmp_path)),
             NodeProcess('mosaic_node', [], log_dir=str(tmp_path)),
             NodeProcess('bag_replay', ['--ros-args', '-p', f'bag:={bag}', '-p',
                                        'start_paused:=true'], log_dir=str(tmp_path)),
             NodeProcess('recorder', ['--ros-args', '-p', f'output:={tmp_path / "rec"}'],
                         log_dir=str(tmp_path))]
    for n in nodes:
        assert n.wait_for_output('parameters:', 60), n.output()
    time.sleep(1.0)
    for n in nodes:
        t0 = time.monotonic()
        code = n.stop(sig)
        assert code == 0 and time.monotonic() - t0 < 3.0, (n.output()[-2000:], code)
    assert (tmp_path / 'rec' / 'metadata.yaml').is_file()   # the recorder closed its bag


def test_mosaic_node_survives_a_thousand_malformed_images(tmp_path, peer):
    node = NodeProcess('mosaic_node', ['--ros-args', '-p', 'width:=512', '-p', 'height:=256',
                                       '-p', 'diagnostics_period:=0.2', '-p',
                                       'image_reliability:=reliable', '-p', 'image_depth:=1000'],
                       log_dir=str(tmp_path))
    d = peer.collect(DiagnosticArray, '/diagnostics')
    pq = peer.node.create_publisher(QuaternionStamped, 'orientation', RELIABLE)
    pi = peer.node.create_publisher(Image, 'camera/image_raw', QoSProfile(
        depth=2000, reliability=ReliabilityPolicy.RELIABLE))
    assert peer.wait_for_subscriber(pi, 60) and peer.wait_for_subscriber(pq), node.output()
    rng = np.random.default_rng(3)
    good = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    expected = {}
    t = 9000.0
    kinds = ['encoding', 'step', 'short', 'long', 'zero', 'zero_stamp', 'older']
    for k in range(1000):
        kind = kinds[rng.integers(len(kinds))]
        t += 0.01
        m = Image()
        m.header.stamp.sec, m.header.stamp.nanosec = int(t), int(round((t % 1) * 1e9))
        m.height, m.width, m.encoding, m.step = 48, 64, 'rgb8', 192
        data = good.tobytes()
        if kind == 'encoding':
            m.encoding = rng.choice(['yuv422', '16UC1', '', 'RGB8', 'bayer_rggb8'])
            reason = 'unknown_encoding'
        elif kind == 'step':
            m.step = int(rng.integers(0, 192))
            reason = 'bad_step'
        elif kind == 'short':
            data = data[:int(rng.integers(0, len(data)))]
            reason = 'bad_data_size'
        elif kind == 'long':
            data = data + bytes(int(rng.integers(1, 100)))
            reason = 'bad_data_size'
        elif kind == 'zero':
            m.height, m.width, m.step, data = 0, int(rng.integers(0, 64)), 0, b''
            reason = 'zero_size'
        elif kind == 'zero_stamp':
            m.header.stamp.sec = m.header.stamp.nanosec = 0
            reason = 'zero_stamp_image'
        else:   # first a good frame at t, then one a little older
            pi.publish(_image_at(t, good))
            t2 = t - 0.004
            m.header.stamp.sec, m.header.stamp.nanosec = int(t2), int(round((t2 % 1) * 1e9))
            reason = 'image_not_newer'
            expected['_good'] = expected.get('_good', 0) + 1
        m.data = data
        pi.publish(m)
        expected[reason] = expected.get(reason, 0) + 1
        if k % 100 == 0:
            time.sleep(0.02)
    good_frames = expected.pop('_good', 0)
    want = sum(expected.values())
    v = peer.wait_for(lambda: diag(d, 'panorama') if int(diag(d, 'panorama').get(
        'frames_received', 0)) == want + good_frames else None, 20)
    assert v, diag(d, 'panorama')
    for reason, n in expected.items():
        assert v[f'drops.{reason}'] == str(n), (reason, v)
    assert node.alive()
    # and it still works: orientation, then a good frame gets painted
    for k in range(20):
        tq = t + 0.01 * k
        q = QuaternionStamped()
        q.header.stamp.sec, q.header.stamp.nanosec = int(tq), int(round((tq % 1) * 1e9))
        q.quaternion.w = 1.0
        pq.publish(q)
    pi.publish(_image_at(t + 0.1, good))
    for k in range(20, 40):
        tq = t + 0.01 * k
        q = QuaternionStamped()
        q.header.stamp.sec, q.header.stamp.nanosec = int(tq), int(round((tq % 1) * 1e9))
        q.quaternion.w = 1.0
        pq.publish(q)
    assert peer.wait_for(lambda: int(diag(d, 'panorama').get('frames_painted', 0)) >= 1, 60)
    assert node.stop() == 0


def _image_at(t, rgb):
    m = Image()
    m.header.stamp.sec, m.header.stamp.nanosec = int(t), int(round((t % 1) * 1e9))
    m.height, m.width, m.encoding, m.step = rgb.shape[0], rgb.shape[1], 'rgb8', rgb.shape[1] * 3
    m.data = rgb.tobytes()
    return m


def test_mosaic_node_survives_corrupt_compressed_images(tmp_path, peer):
    """image_transport:=compressed: 300 corrupt JPEG/PNG payloads, each a counted drop."""
    from sensor_msgs.msg import CompressedImage
    from test_compressed import bad_payloads, compressed, scene_view
    node = NodeProcess('mosaic_node', ['--ros-args', '-p', 'width:=512', '-p', 'height:=256',
                                       '-p', 'diagnostics_period:=0.2', '-p',
                                       'image_reliability:=reliable', '-p', 'image_depth:=1000',
                                       '-p', 'image_transport:=compressed'],
                       log_dir=str(tmp_path))
    d = peer.collect(DiagnosticArray, '/diagnostics')
    pq = peer.node.create_publisher(QuaternionStamped, 'orientation', RELIABLE)
    pi = peer.node.create_publisher(CompressedImage, 'camera/image_raw/compressed', QoSProfile(
        depth=2000, reliability=ReliabilityPolicy.RELIABLE))
    assert peer.wait_for_subscriber(pi, 60) and peer.wait_for_subscriber(pq), node.output()
    rng = np.random.default_rng(4)
    expected = {}
    t = 9000.0
    for k in range(300):
        t += 0.01
        cases = bad_payloads(rng)
        kind = list(cases)[rng.integers(len(cases))]
        data, fmt, reason = cases[kind]
        m = CompressedImage()
        m.header.stamp.sec, m.header.stamp.nanosec = int(t), int(round((t % 1) * 1e9))
        m.format, m.data = fmt, data
        pi.publish(m)
        expected[reason] = expected.get(reason, 0) + 1
        if k % 50 == 0:
            time.sleep(0.02)
    want = sum(expected.values())
    v = peer.wait_for(lambda: diag(d, 'panorama') if int(diag(d, 'panorama').get(
        'frames_received', 0)) == want else None, 20)
    assert v, diag(d, 'panorama')
    for reason, n in expected.items():
        assert v[f'drops.{reason}'] == str(n), (reason, v)
    assert int(v['dropped']) == want and node.alive()
    # and a good JPEG after all that is painted
    for k in range(40):
        tq = t + 0.01 * k
        q = QuaternionStamped()
        q.header.stamp.sec, q.header.stamp.nanosec = int(tq), int(round((tq % 1) * 1e9))
        q.quaternion.w = 1.0
        pq.publish(q)
        if k == 20:
            pi.publish(compressed(scene_view(), 'jpeg', 'jpeg', t + 0.1))
    assert peer.wait_for(lambda: int(diag(d, 'panorama').get('frames_painted', 0)) >= 1, 60)
    assert 'Traceback' not in node.output()
    assert node.stop() == 0
