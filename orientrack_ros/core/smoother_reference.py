"""Vectorised numpy implementation of the unscented RTS smoother.

The reference :mod:`._smoother` is tested against: same arguments and outputs as
:func:`._smoother.predict` and :func:`._smoother.backward` (see there for the equations).
"""

import numpy as np

from . import _kernel as K
from . import quaternion as quat
from .ukf_reference import process_var


def predict_reference(q, b, P, gyro, dt, prm, frozen):
    """Redo the filter's prediction from (q, b, P); return (qm, bm, Pp, G)."""
    n = P.shape[0]
    dt = min(dt, prm[K.P_MAX_DT])
    qv = process_var(np.asarray(gyro, dtype=float), b, prm, frozen)
    noise = np.full(n, qv * dt)
    if n == 6:
        noise[3:] = prm[K.P_BIAS_NOISE] ** 2 * dt
    Pq = P + np.diag(noise)
    try:
        L = np.linalg.cholesky(Pq)
    except np.linalg.LinAlgError:
        Pq = np.diag(np.maximum(np.abs(np.diag(Pq)), 1e-12))
        L = np.sqrt(Pq)
    m = 2 * n
    D = np.sqrt(n) * np.concatenate([L.T, -L.T])            # (m, n) sigma offsets
    sq = quat.multiply(q, quat.from_rotvec(D[:, :3]))
    sb = b + (D[:, 3:] if n == 6 else 0.0)
    rate = np.zeros((m, 3)) if frozen else (gyro - sb) * dt
    sq = quat.multiply(sq, quat.from_rotvec(rate))
    qm = q if frozen else quat.multiply(q, quat.from_rotvec((gyro - b) * dt))
    for _ in range(int(prm[K.P_MAX_ITER])):
        e = quat.to_rotvec(quat.multiply(quat.conjugate(qm), sq))
        ebar = e.mean(axis=0)
        qm = quat.normalize(quat.multiply(qm, quat.from_rotvec(ebar)))
        if np.linalg.norm(ebar) < prm[K.P_MEAN_TOL]:
            break
    e = quat.to_rotvec(quat.multiply(quat.conjugate(qm), sq))
    bm = sb.mean(axis=0) if n == 6 else np.zeros(3)
    W = np.concatenate([e, sb - bm], axis=1) if n == 6 else e
    Pp = W.T @ W / m
    C = P @ np.linalg.solve(Pq, D.T @ W / m)
    G = np.linalg.solve(Pp, C.T).T
    return qm, bm, Pp, G


def backward_reference(dts, gyro, prm, fq, fb, fP, flags):
    """Smooth the stored forward states; return smoothed (q (N, 4), b (N, 3), P (N, n, n))."""
    N = fq.shape[0]
    sq, sb, sP = fq.copy(), fb.copy(), fP.copy()
    n = fP.shape[1] if N else 0
    for k in range(N - 1, 0, -1):
        if not dts[k] > 0:
            sq[k - 1], sb[k - 1], sP[k - 1] = sq[k], sb[k], sP[k]
            continue
        frozen = bool(flags[k] & K.F_FROZEN)
        qm, bm, Pp, G = predict_reference(fq[k - 1], fb[k - 1], fP[k - 1], gyro[k], dts[k],
                                          prm, frozen)
        delta = quat.to_rotvec(quat.multiply(quat.conjugate(qm), sq[k]))
        if n == 6:
            delta = np.concatenate([delta, sb[k] - bm])
        dx = G @ delta
        sq[k - 1] = quat.normalize(quat.multiply(fq[k - 1], quat.from_rotvec(dx[:3])))
        sb[k - 1] = fb[k - 1] + (dx[3:] if n == 6 else 0.0)
        Ps = fP[k - 1] + G @ (sP[k] - Pp) @ G.T
        sP[k - 1] = 0.5 * (Ps + Ps.T)
    return sq, sb, sP


def strapdown_lowpass_reference(dts, gyro, accel, bias, tau, breaks):
    """Return the (N, 3) two-sided strapdown low-pass of :func:`._smoother.strapdown_lowpass`."""
    n = dts.shape[0]
    qg = np.empty((n, 4))
    cur = np.array([0.0, 0.0, 0.0, 1.0])
    for k in range(n):
        if k > 0 and not breaks[k] and not breaks[k - 1] and dts[k] > 0:
            cur = quat.normalize(quat.multiply(cur, quat.from_rotvec((gyro[k] - bias) * dts[k])))
        elif breaks[k]:
            cur = np.array([0.0, 0.0, 0.0, 1.0])
        qg[k] = cur
    lp = quat.rotate(qg, accel)
    out = np.zeros((n, 3))
    for order in (range(n), range(n - 1, -1, -1)):
        a, acc_t, prev = None, 0.0, None
        for k in order:
            if breaks[k]:
                a = None
                continue
            if a is None:
                a, acc_t = lp[k].copy(), 0.0
            else:
                step = dts[k] if k > prev else dts[prev]
                acc_t += step
                a = a + (step / (min(tau, acc_t) + step) if step > 0 else 0.0) * (lp[k] - a)
            prev = k
            out[k] += 0.5 * a
    out = quat.rotate(quat.conjugate(qg), out)
    out[breaks] = accel[breaks]
    return out
