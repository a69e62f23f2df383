"""Simulated plant node: the agents' true dynamics, faults and disturbances; owns /clock.

Publishes /clock, /agent_<id>/pose, /agent_<id>/twist (and ground truth on /plant/agent_<id>/truth,
which no controller subscribes to); applies /agent_<id>/wrench.

Lockstep (default): for step k it publishes /clock = t_k and every agent's state at t_k, waits
until every agent's wrench stamped t_k has arrived, integrates to t_{k+1}, and goes on. A wrench
missing after ``wrench_timeout`` [s] wall time is applied as zero, counted and warned about;
after ``lost_after`` such timeouts in a row the plant stops waiting for that agent (zero wrench,
a missed step each step) until a wrench of it arrives again, so a dead agent costs the others
``lost_after * wrench_timeout`` once, not ``wrench_timeout`` every step.
``realtime:=true``: integrates on a wall-clock timer (``integration_period`` <= 1 ms) exactly the
wall time elapsed since the last tick, in RKMK4 substeps of at most ``max_substep``; publishes the
states stamped with the system clock (``epoch + t``) every ``publish_period``; applies each agent's
latest wrench (zero-order hold; zero before the first one and after ``wrench_timeout`` of silence).
No /clock in real time. See :mod:`geonn_ros.realtime`.
Plant realism (the scenario's ``plant.noise.*``, ``plant.u_limit``, ``plant.*_delay_steps``,
docs/DESIGN.md section 5.8): /agent_<id>/pose|twist carry the *measured* state
(:meth:`geonn_ros.sim.Plant.measure`), the wrenches are applied delayed and saturated
(:class:`geonn_ros.realism.PlantRealism`); the true state stays here (truth topic, and the run's
headline metrics, :class:`geonn_ros.lockstep.GroundTruth`, in the summary's ``truth_metrics``).
Real time: delays count publish periods (output: published samples; input: ``d * publish_period``
of wall time).
Fault and disturbance events (docs/DESIGN.md section 5.9): the scenario's ``faults:`` and the ones
set live through the two writable parameters ``fault`` (``ros2 param set /plant fault '{agent: 2,
axes: [0, 4], efficiency: 0.2}'``) and ``disturbance`` (``ros2 param set /plant disturbance
'{agent: 2, scale: 3}'``; a bad value is refused with the reason) take effect at a step boundary
(:meth:`geonn_ros.sim.Plant.boundary`, :meth:`~geonn_ros.sim.Plant.delivered`) and are published
then on /plant/events.
The node is the shared pieces (:class:`PlantNode`: parameters, plant model and realism, events,
state publishing, the graph gate, the summary's common keys) and one of two drivers, chosen once
by ``realtime``: :class:`LockstepDriver` (/clock, the barrier, the timeouts and the lost-agent
logic of :class:`geonn_ros.lockstep.WrenchBarrier`) or :class:`RealtimeDriver` (the tick timer,
:func:`geonn_ros.realtime.integrate_elapsed`, :class:`~geonn_ros.realtime.WrenchHold`); they wire
topics and timers to that pure logic.
The summary's ``degraded`` section counts what makes a run not a clean lockstep run.
"""
from __future__ import annotations

import json
import time

import numpy as np
from geometry_msgs.msg import PoseStamped, TwistStamped, WrenchStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock as RclClock
from rclpy.clock import ClockType
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, String

import msg_adapters as ma
from msg_adapters import cdr

from .. import topics
from ..errors import EXIT_FAILURE, one_line
from ..exiting import exit_now
from ..faults import MAX_SCALE, FaultError, check_event, event_json, parse_request, when_live
from ..groups.so3 import quat_from_rot
from ..lockstep import OK, WARN, GroundTruth, WrenchBarrier
from ..model import step_rkmk4
from ..realtime import (
    MAX_SUBSTEP_S,
    TIMING_NOT_DEGRADATION,
    CpuWait,
    PublishGrid,
    TickStats,
    WrenchHold,
    integrate_elapsed,
)
from ..sim import Plant, step_count, step_time
from ..units import NS_PER_S, NS_PER_S_FLOAT
from .common import (
    EVENTS_QOS,
    LOCKSTEP_PUB_QOS,
    LOCKSTEP_QOS,
    STATUS_QOS,
    ManagedNode,
    NodeConfigError,
    Throttle,
    declare,
    declare_scenario,
    declare_sched_priority,
    default_config_path,
    duplicate_publishers,
    run_node,
)

