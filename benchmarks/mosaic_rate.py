"""Node benchmark: mosaic_node fed camera frames (default 640x480 at 30/s) + orientation at 200 Hz.

A driver process publishes (reliable) pre-rendered views of the procedural scene with
the matching ``orientation`` stream; ``mosaic_node`` runs with its defaults (sensor-data
QoS on images, panorama published at 1 Hz). Prints frames sent, received, painted,
dropped, the paint time percentiles and panoramas published, from the node's own
/diagnostics, and its CPU use.

Capacity on a slow machine: ``--cpu-quota 0.2`` runs the node in a cgroup (v1, needs
root, removed whatever happens) limited to 20 % of one core; ``--sizes 320x240,640x480``
runs one size after the other and prints a table per size: frames offered / received /
painted, dropped by reason, paint p50 / p99, the capacity (frames/s painted over the
feed when more than 5 % of the frames offered were not painted; else ``>= fps``) and the
panorama's coverage against the coverage of every offered frame (painted locally: the
holes shedding left).
``--policies near_duplicate,oldest`` runs each ``shed_policy`` (the node parameter) for
comparison; ``--motion rest_turn`` moves the camera in quick 120 deg turns
(``--turn-seconds``, default 0.5) between 2 s rests (``pan``, the default: a steady turn
of 18 deg/s with a tilt wave); ``--out DIR`` keeps each run's panorama (PNG, alpha =
coverage).

Run: ``.venv/bin/python benchmarks/mosaic_rate.py --seconds 60``;
``--fps 20 --seconds 30 --sizes 320x240,640x480 --cpu-quota 0.2 --motion rest_turn
--policies near_duplicate,oldest --out out/mosaic_rate``.
"""

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(120 + os.getpid() % 20))

BIN = os.path.dirname(sys.executable)

import numpy as np  # noqa: E402
from _common import CpuQuota, collect_diagnostics, start_driver  # noqa: E402

# the camera's motion, shared by the driver and the reference coverage below
TRAJECTORY = r'''
import numpy as np
from orientrack_ros.core import quaternion as quat
def period(motion, turn):
    return 20.0 if motion == 'pan' else 3 * (2.0 + turn)
def traj(t, motion, turn=0.5):
    t = np.asarray(t, float)
    if motion == 'pan':
        return quat.from_euler(np.stack([0.05 * np.sin(2 * np.pi * t / 5), 0.25 * np.sin(
            2 * np.pi * t / 10), 2 * np.pi * t / period('pan', turn)], -1))
    # rest 2 s, turn 120 deg in `turn` s (smooth start and stop), rest, ...
    c = 2.0 + turn
    k, s = np.floor(t / c), np.clip((np.mod(t, c) - 2.0) / turn, 0.0, 1.0)
    yaw = np.radians(120.0) * (k + s * s * (3 - 2 * s))
    return quat.from_euler(np.stack([np.zeros_like(t), np.zeros_like(t), yaw], -1))
'''

DRIVER = TRAJECTORY + r'''
import sys, time, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from geometry_msgs.msg import QuaternionStamped
from sensor_msgs.msg import CameraInfo, Image
from orientrack_ros.core import panorama as P
fps, seconds, w, h = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
motion, turn, with_info = sys.argv[5], float(sys.argv[6]), sys.argv[7] == '1'

QRATE = 200.0
r = P.ViewRenderer(P.procedural_scene(seed=0), P.Camera.from_hfov(w, h, 60.0))
frames = [r.render(q).tobytes() for q in traj(
    np.arange(int(round(period(motion, turn) * fps))) / fps, motion, turn)]
rclpy.init()
node = rclpy.create_node('mosaic_driver')
rel = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
pq = node.create_publisher(QuaternionStamped, 'orientation',
                           QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
pc = node.create_publisher(Image, 'camera/image_raw', rel)
# a camera driver's camera_info beside every image, same stamp (image_transport's
# convention): the node counts frames lost before it against these stamps
pi = node.create_publisher(CameraInfo, 'camera/camera_info', rel) if with_info else None
info = CameraInfo(); info.header.frame_id = 'camera_optical'; info.width, info.height = w, h
cam = P.Camera.from_hfov(w, h, 60.0)
info.distortion_model = 'plumb_bob'; info.d = [0.0] * 5
info.k = [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0]
info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
info.p = [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
end = time.time() + 300     # a node limited to a fraction of a core starts slowly
while (pq.get_subscription_count() < 1 or pc.get_subscription_count() < 1) and time.time() < end:
    time.sleep(0.05)
time.sleep(1.0)
t0w, t0 = time.time(), time.perf_counter()
qm = QuaternionStamped(); qm.header.frame_id = 'odom'
img = Image(); img.header.frame_id = 'camera_optical'; img.height, img.width = h, w
img.encoding = 'rgb8'; img.step = w * 3
nq = nf = 0
print('driver ready', flush=True)
while nf < int(seconds * fps):
    tq, tf = nq / QRATE, nf / fps
    nxt = min(tq, tf)
    while time.perf_counter() - t0 < nxt:
        time.sleep(max(0.0, nxt - (time.perf_counter() - t0) - 0.0003))
    if tq <= tf:
        s = t0w + tq
        qm.header.stamp.sec = int(s); qm.header.stamp.nanosec = int((s - int(s)) * 1e9)
        q = traj(tq, motion, turn)
        qm.quaternion.x, qm.quaternion.y, qm.quaternion.z, qm.quaternion.w = q.tolist()
        pq.publish(qm)
        nq += 1
    else:
        s = t0w + tf
        img.header.stamp.sec = int(s); img.header.stamp.nanosec = int((s - int(s)) * 1e9)
        img.data = frames[nf % len(frames)]
        pc.publish(img)
        if pi is not None:
            info.header.stamp = img.header.stamp
            pi.publish(info)
        nf += 1
print(f'sent {nf} frames and {nq} orientations in {time.perf_counter() - t0:.1f} s', flush=True)
time.sleep(2.0)
'''

