"""Compiled unscented Rauch-Tung-Striebel smoother over a UKF run (numba).

The fast path of ``estimate_orientation(..., smooth=True)``; the numpy implementation in
:mod:`orientrack_ros.core.smoother_reference` computes the same numbers and the tests
hold the two to each other.

Forward: :func:`forward` runs :func:`._kernel.ukf_step` (the causal filter) over the
recording and keeps every filtered state ``q_k, b_k, P_k`` and the flag bits. Its
accelerometer measurement is the two-sided strapdown low-pass of
:func:`strapdown_lowpass` instead of the causal one (the kernel's ``A_ZM`` override).
After the backward pass :func:`hold_heading` holds the heading across frozen-gyro
stretches.

Backward (:func:`backward`), from the last sample to the first: the prediction of step
``k`` is computed again from the stored filtered state ``k-1`` exactly as the filter
made it (:func:`predict`: same sigma points, same frozen-gyro model, same process noise),
giving the predicted mean ``qm, bm``, covariance ``Pp`` and the smoother gain
``G = C Pp^-1``. ``C`` is the covariance between the error of state ``k-1`` and the
predicted error; the sigma points spread ``P + Q dt`` (the filter adds the process
noise before propagating), so ``C = P (P + Q dt)^-1 sum_j D_j W_j^T / 2n`` with ``D_j``
the sigma offsets and ``W_j`` the propagated residuals. Then, in the tangent spaces
(``dtheta`` body frame, right-multiplied, as the filter):

* ``delta = [log(qm^-1 qs_k), bs_k - bm]``, ``dx = G delta``;
* ``qs_{k-1} = q_{k-1} exp(dx[:3])``, ``bs_{k-1} = b_{k-1} + dx[3:]``;
* ``Ps_{k-1} = P_{k-1} + G (Ps_k - Pp) G^T``.

Frozen-gyro steps (flag ``F_FROZEN`` of the forward pass) are smoothed with the model
the filter used there: orientation held, process noise ``gyro_fault_noise``. Their large
``Q`` makes ``G`` small, so the backward pass does not carry the wrong (frozen) gyro
dynamics across the stretch; the accelerometer on both sides still anchors roll and
pitch. The causal detector needs a full window of frozen samples before it fires, so
it integrates the first samples of each stretch at the frozen rate; offline, when a
first forward pass finds frozen samples, a second one treats the whole stretches
(:func:`frozen_stretches`) as frozen from their first sample. Skipped samples (zero
stamp step) keep the state of their neighbour.

:func:`forward` and :func:`predict` compile the kernel's functions into their cache
entries; numba alone would key them on this file only and load them stale after an
edit of ``_kernel.py``. :mod:`._jitcache` stamps every kernel with a hash of all of
``core/*.py`` instead.
"""

import math

import numpy as np

from . import _kernel as K
from . import quaternion as quat
from ._kernel import njit


def frozen_stretches(flags, gyro=None, tolerance=0.0):
    """(N,) bool: the samples of the frozen-gyro stretches the causal detector found.

    The detector flags a sample once its whole window (``FROZEN_WINDOW`` samples) looks
    frozen, so offline each flagged sample marks the window before it too: the first
    samples of a stretch, and short gaps in it, that the causal filter integrated.
    With ``gyro`` (N, 3) each stretch also grows over its neighbours whose every axis
    reads within ``tolerance`` (rad/s) of the stretch's median output: the detector
    misses the samples of a frozen stretch where the board moves too little to
    contradict the frozen rate, and a stuck output is stuck whatever the board does.
    """
    fr = (np.asarray(flags) & K.F_FROZEN) != 0
    out = fr.copy()
    for k in np.nonzero(fr)[0]:
        out[max(0, k - K.FROZEN_WINDOW + 1):k] = True
    if gyro is None or not out.any():
        return out
    n = out.shape[0]
    for a, b in _runs(out):
        med = np.median(gyro[a:b], axis=0)
        while a > 0 and np.all(np.abs(gyro[a - 1] - med) <= tolerance):
            a -= 1
        while b < n and np.all(np.abs(gyro[b] - med) <= tolerance):
            b += 1
        out[a:b] = True
    return out


