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

from geonn_ros.lockstep import STREAMS, AgentCore, AgentSync, LeaderSchedule, WrenchBarrier
from geonn_ros.metrics import Formation, MetricsAccumulator
from geonn_ros.realtime import (
    ControlGate,
    ControlTiming,
    PublishGrid,
    Samples,
    TickStats,
    WrenchHold,
    integrate_elapsed,
    substeps,
)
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



def test_lockstep_without_clock_the_streams_bound_each_other():
    """clock=STREAMS (the lockstep agent: no /clock): a stamp far past the newest accepted input
    stamp is rejected as ahead; in-order steps (the leader one step ahead) never are."""
    sync = AgentSync(tolerance_ns=S // 10, clock=STREAMS)
    assert feed(sync, 0, *tokens(0), order=('lpose', 'ltwist', 'laccel')) == []
    for k in range(30):
        own, lead = tokens(k * DT)
        feed(sync, (k + 1) * DT, *tokens((k + 1) * DT), order=('lpose', 'ltwist', 'laccel'))   # leader ahead
        assert feed(sync, k * DT, own, lead, order=('pose', 'twist')) == [(k * DT, own, lead)]
    assert sync.rejected['ahead'] == 0 and sync.last_stamp == 29 * DT
    for kind in ('pose', 'twist'):                                # a rogue own state 50 s ahead
        assert sync.offer(False, kind, 50 * S, 'x') == ()
    assert sync.rejected['ahead'] == 2 and 'ahead' in sync.rejection
    assert sync.offer(True, 'pose', 50 * S, 'x') == () and sync.rejected['ahead'] == 3   # a rogue leader one
    own, lead = tokens(30 * DT)
    assert feed(sync, 30 * DT, own, lead, order=('pose', 'twist')) == [(30 * DT, own, lead)]   # not silenced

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


# =============================================================================================
# Real time (geonn_ros.realtime): substeps, tick timing, the plant's wrench hold, epoch file

def test_realtime_module_needs_no_rclpy():
    code = ('import sys, geonn_ros.realtime; bad = [m for m in sys.modules if m.split(".")[0] in '
            '("rclpy", "msg_adapters")]; print(bad); sys.exit(1 if bad else 0)')
    r = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize('elapsed, n', [(0, 0), (-5, 0), (1, 1), (DT, 1), (DT + 1, 2), (3 * DT, 3), (37 * DT // 10, 4)])
def test_substeps_cover_the_elapsed_time_in_at_most_max_substep(elapsed, n):
    got, h = substeps(elapsed, DT)
    assert got == n
    if n:
        assert elapsed / n <= DT and h == elapsed // n


def test_late_ticks_integrate_the_elapsed_wall_time(sc):
    """A timer with jitter (0.3..4.7 ms ticks) integrated with substeps <= 1 ms lands on the state of a
    uniform 1 ms integration of the same time span; counting each tick as one 1 ms step does not."""
    from geonn_ros.model import step_rkmk4
    from geonn_ros.sim import Plant
    rng = np.random.default_rng(1)
    ticks = np.cumsum(rng.integers(300_000, 4_700_000, size=200))
    end = int(ticks[-1])
    u = np.tile([0.1, -0.2, 0.05, 1.0, -0.5, 11.0], (3, 1))
    ref, rt, naive = Plant(sc), Plant(sc), Plant(sc)
    n_ref = end // 100_000                                         # 0.1 ms steps: the reference
    ref.g, ref.xi = step_rkmk4(ref.model, 0.0, end / S, ref.g, ref.xi, u, n_ref)
    t = 0
    for now in ticks:
        rt.g, rt.xi, _ = integrate_elapsed(rt.model, t, int(now), rt.g, rt.xi, u, DT)
        naive.g, naive.xi = step_rkmk4(naive.model, t / S, 1e-3, naive.g, naive.xi, u, 1)
        t = int(now)
    err_rt = np.abs(rt.g[:, :3, 3] - ref.g[:, :3, 3]).max()
    err_naive = np.abs(naive.g[:, :3, 3] - ref.g[:, :3, 3]).max()
    assert err_rt < 1e-6, err_rt
    assert err_naive > 0.1, err_naive                              # the physics would be wrong (0.5 m)


def test_integrate_elapsed_is_rkmk4_in_the_substeps_of_substeps(sc):
    """The plant's and the leader's one real-time integration: step_rkmk4 over [t, target] in
    substeps(target - t) substeps, bit for bit; nothing elapsed: the arrays untouched, n = 0."""
    from geonn_ros.model import step_rkmk4
    from geonn_ros.realtime import MAX_SUBSTEP_NS, MAX_SUBSTEP_S
    from geonn_ros.sim import Plant
    assert MAX_SUBSTEP_NS == int(MAX_SUBSTEP_S * S) == 1_000_000
    p = Plant(sc)
    u = np.tile([0.1, -0.2, 0.05, 1.0, -0.5, 11.0], (3, 1))
    t, target = 7_300_000, 10_850_001                              # 3.55 ms: 4 substeps of <= 1 ms
    g, xi, n = integrate_elapsed(p.model, t, target, p.g, p.xi, u)
    want_g, want_xi = step_rkmk4(p.model, t / S, (target - t) / S, p.g, p.xi, u, 4)
    assert n == 4 == substeps(target - t, MAX_SUBSTEP_NS)[0]
    assert np.array_equal(g, want_g) and np.array_equal(xi, want_xi)
    for late in (t, t - 1):
        g0, xi0, n0 = integrate_elapsed(p.model, t, late, p.g, p.xi, u)
        assert n0 == 0 and g0 is p.g and xi0 is p.xi


def test_tick_stats_lateness_missed_deadlines_and_skipped_periods():
    ts = TickStats(5 * DT)
    for now in (0, 5 * DT, 10 * DT + DT // 2, 15 * DT, 31 * DT, 35 * DT, 40 * DT):
        ts.tick(now)
    # 31 ms is 11 ms late for the 20 ms grid point: one missed deadline, 20 and 25 ms skipped
    assert ts.ticks == 7 and ts.missed == 1 and ts.skipped == 2
    assert ts.lateness_ms.values == [0.0, 0.0, 0.5, 0.0, 11.0, 0.0, 0.0]
    assert ts.rate_hz() == pytest.approx(6 / 0.040)
    s = ts.summary('tick_')
    assert s['tick_missed_deadlines'] == 1 and s['tick_jitter_max_ms'] == 11.0 and s['tick_jitter_p50_ms'] == 0.0
    on_time = TickStats(5 * DT)
    for k in range(100):
        on_time.tick(k * 5 * DT + DT)                              # 1 ms late each: within the period
    assert on_time.missed == 0 and on_time.skipped == 0


def test_control_gate_phase_locks_to_the_states_and_never_waits():
    g = ControlGate(5 * DT)                                       # window 2.5 ms, slack 0.5 ms
    assert not g.on_timer(0) and g.on_state(123)                  # the first state releases at once
    g.acted(123, True)                                            # step 0; step 1 due at 5 ms
    assert not g.on_state(123 + 2 * DT) and g.on_state(123 + 2 * DT + DT // 2)   # window: [2.5 ms, ...)
    assert not g.on_timer(123 + 5 * DT + DT // 2 - 1) and g.on_timer(123 + 5 * DT + DT // 2)   # no state: fallback
    rng = np.random.default_rng(0)
    for k in range(1, 201):                                       # states every 5 ms, +-2 ms jitter
        t_state = 123 + k * 5 * DT + int(rng.integers(-2 * DT, 2 * DT))
        if g.on_state(t_state):
            g.acted(t_state, True)
    assert g.by_state == 201 and g.missed == 0 and g.skipped == 0
    assert g.rate_hz() == pytest.approx(200.0, rel=0.01)
    fast = ControlGate(5 * DT)                                    # states at 1 kHz: still 200 Hz steps
    for t in range(0, 1000 * DT, DT):
        if fast.on_state(t):
            fast.acted(t, True)
    assert fast.ticks in (200, 201) and fast.rate_hz() == pytest.approx(200.0, rel=0.01)
    g.acted(g.due + 6 * DT, False)                                # a stall: 6 ms past due
    assert g.missed == 1 and g.skipped == 1 and g.lateness_ms.values[-1] == pytest.approx(6.0)
    late_first = ControlGate(5 * DT)                              # anchored on a first state 3 ms late
    late_first.acted(3 * DT, True)
    by = []
    for k in range(1, 50):                                        # the states really come at 5k ms
        t = k * 5 * DT
        if late_first.on_state(t):
            late_first.acted(t, True, t)
            by.append('state')
        elif late_first.on_timer(t + 3 * DT + DT // 2):           # the fallback timer acts on it
            late_first.acted(t + 3 * DT + DT // 2, False, t)
            by.append('timer')
    assert by[0] == 'timer' and set(by[1:]) == {'state'} and late_first.rephased == 1, by


def test_control_timing_percentiles():
    ct = ControlTiming(5 * DT)
    for k in range(100):
        ct.ticks.acted(k * 5 * DT, by_state=True)
        ct.acted_on(received_ns=k * 5 * DT, published_ns=k * 5 * DT + (k % 10) * DT // 10, age_ns=k * DT)
    s = ct.summary()
    assert s['control_rate_hz'] == pytest.approx(200.0) and s['missed_deadlines'] == 0 and s['acted_ticks'] == 100
    assert s['latency_p50_ms'] == pytest.approx(0.45) and s['latency_p99_ms'] == pytest.approx(0.9)
    assert s['state_age_p99_ms'] == pytest.approx(np.percentile(np.arange(100.0), 99))
    assert ct.summary(last=10)['state_age_p50_ms'] == pytest.approx(94.5)
    smp = Samples(cap=10)
    for k in range(25):
        smp.add(k)
    assert smp.count == 25 and len(smp.values) <= 10 and smp.values[-1] == 24


U1, U2 = np.arange(6.0), -np.arange(6.0)


def test_wrench_hold_newest_wins_and_zero_before_first():
    h = WrenchHold([1, 2], timeout_ns=100 * DT)
    t0 = 10 ** 18
    assert np.array_equal(h.wrenches(t0), np.zeros((2, 6)))
    assert h.offer(0, t0, U1, t0) and not h.offer(0, t0, U2, t0)           # same stamp: duplicate
    assert h.offer(1, t0 + 5 * DT, U2, t0 + 5 * DT)
    assert not h.offer(1, t0 + 4 * DT, U1, t0 + 6 * DT)                    # overtaken on the way: late
    assert np.array_equal(h.wrenches(t0 + 6 * DT), np.stack([U1, U2]))     # held
    assert not h.offer(0, t0 + 10 * S, U2, t0 + 7 * DT)                    # far ahead of the clock
    assert np.array_equal(h.wrenches(t0 + 7 * DT), np.stack([U1, U2]))
    assert h.offer(0, t0 + 8 * DT, None, t0 + 8 * DT)                      # unusable content: zero
    assert np.array_equal(h.wrenches(t0 + 8 * DT), np.stack([np.zeros(6), U2]))
    c = h.counts()
    assert c['zero_before_first_wrench'] == {'1': 1, '2': 1} and c['duplicate_wrenches'] == {'1': 1, '2': 0}
    assert c['late_wrenches'] == {'1': 0, '2': 1} and c['ahead_wrenches'] == {'1': 1, '2': 0}
    assert c['rejected_wrenches'] == {'1': 1, '2': 0} and c['wrenches_received'] == {'1': 2, '2': 1}
    assert c['wrench_timeouts'] == {'1': 0, '2': 0} and c['zero_wrench_ticks'] == {'1': 0, '2': 0}




def test_barrier_step_0_waits_first_timeout():
    """The first step waits first_timeout (the first samples may come with the reliable repair), later ones timeout."""
    b = WrenchBarrier([1, 2], timeout=0.2, lost_after=3, first_timeout=5.0)
    b.open(0, now=0.0)
    b.offer(0, 0, U1, now=0.0)
    assert not b.timed_out(4.9) and b.timed_out(5.1) and b.missing() == [2]
    b.close()
    b.open(DT, now=6.0)
    b.offer(0, DT, U1, now=6.0)
    assert not b.timed_out(6.19) and b.timed_out(6.21)
    assert WrenchBarrier([1], timeout=0.5, lost_after=3, first_timeout=0.1).first_timeout == 0.5

def test_barrier_waits_while_a_resumed_agent_drains_its_backlog():
    """After a stall an agent answers its old steps one by one: each newer answer is progress
    and moves its deadline; once the answers stop coming, the timeout applies as before."""
    b = WrenchBarrier([1, 2], timeout=0.5, lost_after=3)
    t = 0.0
    for k in range(3):                                           # agent 2 stalled: lost
        b.open(k * DT, now=t)
        b.offer(0, k * DT, U1, now=t)
        assert b.timed_out(t + 0.6)
        b.close()
        t += 0.6
    for k in range(3, 50):                                       # the plant goes on without it
        b.open(k * DT, now=t)
        assert b.offer(0, k * DT, U1, now=t) is True
        b.close()
    b.open(50 * DT, now=t)
    assert b.offer(1, 3 * DT, U2, now=t) is False and not b.lost[1]   # resumed: answers again (late)
    assert b.offer(0, 50 * DT, U1, now=t) is False                   # so it is waited for
    for k in range(4, 50):                                       # 46 more late answers, 0.3 s apart
        t += 0.3
        assert b.offer(1, k * DT, U2, now=t) is False
        assert not b.lost[1] and not b.timed_out(t + 0.4), k     # progress: still waited for
    assert b.offer(1, 50 * DT, U2, now=t + 0.3) is True          # caught up
    c = b.counts()
    assert c['zero_wrench_steps'] == {'1': 0, '2': 50} and c['late_wrenches']['2'] == 47
    b.close()
    b.open(51 * DT, now=t + 1.0)
    assert b.offer(1, 40 * DT, U2, now=t + 1.1) is False         # an old stamp again: no progress
    assert not b.timed_out(t + 1.5) and b.timed_out(t + 1.6) and b.missing() == [1, 2]

def test_wrench_hold_times_out_to_zero_and_recovers():
    h = WrenchHold([1], timeout_ns=100 * DT)
    h.offer(0, 0, U1, 0)
    assert np.array_equal(h.wrenches(100 * DT)[0], U1)                     # at the timeout: still held
    for k in (101, 150, 200):
        assert np.array_equal(h.wrenches(k * DT)[0], np.zeros(6))          # silent too long: zero
    h.offer(0, 201 * DT, U2, 201 * DT)
    assert np.array_equal(h.wrenches(202 * DT)[0], U2)
    c = h.counts()
    assert c['wrench_timeouts'] == {'1': 1} and c['zero_wrench_ticks'] == {'1': 3}
    assert any('answers again' in text for _, _, text in h.events)
    assert any('no wrench for more than 100 ms' in text for _, _, text in h.events)


def test_publish_grid_once_per_point_reached():
    g = PublishGrid(5 * DT)
    due = [t for t in range(0, 30 * DT, DT // 2) if g.due(t)]
    assert due == [0, 5 * DT, 10 * DT, 15 * DT, 20 * DT, 25 * DT] and g.published == 6
    g2 = PublishGrid(5 * DT)
    assert g2.due(0) and g2.due(17 * DT) and not g2.due(19 * DT) and g2.due(20 * DT)   # a late tick: once


def test_agent_core_steps_its_controller_at_the_control_period(sc):
    assert AgentCore(sc, 'nn', 1).ctrl.dt == sc.dt
    assert AgentCore(sc, 'nn', 1, dt=0.005).ctrl.dt == 0.005


def test_realtime_sync_keeps_only_the_newest_complete_own_state():
    """The real-time agent keeps the last due step of each offer: older own states are never acted on
    after a newer one (stale), and a late leader state does not replace the held one."""
    sync = AgentSync(realtime=True, tolerance_ns=S)
    for kind, v in tokens(DT)[1].items():
        sync.offer(True, kind, DT, v)
    own2, _ = tokens(2 * DT)
    own3, _ = tokens(3 * DT)
    sync.offer(False, 'pose', 3 * DT, own3['pose'])
    assert [d[0] for d in sync.offer(False, 'twist', 3 * DT, own3['twist'])] == [3 * DT]
    sync.offer(False, 'pose', 2 * DT, own2['pose'])                        # older than the acted-on one
    assert sync.offer(False, 'twist', 2 * DT, own2['twist']) == () and sync.rejected['stale'] == 2


def test_wrench_hold_does_not_blame_the_agents_for_the_plants_own_stall():
    h = WrenchHold([1], timeout_ns=100 * DT)
    h.offer(0, 0, U1, 0)
    for k in range(0, 60):
        h.wrenches(k * DT)                                                 # the plant ticks every 1 ms
    assert np.array_equal(h.wrenches(180 * DT)[0], U1)                     # it stalled 120 ms: hold
    assert np.array_equal(h.wrenches(181 * DT)[0], U1)                     # the queued wrenches come next
    h.offer(0, 170 * DT, U2, 181 * DT)
    assert np.array_equal(h.wrenches(182 * DT)[0], U2)
    for k in range(183, 282):
        h.wrenches(k * DT)
    assert np.array_equal(h.wrenches(282 * DT)[0], np.zeros(6))           # then a real silence: zero
    c = h.counts()
    assert c['plant_stalls'] == 1 and c['wrench_timeouts'] == {'1': 1}