CANVAS = (2048, 1024)   # mosaic_node's default canvas


def reference_coverage(w, h, fps, seconds, motion, turn):
    """(H, W) bool: the canvas pixels some offered frame shows (every frame painted)."""
    from orientrack_ros.core import panorama as P
    scope = {}
    exec(TRAJECTORY, scope)
    # the footprint depends on the field of view only: a small camera of the same shape
    s = max(1, min(w, h) // 48)
    cam = P.Camera.from_hfov(w // s, h // s, 60.0)
    m = P.Mosaic(*CANVAS, blend='overwrite', registration='off')
    white = np.full((cam.height, cam.width, 3), 200, np.uint8)
    for q in scope['traj'](np.arange(int(seconds * fps)) / fps, motion, turn):
        m.add(white, q, cam)
    return m.wsum > 0


def run(a, w, h, policy, quota, out_png):
    """One run of mosaic_node; return its figures (a dict)."""
    import psutil
    import rclpy
    extra = ['--ros-args', '-p', f'shed_policy:={policy}', '-p', 'save_on_shutdown:=true',
             '-p', f'save_path:={out_png}', '-p', 'diagnostics_period:=0.5']
    if a.reliable:
        extra += ['-p', 'image_reliability:=reliable', '-p', 'image_depth:=10']
    argv = [os.path.join(BIN, 'mosaic_node'), *extra]
    if quota is not None:
        argv = quota.command(argv)
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    log = open(os.path.join(os.environ.get('TMPDIR', '/tmp'), 'mosaic_rate_node.log'), 'w')
    mosaic = subprocess.Popen(argv, env=env, start_new_session=True, stdout=log,
                              stderr=subprocess.STDOUT)
    driver = None
    rclpy.init()
    node = rclpy.create_node('mosaic_monitor')
    try:
        driver = start_driver(DRIVER, (a.fps, a.seconds, w, h, a.motion, a.turn_seconds,
                                       0 if a.no_camera_info else 1), env)
        diags = collect_diagnostics(node)
        proc = psutil.Process(mosaic.pid)
        proc.cpu_percent(None)
        cpu = []
        last = time.monotonic()
        throttled0 = quota.throttled() if quota is not None else (0, 0.0)
        while driver.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.2)
            if time.monotonic() - last > 2.0:
                last = time.monotonic()
                cpu.append(proc.cpu_percent(None))
        # frames painted while frames were offered (the driver sleeps 2 s after sending)
        fed = dict(next((v for k, v in diags.items() if 'panorama' in k), {}))
        sent = driver.stdout.read().strip()
        end = time.monotonic() + 2.5
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.1)
        throttled = quota.throttled() if quota is not None else (0, 0.0)
    finally:
        os.killpg(mosaic.pid, signal.SIGINT)
        try:
            code = mosaic.wait(120)
        except subprocess.TimeoutExpired:
            os.killpg(mosaic.pid, signal.SIGKILL)
            code = mosaic.wait(10)
        if driver is not None and driver.poll() is None:
            driver.kill()
            driver.wait(5)
        node.destroy_node()
        rclpy.shutdown()
    m = next((v for k, v in diags.items() if 'panorama' in k), {})
    return {'sent': sent, 'code': code, 'm': m, 'fed': fed,
            'cpu': sum(cpu) / max(1, len(cpu)),
            'throttled': (throttled[0] - throttled0[0], throttled[1] - throttled0[1])}


def coverage_of(png):
    """(H, W) bool alpha of a saved panorama, or None."""
    import cv2
    img = cv2.imread(png, cv2.IMREAD_UNCHANGED) if os.path.isfile(png) else None
    return None if img is None else img[:, :, 3] > 0


