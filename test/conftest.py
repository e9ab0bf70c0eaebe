"""Test set-up: the network rule and a ROS domain of this test run's own."""

import os
import sys

# Network rule: localhost discovery only, and a domain no other run uses.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
# Always a domain of the run's own, whatever the shell or the Makefile exports: a test
# must not hear (or disturb) a demo or another test run on the same machine.
os.environ['ROS_DOMAIN_ID'] = os.environ.get('ORIENTRACK_TEST_DOMAIN_ID',
                                             str(100 + os.getpid() % 100))
os.environ.setdefault('RCUTILS_COLORIZED_OUTPUT', '0')
os.environ.setdefault('PYTHONUNBUFFERED', '1')

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, 'test'))
DATA = os.environ.get('ORIENTRACK_DATA', os.path.join(os.path.dirname(ROOT), 'shared', 'data'))


import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _stop_leftover_nodes():
    """A test that fails half-way must not leave its nodes running into the next one."""
    yield
    import rosutil
    for proc in list(rosutil.RUNNING):
        proc.stop(timeout=5.0)


@pytest.fixture(scope='session')
def colcon_install(tmp_path_factory):
    """``colcon build`` of this checkout (once per test run): its install/orientrack_ros."""
    import subprocess
    from rosutil import VENV_BIN
    base = tmp_path_factory.mktemp('ws')
    colcon = os.path.join(VENV_BIN, 'colcon')
    r = subprocess.run([colcon, '--log-base', str(base / 'log'), 'build', '--base-paths', ROOT,
                        '--build-base', str(base / 'build'), '--install-base',
                        str(base / 'install')], cwd=base, capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    return base / 'install' / 'orientrack_ros'
