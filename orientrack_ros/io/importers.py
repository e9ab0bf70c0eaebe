"""Recordings to rosbag2 bags: ESE 650, BROAD and the built-in synthetic data set.

Every bag has the same layout, which the nodes and ``orientrack evaluate`` expect:

* ``/imu/data_raw`` sensor_msgs/Imu (orientation marked absent), frame ``imu_link``;
* ``/imu/mag`` sensor_msgs/MagneticField, T (when the recording has a magnetometer);
* ``/camera/image_raw`` sensor_msgs/Image rgb8 (or, with ``image_format`` 'jpeg' or
  'png', ``/camera/image_raw/compressed`` sensor_msgs/CompressedImage) and
  ``/camera/camera_info``, frame ``camera_optical`` (when it has a camera);
* ``/ground_truth/orientation`` geometry_msgs/QuaternionStamped, body-to-world, frame
  ``world`` (motion capture; when it has ground truth).

Receive (record) time = header stamp, on the IMU clock. Bags are written under a
temporary name and renamed at the end (see :class:`BagWriter`).
"""

import os
from dataclasses import dataclass, field

import numpy as np

from ..core.errors import OrientrackError
from .bags import (IMAGE_FORMATS, BagWriter, camera_info_message, compressed_image_message,
                   image_message, imu_message, quaternion_stamped)

IMU_TOPIC = '/imu/data_raw'
MAG_TOPIC = '/imu/mag'
IMAGE_TOPIC = '/camera/image_raw'
COMPRESSED_TOPIC = '/camera/image_raw/compressed'
INFO_TOPIC = '/camera/camera_info'
GT_TOPIC = '/ground_truth/orientation'
IMU_FRAME = 'imu_link'
CAMERA_FRAME = 'camera_optical'
GT_FRAME = 'world'

DEFAULT_CALIBRATION = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                   'data', 'ese650_calibration.json')


@dataclass
class ImportSummary:
    """What an import wrote."""

    path: str
    counts: dict = field(default_factory=dict)
    duration: float = 0.0
    notes: list = field(default_factory=list)

    def text(self):
        """One paragraph for the terminal."""
        c = ', '.join(f'{k}: {v}' for k, v in self.counts.items())
        notes = ''.join(f'\n  {n}' for n in self.notes)
        return f'wrote {self.path} ({self.duration:.1f} s; {c}){notes}'


def _ns(t):
    return int(round(float(t) * 1e9))


def _noop(it, desc=None, total=None):
    return it


def write_bag(out, t, gyro, accel, gt_t=None, gt_q=None, cam_t=None, frames=None,
              camera=None, mag=None, storage='mcap', overwrite=False, progress=_noop,
              gyro_var=0.0, accel_var=0.0, image_format='raw', jpeg_quality=90):
    """Write one recording in the layout above.

    ``frames`` is an iterable of (H, W, 3) uint8 images (may be a generator, rendered
    on the fly) matching ``cam_t``; ``image_format`` 'raw' writes sensor_msgs/Image,
    'jpeg' or 'png' sensor_msgs/CompressedImage on ``/camera/image_raw/compressed``.

    :returns: :class:`ImportSummary`.
    """
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.shape[0] < 2:
        raise OrientrackError(f't must be (N,) with N >= 2, got {t.shape!r}')
    if np.any(t <= 0):
        raise OrientrackError('stamps must be positive (a zero stamp means "no time" in ROS)')
    if image_format not in IMAGE_FORMATS:
        raise OrientrackError(f'image_format must be one of {IMAGE_FORMATS}, got '
                              f'{image_format!r}')
    img_topic = IMAGE_TOPIC if image_format == 'raw' else COMPRESSED_TOPIC
    summary = ImportSummary(str(out), duration=float(t[-1] - t[0]))
    with BagWriter(out, storage, overwrite) as w:
        ty = w.types
        w.add_topic(IMU_TOPIC, 'sensor_msgs/msg/Imu')
        events = [(t, 0)]
        if mag is not None:
            w.add_topic(MAG_TOPIC, 'sensor_msgs/msg/MagneticField')
        if gt_t is not None:
            w.add_topic(GT_TOPIC, 'geometry_msgs/msg/QuaternionStamped')
            ok = np.all(np.isfinite(gt_q), axis=1) & (gt_t > 0)
            gt_t, gt_q = np.asarray(gt_t)[ok], np.asarray(gt_q)[ok]
            events.append((gt_t, 1))
        if cam_t is not None:
            w.add_topic(img_topic, 'sensor_msgs/msg/Image' if image_format == 'raw'
                        else 'sensor_msgs/msg/CompressedImage')
            w.add_topic(INFO_TOPIC, 'sensor_msgs/msg/CameraInfo')
            cam_t = np.asarray(cam_t, dtype=float)
            events.append((cam_t, 2))
            frame_iter = iter(frames)
        # merge the streams by time (stable: IMU first at equal stamps)
        times = np.concatenate([e[0] for e in events])
        kinds = np.concatenate([np.full(e[0].shape[0], e[1]) for e in events])
        idx = np.concatenate([np.arange(e[0].shape[0]) for e in events])
        order = np.lexsort((kinds, times))
        for j in progress(order, desc='writing bag', total=order.shape[0]):
            k, i, tt = kinds[j], idx[j], times[j]
            if k == 0:
                w.write(IMU_TOPIC, _ns(tt), imu_message(ty, tt, IMU_FRAME, gyro[i], accel[i],
                                                        gyro_var, accel_var))
                if mag is not None:
                    w.write(MAG_TOPIC, _ns(tt), _mag_message(ty, tt, mag[i]))
            elif k == 1:
                w.write(GT_TOPIC, _ns(tt), quaternion_stamped(ty, tt, GT_FRAME, gt_q[i]))
            else:
                img = next(frame_iter)
                if img.shape[:2] != (camera.height, camera.width):
                    raise OrientrackError(f'frame {i} is {img.shape[1]}x{img.shape[0]}, '
                                          f'camera is {camera.width}x{camera.height}')
                w.write(img_topic, _ns(tt), image_message(ty, tt, CAMERA_FRAME, img)
                        if image_format == 'raw' else compressed_image_message(
                            ty, tt, CAMERA_FRAME, img, image_format, jpeg_quality))
                w.write(INFO_TOPIC, _ns(tt), camera_info_message(
                    ty, tt, CAMERA_FRAME, camera.width, camera.height, camera.fx, camera.fy,
                    camera.cx, camera.cy))
        summary.counts = dict(w.counts)
    return summary


