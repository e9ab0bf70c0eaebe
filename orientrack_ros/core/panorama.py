"""Panorama geometry and the mosaic canvas (numpy; numba for the per-frame kernel).

Conventions (fixed: checks compare against them)
-------------------------------------------------
* World frame ENU, z up. A world ray ``d`` has ``azimuth = atan2(d_y, d_x)`` and
  ``elevation = asin(d_z)``.
* Equirectangular canvas W x H: ``u = (0.5 - azimuth / 2 pi) W``,
  ``v = (0.5 - elevation / pi) H``; pixel ``(row r, column c)`` covers
  ``[c, c + 1) x [r, r + 1)`` so its centre is ``u = c + 0.5``, ``v = r + 0.5``.
  Azimuth 0 (east, world +x) is the centre column; north (+y) is left of it.
* Cylindrical canvas (option): the same ``u``; ``v = H/2 - (W / 2 pi) tan(elevation)``.
* Camera: pinhole with OpenCV/ROS intrinsics (pixel centres at integer coordinates),
  optical frame z forward, x right, y down. By default it looks along body +x:
  ``R_body_optical = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]`` (REP-103).
* Orientations are body-to-world quaternions (x, y, z, w).
"""

import math
from dataclasses import dataclass

import numpy as np

from . import blending
from . import quaternion as quat
from ._kernel import njit, prange
from .blending import blend_sample
from .errors import OrientrackError
from .registration import FAST, HOLD_REASONS, Registrar, RegistrationResult

R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

PROJECTIONS = ('equirectangular', 'cylindrical')
BLENDS = ('overwrite', 'feather', 'two_band', 'seam')   # indices: blending's modes
#: the blend of mosaic_node, the demo and offline stitching: no stripes under misregistration
DEFAULT_BLEND = 'seam'
REGISTRATIONS = ('off', 'heading', 'rotation')
#: defaults of the tracked correction (chosen by cross-validation over recordings)
CORRECTION_GAIN = 1.0
MAX_CORRECTION_STEP = 0.25   # rad per frame
RECENT_AGE = 3
#: a registration that moves the prior by more than this (rad) is checked from other starts
VERIFY_ANGLE = math.radians(2.0)
#: two fits from different starts agree when they end within this (rad)
AGREE_ANGLE = math.radians(0.5)


