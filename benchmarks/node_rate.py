"""Node benchmark: ukf_node fed at ``--rate`` Hz from a publisher in another process.

Starts ``ukf_node`` and a publisher process, both on localhost discovery in a domain of
their own, for ``--seconds`` (default 60). Prints messages sent, received by the node,
the real loss (sent - received) against the loss the node infers from stamp gaps
(``missing_input_samples``), drops, the node's own receive-to-publish latency
percentiles (from its ``/diagnostics``), the end-to-end latency seen by this subscriber
and the node's CPU time per sample.

Slow hardware is emulated with ``--cpu-quota 0.2``: the node runs in a cgroup (v1,
``/sys/fs/cgroup/cpu/<unique group>``, needs root) limited to 20 % of one core, in
slices of ``--cpu-period-ms``; the group is removed whatever happens.

Run: ``.venv/bin/python benchmarks/node_rate.py --seconds 60``;
``--cpu-quota 0.2 --stamps grid --best-effort`` for a slow board with a driver stamping
on an exact grid and sensor-data QoS.
"""

import argparse
import os
import signal
import struct
import subprocess
import sys
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 50))

import numpy as np  # noqa: E402
from _common import CpuQuota, collect_diagnostics  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
BIN = os.path.dirname(sys.executable)

PUBLISHER = r'''
import struct, sys, time, numpy as np, rclpy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Imu
from orientrack_ros.io.synth import SynthConfig, imu_samples
rate, seconds, stamps, save = float(sys.argv[1]), float(sys.argv[2]), sys.argv[3], sys.argv[4]
depth = int(sys.argv[5])
spin = float(sys.argv[6])   # s before each send spent busy-waiting (0: sleep only)
# synth goes up to 2 kHz: faster rates interpolate its samples in time, so that gyro and
# accelerometer describe the same motion at every rate (reusing 2 kHz samples at 5 kHz
# stamps would run the motion 2.5 times faster than the gyro says: a wrong-units stream)
n = int(rate * seconds)
d = imu_samples(SynthConfig(duration=min(seconds + 2, 3600), imu_rate=min(rate, 2000.0),
                            seed=0))
if rate > 2000.0:
    ts_src = np.arange(d['gyro'].shape[0]) / 2000.0
    ts_dst = np.arange(n) / rate
    d = {k: np.stack([np.interp(ts_dst, ts_src, d[k][:, j]) for j in range(3)], axis=1)
         for k in ('gyro', 'accel')}
nd = d['gyro'].shape[0]
rclpy.init()
node = rclpy.create_node('rate_publisher')
pub = node.create_publisher(Imu, 'imu/data_raw', depth)   # reliable, keep last
end = time.time() + 30
while pub.get_subscription_count() < 1 and time.time() < end:
    time.sleep(0.05)
time.sleep(1.0)
# serialized once; each sample patches the stamp and the six values in (a Python message
# object per sample would make this process, not the node, the bottleneck past 2 kHz)
msg = Imu()
msg.header.frame_id = 'imu_link'
buf = bytearray(serialize_message(msg))
start = 4 + ((12 + len(b'imu_link') + 1 + 7) & ~7)
GYRO, ACCEL = start + 13 * 8, start + 25 * 8
gyro, accel = d['gyro'].tolist(), d['accel'].tolist()
pack_stamp, pack3 = struct.Struct('<iI').pack_into, struct.Struct('<3d').pack_into
sent_stamps = np.empty(n)
t0 = time.perf_counter()
t0w = time.time()   # grid stamps: the schedule itself (lateness shows as latency)
for k in range(n):
    target = t0 + k / rate
    while True:
        now = time.perf_counter()
        if now >= target:
            break
        if not spin:    # sleep until the send time (late by the timer slack, caught up)
            time.sleep(target - now)
            continue
        if target - now > spin + 0.00005:   # sleep when it can (the rest: a busy wait)
            time.sleep(target - now - spin)
    # 'publish': the driver stamps at publish time (jitter, late samples catching up);
    # 'grid': exact multiples of the period (a hardware-timed sensor)
    ts = time.time() if stamps == 'publish' else t0w + k / rate
    ns = int(round(ts * 1e9))
    pack_stamp(buf, 4, ns // 1_000_000_000, ns % 1_000_000_000)
    pack3(buf, GYRO, *gyro[k % nd])
    pack3(buf, ACCEL, *accel[k % nd])
    pub.publish(bytes(buf))
    sent_stamps[k] = ns * 1e-9
print(f'sent {n} in {time.perf_counter() - t0:.2f} s', flush=True)
if save:
    np.save(save, sent_stamps)
time.sleep(1.0)
node.destroy_node()
rclpy.shutdown()
'''


