"""Accuracy benchmark with cross-validation: orientrack UKF (causal and smoothed) and peers.

Same data for all filters, in the same run:

* ESE 650 sets: raw counts calibrated on the *other* sets (leave-one-out), Vicon
  ground truth moved onto the IMU clock by the estimated offset; heading offset removed.
  Scored twice: over the full recording (gyro lock included) and after the last
  gyro-lock stretch (found in the raw counts, ``_common.ese650_after_lock``).
* BROAD trials: SI data as published; heading offset and the IMU-to-marker body
  rotation removed, scored over the ``movement`` phases.

Peers: VQF, x-io Fusion, ahrs Madgwick (causal) and offlineVQF (forward-backward).

Tuning protocol: a small grid over the UKF parameters that matter is run once on every
recording. Recordings fall into ``FOLDS`` folds (BROAD and ESE together). For each fold
the grid point is chosen on the *other* folds (objective: the mean over the two families
of our mean total error divided by the reference peer's on the same recordings: VQF
for the causal filter, offlineVQF for the smoother; ESE scored after the lock) and
scored on the held-out fold. Every recording is thus scored by constants not chosen on
it; those held-out scores are printed beside the scores of the defaults and of the grid
point that is best on all data (optimistic, not evidence).

Errors: RMS total / inclination / heading in degrees, as defined in
``orientrack_ros.core.metrics``. Run: ``.venv/bin/python benchmarks/accuracy.py``
(``--quick``: defaults and peers only, no grid; ``--grid JSON``: cross-validate another
grid, e.g. ``--grid '{"bias_noise": [1.5e-5, 5e-5]}'``, whose points must include the
defaults; ``--jobs N``: run the grid points in N processes). The smoother runs with the same
parameters as the causal filter.
"""

import itertools
import json
import os
import sys
import time

import numpy as np
from _common import (DATA, PEERS, broad_recordings, ese650_after_lock, ese650_recordings,
                     have_data)
from orientrack_ros.core.metrics import orientation_errors
from orientrack_ros.core.ukf import UKFParams, filter_and_smooth

#: the grid: the parameters that matter, a few values each (defaults included)
GRID = {
    'accel_noise': [0.1, 0.2],
    'accel_activity': [0.0, 1.0, 2.0, 4.0],
    'gyro_rate_noise': [0.0, 0.005, 0.01],
}
FOLDS = 5
FAMILIES = ('BROAD', 'ESE 650')


def load_all():
    """List of recording dicts: name, family, fold, data, ground truth and score masks."""
    recs = []
    for i, (name, rec, gt, mask, body) in enumerate(broad_recordings()):
        recs.append(dict(name=name, family='BROAD', fold=i % FOLDS, rec=rec, gt=gt,
                         body=body, masks={'': mask}))
    for i, (name, rec, gt, mask, body) in enumerate(ese650_recordings()):
        after = ese650_after_lock(os.path.join(DATA, 'ese650', 'imu', name + '.mat'), rec.t)
        recs.append(dict(name=name, family='ESE 650', fold=i % FOLDS, rec=rec, gt=gt,
                         body=body, masks={'full': None, 'after lock': after}))
    return recs


def score(r, q):
    """{variant: (total, inclination, heading)} of estimate q on recording r."""
    return {v: orientation_errors(q, r['gt'], body_alignment=r['body'], mask=m).row()
            for v, m in r['masks'].items()}


def tuning_variant(r):
    """The score variant the tuning objective uses ('' BROAD, 'after lock' ESE)."""
    return 'after lock' if 'after lock' in r['masks'] else ''


def objective(recs, ours, ref):
    """Mean over families of sum(our totals) / sum(reference totals) on recs."""
    ratios = []
    for fam in FAMILIES:
        sel = [r for r in recs if r['family'] == fam]
        if sel:
            a = sum(ours[r['name']][tuning_variant(r)][0] for r in sel)
            b = sum(ref[r['name']][tuning_variant(r)][0] for r in sel)
            ratios.append(a / b)
    return float(np.mean(ratios))


def grid_points():
    """All grid points as kwargs dicts."""
    keys = list(GRID)
    return [dict(zip(keys, vals)) for vals in itertools.product(*(GRID[k] for k in keys))]


def fmt(row):
    """Cell text: total (inclination/heading)."""
    return f'{row[0]:.2f} ({row[1]:.2f}/{row[2]:.2f})'


