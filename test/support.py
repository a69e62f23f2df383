"""Small helpers shared by test modules (not a test module itself: no test module imports another)."""
import numpy as np


def spd(rng, n, lo=1.0, hi=12.0):
    """A random symmetric positive-definite n x n matrix with eigenvalues in [lo, hi]."""
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return Q @ np.diag(rng.uniform(lo, hi, n)) @ Q.T


def write_recording(path, duration: float = 0.05, controller: str = 'pd', config=None, metadata=None):
    """A lockstep recording made in process, as the recorder writes one (the same topics, types,
    header stamps, log times = sim time and ``geonn_ros`` metadata): the simulator's leader and
    plant, each agent stepped by :class:`geonn_ros.lockstep.AgentCore` (the agent node's step) on
    its inputs after the wire round trip (msg_adapters). ``geonn-ros verify`` passes on it.
    ``metadata`` entries replace the recorder's. Returns the scenario."""
    import json
    from pathlib import Path

    from rclpy.serialization import serialize_message

    import msg_adapters as ma
    from geonn_ros import topics
    from geonn_ros.bag import BagWriter
    from geonn_ros.lockstep import AgentCore
    from geonn_ros.scenario import read_params_file, scenario_from_params
    from geonn_ros.sim import Leader, Plant, step_count, step_time

    config = Path(config or Path(__file__).resolve().parents[1] / 'config' / 'paper.yaml')
    params = {**read_params_file(config), 'duration': duration}
    sc = scenario_from_params(params, source=str(config))
    ids = sc.agent_ids
    meta = {'config_yaml': config.read_text(), 'config_path': str(config), 'parameters': json.dumps(params),
            'controller': controller, 'realtime': 'false', 'agent_ids': json.dumps(ids), 'time_source': 'sim',
            'run_info': json.dumps({'controller': controller, 'realtime': False, 'agent_ids': ids,
                                    'overrides': {'duration': duration}}),
            **(metadata or {})}
    types = {topics.CLOCK: topics.CLOCK_TYPE, topics.LEADER_POSE: 'geometry_msgs/msg/PoseStamped',
             topics.LEADER_TWIST: 'geometry_msgs/msg/TwistStamped',
             topics.LEADER_ACCEL: 'geometry_msgs/msg/AccelStamped'}
    for i in ids:
        types.update({topics.agent_pose(i): 'geometry_msgs/msg/PoseStamped',
                      topics.agent_twist(i): 'geometry_msgs/msg/TwistStamped',
                      topics.agent_wrench(i): 'geometry_msgs/msg/WrenchStamped'})
    leader, plant = Leader(sc), Plant(sc, ids)
    cores = {i: AgentCore(sc, controller, i, metrics=False) for i in ids}
    with BagWriter(path, meta) as bag:
        for topic, type_name in types.items():
            bag.add_topic(topic, type_name)

        def put(topic, msg, t_ns):
            bag.write(topic, serialize_message(msg), t_ns, t_ns)
        for k in range(step_count(sc.duration, sc.dt_ns)):
            t_ns = k * sc.dt_ns
            t = step_time(k, sc.dt_ns)
            put(topics.CLOCK, ma.ns_to_clock(t_ns), t_ns)
            dxi0 = leader.control(t)
            lead_msgs = (ma.matrix_to_pose_stamped(leader.g[0], t_ns), ma.xi_to_twist_stamped(leader.xi[0], t_ns),
                         ma.dxi_to_accel_stamped(dxi0[0], t_ns))
            for topic, msg in zip(topics.LEADER_TOPICS, lead_msgs):
                put(topic, msg, t_ns)
            lead = {'pose': ma.pose_to_matrix(lead_msgs[0]), 'twist': ma.twist_to_xi(lead_msgs[1]),
                    'accel': ma.accel_to_dxi(lead_msgs[2])}
            u = np.zeros((len(ids), 6))
            for j, i in enumerate(ids):
                pose, twist = ma.matrix_to_pose_stamped(plant.g[j], t_ns), ma.xi_to_twist_stamped(plant.xi[j], t_ns)
                put(topics.agent_pose(i), pose, t_ns)
                put(topics.agent_twist(i), twist, t_ns)
                u[j] = cores[i].step(t_ns, {'pose': ma.pose_to_matrix(pose), 'twist': ma.twist_to_xi(twist)}, lead).u
                put(topics.agent_wrench(i), ma.u_to_wrench_stamped(u[j], t_ns), t_ns)
            leader.advance(t, sc.dt)
            plant.advance(t, sc.dt, u)
    return sc