def main():
    """Run the benchmark and print its figures."""
    import cv2
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=60.0)
    ap.add_argument('--fps', type=float, default=30.0)
    ap.add_argument('--sizes', default='640x480', help='frame sizes WxH, comma-separated')
    ap.add_argument('--reliable', action='store_true',
                    help='mosaic_node with image_reliability:=reliable, image_depth:=10')
    ap.add_argument('--cpu-quota', type=float, default=None,
                    help='run the node limited to this fraction of one core (cgroup v1, root)')
    ap.add_argument('--cpu-period-ms', type=float, default=10.0,
                    help='cgroup CFS period (the node runs quota x period of every period)')
    ap.add_argument('--policies', default='near_duplicate',
                    help='shed_policy values to run, comma-separated (near_duplicate, oldest)')
    ap.add_argument('--no-camera-info', action='store_true',
                    help='the driver publishes no camera/camera_info (frames lost before the '
                    'node are then inferred from the image stamps alone)')
    ap.add_argument('--motion', choices=('pan', 'rest_turn'), default='pan')
    ap.add_argument('--turn-seconds', type=float, default=0.5,
                    help='rest_turn: each 120 deg turn takes this long (2 s rests)')
    ap.add_argument('--out', metavar='DIR', help='keep the panoramas (PNG) here')
    a = ap.parse_args()
    sizes = [tuple(int(v) for v in s.split('x')) for s in a.sizes.split(',')]
    policies = a.policies.split(',')
    out = a.out or tempfile.mkdtemp(prefix='mosaic_rate_')
    os.makedirs(out, exist_ok=True)
    quota_s = f'{a.cpu_quota:g} of a core' if a.cpu_quota is not None else 'unthrottled'
    motion_s = a.motion + (f' ({a.turn_seconds:g} s turns)' if a.motion == 'rest_turn' else '')
    print(f'mosaic_node {quota_s}; {motion_s} motion; {a.fps:g} frames/s for {a.seconds:g} s; '
          f'{os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f} at the start')
    for w, h in sizes:
        ref = reference_coverage(w, h, a.fps, a.seconds, a.motion, a.turn_seconds)
        # pixels well inside what the frames show (registration may move the node's
        # frames a pixel or two): a hole there is a frame that was not painted
        inner = cv2.erode(ref.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        rows = []
        for policy in policies:
            motion = a.motion + (f'{a.turn_seconds:g}' if a.motion == 'rest_turn' else '')
            png = os.path.join(out, f'{w}x{h}_{motion}_{policy}_'
                               f'{"q" + format(a.cpu_quota, "g") if a.cpu_quota else "free"}.png')
            if os.path.exists(png):
                os.remove(png)
            if a.cpu_quota is None:
                r = run(a, w, h, policy, None, png)
            else:
                with CpuQuota(a.cpu_quota, a.cpu_period_ms) as quota:
                    r = run(a, w, h, policy, quota, png)
            r['policy'], r['png'], r['load'] = policy, png, os.getloadavg()[0]
            cov = coverage_of(png)
            r['cov'] = None if cov is None else cov.mean()
            r['holes'] = None if cov is None else np.count_nonzero(inner & ~cov) / max(
                1, np.count_nonzero(inner))
            rows.append(r)
            print(f'  {w}x{h} {policy}: {r["sent"]}; exit code {r["code"]}; panorama {png}',
                  flush=True)
        offered = int(a.seconds * a.fps)
        print(f'\n{w}x{h}, {quota_s}, {motion_s}, {a.fps:g} frames/s offered for '
              f'{a.seconds:g} s (coverage of every offered frame {ref.mean() * 100:.1f} %)')
        print('| shed_policy | offered | received | painted | dropped by reason | '
              'paint p50 / p99 ms | capacity frames/s | coverage | holes | CPU | load |')
        print('|---|---|---|---|---|---|---|---|---|---|---|')
        for r in rows:
            m, fed = r['m'], r['fed']
            drops = {k[6:]: v for k, v in m.items() if k.startswith('drops.')}
            # more than 5 % of the offered frames not painted (shed by the node, or lost
            # before it: its executor too slow to take them) is more than it can paint; a
            # few frames shed in a burst (the machine busy elsewhere) is keeping up
            painted = int(fed.get('frames_painted', 0))
            cap = (f'{painted / a.seconds:.1f}' if painted < 0.95 * offered
                   else f'>= {a.fps:g}')
            cov = '-' if r['cov'] is None else f'{r["cov"] * 100:.1f} %'
            holes = '-' if r['holes'] is None else f'{r["holes"] * 100:.2f} %'
            reasons = ', '.join(f'{k} {v}' for k, v in drops.items()) or '0'
            print(f'| {r["policy"]} | {offered} | {m.get("frames_received")} | '
                  f'{m.get("frames_painted")} | {reasons} | {m.get("paint_ms_p50")} / '
                  f'{m.get("paint_ms_p99")} | {cap} | {cov} | {holes} | {r["cpu"]:.0f} % | '
                  f'{r["load"]:.2f} |')
        for r in rows:
            m = r['m']
            extra = ''
            if a.cpu_quota is not None:
                extra = (f'; cgroup throttled {r["throttled"][0]} times, '
                         f'{r["throttled"][1]:.1f} s')
            print(f'{r["policy"]}: lost before the node {m.get("missing_input_frames")}, '
                  f'panoramas published {m.get("panoramas_published")}, image callback '
                  f'p50/p99 {m.get("image_callback_ms_p50_p99")} ms{extra}')
        print()


if __name__ == '__main__':
    main()
