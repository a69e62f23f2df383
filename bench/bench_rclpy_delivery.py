#!/usr/bin/env python3
"""How fast can rclpy deliver messages between two processes on this host?

Standalone (no geonn_ros import). Measures, with the rmw that rclpy loads (Fast DDS here):

- ``pingpong``: lockstep round trip. Process A publishes a PoseStamped on ``/bench/ping`` and
  waits until each of ``K`` pong processes has answered with a WrenchStamped on
  ``/bench/pong`` (stamp copied, ``frame_id`` = pong id); then the next. Reports median / p99
  round trip [us] and steps/s, for several ways of waiting (``--waiters``) and QoS
  (depth 1, reliable or best effort).
- ``flood``: one-way throughput, A publishes as fast as it can, B counts callbacks.
- ``micro``: in-process costs of message construction, ``publish`` and an idle ``spin_once``.
- ``graph``: the project's lockstep graph without math: a plant publishes ``/clock`` and each
  agent's pose and twist for step k and waits for every ``/agent_<i>/wrench`` of step k; a
  leader answers ``/clock`` with pose, twist and accel; each agent answers once it holds its
  five inputs of one stamp (``1 + 7 * agents`` deliveries per 1 ms step). Reports the real-time
  factor.
- ``signals``: a node blocked in each kind of wait gets SIGINT or SIGTERM; time to exit and
  exit status.

Waiters (how a process waits for the next message):

- ``spin_once``: ``executor.spin_once(timeout_sec=1.0)`` on one reused SingleThreadedExecutor;
- ``busy``: ``executor.spin_once(timeout_sec=0)`` in a busy loop;
- ``waitset``: one reused ``_rclpy.WaitSet`` with the subscription and rclpy's SIGINT guard
  condition, ``take_message`` when ready, no executor at all;
- ``take``: busy poll of ``subscription.handle.take_message`` (no wait, burns a core);
- ``events``: ``rclpy.experimental.EventsExecutor().spin_once(timeout_sec=1.0)``;
- ``events_spin``: EventsExecutor ``spin_until_future_complete``, the future completed from
  inside the callback that finishes a step (no Python loop around the executor).

Every child gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and one ``ROS_DOMAIN_ID`` in 10..99
and runs under a hard deadline; the orchestrator stops each child's process group with SIGINT,
then SIGTERM, then SIGKILL.

Usage: ``.venv/bin/python bench/bench_rclpy_delivery.py [--quick] [--json OUT.json]``
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

TOPIC_PING = '/bench/ping'
TOPIC_PONG = '/bench/pong'
WAITERS = ('spin_once', 'busy', 'waitset', 'take', 'events', 'events_spin')
BLOCKED_ONLY = ('spin', 'waitset_nogc')           # waits used only by the signal test


# ====================================================================== child side (rclpy)

def _qos(name: str):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    rel = {'reliable': ReliabilityPolicy.RELIABLE, 'best_effort': ReliabilityPolicy.BEST_EFFORT}[name]
    return QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=rel,
                      durability=DurabilityPolicy.VOLATILE)


class Waiter:
    """Subscriptions and one way to wait for them; each ``(msg_type, topic, on_msg)`` gets its
    own subscription and ``on_msg(msg)`` runs for every message taken."""

    def __init__(self, kind: str, node, subs, qos):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        self.kind, self.node = kind, node
        self._future, self._done = None, None
        if kind == 'events_spin':                # completes the future from inside the callback
            subs = [(t, topic, self._completing(cb)) for t, topic, cb in subs]
        self.subs = [node.create_subscription(t, topic, cb, qos) for t, topic, cb in subs]
        self._callbacks = [cb for _, _, cb in subs]
        self.executor = None
        if kind in ('spin_once', 'busy'):
            self.executor = SingleThreadedExecutor()
        elif kind in ('events', 'events_spin'):
            from rclpy.experimental import EventsExecutor
            self.executor = EventsExecutor()
        if self.executor is not None:
            self.executor.add_node(node)
        if kind in ('waitset', 'waitset_nogc'):
            from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
            from rclpy.signals import SignalHandlerGuardCondition
            self._sigint_gc = SignalHandlerGuardCondition(context=node.context)
            self._ws = _rclpy.WaitSet(len(self.subs), 1, 0, 0, 0, 0, node.context.handle)
            self._use_gc = kind == 'waitset'
        self._rclpy = rclpy

    def _completing(self, cb):
        def wrapped(msg):
            cb(msg)
            if self._future is not None and self._done():
                self._future.set_result(True)
        return wrapped

    @property
    def sub(self):
        return self.subs[0]

    def _take_all(self, sub, cb) -> int:
        n = 0
        while True:
            got = sub.handle.take_message(sub.msg_type, sub.raw)
            if got is None:
                return n
            cb(got[0])
            n += 1

    def wait(self, done, timeout_s: float) -> bool:
        """Process messages until ``done()`` or ``timeout_s`` [s] passed; True if done."""
        from rclpy.executors import ExternalShutdownException
        kind = self.kind
        if kind == 'events_spin':                # one C++ spin per wait, no Python loop
            from rclpy.task import Future
            if done():
                return True
            self._future, self._done = Future(), done
            self.executor.spin_until_future_complete(self._future, timeout_sec=timeout_s)
            self._future = None
            if not self._rclpy.ok():
                raise ExternalShutdownException()
            return done()
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                return False
            if kind == 'spin_once' or kind == 'events':
                self.executor.spin_once(timeout_sec=min(1.0, timeout_s))
            elif kind == 'busy':
                self.executor.spin_once(timeout_sec=0)
            elif kind == 'take':
                for sub, cb in zip(self.subs, self._callbacks):
                    self._take_all(sub, cb)
            else:
                ws = self._ws
                ws.clear_entities()
                for sub in self.subs:
                    ws.add_subscription(sub.handle)
                if self._use_gc:
                    ws.add_guard_condition(self._sigint_gc.handle)
                ws.wait(int(min(1.0, timeout_s) * 1e9))
                if self._sigint_gc.handle.pointer in ws.get_ready_entities('guard_condition'):
                    raise ExternalShutdownException()
                ready = ws.get_ready_entities('subscription')
                for sub, cb in zip(self.subs, self._callbacks):
                    if sub.handle.pointer in ready:
                        self._take_all(sub, cb)
            if not self._rclpy.ok():
                raise ExternalShutdownException()
        return True


def _say(obj) -> None:
    print(json.dumps(obj), flush=True)


def _wait_for_match(pub, sub_count: int, waiter: Waiter, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while pub.get_subscription_count() < sub_count or any(s.get_publisher_count() < 1 for s in waiter.subs):
        if time.monotonic() > deadline:
            raise SystemExit(f'discovery timeout: subs={pub.get_subscription_count()}, '
                             f'pubs={[s.get_publisher_count() for s in waiter.subs]}')
        time.sleep(0.01)
    time.sleep(0.2)                       # let reliable readers settle


def _make_node(name: str, lean: bool):
    """A node; ``lean`` drops parameter/type-description services and rosout (fewer entities
    for the executor to scan on every spin_once)."""
    import rclpy
    from rclpy.parameter import Parameter
    if not lean:
        return rclpy.create_node(name)
    return rclpy.create_node(name, start_parameter_services=False, enable_rosout=False,
                             parameter_overrides=[Parameter('start_type_description_service',
                                                            value=False)])


def _run_node(main_body, lean: bool = False) -> int:
    """The node main() pattern under test: init, body, except shutdown, destroy, try_shutdown."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    rclpy.init()
    node = _make_node(f'bench_{os.getpid()}', lean)
    try:
        main_body(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def role_pong(args) -> int:
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    qos = _qos(args.qos)

    def body(node):
        pub = node.create_publisher(WrenchStamped, f'{TOPIC_PONG}_{args.id}', qos)
        reply = WrenchStamped()
        reply.header.frame_id = str(args.id)

        def on_ping(msg):
            reply.header.stamp = msg.header.stamp
            reply.wrench.force.x = msg.pose.position.x
            pub.publish(reply)

        waiter = Waiter(args.waiter, node, [(PoseStamped, TOPIC_PING, on_ping)], qos)
        _say({'ready': args.id})
        cpu0 = time.process_time()
        try:
            while True:
                waiter.wait(lambda: False, 1.0)
        finally:
            _say({'pong_cpu_s': time.process_time() - cpu0})

    return _run_node(body, args.lean)


def role_ping(args) -> int:
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    qos = _qos(args.qos)
    result = {}

    def body(node):
        pub = node.create_publisher(PoseStamped, TOPIC_PING, qos)
        state = {'seq': -1, 'got': set()}

        def on_pong(msg):
            if msg.header.stamp.nanosec == state['seq'] % 1_000_000_000:
                state['got'].add(msg.header.frame_id)

        waiter = Waiter(args.waiter, node, [(WrenchStamped, f'{TOPIC_PONG}_{i}', on_pong)
                                            for i in range(args.fan)], qos)
        _wait_for_match(pub, args.fan, waiter)
        msg = PoseStamped()
        done = lambda: len(state['got']) >= args.fan
        rtt_ns, resent = [], 0
        total = args.warmup + args.n
        t_start = None
        for k in range(total):
            if k == args.warmup:
                t_start, cpu_start = time.perf_counter_ns(), time.process_time()
            state['seq'], state['got'] = k, set()
            msg.header.stamp.sec, msg.header.stamp.nanosec = k // 1_000_000_000, k % 1_000_000_000
            msg.pose.position.x = float(k)
            t0 = time.perf_counter_ns()
            pub.publish(msg)
            while not waiter.wait(done, 0.5):          # best effort may drop: send again
                resent += 1
                if resent > 50:
                    raise SystemExit('too many lost round trips')
                pub.publish(msg)
            t1 = time.perf_counter_ns()
            if k >= args.warmup:
                rtt_ns.append(t1 - t0)
        elapsed = (time.perf_counter_ns() - t_start) * 1e-9
        cpu = time.process_time() - cpu_start
        rtt_us = sorted(x * 1e-3 for x in rtt_ns)
        result.update({
            'n': args.n, 'fan': args.fan, 'waiter': args.waiter, 'qos': args.qos,
            'rtt_median_us': statistics.median(rtt_us),
            'rtt_p99_us': rtt_us[int(0.99 * (len(rtt_us) - 1))],
            'rtt_min_us': rtt_us[0], 'rtt_max_us': rtt_us[-1],
            'steps_per_s': args.n / elapsed, 'resent': resent,
            'ping_cpu_us_per_step': cpu / args.n * 1e6, 'lean': args.lean,
        })
        _say(result)

    return _run_node(body, args.lean)


def role_flood_sub(args) -> int:
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    def body(node):
        count = {'n': 0, 't0': None, 't1': None}

        def on_msg(msg):
            now = time.perf_counter_ns()
            if count['t0'] is None:
                count['t0'] = now
            count['n'] += 1
            count['t1'] = now

        qos = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
        waiter = Waiter(args.waiter, node, [(PoseStamped, TOPIC_PING, on_msg)], qos)
        _say({'ready': 0})
        deadline = time.monotonic() + args.seconds
        last = -1
        while time.monotonic() < deadline:
            waiter.wait(lambda: False, 0.5)
            if count['n'] == last and count['n'] > 0:
                break                         # publisher finished and everything drained
            last = count['n']
        span = (count['t1'] - count['t0']) * 1e-9 if count['n'] > 1 else float('nan')
        _say({'received': count['n'], 'span_s': span, 'msgs_per_s': (count['n'] - 1) / span,
              'cpu_s': time.process_time(), 'waiter': args.waiter, 'lean': args.lean})

    return _run_node(body, args.lean)


def role_flood_pub(args) -> int:
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    def body(node):
        qos = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)
        pub = node.create_publisher(PoseStamped, TOPIC_PING, qos)
        deadline = time.monotonic() + 20
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)
        msg = PoseStamped()
        t0 = time.perf_counter_ns()
        for k in range(args.n):
            msg.header.stamp.nanosec = k
            pub.publish(msg)
            if k % 500 == 499:
                time.sleep(0.001)             # let a depth-1000 reader keep up (no loss)
        dt = (time.perf_counter_ns() - t0) * 1e-9
        _say({'published': args.n, 'publish_us': dt / args.n * 1e6})
        time.sleep(1.0)

    return _run_node(body)


