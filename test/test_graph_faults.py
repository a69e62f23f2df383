"""Faults and bad input on the real node processes (docs/DESIGN.md 8: one line on stderr, exit 2; 7.4).

- an agent id not in the config, a parameter out of range: one clear line naming it, exit 2;
- NaN / non-unit quaternion / inf in a received message: zero wrench (never NaN on a topic),
  an ERROR on /diagnostics, recovery with the next good sample (single agent node driven by a
  probe that plays plant and leader step by step);
- a silent leader: the agent waits, warns on stderr, publishes no wrench;
- an agent SIGKILLed mid-run: the plant goes on after its wrench_timeout, the other agents
  finish unaffected, the plant's summary counts the killed agent's missed steps;
- stamps are input (issue 9.4): in real time a rogue pose + twist stamped far in the future is
  rejected, counted and logged, and the agent answers every later step; a second publisher on
  a topic a node subscribes to is flagged in its summary (``degraded.duplicate_publishers``);
- a bad ROS argument (``--ros-args -x``): one line, exit 2, for every node.
"""
from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import AccelStamped, PoseStamped, TwistStamped, WrenchStamped
from graph_support import (
    CONFIG,
    IDS,
    METRICS,
    ROOT,
    UP_TIMEOUT,
    Probe,
    latest_qos,
    log_of,
    start_graph,
    wait_stepping,
    write_config,
)
from rosgraph_msgs.msg import Clock
from support import in_process

import msg_adapters as ma
from geonn_ros.graph_spec import node_argv
from geonn_ros.lockstep import AgentCore
from geonn_ros.ros.launcher import ProcessGroup, ros_env
from geonn_ros.run import END_STOP_GRACE_S
from geonn_ros.scenario import load_scenario
from geonn_ros.sim import Leader

DT_NS = 1_000_000


def _run_to_exit(tmp_path, kind: str, params: dict, timeout: float = 30.0):
    """Start one node, wait for it to exit; (exit code, stderr text)."""
    with ProcessGroup(env=ros_env(), log_dir=tmp_path / 'logs') as group:
        group.start(kind, node_argv(kind, params))
        rc = group.wait_for(kind, timeout=timeout)[kind]
    return rc, group.children[kind].stderr_path.read_text(errors='replace')


def _one_clear_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f'expected one line on stderr, got:\n{err}'
    assert 'Traceback' not in err
    return lines[0]


# ----------------------------------------------------------------------------------------------
# (a) agent ids not in the config, (e) parameters out of range: rejected by name, exit 2

@pytest.mark.parametrize('kind,params,needle', [
    ('agent', {'id': 7}, '`id` = 7 is not an agent'),
    ('plant', {'agent_ids': [1, 7]}, 'agent id 7 is not in'),
    ('agent', {'id': 1, 'nn.rho1': -5.0}, '`nn.rho1` rejected'),
    ('agent', {'id': 1, 'dt': 5.0}, '`dt` rejected'),
    ('plant', {'dt': 5.0}, '`dt` rejected'),
    ('leader', {'dt': 5.0}, '`dt` rejected'),
    ('plant', {'wrench_timeout': -1.0}, '`wrench_timeout` rejected'),
    ('agent', {'id': 1, 'duration': float('nan')}, '`duration`'),
], ids=['agent-id-7', 'plant-ids-1-7', 'agent-rho1', 'agent-dt', 'plant-dt', 'leader-dt', 'plant-timeout',
        'agent-nan'])
def test_bad_parameter_is_one_line_and_exit_2(tmp_path, kind, params, needle):
    rc, err = _run_to_exit(tmp_path, kind, {'config': str(CONFIG), **params})
    assert rc == 2, err
    line = _one_clear_line(err)
    assert line.startswith(f'{kind}: error:') and needle in line, line


# ----------------------------------------------------------------------------------------------
# (b) bad samples into one agent node; (c) silent leader

