"""Quaternion algebra against SciPy's Rotation as the oracle."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from orientrack_ros.core import quaternion as quat
from orientrack_ros.core.errors import OrientrackError


@pytest.fixture
def rots():
    return Rotation.random(200, random_state=7), Rotation.random(200, random_state=8)


def same_rotation(p, q, tol=1e-9):
    return np.all(quat.angle_between(p, q) < tol)


def test_multiply_matches_scipy_composition(rots):
    r, s = rots
    assert same_rotation(quat.multiply(r.as_quat(), s.as_quat()), (r * s).as_quat())


def test_rotate_and_matrix_match_scipy(rots):
    r, _ = rots
    v = np.random.default_rng(1).normal(size=(200, 3))
    np.testing.assert_allclose(quat.rotate(r.as_quat(), v), r.apply(v), atol=1e-12)
    np.testing.assert_allclose(quat.rotate_inverse(r.as_quat(), v), r.inv().apply(v), atol=1e-12)
    np.testing.assert_allclose(quat.to_matrix(r.as_quat()), r.as_matrix(), atol=1e-12)
    assert same_rotation(quat.from_matrix(r.as_matrix()), r.as_quat())


def test_rotvec_round_trip_and_scipy(rots):
    r, _ = rots
    np.testing.assert_allclose(quat.to_rotvec(r.as_quat()), r.as_rotvec(), atol=1e-9)
    assert same_rotation(quat.from_rotvec(r.as_rotvec()), r.as_quat())
    tiny = np.array([[1e-12, -2e-12, 3e-12]])
    np.testing.assert_allclose(quat.to_rotvec(quat.from_rotvec(tiny)), tiny, atol=1e-20)


def test_one_quaternion_gives_what_the_batch_gives(rots):
    """The scalar path for a single (4,) quaternion agrees with the vectorised one."""
    r, s = rots
    p, q = r.as_quat(), s.as_quat()
    p[::3] *= -1.0                         # w < 0 too
    v = r.as_rotvec()
    v[:5] *= 1e-10                         # the series branch
    q[:5] = quat.from_rotvec(v[:5])
    pairs = [(quat.normalize, (p * 3.0,)), (quat.multiply, (p, q)), (quat.to_matrix, (p,)),
             (quat.from_rotvec, (v,)), (quat.to_rotvec, (q,)), (quat.angle_between, (p, q))]
    for fn, args in pairs:
        batch = fn(*args)
        for k in range(len(p)):
            np.testing.assert_allclose(fn(*(a[k] for a in args)), batch[k], rtol=1e-12,
                                       atol=1e-15, err_msg=fn.__name__)


def test_euler_is_zyx_like_scipy(rots):
    r, _ = rots
    rpy = quat.to_euler(r.as_quat())
    np.testing.assert_allclose(rpy[:, ::-1], r.as_euler('ZYX'), atol=1e-9)
    assert same_rotation(quat.from_euler(rpy), r.as_quat())


def test_q_and_minus_q_are_the_same_orientation(rots):
    r, _ = rots
    q = r.as_quat()
    assert np.all(quat.angle_between(q, -q) < 1e-12)
    np.testing.assert_allclose(quat.to_rotvec(-q), quat.to_rotvec(q), atol=1e-12)


def test_slerp_midpoint_and_ends(rots):
    r, s = rots
    p, q = r.as_quat(), s.as_quat()
    assert same_rotation(quat.slerp(p, q, 0.0), p)
    assert same_rotation(quat.slerp(p, q, 1.0), q)
    mid = quat.slerp(p, q, 0.5)
    np.testing.assert_allclose(quat.angle_between(p, mid), quat.angle_between(mid, q), atol=1e-9)


def test_tilt_from_accel_points_body_up_along_specific_force():
    a = np.array([[0.3, -2.0, 9.0], [0.0, 0.0, 9.81], [-9.0, 1.0, 0.5]])
    q = quat.tilt_from_accel(a)
    up = quat.rotate_inverse(q, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(up, a / np.linalg.norm(a, axis=1, keepdims=True), atol=1e-12)
    np.testing.assert_allclose(quat.to_euler(q)[:, 2], 0.0, atol=1e-12)


def test_bad_inputs_raise_project_error():
    with pytest.raises(OrientrackError, match='zero quaternion'):
        quat.normalize(np.zeros(4))
    with pytest.raises(OrientrackError, match=r'shape \(\.\.\., 4\)'):
        quat.as_quat(np.zeros(3))
    with pytest.raises(OrientrackError, match='zero vector'):
        quat.tilt_from_accel(np.zeros(3))
    with pytest.raises(OrientrackError, match=r'\(\.\.\., 3, 3\)'):
        quat.from_matrix(np.zeros((2, 3)))
