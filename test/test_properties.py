"""Property-based tests of the core (hypothesis): any rotation, rate, dt and noise."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from orientrack_ros.core import OrientationUKF, UKFParams, estimate_orientation
from orientrack_ros.core import quaternion as quat
from orientrack_ros.core.errors import OrientrackError
from orientrack_ros.core.panorama import Camera, Mosaic
from orientrack_ros.core.sync import OrientationBuffer

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
unit_quats = arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(
    lambda v: np.linalg.norm(v) > 0.1).map(lambda v: v / np.linalg.norm(v))
SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(q=unit_quats, p=unit_quats)
def test_quaternion_algebra_invariants(q, p):
    r = quat.multiply(q, p)
    assert np.linalg.norm(r) == pytest.approx(1.0)
    assert quat.angle_between(r, r) == pytest.approx(0.0, abs=1e-6)
    back = quat.from_rotvec(quat.to_rotvec(q))
    assert quat.angle_between(back, q) == pytest.approx(0.0, abs=1e-6)
    m = quat.to_matrix(q)
    assert np.allclose(m @ m.T, np.eye(3), atol=1e-9)
    assert quat.angle_between(quat.from_matrix(m), q) < 1e-6


@SETTINGS
@given(q0=unit_quats, rate=arrays(np.float64, 3, elements=st.floats(-20, 20)),
       dt=st.floats(1e-4, 0.2), noise=st.floats(0, 2.0), accel_scale=st.floats(0.0, 5.0),
       seed=st.integers(0, 2 ** 16))
def test_filter_state_stays_valid_for_any_motion(q0, rate, dt, noise, accel_scale, seed):
    rng = np.random.default_rng(seed)
    f = OrientationUKF(UKFParams(init_duration=0.0))
    n = 60
    g = np.tile(rate, (n, 1)) + rng.normal(0, noise + 1e-9, (n, 3))
    a = quat.rotate_inverse(np.tile(q0, (n, 1)), np.array([0, 0, 9.81])) * accel_scale \
        + rng.normal(0, noise + 1e-9, (n, 3))
    from orientrack_ros.core.ukf import initial_state
    t = np.arange(n) * dt
    f.initialise(initial_state(t[:2], g[:2], a[:2] + np.array([0, 0, 1e-3]), f.params))
    for k in range(1, n):
        f.step(dt, g[k], a[k])
        assert np.all(np.isfinite(f.q)) and np.linalg.norm(f.q) == pytest.approx(1.0, abs=1e-9)
        assert np.all(np.isfinite(f.P))
        assert np.allclose(f.P, f.P.T, atol=1e-12)
        assert np.linalg.eigvalsh(f.P).min() > 0


@SETTINGS
@given(n=st.integers(3, 60), dt=st.floats(1e-3, 0.05), seed=st.integers(0, 2 ** 16))
def test_batch_api_returns_unit_quaternions_and_spd_covariance(n, dt, seed):
    rng = np.random.default_rng(seed)
    t = 1.0 + np.arange(n) * dt
    q, cov = estimate_orientation(t, rng.normal(0, 1, (n, 3)),
                                  rng.normal(0, 3, (n, 3)) + [0, 0, 9.81],
                                  return_covariance=True)
    assert q.shape == (n, 4) and cov.shape == (n, 3, 3)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.allclose(cov, np.transpose(cov, (0, 2, 1)))
    assert np.linalg.eigvalsh(cov).min() > 0


@pytest.mark.parametrize('bad, name', [
    (dict(t=np.zeros((5, 2))), 't'), (dict(gyro=np.zeros((5, 2))), 'gyro'),
    (dict(accel=np.zeros((4, 3))), 'accel'), (dict(t=np.array([0, 1, 0.5, 2, 3.0])), 't'),
    (dict(gyro=np.full((5, 3), np.nan)), 'gyro')])
def test_malformed_arrays_raise_the_project_error_naming_the_argument(bad, name):
    args = dict(t=np.arange(5) * 0.01, gyro=np.zeros((5, 3)), accel=np.tile([0, 0, 9.81], (5, 1)))
    args.update(bad)
    with pytest.raises(OrientrackError, match=name):
        estimate_orientation(args['t'], args['gyro'], args['accel'])


@SETTINGS
@given(stamps=st.lists(st.floats(0, 100), min_size=1, max_size=50), probe=finite)
def test_orientation_buffer_never_returns_an_invalid_quaternion(stamps, probe):
    b = OrientationBuffer(span=1e9, max_gap=1e9)
    for k, t in enumerate(sorted(set(stamps))):
        b.add(t, quat.from_euler([0.0, 0.0, 0.1 * k]))
    q, why = b.at(probe)
    if q is None:
        assert why in ('too_old', 'not_yet', 'empty', 'gap')
    else:
        assert np.linalg.norm(q) == pytest.approx(1.0)


@SETTINGS
@given(q=unit_quats)
def test_mosaic_paints_only_inside_the_canvas_and_within_the_frame_footprint(q):
    m = Mosaic(256, 128, blend='feather')
    cam = Camera.from_hfov(64, 48, 60.0)
    n = m.add(np.full((48, 64, 3), 77, np.uint8), q, cam)
    cov = m.coverage()
    assert n == int(cov.sum())
    assert 0 < cov.mean() < 0.2                          # a 60-degree frame, not the sphere
    img, _ = m.render()
    assert np.all(img[cov] == 77) and np.all(img[~cov] == 0)