class AgentDriver:
    """Plays plant and leader for agent <aid>: publishes its five inputs of stamp k, collects the outputs."""

    def __init__(self, probe: Probe, aid: int = 1):
        self.probe, self.aid = probe, aid
        sc = load_scenario(CONFIG)
        self.leader = Leader(sc)
        self.dt = sc.dt
        self.g = sc.agent(aid).g0.copy()
        self.reference = AgentCore(sc, 'nn', aid)              # the agent's step, in this process
        self.pubs = {
            'pose': probe.publisher(PoseStamped, f'/agent_{aid}/pose'),
            'twist': probe.publisher(TwistStamped, f'/agent_{aid}/twist'),
            'lpose': probe.publisher(PoseStamped, '/leader/pose'),
            'ltwist': probe.publisher(TwistStamped, '/leader/twist'),
            'laccel': probe.publisher(AccelStamped, '/leader/accel'),
        }
        self.wrench = probe.collect(WrenchStamped, f'/agent_{aid}/wrench')
        self.diag = probe.collect(DiagnosticArray, '/diagnostics')

    def wait_matched(self, timeout=UP_TIMEOUT):
        wrench = self.probe.readers[f'/agent_{self.aid}/wrench']
        self.probe.spin_until(lambda: all(p.get_subscription_count() >= 1 for p in self.pubs.values())
                              and wrench.get_publisher_count() >= 1, timeout, f'agent_{self.aid} matched')
        self.probe.spin_for(0.5)                  # let the agent's side of each pair match too

    def messages(self, k: int) -> dict:
        """Good inputs of step k (leader on its real trajectory; the agent at rest at its start)."""
        t, stamp = k * self.dt, k * DT_NS
        dxi0 = self.leader.control(t)
        msgs = {'pose': ma.matrix_to_pose_stamped(self.g, stamp),
                'twist': ma.xi_to_twist_stamped(np.zeros(6), stamp),
                'lpose': ma.matrix_to_pose_stamped(self.leader.g[0], stamp),
                'ltwist': ma.xi_to_twist_stamped(self.leader.xi[0], stamp),
                'laccel': ma.dxi_to_accel_stamped(dxi0[0], stamp)}
        self.leader.advance(t, self.dt)
        return msgs

    def reference_u(self, k: int, msgs: dict) -> np.ndarray:
        """The wrench the agent must answer good inputs ``msgs`` of step k with (same decoding, same law)."""
        own = {'pose': ma.pose_to_matrix(msgs['pose']), 'twist': ma.twist_to_xi(msgs['twist'])}
        lead = {'pose': ma.pose_to_matrix(msgs['lpose']), 'twist': ma.twist_to_xi(msgs['ltwist']),
                'accel': ma.accel_to_dxi(msgs['laccel'])}
        step = self.reference.step(k * DT_NS, own, lead)
        assert step.bad is None, step.bad
        return step.u

    def publish(self, msgs: dict, only=None) -> None:
        for key, msg in msgs.items():
            if only is None or key in only:
                self.pubs[key].publish(msg)

    def wrench_at(self, k: int, timeout: float = 10.0) -> np.ndarray:
        def find():
            for _, m in self.wrench:
                if ma.header_ns(m) == k * DT_NS:
                    return m
        m = self.probe.spin_until(find, timeout, f'wrench of step {k}')
        u = np.array([m.wrench.torque.x, m.wrench.torque.y, m.wrench.torque.z,
                      m.wrench.force.x, m.wrench.force.y, m.wrench.force.z])
        return u

    def statuses_at(self, k: int, timeout: float = 5.0) -> list:
        def find():
            return [s for _, a in self.diag if ma.header_ns(a) == k * DT_NS for s in a.status
                    if s.hardware_id == f'agent_{self.aid}']
        return self.probe.spin_until(find, timeout, f'diagnostics of step {k}')


def _nan_position(m):
    m.pose.position.y = float('nan')
    return m


def _double_quaternion(m):
    q = m.pose.orientation
    q.x, q.y, q.z, q.w = 0.0, 0.0, 0.0, 2.0               # |q| = 2
    return m


def _inf_twist(m):
    m.twist.linear.z = float('inf')
    return m


BAD = {3: ('pose', _nan_position), 6: ('lpose', _double_quaternion), 9: ('ltwist', _inf_twist)}


