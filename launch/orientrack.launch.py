"""bag_replay -> ukf_node -> mosaic_node with the installed parameter files.

    ros2 launch orientrack_ros orientrack.launch.py bag:=/path/to/bag [rate:=1.0]
        [use_sim_time:=true] [loop:=false] [profile:=multihost_robot|multihost_station]

The consumers run on ``use_sim_time`` from the replay's ``/clock`` (set
``use_sim_time:=false`` for a live driver and leave ``bag`` empty: then no replay
starts). ``profile``: empty (default) runs the whole graph on this machine;
``multihost_robot`` runs ``ukf_node`` (and ``bag_replay`` if ``bag`` is given) with
``config/multihost/robot.yaml`` on top of the node's file, ``multihost_station`` runs
``mosaic_node`` with ``config/multihost/station.yaml`` (no ``/clock`` across the link).
Plain ``launch_ros`` ``Node`` actions only.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node

PACKAGE = 'orientrack_ros'


def generate_launch_description():
    """Three nodes, their config files, use_sim_time wired, bag and rate arguments."""
    config = os.path.join(get_package_share_directory(PACKAGE), 'config')
    multihost = os.path.join(config, 'multihost')
    bag = LaunchConfiguration('bag')
    rate = LaunchConfiguration('rate')
    loop = LaunchConfiguration('loop')
    sim = LaunchConfiguration('use_sim_time')
    profile = LaunchConfiguration('profile')

    def when(*profiles):
        return IfCondition(PythonExpression(["'", profile, "' in ", repr(profiles)]))
    replay_params = {'bag': bag, 'rate': rate, 'loop': loop,
                     'wait_for_subscribers': ['/imu/data_raw', '/camera/image_raw']}
    has_bag = ["'", bag, "' != ''"]
    return LaunchDescription([
        DeclareLaunchArgument('bag', default_value='',
                              description='bag to replay (empty: no replay, live input)'),
        DeclareLaunchArgument('rate', default_value='1.0', description='replay rate factor'),
        DeclareLaunchArgument('loop', default_value='false', description='replay in a loop'),
        DeclareLaunchArgument('use_sim_time', default_value='true',
                              description='consumers follow the replay /clock'),
        DeclareLaunchArgument('profile', default_value='',
                              description="'' (one machine), multihost_robot or "
                              'multihost_station (README "Across machines")'),
        Node(package=PACKAGE, executable='ukf_node', name='ukf_node', output='screen',
             condition=when(''),
             parameters=[os.path.join(config, 'ukf_node.yaml'), {'use_sim_time': sim}]),
        Node(package=PACKAGE, executable='ukf_node', name='ukf_node', output='screen',
             condition=when('multihost_robot'),
             parameters=[os.path.join(config, 'ukf_node.yaml'),
                         os.path.join(multihost, 'robot.yaml'), {'use_sim_time': sim}]),
        Node(package=PACKAGE, executable='mosaic_node', name='mosaic_node', output='screen',
             condition=when(''),
             parameters=[os.path.join(config, 'mosaic_node.yaml'), {'use_sim_time': sim}]),
        Node(package=PACKAGE, executable='mosaic_node', name='mosaic_node', output='screen',
             condition=when('multihost_station'),
             parameters=[os.path.join(config, 'mosaic_node.yaml'),
                         os.path.join(multihost, 'station.yaml')]),
        Node(package=PACKAGE, executable='bag_replay', name='bag_replay', output='screen',
             condition=IfCondition(PythonExpression([*has_bag, " and '", profile, "' == ''"])),
             parameters=[os.path.join(config, 'bag_replay.yaml'), replay_params]),
        Node(package=PACKAGE, executable='bag_replay', name='bag_replay', output='screen',
             condition=IfCondition(PythonExpression(
                 [*has_bag, " and '", profile, "' == 'multihost_robot'"])),
             parameters=[os.path.join(config, 'bag_replay.yaml'),
                         os.path.join(multihost, 'robot.yaml'), replay_params]),
    ])
