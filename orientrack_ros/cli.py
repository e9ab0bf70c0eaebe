"""``orientrack``: the offline tools (calibration, the built-in demo).

Each subcommand is also a Python function of this package; this module only parses
arguments and prints.
"""

import argparse
import glob
import os
import sys

import numpy as np

from .core.errors import OrientrackError


def _progress(iterable, desc, total=None):
    try:
        from tqdm import tqdm
        return tqdm(iterable, desc=desc, total=total, file=sys.stderr,
                    disable=not sys.stderr.isatty())
    except ImportError:  # pragma: no cover
        return iterable


def cmd_demo(args):
    """Run the built-in demo: synthetic bag -> bag_replay -> ukf_node -> mosaic_node."""
    from .demo import run_demo
    r = run_demo(args.out, duration=args.duration, rate=args.rate, seed=args.seed,
                 bag=args.bag, single_process=args.single_process)
    print()
    print(r['text'])
    print('wrote ' + ', '.join(r['files']))
    return 0


def cmd_evaluate(args):
    """Errors and plots of an estimate (recorded or computed here) against ground truth."""
    from .core import estimate_orientation
    from .evaluation import evaluate, read_streams, score_mosaic
    if args.smooth and args.estimate:
        raise OrientrackError('--smooth runs the smoother here: it cannot score --estimate')
    corr = None
    if args.gyro_correction:
        from .core.calibration import GyroCorrection
        if args.estimate:
            raise OrientrackError('--gyro-correction corrects the gyro the filter runs on '
                                  'here: it cannot score --estimate')
        corr = GyroCorrection.from_json(args.gyro_correction)
        args.run = True
    s = read_streams(args.bag, progress=_progress_fn('evaluate'))
    if corr is not None and s.gyro is not None:
        s.gyro = corr.apply(s.gyro)
    if s.gt_t is None:
        raise OrientrackError(f'{args.bag!r} has no /ground_truth/orientation')
    est_t, est_q, source = s.est_t, s.est_q, f'{s.est_topic} recorded in the bag'
    label = 'orientrack UKF'
    if args.estimate:
        e = read_streams(args.estimate, progress=_progress_fn('evaluate'))
        if e.est_t is None:
            raise OrientrackError(f'{args.estimate!r} has no /orientation or /imu/data')
        est_t, est_q, source = e.est_t, e.est_q, f'{e.est_topic} of {args.estimate}'
    if args.run or args.smooth or est_t is None:
        if s.imu_t is None:
            raise OrientrackError(f'{args.bag!r} has no /imu/data_raw to run the filter on')
        est_q = estimate_orientation(s.imu_t, s.gyro, s.accel, smooth=args.smooth)
        est_t = s.imu_t
        source = ('the UKF and RTS smoother run here on /imu/data_raw' if args.smooth
                  else 'the UKF run here on /imu/data_raw')
        if corr is not None:
            source += f', gyro corrected by {os.path.basename(args.gyro_correction)}'
        label = 'orientrack UKF + RTS smoother' if args.smooth else label
        keep = est_t - est_t[0] >= 1.0    # as the node: the init window is not output
        est_t, est_q = est_t[keep], est_q[keep]
    os.makedirs(args.out, exist_ok=True)
    plot = os.path.join(args.out, 'orientation.png')
    ev = evaluate(est_t, est_q, s.gt_t, s.gt_q, s.imu_t, s.gyro, s.accel, plot=plot,
                  title=f'{os.path.basename(os.path.abspath(args.bag))}: {source}',
                  body_alignment=args.body_alignment, label=label)
    m_t, m_q = s.mosaic_t, s.mosaic_q
    if args.estimate and e.mosaic_t is not None:
        m_t, m_q = e.mosaic_t, e.mosaic_q
    if m_t is not None and m_t.shape[0] >= 2:
        ev.extra = score_mosaic(m_t, m_q, est_t, est_q, s.gt_t, s.gt_q, args.body_alignment)
    print(f'{args.bag}: {ev.n} estimates ({source}) over {ev.span:.1f} s, deg RMS after '
          f'heading alignment{" and body alignment" if args.body_alignment else ""}:\n')
    print(ev.table())
    print(f'\nwrote {plot}')
    return 0


