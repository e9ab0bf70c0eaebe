"""Image registration of a frame against the mosaic canvas: a rotation in all three angles.

The camera turns about its centre, so a frame and the canvas differ by a rotation only.
:class:`Registrar` renders the canvas content into the frame's camera at the prior
orientation (the template), then aligns the frame to it with inverse-compositional
Gauss-Newton on SO(3) (Szeliski & Shum 1997; Lovegrove & Davison 2010), coarse to fine
over an image pyramid, with Huber weights and a brightness offset. The result is the
world-frame rotation that moves the prior onto the orientation the image content says.

Only canvas pixels first painted at least ``register_age`` frames before the frame are
used (the *birth* map the mosaic keeps): a chain of links to the frames just before would let
small errors add up into a wander; older content (revisits) closes the drift.

A measurement is refused, and counted by reason, when the overlap is small
(``little_overlap``), the content has too little texture to fix all three angles
(``low_texture``), the fit leaves the search range or does not converge (``diverged``) or
too many pixels disagree (``large_residual``: moving content, a wrong prior); the mosaic
adds ``unconfirmed`` (a large correction that fits from other starts contradict).

Conventions: those of :mod:`orientrack_ros.core.panorama` (camera matrix ``M`` maps world
rays to the optical frame).
"""

import math
from dataclasses import dataclass, field

import numpy as np

from ._kernel import njit, prange

#: LLVM fast-math flags of the per-pixel kernels: reassociation and contraction, but
#: no assumption that values are finite (a NaN must still test as one)
FAST = {'reassoc', 'contract', 'arcp', 'nsz', 'afn'}

REASONS = ('little_overlap', 'low_texture', 'diverged', 'large_residual', 'unconfirmed')
#: refusals that say the frame disagrees with the canvas: the mosaic paints it fill-only
HOLD_REASONS = ('diverged', 'large_residual', 'unconfirmed')


@dataclass
class RegistrationResult:
    """One frame's registration: the world-frame correction or why there is none."""

    ok: bool
    reason: str = ''
    rotvec: np.ndarray = field(default_factory=lambda: np.zeros(3))   #: world frame, rad
    rms: float = float('nan')          #: grey levels, robust residual at the end
    overlap: float = 0.0               #: fraction of template pixels usable
    texture: float = 0.0               #: weakest-direction gradient energy, (grey/px)^2
    inliers: float = 0.0               #: fraction of pixels within the Huber threshold


#: odd polynomial for atan on [0, 1] (least squares, max error 2.7e-7 rad: 1e-4 canvas px)
_ATAN = np.array([0.99999663429418362, -0.33318301433462227, 0.19813199515207358,
                  -0.1324746749720494, 0.079810166113083045,
                  -0.033725014806539444, 0.0068423127945071299])


@njit(cache=True, nogil=True, inline='always')
def fast_atan2(y, x):
    """atan2 to 3e-7 rad (a third of the cost of libm's; the render calls it twice a ray)."""
    ax, ay = abs(x), abs(y)
    mx = max(ax, ay)
    if mx == 0.0:
        return 0.0
    t = min(ax, ay) / mx
    t2 = t * t
    r = t * (_ATAN[0] + t2 * (_ATAN[1] + t2 * (_ATAN[2] + t2 * (_ATAN[3] + t2 * (
        _ATAN[4] + t2 * (_ATAN[5] + t2 * _ATAN[6]))))))
    if ay > ax:
        r = 0.5 * math.pi - r
    if x < 0.0:
        r = math.pi - r
    return -r if y < 0.0 else r


NEVER = np.iinfo(np.int32).max   #: ``newest`` of a template pixel the canvas cannot give


