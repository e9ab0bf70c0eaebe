"""Compiled per-sample UKF step (numba), the fast path of :mod:`orientrack_ros.core.ukf`.

Written in scalar loops so numba compiles it to tight machine code. The vectorised
numpy implementation in :mod:`orientrack_ros.core.ukf_reference` computes the same
step and the tests hold the two to each other. Without numba the functions here run
as plain Python (slow, but the same numbers).

Layouts shared with :mod:`orientrack_ros.core.ukf`:

* ``q`` (4,) body-to-world quaternion (x, y, z, w); ``b`` (3,) gyro bias, rad/s;
* ``P`` (n, n) covariance of the error state ``[dtheta (body frame, rad), dbias (rad/s)]``,
  ``n`` = 6 with bias estimation, 3 without;
* ``prm`` (N_PRM,) float parameters, indices below;
* ``aux`` (N_AUX,) detector state (rest and frozen-gyro detection), indices below.
"""

import math

import numpy as np

try:  # numba is optional: the same code runs as Python without it
    from numba import prange
    # before any kernel is decorated: our cache locator (whole-package stamp, shipped cache)
    from ._jitcache import njit
    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    HAVE_NUMBA = False

    def njit(*args, **kwargs):
        """Return the function unchanged (numba is not installed)."""
        if args and callable(args[0]):
            return args[0]
        return lambda f: f

    prange = range

# parameter vector indices
P_GYRO_NOISE = 0      # rad/sqrt(s): angle random walk of the process model
P_BIAS_NOISE = 1      # rad/s/sqrt(s): gyro bias random walk
P_ACCEL_NOISE = 2     # rad: noise of the measured gravity direction
P_ACCEL_GATE = 3      # relative | |a| - g | / g above which the accel update is skipped
P_ACCEL_ADAPT = 4     # relative deviation at which the accel noise doubles
P_GRAVITY = 5         # m/s^2
P_MAX_ITER = 6        # iterations of the quaternion mean
P_MEAN_TOL = 7        # rad: convergence threshold of the quaternion mean
P_REST_GYRO = 8       # rad/s: rest detection, gyro deviation threshold
P_REST_ACCEL = 9      # m/s^2: rest detection, accel deviation threshold
P_REST_TIME = 10      # s: time at rest before bias updates start
P_REST_NOISE = 11     # rad/s: noise of the zero-rate measurement at rest
P_FROZEN_GYRO = 12    # rad/s: frozen gyro, max per-axis std over the window
P_FROZEN_OFFSET = 13  # rad/s: frozen gyro, min |gyro - bias| (claims a rotation)
P_FROZEN_ACCEL = 14   # m/s^2: frozen gyro, min accel range over the window (the board moves)
P_FAULT_NOISE = 15    # rad/sqrt(s): process noise while the gyro is frozen
P_MAX_DT = 16         # s: dt is clamped to this
P_REST_TAU = 17       # s: low-pass time constant of the rest detector
P_ACCEL_TAU = 18      # s: low-pass time constant of the accel in the gyro-strapdown frame
P_FROZEN_RATIO = 19   # frozen gyro: accel range must exceed this times what the rate explains
P_RATE_NOISE = 20     # sqrt(s): process noise per rad/s of rotation rate (gyro scale errors)
P_ACTIVITY = 21       # rad: accel noise per g of rms linear acceleration (A_ACT)
N_PRM = 22

# detector state indices
A_LP_GYRO = 0     # 3: low-passed gyro
A_LP_ACCEL = 3    # 3: low-passed accel
A_REST_T = 6      # time at rest so far
A_RING_POS = 7    # next ring slot
A_RING_N = 8      # samples in ring
A_FROZEN = 9      # 1 while the gyro is judged frozen
A_INIT = 10       # 1 once the low-pass filters are primed
A_QGYR = 11       # 4: gyro-only strapdown orientation (frame of the accel low-pass)
A_ACC_LP = 15     # 3: low-passed accel in the strapdown frame
A_ACC_INIT = 18   # 1 once the accel low-pass is primed
A_RING = 19       # FROZEN_WINDOW x 6: recent gyro and accel
FROZEN_WINDOW = 10
A_ACC_T = A_RING + FROZEN_WINDOW * 6   # s of accel averaged in the low-pass so far
A_FORCE_FROZEN = A_ACC_T + 1   # set by the offline smoother: judge this sample frozen
A_ZM = A_FORCE_FROZEN + 1      # 3: set by the offline smoother: the low-passed accel to use
A_ZM_SET = A_ZM + 3            # 1 while A_ZM replaces the causal low-pass's output
A_LP2 = A_ZM_SET + 1           # 3: accel minus its low-pass, low-passed over ACT_TAU
A_ACT = A_LP2 + 3              # mean square of A_LP2 over accel_tau, (m/s^2)^2
ACT_TAU = 0.1                  # s: see lowpass_accel
N_AUX = A_ACT + 1

