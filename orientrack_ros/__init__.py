"""orientrack_ros: quaternion UKF orientation tracking and live panoramas for ROS 2."""
__version__ = "0.1.0"
