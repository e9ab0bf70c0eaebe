"""bag_replay -> ukf_node -> mosaic_node with the installed parameter files.

    ros2 launch orientrack_ros orientrack.launch.py bag:=/path/to/bag [rate:=1.0]
        [use_sim_time:=true] [loop:=false]

The consumers run on ``use_sim_time`` from the replay's ``/clock`` (set
``use_sim_time:=false`` for a live driver and leave ``bag`` empty: then no replay
starts). Plain ``launch_ros`` ``Node`` actions only.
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
    bag = LaunchConfiguration('bag')
    rate = LaunchConfiguration('rate')
    loop = LaunchConfiguration('loop')
    sim = LaunchConfiguration('use_sim_time')
    return LaunchDescription([
        DeclareLaunchArgument('bag', default_value='',
                              description='bag to replay (empty: no replay, live input)'),
        DeclareLaunchArgument('rate', default_value='1.0', description='replay rate factor'),
        DeclareLaunchArgument('loop', default_value='false', description='replay in a loop'),
        DeclareLaunchArgument('use_sim_time', default_value='true',
                              description='consumers follow the replay /clock'),
        Node(package=PACKAGE, executable='ukf_node', name='ukf_node', output='screen',
             parameters=[os.path.join(config, 'ukf_node.yaml'), {'use_sim_time': sim}]),
        Node(package=PACKAGE, executable='mosaic_node', name='mosaic_node', output='screen',
             parameters=[os.path.join(config, 'mosaic_node.yaml'), {'use_sim_time': sim}]),
        Node(package=PACKAGE, executable='bag_replay', name='bag_replay', output='screen',
             condition=IfCondition(PythonExpression(["'", bag, "' != ''"])),
             parameters=[os.path.join(config, 'bag_replay.yaml'),
                         {'bag': bag, 'rate': rate, 'loop': loop,
                          'wait_for_subscribers': ['/imu/data_raw', '/camera/image_raw']}]),
    ])
