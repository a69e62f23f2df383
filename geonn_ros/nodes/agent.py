"""Per-agent controller node: sees its own state, the leader's and /clock, publishes its wrench.

Subscribes /agent_<id>/pose, /agent_<id>/twist, /leader/pose|twist|accel (and /clock through
use_sim_time); publishes /agent_<id>/wrench, /agent_<id>/monitor and /diagnostics.
Lockstep: it acts when its own state and the leader's of one stamp are all there, and stamps
the wrench with that time. Real time (``realtime:=true``): it acts on each own state with the
latest leader state (zero-order hold). Bad input (non-finite, non-unit quaternion): zero wrench,
an ERROR on /diagnostics, no learning step; it recovers with the next good sample.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped, PoseStamped, TwistStamped, WrenchStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

import msg_adapters as ma
from msg_adapters import cdr

from .. import topics
from ..controller import tracking_errors
from ..groups import SE3
from ..metrics import Formation, MetricsAccumulator
from ..sim import make_controller
from .common import LOCKSTEP_QOS, NodeConfigError, declare, declare_scenario, default_config_path, run_node

OK, WARN, ERROR = 0, 1, 2
MONITOR_LAYOUT = topics.MONITOR_LAYOUT


class AgentNode(Node):
    def __init__(self):
        super().__init__('agent', enable_rosout=False,
                         parameter_overrides=[Parameter('use_sim_time', value=True)])
        self.id = declare(self, 'id', 0, 'agent id (must be in the config agent_ids)', 0, 100000, read_only=True)
        self.controller_name = declare(self, 'controller', 'nn', 'nn | pd', read_only=True)
        config = declare(self, 'config', default_config_path(), 'scenario YAML (ROS params format)', read_only=True)
        self.realtime = declare(self, 'realtime', False, 'act on the latest leader state instead of lockstep')
        self.monitor_every = declare(self, 'monitor_every', 10, 'publish monitor/diagnostics every n steps', 1, 100000)
        self.leader_timeout = declare(self, 'leader_timeout', 2.0, 'warn when the leader is silent this long [s]',
                                      0.01, 3600.0)
        self.metrics_out = declare(self, 'metrics_out', '', 'write this agent\'s metrics JSON here on exit')
        if self.controller_name not in ('nn', 'pd'):
            raise NodeConfigError(f'agent: parameter `controller` must be nn or pd, got {self.controller_name!r}')
        self.scenario = sc = declare_scenario(self, config)
        if self.id not in sc.agent_ids:
            raise NodeConfigError(f'agent: parameter `id` = {self.id} is not an agent of {config} '
                                  f'(agent_ids: {sc.agent_ids})')
        self.dt_ns = sc.dt_ns
        self.ctrl = make_controller(self.controller_name, sc, [self.id])
        self.formation = Formation(sc.agent(self.id).offset[None])
        self.metrics = MetricsAccumulator([self.id], sc.settle_time, sc.diverge_pos_err)
        self._warm_up(sc)                                 # before the graph sees us (the plant waits for it)
        name = f'agent_{self.id}'
        self.frame = name
        self.own = {}                                     # stamp -> {'pose': g | str, 'twist': xi | str}
        self.lead = {}                                    # stamp -> {'pose', 'twist', 'accel'}
        self.latest_lead = None
        self.steps = 0
        self.bad_steps = 0
        self.last_stamp = -1
        self.waiting_since = None
        self._last_error_log = -float('inf')
        self.pub_wrench = self.create_publisher(WrenchStamped, topics.agent_wrench(self.id), LOCKSTEP_QOS)
        self.pub_monitor = self.create_publisher(Float64MultiArray, topics.agent_monitor(self.id), LOCKSTEP_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, LOCKSTEP_QOS)
        self._wrench = WrenchStamped()
        # raw=True: the inputs are decoded straight from CDR (msg_adapters.cdr: same numbers and
        # checks as the message-object path, without building rclpy message objects each step)
        for topic, kind, typ, conv in ((topics.agent_pose(self.id), 'pose', PoseStamped, cdr.pose_stamped_cdr),
                                       (topics.agent_twist(self.id), 'twist', TwistStamped, cdr.twist_stamped_cdr)):
            self.create_subscription(typ, topic, self._input_cb(False, kind, conv), LOCKSTEP_QOS, raw=True)
        for topic, kind, typ, conv in ((topics.LEADER_POSE, 'pose', PoseStamped, cdr.pose_stamped_cdr),
                                       (topics.LEADER_TWIST, 'twist', TwistStamped, cdr.twist_stamped_cdr),
                                       (topics.LEADER_ACCEL, 'accel', AccelStamped, cdr.accel_stamped_cdr)):
            self.create_subscription(typ, topic, self._input_cb(True, kind, conv), LOCKSTEP_QOS, raw=True)
        # wall (steady) clock: on sim time the watchdog would stop with the /clock it watches for
        self.create_timer(0.5, self._watchdog, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _warm_up(self, sc):
        """First calls of the compiled kernels load them (~0.1 s); do it on throwaway copies now,
        so the first lockstep step is as quick as the others (and within the plant's wrench_timeout)."""
        a = sc.agent(self.id)
        g, xi = a.g0[None], a.xi0[None]
        g = ma.pose_to_matrix(ma.matrix_to_pose_stamped(g[0], 0))[None]
        xi = ma.twist_to_xi(ma.xi_to_twist_stamped(xi[0], 0))[None]
        g_d, xi_d, dxi_d = self.formation.desired(np.eye(4), np.zeros(6), ma.accel_to_dxi(ma.dxi_to_accel_stamped(
            np.zeros(6), 0)))
        ctrl = make_controller(self.controller_name, sc, [self.id])
        u = ctrl.step(0.0, g, xi, g_d, xi_d, dxi_d)
        ctrl.monitor()
        tracking_errors(SE3, g, xi, g_d, xi_d)
        MetricsAccumulator([self.id], sc.settle_time, sc.diverge_pos_err).update(0.0, g, xi, g_d, xi_d, u)
        ma.u_to_wrench_stamped(np.zeros(6), 0)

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
                self._log_bad(f'dropped an unreadable message: {exc2}')
                return None

    def _input_cb(self, from_leader: bool, kind, conv):
        """Store one decoded input under its stamp (own state or leader state), then try to act."""
        store = self.lead if from_leader else self.own

        def cb(msg):
            decoded = self._decode(msg, conv)
            if decoded is None:
                return
            stamp, value = decoded
            entry = store.setdefault(stamp, {})
            entry[kind] = value
            if from_leader and len(entry) == 3:
                self.latest_lead = (stamp, entry)
            self._try_steps()
        return cb

    def _try_steps(self):
        for stamp in sorted(s for s, e in self.own.items() if len(e) == 2):
            if stamp <= self.last_stamp:
                del self.own[stamp]
                continue
            if self.realtime:
                lead = self.latest_lead[1] if self.latest_lead is not None else None
            else:
                lead = self.lead.get(stamp)
                lead = lead if lead is not None and len(lead) == 3 else None
            if lead is None:
                if any(s > stamp and len(e) == 3 for s, e in self.lead.items()):
                    del self.own[stamp]                  # its leader state was overwritten in the queue
                    continue                             # (KEEP_LAST, after a stall): it will not come
                if self.waiting_since is None:
                    self.waiting_since = time.monotonic()
                return                                   # wait for the leader (watchdog warns)
            self.waiting_since = None
            self._act(stamp, self.own.pop(stamp), lead)
            for s in [s for s in self.lead if s < stamp]:
                del self.lead[s]
            for s in [s for s in self.own if s < stamp]:
                del self.own[s]                          # half-received older steps: too late now

    # --- control -----------------------------------------------------------------------
    def _act(self, stamp, own, lead):
        self.last_stamp = stamp
        t = stamp / 1e9
        bad = [v for v in (*own.values(), *lead.values()) if isinstance(v, str)]
        u = np.zeros(6)
        if not bad:
            g, xi = own['pose'][None], own['twist'][None]
            g_d, xi_d, dxi_d = self.formation.desired(lead['pose'], lead['twist'], lead['accel'])
            u_try = self.ctrl.step(t, g, xi, g_d, xi_d, dxi_d)
            if np.all(np.isfinite(u_try)):
                u = u_try[0]
                self.metrics.update(t, g, xi, g_d, xi_d, u_try)
            else:
                bad = ['controller output is not finite']
        self.pub_wrench.publish(ma.u_to_wrench_stamped(u, stamp, self.frame, msg=self._wrench))
        self.steps += 1
        if bad:
            self.bad_steps += 1
            self._diagnose(stamp, ERROR, f'bad input at t={t:.6f} s, zero wrench: {bad[0]}', {})
            self._log_bad(f'bad input at t={t:.6f} s (zero wrench): {bad[0]}')
        elif self.steps % self.monitor_every == 1 or self.monitor_every == 1:
            self._publish_monitor(stamp, g, xi, g_d, xi_d)

    def _log_bad(self, text):
        now = time.monotonic()
        if now - self._last_error_log >= 1.0:              # throttled here: rclpy's throttle_duration_sec
            self._last_error_log = now                     # inspects the caller's frame first (~2 ms a call)
            self.get_logger().error(text)

    def _publish_monitor(self, stamp, g, xi, g_d, xi_d):
        mon = self.ctrl.monitor()
        _, xi_tilde = tracking_errors(SE3, g, xi, g_d, xi_d)
        xi_star = getattr(self.ctrl, 'xi_star', None)
        xi_star = np.zeros(6) if xi_star is None else xi_star[0]
        vals = {k: float(np.asarray(v)[0]) for k, v in mon.items()}
        row = [stamp / 1e9, *xi_tilde[0], *xi_star, *(vals.get(k, float('nan')) for k in
                                                      ('W_norm', 'V_norm', 'psi', 'xi_dev_norm', 'r1'))]
        if all(np.isfinite(row[:13])):
            self.pub_monitor.publish(Float64MultiArray(data=[float(x) if np.isfinite(x) else 0.0 for x in row]))
        level = OK if vals.get('W_norm', 0.0) <= vals.get('r1', float('inf')) else WARN
        self._diagnose(stamp, level, 'ok' if level == OK else '||W_hat|| above the Theorem 1 bound r1', vals)

    def _diagnose(self, stamp, level, message, values):
        status = ma.monitor_to_diagnostic_status(f'geonn_ros/{self.frame}', self.frame, level, message,
                                                 {k: v for k, v in values.items() if np.isfinite(v)})
        self.pub_diag.publish(ma.diagnostic_array([status], stamp))

    def _watchdog(self):
        if self.waiting_since is not None and time.monotonic() - self.waiting_since > self.leader_timeout:
            pending = min((s for s, e in self.own.items() if len(e) == 2), default=None)
            self.get_logger().warning(
                f'no leader state for t={pending / 1e9 if pending is not None else float("nan"):.6f} s '
                f'after {time.monotonic() - self.waiting_since:.1f} s; waiting (no wrench published)',
                throttle_duration_sec=5.0)

    def finish(self):
        if self.metrics_out:
            summary = self.metrics.agents()[0]
            summary.update(steps=self.steps, bad_input_steps=self.bad_steps)
            with open(self.metrics_out, 'w') as f:
                json.dump(summary, f)


def main(args=None):
    return run_node(lambda executor: AgentNode(), args, prog='agent')


if __name__ == '__main__':
    sys.exit(main())
