"""Per-agent controller node: sees its own state and the leader's, publishes its wrench.

Subscribes /agent_<id>/pose, /agent_<id>/twist, /leader/pose|twist|accel (nothing else: no
/clock, the stamps gate a lockstep step); publishes /agent_<id>/wrench, /agent_<id>/monitor and
/diagnostics. Lockstep: it acts when its own state and the leader's of one stamp are all there,
and stamps the wrench with that time. Real time (``realtime:=true``): system time; its control
loop runs every ``control_period`` on its latest own state and the latest leader state, never
waiting, phase-locked to its state stream (a fresh own state releases the step once the period is
nearly over; a wall-clock fallback timer acts on the latest state if none came:
:class:`geonn_ros.realtime.ControlGate`), and stamps the wrench with its clock. It measures its
control rate, missed deadlines (steps later than one period past due), the latency from the receipt of the own state
acted on to the wrench publish, and the age of that state (clock at the tick minus its stamp),
on /diagnostics and in its summary (:class:`geonn_ros.realtime.ControlTiming`). A state older
than ``state_timeout`` is not acted on (no wrench: the plant's wrench timeout applies zero).
Bad input (non-finite, non-unit quaternion): zero wrench,
an ERROR on /diagnostics, no learning step; it recovers with the next good sample. Stamps are
input too: one too far ahead (of the newest stamp of its input streams in lockstep, of the
system clock in real time), stale, far behind or duplicated is rejected, counted
and logged (throttled), and a stream that went back is resynchronised (``stamp_tolerance``).
Gains events (docs/DESIGN.md section 5.9): the scenario's ``faults:`` entries of kind ``gains`` for
this agent and the ones set live through its one writable parameter ``gains`` (``ros2 param set
/agent_2 gains '{kp: 2.0, at: 1.5}'``; a gain its controller does not have, NaN or out of range is
refused with the reason) take effect at the first control step with t_k >= t and are published
then on /agent_<id>/events (std_msgs/String JSON, transient local).
What it decides lives in :mod:`geonn_ros.lockstep` (``AgentCore``, ``AgentSync``); this node
wires topics, parameters and timers to it.
"""
from __future__ import annotations

import json
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped, PoseStamped, TwistStamped, WrenchStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from std_msgs.msg import Float64MultiArray, String

import msg_adapters as ma
from msg_adapters import cdr

from .. import topics
from ..errors import one_line
from ..exiting import exit_now
from ..faults import FaultError, check_event, event_json, parse_request, when_live
from ..lockstep import ERROR, STREAMS, AgentCore, AgentSync
from ..realtime import ControlTiming, CpuWait
from ..units import NS_PER_S, NS_PER_S_FLOAT
from .common import (
    EVENTS_QOS,
    LOCKSTEP_PUB_QOS,
    LOCKSTEP_QOS,
    ManagedNode,
    NodeConfigError,
    PlantEpoch,
    Throttle,
    declare,
    declare_scenario,
    declare_sched_priority,
    default_config_path,
    duplicate_publishers,
    run_node,
)


