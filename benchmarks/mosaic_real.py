"""Mosaic on real IMU motion: ESE 650 recordings with frames rendered from a real photo.

For each set, ``orientrack import-ese650 imuRawN.mat --scene PHOTO`` makes the bag (cached
in --out); the causal pipeline then runs in-process: the UKF over /imu/data_raw (as
ukf_node publishes it, slerped at the frame stamps, as mosaic_node does), then the Mosaic
(blend two_band, the node default). Rows:

* ``Vicon``: the frames painted at the Vicon orientation (the reference);
* ``IMU only``: at the UKF orientation, no registration;
* ``heading``: registration, correction about world z only (today's kind of refinement);
* ``rotation``: registration in all three angles (the node default).

PSNR/SSIM (grey) of the final panorama against the photo resampled to the canvas, on the
covered pixels. The photo is rotated by the constant world rotation that best maps the
painted orientations onto Vicon (the UKF's world frame has an arbitrary heading, and a
registered mosaic keeps the tilt of its first frames): a panorama rotated as a whole is
not an artefact. Orientation errors (deg RMS after heading alignment, as ``orientrack
evaluate``) of the painted orientations (mosaic/orientation) beside the UKF's at the same
frame stamps. Time per frame: Mosaic.add (registration included), p50, wall time.

``--nodes`` also replays each bag through bag_replay -> ukf_node -> mosaic_node (the
demo graph, 3 processes over DDS on localhost, domain $ORIENTRACK_TEST_DOMAIN_ID or
--domain) and scores the published /panorama and /mosaic/orientation.

Usage: python benchmarks/mosaic_real.py [--sets 1,2,3] [--rows vicon,imu,heading,rotation]
       [--nodes] [--out out/mosaic_real] [--png]
"""

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
from _common import DATA  # noqa: E402

from orientrack_ros import stitching as S  # noqa: E402
from orientrack_ros.core.calibration import interpolate_quat  # noqa: E402
from orientrack_ros.core.metrics import orientation_errors  # noqa: E402

ROWS = {'vicon': ('Vicon-painted', None), 'imu': ('IMU only', 'off'),
        'heading': ('heading registration', 'heading'),
        'rotation': ('three-angle registration', 'rotation')}


def make_bag(n, out, scene_path):
    """The rendered bag of set n (imported once, then reused)."""
    from orientrack_ros.cli import load_image_rgb
    from orientrack_ros.io.importers import import_ese650
    bag = os.path.join(out, f'ese{n}_scene')
    if not os.path.isdir(bag):
        imu = os.path.join(DATA, 'ese650', 'imu', f'imuRaw{n}.mat')
        import_ese650(imu, bag, scene=load_image_rgb(scene_path))
    return bag


def score(r, rec, photo):
    """PSNR, SSIM, errors of the painted orientations and of the prior, p50 ms."""
    g = interpolate_quat(rec.gt_t, rec.gt_q, r.t)
    ok = np.all(np.isfinite(g), axis=1)
    psnr, ssim = S.psnr_ssim(r.panorama, r.coverage, photo,
                             S.world_alignment(r.q[ok], g[ok]))
    e = orientation_errors(r.q[ok], g[ok])
    e0 = orientation_errors(r.q_prior[ok], g[ok])
    return (psnr, ssim, e, e0, 1e3 * float(np.median(r.paint_time)),
            1e3 * float(np.median(r.paint_cpu)), float(r.coverage.mean()))


def run_nodes(bag, out, domain):
    """Replay through the three nodes; (panorama, coverage, mosaic t, q)."""
    import cv2

    from orientrack_ros.demo import run_demo
    from orientrack_ros.evaluation import read_streams
    r = run_demo(out, bag=bag, domain_id=domain, log=lambda *a: None)
    png = cv2.imread(os.path.join(out, 'panorama.png'), cv2.IMREAD_UNCHANGED)
    s = read_streams(r['output_bag'])
    return png[:, :, 2::-1].copy(), png[:, :, 3] > 0, s.mosaic_t, s.mosaic_q


