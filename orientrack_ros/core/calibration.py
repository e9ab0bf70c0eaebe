"""Calibration of raw IMU recordings (ADC counts) into SI units.

Also its fit against motion-capture ground truth.

The model, per sensor (counts ``c`` of one sample, already in x, y, z order)::

    gyro  = G @ ((c_g - bias_g) * adc_mv / gyro_mv_per_dps * pi / 180)      rad/s
    accel = A @ (sign * (c_a - zero_a) * adc_mv / accel_mv_per_g * g) + o   m/s^2

``G`` and ``A`` are the fitted scale (diagonal) or scale and misalignment (full 3x3)
matrices, ``o`` an accelerometer offset in m/s^2, ``bias_g`` the gyro bias, measured
per recording from its stationary start (``rest_duration``) when there is one. The
defaults are the ESE 650 board's datasheet values (README of ``shared/data``).
"""

import json
from dataclasses import dataclass, field, asdict

import numpy as np

from . import quaternion as quat
from .errors import OrientrackError

GRAVITY = 9.80665


def _eye():
    return np.eye(3).tolist()


@dataclass
class ImuCalibration:
    """Raw-count to SI conversion of a 6-axis IMU (defaults: ESE 650 datasheet)."""

    accel_rows: tuple = (0, 1, 2)          #: rows of the raw array holding accel x, y, z
    gyro_rows: tuple = (4, 5, 3)           #: rows holding gyro x, y, z (raw order z, x, y)
    accel_sign: tuple = (-1.0, -1.0, 1.0)  #: sign flips of the accel outputs
    adc_mv: float = 3300.0 / 1023.0        #: mV per count
    gyro_mv_per_dps: float = 3.33          #: datasheet gyro sensitivity (4x outputs)
    accel_mv_per_g: float = 300.0          #: datasheet accel sensitivity
    accel_zero: tuple = (511.0, 501.0, 512.0)   #: counts at 0 g
    gyro_bias: tuple = (373.6, 375.4, 369.6)    #: counts, used when a recording has no rest
    gyro_matrix: list = field(default_factory=_eye)   #: G, fitted
    accel_matrix: list = field(default_factory=_eye)  #: A, fitted
    accel_offset: tuple = (0.0, 0.0, 0.0)  #: o, m/s^2, fitted
    rest_duration: float = 1.0             #: s of stationary start used for the gyro bias
    rest_gyro_counts_std: float = 2.0      #: max gyro std (counts) for the start to count as rest
    time_offset: float = 0.0               #: s, ground truth stamp minus IMU stamp (last fit)

    def to_json(self, path):
        """Write to a JSON file."""
        with open(path, 'w') as f:
            json.dump(asdict(self), f, indent=2)

    @classmethod
    def from_json(cls, path):
        """Read a JSON file written by :meth:`to_json`.

        :raises OrientrackError: the file is not a calibration.
        """
        try:
            with open(path) as f:
                d = json.load(f)
            return cls(**d)
        except (OSError, ValueError, TypeError) as e:
            raise OrientrackError(f'cannot read calibration {str(path)!r}: {e}') from None

    def _check(self, vals):
        vals = np.asarray(vals, dtype=float)
        if vals.ndim != 2 or vals.shape[0] != 6:
            raise OrientrackError(f'vals must have shape (6, N), got {vals.shape!r}')
        return vals

    def gyro_bias_counts(self, vals, ts):
        """Gyro bias in counts (3,): the mean over the stationary start, or the default."""
        vals = self._check(vals)
        ts = np.asarray(ts, dtype=float).ravel()
        g = vals[list(self.gyro_rows)]
        sel = ts - ts[0] <= self.rest_duration
        if sel.sum() >= 10 and np.all(g[:, sel].std(axis=1) < self.rest_gyro_counts_std):
            return g[:, sel].mean(axis=1)
        return np.asarray(self.gyro_bias, dtype=float)

    def gyro_datasheet(self, vals, ts):
        """Gyro (N, 3) rad/s with the datasheet scale only (before ``gyro_matrix``)."""
        vals = self._check(vals)
        g = vals[list(self.gyro_rows)].T - self.gyro_bias_counts(vals, ts)
        return g * (self.adc_mv / self.gyro_mv_per_dps * np.pi / 180.0)

    def accel_datasheet(self, vals):
        """Accel (N, 3) m/s^2 with the datasheet scale only (before ``accel_matrix``)."""
        vals = self._check(vals)
        a = (vals[list(self.accel_rows)].T - np.asarray(self.accel_zero)) * np.asarray(
            self.accel_sign)
        return a * (self.adc_mv / self.accel_mv_per_g * GRAVITY)

    def apply(self, vals, ts):
        """Convert raw counts to SI.

        :param vals: (6, N) raw counts (rows as ``accel_rows`` / ``gyro_rows``).
        :param ts: (N,) or (1, N) stamps in s.
        :returns: ``(t (N,), gyro (N, 3) rad/s, accel (N, 3) m/s^2)``.
        """
        ts = np.asarray(ts, dtype=float).ravel()
        vals = self._check(vals)
        if ts.shape[0] != vals.shape[1]:
            raise OrientrackError(
                f'ts has {ts.shape[0]} stamps but vals has {vals.shape[1]} samples')
        gyro = self.gyro_datasheet(vals, ts) @ np.asarray(self.gyro_matrix).T
        accel = self.accel_datasheet(vals) @ np.asarray(self.accel_matrix).T + np.asarray(
            self.accel_offset)
        return ts, gyro, accel


