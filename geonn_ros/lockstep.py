"""What the graph's nodes decide, without ROS: testable with plain numbers, shared by nodes and tools.

- :class:`AgentCore`: one agent's law on the inputs of one stamp -> wrench, monitor row and
  metrics, with the bad-input policy (zero wrench, no learning step, counted). The agent node,
  ``verify`` (re-run on a recording) and ``report`` (metrics of a recording) all use it.
- :class:`AgentSync`: the agent's per-stamp synchroniser of its five inputs (own pose and twist,
  the leader's pose, twist and accel) and the bounds on their stamps: stamps from the network
  are input (too far ahead of the node's clock, at or before the last step, far behind the
  newest, or a second copy are rejected and counted; a run of consecutive stale stamps means
  the stream went back and resynchronises it, so no single message can stop the controller).
- :class:`GroundTruth`: the plant's headline metrics on the true state when the scenario's plant
  realism is on (the agents then only see measured states): the leader's state rebuilt in the
  plant (its trajectory does not depend on the agents), the formation reference and the metrics
  exactly as ``geonn-ros sim`` computes them.
- :class:`WrenchBarrier`: the plant's lockstep barrier (every agent's wrench of step k, or zero
  after a timeout; an agent late ``lost_after`` times in a row is not waited for until it
  answers again). Real time (the plant's wrench hold, tick timing): :mod:`geonn_ros.realtime`.

Stamps are integer nanoseconds; times ``t`` are seconds (``stamp / 1e9``, the number the
simulator's ``step_time`` gives). Inputs are arrays, or a one-line error string for a message
that could not be decoded (the decoders in ``msg_adapters`` check finiteness and unit
quaternions); arrays are checked again here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import fast, topics
from .controller import tracking_errors
from .groups import SE3
from .groups.so3 import wire_roundtrip_pose
from .metrics import Formation, MetricsAccumulator
from .model import step_rkmk4
from .retune import GainSchedule
from .sim import Leader, make_controller, step_time
from .topics import ERROR, OK, WARN  # noqa: F401 - ERROR re-exported for the agent node (levels: topics only)
from .units import NS_PER_S, NS_PER_S_FLOAT

#: /agent_<id>/monitor Float64MultiArray layout (xi~ and xi* in [omega; v] order): topics.MONITOR_LAYOUT
MONITOR_LAYOUT = topics.MONITOR_LAYOUT
MONITOR_KEYS = MONITOR_LAYOUT[3:]          # the scalars after t, xi_tilde[6], xi_star[6]


# ============================================================================================
# The agent's law at one stamp
# ============================================================================================

def input_problem(own: dict, lead: dict, check_finite: bool = True) -> str | None:
    """The first problem of one stamp's inputs (an error string or a non-finite array), else None."""
    for src, values in (('own', own), ('leader', lead)):
        for kind, v in values.items():
            if isinstance(v, str):
                return v
            if check_finite and not math.isfinite(float(v.sum())):   # any NaN/inf makes the sum non-finite
                return f'{src} {kind} is not finite'
    return None


@dataclass(slots=True)
class AgentStep:
    """The outcome of one stamp: the wrench published (zero on bad input) and what it was made from."""

    stamp: int                          # [ns]
    u: np.ndarray                       # (6,) [torque; force], [N m; N]
    bad: str | None = None              # the problem that made it a zero-wrench step, None if good
    g: np.ndarray | None = None         # (1, 4, 4) own pose
    xi: np.ndarray | None = None        # (1, 6) own body twist [omega; v]
    g_d: np.ndarray | None = None       # (1, 4, 4) formation reference
    xi_d: np.ndarray | None = None      # (1, 6)
    errors: np.ndarray | None = None    # (1, fast.ERR_SIZE) the controller's tracking-error row of this step


