"""Time per frame of the mosaic against OpenCV's cv2.detail spherical warper + feather
blender, placing the same 320x240 frames into the same 2048x1024 canvas in the same run;
and the PSNR of a panorama stitched from views of a real 360-degree photo.

Usage: python benchmarks/mosaic_speed.py [--scene PATH] [--frames N]
"""

import argparse
import os
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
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


def time_ours(frames, cam, blend, refine=False):
    m = P.Mosaic(blend=blend, registration='rotation' if refine else 'off')
    m.add(frames[0][1], frames[0][0], cam)   # compile
    m.reset()
    ts = []
    for q, img in frames:
        t0 = time.perf_counter()
        m.add(img, q, cam)
        ts.append(time.perf_counter() - t0)
    return np.array(ts), m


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
    a = ap.parse_args(argv)
    if not os.path.isfile(a.scene):
        sys.exit(f'no scene image {a.scene!r}')
    src = cv2.cvtColor(cv2.imread(a.scene), cv2.COLOR_BGR2RGB)
    ref = cv2.resize(src, (2048, 1024), interpolation=cv2.INTER_AREA)
    cam = P.Camera.from_hfov(320, 240, 60.0)
    frames = views(src, cam, a.frames)
    print(f'{a.frames} frames 320x240 (60 deg HFOV) into a 2048x1024 canvas, '
          f'{os.cpu_count()} cores\n')
    print('| method | median ms/frame | p90 ms | PSNR vs source (covered px) | coverage |')
    print('|---|---|---|---|---|')
    for blend, refine in [(b, False) for b in P.BLENDS] + [('two_band', True)]:
        ts, m = time_ours(frames, cam, blend, refine)
        img, cov = m.render()
        err = img[cov].astype(float) - ref[cov].astype(float)
        psnr = 10 * np.log10(255.0 ** 2 / np.mean(err ** 2))
        name = blend + (' + registration rotation (node default)' if refine else '')
        print(f'| orientrack {name} | {np.median(ts) * 1e3:.2f} | '
              f'{np.percentile(ts, 90) * 1e3:.2f} | {psnr:.1f} dB | {cov.mean():.2f} |')
        if blend == 'two_band' and refine:
            out = os.path.join(HERE, '..', 'out', 'bench')
            os.makedirs(out, exist_ok=True)
            cv2.imwrite(os.path.join(out, 'mosaic_examplepano.png'),
                        cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    ts = time_opencv(frames, cam, 2048)
    print(f'| cv2.detail spherical warper + FeatherBlender.feed | {np.median(ts) * 1e3:.2f} | '
          f'{np.percentile(ts, 90) * 1e3:.2f} | - | - |')


if __name__ == '__main__':
    main()
