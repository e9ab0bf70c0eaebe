"""Blending of the mosaic canvas: per-sample accumulation and the rendered panorama.

The canvas (owned by :class:`orientrack_ros.core.panorama.Mosaic`) is a set of arrays,
each (H, W) or (H, W, 3), float32 unless said otherwise:

* ``acc``, ``wsum``: feather sums, the samples weighted by their distance to the frame
  border (``wt`` in [0, 1]) and the sum of those weights; ``acc / wsum`` is the
  feathered mosaic (every blend but ``overwrite`` keeps them; ``overwrite`` keeps the
  newest sample in ``acc`` and 1 in ``wsum``).
* ``wta``: the sharp mosaic, one frame's sample per pixel (``two_band`` and ``seam``).
* ``best``: the score of the frame that set ``wta`` (``two_band``: its border weight;
  ``seam``: its centrality, ``UNKEYED`` where no key frame has painted the pixel).
* ``age`` (int32): index of the frame that last set the pixel's sharp value.

Modes (index into ``panorama.BLENDS``):

0. ``overwrite``: newest sample.
1. ``feather``: ``acc / wsum``; ghosts where frames disagree.
2. ``two_band``: low band of the feather, high band of the frame with the largest
   border weight per pixel. With dense frames (a slow pan at 10 frames/s) the winner
   changes every few pixels, so a misregistration of a pixel or two shows as stripes.
3. ``seam``: low band of the feather, high band from *key frames* only, each pixel from
   the key frame whose centre is nearest (a Voronoi label map, so the labels form a few
   large regions), the high band cross-faded to the feather's over ``seam_width`` px at
   every label boundary and where no key frame painted. A frame is a key frame when the
   previous frame found at least ``key_fraction`` of its pixels unkeyed, so key frames
   are spaced by a fraction of the field of view whatever the frame rate, and a resting
   camera adds none.
"""

import math

import numpy as np

from ._kernel import njit, prange

OVERWRITE, FEATHER, TWO_BAND, SEAM = 0, 1, 2, 3
UNKEYED = np.float32(-3.0e38)   #: ``best`` of a pixel no key frame has painted (seam)


def canvas_arrays(mode, height, width):
    """Fresh canvas arrays (acc, wsum, wta, best, age) for a blend mode."""
    acc = np.zeros((height, width, 3), np.float32)
    wsum = np.zeros((height, width), np.float32)
    if mode in (TWO_BAND, SEAM):
        wta = np.zeros((height, width, 3), np.float32)
        best = np.full((height, width), UNKEYED if mode == SEAM else 0.0, np.float32)
    else:   # unused by the kernels in the other modes
        wta = np.zeros((1, 1, 3), np.float32)
        best = np.zeros((1, 1), np.float32)
    age = np.zeros((height, width), np.int32)
    return acc, wsum, wta, best, age


@njit(cache=True, nogil=True, inline='always')
def blend_sample(v0, v1, v2, wt, score, mode, key, r, c, acc, wsum, wta, best, age, fidx):
    """Accumulate one frame sample (v0, v1, v2) into canvas pixel (r, c).

    :param wt: feather weight in [0, 1] (distance to the frame border, scaled).
    :param score: centrality of the sample in its frame (larger: nearer the centre).
    :param key: the frame is a key frame (``seam``).
    :returns: 1 if the pixel had no key frame's sample before (``seam``), else 0.
    """
    if mode == OVERWRITE:
        acc[r, c, 0] = v0
        acc[r, c, 1] = v1
        acc[r, c, 2] = v2
        wsum[r, c] = 1.0
        age[r, c] = fidx
        return 0
    acc[r, c, 0] += wt * v0
    acc[r, c, 1] += wt * v1
    acc[r, c, 2] += wt * v2
    wsum[r, c] += wt
    if mode == FEATHER:
        age[r, c] = fidx
        return 0
    if mode == TWO_BAND:
        if wt > best[r, c]:
            wta[r, c, 0] = min(255.0, v0 + 0.5)
            wta[r, c, 1] = min(255.0, v1 + 0.5)
            wta[r, c, 2] = min(255.0, v2 + 0.5)
            best[r, c] = wt
            age[r, c] = fidx
        return 0
    unkeyed = best[r, c] == UNKEYED
    if key and score > best[r, c]:
        wta[r, c, 0] = v0
        wta[r, c, 1] = v1
        wta[r, c, 2] = v2
        best[r, c] = score
        age[r, c] = fidx
    elif unkeyed:   # no key frame yet: the sharp value is the feather's
        inv = 1.0 / wsum[r, c]
        wta[r, c, 0] = acc[r, c, 0] * inv
        wta[r, c, 1] = acc[r, c, 1] * inv
        wta[r, c, 2] = acc[r, c, 2] * inv
        age[r, c] = fidx
    return 1 if unkeyed else 0


