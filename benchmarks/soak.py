"""Soak benchmark: 1000 Hz IMU + 30 frames/s of 640x480 through ukf_node and mosaic_node.

A driver process publishes (reliable, like a camera/IMU driver) a periodic hand-held
sweep: IMU at ``--imu-rate`` and pre-rendered 640x480 frames at ``--fps`` whose stamps
match the IMU clock. ``ukf_node`` and ``mosaic_node`` run with their default parameters
(sensor-data QoS in). Every ``--sample`` seconds this script records each node's resident
memory and CPU; at the end it prints drops, latency percentiles (the nodes' own
/diagnostics), memory growth after warm-up and CPU per node.

Run: ``.venv/bin/python benchmarks/soak.py --minutes 10``.
"""

import argparse
import os
import signal
import subprocess
import sys
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(200 + os.getpid() % 30))

import numpy as np  # noqa: E402

BIN = os.path.dirname(sys.executable)

from _common import collect_diagnostics, start_driver  # noqa: E402

DRIVER = r'''
import sys, time, numpy as np, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu, Image
from orientrack_ros.core import panorama as P, quaternion as quat
imu_rate, fps, seconds = float(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
PERIOD = 20.0
def traj(t):
    t = np.asarray(t, float)
    return quat.from_euler(np.stack([0.05 * np.sin(2 * np.pi * t / 5), 0.25 * np.sin(
        2 * np.pi * t / 10), 2 * np.pi * t / PERIOD], -1))
scene = P.procedural_scene(seed=0)
cam = P.Camera.from_hfov(640, 480, 60.0)
r = P.ViewRenderer(scene, cam)
n_frames = int(PERIOD * fps)
frames = [r.render(q).tobytes() for q in traj(np.arange(n_frames) / fps)]
h = 1e-4
ti = np.arange(int(PERIOD * imu_rate)) / imu_rate
w = quat.to_rotvec(quat.multiply(quat.conjugate(traj(ti - h)), traj(ti + h))) / (2 * h)
acc = quat.rotate_inverse(traj(ti), np.array([0.0, 0.0, 9.80665]))
rng = np.random.default_rng(0)
w = w + rng.normal(0, 0.003, w.shape) + np.array([0.01, -0.008, 0.012])
acc = acc + rng.normal(0, 0.03, acc.shape)
rclpy.init()
node = rclpy.create_node('soak_driver')
rel = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
pi = node.create_publisher(Imu, 'imu/data_raw', rel)
pc = node.create_publisher(Image, 'camera/image_raw', rel)
end = time.time() + 30
while (pi.get_subscription_count() < 1 or pc.get_subscription_count() < 1) and time.time() < end:
    time.sleep(0.05)
time.sleep(1.0)
t0w = time.time()
t0 = time.perf_counter()
im = Imu(); im.header.frame_id = 'imu_link'
img = Image(); img.header.frame_id = 'camera_optical'; img.height, img.width = 480, 640
img.encoding = 'rgb8'; img.step = 640 * 3
ni = nf = 0
total_i = int(seconds * imu_rate)
print('driver ready', flush=True)
while ni < total_i:
    ti_next = ni / imu_rate
    tf_next = nf / fps
    nxt = min(ti_next, tf_next)
    while True:
        now = time.perf_counter() - t0
        if now >= nxt:
            break
        if nxt - now > 0.0005:
            time.sleep(nxt - now - 0.0003)
    if tf_next <= ti_next:
        s = t0w + tf_next
        img.header.stamp.sec = int(s); img.header.stamp.nanosec = int((s - int(s)) * 1e9)
        img.data = frames[nf % n_frames]
        pc.publish(img)
        nf += 1
    else:
        s = t0w + ti_next
        im.header.stamp.sec = int(s); im.header.stamp.nanosec = int((s - int(s)) * 1e9)
        k = ni % len(ti)
        im.angular_velocity.x, im.angular_velocity.y, im.angular_velocity.z = w[k].tolist()
        la = im.linear_acceleration
        la.x, la.y, la.z = acc[k].tolist()
        pi.publish(im)
        ni += 1
print(f'sent {ni} imu, {nf} frames in {time.perf_counter() - t0:.1f} s', flush=True)
time.sleep(3.0)
node.destroy_node()
rclpy.shutdown()
'''


