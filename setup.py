"""ament_python package orientrack_ros."""

import glob
import importlib.util
import os
import shutil
import subprocess
import sys
import time

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py

PACKAGE = 'orientrack_ros'


class build_py_with_kernels(build_py):
    """build_py, then compile the numba kernels into the built package (_jit_cache/).

    A fresh install then starts its nodes without compiling (orientrack_ros/core/
    _jitcache.py). Without numba, or if compiling fails, the package is built without
    that cache (a warning; the kernels compile on first use as before).
    ORIENTRACK_JIT_CACHE=0 skips the step.
    """

    def run(self):
        super().run()
        if self.dry_run:
            return
        build_lib = os.path.abspath(self.build_lib)
        out = os.path.join(build_lib, PACKAGE, '_jit_cache')
        shutil.rmtree(out, ignore_errors=True)   # never ship a previous build's cache
        if os.environ.get('ORIENTRACK_JIT_CACHE', '1') == '0':
            print('orientrack_ros: ORIENTRACK_JIT_CACHE=0: no compiled kernel cache')
            return
        if importlib.util.find_spec('numba') is None:
            print('WARNING: orientrack_ros: numba is not importable at build time: the '
                  'package ships no compiled kernels (they compile on first use)',
                  file=sys.stderr)
            return
        env = dict(os.environ, ORIENTRACK_JIT_CACHE_BUILD=out, PYTHONDONTWRITEBYTECODE='1',
                   PYTHONPATH=os.pathsep.join(
                       [build_lib] + [p for p in [os.environ.get('PYTHONPATH')] if p]))
        env.pop('NUMBA_DISABLE_JIT', None)
        t0 = time.time()
        # cwd=build_lib: the source tree must not shadow the built package
        r = subprocess.run([sys.executable, '-m', PACKAGE + '.core.warmup'], env=env,
                           cwd=build_lib, capture_output=True, text=True)
        if r.returncode != 0:
            shutil.rmtree(out, ignore_errors=True)
            print('WARNING: orientrack_ros: compiling the kernels at build time failed; the '
                  'package ships no compiled kernels (they compile on first use):\n'
                  + (r.stdout + r.stderr)[-3000:], file=sys.stderr)
            return
        print(r.stdout.strip() + f' (build step {time.time() - t0:.1f} s)')


setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'benchmarks']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob.glob('config/*.yaml')),
        ('share/' + PACKAGE + '/config/multihost', glob.glob('config/multihost/*.yaml')
         + glob.glob('config/multihost/*.xml')),
        ('share/' + PACKAGE + '/launch', glob.glob('launch/*.launch.py')),
    ],
    package_data={PACKAGE: ['py.typed', 'data/*.json', 'data/*.xml']},
    cmdclass={'build_py': build_py_with_kernels},
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='orientrack_ros developers',
    maintainer_email='dev@orientrack.invalid',
    description='Quaternion UKF orientation tracking, bag replay and live panoramas for ROS 2',
    license='BSD-3-Clause',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'ukf_node = orientrack_ros.nodes.ukf_node:main',
            'bag_replay = orientrack_ros.nodes.bag_replay:main',
            'mosaic_node = orientrack_ros.nodes.mosaic_node:main',
            'recorder = orientrack_ros.nodes.recorder:main',
            'orientrack_graph = orientrack_ros.nodes.graph:main',
            'orientrack = orientrack_ros.cli:main',
        ],
    },
)
