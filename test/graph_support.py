"""Helpers shared by the graph tests (test_graph, test_graph_faults, test_colcon): a probe node,
the paper graph started as `geonn-ros run` starts it, deadlines. Not a test module: imported by
them, never one test module from another.

Every node runs as its own process through :class:`geonn_ros.ros.launcher.ProcessGroup` (DDS on
this host: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the session's ROS_DOMAIN_ID, see
conftest.py); every ``with`` block stops whatever it started, also when an assertion fails.
The probe is an rclpy node of the pytest process in its own context.
"""
from __future__ import annotations

import time
from pathlib import Path

import rclpy
import yaml

import msg_adapters as ma
from geonn_ros.ros.graph_watch import private_node
from geonn_ros.ros.launcher import ProcessGroup
from geonn_ros.run import node_argv

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'paper.yaml'
IDS = (1, 2, 3)
METRICS = ('pos_err_max_settled', 'pos_err_rms_settled', 'rot_err_max_settled', 'vel_err_rms_settled', 'u_max')
UP_TIMEOUT = 40.0                       # [s] wall: nodes imported and discovered (2 vCPUs, loaded CI)


class Probe:
    """A test-side rclpy node in its own context: publish, collect, query the graph, spin with deadlines."""

    def __init__(self, name: str = 'graph_probe'):
        self.context, self.node, self.executor = private_node(name)

    def __enter__(self) -> Probe:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def collect(self, msg_type, topic: str, qos=None) -> list:
        """Subscribe; returns the list every received message is appended to (with its arrival time)."""
        got: list = []
        self.node.create_subscription(msg_type, topic, lambda m: got.append((time.monotonic(), m)),
                                      qos or _lockstep_qos())
        return got

    def publisher(self, msg_type, topic: str):
        return self.node.create_publisher(msg_type, topic, _lockstep_qos())

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))

    def spin_until(self, predicate, timeout: float, what: str = 'condition'):
        """Spin until ``predicate()`` is truthy (returns its value); AssertionError after ``timeout`` [s]."""
        end = time.monotonic() + timeout
        while True:
            value = predicate()
            if value:
                return value
            if time.monotonic() > end:
                raise AssertionError(f'{what}: not within {timeout} s')
            self.executor.spin_once(timeout_sec=0.05)

    def topics_of(self, node_name: str, namespace: str = '/'):
        """(subscribed topics, published topics) of a node; None while it is not discovered."""
        try:
            subs = self.node.get_subscriber_names_and_types_by_node(node_name, namespace)
            pubs = self.node.get_publisher_names_and_types_by_node(node_name, namespace)
        except Exception:                                  # noqa: BLE001 - NodeNameNonExistentError
            return None
        return {t for t, _ in subs}, {t for t, _ in pubs}


def _lockstep_qos():
    from geonn_ros.nodes.common import LOCKSTEP_QOS
    return LOCKSTEP_QOS


def latest_qos():
    """Reliable, keep last 1: a probe that wants the plant's newest /clock, not a backlog (a FIFO
    probe lags a loaded plant by hundreds of steps)."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)


def expected_subscriptions(i: int) -> set[str]:
    """docs/DESIGN.md 7.6: agent <i> subscribes to its own state and the leader's, nothing else (no /clock)."""
    return {f'/agent_{i}/pose', f'/agent_{i}/twist', '/leader/pose', '/leader/twist', '/leader/accel'}


def write_config(path: Path, **overrides) -> Path:
    """A copy of config/paper.yaml with top-level scenario parameters replaced."""
    doc = yaml.safe_load(CONFIG.read_text())
    doc['/**']['ros__parameters'].update(overrides)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def start_graph(group: ProcessGroup, config: Path, tmp: Path, ids=IDS, plant_params=None, agent_params=None):
    """leader, agent_<i> for each id, plant, as `geonn-ros run` starts them (run.node_argv)."""
    common = {'config': str(config)}
    group.start('leader', node_argv('leader', common))
    for i in ids:
        group.start(f'agent_{i}', node_argv('agent', {**common, 'id': i, 'metrics_out': str(tmp / f'agent_{i}.json'),
                                                      **(agent_params or {})}, remap_name=f'agent_{i}'))
    group.start('plant', node_argv('plant', {**common, 'summary_out': str(tmp / 'plant.json'),
                                             **(plant_params or {})}))


def wait_stepping(probe: Probe, clock: list, group: ProcessGroup, min_t: float = 0.0, timeout: float = UP_TIMEOUT):
    """Until /clock has passed ``min_t`` [s]; fails at once if a node died."""
    def ok():
        dead = {n: rc for n, rc in group.poll().items() if rc is not None}
        assert not dead, f'nodes exited early: {dead}; logs in {group.log_dir}'
        return clock and ma.clock_to_ns(clock[-1][1]) / 1e9 >= min_t and len(clock) >= 2
    probe.spin_until(ok, timeout, f'/clock past {min_t} s')


def stop_each_with(group: ProcessGroup, sig: int, timeout: float = 5.0) -> tuple[dict, float]:
    """Send ``sig`` to every child's process group; (exit codes, seconds until the last one exited)."""
    t0 = time.monotonic()
    for child in group.children.values():
        child.signal_group(sig)
    codes = group.wait_for(timeout=timeout + 5.0)
    elapsed = time.monotonic() - t0
    return codes, elapsed


def log_of(group: ProcessGroup, name: str) -> str:
    c = group.children[name]
    return '\n'.join(p.read_text(errors='replace') for p in (c.stdout_path, c.stderr_path) if p and p.exists())
