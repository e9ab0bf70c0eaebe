"""Quaternion Unscented Kalman Filter for orientation from a gyro and an accelerometer.

State: orientation ``q`` (body to world, ``(x, y, z, w)``, see :mod:`.quaternion`) and
the gyro bias ``b`` (rad/s). The covariance lives in the 6-D tangent space
``[dtheta, dbias]`` with ``dtheta`` a body-frame rotation vector, so it never carries the
unit-norm constraint. One step:

1. sigma points ``+-sqrt(n)`` times the columns of ``chol(P + Q dt)``, all weights
   ``1/2n`` (positive);
2. each point propagated by the bias-corrected gyro over the stamp difference;
3. the mean quaternion by gradient descent on the rotation-vector residuals (each
   residual is the shortest rotation, so ``q`` and ``-q`` agree), capped iterations and
   a convergence threshold;
4. the accelerometer, low-passed in a frame that turns with the gyro (``accel_tau``),
   its direction compared with the world z axis seen from each point; skipped when
   ``| |a_lp| - g | / g`` exceeds ``accel_gate`` and down-weighted below it;
5. while at rest (gyro and accel steady for ``rest_time``) a zero-rate measurement of
   the bias, which makes the vertical gyro bias observable;
6. ``P`` symmetrised; a factorisation failure is repaired and reported.

A frozen gyro (an output repeating exactly, all axes steady at a rate that cannot
explain how much the accelerometer changes) is detected over a 10-sample window;
while frozen the gyro is not integrated and the process noise is
raised to ``gyro_fault_noise`` so the accelerometer re-anchors roll and pitch.
"""

from dataclasses import dataclass, asdict, fields

import numpy as np

from . import _kernel as K
from . import quaternion as quat
from .errors import OrientrackError

GRAVITY = 9.80665


#: parameters that may be 0 (0 turns the term off)
ZERO_ALLOWED = frozenset({'init_duration', 'gyro_rate_noise', 'accel_activity'})