def _runs(mask):
    """[(start, stop)] of the runs of True in a (N,) bool array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]))


def heading_of(q):
    """Heading (rad) of body-to-world quaternions (..., 4).

    The angle of ``h`` in ``q = Rz(h) * s``, ``s`` the smallest rotation taking the
    body's up (its view of the world z axis) to world z. Undefined only upside down.
    """
    return _twist_swing(q)[0]


def _twist_swing(q):
    """(heading (...,), swing (..., 4)) of quaternions (..., 4), see :func:`heading_of`."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # up in body: R(q)^T e_z
    ux, uy, uz = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    # s: rotation about (uy, -ux, 0) / |.| by acos(uz): half-angle form
    c = np.sqrt(np.maximum(0.5 * (1 + uz), 1e-300))
    s = np.stack([uy / (2 * c), -ux / (2 * c), np.zeros_like(c), c], -1)
    sc = s * np.array([-1.0, -1.0, -1.0, 1.0])
    tw = quat.multiply(q, sc)
    return 2 * np.arctan2(tw[..., 2], tw[..., 3]), s


def hold_heading(q, stretch):
    """Smoothed orientations with the heading held across each frozen-gyro stretch.

    While the gyro is frozen nothing observes the rotation about the vertical; the
    tilt corrections of the accelerometer, each about a horizontal axis, add up to a
    heading change of their own along the way (tens of degrees over a few seconds of
    motion on ESE 650). The estimate that assumes nothing is no heading change: in each
    stretch the orientation keeps its (smoothed) tilt and the heading of the sample
    before the stretch, and everything after the stretch is turned about the world
    vertical by the heading change the stretch had accumulated (a 6-D filter's
    heading is defined up to such a rotation). ``q`` (N, 4), ``stretch`` (N,) bool.
    """
    q = np.array(q, dtype=float)
    for a, b in _runs(np.asarray(stretch, dtype=bool)):
        if a == 0 or b >= q.shape[0]:
            continue
        h0 = heading_of(q[a - 1])
        h1 = heading_of(q[b])
        turn = np.array([0.0, 0.0, np.sin(0.5 * (h0 - h1)), np.cos(0.5 * (h0 - h1))])
        q[b:] = quat.multiply(turn, q[b:])
        _, s = _twist_swing(q[a:b])
        rz = np.array([0.0, 0.0, np.sin(0.5 * h0), np.cos(0.5 * h0)])
        q[a:b] = quat.normalize(quat.multiply(rz, s))
    return q


@njit(cache=True)
def strapdown_lowpass(dts, gyro, accel, bias, tau, breaks, out):
    """Two-sided low-pass of the accelerometer in a frame that turns with the gyro.

    The offline counterpart of :func:`._kernel.lowpass_accel`: the accel of every
    sample is taken into the gyro-strapdown frame (bias ``bias`` (3,) removed), low-passed
    there forward and backward in time (each a running mean for the first ``tau`` s,
    then exponential with time constant ``tau``), the two averaged and taken back into
    the sample's body axes. Gravity is constant in that frame; the linear accelerations
    of a body that goes nowhere average out on both sides of each sample, so the result
    neither lags nor leads the gravity direction (the causal low-pass sees only the past,
    over which the gyro's errors build up). ``breaks`` (N,) bool: samples whose gyro is not
    to be trusted (frozen stretches): their raw accel is used and the frame restarts on
    either side. Writes (N, 3) m/s^2 into ``out``.
    """
    n = dts.shape[0]
    qg = np.empty((n, 4))
    lp = np.empty((n, 3))
    a = np.empty(3)
    dq = np.empty(4)
    tmp = np.empty(4)
    cur = np.array([0.0, 0.0, 0.0, 1.0])
    for k in range(n):
        if k > 0 and not breaks[k] and not breaks[k - 1] and dts[k] > 0.0:
            K.qexp((gyro[k, 0] - bias[0]) * dts[k], (gyro[k, 1] - bias[1]) * dts[k],
                   (gyro[k, 2] - bias[2]) * dts[k], dq)
            K.qmul(cur, dq, tmp)
            cur[:] = tmp
            K.qnormalize(cur)
        elif breaks[k]:
            cur[0], cur[1], cur[2], cur[3] = 0.0, 0.0, 0.0, 1.0
        qg[k] = cur
        _rotate(cur, accel[k], lp[k])
    for k in range(n):
        out[k] = 0.0
    for sgn in (1, -1):
        acc_t = 0.0
        start = True
        for i in range(n):
            k = i if sgn == 1 else n - 1 - i
            if breaks[k]:
                start = True
                continue
            if start:
                a[:] = lp[k]
                acc_t = 0.0
                start = False
            else:
                step = dts[k] if sgn == 1 else dts[k + 1]
                acc_t += step
                alpha = step / (min(tau, acc_t) + step) if step > 0.0 else 0.0
                for j in range(3):
                    a[j] += alpha * (lp[k, j] - a[j])
            for j in range(3):
                out[k, j] += 0.5 * a[j]
    inv = np.empty(4)
    for k in range(n):
        if breaks[k]:
            out[k] = accel[k]
            continue
        inv[0], inv[1], inv[2], inv[3] = -qg[k, 0], -qg[k, 1], -qg[k, 2], qg[k, 3]
        a[:] = out[k]
        _rotate(inv, a, out[k])