def render(mode, acc, wsum, wta, best, age, band_sigma=4.0, seam_width=4.0):
    """Compose the panorama (H, W, 3) uint8 of the canvas arrays (black: unpainted)."""
    cov = wsum > 0
    h, w = wsum.shape
    out = np.empty((h, w, 3), np.uint8)
    if mode in (OVERWRITE, FEATHER):
        _compose(acc, wsum, mode, out)
        return out
    # two bands: the feathered low-pass plus the high-pass of the sharp mosaic;
    # low-passes normalised by the coverage so unpainted pixels do not leak in
    # two 4-channel stacks: OpenCV's pyramid has a fast path for 4 channels
    fe = np.empty((h, w, 4), np.float32)
    sh = np.empty((h, w, 4), np.float32)
    _stack_bands(acc, wsum, wta, fe, sh)
    low_fe = lowpass(fe, band_sigma)
    low_sh = lowpass(sh, band_sigma)
    if mode == TWO_BAND:
        _compose_two_band(low_fe, low_sh, wta, cov, out)
    else:
        dist, ramp = seam_mask(best, age, cov, seam_width)
        _compose_seam(low_fe, low_sh, acc, wsum, wta, dist, ramp, out)
    return out


def seam_mask(best, age, cov, seam_width):
    """(H, W) uint8 d and the ramp length n: keep d / n of the sharp band (``seam``).

    d is 0 on the label boundaries (pixels whose key frame differs from a 4-neighbour's)
    and where no key frame painted, and grows by 1 a pixel (city-block distance) up to
    n = round(seam_width) + 1 away from them.
    """
    inner = np.empty(best.shape, np.uint8)
    _label_interior(best, age, cov, inner)
    ramp = max(0, int(round(seam_width))) + 1
    dist = np.empty(best.shape, np.uint8)
    _capped_distance(inner, min(ramp, 255), dist)
    return dist, ramp


def lowpass(img, sigma):
    """Wide Gaussian-like low-pass: Gaussian pyramid down to ~sigma, then back up."""
    import cv2
    levels = max(1, int(round(math.log2(max(sigma, 2.0)))))
    sizes = []
    x = img
    for _ in range(levels):
        sizes.append((x.shape[1], x.shape[0]))
        x = cv2.pyrDown(x)
    for size in reversed(sizes):
        x = cv2.pyrUp(x, dstsize=size)
    return x


@njit(cache=True, nogil=True, parallel=True)
def _label_interior(best, age, cov, inner):
    """Set inner to 0 on label boundaries and unkeyed painted pixels, 1 elsewhere.

    Columns wrap (the canvas spans 360 degrees); unpainted pixels are no boundary.
    """
    h, w = best.shape
    for r in prange(h):
        for c in range(w):
            inner[r, c] = 1
            if not cov[r, c]:
                continue
            if best[r, c] == UNKEYED:
                inner[r, c] = 0
                continue
            a = age[r, c]
            cl, cr = (c - 1) % w, (c + 1) % w
            if ((cov[r, cl] and age[r, cl] != a) or (cov[r, cr] and age[r, cr] != a)
                    or (r > 0 and cov[r - 1, c] and age[r - 1, c] != a)
                    or (r < h - 1 and cov[r + 1, c] and age[r + 1, c] != a)):
                inner[r, c] = 0


