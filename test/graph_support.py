"""Helpers shared by the graph tests (test_graph, test_graph_faults, test_colcon): a probe node,
the paper graph started as `geonn-ros run` starts it (its nodes' parameters from
geonn_ros.graph_spec.GraphSpec, as run's), deadlines. Not a test module: imported by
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
from geonn_ros.graph_spec import GraphSpec
from geonn_ros.ros.graph_watch import private_node
from geonn_ros.ros.launcher import ProcessGroup
from geonn_ros.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'paper.yaml'
IDS = (1, 2, 3)
METRICS = ('pos_err_max_settled', 'pos_err_rms_settled', 'rot_err_max_settled', 'vel_err_rms_settled', 'u_max')
UP_TIMEOUT = 90.0                       # [s] wall: nodes imported and discovered (6.6 s here; a loaded CI 5x)


class Probe:
    """A test-side rclpy node in its own context: publish, collect, query the graph, spin with deadlines."""

    def __init__(self, name: str = 'graph_probe'):
        self.context, self.node, self.executor = private_node(name)
        self.readers: dict = {}                        # topic -> the Subscription collect() made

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
        self.readers[topic] = self.node.create_subscription(
            msg_type, topic, lambda m: got.append((time.monotonic(), m)), qos or _lockstep_qos())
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

    def wait_topics(self, node_name: str, subs=frozenset(), pubs=frozenset(), timeout: float = 10.0,
                    namespace: str = '/'):
        """(subscribed, published) topics of a node once it is seen with at least ``subs`` and ``pubs``.

        Discovery announces a node's readers and writers one endpoint at a time, so a probe can see
        a node's subscriptions before its publishers (CI did: agent_1 seen with its five readers but
        not yet its wrench writer); waiting for both keeps the later equality checks about the node,
        not about the probe's discovery."""
        def seen():
            t = self.topics_of(node_name, namespace)
            return t if t and set(subs) <= t[0] and set(pubs) <= t[1] else None
        return self.spin_until(seen, timeout, f'{node_name} with subscriptions {sorted(subs)} '
                               f'and publishers {sorted(pubs)}')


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


def graph_spec(config: Path, autostart: bool = True, plant_params=None, agent_params=None) -> GraphSpec:
    """The graph of ``config`` (leader, agent_<i> for each of its agents, plant; no recorder, no
    viewers) as `geonn-ros run` assembles it (geonn_ros.graph_spec); ``autostart`` true: the nodes
    configure and activate at once (false: they wait for the lifecycle services, as in a run);
    ``plant_params``, ``agent_params``: extra node parameters."""
    return GraphSpec(load_scenario(config), str(config), viz=False, autostart=autostart,
                     params={'plant': dict(plant_params or {}), 'agent': dict(agent_params or {})})


def start_graph(group: ProcessGroup, config: Path, tmp: Path, plant_params=None, agent_params=None,
                autostart: bool = True) -> GraphSpec:
    """Start :func:`graph_spec`'s nodes in ``group`` (plant last); their summaries (plant.json,
    leader.json, agent_<i>.json) go in ``tmp``. The spec."""
    spec = graph_spec(config, autostart, plant_params, agent_params)
    for launch in spec.launches(tmp):
        group.start(launch.name, launch.argv)
    return spec


def wait_stepping(probe: Probe, clock: list, group: ProcessGroup, min_t: float = 0.0, timeout: float = UP_TIMEOUT):
    """Until /clock has passed ``min_t`` [s]; fails at once if a node died."""
    def ok():
        dead = {n: rc for n, rc in group.poll().items() if rc is not None}
        assert not dead, f'nodes exited early: {dead}; logs in {group.log_dir}'
        return clock and ma.clock_to_ns(clock[-1][1]) / 1e9 >= min_t and len(clock) >= 2
    probe.spin_until(ok, timeout, f'/clock past {min_t} s')


def stop_each_with(group: ProcessGroup, sig: int, timeout: float | None = None) -> tuple[dict, float]:
    """Send ``sig`` to every child's process group; (exit codes, seconds until the last one exited).

    ``timeout`` defaults to the grace `run` gives its nodes at the end (run.END_STOP_GRACE_S):
    each node spends ~0.45 CPU-s exiting (flush, DDS teardown), 1.3-2.2 s for five on 2 idle
    cores, several times that on a loaded CI machine."""
    if timeout is None:
        from geonn_ros.run import END_STOP_GRACE_S
        timeout = END_STOP_GRACE_S
    t0 = time.monotonic()
    for child in group.children.values():
        child.signal_group(sig)
    codes = group.wait_for(timeout=timeout + 5.0)
    elapsed = time.monotonic() - t0
    return codes, elapsed


def log_of(group: ProcessGroup, name: str) -> str:
    c = group.children[name]
    return '\n'.join(p.read_text(errors='replace') for p in (c.stdout_path, c.stderr_path) if p and p.exists())