@njit(cache=True, nogil=True, parallel=True, fastmath=FAST, error_model='numpy')
def _render_canvas(acc, wsum, birth, mt, xs, ys, cyl, out, newest):
    """Grey canvas (feathered composite) seen along the rays of a pixel grid.

    ``xs``/``ys`` (S, h, w): normalised optical coordinates of S sub-samples per pixel;
    ``mt`` maps optical rays to world rays. ``newest[i, j]``: the latest birth (frame
    index) among the bilinear neighbours of every sub-sample, :data:`NEVER` where one is
    unpainted or off the canvas; so one render serves every content age (a pixel is
    usable against content born at ``max_idx`` or earlier when ``newest <= max_idx``).
    """
    hc, wc = wsum.shape[0], wsum.shape[1]
    n_s, h, w = xs.shape[0], xs.shape[1], xs.shape[2]
    inv_2pi = 1.0 / (2.0 * math.pi)
    inv_pi = 1.0 / math.pi
    for i in prange(h):
        for j in range(w):
            tot = 0.0
            nb = -1
            for s in range(n_s):
                x, y = xs[s, i, j], ys[s, i, j]
                dx = mt[0, 0] * x + mt[0, 1] * y + mt[0, 2]
                dy = mt[1, 0] * x + mt[1, 1] * y + mt[1, 2]
                dz = mt[2, 0] * x + mt[2, 1] * y + mt[2, 2]
                u = (0.5 - fast_atan2(dy, dx) * inv_2pi) * wc - 0.5
                hz = math.sqrt(dx * dx + dy * dy)
                if cyl:
                    if hz < 1e-9:
                        nb = NEVER
                        break
                    v = hc / 2.0 - wc * inv_2pi * dz / hz - 0.5
                else:
                    v = (0.5 - fast_atan2(dz, hz) * inv_pi) * hc - 0.5
                if v < 0.0 or v > hc - 1.0:
                    nb = NEVER
                    break
                c0f = math.floor(u)
                ax = u - c0f
                c0 = int(c0f) % wc
                c1 = (c0 + 1) % wc
                r0 = min(int(v), hc - 2)
                ay = v - r0
                val = 0.0
                for dr in range(2):
                    r = r0 + dr
                    wr = ay if dr == 1 else 1.0 - ay
                    for dc in range(2):
                        c = c1 if dc == 1 else c0
                        ws = wsum[r, c]
                        b = birth[r, c]
                        if ws <= 0.0 or b < 0:
                            nb = NEVER
                        else:
                            if b > nb:
                                nb = b
                            wc_ = ax if dc == 1 else 1.0 - ax
                            val += wr * wc_ * (acc[r, c, 0] + acc[r, c, 1] + acc[r, c, 2]) / (
                                3.0 * ws)
                if nb == NEVER:
                    break
                tot += val
            newest[i, j] = nb
            out[i, j] = tot / n_s if nb != NEVER else 0.0


@njit(cache=True, nogil=True)
def _grey(rgb, out):
    """Mean of the three channels (the canvas's grey) as float32."""
    for i in range(rgb.shape[0]):
        for j in range(rgb.shape[1]):
            out[i, j] = (np.float32(rgb[i, j, 0]) + np.float32(rgb[i, j, 1])
                         + np.float32(rgb[i, j, 2])) / np.float32(3.0)


