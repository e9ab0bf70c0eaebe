"""The offline smoother (estimate_orientation(..., smooth=True)): compiled/reference
equality, accuracy against the causal filter, frozen-gyro stretches, the API."""

import os

import numpy as np
import pytest
from conftest import DATA

from orientrack_ros.core import estimate_orientation
from orientrack_ros.core.metrics import orientation_errors
from orientrack_ros.core.ukf import filter_and_smooth
from orientrack_ros.io.synth import SynthConfig, imu_samples


@pytest.fixture(scope='module')
def synth():
    return imu_samples(SynthConfig(duration=30.0, imu_rate=200.0, seed=3))


def frozen_recording():
    """20 s moving board whose gyro freezes for 2 s (ESE 650's fault), with ground truth."""
    d = imu_samples(SynthConfig(duration=20.0, seed=9, translation_m=0.05))
    g = d['gyro'].copy()
    i0, i1 = 1200, 1600
    g[i0:i1] = np.array([0.2, 0.15, 0.14])
    acc = d['accel'].copy()
    acc[i0:i1] += np.random.default_rng(0).normal(0, 0.4, (i1 - i0, 3))
    return d, g, acc, i0, i1


def test_compiled_smoother_equals_numpy_reference(synth):
    d = synth
    n = 800
    t, g, a = d['t'][:n], d['gyro'][:n], d['accel'][:n]
    for kw in ({}, {'estimate_bias': False}, {'gyro_rate_noise': 0.0, 'accel_activity': 0.0}):
        qa, ca = estimate_orientation(t, g, a, smooth=True, return_covariance=True, **kw)
        qb, cb = estimate_orientation(t, g, a, smooth=True, return_covariance=True,
                                      implementation='numpy', **kw)
        np.testing.assert_allclose(qa, qb, atol=1e-10)
        np.testing.assert_allclose(ca, cb, atol=1e-12)
    # the frozen-gyro model and skipped (duplicate) stamps take their own branches
    d2, g2, a2, i0, _ = frozen_recording()
    sl = slice(i0 - 300, i0 + 200)
    t2 = d2['t'][sl].copy()
    t2[100] = t2[99]
    qa = estimate_orientation(t2, g2[sl], a2[sl], smooth=True)
    qb = estimate_orientation(t2, g2[sl], a2[sl], smooth=True, implementation='numpy')
    np.testing.assert_allclose(qa, qb, atol=1e-10)
    np.testing.assert_array_equal(qa[100], qa[99])


def test_smoothing_is_more_accurate_than_the_causal_filter(synth):
    d = synth
    fq, sq = filter_and_smooth(d['t'], d['gyro'], d['accel'])
    np.testing.assert_array_equal(fq, estimate_orientation(d['t'], d['gyro'], d['accel']))
    np.testing.assert_array_equal(sq, estimate_orientation(d['t'], d['gyro'], d['accel'],
                                                           smooth=True))
    ef, es = orientation_errors(fq, d['q']), orientation_errors(sq, d['q'])
    assert es.inclination < 0.9 * ef.inclination, (ef, es)
    assert es.total < ef.total, (ef, es)
    # the last sample has no future: the smoother's forward pass is its estimate there,
    # which differs from the causal filter's only through the accel low-pass (two-sided:
    # one-sided at the last sample, half of it the raw accel)
    end = orientation_errors(sq[-1:], fq[-1:])
    assert end.inclination < 2.0 and end.heading < 0.5, end
    # the smoothed covariance is no larger than the filtered one
    _, cf = estimate_orientation(d['t'], d['gyro'], d['accel'], return_covariance=True)
    _, cs = estimate_orientation(d['t'], d['gyro'], d['accel'], return_covariance=True,
                                 smooth=True)
    tr_f, tr_s = np.trace(cf, axis1=1, axis2=2), np.trace(cs, axis1=1, axis2=2)
    # (the smoother's forward pass weighs its accel by its own low-pass's deviation
    # from g, so near the end, where nothing follows, it may be a hair above the causal)
    assert np.all(tr_s <= tr_f * 1.01)
    # roll and pitch (world x, y) are where the future accel helps: half the variance
    tilt_f, tilt_s = cf[:, 0, 0] + cf[:, 1, 1], cs[:, 0, 0] + cs[:, 1, 1]
    assert np.median(tilt_s / tilt_f) < 0.7


