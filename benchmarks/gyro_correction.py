"""BROAD with a gyro correction fitted on the *other* trials (leave-one-trial-out).

For every BROAD trial, a :class:`~orientrack_ros.core.calibration.GyroCorrection`
(3x3 scale and misalignment ``K``, ``omega' = K @ omega``) is fitted against the optical
ground truth of the other nine trials only (:func:`fit_gyro_correction`: orientation
increments over windows, rest-mean bias of each trial, time offset estimated per trial),
then every filter runs on the held-out trial with the same corrected gyro. Columns:

* ``raw``: the gyro as published;
* ``LOO, default rule``: the fit with its defaults (2 s windows, all three world-frame
  components of the increments), fixed before any score was seen;
* ``LOO, rule chosen inside`` (unless ``--no-select``): the fit rule (window 1/2/5/10 s,
  all or only the vertical component, ``FIT_RULES``) chosen by a second, inner
  leave-one-out over the nine training trials (score: the heading drift the correction
  leaves when integrating the gyro, :meth:`GyroFitSet.drift`; no filter, no held-out data).
  Measured: it does worse than the default rule (the rules' inner scores differ by less
  than their noise, and the choice varies from fold to fold); the default stays.

Scored as ``benchmarks/accuracy.py`` scores BROAD: ``orientation_errors(q, gt,
body_alignment=True, mask=movement)``; cells total/inclination/heading, deg RMS.

Run: ``.venv/bin/python benchmarks/gyro_correction.py`` (``--no-select``: only the default
rule; ``--all-peers``: also x-io Fusion and ahrs Madgwick, slow; ``--json FILE``: also
write the numbers).
"""

import json
import sys
import time

import numpy as np
from _common import (PEERS, broad_recordings, have_data, orientation_errors, run_ours,
                     run_ours_smoothed)
from orientrack_ros.core.calibration import GyroCorrection, GyroFitSet


def fmt(row):
    """Cell text: total/inclination/heading."""
    return '%.2f/%.2f/%.2f' % tuple(row)


def main():
    """Fit, run, print the tables."""
    if not have_data():
        print('no data under ../shared/data: nothing to benchmark')
        return 0
    select = '--no-select' not in sys.argv
    all_peers = '--all-peers' in sys.argv
    out_json = sys.argv[sys.argv.index('--json') + 1] if '--json' in sys.argv else None
    t0 = time.perf_counter()
    trials = [(name[:2], rec) for name, rec, *_ in broad_recordings()]
    if not trials:
        print('no BROAD trials found')
        return 0
    fs = GyroFitSet([r for _, r in trials])
    n = len(fs)
    filters = [('UKF', run_ours), ('UKF smoothed', run_ours_smoothed)] + [
        (name, fn) for name, fn, _ in PEERS
        if all_peers or name in ('VQF', 'offlineVQF')]
    variants = ['raw', 'LOO, default rule'] + (['LOO, rule chosen inside'] if select else [])
    corr, rules, drift = {}, {}, {}
    for i, (name, _) in enumerate(trials):
        others = [j for j in range(n) if j != i]
        c = fs.fit(others)
        corr[name] = {'raw': GyroCorrection.identity(), 'LOO, default rule': c}
        none = GyroCorrection(frame_rotation=c.frame_rotation)
        drift[name] = {'raw': fs.drift(none, i), 'LOO, default rule': fs.drift(c, i)}
        if select:
            rule, _ = fs.select(others)
            rules[name] = rule
            cs = fs.fit(others, **rule)
            corr[name]['LOO, rule chosen inside'] = cs
            drift[name]['LOO, rule chosen inside'] = fs.drift(cs, i)
    print(f'fits done in {time.perf_counter() - t0:.0f} s', file=sys.stderr)
    res = {}
    for i, (name, rec) in enumerate(trials):
        res[name] = {}
        for v in variants:
            g = corr[name][v].apply(rec.gyro)
            res[name][v] = {}
            for fname, fn in filters:
                q = fn(rec.t, g, rec.accel)
                res[name][v][fname] = orientation_errors(q, rec.gt_q, body_alignment=True,
                                                         mask=rec.mask).row()
        print(f'{name} [{time.perf_counter() - t0:.0f} s]', file=sys.stderr)
    print('# BROAD, gyro correction fitted on the other trials (leave-one-trial-out)\n')
    print('Corrections (K diagonal - 1 in %; non-orthogonality; rotation gyro -> optical '
          'body), default rule:\n')
    print('| held out | K (default rule) | rule chosen inside | K (rule chosen inside) |')
    print('|---|---|---|---|')
    for name, _ in trials:
        cs = corr[name].get('LOO, rule chosen inside')
        r = rules.get(name)
        print(f'| {name} | {corr[name]["LOO, default rule"].describe()} | '
              + (f'{r["window"]:g} s, {r["components"]} | {cs.describe()}' if r else ' | ')
              + ' |')
    print('\nHeading drift of the integrated gyro (no filter), deg RMS: '
          + ', '.join(f'{v} {np.mean([drift[nm][v] for nm, _ in trials]):.2f}'
                      for v in variants) + '\n')
    for fname, _ in filters:
        print(f'\n## {fname}\n')
        print('| trial | ' + ' | '.join(variants) + ' |')
        print('|---|' + '---|' * len(variants))
        for name, _ in trials:
            print(f'| {name} | ' + ' | '.join(fmt(res[name][v][fname]) for v in variants)
                  + ' |')
        means = [np.mean([res[nm][v][fname] for nm, _ in trials], axis=0) for v in variants]
        print('| **mean** | ' + ' | '.join(f'**{fmt(m)}**' for m in means) + ' |')
    print('\n## Means over the trials (total/inclination/heading)\n')
    print('| filter | ' + ' | '.join(variants) + ' |')
    print('|---|' + '---|' * len(variants))
    for fname, _ in filters:
        means = [np.mean([res[nm][v][fname] for nm, _ in trials], axis=0) for v in variants]
        print(f'| {fname} | ' + ' | '.join(fmt(m) for m in means) + ' |')
    if out_json:
        with open(out_json, 'w') as f:
            json.dump({'results': res, 'rules': rules,
                       'corrections': {nm: {v: c.K.tolist() for v, c in cv.items()}
                                       for nm, cv in corr.items()},
                       'drift': drift}, f, indent=1)
    print(f'\n{time.perf_counter() - t0:.0f} s', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