@dataclass
class UKFParams:
    """Tunables of :class:`OrientationUKF`, with units. Defaults suit MEMS IMUs at 100-1000 Hz."""

    gyro_noise: float = 0.01          #: rad/sqrt(s), process noise (angle random walk)
    gyro_rate_noise: float = 0.01     #: sqrt(s), process noise per rad/s of rate (scale errors)
    bias_noise: float = 5e-5          #: rad/s/sqrt(s), gyro bias random walk
    accel_noise: float = 0.1          #: rad, noise of the measured gravity direction
    accel_gate: float = 0.5           #: | |a_lp| - g | / g above which the accel update is skipped
    accel_adapt: float = 0.2          #: | |a_lp| - g | / g at which the accel noise doubles
    accel_activity: float = 1.0       #: rad of accel noise per g of rms linear acceleration
    gravity: float = GRAVITY          #: m/s^2
    max_iterations: int = 20          #: cap of the quaternion-mean iterations
    mean_tolerance: float = 1e-9      #: rad, convergence threshold of the quaternion mean
    rest_gyro: float = 0.03           #: rad/s, rest: max gyro deviation and rate
    rest_accel: float = 0.3           #: m/s^2, rest detection accel threshold
    rest_time: float = 0.5            #: s at rest before zero-rate bias updates
    rest_noise: float = 0.02          #: rad/s, noise of the zero-rate measurement
    frozen_gyro_std: float = 0.012    #: rad/s, frozen gyro: max per-axis std over 10 samples
    frozen_gyro_offset: float = 0.08  #: rad/s, frozen gyro: min |gyro - bias|
    frozen_accel_range: float = 0.5   #: m/s^2, frozen gyro: min accel range over 10 samples
    frozen_accel_ratio: float = 2.5   #: frozen gyro: accel range / range the gyro rate explains
    gyro_fault_noise: float = 1.0     #: rad/sqrt(s), process noise while the gyro is frozen
    max_dt: float = 0.1               #: s, larger stamp steps are clamped
    rest_tau: float = 0.1             #: s, low-pass time constant of the rest detector
    accel_tau: float = 3.0            #: s, accel low-pass in the gyro-strapdown frame
    estimate_bias: bool = True        #: keep the gyro bias in the state
    init_duration: float = 1.0        #: s of samples used to initialise
    init_tilt_std: float = 0.05       #: rad, initial roll/pitch std (at rest)
    init_yaw_std: float = 0.01        #: rad, initial yaw std (yaw starts at 0)
    init_bias_std: float = 0.01       #: rad/s, initial bias std after a rest start
    moving_bias_std: float = 0.01     #: rad/s, initial bias std when the start is not at rest

    def __post_init__(self):
        """Check every value; raise :class:`OrientrackError` naming the bad one."""
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == 'estimate_bias':
                if not isinstance(v, (bool, np.bool_)):
                    raise OrientrackError(f'estimate_bias must be a bool, got {v!r}')
                continue
            if not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise OrientrackError(f'{f.name} must be a finite number, got {v!r}')
            if f.name not in ZERO_ALLOWED and v <= 0:
                raise OrientrackError(f'{f.name} must be > 0, got {v!r}')
            if v < 0:
                raise OrientrackError(f'{f.name} must be >= 0, got {v!r}')

    @classmethod
    def from_kwargs(cls, **kwargs):
        """Build from keyword arguments; an unknown name raises :class:`OrientrackError`."""
        names = {f.name for f in fields(cls)}
        bad = sorted(set(kwargs) - names)
        if bad:
            raise OrientrackError(f'unknown UKF parameter(s) {bad!r}; known: {sorted(names)!r}')
        return cls(**kwargs)

    def as_vector(self):
        """Return the float vector the compiled kernel reads."""
        v = np.empty(K.N_PRM)
        v[K.P_GYRO_NOISE] = self.gyro_noise
        v[K.P_BIAS_NOISE] = self.bias_noise
        v[K.P_ACCEL_NOISE] = self.accel_noise
        v[K.P_ACCEL_GATE] = self.accel_gate
        v[K.P_ACCEL_ADAPT] = self.accel_adapt
        v[K.P_GRAVITY] = self.gravity
        v[K.P_MAX_ITER] = self.max_iterations
        v[K.P_MEAN_TOL] = self.mean_tolerance
        v[K.P_REST_GYRO] = self.rest_gyro
        v[K.P_REST_ACCEL] = self.rest_accel
        v[K.P_REST_TIME] = self.rest_time
        v[K.P_REST_NOISE] = self.rest_noise
        v[K.P_FROZEN_GYRO] = self.frozen_gyro_std
        v[K.P_FROZEN_OFFSET] = self.frozen_gyro_offset
        v[K.P_FROZEN_ACCEL] = self.frozen_accel_range
        v[K.P_FROZEN_RATIO] = self.frozen_accel_ratio
        v[K.P_FAULT_NOISE] = self.gyro_fault_noise
        v[K.P_MAX_DT] = self.max_dt
        v[K.P_REST_TAU] = self.rest_tau
        v[K.P_ACCEL_TAU] = self.accel_tau
        v[K.P_RATE_NOISE] = self.gyro_rate_noise
        v[K.P_ACTIVITY] = self.accel_activity
        return v

    def as_dict(self):
        """Plain dict of all values."""
        return asdict(self)


@dataclass
class InitResult:
    """Initial state found by :func:`initial_state`."""

    q: np.ndarray     #: (4,) orientation, yaw 0
    bias: np.ndarray  #: (3,) rad/s
    P: np.ndarray     #: (n, n)
    at_rest: bool     #: True if the window was stationary
    #: (3,) specific force at the first sample, body axes, m/s^2: the window's accel
    #: averaged in the gyro-strapdown frame (seeds the filter's accel low-pass)
    accel0: np.ndarray = None


def check_imu_arrays(t, gyro, accel):
    """Validate batch inputs; return float arrays (N,), (N, 3), (N, 3).

    :raises OrientrackError: wrong shapes, lengths, non-finite values or stamps that
        decrease.
    """
    t = np.asarray(t, dtype=float)
    gyro = np.asarray(gyro, dtype=float)
    accel = np.asarray(accel, dtype=float)
    if t.ndim != 1:
        raise OrientrackError(f't must have shape (N,), got {t.shape!r}')
    n = t.shape[0]
    for name, a in (('gyro', gyro), ('accel', accel)):
        if a.shape != (n, 3):
            raise OrientrackError(f'{name} must have shape ({n}, 3) to match t, got {a.shape!r}')
    for name, a in (('t', t), ('gyro', gyro), ('accel', accel)):
        if not np.all(np.isfinite(a)):
            raise OrientrackError(f'{name} contains NaN or inf')
    if n and np.any(np.diff(t) < 0):
        raise OrientrackError('t must not decrease')
    return t, gyro, accel