def test_frozen_gyro_stretch_is_smoothed_with_the_filter_model_not_the_frozen_rate():
    d, g, acc, i0, i1 = frozen_recording()
    fq, sq = filter_and_smooth(d['t'], g, acc)
    # the frozen rate claims ~0.29 rad/s for 2 s (33 deg): integrating it backward
    # would tilt the estimate by tens of degrees; the smoother must beat the filter
    ef = orientation_errors(fq, d['q'], mask=np.arange(len(fq)) >= i0)
    es = orientation_errors(sq, d['q'], mask=np.arange(len(sq)) >= i0)
    assert es.inclination < ef.inclination, (ef, es)
    during = np.zeros(len(fq), bool)
    during[i0:i1] = True
    ef, es = (orientation_errors(q, d['q'], mask=during) for q in (fq, sq))
    assert es.inclination < ef.inclination and es.inclination < 7.0, (ef, es)


def test_smoothing_short_and_empty_recordings():
    assert estimate_orientation(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)),
                                smooth=True).shape == (0, 4)
    t = np.arange(3) * 0.01
    q, b = estimate_orientation(t, np.zeros((3, 3)), np.tile([0, 0, 9.81], (3, 1)),
                                smooth=True, return_bias=True)
    assert q.shape == (3, 4) and b.shape == (3,)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)


ESE = os.path.join(DATA, 'ese650')


@pytest.mark.skipif(not os.path.isdir(ESE), reason=f'real data not found at {ESE}')
def test_real_ese650_smoothed_beats_causal():
    from orientrack_ros.core.calibration import fit_calibration
    from orientrack_ros.io.datasets import ese650_fitset, load_ese650
    fit = [ese650_fitset(f'{ESE}/imu/imuRaw{i}.mat', f'{ESE}/vicon/viconRot{i}.mat')
           for i in (1, 2, 4, 6)]
    rec = load_ese650(f'{ESE}/imu/imuRaw5.mat', fit_calibration(fit))   # has a gyro lock
    gt = rec.ground_truth_at_imu()
    fq, sq = filter_and_smooth(rec.t, rec.gyro, rec.accel)
    ef, es = orientation_errors(fq, gt), orientation_errors(sq, gt)
    assert es.inclination < ef.inclination, (ef, es)
    assert es.total < 4.0, es


def _cli(*args):
    import subprocess
    import sys
    exe = os.path.join(os.path.dirname(sys.executable), 'orientrack')
    return subprocess.run([exe, *map(str, args)], capture_output=True, text=True, timeout=600)


def _inclination(out, label):
    row = [r for r in out.splitlines() if r.startswith(f'| {label} |')]
    assert row, out
    return float(row[0].split('|')[3])


def test_cli_evaluate_smooth_scores_the_smoother(tmp_path):
    bag = tmp_path / 'synth'
    # the built-in default recording (40 s): on its first 20 s the smoother's tilt gain
    # (0.163 -> 0.158 deg) is below the table's rounding; over the whole 0.16 -> 0.09
    r = _cli('synth', '-o', bag, '--camera-rate', 1)
    assert r.returncode == 0, r.stderr
    causal = _cli('evaluate', bag, '--run', '--out', tmp_path / 'run')
    smooth = _cli('evaluate', bag, '--smooth', '--out', tmp_path / 'smooth')
    assert causal.returncode == 0 and smooth.returncode == 0, causal.stderr + smooth.stderr
    assert 'RTS smoother run here' in smooth.stdout
    # the synthetic heading error is the same drift either way; the tilt gains
    assert (_inclination(smooth.stdout, 'orientrack UKF + RTS smoother')
            < _inclination(causal.stdout, 'orientrack UKF')), smooth.stdout + causal.stdout
    assert (tmp_path / 'smooth' / 'orientation.png').stat().st_size > 10000
    bad = _cli('evaluate', bag, '--smooth', '--estimate', bag, '--out', tmp_path / 'bad')
    assert bad.returncode == 2 and '--smooth' in bad.stderr


