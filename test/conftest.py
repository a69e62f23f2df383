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

import pytest  # noqa: E402  (after the environment above, which must be set before anything imports rclpy)

# Markers (registered in pytest.ini): `make test-unit` runs -m "not graph and not slow".
#: modules whose tests start node processes, child processes of the launcher, or an rclpy context
GRAPH_MODULES = frozenset({'test_graph', 'test_graph_faults', 'test_recorder', 'test_replay_verify_report',
                           'test_colcon', 'test_launcher', 'test_run_reliability', 'test_graph_realism',
                           'test_viz_recording'})
# Every other module is unit: e.g. test_lockstep (the nodes' decisions, no rclpy), test_bag (rclpy
# serialization only, no context), test_one_source, test_layering.
#: modules of paper-length closed-loop runs (minutes on 2 cores)
SLOW_MODULES = frozenset({'test_acceptance', 'test_kernels'})


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.path.stem
        if module in GRAPH_MODULES:
            item.add_marker(pytest.mark.graph)
        if module in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)
        if item.get_closest_marker('graph') is None:
            item.add_marker(pytest.mark.unit)


@pytest.fixture
def probe():
    """A graph probe node (graph_support.Probe) of this process, closed after the test."""
    from graph_support import Probe
    with Probe() as p:
        yield p