#: the plant's writable parameters and the kind of event each takes (docs/DESIGN.md section 5.9)
PARAM_KINDS = {topics.PLANT_FAULT_PARAM: 'fault', topics.PLANT_DISTURBANCE_PARAM: 'disturbance'}
#: [ns] real time: the scenario's t = 0 lies this far after the plant publishes it on /plant/epoch
#: (time for the message to reach the leader and the agents)
EPOCH_LEAD_NS = 200_000_000


class PlantNode(ManagedNode):
    """The pieces both drivers share: parameters, the plant model and its realism, the event
    parameters and their announcements, the state and truth publishers, the wrench decoding, the
    graph gate, divergence and the run's end. ``self.driver`` (:class:`LockstepDriver` or
    :class:`RealtimeDriver`, chosen once by the ``realtime`` parameter) steps it."""

    def __init__(self):
        super().__init__('plant')
        config = declare(self, 'config', default_config_path(), 'scenario YAML (ROS params format)', read_only=True)
        realtime = declare(self, 'realtime', False, 'step on a wall-clock timer instead of lockstep',
                           read_only=True)
        driver_cls = RealtimeDriver if realtime else LockstepDriver      # the one place the mode is read
        self.wrench_timeout = declare(self, 'wrench_timeout', driver_cls.WRENCH_TIMEOUT,
                                      'lockstep: apply zero after waiting this long for a wrench; real time: '
                                      'apply zero after this long without a new wrench [s]', 0.001, 3600.0)
        self.integration_period = declare(self, 'integration_period', 0.001, 'real time: integration timer '
                                          'period [s] (<= 1 ms)', 1e-5, 0.001, read_only=True)
        self.max_substep = declare(self, 'max_substep', MAX_SUBSTEP_S, 'real time: longest RKMK4 substep [s]',
                                   1e-6, MAX_SUBSTEP_S, read_only=True)
        self.publish_period = declare(self, 'publish_period', 0.005, 'real time: publish the states every '
                                      'this long [s] (default: the agents\' 200 Hz)', 1e-4, 10.0, read_only=True)
        self.lost_after = declare(self, 'lost_after', 3, 'lockstep: stop waiting for an agent after this many '
                                  'wrench timeouts in a row, until it answers again', 1, 1000000)
        self.startup_timeout = declare(self, 'startup_timeout', 60.0, 'wait this long for the graph [s]', 0.1, 3600.0)
        self.first_wrench_timeout = declare(self, 'first_wrench_timeout', 10.0, 'lockstep: step 0 waits this long '
                                            'for a wrench (>= wrench_timeout): a state sent as discovery '
                                            'completes can come only with the reliable repair [s]', 0.001, 3600.0)
        self.summary_out = declare(self, 'summary_out', '', 'write the run summary JSON here on exit')
        self.extra_readers = declare(self, 'extra_readers', 0, 'readers beyond the agents (a recorder) that must '
                                     'have matched each state and /clock writer before step 0', 0, 100)
        self.truth_every = declare(self, 'truth_every', 10, 'publish ground truth every n steps', 1, 100000)
        # the writable parameters (docs/DESIGN.md section 5.9): each value set is a fault / disturbance event
        fault = declare(self, topics.PLANT_FAULT_PARAM, '', 'inject an actuator fault while the run goes on: a '
                        'YAML/JSON mapping {agent: 2, axes: [0, 4], efficiency: 0.2, at: T, ramp: R, duration: D} '
                        '(at: default the next step boundary); applied at a step boundary, published on '
                        f'{topics.PLANT_EVENTS}; a bad value is refused with the reason', read_only=False)
        disturbance = declare(self, topics.PLANT_DISTURBANCE_PARAM, '', 'scale an agent\'s disturbance while the '
                              'run goes on: a YAML/JSON mapping {agent: 2, scale: 3, axes: [3, 4, 5], at: T, ramp: '
                              'R, duration: D} ' f'(scale in [0, {MAX_SCALE:g}]; axes: default all six; at: default '
                              'the next step boundary); applied at a step boundary, published on '
                              f'{topics.PLANT_EVENTS}; a bad value is refused with the reason', read_only=False)
        self.sched_priority = declare_sched_priority(self, realtime)
        self.scenario = sc = declare_scenario(self, config)
        self.ids = sc.agent_ids
        self.plant = Plant(sc, self.ids)
        self.truth = GroundTruth(sc, self.ids) if self.plant.realism.active else None   # else: the agents' metrics
        self.dt_ns = sc.dt_ns
        self.n_steps = step_count(sc.duration, sc.dt_ns)
        self.driver = driver_cls(self)
        self.starting('loading kernels')
        self._warm_up(sc)
        self.duplicate_publishers = []
        self._throttle = Throttle()
        self.done_future = Future()
        self.started = None
        self.ended = None                                 # perf_counter at the run's last step
        self.window = [None, None]                        # [s] CLOCK_MONOTONIC at the first and the last step
        self._wrench_topics = [topics.agent_wrench(i) for i in self.ids]
        self._ready_since = None
        self._wait_timer = None
        self.pub_events = None
        self._announced = []                              # (event, step, t) as published on /plant/events
        for name, value in ((topics.PLANT_FAULT_PARAM, fault), (topics.PLANT_DISTURBANCE_PARAM, disturbance)):
            if value:                                     # `-p fault:=...` at start: a request before step 0
                answer = self._request_event(value, PARAM_KINDS[name])
                if not answer.successful:
                    raise NodeConfigError(f'plant: parameter `{name}` rejected: {answer.reason}')
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _warm_up(self, sc):
        """First calls of the compiled kernels load them (~0.1 s each): call every one a step or a
        real-time tick calls (integration, realism, ground truth, the state and truth messages) now,
        on throwaway copies, so the first ticks after t = 0 cost what the others do."""
        p = Plant(sc, self.ids)
        u = np.zeros((len(self.ids), 6))
        step_rkmk4(p.model, 0.0, 1e-3, p.g, p.xi, u, 1)
        self.driver.warm_up_realism(p, u)
        g, xi = p.measure(0)
        cdr.pose_stamped_to_cdr(g[0], 0)
        cdr.twist_stamped_to_cdr(xi[0], 0, 'warm_up')
        cdr.wrench_stamped_cdr(cdr.wrench_stamped_to_cdr(u[0], 0))
        truth_rows(p, 0.0)
        np.isfinite(p.g).all(axis=(1, 2)) & np.isfinite(p.xi).all(axis=1)
        if self.truth is not None:
            self.driver.warm_up_truth(GroundTruth(sc, self.ids), p, u)

    def configure(self):
        self.driver.configure()                           # /clock (lockstep) or /plant/epoch (real time)
        self.pub_pose, self.pub_twist, self.pub_truth, self.sub_wrench = [], [], [], []
        for i in self.ids:
            self.pub_pose.append(self.create_publisher(PoseStamped, topics.agent_pose(i), LOCKSTEP_PUB_QOS))
            self.pub_twist.append(self.create_publisher(TwistStamped, topics.agent_twist(i), LOCKSTEP_PUB_QOS))
            self.pub_truth.append(self.create_publisher(Float64MultiArray, topics.plant_truth(i), LOCKSTEP_PUB_QOS))
            self.sub_wrench.append(self.create_subscription(WrenchStamped, topics.agent_wrench(i),
                                                            self._wrench_cb(len(self.pub_pose) - 1), LOCKSTEP_QOS,
                                                            raw=True))   # decoded by msg_adapters.cdr
        self.pub_events = self.create_publisher(String, topics.PLANT_EVENTS, EVENTS_QOS)
        self.create_timer(0.5, self._check_publishers, clock=RclClock(clock_type=ClockType.STEADY_TIME))

    def activate(self):
        """The first activation starts the run (graph gate, then step 0); a later one resumes it."""
        if self.started is None:
            if self._wait_timer is None:
                self._t_activated = time.monotonic()
                self._wait_timer = self.create_timer(0.05, self._wait_for_graph)
        else:
            self.driver.resume()

    def deactivate(self):
        """Lockstep: pause after the step in progress. Real time cannot pause: the run ends."""
        if self.started is None:
            if self._wait_timer is not None:
                self._wait_timer.cancel()
                self._wait_timer = None
        else:
            self.driver.deactivate()

    # --- start-up -----------------------------------------------------------------------
    def _graph_ready(self) -> bool:
        n = len(self.ids)
        for idx, i in enumerate(self.ids):
            # matched by this node's own readers and writers, not only seen in the graph: a message
            # sent before its pair has matched is lost (volatile QoS)
            readers = 1 + self.extra_readers
            if self.sub_wrench[idx].get_publisher_count() < 1 or self.pub_pose[idx].get_subscription_count() < readers \
                    or self.pub_twist[idx].get_subscription_count() < readers:
                return False
        return (self.count_publishers(topics.LEADER_POSE) >= 1 and self.count_subscribers(topics.LEADER_ACCEL) >= n
                and self.driver.graph_ready())

    def _wait_for_graph(self):
        now = time.monotonic()
        if self._graph_ready():
            if self._ready_since is None:
                self._ready_since = now
            elif now - self._ready_since > 0.5:          # let the other pairs finish matching too
                self._wait_timer.cancel()
                self.get_logger().info(f'graph up: leader and agents {self.ids}; {self.n_steps} steps of '
                                       f'{self.dt_ns / 1e6:g} ms {self.driver.MODE_TEXT}')
                self.started = time.perf_counter()
                self.window[0] = time.monotonic()
                self._check_publishers()
                self.driver.start()
        else:
            self._ready_since = None
            if now - self._t_activated > self.startup_timeout:
                self.get_logger().error(f'graph not up after {self.startup_timeout} s '
                                        '(need the leader and every agent); giving up')
                self.exit_code = EXIT_FAILURE
                self._finish_run()

    # --- fault and disturbance events (docs/DESIGN.md section 5.9) ---------------------
    def _on_set_parameters(self, params) -> SetParametersResult:
        """``ros2 param set /plant fault '{agent: 2, axes: [0, 4], efficiency: 0.2}'`` (or ``disturbance
        '{agent: 2, scale: 3}'``): an event, accepted (applied at a step boundary) or refused with the
        reason. Every other parameter is read-only (ROS refuses it before this callback)."""
        for p in params:
            if p.name in PARAM_KINDS:
                return self._request_event(p.value, PARAM_KINDS[p.name])
        return SetParametersResult(successful=True)

    def _request_event(self, text, kind: str) -> SetParametersResult:
        try:
            raw = parse_request(text, kind)
            ev = check_event(raw, self.ids, source='live', need_t=False)
        except FaultError as exc:
            return SetParametersResult(successful=False, reason=one_line(f'refused: {exc}'))
        if self.done_future.done():
            return SetParametersResult(successful=False, reason='refused: the run has ended')
        ev, why = when_live(ev, raw.get('t') is not None, self.driver.next_boundary(), self.scenario.duration,
                            'step boundary')
        if why:
            return SetParametersResult(successful=False, reason=f'refused: {why}')
        self.plant.faults.add(ev)
        self.get_logger().info(f'{kind} event accepted: {ev.describe()}')
        return SetParametersResult(successful=True, reason=f'accepted: {ev.describe()}; applied at the first step '
                                   f'boundary at or after it, published on {topics.PLANT_EVENTS}')

    def _announce_faults(self, t: float, step) -> None:
        """Publish the events that take effect at this step boundary (t [s]; step: lockstep k, else None)."""
        for ev in self.plant.boundary(t):
            self._announced.append((ev, step, t))
            self.get_logger().info(f't={t:.6f} s: {ev.kind} event applied: {ev.describe()}')
            if self.pub_events is not None:
                self.pub_events.publish(String(data=event_json(ev, step=step, applied_t=t)))

    def _events_summary(self) -> dict:
        """``events``: every fault and disturbance event that took effect (with its step); ``live_events``:
        how many were set while the run went on (not in the scenario's ``faults:``)."""
        if not self._announced:
            return {}
        return {'events': [{**ev.to_dict(), 'step': k, 'applied_t': t} for ev, k, t in self._announced],
                'live_events': sum(1 for ev, _, _ in self._announced if ev.source == 'live')}

    # --- states and wrenches ------------------------------------------------------------
    def _publish_states(self, k, stamp):
        """The measured state of sample k (the true one on the ideal plant) on /agent_<id>/pose|twist."""
        g, xi = self.plant.measure(k)
        for idx, i in enumerate(self.ids):
            self.pub_pose[idx].publish(cdr.pose_stamped_to_cdr(g[idx], stamp))
            self.pub_twist[idx].publish(cdr.twist_stamped_to_cdr(xi[idx], stamp, f'agent_{i}'))

    def _publish_truth(self, t):
        """topics.TRUTH_LAYOUT: t, d, E, inertia, and the true pose (position, quaternion x y z w) and twist."""
        for idx, row in enumerate(truth_rows(self.plant, t)):
            self.pub_truth[idx].publish(Float64MultiArray(data=row))

    def _wrench_cb(self, idx):
        barrier, offer = self.driver.barrier, self.driver.offer

        def cb(data):
            try:
                stamp, u = cdr.wrench_stamped_cdr(data)
            except (ma.AdapterError, ValueError) as exc:
                try:
                    stamp = cdr.stamp_cdr(data)
                except (ma.AdapterError, ValueError) as exc2:   # no step to apply it to: dropped, counted
                    barrier.rejected_wrenches[idx] += 1          # degraded, like an unusable payload
                    self._log('rejected', f'agent_{self.ids[idx]}: dropped a wrench with an unreadable stamp ({exc2})')
                    return
                self._log('rejected', f'agent_{self.ids[idx]}: rejected wrench ({exc}); applying zero')
                u = None
            offer(idx, stamp, u)
        return cb

    def _log(self, key, text, level=WARN):
        """At most once a second per key (:class:`~geonn_ros.nodes.common.Throttle`)."""
        if self._throttle.due(key):
            if level == OK:                               # one call site per severity (rclpy requires it)
                self.get_logger().info(text)
            else:
                self.get_logger().warning(text)

    def _flush_events(self):
        barrier = self.driver.barrier
        for level, key, text in barrier.events:
            if key is None and level == OK:               # rare (lost / answers again): always logged
                self.get_logger().info(text)
            elif key is None:
                self.get_logger().warning(text)
            else:
                self._log(key, text, level)
        barrier.events.clear()

    def _check_publishers(self):
        for topic in duplicate_publishers(self, self._wrench_topics, self.duplicate_publishers):
            self.get_logger().error(f'{topic} has {self.count_publishers(topic)} publishers (expected 1): '
                                    'another graph or a rogue node in this domain; the run is degraded')

    # --- the run's end ------------------------------------------------------------------
    def _diverged(self) -> bool:
        """A non-finite state (the closed loop blew up) ends the run with status 1; no NaN is published."""
        ok = np.isfinite(self.plant.g).all(axis=(1, 2)) & np.isfinite(self.plant.xi).all(axis=1)
        if ok.all():
            return False
        bad = [i for i, good in zip(self.ids, ok) if not good]
        self.get_logger().error(f't={self.driver.t_s():.6f} s: the state of agents {bad} is not '
                                'finite (the closed loop diverged); stopping the run')
        self.diverged = bad
        self.exit_code = EXIT_FAILURE
        self._finish_run()
        return True

    def _finish_run(self):
        if self.started is not None and self.ended is None:
            self.ended = time.perf_counter()              # the exit's flush (up to seconds of acks) is not stepping
            self.window[1] = time.monotonic()
        for timer in (*self.driver.timers(), self._wait_timer):
            if timer is not None:
                timer.cancel()
        if not self.done_future.done():
            self.done_future.set_result(True)

    def summary(self) -> dict:
        """Run figures; ``degraded`` holds the counts that make a run not a clean lockstep run."""
        wall = ((self.ended or time.perf_counter()) - self.started) if self.started is not None else 0.0
        return self.driver.summary(wall)

    def _common_summary(self, counts: dict) -> dict:
        """The keys both drivers' summaries end with (in this order)."""
        return {'diverged': [int(i) for i in getattr(self, 'diverged', [])],
                'rejected_wrenches': counts['rejected_wrenches'], **self._truth_summary(), **self._events_summary()}

    def _truth_summary(self) -> dict:
        """With plant realism: ``truth_metrics``, the agents' metrics on the true state (GroundTruth)."""
        return {'truth_metrics': self.truth.agents()} if self.truth is not None else {}

    def finish(self):
        s = self.summary()
        if self.summary_out:
            with open(self.summary_out, 'w') as f:
                json.dump(s, f)
        self.get_logger().info(f'{s["steps"]} steps, {s["wall_s"]:.2f} s wall '
                               f'({s["realtime_factor"] or 0:.3f}x real time), missed {s["missed_steps"]}')


