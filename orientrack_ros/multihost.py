"""The graph split over two hosts (network namespaces) on a shaped link, and its figures.

Robot namespace: ``bag_replay`` (standing in for the IMU and camera drivers) and
``ukf_node``; station namespace: ``mosaic_node`` and a listener (:func:`probe_main`).
Discovery crosses only the veth link: every process runs with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and ``ROS_STATIC_PEERS=<the other host>``.
Parameters come from ``config/multihost/robot.yaml`` and ``station.yaml``.
:func:`run_split` runs one bag through one link condition (optionally with a cut);
:func:`summarize` turns the run into the figures the test asserts and the benchmark
prints. ``image_transport`` is the switch between raw and compressed camera frames.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from .core.errors import OrientrackError
from .demo import Proc, config_file, ros_env

ROBOT_NODES = ('ukf_node', 'bag_replay')
STATION_NODES = ('mosaic_node',)


def multihost_config(name):
    """Path of the installed (or source tree) ``config/multihost/<name>`` (.yaml default)."""
    name = name if '.' in name else f'{name}.yaml'
    c = config_file(os.path.join('multihost', name))
    if c is None:
        raise OrientrackError(f'config/multihost/{name} is not installed')
    return c


def paced_profile(path, mbit_s, period_ms=10):
    """Write ``fastdds_robot.xml`` with the camera paced to ``mbit_s``; return its path."""
    import re
    text = open(multihost_config('fastdds_robot.xml')).read()
    per = max(1500, int(mbit_s * 1e6 / 8 * period_ms / 1e3))
    text = re.sub(r'<max_bytes_per_period>\d+<', f'<max_bytes_per_period>{per}<', text)
    text = re.sub(r'<period_ms>\d+<', f'<period_ms>{period_ms}<', text)
    with open(path, 'w') as f:
        f.write(text)
    return path


def _rss_sampler(children, period, out, stop):
    import psutil
    ps = {}
    for c in children:
        try:
            ps[c.name] = psutil.Process(c.proc.pid)
        except psutil.Error:
            pass
    while not stop.wait(period):
        now = time.time()
        for name, p in ps.items():
            try:
                out.setdefault(name, []).append((now, p.memory_info().rss / 2 ** 20))
            except psutil.Error:
                pass


def run_split(bag, out, condition='good', cut_at=None, cut_seconds=5.0, single_host=False,
              image_transport='raw', domain_id=None, station_params=(), log=print,
              timeout=None, pacing=None):
    """Replay ``bag`` through the split graph over ``condition``; return the raw record.

    ``cut_at``: take the link down this many seconds after the replay starts, for
    ``cut_seconds``. ``single_host``: every node in one namespace (the reference run).
    ``image_transport``: 'raw' or 'compressed' (mosaic_node's parameter of that name;
    the bag must then hold CompressedImage frames). ``pacing``: Mbit/s; the robot's
    processes use ``config/multihost/fastdds_robot.xml`` with the camera writer's flow
    controller set to that rate (:func:`paced_profile`). Output files go to ``out``.
    """
    from .io.bags import BagSource
    from .netns import Link
    os.makedirs(out, exist_ok=True)
    logs = os.path.join(out, 'logs')
    os.makedirs(logs, exist_ok=True)
    with BagSource(bag) as b:
        span = b.duration
        counts = {t: info.count for t, info in b.topics.items()}
    timeout = timeout or span + 90.0
    pano = os.path.abspath(os.path.join(out, 'panorama.png'))
    if os.path.exists(pano):
        os.remove(pano)
    py = sys.executable
    bindir = os.path.dirname(py)
    robot_xml = paced_profile(os.path.join(out, 'fastdds_robot.xml'), pacing) if pacing \
        else None
    label = 'single_host' if single_host else condition + (
        f' + pacing {pacing:g} Mbit/s' if pacing else '')
    rec = {'condition': label, 'pacing': bool(pacing), 'bag': bag,
           'bag_span': span, 'bag_counts': counts, 'panorama': pano, 'cut': None,
           'image_transport': image_transport}
    children = []
    stop_rss = threading.Event()
    rss = {}
    with Link() as link:
        station_ns = link.robot if single_host else link.station
        if not single_host:
            link.shape(condition)

        def env(ns):
            e = ros_env(domain_id)
            if not single_host:
                e['ROS_STATIC_PEERS'] = link.peer_of(ns)
            if ns == link.robot and robot_xml:
                # Fast DDS XML for the robot's writers (the camera's flow controller)
                e['FASTRTPS_DEFAULT_PROFILES_FILE'] = robot_xml
                e['RMW_FASTRTPS_PUBLICATION_MODE'] = 'AUTO'
            return {k: e[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE',
                                      'PYTHONUNBUFFERED', 'RCUTILS_COLORIZED_OUTPUT',
                                      'ROS_STATIC_PEERS', 'FASTRTPS_DEFAULT_PROFILES_FILE',
                                      'RMW_FASTRTPS_PUBLICATION_MODE') if k in e}

        def start(name, ns, argv):
            c = Proc(name, log_dir=logs, argv=link.exec_argv(ns, argv, env(ns)))
            children.append(c)
            return c

        robot_yaml, station_yaml = multihost_config('robot'), multihost_config('station')
        try:
            probe_s = start('station_probe', station_ns, [
                py, '-m', 'orientrack_ros.multihost', 'probe', '--role', 'station',
                '--out', os.path.join(out, 'station_probe.json')])
            probe_r = start('robot_probe', link.robot, [
                py, '-m', 'orientrack_ros.multihost', 'probe', '--role', 'robot',
                '--out', os.path.join(out, 'robot_probe.json')])
            ukf = start('ukf_node', link.robot, [
                os.path.join(bindir, 'ukf_node'), '--ros-args', '--params-file', robot_yaml])
            mosaic = start('mosaic_node', station_ns, [
                os.path.join(bindir, 'mosaic_node'), '--ros-args', '--params-file',
                station_yaml, '-p', 'save_on_shutdown:=true', '-p', f'save_path:={pano}',
                '-p', 'diagnostics_period:=0.25',
                '-p', f'image_transport:={image_transport}',
                *[a for p in station_params for a in ('-p', p)]])
            for c in (ukf, mosaic, probe_s, probe_r):
                if not c.wait_for_output('subscribed' if c in (ukf, mosaic) else 'probe ready',
                                         120):
                    raise OrientrackError(f'{c.name} did not start: {c.output()[-2000:]}')
            replay = start('bag_replay', link.robot, [
                os.path.join(bindir, 'bag_replay'), '--ros-args', '--params-file', robot_yaml,
                '-p', f'bag:={os.path.abspath(bag)}'])
            sampler = threading.Thread(target=_rss_sampler, args=(
                [ukf, mosaic, replay], 0.5, rss, stop_rss), daemon=True)
            sampler.start()
            # the replay plays once its subscribers are matched and discovery settled
            # (wait_for_subscribers, wait_for_discovery): the cut is timed from then
            if not replay.wait_for_output(('discovery settled after', 'playing after waiting'),
                                          120):
                raise OrientrackError(f'bag_replay did not start playing: '
                                      f'{replay.output()[-2000:]}')
            t_play = time.time()
            rec['t_play'] = t_play
            log(f'{rec["condition"]}: replaying {span:.1f} s of {os.path.basename(bag)}'
                f'{"" if single_host else " over " + str(link.condition)}')
            if cut_at is not None and not single_host:
                time.sleep(max(0.0, t_play + cut_at - time.time()))
                c0 = link.counters()
                t_down = time.time()
                link.cut()
                time.sleep(cut_seconds)
                t_up = time.time()
                link.restore()
                rec['cut'] = {'t_down': t_down, 't_up': t_up, 'counters_at_down': c0}
                log(f'  link down {t_down - t_play:.1f} s after the start, up again '
                    f'{t_up - t_down:.1f} s later')
            try:
                replay.proc.wait(max(1.0, t_play + timeout - time.time()))
            except subprocess.TimeoutExpired:
                raise OrientrackError(f'replay did not finish in {timeout:.0f} s') from None
            rec['replay_exit'] = replay.proc.returncode
            time.sleep(3.0)    # the last frames, orientations and diagnostics
            rec['alive_at_end'] = {c.name: c.proc.poll() is None for c in children
                                   if c.name != 'bag_replay'}
            rec['pids'] = {c.name: c.proc.pid for c in children}
            rec['counters'] = link.counters()
        finally:
            stop_rss.set()
            codes = {}
            for c in reversed(children):
                codes[c.name] = c.stop()
            rec['exit_codes'] = codes
            rec['logs'] = logs
    rec['rss'] = rss
    for role in ('station', 'robot'):
        p = os.path.join(out, f'{role}_probe.json')
        rec[f'{role}_probe'] = json.load(open(p)) if os.path.isfile(p) else {}
    with open(os.path.join(out, 'run.json'), 'w') as f:
        json.dump(rec, f)
    return rec


# -- figures ---------------------------------------------------------------------------

def _num(v, default=0.0):
    try:
        return float(v)
    except (TypeError, ValueError):
        return default


def _diag_series(rec, part):
    """[(receipt wall time, {key: value})] of the station's /diagnostics named ``part``."""
    return [(t, v) for t, name, v in rec['station_probe'].get('diagnostics', []) if part in name]


