"""mosaic_node in its own process, fed orientation and images over DDS."""

import signal
import time

import cv2
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import QuaternionStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosutil import NodeProcess, Spinner, diagnostics_values
from sensor_msgs.msg import Image
from std_srvs.srv import Trigger

from orientrack_ros.core import panorama as P
from orientrack_ros.core import quaternion as quat

W, H = 512, 256
CAM = P.Camera.from_hfov(160, 120, 60.0)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)


def set_stamp(msg, t):
    msg.header.stamp.sec = int(np.floor(t))
    msg.header.stamp.nanosec = int(round((t - np.floor(t)) * 1e9)) % 1_000_000_000


def q_msg(t, q, frame='odom'):
    m = QuaternionStamped()
    set_stamp(m, t)
    m.header.frame_id = frame
    m.quaternion.x, m.quaternion.y, m.quaternion.z, m.quaternion.w = (float(v) for v in q)
    return m


def img_msg(t, rgb, encoding='rgb8', pad=0):
    conv = {'rgb8': rgb, 'bgr8': rgb[:, :, ::-1], 'mono8': rgb[:, :, :1],
            'rgba8': np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)]),
            'bgra8': np.dstack([rgb[:, :, ::-1], np.full(rgb.shape[:2], 255, np.uint8)])}
    a = np.ascontiguousarray(conv[encoding])
    h, w = a.shape[:2]
    rows = a.reshape(h, -1)
    if pad:
        rows = np.hstack([rows, np.zeros((h, pad), np.uint8)])
    m = Image()
    set_stamp(m, t)
    m.header.frame_id = 'camera_optical'
    m.height, m.width, m.encoding = h, w, encoding
    m.step = rows.shape[1]
    m.data = rows.tobytes()
    return m


def trajectory(t):
    return quat.from_euler(np.stack([0.05 * np.sin(t), 0.3 * np.sin(0.7 * t), 1.3 * t], -1))


@pytest.fixture
def mosaic(tmp_path):
    node = NodeProcess('mosaic_node', [
        '--ros-args', '-p', f'width:={W}', '-p', f'height:={H}', '-p', 'publish_rate:=5.0',
        '-p', 'diagnostics_period:=0.2', '-p', 'image_reliability:=reliable',
        '-p', 'image_depth:=100', '-p', f'save_path:={tmp_path / "pano.png"}',
        '-p', 'save_on_shutdown:=true', '-p', f'hfov_deg:={60.0}',
        # a slow or loaded machine lags instead of shedding frames (near_duplicate or
        # painter_busy): the tests count every frame they send
        '-p', 'max_backlog:=100'], log_dir=str(tmp_path))
    peer = Spinner()
    g = {'node': node, 'peer': peer, 'tmp': tmp_path,
         'pano': peer.collect(Image, 'panorama', LATCHED),
         'diag': peer.collect(DiagnosticArray, '/diagnostics'),
         'mq': peer.collect(QuaternionStamped, 'mosaic/orientation', RELIABLE),
         'q': peer.node.create_publisher(QuaternionStamped, 'orientation', RELIABLE),
         'img': peer.node.create_publisher(Image, 'camera/image_raw', RELIABLE)}
    assert peer.wait_for_subscriber(g['img']) and peer.wait_for_subscriber(g['q']), \
        node.output()
    assert peer.wait_for(lambda: g['diag'], 60), node.output()
    yield g
    peer.close()
    node.stop()


def diag(g):
    return diagnostics_values(g['diag'], 'panorama')


def feed(g, t0, t1, scene, encoding='rgb8', frame_rate=10.0, rate=100.0):
    """Orientation at `rate`, frames at `frame_rate` from t0 to t1, in stamp order."""
    ts = np.arange(t0, t1, 1.0 / rate)
    tf = set(np.round(np.arange(t0 + 0.013, t1 - 0.02, 1.0 / frame_rate), 6))
    qs = trajectory(ts)
    frames = 0
    for k, t in enumerate(ts):
        g['q'].publish(q_msg(t, qs[k]))
        for f in [x for x in tf if t - 0.01 < x <= t]:
            # the frame is rendered at its own stamp: the node must slerp to match it
            view = P.render_view(scene, trajectory(np.array([f]))[0], CAM, supersample=1)
            g['img'].publish(img_msg(f, view, encoding))
            frames += 1
        time.sleep(0.002)
    return frames


