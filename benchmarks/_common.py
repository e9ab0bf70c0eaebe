"""Shared pieces of the benchmark scripts: data sets, reference filters, timing."""

import glob
import math
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from orientrack_ros.core import estimate_orientation  # noqa: E402
from orientrack_ros.core.calibration import fit_calibration  # noqa: E402
from orientrack_ros.core.metrics import orientation_errors  # noqa: E402,F401
from orientrack_ros.io.datasets import (  # noqa: E402
    ese650_fitset, load_broad, load_ese650, vicon_path_for)

DATA = os.environ.get('ORIENTRACK_DATA', os.path.join(os.path.dirname(ROOT), 'shared', 'data'))


def wxyz_to_xyzw(q):
    """Reorder (N, 4) w, x, y, z quaternions to x, y, z, w."""
    q = np.asarray(q, dtype=float)
    return q[:, [1, 2, 3, 0]]


def sample_time(t):
    """Mean sampling interval in s, for the peers that take one constant rate.

    The mean, not the median: ESE 650 stamps jitter around a median 4 % shorter than
    the true mean interval, and a filter integrating with the median turns 4 % too little.
    """
    return float((t[-1] - t[0]) / (t.shape[0] - 1))


def run_ours(t, gyro, accel):
    """orientrack_ros UKF."""
    return estimate_orientation(t, gyro, accel)


def run_vqf(t, gyro, accel):
    """VQF (online, 6D), Laidig & Seel 2023."""
    from vqf import VQF
    ts = sample_time(t)
    v = VQF(ts)
    out = v.updateBatch(np.ascontiguousarray(gyro), np.ascontiguousarray(accel))
    return wxyz_to_xyzw(out['quat6D'])


def run_offline_vqf(t, gyro, accel):
    """VQF offline (forward-backward over the recording, 6D), Laidig & Seel 2023."""
    from vqf import offlineVQF
    ts = sample_time(t)
    out = offlineVQF(np.ascontiguousarray(gyro), np.ascontiguousarray(accel), None, ts)
    return wxyz_to_xyzw(out['quat6D'])


def run_fusion(t, gyro, accel):
    """x-io Fusion (imufusion), gyro offset correction on, recommended settings."""
    import imufusion
    fs = 1.0 / sample_time(t)
    ahrs = imufusion.Ahrs()
    s = imufusion.AhrsSettings()
    s.convention = imufusion.CONVENTION_NWU
    s.gain = 0.5
    s.gyroscope_range = 2000.0
    s.acceleration_rejection = 10.0
    s.rejection_timeout = int(5 * fs)
    s.sample_rate = fs
    ahrs.set_settings(s)
    bias = imufusion.Bias()
    bs = imufusion.BiasSettings()
    bs.sample_rate = fs
    bias.set_settings(bs)
    g_dps = np.degrees(gyro)
    a_g = accel / 9.80665
    out = np.empty((t.shape[0], 4))
    for k in range(t.shape[0]):
        g = bias.update(np.ascontiguousarray(g_dps[k]))
        ahrs.update_no_magnetometer(g, np.ascontiguousarray(a_g[k]))
        out[k] = ahrs.get_quaternion()
    return wxyz_to_xyzw(out)


def run_madgwick(t, gyro, accel):
    """ahrs Madgwick (pure Python), default IMU gain."""
    from ahrs.filters import Madgwick
    fs = 1.0 / sample_time(t)
    m = Madgwick(gyr=gyro, acc=accel, frequency=fs)
    return wxyz_to_xyzw(m.Q)


def run_ours_smoothed(t, gyro, accel):
    """orientrack_ros UKF with the backward RTS pass (offline)."""
    return estimate_orientation(t, gyro, accel, smooth=True)


FILTERS = [('orientrack UKF', run_ours), ('VQF', run_vqf), ('Fusion', run_fusion),
           ('Madgwick', run_madgwick)]
#: peers of the accuracy benchmark: (name, function, offline?)
PEERS = [('VQF', run_vqf, False), ('Fusion', run_fusion, False),
         ('Madgwick', run_madgwick, False), ('offlineVQF', run_offline_vqf, True)]


def have_data():
    """True if the shared data folder exists."""
    return any(os.path.isdir(os.path.join(DATA, d)) for d in ('ese650', 'broad'))


def ese650_recordings(model='scale'):
    """Yield (name, Recording, gt_at_imu, mask): each set calibrated on the others."""
    imus = sorted(glob.glob(os.path.join(DATA, 'ese650', 'imu', 'imuRaw*.mat')))
    pairs = []
    for p in imus:
        v = vicon_path_for(p)
        if os.path.isfile(v):
            pairs.append((p, v))
    fitsets = [ese650_fitset(p, v) for p, v in pairs]
    for i, (p, v) in enumerate(pairs):
        cal = fit_calibration([s for j, s in enumerate(fitsets) if j != i], model=model)
        rec = load_ese650(p, cal, vicon_path=v)
        gt = rec.ground_truth_at_imu()
        yield os.path.basename(p).replace('.mat', ''), rec, gt, None, False


