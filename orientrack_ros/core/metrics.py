"""Orientation error metrics against ground truth (degrees).

Definitions, used by ``orientrack evaluate`` and the benchmarks (after the BROAD
benchmark, Laidig et al. 2021):

* the error rotation in the world frame ``d = q_gt * conj(q_est')``, where ``q_est'`` is
  the estimate after alignment: ``q_est' = h * q_est * c``, ``h`` a constant rotation
  about world z (the heading of a 6-D filter is unobservable, so its offset is
  removed) and ``c`` an optional constant body-frame rotation (the IMU and the
  motion-capture body frames differ);
* **total** error: the rotation angle of ``d``;
* **heading** error: the angle of the rotation about world z in the decomposition
  ``d = d_heading * d_inclination``;
* **inclination** error: the angle of ``d_inclination`` (a rotation about a horizontal
  axis), i.e. the error of the estimated vertical;
* each reported as the RMS over the valid samples.
"""

from dataclasses import dataclass

import numpy as np

from . import quaternion as quat
from .errors import OrientrackError


@dataclass
class ErrorReport:
    """RMS errors in degrees and the alignment used."""

    total: float
    inclination: float
    heading: float
    n: int
    heading_offset: float          #: rad, removed rotation about world z
    body_alignment: np.ndarray     #: (4,) removed body-frame rotation (identity if none)

    def row(self):
        """(total, inclination, heading) as a tuple."""
        return (self.total, self.inclination, self.heading)


def error_angles(q_est, q_gt):
    """Per-sample (total, inclination, heading) error angles in rad, shape (N, 3)."""
    d = quat.multiply(q_gt, quat.conjugate(q_est))
    d = np.where(d[..., 3:4] < 0, -d, d)
    total = 2.0 * np.arctan2(np.linalg.norm(d[..., :3], axis=-1), d[..., 3])
    heading = 2.0 * np.arctan2(d[..., 2], d[..., 3])
    heading = np.abs((heading + np.pi) % (2 * np.pi) - np.pi)
    # d_heading^-1 * d: the remaining rotation about a horizontal axis
    hz = np.arctan2(d[..., 2], d[..., 3])
    h = np.stack([np.zeros_like(hz), np.zeros_like(hz), np.sin(hz), np.cos(hz)], -1)
    incl_q = quat.multiply(quat.conjugate(h), d)
    incl = 2.0 * np.arctan2(np.linalg.norm(incl_q[..., :3], axis=-1), np.abs(incl_q[..., 3]))
    return np.stack([total, incl, heading], axis=-1)


def _heading_of(d):
    return 2.0 * np.arctan2(d[..., 2], d[..., 3])


def _mean_quat(qs):
    """Chordal mean of unit quaternions (largest eigenvector of sum q q^T)."""
    m = qs.T @ qs
    w, v = np.linalg.eigh(m)
    return quat.normalize(v[:, -1])


def align(q_est, q_gt, body=False, iterations=5):
    """Find the heading offset (and body rotation if ``body``) mapping q_est onto q_gt.

    :returns: ``(heading_rad, c)`` with ``c`` (4,) the body-frame rotation.
    """
    c = np.array([0.0, 0.0, 0.0, 1.0])
    yaw = 0.0
    for _ in range(iterations if body else 1):
        est_c = quat.multiply(q_est, c)
        d = quat.multiply(q_gt, quat.conjugate(est_c))
        hd = _heading_of(d)
        yaw = float(np.arctan2(np.mean(np.sin(hd)), np.mean(np.cos(hd))))
        if not body:
            break
        h = np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
        # c = mean of conj(h * q_est) * q_gt
        rel = quat.multiply(quat.conjugate(quat.multiply(h, q_est)), q_gt)
        c = _mean_quat(rel)
    return yaw, c


def orientation_errors(q_est, q_gt, body_alignment=False, mask=None):
    """RMS errors of estimates against ground truth after alignment.

    :param q_est: (N, 4) estimates (x, y, z, w).
    :param q_gt: (N, 4) ground truth at the same instants; rows with NaN are skipped.
    :param body_alignment: also remove a constant body-frame rotation.
    :param mask: optional (N,) bool, samples to score.
    :returns: :class:`ErrorReport` in degrees.
    :raises OrientrackError: shapes differ or no valid sample remains.
    """
    q_est = np.asarray(q_est, dtype=float)
    q_gt = np.asarray(q_gt, dtype=float)
    if q_est.shape != q_gt.shape or q_est.ndim != 2 or q_est.shape[1] != 4:
        raise OrientrackError(
            f'q_est and q_gt must both have shape (N, 4), got {q_est.shape!r} and {q_gt.shape!r}')
    valid = np.all(np.isfinite(q_gt), axis=1) & np.all(np.isfinite(q_est), axis=1)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    if not np.any(valid):
        raise OrientrackError('no valid sample to score')
    e, g = q_est[valid], quat.normalize(q_gt[valid])
    yaw, c = align(e, g, body=body_alignment)
    h = np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
    aligned = quat.multiply(quat.multiply(h, e), c)
    ang = np.degrees(error_angles(aligned, g))
    rms = np.sqrt(np.mean(ang ** 2, axis=0))
    return ErrorReport(total=float(rms[0]), inclination=float(rms[1]), heading=float(rms[2]),
                       n=int(valid.sum()), heading_offset=yaw, body_alignment=c)