# ---------------------------------------------------------------- the project's graph, no math

def _graph_qos(depth: int):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def _stamp_ns(msg) -> int:
    st = msg.clock if hasattr(msg, 'clock') else msg.header.stamp
    return st.sec * 1_000_000_000 + st.nanosec


def _set_stamp(msg, ns: int) -> None:
    st = msg.clock if hasattr(msg, 'clock') else msg.header.stamp
    st.sec, st.nanosec = divmod(ns, 1_000_000_000)


DT_NS = 1_000_000            # 1 ms simulation step


def role_graph_plant(args) -> int:
    """Publishes /clock and every agent's pose and twist for step k, waits for all wrenches k."""
    from geometry_msgs.msg import PoseStamped, TwistStamped, WrenchStamped
    from rosgraph_msgs.msg import Clock
    qos = _graph_qos(args.depth)

    def body(node):
        clock_pub = node.create_publisher(Clock, '/clock', qos)
        pose_pubs = [node.create_publisher(PoseStamped, f'/agent_{i}/pose', qos) for i in range(args.agents)]
        twist_pubs = [node.create_publisher(TwistStamped, f'/agent_{i}/twist', qos) for i in range(args.agents)]
        got = set()
        cur = {'k': 0}

        def on_wrench(msg):
            if _stamp_ns(msg) == cur['k'] * DT_NS:
                got.add(msg.header.frame_id)

        waiter = Waiter(args.waiter, node, [(WrenchStamped, f'/agent_{i}/wrench', on_wrench)
                                            for i in range(args.agents)], qos)
        deadline = time.monotonic() + 30
        while (clock_pub.get_subscription_count() < args.agents + 1
               or any(p.get_subscription_count() < 1 for p in pose_pubs + twist_pubs)
               or any(s.get_publisher_count() < 1 for s in waiter.subs)):
            if time.monotonic() > deadline:
                raise SystemExit('graph discovery timeout')
            time.sleep(0.01)
        time.sleep(0.5)
        clock, pose, twist = Clock(), PoseStamped(), TwistStamped()
        step_ns = []
        total = args.warmup + args.n
        done = lambda: len(got) >= args.agents
        for k in range(total):
            if k == args.warmup:
                t_start, cpu_start = time.perf_counter_ns(), time.process_time()
            cur['k'] = k
            got.clear()
            t0 = time.perf_counter_ns()
            ns = k * DT_NS
            _set_stamp(clock, ns)
            clock_pub.publish(clock)
            for i in range(args.agents):
                _set_stamp(pose, ns)
                pose.pose.position.x = float(k)
                pose_pubs[i].publish(pose)
                _set_stamp(twist, ns)
                twist_pubs[i].publish(twist)
            if not waiter.wait(done, 10.0):
                raise SystemExit(f'step {k}: wrenches from {sorted(got)} only')
            if k >= args.warmup:
                step_ns.append(time.perf_counter_ns() - t0)
        elapsed = (time.perf_counter_ns() - t_start) * 1e-9
        cpu = time.process_time() - cpu_start
        st = sorted(x * 1e-3 for x in step_ns)
        _say({'agents': args.agents, 'waiter': args.waiter, 'leader_ahead': args.leader_ahead,
              'step_median_us': statistics.median(st), 'step_p99_us': st[int(0.99 * (len(st) - 1))],
              'steps_per_s': args.n / elapsed, 'realtime_factor': args.n * DT_NS * 1e-9 / elapsed,
              'plant_cpu_us_per_step': cpu / args.n * 1e6,
              'deliveries_per_step': 1 + 7 * args.agents})

    return _run_node(body, args.lean)


