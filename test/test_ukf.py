"""The UKF core: accuracy on synthetic and real data, the reference/kernel equality,
robustness, the batch API contract."""

import os

import numpy as np
import pytest
from conftest import DATA

from orientrack_ros.core import OrientrackError, estimate_orientation
from orientrack_ros.core import _kernel as K
from orientrack_ros.core import quaternion as quat
from orientrack_ros.core.metrics import orientation_errors
from orientrack_ros.core.ukf import OrientationUKF, UKFParams, initial_state
from orientrack_ros.io.synth import SynthConfig, imu_samples


@pytest.fixture(scope='module')
def synth():
    return imu_samples(SynthConfig(duration=30.0, imu_rate=200.0, seed=3))


def test_batch_api_shapes_units_and_unit_norm(synth):
    d = synth
    q, cov = estimate_orientation(d['t'], d['gyro'], d['accel'], return_covariance=True)
    assert q.shape == (d['t'].shape[0], 4) and cov.shape == (d['t'].shape[0], 3, 3)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), atol=1e-15)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_accuracy_on_synthetic_data_beats_gyro_integration(synth):
    d = synth
    q = estimate_orientation(d['t'], d['gyro'], d['accel'])
    err = orientation_errors(q, d['q'])
    assert err.total < 2.0, err
    assert err.inclination < 0.5, err


def test_learns_the_gyro_bias(synth):
    d = synth
    _, bias = estimate_orientation(d['t'], d['gyro'], d['accel'], return_bias=True)
    np.testing.assert_allclose(bias, d['bias'][-1], atol=3e-3)


def test_compiled_kernel_equals_numpy_reference(synth):
    d = synth
    n = 1500
    a = estimate_orientation(d['t'][:n], d['gyro'][:n], d['accel'][:n])
    b = estimate_orientation(d['t'][:n], d['gyro'][:n], d['accel'][:n], implementation='numpy')
    np.testing.assert_allclose(a, b, atol=1e-10)
    for kw in ({'estimate_bias': False}, {'gyro_rate_noise': 0.0, 'accel_activity': 0.0}):
        a2 = estimate_orientation(d['t'][:n], d['gyro'][:n], d['accel'][:n], **kw)
        b2 = estimate_orientation(d['t'][:n], d['gyro'][:n], d['accel'][:n],
                                  implementation='numpy', **kw)
        np.testing.assert_allclose(a2, b2, atol=1e-10)
    # the adaptive terms are on by default: they change the result
    assert np.max(np.abs(a2 - a)) > 1e-6


