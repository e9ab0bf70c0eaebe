"""Speed benchmark: batch time per sample, one thread, UKF against ahrs Madgwick.

Run: ``.venv/bin/python benchmarks/speed.py``. Prints microseconds per sample (median of
repeats) for the compiled UKF, the compiled UKF + RTS smoother (offline, forward and
backward passes together), the numpy reference UKF and ahrs Madgwick on the same
synthetic recording.
"""

import os
import sys
import time

os.environ.setdefault('NUMBA_NUM_THREADS', '1')
os.environ.setdefault('OMP_NUM_THREADS', '1')
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import numpy as np  # noqa: E402
from _common import run_madgwick  # noqa: E402
from orientrack_ros.core import estimate_orientation  # noqa: E402
from orientrack_ros.io.synth import SynthConfig, imu_samples  # noqa: E402


def per_sample(fn, n, repeats):
    """Median seconds per sample of fn() over repeats."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) / n)
    return float(np.median(times))


def main():
    """Print the table."""
    d = imu_samples(SynthConfig(duration=60.0, imu_rate=200.0, seed=0))
    t, g, a = d['t'], d['gyro'], d['accel']
    n = t.shape[0]
    estimate_orientation(t[:100], g[:100], a[:100])   # compile / load the cache
    estimate_orientation(t[:100], g[:100], a[:100], smooth=True)
    ukf = per_sample(lambda: estimate_orientation(t, g, a), n, 5)
    smo = per_sample(lambda: estimate_orientation(t, g, a, smooth=True), n, 5)
    m = 2000
    ref = per_sample(lambda: estimate_orientation(t[:m], g[:m], a[:m], implementation='numpy'),
                     m, 1)
    mad = per_sample(lambda: run_madgwick(t, g, a), n, 3)
    print(f'{n} samples, one thread\n')
    print('| implementation | us / sample | vs ahrs Madgwick | vs UKF (numba) |')
    print('|---|---|---|---|')
    for name, v in (('orientrack UKF (numba)', ukf),
                    ('orientrack UKF + RTS smoother (numba)', smo),
                    ('orientrack UKF (numpy reference)', ref), ('ahrs Madgwick', mad)):
        print(f'| {name} | {v * 1e6:.1f} | {v / mad:.2f}x | {v / ukf:.2f}x |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