class LockstepDriver:
    """Lockstep (the default): step k publishes /clock = t_k and the states, waits at the wrench
    barrier (:class:`geonn_ros.lockstep.WrenchBarrier`) for every agent's wrench stamped t_k (or its
    timeout), integrates one ``dt`` and takes step k + 1; a deactivation pauses after the step."""

    WRENCH_TIMEOUT = 2.0                                  # [s] the ``wrench_timeout`` default
    MODE_TEXT = 'in lockstep'

    def __init__(self, node: PlantNode):
        self.node = node
        self.barrier = WrenchBarrier(node.ids, node.wrench_timeout, node.lost_after, node.first_wrench_timeout)
        self.k = 0
        self.paused = False
        self.pub_clock = self._timeout_timer = None

    def warm_up_realism(self, p: Plant, u) -> None:
        p.realism.apply(u)

    def warm_up_truth(self, truth: GroundTruth, p: Plant, u) -> None:
        truth.step(0, p.g, p.xi, u)

    def configure(self) -> None:
        self.pub_clock = self.node.create_publisher(Clock, topics.CLOCK, LOCKSTEP_PUB_QOS)

    def graph_ready(self) -> bool:
        """The leader's /clock reader and the extra ones (a recorder) matched. Counted readers alone
        are not enough: any other /clock reader (a probe, `ros2 bag record`) could stand in for the
        leader, which would then miss /clock 0 (volatile) and cost every agent step 0."""
        readers = self.node.get_subscriptions_info_by_topic(topics.CLOCK)
        leader = any(e.node_name == topics.LEADER_NODE for e in readers)
        return leader and self.pub_clock.get_subscription_count() >= 1 + self.node.extra_readers

    def start(self) -> None:
        self._timeout_timer = self.node.create_timer(min(0.05, self.node.wrench_timeout / 4), self._check_timeout)
        self._publish_step()

    def timers(self) -> tuple:
        return (self._timeout_timer,)

    def t_s(self) -> float:
        """[s] the scenario time of step k (for log lines)."""
        return self.k * self.node.dt_ns / NS_PER_S_FLOAT

    def next_boundary(self) -> float:
        """[s] the first step boundary whose state is not published yet."""
        return step_time(self.k + 1, self.node.dt_ns) if self.node.started is not None else 0.0

    def resume(self) -> None:
        if self.paused:
            self.paused = False
            self.node.get_logger().info(f'active again: resuming at t={self.t_s():.6f} s')
            self._publish_step()

    def deactivate(self) -> None:
        self.node.get_logger().info('deactivated: pausing after the step in progress')

    def offer(self, idx: int, stamp: int, u) -> None:
        node, barrier = self.node, self.barrier
        complete = barrier.offer(idx, stamp, u, time.monotonic())
        if barrier.events:
            node._flush_events()
        if complete:
            self._advance()

    def _publish_step(self):
        node = self.node
        k, stamp = self.k, self.k * node.dt_ns
        if node.plant.faults:
            node._announce_faults(step_time(k, node.dt_ns), k)
        self.pub_clock.publish(cdr.clock_to_cdr(stamp))          # serialized here: no message object per step
        node._publish_states(k, stamp)
        if k % node.truth_every == 0:
            node._publish_truth(step_time(k, node.dt_ns))
        self.barrier.open(stamp, time.monotonic())

    def _check_timeout(self):
        node = self.node
        if node.done_future.done():
            return
        if self.barrier.timed_out(time.monotonic()):
            node.get_logger().warning(f't={self.t_s():.6f} s: no wrench from agents '
                                      f'{self.barrier.missing()} within {node.wrench_timeout} s; applying zero '
                                      'and going on', throttle_duration_sec=2.0)
            node._flush_events()
            self._advance()

    def _advance(self):
        node = self.node
        u = self.barrier.close()
        t = step_time(self.k, node.dt_ns)
        if node.truth is not None:                        # true state of step k, the commanded wrenches
            node.truth.step(self.k, node.plant.g, node.plant.xi, u)
        node.plant.advance(t, node.scenario.dt, u)        # applied: delayed, saturated (realism)
        self.k += 1
        if node._diverged():
            return
        if self.k >= node.n_steps:
            node._finish_run()
        elif not node.active:
            self.paused = True                            # deactivated: the next step waits for activate
        else:
            self._publish_step()

    def summary(self, wall: float) -> dict:
        node = self.node
        steps = self.k
        sim_s = steps * node.dt_ns / NS_PER_S_FLOAT
        b = self.barrier
        counts = b.counts()
        missed = b.zero_wrench_steps
        return {'mode': 'lockstep', 'steps': steps, 'steps_planned': node.n_steps,
                'sim_s': sim_s, 'wall_s': wall, 'realtime_factor': sim_s / wall if wall > 0 else None,
                'stepping_monotonic_s': list(node.window),   # system-wide clock: other processes' CPU over it
                'achieved_rate_hz': steps / wall if wall > 0 else None,
                'missed_steps': {str(i): int(n) for i, n in zip(node.ids, missed)},
                **node._common_summary(counts),
                'degraded': {**counts, 'duplicate_publishers': list(node.duplicate_publishers)}}