def cmd_stitch(args):
    """Paint a bag's camera frames offline into a panorama; coverage and errors."""
    from .stitching import stitch_bag
    text = stitch_bag(args.bag, args.output, orientation=args.orientation,
                      registration=args.registration, blend=args.blend, width=args.width,
                      height=args.height, hfov_deg=args.hfov, progress=_progress_fn('stitch'),
                      smooth=not args.causal)
    print(text)
    return 0


def cmd_record(args):
    """Run the recorder node until Ctrl-C."""
    from .nodes.recorder import main as rec_main
    ros = ['orientrack-record', '--ros-args', '-p', f'output:={args.output}',
           '-p', f'storage:={args.storage}', '-p', f'overwrite:={str(args.overwrite).lower()}']
    if args.topics:
        ros += ['-p', 'topics:=[' + ', '.join(f"'{t}'" for t in args.topics) + ']']
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    try:
        rec_main(ros)
    except SystemExit as e:
        return e.code or 0
    return 0


def cmd_calibrate(args):
    """Fit an ESE 650 calibration on some sets, save it, report leave-one-out errors."""
    from .core import estimate_orientation
    from .core.calibration import fit_calibration
    from .core.metrics import orientation_errors
    from .io.datasets import ese650_fitset, load_ese650, vicon_path_for
    imus = sorted(args.imu) if args.imu else sorted(
        glob.glob(os.path.join(args.data, 'imu', 'imuRaw*.mat')))
    if not imus:
        raise OrientrackError(f'no imuRaw*.mat files found (data {args.data!r})')
    sets = [ese650_fitset(p, vicon_path_for(p)) for p in _progress(imus, 'reading')]
    cal = fit_calibration(sets, model=args.model)
    cal.to_json(args.output)
    print(f'calibration fitted on {len(sets)} sets ({args.model}): gyro matrix '
          f'{np.round(cal.gyro_matrix, 4).tolist()}, accel matrix '
          f'{np.round(cal.accel_matrix, 4).tolist()}, accel offset '
          f'{np.round(cal.accel_offset, 3).tolist()} m/s^2 -> {args.output}')
    if args.loo and len(sets) > 1:
        print('\nleave-one-out (calibrated on the other sets), RMS deg:')
        print('| set | total | inclination | heading |')
        print('|---|---|---|---|')
        tot = []
        for i, p in enumerate(imus):
            c = fit_calibration([s for j, s in enumerate(sets) if j != i], model=args.model)
            rec = load_ese650(p, c)
            gt = rec.ground_truth_at_imu()
            e = orientation_errors(estimate_orientation(rec.t, rec.gyro, rec.accel), gt)
            tot.append(e.total)
            print(f'| {os.path.basename(p)} | {e.total:.2f} | {e.inclination:.2f} | '
                  f'{e.heading:.2f} |')
        print(f'| mean | {np.mean(tot):.2f} | | |')
    return 0


def _gyro_recordings(paths, progress=None):
    """Read BROAD .mat files or bags with /imu/data_raw and /ground_truth/orientation.

    :returns: [(name, t, gyro, accel, t_gt, q_gt, mask, body_alignment)].
    """
    from .evaluation import read_streams
    from .io.datasets import load_broad
    out = []
    for p in _progress(paths, 'reading'):
        name = os.path.basename(os.path.normpath(p))
        if os.path.isfile(p) and p.endswith('.mat'):
            r = load_broad(p)
            out.append((name, r.t, r.gyro, r.accel, r.gt_t, r.gt_q, r.mask, True))
            continue
        s = read_streams(p, progress=progress)
        if s.imu_t is None or s.gt_t is None:
            raise OrientrackError(f'{p!r} needs /imu/data_raw and /ground_truth/orientation')
        out.append((name, s.imu_t, s.gyro, s.accel, s.gt_t, s.gt_q, None, None))
    return out