def test_bad_samples_give_zero_wrench_error_and_recovery(tmp_path):
    with ProcessGroup(env=ros_env(), log_dir=tmp_path / 'logs') as group, Probe() as probe:
        drv = AgentDriver(probe)
        group.start('agent_1', node_argv('agent', {'config': str(CONFIG), 'id': 1, 'monitor_every': 1},
                                         remap_name='agent_1'))
        drv.wait_matched()
        wrenches, expected = {}, {}
        for k in range(12):
            msgs = drv.messages(k)
            if k in BAD:
                key, spoil = BAD[k]
                msgs[key] = spoil(msgs[key])
                expected[k] = np.zeros(6)                   # and no learning step
            else:
                expected[k] = drv.reference_u(k, msgs)
            drv.publish(msgs)
            wrenches[k] = drv.wrench_at(k)
        for k, u in wrenches.items():
            assert np.all(np.isfinite(u)), f'step {k}: non-finite wrench {u}'
            levels = {s.level for s in drv.statuses_at(k)}
            if k in BAD:
                assert np.all(u == 0.0), f'step {k} (bad {BAD[k][0]}): wrench {u}, expected zero'
                assert levels == {DiagnosticStatus.ERROR}, f'step {k}: levels {levels}'
            else:
                assert DiagnosticStatus.ERROR not in levels, f'step {k}: ERROR after good input'
            # recovery: after each bad sample the law goes on exactly as if that step had not been there
            np.testing.assert_allclose(u, expected[k], rtol=0, atol=1e-9, err_msg=f'step {k}')
        assert np.linalg.norm(wrenches[11]) > 0.0
        errors = [s.message for _, a in drv.diag for s in a.status if s.level == DiagnosticStatus.ERROR]
        assert any('pose' in m.lower() or 'finite' in m.lower() for m in errors), errors
        assert all(np.all(np.isfinite(ma.wrench_to_u(m))) for _, m in drv.wrench)   # nothing non-finite ever
        assert group['agent_1'].poll() is None, 'agent died on bad input'
        codes = group.stop(sigint_timeout=END_STOP_GRACE_S)    # the grace `run` gives its nodes
    assert codes == {'agent_1': 0}
    err = log_of(group, 'agent_1')
    assert 'Traceback' not in err and 'bad input' in err


def test_silent_leader_agent_waits_and_warns(tmp_path):
    with ProcessGroup(env=ros_env(), log_dir=tmp_path / 'logs') as group, Probe() as probe:
        drv = AgentDriver(probe)
        clock_pub = probe.publisher(Clock, '/clock')
        group.start('agent_1', node_argv('agent', {'config': str(CONFIG), 'id': 1, 'leader_timeout': 0.3},
                                         remap_name='agent_1'))
        drv.wait_matched()
        msgs = drv.messages(0)
        clock_pub.publish(ma.ns_to_clock(0))
        drv.publish(msgs, only=('pose', 'twist'))          # own state only: the leader stays silent
        probe.spin_until(lambda: 'no leader state' in log_of(group, 'agent_1'), 10.0, 'leader warning on stderr')
        assert drv.wrench == [], 'agent published a wrench without the leader'
        assert group['agent_1'].poll() is None
        drv.publish(msgs, only=('lpose', 'ltwist', 'laccel'))   # the leader speaks: the agent acts
        np.testing.assert_allclose(drv.wrench_at(0), drv.reference_u(0, msgs), rtol=0, atol=1e-9)
        codes = group.stop(sigint_timeout=END_STOP_GRACE_S)    # the grace `run` gives its nodes
    assert codes == {'agent_1': 0}
    warning = [ln for ln in log_of(group, 'agent_1').splitlines() if 'no leader state' in ln]
    assert warning and 'WARN' in warning[0], warning


# ----------------------------------------------------------------------------------------------
# (d) an agent SIGKILLed mid-run