def initial_state(t, gyro, accel, params):
    """Find the initial orientation, bias and covariance from the first seconds.

    At rest (gyro and accel spread below the rest thresholds) the bias is the mean gyro
    and the tilt comes from the mean accelerometer. Otherwise the bias starts at zero
    with ``moving_bias_std`` and the tilt comes from the first samples' accelerometer
    with a larger uncertainty.
    """
    t, gyro, accel = check_imu_arrays(t, gyro, accel)
    if t.shape[0] == 0:
        raise OrientrackError('need at least one sample to initialise')
    sel = t - t[0] <= params.init_duration
    g, a = gyro[sel], accel[sel]
    at_rest = bool(
        g.shape[0] >= 5
        and np.all(np.std(g, axis=0) < params.rest_gyro)
        and np.all(np.std(a, axis=0) < params.rest_accel)
        and abs(np.linalg.norm(a.mean(axis=0)) - params.gravity)
        < params.accel_gate * params.gravity)
    n = 6 if params.estimate_bias else 3
    P = np.zeros((n, n))
    if at_rest:
        bias = g.mean(axis=0)
        a0 = a.mean(axis=0)
        tilt_std = params.init_tilt_std
        bias_std = params.init_bias_std
    else:
        # moving: average the accel in a frame that turns with the gyro, referred to the
        # first sample, so vibration and back-and-forth motion cancel (the raw first
        # samples can be tens of degrees off under vibration)
        bias = np.zeros(3)
        a0 = strapdown_mean(t[sel], g, a)
        tilt_std = 4 * params.init_tilt_std
        bias_std = params.moving_bias_std
    if np.linalg.norm(a0) == 0:
        a0 = np.array([0.0, 0.0, 1.0])
    q0 = quat.tilt_from_accel(a0)
    P[0, 0] = P[1, 1] = tilt_std ** 2
    P[2, 2] = params.init_yaw_std ** 2
    if n == 6:
        P[3:, 3:] = np.eye(3) * bias_std ** 2
    if not params.estimate_bias:
        bias = bias if at_rest else np.zeros(3)
    return InitResult(q=q0, bias=bias, P=P, at_rest=at_rest, accel0=np.array(a0, float))


def strapdown_mean(t, gyro, accel):
    """Mean specific force over a window, in the body axes of its first sample.

    Each sample is rotated back by the gyro integrated from the start (bias ignored:
    the window is short), so gravity adds up while linear accelerations of a body that
    goes nowhere, and vibration, average out.
    """
    return quat.rotate(quat.integrate_gyro(t, gyro), accel).mean(axis=0)


