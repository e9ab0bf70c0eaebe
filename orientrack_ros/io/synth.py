"""The built-in synthetic data set: a hand-held rotating camera with an IMU.

Trajectory (world ENU, body x forward): a stationary start, then pan sweeps that make
one full turn so a panorama closes, with tilt and roll sweeps and a small hand
translation. The IMU is sampled from the exact trajectory and corrupted by white noise,
a constant bias, a bias random walk and a per-axis scale error. Deterministic for a
given seed.
"""

from dataclasses import dataclass, field

import numpy as np

from ..core import quaternion as quat
from ..core.errors import OrientrackError

GRAVITY = 9.80665


@dataclass
class SynthConfig:
    """What to generate; units in the names."""

    duration: float = 40.0          #: s
    imu_rate: float = 200.0         #: Hz (100-1000)
    still_time: float = 2.0         #: s at rest at the start
    turns: float = 1.0              #: full pan turns after the start
    tilt_amplitude_deg: float = 20.0
    roll_amplitude_deg: float = 8.0
    translation_m: float = 0.02     #: hand shake amplitude
    gyro_noise: float = 0.003       #: rad/s per sample (white)
    accel_noise: float = 0.03       #: m/s^2 per sample (white)
    gyro_bias: tuple = (0.01, -0.008, 0.012)   #: rad/s
    bias_walk: float = 2e-4         #: rad/s/sqrt(s)
    gyro_scale_error: tuple = (0.005, -0.004, 0.003)
    camera_rate: float = 15.0       #: Hz
    image_size: tuple = (320, 240)  #: width, height
    hfov_deg: float = 60.0
    seed: int = 0
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        """Check ranges; raise :class:`OrientrackError` naming the bad field."""
        if not 1.0 <= self.duration <= 3600.0:
            raise OrientrackError(f'duration must be in [1, 3600] s, got {self.duration!r}')
        if not 10.0 <= self.imu_rate <= 2000.0:
            raise OrientrackError(f'imu_rate must be in [10, 2000] Hz, got {self.imu_rate!r}')
        if not 0.0 <= self.still_time < self.duration:
            raise OrientrackError(
                f'still_time must be in [0, duration), got {self.still_time!r}')
        if not 0.0 < self.camera_rate <= 120.0:
            raise OrientrackError(f'camera_rate must be in (0, 120] Hz, got {self.camera_rate!r}')


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6 * x - 15) + 10)


def trajectory(t, cfg):
    """Ground truth at stamps t (relative to the start): (q (N, 4), position (N, 3))."""
    t = np.asarray(t, dtype=float)
    move = np.clip(t - cfg.still_time, 0.0, None)
    span = cfg.duration - cfg.still_time
    s = move / span
    ramp = _smoothstep(move / 1.5)
    # pan: monotone full turn plus back-and-forth sweeps
    yaw = 2 * np.pi * cfg.turns * _smoothstep(s) + 0.35 * ramp * np.sin(2 * np.pi * move / 7.0)
    pitch = np.radians(cfg.tilt_amplitude_deg) * ramp * np.sin(2 * np.pi * move / 9.0)
    roll = np.radians(cfg.roll_amplitude_deg) * ramp * np.sin(2 * np.pi * move / 5.0 + 0.7)
    q = quat.from_euler(np.stack([roll, pitch, yaw], axis=-1))
    a = cfg.translation_m * ramp
    pos = np.stack([a * np.sin(2 * np.pi * move / 1.3), a * np.sin(2 * np.pi * move / 1.7 + 1),
                    0.5 * a * np.sin(2 * np.pi * move / 1.1 + 2)], axis=-1)
    return q, pos


def imu_samples(cfg, t0=0.0):
    """IMU stamps, gyro, accel and the true orientation.

    :returns: dict with ``t`` (N,) s (starting at ``t0``), ``gyro`` (N, 3) rad/s,
        ``accel`` (N, 3) m/s^2, ``q`` (N, 4) truth, ``bias`` (N, 3) true gyro bias.
    """
    rng = np.random.default_rng(cfg.seed)
    n = int(round(cfg.duration * cfg.imu_rate))
    t = np.arange(n) / cfg.imu_rate
    h = 1e-4
    q, pos = trajectory(t, cfg)
    q_p, pos_p = trajectory(t + h, cfg)
    q_m, pos_m = trajectory(t - h, cfg)
    # body rate by central difference of the orientation
    omega = quat.to_rotvec(quat.multiply(quat.conjugate(q_m), q_p)) / (2 * h)
    acc_world = (pos_p - 2 * pos + pos_m) / (h * h)
    acc_world[t < cfg.still_time] = 0.0
    omega[t < cfg.still_time] = 0.0
    specific = quat.rotate_inverse(q, acc_world + np.array([0.0, 0.0, GRAVITY]))
    bias = np.asarray(cfg.gyro_bias, dtype=float) + np.cumsum(
        rng.normal(0.0, cfg.bias_walk / np.sqrt(cfg.imu_rate), (n, 3)), axis=0)
    gyro = omega * (1.0 + np.asarray(cfg.gyro_scale_error)) + bias + rng.normal(
        0.0, cfg.gyro_noise, (n, 3))
    accel = specific + rng.normal(0.0, cfg.accel_noise, (n, 3))
    return {'t': t + t0, 'gyro': gyro, 'accel': accel, 'q': q, 'bias': bias}


def camera_times(cfg):
    """Camera frame stamps (relative to the start), offset from the IMU samples."""
    n = int(np.floor(cfg.duration * cfg.camera_rate))
    return np.arange(n) / cfg.camera_rate + 0.37 / cfg.imu_rate
