"""The graph split over two hosts (network namespaces) on a shaped link: a table per condition.

Robot namespace: bag_replay + ukf_node; station namespace: mosaic_node + a listener;
discovery only across the veth (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST,
ROS_STATIC_PEERS=<the other host>). The same synthetic bag (IMU 200 Hz, camera at
``--fps`` and ``--width`` x ``--height``) runs once on one host (the reference for PSNR),
then over each link condition: ``good`` (tbf 50 Mbit/s) with a 5 s cut, ``bad`` (tbf
10 Mbit/s, burst 32 kbit, 50 ms queue), each also with the camera writer paced
(``+pacing``: ``config/multihost/fastdds_robot.xml`` at ``--pacing`` Mbit/s), and
``lossy_netem`` where the kernel has netem.
Needs root. Measured on a shared 2-core machine: say so with the figures.

Run: ``.venv/bin/python benchmarks/multihost.py [--width 640 --height 480 --fps 15]
[--image-transport compressed]`` (compressed needs ``orientrack synth --image-format``
and mosaic_node's ``image_transport`` parameter).
"""

import argparse
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', '26')


def main():
    """Run every condition and print the tables."""
    from orientrack_ros import multihost as M
    from orientrack_ros import netns
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=30.0, help='s of synthetic data')
    ap.add_argument('--width', type=int, default=640)
    ap.add_argument('--height', type=int, default=480)
    ap.add_argument('--fps', type=float, default=15.0)
    ap.add_argument('--image-transport', choices=('raw', 'compressed'), default='raw')
    ap.add_argument('--conditions', default='good,good+pacing,bad,bad+pacing,lossy_netem')
    ap.add_argument('--pacing', default='good=30,bad=6,lossy_netem=6',
                    help='camera flow controller per condition, Mbit/s')
    ap.add_argument('--cut-at', type=float, default=10.0, help='cut the good link at, s')
    ap.add_argument('--out', default=os.path.join(tempfile.gettempdir(), 'orientrack_multihost'))
    a = ap.parse_args()
    why = netns.unavailable()
    if why:
        raise SystemExit(f'cannot run: {why}')
    ok, skipped = netns.available_conditions()
    bag = os.path.join(a.out, 'bag')
    synth = [os.path.join(os.path.dirname(sys.executable), 'orientrack'), 'synth', '-o', bag,
             '--duration', str(a.duration), '--imu-rate', '200', '--camera-rate', str(a.fps),
             '--width', str(a.width), '--height', str(a.height), '--overwrite']
    if a.image_transport == 'compressed':
        synth += ['--image-format', 'jpeg']
    os.makedirs(a.out, exist_ok=True)
    subprocess.run(synth, check=True, stdout=subprocess.DEVNULL)
    domain = int(os.environ['ROS_DOMAIN_ID'])
    ref = M.run_split(bag, os.path.join(a.out, 'single_host'), single_host=True,
                      image_transport=a.image_transport, domain_id=domain)
    rows = [M.summarize(ref)]
    ran, not_run = ['single_host'], dict(skipped)
    for c in a.conditions.split(','):
        base = c.replace('+pacing', '')
        rates = dict(kv.split('=') for kv in a.pacing.split(','))
        pacing = float(rates[base]) if c.endswith('+pacing') else None
        if base not in ok:
            not_run.setdefault(c, skipped.get(base, 'unknown condition'))
            continue
        rec = M.run_split(bag, os.path.join(a.out, c.replace('+', '_')), condition=base,
                          cut_at=a.cut_at if base == 'good' else None, pacing=pacing,
                          image_transport=a.image_transport, domain_id=domain)
        rows.append(M.summarize(rec, ref))
        ran.append(c)
    raw_mbit = a.width * a.height * 3 * 8 * a.fps / 1e6
    print(f'\n{a.duration:g} s synthetic bag: IMU 200 Hz, camera {a.width}x{a.height} '
          f'{a.image_transport} at {a.fps:g} frames/s'
          f'{f" (~{raw_mbit:.0f} Mbit/s of rgb8)" if a.image_transport == "raw" else ""}; '
          f'{os.cpu_count()} cores shared with other work\n')
    print('conditions run: ' + ', '.join(ran))
    for c, why in not_run.items():
        print(f'not run: {c}: {why}')
    print()
    for name, spec in netns.CONDITIONS.items():
        if spec:
            print(f'- {name}: tc qdisc add dev <veth> root {spec} (both ends)')
    print()
    print(M.table(rows))
    print()
    print(M.cut_table(rows))
    print()
    for s in rows:
        rss = ', '.join(f'{n} {a0:.0f} -> {a1:.0f} MB' for n, (a0, a1) in s['rss_mb'].items())
        print(f'{s["condition"]}: RSS {rss}; latency max {s.get("latency_ms_max", 0):.0f} ms;'
              f' exit codes {s["exit_codes"]}')
    left = [n for n in subprocess.run(['ip', 'netns', 'list'], capture_output=True,
                                      text=True).stdout.split() if n.startswith(netns.PREFIX)]
    print(f'\nnetwork namespaces left: {left or "none"}')


if __name__ == '__main__':
    sys.path.insert(0, ROOT)
    main()