def label(p):
    """Short text of a grid point (only the values that differ from the defaults)."""
    d = UKFParams()
    diff = [f'{k}={v:g}' for k, v in p.items() if getattr(d, k) != v]
    return ', '.join(diff) or 'defaults'


def family_means(recs, table, variant_of):
    """{family: (mean total, mean inclination)} over recs of table[name][variant]."""
    out = {}
    for fam in FAMILIES:
        rows = [table[r['name']][variant_of(r)] for r in recs if r['family'] == fam]
        if rows:
            out[fam] = (float(np.mean([x[0] for x in rows])), float(np.mean([x[1] for x in rows])))
    return out


def print_tables(recs, columns):
    """Per-recording tables (one per family and score variant) of columns [(name, table)]."""
    for fam in FAMILIES:
        sel = [r for r in recs if r['family'] == fam]
        for variant in sel[0]['masks']:
            title = fam + (f', {variant}' if variant else '')
            print(f'\n## {title}\n')
            print('| recording | ' + ' | '.join(n for n, _ in columns) + ' |')
            print('|---|' + '---|' * len(columns))
            for r in sel:
                print(f'| {r["name"]} | '
                      + ' | '.join(fmt(t[r['name']][variant]) for _, t in columns) + ' |')
            means = []
            for _, t in columns:
                rows = [t[r['name']][variant] for r in sel]
                means.append(f'**{np.mean([x[0] for x in rows]):.2f}** '
                             f'({np.mean([x[1] for x in rows]):.2f})')
            print('| **mean** total (incl.) | ' + ' | '.join(means) + ' |')


def cross_validate(recs, grid_scores, ref):
    """Held-out table {name: scores} and the chosen grid point per fold."""
    held, chosen = {}, {}
    for f in range(FOLDS):
        train = [r for r in recs if r['fold'] != f]
        best = min(range(len(grid_scores)), key=lambda i: objective(train, grid_scores[i], ref))
        chosen[f] = best
        for r in recs:
            if r['fold'] == f:
                held[r['name']] = grid_scores[best][r['name']]
    return held, chosen


#: the recordings, for run_point (set before the worker processes fork)
_WORKER = {}


def run_point(p):
    """({name: causal scores}, {name: smoothed scores}) of grid point p on every recording."""
    c, s = {}, {}
    for r in _WORKER['recs']:
        fq, sq = filter_and_smooth(r['rec'].t, r['rec'].gyro, r['rec'].accel, **p)
        c[r['name']], s[r['name']] = score(r, fq), score(r, sq)
    return c, s


