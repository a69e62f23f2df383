"""What every node shares: parameters from the scenario file, QoS, the executor, main().

Every scenario parameter of the config file is declared on the node with a descriptor (and a
range for numbers), so ``--ros-args --params-file config/paper.yaml`` and ``-p name:=value``
override it exactly as ROS users expect; the scenario is then validated by the same code as
``geonn-ros sim`` (:func:`geonn_ros.scenario.scenario_from_params`).
"""
from __future__ import annotations

import gc
import math
import os
import signal
import sys
import time
from pathlib import Path

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy._rclpy_pybind11 import RCLError, RCLInvalidROSArgsError, UnknownROSArgsError
from rclpy.duration import Duration
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException, ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg

import msg_adapters as ma

from .. import topics
from ..backend import BackendError
from ..bringup import STARTING
from ..errors import EXIT_BAD_INPUT, EXIT_OK
from ..exiting import fastdds_files_open, participants
from ..scenario import FLOAT_RANGES as _FLOAT_RANGES  # the ranges ROS enforces: the scenario's own table
from ..scenario import INT_RANGES as _INT_RANGES
from ..scenario import ConfigError, packaged_config, read_params_file, scenario_from_params
from ..units import NS_PER_S_FLOAT

#: reliable, volatile, keep-last. The depth is the publisher's resend buffer: a sample the recorder
#: missed is resent from it only while it is still there, and at a few hundred steps/s Fast DDS's
#: heartbeat period spans hundreds of samples (depth 10 lost samples under load, 1000 did not).
LOCKSTEP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
#: the publishers' side of it, with a deeper resend buffer: a fresh-clone `make run` beside other work
#: (0.19x real time, load ~5) lost 2 of agent_1's 5000 wrenches to the recorder with 1000 (not repaired
#: within 1000 newer samples, ~5 s there); the subscriptions keep 1000 (a resumed agent's backlog, §7.9)
LOCKSTEP_PUB_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
#: latched state for whoever subscribes late (an orchestrator): /recorder/status
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: the event topics (/plant/events, /agent_<i>/events): reliable, latched, every event kept for a late subscriber
EVENTS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)


def default_config_path() -> str:
    """config/paper.yaml from the installed share directory (colcon / pip), else the source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory
        p = Path(get_package_share_directory('geonn_ros')) / 'config' / 'paper.yaml'
        if p.is_file():
            return str(p)
    except Exception:                                     # noqa: BLE001 - not installed through ament
        pass
    return packaged_config('paper.yaml')


def describe(description: str, lo=None, hi=None, read_only: bool = False, integer: bool = False):
    d = ParameterDescriptor(description=description, read_only=read_only)
    if lo is not None:
        if integer:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return d


class NodeConfigError(ConfigError):
    pass


class Throttle:
    """At most one log line per key and ``period_s`` (rclpy's ``throttle_duration_sec`` inspects the
    caller's frame: ~2 ms a call, too slow for a per-message path)."""

    def __init__(self, period_s: float = 1.0):
        self.period_s = float(period_s)
        self._last: dict = {}

    def due(self, key) -> bool:
        """True (and the key's clock restarted) if ``key`` was not logged within the period."""
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) >= self.period_s:
            self._last[key] = now
            return True
        return False


class PlantEpoch:
    """Real time: the run's t = 0 [ns, system clock] that the plant publishes once on
    ``/plant/epoch`` (transient local), followed when the node's ``epoch_from_plant`` parameter is
    true. Declare it in ``__init__``, :meth:`subscribe` on configure; ``ns`` is None until it came.
    ``otherwise``: what the node takes as t = 0 without it (for the parameter's description)."""

    def __init__(self, node, realtime: bool, otherwise: str):
        self.node, self.realtime = node, realtime
        self.enabled = declare(node, 'epoch_from_plant', False, 'real time: t = 0 is the plant\'s /plant/epoch '
                               f'(it publishes it when the run starts); false: {otherwise}', read_only=True)
        self.ns: int | None = None

    def subscribe(self) -> None:
        if self.realtime and self.enabled:
            self.node.create_subscription(ClockMsg, topics.PLANT_EPOCH, self._on_epoch, STATUS_QOS)

    def _on_epoch(self, msg) -> None:
        self.ns = ma.clock_to_ns(msg)