def role_graph_leader(args) -> int:
    """On /clock(k) publishes leader pose, twist, accel stamped k (or k+1 with --leader-ahead)."""
    from geometry_msgs.msg import AccelStamped, PoseStamped, TwistStamped
    from rosgraph_msgs.msg import Clock
    qos = _graph_qos(args.depth)

    def body(node):
        pubs = [(node.create_publisher(PoseStamped, '/leader/pose', qos), PoseStamped()),
                (node.create_publisher(TwistStamped, '/leader/twist', qos), TwistStamped()),
                (node.create_publisher(AccelStamped, '/leader/accel', qos), AccelStamped())]

        def publish(ns):
            for pub, msg in pubs:
                _set_stamp(msg, ns)
                pub.publish(msg)

        def on_clock(msg):
            ns = _stamp_ns(msg)
            if args.leader_ahead:
                if ns == 0:
                    publish(0)
                publish(ns + DT_NS)
            else:
                publish(ns)

        waiter = Waiter(args.waiter, node, [(Clock, '/clock', on_clock)], qos)
        _say({'ready': 'leader'})
        cpu0 = time.process_time()
        try:
            while True:
                waiter.wait(lambda: False, 1.0)
        finally:
            _say({'pong_cpu_s': time.process_time() - cpu0})

    return _run_node(body, args.lean)


