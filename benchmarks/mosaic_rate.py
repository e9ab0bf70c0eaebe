"""Node benchmark: mosaic_node fed 640x480 frames at 30 frames/s and orientation at 200 Hz.

A driver process publishes (reliable) pre-rendered views of the procedural scene with
the matching ``orientation`` stream; ``mosaic_node`` runs with its defaults (sensor-data
QoS on images, panorama published at 1 Hz). Prints frames sent, received, painted,
dropped, the paint time percentiles and panoramas published, from the node's own
/diagnostics, and its CPU use.

Run: ``.venv/bin/python benchmarks/mosaic_rate.py --seconds 60``.
"""

import argparse
import os
import signal
import subprocess
import sys
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(120 + os.getpid() % 20))

BIN = os.path.dirname(sys.executable)

from _common import collect_diagnostics, start_driver  # noqa: E402

DRIVER = r'''
import sys, time, numpy as np, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from geometry_msgs.msg import QuaternionStamped
from sensor_msgs.msg import Image
from orientrack_ros.core import panorama as P, quaternion as quat
fps, seconds, w, h = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
PERIOD, QRATE = 20.0, 200.0
def traj(t):
    t = np.asarray(t, float)
    return quat.from_euler(np.stack([0.05 * np.sin(2 * np.pi * t / 5), 0.25 * np.sin(
        2 * np.pi * t / 10), 2 * np.pi * t / PERIOD], -1))
r = P.ViewRenderer(P.procedural_scene(seed=0), P.Camera.from_hfov(w, h, 60.0))
frames = [r.render(q).tobytes() for q in traj(np.arange(int(PERIOD * fps)) / fps)]
rclpy.init()
node = rclpy.create_node('mosaic_driver')
rel = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
pq = node.create_publisher(QuaternionStamped, 'orientation',
                           QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
pc = node.create_publisher(Image, 'camera/image_raw', rel)
end = time.time() + 30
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
        q = traj(tq)
        qm.quaternion.x, qm.quaternion.y, qm.quaternion.z, qm.quaternion.w = q.tolist()
        pq.publish(qm)
        nq += 1
    else:
        s = t0w + tf
        img.header.stamp.sec = int(s); img.header.stamp.nanosec = int((s - int(s)) * 1e9)
        img.data = frames[nf % len(frames)]
        pc.publish(img)
        nf += 1
print(f'sent {nf} frames and {nq} orientations in {time.perf_counter() - t0:.1f} s', flush=True)
time.sleep(2.0)
'''


def main():
    """Run the benchmark and print its figures."""
    import psutil
    import rclpy
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=60.0)
    ap.add_argument('--fps', type=float, default=30.0)
    ap.add_argument('--width', type=int, default=640)
    ap.add_argument('--height', type=int, default=480)
    ap.add_argument('--reliable', action='store_true',
                    help='mosaic_node with image_reliability:=reliable, image_depth:=10')
    a = ap.parse_args()
    extra = (['--ros-args', '-p', 'image_reliability:=reliable', '-p', 'image_depth:=10']
             if a.reliable else [])
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    log = open(os.path.join(os.environ.get('TMPDIR', '/tmp'), 'mosaic_rate_node.log'), 'w')
    mosaic = subprocess.Popen([os.path.join(BIN, 'mosaic_node'), *extra], env=env,
                              start_new_session=True, stdout=log, stderr=subprocess.STDOUT)
    driver = start_driver(DRIVER, (a.fps, a.seconds, a.width, a.height), env)
    rclpy.init()
    node = rclpy.create_node('mosaic_monitor')
    diags = collect_diagnostics(node)
    proc = psutil.Process(mosaic.pid)
    proc.cpu_percent(None)
    cpu = []
    last = time.monotonic()
    while driver.poll() is None:
        rclpy.spin_once(node, timeout_sec=0.2)
        if time.monotonic() - last > 2.0:
            last = time.monotonic()
            cpu.append(proc.cpu_percent(None))
    sent = driver.stdout.read().strip()
    end = time.monotonic() + 2.5
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
    os.killpg(mosaic.pid, signal.SIGINT)
    code = mosaic.wait(20)
    m = next((v for k, v in diags.items() if 'panorama' in k), {})
    drops = {k[6:]: v for k, v in m.items() if k.startswith('drops.')}
    print(f'{sent}; mosaic_node exit code {code}; {os.cpu_count()} cores')
    print(f'| frames {a.width}x{a.height} @ {a.fps:g}/s | received | painted | dropped | '
          f'lost before the node | paint p50 / p99 ms | panoramas published | CPU mean |')
    print('|---|---|---|---|---|---|---|---|')
    print(f'| {int(a.seconds * a.fps)} sent | {m.get("frames_received")} | '
          f'{m.get("frames_painted")} | {m.get("dropped")} {drops or ""} | '
          f'{m.get("missing_input_frames")} | {m.get("paint_ms_p50")} / '
          f'{m.get("paint_ms_p99")} | {m.get("panoramas_published")} | '
          f'{sum(cpu) / max(1, len(cpu)):.0f} % |')
    print(f'image callback p50/p99 {m.get("image_callback_ms_p50_p99")} ms, orientation '
          f'callback {m.get("orientation_callback_ms_p50_p99")} ms')
    node.destroy_node()
    rclpy.shutdown()


if __name__ == '__main__':
    main()