class ManagedNode(LifecycleNode):
    """A node of the graph as a ROS 2 managed (lifecycle) node.

    - ``__init__`` (state *unconfigured*): declares and checks the parameters and builds what
      needs no ROS entity (scenario, models, compiled kernels). Bad input fails here: one line,
      exit 2, before the node is in the graph.
    - *configure* -> :meth:`configure`: creates the publishers, subscriptions and timers (state
      *inactive*: in the graph, matched, not acting).
    - *activate* -> :meth:`activate`: acts (the plant steps, the leader answers ``/clock``, an
      agent answers its states, the recorder writes). *deactivate*: stops acting.
    - *shutdown*: the node leaves its spin loop and exits 0. *cleanup* is refused (FAILURE: stop
      and restart the process instead; a cleaned-up node would have to rebuild its run).

    ``autostart`` (default true): configure and activate at once, so a node started on its own
    (``ros2 run geonn_ros agent``) just runs. ``geonn-ros run`` starts every node with
    ``autostart:=false`` and brings the graph up in order over the standard lifecycle services
    (``/<node>/change_state``), as any orchestrator can.
    """

    def __init__(self, name: str, **kwargs):
        super().__init__(name, enable_rosout=False, **kwargs)
        self.autostart = declare(self, 'autostart', True, 'configure and activate at once (false: wait for an '
                                 'orchestrator on the lifecycle services)', read_only=True)
        self.starting('declaring parameters, reading the scenario')
        self.active = False
        self.exit_requested = False

    def starting(self, what: str) -> None:
        """Under an orchestrator (``autostart:=false``), say on stderr what the node does while it
        starts (``<name>: starting: <what>``): it waits for a node that makes progress and names what
        a stalled one was doing (geonn_ros/bringup.py reads these lines from the node's log). A node
        started alone keeps stderr for errors (one line on bad input)."""
        if not self.autostart:
            print(f'{self.get_name()}{STARTING}{what}', file=sys.stderr, flush=True)

    # --- what a node defines ---------------------------------------------------------------
    def configure(self) -> None:
        """Create the ROS entities."""

    def activate(self) -> None:
        """Start acting (``self.active`` is already True)."""

    def deactivate(self) -> None:
        """Stop acting (``self.active`` is already False)."""

    # --- the lifecycle callbacks -------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.configure()
        except (ConfigError, OSError, ValueError) as exc:
            self.get_logger().error(f'configure failed: {exc}')
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = True
        self.activate()
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.get_logger().error('cleanup is not supported: stop the node and start it again')
        return TransitionCallbackReturn.FAILURE

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.active:
            self.active = False
            self.deactivate()
        self.exit_requested = True
        return TransitionCallbackReturn.SUCCESS

    def start(self) -> bool:
        """Called once after construction: with ``autostart``, configure and activate now."""
        if not self.autostart:
            self.starting(f'ready, waiting to be configured on {self.get_fully_qualified_name()}/change_state')
            return True
        ok = TransitionCallbackReturn.SUCCESS
        return self.trigger_configure() == ok and self.trigger_activate() == ok


def declare(node, name, default, description, lo=None, hi=None, read_only=True):
    """Declare one parameter with a descriptor; a rejected value becomes a one-line NodeConfigError.

    Read-only unless said otherwise: a node reads its parameters once, while it starts, so a
    later ``ros2 param set`` would be accepted and silently ignored; ROS refuses it instead."""
    integer = isinstance(default, int) and not isinstance(default, bool)
    try:
        return node.declare_parameter(name, default, describe(description, lo, hi, read_only, integer)).value
    except (InvalidParameterValueException, InvalidParameterTypeException, ParameterException) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        rng = f' (allowed range [{lo}, {hi}])' if lo is not None else ''
        raise NodeConfigError(f'{node.get_name()}: parameter `{name}` rejected{rng}: {msg}') from None


def declare_scenario(node, config_path: str):
    """Declare every parameter of the scenario file on ``node``; returns the validated Scenario."""
    flat = read_params_file(config_path)
    values = {}
    for key, default in flat.items():
        if isinstance(default, float) and not math.isfinite(default):
            raise NodeConfigError(f'{config_path}: parameter `{key}` must be finite, got {default}')
        lo_hi = _FLOAT_RANGES.get(key) if isinstance(default, float) else _INT_RANGES.get(key)
        lo, hi = lo_hi if lo_hi else (None, None)
        if isinstance(default, list) and default and all(isinstance(v, int) for v in default) and \
                not key.endswith(('_axes', '.axes', 'agent_ids')):
            default = [float(v) for v in default]            # vectors are doubles even if written 1
        values[key] = declare(node, key, default, f'scenario parameter from {Path(config_path).name}', lo, hi)
    if 'agents' not in values:                           # `run --agents N`: the same generated team in every node
        n = declare(node, 'agents', 0, 'team size: 0 = the agents of the config file; N = its first N, or a '
                    'generated team of N (as `geonn-ros sim --agents N`)', 0, _INT_RANGES['agents'][1])
        if n:
            values['agents'] = n
    for key, v in values.items():
        if isinstance(v, float) and not math.isfinite(v):
            raise NodeConfigError(f'{node.get_name()}: parameter `{key}` must be finite, got {v}')
    known = sorted({int(k.split('.')[0][6:]) for k in flat if k.startswith('agent_') and k.split('.')[0][6:].isdigit()})
    unknown = [i for i in values.get('agent_ids', []) if i not in known]
    if unknown:
        raise NodeConfigError(f'{node.get_name()}: agent id {unknown[0]} is not in {config_path} '
                              f'(agents there: {", ".join(map(str, known))})')
    return scenario_from_params({k: (list(v) if not isinstance(v, (str, int, float, bool)) else v)
                                 for k, v in values.items()}, source=config_path)