@dataclass
class Camera:
    """Pinhole intrinsics; ``from_hfov`` builds one from a field of view."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_hfov(cls, width, height, hfov_deg):
        """Square pixels, principal point at the image centre."""
        if not 1.0 <= hfov_deg < 179.0:
            raise OrientrackError(f'hfov_deg must be in [1, 179), got {hfov_deg!r}')
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(int(width), int(height), f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    def check(self):
        """Raise :class:`OrientrackError` for impossible intrinsics."""
        if self.width < 2 or self.height < 2:
            raise OrientrackError(f'camera size must be at least 2x2, got '
                                  f'{self.width}x{self.height}')
        finite = math.isfinite(self.fx + self.fy + self.cx + self.cy)
        if not (self.fx > 0 and self.fy > 0 and finite):
            raise OrientrackError(f'focal lengths must be positive and finite, got '
                                  f'fx={self.fx!r}, fy={self.fy!r}')
        return self


def canvas_angles(width, height, projection='equirectangular'):
    """Azimuth per column (W,) and elevation per row (H,) of the pixel centres, rad."""
    if projection not in PROJECTIONS:
        raise OrientrackError(f'projection must be one of {PROJECTIONS!r}, got {projection!r}')
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    az = (0.5 - u / width) * 2.0 * np.pi
    if projection == 'equirectangular':
        el = (0.5 - v / height) * np.pi
    else:
        el = np.arctan((height / 2.0 - v) * 2.0 * np.pi / width)
    return az, el


def world_to_canvas(d, width, height, projection='equirectangular'):
    """Continuous canvas coordinates (u, v) of world rays d (..., 3)."""
    d = np.asarray(d, dtype=float)
    n = np.linalg.norm(d, axis=-1)
    az = np.arctan2(d[..., 1], d[..., 0])
    el = np.arcsin(np.clip(d[..., 2] / n, -1.0, 1.0))
    u = (0.5 - az / (2.0 * np.pi)) * width
    if projection == 'equirectangular':
        v = (0.5 - el / np.pi) * height
    else:
        v = height / 2.0 - width / (2.0 * np.pi) * np.tan(el)
    return u, v


def camera_matrix(q, extrinsic=None):
    """3x3 matrix M that maps a world ray to the optical frame: ``r_opt = M d``."""
    r_wb = quat.to_matrix(quat.as_quat(q))
    r_bo = R_BODY_OPTICAL if extrinsic is None else np.asarray(extrinsic, dtype=float)
    return (r_wb @ r_bo).T


def render_view(scene, q, cam, extrinsic=None, supersample=2):
    """Render the image a camera with orientation q sees of an equirectangular scene.

    :param scene: (H, W, 3) uint8 equirectangular image (the conventions above).
    :param supersample: rays per pixel side, averaged (anti-aliasing).
    :returns: (cam.height, cam.width, 3) uint8.
    """
    return ViewRenderer(scene, cam, extrinsic, supersample).render(q)


class ViewRenderer:
    """Renders pinhole views of one equirectangular scene; the ray grid is kept."""

    def __init__(self, scene, cam, extrinsic=None, supersample=1):
        self.scene = np.ascontiguousarray(scene)
        self.cam = cam
        self.extrinsic = extrinsic
        s = max(1, int(supersample))
        offs = (np.arange(s) + 0.5) / s - 0.5 if s > 1 else np.zeros(1)
        jj, ii = np.meshgrid(np.arange(cam.width, dtype=np.float32),
                             np.arange(cam.height, dtype=np.float32))
        self.rays = []
        for oy in offs:
            for ox in offs:
                x = (jj + ox - cam.cx) / cam.fx
                y = (ii + oy - cam.cy) / cam.fy
                r = np.stack([x, y, np.ones_like(x)], axis=-1)
                self.rays.append(r / np.linalg.norm(r, axis=-1, keepdims=True))

    def render(self, q):
        """(h, w, 3) uint8 view at orientation q."""
        import cv2
        sh, sw = self.scene.shape[:2]
        m = camera_matrix(q, self.extrinsic).astype(np.float32)   # world -> optical
        acc = None
        for r in self.rays:
            d = r @ m     # optical -> world (row vectors)
            az = np.arctan2(d[..., 1], d[..., 0])
            el = np.arcsin(np.clip(d[..., 2], -1.0, 1.0))
            mx = np.mod((0.5 - az / (2 * np.pi)) * sw, sw) - 0.5
            my = np.clip((0.5 - el / np.pi) * sh - 0.5, 0, sh - 1)
            img = cv2.remap(self.scene, mx.astype(np.float32), my.astype(np.float32),
                            cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            acc = img.astype(np.float32) if acc is None else acc + img
        if len(self.rays) == 1:
            return img
        return np.clip(np.round(acc / len(self.rays)), 0, 255).astype(np.uint8)


def procedural_scene(width=2048, height=1024, seed=0):
    """Make the package's own 360-degree test scene (equirectangular, uint8 RGB).

    Sky, hills, textured ground and coloured landmarks: rich in detail at every
    azimuth, so stitching errors show.
    """
    rng = np.random.default_rng(seed)
    az, el = canvas_angles(width, height)
    A, E = np.meshgrid(az, el)
    img = np.zeros((height, width, 3))
    # sky gradient with soft clouds
    sky = np.stack([0.35 + 0.25 * np.sin(E), 0.55 + 0.2 * np.sin(E), 0.95 + 0 * E], axis=-1)
    cloud = np.zeros_like(A)
    for k in range(1, 6):
        ph = rng.uniform(0, 2 * np.pi, 2)
        cloud += np.sin(k * 3 * A + ph[0]) * np.sin(k * 5 * E + ph[1]) / k
    sky = sky + 0.15 * np.clip(cloud, 0, None)[..., None]
    # horizon hills: a periodic function of azimuth
    hill = np.zeros(width)
    for k in range(1, 12):
        hill += rng.uniform(0.02, 0.12) / k ** 0.6 * np.sin(k * az + rng.uniform(0, 2 * np.pi))
    hill = 0.05 + hill
    ground = E < hill[None, :]
    # checker ground in perspective, tinted by azimuth
    checker = ((np.floor(A * 24 / np.pi) + np.floor(np.tan(np.clip(-E, 0.02, 1.5)) ** -1 * 2))
               % 2)
    g = np.stack([0.25 + 0.25 * checker, 0.4 + 0.2 * checker + 0.1 * np.cos(A),
                  0.15 + 0.1 * np.sin(A)], axis=-1)
    img = np.where(ground[..., None], g, sky)
    # hill silhouettes in a darker green band
    band = ground & (E > hill[None, :] - 0.12)
    img[band] = img[band] * 0.6 + np.array([0.05, 0.25, 0.05])
    # landmarks: coloured discs and bars spread over the sphere (each in its row band)
    for _ in range(90):
        a0, e0 = rng.uniform(-np.pi, np.pi), rng.uniform(-1.1, 1.1)
        r = rng.uniform(0.03, 0.12)
        col = rng.uniform(0, 1, 3)
        bar = rng.uniform() >= 0.5
        rows = np.nonzero(np.abs(el - e0) < 1.2 * r)[0]
        sub = img[rows[0]:rows[-1] + 1]
        a_s, e_s = A[rows[0]:rows[-1] + 1], E[rows[0]:rows[-1] + 1]
        da = np.angle(np.exp(1j * (a_s - a0))) * np.cos(e_s)
        dist = np.hypot(da, e_s - e0)
        mask = ((np.abs(da) < r) & (np.abs(e_s - e0) < r / 3)) if bar else dist < r
        sub[mask] = 0.3 * sub[mask] + 0.7 * col
        sub[(dist > r) & (dist < r * 1.15)] = 0.1
    # fine texture so that misregistration of a pixel or two is visible
    img += rng.normal(0, 0.02, img.shape)
    return np.clip(img * 255, 0, 255).astype(np.uint8)


# per-frame kernels ---------------------------------------------------------------------
@njit(cache=True, nogil=True, inline='always')
def _project(m, fx, fy, cx, cy, ce, se, ca, sa, w, h):
    """Frame pixel (px, py) that sees a canvas ray; px < 0 when the frame does not.

    The ray is given by the cos/sin of its elevation and azimuth.
    """
    dx, dy, dz = ce * ca, ce * sa, se
    z = m[2, 0] * dx + m[2, 1] * dy + m[2, 2] * dz
    if z <= 1e-9:
        return -1.0, -1.0
    px = fx * (m[0, 0] * dx + m[0, 1] * dy + m[0, 2] * dz) / z + cx
    py = fy * (m[1, 0] * dx + m[1, 1] * dy + m[1, 2] * dz) / z + cy
    if px < 0.0 or py < 0.0 or px > w - 1.0 or py > h - 1.0:
        return -1.0, -1.0
    return px, py


@njit(cache=True, nogil=True, inline='always')
def _bilinear(frame, px, py, k):
    """Channel k of the frame at (px, py), bilinear (inside the frame)."""
    h, w = frame.shape[0], frame.shape[1]
    x0 = min(int(px), w - 2)
    y0 = min(int(py), h - 2)
    ax = px - x0
    ay = py - y0
    return ((1 - ay) * ((1 - ax) * frame[y0, x0, k] + ax * frame[y0, x0 + 1, k])
            + ay * ((1 - ax) * frame[y0 + 1, x0, k] + ax * frame[y0 + 1, x0 + 1, k]))


@njit(cache=True, nogil=True)
def _canvas_uv(dx, dy, dz, width, height, cyl):
    """Canvas (u, v) of a world ray (:func:`world_to_canvas`); v: inf at a cylinder's pole."""
    hz = math.sqrt(dx * dx + dy * dy)
    u = (0.5 - math.atan2(dy, dx) / (2.0 * math.pi)) * width
    if cyl:
        v = height / 2.0 - width / (2.0 * math.pi) * dz / hz if hz > 0.0 else math.inf
    else:
        v = (0.5 - math.atan2(dz, hz) / math.pi) * height
    return u, v


