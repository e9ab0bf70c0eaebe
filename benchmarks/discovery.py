"""How long a subscriber that starts after ukf_node takes to match its publisher.

The usual first minute: ``ros2 run orientrack_ros ukf_node``, then ``ros2 topic echo
/imu/data`` in another terminal. A new Fast DDS participant ignores the existing one's
immediate answer to its first announcement and learns of it from the existing one's
next periodic announcement: every 3 s by default, every 0.5 s with the profile the
nodes load (``orientrack_ros/data/fastdds_discovery.xml``). This runs ukf_node with and
without it (``ORIENTRACK_FASTDDS_PROFILE=0``) and starts a plain rclpy subscriber (no
profile of ours, as ``ros2 topic echo``) at random moments after it.

    .venv/bin/python benchmarks/discovery.py [--runs N]
"""

import argparse
import os
import random
import subprocess
import sys
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'   # network rule
os.environ.setdefault('ROS_DOMAIN_ID', '58')

from orientrack_ros.demo import Proc, executable  # noqa: E402

SUBSCRIBER = '''
import time
import rclpy
from sensor_msgs.msg import Imu
rclpy.init()
n = rclpy.create_node('late_subscriber')
s = n.create_subscription(Imu, 'imu/data', lambda m: None, 10)
t = time.monotonic()
while s.get_publisher_count() == 0 and time.monotonic() - t < 15.0:
    rclpy.spin_once(n, timeout_sec=0.01)
print(f'{time.monotonic() - t:.3f}' if s.get_publisher_count() else 'none')
'''


def late_subscriber(env):
    """Seconds from the subscription's creation to its match (a fresh process)."""
    r = subprocess.run([sys.executable, '-c', SUBSCRIBER], env=env, capture_output=True,
                       text=True, timeout=60)
    return r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.stderr[-200:]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--runs', type=int, default=10)
    ap.add_argument('--seed', type=int, default=0)
    a = ap.parse_args()
    rng = random.Random(a.seed)
    clean = {k: v for k, v in os.environ.items()
             if k not in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')}
    print(f'ROS_DOMAIN_ID {os.environ["ROS_DOMAIN_ID"]}, {a.runs} late subscribers per row, '
          f'each started 1-7 s (uniform) after the previous one matched')
    print('\n| ukf_node | match time p50 / max, s | every time, s |\n|---|---|---|')
    for label, flag in (('Fast DDS defaults (`ORIENTRACK_FASTDDS_PROFILE=0`)', '0'),
                        ('with the shipped profile (default)', '1')):
        env = dict(clean, ORIENTRACK_FASTDDS_PROFILE=flag)
        node = Proc('ukf_node', [], env=env, argv=[executable('ukf_node')])
        try:
            if not node.wait_for_output('subscribed', 120):
                raise SystemExit('ukf_node did not start:\n' + node.output())
            times = []
            for _ in range(a.runs):
                time.sleep(rng.uniform(1.0, 7.0))
                times.append(late_subscriber(clean))
        finally:
            node.stop()
        num = sorted(float(x) for x in times if x.replace('.', '', 1).isdigit())
        p50 = num[len(num) // 2] if num else float('nan')
        mx = num[-1] if num else float('nan')
        print(f'| {label} | {p50:.2f} / {mx:.2f} | {" ".join(times)} |', flush=True)


if __name__ == '__main__':
    main()