def test_killed_agent_plant_goes_on_others_unaffected(tmp_path):
    steps = 1500
    config = write_config(tmp_path / 'kill.yaml', settle_time=0.3, duration=steps / 1000)
    sim = in_process(['sim', '--config', str(config), '--json'])
    assert sim.returncode == 0, sim.stderr
    ref = {a['id']: a for a in json.loads(sim.stdout)['agents']}
    killed = 2
    with ProcessGroup(env=ros_env(), log_dir=tmp_path / 'logs') as group, Probe() as probe:
        clock = probe.collect(Clock, '/clock', qos=latest_qos())     # the plant's newest step, not a backlog
        probe.publisher(WrenchStamped, '/agent_3/wrench')      # a second (silent) publisher: flagged, harmless
        # 1 s, not 0.2: the SIGKILL of agent 2 can block its peers' Fast DDS shared-memory writers
        # for hundreds of ms (the port health check of a dead reader; seen: agents 1 and 3 missed
        # 3 steps each at 0.2 s under load, and 1 step each once at 0.5 s), which is DDS's, not the
        # plant's (the default wrench_timeout is 2 s)
        start_graph(group, config, tmp_path, plant_params={'wrench_timeout': 1.0})
        wait_stepping(probe, clock, group, min_t=0.1)
        group.children[f'agent_{killed}'].signal_group(signal.SIGKILL)
        rc = group.wait_for('plant', timeout=60.0)['plant']
        assert rc == 0, log_of(group, 'plant')
        codes = group.stop(sigint_timeout=END_STOP_GRACE_S)    # the grace `run` gives its nodes
    assert codes[f'agent_{killed}'] == -signal.SIGKILL
    assert all(rc == 0 for n, rc in codes.items() if n != f'agent_{killed}'), codes
    summary = json.loads((tmp_path / 'plant.json').read_text())
    assert summary['steps'] == summary['steps_planned'] == steps
    missed = summary['missed_steps']
    assert all(missed[str(i)] == 0 for i in IDS if i != killed), missed
    # every step from the first one it missed is missed (the plant's log names that step; the
    # probe's /clock is no measure of when the kill came: it lags the plant by hundreds of steps
    # on a loaded host)
    plant_log = log_of(group, 'plant')
    first = re.search(r't=([0-9.]+) s: no wrench from agents \[2\]', plant_log)
    assert first, plant_log
    assert missed[str(killed)] == steps - round(float(first.group(1)) * 1000), (missed, first.group(0))
    degraded = summary['degraded']                   # what `geonn-ros run` reports a degraded run by
    assert degraded['zero_wrench_steps'] == missed and degraded['lost_agents'] == [killed], degraded
    assert degraded['duplicate_publishers'] == ['/agent_3/wrench'], degraded      # the probe's, below
    assert all(not any(degraded[k].values()) for k in ('rejected_wrenches', 'duplicate_wrenches', 'ahead_wrenches'))
    assert not (tmp_path / f'agent_{killed}.json').exists()
    for i in IDS:
        if i == killed:
            continue
        got = json.loads((tmp_path / f'agent_{i}.json').read_text())
        assert got['steps'] == steps and got['bad_input_steps'] == 0
        assert got['degraded'] == {'bad_input_steps': 0, 'rejected_stamps': dict.fromkeys(
            ('ahead', 'behind', 'stale', 'duplicate'), 0), 'dropped_steps': 0, 'resyncs': 0,
            'duplicate_publishers': []}, got['degraded']
        for key in METRICS:              # decentralized: the others' closed loops are the simulator's
            assert got[key] is not None and math.isfinite(got[key])
            assert got[key] == pytest.approx(ref[i][key], rel=0, abs=1e-9), (i, key)


def test_stalled_agent_is_dropped_then_readmitted(tmp_path):
    """SIGSTOP an agent: after lost_after timeouts the plant stops waiting; SIGCONT: it is waited for again.

    PD agents: the test is about the plant's scheduling; the NN law, fed stale states after the
    stall on a loaded host, can diverge (which ends the run) and make the test depend on load.
    The stall is timed from the plant's own log, not from the probe's /clock, which lags the
    plant by tens of steps on a loaded host (a SIGCONT sent "100 steps later" by a lagging probe
    could come before the plant had even timed out).
    """
    steps = 2000
    config = write_config(tmp_path / 'stall.yaml', duration=steps * DT_NS / 1e9)
    stalled = f'agent_{2}'
    lost_line = 'agent_2: 3 wrench timeouts in a row'
    with ProcessGroup(env=ros_env(), log_dir=tmp_path / 'logs') as group, Probe() as probe:
        clock = probe.collect(Clock, '/clock')
        # 1 s: agents 1 and 3 must never miss a step (0.5 s: the margin a descheduled agent needs
        # on a loaded machine is the killed-agent test's, which needed 1 s)
        start_graph(group, config, tmp_path, plant_params={'wrench_timeout': 1.0, 'lost_after': 3},
                    agent_params={'controller': 'pd'})
        wait_stepping(probe, clock, group, min_t=0.1)
        group.children[stalled].signal_group(signal.SIGSTOP)
        try:
            probe.spin_until(lambda: lost_line in log_of(group, 'plant'), 30.0, 'the plant giving up on agent_2')
            t_lost = ma.clock_to_ns(clock[-1][1])            # <= the plant's step when it gave up
            probe.spin_until(lambda: ma.clock_to_ns(clock[-1][1]) >= t_lost + 100 * DT_NS, 20.0,
                             'plant going on without the stalled agent')
        finally:
            group.children[stalled].signal_group(signal.SIGCONT)
        assert group.wait_for('plant', timeout=60.0)['plant'] == 0, log_of(group, 'plant')
        codes = group.stop(sigint_timeout=END_STOP_GRACE_S)    # the grace `run` gives its nodes
    assert set(codes.values()) == {0}, codes
    summary = json.loads((tmp_path / 'plant.json').read_text())
    missed = summary['missed_steps']
    plant_log = log_of(group, 'plant')
    assert summary['steps'] == steps and missed['1'] == missed['3'] == 0, (summary, plant_log[-3000:])
    # given up, then waited for again at the end. It can be given up on more than once: after a
    # SIGCONT the samples dropped while it was stopped come back through DDS's reliable repair,
    # in order, with gaps longer than the timeout on a loaded host (seen: twice in 6 runs).
    back = 'agent_2 answers again'
    assert lost_line in plant_log and plant_log.rfind(back) > plant_log.rfind(lost_line), plant_log[-3000:]
    assert 100 <= missed['2'] < steps - round(t_lost / DT_NS) - 10, (missed, t_lost)   # back well before the end
    assert summary['degraded']['lost_agents'] == [2] and summary['degraded']['zero_wrench_steps'] == missed
    answered = json.loads((tmp_path / 'agent_2.json').read_text())['steps']
    assert answered >= steps - missed['2'], (answered, missed)