@njit(cache=True, nogil=True)
def _footprint(m, fx, fy, cx, cy, w, h, width, height, cyl):
    """Bounds (r0, r1, c0, c1) of the canvas pixels a frame can paint.

    ``c1 - c0 >= width``: every column. ``w``, ``h``: the frame's last pixel coordinates.
    The frame border, 24 points a side, projected into the canvas, plus a margin of 2 px;
    a frame that sees a pole spans every column up to the canvas edge.
    """
    k = 24
    margin = 2
    # canvas column of the frame centre: the border's columns are unwrapped about it
    ox, oy = (w / 2 - cx) / fx, (h / 2 - cy) / fy
    uc, _ = _canvas_uv(m[0, 0] * ox + m[1, 0] * oy + m[2, 0],
                       m[0, 1] * ox + m[1, 1] * oy + m[2, 1],
                       m[0, 2] * ox + m[1, 2] * oy + m[2, 2], width, height, cyl)
    vmin, vmax = math.inf, -math.inf
    dmin, dmax = math.inf, -math.inf
    for side in range(4):
        for i in range(k):
            t = i / (k - 1.0)
            if side == 0:
                px, py = t * w, 0.0
            elif side == 1:
                px, py = w, t * h
            elif side == 2:
                px, py = (1.0 - t) * w, h
            else:
                px, py = 0.0, (1.0 - t) * h
            x, y = (px - cx) / fx, (py - cy) / fy
            # optical -> world: M^T r
            u, v = _canvas_uv(m[0, 0] * x + m[1, 0] * y + m[2, 0],
                              m[0, 1] * x + m[1, 1] * y + m[2, 1],
                              m[0, 2] * x + m[1, 2] * y + m[2, 2], width, height, cyl)
            if math.isfinite(v):
                vmin = min(vmin, v)
                vmax = max(vmax, v)
            du = (u - uc + width / 2.0) % width - width / 2.0
            dmin = min(dmin, du)
            dmax = max(dmax, du)
    # does the frame see a pole? (world +-z in the optical frame: row 2 of M)
    pole_n = pole_s = False
    for zs in (1.0, -1.0):
        zx, zy, zz = zs * m[0, 2], zs * m[1, 2], zs * m[2, 2]
        if zz > 1e-9:
            ppx = fx * zx / zz + cx
            ppy = fy * zy / zz + cy
            if 0.0 <= ppx <= w and 0.0 <= ppy <= h:
                if zs > 0:
                    pole_n = True
                else:
                    pole_s = True
    if vmin <= vmax:
        r0 = max(0, int(math.floor(vmin)) - margin)
        r1 = min(height, int(math.ceil(vmax)) + margin)
    else:
        r0, r1 = 0, height
    if pole_n:
        r0 = 0
    if pole_s:
        r1 = height
    if pole_n or pole_s:
        return r0, r1, 0, width
    c0 = int(math.floor(uc + dmin)) - margin
    c1 = int(math.ceil(uc + dmax)) + margin
    return r0, r1, c0, c1