def cmd_calibrate_gyro(args):
    """Fit a gyro scale/misalignment correction of SI data against ground truth."""
    from .core import estimate_orientation
    from .core.calibration import FIT_RULES, GyroCorrection, GyroFitSet, interpolate_quat
    from .core.metrics import orientation_errors
    recs = _gyro_recordings(args.recordings, _progress_fn('calibrate-gyro'))
    fs = GyroFitSet([(r[1], r[2], r[4], r[5], r[0]) for r in recs], bias=args.bias,
                    rest_duration=args.rest_duration)
    n = len(fs)
    rule = {'window': args.window, 'components': args.components}
    if args.select:
        rule, scores = fs.select()
        print('fit rule chosen by leave-one-recording-out (heading drift of the integrated '
              'gyro, deg RMS, mean over held-out recordings):')
        for k, r in enumerate(FIT_RULES):
            mark = ' <-' if r == rule else ''
            print(f'  window {r["window"]:g} s, {r["components"]}: '
                  f'{np.mean(scores[k]):.2f}{mark}')
    c = fs.fit(**rule, min_rotation_deg=args.min_rotation)
    c.to_json(args.output)
    print(f'gyro correction fitted on {n} recording(s) (window {rule["window"]:g} s, '
          f'{rule["components"]} components, bias: {c.bias}): {c.describe()}; time offsets '
          + ', '.join(f'{1000 * o:.1f}' for o in c.time_offsets) + f' ms -> {args.output}')
    print('K = ' + np.array2string(c.K, precision=5, suppress_small=False))
    print('ukf_node: --ros-args -p "gyro_matrix:=['
          + ', '.join(repr(float(x)) for x in c.K.ravel()) + ']"')
    if not args.loo:
        return 0
    if n < 2:
        raise OrientrackError('--loo needs at least 2 recordings')
    print('\nleave-one-out: each recording filtered (orientrack UKF'
          + (' + RTS smoother' if args.smooth else '') + ') with the gyro as recorded and '
          'with the correction fitted on the other recordings'
          + (' (rule chosen again on those)' if args.select else '') + '; RMS deg total / '
          'inclination / heading:\n')
    print('| recording | raw | corrected | K diagonal - 1 (%) |')
    print('|---|---|---|---|')
    raw_all, cor_all = [], []
    for i, (name, t, gyro, accel, t_gt, q_gt, mask, body) in enumerate(recs):
        others = [j for j in range(n) if j != i]
        r = fs.select(others)[0] if args.select else rule
        ci = fs.fit(others, **r, min_rotation_deg=args.min_rotation)
        gt = q_gt if np.array_equal(t_gt, t) else interpolate_quat(t_gt, q_gt, t)
        body = args.body_alignment if body is None else body
        rows = []
        for corr in (GyroCorrection.identity(), ci):
            q = estimate_orientation(t, corr.apply(gyro), accel, smooth=args.smooth)
            rows.append(orientation_errors(q, gt, body_alignment=body, mask=mask).row())
        raw_all.append(rows[0])
        cor_all.append(rows[1])
        scale = ', '.join(f'{100 * (x - 1):+.2f}' for x in np.diag(ci.K))
        print(f'| {name} | ' + ' | '.join('%.2f / %.2f / %.2f' % x for x in rows)
              + f' | {scale} |')
    print('| mean | ' + ' | '.join('%.2f / %.2f / %.2f' % tuple(np.mean(x, axis=0))
                                   for x in (raw_all, cor_all)) + ' | |')
    return 0


def _progress_fn(desc_default):
    def fn(it, desc=None, total=None):
        return _progress(it, desc or desc_default, total)
    return fn


def cmd_import_ese650(args):
    """ESE 650 .mat files -> rosbag2 bag."""
    from .io.importers import import_ese650
    cal = args.calibration
    scene = load_image_rgb(args.scene) if args.scene else None
    s = import_ese650(args.imu, args.output, calibration=cal, hfov_deg=args.hfov,
                      storage=args.storage, overwrite=args.overwrite,
                      progress=_progress_fn('ese650'), image_format=args.image_format,
                      scene=scene, scene_rate=args.scene_rate,
                      scene_size=(args.width, args.height), scene_noise=args.noise,
                      seed=args.seed)
    print(s.text())
    return 0


def cmd_import_broad(args):
    """BROAD trial .mat -> rosbag2 bag."""
    from .io.importers import import_broad
    s = import_broad(args.trial, args.output, start_time=args.start_time, storage=args.storage,
                     overwrite=args.overwrite, progress=_progress_fn('broad'))
    print(s.text())
    return 0