@njit(cache=True, nogil=True, parallel=True)
def _capped_distance(inner, cap, dist):
    """City-block distance from each pixel to the nearest 0 of inner, capped at cap.

    Separable: forward and backward passes along the rows, then along the columns.
    """
    h, w = inner.shape
    for r in prange(h):
        d = cap
        for c in range(w):
            d = 0 if inner[r, c] == 0 else min(d + 1, cap)
            dist[r, c] = d
        d = cap
        for c in range(w - 1, -1, -1):
            d = min(dist[r, c], d + 1)
            dist[r, c] = d
    for r in range(1, h):
        for c in range(w):
            dist[r, c] = min(dist[r, c], dist[r - 1, c] + 1)
    for r in range(h - 2, -1, -1):
        for c in range(w):
            dist[r, c] = min(dist[r, c], dist[r + 1, c] + 1)


@njit(cache=True, nogil=True, parallel=True)
def _stack_bands(acc, wsum, wta, fe, sh):
    """Channels to low-pass: feather sums + weights (fe), sharp mosaic + cover (sh)."""
    for r in prange(acc.shape[0]):
        for c in range(acc.shape[1]):
            cv = 1.0 if wsum[r, c] > 0 else 0.0
            for k in range(3):
                fe[r, c, k] = acc[r, c, k]
                sh[r, c, k] = wta[r, c, k] * cv
            fe[r, c, 3] = wsum[r, c]
            sh[r, c, 3] = cv


@njit(cache=True, nogil=True, parallel=True)
def _compose(acc, wsum, mode, out):
    """uint8 panorama of the overwrite (mode 0) or feather (mode 1) sums."""
    for r in prange(acc.shape[0]):
        for c in range(acc.shape[1]):
            ws = wsum[r, c]
            for k in range(3):
                if ws <= 0.0:
                    out[r, c, k] = 0
                else:
                    v = acc[r, c, k] if mode == 0 else acc[r, c, k] / ws
                    out[r, c, k] = min(255.0, max(0.0, v + 0.5))


@njit(cache=True, nogil=True, parallel=True)
def _compose_two_band(low_fe, low_sh, wta, cov, out):
    """uint8 panorama: low band of the feathered mosaic + high band of the sharp one."""
    for r in prange(wta.shape[0]):
        for c in range(wta.shape[1]):
            if not cov[r, c]:
                out[r, c, 0] = 0
                out[r, c, 1] = 0
                out[r, c, 2] = 0
                continue
            lw = 1.0 / max(low_fe[r, c, 3], 1e-12)
            n = 1.0 / max(low_sh[r, c, 3], 1e-6)
            for k in range(3):
                v = low_fe[r, c, k] * lw + wta[r, c, k] - low_sh[r, c, k] * n
                out[r, c, k] = min(255.0, max(0.0, v + 0.5))


@njit(cache=True, nogil=True, parallel=True)
def _compose_seam(low_fe, low_sh, acc, wsum, wta, dist, ramp, out):
    """uint8 panorama: feathered low band + high band of the key frames' labels.

    The high band is ``s`` times the key frames' plus ``1 - s`` times the feather's,
    ``s = dist / ramp``, so it is cross-faded across every label boundary (the feather
    sums are read only there).
    """
    inv_ramp = 1.0 / ramp
    for r in prange(wta.shape[0]):
        for c in range(wta.shape[1]):
            ws = wsum[r, c]
            if ws <= 0.0:
                out[r, c, 0] = 0
                out[r, c, 1] = 0
                out[r, c, 2] = 0
                continue
            lw = 1.0 / max(low_fe[r, c, 3], 1e-12)
            n = 1.0 / max(low_sh[r, c, 3], 1e-6)
            s = min(dist[r, c] * inv_ramp, 1.0)
            for k in range(3):
                low = low_fe[r, c, k] * lw
                v = low + wta[r, c, k] - low_sh[r, c, k] * n
                if s < 1.0:
                    v = s * v + (1.0 - s) * acc[r, c, k] / ws
                out[r, c, k] = min(255.0, max(0.0, v + 0.5))