@njit(cache=True, nogil=True, parallel=True, fastmath=FAST, error_model='numpy')
def _paint(frame, m, fx, fy, cx, cy, rows, cols, sin_el, cos_el, sin_az, cos_az, mode,
           acc, wsum, wta, best, wgt_edge, age, fidx, key, fill_only, birth):
    """Inverse-map one frame into the canvas over rows x cols (the footprint).

    ``fill_only``: paint only pixels nothing has painted yet (a frame whose
    registration failed: it must not overwrite registered content). ``birth``: the
    frame index that first painted each pixel (-1: none yet), set here to ``fidx``.

    For each canvas pixel: world ray -> optical ray -> pixel; bilinear sample; weight =
    distance to the nearest frame border in pixels / wgt_edge (clipped to 1); centrality
    = minus the squared distance to the principal point. :func:`blending.blend_sample`
    accumulates it (``key``: the frame is a key frame). Returns (pixels painted, pixels
    without a key frame's sample before this frame).
    """
    h, w = frame.shape[0], frame.shape[1]
    n = 0
    fresh = 0
    for ir in prange(rows.shape[0]):
        r = rows[ir]
        se, ce = sin_el[r], cos_el[r]
        for ic in range(cols.shape[0]):
            c = cols[ic]
            if fill_only and wsum[r, c] > 0.0:
                continue
            px, py = _project(m, fx, fy, cx, cy, ce, se, cos_az[c], sin_az[c], w, h)
            if px < 0.0:
                continue
            wt = min(px, w - 1.0 - px, py, h - 1.0 - py) + 0.5
            wt = min(wt / wgt_edge, 1.0)
            score = -((px - cx) * (px - cx) + (py - cy) * (py - cy))
            n += 1
            fresh += blend_sample(_bilinear(frame, px, py, 0), _bilinear(frame, px, py, 1),
                                  _bilinear(frame, px, py, 2), wt, score, mode, key, r, c,
                                  acc, wsum, wta, best, age, fidx)
            if birth[r, c] < 0:
                birth[r, c] = fidx
    return n, fresh