@njit(cache=True)
def _rotate(q, v, out):
    """Rotate v by the unit quaternion q (x, y, z, w): out = R(q) v."""
    x, y, z, w = q[0], q[1], q[2], q[3]
    tx = 2.0 * (y * v[2] - z * v[1])
    ty = 2.0 * (z * v[0] - x * v[2])
    tz = 2.0 * (x * v[1] - y * v[0])
    out[0] = v[0] + w * tx + (y * tz - z * ty)
    out[1] = v[1] + w * ty + (z * tx - x * tz)
    out[2] = v[2] + w * tz + (x * ty - y * tx)


@njit(cache=True)
def forward(dts, gyro, accel, q, b, P, prm, aux, estimate_bias, force_frozen, zm, out_q,
            out_b, out_P, out_flags):
    """Run the filter; store q (N, 4), bias (N, 3), full P (N, n, n) and flags (N,).

    ``force_frozen`` (N,) bool: samples to treat as frozen-gyro whatever the detector
    says (:func:`frozen_stretches` of a first pass; all False: the causal filter).
    ``zm`` (N, 3): the low-passed accel the update uses in place of the causal
    low-pass (:func:`strapdown_lowpass`), or (0, 3): the causal filter's own.
    """
    override = zm.shape[0] == dts.shape[0]
    for k in range(dts.shape[0]):
        if dts[k] > 0.0:
            aux[K.A_FORCE_FROZEN] = 1.0 if force_frozen[k] else 0.0
            if override:
                aux[K.A_ZM_SET] = 1.0
                for i in range(3):
                    aux[K.A_ZM + i] = zm[k, i]
            out_flags[k] = K.ukf_step(q, b, P, gyro[k], accel[k], dts[k], prm, aux,
                                      estimate_bias)
            aux[K.A_FORCE_FROZEN] = 0.0
            aux[K.A_ZM_SET] = 0.0
        else:
            out_flags[k] = 0
        out_q[k] = q
        out_b[k] = b
        out_P[k] = P