def test_frozen_stretch_grows_over_stuck_neighbours_only():
    from orientrack_ros.core import _kernel as K
    from orientrack_ros.core._smoother import frozen_stretches
    n = 60
    flags = np.zeros(n, np.int64)
    flags[30:35] = K.F_FROZEN          # flagged once the window is full: 21..34 frozen
    gyro = np.random.default_rng(1).normal(0, 0.5, (n, 3))
    gyro[15:40] = [0.2, 0.15, 0.14]    # the stuck output, a little longer both ways
    gyro[38] += [0.01, 0.0, -0.01]     # within one count of it: still stuck
    plain = frozen_stretches(flags)
    assert np.array_equal(np.nonzero(plain)[0], np.arange(21, 35))
    grown = frozen_stretches(flags, gyro, 0.024)
    assert np.array_equal(np.nonzero(grown)[0], np.arange(15, 40))


def test_heading_is_held_across_a_frozen_stretch_and_tilt_kept():
    from orientrack_ros.core import quaternion as quat
    from orientrack_ros.core._smoother import heading_of, hold_heading
    rng = np.random.default_rng(4)
    n = 50
    q = quat.normalize(quat.from_rotvec(np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)))
    stretch = np.zeros(n, bool)
    stretch[20:30] = True
    h = hold_heading(q, stretch)
    np.testing.assert_allclose(h[:20], q[:20])
    up = np.array([0.0, 0.0, 1.0])
    # tilt (the body's view of the vertical) unchanged everywhere
    np.testing.assert_allclose(quat.rotate_inverse(h, up), quat.rotate_inverse(q, up),
                               atol=1e-12)
    # no heading change from the sample before the stretch to the one after
    np.testing.assert_allclose(heading_of(h[20:31]), heading_of(h[19]), atol=1e-12)
    # after the stretch: the estimate turned about the vertical as one piece
    turn = quat.multiply(h[30:], quat.conjugate(q[30:]))
    turn *= np.sign(turn[:, 3:])
    np.testing.assert_allclose(turn, np.tile(turn[0], (n - 30, 1)), atol=1e-12)
    np.testing.assert_allclose(turn[:, :2], 0.0, atol=1e-12)
    assert abs(heading_of(q[30]) - heading_of(q[19])) > 1e-3   # the test moved something


def test_strapdown_lowpass_compiled_equals_reference_and_removes_oscillation():
    from orientrack_ros.core import quaternion as quat
    from orientrack_ros.core._smoother import strapdown_lowpass
    from orientrack_ros.core.smoother_reference import strapdown_lowpass_reference
    n, dt = 2000, 0.01
    t = np.arange(n) * dt
    dts = np.diff(t, prepend=t[0])
    dts[500] = 0.0                                    # a skipped (duplicate) stamp
    gyro = np.stack([0.3 * np.sin(0.7 * t), 0.2 * np.cos(0.4 * t), 0.5 + 0 * t], 1)
    q = quat.integrate_gyro(t, gyro)
    up = quat.rotate_inverse(q, np.array([0.0, 0.0, 9.81]))
    shake = 2.0 * np.sin(2 * np.pi * 3.0 * t)[:, None] * np.array([1.0, -0.5, 0.3])
    accel = up + shake
    breaks = np.zeros(n, bool)
    breaks[1200:1300] = True
    out = np.empty((n, 3))
    strapdown_lowpass(dts, gyro, accel, np.zeros(3), 1.0, breaks, out)
    ref = strapdown_lowpass_reference(dts, gyro, accel, np.zeros(3), 1.0, breaks)
    np.testing.assert_allclose(out, ref, atol=1e-12)
    np.testing.assert_array_equal(out[breaks], accel[breaks])
    # away from the ends and the break the shaking is gone and gravity is not delayed
    sel = np.r_[300:1100, 1500:1700]
    err = np.degrees(np.arccos(np.clip(np.sum(out[sel] * up[sel], 1) / (
        np.linalg.norm(out[sel], axis=1) * 9.81), -1, 1)))
    raw = np.degrees(np.arccos(np.clip(np.sum(accel[sel] * up[sel], 1) / (
        np.linalg.norm(accel[sel], axis=1) * 9.81), -1, 1)))
    assert err.max() < 1.0 and raw.max() > 8.0, (err.max(), raw.max())