def _last_at(series, t):
    """Return the newest values received at or before wall time t (or {})."""
    out = {}
    for tt, v in series:
        if tt > t:
            break
        out = v
    return out


def load_panorama(path):
    """(rgb (H, W, 3) uint8, covered (H, W) bool) of a saved panorama PNG, or (None, None)."""
    import cv2
    if not os.path.isfile(path):
        return None, None
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    return img[:, :, 2::-1].copy(), img[:, :, 3] > 0


def psnr(a, b, mask):
    """PSNR (dB) of two uint8 images over ``mask`` (inf if identical, nan if empty)."""
    if not np.any(mask):
        return float('nan')
    d = a[mask].astype(float) - b[mask].astype(float)
    mse = float(np.mean(d * d))
    return float('inf') if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def summarize(rec, reference=None):
    """Compute the figures of one run (dict); ``reference``: the one-host run for PSNR."""
    sp, rp = rec['station_probe'], rec['robot_probe']
    st = np.asarray(sp.get('orientation_stamps', []), float)
    sr = np.asarray(sp.get('orientation_receipts', []), float)
    sent = np.asarray(rp.get('orientation_stamps', []), float)
    offset = rp.get('clock_offset')       # wall time - bag time at the replay
    s = {'condition': rec['condition'], 'image_transport': rec['image_transport']}
    s['orient_sent'] = int(sent.size)
    s['orient_received'] = int(st.size)
    received = set(np.round(st, 6))
    s['orient_lost'] = int(sum(1 for t in np.round(sent, 6) if t not in received))
    span = (st[-1] - st[0]) if st.size > 1 else float('nan')
    s['orient_rate_hz'] = float((st.size - 1) / span) if st.size > 1 else 0.0
    if offset is not None and st.size:
        lat = (sr - (st + offset)) * 1e3
        s['latency_ms_p50'] = float(np.percentile(lat, 50))
        s['latency_ms_p99'] = float(np.percentile(lat, 99))
        s['latency_ms_max'] = float(np.max(lat))
    mos = _diag_series(rec, 'panorama')
    ukf = _diag_series(rec, 'orientation filter')
    m = mos[-1][1] if mos else {}
    u = ukf[-1][1] if ukf else {}
    s['missing_orientations'] = int(_num(m.get('missing_orientations')))
    s['mosaic_orientations_received'] = int(_num(m.get('orientations_received')))
    # samples the 200 Hz stream held between the first and last one the station got:
    # each was received by mosaic_node or must be counted missing by it (lost on the
    # link, never published, or overflowed out of its own queue under load)
    if sent.size > 1 and st.size > 1:
        period = float(np.median(np.diff(sent)))
        s['orient_stream_samples'] = int(round((st[-1] - st[0]) / period)) + 1
    counts = rec.get('bag_counts', {})
    cam = next((t for t in counts if t.startswith('/camera/image')), None)
    s['frames_sent'] = int(counts.get(cam, 0)) if cam else 0
    s['frames_received'] = int(_num(m.get('frames_received')))
    s['frames_painted'] = int(_num(m.get('frames_painted')))
    s['missing_input_frames'] = int(_num(m.get('missing_input_frames')))
    s['drops'] = {k[6:]: int(_num(v)) for k, v in m.items() if k.startswith('drops.')}
    s['mosaic_resets'] = int(_num(m.get('resets')))
    s['ukf_resets'] = int(_num(u.get('resets')))
    s['ukf_published'] = int(_num(u.get('published')))
    img, cov = load_panorama(rec['panorama'])
    s['coverage'] = float(cov.mean()) if cov is not None else 0.0
    if reference is not None and img is not None:
        rimg, rcov = load_panorama(reference['panorama'])
        if rimg is not None:
            both = cov & rcov
            s['psnr_vs_single_host_db'] = psnr(img, rimg, both)
            s['coverage_vs_single_host'] = float(cov.sum() / max(1, rcov.sum()))
    c = rec.get('counters', {})
    s['link_mbytes_robot_to_station'] = c.get('robot', {}).get('tx_bytes', 0) / 1e6
    s['qdisc_drops'] = c.get('robot', {}).get('qdisc_drops', 0) + c.get(
        'station', {}).get('qdisc_drops', 0)
    s['exit_codes'] = rec.get('exit_codes', {})
    s['alive_at_end'] = rec.get('alive_at_end', {})
    rss = rec.get('rss', {})
    s['rss_mb'] = {n: (v[0][1], v[-1][1]) for n, v in rss.items() if v}
    cut = rec.get('cut')
    if cut:
        s.update(_cut_figures(rec, cut, st, sr, sent, mos, rss,
                              s.get('latency_ms_p99', 0.0) / 1e3))
    return s


