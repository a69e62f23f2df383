"""geonn_ros.lockstep without processes: the agent's step and synchroniser, the plant's barrier, the leader's schedule.

No rclpy, no DDS: plain numbers in, decisions out. The graph tests (test_graph*.py) check the
nodes wire these classes to topics the same way.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geonn_ros.lockstep import AgentCore, AgentSync, LeaderSchedule, RealtimeHold, WrenchBarrier
from geonn_ros.metrics import Formation, MetricsAccumulator
from geonn_ros.scenario import load_scenario
from geonn_ros.sim import Leader, make_controller

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'paper.yaml'
DT = 1_000_000                                   # [ns]
S = 1_000_000_000


@pytest.fixture(scope='module')
def sc():
    return load_scenario(CONFIG)


def inputs(k: int, leader: Leader, g, xi):
    """(own, lead) of step k: the agent at (g, xi), the leader on its real trajectory."""
    t = k * DT / 1e9
    dxi0 = leader.control(t)
    lead = {'pose': leader.g[0].copy(), 'twist': leader.xi[0].copy(), 'accel': dxi0[0].copy()}
    leader.advance(t, 1e-3)
    return {'pose': g.copy(), 'twist': xi.copy()}, lead


def feed(sync: AgentSync, stamp: int, own: dict, lead: dict, order=('lpose', 'ltwist', 'laccel', 'twist', 'pose')):
    """Offer the five inputs of one stamp in ``order``; returns every step that became due."""
    due = []
    for key in order:
        if key.startswith('l'):
            due += list(sync.offer(True, key[1:], stamp, lead[key[1:]]))
        else:
            due += list(sync.offer(False, key, stamp, own[key]))
    return due


def tokens(stamp):
    """Stand-in inputs that name their stamp (the synchroniser never looks inside values)."""
    return {'pose': ('pose', stamp), 'twist': ('twist', stamp)}, \
        {'pose': ('lpose', stamp), 'twist': ('ltwist', stamp), 'accel': ('laccel', stamp)}


# =============================================================================================
# AgentSync, lockstep

def test_in_order_stamps_act_once_each_on_the_last_input():
    sync = AgentSync()
    for k in range(5):
        own, lead = tokens(k * DT)
        due = []
        for n, key in enumerate(('lpose', 'ltwist', 'laccel', 'twist', 'pose')):
            got = feed(sync, k * DT, own, lead, order=(key,))
            assert (got != []) == (n == 4), (k, key, got)
            due += got
        assert due == [(k * DT, own, lead)]
    assert sync.last_stamp == 4 * DT and sync.own == {} and sync.counts()['rejected_stamps'] == dict.fromkeys(
        ('ahead', 'behind', 'stale', 'duplicate'), 0)


def test_out_of_order_inputs_act_in_stamp_order():
    sync = AgentSync()
    (own0, lead0), (own1, lead1) = tokens(0), tokens(DT)
    # per topic in order (reliable DDS), across topics in any order: the leader's pose and twist
    # of step 1 and the agent's own pose of step 1 before the rest of step 0
    assert feed(sync, 0, own0, lead0, order=('lpose', 'ltwist')) == []
    assert feed(sync, DT, own1, lead1, order=('lpose', 'ltwist')) == []
    assert feed(sync, 0, own0, lead0, order=('pose',)) == []
    assert feed(sync, DT, own1, lead1, order=('pose',)) == []
    assert feed(sync, 0, own0, lead0, order=('twist',)) == []               # waits for the leader's accel of 0
    assert sync.waiting() == 0
    assert feed(sync, 0, own0, lead0, order=('laccel',)) == [(0, own0, lead0)]
    assert feed(sync, DT, own1, lead1, order=('laccel',)) == []
    assert feed(sync, DT, own1, lead1, order=('twist',)) == [(DT, own1, lead1)]
    assert sync.dropped == 0


def test_missing_leader_state_waits_then_drops_what_cannot_come():
    sync = AgentSync()
    (own0, lead0), (own1, lead1) = tokens(0), tokens(DT)
    assert feed(sync, 0, own0, lead0, order=('pose', 'twist')) == []
    assert sync.waiting() == 0                                   # complete own state, no leader: waiting
    assert feed(sync, 0, own0, lead0, order=('lpose', 'ltwist')) == []
    assert sync.waiting() == 0
    # the leader's accel of step 0 was overwritten in its queue; step 1 comes complete
    due = feed(sync, DT, own1, lead1)
    assert due == [(DT, own1, lead1)] and sync.dropped == 1 and sync.waiting() is None


def test_duplicates_are_rejected_and_the_first_kept():
    sync = AgentSync()
    own, lead = tokens(0)
    sync.offer(False, 'pose', 0, own['pose'])
    assert sync.offer(False, 'pose', 0, 'second copy') == ()
    assert sync.rejected['duplicate'] == 1 and 'duplicate' in sync.rejection
    due = feed(sync, 0, own, lead, order=('twist', 'lpose', 'ltwist', 'laccel'))
    assert due == [(0, own, lead)]                               # the first pose
    assert sync.offer(False, 'pose', 0, own['pose']) == () and sync.rejected['stale'] == 1
    assert sync.offer(True, 'accel', 0, lead['accel']) == () and sync.rejected['stale'] == 2


def test_stamp_ahead_of_the_clock_is_rejected():
    now = {'t': 0}
    sync = AgentSync(tolerance_ns=S // 10, clock=lambda: now['t'])
    own, lead = tokens(0)
    assert feed(sync, 50 * S, own, lead, order=('pose',)) == []   # clock 0 = not known: accepted (no bound)
    assert sync.rejected['ahead'] == 0
    sync = AgentSync(tolerance_ns=S // 10, clock=lambda: now['t'])
    now['t'] = 2 * S
    for kind in ('pose', 'twist'):
        assert sync.offer(False, kind, 50 * S, 'x') == ()
    assert sync.rejected['ahead'] == 2 and sync.own == {} and 'ahead' in sync.rejection
    assert sync.offer(True, 'pose', 50 * S, 'x') == () and sync.rejected['ahead'] == 3
    own, lead = tokens(2 * S + S // 20)                          # within the tolerance
    assert feed(sync, 2 * S + S // 20, own, lead) == [(2 * S + S // 20, own, lead)]


def test_stamp_far_behind_the_newest_is_rejected():
    sync = AgentSync(tolerance_ns=S)
    own, lead = tokens(5 * S)
    assert feed(sync, 5 * S, own, lead, order=('pose',)) == []
    assert sync.offer(False, 'twist', 3 * S, 'x') == () and sync.rejected['behind'] == 1
    assert sync.offer(False, 'twist', 4 * S + 1, 'x') == () and sync.rejected['behind'] == 1   # within: pending


def test_memory_is_bounded_without_a_leader():
    sync = AgentSync(max_pending=50)
    for k in range(200):
        own, lead = tokens(k * DT)
        feed(sync, k * DT, own, lead, order=('pose', 'twist'))
    assert len(sync.own) <= 51 and sync.dropped >= 149


# =============================================================================================
# AgentSync, real time (issue 9.4: one future stamp must not silence the agent)

def _realtime_run(sync, stamps, clock=None):
    """Real-time inputs: leader then own state of each stamp; returns the stamps acted on."""
    acted = []
    for s in stamps:
        if clock is not None:
            clock['t'] = s
        own, lead = tokens(s)
        acted += [st for st, _, _ in feed(sync, s, own, lead)]
    return acted


def test_realtime_future_stamp_is_rejected_against_the_clock():
    clock = {'t': 0}
    sync = AgentSync(realtime=True, tolerance_ns=S // 10, clock=lambda: clock['t'])
    assert _realtime_run(sync, [k * DT for k in range(1, 11)], clock) == [k * DT for k in range(1, 11)]
    own, lead = tokens(10 ** 6 * S)
    assert sync.offer(False, 'pose', 10 ** 6 * S, own['pose']) == ()
    assert sync.offer(False, 'twist', 10 ** 6 * S, own['twist']) == ()
    assert sync.rejected['ahead'] == 2
    later = [k * DT for k in range(11, 100)]
    assert _realtime_run(sync, later, clock) == later          # not silenced


def test_realtime_future_stamp_without_a_clock_costs_a_few_steps_then_resyncs():
    sync = AgentSync(realtime=True, resync_after=10)            # no clock known: no ahead bound
    assert _realtime_run(sync, [k * DT for k in range(1, 11)]) == [k * DT for k in range(1, 11)]
    own, _ = tokens(10 ** 6 * S)
    for kind in ('pose', 'twist'):
        sync.offer(False, kind, 10 ** 6 * S, own[kind])          # acts on it (latest leader state)
    assert sync.last_stamp == 10 ** 6 * S
    later = [k * DT for k in range(11, 100)]
    acted = _realtime_run(sync, later)
    assert sync.resyncs >= 1 and acted == later[10:], acted[:3]   # 10 stale stamps, then on again
    # pose and twist of 9 stamps and the pose of the 10th (which resyncs; its twist alone is dropped)
    assert sync.rejected['behind'] + sync.rejected['stale'] == 19 and sync.dropped == 1


def test_lockstep_rogue_future_step_without_a_clock_resyncs():
    """A complete rogue step stamped far ahead (no /clock to bound it) is acted on; the real stream,
    now stale on both own and leader side, is taken again after ``resync_after`` stamps."""
    sync = AgentSync(resync_after=10)
    acted = []
    for k in range(40):
        own, lead = tokens(k * DT)
        acted += [st for st, _, _ in feed(sync, k * DT, own, lead)]
        if k == 5:
            own, lead = tokens(10 ** 6 * S)
            acted += [st for st, _, _ in feed(sync, 10 ** 6 * S, own, lead)]
    real = [k * DT for k in range(40)]
    assert acted[:7] == real[:6] + [10 ** 6 * S]
    assert acted[7:] == real[16:] and sync.resyncs == 2 and sync.lead.keys() <= {39 * DT}, acted


def test_realtime_holds_the_newest_leader_state():
    sync = AgentSync(realtime=True)
    (_, lead1), (_, lead2) = tokens(DT), tokens(2 * DT)
    for kind in ('pose', 'twist', 'accel'):
        sync.offer(True, kind, 2 * DT, lead2[kind])
    for kind in ('pose', 'twist', 'accel'):                       # an older one completing later
        sync.offer(True, kind, DT, lead1[kind])
    assert sync.rejected['stale'] == 3
    own, _ = tokens(3 * DT)
    sync.offer(False, 'pose', 3 * DT, own['pose'])
    assert sync.offer(False, 'twist', 3 * DT, own['twist']) == [(3 * DT, own, lead2)]


# =============================================================================================
# AgentCore

def _reference(sc, aid=1):
    return make_controller('nn', sc, [aid]), Formation(sc.agent(aid).offset[None])


def test_agent_core_step_is_the_law(sc):
    core = AgentCore(sc, 'nn', 1)
    ctrl, formation = _reference(sc)
    metrics = MetricsAccumulator([1], sc.settle_time, sc.diverge_pos_err)
    leader = Leader(sc)
    a = sc.agent(1)
    for k in range(20):
        own, lead = inputs(k, leader, a.g0, a.xi0)
        step = core.step(k * DT, own, lead)
        g_d, xi_d, dxi_d = formation.desired(lead['pose'], lead['twist'], lead['accel'])
        u = ctrl.step(k * DT / 1e9, own['pose'][None], own['twist'][None], g_d, xi_d, dxi_d)
        metrics.update(k * DT / 1e9, own['pose'][None], own['twist'][None], g_d, xi_d, u)
        assert step.bad is None and np.array_equal(step.u, u[0]), k
    assert np.linalg.norm(step.u) > 0
    assert core.summary() == {**metrics.agents()[0], 'steps': 20, 'bad_input_steps': 0}


@pytest.mark.parametrize('spoil', ['nan-own-pose', 'inf-leader-twist', 'error-string'])
def test_bad_input_zero_wrench_counted_no_learning_step(sc, spoil):
    core = AgentCore(sc, 'nn', 1)
    ctrl, formation = _reference(sc)
    leader = Leader(sc)
    a = sc.agent(1)
    for k in range(12):
        own, lead = inputs(k, leader, a.g0, a.xi0)
        if k == 5:
            if spoil == 'nan-own-pose':
                own['pose'][1, 3] = np.nan
            elif spoil == 'inf-leader-twist':
                lead['twist'][4] = np.inf
            else:
                own['twist'] = 'TwistStamped.twist.linear.z is not finite (inf)'
        step = core.step(k * DT, own, lead)
        if k == 5:
            assert step.bad and np.array_equal(step.u, np.zeros(6)) and core.bad_input_steps == 1
            continue
        g_d, xi_d, dxi_d = formation.desired(lead['pose'], lead['twist'], lead['accel'])
        u = ctrl.step(k * DT / 1e9, own['pose'][None], own['twist'][None], g_d, xi_d, dxi_d)
        assert step.bad is None and np.array_equal(step.u, u[0]), k      # as if step 5 had not been there
    assert core.summary()['bad_input_steps'] == 1 and core.summary()['steps'] == 12


def test_non_finite_controller_output_gives_zero_wrench(sc):
    core = AgentCore(sc, 'pd', 1)
    leader = Leader(sc)
    own, lead = inputs(0, leader, sc.agent(1).g0, sc.agent(1).xi0)
    own['twist'] = np.array([0, 0, 0, 1e308, 0, 0])              # finite input; the law (gain 4) overflows
    step = core.step(0, own, lead)
    assert step.bad == 'controller output is not finite' and np.array_equal(step.u, np.zeros(6))


def test_observe_gives_the_metrics_of_step(sc):
    core, seen = AgentCore(sc, 'nn', 1), AgentCore(sc, None, 1)
    leader = Leader(sc)
    a = sc.agent(1)
    for k in range(10):
        own, lead = inputs(k, leader, a.g0, a.xi0)
        step = core.step(k * DT, own, lead)
        obs = seen.observe(k * DT, own, lead, step.u)
        assert np.array_equal(obs.g_d, step.g_d)
    own['pose'] = 'bad'
    assert seen.observe(10 * DT, own, lead, np.zeros(6)) is None
    assert seen.metrics.agents() == core.metrics.agents()


def test_monitor_row_layout(sc):
    core = AgentCore(sc, 'nn', 1)
    leader = Leader(sc)
    step = core.step(0, *inputs(0, leader, sc.agent(1).g0, sc.agent(1).xi0))
    row, level, message, values = core.monitor(step)
    assert len(row) == 18 and row[0] == 0.0 and all(np.isfinite(row)) and level in (0, 1)
    assert {'W_norm', 'r1'} <= set(values)


# =============================================================================================
# WrenchBarrier (plant, lockstep)

U1, U2 = np.arange(6.0), -np.arange(6.0)


def test_barrier_completes_when_every_agent_answered():
    b = WrenchBarrier([1, 2], timeout=1.0, lost_after=3)
    assert b.offer(0, 0, U1) is False                           # not open yet: ignored
    b.open(0, now=0.0)
    assert b.offer(0, 0, U1) is False and b.offer(1, 0, U2) is True
    assert np.array_equal(b.close(), np.stack([U1, U2]))
    assert b.counts()['zero_wrench_steps'] == {'1': 0, '2': 0}


def test_barrier_duplicate_ahead_late_rejected():
    b = WrenchBarrier([1, 2], timeout=1.0, lost_after=3)
    b.open(5 * DT, now=0.0)
    assert b.offer(0, 6 * DT, U2) is False                       # ahead of the step: cannot be an answer
    assert b.offer(0, 4 * DT, U2) is False                       # late (an earlier step)
    assert b.offer(0, 5 * DT, U1) is False
    assert b.offer(0, 5 * DT, U2) is False                       # second publisher: first kept
    assert b.offer(1, 5 * DT, None) is True                      # unusable content: applied as zero
    assert np.array_equal(b.close(), np.stack([U1, np.zeros(6)]))
    c = b.counts()
    assert (c['ahead_wrenches'], c['late_wrenches'], c['duplicate_wrenches'], c['rejected_wrenches']) == (
        {'1': 1, '2': 0}, {'1': 1, '2': 0}, {'1': 1, '2': 0}, {'1': 0, '2': 1})
    assert [key for _, key, _ in b.events] == [('ahead', 0), ('duplicate', 0)]


def test_barrier_timeout_lost_agent_and_rejoin():
    b = WrenchBarrier([1, 2], timeout=0.5, lost_after=3)
    t = 0.0
    for k in range(3):                                           # agent 2 silent: three timeouts in a row
        b.open(k * DT, now=t)
        assert b.offer(0, k * DT, U1) is False
        assert not b.timed_out(t + 0.4)
        assert b.timed_out(t + 0.6) and b.missing() == [2]
        assert np.array_equal(b.close()[1], np.zeros(6))
        t += 1.0
    assert b.lost[1] and b.counts()['lost_agents'] == [2]
    b.open(3 * DT, now=t)
    assert b.offer(0, 3 * DT, U1) is True                        # lost: not waited for
    b.close()
    b.open(4 * DT, now=t)
    assert b.offer(1, 2 * DT, U2) is False and not b.lost[1]     # any wrench of it: waited for again
    assert b.offer(0, 4 * DT, U1) is False
    assert b.offer(1, 4 * DT, U2) is True
    b.close()
    b.open(5 * DT, now=t)
    assert b.offer(0, 5 * DT, U1) is False and b.timed_out(t + 1.0)
    b.close()                                                    # the last step, closed after a timeout:
    assert b.offer(1, 5 * DT, U2) is False                       # its late answer completes nothing
    c = b.counts()
    assert c['zero_wrench_steps'] == {'1': 0, '2': 5} and c['lost_agents'] == [2] and c['late_wrenches']['2'] == 2
    assert any('answers again' in text for _, _, text in b.events)
    assert any('3 wrench timeouts in a row' in text for _, _, text in b.events)


def test_realtime_hold():
    h = RealtimeHold([1, 2])
    h.open(0)
    assert np.array_equal(h.close(), np.zeros((2, 6)))           # nothing yet: zero, two deadlines missed
    h.open(DT)
    h.offer(0, DT, U1)
    h.offer(0, 2 * DT, U2)                                       # ahead of the published step: ignored
    h.offer(1, 0, U2)
    h.offer(1, 0, U1)                                            # same stamp again: duplicate
    assert np.array_equal(h.close(), np.stack([U1, U2]))
    h.open(2 * DT)
    h.offer(0, 0, U2)                                            # older than the held one: ignored
    assert np.array_equal(h.close(), np.stack([U1, U2]))         # held
    c = h.counts()
    assert h.missed_deadlines == [2, 2] and c['zero_wrench_steps'] == {'1': 1, '2': 1}
    assert c['ahead_wrenches'] == {'1': 1, '2': 0} and c['duplicate_wrenches'] == {'1': 0, '2': 1}
    assert c['late_wrenches'] == {'1': 1, '2': 0}


# =============================================================================================
# LeaderSchedule

def test_leader_schedule():
    s = LeaderSchedule(DT, lead_steps=1, max_jump=1000)
    assert list(s.due(0)) == [0, 1]
    assert list(s.due(DT)) == [2]
    assert list(s.due(DT)) == [] and list(s.due(0)) == []          # repeated / older: nothing new
    assert list(s.due(10 ** 6 * S)) == [] and s.rejected == 1 and 'more than 1000 steps' in s.rejection
    assert list(s.due(-S)) == [] and s.rejected == 2
    assert list(s.due(4 * DT)) == [3, 4, 5] and s.rejection is None


def test_lockstep_module_needs_no_rclpy():
    code = ('import sys, geonn_ros.lockstep; bad = [m for m in sys.modules if m.split(".")[0] in '
            '("rclpy", "msg_adapters", "rosidl_runtime_py")]; print(bad); sys.exit(1 if bad else 0)')
    r = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