def cmd_synth(args):
    """Write the built-in synthetic data set as a rosbag2 bag."""
    from .io.importers import write_synth
    from .io.synth import SynthConfig
    scene = None
    if args.scene:
        scene = load_image_rgb(args.scene)
    cfg = SynthConfig(duration=args.duration, imu_rate=args.imu_rate,
                      camera_rate=args.camera_rate, seed=args.seed,
                      image_size=(args.width, args.height), hfov_deg=args.hfov)
    s = write_synth(args.output, cfg, scene, storage=args.storage, overwrite=args.overwrite,
                    progress=_progress_fn('synth'), image_format=args.image_format)
    print(s.text())
    return 0


def load_image_rgb(path):
    """Read an image file as (H, W, 3) uint8 RGB; OrientrackError if unreadable."""
    import cv2
    if not os.path.isfile(path):
        raise OrientrackError(f'no such image: {path!r}')
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise OrientrackError(f'cannot read image {path!r}')
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def cmd_convert_bag(args):
    """Any bag (ROS 1 included) -> rosbag2 in mcap or sqlite3."""
    from .io.bags import convert_bag
    n = convert_bag(args.input, args.output, args.storage, args.overwrite)
    print(f'wrote {args.output} ({args.storage}, {n} messages)')
    return 0


def _image_format_arg(p):
    p.add_argument('--image-format', choices=['raw', 'jpeg', 'png'], default='raw',
                   help='raw: sensor_msgs/Image on /camera/image_raw (default); jpeg or png: '
                   'sensor_msgs/CompressedImage on /camera/image_raw/compressed (replay to '
                   'mosaic_node with image_transport:=compressed)')


def _bag_output_args(p):
    p.add_argument('-o', '--output', required=True, help='bag folder to create')
    p.add_argument('--storage', choices=['mcap', 'sqlite3'], default='mcap',
                   help='rosbag2 storage (default mcap, as Jazzy)')
    p.add_argument('--overwrite', action='store_true', help='replace an existing output')


