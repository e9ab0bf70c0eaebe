"""numpy-only core of orientrack_ros: no rclpy import anywhere below this package.

The public batch entry point is :func:`estimate_orientation`.
"""

from .errors import OrientrackError
from .ukf import OrientationUKF, UKFParams, estimate_orientation, initial_state

__all__ = ['OrientrackError', 'OrientationUKF', 'UKFParams', 'estimate_orientation',
           'initial_state']