class RealtimeDriver:
    """``realtime:=true``: a wall-clock timer (``integration_period``) integrates exactly the wall
    time elapsed since the last tick (:func:`geonn_ros.realtime.integrate_elapsed`), on each agent's
    held wrench (:class:`geonn_ros.realtime.WrenchHold`), and publishes the states stamped
    ``epoch + t`` on the publish grid; no /clock; a deactivation ends the run."""

    WRENCH_TIMEOUT = 0.1                                  # [s] the ``wrench_timeout`` default
    MODE_TEXT = 'in real time'

    def __init__(self, node: PlantNode):
        self.node = node
        sc = node.scenario
        self.barrier = WrenchHold(node.ids, int(round(node.wrench_timeout * NS_PER_S)))
        self.rt_ticks = TickStats(int(round(node.integration_period * NS_PER_S)), CpuWait())
        self.grid = PublishGrid(int(round(node.publish_period * NS_PER_S)))
        self.max_substep_ns = int(round(node.max_substep * NS_PER_S))
        self.end_ns = int(round(sc.duration * NS_PER_S))
        self.t_ns = 0                                     # scenario time of the state [ns]
        self.epoch = None                                 # scenario time origin [ns, system clock]
        self.steady_at_epoch = None                       # [ns] the epoch on CLOCK_MONOTONIC
        self.integrated_substeps = 0
        self._u_held = np.zeros((len(node.ids), 6))       # the commanded wrenches held at the last tick
        self._input_delay_ns = sc.realism.input_delay_steps * self.grid.period_ns
        self.pub_epoch = self._timer = None

    def warm_up_realism(self, p: Plant, u) -> None:
        p.realism.apply_at(0, u, 0)

    def warm_up_truth(self, truth: GroundTruth, p: Plant, u) -> None:
        truth.sample(1_000_000, p.g, p.xi, u)

    def configure(self) -> None:
        # the nodes run on the system clock (stamps epoch + t); nothing needs /clock
        self.pub_epoch = self.node.create_publisher(Clock, topics.PLANT_EPOCH, STATUS_QOS)

    def graph_ready(self) -> bool:
        return True

    def start(self) -> None:
        # t = 0 a little from now, for the leader and the agents (latched: late joiners get it)
        self.epoch = time.time_ns() + EPOCH_LEAD_NS
        self.pub_epoch.publish(ma.ns_to_clock(self.epoch))
        self.steady_at_epoch = time.monotonic_ns() - (time.time_ns() - self.epoch)
        self._timer = self.node.create_timer(self.node.integration_period, self.tick,
                                             clock=RclClock(clock_type=ClockType.STEADY_TIME))

    def timers(self) -> tuple:
        return (self._timer,)

    def t_s(self) -> float:
        """[s] the scenario time of the state (for log lines)."""
        return self.t_ns / NS_PER_S

    def next_boundary(self) -> float:
        """[s] the next tick's start."""
        return self.t_ns / NS_PER_S

    def resume(self) -> None:
        """Never paused: a deactivation ended the run."""

    def deactivate(self) -> None:
        self.node.get_logger().warning('deactivated: a real-time run cannot pause; it ends here')
        self.node._finish_run()

    def offer(self, idx: int, stamp: int, u) -> None:
        if self.epoch is not None:                        # before the start: no wrench to hold yet
            self.barrier.offer(idx, stamp, u, time.time_ns())
            if self.barrier.events:
                self.node._flush_events()

    def tick(self):
        """Integrate exactly the wall time since the last tick (<= max_substep substeps), publish on the grid."""
        node = self.node
        now = time.monotonic_ns()
        target = min(now - self.steady_at_epoch, self.end_ns)
        if target < 0:
            return                                        # before the run's epoch
        self.rt_ticks.tick(now)
        if target > self.t_ns:
            u = self.barrier.wrenches(self.epoch + target)    # held at the tick over [t, target]
            if self.barrier.events:
                node._flush_events()
            p = node.plant
            self._u_held = u.copy() if node.truth is not None else u
            u = p.realism.apply_at(target, u, self._input_delay_ns)   # delayed, saturated (realism)
            t = self.t_ns / NS_PER_S
            if p.faults:                                  # events: M(t), s(t) held over the tick (section 5.9)
                node._announce_faults(t, None)
                u = p.delivered(t, u)
            p.g, p.xi, n = integrate_elapsed(p.model, self.t_ns, target, p.g, p.xi, u, self.max_substep_ns)
            self.integrated_substeps += n
            self.t_ns = target
            if node._diverged():
                return
        if self.grid.due(self.t_ns):
            self._publish_states()
        if self.t_ns >= self.end_ns:
            node._finish_run()

    def _publish_states(self):
        node = self.node
        n = self.grid.published - 1                       # sample n: noise and output delay by n
        node._publish_states(n, self.epoch + self.t_ns)
        if node.truth is not None:
            node.truth.sample(self.t_ns, node.plant.g, node.plant.xi, self._u_held)
        if n % node.truth_every == 0:
            node._publish_truth(self.t_ns / NS_PER_S)

    def summary(self, wall: float) -> dict:
        """The integration timer's jitter (tick lateness), achieved integration and publish rates,
        the wrench hold's counts. ``missed_steps``: ticks applied as zero after a wrench timeout."""
        node = self.node
        c = self.barrier.counts()
        sim_s = self.t_ns / NS_PER_S
        ticks = self.rt_ticks
        if ticks.ticks:                                   # the run's wall time: epoch to the last tick
            wall = (ticks.last - self.steady_at_epoch) / NS_PER_S
        span = (ticks.last - ticks.start) / NS_PER_S if ticks.ticks > 1 else 0.0
        n_pub = self.grid.published
        timing = {**ticks.summary('tick_'),
                  'integration_rate_hz': round(self.integrated_substeps / span, 3) if span > 0 else None,
                  'substeps': self.integrated_substeps,
                  'publish_rate_hz': round((n_pub - 1) / span, 3) if span > 0 and n_pub > 1 else None,
                  'integration_period_ms': node.integration_period * 1e3,
                  'publish_period_ms': node.publish_period * 1e3}
        published = {topics.agent_pose(i): n_pub for i in node.ids}
        published.update({topics.agent_twist(i): n_pub for i in node.ids})
        published.update({topics.plant_truth(i): (n_pub + node.truth_every - 1) // node.truth_every
                          for i in node.ids})
        not_faults = (*TIMING_NOT_DEGRADATION, 'wrenches_received')
        return {'mode': 'realtime', 'steps': n_pub, 'steps_planned': node.n_steps, 'sim_s': sim_s, 'wall_s': wall,
                'realtime_factor': sim_s / wall if wall > 0 else None, 'achieved_rate_hz': timing['publish_rate_hz'],
                'missed_steps': c['zero_wrench_ticks'], 'timing': timing, 'published': published,
                'wrenches': c, **node._common_summary(c),
                'degraded': {**{k: v for k, v in c.items() if k not in not_faults},
                             'duplicate_publishers': list(node.duplicate_publishers)}}


def truth_rows(plant: Plant, t: float) -> list:
    """Each body's ground-truth row at time ``t`` (topics.TRUTH_LAYOUT): t, d, E, inertia, and the
    true pose (position, quaternion x y z w) and twist."""
    m = plant.model
    d, E, inertia = m.disturbance(t), plant.efficiency(t), m.inertia(t)   # E: with the fault events' multiplier
    rows = []
    for idx in range(len(plant.ids)):
        g = plant.g[idx]
        rows.append([t, *d[idx], *E[idx], *inertia[idx], *g[:3, 3], *quat_from_rot(g[:3, :3]), *plant.xi[idx]])
    return rows


def main(args=None):
    return run_node(lambda executor: PlantNode(), args, prog='plant')


if __name__ == '__main__':
    exit_now(main())                  # the teardown skipped once run_nodes deleted the participant