class OrientationUKF:
    """Per-sample quaternion UKF; the node and the batch function both drive this step.

    :param params: :class:`UKFParams` (defaults if None).
    :param implementation: ``'numba'`` (compiled kernel) or ``'numpy'`` (vectorised
        reference, slower, same numbers).
    """

    def __init__(self, params=None, implementation='numba'):
        self.params = params if params is not None else UKFParams()
        self.use(implementation)
        self._prm = self.params.as_vector()
        self.q = None
        self.b = np.zeros(3)
        self.P = None
        self.aux = np.zeros(K.N_AUX)
        self.last_flags = 0

    def use(self, implementation):
        """Switch between ``'numba'`` and ``'numpy'``; the state is kept (same numbers)."""
        if implementation not in ('numba', 'numpy'):
            raise OrientrackError(
                f"implementation must be 'numba' or 'numpy', got {implementation!r}")
        if implementation == 'numpy':
            from .ukf_reference import run_batch_reference, ukf_step_reference
            self._step, self._batch = ukf_step_reference, run_batch_reference
        else:
            self._step, self._batch = K.ukf_step, K.run_batch
        self.implementation = implementation

    @property
    def initialised(self):
        """True once a state exists."""
        return self.q is not None

    def initialise(self, init):
        """Set the state from an :class:`InitResult`."""
        self.q = np.array(init.q, dtype=float)
        self.b = np.array(init.bias, dtype=float)
        self.P = np.array(init.P, dtype=float)
        self.aux = np.zeros(K.N_AUX)
        if init.accel0 is not None and np.linalg.norm(init.accel0) > 0:
            # the accel low-pass starts from the window's average, not from one sample
            K.seed_lowpass(self.aux, init.accel0, self.params.init_duration)

    def reset(self):
        """Forget the state; :meth:`initialise` must be called again."""
        self.q = None
        self.P = None
        self.b = np.zeros(3)
        self.aux = np.zeros(K.N_AUX)

    def step(self, dt, gyro, accel):
        """Advance by one sample: dt in s (> 0), gyro (3,) rad/s, accel (3,) m/s^2.

        :returns: flag bits (``F_*`` of :mod:`._kernel`).
        :raises OrientrackError: not initialised, dt <= 0 or non-finite input.
        """
        if self.q is None:
            raise OrientrackError('filter is not initialised')
        if not (dt > 0 and np.isfinite(dt)):
            raise OrientrackError(f'dt must be finite and > 0, got {dt!r}')
        gyro = np.asarray(gyro, dtype=float)
        accel = np.asarray(accel, dtype=float)
        if gyro.shape != (3,) or accel.shape != (3,):
            raise OrientrackError(
                f'gyro and accel must have shape (3,), got {gyro.shape!r} and {accel.shape!r}')
        if not (np.all(np.isfinite(gyro)) and np.all(np.isfinite(accel))):
            raise OrientrackError('gyro and accel must be finite')
        self.last_flags = int(self._step(self.q, self.b, self.P, gyro, accel, float(dt),
                                         self._prm, self.aux, self.params.estimate_bias))
        return self.last_flags

    def run(self, dts, gyro, accel):
        """Advance over a batch in one call.

        :param dts: (N,) s since the previous sample; steps <= 0 are skipped.
        :param gyro: (N, 3) rad/s.  :param accel: (N, 3) m/s^2.

        :returns: orientations (N, 4), body-axes orientation covariances (N, 3, 3) and
            flag bits (N,) after each sample.
        """
        if self.q is None:
            raise OrientrackError('filter is not initialised')
        n = dts.shape[0]
        out_q = np.empty((n, 4))
        out_p = np.empty((n, 3, 3))
        flags = np.zeros(n, dtype=np.int64)
        self._batch(np.ascontiguousarray(dts, dtype=float), np.ascontiguousarray(gyro, float),
                    np.ascontiguousarray(accel, float), self.q, self.b, self.P, self._prm,
                    self.aux, bool(self.params.estimate_bias), out_q, out_p, flags)
        if n:
            self.last_flags = int(flags[-1])
        return out_q, out_p, flags

    def warm_up(self):
        """Compile the kernel now, so the first real sample is not delayed.

        numba compiles on first use, or loads its cache. The state is left untouched.
        """
        saved = (self.q, self.b, self.P, self.aux, self.last_flags)
        n = 6 if self.params.estimate_bias else 3
        self.q, self.b, self.P = np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.eye(n) * 1e-4
        self.aux = np.zeros(K.N_AUX)
        for _ in range(3):
            self.step(0.01, np.zeros(3), np.array([0.0, 0.0, self.params.gravity]))
        self.run(np.full(3, 0.01), np.zeros((3, 3)), np.tile([0.0, 0.0, self.params.gravity],
                                                             (3, 1)))
        self.q, self.b, self.P, self.aux, self.last_flags = saved

    def covariance_world(self):
        """Orientation covariance (3, 3) about the world axes: R P R^T."""
        R = quat.to_matrix(self.q)
        return R @ self.P[:3, :3] @ R.T


def warm_up_kernels():
    """Compile (or load from numba's cache) every kernel ukf_node calls, with its types.

    The target of :class:`.jit_handover.KernelHandover` for the UKF.
    """
    OrientationUKF(UKFParams()).warm_up()


def estimate_orientation(t, gyro, accel, return_covariance=False, implementation='numba',
                         return_bias=False, smooth=False, **params):
    """Orientation of an IMU over a recording.

    :param t: (N,) stamps in s, non-decreasing (equal stamps are skipped).
    :param gyro: (N, 3) angular rate in rad/s, body frame.
    :param accel: (N, 3) specific force in m/s^2 (REP-145: +9.81 on z when level at rest).
    :param return_covariance: also return the (N, 3, 3) orientation covariance about
        the world axes.
    :param implementation: ``'numba'`` or ``'numpy'`` (reference).
    :param return_bias: also return the final (3,) gyro bias estimate.
    :param smooth: offline: the filter forward (its accelerometer low-passed on both
        sides of each sample), then an unscented Rauch-Tung-Striebel pass backward over
        the recording (:mod:`._smoother`), so every estimate uses the samples after it
        too; the heading held across frozen-gyro stretches. Covariances are then the
        smoothed ones. Same parameters as the causal filter (the cross-validation of
        ``benchmarks/accuracy.py`` chooses the defaults for the smoother too).
    :param params: any field of :class:`UKFParams`.
    :returns: (N, 4) body-to-world unit quaternions (x, y, z, w); with
        ``return_covariance`` a tuple ``(q, cov)``; with ``return_bias`` the bias last.
    :raises OrientrackError: bad shapes, non-finite values, decreasing stamps, unknown
        parameters.
    """
    prm = UKFParams.from_kwargs(**params)
    t, gyro, accel = check_imu_arrays(t, gyro, accel)
    n = t.shape[0]
    out_q = np.empty((n, 4))
    out_p = np.empty((n, 3, 3))
    flags = np.zeros(n, dtype=np.int64)
    if n:
        init = initial_state(t, gyro, accel, prm)
        f = OrientationUKF(prm, implementation)
        f.initialise(init)
        dts = np.diff(t, prepend=t[0])
        if smooth:
            out_q, out_p, bias = _smoothed(dts, gyro, accel, f, implementation)
        elif implementation == 'numba':
            K.run_batch(dts, gyro, accel, f.q, f.b, f.P, f._prm, f.aux, prm.estimate_bias,
                        out_q, out_p, flags)
        else:
            for k in range(n):
                if dts[k] > 0:
                    flags[k] = f.step(dts[k], gyro[k], accel[k])
                out_q[k] = f.q
                out_p[k] = f.P[:3, :3]
        if not smooth:
            bias = f.b.copy()
    else:
        bias = np.zeros(3)
    result = [out_q]
    if return_covariance:
        R = quat.to_matrix(out_q)
        result.append(R @ out_p @ np.swapaxes(R, -1, -2))
    if return_bias:
        result.append(bias)
    return result[0] if len(result) == 1 else tuple(result)