def test_panorama_from_orientation_and_frames(mosaic):
    g = mosaic
    scene = P.procedural_scene(W, H, seed=3)
    n = feed(g, 100.0, 105.0, scene)
    assert g['peer'].wait_for(lambda: int(diag(g).get('frames_painted', 0)) == n - 0, 60), \
        (diag(g), n, g['node'].output())
    time.sleep(0.5)
    m = g['pano'][-1]
    assert (m.width, m.height, m.encoding) == (W, H, 'rgb8')
    assert m.header.frame_id == 'odom'
    img = np.frombuffer(bytes(m.data), np.uint8).reshape(H, W, 3)
    cov = np.any(img > 0, axis=2)
    assert cov.mean() > 0.25
    err = img[cov].astype(float) - scene[cov].astype(float)
    assert 10 * np.log10(255 ** 2 / np.mean(err ** 2)) > 26.0
    # a viewer joining late still gets the latest panorama (transient local)
    late = g['peer'].collect(Image, 'panorama', LATCHED)
    assert g['peer'].wait_for(lambda: late, 60)
    assert diag(g)['dropped'] == '0'


def test_mosaic_orientation_is_published_per_painted_frame_and_corrects_the_input(mosaic):
    """An orientation input 0.5 deg off in tilt and heading after the first second."""
    g = mosaic
    scene = P.procedural_scene(W, H, seed=3)
    off = quat.from_rotvec(np.radians([0.0, 0.5, 0.5]))
    n1 = feed(g, 100.0, 101.5, scene)
    ts = np.arange(101.5, 104.0, 0.01)
    tf = np.round(np.arange(101.513, 103.98, 0.1), 6)
    for t in ts:
        g['q'].publish(q_msg(t, quat.multiply(off, trajectory(np.array([t]))[0])))
        for f in tf[(tf > t - 0.01) & (tf <= t)]:
            view = P.render_view(scene, trajectory(np.array([f]))[0], CAM, supersample=1)
            g['img'].publish(img_msg(f, view))
        time.sleep(0.002)
    n = n1 + tf.shape[0]
    assert g['peer'].wait_for(lambda: len(g['mq']) == n, 60), (len(g['mq']), n, diag(g))
    stamps = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in g['mq']])
    assert np.all(np.diff(stamps) > 0) and g['mq'][0].header.frame_id == 'odom'
    assert np.allclose(stamps[n1:], tf, atol=1e-6)          # at the frame stamps
    q = np.array([[m.quaternion.x, m.quaternion.y, m.quaternion.z, m.quaternion.w]
                  for m in g['mq']])
    from orientrack_ros.core.metrics import error_angles
    err = np.degrees(error_angles(q, trajectory(stamps))[:, 0])
    # the input's 0.7 deg error is registered away (the painted frames are consistent)
    assert np.median(err[-10:]) < 0.2, err
    d = diag(g)
    assert int(d['frames_registered']) > 10 and 'registration_fallback_low_texture' in d
    assert float(d['correction_deg']) > 0.4


def test_bad_images_are_counted_by_reason_and_good_ones_still_work(mosaic):
    g = mosaic
    scene = P.procedural_scene(W, H, seed=3)
    feed(g, 200.0, 200.5, scene, frame_rate=0.5)         # orientation history, one frame
    good = P.render_view(scene, trajectory(np.array([200.2]))[0], CAM, supersample=1)
    bad = []
    m = img_msg(200.21, good)
    m.encoding = 'yuv422_weird'
    bad.append(m)
    m = img_msg(200.22, good)
    m.step = 10
    bad.append(m)
    m = img_msg(200.23, good)
    m.data = bytes(m.data)[:-7]
    bad.append(m)
    m = img_msg(200.24, good)
    m.height = m.width = 0
    m.step = 0
    m.data = b''
    bad.append(m)
    for m in bad:
        g['img'].publish(m)
    # other encodings, row padding and a size change are fine
    for m in (img_msg(200.25, good, 'bgr8'), img_msg(200.26, good, 'mono8', pad=32),
              img_msg(200.27, good, 'bgra8', pad=4),
              img_msg(200.28, cv2.resize(good, (80, 60)), 'rgba8')):
        g['img'].publish(m)
        time.sleep(0.1)   # a camera's pace: a burst could be shed
    d = g['peer'].wait_for(lambda: diag(g) if int(diag(g).get('frames_painted', 0)) >= 5
                           else None, 10)   # the first frame and the four good ones
    assert d, (diag(g), g['node'].output())
    assert d['drops.unknown_encoding'] == '1'
    assert d['drops.bad_step'] == '1'
    assert d['drops.bad_data_size'] == '1'
    assert d['drops.zero_size'] == '1'
    assert 'image size changed' in g['node'].output()
    assert g['node'].alive()


