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


# --------------------------------------------------------------------------------------
# Gyro correction of SI data against motion capture (a per-device calibration)


@dataclass
class GyroCorrection:
    """Scale and misalignment correction of a gyro already in SI units: ``K @ omega``.

    ``matrix`` is ``K`` (symmetric: scale on the diagonal, non-orthogonality off it), in
    the gyro's own frame; the identity (the default) changes nothing. The other fields
    record how it was fitted (:func:`fit_gyro_correction`) and are not applied.
    """

    matrix: list = field(default_factory=_eye)          #: K, 3x3
    frame_rotation: list = field(default_factory=_eye)  #: gyro frame -> ground-truth body
    time_offsets: list = field(default_factory=list)    #: s, GT stamp minus IMU stamp, each
    fitted_on: list = field(default_factory=list)       #: names of the recordings
    window: float = 0.0                                 #: s, increment window of the fit
    bias: str = ''                                      #: how the fit treated the bias
    components: str = ''                                #: increment components fitted
    residual_deg: float = 0.0                           #: RMS window residual of the fit

    @classmethod
    def identity(cls):
        """Return the correction that changes nothing."""
        return cls()

    @property
    def K(self):
        """``matrix`` as a (3, 3) array."""
        return np.asarray(self.matrix, dtype=float)

    def is_identity(self):
        """Tell whether ``apply`` returns its input unchanged."""
        return bool(np.array_equal(self.K, np.eye(3)))

    def apply(self, gyro):
        """Corrected rates ``(K @ omega_k)_k`` of gyro (N, 3) or (3,), rad/s.

        The bias is not touched (the filters estimate it): ``K`` only rescales it.

        :raises OrientrackError: gyro is not (N, 3) or (3,), or not finite.
        """
        g = np.asarray(gyro, dtype=float)
        if g.shape[-1:] != (3,) or g.ndim > 2:
            raise OrientrackError(f'gyro must have shape (N, 3) or (3,), got {g.shape!r}')
        if not np.all(np.isfinite(g)):
            raise OrientrackError('gyro contains NaN or inf')
        if self.is_identity():
            return g.copy()
        return g @ self.K.T

    def describe(self):
        """One line: scale (K diagonal - 1) in %, off-diagonal and frame rotation in deg."""
        m = self.K - np.eye(3)
        off = m - np.diag(np.diag(m))
        rot = np.degrees(np.linalg.norm(quat.to_rotvec(quat.from_matrix(
            np.asarray(self.frame_rotation, dtype=float)))))
        return ('scale ' + ', '.join(f'{100 * x:+.3f}' for x in np.diag(m)) + ' %, '
                f'non-orthogonality {np.degrees(np.linalg.norm(off) / np.sqrt(2)):.3f} deg, '
                f'frame rotation {rot:.2f} deg')

    def to_json(self, path):
        """Write to a JSON file."""
        with open(path, 'w') as f:
            json.dump(asdict(self), f, indent=2)

    @classmethod
    def from_json(cls, path):
        """Read a JSON file written by :meth:`to_json`.

        :raises OrientrackError: the file is not a gyro correction (or K is not 3x3 and
            finite).
        """
        try:
            with open(path) as f:
                d = json.load(f)
            if not isinstance(d, dict) or 'matrix' not in d:
                raise ValueError('no "matrix"')
            out = cls(**d)
        except (OSError, ValueError, TypeError) as e:
            raise OrientrackError(f'cannot read gyro correction {str(path)!r}: {e}') from None
        k = np.asarray(out.matrix, dtype=float) if isinstance(out.matrix, list) else None
        if k is None or k.shape != (3, 3) or not np.all(np.isfinite(k)):
            raise OrientrackError(f'{str(path)!r}: matrix must be a finite 3x3 list')
        return out


