import os

from geonn_ros.ros.launcher import LEASE_ENV, DomainLease

# DDS stays on this host for every test and every child process (network rule).
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
# The caller's ROS_DOMAIN_ID if set; else a free domain leased for the whole session the way the
# ROS 2 test tools do it (domain_coordinator), handed to every child with the lease marker.
if not os.environ.get('ROS_DOMAIN_ID', '').strip():
    _SESSION_DOMAIN = DomainLease()
    os.environ.update(_SESSION_DOMAIN.env)
elif os.environ.get(LEASE_ENV, '').strip() != os.environ['ROS_DOMAIN_ID'].strip():
    os.environ.pop(LEASE_ENV, None)          # a marker for another domain is not ours