# ukf_node with cProfile on from the end of its constructor (start-up and kernel loading
# left out) to its shutdown; the input thread has a profile of its own (FILE.input)
PROFILED_NODE = r'''
import cProfile, sys, time
from orientrack_ros.nodes import common as C
from orientrack_ros.nodes import ukf_node as U
out = sys.argv.pop(1)
prof = cProfile.Profile(time.thread_time)  # CPU time of the main thread
init = U.UkfNode.__init__
def profiled_init(self, *a, **k):
    init(self, *a, **k)
    prof.enable()
U.UkfNode.__init__ = profiled_init
run = C.InputThread._run
def profiled_run(self):
    p = cProfile.Profile(time.thread_time)   # CPU time of the input thread
    p.enable()
    try:
        run(self)
    finally:
        p.disable()
        p.dump_stats(out + '.input')
C.InputThread._run = profiled_run
try:
    U.main()
finally:
    prof.disable()
    prof.dump_stats(out)
'''


def thread_cpu(pid):
    """{thread name: user + system CPU seconds} of a process's threads (summed by name)."""
    out = {}
    tick = os.sysconf('SC_CLK_TCK')
    for tid in os.listdir(f'/proc/{pid}/task'):
        try:
            with open(f'/proc/{pid}/task/{tid}/stat') as f:
                text = f.read()
        except OSError:
            continue
        name = text[text.index('(') + 1:text.rindex(')')]
        fields = text.rsplit(')', 1)[1].split()
        name = 'main (Python)' if tid == str(pid) else name
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def thread_waits(pid):
    """{thread id: (s on a CPU, s runnable but waiting for a CPU)} of a process's threads."""
    out = {}
    for tid in os.listdir(f'/proc/{pid}/task'):
        try:
            with open(f'/proc/{pid}/task/{tid}/schedstat') as f:
                run, wait, _ = (int(x) for x in f.read().split())
        except OSError:
            continue
        out[tid] = (run * 1e-9, wait * 1e-9)
    return out


def busiest_thread_waits(before, after):
    """(s on a CPU, s waiting for one) over a run of the thread that ran the most."""
    deltas = [(b[0] - before.get(t, (0.0, 0.0))[0], b[1] - before.get(t, (0.0, 0.0))[1])
              for t, b in after.items()]
    return max(deltas, default=(0.0, 0.0))