def _mag_message(ty, t, m):
    from .bags import header
    v3 = ty['geometry_msgs/msg/Vector3']
    return ty['sensor_msgs/msg/MagneticField'](
        header=header(ty, t, IMU_FRAME),
        magnetic_field=v3(x=float(m[0]), y=float(m[1]), z=float(m[2])),
        magnetic_field_covariance=np.zeros(9))


def import_ese650(imu_path, out, calibration=None, hfov_deg=60.0, storage='mcap',
                  overwrite=False, progress=_noop, image_format='raw', scene=None,
                  scene_rate=10.0, scene_size=(320, 240), scene_noise=3, seed=0):
    """ESE 650 ``imuRawN.mat`` (+ ``viconRotN.mat``, ``camN.mat`` when present) -> bag.

    :param calibration: :class:`ImuCalibration`, a JSON path, 'datasheet', or None for
        the calibration fitted on the six public sets that ships with the package.
    :param scene: equirectangular (H, W, 3) uint8 photo: render the camera frames from it
        along the Vicon orientation (slerped at the frame stamps, camera along body +x,
        pinhole ``scene_size`` with ``hfov_deg``, ``scene_rate`` Hz, uniform sensor noise
        of +-``scene_noise`` grey levels) instead of using ``camN.mat``. Needs Vicon.
    """
    from ..core.calibration import ImuCalibration
    from ..core.panorama import Camera
    from .datasets import load_ese650
    if calibration is None:
        calibration = ImuCalibration.from_json(DEFAULT_CALIBRATION)
    elif calibration == 'datasheet':
        calibration = ImuCalibration()
    elif isinstance(calibration, (str, os.PathLike)):
        calibration = ImuCalibration.from_json(calibration)
    rec = load_ese650(imu_path, calibration)
    cam = frames = None
    skipped = 0
    if scene is not None:
        if rec.gt_t is None:
            raise OrientrackError(f'{str(imu_path)!r}: --scene renders frames along the Vicon '
                                  f'orientation, but there is no viconRot file beside it')
        cam_t, frames, cam, skipped = _scene_frames(rec, scene, hfov_deg, scene_rate,
                                                    scene_size, scene_noise, seed)
        rec.cam_t, rec.cam = cam_t, None
    elif rec.cam is not None:
        h, w = rec.cam.shape[:2]
        cam = Camera.from_hfov(w, h, hfov_deg)
        frames = (np.ascontiguousarray(rec.cam[..., k]) for k in range(rec.cam.shape[3]))
    s = write_bag(out, rec.t, rec.gyro, rec.accel, rec.gt_t, rec.gt_q, rec.cam_t, frames, cam,
                  storage=storage, overwrite=overwrite, progress=progress,
                  image_format=image_format)
    if rec.gt_t is not None:
        s.notes.append(f'Vicon clock offset {rec.clock_offset * 1e3:+.1f} ms estimated from '
                       f'the gyro and removed (ground truth moved onto the IMU clock)')
    else:
        s.notes.append('no Vicon file: no ground truth')
    if scene is not None:
        s.notes.append(f'camera: {rec.cam_t.shape[0]} frames {cam.width}x{cam.height} at '
                       f'{scene_rate:g} Hz rendered from the scene along Vicon (hfov '
                       f'{hfov_deg:g} deg, noise +-{scene_noise}); {skipped} frame times '
                       f'skipped (no valid Vicon there)')
    else:
        s.notes.append('camera: ' + (f'{rec.cam.shape[3]} frames, hfov {hfov_deg:g} deg'
                                     if rec.cam is not None else 'none (no camN.mat)'))
    return s


