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
