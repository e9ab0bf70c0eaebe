"""How much of the BROAD error is common to independent filters.

Per BROAD trial: the error of the causal UKF and of VQF against the optical truth, and
the RMS angle between the two estimates (one scored against the other, constant heading
removed); the same for the smoother and offlineVQF. When two filters built on different
principles are within a tenth of a degree of each other and both two degrees from the
truth, what is left is in the data (gyro calibration, clock offset, the truth itself),
and no filter that sees only the same 6-D samples can be much better than either.

Run: ``.venv/bin/python benchmarks/agreement.py`` (about a minute).
"""

import sys

import numpy as np
from _common import broad_recordings, have_data, run_offline_vqf, run_vqf
from orientrack_ros.core.metrics import orientation_errors
from orientrack_ros.core.ukf import filter_and_smooth


def main():
    """Print the table."""
    if not have_data():
        print('no data under ../shared/data: nothing to benchmark')
        return 0
    print('| trial | UKF | VQF | UKF vs VQF | smoother | offlineVQF | smoother vs offlineVQF |')
    print('|---|---|---|---|---|---|---|')
    rows = []
    for name, rec, gt, mask, body in broad_recordings():
        qc, qs = filter_and_smooth(rec.t, rec.gyro, rec.accel)
        qv = run_vqf(rec.t, rec.gyro, rec.accel)
        qo = run_offline_vqf(rec.t, rec.gyro, rec.accel)
        err = [orientation_errors(q, gt, body_alignment=body, mask=mask).total
               for q in (qc, qv, qs, qo)]
        d_causal = orientation_errors(qc, qv, mask=mask)
        d_offline = orientation_errors(qs, qo, mask=mask)
        rows.append(err + [d_causal.total, d_offline.total])
        print(f'| {name[:2]} | {err[0]:.2f} | {err[1]:.2f} | {d_causal.total:.2f} '
              f'({d_causal.inclination:.2f}/{d_causal.heading:.2f}) | {err[2]:.2f} | '
              f'{err[3]:.2f} | {d_offline.total:.2f} ({d_offline.inclination:.2f}/'
              f'{d_offline.heading:.2f}) |')
    m = np.mean(rows, axis=0)
    print(f'| **mean** | {m[0]:.2f} | {m[1]:.2f} | {m[4]:.2f} | {m[2]:.2f} | {m[3]:.2f} | '
          f'{m[5]:.2f} |')
    print('\ncells: deg RMS total (inclination/heading) against the truth, or of one filter '
          'against the other')
    return 0


if __name__ == '__main__':
    sys.exit(main())
