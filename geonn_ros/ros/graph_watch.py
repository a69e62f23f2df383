"""The ``geonn-ros run`` process's own view of its ROS domain: one hidden rclpy node.

- Validates the run's node parameters before any node starts, by declaring the scenario on
  itself exactly as every node does (:func:`geonn_ros.nodes.common.declare_scenario`, the same
  descriptors and ranges, the same ``--ros-args -p`` parsing), so a value the nodes would reject
  is refused once, in one line.
- Lists the nodes and counts the publishers in the domain: ``geonn-ros run`` refuses a domain
  that has nodes which are not its own, and reports a publisher on its graph's topics that is
  not one of its nodes (a duplicate) as a degraded run.
- Brings the graph up the ROS way: the nodes are managed (lifecycle) nodes started with
  ``autostart:=false``; :meth:`GraphWatch.change_state` calls ``/<node>/change_state`` on
  each, and :meth:`GraphWatch.recorder_matched` reads the recorder's ``/recorder/status``.
- Follows the run's sim time for the progress line: the first agent's ground truth topic
  (published every ``truth_every`` steps), best effort, keep last 1, so the plant never waits
  for it and only the newest sample is taken when the run loop looks (twice a second).

Its context has no signal handlers (the run process owns SIGINT/SIGTERM) and no rosout,
parameter services or /clock subscription, so the plant's readiness counts never include it.
"""
from __future__ import annotations

import os
import time
from collections import Counter

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.msg import SetParametersResult
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64MultiArray

import msg_adapters as ma

from .. import topics
from ..nodes.common import STATUS_QOS, declare_scenario

#: hidden (leading underscore) like every ros2cli daemon; passive ros2cli daemons are not foreign
PASSIVE_PREFIXES = ('_ros2cli_daemon',)
PASSIVE_TOPICS = frozenset({'/rosout', '/parameter_events'})
#: [s] a service call unanswered this long is checked another way (GetState for a lifecycle
#: transition): rmw_fastrtps drops a response when the server's response writer has not matched
#: the client's reader within its blocking time ("client will not receive response"), which a
#: client's service_is_ready() cannot see, and a loaded machine makes likely
LOST_ANSWER_S = 10.0
#: the state a lifecycle transition ends in when it succeeds
TRANSITION_GOALS = {'configure': 'inactive', 'activate': 'active', 'deactivate': 'inactive', 'cleanup': 'unconfigured'}
LATEST_ONLY = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE)


def private_node(name: str, args: list[str] | None = None, domain_id: int | None = None):
    """(context, node, executor): a quiet node in a context of its own (no rosout, no parameter
    services, no signal handlers), for tools and tests that look at a graph from outside it."""
    context = Context()
    kw = {} if domain_id is None else {'domain_id': int(domain_id)}
    rclpy.init(args=args, context=context, signal_handler_options=SignalHandlerOptions.NO, **kw)
    try:
        node = rclpy.create_node(name, context=context, enable_rosout=False, start_parameter_services=False)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
    except BaseException:
        rclpy.try_shutdown(context=context)
        raise
    return context, node, executor


def close_private(context, node, executor) -> None:
    """End what :func:`private_node` made: the executor, the node, the context (always the last)."""
    try:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


