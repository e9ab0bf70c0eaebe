"""Quaternion algebra, vectorised over leading axes.

Convention, used everywhere in orientrack_ros:

* order ``(x, y, z, w)`` -- the same as ``geometry_msgs/Quaternion`` and
  :class:`scipy.spatial.transform.Rotation`;
* Hamilton product, right-handed: ``i*j = k``;
* an orientation ``q`` maps body-frame vectors into the world frame:
  ``v_world = q * v_body * conj(q)``  (``R(q) @ v_body``);
* world frame ENU, z up (REP-103); body frame x forward, y left, z up.

Every function takes arrays of shape ``(..., 4)`` (quaternions) or
``(..., 3)`` (vectors) and broadcasts over the leading axes.
"""

import math

import numpy as np

from .errors import OrientrackError

# One quaternion (shape (4,)) takes a scalar path in the functions the mosaic calls per
# frame: numpy's per-call overhead on 0-d slices is tens of microseconds a function.


def as_quat(q, name='q'):
    """Return ``q`` as a float array of shape (..., 4), checking shape and finiteness.

    :raises OrientrackError: if the last axis is not 4 long or a value is not finite.
    """
    q = np.asarray(q, dtype=float)
    if q.shape == (4,):
        if not all(map(math.isfinite, q.tolist())):
            raise OrientrackError(f'{name} contains NaN or inf')
        return q
    if q.ndim == 0 or q.shape[-1] != 4:
        raise OrientrackError(f'{name} must have shape (..., 4), got {q.shape!r}')
    if not np.all(np.isfinite(q)):
        raise OrientrackError(f'{name} contains NaN or inf')
    return q


def normalize(q):
    """Normalise quaternions (..., 4) to unit length, with the sign making ``w >= 0``."""
    q = np.asarray(q, dtype=float)
    if q.shape == (4,):
        x, y, z, w = q.tolist()
        n = math.sqrt(x * x + y * y + z * z + w * w)
        if n == 0:
            raise OrientrackError('cannot normalise a zero quaternion')
        n = -n if w < 0 else n
        return np.array([x / n, y / n, z / n, w / n])
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise OrientrackError('cannot normalise a zero quaternion')
    q = q / n
    return np.where(q[..., 3:4] < 0, -q, q)


def multiply(p, q):
    """Hamilton product ``p * q`` of arrays (..., 4)."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    if p.shape == (4,) and q.shape == (4,):
        px, py, pz, pw = p.tolist()
        qx, qy, qz, qw = q.tolist()
        return np.array([pw * qx + px * qw + py * qz - pz * qy,
                         pw * qy - px * qz + py * qw + pz * qx,
                         pw * qz + px * qy - py * qx + pz * qw,
                         pw * qw - px * qx - py * qy - pz * qz])
    px, py, pz, pw = np.moveaxis(p, -1, 0)
    qx, qy, qz, qw = np.moveaxis(q, -1, 0)
    return np.stack([
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
        pw * qw - px * qx - py * qy - pz * qz,
    ], axis=-1)


def conjugate(q):
    """Conjugate (the inverse of a unit quaternion), shape (..., 4)."""
    q = np.asarray(q, dtype=float)
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def from_rotvec(v):
    """Exponential map: rotation vectors (..., 3) in rad to unit quaternions (..., 4)."""
    v = np.asarray(v, dtype=float)
    if v.shape == (3,):
        x, y, z = v.tolist()
        angle = math.sqrt(x * x + y * y + z * z)
        k = 0.5 - angle ** 2 / 48.0 if angle < 1e-8 else math.sin(0.5 * angle) / angle
        return np.array([x * k, y * k, z * k, math.cos(0.5 * angle)])
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a, with its series near zero
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    k = np.where(small, 0.5 - angle ** 2 / 48.0, np.sin(half) / safe)
    return np.concatenate([v * k, np.cos(half)], axis=-1)


def to_rotvec(q):
    """Logarithm map: unit quaternions (..., 4) to rotation vectors (..., 3), angle <= pi."""
    q = np.asarray(q, dtype=float)
    if q.shape == (4,):
        x, y, z, w = q.tolist()
        if w < 0:
            x, y, z, w = -x, -y, -z, -w
        s = math.sqrt(x * x + y * y + z * z)
        k = 2.0 / w if s < 1e-8 else 2.0 * math.atan2(s, w) / s
        return np.array([x * k, y * k, z * k])
    q = np.where(q[..., 3:4] < 0, -q, q)
    xyz = q[..., :3]
    s = np.linalg.norm(xyz, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:4])
    small = s < 1e-8
    k = np.where(small, 2.0 / np.where(small, q[..., 3:4], 1.0), angle / np.where(small, 1.0, s))
    return xyz * k


def rotate(q, v):
    """Rotate vectors (..., 3) by unit quaternions (..., 4): ``R(q) @ v``."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def rotate_inverse(q, v):
    """Rotate vectors (..., 3) by the inverse of unit quaternions: ``R(q).T @ v``."""
    return rotate(conjugate(q), v)


