"""Offline stitching of a bag's camera frames (``orientrack stitch``; no ROS needed).

The orientation at each frame is the UKF's (:func:`orientrack_ros.core.estimate_orientation`
run over ``/imu/data_raw``, slerped at the frame stamps), or ground truth on request; the
frames are then painted in order by :class:`~orientrack_ros.core.panorama.Mosaic`, which
registers each one against the canvas (the same registration as mosaic_node).
"""

import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .core import quaternion as quat
from .core.calibration import interpolate_quat
from .core.errors import OrientrackError
from .io.bags import BagSource, stamp_seconds
from .io.importers import GT_TOPIC, IMAGE_TOPIC, IMU_TOPIC, INFO_TOPIC

_CHANNELS = {'rgb8': (3, None), 'bgr8': (3, [2, 1, 0]), 'rgba8': (4, [0, 1, 2]),
             'bgra8': (4, [2, 1, 0]), 'mono8': (1, None)}


@dataclass
class Recording:
    """What a bag holds for stitching (stamps in s)."""

    frame_t: np.ndarray
    frames: list
    cam: object
    imu_t: Optional[np.ndarray] = None
    gyro: Optional[np.ndarray] = None
    accel: Optional[np.ndarray] = None
    gt_t: Optional[np.ndarray] = None
    gt_q: Optional[np.ndarray] = None


def decode_image(msg):
    """(H, W, 3) uint8 RGB of a rosbags sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8)."""
    enc = str(msg.encoding).lower()
    if enc not in _CHANNELS:
        raise OrientrackError(f'image encoding {msg.encoding!r} not supported '
                              f'(have {sorted(_CHANNELS)})')
    ch, order = _CHANNELS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < w * ch or data.size < h * step:
        raise OrientrackError(f'image {w}x{h} {enc}: data too short ({data.size} bytes, '
                              f'step {step})')
    img = data[:h * step].reshape(h, step)[:, :w * ch].reshape(h, w, ch)
    if ch == 1:
        return np.ascontiguousarray(np.repeat(img, 3, axis=2))
    if order is not None:
        img = img[:, :, order]
    return np.ascontiguousarray(img)


def read_recording(path, hfov_deg=60.0, progress=None):
    """Frames, intrinsics (camera_info, else ``hfov_deg``), IMU and ground truth of a bag."""
    from .core.panorama import Camera
    with BagSource(path) as bag:
        if IMAGE_TOPIC not in bag.topics:
            raise OrientrackError(f'{str(path)!r} has no {IMAGE_TOPIC}')
        msgs = bag.read_topic(IMAGE_TOPIC, progress)
        frame_t = np.array([stamp_seconds(m) for _, m in msgs])
        frames = [decode_image(m) for _, m in msgs]
        if not frames:
            raise OrientrackError(f'{str(path)!r}: {IMAGE_TOPIC} is empty')
        h, w = frames[0].shape[:2]
        cam = Camera.from_hfov(w, h, hfov_deg)
        if INFO_TOPIC in bag.topics:
            info = bag.read_topic(INFO_TOPIC)
            if info:
                k = np.asarray(info[0][1].k, dtype=float)
                if int(info[0][1].width) == w and int(info[0][1].height) == h and k[0] > 0:
                    cam = Camera(w, h, k[0], k[4], k[2], k[5])
        rec = Recording(frame_t, frames, cam.check())
        if IMU_TOPIC in bag.topics:
            m = bag.read_topic(IMU_TOPIC, progress)
            rec.imu_t = np.array([stamp_seconds(x) for _, x in m])
            rec.gyro = np.array([[x.angular_velocity.x, x.angular_velocity.y,
                                  x.angular_velocity.z] for _, x in m])
            rec.accel = np.array([[x.linear_acceleration.x, x.linear_acceleration.y,
                                   x.linear_acceleration.z] for _, x in m])
        if GT_TOPIC in bag.topics:
            m = bag.read_topic(GT_TOPIC, progress)
            rec.gt_t = np.array([stamp_seconds(x) for _, x in m])
            rec.gt_q = np.array([[x.quaternion.x, x.quaternion.y, x.quaternion.z,
                                  x.quaternion.w] for _, x in m])
    order = np.argsort(rec.frame_t, kind='stable')
    keep = order[np.concatenate([[True], np.diff(rec.frame_t[order]) > 0])]
    rec.frame_t = rec.frame_t[keep]
    rec.frames = [rec.frames[i] for i in keep]
    return rec