def _as_gyro_recording(r, i):
    """(name, t, gyro, t_gt, q_gt) of one recording given as a tuple or a Recording."""
    if isinstance(r, (tuple, list)):
        if len(r) not in (4, 5):
            raise OrientrackError(f'recording {i}: expected (t, gyro, t_gt, q_gt[, name]), '
                                  f'got {len(r)} items')
        t, gyro, t_gt, q_gt = r[:4]
        name = str(r[4]) if len(r) == 5 else f'recording {i}'
    else:
        try:
            t, gyro, t_gt, q_gt = r.t, r.gyro, r.gt_t, r.gt_q
        except AttributeError:
            raise OrientrackError(f'recording {i}: expected a (t, gyro, t_gt, q_gt) tuple or '
                                  f'a Recording, got {type(r).__name__}') from None
        name = getattr(r, 'name', '') or f'recording {i}'
        if t_gt is None or q_gt is None:
            raise OrientrackError(f'{name!r} has no ground truth')
    t = np.asarray(t, dtype=float)
    gyro = np.asarray(gyro, dtype=float)
    t_gt = np.asarray(t_gt, dtype=float)
    q_gt = np.asarray(q_gt, dtype=float)
    if t.ndim != 1 or gyro.shape != (t.shape[0], 3):
        raise OrientrackError(f'{name!r}: t must be (N,) and gyro (N, 3), got {t.shape!r} and '
                              f'{gyro.shape!r}')
    if t_gt.ndim != 1 or q_gt.shape != (t_gt.shape[0], 4):
        raise OrientrackError(f'{name!r}: t_gt must be (M,) and q_gt (M, 4), got '
                              f'{t_gt.shape!r} and {q_gt.shape!r}')
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(gyro)) and np.all(np.isfinite(t_gt))):
        raise OrientrackError(f'{name!r}: t, gyro and t_gt must be finite')
    if t.shape[0] < 2 or np.any(np.diff(t) <= 0) or np.any(np.diff(t_gt) <= 0):
        raise OrientrackError(f'{name!r}: stamps must be strictly increasing (N >= 2)')
    return name, t, gyro, t_gt, q_gt


def rest_bias(t, gyro, duration=1.0, max_std=0.01):
    """Gyro bias (3,) rad/s: the mean over the first ``duration`` s, or None.

    None when fewer than 10 samples fall in it or a gyro axis varies by more than
    ``max_std`` rad/s there (the start is not at rest).
    """
    sel = t - t[0] <= duration
    if sel.sum() < 10 or np.any(gyro[sel].std(axis=0) > max_std):
        return None
    return gyro[sel].mean(axis=0)


def _increment_rows(t, gyro, t_gt, q_gt, window, time_offset, bias):
    """Build the linear equations of the world-frame orientation increments of a recording.

    For each window ``w`` of ``window`` s (non-overlapping) with ground truth throughout:
    ``sum_k R_k A (g_k - b) dt_k = sum_k log(R_{k+1} R_k^T)`` to first order in the
    error (the left side by the trapezoid rule), where ``R_k`` is the ground-truth
    body-to-world rotation at the IMU stamp plus ``time_offset``, ``A`` the gyro-to-body
    matrix (the unknown) and ``b`` the bias. The left side is what integrating the
    corrected gyro adds to the orientation in the world frame; the error it leaves there
    is what a filter turns into heading drift (the vertical part) or corrects by the
    accelerometer (the horizontal part). Exact to first order: the world-frame error
    ``e`` of an integrated orientation grows as ``de/dt = R(t) (omega_measured - omega)``.

    :returns: ``(X (W, 3, 9), B (W, 3, 3), Y (W, 3))``: ``X @ vec(A)`` (column-major) the
        gyro part, ``B`` the multiplier of a bias term ``A b`` (for fitting it), ``Y`` the
        ground-truth increment; rad.
    """
    q = interpolate_quat(t_gt, q_gt, t + time_offset)
    ok = np.all(np.isfinite(q), axis=1)
    q = np.where(ok[:, None], q, [0.0, 0.0, 0.0, 1.0])
    q = quat.normalize(q)
    step_ok = ok[:-1] & ok[1:]
    q0, q1 = q[:-1], q[1:]
    dt = np.diff(t)
    inc_world = quat.to_rotvec(quat.multiply(q1, quat.conjugate(q0)))   # (N-1, 3)
    # a ground-truth step over 10 deg (over 1700 deg/s at 300 Hz) is a glitch
    step_ok &= np.linalg.norm(inc_world, axis=1) < np.radians(10.0)
    # trapezoid over each step: sample k is the rate at t_k, paired with R at t_k
    R = quat.to_matrix(q)                                               # (N, 3, 3)
    g = gyro - (bias if bias is not None else 0.0)
    half = 0.5 * dt[:, None, None]
    Xk = half * (_kron_rows(R[:-1], g[:-1]) + _kron_rows(R[1:], g[1:]))
    Bk = -half * (R[:-1] + R[1:])
    # non-overlapping windows (idx is non-decreasing); a window counts only if whole
    idx = np.floor((t[:-1] - t[0]) / window).astype(np.int64)
    nwin = int(idx[-1]) + 1
    starts = np.searchsorted(idx, np.arange(nwin))
    present = np.bincount(idx, minlength=nwin) > 0
    bad = np.bincount(idx, weights=(~step_ok).astype(float), minlength=nwin) > 0
    span = np.bincount(idx, weights=dt, minlength=nwin)
    keep = present & ~bad & (span >= 0.9 * window)
    starts = starts[present]
    keep = keep[present]

    def wsum(a):
        return np.add.reduceat(a, starts, axis=0)[keep]
    return wsum(Xk), wsum(Bk), wsum(inc_world)