def _cut_figures(rec, cut, st, sr, sent, mos, rss, in_flight_s=0.0):
    """Return what the cut took.

    ``in_flight_s`` (the link's p99 latency) widens the window back from the moment the
    link went down: samples sent that long before it were still in the link's queue, and
    a link that goes down drops its queue.
    """
    t_down, t_up = cut['t_down'], cut['t_up']
    f = {'cut_s': t_up - t_down}
    after = sr > t_up
    f['orient_back_after_s'] = float(sr[after][0] - t_up) if np.any(after) else float('nan')
    # orientations whose samples were taken while the link was down (bag time -> wall)
    off = rec['robot_probe'].get('clock_offset')
    if off is not None:
        during = (sent + off >= t_down) & (sent + off < t_up)
        got = set(np.round(st, 6))
        f['orient_sent_during_cut'] = int(np.count_nonzero(during))
        f['orient_lost_during_cut'] = int(sum(1 for t in np.round(sent[during], 6)
                                              if t not in got))
        reach = (sent + off >= t_down - max(0.0, in_flight_s)) & (sent + off < t_up)
        f['orient_in_flight_s'] = float(max(0.0, in_flight_s))
        f['orient_lost_to_cut'] = int(sum(1 for t in np.round(sent[reach], 6)
                                          if t not in got))
    before = _last_at(mos, t_down)
    at_up = _last_at(mos, t_up)
    f0 = _num(at_up.get('frames_received'))
    p0 = _num(at_up.get('frames_painted'))
    back = next((t for t, v in mos if t > t_up and _num(v.get('frames_received')) > f0), None)
    paint = next((t for t, v in mos if t > t_up and _num(v.get('frames_painted')) > p0), None)
    f['frames_back_after_s'] = (back - t_up) if back else float('nan')
    f['painting_back_after_s'] = (paint - t_up) if paint else float('nan')
    later = _last_at(mos, t_up + 15.0)
    f['missing_orientations_cut'] = int(_num(later.get('missing_orientations')) - _num(
        before.get('missing_orientations')))
    f['missing_frames_cut'] = int(_num(later.get('missing_input_frames')) - _num(
        before.get('missing_input_frames')))
    f['frames_received_during_cut'] = int(f0 - _num(before.get('frames_received')))
    grow = {}
    for n, v in rss.items():
        a = [m for t, m in v if t_down <= t <= t_up]
        if a:
            grow[n] = a[-1] - a[0]
    f['rss_growth_during_cut_mb'] = grow
    return f