def make_executor():
    """One executor per process, reused (EventsExecutor unless GEONN_ROS_EXECUTOR=single)."""
    if os.environ.get('GEONN_ROS_EXECUTOR', 'events') == 'single':
        return SingleThreadedExecutor()
    from rclpy.experimental import EventsExecutor
    return EventsExecutor()


class _stderr_held:
    """Hold what is written to fd 2 in the block; pass it on unless the block raises one of ``drop_on``.

    rcl logs its own ``[ERROR] [rcl]: Failed to parse ...`` line before rclpy raises; on bad
    arguments the caller prints one line of its own instead.
    """

    def __init__(self, drop_on=()):
        self.drop_on = drop_on

    def __enter__(self):
        import tempfile
        sys.stderr.flush()
        self.tmp = tempfile.TemporaryFile()
        self.saved = os.dup(2)
        os.dup2(self.tmp.fileno(), 2)
        return self

    def __exit__(self, exc_type, exc, tb):
        sys.stderr.flush()
        os.dup2(self.saved, 2)
        os.close(self.saved)
        if exc_type is None or not issubclass(exc_type, self.drop_on):
            self.tmp.seek(0)
            held = self.tmp.read()
            if held:
                os.write(2, held)
        self.tmp.close()
        return False


def _arg_list(exc) -> list[str]:
    """The arguments an UnknownROSArgsError names (its text is a Python list literal)."""
    import ast
    try:
        args = ast.literal_eval(str(exc))
        return [str(a) for a in args] if isinstance(args, (list, tuple)) else [str(exc)]
    except (ValueError, SyntaxError):
        return [str(exc)]


def duplicate_publishers(node, topics, seen: list) -> list:
    """Topics of ``topics`` with more than one publisher now that are not in ``seen`` yet (appended).

    A topic this node subscribes to has exactly one publisher in a clean graph; a second one is
    another graph in the same domain or a rogue node (one graph query per topic: cheap).
    """
    new = [t for t in topics if t not in seen and node.count_publishers(t) > 1]
    seen.extend(new)
    return new


#: [s] at exit, how long a node waits for its reliable subscribers (the recorder above all) to
#: acknowledge what it published: a process that exits with samples in flight loses them.
FLUSH_TIMEOUT = 5.0


class _StopFlag:
    """SIGINT/SIGTERM end the spin loop but leave the context up, so the node can still flush."""

    def __init__(self):
        self.requested = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._set)

    def _set(self, signum, frame) -> None:
        self.requested = True


def flush_publishers(node, timeout: float = FLUSH_TIMEOUT) -> bool:
    """Wait until every matched reliable subscriber has acknowledged every sample; False on timeout."""
    deadline = time.monotonic() + timeout
    ok = True
    for pub in list(node.publishers):
        left = deadline - time.monotonic()
        if left <= 0 or not pub.wait_for_all_acked(Duration(nanoseconds=int(left * NS_PER_S_FLOAT))):
            ok = False
    return ok


def declare_sched_priority(node, realtime: bool) -> int:
    """The ``sched_priority`` parameter; in real time a non-zero value puts every thread of the
    process under SCHED_FIFO at that priority (a warning, and the default scheduler, if refused)."""
    from ..realtime import set_sched_priority
    prio = declare(node, 'sched_priority', 0, 'real time: run under SCHED_FIFO at this priority '
                   '(0: the default scheduler)', 0, 99, read_only=True)
    if realtime and prio:
        problem = set_sched_priority(prio)
        if problem:
            node.get_logger().warning(f'{problem}; running with the default scheduler')
    return prio


def run_node(node_factory, args=None, prog='node'):
    """Every node's main(): init, build, spin until done or signalled, flush, clean up.

    ``node_factory(executor) -> node``; the node may expose ``done_future`` (spin stops when it
    completes) and ``finish()`` (called on every exit path). Bad parameters: one line, exit 2.
    """
    return run_nodes([node_factory], args, prog)


#: how long run_nodes waits for its executor's shutdown at the end [s]
EXECUTOR_SHUTDOWN_TIMEOUT_S = 2.0


