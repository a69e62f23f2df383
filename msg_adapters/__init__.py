"""The only place ROS messages meet numpy."""
