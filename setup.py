"""ament_python package orientrack_ros."""

import glob

from setuptools import find_packages, setup

PACKAGE = 'orientrack_ros'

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
    package_data={PACKAGE: ['py.typed', 'data/*.json']},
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