def main():
    """Run the soak and print its figures."""
    import psutil
    import rclpy
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--minutes', type=float, default=10.0)
    ap.add_argument('--imu-rate', type=float, default=1000.0)
    ap.add_argument('--fps', type=float, default=30.0)
    ap.add_argument('--sample', type=float, default=5.0, help='memory/CPU sample period, s')
    ap.add_argument('--warm-up', type=float, default=60.0, help='s excluded from growth')
    a = ap.parse_args()
    seconds = a.minutes * 60.0
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    procs = {n: subprocess.Popen([os.path.join(BIN, n), '--ros-args', '-p',
                                  'diagnostics_period:=1.0'], env=env, start_new_session=True,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
             for n in ('ukf_node', 'mosaic_node')}
    time.sleep(12.0)   # kernel compile / load
    driver = start_driver(DRIVER, (a.imu_rate, a.fps, seconds), env)
    rclpy.init()
    node = rclpy.create_node('soak_monitor')
    diags = collect_diagnostics(node)
    ps = {n: psutil.Process(p.pid) for n, p in procs.items()}
    for p in ps.values():
        p.cpu_percent(None)
    samples = {n: [] for n in procs}
    t_start = time.monotonic()
    next_sample = t_start
    while driver.poll() is None:
        rclpy.spin_once(node, timeout_sec=0.2)
        now = time.monotonic()
        if now >= next_sample:
            next_sample += a.sample
            for n, p in ps.items():
                samples[n].append((now - t_start, p.memory_info().rss / 2 ** 20,
                                   p.cpu_percent(None)))
    print(driver.stdout.read().strip())
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
    for p in procs.values():
        os.killpg(p.pid, signal.SIGINT)
    codes = {n: p.wait(20) for n, p in procs.items()}
    u = next((v for k, v in diags.items() if 'orientation filter' in k), {})
    m = next((v for k, v in diags.items() if 'panorama' in k), {})
    sent_i = int(seconds * a.imu_rate)
    print(f'\n{a.minutes:g} min soak: IMU {a.imu_rate:g} Hz + {a.fps:g} frames/s 640x480, '
          f'{os.cpu_count()} cores; exit codes {codes}\n')
    print('| node | received | dropped (by reason) | inferred lost upstream | latency p50 / p99 '
          '/ max | RSS after warm-up -> end (growth) | CPU mean |')
    print('|---|---|---|---|---|---|---|')
    for n, vals in (('ukf_node', u), ('mosaic_node', m)):
        s = np.array(samples[n])
        after = s[s[:, 0] >= a.warm_up] if np.any(s[:, 0] >= a.warm_up) else s
        rss0, rss1 = after[0, 1], after[-1, 1]
        drops = {k[6:]: v for k, v in vals.items() if k.startswith('drops.')}
        if n == 'ukf_node':
            rec = f'{vals.get("received")} of {sent_i}'
            lat = (f'{vals.get("latency_p50_ms")} / {vals.get("latency_p99_ms")} / '
                   f'{vals.get("latency_max_ms")} ms (receive -> publish)')
            lost = vals.get('missing_input_samples')
        else:
            rec = f'{vals.get("frames_received")} frames, {vals.get("frames_painted")} painted'
            lat = (f'{vals.get("paint_ms_p50")} / {vals.get("paint_ms_p99")} / '
                   f'{vals.get("paint_ms_max")} ms (paint)')
            lost = vals.get('missing_input_frames')
        print(f'| {n} | {rec} | {vals.get("dropped")} {drops or ""} | {lost} | {lat} | '
              f'{rss0:.1f} -> {rss1:.1f} MB ({rss1 - rss0:+.1f}) | '
              f'{np.mean(s[1:, 2]):.0f} % |')
    print(f'\npanoramas published: {m.get("panoramas_published")}, heading correction '
          f'{m.get("heading_correction_deg")} deg, coverage {m.get("coverage")}')
    node.destroy_node()
    rclpy.shutdown()


if __name__ == '__main__':
    main()