def main():
    """Print the per-recording tables, the cross-validation and the targets."""
    if not have_data():
        print('no data under ../shared/data: nothing to benchmark')
        return 0
    quick = '--quick' in sys.argv
    if '--grid' in sys.argv:
        GRID.clear()
        GRID.update(json.loads(sys.argv[sys.argv.index('--grid') + 1]))
    default = {k: getattr(UKFParams(), k) for k in GRID}
    points = [default] if quick else grid_points()
    if default not in points:
        print(f'--grid must include the defaults {default}', file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    recs = load_all()
    peers = {}
    for pname, fn, _ in PEERS:
        peers[pname] = {r['name']: score(r, fn(r['rec'].t, r['rec'].gyro, r['rec'].accel))
                        for r in recs}
    print(f'loaded {len(recs)} recordings, peers run in {time.perf_counter() - t0:.0f} s',
          file=sys.stderr)
    causal, smooth = [], []
    jobs = int(sys.argv[sys.argv.index('--jobs') + 1]) if '--jobs' in sys.argv else 1
    _WORKER['recs'] = recs
    if jobs > 1:
        import multiprocessing
        pool = multiprocessing.get_context('fork').Pool(jobs)
        results = pool.imap(run_point, points)
    else:
        results = map(run_point, points)
    for i, (p, (c, s)) in enumerate(zip(points, results)):
        causal.append(c)
        smooth.append(s)
        print(f'grid {i + 1}/{len(points)} ({label(p)}): causal '
              f'{objective(recs, c, peers["VQF"]):.3f} x VQF, smoothed '
              f'{objective(recs, s, peers["offlineVQF"]):.3f} x offlineVQF '
              f'[{time.perf_counter() - t0:.0f} s]', file=sys.stderr)
    if jobs > 1:
        pool.close()
    d = points.index(default)
    columns = [('UKF', causal[d]), ('UKF smoothed', smooth[d])] + [
        (n, peers[n]) for n, _, _ in PEERS]
    print('# Per recording, current defaults; cells: total (inclination/heading), deg RMS')
    print_tables(recs, columns)
    if quick:
        return 0
    held_c, ch_c = cross_validate(recs, causal, peers['VQF'])
    held_s, ch_s = cross_validate(recs, smooth, peers['offlineVQF'])
    print(f'\n# Cross-validation: {FOLDS} folds over recordings (BROAD and ESE together)\n')
    print(f'grid: {GRID} ({len(points)} points)\n')
    print('| fold | held-out recordings | causal: chosen on the other folds '
          '| smoothed: chosen on the other folds |')
    print('|---|---|---|---|')
    for f in range(FOLDS):
        names = ', '.join(r['name'][:2] if r['family'] == 'BROAD' else r['name']
                          for r in recs if r['fold'] == f)
        print(f'| {f} | {names} | {label(points[ch_c[f]])} | {label(points[ch_s[f]])} |')
    best_c = min(range(len(points)), key=lambda i: objective(recs, causal[i], peers['VQF']))
    best_s = min(range(len(points)),
                 key=lambda i: objective(recs, smooth[i], peers['offlineVQF']))
    print(f'\nbest on all data: causal {label(points[best_c])}; '
          f'smoothed {label(points[best_s])}\n')
    rows = [('UKF, defaults (all data)', causal[d]),
            ('UKF, held-out folds', held_c),
            ('UKF, best on all data (optimistic)', causal[best_c]),
            ('UKF smoothed, defaults (all data)', smooth[d]),
            ('UKF smoothed, held-out folds', held_s),
            ('UKF smoothed, best on all data (optimistic)', smooth[best_s])] + [
        (n, peers[n]) for n, _, _ in PEERS]
    variants = [('BROAD', ''), ('ESE 650', 'after lock'), ('ESE 650', 'full')]
    print('| mean total (inclination), deg | '
          + ' | '.join(f + (f', {v}' if v else '') for f, v in variants) + ' |')
    print('|---|' + '---|' * len(variants))
    summary = {}
    for name, table in rows:
        cells = []
        for fam, v in variants:
            sel = [r for r in recs if r['family'] == fam]
            tot = float(np.mean([table[r['name']][v][0] for r in sel]))
            inc = float(np.mean([table[r['name']][v][1] for r in sel]))
            summary[name, fam, v] = (tot, inc)
            cells.append(f'{tot:.2f} ({inc:.2f})')
        print(f'| {name} | ' + ' | '.join(cells) + ' |')
    print('\n# Targets (held-out folds)\n')

    def check(text, ok):
        print(f'- {text}: {"met" if ok else "MISSED"}')

    hc, hs = 'UKF, held-out folds', 'UKF smoothed, held-out folds'
    b, v = summary[hc, 'BROAD', ''], summary['VQF', 'BROAD', '']
    check(f'causal BROAD total {b[0]:.2f} <= 0.9 x VQF {0.9 * v[0]:.2f}', b[0] <= 0.9 * v[0])
    check(f'causal BROAD inclination {b[1]:.2f} <= VQF {v[1]:.2f}', b[1] <= v[1])
    for var in ('after lock', 'full'):
        e = summary[hc, 'ESE 650', var]
        best = min(summary[n, 'ESE 650', var][0] for n in ('VQF', 'Fusion', 'Madgwick'))
        check(f'causal ESE ({var}) total {e[0]:.2f} <= best of Fusion/VQF/Madgwick '
              f'{best:.2f}', e[0] <= best)
    for fam, var in variants:
        s, o = summary[hs, fam, var], summary['offlineVQF', fam, var]
        what = fam + (f' ({var})' if var else '')
        check(f'smoothed {what} total {s[0]:.2f} <= 0.9 x offlineVQF {0.9 * o[0]:.2f}',
              s[0] <= 0.9 * o[0])
        check(f'smoothed {what} inclination {s[1]:.2f} <= offlineVQF {o[1]:.2f}',
              s[1] <= o[1])
    s = summary[hs, 'ESE 650', 'full']
    check(f'smoothed ESE full recordings total {s[0]:.2f} <= 2.00', s[0] <= 2.0)
    print(f'\n{time.perf_counter() - t0:.0f} s', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