def to_matrix(q):
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    q = np.asarray(q, dtype=float)
    if q.shape == (4,):
        x, y, z, w = q.tolist()
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def from_matrix(m):
    """Convert rotation matrices (..., 3, 3) to unit quaternions (..., 4) (Shepperd)."""
    m = np.asarray(m, dtype=float)
    if m.shape[-2:] != (3, 3):
        raise OrientrackError(f'm must have shape (..., 3, 3), got {m.shape!r}')
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    tr = np.trace(flat, axis1=1, axis2=2)
    diag = np.diagonal(flat, axis1=1, axis2=2)
    choice = np.argmax(np.concatenate([diag, tr[:, None]], axis=1), axis=1)
    for i, (r, c) in enumerate(zip(flat, choice)):
        if c == 3:
            w = np.sqrt(max(1.0 + tr[i], 0.0)) * 0.5
            out[i] = [(r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w),
                      (r[1, 0] - r[0, 1]) / (4 * w), w]
        else:
            j, k = (c + 1) % 3, (c + 2) % 3
            a = np.sqrt(max(1.0 + r[c, c] - r[j, j] - r[k, k], 0.0)) * 0.5
            v = np.empty(4)
            v[c] = a
            v[j] = (r[j, c] + r[c, j]) / (4 * a)
            v[k] = (r[k, c] + r[c, k]) / (4 * a)
            v[3] = (r[k, j] - r[j, k]) / (4 * a)
            out[i] = v
    return normalize(out).reshape(m.shape[:-2] + (4,))


def to_euler(q):
    """Roll, pitch, yaw (..., 3) in rad, ZYX intrinsic (yaw about world z first)."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = np.moveaxis(q, -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def from_euler(rpy):
    """Convert roll, pitch, yaw (..., 3) in rad, ZYX intrinsic, to unit quaternions."""
    rpy = np.asarray(rpy, dtype=float)
    r, p, y = np.moveaxis(rpy * 0.5, -1, 0)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ], axis=-1)


def angle_between(p, q):
    """Rotation angle (rad) of ``conj(p) * q``, in [0, pi]: the distance of two orientations."""
    r = multiply(conjugate(p), q)
    if r.shape == (4,):
        x, y, z, w = r.tolist()
        return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), abs(w))
    return 2.0 * np.arctan2(np.linalg.norm(r[..., :3], axis=-1), np.abs(r[..., 3]))


def slerp(p, q, s):
    """Spherical interpolation from ``p`` (s=0) to ``q`` (s=1), shortest path."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    s = np.asarray(s, dtype=float)[..., None]
    d = np.sum(p * q, axis=-1, keepdims=True)
    q = np.where(d < 0, -q, q)
    rel = to_rotvec(multiply(conjugate(p), q))
    return multiply(p, from_rotvec(rel * s))


def integrate_gyro(t, gyro, q0=(0.0, 0.0, 0.0, 1.0)):
    """Orientations (N, 4) from q0 at t[0], integrating the body rates gyro (N, 3) alone.

    Each step applies the rate of the sample it starts from over the stamp difference.
    """
    t = np.asarray(t, dtype=float)
    out = np.empty((t.shape[0], 4))
    if t.shape[0] == 0:
        return out
    q = np.asarray(q0, dtype=float)
    out[0] = q
    steps = from_rotvec(np.asarray(gyro, dtype=float)[:-1] * np.diff(t)[:, None])
    for k in range(1, t.shape[0]):
        q = multiply(q, steps[k - 1])
        out[k] = q
    return normalize(out)


def tilt_from_accel(accel):
    """Orientation (..., 4) with zero yaw whose body-frame 'up' is the measured specific force.

    ``accel`` (..., 3) is REP-145 specific force: +9.81 on z when level at rest.
    Roll and pitch are exact; yaw is 0 (not observable from gravity).
    """
    a = np.asarray(accel, dtype=float)
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise OrientrackError('accel must not be a zero vector')
    a = a / n
    roll = np.arctan2(a[..., 1], a[..., 2])
    pitch = np.arctan2(-a[..., 0], np.hypot(a[..., 1], a[..., 2]))
    return from_euler(np.stack([roll, pitch, np.zeros_like(roll)], axis=-1))