def cpu_seconds(pid):
    """User + system CPU seconds of a process (all its threads) so far."""
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def LISTENER_QOS():
    """QoS of this benchmark's imu/data subscription (ORIENTRACK_BENCH_LISTENER=best_effort)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    be = os.environ.get('ORIENTRACK_BENCH_LISTENER') == 'best_effort'
    return QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT if be
                      else ReliabilityPolicy.RELIABLE)


def run(args, quota):
    """Run one benchmark; return the dict of figures it printed."""
    import rclpy
    from sensor_msgs.msg import Imu
    extra = ['--ros-args', '-p', 'diagnostics_period:=0.5', *args.node_param]
    if args.reliable:
        extra += ['-p', 'input_reliability:=reliable', '-p', 'input_depth:=100']
    if args.best_effort:
        extra += ['-p', 'input_reliability:=best_effort']
    argv = [os.path.join(BIN, 'ukf_node'), *extra]
    if args.profile:
        argv = [sys.executable, '-c', PROFILED_NODE, args.profile, *extra]
    if quota is not None:
        argv = quota.command(argv)
    log = open(args.node_log, 'w') if args.node_log else subprocess.DEVNULL
    node_p = subprocess.Popen(argv, start_new_session=True, stdout=log,
                              stderr=subprocess.STDOUT)
    pub_p = None
    rclpy.init()
    node = rclpy.create_node('rate_listener')
    try:
        lat = []

        stamps = []

        stamp_of = struct.Struct('<iI').unpack_from

        def on_imu(raw):
            # serialized, only the stamp read, and every queued message taken per wake-up:
            # this listener must stay light at 5 kHz, it shares the cores with the node
            now = time.time()
            while raw is not None:
                sec, nsec = stamp_of(raw, 4)
                st = sec + nsec * 1e-9
                lat.append(now - st)
                stamps.append(st)
                with sub.handle:
                    got = sub.handle.take_message(Imu, True)
                raw = got[0] if got is not None else None
        sub = node.create_subscription(Imu, 'imu/data', on_imu, LISTENER_QOS(), raw=True)
        diags = collect_diagnostics(node)
        end = time.time() + 60
        while not diags and time.time() < end:
            rclpy.spin_once(node, timeout_sec=0.1)
        cpu0 = cpu_seconds(node_p.pid)
        threads0 = thread_cpu(node_p.pid)
        sched0, wall0 = thread_waits(node_p.pid), time.monotonic()
        pub_p = subprocess.Popen([sys.executable, '-c', PUBLISHER, str(args.rate),
                                  str(args.seconds), args.stamps,
                                  args.save_sent_stamps or '', str(args.publisher_depth),
                                  str(args.driver_spin)],
                                 stdout=subprocess.PIPE,
                                 text=True)
        overload = 0    # /diagnostics reports saying WARN "input faster than ..."
        seen = None
        while pub_p.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.05)
            st = next((v for name, v in diags.items() if 'orientation filter' in name), None)
            if st is not None and st is not seen:
                seen = st
                overload += 'input faster than the node can process' in st.get('_message', '')
        end = time.time() + 3
        while time.time() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        cpu = cpu_seconds(node_p.pid) - cpu0
        threads = {k: v - threads0.get(k, 0.0) for k, v in thread_cpu(node_p.pid).items()}
        sched = busiest_thread_waits(sched0, thread_waits(node_p.pid))
        wall = time.monotonic() - wall0
        sent = pub_p.stdout.read().strip()
        vals = next((v for name, v in diags.items() if 'orientation filter' in name), {})
        status = next((v.get('_message', '') for name, v in diags.items()
                       if 'orientation filter' in name), '')
    finally:
        os.killpg(node_p.pid, signal.SIGINT)
        try:
            node_p.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(node_p.pid, signal.SIGKILL)
            node_p.wait(5)
        if pub_p is not None and pub_p.poll() is None:
            pub_p.kill()
            pub_p.wait(5)
        node.destroy_node()
        rclpy.shutdown()
    if args.save_stamps:
        np.save(args.save_stamps, np.array(stamps))
    n_sent = int(args.rate * args.seconds)
    received = int(vals.get('received', 0))
    real = n_sent - received
    inferred = int(vals.get('missing_input_samples', 0))
    lat_ms = np.array(lat) * 1e3
    print(f'publisher: {sent} ({args.stamps} stamps)')
    print(f'ukf_node: received {received} of {n_sent}, published {vals.get("published")}, '
          f'dropped {vals.get("dropped")}, resets {vals.get("resets")}; lost before the node: '
          f'real {real}, inferred {inferred} (missing_input_samples), error {inferred - real:+d} '
          f'({(inferred - real) / max(real, 1) * 100:+.1f} % of the real loss)')
    print(f'ukf_node: {overload} /diagnostics reports WARN "input faster than the node can '
          f'process"; last status {status!r}; batches: mean {vals.get("batch_mean")}, max '
          f'{vals.get("batch_max")}; merged steps {vals.get("samples.merged", 0)}')
    print(f'listener got {len(lat)} of the {vals.get("published")} published on imu/data')
    print(f'node receive->publish latency ms: p50 {vals.get("latency_p50_ms")}, '
          f'p99 {vals.get("latency_p99_ms")}, max {vals.get("latency_max_ms")}')
    if lat:
        print(f'end-to-end (publisher stamp -> listener) ms: p50 {np.percentile(lat_ms, 50):.3f}, '
              f'p99 {np.percentile(lat_ms, 99):.3f}')
    print(f'node CPU: {cpu:.2f} s over the run, {cpu / max(received, 1) * 1e6:.0f} us per '
          f'received sample; by thread: ' + ', '.join(
              f'{k} {v / max(received, 1) * 1e6:.0f}' for k, v in sorted(
                  threads.items(), key=lambda kv: -kv[1]) if v > 0.005))
    print(f'node busiest thread: on a CPU {sched[0]:.2f} s, runnable but waiting for one '
          f'{sched[1]:.2f} s (other processes had the cores), of {wall:.1f} s')
    if quota is not None:
        n, s = quota.throttled()
        print(f'cgroup: {quota.fraction * 100:.0f} % of a core in {quota.period_ms:g} ms '
              f'slices; throttled {n} times, {s:.1f} s')
    return {'real': real, 'inferred': inferred}


def main():
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser()
    ap.add_argument('--seconds', type=float, default=60.0)
    ap.add_argument('--rate', type=float, default=1000.0)
    ap.add_argument('--reliable', action='store_true',
                    help='run ukf_node with input_reliability:=reliable, input_depth:=100')
    ap.add_argument('--best-effort', action='store_true',
                    help='run ukf_node with input_reliability:=best_effort')
    ap.add_argument('--stamps', choices=('publish', 'grid'), default='publish',
                    help='driver stamps at publish time (default) or on an exact grid')
    ap.add_argument('--driver-spin', type=float, default=0.0,
                    help='s the driver busy-waits before each send for an exact send time '
                    '(0, default: it sleeps until then, late by the timer slack and '
                    'catching up, as a driver woken by its sensor; 1e-4 was the default '
                    'before session 10 and costs the driver about half a core at 5 kHz)')
    ap.add_argument('--publisher-depth', type=int, default=10,
                    help="history depth of the publisher's (reliable) writer: a sample not "
                    'yet acknowledged when this many newer ones were written is lost (10, '
                    'the common driver default, is 2 ms at 5 kHz)')
    ap.add_argument('--cpu-quota', type=float, default=None,
                    help='run the node limited to this fraction of one core (cgroup v1, root)')
    ap.add_argument('--cpu-period-ms', type=float, default=10.0,
                    help='cgroup CFS period (the node runs quota x period of every period)')
    ap.add_argument('--profile', metavar='FILE',
                    help='run the node under cProfile, write its profile to FILE (its input '
                    'thread\'s to FILE.input)')
    ap.add_argument('--save-stamps', metavar='FILE.npy',
                    help='save the stamps of the imu/data outputs received (numpy)')
    ap.add_argument('--save-sent-stamps', metavar='FILE.npy',
                    help="save the stamps of every message the publisher sent (numpy)")
    ap.add_argument('--node-log', metavar='FILE', help="write the node's output to FILE")
    ap.add_argument('--node-param', action='append', default=[], metavar='-p NAME:=VALUE',
                    type=lambda s: f'{s}', help='extra ukf_node parameter, as NAME:=VALUE')
    args = ap.parse_args()
    args.node_param = [x for p in args.node_param for x in ('-p', p)]
    if args.cpu_quota is None:
        run(args, None)
    else:
        with CpuQuota(args.cpu_quota, args.cpu_period_ms) as quota:
            run(args, quota)
    return 0


if __name__ == '__main__':
    sys.exit(main())