def run_nodes(node_factories, args=None, prog='node'):
    """:func:`run_node` for several nodes in one process (ROS 2 composition: one rclpy context,
    one executor; ``nodes/container.py``): each factory builds one node, in order; spin until every
    node is done (its ``done_future``, or a shutdown transition) or a signal; then each node drains,
    flushes, finishes and is destroyed. The exit status is the worst of the nodes'.

    Then the process's DDS participant is gone, or known not to be: the rcl nodes go with the last
    reference to their Python nodes (reference cycles, and this function's frame while it runs), so
    the cycles are collected once it has returned, and a process whose participant held Fast DDS
    shared-memory files open before the clean-up and holds none after it is told so
    (``exiting.participants``: its end may skip the teardown)."""
    participants(True)                                    # stays so if _run_nodes raises
    code, shared_memory = _run_nodes(node_factories, args, prog)
    gc.collect()
    # without shared memory (e.g. UDP only, as under --hosts) the files say nothing: the teardown stays
    participants(not shared_memory or fastdds_files_open())
    return code


def _run_nodes(node_factories, args, prog) -> tuple[int, bool]:
    """run_nodes' work: (exit status, whether the participant held Fast DDS shared-memory files
    before the clean-up)."""
    try:
        with _stderr_held(drop_on=(UnknownROSArgsError, RCLError, RCLInvalidROSArgsError)):
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except UnknownROSArgsError as exc:                    # e.g. `--ros-args -x` (not an RCLError)
        print(f'{prog}: error: unknown ROS arguments: {" ".join(_arg_list(exc))}', file=sys.stderr)
        return EXIT_BAD_INPUT, False
    except (RCLError, RCLInvalidROSArgsError) as exc:     # e.g. a malformed --params-file or --ros-args
        msg = str(exc).split(', at /')[0].splitlines()[0] if str(exc) else type(exc).__name__
        print(f'{prog}: error: {msg}', file=sys.stderr)
        return EXIT_BAD_INPUT, False
    nodes = []
    code = EXIT_OK
    executor = None
    stop = _StopFlag()                                    # a node may install its own handlers after this
    try:
        executor = make_executor()
        for factory in node_factories:
            node = factory(executor)
            nodes.append(node)
            executor.add_node(node)
        for node in nodes:
            if isinstance(node, ManagedNode) and not node.start():
                raise ConfigError('autostart: configure or activate failed (see the log line above)')
        dones = [getattr(node, 'done_future', None) for node in nodes]
        # EventsExecutor.spin() in these wheels never returns to Python, so it would ignore
        # SIGINT/SIGTERM: spin in slices of 0.1 s instead. spin_until_future_complete stays in C++
        # for a whole slice (one call per 0.1 s, not one per event as spin_once); the signal
        # flag is set by Python handlers, which run in the next callback or at the slice's end.
        until = dones[0] if len(nodes) == 1 and isinstance(dones[0], Future) else Future()
        spin = (executor.spin_once if isinstance(executor, SingleThreadedExecutor)
                else lambda timeout_sec: executor.spin_until_future_complete(until, timeout_sec=timeout_sec))

        def finished(node, done) -> bool:
            return (done is not None and done.done()) or getattr(node, 'exit_requested', False)
        context = nodes[0].context
        while context.ok() and not stop.requested and not all(finished(n, d) for n, d in zip(nodes, dones)):
            spin(timeout_sec=0.1)
        code = max((getattr(node, 'exit_code', EXIT_OK) for node in nodes), default=EXIT_OK)
        for node in nodes:
            drain = getattr(node, 'drain_inputs', None)  # e.g. the viz node: answer what is queued, then flush
            if drain is not None and node.context.ok():
                drain()
        for node in nodes:
            if node.context.ok() and not flush_publishers(node):
                node.get_logger().warning('exit: a subscriber did not acknowledge every sample '
                                          f'within {FLUSH_TIMEOUT:.0f} s')
    except (ConfigError, ValueError) as exc:                # BackendError is a ValueError: bad GEONN_ROS_BACKEND
        if not isinstance(exc, (ConfigError, BackendError)) and 'parameter' not in str(exc):
            raise
        print(f'{prog}: error: {exc}', file=sys.stderr)
        code = EXIT_BAD_INPUT
    except (KeyboardInterrupt, ExternalShutdownException):
        code = EXIT_OK
    except RCLError:
        if nodes and nodes[0].context.ok():
            raise
        code = EXIT_OK                                    # shut down between ok() and the next rcl call
    finally:
        for node in nodes:
            finish = getattr(node, 'finish', None)
            if finish is not None:
                finish()
        shared_memory = fastdds_files_open()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
        # The EventsExecutor holds its nodes (and so the participant) until it is shut down. Shut down
        # after the context, as its destructor did at the interpreter's exit: before it (a live context,
        # the timers' thread running) the leader once hung there for good (1 node end in ~1400).
        # Bounded: a shutdown that times out keeps its nodes, and the process then takes the teardown.
        if executor is not None:
            executor.shutdown(timeout_sec=EXECUTOR_SHUTDOWN_TIMEOUT_S)
    return code, shared_memory
