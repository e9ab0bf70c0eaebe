"""Readers of the ESE 650 and BROAD MATLAB recordings (scipy.io), returning SI arrays."""

import os
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..core.calibration import (FitSet, ImuCalibration, estimate_time_offset,
                                interpolate_quat, vicon_to_quat)
from ..core.errors import OrientrackError


@dataclass
class Recording:
    """An IMU recording in SI units with optional ground truth and camera frames."""

    t: np.ndarray                      #: (N,) s
    gyro: np.ndarray                   #: (N, 3) rad/s
    accel: np.ndarray                  #: (N, 3) m/s^2
    gt_t: Optional[np.ndarray] = None  #: (M,) s
    gt_q: Optional[np.ndarray] = None  #: (M, 4) x, y, z, w; NaN where missing
    name: str = ''
    mask: Optional[np.ndarray] = None  #: (N,) bool, samples to score (BROAD 'movement')
    cam: Optional[np.ndarray] = None   #: (H, W, 3, K) uint8
    cam_t: Optional[np.ndarray] = None  #: (K,) s
    clock_offset: float = 0.0          #: s, ground-truth stamp minus IMU stamp (removed)

    def ground_truth_at_imu(self):
        """Ground truth (N, 4) slerped at the IMU stamps; NaN where there is none."""
        if self.gt_q is None:
            raise OrientrackError(f'{self.name!r} has no ground truth')
        return interpolate_quat(self.gt_t, self.gt_q, self.t)


def load_mat(path, required):
    """Load a MATLAB file and check it holds the variables ``required``.

    :raises OrientrackError: missing or unreadable file, or a variable missing.
    """
    import scipy.io
    if not os.path.isfile(path):
        raise OrientrackError(f'no such file: {str(path)!r}')
    try:
        d = scipy.io.loadmat(path)
    except Exception as e:  # scipy raises many types for a bad file
        raise OrientrackError(f'cannot read MATLAB file {str(path)!r}: {e}') from None
    missing = [k for k in required if k not in d]
    if missing:
        have = sorted(k for k in d if not k.startswith('__'))
        raise OrientrackError(
            f'{str(path)!r} lacks variable(s) {missing!r}; it has {have!r}')
    return d


def ese650_fitset(imu_path, vicon_path):
    """Read a :class:`FitSet` (raw counts + Vicon) for calibration."""
    d = load_mat(imu_path, ['vals', 'ts'])
    v = load_mat(vicon_path, ['rots', 'ts'])
    return FitSet(vals=d['vals'].astype(float), ts=d['ts'].ravel().astype(float),
                  rots=v['rots'], vicon_ts=v['ts'].ravel().astype(float),
                  name=os.path.basename(imu_path))


def vicon_path_for(imu_path):
    """Return the Vicon file of ``.../imu/imuRawN.mat``: ``.../vicon/viconRotN.mat``."""
    d, base = os.path.split(os.path.abspath(imu_path))
    num = base.replace('imuRaw', '').replace('.mat', '')
    return os.path.join(os.path.dirname(d), 'vicon', f'viconRot{num}.mat')


def cam_path_for(imu_path):
    """Return the camera file that belongs to ``imuRawN.mat`` (``.../cam/camN.mat``)."""
    d, base = os.path.split(os.path.abspath(imu_path))
    num = base.replace('imuRaw', '').replace('.mat', '')
    return os.path.join(os.path.dirname(d), 'cam', f'cam{num}.mat')


def load_ese650(imu_path, calibration=None, vicon_path=None, cam_path=None):
    """Read an ESE 650 recording in SI units.

    :param imu_path: ``imuRawN.mat``.
    :param calibration: :class:`ImuCalibration` (datasheet if None).
    :param vicon_path: ground truth; by default the matching ``viconRotN.mat`` if present.
    :param cam_path: camera frames; by default the matching ``camN.mat`` if present.
    """
    cal = calibration or ImuCalibration()
    d = load_mat(imu_path, ['vals', 'ts'])
    t, gyro, accel = cal.apply(d['vals'].astype(float), d['ts'])
    rec = Recording(t=t, gyro=gyro, accel=accel, name=os.path.basename(imu_path))
    vicon_path = vicon_path or vicon_path_for(imu_path)
    if os.path.isfile(vicon_path):
        v = load_mat(vicon_path, ['rots', 'ts'])
        gt_t, gt_q = vicon_to_quat(v['rots'], v['ts'])
        # the clock offset is a property of the recording: estimate it here and move
        # the ground truth onto the IMU clock
        rec.clock_offset = estimate_time_offset(t, gyro, gt_t, gt_q)
        rec.gt_t, rec.gt_q = gt_t - rec.clock_offset, gt_q
    cam_path = cam_path or cam_path_for(imu_path)
    if os.path.isfile(cam_path):
        c = load_mat(cam_path, ['cam', 'ts'])
        cam = np.asarray(c['cam'])
        if cam.ndim != 4 or cam.shape[2] != 3:
            raise OrientrackError(f'cam in {cam_path!r} must be H x W x 3 x N, got {cam.shape!r}')
        rec.cam, rec.cam_t = cam, c['ts'].ravel().astype(float)
    return rec


def load_broad(path):
    """Read a BROAD trial: IMU in SI units, motion-capture quaternions as (x, y, z, w)."""
    d = load_mat(path, ['imu_gyr', 'imu_acc', 'opt_quat', 'sampling_rate'])
    fs = float(np.asarray(d['sampling_rate']).ravel()[0])
    gyro = np.asarray(d['imu_gyr'], dtype=float)
    accel = np.asarray(d['imu_acc'], dtype=float)
    n = gyro.shape[0]
    t = np.arange(n) / fs
    q = np.asarray(d['opt_quat'], dtype=float)
    if q.shape != (n, 4):
        raise OrientrackError(f'opt_quat in {str(path)!r} must be ({n}, 4), got {q.shape!r}')
    q = q[:, [1, 2, 3, 0]]
    mask = np.asarray(d['movement']).ravel().astype(bool) if 'movement' in d else None
    return Recording(t=t, gyro=gyro, accel=accel, gt_t=t.copy(), gt_q=q,
                     name=os.path.basename(path), mask=mask)