def copy_recording(src, dst, keep=None, edit=None, repeat=None) -> None:
    """Copy a recording (metadata, topics, messages): only messages with ``keep(m)`` true,
    ``edit(m) -> bytes | None`` (None: unchanged), each written ``repeat(m)`` times (default 1)."""
    from geonn_ros.bag import BagReader, BagWriter
    reader = BagReader(src)
    with BagWriter(dst, reader.metadata()) as w:
        for topic, type_name in reader.topics().items():
            w.add_topic(topic, type_name)
        for m in reader.messages():
            if keep is not None and not keep(m):
                continue
            data = edit(m) if edit is not None else None
            for _ in range(repeat(m) if repeat is not None else 1):
                w.write(m.topic, m.data if data is None else data, m.log_time_ns, m.publish_time_ns)


def header_stamp(m) -> int:
    """Header stamp [ns] of a recorded message with a std_msgs/Header first (CDR, little endian)."""
    sec, nanosec = int.from_bytes(m.data[4:8], 'little', signed=True), int.from_bytes(m.data[8:12], 'little')
    return sec * 1_000_000_000 + nanosec


def wait_for_messages(path, n: int, timeout: float, alive=lambda: True) -> int:
    """Poll a growing MCAP file (its writer still open) until it holds at least ``n`` messages up to
    its last flush; returns the count. AssertionError after ``timeout`` [s] or once ``alive()`` is false."""
    import time
    import warnings
    from pathlib import Path

    from geonn_ros.bag import BagError, BagReader
    path, deadline = Path(path), time.monotonic() + timeout
    while True:
        got = 0
        if path.exists():
            with warnings.catch_warnings():
                warnings.simplefilter('ignore')              # BagTruncatedWarning: no footer yet
                try:
                    got = sum(1 for _ in BagReader(path).messages())
                except BagError:                             # not even the header flushed yet
                    got = 0
        if got >= n:
            return got
        assert alive() and time.monotonic() < deadline, f'{path}: {got} of {n} messages after {timeout} s'
        time.sleep(0.02)


class WentPastItsChecks(BaseException):
    """Raised (through any ``except Exception``) where a command run by :func:`in_process` would take a
    ROS domain or open a DDS participant: an in-process test is for what a command decides first."""


#: the commands that talk to a graph: in :func:`in_process` they must refuse before any DDS
_GRAPH_COMMANDS = ('run', 'fault', 'disturb', 'gains', 'replay')


#: the commands that start no ROS context: a test runs them in its own process (:func:`geonn_ros`)
IN_PROCESS = ('sim', 'verify', 'report')


def geonn_ros(*args, timeout: float = 300, **kw):
    """`geonn-ros <args>` as a test runs it: sim, verify and report in this process (:func:`in_process`,
    what the process would print and exit with); any other command (run, a node, replay, fault asking a
    live graph) as a process of its own, its output captured as text, with ``timeout`` [s] and the
    subprocess options ``kw`` (env, cwd)."""
    import subprocess
    import sys
    args = [str(a) for a in args]
    if args[0] in IN_PROCESS:
        return in_process(args)
    return subprocess.run([sys.executable, '-m', 'geonn_ros.cli', *args], capture_output=True, text=True,
                          timeout=timeout, **kw)


def in_process(args):
    """`geonn-ros <args>` (each made a str) in this process through ``cli.main`` (the code the entry point runs, without
    ~1.2 s of interpreter start-up and imports per call): an object with the ``returncode``,
    ``stdout`` and ``stderr`` a process would give. Warnings are recorded with ``always`` and
    printed into its stderr, as a fresh process prints them (pytest would swallow them), so a
    one-line check stays as strict. For commands that start no ROS context (sim, verify, report),
    and for the refusals of those that would (run, fault, disturb, gains, replay): a run that goes on
    to lease a domain, a command that opens a DDS participant, or a replay that sets up its DDS
    environment, raises WentPastItsChecks.
    """
    import contextlib
    import io
    import types
    import warnings
    from unittest import mock

    from geonn_ros import cli
    args = [str(a) for a in args]
    out, err = io.StringIO(), io.StringIO()
    with contextlib.ExitStack() as stack:
        if args[:1] and args[0] in _GRAPH_COMMANDS:
            def went_past(*_a, **_k):
                raise WentPastItsChecks(f'geonn-ros {" ".join(args)}: went past its input checks to the graph')
            stack.enter_context(mock.patch('geonn_ros.run.open_domain', went_past))
            stack.enter_context(mock.patch('geonn_ros.ros.graph_watch.GraphWatch.__init__', went_past))
            stack.enter_context(mock.patch('geonn_ros.ros.launcher.ros_env', went_past))     # replay: DDS env next
        stack.enter_context(contextlib.redirect_stdout(out))
        stack.enter_context(contextlib.redirect_stderr(err))
        caught = stack.enter_context(warnings.catch_warnings(record=True))
        warnings.simplefilter('always')                 # every warning printed, as a fresh process would
        try:
            code = cli.main(args)
        except SystemExit as exc:                       # what the entry point would exit with
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    shown = ''.join(warnings.formatwarning(w.message, w.category, w.filename, w.lineno) for w in caught)
    return types.SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue() + shown)