def test_time_jump_back_resets_and_reset_service_clears(mosaic):
    g = mosaic
    scene = P.procedural_scene(W, H, seed=3)
    feed(g, 300.0, 301.0, scene)
    assert g['peer'].wait_for(lambda: float(diag(g).get('coverage', 0)) > 0.02, 60)
    feed(g, 290.0, 290.5, scene)                         # a bag loop: time goes back
    assert g['node'].wait_for_output('time jumped back', 5), g['node'].output()
    assert g['peer'].wait_for(lambda: int(diag(g).get('resets', 0)) >= 1, 60)
    cli = g['peer'].node.create_client(Trigger, '/mosaic_node/reset')
    assert cli.wait_for_service(10)
    fut = cli.call_async(Trigger.Request())
    assert g['peer'].wait_for(fut.done, 60) and fut.result().success
    assert g['peer'].wait_for(lambda: float(diag(g).get('coverage', 1)) == 0.0, 60)


def test_frames_without_orientation_are_dropped_and_counted(mosaic):
    g = mosaic
    scene = P.procedural_scene(W, H, seed=3)
    view = P.render_view(scene, trajectory(np.array([400.0]))[0], CAM, supersample=1)
    for k in range(3):
        g['img'].publish(img_msg(400.0 + 0.1 * k, view))
    assert g['peer'].wait_for(lambda: diag(g).get('drops.no_orientation') == '3', 60), diag(g)


def test_frames_lost_upstream_are_counted_against_camera_info(mosaic):
    # a link too thin for the images: every camera_info arrives, one image in ten (at
    # irregular times, so the image stamps alone no longer show the camera's rate)
    from sensor_msgs.msg import CameraInfo
    g = mosaic
    info_pub = g['peer'].node.create_publisher(CameraInfo, 'camera/camera_info', RELIABLE)
    assert g['peer'].wait_for_subscriber(info_pub), g['node'].output()
    scene = P.procedural_scene(W, H, seed=3)
    rng = np.random.default_rng(4)
    ts = np.round(500.0 + np.arange(120) / 15.0, 6)
    keep = rng.random(ts.size) < 0.1
    keep[-1] = True
    for k, t in enumerate(ts):
        g['q'].publish(q_msg(t - 0.003, trajectory(np.array([t - 0.003]))[0]))
        info = CameraInfo()
        set_stamp(info, t)
        info.header.frame_id = 'camera_optical'
        info.width, info.height = CAM.width, CAM.height
        info.k = [CAM.fx, 0.0, CAM.cx, 0.0, CAM.fy, CAM.cy, 0.0, 0.0, 1.0]
        info_pub.publish(info)
        if keep[k]:
            view = P.render_view(scene, trajectory(np.array([t]))[0], CAM, supersample=1)
            g['img'].publish(img_msg(t, view))
        g['q'].publish(q_msg(t + 0.003, trajectory(np.array([t + 0.003]))[0]))
        time.sleep(0.01)
    lost = int(np.count_nonzero(~keep))
    assert g['peer'].wait_for(lambda: diag(g).get('missing_input_frames') == str(lost), 60), \
        f"{diag(g)} lost {lost}"
    v = diag(g)
    assert v['missing_input_frames_by_camera_info'] == str(lost)
    assert int(v['frames_received']) == int(np.count_nonzero(keep))


def test_sigterm_saves_the_panorama(mosaic):
    g = mosaic
    scene = P.procedural_scene(W, H, seed=3)
    feed(g, 500.0, 501.0, scene)
    assert g['peer'].wait_for(lambda: int(diag(g).get('frames_painted', 0)) > 3, 60)
    assert g['node'].stop(signal.SIGTERM) == 0
    png = cv2.imread(str(g['tmp'] / 'pano.png'), cv2.IMREAD_UNCHANGED)
    assert png.shape == (H, W, 4)
    alpha = png[:, :, 3]
    assert 0.01 < (alpha == 255).mean() < 0.9 and set(np.unique(alpha)) <= {0, 255}