def imu_orientation_at_frames(rec, init_window=1.0, smooth=False):
    """Return the UKF's orientation (causal, as ukf_node publishes it) at the frame stamps.

    Frames in the filter's first ``init_window`` s (no output from the node) get NaN.
    With ``smooth`` the offline smoother's orientation (forward UKF + backward RTS pass,
    better than any causal estimate), for every frame.
    """
    from .core import estimate_orientation
    if rec.imu_t is None:
        raise OrientrackError(f'no {IMU_TOPIC} in the bag: no orientation for the frames')
    q = estimate_orientation(rec.imu_t, rec.gyro, rec.accel, smooth=smooth)
    keep = rec.imu_t - rec.imu_t[0] >= (0.0 if smooth else init_window)
    return interpolate_quat(rec.imu_t[keep], q[keep], rec.frame_t)


@dataclass
class StitchResult:
    """A stitched panorama and what painted it."""

    panorama: np.ndarray          #: (H, W, 3) uint8
    coverage: np.ndarray          #: (H, W) bool
    t: np.ndarray                 #: (K,) stamps of the painted frames
    q: np.ndarray                 #: (K, 4) orientations they were painted at
    q_prior: np.ndarray           #: (K, 4) the input orientations
    paint_time: np.ndarray        #: (K,) s per Mosaic.add (registration included), wall
    paint_cpu: np.ndarray         #: (K,) s of CPU (all threads of the process) per add
    mosaic: object


def stitch(rec, q_frames, **mosaic_args):
    """Paint the frames with valid orientations in order; see :class:`StitchResult`.

    :param q_frames: (K, 4) body-to-world orientation per frame (NaN rows skipped).
    :param mosaic_args: keyword arguments of :class:`~orientrack_ros.core.panorama.Mosaic`.
    """
    from .core.panorama import Mosaic
    mosaic = Mosaic(**mosaic_args)
    ok = np.all(np.isfinite(q_frames), axis=1)
    if not ok.any():
        raise OrientrackError('no frame has an orientation')
    ts, qs, qp, dt, cpu = [], [], [], [], []
    for k in np.nonzero(ok)[0]:
        t0, c0 = time.perf_counter(), time.process_time()
        mosaic.add(rec.frames[k], q_frames[k], rec.cam)
        dt.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        ts.append(rec.frame_t[k])
        qs.append(mosaic.orientation)
        qp.append(quat.normalize(q_frames[k]))
    pano, cov = mosaic.render()
    return StitchResult(pano, cov, np.array(ts), np.array(qs), np.array(qp), np.array(dt),
                        np.array(cpu), mosaic)


def psnr_ssim(pano, cov, reference, rotation=None):
    """PSNR (dB) and SSIM of a panorama against a reference image over its covered pixels.

    The reference (equirectangular, any size) is resampled to the canvas (area filter),
    through ``rotation`` (3x3, panorama world rays to reference world rays) if given;
    both are compared in grey. SSIM: Gaussian window (sigma 1.5), mean over covered pixels
    whose window is fully covered.
    """
    import cv2

    from .core.panorama import canvas_angles, world_to_canvas
    h, w = pano.shape[:2]
    ref = cv2.resize(reference, (w, h), interpolation=cv2.INTER_AREA)
    if rotation is not None:
        az, el = canvas_angles(w, h)
        a_, e_ = np.meshgrid(az, el)
        d = np.stack([np.cos(e_) * np.cos(a_), np.cos(e_) * np.sin(a_), np.sin(e_)], -1)
        u, v = world_to_canvas(d @ np.asarray(rotation).T, w, h)
        ref = cv2.remap(ref, (u - 0.5).astype(np.float32), (v - 0.5).astype(np.float32),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    a = pano.astype(np.float64).mean(axis=2)
    b = ref.astype(np.float64).mean(axis=2)
    if not cov.any():
        return float('nan'), float('nan')
    mse = float(np.mean((a[cov] - b[cov]) ** 2))
    psnr = 10.0 * np.log10(255.0 ** 2 / max(mse, 1e-12))
    g = (0, 0)

    def blur(x):
        return cv2.GaussianBlur(x, g, 1.5)

    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    mu_a, mu_b = blur(a), blur(b)
    saa = blur(a * a) - mu_a ** 2
    sbb = blur(b * b) - mu_b ** 2
    sab = blur(a * b) - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * sab + c2)) / (
        (mu_a ** 2 + mu_b ** 2 + c1) * (saa + sbb + c2))
    inner = cv2.erode(cov.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
    ssim = float(s[inner].mean()) if inner.any() else float('nan')
    return float(psnr), ssim


def world_alignment(q, gt, outlier_deg=3.0):
    """Constant world rotation (3x3) that best maps orientations q onto ground truth gt.

    The mean of the per-frame world offsets, then again over the frames within
    ``outlier_deg`` of it plus three times their median distance: a few frames far off
    (ground-truth glitches such as marker swaps, or frames painted at a wrong prior)
    must not rotate the reference under every other frame. Scoring only.
    """
    from .core.metrics import _mean_quat
    ok = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(gt), axis=1)
    d = quat.multiply(quat.normalize(gt[ok]), quat.conjugate(quat.normalize(q[ok])))
    m = _mean_quat(d)
    for _ in range(2):
        dist = np.degrees(2 * np.arccos(np.clip(np.abs(d @ m), 0.0, 1.0)))
        keep = dist <= outlier_deg + 3.0 * np.median(dist)
        if keep.sum() < 2:
            break
        m = _mean_quat(d[keep])
    return quat.to_matrix(m)