def ese650_after_lock(imu_path, t):
    """(N,) bool: the samples after the last gyro-lock stretch of an ESE 650 set.

    The lock (all three gyro outputs stuck near [382, 383, 384] counts, see the data
    README) is found in the raw counts, independently of any filter: samples within one
    count of those values, joined when less than 30 samples apart. A set without a lock
    is scored whole. Scoring after the lock with one constant yaw removes the heading
    that no 6-D filter can know across the lock.
    """
    import scipy.io
    vals = scipy.io.loadmat(imu_path)['vals'].astype(float)
    near = np.nonzero(np.all(np.abs(vals[3:6].T - [382.0, 383.0, 384.0]) <= 1.0, axis=1))[0]
    keep = np.ones(t.shape[0], dtype=bool)
    if near.size:
        groups = np.split(near, np.nonzero(np.diff(near) >= 30)[0] + 1)
        ends = [g[-1] for g in groups if g.size >= 20]
        if ends:
            keep[:ends[-1] + 1] = False
    return keep


def broad_recordings():
    """Yield (name, Recording, gt_at_imu, mask, body_alignment) of the BROAD trials."""
    for p in sorted(glob.glob(os.path.join(DATA, 'broad', '*.mat'))):
        rec = load_broad(p)
        yield os.path.basename(p).replace('.mat', ''), rec, rec.gt_q, rec.mask, True


def timed(fn, *args):
    """(result, seconds) of fn(*args)."""
    t0 = time.perf_counter()
    r = fn(*args)
    return r, time.perf_counter() - t0


def start_driver(code, args, env):
    """Start a publisher script (``python -c code args``) and wait for 'driver ready'."""
    import subprocess
    driver = subprocess.Popen([sys.executable, '-c', code, *map(str, args)], env=env,
                              stdout=subprocess.PIPE, text=True, start_new_session=True)
    first = driver.stdout.readline()
    if 'driver ready' not in first:
        raise RuntimeError(first + driver.stdout.read())
    return driver


def collect_diagnostics(node):
    """Subscribe /diagnostics; return the dict {status name: {key: value}} it keeps fresh.

    Each status also has ``_message`` and ``_level`` (0 OK, 1 WARN, 2 ERROR).
    """
    from diagnostic_msgs.msg import DiagnosticArray
    diags = {}

    def on_diag(msg):
        for st in msg.status:
            diags[st.name] = {kv.key: kv.value for kv in st.values}
            diags[st.name]['_message'] = st.message
            diags[st.name]['_level'] = int.from_bytes(st.level, 'little') if isinstance(
                st.level, bytes) else int(st.level)
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 50)
    return diags


CGROUP_CPU = '/sys/fs/cgroup/cpu'


class CpuQuota:
    """A cgroup v1 CPU group of its own, limited to ``fraction`` of one core.

    Processes started with :meth:`command` join it before they exec; :meth:`remove`
    (also on exit from the ``with`` block) stops waiting for them and deletes it.
    """

    def __init__(self, fraction, period_ms):
        self.path = os.path.join(CGROUP_CPU, f'orientrack_bench_{os.getpid()}_{time.time_ns()}')
        os.mkdir(self.path)
        try:
            # the kernel's smallest quota is 1 ms: below 1 ms per period the period grows
            # (5 % of a core: 1 ms every 20 ms), so the fraction is what was asked for
            period = min(1_000_000, max(int(period_ms * 1000), int(math.ceil(1000 / fraction))))
            quota = max(1000, int(round(period * fraction)))
            with open(os.path.join(self.path, 'cpu.cfs_period_us'), 'w') as f:
                f.write(str(period))
            with open(os.path.join(self.path, 'cpu.cfs_quota_us'), 'w') as f:
                f.write(str(quota))
            self.period_ms, self.fraction = period / 1000, quota / period
        except OSError:
            self.remove()
            raise

    def command(self, argv):
        """argv wrapped so that the process joins the group before it starts."""
        procs = os.path.join(self.path, 'cgroup.procs')
        return ['/bin/sh', '-c', f'echo $$ > {procs} && exec "$@"', 'sh', *argv]

    def throttled(self):
        """(periods throttled, s throttled) so far."""
        vals = {}
        with open(os.path.join(self.path, 'cpu.stat')) as f:
            for line in f:
                k, v = line.split()
                vals[k] = int(v)
        return vals.get('nr_throttled', 0), vals.get('throttled_time', 0) * 1e-9

    def remove(self):
        """Delete the group (its processes must have ended; waits up to 10 s)."""
        end = time.time() + 10
        while os.path.isdir(self.path):
            try:
                os.rmdir(self.path)
            except OSError:
                if time.time() > end:
                    raise
                time.sleep(0.1)

    def __enter__(self):
        """Return self."""
        return self

    def __exit__(self, *exc):
        """Remove the group."""
        self.remove()
