"""Cold start: how soon a fresh install of ukf_node publishes, against the alternatives.

Issue target: with an empty numba cache, the first ``imu/data`` within 3 s of the node's
start and of its first input (the first ``init_duration`` = 1 s of input initialises
the filter by design). Measured, each with a fresh empty ``NUMBA_CACHE_DIR``:

1. ``ukf_node`` as installed (numpy reference at once, kernel compiled in a subprocess,
   handed over): a driver starts publishing at ``--rate`` as soon as the node's
   subscription is matched; times from the node's start and from the first input to the
   first ``imu/data``, and when the compiled kernel took over (from the node's log).
2. Compiling in the node's process before subscribing (what ukf_node did before):
   ``warm_up_kernels()`` with an empty cache, and with the cache it filled.
3. ``--aot``: ahead-of-time compilation with ``numba.pycc`` (build time, import time
   of the built module, time of its first call, per-step time).

Run: ``.venv/bin/python benchmarks/cold_start.py [--rate 1000] [--aot]``.
"""

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(120 + os.getpid() % 30))

BIN = os.path.dirname(sys.executable)

AOT_BUILD = r'''
import sys, time
from numba.pycc import CC
from orientrack_ros.core import _kernel as K
cc = CC('ukf_aot')
cc.output_dir = sys.argv[1]
cc.export('ukf_step', 'i8(f8[::1], f8[::1], f8[:,::1], f8[::1], f8[::1], f8, f8[::1], '
          'f8[::1], b1)')(K.ukf_step.py_func)
cc.compile()
'''

AOT_USE = r'''
import sys, time
t0 = time.perf_counter()
sys.path.insert(0, sys.argv[1])
import numpy as np
import ukf_aot
t1 = time.perf_counter()
q = np.array([0, 0, 0, 1.0]); b = np.zeros(3); P = np.eye(6) * 1e-3
g = np.zeros(3); a = np.array([0, 0, 9.81]); prm = np.zeros(20); aux = np.zeros(80)
from orientrack_ros.core.ukf import UKFParams
prm = UKFParams().as_vector()
ukf_aot.ukf_step(q, b, P, g, a, 0.001, prm, aux, True)
t2 = time.perf_counter()
for _ in range(2000):
    ukf_aot.ukf_step(q, b, P, g, a, 0.001, prm, aux, True)
t3 = time.perf_counter()
print(f'{t1 - t0:.4f} {t2 - t1:.4f} {(t3 - t2) / 2000 * 1e6:.1f}')
'''


def timed_run(code, env, *args):
    """Seconds a ``python -c code`` took, and its output."""
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, '-c', code, *args], env=env, capture_output=True,
                         text=True, check=True).stdout
    return time.perf_counter() - t0, out


def node_first_output(rate, seconds, env):
    """Start ukf_node, feed it from the moment it subscribes; return the timings."""
    import rclpy
    from sensor_msgs.msg import Imu
    from orientrack_ros.io.synth import SynthConfig, imu_samples
    d = imu_samples(SynthConfig(duration=seconds, imu_rate=rate, seed=0))
    log = tempfile.NamedTemporaryFile('w+', suffix='.log', delete=False)
    rclpy.init()
    node = rclpy.create_node('cold_start_driver')
    got = []
    node.create_subscription(Imu, 'imu/data', lambda m: got.append(time.perf_counter()), 100)
    pub = node.create_publisher(Imu, 'imu/data_raw', 100)
    t_start = time.perf_counter()
    proc = subprocess.Popen([os.path.join(BIN, 'ukf_node')], env=env, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    try:
        while pub.get_subscription_count() < 1 and time.perf_counter() - t_start < 120:
            rclpy.spin_once(node, timeout_sec=0.002)
        t_sub = time.perf_counter()
        msg = Imu()
        msg.header.frame_id = 'imu_link'
        t0w = float(int(time.time()) + 1)
        for k in range(d['t'].shape[0]):
            target = t_sub + k / rate
            while time.perf_counter() < target:
                rclpy.spin_once(node, timeout_sec=max(0.0, target - time.perf_counter()))
            ns = int(round((t0w + k / rate) * 1e9))
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
            (msg.angular_velocity.x, msg.angular_velocity.y,
             msg.angular_velocity.z) = d['gyro'][k].tolist()
            (msg.linear_acceleration.x, msg.linear_acceleration.y,
             msg.linear_acceleration.z) = d['accel'][k].tolist()
            pub.publish(msg)
        end = time.perf_counter() + 2
        while time.perf_counter() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        os.killpg(proc.pid, 2)
        proc.wait(20)
        node.destroy_node()
        rclpy.shutdown()
    log.seek(0)
    text = log.read()
    os.unlink(log.name)
    m = re.search(r'\[(\d+\.\d+)\] \[ukf_node\]: filter kernel ready in ([\d.]+) s', text)
    first = (got[0] - t_start, got[0] - t_sub) if got else (None, None)
    return {'subscribed': t_sub - t_start, 'first_output': first, 'outputs': len(got),
            'sent': d['t'].shape[0], 'kernel_ready': float(m.group(2)) if m else None,
            'log_tail': text[-600:] if not got else ''}


def main():
    """Measure and print."""
    ap = argparse.ArgumentParser()
    ap.add_argument('--rate', type=float, default=1000.0)
    ap.add_argument('--seconds', type=float, default=12.0)
    ap.add_argument('--aot', action='store_true', help='also measure numba.pycc AOT')
    args = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix='orientrack_cold_')
    try:
        env = dict(os.environ, NUMBA_CACHE_DIR=os.path.join(tmp, 'cache1'))
        r = node_first_output(args.rate, args.seconds, env)
        f0, f1 = r['first_output']
        met = 'met' if f0 is not None and f0 <= 3 and f1 <= 3 else 'MISSED'
        print(f'1. ukf_node, empty NUMBA_CACHE_DIR, input at {args.rate:.0f} Hz: subscribed '
              f'{r["subscribed"]:.2f} s after start; first imu/data '
              + (f'{f0:.2f} s after start, {f1:.2f} s after the first input '
                 f'(1 s of it initialises); target 3 s: {met}'
                 if f0 is not None else 'NEVER') +
              f'; compiled kernel took over {r["kernel_ready"]} s after start; '
              f'{r["outputs"]} outputs for {r["sent"]} inputs{r["log_tail"]}')
        env2 = dict(os.environ, NUMBA_CACHE_DIR=os.path.join(tmp, 'cache2'))
        code = 'from orientrack_ros.core.ukf import warm_up_kernels; warm_up_kernels()'
        cold, _ = timed_run(code, env2)
        warm, _ = timed_run(code, env2)
        print(f'2. compile in the node process before subscribing (the old start-up): '
              f'{cold:.2f} s with an empty cache, {warm:.2f} s with the cache filled '
              f'(python start + imports included)')
        if args.aot:
            out = os.path.join(tmp, 'aot')
            os.mkdir(out)
            env3 = dict(os.environ, NUMBA_CACHE_DIR=os.path.join(tmp, 'cache3'))
            build, _ = timed_run(AOT_BUILD, env3, out)
            _, res = timed_run(AOT_USE, dict(env3, NUMBA_CACHE_DIR=os.path.join(tmp, 'c4')),
                               out)
            imp, call, per = res.split()
            print(f'3. AOT (numba.pycc, ukf_step only): build {build:.1f} s at install time; '
                  f'import of the built module {float(imp) * 1e3:.1f} ms, first call '
                  f'{float(call) * 1e3:.0f} ms (numba imported by orientrack_ros), '
                  f'{per} us per step')
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
