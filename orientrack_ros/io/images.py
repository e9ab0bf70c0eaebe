"""Panorama image files."""

import os

import numpy as np

from ..core.errors import OrientrackError


def save_panorama(path, rgb, coverage):
    """Write PNG (RGBA, alpha 0 where unpainted) or JPEG (RGB); raise OrientrackError."""
    import cv2
    ext = os.path.splitext(path)[1].lower()
    if ext not in ('.png', '.jpg', '.jpeg'):
        raise OrientrackError(f'save_path must end in .png, .jpg or .jpeg, got {path!r}')
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    if ext == '.png':
        img = np.dstack([rgb[:, :, ::-1], np.where(coverage, 255, 0).astype(np.uint8)])
    else:
        img = rgb[:, :, ::-1]
    tmp = path + '.partial' + ext
    if not cv2.imwrite(tmp, img):
        raise OrientrackError(f'cannot write {path!r}')
    os.replace(tmp, path)