def role_graph_agent(args) -> int:
    """Waits for own pose + twist and leader pose + twist + accel of one stamp, replies a wrench."""
    from geometry_msgs.msg import AccelStamped, PoseStamped, TwistStamped, WrenchStamped
    from rosgraph_msgs.msg import Clock
    qos = _graph_qos(args.depth)

    def body(node):
        pub = node.create_publisher(WrenchStamped, f'/agent_{args.id}/wrench', qos)
        wrench = WrenchStamped()
        wrench.header.frame_id = str(args.id)
        pending: dict[int, set] = {}
        slots = 5

        def arrived(name):
            def cb(msg):
                ns = _stamp_ns(msg)
                have = pending.setdefault(ns, set())
                have.add(name)
                if len(have) == slots:
                    del pending[ns]
                    _set_stamp(wrench, ns)
                    pub.publish(wrench)
                    for old in [t for t in pending if t < ns]:
                        del pending[old]
            return cb

        subs = [(PoseStamped, f'/agent_{args.id}/pose', arrived('pose')),
                (TwistStamped, f'/agent_{args.id}/twist', arrived('twist')),
                (PoseStamped, '/leader/pose', arrived('lpose')),
                (TwistStamped, '/leader/twist', arrived('ltwist')),
                (AccelStamped, '/leader/accel', arrived('laccel')),
                (Clock, '/clock', lambda msg: None)]          # subscribed (docs/DESIGN.md 7.6), not gating
        waiter = Waiter(args.waiter, node, subs, qos)
        _say({'ready': args.id})
        cpu0 = time.process_time()
        try:
            while True:
                waiter.wait(lambda: False, 1.0)
        finally:
            _say({'pong_cpu_s': time.process_time() - cpu0})

    return _run_node(body, args.lean)