def _scene_frames(rec, scene, hfov_deg, rate, size, noise, seed):
    """Frame stamps, a frame generator, the camera and the skipped count (see --scene)."""
    from ..core.calibration import interpolate_quat
    from ..core.panorama import Camera, ViewRenderer
    scene = np.asarray(scene)
    if scene.ndim != 3 or scene.shape[2] != 3 or scene.dtype != np.uint8:
        raise OrientrackError(f'scene must be an (H, W, 3) uint8 image, got {scene.shape} '
                              f'{scene.dtype}')
    if not 0.1 <= rate <= 120.0:
        raise OrientrackError(f'scene frame rate must be in [0.1, 120] Hz, got {rate!r}')
    w, h = int(size[0]), int(size[1])
    cam = Camera.from_hfov(w, h, hfov_deg).check()
    # frames where both the IMU and the ground truth exist
    t0 = max(rec.t[0], rec.gt_t[0])
    t1 = min(rec.t[-1], rec.gt_t[-1])
    if t1 - t0 < 1.0 / rate:
        raise OrientrackError('IMU and Vicon overlap by less than one frame period')
    ts = t0 + 0.5 / rate + np.arange(int(np.floor((t1 - t0) * rate))) / rate
    q = interpolate_quat(rec.gt_t, rec.gt_q, ts)
    ok = np.all(np.isfinite(q), axis=1)
    ts, q = ts[ok], q[ok]
    renderer = ViewRenderer(scene, cam, supersample=2)
    rng = np.random.default_rng(seed)

    def frames():
        for k in range(ts.shape[0]):
            img = renderer.render(q[k]).astype(np.int16)
            if noise > 0:
                img += rng.integers(-noise, noise + 1, img.shape, dtype=np.int16)
            yield np.clip(img, 0, 255).astype(np.uint8)

    return ts, frames(), cam, int((~ok).sum())


def import_broad(path, out, start_time=1000.0, storage='mcap', overwrite=False,
                 progress=_noop):
    """Convert a BROAD trial ``.mat`` to a bag.

    BROAD time starts at 0; ``start_time`` is added because a zero stamp means "no
    time" in ROS.
    """
    from .datasets import load_broad, load_mat
    rec = load_broad(path)
    d = load_mat(path, ['imu_mag'])
    mag = np.asarray(d['imu_mag'], dtype=float) * 1e-6   # uT -> T
    if mag.shape != rec.gyro.shape:
        mag = None
    s = write_bag(out, rec.t + start_time, rec.gyro, rec.accel, rec.gt_t + start_time,
                  rec.gt_q, mag=mag, storage=storage, overwrite=overwrite, progress=progress)
    s.notes.append(f'stamps start at {start_time:g} s; motion-capture world and body frames '
                   f'are not aligned with the IMU (evaluate aligns them)')
    return s


def write_synth(out, cfg=None, scene=None, storage='mcap', overwrite=False, progress=_noop,
                t0=1000.0, image_format='raw'):
    """Write the built-in synthetic data set (:mod:`orientrack_ros.io.synth`) as a bag.

    :param scene: equirectangular (H, W, 3) uint8 image, or None for the procedural one.
    """
    from ..core.panorama import Camera, ViewRenderer, procedural_scene
    from .synth import SynthConfig, camera_times, imu_samples, trajectory
    cfg = cfg or SynthConfig()
    d = imu_samples(cfg, t0=t0)
    if scene is None:
        scene = procedural_scene(seed=cfg.seed)
    w, h = cfg.image_size
    cam = Camera.from_hfov(w, h, cfg.hfov_deg)
    ct = camera_times(cfg)
    q_cam, _ = trajectory(ct, cfg)
    rng = np.random.default_rng(cfg.seed + 1)
    renderer = ViewRenderer(scene, cam)

    def frames():
        for k in range(ct.shape[0]):
            img = renderer.render(q_cam[k]).astype(np.int16)
            img += rng.integers(-3, 4, img.shape, dtype=np.int16)   # sensor noise
            yield np.clip(img, 0, 255).astype(np.uint8)

    # ground truth at the motion-capture rate of the real sets (100 Hz or the IMU's)
    step = max(1, int(round(cfg.imu_rate / 100.0)))
    s = write_bag(out, d['t'], d['gyro'], d['accel'], d['t'][::step], d['q'][::step],
                  ct + t0, frames(), cam, storage=storage, overwrite=overwrite,
                  progress=progress, gyro_var=cfg.gyro_noise ** 2,
                  accel_var=cfg.accel_noise ** 2, image_format=image_format)
    s.notes.append(f'seed {cfg.seed}; IMU {cfg.imu_rate:g} Hz, camera {cfg.camera_rate:g} Hz '
                   f'{w}x{h} (hfov {cfg.hfov_deg:g} deg), stamps start at {t0:g} s')
    return s
