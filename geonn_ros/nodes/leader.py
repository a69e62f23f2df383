"""Virtual leader node: its known model and eq. ustar1, stepped by /clock (or a timer in real time).

Publishes /leader/pose, /leader/twist, /leader/accel (AccelStamped, the body acceleration dxi0).
As the plant, it is one node over two drivers chosen once from ``realtime``: :class:`LockstepLeader`
(its trajectory does not depend on the agents, so on /clock(t_k) it publishes its state up to
t_{k + lead_steps}: the leader stays off the lockstep's critical path; which steps a /clock asks
for, and which readings are rejected, is :class:`geonn_ros.lockstep.LeaderSchedule`) and
:class:`RealtimeLeader` (a steady timer, the plant's real-time integration).
"""
from __future__ import annotations

import json
import time

from geometry_msgs.msg import AccelStamped, PoseStamped, TwistStamped
from rclpy.clock import Clock as RclClock
from rclpy.clock import ClockType
from rosgraph_msgs.msg import Clock

import msg_adapters as ma
from msg_adapters import cdr

from .. import topics
from ..exiting import exit_now
from ..lockstep import LeaderSchedule
from ..realtime import CpuWait, TickStats, integrate_elapsed
from ..sim import Leader, step_time
from ..units import NS_PER_S
from .common import (
    LOCKSTEP_PUB_QOS,
    LOCKSTEP_QOS,
    ManagedNode,
    PlantEpoch,
    Throttle,
    declare,
    declare_scenario,
    declare_sched_priority,
    default_config_path,
    run_node,
)


class LeaderNode(ManagedNode):
    """What both modes share: parameters, the leader's model and warm-up, its three writers, the
    match gate before the first state, the summary. ``self.driver`` (:class:`LockstepLeader` or
    :class:`RealtimeLeader`, chosen once from ``realtime``) decides when a state is published."""

    def __init__(self):
        super().__init__(topics.LEADER_NODE)
        config = declare(self, 'config', default_config_path(), 'scenario YAML (ROS params format)', read_only=True)
        self.lead_steps = declare(self, 'lead_steps', 1, 'steps published ahead of /clock', 0, 100)
        realtime = declare(self, 'realtime', False, 'run on a wall-clock timer instead of /clock', read_only=True)
        self.period = declare(self, 'period', 0.005, 'real time: timer period [s]', 1e-4, 1.0, read_only=True)
        self.plant_epoch = PlantEpoch(self, realtime, 'the first tick')
        self.summary_out = declare(self, 'summary_out', '', 'write the published message counts here on exit')
        self.sched_priority = declare_sched_priority(self, realtime)
        self.scenario = declare_scenario(self, config)
        self.leader = Leader(self.scenario)
        self.starting('loading kernels')
        warm = Leader(self.scenario)                      # load the compiled kernels now, not in step 0
        dxi0 = warm.control(0.0)
        warm.advance(0.0, self.scenario.dt)
        cdr.pose_stamped_to_cdr(warm.g[0], 0)             # the messages of a step (quaternion kernel)
        cdr.twist_stamped_to_cdr(warm.xi[0], 0)
        cdr.accel_stamped_to_cdr(dxi0[0], 0)
        self.dt_ns = self.scenario.dt_ns
        self._throttle = Throttle()
        # The first state waits until every agent's reader has matched each of the leader's
        # writers: the plant sees the agents in the graph before each pair has matched, and a
        # state sent before that is lost (volatile QoS), which would cost the agent its first steps.
        self.n_readers = len(self.scenario.agent_ids) + declare(
            self, 'extra_readers', 0, 'readers beyond the agents (a recorder) that must have matched each '
            'leader writer before step 0', 0, 100)
        self._matched = False
        self.published = 0
        self.driver = (RealtimeLeader if realtime else LockstepLeader)(self)   # the one place the mode is read

    def configure(self):
        self.pub_pose = self.create_publisher(PoseStamped, topics.LEADER_POSE, LOCKSTEP_PUB_QOS)
        self.pub_twist = self.create_publisher(TwistStamped, topics.LEADER_TWIST, LOCKSTEP_PUB_QOS)
        self.pub_accel = self.create_publisher(AccelStamped, topics.LEADER_ACCEL, LOCKSTEP_PUB_QOS)
        self.driver.configure()

    def all_matched(self) -> bool:
        if not self._matched:
            self._matched = all(p.get_subscription_count() >= self.n_readers
                                for p in (self.pub_pose, self.pub_twist, self.pub_accel))
        return self._matched

    def publish_state(self, stamp: int, dxi0) -> None:
        """The leader's state and ``dxi0`` stamped ``stamp`` [ns] (serialized here: msg_adapters.cdr)."""
        self.pub_pose.publish(cdr.pose_stamped_to_cdr(self.leader.g[0], stamp))
        self.pub_twist.publish(cdr.twist_stamped_to_cdr(self.leader.xi[0], stamp))
        self.pub_accel.publish(cdr.accel_stamped_to_cdr(dxi0[0], stamp))
        self.published += 1

    def finish(self):
        if self.summary_out:
            out = {'published': {t: self.published for t in topics.LEADER_TOPICS}, **self.driver.summary()}
            with open(self.summary_out, 'w') as f:
                json.dump(out, f)