def heading_aligned(q, gt):
    """Remove the constant world-heading offset of q to ground truth (as evaluate does)."""
    from .core.metrics import align
    ok = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(gt), axis=1)
    yaw, _ = align(quat.normalize(q[ok]), quat.normalize(gt[ok]))
    h = np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
    out = np.full_like(q, np.nan)
    out[ok] = quat.multiply(h, quat.normalize(q[ok]))
    return out


def stitch_bag(path, output, orientation='imu', registration='rotation', blend=None,
               width=2048, height=1024, hfov_deg=60.0, progress=None, smooth=True):
    """``orientrack stitch``: paint a bag's frames, save the panorama; return a report text.

    The prior is the offline smoother's orientation (``smooth``) or the causal UKF's.
    """
    from .core.metrics import orientation_errors
    from .core.panorama import BLENDS, DEFAULT_BLEND, REGISTRATIONS
    from .io.images import save_panorama
    blend = DEFAULT_BLEND if blend is None else blend
    if blend not in BLENDS:
        raise OrientrackError(f'blend must be one of {BLENDS}, got {blend!r}')
    if registration not in REGISTRATIONS:
        raise OrientrackError(f'registration must be one of {REGISTRATIONS}, got '
                              f'{registration!r}')
    rec = read_recording(path, hfov_deg, progress)
    gt = None
    if rec.gt_t is not None:
        gt = interpolate_quat(rec.gt_t, quat.normalize(rec.gt_q), rec.frame_t)
    if orientation == 'ground-truth':
        if gt is None:
            raise OrientrackError(f'{str(path)!r} has no {GT_TOPIC}')
        q, registration, source = gt, 'off', 'ground truth'
    else:
        q = imu_orientation_at_frames(rec, smooth=smooth)
        source = ('the UKF + RTS smoother' if smooth else 'the causal UKF') + ' on ' + IMU_TOPIC
    r = stitch(rec, q, width=width, height=height, blend=blend, registration=registration)
    save_panorama(output, r.panorama, r.coverage)
    m = r.mosaic
    lines = [f'{str(path)}: {r.t.shape[0]} of {len(rec.frames)} frames painted '
             f'({rec.cam.width}x{rec.cam.height}) with {source}, registration {registration}; '
             f'coverage {100.0 * r.coverage.mean():.1f} % of the {width}x{height} canvas']
    if registration != 'off':
        refused = ', '.join(f'{k} {v}' for k, v in m.registrar.counts.items())
        lines.append(f'registered {m.registered} frames ({m.registrar.alternative} from the '
                     f'last registered orientation, {m.registrar.verified} large corrections '
                     f'confirmed from another start; fallback to the prior: {refused}; '
                     f'{m.held} held, painted only where the canvas was empty); '
                     f'final correction {np.degrees(np.linalg.norm(m.correction)):.2f} deg')
    lines.append(f'time per frame p50 {1e3 * np.median(r.paint_time):.1f} ms')
    if gt is not None and orientation != 'ground-truth':
        g = interpolate_quat(rec.gt_t, quat.normalize(rec.gt_q), r.t)
        ok = np.all(np.isfinite(g), axis=1)
        if ok.sum() >= 2:
            lines += ['', 'orientation at the painted frames against ground truth, deg RMS '
                      'after heading alignment:', '| estimate | total | inclination | heading |',
                      '|---|---|---|---|']
            prior = 'UKF + smoother' if smooth else 'UKF'
            for name, qq in ((f'painted ({prior} + registration)', r.q), (prior, r.q_prior)):
                e = orientation_errors(qq[ok], g[ok])
                lines.append(f'| {name} | {e.total:.2f} | {e.inclination:.2f} | '
                             f'{e.heading:.2f} |')
    lines.append(f'wrote {output}')
    return '\n'.join(lines)