WARM_UP_CHECK = r'''
import numpy as np
from numba.core.registry import CPUDispatcher
from orientrack_ros.core import _kernel, blending as B, panorama as P, quaternion as quat
from orientrack_ros.core import registration, ukf
from orientrack_ros.nodes.mosaic_node import warm_up

def signatures():
    return {(m.__name__, n): list(d.signatures) for m in (P, B, _kernel, registration)
            for n, d in vars(m).items() if isinstance(d, CPUDispatcher)}

nodes = [P.Mosaic(2048, 1024, 'equirectangular', b, registration='rotation')
         for b in P.BLENDS]
warm_up(nodes[0])
f = ukf.OrientationUKF()
f.warm_up()
before = signatures()
# what the nodes then do: the first frames of a turning camera, the first IMU samples
scene = P.procedural_scene(1024, 512)
cam = P.Camera.from_hfov(320, 240, 60.0)
view = P.ViewRenderer(scene, cam)
for m in nodes:
    for i in range(m.register_age + 5):
        q = quat.from_euler(np.array([0.0, 0.1, 0.02 * i]))
        m.add(view.render(q), q, cam)
    m.render()
assert nodes[P.BLENDS.index('two_band')].registered > 0   # registration did run
assert nodes[P.BLENDS.index('seam')].registered > 0
n = 300
t = np.arange(n) * 0.005
gyro = np.tile([0.01, -0.02, 0.3], (n, 1))
accel = np.tile([0.0, 0.0, 9.81], (n, 1))
f.initialise(ukf.initial_state(t[:200], gyro[:200], accel[:200], f.params))
for k in range(200, n):
    f.step(t[k] - t[k - 1], gyro[k], accel[k])
after = signatures()
print([(k, [str(s) for s in after[k] if s not in before[k]])
       for k in after if after[k] != before[k]])
'''