def table(rows):
    """Markdown table of :func:`summarize` results, one row per condition."""
    def g(s, k, fmt='{:.0f}'):
        v = s.get(k)
        if v is None or (isinstance(v, float) and not np.isfinite(v)):
            return '-'
        return fmt.format(v)
    lines = ['| condition | orientation recv / sent (lost; mosaic counted) | rate Hz | '
             'latency p50 / p99 ms | frames sent / recv / painted (missing) | drops by '
             'reason | coverage | PSNR vs 1 host | link MB (qdisc drops) |',
             '|---|---|---|---|---|---|---|---|---|']
    for s in rows:
        drops = ', '.join(f'{k} {v}' for k, v in sorted(s['drops'].items())) or 'none'
        lines.append(
            f'| {s["condition"]} | {s["orient_received"]} / {s["orient_sent"]} '
            f'({s["orient_lost"]}; {s["missing_orientations"]}) | '
            f'{g(s, "orient_rate_hz", "{:.1f}")} | {g(s, "latency_ms_p50", "{:.1f}")} / '
            f'{g(s, "latency_ms_p99", "{:.1f}")} | '
            f'{s["frames_sent"]} / {s["frames_received"]} / {s["frames_painted"]} '
            f'({s["missing_input_frames"]}) | {drops} | {100 * s["coverage"]:.1f} % | '
            f'{g(s, "psnr_vs_single_host_db", "{:.1f} dB")} | '
            f'{s["link_mbytes_robot_to_station"]:.0f} ({s["qdisc_drops"]}) |')
    return '\n'.join(lines)


