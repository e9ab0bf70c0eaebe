"""Start-up of ukf_node and mosaic_node: process start to first output, three caches.

(a) shipped cache (compiled at build time), empty NUMBA_CACHE_DIR: a fresh install;
(b) no shipped cache, empty NUMBA_CACHE_DIR: every kernel compiles (before this change);
(c) warm cache: NUMBA_CACHE_DIR of a previous start.

    .venv/bin/python benchmarks/startup.py [--colcon ws/install/orientrack_ros] [--runs N]

Uses the installed console scripts (.venv/bin, or colcon's lib/orientrack_ros); for (b)
a copy of the installed package without ``_jit_cache`` comes first on PYTHONPATH.
First output: ukf_node's first ``imu/data`` (it needs 1 s of samples to initialise),
mosaic_node's first ``panorama`` with painted pixels. Runs one node at a time.
"""

import argparse
import os
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, 'test'))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'   # network rule
os.environ.setdefault('ROS_DOMAIN_ID', '57')
os.environ['PYTHONUNBUFFERED'] = '1'

import startup_probe  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--colcon', help='a colcon install/orientrack_ros folder to measure')
    ap.add_argument('--runs', type=int, default=1)
    ap.add_argument('--nodes', default='ukf_node,mosaic_node')
    a = ap.parse_args()
    base_env = {k: v for k, v in os.environ.items() if not k.startswith('NUMBA_')}
    if a.colcon:
        inst = os.path.abspath(a.colcon)
        site = next(os.path.join(inst, 'lib', d, 'site-packages')
                    for d in os.listdir(os.path.join(inst, 'lib')) if d.startswith('python3'))
        base_env['PYTHONPATH'] = site
        base_env['AMENT_PREFIX_PATH'] = inst
        exe_dir = os.path.join(inst, 'lib', 'orientrack_ros')
        where = f'colcon install {inst}'
    else:
        r = subprocess.run([sys.executable, '-c', 'import sysconfig; '
                            'print(sysconfig.get_paths()["purelib"])'],
                           capture_output=True, text=True, cwd='/')
        site = r.stdout.strip()
        exe_dir = os.path.dirname(sys.executable)
        where = f'pip install {site}'
    tmp = tempfile.mkdtemp(prefix='startup_')
    bare = os.path.join(tmp, 'bare')
    shutil.copytree(os.path.join(site, 'orientrack_ros'), os.path.join(bare, 'orientrack_ros'),
                    ignore=shutil.ignore_patterns('__pycache__', '_jit_cache'))
    print(f'{where}; {os.cpu_count()} cores (shared: figures are under load when others '
          f'run)')
    for name in a.nodes.split(','):
        exe = os.path.join(exe_dir, name)
        for run in range(a.runs):
            warm = os.path.join(tmp, f'{name}-{run}-shipped')
            cold = os.path.join(tmp, f'{name}-{run}-cold')
            cases = [
                ('(a) shipped cache, empty NUMBA_CACHE_DIR', dict(base_env, NUMBA_CACHE_DIR=warm)),
                ('(b) no shipped cache, empty NUMBA_CACHE_DIR (cold compile)', dict(
                    base_env, NUMBA_CACHE_DIR=cold, PYTHONPATH=os.pathsep.join(
                        p for p in (bare, base_env.get('PYTHONPATH')) if p))),
                ('(c) warm cache (NUMBA_CACHE_DIR of (a))', dict(base_env, NUMBA_CACHE_DIR=warm)),
            ]
            for label, env in cases:
                r = startup_probe.PROBES[name](exe, env, timeout=300.0)
                print(f'  {label:62s} {r}', flush=True)
                if r.first is None:
                    print(r.log[-2000:])
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == '__main__':
    main()