class GraphWatch:
    """One hidden node in ``domain_id`` (DDS on this host); ``ros_args`` as a node would get them.

    ``dds_env``: DDS variables to set instead of LOCALHOST (``run --hosts``, geonn_ros/ros/netns.py;
    the caller restores them)."""

    def __init__(self, domain_id: int, ros_args: list[str] | None = None, name: str | None = None,
                 dds_env: dict[str, str] | None = None):
        if dds_env is None:
            os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'     # this process's participant too
            os.environ.pop('ROS_STATIC_PEERS', None)
            os.environ.pop('ROS_LOCALHOST_ONLY', None)
        else:                                 # `run --hosts`: the DDS variables of the host it watches from
            os.environ.update(dds_env)
        self.name = name or f'_geonn_run_{os.getpid()}'
        self.context, self.node, self.executor = private_node(
            self.name, args=['geonn-ros-run', *(ros_args or [])], domain_id=int(domain_id))
        self.sim_t = None                     # [s] newest sim time seen on the followed topic
        self.first_seen = None                # (wall monotonic, sim t) of the first sample
        self._clients: dict = {}              # service name -> client
        self._recorder_status = None          # topic -> matched publishers (None: nothing yet)
        self._status_sub = None

    def close(self) -> None:
        close_private(self.context, self.node, self.executor)

    def __enter__(self) -> GraphWatch:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ parameters
    def validate_scenario(self, config_path: str):
        """Declare the scenario as the nodes do; NodeConfigError (a ConfigError) names a rejected value."""
        return declare_scenario(self.node, config_path)

    # ------------------------------------------------------------ graph
    def spin(self, seconds: float = 0.0) -> None:
        """Serve discovery and the followed topic for ``seconds`` (at least one pass)."""
        end = time.monotonic() + seconds
        while True:
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))
            if time.monotonic() >= end:
                return

    def nodes(self) -> Counter:
        """Counter of '/ns/name' of every other node in the domain (a name twice: two nodes)."""
        found = Counter()
        for name, ns in self.node.get_node_names_and_namespaces():
            if name == self.name or (name.startswith(PASSIVE_PREFIXES) and self._passive(name, ns)):
                continue
            found[(ns.rstrip('/') + '/' + name)] += 1
        return found

    def _passive(self, name: str, ns: str) -> bool:
        """A ros2cli daemon only listens: one that publishes beyond /rosout and /parameter_events is
        not a daemon, whatever its name."""
        try:
            pubs = {t for t, _ in self.node.get_publisher_names_and_types_by_node(name, ns)}
        except Exception:                                   # noqa: BLE001 - gone meanwhile
            return True
        return pubs <= PASSIVE_TOPICS

    def foreign_nodes(self, expected: Counter) -> list[str]:
        """Nodes beyond ``expected`` ('/ns/name' -> count), sorted; a name once per extra node."""
        return sorted((self.nodes() - expected).elements())

    def missing_nodes(self, expected: Counter) -> list[str]:
        return sorted((expected - self.nodes()).elements())

    def excess_publishers(self, expected: dict[str, int]) -> dict[str, int]:
        """topic -> publisher count, for the topics that have more than ``expected[topic]``."""
        out = {}
        for topic, n in expected.items():
            count = self.node.count_publishers(topic)
            if count > n:
                out[topic] = count
        return out

    # ------------------------------------------------------------ lifecycle
    def _client(self, srv_type, name: str):
        if name not in self._clients:
            self._clients[name] = self.node.create_client(srv_type, name)
        return self._clients[name]

    def _call_all(self, srv_type, services: dict, request, timeout: float, check=None, recover=None) -> dict:
        """Call ``services`` (name -> service) with ``request()`` each, all at once; name -> the
        response, or the string 'no service' / 'no answer' if there was none within ``timeout`` [s].
        ``check(names)``, if given, is called while waiting with the names not answered yet (it
        may raise: a node that died or stalled, geonn_ros/bringup.py). ``recover(name)``, if
        given, is asked every LOST_ANSWER_S for a call still unanswered; a value it returns is
        taken as the answer (a response Fast DDS dropped, see :data:`LOST_ANSWER_S`)."""
        deadline = time.monotonic() + timeout
        pending = {n: self._client(srv_type, srv) for n, srv in services.items()}
        futures, out, asked = {}, {}, {}
        while pending or futures:
            if check is not None:
                check([*pending, *futures])
            for n, c in list(pending.items()):
                if c.service_is_ready():
                    futures[n] = c.call_async(request())
                    asked[n] = time.monotonic()
                    del pending[n]
            for n, f in list(futures.items()):
                if f.done():
                    del futures[n]
                    out[n] = f.result() if f.result() is not None else 'no answer'
                elif recover is not None and time.monotonic() - asked[n] > LOST_ANSWER_S:
                    asked[n] = time.monotonic()
                    got = recover(n)
                    if got is not None:
                        del futures[n]
                        out[n] = got
            if time.monotonic() > deadline:
                out.update({n: 'no service' for n in pending})
                out.update({n: 'no answer' for n in futures})
                break
            self.spin(0.02)
        return out

    def change_state(self, nodes, transition: str, timeout: float, check=None) -> list[str]:
        """Ask every node in ``nodes`` (names, e.g. 'agent_1') for ``transition`` ('configure',
        'activate', 'deactivate', 'shutdown') over its ``change_state`` service, all at once.
        Returns the nodes that did not succeed within ``timeout`` [s] (no service, refused, no
        answer), each as 'name (why)'; empty: all done. ``check``: as for :meth:`_call_all`."""
        def request():
            req = ChangeState.Request()
            req.transition.label = transition
            return req
        goal = TRANSITION_GOALS.get(transition)

        def recover(n):                    # the transition happened, its answer was lost: as if answered
            if goal is not None and self.state(n, timeout=5.0) == goal:
                return ChangeState.Response(success=True)
            return None
        got = self._call_all(ChangeState, {n: topics.change_state_service(n) for n in nodes}, request, timeout,
                             check, recover)
        failed = {}
        for n, r in got.items():
            if r == 'no service':
                failed[n] = 'no lifecycle service'
            elif isinstance(r, str):
                failed[n] = r
            elif not r.success:
                failed[n] = 'refused'
        return [f'{n} ({why})' for n, why in sorted(failed.items())]

    def _ask_until_answered(self, srv_type, service: str, request, timeout: float):
        """The response of a call that changes nothing, None if unanswered within ``timeout`` [s]: a
        call unanswered for LOST_ANSWER_S (its response dropped, see there) is simply asked again."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            r = self._call_all(srv_type, {service: service}, request, max(0.0, min(left, LOST_ANSWER_S)))[service]
            if not isinstance(r, str):
                return r
            if time.monotonic() >= deadline:
                return None

    def state(self, node: str, timeout: float = 2.0) -> str | None:
        """The lifecycle state label of ``node`` ('unconfigured', 'inactive', 'active', ...), None if
        unknown within ``timeout`` [s] (GetState, asked again when unanswered)."""
        r = self._ask_until_answered(GetState, topics.get_state_service(node), GetState.Request, timeout)
        return None if r is None else r.current_state.label

    # ------------------------------------------------------------ a running node's parameters
    def string_parameter(self, node: str, name: str, timeout: float) -> str | None:
        """The value of ``node``'s string parameter ``name``, None if no answer within ``timeout`` [s]
        (GetParameters, asked again when unanswered, as :meth:`state`)."""
        r = self._ask_until_answered(GetParameters, f'/{node}/get_parameters',
                                     lambda: GetParameters.Request(names=[name]), timeout)
        return None if r is None else (r.values[0].string_value if r.values else '')

    def set_string_parameter(self, node: str, name: str, text: str, timeout: float) -> tuple[bool, str] | None:
        """(successful, reason) of setting ``node``'s string parameter ``name`` to ``text`` over its
        SetParameters service (as ``ros2 param set``), None if no answer within ``timeout`` [s].

        A set is not safe to ask twice (a fault event would be added twice), so an answer lost (see
        LOST_ANSWER_S) is recovered from the parameter itself: a parameter takes a value only when its
        node accepts it, so one that holds ``text`` now and did not before the request was accepted.
        One that held ``text`` already cannot tell: the call then stays unanswered."""
        deadline = time.monotonic() + timeout
        before = self.string_parameter(node, name, timeout)
        if before is None:
            return None

        def request():
            return SetParameters.Request(parameters=[Parameter(name, value=text).to_parameter_msg()])

        def recover(n):
            if before != text and self.string_parameter(n, name, min(5.0, LOST_ANSWER_S)) == text:
                return SetParameters.Response(results=[SetParametersResult(successful=True)])
            return None
        r = self._call_all(SetParameters, {node: f'/{node}/set_parameters'}, request,
                           max(0.0, deadline - time.monotonic()), recover=recover)[node]
        if isinstance(r, str) or not r.results:
            return None
        return r.results[0].successful, r.results[0].reason

    def recorder_matched(self, expected: dict[str, int]) -> bool:
        """True once ``/recorder/status`` says every topic has at least ``expected[topic]`` publishers matched."""
        if self._status_sub is None:
            def cb(msg):
                try:
                    self._recorder_status = ma.diagnostic_array_to_counts(msg, topics.RECORDER_STATUS_NAME)
                except ma.AdapterError:
                    pass                        # not the recorder's counts: ignore
            self._status_sub = self.node.create_subscription(DiagnosticArray, topics.RECORDER_STATUS, cb, STATUS_QOS)
        status = self._recorder_status or {}
        return self._recorder_status is not None and all(status.get(t, 0) >= n for t, n in expected.items())

    # ------------------------------------------------------------ sim time
    def follow_sim_time(self, topic: str) -> None:
        """Track ``data[0]`` (t [s]) of a Float64MultiArray topic (the plant's ground truth)."""
        def cb(msg):
            if msg.data:
                self.sim_t = float(msg.data[0])
                if self.first_seen is None:
                    self.first_seen = (time.monotonic(), self.sim_t)
        self.node.create_subscription(Float64MultiArray, topic, cb, LATEST_ONLY)

    def realtime_factor(self) -> float | None:
        """Sim seconds per wall second since the first sample, None before two samples."""
        if self.first_seen is None or self.sim_t is None:
            return None
        wall = time.monotonic() - self.first_seen[0]
        return (self.sim_t - self.first_seen[1]) / wall if wall > 0.5 else None
