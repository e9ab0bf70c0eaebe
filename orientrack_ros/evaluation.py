"""Evaluation against ground truth: errors and the orientation plot (no ROS needed).

The comparison is the seed's: ground truth, the UKF, gyro-only integration and the
accelerometer-only tilt, as roll, pitch and yaw over time, plus the UKF error over time.
Errors are RMS after removing the constant heading offset between the estimate's world
frame and the motion-capture one (and, on request, a constant body-frame rotation).
"""

import os
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .core import quaternion as quat
from .core.calibration import interpolate_quat
from .core.errors import OrientrackError
from .core.metrics import ErrorReport, error_angles, orientation_errors
from .io.bags import BagSource, stamp_seconds
from .io.importers import GT_TOPIC, IMU_TOPIC

ESTIMATE_TOPICS = ('/orientation', '/imu/data')
MOSAIC_TOPIC = '/mosaic/orientation'


@dataclass
class Streams:
    """What a bag holds for evaluation (stamps in s)."""

    imu_t: Optional[np.ndarray] = None
    gyro: Optional[np.ndarray] = None
    accel: Optional[np.ndarray] = None
    gt_t: Optional[np.ndarray] = None
    gt_q: Optional[np.ndarray] = None
    est_t: Optional[np.ndarray] = None
    est_q: Optional[np.ndarray] = None
    est_topic: str = ''
    mosaic_t: Optional[np.ndarray] = None   #: mosaic/orientation (visual-inertial)
    mosaic_q: Optional[np.ndarray] = None


def _quat_of(m):
    q = m.quaternion if hasattr(m, 'quaternion') else m.orientation
    return [q.x, q.y, q.z, q.w]


def read_streams(path, progress=None):
    """IMU input, ground truth and any recorded estimate of a bag."""
    s = Streams()
    with BagSource(path) as bag:
        if IMU_TOPIC in bag.topics:
            msgs = bag.read_topic(IMU_TOPIC, progress)
            s.imu_t = np.array([stamp_seconds(m) for _, m in msgs])
            s.gyro = np.array([[m.angular_velocity.x, m.angular_velocity.y,
                                m.angular_velocity.z] for _, m in msgs])
            s.accel = np.array([[m.linear_acceleration.x, m.linear_acceleration.y,
                                 m.linear_acceleration.z] for _, m in msgs])
        if GT_TOPIC in bag.topics:
            msgs = bag.read_topic(GT_TOPIC, progress)
            s.gt_t = np.array([stamp_seconds(m) for _, m in msgs])
            s.gt_q = np.array([_quat_of(m) for _, m in msgs])
        if MOSAIC_TOPIC in bag.topics:
            msgs = bag.read_topic(MOSAIC_TOPIC, progress)
            s.mosaic_t = np.array([stamp_seconds(m) for _, m in msgs])
            s.mosaic_q = np.array([_quat_of(m) for _, m in msgs])
        for topic in ESTIMATE_TOPICS:
            if topic in bag.topics:
                msgs = bag.read_topic(topic, progress)
                s.est_t = np.array([stamp_seconds(m) for _, m in msgs])
                s.est_q = np.array([_quat_of(m) for _, m in msgs])
                s.est_topic = topic
                break
    return s


def gyro_only(t, gyro, q0):
    """Integrate the gyro alone from q0 (the seed's comparison curve)."""
    return quat.integrate_gyro(t, gyro, q0)


@dataclass
class Evaluation:
    """Errors of the estimate (and of the comparison curves) against ground truth."""

    ukf: ErrorReport
    gyro_only: Optional[ErrorReport]
    accel_inclination: Optional[float]
    n: int
    span: float
    label: str = 'orientrack UKF'   #: name of the scored estimator
    extra: list = None   #: [(name, ErrorReport)] more estimators (mosaic/orientation)

    def table(self):
        """Markdown table."""
        rows = ['| estimator | total | inclination | heading |', '|---|---|---|---|',
                f'| {self.label} | {self.ukf.total:.2f} | {self.ukf.inclination:.2f} | '
                f'{self.ukf.heading:.2f} |']
        if self.gyro_only is not None:
            g = self.gyro_only
            rows.append(f'| gyro only | {g.total:.2f} | {g.inclination:.2f} | '
                        f'{g.heading:.2f} |')
        if self.accel_inclination is not None:
            rows.append(f'| accelerometer tilt only | - | {self.accel_inclination:.2f} | - |')
        for name, r in self.extra or ():
            rows.append(f'| {name} | {r.total:.2f} | {r.inclination:.2f} | {r.heading:.2f} |')
        return '\n'.join(rows)


def score_mosaic(mosaic_t, mosaic_q, est_t, est_q, gt_t, gt_q, body_alignment=False):
    """Rows for mosaic/orientation and for the estimate at the same (frame) stamps.

    Returns ``[(name, ErrorReport)]``; empty when the two do not overlap.
    """
    mosaic_t = np.asarray(mosaic_t, float)
    inside = (mosaic_t >= max(gt_t[0], est_t[0])) & (mosaic_t <= min(gt_t[-1], est_t[-1]))
    if inside.sum() < 2:
        return []
    t, q = mosaic_t[inside], quat.normalize(np.asarray(mosaic_q, float)[inside])
    gt = interpolate_quat(gt_t, gt_q, t)
    est = interpolate_quat(est_t, quat.normalize(np.asarray(est_q, float)), t)
    ok = np.all(np.isfinite(est), axis=1)
    if ok.sum() < 2:
        return []
    return [('mosaic/orientation (visual-inertial)',
             orientation_errors(q[ok], gt[ok], body_alignment=body_alignment)),
            ('orientrack UKF at the same frame stamps',
             orientation_errors(est[ok], gt[ok], body_alignment=body_alignment))]


