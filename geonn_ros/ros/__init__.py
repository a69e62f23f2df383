"""ROS 2 side of geonn_ros: process supervision and domain leases (``launcher``, no rclpy) and the run's
own view of its domain (``graph_watch``, rclpy; imported only where used)."""
from .launcher import ChildFailed, DomainBusy, DomainLease, ProcessGroup, install_sigterm_exit, ros_env

__all__ = ['ChildFailed', 'DomainBusy', 'DomainLease', 'ProcessGroup', 'install_sigterm_exit', 'ros_env']