class AgentCore:
    """One agent: inputs of a stamp -> wrench (+ metrics), exactly as the agent node acts.

    Good inputs: reference from the leader (:class:`Formation`), one controller step, metrics.
    Bad inputs (error string or non-finite array) or a non-finite controller output: zero
    wrench, ``bad_input_steps`` counted; bad inputs take no learning step. ``controller`` None:
    metrics only (:meth:`observe`, on wrenches computed elsewhere).
    """

    def __init__(self, scenario, controller: str, agent_id: int, metrics: bool = True, check_finite: bool = True,
                 dt: float | None = None, events=None):
        self.id = int(agent_id)
        self.check_finite = check_finite     # False: the caller's decoders checked every value already
        # dt: the controller's step (default the scenario's dt; real time: the agent's control period)
        self.ctrl = make_controller(controller, scenario, [self.id], dt=dt) if controller is not None else None
        self.formation = Formation(scenario.agent(self.id).offset[None])
        self.metrics = MetricsAccumulator([self.id], scenario.settle_time, scenario.diverge_pos_err) \
            if metrics else None
        self.steps = 0
        self.bad_input_steps = 0
        self.last_stamp = None                # [ns] of the last step taken
        # gains events (docs/DESIGN.md section 5.9): the scenario's `faults:` or ``events`` (a recording's),
        # the ones of this agent; live ones come through :meth:`add_gains`; ``due``: those the last step applied
        self.retune = GainSchedule(scenario.faults if events is None else events, [self.id])
        if self.ctrl is not None:
            self.retune.check([self.ctrl])
        self.due = []

    def add_gains(self, ev) -> None:
        """A live gains event (FaultError if this controller does not take those gains; the caller
        checked its t is not before the next step)."""
        from .retune import check_gains
        check_gains(self.ctrl, ev.gains)
        self.retune.schedule.add(ev)

    @classmethod
    def warm_up(cls, scenario, controller: str, agent_id: int) -> None:
        """Run every compiled kernel of a step once on a throwaway copy (the first call loads them)."""
        core = cls(scenario, controller, agent_id)
        a = scenario.agent(agent_id)
        s = core.step(0, {'pose': a.g0, 'twist': a.xi0}, {'pose': np.eye(4), 'twist': np.zeros(6),
                                                         'accel': np.zeros(6)})
        if s.bad is None:
            core.monitor(s)

    def step(self, stamp: int, own: dict, lead: dict) -> AgentStep:
        """Act on one stamp's inputs (``own``: pose, twist; ``lead``: pose, twist, accel)."""
        self.steps += 1
        self.last_stamp = stamp
        t = stamp / NS_PER_S_FLOAT
        # from the first step with t_k >= t_e on (eq. gains-event), whatever its inputs
        self.due = self.retune.at(t, [self.ctrl]) if self.retune and self.ctrl is not None else []
        bad = input_problem(own, lead, self.check_finite)
        if bad is None:
            g, xi = own['pose'][None], own['twist'][None]
            g_d, xi_d, dxi_d = self.formation.desired(lead['pose'], lead['twist'], lead['accel'])
            u = self.ctrl.step(t, g, xi, g_d, xi_d, dxi_d)
            if np.all(np.isfinite(u)):
                errors = self.ctrl.errors
                if self.metrics is not None:
                    self.metrics.update(t, g, xi, g_d, xi_d, u, errors=errors)
                return AgentStep(stamp, u[0], None, g, xi, g_d, xi_d, None if errors is None else errors.copy())
            bad = 'controller output is not finite'
        self.bad_input_steps += 1
        return AgentStep(stamp, np.zeros(6), bad)

    def observe(self, stamp: int, own: dict, lead: dict, u) -> AgentStep | None:
        """The metrics part of :meth:`step` for a wrench computed elsewhere (a recorded one).

        None when the inputs are bad (the agent took no step); metrics only for a finite ``u``.
        """
        if input_problem(own, lead, self.check_finite) is not None:
            return None
        t = stamp / NS_PER_S_FLOAT
        g, xi = own['pose'][None], own['twist'][None]
        g_d, xi_d, _ = self.formation.desired(lead['pose'], lead['twist'], lead['accel'])
        u = np.asarray(u, dtype=float)
        if self.metrics is not None and np.all(np.isfinite(u)):
            self.metrics.update(t, g, xi, g_d, xi_d, u[None])
        return AgentStep(stamp, u, None, g, xi, g_d, xi_d)

    def monitor(self, step: AgentStep):
        """(monitor row per MONITOR_LAYOUT or None if not finite, diagnostic level, message, values)."""
        mon = self.ctrl.monitor()
        if step.errors is not None:                 # the controller's own, of this step
            xi_tilde = step.errors[:, fast.ERR_XI:]
        else:
            _, xi_tilde = tracking_errors(SE3, step.g, step.xi, step.g_d, step.xi_d)
        xi_star = getattr(self.ctrl, 'xi_star', None)
        xi_star = np.zeros(6) if xi_star is None else xi_star[0]
        vals = {k: float(np.asarray(v)[0]) for k, v in mon.items()}
        row = [step.stamp / NS_PER_S_FLOAT, *xi_tilde[0], *xi_star, *(vals.get(k, float('nan')) for k in MONITOR_KEYS)]
        row = [float(x) if math.isfinite(x) else 0.0 for x in row] if all(map(math.isfinite, row[:13])) else None
        over = vals.get('W_norm', 0.0) > vals.get('r1', float('inf'))
        guard = vals.get('guard_active', 0.0) > 0                   # nn.variant adaptive: eq. r2-g fired
        level = WARN if (over or guard) else OK
        message = ('||W_hat|| above the Theorem 1 bound r1' if over else
                   'stability guard: gain cut, learning frozen (or ||W_hat|| near k_w / nu)' if guard else 'ok')
        return row, level, message, \
            {k: v for k, v in vals.items() if math.isfinite(v)}

    def summary(self) -> dict:
        """The metrics of this agent (docs/DESIGN.md section 5.6) plus its step counts."""
        out = self.metrics.agents()[0] if self.metrics is not None else {'id': self.id}
        out.update(steps=self.steps, bad_input_steps=self.bad_input_steps)
        fires = (self.ctrl.monitor() or {}).get('guard_fires') if self.steps else None
        if fires is not None:                                       # nn.variant adaptive: eq. r2-g firings
            out['guard_fires'] = int(np.asarray(fires)[0])
        return out


