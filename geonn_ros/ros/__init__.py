"""ROS 2 side of geonn_ros: process supervision here; nodes import rclpy, this package does not."""
from .launcher import ChildFailed, ProcessGroup, install_sigterm_exit, pick_domain_id, ros_env

__all__ = ['ChildFailed', 'ProcessGroup', 'install_sigterm_exit', 'pick_domain_id', 'ros_env']