def vicon_to_quat(rots, ts):
    """Convert Vicon rotation matrices (3, 3, M) and stamps to (M,) t, (M, 4) quaternions.

    Rows with NaN or a non-rotation matrix become NaN.
    """
    rots = np.asarray(rots, dtype=float)
    if rots.ndim != 3 or rots.shape[:2] != (3, 3):
        raise OrientrackError(f'rots must have shape (3, 3, M), got {rots.shape!r}')
    m = np.moveaxis(rots, 2, 0)
    t = np.asarray(ts, dtype=float).ravel()
    if t.shape[0] != m.shape[0]:
        raise OrientrackError(f'ts has {t.shape[0]} stamps but rots has {m.shape[0]} matrices')
    ok = np.all(np.isfinite(m), axis=(1, 2))
    ok[ok] &= np.abs(np.linalg.det(m[ok]) - 1.0) < 0.05
    q = np.full((m.shape[0], 4), np.nan)
    if ok.any():
        q[ok] = quat.from_matrix(m[ok])
    return t, q


def interpolate_quat(t_src, q_src, t):
    """Slerp ``q_src`` (M, 4) at stamps ``t_src`` to stamps ``t``.

    NaN outside the range, at NaN neighbours and across gaps longer than 0.1 s.
    """
    t_src = np.asarray(t_src, dtype=float)
    t = np.asarray(t, dtype=float)
    idx = np.searchsorted(t_src, t, side='right') - 1
    out = np.full((t.shape[0], 4), np.nan)
    ok = (idx >= 0) & (idx < t_src.shape[0] - 1)
    i = idx[ok]
    t0, t1 = t_src[i], t_src[i + 1]
    gap_ok = (t1 - t0 > 0) & (t1 - t0 < 0.1)
    s = np.where(gap_ok, (t[ok] - t0) / np.where(gap_ok, t1 - t0, 1.0), 0.0)
    p, q = q_src[i], q_src[i + 1]
    fin = np.all(np.isfinite(p), 1) & np.all(np.isfinite(q), 1) & gap_ok
    res = np.full((i.shape[0], 4), np.nan)
    if fin.any():
        res[fin] = quat.slerp(p[fin], q[fin], s[fin])
    out[ok] = res
    return out


def body_rates(t, q, window):
    """Mean body-frame angular velocity (N, 3) of orientations q over +-window samples."""
    n = q.shape[0]
    w = np.full((n, 3), np.nan)
    a = np.arange(n) - window
    b = np.arange(n) + window
    ok = (a >= 0) & (b < n)
    ia, ib = a[ok], b[ok]
    rel = quat.multiply(quat.conjugate(q[ia]), q[ib])
    dt = t[ib] - t[ia]
    w[ok] = quat.to_rotvec(rel) / dt[:, None]
    return w


def estimate_time_offset(t_imu, gyro, t_gt, q_gt, max_offset=0.2, step=0.002):
    """Ground-truth stamp minus IMU stamp (s) that best matches the angular speeds."""
    w_gt = body_rates(t_gt, q_gt, 3)
    speed_gt = np.linalg.norm(w_gt, axis=1)
    good = np.isfinite(speed_gt) & (speed_gt < 20)
    speed_imu = np.linalg.norm(gyro, axis=1)
    best, best_err = 0.0, np.inf
    for off in np.arange(-max_offset, max_offset + step / 2, step):
        s = np.interp(t_imu + off, t_gt[good], speed_gt[good], left=np.nan, right=np.nan)
        m = np.isfinite(s)
        if m.sum() < 100:
            continue
        err = np.mean((s[m] - speed_imu[m]) ** 2)
        if err < best_err:
            best, best_err = float(off), err
    return best