@njit(cache=True, nogil=True, fastmath=FAST, error_model='numpy')
def _gn_accumulate(img, tmpl, gx, gy, mask, a, fx, fy, cx, cy, beta, huber, hmat, bvec):
    """One inverse-compositional Gauss-Newton step: normal equations of (omega, offset).

    The frame ``img`` is warped by ``x' ~ K a K^-1 x`` onto the template grid. Returns
    (pixels used, weighted squared residual sum, weight sum, inlier count).
    """
    h, w = tmpl.shape[0], tmpl.shape[1]
    hi, wi = img.shape[0], img.shape[1]
    for p in range(4):
        bvec[p] = 0.0
        for q in range(4):
            hmat[p, q] = 0.0
    n = 0
    se = 0.0
    sw = 0.0
    inl = 0
    jac = np.empty(4)
    for i in range(h):
        y = (i - cy) / fy
        for j in range(w):
            if mask[i, j] == 0:
                continue
            x = (j - cx) / fx
            rx = a[0, 0] * x + a[0, 1] * y + a[0, 2]
            ry = a[1, 0] * x + a[1, 1] * y + a[1, 2]
            rz = a[2, 0] * x + a[2, 1] * y + a[2, 2]
            if rz <= 1e-9:
                continue
            px = fx * rx / rz + cx
            py = fy * ry / rz + cy
            if px < 0.0 or py < 0.0 or px > wi - 1.0 or py > hi - 1.0:
                continue
            x0 = min(int(px), wi - 2)
            y0 = min(int(py), hi - 2)
            ax = px - x0
            ay = py - y0
            v = ((1 - ay) * ((1 - ax) * img[y0, x0] + ax * img[y0, x0 + 1])
                 + ay * ((1 - ax) * img[y0 + 1, x0] + ax * img[y0 + 1, x0 + 1]))
            e = v - tmpl[i, j] - beta
            ae = abs(e)
            wt = 1.0 if ae <= huber else huber / ae
            if ae <= huber:
                inl += 1
            gxf = gx[i, j] * fx
            gyf = gy[i, j] * fy
            jac[0] = -gxf * x * y - gyf * (1.0 + y * y)
            jac[1] = gxf * (1.0 + x * x) + gyf * x * y
            jac[2] = -gxf * y + gyf * x
            jac[3] = 1.0
            for p in range(4):
                bvec[p] += wt * jac[p] * e
                for q in range(p, 4):
                    hmat[p, q] += wt * jac[p] * jac[q]
            n += 1
            se += wt * e * e
            sw += wt
    for p in range(4):
        for q in range(p):
            hmat[p, q] = hmat[q, p]
    return n, se, sw, inl


@njit(cache=True, nogil=True)
def _expm_into(w0, w1, w2, out):
    """Rotation matrix of the rotation vector (w0, w1, w2) into ``out`` (Rodrigues)."""
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    th = math.sqrt(th2)
    if th < 1e-12:
        s, c = 1.0, 0.0
    else:
        s, c = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    # I + s K + c K^2, K the cross-product matrix of w
    out[0, 0] = 1.0 - c * (w1 * w1 + w2 * w2)
    out[1, 1] = 1.0 - c * (w0 * w0 + w2 * w2)
    out[2, 2] = 1.0 - c * (w0 * w0 + w1 * w1)
    out[0, 1] = -s * w2 + c * w0 * w1
    out[1, 0] = s * w2 + c * w0 * w1
    out[0, 2] = s * w1 + c * w0 * w2
    out[2, 0] = -s * w1 + c * w0 * w2
    out[1, 2] = -s * w0 + c * w1 * w2
    out[2, 1] = s * w0 + c * w1 * w2


@njit(cache=True, nogil=True)
def _logm_t(r, out):
    """Rotation vector of the transpose of the rotation matrix ``r`` into ``out``."""
    c = max(-1.0, min(1.0, (r[0, 0] + r[1, 1] + r[2, 2] - 1.0) / 2.0))
    th = math.acos(c)
    f = 0.5 if th < 1e-9 else th / (2.0 * math.sin(th))
    out[0] = f * (r[1, 2] - r[2, 1])
    out[1] = f * (r[2, 0] - r[0, 2])
    out[2] = f * (r[0, 1] - r[1, 0])


@njit(cache=True, nogil=True)
def _solve4(m, b, x):
    """Solve the 4x4 system m x = b (Gaussian elimination, partial pivoting).

    Returns False when a pivot is zero (singular) or not finite.
    """
    w = np.empty((4, 5))
    for i in range(4):
        for j in range(4):
            w[i, j] = m[i, j]
        w[i, 4] = b[i]
    for k in range(4):
        p = k
        for i in range(k + 1, 4):
            if abs(w[i, k]) > abs(w[p, k]):
                p = i
        if not (abs(w[p, k]) > 0.0) or not math.isfinite(w[p, k]):
            return False
        if p != k:
            for j in range(5):
                w[k, j], w[p, j] = w[p, j], w[k, j]
        for i in range(k + 1, 4):
            f = w[i, k] / w[k, k]
            for j in range(k, 5):
                w[i, j] -= f * w[k, j]
    for i in range(3, -1, -1):
        acc = w[i, 4]
        for j in range(i + 1, 4):
            acc -= w[i, j] * x[j]
        x[i] = acc / w[i, i]
    return True


