"""Node benchmark: ukf_node fed at 1000 Hz from a publisher in another process.

Starts ``ukf_node`` and a publisher process, both on localhost discovery in a domain of
their own, for ``--seconds`` (default 60). Prints messages sent, received back on
``imu/data``, drops, and the node's own receive-to-publish latency percentiles (from its
``/diagnostics``), plus the end-to-end latency seen by this subscriber.

Run: ``.venv/bin/python benchmarks/node_rate.py --seconds 60``.
"""

import argparse
import os
import signal
import subprocess
import sys
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 50))

import numpy as np  # noqa: E402
from _common import collect_diagnostics  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
BIN = os.path.dirname(sys.executable)

PUBLISHER = r'''
import sys, time, numpy as np, rclpy
from sensor_msgs.msg import Imu
from orientrack_ros.io.synth import SynthConfig, imu_samples
rate, seconds = float(sys.argv[1]), float(sys.argv[2])
d = imu_samples(SynthConfig(duration=min(seconds + 2, 3600), imu_rate=rate, seed=0))
rclpy.init()
node = rclpy.create_node('rate_publisher')
pub = node.create_publisher(Imu, 'imu/data_raw', 10)
end = time.time() + 20
while pub.get_subscription_count() < 1 and time.time() < end:
    time.sleep(0.05)
time.sleep(1.0)
n = int(rate * seconds)
t0 = time.perf_counter()
msg = Imu()
msg.header.frame_id = 'imu_link'
for k in range(n):
    target = t0 + k / rate
    while True:
        now = time.perf_counter()
        if now >= target:
            break
        if target - now > 0.0005:
            time.sleep(target - now - 0.0003)
    ts = time.time()
    msg.header.stamp.sec = int(ts)
    msg.header.stamp.nanosec = int((ts - int(ts)) * 1e9)
    g, a = d['gyro'][k], d['accel'][k]
    msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = g.tolist()
    msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = a.tolist()
    pub.publish(msg)
print(f'sent {n} in {time.perf_counter() - t0:.2f} s', flush=True)
time.sleep(1.0)
node.destroy_node()
rclpy.shutdown()
'''


def main():
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser()
    ap.add_argument('--seconds', type=float, default=60.0)
    ap.add_argument('--rate', type=float, default=1000.0)
    ap.add_argument('--reliable', action='store_true',
                    help='run ukf_node with input_reliability:=reliable, input_depth:=100')
    args = ap.parse_args()
    import rclpy
    from sensor_msgs.msg import Imu
    extra = (['--ros-args', '-p', 'input_reliability:=reliable', '-p', 'input_depth:=100']
             if args.reliable else [])
    node_p = subprocess.Popen([os.path.join(BIN, 'ukf_node'), *extra], start_new_session=True,
                              stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    rclpy.init()
    node = rclpy.create_node('rate_listener')
    lat = []

    def on_imu(m):
        lat.append(time.time() - (m.header.stamp.sec + m.header.stamp.nanosec * 1e-9))
    node.create_subscription(Imu, 'imu/data', on_imu, 100)
    diags = collect_diagnostics(node)
    end = time.time() + 20
    while not diags and time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
    pub_p = subprocess.Popen([sys.executable, '-c', PUBLISHER, str(args.rate),
                              str(args.seconds)], stdout=subprocess.PIPE, text=True)
    while pub_p.poll() is None:
        rclpy.spin_once(node, timeout_sec=0.05)
    end = time.time() + 3
    while time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    sent = pub_p.stdout.read().strip()
    vals = next((v for name, v in diags.items() if 'orientation filter' in name), {})
    os.killpg(node_p.pid, signal.SIGINT)
    node_p.wait(10)
    n_sent = int(args.rate * args.seconds)
    lat_ms = np.array(lat) * 1e3
    print(f'publisher: {sent}')
    print(f'ukf_node: received {vals.get("received")} of {n_sent}, published '
          f'{vals.get("published")} (the first second of samples initialises, unpublished), '
          f'dropped {vals.get("dropped")}, missing upstream '
          f'{vals.get("missing_input_samples")} (inferred from stamp gaps)')
    print(f'listener got {len(lat)} of the {vals.get("published")} published on imu/data')
    print(f'node receive->publish latency ms: p50 {vals.get("latency_p50_ms")}, '
          f'p99 {vals.get("latency_p99_ms")}, max {vals.get("latency_max_ms")}')
    if lat:
        print(f'end-to-end (publisher stamp -> listener) ms: p50 {np.percentile(lat_ms, 50):.3f}, '
              f'p99 {np.percentile(lat_ms, 99):.3f}')
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