# ----------------------------------------------------------------------------------------------
# (f) issue 9.4: in real time one future-stamped pose + twist must not silence the agent

def test_realtime_future_stamp_is_rejected_and_the_agent_goes_on(tmp_path):
    """Real time: stamps are system time and the agent acts on its own timer (no /clock)."""
    import time
    with ProcessGroup(env=ros_env(), log_dir=tmp_path / 'logs') as group, Probe() as probe:
        drv = AgentDriver(probe)
        rogue_pose = probe.publisher(PoseStamped, '/agent_1/pose')        # a second publisher: flagged
        rogue_twist = probe.publisher(TwistStamped, '/agent_1/twist')
        group.start('agent_1', node_argv('agent', {'config': str(CONFIG), 'id': 1, 'realtime': True,
                                                   'metrics_out': str(tmp_path / 'agent_1.json')},
                                         remap_name='agent_1'))
        drv.wait_matched()
        future = time.time_ns() + 10 ** 6 * 10 ** 9                # 1e6 s past the agent's clock
        for k in range(30):
            msgs = drv.messages(k)
            before = len(drv.wrench)
            # the first: matched is not yet acting on a loaded machine (CI once took > 10 s for it). The
            # agent acts only on a state younger than its state_timeout (0.1 s): one that reached it later
            # (a busy machine) is skipped, so the state goes again, freshly stamped, each second until a
            # wrench answers (a fresh-clone CI beside a second test worker once waited 90 s for one sent once)
            end = time.monotonic() + (UP_TIMEOUT if k == 0 else 10.0)
            while True:
                stamp = time.time_ns()
                for m in msgs.values():
                    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp, 10 ** 9)
                drv.publish(msgs, only=('lpose', 'ltwist', 'laccel'))
                drv.publish(msgs, only=('twist', 'pose'))
                try:
                    probe.spin_until(lambda: len(drv.wrench) > before, 1.0, f'a wrench after state {k}')
                    break
                except AssertionError:
                    if time.monotonic() > end:
                        raise
            u = np.array([getattr(drv.wrench[-1][1].wrench.torque, a) for a in 'xyz'])
            assert np.all(np.isfinite(u)), (k, u)
            if k == 5:
                rogue_twist.publish(ma.xi_to_twist_stamped(np.zeros(6), future))
                rogue_pose.publish(ma.matrix_to_pose_stamped(np.eye(4), future))
        probe.spin_for(1.2)                                       # the duplicate-publisher check runs every 0.5 s
        codes = group.stop(sigint_timeout=END_STOP_GRACE_S)    # the grace `run` gives its nodes
    assert codes == {'agent_1': 0}
    err = log_of(group, 'agent_1')
    assert 'Traceback' not in err and 'rejected own' in err and 'ahead' in err, err
    summary = json.loads((tmp_path / 'agent_1.json').read_text())
    # had it held the future state, every later one would be stale and the age of what it acts on negative
    assert 0 <= summary['state_age_p50_ms'] < 1000 and summary['acted_ticks'] >= 30, summary
    degraded = summary['degraded']
    assert degraded['rejected_stamps']['ahead'] == 2, degraded
    assert set(degraded['duplicate_publishers']) == {'/agent_1/pose', '/agent_1/twist'}, degraded


# ----------------------------------------------------------------------------------------------
# (g) a bad ROS argument: one line, exit 2 (no traceback), for every node

@pytest.mark.parametrize('kind', ['agent', 'plant', 'leader', 'recorder'])
def test_bad_ros_argument_is_one_line_and_exit_2(kind):
    r = subprocess.run([sys.executable, '-m', f'geonn_ros.nodes.{kind}', '--ros-args', '-x'], capture_output=True,
                       text=True, timeout=60, cwd=ROOT, env=ros_env())
    assert r.returncode == 2, r.stderr
    assert _one_clear_line(r.stderr) == f'{kind}: error: unknown ROS arguments: -x'