# flags returned by ukf_step (bit mask)
F_ACCEL_USED = 1
F_ACCEL_GATED = 2
F_REST = 4
F_FROZEN = 8
F_COV_REPAIRED = 16


@njit(cache=True)
def qmul(p, q, out):
    """Hamilton product p*q into out (all (4,), x, y, z, w)."""
    px, py, pz, pw = p[0], p[1], p[2], p[3]
    qx, qy, qz, qw = q[0], q[1], q[2], q[3]
    out[0] = pw * qx + px * qw + py * qz - pz * qy
    out[1] = pw * qy - px * qz + py * qw + pz * qx
    out[2] = pw * qz + px * qy - py * qx + pz * qw
    out[3] = pw * qw - px * qx - py * qy - pz * qz


@njit(cache=True)
def qexp(vx, vy, vz, out):
    """Quaternion of the rotation vector (vx, vy, vz) rad into out."""
    a = math.sqrt(vx * vx + vy * vy + vz * vz)
    if a < 1e-8:
        k = 0.5 - a * a / 48.0
    else:
        k = math.sin(0.5 * a) / a
    out[0] = vx * k
    out[1] = vy * k
    out[2] = vz * k
    out[3] = math.cos(0.5 * a)


@njit(cache=True)
def qlog(q, out):
    """Rotation vector (3,) of the unit quaternion q (shortest rotation) into out."""
    x, y, z, w = q[0], q[1], q[2], q[3]
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-8:
        k = 2.0 / w
    else:
        k = 2.0 * math.atan2(s, w) / s
    out[0] = x * k
    out[1] = y * k
    out[2] = z * k


