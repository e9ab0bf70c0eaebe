"""Registration methods compared on the rendered ESE 650 recordings (see mosaic_real.py).

Rows (all with the same tracked correction and content rules, only the measurement differs):

* ``dense GN, 4-level pyramid``: the Registrar as the node uses it;
* ``dense GN, one level``: the same without the pyramid (160 px, 12 iterations);
* ``dense GN, supersampled template``: template with 2x2 canvas samples per pixel;
* ``features + RANSAC rotation``: Shi-Tomasi corners of the template, pyramidal
  Lucas-Kanade into the frame (cv2), rotation fitted to the ray pairs (Kabsch) with RANSAC;
* ``no recent content``: dense GN, but ``recent_age=0`` (only content 15 frames old).

Prints PSNR (grey, rotation-aligned, covered pixels), the painted orientation's errors,
the registration's CPU time per frame (p50, process time) and the fallbacks.

Usage: python benchmarks/registration_alternatives.py [--sets 1,3,5] [--out out/mosaic_real]
"""

import argparse
import os
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
from _common import DATA  # noqa: E402
from mosaic_real import make_bag  # noqa: E402

from orientrack_ros import stitching as S  # noqa: E402
from orientrack_ros.core import registration as R  # noqa: E402
from orientrack_ros.core.calibration import interpolate_quat  # noqa: E402
from orientrack_ros.core.metrics import orientation_errors  # noqa: E402


class Timed(R.Registrar):
    """A Registrar that records the process time of each measurement."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.cpu = []

    def register(self, *a, **kw):
        c0 = time.process_time()
        try:
            return super().register(*a, **kw)
        finally:
            self.cpu.append(time.process_time() - c0)


class FeatureRegistrar(Timed):
    """Corners + pyramidal LK + RANSAC rotation on the same template."""

    def _fit(self, imgs, tmpl, valid, m0):
        w0, h0 = self._size0
        overlap = np.count_nonzero(valid) / float(w0 * h0)
        if overlap < self.min_overlap:
            return R.RegistrationResult(False, 'little_overlap', overlap=overlap)
        grey = np.clip(imgs[0] + 0.5, 0, 255).astype(np.uint8)
        t8 = np.clip(np.where(valid, tmpl, 0.0), 0, 255).astype(np.uint8)
        mask = cv2.erode(valid.astype(np.uint8), np.ones((7, 7), np.uint8))
        pts = cv2.goodFeaturesToTrack(t8, 150, 0.01, 5, mask=mask)
        if pts is None or len(pts) < 12:
            return R.RegistrationResult(False, 'low_texture', overlap=overlap)
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(t8, grey, pts, None, winSize=(15, 15),
                                              maxLevel=3)
        ok = st.ravel() == 1
        if ok.sum() < 12:
            return R.RegistrationResult(False, 'large_residual', overlap=overlap)
        fx, fy, cx, cy = self._k[0]

        def rays(p):
            r = np.stack([(p[:, 0] - cx) / fx, (p[:, 1] - cy) / fy, np.ones(len(p))], -1)
            return r / np.linalg.norm(r, axis=1, keepdims=True)

        a_, b_ = rays(pts[ok, 0]), rays(nxt[ok, 0])   # template rays, frame rays
        rng = np.random.default_rng(0)
        best_in = None
        tol = 1.0 / fx                               # 1 px
        for _ in range(60):
            i = rng.choice(len(a_), 3, replace=False)
            rot = _kabsch(a_[i], b_[i])
            inl = np.linalg.norm(a_ @ rot.T - b_, axis=1) < tol
            if best_in is None or inl.sum() > best_in.sum():
                best_in = inl
        if best_in.sum() < max(8, self.min_inliers * len(a_)):
            return R.RegistrationResult(False, 'large_residual', overlap=overlap)
        a = _kabsch(a_[best_in], b_[best_in])        # template optical -> frame optical
        rot = -m0.T @ R._logm(a)
        if np.linalg.norm(rot) > self.max_angle:
            return R.RegistrationResult(False, 'diverged', rot, overlap=overlap)
        return R.RegistrationResult(True, '', rot, 0.0, overlap, 0.0,
                                    best_in.mean())


def _kabsch(a, b):
    """Rotation r minimising |r a_i - b_i|."""
    u, _, vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


VARIANTS = [
    ('dense GN, 4-level pyramid (node)', lambda: Timed(), {}),
    ('dense GN, one level', lambda: Timed(levels=1, iterations=(12,)), {}),
    ('dense GN, supersampled template', lambda: Timed(supersample=2), {}),
    ('features + RANSAC rotation', lambda: FeatureRegistrar(), {}),
    ('dense GN, no recent content', lambda: Timed(), {'recent_age': 0}),
]


def main():
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--sets', default='1,3,5')
    ap.add_argument('--scene', default=os.path.join(DATA, 'panoramas', 'examplepano.jpg'))
    ap.add_argument('--out', default='out/mosaic_real')
    ap.add_argument('--variants', default='', help='comma-separated indices (default all)')
    a = ap.parse_args()
    from orientrack_ros.cli import load_image_rgb
    photo = load_image_rgb(a.scene)
    os.makedirs(a.out, exist_ok=True)
    pick = [int(i) for i in a.variants.split(',')] if a.variants else range(len(VARIANTS))
    print('| set | method | PSNR dB | SSIM | err total / incl / heading | registration CPU ms '
          'p50 | accepted | fallbacks |')
    print('|---|---|---|---|---|---|---|---|')
    for n in a.sets.split(','):
        rec = S.read_recording(make_bag(n, a.out, a.scene))
        gt = interpolate_quat(rec.gt_t, rec.gt_q, rec.frame_t)
        q = S.heading_aligned(S.imu_orientation_at_frames(rec), gt)
        both = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(gt), axis=1)
        for i in pick:
            name, make, kw = VARIANTS[i]
            reg = make()
            r = S.stitch(rec, np.where(both[:, None], q, np.nan), blend='two_band',
                         registration='rotation', registrar=reg, **kw)
            g = interpolate_quat(rec.gt_t, rec.gt_q, r.t)
            psnr, ssim = S.psnr_ssim(r.panorama, r.coverage, photo, S.world_alignment(r.q, g))
            e = orientation_errors(r.q, g)
            fb = ', '.join(f'{k} {v}' for k, v in reg.counts.items() if v)
            print(f'| {n} | {name} | {psnr:.2f} | {ssim:.3f} | {e.total:.2f} / '
                  f'{e.inclination:.2f} / {e.heading:.2f} | '
                  f'{1e3 * np.median(reg.cpu):.2f} | {reg.accepted} | {fb or "-"} |',
                  flush=True)


if __name__ == '__main__':
    main()