@dataclass
class FitSet:
    """One recording for :func:`fit_calibration`: raw IMU and Vicon ground truth."""

    vals: np.ndarray
    ts: np.ndarray
    rots: np.ndarray
    vicon_ts: np.ndarray
    name: str = ''


def _pairs(cal, s, window=5):
    """Datasheet-scaled IMU samples and ground-truth rates/gravity at the same instants."""
    t, g_ds = s.ts.ravel(), cal.gyro_datasheet(s.vals, s.ts)
    a_ds = cal.accel_datasheet(s.vals)
    tv, qv = vicon_to_quat(s.rots, s.vicon_ts)
    off = estimate_time_offset(t, g_ds, tv, qv)
    q_at = interpolate_quat(tv, qv, t + off)
    w_gt = body_rates(t, q_at, window)
    # the IMU's mean rate over the same window
    n = t.shape[0]
    cs = np.vstack([np.zeros((1, 3)), np.cumsum(g_ds, axis=0)])
    g_mean = np.full((n, 3), np.nan)
    k = np.arange(window, n - window)
    g_mean[k] = (cs[k + window] - cs[k - window]) / (2 * window)
    gravity_body = quat.rotate_inverse(q_at, np.array([0.0, 0.0, GRAVITY]))
    return off, g_mean, w_gt, a_ds, gravity_body, g_ds


def _frozen_mask(g_ds, window=10, std=0.012, offset=0.08):
    """Mark the samples of stretches where the gyro is stuck away from zero."""
    n = g_ds.shape[0]
    bad = np.zeros(n, dtype=bool)
    for k in range(0, n - window):
        w = g_ds[k:k + window]
        if np.all(w.std(axis=0) <= std) and np.linalg.norm(w.mean(axis=0)) >= offset:
            bad[max(0, k - window):k + 2 * window] = True
    return bad


def fit_calibration(sets, model='scale', base=None):
    """Fit gyro and accelerometer scale against Vicon on the given recordings.

    With ``model='full'`` also the axis misalignment.

    :param sets: list of :class:`FitSet`.
    :param model: ``'scale'`` (diagonal matrices) or ``'full'`` (3x3 matrices).
    :param base: starting :class:`ImuCalibration` (datasheet defaults if None).
    :returns: the fitted :class:`ImuCalibration`.
    :raises OrientrackError: no sets, an unknown model, or too little usable data.
    """
    if model not in ('scale', 'full'):
        raise OrientrackError(f"model must be 'scale' or 'full', got {model!r}")
    if not sets:
        raise OrientrackError('sets must not be empty')
    cal = base if base is not None else ImuCalibration()
    X_g, Y_g, X_a, Y_a, offs = [], [], [], [], []
    for s in sets:
        off, g_mean, w_gt, a_ds, grav, g_ds = _pairs(cal, s)
        offs.append(off)
        frozen = _frozen_mask(g_ds)
        m = (np.all(np.isfinite(g_mean), 1) & np.all(np.isfinite(w_gt), 1) & ~frozen
             & (np.linalg.norm(w_gt, axis=1) < 15)
             & (np.linalg.norm(w_gt - g_mean, axis=1) < 1.5))
        X_g.append(g_mean[m])
        Y_g.append(w_gt[m])
        speed = np.linalg.norm(g_ds, axis=1)
        ma = np.all(np.isfinite(grav), 1) & (speed < 0.5)
        X_a.append(a_ds[ma])
        Y_a.append(grav[ma])
    Xg, Yg = np.concatenate(X_g), np.concatenate(Y_g)
    Xa, Ya = np.concatenate(X_a), np.concatenate(Y_a)
    if Xg.shape[0] < 100 or Xa.shape[0] < 50:
        raise OrientrackError('too few usable samples to fit a calibration')
    if model == 'full':
        G = np.linalg.lstsq(Xg, Yg, rcond=None)[0].T
        Xa1 = np.hstack([Xa, np.ones((Xa.shape[0], 1))])
        sol = np.linalg.lstsq(Xa1, Ya, rcond=None)[0]
        A, o = sol[:3].T, sol[3]
    else:
        G = np.diag([np.dot(Xg[:, i], Yg[:, i]) / np.dot(Xg[:, i], Xg[:, i]) for i in range(3)])
        A = np.zeros((3, 3))
        o = np.zeros(3)
        for i in range(3):
            M = np.stack([Xa[:, i], np.ones(Xa.shape[0])], 1)
            (A[i, i], o[i]), *_ = np.linalg.lstsq(M, Ya[:, i], rcond=None)
    out = ImuCalibration(**{**asdict(cal), 'gyro_matrix': G.tolist(), 'accel_matrix': A.tolist(),
                            'accel_offset': tuple(float(x) for x in o),
                            'time_offset': float(np.median(offs))})
    return out