def _smoothed(dts, gyro, accel, f, implementation):
    """Forward filter from the state of ``f``, then the backward RTS pass.

    The forward pass is the causal filter but for its accelerometer measurement: the
    two-sided strapdown low-pass (:func:`._smoother.strapdown_lowpass`, same
    ``accel_tau``, the initial bias) in place of the causal one. When it finds frozen-gyro
    stretches it runs again with them known from their first sample to their last
    (the low-pass restarting around them); the heading is then held across each
    (:func:`._smoother.hold_heading`).

    :returns: smoothed (N, 4) orientations, (N, 3, 3) body-frame orientation
        covariances and the (3,) bias at the last sample.
    """
    from . import _smoother as S
    n, m = dts.shape[0], f.P.shape[0]
    fq, fb, fP = np.empty((n, 4)), np.empty((n, 3)), np.empty((n, m, m))
    flags = np.zeros(n, dtype=np.int64)
    start = (f.q.copy(), f.b.copy(), f.P.copy(), f.aux.copy())
    zm = np.empty((n, 3))

    def run(force):
        f.q[:], f.b[:], f.P[:], f.aux[:] = start
        if implementation == 'numba':
            S.strapdown_lowpass(dts, gyro, accel, start[1], f.params.accel_tau, force, zm)
            S.forward(dts, gyro, accel, f.q, f.b, f.P, f._prm, f.aux, f.params.estimate_bias,
                      force, zm, fq, fb, fP, flags)
            return
        from .smoother_reference import strapdown_lowpass_reference
        zm[:] = strapdown_lowpass_reference(dts, gyro, accel, start[1], f.params.accel_tau,
                                            force)
        for k in range(n):
            if dts[k] > 0:
                f.aux[K.A_FORCE_FROZEN] = 1.0 if force[k] else 0.0
                f.aux[K.A_ZM_SET] = 1.0
                f.aux[K.A_ZM:K.A_ZM + 3] = zm[k]
                flags[k] = f.step(dts[k], gyro[k], accel[k])
                f.aux[K.A_FORCE_FROZEN] = f.aux[K.A_ZM_SET] = 0.0
            fq[k], fb[k], fP[k] = f.q, f.b, f.P

    run(np.zeros(n, dtype=np.bool_))
    stretch = None
    if np.any(flags & K.F_FROZEN):
        # offline the frozen stretches are known from their first sample to their
        # last: run again
        stretch = S.frozen_stretches(flags, gyro, 2.0 * f.params.frozen_gyro_std)
        run(stretch)
    if implementation == 'numba':
        sq, sb, sP = np.empty_like(fq), np.empty_like(fb), np.empty_like(fP)
        S.backward(dts, gyro, f._prm, fq, fb, fP, flags, sq, sb, sP)
    else:
        from .smoother_reference import backward_reference
        sq, sb, sP = backward_reference(dts, gyro, f._prm, fq, fb, fP, flags)
    if stretch is not None:
        sq = S.hold_heading(sq, stretch)
    return sq, sP[:, :3, :3], sb[-1].copy()


def filter_and_smooth(t, gyro, accel, **params):
    """Causal and smoothed orientations (both (N, 4)) of one recording.

    Same inputs as :func:`estimate_orientation`; for benchmarks and evaluations that
    compare the two.
    """
    return (estimate_orientation(t, gyro, accel, **params),
            estimate_orientation(t, gyro, accel, smooth=True, **params))