def cut_table(rows):
    """Markdown table of the cut figures of the runs that had one."""
    lines = ['| condition | cut s | orientation back after s | frames back / painting back '
             'after s | orientations lost in the cut (mosaic counted) | lost incl. in flight '
             'at the cut (in-flight window s) | frames missing '
             '(counted) | resets mosaic / ukf | RSS growth while down MB | exit codes |',
             '|---|---|---|---|---|---|---|---|---|---|']
    for s in rows:
        if 'cut_s' not in s:
            continue
        rss = ', '.join(f'{n} {v:+.1f}' for n, v in s['rss_growth_during_cut_mb'].items())
        lines.append(
            f'| {s["condition"]} | {s["cut_s"]:.1f} | {s["orient_back_after_s"]:.2f} | '
            f'{s["frames_back_after_s"]:.2f} / {s["painting_back_after_s"]:.2f} | '
            f'{s.get("orient_lost_during_cut", "-")} of {s.get("orient_sent_during_cut", "-")}'
            f' ({s["missing_orientations_cut"]}) | {s.get("orient_lost_to_cut", "-")} '
            f'({s.get("orient_in_flight_s", 0.0):.2f}) | {s["missing_frames_cut"]} | '
            f'{s["mosaic_resets"]} / {s["ukf_resets"]} | {rss} | '
            f'{sorted(set(s["exit_codes"].values()))} |')
    return '\n'.join(lines)


# -- the listener run in a namespace ---------------------------------------------------

def probe_main(argv=None):
    """Listen as the station (orientation receipts, /diagnostics) or robot (/clock, sent).

    Runs until SIGINT/SIGTERM, then writes its record as JSON to ``--out``.
    """
    import argparse
    ap = argparse.ArgumentParser(prog='orientrack_ros.multihost probe')
    ap.add_argument('--role', choices=('station', 'robot'), required=True)
    ap.add_argument('--out', required=True)
    a = ap.parse_args(argv)
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import QuaternionStamped
    from rosgraph_msgs.msg import Clock

    from .nodes import qos
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    rclpy.init(args=[], signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node(f'{a.role}_probe')
    rec = {'orientation_stamps': [], 'orientation_receipts': [], 'diagnostics': []}
    offsets = []

    def on_orientation(msg):
        rec['orientation_receipts'].append(time.time())
        rec['orientation_stamps'].append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)

    def on_diag(msg):
        now = time.time()
        for s in msg.status:
            rec['diagnostics'].append((now, s.name, {kv.key: kv.value for kv in s.values}))

    def on_clock(msg):
        offsets.append((msg.clock.sec + msg.clock.nanosec * 1e-9, time.time()))

    if a.role == 'station':
        # as mosaic_node reads it across the link: best effort (a lost sample is not resent)
        node.create_subscription(QuaternionStamped, 'orientation', on_orientation,
                                 qos.sensor_input('best_effort', 200))
        node.create_subscription(DiagnosticArray, '/diagnostics', on_diag,
                                 qos.sensor_input('reliable', 100))
    else:
        node.create_subscription(QuaternionStamped, 'orientation', on_orientation,
                                 qos.sensor_input('reliable', 1000))
        node.create_subscription(Clock, '/clock', on_clock, qos.CLOCK)
    print('probe ready', flush=True)
    try:
        while not stop.is_set():
            rclpy.spin_once(node, timeout_sec=0.1)
    finally:
        # wall - bag time while the replay plays: the smallest is the sample least
        # delayed on the way (loopback). Only after the last backward step: bag_replay's
        # /clock runs on while it waits for subscribers, then steps back to the start
        c = np.asarray(offsets, float).reshape(-1, 2)
        back = np.flatnonzero(np.diff(c[:, 0]) < 0) if c.shape[0] > 1 else []
        play = c[back[-1] + 1:] if len(back) else c
        if play.size:
            rec['clock_offset'] = float(np.min(play[:, 1] - play[:, 0]))
        with open(a.out + '.partial', 'w') as f:
            json.dump(rec, f)
        os.replace(a.out + '.partial', a.out)
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    if len(sys.argv) > 1 and sys.argv[1] == 'probe':
        probe_main(sys.argv[2:])
    else:
        raise SystemExit('usage: python -m orientrack_ros.multihost probe --role R --out F')
