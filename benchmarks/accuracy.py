"""Accuracy benchmark: orientrack UKF against VQF, x-io Fusion and ahrs Madgwick.

Same data for all filters, in the same run:

* ESE 650 sets: raw counts calibrated on the *other* sets (leave-one-out), Vicon
  ground truth moved onto the IMU clock by the estimated offset; heading offset removed.
* BROAD trials: SI data as published; heading offset and the IMU-to-marker body
  rotation removed, scored over the ``movement`` phases.

Errors: RMS total / inclination / heading in degrees, as defined in
``orientrack_ros.core.metrics``. Run: ``.venv/bin/python benchmarks/accuracy.py``.
"""

import sys

import numpy as np
from _common import FILTERS, broad_recordings, ese650_recordings, have_data
from orientrack_ros.core.metrics import orientation_errors


def main():
    """Print one table per data set family and the means."""
    if not have_data():
        print('no data under ../shared/data: nothing to benchmark')
        return 0
    families = [('ESE 650 (leave-one-out calibration)', ese650_recordings),
                ('BROAD', broad_recordings)]
    summary = []
    for title, gen in families:
        print(f'\n## {title}\n')
        print('| recording | ' + ' | '.join(n for n, _ in FILTERS) + ' |')
        print('|---|' + '---|' * len(FILTERS))
        totals = {n: [] for n, _ in FILTERS}
        for name, rec, gt, mask, body in gen():
            cells = []
            for fname, fn in FILTERS:
                q = fn(rec.t, rec.gyro, rec.accel)
                e = orientation_errors(q, gt, body_alignment=body, mask=mask)
                totals[fname].append(e.total)
                cells.append(f'{e.total:.2f} ({e.inclination:.2f}/{e.heading:.2f})')
            print(f'| {name} | ' + ' | '.join(cells) + ' |')
            sys.stdout.flush()
        means = {n: float(np.mean(v)) for n, v in totals.items() if v}
        print('| **mean total** | ' + ' | '.join(f'**{means[n]:.2f}**' for n, _ in FILTERS)
              + ' |')
        best_other = min(v for n, v in means.items() if n != 'orientrack UKF')
        summary.append((title, means['orientrack UKF'], best_other))
    print('\ncells: total (inclination/heading), deg RMS\n')
    for title, ours, other in summary:
        verdict = 'better' if ours < other else 'NOT better'
        print(f'{title}: orientrack {ours:.2f} deg vs best other {other:.2f} deg -> {verdict}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
