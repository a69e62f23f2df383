"""DDS environment for node processes started one by one (`geonn-ros agent`, `... recorder`)."""
from __future__ import annotations

import os


def node_environment() -> None:
    """DDS on this host unless the user chose a discovery range; the user's ROS_DOMAIN_ID (nodes
    started one by one must share it, so none is invented here)."""
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