@njit(cache=True)
def predict(q, b, P, gyro, dt, prm, frozen, qm, bm, Pp, G):
    """Redo the filter's prediction from (q, b, P); write qm, bm, Pp and the gain G.

    Same arithmetic as the prediction half of :func:`._kernel.ukf_step`.
    """
    n = P.shape[0]
    if dt > prm[K.P_MAX_DT]:
        dt = prm[K.P_MAX_DT]
    qv = K.process_var(gyro, b, prm, frozen)
    Pq = P.copy()
    for i in range(3):
        Pq[i, i] += qv * dt
    if n == 6:
        for i in range(3, 6):
            Pq[i, i] += prm[K.P_BIAS_NOISE] ** 2 * dt
    L = np.empty((n, n))
    if not K.cholesky(Pq, L):
        for i in range(n):
            d = max(abs(Pq[i, i]), 1e-12)
            for j in range(n):
                Pq[i, j] = 0.0
            Pq[i, i] = d
        K.cholesky(Pq, L)
    m = 2 * n
    scale = math.sqrt(n)
    sq = np.empty((m, 4))
    sb = np.empty((m, 3))
    D = np.empty((m, n))
    tmp = np.empty(4)
    dq = np.empty(4)
    for j in range(m):
        col = j % n
        sgn = 1.0 if j < n else -1.0
        for i in range(n):
            D[j, i] = sgn * scale * L[i, col]
        K.qexp(D[j, 0], D[j, 1], D[j, 2], dq)
        K.qmul(q, dq, tmp)
        for i in range(3):
            sb[j, i] = b[i] + (D[j, 3 + i] if n == 6 else 0.0)
        if frozen:
            K.qexp(0.0, 0.0, 0.0, dq)
        else:
            K.qexp((gyro[0] - sb[j, 0]) * dt, (gyro[1] - sb[j, 1]) * dt,
                   (gyro[2] - sb[j, 2]) * dt, dq)
        K.qmul(tmp, dq, sq[j])
    if frozen:
        qm[:] = q
    else:
        K.qexp((gyro[0] - b[0]) * dt, (gyro[1] - b[1]) * dt, (gyro[2] - b[2]) * dt, dq)
        K.qmul(q, dq, qm)
    E = np.empty((m, 3))
    qinv = np.empty(4)
    ebar = np.zeros(3)
    for _ in range(int(prm[K.P_MAX_ITER])):
        qinv[0], qinv[1], qinv[2], qinv[3] = -qm[0], -qm[1], -qm[2], qm[3]
        ebar[:] = 0.0
        for j in range(m):
            K.qmul(qinv, sq[j], tmp)
            K.qlog(tmp, E[j])
            for i in range(3):
                ebar[i] += E[j, i] / m
        K.qexp(ebar[0], ebar[1], ebar[2], dq)
        K.qmul(qm, dq, tmp)
        qm[:] = tmp
        K.qnormalize(qm)
        if math.sqrt(ebar[0] ** 2 + ebar[1] ** 2 + ebar[2] ** 2) < prm[K.P_MEAN_TOL]:
            break
    qinv[0], qinv[1], qinv[2], qinv[3] = -qm[0], -qm[1], -qm[2], qm[3]
    W = np.empty((m, n))
    bm[:] = 0.0
    for j in range(m):
        for i in range(3):
            bm[i] += sb[j, i] / m
    for j in range(m):
        K.qmul(qinv, sq[j], tmp)
        K.qlog(tmp, E[j])
        for i in range(3):
            W[j, i] = E[j, i]
        if n == 6:
            for i in range(3):
                W[j, 3 + i] = sb[j, i] - bm[i]
    Cdw = np.zeros((n, n))
    for r in range(n):
        for c in range(n):
            sp = 0.0
            sc = 0.0
            for j in range(m):
                sp += W[j, r] * W[j, c]
                sc += D[j, r] * W[j, c]
            Pp[r, c] = sp / m
            Cdw[r, c] = sc / m
    # C = P (P + Q)^-1 Cdw, G = C Pp^-1 (Pp, Pq symmetric)
    C = P @ np.linalg.solve(Pq, Cdw)
    G[:, :] = np.linalg.solve(Pp, np.ascontiguousarray(C.T)).T


@njit(cache=True)
def backward(dts, gyro, prm, fq, fb, fP, flags, out_q, out_b, out_P):
    """Smooth the stored forward states; write smoothed q, bias and P (all N)."""
    N = fq.shape[0]
    if N == 0:
        return
    n = fP.shape[1]
    out_q[N - 1] = fq[N - 1]
    out_b[N - 1] = fb[N - 1]
    out_P[N - 1] = fP[N - 1]
    qm = np.empty(4)
    bm = np.empty(3)
    Pp = np.empty((n, n))
    G = np.empty((n, n))
    qinv = np.empty(4)
    tmp = np.empty(4)
    e = np.empty(3)
    delta = np.zeros(n)
    dq = np.empty(4)
    for k in range(N - 1, 0, -1):
        if not dts[k] > 0.0:
            out_q[k - 1] = out_q[k]
            out_b[k - 1] = out_b[k]
            out_P[k - 1] = out_P[k]
            continue
        frozen = (flags[k] & K.F_FROZEN) != 0
        predict(fq[k - 1], fb[k - 1], fP[k - 1], gyro[k], dts[k], prm, frozen, qm, bm, Pp, G)
        qinv[0], qinv[1], qinv[2], qinv[3] = -qm[0], -qm[1], -qm[2], qm[3]
        K.qmul(qinv, out_q[k], tmp)
        K.qlog(tmp, e)
        for i in range(3):
            delta[i] = e[i]
        if n == 6:
            for i in range(3):
                delta[3 + i] = out_b[k, i] - bm[i]
        dx = G @ delta
        K.qexp(dx[0], dx[1], dx[2], dq)
        K.qmul(fq[k - 1], dq, tmp)
        K.qnormalize(tmp)
        out_q[k - 1] = tmp
        for i in range(3):
            out_b[k - 1, i] = fb[k - 1, i] + (dx[3 + i] if n == 6 else 0.0)
        Ps = fP[k - 1] + G @ (out_P[k] - Pp) @ np.ascontiguousarray(G.T)
        for r in range(n):
            for c in range(n):
                out_P[k - 1, r, c] = 0.5 * (Ps[r, c] + Ps[c, r])