def role_micro(args) -> int:
    """In-process costs [us]: message construction, publish with one matched reader, idle spin_once."""
    import rclpy
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init()
    node = rclpy.create_node('bench_micro')
    out = {}
    try:
        def per_call_us(fn, n=20000):
            t0 = time.perf_counter_ns()
            for _ in range(n):
                fn()
            return (time.perf_counter_ns() - t0) * 1e-3 / n

        out['construct_PoseStamped_us'] = per_call_us(PoseStamped)
        out['construct_WrenchStamped_us'] = per_call_us(WrenchStamped)
        msg = PoseStamped()

        def fill():
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = 1.0, 2.0, 3.0
            o = msg.pose.orientation
            o.x, o.y, o.z, o.w = 0.0, 0.0, 0.0, 1.0
        out['fill_PoseStamped_7_floats_us'] = per_call_us(fill)
        pub = node.create_publisher(PoseStamped, '/bench/micro', 10)
        out['publish_no_reader_us'] = per_call_us(lambda: pub.publish(msg))
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        sub = node.create_subscription(PoseStamped, '/bench/micro', lambda m: None, 10)
        out['spin_once_idle_1sub_us'] = per_call_us(lambda: ex.spin_once(timeout_sec=0), 5000)
        lean = _make_node('bench_micro_lean', True)
        lean.create_subscription(PoseStamped, '/bench/micro', lambda m: None, 10)
        ex_lean = SingleThreadedExecutor()
        ex_lean.add_node(lean)
        out['spin_once_idle_1sub_lean_node_us'] = per_call_us(lambda: ex_lean.spin_once(timeout_sec=0), 5000)
        ex_lean.shutdown()
        lean.destroy_node()
        fresh = []

        def spin_fresh():
            e = SingleThreadedExecutor()
            e.add_node(node)
            e.spin_once(timeout_sec=0)
            e.shutdown()
            fresh.append(1)
        out['spin_once_idle_fresh_executor_us'] = per_call_us(spin_fresh, 300)
        time.sleep(0.5)
        out['publish_intra_host_reader_us'] = per_call_us(lambda: pub.publish(msg), 5000)
        node.destroy_subscription(sub)
        try:
            from rclpy.experimental import EventsExecutor
            ev = EventsExecutor()
            ev.add_node(node)
            out['events_spin_once_idle_us'] = per_call_us(lambda: ev.spin_once(timeout_sec=0), 5000)
            ev.shutdown()
        except Exception as exc:  # noqa: BLE001 - report it, don't fail the whole bench
            out['events_error'] = repr(exc)
        _say(out)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def role_blocked(args) -> int:
    """A node that blocks in ``args.waiter`` forever; the orchestrator signals it."""
    from std_msgs.msg import Empty
    naive = args.naive

    def body(node):
        if args.waiter == 'spin':
            import rclpy
            _say({'ready': 0})
            rclpy.spin(node)
            return
        waiter = Waiter(args.waiter, node, [(Empty, '/bench/never', lambda m: None)], 1)
        _say({'ready': 0})
        while True:
            waiter.wait(lambda: False, 3600.0)

    if naive:                                  # no except clause: what does a careless node do?
        import rclpy
        rclpy.init()
        node = rclpy.create_node('bench_naive')
        body(node)
        return 0
    return _run_node(body)


# ====================================================================== orchestrator (no rclpy)