def test_warm_up_leaves_nothing_to_compile_for_the_first_frames():
    """A cold numba cache must not stall the first frames (seen in CI: 22 frames lost)."""
    import subprocess
    import sys
    out = subprocess.run([sys.executable, '-c', WARM_UP_CHECK], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip() == '[]', out.stdout


def test_a_slow_mosaic_sheds_repeated_views_and_keeps_the_new_ones(tmp_path):
    """Rest, a quick turn (two frames), rest, in bursts faster than the painter.

    The 8192 x 4096 canvas makes each frame take tens of ms to paint, so each burst of
    14 frames (160 x 120) arrives while one is painted: most are shed. The frames at
    rest repeat the view painted before; the two of each turn show a strip of the world
    no other frame shows. Shedding the oldest (the policy before) loses them and leaves
    holes; shedding near duplicates keeps them.
    """
    cw, ch = 8192, 4096
    node = NodeProcess('mosaic_node', [
        '--ros-args', '-p', f'width:={cw}', '-p', f'height:={ch}', '-p', "registration:='off'",
        '-p', 'publish_rate:=0.2', '-p', 'diagnostics_period:=0.2',
        '-p', 'image_reliability:=reliable', '-p', 'image_depth:=100',
        '-p', f'save_path:={tmp_path / "pano.png"}', '-p', 'hfov_deg:=60.0'],
        log_dir=str(tmp_path))
    peer = Spinner()
    try:
        diags = peer.collect(DiagnosticArray, '/diagnostics')
        pq = peer.node.create_publisher(QuaternionStamped, 'orientation',
                                        QoSProfile(depth=5000,
                                                   reliability=ReliabilityPolicy.RELIABLE))
        pi = peer.node.create_publisher(Image, 'camera/image_raw', RELIABLE)
        assert peer.wait_for_subscriber(pi, 60) and peer.wait_for_subscriber(pq), \
            node.output()
        assert peer.wait_for(lambda: diags, 60), node.output()

        def d():
            return diagnostics_values(diags, 'panorama')

        # frames 20 ms apart (stamps), each burst: 6 at rest, 40 and 80 deg further, 6 at
        # rest 120 deg further (at rest: 0.03 deg of jitter)
        rng = np.random.default_rng(5)
        bursts = [np.concatenate([120.0 * b + rng.normal(0.0, 0.03, 6),
                                  [120.0 * b + 40.0, 120.0 * b + 80.0],
                                  120.0 * (b + 1) + rng.normal(0.0, 0.03, 6)])
                  for b in range(3)]
        yaw = np.concatenate(bursts)
        tf = 600.0 + 0.02 * np.arange(yaw.size)
        ts = np.round(np.arange(tf[0] - 0.1, tf[-1] + 0.1, 0.005), 6)

        def orientation(t):
            y = np.radians(np.interp(t, tf, yaw))
            return quat.from_euler(np.stack([np.zeros_like(y), np.zeros_like(y), y], -1))
        scene = P.procedural_scene(1024, 512, seed=3)
        frames = [img_msg(t, P.render_view(scene, orientation(np.array([t]))[0], CAM,
                                           supersample=1)) for t in tf]
        qs = orientation(ts)
        sent_q = sent_f = 0
        for b in range(3):
            first, last = 14 * b, 14 * b + 13
            # the orientation first (every frame finds its own: none waits), then the
            # frames back to back
            sel = (ts <= tf[last] + 0.05) if b < 2 else np.ones(ts.size, bool)
            sel[:sent_q] = False
            for k in np.nonzero(sel)[0]:
                pq.publish(q_msg(ts[k], qs[k]))
            sent_q += int(np.count_nonzero(sel))
            assert peer.wait_for(lambda: d().get('orientations_received') == str(sent_q),
                                 20), (d(), sent_q)
            if b == 0:
                # one frame painted first: with nothing painted yet, four frames waiting
                # at once 40 deg apart (rest, turn, turn, rest) are all new views and one
                # of them must go
                pi.publish(frames[0])
                assert peer.wait_for(lambda: d().get('frames_painted') == '1', 30), d()
                first, sent_f = 1, 1
            for m in frames[first:last + 1]:
                pi.publish(m)
            sent_f += last + 1 - first
            assert peer.wait_for(lambda: (
                int(d().get('frames_painted', 0)) + int(d().get('dropped', 0)) == sent_f
                and d().get('backlog') == '0' and d().get('pending') == '0'), 30), \
                (d(), sent_f, node.output()[-3000:])
        cli = peer.node.create_client(Trigger, '/mosaic_node/save')
        assert cli.wait_for_service(20)
        fut = cli.call_async(Trigger.Request())
        assert peer.wait_for(fut.done, 30) and fut.result().success, node.output()[-3000:]
        v = d()
    finally:
        peer.close()
        node.stop()
    painted = cv2.imread(str(tmp_path / 'pano.png'), cv2.IMREAD_UNCHANGED)[:, :, 3] > 0
    # every frame's footprint on a canvas 8 times coarser
    f = 8
    painted = painted.reshape(ch // f, f, cw // f, f).mean(axis=(1, 3)) > 0.5

    def footprint(y):
        m = P.Mosaic(cw // f, ch // f, blend='overwrite', registration='off')
        m.add(np.full((CAM.height, CAM.width, 3), 200, np.uint8),
              orientation(np.array([tf[np.argmin(np.abs(yaw - y))]]))[0], CAM)
        return m.wsum > 0
    turns = [120.0 * b + o for b in range(3) for o in (40.0, 80.0)]
    foot = {y: footprint(y) for y in [120.0 * b for b in range(4)] + turns}
    for y in turns:
        others = np.any([m for z, m in foot.items() if z != y], axis=0)
        alone = foot[y] & ~others          # the strip only this frame shows
        assert np.count_nonzero(alone) > 1000
        assert np.mean(painted[alone]) > 0.95, (y, np.mean(painted[alone]), v)
    assert not np.any(painted & ~np.any(list(foot.values()), axis=0))
    # ... the shed frames were the repeats: counted as near duplicates, and they were many
    shed = int(v.get('drops.near_duplicate', 0))
    assert shed >= 10 and 'drops.painter_busy' not in v, v
    assert int(v['frames_painted']) + shed == sent_f == int(v['frames_received']), v
    assert v['dropped'] == str(shed), v
