"""Vectorised numpy implementation of the UKF step.

The reference the compiled kernel is tested against. Same arguments and in-place
semantics as :func:`._kernel.ukf_step`. It never calls a numba-compiled function (the
detectors run as their plain-Python versions), so it works at once with a cold numba
cache: :mod:`.jit_handover` runs it while the kernel compiles.
"""

import numpy as np

from . import _kernel as K
from . import quaternion as quat
from .jit_handover import pure_python

_detect = pure_python(K.detect)
_lowpass_accel = pure_python(K.lowpass_accel)
process_var = pure_python(K.process_var)


def ukf_step_reference(q, b, P, gyro, accel, dt, prm, aux, estimate_bias):
    """One UKF step in plain numpy; see :func:`orientrack_ros.core._kernel.ukf_step`."""
    n = P.shape[0]
    dt = min(dt, prm[K.P_MAX_DT])
    flags = _detect(aux, gyro, accel, b, dt, prm)
    frozen = bool(flags & K.F_FROZEN)
    w = np.zeros(3) if frozen else np.asarray(gyro, dtype=float)
    qv = process_var(np.asarray(gyro, dtype=float), b, prm, frozen)
    noise = np.full(n, qv * dt)
    if n == 6:
        noise[3:] = prm[K.P_BIAS_NOISE] ** 2 * dt
    Pq = P + np.diag(noise)
    try:
        L = np.linalg.cholesky(Pq)
    except np.linalg.LinAlgError:
        L = np.diag(np.sqrt(np.maximum(np.abs(np.diag(Pq)), 1e-12)))
        flags |= K.F_COV_REPAIRED
    m = 2 * n
    D = np.sqrt(n) * np.concatenate([L.T, -L.T])            # (m, n) sigma offsets
    sq = quat.multiply(q, quat.from_rotvec(D[:, :3]))
    sb = b + (D[:, 3:] if n == 6 else 0.0)
    rate = np.zeros((m, 3)) if frozen else (w - sb) * dt
    sq = quat.multiply(sq, quat.from_rotvec(rate))
    qm = q if frozen else quat.multiply(q, quat.from_rotvec((w - b) * dt))
    for _ in range(int(prm[K.P_MAX_ITER])):
        e = quat.to_rotvec(quat.multiply(quat.conjugate(qm), sq))
        ebar = e.mean(axis=0)
        qm = quat.normalize(quat.multiply(qm, quat.from_rotvec(ebar)))
        if np.linalg.norm(ebar) < prm[K.P_MEAN_TOL]:
            break
    e = quat.to_rotvec(quat.multiply(quat.conjugate(qm), sq))
    bm = sb.mean(axis=0) if n == 6 else b
    W = np.concatenate([e, sb - bm], axis=1) if n == 6 else e
    Pp = W.T @ W / m
    g = prm[K.P_GRAVITY]
    an = np.linalg.norm(accel)
    zm = np.empty(3)
    _lowpass_accel(aux, gyro, accel, b, dt, prm, frozen, zm)
    zn = np.linalg.norm(zm)
    dev = abs(zn - g) / g     # of the low-passed accel, the measurement used
    dx = np.zeros(n)
    if an > 0 and zn > 0 and dev <= prm[K.P_ACCEL_GATE]:
        flags |= K.F_ACCEL_USED
        Z = quat.rotate_inverse(sq, np.array([0.0, 0.0, 1.0]))
        zbar = Z.mean(axis=0)
        dZ = Z - zbar
        Pzz = dZ.T @ dZ / m + np.eye(3) * (prm[K.P_ACCEL_NOISE] ** 2 * (
            1.0 + (dev / prm[K.P_ACCEL_ADAPT]) ** 2)
            + prm[K.P_ACTIVITY] ** 2 * aux[K.A_ACT] / prm[K.P_GRAVITY] ** 2)
        Pxz = W.T @ dZ / m
        gain = Pxz @ np.linalg.inv(Pzz)
        u = quat.rotate_inverse(qm, np.array([0.0, 0.0, 1.0]))
        gain[:3] -= np.outer(u, u @ gain[:3])
        dx = gain @ (zm / zn - zbar)
        KPxz = gain @ Pxz.T
        Pp = Pp - KPxz - KPxz.T + gain @ Pzz @ gain.T
    elif an > 0:
        flags |= K.F_ACCEL_GATED
    qnew = quat.normalize(quat.multiply(qm, quat.from_rotvec(dx[:3])))
    bnew = bm + dx[3:] if (n == 6 and estimate_bias) else np.asarray(b, dtype=float)
    if n == 6 and estimate_bias and (flags & K.F_REST) and not frozen:
        Sb = Pp[3:, 3:] + np.eye(3) * prm[K.P_REST_NOISE] ** 2
        gain = Pp[:, 3:] @ np.linalg.inv(Sb)
        dxb = gain @ (aux[K.A_LP_GYRO:K.A_LP_GYRO + 3] - bnew)
        qnew = quat.normalize(quat.multiply(qnew, quat.from_rotvec(dxb[:3])))
        bnew = bnew + dxb[3:]
        Pp = Pp - gain @ Pp[3:, :]
    q[:] = qnew
    b[:] = bnew
    P[:] = 0.5 * (Pp + Pp.T)
    return flags


def run_batch_reference(dts, gyro, accel, q, b, P, prm, aux, estimate_bias, out_q, out_p,
                        out_flags):
    """:func:`._kernel.run_batch` with :func:`ukf_step_reference` (same arguments)."""
    for k in range(dts.shape[0]):
        if dts[k] > 0.0:
            out_flags[k] = ukf_step_reference(q, b, P, gyro[k], accel[k], dts[k], prm, aux,
                                              estimate_bias)
        else:
            out_flags[k] = 0
        out_q[k] = q
        out_p[k] = P[:3, :3]