def _env(domain: int) -> dict:
    """The environment geonn-ros gives its nodes (geonn_ros.ros.launcher.ros_env: DDS on this host, the
    package's Fast DDS profile), so the ceiling is measured with the graph's DDS settings."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from geonn_ros.ros.launcher import ros_env
    env = ros_env(domain)
    env['PYTHONUNBUFFERED'] = '1'
    return env


def _spawn(argv, env):
    return subprocess.Popen([sys.executable, os.path.abspath(__file__), *argv], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _stop(p: subprocess.Popen, sig_timeouts=((signal.SIGINT, 5.0), (signal.SIGTERM, 3.0))) -> int:
    for sig, t in sig_timeouts:
        if p.poll() is not None:
            break
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            break
        try:
            p.wait(t)
        except subprocess.TimeoutExpired:
            continue
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait()
    return p.returncode


def _read_json_line(p: subprocess.Popen, timeout_s: float):
    """Next JSON line of p's stdout within timeout_s [s], else None (p gets killed by caller)."""
    import selectors
    sel = selectors.DefaultSelector()
    sel.register(p.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if not sel.select(timeout=max(0.0, deadline - time.monotonic())):
                continue
            line = p.stdout.readline()
            if not line:
                return None
            line = line.strip()
            if line.startswith('{'):
                return json.loads(line)
        return None
    finally:
        sel.close()


def _rest_json(p: subprocess.Popen, key: str):
    """Value of ``key`` in the JSON lines left on the stdout of the stopped process p."""
    try:
        for line in p.stdout.read().splitlines():
            if line.startswith('{'):
                obj = json.loads(line)
                if key in obj:
                    return obj[key]
    except (OSError, ValueError):
        pass
    return None


def run_pingpong(waiter: str, qos: str, fan: int, n: int, warmup: int, env, timeout_s: float,
                 lean: bool = False):
    lean_arg = ['--lean'] if lean else []
    tag = {'waiter': waiter, 'qos': qos, 'fan': fan, 'lean': lean}
    pongs = [_spawn(['--role', 'pong', '--waiter', waiter, '--qos', qos, '--id', str(i), *lean_arg], env)
             for i in range(fan)]
    procs, res = list(pongs), None
    try:
        for p in pongs:
            if _read_json_line(p, 20) is None:
                _stop(p)
                return {**tag, 'error': 'pong did not start', 'stderr': p.stderr.read()[-500:]}
        ping = _spawn(['--role', 'ping', '--waiter', waiter, '--qos', qos, '--fan', str(fan),
                       '--n', str(n), '--warmup', str(warmup), *lean_arg], env)
        procs.append(ping)
        res = _read_json_line(ping, timeout_s)
        if res is None:
            rc = _stop(ping)
            res = {**tag, 'error': f'no result within {timeout_s} s (hard timeout, rc={rc})',
                   'stderr': ping.stderr.read()[-800:]}
            return res
        res['ping_rc'] = ping.wait(10)
        return res
    finally:
        rcs = [_stop(p) for p in procs]
        if res is not None:
            res['pong_rcs'] = rcs[:fan]
            cpu = [_rest_json(p, 'pong_cpu_s') for p in pongs]
            if all(c is not None for c in cpu) and 'n' in res:
                res['pong_cpu_us_per_step'] = sum(cpu) / fan / (res['n'] + warmup) * 1e6


def run_flood(waiter: str, n: int, env, lean: bool = False):
    sub = _spawn(['--role', 'flood_sub', '--waiter', waiter, '--seconds', '30'] + (['--lean'] if lean else []),
                 env)
    pub = None
    try:
        if _read_json_line(sub, 20) is None:
            return {'waiter': waiter, 'error': 'flood sub did not start'}
        pub = _spawn(['--role', 'flood_pub', '--n', str(n)], env)
        pres = _read_json_line(pub, 60) or {}
        sres = _read_json_line(sub, 40) or {'error': 'no subscriber result'}
        return {**pres, **sres}
    finally:
        for p in (pub, sub):
            if p is not None:
                _stop(p)


def run_graph(waiter: str, agents: int, n: int, warmup: int, env, lean: bool, leader_ahead: bool,
              depth: int = 5):
    common = ['--waiter', waiter, '--depth', str(depth)] + (['--lean'] if lean else []) + \
        (['--leader-ahead'] if leader_ahead else [])
    tag = {'waiter': waiter, 'agents': agents, 'lean': lean, 'leader_ahead': leader_ahead}
    others = [_spawn(['--role', 'graph_leader', *common], env)]
    others += [_spawn(['--role', 'graph_agent', '--id', str(i), *common], env) for i in range(agents)]
    procs, res = list(others), None
    try:
        for p in others:
            if _read_json_line(p, 20) is None:
                return {**tag, 'error': 'node did not start'}
        plant = _spawn(['--role', 'graph_plant', '--agents', str(agents), '--n', str(n),
                        '--warmup', str(warmup), *common], env)
        procs.append(plant)
        res = _read_json_line(plant, 60 if waiter.startswith('events') else 180)
        if res is None:
            rc = _stop(plant)
            res = {**tag, 'error': f'no result (hard timeout or failure, rc={rc})',
                   'stderr': plant.stderr.read()[-600:]}
            return res
        res.update(tag)
        return res
    finally:
        rcs = [_stop(p) for p in procs]
        if res is not None:
            res['rcs'] = rcs
            cpu = [_rest_json(p, 'pong_cpu_s') for p in others]
            if all(c is not None for c in cpu) and 'plant_cpu_us_per_step' in res:
                res['others_cpu_us_per_step'] = sum(cpu) / (n + warmup) * 1e6


def run_signal(waiter: str, sig: int, naive: bool, env):
    argv = ['--role', 'blocked', '--waiter', waiter] + (['--naive'] if naive else [])
    p = _spawn(argv, env)
    try:
        if _read_json_line(p, 20) is None:
            return {'waiter': waiter, 'error': 'did not start', 'stderr': p.stderr.read()[-300:]}
        time.sleep(0.3)
        t0 = time.monotonic()
        os.killpg(p.pid, sig)
        try:
            rc = p.wait(6.0)
            dt = time.monotonic() - t0
        except subprocess.TimeoutExpired:
            rc, dt = None, None
        err = ''
        if rc is not None:
            err = p.stderr.read().strip().splitlines()
            err = err[-1] if err else ''
        return {'waiter': waiter, 'signal': signal.Signals(sig).name, 'naive': naive,
                'exit_code': rc, 'exit_s': dt, 'stderr_last': err[:160]}
    finally:
        _stop(p)


def _fmt_table(rows, cols):
    w = [max(len(c), *(len(_cell(r.get(c))) for r in rows)) for c in cols]
    lines = ['  '.join(c.ljust(x) for c, x in zip(cols, w))]
    for r in rows:
        lines.append('  '.join(_cell(r.get(c)).ljust(x) for c, x in zip(cols, w)))
    return '\n'.join(lines)


def _cell(v):
    if isinstance(v, float):
        return f'{v:.1f}' if abs(v) >= 10 else f'{v:.3g}'
    return '' if v is None else str(v)


def orchestrate(args) -> int:
    domain = args.domain
    if domain is None:
        env_dom = os.environ.get('ROS_DOMAIN_ID', '')
        domain = int(env_dom) if env_dom.isdigit() and 10 <= int(env_dom) <= 99 else 10 + os.getpid() % 90
    env = _env(domain)
    n, warmup = (500, 50) if args.quick else (args.n, 200)
    out = {'domain': domain, 'cpus': os.cpu_count(), 'loadavg_before': os.getloadavg(),
           'python': sys.version.split()[0]}
    print(f'# ROS_DOMAIN_ID={domain}, LOCALHOST, {os.cpu_count()} CPUs, n={n}', flush=True)

    if 'micro' in args.parts:
        p = _spawn(['--role', 'micro'], env)
        out['micro'] = _read_json_line(p, 120)
        _stop(p)
        print('## micro (in-process) [us]\n' + json.dumps(out['micro'], indent=1), flush=True)

    cols = ['waiter', 'qos', 'fan', 'lean', 'rtt_median_us', 'rtt_p99_us', 'rtt_min_us', 'steps_per_s',
            'resent', 'ping_cpu_us_per_step', 'pong_cpu_us_per_step', 'error']
    if 'pingpong' in args.parts:
        variants = [(w, q, 1, False) for w in args.waiters for q in ('reliable', 'best_effort')]
        variants += [(w, q, 1, True) for w in ('spin_once', 'events') if w in args.waiters
                     for q in ('reliable', 'best_effort')]
        for fan in args.fans:
            variants += [('spin_once', 'reliable', fan, False), ('spin_once', 'reliable', fan, True),
                         ('events', 'reliable', fan, True), ('waitset', 'reliable', fan, False),
                         ('waitset', 'best_effort', fan, False)]
        rows = []
        for rep in range(args.repeat):              # interleaved, so load drifts hit all variants
            for waiter, qos, fan, lean in variants:
                t_hard = 30 if waiter.startswith('events') else 120
                r = run_pingpong(waiter, qos, fan, n, warmup, env, t_hard, lean)
                r['rep'] = rep
                rows.append(r)
                print(_fmt_table([r], cols), flush=True)
        out['pingpong'] = rows
        print('## ping-pong round trips\n' + _fmt_table(rows, cols), flush=True)
        summary = []
        for waiter, qos, fan, lean in variants:
            runs = [r for r in rows if (r.get('waiter'), r.get('qos'), r.get('fan'), r.get('lean')) ==
                    (waiter, qos, fan, lean) and 'rtt_median_us' in r]
            if not runs:
                summary.append({'waiter': waiter, 'qos': qos, 'fan': fan, 'lean': lean, 'error': 'no run'})
                continue
            med = statistics.median
            summary.append({'waiter': waiter, 'qos': qos, 'fan': fan, 'lean': lean, 'runs': len(runs),
                            'rtt_median_us': med(r['rtt_median_us'] for r in runs),
                            'best_rtt_median_us': min(r['rtt_median_us'] for r in runs),
                            'rtt_p99_us': med(r['rtt_p99_us'] for r in runs),
                            'steps_per_s': med(r['steps_per_s'] for r in runs),
                            'ping_cpu_us_per_step': med(r['ping_cpu_us_per_step'] for r in runs),
                            'pong_cpu_us_per_step': med(r.get('pong_cpu_us_per_step', math.nan) for r in runs),
                            'resent': sum(r['resent'] for r in runs)})
        out['pingpong_summary'] = summary
        print('## ping-pong summary (median over repeats)\n' + _fmt_table(summary, [
            'waiter', 'qos', 'fan', 'lean', 'runs', 'rtt_median_us', 'best_rtt_median_us', 'rtt_p99_us',
            'steps_per_s', 'ping_cpu_us_per_step', 'pong_cpu_us_per_step', 'resent', 'error']), flush=True)

    if 'flood' in args.parts:
        nf = 5000 if args.quick else 20000
        rows = [run_flood(w, nf, env, lean) for w, lean in
                (('spin_once', False), ('spin_once', True), ('events', True), ('waitset', False), ('take', False))]
        out['flood'] = rows
        print('## one-way flood\n' + _fmt_table(rows, ['waiter', 'lean', 'published', 'publish_us', 'received',
                                                       'msgs_per_s', 'cpu_s', 'error']), flush=True)

    if 'graph' in args.parts:
        rows = []
        gvariants = [('spin_once', False, False), ('spin_once', True, False), ('events', True, False),
                     ('waitset', False, False), ('waitset', False, True), ('events', True, True),
                     ('events_spin', True, True)]
        if args.graph_variants:
            gvariants = [gv for gv in gvariants if gv[0] in args.graph_variants]
        for rep in range(args.repeat):
            for waiter, lean, ahead in gvariants:
                r = run_graph(waiter, args.agents, n, warmup, env, lean, ahead)
                r['rep'] = rep
                rows.append(r)
                print(_fmt_table([r], gcols := ['waiter', 'lean', 'leader_ahead', 'agents', 'step_median_us',
                                                'step_p99_us', 'steps_per_s', 'realtime_factor',
                                                'plant_cpu_us_per_step', 'others_cpu_us_per_step', 'rcs',
                                                'error']), flush=True)
        out['graph'] = rows
        print('## graph lockstep (plant + leader + agents, 1 ms steps)\n' + _fmt_table(rows, gcols), flush=True)

    if 'signals' in args.parts:
        rows = []
        for waiter in ('spin', 'spin_once', 'busy', 'waitset', 'waitset_nogc', 'events', 'events_spin'):
            for sig in (signal.SIGINT, signal.SIGTERM):
                rows.append(run_signal(waiter, sig, False, env))
        for sig in (signal.SIGINT, signal.SIGTERM):
            rows.append(run_signal('spin', sig, True, env))
        out['signals'] = rows
        print('## signals\n' + _fmt_table(rows, ['waiter', 'naive', 'signal', 'exit_code', 'exit_s',
                                                 'stderr_last', 'error']), flush=True)

    out['loadavg_after'] = os.getloadavg()
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(out, f, indent=1)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--role', default='orchestrate',
                    choices=['orchestrate', 'pong', 'ping', 'flood_sub', 'flood_pub', 'micro', 'blocked',
                             'graph_plant', 'graph_leader', 'graph_agent'])
    ap.add_argument('--waiter', default='spin_once', choices=[*WAITERS, *BLOCKED_ONLY])
    ap.add_argument('--waiters', nargs='+', default=list(WAITERS), choices=WAITERS)
    ap.add_argument('--qos', default='reliable', choices=['reliable', 'best_effort'])
    ap.add_argument('--fan', type=int, default=1)
    ap.add_argument('--fans', type=int, nargs='*', default=[3])
    ap.add_argument('--id', type=int, default=0)
    ap.add_argument('--n', type=int, default=3000)
    ap.add_argument('--warmup', type=int, default=200)
    ap.add_argument('--seconds', type=float, default=30)
    ap.add_argument('--naive', action='store_true')
    ap.add_argument('--lean', action='store_true', help='nodes without parameter services and rosout')
    ap.add_argument('--quick', action='store_true')
    ap.add_argument('--repeat', type=int, default=3, help='ping-pong repetitions per variant')
    ap.add_argument('--domain', type=int, default=None)
    ap.add_argument('--parts', nargs='+', default=['micro', 'pingpong', 'flood', 'graph', 'signals'],
                    choices=['micro', 'pingpong', 'flood', 'graph', 'signals'])
    ap.add_argument('--agents', type=int, default=3, help='agents in the graph part')
    ap.add_argument('--graph-variants', nargs='*', default=None, choices=WAITERS,
                    help='only these waiters in the graph part')
    ap.add_argument('--depth', type=int, default=5, help='QoS depth in the graph part')
    ap.add_argument('--leader-ahead', action='store_true', help='leader publishes step k+1 on clock k')
    ap.add_argument('--json', default=None, help='write all results to this JSON file')
    args = ap.parse_args(argv)
    if args.domain is not None and not 10 <= args.domain <= 99:
        ap.error('--domain must be in 10..99')
    return {'orchestrate': orchestrate, 'pong': role_pong, 'ping': role_ping, 'flood_sub': role_flood_sub,
            'flood_pub': role_flood_pub, 'micro': role_micro, 'blocked': role_blocked,
            'graph_plant': role_graph_plant, 'graph_leader': role_graph_leader,
            'graph_agent': role_graph_agent}[args.role](args)


if __name__ == '__main__':
    sys.exit(main())