#: :func:`_gn_level` status codes
GN_OK, GN_LITTLE_OVERLAP, GN_SINGULAR, GN_DIVERGED = 0, 1, 2, 3


@njit(cache=True, nogil=True)
def _gn_level(img, tmpl, gx, gy, mask, a, fx, fy, cx, cy, huber, iters, tol2, min_texture,
              st, hmat, bvec):
    """Gauss-Newton iterations of one pyramid level (at most ``iters``; see _fit).

    ``a`` (3x3, updated in place): prior optical rays to true optical rays. ``st``
    (6,): [brightness offset (in/out), pixels, weighted squared residual sum, weight
    sum, inliers, iterations] of the last :func:`_gn_accumulate`. The directions with
    less gradient energy than ``min_texture`` (set from the level's first normal
    matrix) are held by a Tikhonov term towards the prior. Stops when the update is
    below ``sqrt(tol2)`` rad. Returns a ``GN_*`` status.
    """
    damp = np.zeros((4, 4))
    m4 = np.empty((4, 4))
    h3 = np.empty((3, 3))
    rhs = np.empty(4)
    d = np.empty(4)
    lg = np.empty(3)
    ex = np.empty((3, 3))
    a2 = np.empty((3, 3))
    st[5] = 0.0
    for it in range(iters):
        n, se, sw, inl = _gn_accumulate(img, tmpl, gx, gy, mask, a, fx, fy, cx, cy, st[0],
                                        huber, hmat, bvec)
        st[1], st[2], st[3], st[4] = n, se, sw, inl
        st[5] += 1.0
        if n < 30:
            return GN_LITTLE_OVERLAP
        if it == 0:
            thr = min_texture * n * fx * fx
            for i in range(3):
                for j in range(3):
                    h3[i, j] = hmat[i, j]
            ev, vec = np.linalg.eigh(h3)
            for i in range(3):
                for j in range(3):
                    v = 0.0
                    for k in range(3):
                        if ev[k] < thr:
                            v += vec[i, k] * thr * vec[j, k]
                    damp[i, j] = v
            damp[3, 3] = 1e-9
        _logm_t(a, lg)
        for i in range(4):
            rhs[i] = bvec[i]
        for i in range(3):
            rhs[i] -= damp[i, 0] * lg[0] + damp[i, 1] * lg[1] + damp[i, 2] * lg[2]
        for i in range(4):
            for j in range(4):
                m4[i, j] = hmat[i, j] + damp[i, j]
        if not _solve4(m4, rhs, d):
            return GN_SINGULAR
        if not (math.isfinite(d[0]) and math.isfinite(d[1]) and math.isfinite(d[2])
                and math.isfinite(d[3])):
            return GN_DIVERGED
        # a <- a exp(d)^T
        _expm_into(d[0], d[1], d[2], ex)
        for i in range(3):
            for j in range(3):
                a2[i, j] = a[i, 0] * ex[j, 0] + a[i, 1] * ex[j, 1] + a[i, 2] * ex[j, 2]
        for i in range(3):
            for j in range(3):
                a[i, j] = a2[i, j]
        st[0] += d[3]
        if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < tol2:
            break
    return GN_OK


def _expm(w):
    """Rotation matrix of a rotation vector (Rodrigues)."""
    th = math.sqrt(float(w @ w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + math.sin(th) / th * k + (1.0 - math.cos(th)) / th ** 2 * (k @ k)


def _logm(r):
    """Rotation vector of a rotation matrix."""
    c = max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))
    th = math.acos(c)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if th < 1e-9:
        return 0.5 * v
    return th / (2.0 * math.sin(th)) * v