class LockstepLeader:
    """Lockstep (the default): on ``/clock(t_k)`` the states up to ``t_{k + lead_steps}``, in order;
    which steps a ``/clock`` asks for, and which readings are rejected, is
    :class:`geonn_ros.lockstep.LeaderSchedule`."""

    def __init__(self, node: LeaderNode):
        self.node = node
        self.schedule = LeaderSchedule(node.dt_ns, node.lead_steps, max_jump=LOCKSTEP_QOS.depth)
        self._pending: list[int] = []
        self._match_timer = None

    def configure(self) -> None:
        self.node.create_subscription(Clock, topics.CLOCK, self.on_clock, LOCKSTEP_QOS, raw=True)   # msg_adapters.cdr

    def summary(self) -> dict:
        return {}

    def on_clock(self, data: bytes):
        node = self.node
        if not node.active:
            return                                        # configured, not active: in the graph, not acting
        try:
            now = cdr.clock_cdr(data)
        except ma.AdapterError as exc:
            if node._throttle.due('bad clock'):
                node.get_logger().warning(f'dropped an unreadable /clock: {exc}')
            return
        self._pending.extend(self.schedule.due(now))
        self._flush()
        if self.schedule.rejection is not None and node._throttle.due('clock'):
            node.get_logger().warning(f'{self.schedule.rejection} ({self.schedule.rejected} so far)')

    def _flush(self) -> None:
        if not self.node.all_matched():
            if self._match_timer is None:
                self._match_timer = self.node.create_timer(0.01, self._flush)
            return
        if self._match_timer is not None:
            self._match_timer.cancel()
            self._match_timer = None
        pending, self._pending = self._pending, []
        for k in pending:
            self.publish_step(k)

    def publish_step(self, k: int):
        """Control at t_k, publish the state at t_k, integrate to t_{k+1} (the simulator's order)."""
        node = self.node
        t = step_time(k, node.dt_ns)
        node.publish_state(k * node.dt_ns, node.leader.control(t))
        node.leader.advance(t, node.scenario.dt)


class RealtimeLeader:
    """``realtime:=true``: a steady-clock timer (``period``) integrates the leader to the wall time
    elapsed since t = 0 (:func:`geonn_ros.realtime.integrate_elapsed`, the plant's integration, the
    control held over each interval) and publishes its state stamped ``epoch + t``."""

    def __init__(self, node: LeaderNode):
        self.node = node
        self.epoch = None                                 # t = 0 [ns, system clock]
        self.t_ns = 0                                     # scenario time of the state [ns]
        self.ticks = TickStats(int(round(node.period * NS_PER_S)), CpuWait())

    def configure(self) -> None:
        self.node.create_timer(self.node.period, self.tick, clock=RclClock(clock_type=ClockType.STEADY_TIME))
        self.node.plant_epoch.subscribe()

    def summary(self) -> dict:
        return {'timing': self.ticks.summary('tick_')}

    def tick(self):
        """Integrate to now with the control held, control at now, publish the state at now."""
        node = self.node
        if not node.active:
            return
        now = time.time_ns()
        if self.epoch is None:
            if not node.all_matched():
                return                                    # a state sent before its pair matched is lost
            self.epoch = node.plant_epoch.ns if node.plant_epoch.enabled else now
            if self.epoch is None:
                return                                    # the run has not started yet
            node.leader.control(0.0)                      # u0(0): held over the first interval
        target = now - self.epoch
        if target < 0:
            return
        self.ticks.tick(time.monotonic_ns())
        lead = node.leader
        if target > self.t_ns:                            # in substeps of MAX_SUBSTEP_NS, as the plant's default
            lead.g, lead.xi, _ = integrate_elapsed(lead.model, self.t_ns, target, lead.g, lead.xi, lead.u)
            self.t_ns = target
        node.publish_state(self.epoch + self.t_ns, lead.control(self.t_ns / NS_PER_S))


def main(args=None):
    return run_node(lambda executor: LeaderNode(), args, prog='leader')


if __name__ == '__main__':
    exit_now(main())                  # the teardown skipped once run_nodes deleted the participant
