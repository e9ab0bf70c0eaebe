"""Compressed images: what panorama/compressed saves and what decoding a frame costs.

Bytes per second of the panorama topics at 1 Hz, raw (``panorama`` rgb8) against
``panorama/compressed`` (JPEG at several qualities), for a fully painted 2048x1024
panorama (the real 360-degree photo) and a partly painted one (a third of the canvas,
the rest black as mosaic_node publishes it); and the time mosaic_node takes to decode
one 640x480 camera frame (JPEG and PNG, through ``conversions.compressed_to_rgb``).

Usage: python benchmarks/compressed_images.py [--scene PATH] [--repeat N]
"""

import argparse
import os
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
from orientrack_ros.nodes import conversions as conv  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_SCENE = os.path.join(HERE, '..', '..', 'shared', 'data', 'panoramas', 'examplepano.jpg')


def main():
    """Print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--scene', default=DEFAULT_SCENE)
    ap.add_argument('--repeat', type=int, default=100)
    a = ap.parse_args()
    bgr = cv2.imread(a.scene, cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f'cannot read {a.scene!r}')
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    full = cv2.resize(rgb, (2048, 1024), interpolation=cv2.INTER_AREA)
    part = np.zeros_like(full)
    part[256:768, 300:1700] = full[256:768, 300:1700]
    stamp = conv.sec_to_stamp(1000.0)
    print('panorama topics at publish_rate 1 Hz, 2048x1024 (bytes/s, message data):')
    print('| canvas | panorama (rgb8) | panorama/coverage (mono8) | panorama/compressed '
          'q 75 | q 90 (default) | q 95 | encode ms (q 90) |')
    print('|---|---|---|---|---|---|---|')
    for name, img in (('fully painted (real photo)', full), ('a third painted', part)):
        raw = len(conv.make_image(stamp, 'odom', img).data)
        cov = img.shape[0] * img.shape[1]
        sizes = [len(conv.make_compressed_image(stamp, 'odom', img, q).data)
                 for q in (75, 90, 95)]
        t0 = time.perf_counter()
        for _ in range(10):
            conv.make_compressed_image(stamp, 'odom', img, 90)
        enc = (time.perf_counter() - t0) / 10 * 1e3
        print(f'| {name} | {raw:,} | {cov:,} | ' + ' | '.join(
            f'{s:,} ({raw / s:.0f}x smaller)' for s in sizes) + f' | {enc:.1f} |')
    frame = cv2.resize(rgb[700:1400, 1000:1933], (640, 480), interpolation=cv2.INTER_AREA)
    print(f'\ndecoding one 640x480 frame (compressed_to_rgb, median of {a.repeat}):')
    from sensor_msgs.msg import CompressedImage
    for codec, fmt in (('jpeg', 'rgb8; jpeg compressed bgr8'),
                       ('png', 'bgr8; png compressed bgr8')):
        ok, enc = cv2.imencode('.jpg' if codec == 'jpeg' else '.png', frame[:, :, ::-1])
        m = CompressedImage()
        m.format, m.data = fmt, enc.tobytes()
        times = []
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            out = conv.compressed_to_rgb(m)
            times.append(time.perf_counter() - t0)
        assert out.shape == (480, 640, 3)
        print(f'  {codec}: {len(m.data):,} bytes, {np.median(times) * 1e3:.2f} ms '
              f'(p90 {np.percentile(times, 90) * 1e3:.2f} ms); raw frame '
              f'{frame.nbytes:,} bytes')


if __name__ == '__main__':
    main()