def _time_offset(t, gyro, t_gt, q_gt):
    """Ground-truth stamp minus IMU stamp (s), to 0.05 ms.

    :func:`estimate_time_offset` in 2 ms steps over +-0.1 s, then in 0.05 ms steps over
    +-2 ms around the best.
    """
    coarse = estimate_time_offset(t, gyro, t_gt, q_gt, max_offset=0.1, step=0.002)
    return coarse + estimate_time_offset(t + coarse, gyro, t_gt, q_gt, max_offset=0.002,
                                         step=0.00005)


def _kron_rows(R, u):
    """(N, 3, 9) rows ``kron(u_k^T, R_k)``: ``X_k @ vec(A) = R_k A u_k`` (column-major)."""
    return np.concatenate([R * u[:, j, None, None] for j in range(3)], axis=2)


def _polar(A):
    """(P, S) with A = P @ S, P a rotation and S symmetric."""
    u, s, vt = np.linalg.svd(A)
    P = u @ vt
    if np.linalg.det(P) < 0:
        raise OrientrackError('the fitted gyro matrix mirrors an axis: the ground truth and '
                              'the gyro do not describe the same motion')
    return P, P.T @ A


def _check_options(window, bias, components):
    if bias not in ('rest', 'fit'):
        raise OrientrackError(f"bias must be 'rest' or 'fit', got {bias!r}")
    if components not in ('all', 'vertical'):
        raise OrientrackError(f"components must be 'all' or 'vertical', got {components!r}")
    if not 0.05 <= float(window) <= 600.0:
        raise OrientrackError(f'window must be in [0.05, 600] s, got {window!r}')


#: the fit rules :meth:`GyroFitSet.select` chooses from by default (window s, components)
FIT_RULES = tuple({'window': w, 'components': c}
                  for w in (1.0, 2.0, 5.0, 10.0) for c in ('all', 'vertical'))