class GroundTruth:
    """The plant's metrics on the true state (docs/DESIGN.md section 5.8), equal to `sim`'s.

    With plant realism an agent's inputs are measured states, so the metrics it computes are on
    them (its ``measured`` figures). The true ones need the formation reference of each step: the
    plant rebuilds the leader's state with :class:`geonn_ros.sim.Leader` (the class the leader
    node runs; the leader's trajectory does not depend on the agents), takes it through the wire
    as the agents receive it, and feeds :class:`MetricsAccumulator` the true pose (through the wire
    too), the true twist and the commanded wrench, in the simulator's order. Lockstep:
    :meth:`step` once per step k, in order. Real time: :meth:`sample` at each published state,
    integrating the leader to that time as the leader node's tick does (the leader node's own
    ticks fall elsewhere: the reference is close to, not equal to, the one the agents saw).
    """

    def __init__(self, scenario, ids):
        self.leader = Leader(scenario)
        self.dt_ns, self.dt = scenario.dt_ns, scenario.dt
        self.formation = Formation(np.stack([scenario.agent(i).offset for i in ids]))
        self.metrics = MetricsAccumulator(list(ids), scenario.settle_time, scenario.diverge_pos_err)
        self.k = 0
        self.t_ns = None                        # real time: the leader replica's time [ns]

    def _update(self, t, dxi0, g, xi, u) -> None:
        lead = self.leader
        g_d, xi_d, _ = self.formation.desired(wire_roundtrip_pose(lead.g), lead.xi, dxi0)
        self.metrics.update(t, wire_roundtrip_pose(g), xi, g_d, xi_d, u)

    def step(self, k: int, g, xi, u) -> None:
        """Lockstep step k: the true state (g, xi) at t_k and the commanded wrenches u of step k."""
        if k != self.k:
            raise ValueError(f'GroundTruth.step: step {k} after step {self.k - 1} (steps must come in order)')
        t = step_time(k, self.dt_ns)
        self._update(t, self.leader.control(t), g, xi, u)
        self.leader.advance(t, self.dt)
        self.k += 1

    def sample(self, t_ns: int, g, xi, u) -> None:
        """Real time: the true state at plant time t_ns [ns] and the wrenches held then."""
        lead = self.leader
        if self.t_ns is None:
            self.t_ns = 0
            lead.control(0.0)
        if t_ns > self.t_ns:
            n = -(-(t_ns - self.t_ns) // 1_000_000)           # substeps of at most 1 ms, as the leader node
            lead.g, lead.xi = step_rkmk4(lead.model, self.t_ns / NS_PER_S_FLOAT, (t_ns - self.t_ns) / NS_PER_S_FLOAT,
                                         lead.g, lead.xi, lead.u, n)
            self.t_ns = t_ns
        self._update(t_ns / NS_PER_S_FLOAT, lead.control(t_ns / NS_PER_S_FLOAT), g, xi, u)

    def agents(self) -> list:
        return self.metrics.agents()


# ============================================================================================
# The agent's per-stamp synchroniser and stamp bounds
# ============================================================================================

REJECT_REASONS = ('ahead', 'behind', 'stale', 'duplicate')


#: ``AgentSync(clock=STREAMS)``: bound stamps by the input streams themselves (lockstep, no /clock)
STREAMS = 'streams'


class AgentSync:
    """Collects the agent's inputs by stamp and says when to act.

    Lockstep: act on stamp s when its own pose and twist and the leader's pose, twist and accel
    of s are all there, in stamp order. Real time: act on each complete own state with the
    latest complete leader state (zero-order hold).

    Stamps are bounded (``rejected`` counts by reason, ``rejection`` is the text of the last
    one for the caller's throttled log): *ahead* more than ``tolerance_ns`` past the node's
    clock (``clock() -> ns``; a clock <= 0 means not known yet: no bound; ``clock=STREAMS``: the
    newest stamp accepted on either input stream, which is the clock a lockstep agent needs, as
    the plant stamps its states with the step and the leader runs at most ``lead_steps`` ahead:
    no ``/clock`` subscription, three deliveries per step fewer in the graph); *behind* more than
    ``tolerance_ns`` before the newest accepted stamp of the same stream; *stale* at or before
    the last step (own state; leader in lockstep) or the held leader state (real time);
    *duplicate* a second message of one kind and stamp (the first is kept). When
    ``resync_after`` distinct stamps in a row of one stream are behind/stale, the stream went
    back (the accepted stamps were the outliers): it is reset (``resyncs``) and goes on from
    there. Own states that can no longer be answered (their leader state was overwritten in
    the queue, or more than ``max_pending`` are waiting) are dropped (``dropped``).
    """

    def __init__(self, realtime: bool = False, tolerance_ns: int = NS_PER_S, clock=None,
                 resync_after: int = 10, max_pending: int = 1000):
        self.realtime = realtime
        self.tolerance_ns = int(tolerance_ns)
        self.clock = self._streams_clock if clock is STREAMS else clock
        self.resync_after = int(resync_after)
        self.max_pending = int(max_pending)
        self.own: dict = {}                  # stamp -> {'pose', 'twist'}
        self.lead: dict = {}                 # stamp -> {'pose', 'twist', 'accel'}
        self.latest_lead = None              # real time: (stamp, entry) of the newest complete leader state
        self.last_stamp = -1                 # the last stamp acted on
        self.newest = [None, None]           # newest accepted stamp per stream [own, leader] (index: from_leader)
        self._back = (set(), set())          # distinct behind/stale stamps in a row per stream
        self._now = 0                        # the clock's last reading [ns] (0: not known)
        self._read_at = -tolerance_ns - 1    # the stamp that made us read it
        self.rejected = dict.fromkeys(REJECT_REASONS, 0)
        self.dropped = 0
        self.resyncs = 0
        self.rejection: str | None = None    # why the last offer was rejected (None: accepted)

    # --- input --------------------------------------------------------------------------------
    def offer(self, from_leader: bool, kind: str, stamp: int, value) -> list | tuple:
        """Store one decoded input; returns the steps now due, (stamp, own, lead) each: usually 0 or 1."""
        self.rejection = None
        reason = self._check(from_leader, stamp)
        if reason is None:
            store = self.lead if from_leader else self.own
            entry = store.get(stamp)
            if entry is None:
                entry = store[stamp] = {kind: value}
                if len(store) > self.max_pending:
                    self._trim(store)
            elif kind in entry:
                reason = 'duplicate'
            else:
                entry[kind] = value
            if reason is None:
                back = self._back[from_leader]
                if back:
                    back.clear()
                newest = self.newest[from_leader]
                if newest is None or stamp > newest:
                    self.newest[from_leader] = stamp
                if len(entry) < (3 if from_leader else 2):
                    return ()                        # only a completed entry can make a step due
                if from_leader and self.realtime:
                    self._hold_leader(stamp, entry)
                return self._due()
        self.rejected[reason] += 1
        src = 'leader' if from_leader else 'own'
        self.rejection = f'rejected {src} {kind} stamped t={stamp / NS_PER_S_FLOAT:.9g} s ({reason}'
        tol = self.tolerance_ns / NS_PER_S_FLOAT
        self.rejection += {'ahead': f': more than {tol:g} s past the clock t={self._now / NS_PER_S_FLOAT:.9g} s)',
                           'behind': f': more than {tol:g} s before the newest)',
                           'stale': ': at or before the last step)',
                           'duplicate': ': a second copy; kept the first)'}[reason]
        if reason in ('behind', 'stale'):
            back = self._back[from_leader]
            back.add(stamp)
            if len(back) >= self.resync_after:
                self._resync(from_leader)
                self.rejection += f'; {self.resync_after} in a row: the stream went back, resynchronised'
        return ()

    def _streams_clock(self) -> int:
        """The newest accepted stamp of either stream + 1 ns (0: nothing accepted yet)."""
        newest = [s for s in self.newest if s is not None]
        return max(newest) + 1 if newest else 0

    def _trim(self, store: dict) -> None:
        """Keep the newest ``max_pending`` entries (a silent leader must not grow memory without bound)."""
        for s in sorted(store)[:len(store) - self.max_pending]:
            del store[s]
            if store is self.own:
                self.dropped += 1

    def _check(self, from_leader: bool, stamp: int) -> str | None:
        tol = self.tolerance_ns
        # the clock is read only for a stamp past the last reading + tol; while it is not known
        # (no /clock yet) at most once per tol of stamp progress (a read costs microseconds)
        if stamp > self._now + tol and self.clock is not None and (self._now > 0 or stamp > self._read_at + tol):
            self._read_at = stamp
            self._now = max(self._now, int(self.clock() or 0))
            if self._now > 0 and stamp > self._now + tol:
                return 'ahead'
        newest = self.newest[from_leader]
        if newest is not None and stamp < newest - tol:
            return 'behind'
        if from_leader and self.realtime:
            if self.latest_lead is not None and stamp < self.latest_lead[0]:
                return 'stale'
        elif stamp <= self.last_stamp:
            return 'stale'
        return None

    def _resync(self, from_leader: bool) -> None:
        """The stream is at ``hi`` now: forget what was accepted beyond it (the outliers)."""
        back = self._back[from_leader]
        hi = max(back)
        back.clear()
        self.resyncs += 1
        self.newest[from_leader] = None
        store = self.lead if from_leader else self.own
        for s in [s for s in store if s > hi]:
            del store[s]
        if from_leader:
            if self.latest_lead is not None and self.latest_lead[0] > hi:
                self.latest_lead = None
        elif self.last_stamp > hi:
            self.last_stamp = hi - 1                 # the rest of stamp hi is still taken

    def _hold_leader(self, stamp: int, entry: dict) -> None:
        if self.latest_lead is None or stamp > self.latest_lead[0]:
            self.latest_lead = (stamp, entry)
            for s in [s for s in self.lead if s < stamp]:
                del self.lead[s]

    # --- stepping -----------------------------------------------------------------------------
    def _due(self) -> list:
        due = []
        for stamp in sorted(s for s, e in self.own.items() if len(e) == 2):
            if self.realtime:
                lead = self.latest_lead[1] if self.latest_lead is not None else None
            else:
                lead = self.lead.get(stamp)
                lead = lead if lead is not None and len(lead) == 3 else None
            if lead is None:
                if not self.realtime and any(s > stamp and len(e) == 3 for s, e in self.lead.items()):
                    del self.own[stamp]                  # its leader state was overwritten in the queue
                    self.dropped += 1                    # (KEEP_LAST, after a stall): it will not come
                    continue
                break                                    # wait for the leader
            due.append((stamp, self.own.pop(stamp), lead))
            self.last_stamp = stamp
            if not self.realtime:
                for s in [s for s in self.lead if s < stamp]:
                    del self.lead[s]
            for s in [s for s in self.own if s < stamp]:
                del self.own[s]                          # half-received older steps: too late now
                self.dropped += 1
        return due

    def waiting(self) -> int | None:
        """The oldest own stamp that is complete but has no leader state yet (None: not waiting)."""
        return min((s for s, e in self.own.items() if len(e) == 2), default=None)

    def counts(self) -> dict:
        return {'rejected_stamps': dict(self.rejected), 'dropped_steps': self.dropped, 'resyncs': self.resyncs}


# ============================================================================================
# The plant's barrier
# ============================================================================================

def _ahead_event(agent_id: int, idx: int, stamp: int, step_stamp: int):
    return (WARN, ('ahead', idx), f'agent_{agent_id}: wrench stamped t={stamp / NS_PER_S_FLOAT:.9g} s, '
                                  f'ahead of the step t={step_stamp / NS_PER_S_FLOAT:.9g} s; ignored')


class WrenchBarrier:
    """Lockstep: the wrenches of the open step, a timeout, lost agents.

    ``open(stamp, now)`` after publishing the states of a step; ``offer(idx, stamp, u)`` per
    received wrench (``u`` None: content rejected, applied as zero) returns True when every agent
    that is waited for has answered; ``timed_out(now)`` True once ``timeout`` [s] passed (it
    counts the lateness and marks agents lost); ``close()`` returns the (n, 6) wrenches to apply:
    zero for an agent not heard from (``zero_wrench_steps``). ``events`` collects (level, throttle
    key or None, text) for the caller's log. ``now`` is any monotonic wall clock [s].

    An agent's deadline is ``timeout`` after the step opened or after its last sign of progress,
    whichever is later: a wrench for a newer step than any it sent before, even a late one. A
    stalled agent that resumes (SIGSTOP/SIGCONT, a long GC pause) first drains its backlog,
    answering old steps one by one; the plant waits while those answers keep coming, so the agent
    catches up instead of being timed out again and again (measured: without this, an agent lost
    after a stall under load never came back in the rest of a 2 s run; it ran exactly as fast as
    the plant produced steps for it).
    """

    def __init__(self, ids, timeout: float, lost_after: int, first_timeout: float | None = None):
        self.ids = list(ids)
        n = len(self.ids)
        self.timeout = float(timeout)
        # step 0 may wait longer: a writer can see its reader matched before the reader has
        # matched the writer, and then the first sample arrives only with the reliable repair
        # (Fast DDS's heartbeat period is 3 s); seen across hosts under load
        self.first_timeout = self.timeout if first_timeout is None else max(self.timeout, float(first_timeout))
        self.closed_steps = 0
        self.lost_after = int(lost_after)
        self.u = np.zeros((n, 6))
        self.got = np.zeros(n, bool)
        self.late = np.zeros(n, int)                 # timeouts in a row
        self.lost = np.zeros(n, bool)                # not waited for (until it answers again)
        self.zero_wrench_steps = [0] * n             # steps applied with zero: timed out or lost
        self.rejected_wrenches = [0] * n             # content unusable (non-finite): applied as zero
        self.duplicate_wrenches = [0] * n            # a second wrench of the open step
        self.late_wrenches = [0] * n                 # stamped before the open step (after a timeout)
        self.ahead_wrenches = [0] * n                # stamped after the open step: cannot be an answer
        self.ever_lost: list = []
        self.newest = [-1] * n                       # the newest stamp each agent has answered
        self.progress = [-math.inf] * n              # when it last answered a newer step [s]
        self.stamp = None
        self.opened = None
        self.events: list = []

    def open(self, stamp: int, now: float) -> None:
        self.stamp, self.opened = int(stamp), now
        self.got[:] = False

    def offer(self, idx: int, stamp: int, u, now: float | None = None) -> bool:
        if self.stamp is None:
            return False                             # not started
        if stamp > self.newest[idx] and stamp <= self.stamp:
            self.newest[idx] = stamp
            if now is not None:
                self.progress[idx] = now
        if self.lost[idx]:
            self.lost[idx] = False
            self.late[idx] = 0
            self.events.append((OK, None, f'agent_{self.ids[idx]} answers again; waiting for it from now on'))
        if stamp != self.stamp or self.opened is None:       # closed: its answers are late now
            if stamp > self.stamp:
                self.ahead_wrenches[idx] += 1
                self.events.append(_ahead_event(self.ids[idx], idx, stamp, self.stamp))
            else:
                self.late_wrenches[idx] += 1         # after a timeout: that step went on without it
            return False
        if self.got[idx]:
            self.duplicate_wrenches[idx] += 1
            self.events.append((WARN, ('duplicate', idx), f'agent_{self.ids[idx]}: a second wrench for '
                                                          f't={stamp / NS_PER_S_FLOAT:.9g} s (two publishers?); '
                                                          'kept the first'))
            return False
        if u is None:
            self.rejected_wrenches[idx] += 1
            u = 0.0
        self.u[idx] = u
        self.got[idx] = True
        self.late[idx] = 0
        return bool((self.got | self.lost).all())

    def timed_out(self, now: float) -> bool:
        timeout = self.first_timeout if self.closed_steps == 0 else self.timeout
        if self.opened is None or now - self.opened <= timeout:
            return False
        if any(not self.got[idx] and not self.lost[idx] and now - self.progress[idx] <= timeout
               for idx in range(len(self.ids))):
            return False                             # still catching up: answers keep coming
        for idx, i in enumerate(self.ids):
            if not self.got[idx] and not self.lost[idx]:
                self.late[idx] += 1
                if self.late[idx] >= self.lost_after:
                    self.lost[idx] = True
                    if i not in self.ever_lost:
                        self.ever_lost.append(i)
                    self.events.append((WARN, None, f'agent_{i}: {self.late[idx]} wrench timeouts in a row; no longer '
                                              'waiting for it (zero wrench) until it answers again'))
        return True

    def missing(self) -> list:
        return [i for idx, i in enumerate(self.ids) if not self.got[idx]]

    def close(self) -> np.ndarray:
        for idx in range(len(self.ids)):
            if not self.got[idx]:                    # timed out or lost: zero wrench, one missed step
                self.zero_wrench_steps[idx] += 1
                self.u[idx] = 0.0
        self.opened = None
        self.closed_steps += 1
        return self.u

    def counts(self) -> dict:
        per = lambda xs: {str(i): int(n) for i, n in zip(self.ids, xs)}  # noqa: E731
        return {'zero_wrench_steps': per(self.zero_wrench_steps), 'rejected_wrenches': per(self.rejected_wrenches),
                'duplicate_wrenches': per(self.duplicate_wrenches), 'ahead_wrenches': per(self.ahead_wrenches),
                'late_wrenches': per(self.late_wrenches), 'lost_agents': list(self.ever_lost)}


# ============================================================================================
# The leader's schedule
# ============================================================================================

class LeaderSchedule:
    """Which leader steps a /clock reading asks for: every step through ``k + lead_steps``.

    The leader's trajectory does not depend on the agents, so it may run ahead; but /clock is
    input too: a reading that would take it more than ``max_jump`` steps past what it has
    published (a rogue or corrupt stamp; a legitimate jump is at most the queue depth) or a
    negative one is rejected (``rejected``, ``rejection`` for the caller's throttled log) and
    asks for nothing. Older readings ask for nothing (their steps are out already).
    """

    def __init__(self, dt_ns: int, lead_steps: int = 1, max_jump: int = 1000):
        self.dt_ns = int(dt_ns)
        self.lead_steps = int(lead_steps)
        self.max_jump = int(max_jump)
        self.next_k = 0                                  # next step whose state is not yet published
        self.rejected = 0
        self.rejection: str | None = None

    def due(self, clock_ns: int) -> range:
        self.rejection = None
        last = clock_ns // self.dt_ns + self.lead_steps
        if clock_ns < 0 or last - self.next_k >= self.max_jump:
            self.rejected += 1
            what = 'negative' if clock_ns < 0 else f'more than {self.max_jump} steps past step {self.next_k}'
            self.rejection = f'rejected /clock t={clock_ns / NS_PER_S_FLOAT:.9g} s: {what}'
            return range(0)
        steps = range(self.next_k, last + 1)
        self.next_k = max(self.next_k, last + 1)
        return steps