def main():
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--sets', default='1,2,3,4,5,6')
    ap.add_argument('--rows', default='vicon,imu,heading,rotation')
    ap.add_argument('--scene', default=os.path.join(DATA, 'panoramas', 'examplepano.jpg'))
    ap.add_argument('--out', default='out/mosaic_real')
    ap.add_argument('--nodes', action='store_true', help='also run the real nodes')
    ap.add_argument('--domain', type=int,
                    default=int(os.environ.get('ORIENTRACK_TEST_DOMAIN_ID', '21')))
    ap.add_argument('--png', action='store_true', help='save every panorama in --out')
    ap.add_argument('--blend', default='seam', help='blend of every row')
    a = ap.parse_args()
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ['ROS_DOMAIN_ID'] = str(a.domain)
    from orientrack_ros.cli import load_image_rgb
    from orientrack_ros.io.images import save_panorama
    photo = load_image_rgb(a.scene)
    os.makedirs(a.out, exist_ok=True)
    rows = a.rows.split(',')
    print('| set | row | PSNR dB | SSIM | coverage | painted orientation err total / incl / '
          'heading | UKF err total / incl / heading | p50 ms/frame wall / CPU |')
    print('|---|---|---|---|---|---|---|---|')
    summary = {}
    for n in a.sets.split(','):
        bag = make_bag(n, a.out, a.scene)
        rec = S.read_recording(bag)
        gt = interpolate_quat(rec.gt_t, rec.gt_q, rec.frame_t)
        q_imu = S.imu_orientation_at_frames(rec)
        # the UKF's world frame has its own heading: rotate it onto Vicon's once (a
        # constant; it only turns the panorama) so that all rows share one canvas frame
        q_imu = S.heading_aligned(q_imu, gt)
        both = np.all(np.isfinite(q_imu), axis=1) & np.all(np.isfinite(gt), axis=1)
        for row in rows:
            name, mode = ROWS[row]
            t0 = time.time()
            if mode is None:
                r = S.stitch(rec, np.where(both[:, None], gt, np.nan), blend=a.blend)
            else:
                r = S.stitch(rec, np.where(both[:, None], q_imu, np.nan), blend=a.blend,
                             registration=mode)
            psnr, ssim, e, e0, p50, c50, cov = score(r, rec, photo)
            summary.setdefault(row, []).append((psnr, ssim, e.row(), e0.row()))
            err = ('-' if mode is None else
                   f'{e.total:.2f} / {e.inclination:.2f} / {e.heading:.2f}')
            ukf = ('-' if mode is None else
                   f'{e0.total:.2f} / {e0.inclination:.2f} / {e0.heading:.2f}')
            print(f'| {n} | {name} | {psnr:.2f} | {ssim:.3f} | {100 * cov:.1f} % | {err} | '
                  f'{ukf} | {p50:.1f} / {c50:.1f} |',
                  flush=True)
            if a.png:
                save_panorama(os.path.join(a.out, f'ese{n}_{row}.png'), r.panorama, r.coverage)
            del r, t0
        if a.nodes:
            pano, cov, mt, mq = run_nodes(bag, os.path.join(a.out, f'nodes{n}'), a.domain)
            g = interpolate_quat(rec.gt_t, rec.gt_q, mt)
            ok = np.all(np.isfinite(g), axis=1)
            psnr, ssim = S.psnr_ssim(pano, cov, photo, S.world_alignment(mq[ok], g[ok]))
            e = orientation_errors(mq[ok], g[ok])
            print(f'| {n} | nodes: /panorama, mosaic/orientation | {psnr:.2f} | {ssim:.3f} | '
                  f'{100 * cov.mean():.1f} % | {e.total:.2f} / {e.inclination:.2f} / '
                  f'{e.heading:.2f} | | |', flush=True)
    print()
    for row, v in summary.items():
        if row == 'vicon':
            v = np.array([[p, s] for p, s, _, _ in v])
            print(f'mean {ROWS[row][0]}: PSNR {v[:, 0].mean():.2f} dB, SSIM {v[:, 1].mean():.3f}')
            continue
        v = np.array([[p, s, *e, *e0] for p, s, e, e0 in v])
        print(f'mean {ROWS[row][0]}: PSNR {v[:, 0].mean():.2f} dB, SSIM {v[:, 1].mean():.3f}, '
              f'mosaic err {v[:, 2].mean():.2f} / {v[:, 3].mean():.2f} / {v[:, 4].mean():.2f}, '
              f'UKF {v[:, 5].mean():.2f} / {v[:, 6].mean():.2f} / {v[:, 7].mean():.2f} deg')


if __name__ == '__main__':
    main()