class GyroFitSet:
    """Recordings with ground truth, prepared once for gyro-correction fits.

    Holds what every fit needs (time offset, bias, windowed increments) so that the
    fits of a cross-validation do not recompute it. :func:`fit_gyro_correction` and
    :func:`heading_drift` are the one-shot forms.

    :param recordings: one or more recordings, each a tuple ``(t, gyro, t_gt, q_gt)``
        (optionally a fifth item, its name) or a :class:`~orientrack_ros.io.datasets.
        Recording` with ground truth: stamps (N,) s, gyro (N, 3) rad/s, ground-truth
        stamps (M,) s and body-to-world quaternions (M, 4) x, y, z, w (NaN where missing).
    :param bias: ``'rest'``: each recording's gyro mean over its first ``rest_duration``
        s (the recording's bias is fitted instead when it does not start at rest, i.e.
        an axis varies by more than ``rest_std`` rad/s there); ``'fit'``: fitted for
        every recording (constant per recording; confounded with the scale when a
        recording turns mostly one way).
    :param time_offset: s, ground-truth stamp minus IMU stamp: one for all, one per
        recording, or None to estimate it per recording (:func:`estimate_time_offset` on
        the speed with the rest bias removed, to 0.05 ms).
    :raises OrientrackError: no recordings, bad shapes or stamps, an unknown ``bias``.
    """

    def __init__(self, recordings, bias='rest', time_offset=None, rest_duration=1.0,
                 rest_std=0.01):
        _check_options(1.0, bias, 'all')
        if isinstance(recordings, tuple) and len(recordings) in (4, 5) and np.ndim(
                recordings[0]) == 1:
            recordings = [recordings]
        recordings = list(recordings)
        if not recordings:
            raise OrientrackError('recordings must not be empty')
        n = len(recordings)
        if time_offset is None or np.ndim(time_offset) == 0:
            offsets = [time_offset] * n
        else:
            offsets = list(time_offset)
            if len(offsets) != n:
                raise OrientrackError(f'time_offset has {len(offsets)} values for {n} '
                                      'recordings')
        self.bias_mode, self.rest_duration = bias, rest_duration
        self.data, self.names, self.offsets, self.biases = [], [], [], []
        for i, (r, off) in enumerate(zip(recordings, offsets)):
            name, t, gyro, t_gt, q_gt = _as_gyro_recording(r, i)
            b = rest_bias(t, gyro, rest_duration, rest_std) if bias == 'rest' else None
            if off is None:   # the speed with the bias removed, where known
                off = _time_offset(t, gyro - (0.0 if b is None else b), t_gt, q_gt)
            self.data.append((t, gyro, t_gt, q_gt))
            self.names.append(name)
            self.offsets.append(float(off))
            self.biases.append(b)
        self._rows = {}

    def __len__(self):
        """Return the number of recordings."""
        return len(self.data)

    def rows(self, i, window):
        """(X, B, Y) of :func:`_increment_rows` for recording i (cached)."""
        key = (i, float(window))
        if key not in self._rows:
            t, gyro, t_gt, q_gt = self.data[i]
            self._rows[key] = _increment_rows(t, gyro, t_gt, q_gt, float(window),
                                              self.offsets[i], self.biases[i])
        return self._rows[key]

    def fit(self, indices=None, window=2.0, components='all', min_rotation_deg=90.0,
            robust=True):
        """Fit on the recordings ``indices`` (default all); see :func:`fit_gyro_correction`."""
        _check_options(window, self.bias_mode, components)
        indices = list(range(len(self)) if indices is None else indices)
        if not indices:
            raise OrientrackError('no recording to fit on')
        fitted = [i for i in indices if self.biases[i] is None]
        ncol = 9 + 3 * len(fitted)
        rows, rhs = [], []
        for i in indices:
            X, B, Y = self.rows(i, window)
            D = np.zeros((X.shape[0], 3, ncol))
            D[:, :, :9] = X
            if i in fitted:
                j = 9 + 3 * fitted.index(i)
                D[:, :, j:j + 3] = B
            rows.append(D)
            rhs.append(Y)
        D, Y = np.concatenate(rows), np.concatenate(rhs)
        nw = D.shape[0]
        if nw < 10:
            raise OrientrackError(f'only {nw} windows of {window:g} s with ground truth '
                                  'throughout: need at least 10')
        if components == 'vertical':
            D, Y = D[:, 2:3], Y[:, 2:3]
        s = np.linalg.svd(D[:, :, :9].reshape(-1, 9), compute_uv=False)
        if np.degrees(s[-1]) < min_rotation_deg:
            raise OrientrackError(
                f'too little rotation to fit a gyro correction: the least-excited direction '
                f'has {np.degrees(s[-1]):.0f} deg over {nw} windows, need '
                f'{min_rotation_deg:g} (rotate about every axis, in both senses)')
        keep = np.ones(D.shape[0], dtype=bool)
        for it in range(3 if robust else 1):
            sol = np.linalg.lstsq(D[keep].reshape(-1, ncol), Y[keep].ravel(), rcond=None)[0]
            res = np.linalg.norm(Y - D @ sol, axis=1)
            if it < 2 and robust:
                keep = res <= 5.0 * np.median(res[keep])
        A = sol[:9].reshape(3, 3, order='F')
        P, K = _polar(A)
        K = 0.5 * (K + K.T)
        how = ('rest mean of the first %g s' % self.rest_duration if self.bias_mode == 'rest'
               else 'fitted')
        if self.bias_mode == 'rest' and fitted:
            how += ' (fitted for %s: no rest)' % ', '.join(self.names[i] for i in fitted)
        return GyroCorrection(matrix=K.tolist(), frame_rotation=P.tolist(),
                              time_offsets=[self.offsets[i] for i in indices],
                              fitted_on=[self.names[i] for i in indices],
                              window=float(window), bias=how, components=components,
                              residual_deg=float(np.degrees(np.sqrt(np.mean(res[keep] ** 2)))))

    def drift(self, correction, i, window=2.0):
        """Return the heading drift, deg RMS, that the correction leaves on recording i.

        See :func:`heading_drift`.
        """
        X, B, Y = self.rows(i, window)
        A = np.asarray(correction.frame_rotation, dtype=float) @ correction.K
        r = Y - X @ A.ravel(order='F')
        if self.biases[i] is None:   # no rest: the bias that best explains the residual
            d = np.linalg.lstsq(B.reshape(-1, 3), r.ravel(), rcond=None)[0]
            r = r - B @ d
        z = np.cumsum(r[:, 2])
        return float(np.degrees(np.sqrt(np.mean((z - z.mean()) ** 2))))

    def select(self, indices=None, rules=FIT_RULES, score_window=2.0):
        """Choose a fit rule by leave-one-recording-out over ``indices`` (default all).

        Each rule (a dict of :meth:`fit` keywords) is fitted on all but one recording
        and scored by the heading drift it leaves on that one (:meth:`drift`, windows
        of ``score_window`` s); the rule with the lowest mean wins.

        :returns: ``(rule, {index of rule: [held-out drift per recording]})``.
        :raises OrientrackError: fewer than 3 recordings.
        """
        indices = list(range(len(self)) if indices is None else indices)
        if len(indices) < 3:
            raise OrientrackError('choosing a fit rule by leave-one-out needs at least 3 '
                                  f'recordings, got {len(indices)}')
        scores = {}
        for k, rule in enumerate(rules):
            scores[k] = [self.drift(self.fit([j for j in indices if j != i], **rule), i,
                                    score_window) for i in indices]
        best = min(scores, key=lambda k: float(np.mean(scores[k])))
        return dict(rules[best]), scores


