"""ament_python package geonn_ros (also pip-installable; ROS 2 wheels in the [ros] extra)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'geonn_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['geonn_ros', 'geonn_ros.*', 'msg_adapters', 'msg_adapters.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml') + ['config/foxglove_layout.json']),
        ('share/' + PACKAGE + '/config/stress', glob('config/stress/*.yaml')),   # `extends: ../paper.yaml`
    ],
    package_data={PACKAGE: ['data/*.yaml', 'data/*.xml',                 # fastdds_writers.xml: ros_env's profile
                           'data/share/tf2_msgs/msg/*']},              # TFMessage: no tf2_msgs wheel
    python_requires='>=3.10',
    install_requires=[
        'numpy>=1.24',
        'scipy>=1.10',
        'pyyaml>=6',
        'mcap>=1.1',
        'mcap-ros2-support>=0.5',
        'numba>=0.59',           # the compiled kernels; GEONN_ROS_BACKEND=numpy selects the numpy reference
    ],
    extras_require={
        # ROS 2 Jazzy from PyPI wheels; leave out on a machine with a system ROS install.
        'ros': [
            'ros-jazzy-rclpy[fastrtps]',
            'ros-jazzy-geometry-msgs',
            'ros-jazzy-rosgraph-msgs',
            'ros-jazzy-diagnostic-msgs',
            'ros-jazzy-std-msgs',
            'ros-jazzy-visualization-msgs',   # the viz node's MarkerArray
            'ros-jazzy-domain-coordinator',   # free ROS_DOMAIN_IDs, as the ROS 2 test tools take them
        ],
        'plot': ['matplotlib>=3.7'],
        # `geonn-ros run --live`: the graph on a Foxglove WebSocket server (ws://localhost:8765)
        'live': ['foxglove-sdk>=0.30,<0.31'],
        # numba is a regular dependency now; the extra stays as an empty alias for old install lines
        'fast': [],
        'test': [
            'pytest>=7',
            'pytest-rerunfailures>=14',       # one more try for a graph test (test/conftest.py GRAPH_RERUNS)
            'pytest-xdist>=3',                # the tests that start no graph on two workers (Makefile: test)
            'hypothesis>=6',
            'ruff>=0.5',
            'rosbags>=0.10',
            'colcon-common-extensions',
            'matplotlib>=3.7',
            'websocket-client>=1.6',          # test_live: a Foxglove WebSocket client
        ],
    },
    zip_safe=True,
    maintainer='geonn_ros developers',
    maintainer_email='dev@geonn-ros.invalid',
    description='Geometric fault-tolerant NN formation control on SE(3) for ROS 2 Jazzy.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'geonn-ros = geonn_ros.entry:main',
            'leader = geonn_ros.nodes.leader:main',
            'agent = geonn_ros.nodes.agent:main',
            'plant = geonn_ros.nodes.plant:main',
            'recorder = geonn_ros.nodes.recorder:main',
            'viz = geonn_ros.nodes.viz:main',
            'live = geonn_ros.nodes.live:main',
            'agents = geonn_ros.nodes.container:main',   # several agents in one process (run --hosting container)
        ],
    },
)