def evaluate(est_t, est_q, gt_t, gt_q, imu_t=None, gyro=None, accel=None, plot=None,
             title='', body_alignment=False, label='orientrack UKF'):
    """Score an estimate against ground truth; write the orientation plot if ``plot``.

    The estimate is compared at its own stamps (ground truth slerped there). ``label``
    names it in the table and the plot.
    """
    est_t, est_q = np.asarray(est_t, float), quat.normalize(np.asarray(est_q, float))
    if est_t.shape[0] < 2:
        raise OrientrackError('the estimate has fewer than 2 samples')
    inside = (est_t >= gt_t[0]) & (est_t <= gt_t[-1])
    est_t, est_q = est_t[inside], est_q[inside]
    if est_t.shape[0] < 2:
        raise OrientrackError('estimate and ground truth do not overlap in time')
    gt = interpolate_quat(gt_t, gt_q, est_t)
    ukf = orientation_errors(est_q, gt, body_alignment=body_alignment)
    g_rep = acc_incl = None
    gyr_q = acc_q = None
    if imu_t is not None:
        sel = (imu_t >= est_t[0]) & (imu_t <= est_t[-1])
        ti = imu_t[sel]
        if ti.shape[0] > 2:
            q0 = interpolate_quat(est_t, est_q, ti[:1])[0]
            gyr_q = interpolate_quat(ti, gyro_only(ti, gyro[sel], q0), est_t)
            g_rep = orientation_errors(gyr_q, gt, body_alignment=body_alignment)
            acc_q = interpolate_quat(ti, quat.tilt_from_accel(accel[sel]), est_t)
            acc_incl = float(np.sqrt(np.nanmean(np.degrees(error_angles(acc_q, gt)[:, 1]) ** 2)))
    ev = Evaluation(ukf, g_rep, acc_incl, int(est_t.shape[0]), float(est_t[-1] - est_t[0]),
                    label)
    if plot:
        plot_orientation(plot, est_t, est_q, gt, ukf, gyr_q, acc_q, title, label)
    return ev


def _aligned(q, rep):
    """Apply an ErrorReport's alignment so the curve overlays the ground truth."""
    h = np.array([0.0, 0.0, np.sin(rep.heading_offset / 2), np.cos(rep.heading_offset / 2)])
    return quat.multiply(quat.multiply(h, q), rep.body_alignment)


def _euler_deg(q, ref=None):
    e = np.degrees(quat.to_euler(q))
    e[:, 2] = np.degrees(np.unwrap(np.radians(e[:, 2])))
    if ref is not None and np.isfinite(ref[0, 2]) and np.isfinite(e[0, 2]):
        e[:, 2] -= 360.0 * np.round((e[0, 2] - ref[0, 2]) / 360.0)
    return e


def plot_orientation(path, t, q_est, q_gt, rep, q_gyro=None, q_acc=None, title='',
                     label='orientrack UKF'):
    """Roll, pitch, yaw of ground truth, UKF, gyro only, accel only; error over time."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    tt = t - t[0]
    gt = _euler_deg(q_gt)
    est = _euler_deg(_aligned(q_est, rep), gt)
    fig, axes = plt.subplots(4, 1, figsize=(11, 11), sharex=True)
    names = ['roll', 'pitch', 'yaw']
    gyr = _euler_deg(_aligned(q_gyro, rep), gt) if q_gyro is not None else None
    acc = _euler_deg(q_acc) if q_acc is not None else None
    for i, ax in enumerate(axes[:3]):
        ax.plot(tt, gt[:, i], color='k', lw=2.2, label='ground truth')
        if gyr is not None:
            ax.plot(tt, gyr[:, i], color='tab:orange', lw=1, label='gyro only')
        if acc is not None and i < 2:
            ax.plot(tt, acc[:, i], color='tab:green', lw=0.7, alpha=0.8,
                    label='accelerometer only')
        ax.plot(tt, est[:, i], color='tab:blue', lw=1.2, label=label)
        ax.set_ylabel(f'{names[i]} (deg)')
        ax.grid(alpha=0.3)
    axes[0].legend(loc='upper right', ncol=4, fontsize=8)
    err = np.degrees(error_angles(_aligned(q_est, rep), quat.normalize(q_gt)))
    ax = axes[3]
    ax.plot(tt, err[:, 0], label=f'total (RMS {rep.total:.2f})', color='tab:red')
    ax.plot(tt, err[:, 1], label=f'inclination (RMS {rep.inclination:.2f})', color='tab:purple')
    ax.plot(tt, err[:, 2], label=f'heading (RMS {rep.heading:.2f})', color='tab:gray')
    ax.set_ylabel('UKF error (deg)')
    ax.set_xlabel('time (s)')
    ax.grid(alpha=0.3)
    ax.legend(loc='upper right', fontsize=8)
    fig.suptitle(title or 'orientation against ground truth')
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