@njit(cache=True)
def qnormalize(q):
    """Normalise q in place, w >= 0."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[3] < 0.0:
        n = -n
    for i in range(4):
        q[i] /= n


@njit(cache=True)
def up_in_body(q, out):
    """World z axis expressed in the body frame: R(q).T @ [0, 0, 1]."""
    x, y, z, w = q[0], q[1], q[2], q[3]
    out[0] = 2.0 * (x * z - w * y)
    out[1] = 2.0 * (y * z + w * x)
    out[2] = 1.0 - 2.0 * (x * x + y * y)


@njit(cache=True)
def cholesky(a, out):
    """Lower Cholesky factor of a into out; False if a is not positive definite."""
    n = a.shape[0]
    for i in range(n):
        for j in range(i + 1):
            s = a[i, j]
            for k in range(j):
                s -= out[i, k] * out[j, k]
            if i == j:
                if s <= 0.0 or not math.isfinite(s):
                    return False
                out[i, i] = math.sqrt(s)
            else:
                out[i, j] = s / out[j, j]
        for j in range(i + 1, n):
            out[i, j] = 0.0
    return True


@njit(cache=True)
def detect(aux, gyro, accel, bias, dt, prm):
    """Update the rest and frozen-gyro detectors with one sample; return flag bits."""
    flags = 0
    if aux[A_INIT] == 0.0:
        for i in range(3):
            aux[A_LP_GYRO + i] = gyro[i]
            aux[A_LP_ACCEL + i] = accel[i]
        aux[A_INIT] = 1.0
    alpha = dt / (prm[P_REST_TAU] + dt)
    dg = 0.0
    da = 0.0
    rate = 0.0
    for i in range(3):
        aux[A_LP_GYRO + i] += alpha * (gyro[i] - aux[A_LP_GYRO + i])
        aux[A_LP_ACCEL + i] += alpha * (accel[i] - aux[A_LP_ACCEL + i])
        dg += (gyro[i] - aux[A_LP_GYRO + i]) ** 2
        da += (accel[i] - aux[A_LP_ACCEL + i]) ** 2
        rate += (aux[A_LP_GYRO + i] - bias[i]) ** 2
    # at rest: the gyro is steady and near the bias, the accelerometer steady
    if (math.sqrt(dg) < prm[P_REST_GYRO] and math.sqrt(rate) < prm[P_REST_GYRO]
            and math.sqrt(da) < prm[P_REST_ACCEL]):
        aux[A_REST_T] += dt
    else:
        aux[A_REST_T] = 0.0
    if aux[A_REST_T] >= prm[P_REST_TIME]:
        flags |= F_REST
    # frozen gyro: ring of the last FROZEN_WINDOW samples
    pos = int(aux[A_RING_POS])
    base = A_RING + pos * 6
    for i in range(3):
        aux[base + i] = gyro[i]
        aux[base + 3 + i] = accel[i]
    aux[A_RING_POS] = (pos + 1) % FROZEN_WINDOW
    if aux[A_RING_N] < FROZEN_WINDOW:
        aux[A_RING_N] += 1.0
    aux[A_FROZEN] = 0.0
    if aux[A_RING_N] >= FROZEN_WINDOW:
        # the gyro is steady (spread within its noise) and claims a rotation, while the
        # accelerometer changes far more than that rotation can explain
        gstd_max = 0.0
        off2 = 0.0
        arange2 = 0.0
        stuck = False     # an output that repeats exactly: a live sensor always has noise
        for c in range(6):
            m = 0.0
            lo = np.inf
            hi = -np.inf
            for k in range(FROZEN_WINDOW):
                x = aux[A_RING + k * 6 + c]
                m += x
                lo = min(lo, x)
                hi = max(hi, x)
            m /= FROZEN_WINDOW
            if c < 3:
                v = 0.0
                for k in range(FROZEN_WINDOW):
                    v += (aux[A_RING + k * 6 + c] - m) ** 2
                gstd_max = max(gstd_max, math.sqrt(v / FROZEN_WINDOW))
                off2 += (m - bias[c]) ** 2
                if hi == lo:
                    stuck = True
            else:
                arange2 += (hi - lo) ** 2
        explained = math.sqrt(off2) * prm[P_GRAVITY] * dt * FROZEN_WINDOW
        if (stuck and gstd_max <= prm[P_FROZEN_GYRO] and math.sqrt(off2) >= prm[P_FROZEN_OFFSET]
                and math.sqrt(arange2) >= prm[P_FROZEN_ACCEL]
                and math.sqrt(arange2) >= prm[P_FROZEN_RATIO] * explained):
            aux[A_FROZEN] = 1.0
            flags |= F_FROZEN
    if aux[A_FORCE_FROZEN] != 0.0:
        aux[A_FROZEN] = 1.0
        flags |= F_FROZEN
    return flags


def seed_lowpass(aux, accel, elapsed):
    """Start the accel low-pass of :func:`lowpass_accel` from an average of ``elapsed`` s.

    ``accel`` (3,) is in the body axes of the next sample, which becomes the strapdown
    frame's origin.
    """
    aux[A_QGYR:A_QGYR + 4] = (0.0, 0.0, 0.0, 1.0)
    aux[A_ACC_LP:A_ACC_LP + 3] = accel
    aux[A_LP2:A_LP2 + 3] = 0.0
    aux[A_ACC_INIT] = 1.0
    aux[A_ACC_T] = elapsed


@njit(cache=True)
def lowpass_accel(aux, gyro, accel, bias, dt, prm, frozen, out):
    """Low-pass the accelerometer in a frame that turns with the gyro.

    The result is written to ``out`` in body axes, m/s^2.

    Gravity is constant in the strapdown frame while linear accelerations of a body
    that goes nowhere average out, so the low-pass removes them without delaying the
    gravity direction (the idea of VQF, Laidig & Seel 2023). It starts as a running
    mean (as VQF's does) and becomes exponential after ``accel_tau``. A frozen gyro
    restarts it. Offline (``aux[A_ZM_SET]`` set) the output is ``aux[A_ZM:A_ZM + 3]``,
    the two-sided low-pass of :func:`._smoother.strapdown_lowpass`, the causal state
    still advancing.
    """
    qg = aux[A_QGYR:A_QGYR + 4]
    if aux[A_ACC_INIT] == 0.0:
        qg[0], qg[1], qg[2], qg[3] = 0.0, 0.0, 0.0, 1.0
    dq = np.empty(4)
    tmp = np.empty(4)
    if not frozen:
        qexp((gyro[0] - bias[0]) * dt, (gyro[1] - bias[1]) * dt, (gyro[2] - bias[2]) * dt, dq)
        qmul(qg, dq, tmp)
        qg[:] = tmp
        qnormalize(qg)
    # accel into the strapdown frame: qg * a * conj(qg)
    x, y, z, w = qg[0], qg[1], qg[2], qg[3]
    ax, ay, az = accel[0], accel[1], accel[2]
    tx = 2.0 * (y * az - z * ay)
    ty = 2.0 * (z * ax - x * az)
    tz = 2.0 * (x * ay - y * ax)
    ix = ax + w * tx + (y * tz - z * ty)
    iy = ay + w * ty + (z * tx - x * tz)
    iz = az + w * tz + (x * ty - y * tx)
    lp = aux[A_ACC_LP:A_ACC_LP + 3]
    if aux[A_ACC_INIT] == 0.0 or frozen:
        lp[0], lp[1], lp[2] = ix, iy, iz
        aux[A_LP2], aux[A_LP2 + 1], aux[A_LP2 + 2] = 0.0, 0.0, 0.0
        aux[A_ACC_INIT] = 1.0
        aux[A_ACC_T] = 0.0
    else:
        # a running mean until accel_tau of data is in, then exponential: one sample
        # (vibration, a jolt) never dominates the start, and a slow transient from a bad
        # start is not mistaken for a rotation the gyro missed (i.e. for gyro bias)
        aux[A_ACC_T] += dt
        alpha = dt / (min(prm[P_ACCEL_TAU], aux[A_ACC_T]) + dt)
        lp[0] += alpha * (ix - lp[0])
        lp[1] += alpha * (iy - lp[1])
        lp[2] += alpha * (iz - lp[2])
        # linear acceleration: the accel's departure from the low-pass, itself low-passed
        # over ACT_TAU (vibration above a few Hz, which the low-pass removes whole, is
        # not counted); its mean square sets how much the measurement is trusted
        # (accel_activity)
        l2 = aux[A_LP2:A_LP2 + 3]
        beta = dt / (ACT_TAU + dt)
        l2[0] += beta * (ix - lp[0] - l2[0])
        l2[1] += beta * (iy - lp[1] - l2[1])
        l2[2] += beta * (iz - lp[2] - l2[2])
        d2 = l2[0] ** 2 + l2[1] ** 2 + l2[2] ** 2
        aux[A_ACT] += alpha * (d2 - aux[A_ACT])
    # back into body axes: conj(qg) * lp * qg
    x, y, z = -x, -y, -z
    tx = 2.0 * (y * lp[2] - z * lp[1])
    ty = 2.0 * (z * lp[0] - x * lp[2])
    tz = 2.0 * (x * lp[1] - y * lp[0])
    out[0] = lp[0] + w * tx + (y * tz - z * ty)
    out[1] = lp[1] + w * ty + (z * tx - x * tz)
    out[2] = lp[2] + w * tz + (x * ty - y * tx)
    if aux[A_ZM_SET] != 0.0:
        out[0], out[1], out[2] = aux[A_ZM], aux[A_ZM + 1], aux[A_ZM + 2]


@njit(cache=True)
def process_var(gyro, b, prm, frozen):
    """Orientation process noise density, rad^2/s: angle random walk plus rate-proportional."""
    if frozen:
        return prm[P_FAULT_NOISE] ** 2
    r2 = (gyro[0] - b[0]) ** 2 + (gyro[1] - b[1]) ** 2 + (gyro[2] - b[2]) ** 2
    return prm[P_GYRO_NOISE] ** 2 + prm[P_RATE_NOISE] ** 2 * r2


@njit(cache=True)
def ukf_step(q, b, P, gyro, accel, dt, prm, aux, estimate_bias):
    """Advance the filter by one sample in place; return flag bits (F_*).

    :param q: (4,) orientation, updated in place.
    :param b: (3,) gyro bias in rad/s, updated in place (unchanged if not estimate_bias).
    :param P: (n, n) error covariance, updated in place.
    :param gyro: (3,) rad/s.  :param accel: (3,) m/s^2 specific force.
    :param dt: s since the previous sample, > 0 (clamped to prm[P_MAX_DT]).
    """
    n = P.shape[0]
    if dt > prm[P_MAX_DT]:
        dt = prm[P_MAX_DT]
    flags = detect(aux, gyro, accel, b, dt, prm)
    frozen = (flags & F_FROZEN) != 0
    # rate used for propagation: a frozen gyro is not trusted
    w = np.empty(3)
    for i in range(3):
        w[i] = 0.0 if frozen else gyro[i]
    qv = process_var(gyro, b, prm, frozen)
    Pq = P.copy()
    for i in range(3):
        Pq[i, i] += qv * dt
    if n == 6:
        for i in range(3, 6):
            Pq[i, i] += prm[P_BIAS_NOISE] ** 2 * dt
    L = np.empty((n, n))
    if not cholesky(Pq, L):
        # repair: keep only the (floored) diagonal, then factor again
        for i in range(n):
            d = max(abs(Pq[i, i]), 1e-12)
            for j in range(n):
                Pq[i, j] = 0.0
            Pq[i, i] = d
        cholesky(Pq, L)
        flags |= F_COV_REPAIRED
    m = 2 * n
    scale = math.sqrt(n)
    sq = np.empty((m, 4))      # propagated sigma quaternions
    sb = np.empty((m, 3))      # sigma biases
    tmp = np.empty(4)
    dq = np.empty(4)
    for j in range(m):
        col = j % n
        sgn = 1.0 if j < n else -1.0
        qexp(sgn * scale * L[0, col], sgn * scale * L[1, col], sgn * scale * L[2, col], dq)
        qmul(q, dq, tmp)
        for i in range(3):
            sb[j, i] = b[i] + (sgn * scale * L[3 + i, col] if n == 6 else 0.0)
        if frozen:
            qexp(0.0, 0.0, 0.0, dq)
        else:
            qexp((w[0] - sb[j, 0]) * dt, (w[1] - sb[j, 1]) * dt, (w[2] - sb[j, 2]) * dt, dq)
        qmul(tmp, dq, sq[j])
    # iterative quaternion mean, started at the propagated mean state
    qm = np.empty(4)
    if frozen:
        qm[:] = q
    else:
        qexp((w[0] - b[0]) * dt, (w[1] - b[1]) * dt, (w[2] - b[2]) * dt, dq)
        qmul(q, dq, qm)
    E = np.empty((m, 3))
    qinv = np.empty(4)
    ebar = np.zeros(3)
    for _ in range(int(prm[P_MAX_ITER])):
        qinv[0], qinv[1], qinv[2], qinv[3] = -qm[0], -qm[1], -qm[2], qm[3]
        ebar[:] = 0.0
        for j in range(m):
            qmul(qinv, sq[j], tmp)
            qlog(tmp, E[j])
            for i in range(3):
                ebar[i] += E[j, i] / m
        qexp(ebar[0], ebar[1], ebar[2], dq)
        qmul(qm, dq, tmp)
        qm[:] = tmp
        qnormalize(qm)
        if math.sqrt(ebar[0] ** 2 + ebar[1] ** 2 + ebar[2] ** 2) < prm[P_MEAN_TOL]:
            break
    # residuals about the final mean
    qinv[0], qinv[1], qinv[2], qinv[3] = -qm[0], -qm[1], -qm[2], qm[3]
    W = np.empty((m, n))
    bm = np.zeros(3)
    for j in range(m):
        for i in range(3):
            bm[i] += sb[j, i] / m
    for j in range(m):
        qmul(qinv, sq[j], tmp)
        qlog(tmp, E[j])
        for i in range(3):
            W[j, i] = E[j, i]
        if n == 6:
            for i in range(3):
                W[j, 3 + i] = sb[j, i] - bm[i]
    Pp = np.zeros((n, n))
    for j in range(m):
        for r in range(n):
            for c in range(n):
                Pp[r, c] += W[j, r] * W[j, c] / m
    # accelerometer update
    g = prm[P_GRAVITY]
    an = math.sqrt(accel[0] ** 2 + accel[1] ** 2 + accel[2] ** 2)
    zm = np.empty(3)
    lowpass_accel(aux, gyro, accel, b, dt, prm, frozen, zm)
    zn = math.sqrt(zm[0] ** 2 + zm[1] ** 2 + zm[2] ** 2)
    # the measurement is the low-passed accel: what is left of linear acceleration in
    # it shows as its magnitude departing from g (the raw |a| would also count the
    # oscillating accelerations that the low-pass has already removed)
    dev = abs(zn - g) / g
    dx = np.zeros(n)
    if an > 0.0 and zn > 0.0 and dev <= prm[P_ACCEL_GATE]:
        flags |= F_ACCEL_USED
        Z = np.empty((m, 3))
        zbar = np.zeros(3)
        for j in range(m):
            up_in_body(sq[j], Z[j])
            for i in range(3):
                zbar[i] += Z[j, i] / m
        r = prm[P_ACCEL_NOISE] ** 2 * (1.0 + (dev / prm[P_ACCEL_ADAPT]) ** 2) + (
            prm[P_ACTIVITY] ** 2 * aux[A_ACT] / (g * g))
        Pzz = np.zeros((3, 3))
        Pxz = np.zeros((n, 3))
        for j in range(m):
            for i in range(3):
                zi = Z[j, i] - zbar[i]
                for k in range(3):
                    Pzz[i, k] += zi * (Z[j, k] - zbar[k]) / m
                for k in range(n):
                    Pxz[k, i] += W[j, k] * zi / m
        for i in range(3):
            Pzz[i, i] += r
        K = Pxz @ np.linalg.inv(Pzz)
        # gravity says nothing about heading: remove the gain's component about the
        # world vertical (u, in body axes), so accel corrections never turn the heading
        u = np.empty(3)
        up_in_body(qm, u)
        for c in range(3):
            d = u[0] * K[0, c] + u[1] * K[1, c] + u[2] * K[2, c]
            for i in range(3):
                K[i, c] -= d * u[i]
        innov = np.empty(3)
        for i in range(3):
            innov[i] = zm[i] / zn - zbar[i]
        dx = K @ innov
        # covariance update valid for any gain
        KPxz = K @ np.ascontiguousarray(Pxz.T)
        Pp = Pp - KPxz - KPxz.T + K @ Pzz @ np.ascontiguousarray(K.T)
    elif an > 0.0:
        flags |= F_ACCEL_GATED
    qexp(dx[0], dx[1], dx[2], dq)
    qmul(qm, dq, q)
    qnormalize(q)
    if n == 6 and estimate_bias:
        for i in range(3):
            b[i] = bm[i] + dx[3 + i]
    # zero-rate update of the bias while at rest (linear: H = [0 I])
    if n == 6 and estimate_bias and (flags & F_REST) != 0 and not frozen:
        Sb = np.ascontiguousarray(Pp[3:, 3:])
        for i in range(3):
            Sb[i, i] += prm[P_REST_NOISE] ** 2
        Kb = np.ascontiguousarray(Pp[:, 3:]) @ np.linalg.inv(Sb)
        innov = np.empty(3)
        for i in range(3):
            innov[i] = aux[A_LP_GYRO + i] - b[i]
        dxb = Kb @ innov
        qexp(dxb[0], dxb[1], dxb[2], dq)
        qmul(q, dq, tmp)
        q[:] = tmp
        qnormalize(q)
        for i in range(3):
            b[i] += dxb[3 + i]
        Pp = Pp - Kb @ np.ascontiguousarray(Pp[3:, :])
    for r in range(n):
        for c in range(n):
            P[r, c] = 0.5 * (Pp[r, c] + Pp[c, r])
    return flags


@njit(cache=True)
def run_batch(dts, gyro, accel, q, b, P, prm, aux, estimate_bias, out_q, out_p, out_flags):
    """Run ukf_step over arrays; write orientation (N, 4), covariance (N, 3, 3), flags (N,)."""
    for k in range(dts.shape[0]):
        if dts[k] > 0.0:
            out_flags[k] = ukf_step(q, b, P, gyro[k], accel[k], dts[k], prm, aux, estimate_bias)
        else:
            out_flags[k] = 0
        out_q[k] = q
        out_p[k] = P[:3, :3]
