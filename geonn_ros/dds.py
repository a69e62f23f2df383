"""The environment and argv of node processes started one by one (`geonn-ros agent`, `... recorder`,
`ros2 run geonn_ros agent`)."""
from __future__ import annotations

import os

from .errors import UsageError


def node_environment() -> None:
    """DDS on this host unless the user chose a discovery range; the user's ROS_DOMAIN_ID (nodes
    started one by one must share it, so none is invented here)."""
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')


def node_arguments(name: str, args: list) -> list:
    """The node's argv for rclpy, ``[f'geonn-ros-{name}', *args]``. Everything in ``args`` must be a
    ROS argument (``--ros-args ...``): rclpy would silently ignore anything else, so it is refused
    here with a :class:`UsageError` naming it, as is a malformed ROS argument."""
    from rclpy.utilities import remove_ros_args
    argv = [f'geonn-ros-{name}', *args]
    try:
        rest = remove_ros_args(argv)[1:]
    except RuntimeError as exc:                           # rclpy's UnknownROSArgsError: ['-x']
        bad = str(exc).strip("[]'\"").replace("', '", ' ')
        raise UsageError(f'geonn-ros {name}: error: unknown ROS arguments after --ros-args: {bad}') from None
    if rest:
        raise UsageError(f'geonn-ros {name}: error: unrecognized arguments: {" ".join(rest)} (node options are '
                         f'ROS arguments: geonn-ros {name} --ros-args -p name:=value)')
    return argv