class Mosaic:
    """An incremental panorama: :meth:`add` frames with their orientation, :meth:`render`.

    :param width, height: canvas size (default 2048 x 1024).
    :param projection: 'equirectangular' or 'cylindrical'.
    :param blend: 'overwrite', 'feather' (distance-to-border weighted average),
        'two_band' (low frequencies feathered, high frequencies from the frame where each
        pixel is most central; stripes where dense frames are misregistered) or 'seam'
        (low frequencies feathered, high frequencies from key frames in coherent
        regions, cross-faded over ``seam_width`` px at their seams; a frame is a key
        frame when the one before found ``key_fraction`` of its pixels without one).
        See :mod:`orientrack_ros.core.blending`.
    :param extrinsic: R_body_optical (3x3); default: camera looks along body +x.
    :param smooth_sigma: Gaussian smoothing of the rendered panorama, px (0: none).
    :param registration: 'off'; 'rotation': before painting, register each frame against
        the canvas in all three angles (:mod:`orientrack_ros.core.registration`) and track
        a world-frame rotation correction applied to every orientation; 'heading': the
        same, but only the rotation about world z is corrected (the one angle an IMU
        without magnetometer cannot observe). ``correction_gain`` is the fraction of each
        measured residual applied, ``max_correction_step`` (rad) caps it per frame.
        Registration uses only canvas pixels first painted ``register_age`` frames ago or
        earlier: a chain of links to frames just before would let the correction wander.
    :param recent_age: when too little content is ``register_age`` frames old (the camera
        explores), register against content this many frames old (0: do not).
    :param refine_heading: shorthand for ``registration='heading'`` (when
        ``registration`` is not given).
    :param registrar: a :class:`~orientrack_ros.core.registration.Registrar` (its
        thresholds), or None for the default one.
    """

    def __init__(self, width=2048, height=1024, projection='equirectangular',
                 blend='feather', extrinsic=None, smooth_sigma=0.0, band_sigma=4.0,
                 feather_edge=0.25, refine_heading=False, registration=None,
                 correction_gain=CORRECTION_GAIN, max_correction_step=MAX_CORRECTION_STEP,
                 register_age=15, registrar=None, recent_age=RECENT_AGE,
                 seam_width=4.0, key_fraction=0.25):
        if blend not in BLENDS:
            raise OrientrackError(f'blend must be one of {BLENDS!r}, got {blend!r}')
        if not (16 <= width <= 32768 and 8 <= height <= 16384):
            raise OrientrackError(f'canvas size {width}x{height} out of range')
        if registration is None:
            registration = 'heading' if refine_heading else 'off'
        if registration not in REGISTRATIONS:
            raise OrientrackError(f'registration must be one of {REGISTRATIONS!r}, got '
                                  f'{registration!r}')
        self.width, self.height = int(width), int(height)
        self.projection = projection
        self.blend = blend
        self.mode = BLENDS.index(blend)
        self.extrinsic = R_BODY_OPTICAL if extrinsic is None else np.asarray(extrinsic, float)
        if self.extrinsic.shape != (3, 3) or not np.allclose(
                self.extrinsic @ self.extrinsic.T, np.eye(3), atol=1e-6):
            raise OrientrackError('extrinsic must be a 3x3 rotation matrix')
        self.smooth_sigma = float(smooth_sigma)
        self.band_sigma = float(band_sigma)
        self.feather_edge = float(feather_edge)
        self.seam_width = float(seam_width)
        self.key_fraction = float(key_fraction)
        self.registration = registration
        self.correction_gain = float(correction_gain)
        self.max_correction_step = float(max_correction_step)
        self.register_age = int(register_age)
        self.recent_age = int(recent_age)
        self.registrar = registrar if registrar is not None else Registrar()
        az, el = canvas_angles(self.width, self.height, projection)
        self._sin_az, self._cos_az = np.sin(az), np.cos(az)
        self._sin_el, self._cos_el = np.sin(el), np.cos(el)
        self.reset()

    def reset(self):
        """Clear the canvas."""
        self.acc, self.wsum, self.wta, self.best, self.age = blending.canvas_arrays(
            self.mode, self.height, self.width)
        self.key_frames = 0           #: frames that set the sharp band (blend 'seam')
        self._unkeyed_fraction = 1.0  # of the last frame's pixels: no key frame there yet
        #: frame index that first painted each pixel
        self.birth = np.full((self.height, self.width), -1, np.int32)
        self.frames = 0
        self.held = 0    #: frames that failed registration against content: fill-only
        self._history = []   # (frame index, painted orientation, registered or unchecked)
        self.registrar.reset_counts()
        self.last_registration = None   #: RegistrationResult of the latest frame (or None)
        self.reset_correction()

    def reset_correction(self):
        """Forget the tracked orientation correction (time jump, new session)."""
        self._correction = np.array([0.0, 0.0, 0.0, 1.0])
        self.orientation = None   #: body-to-world orientation the latest frame was painted at

    @property
    def correction(self):
        """World-frame rotation vector (rad) applied to every orientation before painting."""
        return quat.to_rotvec(self._correction)

    @property
    def heading_correction(self):
        """Rotation about world z of the correction, rad."""
        c = self._correction
        return 2.0 * math.atan2(c[2], c[3])

    @property
    def registered(self):
        """Frames whose registration was accepted."""
        return self.registrar.accepted

    def footprint(self, q, cam):
        """Canvas rows and columns (index arrays) that a frame can paint."""
        m = camera_matrix(q, self.extrinsic)
        r0, r1, c0, c1 = _footprint(m, float(cam.fx), float(cam.fy), float(cam.cx),
                                    float(cam.cy), float(cam.width - 1), float(cam.height - 1),
                                    self.width, self.height, self.projection == 'cylindrical')
        rows = np.arange(r0, r1, dtype=np.int64)
        if c1 - c0 >= self.width:
            cols = np.arange(self.width, dtype=np.int64)
        else:
            cols = np.arange(c0, c1, dtype=np.int64) % self.width
        return rows, cols

    def add(self, frame, q, cam):
        """Paint one (h, w, 3) uint8 RGB frame taken with orientation q; return pixels."""
        frame = np.ascontiguousarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise OrientrackError(f'frame must be (h, w, 3) uint8, got {frame.shape} '
                                  f'{frame.dtype}')
        if frame.shape[:2] != (cam.height, cam.width):
            raise OrientrackError(f'frame is {frame.shape[1]}x{frame.shape[0]} but the camera '
                                  f'is {cam.width}x{cam.height}')
        q = quat.as_quat(q)
        first = self.recent_age if 0 < self.recent_age < self.register_age else self.register_age
        held = False
        painted_q = None
        if self.registration != 'off' and self.frames > first:
            painted_q, held = self._register(frame, q, cam)
        if painted_q is None:
            painted_q = quat.normalize(quat.multiply(self._correction, q))
        q = painted_q
        rows, cols = self.footprint(q, cam)
        m = camera_matrix(q, self.extrinsic)
        edge = max(1.0, self.feather_edge * min(cam.width, cam.height))
        key = (self.mode == blending.SEAM and not held
               and self._unkeyed_fraction >= self.key_fraction)
        n, fresh = _paint(frame, m, float(cam.fx), float(cam.fy), float(cam.cx),
                          float(cam.cy), rows, cols, self._sin_el, self._cos_el, self._sin_az,
                          self._cos_az, self.mode, self.acc, self.wsum, self.wta, self.best,
                          edge, self.age, self.frames, key, held, self.birth)
        if held:
            self.held += 1
        elif key:
            self.key_frames += 1
            self._unkeyed_fraction = 0.0
        elif n:
            self._unkeyed_fraction = fresh / n
        self._history.append((self.frames, q, not held))
        del self._history[:-2]
        self.orientation = q
        self.frames += 1
        return n

    def _candidates(self, prior, min_angle=None):
        """Other priors to try when the IMU's disagrees with the canvas.

        The last registered orientation and its constant-rate extrapolation (a gyro
        fault, a jump of the prior), each only if more than ``min_angle`` (rad; default
        half the registrar's search range) from ``prior``.
        """
        if min_angle is None:
            min_angle = 0.5 * self.registrar.max_angle
        h = [x for x in self._history if x[2]]
        out = []
        if h and h[-1][0] == self.frames - 1:
            last = h[-1][1]
            if len(h) == 2 and h[0][0] == self.frames - 2:
                step = quat.multiply(last, quat.conjugate(h[0][1]))
                out.append(quat.normalize(quat.multiply(step, last)))
            out.append(last)
        return [c for c in out if quat.angle_between(c, prior) > min_angle]

    def _verify(self, res, used, prior, measure):
        """Check a large correction from other starts; return the result to use.

        Gauss-Newton from a far prior can end in a false minimum (a wrong alignment that
        still fits most pixels). A measurement that moves the prior by more than
        ``VERIFY_ANGLE`` is fitted again from the last registered orientation and its
        extrapolation (the starts of :meth:`_candidates` at least that far from the
        one used). It stands if a fit from there ends within ``AGREE_ANGLE`` of it
        (``registrar.verified``), or if no fit from there succeeds (nothing to check
        against); if they succeed elsewhere, the content does not fix the orientation
        and the measurement is refused as ``unconfirmed``.
        """
        measured = quat.multiply(quat.from_rotvec(res.rotvec), used)
        if quat.angle_between(measured, prior) <= VERIFY_ANGLE:
            return res
        disagree = False
        for cand in self._candidates(used, VERIFY_ANGLE):
            r2 = measure(cand)
            if not r2.ok:
                continue
            if quat.angle_between(quat.multiply(quat.from_rotvec(r2.rotvec), cand),
                                  measured) <= AGREE_ANGLE:
                self.registrar.verified += 1
                return res
            disagree = True
        if not disagree:
            return res
        return RegistrationResult(False, 'unconfirmed', res.rotvec, res.rms, res.overlap,
                                  res.texture, res.inliers)

    def _register(self, frame, q, cam):
        """Register a frame against old enough canvas content; update the correction.

        Returns (orientation to paint at or None for the corrected prior, held): a frame
        whose registration failed where old content exists (``large_residual``,
        ``diverged``, ``unconfirmed``: it disagrees with the canvas) is *held*: it paints
        only pixels nothing painted yet, so a wrong prior cannot overwrite registered
        content.
        """
        prior = quat.normalize(quat.multiply(self._correction, q))
        recent = self.frames - self.recent_age if self.recent_age > 0 else None

        def measure(p):
            return self.registrar.register(frame, cam, camera_matrix(p, self.extrinsic),
                                           self.acc, self.wsum, self.birth,
                                           self.frames - self.register_age, self.projection,
                                           recent, count=False)
        res, used = measure(prior), prior
        if (not res.ok and res.reason in ('large_residual', 'diverged')
                and self.registration == 'rotation'):
            # (in 'heading' mode a painted orientation keeps the prior's tilt: it is no
            # registered orientation to start from)
            for cand in self._candidates(prior):
                r2 = measure(cand)
                if r2.ok:
                    res, used = r2, cand
                    self.registrar.alternative += 1
                    break
        if res.ok and self.registration == 'rotation':
            res = self._verify(res, used, prior, measure)
        self.registrar.count(res)
        self.last_registration = res
        if not res.ok:             # no confident measurement: the correction holds
            return None, res.reason in HOLD_REASONS
        measured = quat.normalize(quat.multiply(quat.from_rotvec(res.rotvec), used))
        e = quat.to_rotvec(quat.multiply(measured, quat.conjugate(prior)))
        if self.registration == 'heading':
            e[:2] = 0.0
        step = self.correction_gain * e
        n = float(np.linalg.norm(step))
        if n > self.max_correction_step:
            step *= self.max_correction_step / n
        self._correction = quat.normalize(quat.multiply(quat.from_rotvec(step),
                                                        self._correction))
        if self.registration == 'rotation' and self.correction_gain >= 1.0:
            return measured, False     # paint where the image content says
        return None, False

    def coverage(self):
        """(H, W) bool: painted pixels."""
        return self.wsum > 0

    def render(self):
        """Return the panorama (H, W, 3) uint8 (black where unpainted) and its coverage."""
        import cv2
        cov = self.wsum > 0
        out = blending.render(self.mode, self.acc, self.wsum, self.wta, self.best, self.age,
                              self.band_sigma, self.seam_width)
        if self.smooth_sigma > 0:
            cf = cov.astype(np.float32)
            norm = np.maximum(cv2.GaussianBlur(cf, (0, 0), self.smooth_sigma), 1e-6)[..., None]
            img = cv2.GaussianBlur(out.astype(np.float32) * cf[..., None], (0, 0),
                                   self.smooth_sigma) / norm
            out = np.where(cov[..., None], np.clip(img + 0.5, 0, 255), 0).astype(np.uint8)
        return out, cov