class AgentNode(ManagedNode):
    """``name``, ``kwargs``: rclpy's (a container, nodes/container.py, names each agent and gives
    it its ``id`` and ``metrics_out`` as ``parameter_overrides``; alone it is ``agent``, renamed by
    ``-r __node:=agent_<i>``)."""

    def __init__(self, name: str = 'agent', **kwargs):
        super().__init__(name, **kwargs)
        self.id = declare(self, 'id', 0, 'agent id (must be in the config agent_ids)', 0, 100000, read_only=True)
        self.controller_name = declare(self, 'controller', 'nn', 'nn | pd', read_only=True)
        config = declare(self, 'config', default_config_path(), 'scenario YAML (ROS params format)', read_only=True)
        self.realtime = declare(self, 'realtime', False, 'act on a wall-clock timer on the latest states '
                                'instead of lockstep', read_only=True)
        self.control_period = declare(self, 'control_period', 0.005, 'real time: control timer period [s] '
                                      '(the controller\'s step)', 1e-4, 1.0, read_only=True)
        self.state_timeout = declare(self, 'state_timeout', 0.1, 'real time: do not act on a state older '
                                     'than this [s]', 1e-3, 3600.0)
        self.plant_epoch = PlantEpoch(self, self.realtime, 'the first state acted on')
        self.sched_priority = declare_sched_priority(self, self.realtime)
        self.monitor_every = declare(self, 'monitor_every', 10, 'publish monitor/diagnostics every n steps', 1, 100000)
        self.leader_timeout = declare(self, 'leader_timeout', 2.0, 'warn when the leader is silent this long [s]',
                                      0.01, 3600.0)
        self.stamp_tolerance = declare(self, 'stamp_tolerance', 1.0, 'reject input stamps more than this ahead of '
                                       'the clock (lockstep: the newest input stamp) or behind the newest of '
                                       'their stream [s] (>= (lead_steps + 1) dt)',
                                       1e-6, 3600.0, read_only=True)
        self.metrics_out = declare(self, 'metrics_out', '', 'write this agent\'s metrics JSON here on exit')
        # the one writable parameter (docs/DESIGN.md section 5.9): each value set is a gains event
        gains = declare(self, topics.AGENT_GAINS_PARAM, '', 'change this agent\'s controller gains while the run '
                        'goes on: a YAML/JSON mapping {kp: 2.0, A_diag: [...], k_d: K, k_w: K, lam: L, at: T} '
                        '(k_d, k_w, lam: nn.variant robust and adaptive; at: default the next control step); '
                        'applied at a control step, published on /agent_<id>/events; a bad value is refused '
                        'with the reason', read_only=False)
        if self.controller_name not in ('nn', 'pd'):
            raise NodeConfigError(f'agent: parameter `controller` must be nn or pd, got {self.controller_name!r}')
        self.scenario = sc = declare_scenario(self, config)
        if self.id not in sc.agent_ids:
            raise NodeConfigError(f'agent: parameter `id` = {self.id} is not an agent of {config} '
                                  f'(agent_ids: {sc.agent_ids})')
        # check_finite=False: every value comes through the msg_adapters.cdr decoders, which reject
        # non-finite numbers and non-unit quaternions (as an error string: a bad-input step)
        try:
            self.core = AgentCore(sc, self.controller_name, self.id, check_finite=False,
                                  dt=self.control_period if self.realtime else None)
        except FaultError as exc:                         # a scheduled gains event this controller does not take
            raise NodeConfigError(f'agent: {config}: a gains event does not fit the {self.controller_name} '
                                  f'controller: {exc}') from None
        self.starting('loading kernels')
        self._warm_up(sc)                                 # before the graph sees us (the plant waits for it)
        # lockstep: no /clock (a delivery per step saved); the input streams bound each other
        self.sync = AgentSync(self.realtime, int(round(self.stamp_tolerance * NS_PER_S_FLOAT)),
                              clock=time.time_ns if self.realtime else STREAMS)
        name = f'agent_{self.id}'
        self.frame = name
        self._waiting = (None, 0.0)                       # (pending stamp, since) for the watchdog
        self._throttle = Throttle()
        self.duplicate_publishers = []
        self.input_topics = [topics.agent_pose(self.id), topics.agent_twist(self.id), *topics.LEADER_TOPICS]
        self.published = dict.fromkeys((topics.agent_wrench(self.id), topics.agent_monitor(self.id),
                                        topics.DIAGNOSTICS), 0)
        if self.realtime:
            self.timing = ControlTiming(int(round(self.control_period * NS_PER_S)), cpu_wait=CpuWait())
            self.epoch = None
            self._latest = None                           # (stamp, own, lead, received [steady ns])
            self._rt_timing = {}
        self.pub_events = None
        self._announced = []                              # (event, step, t) as published on /agent_<id>/events
        self.published[topics.agent_events(self.id)] = 0
        if gains:                                         # `-p gains:=...` at start: a request before step 0
            answer = self._request_gains(gains)
            if not answer.successful:
                raise NodeConfigError(f'{name}: parameter `{topics.AGENT_GAINS_PARAM}` rejected: {answer.reason}')
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def configure(self):
        self.pub_wrench = self.create_publisher(WrenchStamped, topics.agent_wrench(self.id), LOCKSTEP_PUB_QOS)
        self.pub_monitor = self.create_publisher(Float64MultiArray, topics.agent_monitor(self.id), LOCKSTEP_PUB_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, LOCKSTEP_PUB_QOS)
        self.pub_events = self.create_publisher(String, topics.agent_events(self.id), EVENTS_QOS)
        # raw=True: the inputs are decoded straight from CDR (msg_adapters.cdr: same numbers and
        # checks as the message-object path, without building rclpy message objects each step)
        for from_leader, topic, kind, typ, conv in (
                (False, topics.agent_pose(self.id), 'pose', PoseStamped, cdr.pose_stamped_cdr),
                (False, topics.agent_twist(self.id), 'twist', TwistStamped, cdr.twist_stamped_cdr),
                (True, topics.LEADER_POSE, 'pose', PoseStamped, cdr.pose_stamped_cdr),
                (True, topics.LEADER_TWIST, 'twist', TwistStamped, cdr.twist_stamped_cdr),
                (True, topics.LEADER_ACCEL, 'accel', AccelStamped, cdr.accel_stamped_cdr)):
            self.create_subscription(typ, topic, self._input_cb(from_leader, kind, conv), LOCKSTEP_QOS, raw=True)
        self.plant_epoch.subscribe()
        if self.realtime:
            # the fallback timer (a quarter period: the deadline is checked with <= 25 % resolution)
            self.create_timer(self.control_period / 4, self._rt_tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        # wall (steady) clock: the watchdog must run while the states it watches for are missing
        self.create_timer(0.5, self._watchdog, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _warm_up(self, sc):
        """First calls of the compiled kernels load them (~0.1 s); do it on throwaway copies now,
        so the first lockstep step is as quick as the others (and within the plant's wrench_timeout)."""
        a = sc.agent(self.id)
        ma.pose_to_matrix(ma.matrix_to_pose_stamped(a.g0, 0))
        ma.twist_to_xi(ma.xi_to_twist_stamped(a.xi0, 0))
        ma.accel_to_dxi(ma.dxi_to_accel_stamped(a.xi0, 0))
        ma.u_to_wrench_stamped(a.xi0, 0)
        AgentCore.warm_up(sc, self.controller_name, self.id)

    # --- inputs ------------------------------------------------------------------------
    def _decode(self, data, conv):
        """(stamp [ns], value), or (stamp, error text) for bad content, or None if not even the
        header can be read (logged and dropped: there is no step to answer)."""
        try:
            return conv(data)
        except (ma.AdapterError, ValueError) as exc:
            try:
                return cdr.stamp_cdr(data), str(exc)
            except ma.AdapterError as exc2:
                self._log('unreadable', f'dropped an unreadable message: {exc2}')
                return None

    def _input_cb(self, from_leader: bool, kind, conv):
        """Hand one decoded input (own state or leader state) to the synchroniser; act on what is due."""
        sync = self.sync

        def cb(msg):
            if not self.active:
                return                                    # configured, not active: in the graph, not acting
            decoded = self._decode(msg, conv)
            if decoded is None:
                return
            due = sync.offer(from_leader, kind, decoded[0], decoded[1])
            if self.realtime:
                if due:
                    stamp, own, lead = due[-1]            # the newest complete own state
                    now = time.monotonic_ns()
                    self._latest = (stamp, own, lead, now)
                    if self.timing.ticks.on_state(now):   # the loop's phase follows the states
                        self._rt_act(by_state=True)
            else:
                for stamp, own, lead in due:
                    self._act(stamp, own, lead)
            if sync.rejection is not None:
                self._log('stamp', sync.rejection, warn=True)
        return cb

    # --- control -----------------------------------------------------------------------
    def _rt_tick(self):
        """Real time, the fallback timer: act on the latest state if no fresh one released the loop."""
        if self.timing.ticks.ticks:
            self.timing.cpu_wait.sample()                 # from the first control step on (CpuWait)
        if self.active and self.timing.ticks.on_timer(time.monotonic_ns()):
            self._rt_act(by_state=False)

    def _rt_act(self, by_state: bool):
        """Real time: act on the latest own and leader state, now; never wait."""
        timing = self.timing
        tick = time.monotonic_ns()
        latest = self._latest
        if latest is None:
            timing.no_state += 1
            return
        stamp, own, lead, received = latest
        now = time.time_ns()                              # the node's clock (system time in real time)
        age = now - stamp
        if age > self.state_timeout * NS_PER_S:           # the plant stopped (or stalled): nothing to control
            timing.stale_skipped += 1
            self._log('stale', f'latest state t={stamp / NS_PER_S_FLOAT:.6f} s is {age / 1e6:.1f} ms old '
                      '(> state_timeout '
                      f'{self.state_timeout * 1e3:g} ms): no wrench', warn=True)
            return
        timing.ticks.acted(tick, by_state, received)
        if self.epoch is None:
            self.epoch = self.plant_epoch.ns or stamp    # the plant's t = 0 (else this state is t = 0)
        self._act(stamp - self.epoch, own, lead, wrench_stamp=now)
        timing.acted_on(received, time.monotonic_ns(), age)

    # --- gains events (docs/DESIGN.md section 5.9) --------------------------------------
    def _on_set_parameters(self, params) -> SetParametersResult:
        """``ros2 param set /agent_2 gains '{kp: 2.0}'``: a gains event, accepted (applied at a control
        step) or refused with the reason. Every other parameter is read-only or checked by ROS."""
        for p in params:
            if p.name == topics.AGENT_GAINS_PARAM:
                return self._request_gains(p.value)
        return SetParametersResult(successful=True)

    def _next_step(self) -> float:
        """[s] the time of the next control step this agent has not taken (real time: after the last one)."""
        last = self.core.last_stamp
        if last is None:
            return 0.0
        return (last + (1 if self.realtime else self.scenario.dt_ns)) / NS_PER_S_FLOAT

    def _request_gains(self, text) -> SetParametersResult:
        try:
            raw = parse_request(text, 'gains')
            raw.setdefault('agent', self.id)
            if raw['agent'] != self.id:
                raise FaultError('agent', f'{raw["agent"]!r} is not this node\'s agent ({self.id}): set the gains '
                                          f'of /agent_<id> on that node')
            ev = check_event(raw, [self.id], source='live', need_t=False)
        except FaultError as exc:
            return SetParametersResult(successful=False, reason=one_line(f'refused: {exc}'))
        ev, why = when_live(ev, raw.get('t') is not None, self._next_step(), self.scenario.duration,
                            'control step')
        if why:
            return SetParametersResult(successful=False, reason=f'refused: {why}')
        try:
            self.core.add_gains(ev)
        except FaultError as exc:
            return SetParametersResult(successful=False, reason=one_line(f'refused: {exc}'))
        self.get_logger().info(f'gains event accepted: {ev.describe()}')
        return SetParametersResult(successful=True, reason=f'accepted: {ev.describe()}; applied at the first control '
                                   f'step at or after it, published on {topics.agent_events(self.id)}')

    def _announce_gains(self, stamp) -> None:
        """Publish the gains events the step of ``stamp`` [ns, scenario time] applied."""
        t = stamp / NS_PER_S_FLOAT
        k = None if self.realtime else stamp // self.scenario.dt_ns
        for ev in self.core.due:
            self._announced.append((ev, k, t))
            self.get_logger().info(f't={t:.6f} s: gains event applied: {ev.describe()}')
            if self.pub_events is not None:
                self.pub_events.publish(String(data=event_json(ev, step=k, applied_t=t)))
                self.published[topics.agent_events(self.id)] += 1

    def _act(self, stamp, own, lead, wrench_stamp=None):
        step = self.core.step(stamp, own, lead)
        if self.core.due:
            self._announce_gains(stamp)
        header = stamp if wrench_stamp is None else wrench_stamp      # real time: the node's clock
        self.pub_wrench.publish(cdr.wrench_stamped_to_cdr(step.u, header, self.frame))   # serialized here
        self.published[self.pub_wrench.topic_name] += 1
        if step.bad is not None:
            t = stamp / NS_PER_S_FLOAT
            self._diagnose(header, ERROR, f'bad input at t={t:.6f} s, zero wrench: {step.bad}', {})
            self._log('bad', f'bad input at t={t:.6f} s (zero wrench): {step.bad}')
        elif self.core.steps % self.monitor_every == 1 or self.monitor_every == 1:
            row, level, message, values = self.core.monitor(step)
            if row is not None:
                self.pub_monitor.publish(Float64MultiArray(data=row))
                self.published[self.pub_monitor.topic_name] += 1
            if self.realtime:
                values = {**values, **self._timing_values()}
            self._diagnose(header, level, message, values)

    def _timing_values(self) -> dict:
        """The real-time figures for /diagnostics, over the last ~2 s; recomputed once a second."""
        now = time.monotonic()
        if now - self._rt_timing.get('_at', -1.0) >= 1.0:
            s = self.timing.summary(last=int(2.0 / self.control_period))
            self._rt_timing = {'_at': now, **{k: float(s[k]) for k in (
                'control_rate_hz', 'latency_p50_ms', 'latency_p99_ms', 'missed_deadlines', 'state_age_p99_ms')
                if s.get(k) is not None}}
        return {k: v for k, v in self._rt_timing.items() if k != '_at'}

    def _log(self, key, text, warn=False):
        """At most once a second per key (:class:`~geonn_ros.nodes.common.Throttle`)."""
        if self._throttle.due(key):
            if warn:                                                # one call site per severity (rclpy requires it)
                self.get_logger().warning(text)
            else:
                self.get_logger().error(text)

    def _diagnose(self, stamp, level, message, values):
        status = ma.monitor_to_diagnostic_status(f'geonn_ros/{self.frame}', self.frame, level, message, values)
        self.pub_diag.publish(ma.diagnostic_array([status], stamp))
        self.published[topics.DIAGNOSTICS] += 1

    def _watchdog(self):
        now = time.monotonic()
        pending = self.sync.waiting()
        if pending != self._waiting[0]:
            self._waiting = (pending, now)
        elif pending is not None and now - self._waiting[1] > self.leader_timeout:
            self.get_logger().warning(
                f'no leader state for t={pending / NS_PER_S_FLOAT:.6f} s after {now - self._waiting[1]:.1f} s; '
                'waiting (no wrench published)', throttle_duration_sec=5.0)
        for topic in duplicate_publishers(self, self.input_topics, self.duplicate_publishers):
            self.get_logger().error(f'{topic} has {self.count_publishers(topic)} publishers (expected 1): '
                                    'another graph or a rogue node in this domain; the run is degraded')

    def summary(self) -> dict:
        """Metrics and step counts; ``degraded`` holds what makes a run not a clean lockstep run."""
        out = self.core.summary()
        out['degraded'] = {'bad_input_steps': self.core.bad_input_steps, **self.sync.counts(),
                           'duplicate_publishers': list(self.duplicate_publishers)}
        out['published'] = dict(self.published)
        if self._announced:                               # gains events that took effect (section 5.9)
            out['events'] = [{**ev.to_dict(), 'step': k, 'applied_t': t} for ev, k, t in self._announced]
            out['live_events'] = sum(1 for ev, _, _ in self._announced if ev.source == 'live')
        if self.realtime:
            out.update(self.timing.summary())
            out['control_period_ms'] = self.control_period * 1e3
        return out

    def finish(self):
        if self.metrics_out:
            with open(self.metrics_out, 'w') as f:
                json.dump(self.summary(), f)


def main(args=None):
    return run_node(lambda executor: AgentNode(), args, prog='agent')


if __name__ == '__main__':
    exit_now(main())                  # the teardown skipped once run_nodes deleted the participant