class Registrar:
    """Registers frames against a canvas (see the module docstring).

    :param width: width of the finest pyramid level, px (the frame is box-filtered down
        to it); ``levels`` levels, each half the previous.
    :param iterations: Gauss-Newton iterations per level, coarsest first.
    :param supersample: canvas samples per template pixel side (anti-aliasing).
    :param huber: Huber threshold of the photometric residual, grey levels.
    :param max_angle: largest correction accepted, rad (beyond: ``diverged``).
    :param min_overlap: least fraction of the frame that must see old enough canvas.
    :param min_texture: least gradient energy in the weakest rotation direction,
        (grey levels / px)^2 (below: ``low_texture``).
    :param min_inliers: least fraction of pixels within ``huber`` at the end (a right fit
        leaves ~90 % or more within it under sensor noise; a false minimum from a far
        prior ~60 %; 0.7 leaves room for 30 % of moving content).
    :param tolerance: a level stops iterating when the update is below this fraction of
        that level's pixel (a hundredth: far below what a canvas pixel shows).
    :param finest: the finest level fitted (0: ``width``; 1: half of it, the template
        still rendered at ``width`` and filtered down, so it is not aliased): 1 saves
        3/4 of the Gauss-Newton pixels but leaves a few hundredths of a degree of noise
        at rest (0.75 deg pixels). Level 0 converges in one or two iterations after
        level 1, hence its cap of 2 in ``iterations``.
    :param texture_rank: which eigenvalue (ascending) of the rotation normal matrix must
        reach ``min_texture``: 0 all three directions, 2 at least one (the default: the
        weak ones are damped towards the prior, so a horizon under a blank sky still
        fixes the angles it can see; with none the measurement is refused).
    """

    def __init__(self, width=160, levels=4, iterations=(8, 8, 6, 2), supersample=1,
                 huber=12.0, max_angle=0.25, min_overlap=0.15, min_texture=4.0, min_inliers=0.7,
                 tolerance=0.01, texture_rank=2, finest=0):
        self.width = int(width)
        self.levels = int(levels)
        self.iterations = tuple(int(i) for i in iterations)
        if len(self.iterations) < self.levels:
            self.iterations = self.iterations + (self.iterations[-1],) * (
                self.levels - len(self.iterations))
        self.supersample = int(supersample)
        self.huber = float(huber)
        self.max_angle = float(max_angle)
        self.min_overlap = float(min_overlap)
        self.min_texture = float(min_texture)
        self.min_inliers = float(min_inliers)
        self.tolerance = float(tolerance)
        self.texture_rank = int(texture_rank)
        self.finest = int(finest)
        if not 0 <= self.finest < self.levels:
            raise ValueError(f'finest must be in [0, levels), got {finest!r}')
        self._grid_key = None
        self.counts = {r: 0 for r in REASONS}   #: refused measurements by reason
        self.accepted = 0
        self.recent = 0   #: accepted against recent content (see ``recent_idx``)
        self.alternative = 0   #: accepted from another prior than the IMU's (the mosaic's)
        self.verified = 0      #: large corrections confirmed from another start (the mosaic's)

    def reset_counts(self):
        """Zero the counters."""
        self.counts = {r: 0 for r in REASONS}
        self.accepted = 0
        self.recent = 0
        self.alternative = 0
        self.verified = 0

    def count(self, res):
        """Count one frame's final result (``register(..., count=False)`` leaves it)."""
        if res.ok:
            self.accepted += 1
        else:
            self.counts[res.reason] += 1

    def _grid(self, cam):
        key = (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
        if key == self._grid_key:
            return
        s0 = max(1.0, cam.width / float(self.width))
        w0 = max(8, int(round(cam.width / s0)))
        h0 = max(8, int(round(cam.height / s0)))
        sx, sy = cam.width / w0, cam.height / h0
        ss = self.supersample
        offs = (np.arange(ss) + 0.5) / ss - 0.5
        jj, ii = np.meshgrid(np.arange(w0, dtype=float), np.arange(h0, dtype=float))
        xs, ys = [], []
        for oy in offs:
            for ox in offs:
                xs.append((sx * (jj + 0.5 + ox) - 0.5 - cam.cx) / cam.fx)
                ys.append((sy * (ii + 0.5 + oy) - 0.5 - cam.cy) / cam.fy)
        self._xs = np.ascontiguousarray(np.stack(xs))
        self._ys = np.ascontiguousarray(np.stack(ys))
        self._size0 = (w0, h0)
        # level intrinsics: INTER_AREA to level 0, then pyrDown (pixel i -> 2i)
        k = [(cam.fx / sx, cam.fy / sy, (cam.cx + 0.5) / sx - 0.5, (cam.cy + 0.5) / sy - 0.5)]
        for _ in range(1, self.levels):
            fx, fy, cx, cy = k[-1]
            k.append((fx / 2, fy / 2, cx / 2, cy / 2))
        self._k = k
        self._grid_key = key

    def register(self, frame, cam, m0, acc, wsum, birth, max_idx, projection='equirectangular',
                 recent_idx=None, count=True):
        """Measure the world-frame rotation that aligns ``frame`` (prior ``m0``) to the canvas.

        :param m0: 3x3 world-to-optical matrix of the prior orientation.
        :param max_idx: use canvas pixels born at this frame index or earlier.
        :param recent_idx: when that leaves too little overlap (the camera explores),
            try again with pixels born at ``recent_idx`` or earlier (counted in
            ``recent``); None: do not.
        :param count: count the result in ``counts``/``accepted`` (else see :meth:`count`).
        :returns: :class:`RegistrationResult`.
        """
        self._grid(cam)
        tmpl, newest = self.render(cam, m0, acc, wsum, birth, projection)
        imgs = self._frame_levels(frame, cam)
        res = self._fit(imgs, tmpl, newest <= max_idx, m0)
        if (not res.ok and res.reason == 'little_overlap' and recent_idx is not None
                and recent_idx > max_idx):
            res = self._fit(imgs, tmpl, newest <= recent_idx, m0)
            if res.ok:
                self.recent += 1
        if count:
            self.count(res)
        return res

    def render(self, cam, m0, acc, wsum, birth, projection='equirectangular'):
        """Render the canvas grey in the level-0 grid at the prior ``m0``.

        :returns: (template, newest): the grey, and the newest birth of the content each
            pixel uses (:data:`NEVER`: none).
        """
        self._grid(cam)
        w0, h0 = self._size0
        tmpl = np.empty((h0, w0), np.float32)
        newest = np.empty((h0, w0), np.int32)
        _render_canvas(acc, wsum, birth, np.ascontiguousarray(m0.T), self._xs, self._ys,
                       projection == 'cylindrical', tmpl, newest)
        return tmpl, newest

    def _frame_levels(self, frame, cam):
        """Build the frame's grey pyramid (kept for the next call with the same frame)."""
        import cv2
        cached = getattr(self, '_frame_cache', None)
        if cached is not None and cached[0] is frame:
            return cached[1]
        w0, h0 = self._size0
        small = frame if (w0, h0) == (cam.width, cam.height) else cv2.resize(
            frame, (w0, h0), interpolation=cv2.INTER_AREA)
        grey = np.empty((h0, w0), np.float32)
        _grey(small, grey)
        imgs = [grey]
        for _ in range(1, self.levels):
            imgs.append(cv2.pyrDown(imgs[-1]))
        self._frame_cache = (frame, imgs)
        return imgs

    def _fit(self, imgs, tmpl, valid, m0):
        """Gauss-Newton from the prior over the pyramid, against ``tmpl`` where ``valid``."""
        import cv2
        w0, h0 = self._size0
        n_valid = int(np.count_nonzero(valid))
        overlap = n_valid / float(w0 * h0)
        if overlap < self.min_overlap:
            return RegistrationResult(False, 'little_overlap', overlap=overlap)
        valid = valid.astype(np.float32)
        tmpl = np.where(valid > 0, tmpl, np.float32(0.0))
        tmpls, valids = [tmpl], [valid]
        for _ in range(1, self.levels):
            tv = cv2.pyrDown(tmpls[-1] * valids[-1])
            vv = cv2.pyrDown(valids[-1])
            ok = vv > 0.999
            tmpls.append(np.where(ok, tv / np.maximum(vv, 1e-6), 0.0).astype(np.float32))
            valids.append(ok.astype(np.float32))
        a = np.eye(3)
        st = np.zeros(6)   # brightness offset first: it carries over the levels
        hmat = np.empty((4, 4))
        bvec = np.empty(4)
        texture = inl_frac = rms = 0.0
        kern = np.ones((3, 3), np.uint8)
        self.iterations_used = 0
        for lev in range(self.levels - 1, self.finest - 1, -1):
            fx, fy, cx, cy = self._k[lev]
            t = tmpls[lev]
            gx = cv2.Sobel(t, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
            gy = cv2.Sobel(t, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
            mask = cv2.erode(valids[lev].astype(np.uint8), kern)
            if mask.sum() < 30:
                continue
            # a level is converged when the update is below `tolerance` of its pixel;
            # the weak directions (less gradient energy than min_texture) are held at
            # the prior by a Tikhonov term (not damped towards the current estimate,
            # whose fixed point would be wherever the noise leads them): a blank sky
            # fixes no roll, the well-determined directions stay unbiased
            status = _gn_level(imgs[lev], t, gx, gy, mask, a, fx, fy, cx, cy, self.huber,
                               self.iterations[self.levels - 1 - lev],
                               (self.tolerance / fx) ** 2, self.min_texture, st, hmat, bvec)
            self.iterations_used += int(st[5])
            n, se, sw, inl = int(st[1]), st[2], st[3], int(st[4])
            if status == GN_LITTLE_OVERLAP:
                return RegistrationResult(False, 'little_overlap', overlap=overlap)
            if status == GN_SINGULAR:
                return RegistrationResult(False, 'low_texture', overlap=overlap)
            if status == GN_DIVERGED:
                return RegistrationResult(False, 'diverged', overlap=overlap)
            if lev == self.finest:
                ev = np.linalg.eigvalsh(hmat[:3, :3])
                texture = float(ev[self.texture_rank]) / (max(n, 1) * fx * fx)
                inl_frac = inl / max(n, 1)
                rms = math.sqrt(se / max(sw, 1e-9))
        # a maps prior optical rays to true optical rays: M_true = a M0, and the
        # world-frame correction is M0^T a^T M0 = exp(-M0^T log(a))
        rot = -m0.T @ _logm(a)
        ang = float(np.linalg.norm(rot))
        base = RegistrationResult(False, '', rot, rms, overlap, texture, inl_frac)
        if not math.isfinite(ang) or ang > self.max_angle:
            base.reason = 'diverged'
        elif texture < self.min_texture:
            base.reason = 'low_texture'
        elif inl_frac < self.min_inliers:
            base.reason = 'large_residual'
        else:
            base.ok = True
        return base


def warm_up():
    """Compile this module's kernels (tiny inputs, every signature the mosaic uses)."""
    acc = np.zeros((8, 16, 3), np.float32)
    wsum = np.ones((8, 16), np.float32)
    birth = np.zeros((8, 16), np.int32)
    xs = np.zeros((1, 2, 2))
    out = np.empty((2, 2), np.float32)
    newest = np.empty((2, 2), np.int32)
    for cyl in (False, True):
        _render_canvas(acc, wsum, birth, np.eye(3), xs, xs, cyl, out, newest)
    _grey(np.zeros((2, 2, 3), np.uint8), out)
    fast_atan2(1.0, 1.0)
    img = np.zeros((4, 4), np.float32)
    g = np.zeros((4, 4), np.float32)
    _gn_accumulate(img, img, g, g, np.ones((4, 4), np.uint8), np.eye(3), 1.0, 1.0, 1.5, 1.5,
                   0.0, 1.0, np.empty((4, 4)), np.empty(4))
    _gn_level(img, img, g, g, np.ones((4, 4), np.uint8), np.eye(3), 1.0, 1.0, 1.5, 1.5, 1.0,
              1, 1e-10, 4.0, np.zeros(6), np.empty((4, 4)), np.empty(4))