def test_heading_is_untouched_by_accelerometer_corrections():
    # at rest, level, yaw 0, but the accelerometer reports a tilt: the correction must
    # change roll/pitch only
    cfg = UKFParams()
    f = OrientationUKF(cfg)
    t = np.arange(200) * 0.01
    g = np.zeros((200, 3))
    a = np.tile([0.0, 0.0, 9.80665], (200, 1))
    f.initialise(initial_state(t, g, a, cfg))
    q0 = f.q.copy()
    target = quat.from_euler([0.2, -0.1, 0.0])
    tilted = quat.rotate_inverse(target, [0.0, 0.0, 9.80665])
    for _ in range(3000):   # the accel low-pass (accel_tau 3 s) has to follow first
        f.step(0.01, np.zeros(3), tilted)
    up = quat.rotate_inverse(f.q, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(up, tilted / 9.80665, atol=2e-3)
    # the world-frame change is a rotation about a horizontal axis: no z component
    delta = quat.multiply(f.q, quat.conjugate(q0))
    assert abs(delta[2]) < 1e-6


def test_start_in_motion_uses_fallback_and_converges():
    d = imu_samples(SynthConfig(duration=20.0, still_time=0.0, seed=5))
    init = initial_state(d['t'], d['gyro'], d['accel'], UKFParams())
    assert not init.at_rest
    q = estimate_orientation(d['t'], d['gyro'], d['accel'])
    ang = np.degrees(quat.angle_between(q, d['q']))
    # after a few seconds the tilt is right
    err = orientation_errors(q[1000:], d['q'][1000:])
    assert err.inclination < 1.5, err
    assert np.all(np.isfinite(ang))


def moving_start(linear_accel, seed=1):
    """60 s of a turning, swaying IMU at 200 Hz that is never at rest; gyro bias set."""
    rng = np.random.default_rng(seed)
    t = np.arange(12000) / 200.0

    def rpy(t):
        return np.stack([0.3 * np.sin(0.5 * t), 0.2 * np.sin(0.37 * t + 1), 0.4 * t], -1)
    q = quat.from_euler(rpy(t))
    h = 1e-4
    w = quat.to_rotvec(quat.multiply(quat.conjugate(quat.from_euler(rpy(t - h))),
                                     quat.from_euler(rpy(t + h)))) / (2 * h)
    gyro = w + rng.normal(0, 0.005, w.shape) + [0.005, -0.004, 0.003]
    accel = quat.rotate_inverse(q, [0.0, 0.0, 9.80665] + linear_accel(t))
    return t, gyro, accel + rng.normal(0, 0.05, accel.shape), q


@pytest.mark.parametrize('case', ['vibration', 'swaying'])
def test_start_in_motion_under_vibration_or_swaying_finds_the_tilt(case):
    # e.g. a robot whose motors already run, or a hand-held start: the first samples are
    # far from gravity, so the start averages the accelerometer in a frame turning with
    # the gyro (and the low-pass starts from that average, not from one sample)
    if case == 'vibration':
        def lin(t):
            return np.stack([15 * np.sin(2 * np.pi * 30 * t), 10 * np.sin(2 * np.pi * 23 * t + 1),
                             12 * np.sin(2 * np.pi * 41 * t)], -1)
    else:
        def lin(t):
            return np.stack([6 * np.sin(2 * np.pi * 1.5 * t + 1.3),
                             4 * np.sin(2 * np.pi * 1.1 * t + 2.6), 0 * t], -1)
    t, gyro, accel, q_true = moving_start(lin)
    assert not initial_state(t, gyro, accel, UKFParams()).at_rest
    q = estimate_orientation(t, gyro, accel)
    first = orientation_errors(q[:2000], q_true[:2000])        # the first 10 s
    whole = orientation_errors(q, q_true)
    # before: 21 deg (vibration) and 21 deg (swaying) of inclination in the first 10 s
    assert first.inclination < (1.0 if case == 'vibration' else 2.5), first
    assert whole.inclination < 1.5 and whole.total < 10.0, whole


def rotating_imu(rate, linear_accel, scale=0.0, seconds=60.0, seed=2):
    """An IMU at 200 Hz, at rest for 2 s, then turning at body rate ``rate(t)`` (N, 3)
    while its centre accelerates by ``linear_accel(t)`` (N, 3, world); the gyro reads
    ``1 + scale`` times the true rate, plus noise and a bias."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * 200)) / 200.0
    moving = (t > 2.0)[:, None]
    w = rate(t) * moving
    q = np.empty((t.size, 4))
    q[0] = (0.0, 0.0, 0.0, 1.0)
    for k in range(1, t.size):
        q[k] = quat.normalize(quat.multiply(
            q[k - 1], quat.from_rotvec(0.5 * (w[k - 1] + w[k]) / 200.0)))
    accel = quat.rotate_inverse(q, [0.0, 0.0, 9.80665] + linear_accel(t) * moving)
    gyro = w * (1.0 + scale) + rng.normal(0, 0.003, w.shape) + [0.004, -0.003, 0.002]
    return t, gyro, accel + rng.normal(0, 0.03, accel.shape), q


def test_back_and_forth_acceleration_is_distrusted_and_the_tilt_kept():
    # a cart or a hand carrying the IMU back and forth (0.45-0.7 Hz, 2-3 m/s^2) while it
    # turns slowly: what the accel low-pass lets through is measured (accel_activity)
    # and the accelerometer trusted less while it lasts
    def rate(t):
        return np.stack([0.15 * np.sin(0.4 * t), 0.12 * np.cos(0.3 * t), 0.2 + 0 * t], -1)

    def lin(t):
        return np.stack([3.0 * np.sin(2 * np.pi * 0.7 * t),
                         2.0 * np.sin(2 * np.pi * 0.45 * t + 1), 0 * t], -1)
    t, gyro, accel, q_true = rotating_imu(rate, lin)
    score = t > 5.0
    on = orientation_errors(estimate_orientation(t, gyro, accel), q_true, mask=score)
    off = orientation_errors(estimate_orientation(t, gyro, accel, accel_activity=0.0),
                             q_true, mask=score)
    assert on.inclination < 0.75 * off.inclination, (on, off)
    # and at rest it costs nothing: the same tilt as without the term
    still = lambda t: np.zeros((t.size, 3))    # noqa: E731
    t, gyro, accel, q_true = rotating_imu(still, still, seconds=20.0)
    a = estimate_orientation(t, gyro, accel)
    b = estimate_orientation(t, gyro, accel, accel_activity=0.0)
    assert np.degrees(np.max(quat.angle_between(a, b))) < 0.05


def test_fast_turns_with_a_gyro_scale_error_keep_the_tilt():
    # a gyro 1 % off turning at up to 4 rad/s: the error it makes grows with the rate,
    # and so does the process noise (gyro_rate_noise), so gravity pulls the tilt back
    def rate(t):
        return np.stack([2.0 * np.sin(0.9 * t), 1.5 * np.cos(0.7 * t), 3.0 + 0 * t], -1)
    t, gyro, accel, q_true = rotating_imu(rate, lambda t: np.zeros((t.size, 3)), scale=0.01)
    score = t > 5.0
    on = orientation_errors(estimate_orientation(t, gyro, accel), q_true, mask=score)
    off = orientation_errors(estimate_orientation(t, gyro, accel, gyro_rate_noise=0.0),
                             q_true, mask=score)
    # 4.05 against 4.42 deg: most of what is left is the accel low-pass, whose frame turns
    # with the same wrong gyro (over accel_tau it lags by the error built up)
    assert on.inclination < 0.95 * off.inclination, (on, off)


def test_frozen_gyro_is_detected_and_not_integrated():
    d = imu_samples(SynthConfig(duration=20.0, seed=9, translation_m=0.05))
    g = d['gyro'].copy()
    i0, i1 = 1200, 1600   # 2 s frozen while the board moves
    g[i0:i1] = g[i0] * 0 + np.array([0.2, 0.15, 0.14])
    rng = np.random.default_rng(0)
    acc = d['accel'].copy()
    acc[i0:i1] += rng.normal(0, 0.4, (i1 - i0, 3))   # hand motion seen by the accel
    f = OrientationUKF(UKFParams())
    f.initialise(initial_state(d['t'], g, acc, UKFParams()))
    frozen = 0
    for k in range(1, d['t'].shape[0]):
        if f.step(d['t'][k] - d['t'][k - 1], g[k], acc[k]) & K.F_FROZEN:
            frozen += 1
    assert frozen > 0.8 * (i1 - i0)
    # not flagged on the clean recording
    f2 = OrientationUKF(UKFParams())
    f2.initialise(initial_state(d['t'], d['gyro'], d['accel'], UKFParams()))
    clean = sum(bool(f2.step(d['t'][k] - d['t'][k - 1], d['gyro'][k], d['accel'][k]) & K.F_FROZEN)
                for k in range(1, d['t'].shape[0]))
    assert clean == 0


def test_bad_arguments_name_the_argument():
    t = np.arange(10) * 0.01
    g = np.zeros((10, 3))
    a = np.tile([0, 0, 9.81], (10, 1))
    with pytest.raises(OrientrackError, match='gyro must have shape'):
        estimate_orientation(t, g[:, :2], a)
    with pytest.raises(OrientrackError, match='accel contains NaN'):
        estimate_orientation(t, g, np.where(a == 0, np.nan, a))
    with pytest.raises(OrientrackError, match='t must not decrease'):
        estimate_orientation(t[::-1], g, a)
    with pytest.raises(OrientrackError, match='unknown UKF parameter'):
        estimate_orientation(t, g, a, gyro_nosie=1.0)
    with pytest.raises(OrientrackError, match='accel_noise must be > 0'):
        estimate_orientation(t, g, a, accel_noise=-1.0)
    with pytest.raises(OrientrackError, match='gyro_rate_noise must be >= 0'):
        estimate_orientation(t, g, a, gyro_rate_noise=-0.01)
    with pytest.raises(OrientrackError, match='accel_activity must be a finite number'):
        estimate_orientation(t, g, a, accel_activity=float('inf'))
    estimate_orientation(t, g, a, gyro_rate_noise=0.0, accel_activity=0.0)   # 0: off
    f = OrientationUKF()
    with pytest.raises(OrientrackError, match='not initialised'):
        f.step(0.01, np.zeros(3), np.zeros(3))


def test_duplicate_stamps_are_skipped_not_integrated(synth):
    d = synth
    t = d['t'][:400].copy()
    t[200] = t[199]
    q = estimate_orientation(t, d['gyro'][:400], d['accel'][:400])
    np.testing.assert_array_equal(q[200], q[199])


def test_empty_input_gives_empty_output():
    q = estimate_orientation(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
    assert q.shape == (0, 4)


ESE = os.path.join(DATA, 'ese650')


@pytest.mark.skipif(not os.path.isdir(ESE), reason=f'real data not found at {ESE}')
def test_real_ese650_set_calibrated_on_the_others():
    from orientrack_ros.core.calibration import fit_calibration
    from orientrack_ros.io.datasets import ese650_fitset, load_ese650
    fit = [ese650_fitset(f'{ESE}/imu/imuRaw{i}.mat', f'{ESE}/vicon/viconRot{i}.mat')
           for i in (1, 2, 4, 5)]
    cal = fit_calibration(fit)
    # the README's per-axis gyro scale errors, found by the fit
    np.testing.assert_allclose(np.diag(cal.gyro_matrix), [0.91, 0.95, 1.04], atol=0.02)
    rec = load_ese650(f'{ESE}/imu/imuRaw3.mat', cal)
    assert 0.0 <= rec.clock_offset <= 0.03
    gt = rec.ground_truth_at_imu()
    err = orientation_errors(estimate_orientation(rec.t, rec.gyro, rec.accel), gt)
    assert err.total < 2.0, err


BROAD = os.path.join(DATA, 'broad', '24_disturbed_tapping_A.mat')


@pytest.mark.skipif(not os.path.isfile(BROAD), reason=f'real data not found at {BROAD}')
def test_real_broad_trial():
    from orientrack_ros.io.datasets import load_broad
    rec = load_broad(BROAD)
    q = estimate_orientation(rec.t, rec.gyro, rec.accel)
    err = orientation_errors(q, rec.gt_q, body_alignment=True, mask=rec.mask)
    assert err.total < 2.0, err