def build_parser():
    """Build the argparse tree of ``orientrack``."""
    p = argparse.ArgumentParser(prog='orientrack', description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest='cmd', required=True)
    d = sub.add_parser('demo', help='run the built-in demo: synthetic bag -> bag_replay -> '
                       'ukf_node -> mosaic_node, evaluation', description=cmd_demo.__doc__)
    d.add_argument('--out', default='out/demo', help='output folder (default out/demo)')
    d.add_argument('--duration', type=float, default=40.0, help='seconds of synthetic data')
    d.add_argument('--rate', type=float, default=1.0, help='replay rate factor (default 1)')
    d.add_argument('--seed', type=int, default=0)
    d.add_argument('--bag', help='replay this bag (e.g. from import-ese650) instead of '
                   'generating the synthetic one')
    d.add_argument('--single-process', action='store_true',
                   help='run the three nodes in one process (orientrack_graph)')
    d.set_defaults(func=cmd_demo)
    ev = sub.add_parser('evaluate', help='orientation errors and plots against ground truth',
                        description='Scores the /orientation (or /imu/data) recorded in BAG, '
                        'or in --estimate, or the UKF run here on /imu/data_raw (--run, or '
                        'when nothing is recorded), against /ground_truth/orientation.')
    ev.add_argument('bag', help='bag with /ground_truth/orientation')
    ev.add_argument('--estimate', help='another bag holding the estimate (e.g. from the '
                    'recorder)')
    ev.add_argument('--run', action='store_true', help='run the filter on /imu/data_raw')
    ev.add_argument('--smooth', action='store_true',
                    help='run the filter on /imu/data_raw offline: forward UKF, then the '
                    'backward RTS smoother (implies --run)')
    ev.add_argument('--body-alignment', action='store_true',
                    help='also remove a constant IMU-to-body rotation (BROAD)')
    ev.add_argument('--gyro-correction', metavar='JSON',
                    help='correct /imu/data_raw\'s gyro by this K (orientrack calibrate-gyro) '
                    'and run the filter on it (implies --run)')
    ev.add_argument('--out', default='out/evaluate', help='plot folder (default out/evaluate)')
    ev.set_defaults(func=cmd_evaluate)
    r = sub.add_parser('record', help='record the graph outputs (or --topics) to a bag',
                       description='Runs the recorder node until Ctrl-C.')
    r.add_argument('--topics', nargs='*', help='absolute topic names (default: the graph '
                   'outputs)')
    _bag_output_args(r)
    r.set_defaults(func=cmd_record)
    c = sub.add_parser('calibrate', help='fit an ESE 650 calibration against Vicon')
    c.add_argument('--data', default=os.path.join('..', 'shared', 'data', 'ese650'),
                   help='folder with imu/ and vicon/ (default ../shared/data/ese650)')
    c.add_argument('--imu', nargs='*', help='imuRawN.mat files to fit on (default: all)')
    c.add_argument('--model', choices=['scale', 'full'], default='scale',
                   help='scale: per-axis scales; full: scales and misalignment')
    c.add_argument('-o', '--output', default='calibration.json', help='output JSON')
    c.add_argument('--loo', action='store_true', help='report leave-one-out errors')
    c.set_defaults(func=cmd_calibrate)
    cg = sub.add_parser('calibrate-gyro', help='fit a gyro scale/misalignment correction of '
                        'SI recordings against ground truth',
                        description='Fits K (omega_corrected = K @ omega, 3x3 symmetric: '
                        'scale and non-orthogonality) against motion capture on recordings '
                        'already in SI units: BROAD .mat trials or bags with /imu/data_raw '
                        'and /ground_truth/orientation. Orientation increments over windows, '
                        'bias from each recording\'s rest at the start, clock offset '
                        'estimated. Use the JSON with `orientrack evaluate '
                        '--gyro-correction` or GyroCorrection.apply().')
    cg.add_argument('recordings', nargs='+', help='BROAD NN_*.mat files and/or bag folders')
    cg.add_argument('-o', '--output', default='gyro_correction.json', help='output JSON')
    cg.add_argument('--window', type=float, default=2.0, help='increment window, s (default 2)')
    cg.add_argument('--components', choices=['all', 'vertical'], default='all',
                    help='world-frame increment components fitted (default all)')
    cg.add_argument('--bias', choices=['rest', 'fit'], default='rest',
                    help='rest: each recording\'s rest mean at the start (default); fit: '
                    'fitted per recording')
    cg.add_argument('--rest-duration', type=float, default=1.0,
                    help='s of the stationary start whose gyro mean is the bias (default 1)')
    cg.add_argument('--select', action='store_true',
                    help='choose window and components by leave-one-recording-out among '
                    '1/2/5/10 s x all/vertical (overrides --window/--components)')
    cg.add_argument('--min-rotation', type=float, default=90.0,
                    help='refuse a fit whose least-excited direction has less rotation, deg '
                    '(default 90)')
    cg.add_argument('--loo', action='store_true',
                    help='report leave-one-out errors of the UKF, raw vs corrected')
    cg.add_argument('--smooth', action='store_true', help='--loo with the RTS smoother')
    cg.add_argument('--body-alignment', action='store_true',
                    help='--loo on bags: also remove a constant IMU-to-body rotation (always '
                    'on for BROAD .mat files)')
    cg.set_defaults(func=cmd_calibrate_gyro)
    e = sub.add_parser('import-ese650', help='ESE 650 imuRawN.mat (+ viconRotN, camN) -> bag',
                       description='Converts an ESE 650 recording into a rosbag2 bag with '
                       '/imu/data_raw (SI units through the calibration), /camera/image_raw + '
                       '/camera/camera_info when camN.mat exists, /ground_truth/orientation '
                       'from Vicon (clock offset estimated, applied and reported).')
    e.add_argument('imu', help='imuRawN.mat (viconRotN.mat and camN.mat found beside it)')
    e.add_argument('--calibration', default=None,
                   help="calibration JSON (orientrack calibrate), or 'datasheet'; default: "
                   'the calibration fitted on the public sets that ships with the package')
    e.add_argument('--hfov', type=float, default=60.0, help='camera horizontal FOV, deg')
    _image_format_arg(e)
    e.add_argument('--scene', help='equirectangular photo: render the camera frames from it '
                   'along the Vicon orientation (camera along body +x) instead of camN.mat')
    e.add_argument('--scene-rate', type=float, default=10.0,
                   help='frame rate of the rendered frames, Hz (default 10)')
    e.add_argument('--width', type=int, default=320, help='rendered frame width (default 320)')
    e.add_argument('--height', type=int, default=240,
                   help='rendered frame height (default 240)')
    e.add_argument('--noise', type=int, default=3,
                   help='sensor noise of rendered frames, +- grey levels (default 3)')
    e.add_argument('--seed', type=int, default=0, help='noise seed of rendered frames')
    _bag_output_args(e)
    e.set_defaults(func=cmd_import_ese650)
    b = sub.add_parser('import-broad', help='BROAD trial .mat -> bag',
                       description='Converts a BROAD benchmark trial into a rosbag2 bag with '
                       '/imu/data_raw, /imu/mag and /ground_truth/orientation.')
    b.add_argument('trial', help='BROAD data_mat/NN_*.mat')
    b.add_argument('--start-time', type=float, default=1000.0,
                   help='stamp of the first sample, s (BROAD time starts at 0)')
    _bag_output_args(b)
    b.set_defaults(func=cmd_import_broad)
    y = sub.add_parser('synth', help='generate the built-in synthetic data set as a bag',
                       description='A rotating camera with an IMU: stationary start, pan '
                       'sweeps with tilt and roll, one full turn; IMU with noise, bias, bias '
                       'random walk and scale error; camera frames rendered from a 360-degree '
                       'scene (procedural, or --scene); camera_info; ground truth.')
    y.add_argument('--duration', type=float, default=40.0, help='s (default 40)')
    y.add_argument('--imu-rate', type=float, default=200.0, help='Hz (default 200)')
    y.add_argument('--camera-rate', type=float, default=15.0, help='Hz (default 15)')
    y.add_argument('--width', type=int, default=320)
    y.add_argument('--height', type=int, default=240)
    y.add_argument('--hfov', type=float, default=60.0, help='deg (default 60)')
    y.add_argument('--scene', help='equirectangular image to render from (default: '
                   'procedural)')
    y.add_argument('--seed', type=int, default=0)
    _image_format_arg(y)
    _bag_output_args(y)
    y.set_defaults(func=cmd_synth)
    st = sub.add_parser('stitch', help="paint a bag's camera frames into a panorama offline",
                        description='Paints /camera/image_raw of BAG with the best orientation '
                        'available offline: the UKF over /imu/data_raw slerped at the frame '
                        'stamps (or --orientation ground-truth), each frame registered against '
                        'the canvas in all three angles (as mosaic_node). Prints coverage and, '
                        'when the bag has /ground_truth/orientation, the errors of the '
                        'painted orientations beside the UKF.')
    st.add_argument('bag')
    st.add_argument('-o', '--output', default='panorama.png',
                    help='panorama file (.png with alpha = coverage, or .jpg)')
    st.add_argument('--width', type=int, default=2048, help='canvas width (default 2048)')
    st.add_argument('--height', type=int, default=1024, help='canvas height (default 1024)')
    st.add_argument('--blend', default='seam',
                    help='overwrite, feather, two_band or seam (default seam)')
    st.add_argument('--registration', default='rotation',
                    help='rotation (default), heading or off')
    st.add_argument('--orientation', choices=['imu', 'ground-truth'], default='imu',
                    help='prior orientation: the UKF on /imu/data_raw (default) or '
                    '/ground_truth/orientation (then registration is off)')
    st.add_argument('--causal', action='store_true',
                    help='prior from the causal UKF (as ukf_node) instead of the offline '
                    'smoother')
    st.add_argument('--hfov', type=float, default=60.0,
                    help='horizontal FOV when the bag has no camera_info, deg')
    st.set_defaults(func=cmd_stitch)
    v = sub.add_parser('convert-bag', help='any bag (ROS 1 too) -> rosbag2 mcap or sqlite3')
    v.add_argument('input')
    _bag_output_args(v)
    v.set_defaults(func=cmd_convert_bag)
    return p


def main(argv=None):
    """Entry point of ``orientrack``; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except OrientrackError as e:
        print(f'orientrack {args.cmd}: error: {e}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