def fit_gyro_correction(recordings, window=2.0, bias='rest', components='all',
                        time_offset=None, rest_duration=1.0, rest_std=0.01,
                        min_rotation_deg=90.0, robust=True):
    """Fit a gyro scale and misalignment correction against motion capture (SI data).

    The fit compares orientation *increments* over non-overlapping windows of
    ``window`` s: what the gyro, bias removed, adds to the orientation in the world frame
    against the ground truth's own increments (:func:`_increment_rows`). That is linear
    in the gyro-to-body matrix ``A = P @ K`` (``P`` the constant rotation between the
    gyro and the motion-capture body, ``K`` symmetric, the correction). Windows weight
    the slow rotation that drives heading drift; vibration and oscillation average out
    in them instead of dominating a rate fit. All windows of all recordings enter one
    least-squares fit, so a recording counts by its rotation. ``robust`` drops windows
    whose residual exceeds five times the median (twice, refitting).

    :param recordings: see :class:`GyroFitSet` (also ``bias``, ``time_offset``,
        ``rest_duration``, ``rest_std``).
    :param window: s, increment window.
    :param components: ``'all'``: the three world-frame components of each increment;
        ``'vertical'``: only the one about world z, the one that becomes heading error
        (a 6-D filter corrects the other two by the accelerometer).
    :param min_rotation_deg: the least-excited direction of the fit must have at least
        this much rotation (root-sum-square over windows), or the fit is refused.
    :returns: :class:`GyroCorrection`.
    :raises OrientrackError: no recordings, bad shapes, an unknown option, a window out
        of range, too little usable ground truth or too little rotation.
    """
    _check_options(window, bias, components)
    fs = GyroFitSet(recordings, bias=bias, time_offset=time_offset,
                    rest_duration=rest_duration, rest_std=rest_std)
    return fs.fit(window=window, components=components, min_rotation_deg=min_rotation_deg,
                  robust=robust)


def heading_drift(correction, recording, window=2.0, time_offset=None):
    """Heading drift (deg RMS) that integrating a corrected gyro leaves on a recording.

    The world-vertical parts of the windowed increment errors of
    :func:`fit_gyro_correction` with ``A = frame_rotation @ matrix``, summed over the
    recording (the part a 6-D filter cannot correct), RMS about its mean (the heading
    offset is free). The bias is the rest mean of the start (fitted on this recording
    when there is no rest). A quick score of a correction on a recording it was not
    fitted on, without running a filter; ``GyroCorrection(frame_rotation=c.
    frame_rotation)`` gives the uncorrected drift.
    """
    return GyroFitSet([recording], time_offset=time_offset).drift(correction, 0, window)
