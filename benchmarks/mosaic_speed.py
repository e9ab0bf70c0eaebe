"""Time per frame of the mosaic against OpenCV's cv2.detail spherical warper + feather
blender, placing the same 320x240 frames into the same 2048x1024 canvas in the same run;
the render time of the canvas; the PSNR of a panorama stitched from views of a real
360-degree photo; and each blend under a 2-pixel misregistration (a slow pan, every other
frame's orientation rotated by 2 frame px): PSNR, SSIM against the same blend correctly
registered, the residual no local shift explains (stripes) and the sharpness ratio
(ghosting), see orientrack_ros.core.image_quality.

Usage: python benchmarks/mosaic_speed.py [--scene PATH] [--frames N] [--pan-frames N]
"""

import argparse
import os
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
from orientrack_ros.core import image_quality as IQ  # noqa: E402
from orientrack_ros.core import panorama as P  # noqa: E402
from orientrack_ros.core import quaternion as quat  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_SCENE = os.path.join(HERE, '..', '..', 'shared', 'data', 'panoramas', 'examplepano.jpg')


def views(scene, cam, n, seed=0):
    """n views with known orientations sweeping the sphere's middle band."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        yaw = 360.0 * k / n * 2
        pitch = 35.0 * np.sin(2 * np.pi * k / n * 3)
        q = quat.from_euler(np.radians([rng.uniform(-10, 10), pitch, yaw]))
        out.append((q, P.render_view(scene, q, cam, supersample=3)))
    return out


def misregistered_pan(scene, cam, n, px_error, seed=0):
    """A slow pan (n views over 360 deg): (q true, q used, view), every other q rotated
    by px_error frame pixels about a random axis (as in test_panorama)."""
    rng = np.random.default_rng(seed)
    view = P.ViewRenderer(scene, cam, supersample=2)
    err = px_error * 2 * np.arctan(cam.width / 2 / cam.fx) / cam.width
    out = []
    for k in range(n):
        q = quat.from_euler(np.radians([2 * np.sin(k / 5.0), 15 * np.sin(4 * np.pi * k / n),
                                        360.0 * k / n]))
        ax = rng.normal(size=3)
        ax *= np.sin(err / 2) / np.linalg.norm(ax)
        out.append((q, quat.multiply(np.r_[ax, np.cos(err / 2)], q) if k % 2 else q,
                    view.render(q)))
    return out


def time_ours(frames, cam, blend, refine=False, **kw):
    m = P.Mosaic(blend=blend, registration='rotation' if refine else 'off', **kw)
    m.add(frames[0][1], frames[0][0], cam)   # compile
    m.render()
    m.reset()
    ts = []
    for q, img in frames:
        t0 = time.perf_counter()
        m.add(img, q, cam)
        ts.append(time.perf_counter() - t0)
    tr = []
    for _ in range(3):
        t0 = time.perf_counter()
        m.render()
        tr.append(time.perf_counter() - t0)
    return np.array(ts), np.median(tr), m


def time_opencv(frames, cam, width):
    """cv2.detail: spherical warp (scale W / 2 pi) + feather blender feed, per frame."""
    k = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]], np.float32)
    warper = cv2.PyRotationWarper('spherical', width / (2 * np.pi))
    blender = cv2.detail.FeatherBlender()
    blender.prepare((-width, -width, 3 * width, 2 * width))
    mask = np.full((cam.height, cam.width), 255, np.uint8)
    ts = []
    for q, img in frames:
        r = (quat.to_matrix(q) @ P.R_BODY_OPTICAL).astype(np.float32)
        t0 = time.perf_counter()
        corner, warped = warper.warp(img, k, r, cv2.INTER_LINEAR, cv2.BORDER_REFLECT)
        _, wmask = warper.warp(mask, k, r, cv2.INTER_NEAREST, cv2.BORDER_CONSTANT)
        blender.feed(warped.astype(np.int16), wmask, corner)
        ts.append(time.perf_counter() - t0)
    return np.array(ts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--scene', default=DEFAULT_SCENE)
    ap.add_argument('--frames', type=int, default=120)
    ap.add_argument('--pan-frames', type=int, default=240)
    a = ap.parse_args(argv)
    if not os.path.isfile(a.scene):
        sys.exit(f'no scene image {a.scene!r}')
    src = cv2.cvtColor(cv2.imread(a.scene), cv2.COLOR_BGR2RGB)
    ref = cv2.resize(src, (2048, 1024), interpolation=cv2.INTER_AREA)
    cam = P.Camera.from_hfov(320, 240, 60.0)
    frames = views(src, cam, a.frames)
    print(f'{a.frames} frames 320x240 (60 deg HFOV) into a 2048x1024 canvas, '
          f'{os.cpu_count()} cores\n')
    print('| method | median ms/frame | p90 ms | render ms | PSNR vs source (covered px) '
          '| coverage |')
    print('|---|---|---|---|---|---|')
    rows = [(b, False) for b in P.BLENDS] + [('two_band', True), ('seam', True)]
    for blend, refine in rows:
        ts, tr, m = time_ours(frames, cam, blend, refine)
        img, cov = m.render()
        name = blend + (' + registration rotation' if refine else '')
        name += ' (node default)' if refine and blend == P.DEFAULT_BLEND else ''
        print(f'| orientrack {name} | {np.median(ts) * 1e3:.2f} | '
              f'{np.percentile(ts, 90) * 1e3:.2f} | {tr * 1e3:.1f} | '
              f'{IQ.psnr(img, ref, cov):.1f} dB | {cov.mean():.2f} |')
        if blend == 'two_band' and refine:
            out = os.path.join(HERE, '..', 'out', 'bench')
            os.makedirs(out, exist_ok=True)
            cv2.imwrite(os.path.join(out, 'mosaic_examplepano.png'),
                        cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    ts = time_opencv(frames, cam, 2048)
    print(f'| cv2.detail spherical warper + FeatherBlender.feed | {np.median(ts) * 1e3:.2f} | '
          f'{np.percentile(ts, 90) * 1e3:.2f} | - | - | - |')
    pan = misregistered_pan(src, cam, a.pan_frames, 2.0)
    print(f'\n{a.pan_frames} views panning over 360 deg, every other one painted with its '
          f'orientation rotated by 2 px\n')
    print('| blend | ms/frame | PSNR vs source, registered / misregistered | SSIM vs registered '
          '| unexplained residual (grey levels, mean / p90) | sharpness ratio |')
    print('|---|---|---|---|---|---|')
    rows = [(b, {}) for b in P.BLENDS] + [('seam', {'seam_width': 0.0}),
                                          ('seam', {'seam_width': 8.0})]
    for blend, kw in rows:
        ts, _, good = time_ours([(q, img) for q, _, img in pan], cam, blend, **kw)
        _, _, bad = time_ours([(qb, img) for _, qb, img in pan], cam, blend, **kw)
        (g, cg), (b, cb) = good.render(), bad.render()
        both = cg & cb
        res = IQ.unexplained_residual(b, g, both)
        name = blend + ''.join(f', {k}={v:g}' for k, v in kw.items())
        print(f'| {name} | {np.median(ts) * 1e3:.2f} | {IQ.psnr(g, ref, cg):.2f} / '
              f'{IQ.psnr(b, ref, cb):.2f} dB | {IQ.ssim(b, g, both):.3f} | '
              f'{res.mean():.2f} / {np.percentile(res, 90):.2f} | '
              f'{IQ.sharpness_ratio(b, g, both):.3f} |')
        if not kw:
            out = os.path.join(HERE, '..', 'out', 'bench')
            os.makedirs(out, exist_ok=True)
            cv2.imwrite(os.path.join(out, f'pan_misregistered_{blend}.png'),
                        cv2.cvtColor(b, cv2.COLOR_RGB2BGR))


if __name__ == '__main__':
    main()
