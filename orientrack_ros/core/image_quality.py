"""Image quality measures for panoramas (numpy + OpenCV, no ROS).

All take (H, W, 3) uint8 RGB images and an (H, W) bool mask of the pixels to score.

* :func:`psnr`: peak signal-to-noise ratio, dB.
* :func:`ssim`: mean SSIM of the grey images (Gaussian window, sigma 1.5 px).
* :func:`unexplained_residual`: per block, the RMS grey difference to a reference that
  is left after the best local shift of the reference (within ``reach`` px). A
  misregistered frame painted as a coherent region is a shifted copy of the reference
  and leaves ~nothing; stripes of alternately shifted content (saw-tooth edges) cannot be
  explained by one shift and leave a large residual. It measures blending artefacts under
  residual misregistration while forgiving the misregistration itself.
* :func:`sharpness_ratio`: gradient energy of an image over that of a reference: < 1
  when it is blurred or ghosted (a feather of misregistered frames), ~1 when sharp.
"""

import numpy as np

from .errors import OrientrackError


def _grey(img):
    import cv2
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise OrientrackError(f'image must be (H, W, 3) uint8, got {img.shape} {img.dtype}')
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)


def _check(img, ref, mask):
    mask = np.asarray(mask, bool)
    if img.shape != ref.shape or mask.shape != img.shape[:2]:
        raise OrientrackError(f'image {img.shape}, reference {ref.shape} and mask '
                              f'{mask.shape} sizes differ')
    if not mask.any():
        raise OrientrackError('mask selects no pixel')
    return mask


def psnr(img, ref, mask):
    """PSNR of img against ref over mask, dB."""
    mask = _check(img, ref, mask)
    err = img[mask].astype(float) - ref[mask].astype(float)
    return float(10.0 * np.log10(255.0 ** 2 / max(np.mean(err ** 2), 1e-12)))


def ssim(img, ref, mask):
    """Mean SSIM (grey, Gaussian window sigma 1.5 px) of img against ref over mask."""
    import cv2
    mask = _check(img, ref, mask)
    a, b = _grey(img), _grey(ref)

    def g(x):
        return cv2.GaussianBlur(x, (0, 0), 1.5)

    ma, mb = g(a), g(b)
    va, vb, cab = g(a * a) - ma ** 2, g(b * b) - mb ** 2, g(a * b) - ma * mb
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    s = (2 * ma * mb + c1) * (2 * cab + c2) / ((ma ** 2 + mb ** 2 + c1) * (va + vb + c2))
    return float(s[mask].mean())


def unexplained_residual(img, ref, mask, block=16, reach=3.0, step=0.5):
    """Per-block residual of img against ref after the best local shift of ref.

    :param block: block side, px; only blocks whose pixels are all in ``mask`` (eroded
        by 4 px) are scored.
    :param reach, step: shifts tried, px: every (dx, dy) on a grid of ``step`` within
        ``[-reach, reach]``, bilinear.
    :returns: (n,) float, RMS grey-level residual of each scored block.
    """
    import cv2
    mask = _check(img, ref, mask)
    a, b = _grey(img), _grey(ref)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    h, w = inner.shape
    hb, wb = h // block, w // block
    if hb == 0 or wb == 0:
        raise OrientrackError(f'image {w}x{h} smaller than one {block}-px block')

    def blocks(x):
        return x[:hb * block, :wb * block].reshape(hb, block, wb, block).mean(axis=(1, 3))

    scored = blocks(inner.astype(np.float32)) == 1.0
    best = np.full((hb, wb), np.inf, np.float32)
    shifts = np.arange(-reach, reach + 1e-9, step)
    for dy in shifts:
        for dx in shifts:
            m = np.float32([[1, 0, dx], [0, 1, dy]])
            moved = cv2.warpAffine(b, m, (w, h), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REFLECT)
            best = np.minimum(best, blocks((a - moved) ** 2))
    return np.sqrt(best[scored])


def sharpness_ratio(img, ref, mask):
    """Gradient energy (Sobel) of img over that of ref, inside mask eroded by 4 px."""
    import cv2
    mask = _check(img, ref, mask)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0

    def energy(x):
        g = _grey(x)
        e = cv2.Sobel(g, cv2.CV_32F, 1, 0) ** 2 + cv2.Sobel(g, cv2.CV_32F, 0, 1) ** 2
        return float(e[inner].mean())

    return energy(img) / max(energy(ref), 1e-12)
