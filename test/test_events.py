"""Disturbance and gains events (geonn_ros/faults.py, geonn_ros/retune.py, docs/DESIGN.md section 5.9):
validation with one reason, the effect at the step boundary in-process (sim, the agent's AgentCore),
one controller per agent equal to the batched one, the scenario's `faults:` entries of these kinds.
No ROS."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from support import in_process

from geonn_ros.faults import (
    MAX_SCALE,
    DisturbanceEvent,
    FaultError,
    GainEvent,
    check_event,
    event_from_json,
    event_json,
    multiplier,
    parse_request,
)
from geonn_ros.lockstep import AgentCore
from geonn_ros.retune import apply_gains, check_gains, gain_names
from geonn_ros.scenario import ConfigError, load_scenario
from geonn_ros.sim import Plant, make_controller, simulate

ROOT = Path(__file__).resolve().parents[1]
PAPER, ROBUST = ROOT / 'config' / 'paper.yaml', ROOT / 'config' / 'robust.yaml'
IDS = (1, 2, 3)
DIST = {'kind': 'disturbance', 't': 1.0, 'agent': 2, 'scale': 3.0}
GAINS = {'kind': 'gains', 't': 1.0, 'agent': 2, 'kp': 2.0}


@pytest.mark.parametrize('raw, field, words', [
    ({**DIST, 'agent': 7}, 'agent', 'not an agent of this run'),
    ({**DIST, 'scale': math.nan}, 'scale', 'NaN'),
    ({**DIST, 'scale': -1.0}, 'scale', 'outside [0, 100]'),
    ({**DIST, 'scale': MAX_SCALE * 2}, 'scale', 'outside [0, 100]'),
    ({**DIST, 'axes': [6]}, 'axes', 'outside 0..5'),
    ({**DIST, 'efficiency': 0.5}, 'efficiency', 'unknown field of a disturbance event'),
    ({**DIST, 'duration': 0.0}, 'duration', 'positive'),
    ({**GAINS, 'agent': 9}, 'agent', 'not an agent of this run'),
    ({**GAINS, 'kp': math.nan}, 'kp', 'NaN'),
    ({**GAINS, 'kp': -1.0}, 'kp', 'outside (0, inf)'),
    ({**GAINS, 'kp': math.inf}, 'kp', 'finite'),
    ({**GAINS, 'A_diag': [1.0, 2.0]}, 'A_diag', 'list of 6'),
    ({**GAINS, 'ramp': 0.5}, 'ramp', 'unknown field of a gains event'),
    ({'kind': 'gains', 't': 1.0, 'agent': 2}, '', 'at least one of kp'),
    ({**DIST, 'kind': 'wind'}, 'kind', 'must be one of fault, disturbance, gains'),
])
def test_bad_disturbance_and_gains_events_are_refused_with_one_reason(raw, field, words):
    with pytest.raises(FaultError) as exc:
        check_event(raw, IDS)
    assert exc.value.field == field and words in exc.value.reason, str(exc.value)
    assert '\n' not in str(exc.value)


def test_requests_and_payloads_round_trip_for_every_kind():
    d = check_event(parse_request('{agent: 2, scale: 3, at: 0.5, ramp: 0.1}', 'disturbance'), IDS, source='live')
    assert (d.kind, d.t, d.axes, d.scale, d.source) == ('disturbance', 0.5, (0, 1, 2, 3, 4, 5), 3.0, 'live')
    g = check_event(parse_request('{kp: 2, A_diag: 5, at: 0.5}', 'gains') | {'agent': 2}, IDS, source='live')
    assert g.gains == (('kp', 2.0), ('A_diag', (5.0,) * 6)) and g.label() == 'a2 kp=2 A_diag=[5, 5, 5, 5, 5, 5]'
    for ev in (d, g):
        assert event_from_json(event_json(ev, step=500, applied_t=0.5)) == ev
    old = '{"t": 1.0, "agent": 2, "axes": [0], "efficiency": 0.5, "ramp": 0.0, "duration": null, "source": "live"}'
    assert event_from_json(old).kind == 'fault'                    # a recording made before `kind` existed
    with pytest.raises(FaultError, match='this parameter takes disturbance events'):
        parse_request('{kind: fault, agent: 2, axes: [0], efficiency: 0.5}', 'disturbance')


def test_the_disturbance_multiplier_and_its_amplitude_at_the_step_boundary():
    ev = DisturbanceEvent(t=1.0, agent=2, scale=3.0, axes=(3, 4, 5), ramp=1.0)
    assert multiplier([ev], IDS, 1.5, 'disturbance')[1].tolist() == [1, 1, 1, 2, 2, 2]   # halfway up the ramp
    assert multiplier([ev], IDS, 1.5) is None                      # not a fault: the efficiency is untouched
    sc = load_scenario(PAPER).replace(faults=(ev,))
    p, base = Plant(sc), Plant(load_scenario(PAPER))
    p.boundary(0.5)
    assert np.array_equal(p.model.disturbance(0.7), base.model.disturbance(0.7))    # before t_e
    assert [e.kind for e in p.boundary(1.5)] == ['disturbance']                       # announced once
    d, d0 = p.model.disturbance(1.6), base.model.disturbance(1.6)   # the amplitude held from the boundary on
    assert np.array_equal(d[[0, 2]], d0[[0, 2]]) and np.array_equal(d[1, :3], d0[1, :3])
    assert np.allclose(d[1, 3:], 2.0 * d0[1, 3:], rtol=1e-15, atol=0)
    assert p.boundary(2.5) == []
    assert np.allclose(p.model.disturbance(2.6)[1, 3:], 3 * base.model.disturbance(2.6)[1, 3:])


def _sc(path=PAPER, duration=0.3, faults=()):
    return load_scenario(path).with_overrides(duration=duration).replace(faults=tuple(faults))


def test_events_act_from_their_step_boundary_and_not_before():
    """A disturbance at t = 0.1: the state differs from sample 101 on (the step 100 integrated with
    it); a gains change at t = 0.1: the wrench differs from step 100 on; nothing earlier moves."""
    ref = simulate(_sc(), history_every=1)
    d = simulate(_sc(faults=[DisturbanceEvent(t=0.1, agent=2, scale=3.0)]), history_every=1)
    g = simulate(_sc(faults=[GainEvent(0.1, 2, {'kp': 2.0})]), history_every=1)
    moved = np.flatnonzero(np.abs(d.history['g'] - ref.history['g']).max(axis=(1, 2, 3)))
    assert moved[0] == 101 and d.summary()['events'][0]['kind'] == 'disturbance'
    du = np.abs(g.history['u'] - ref.history['u']).max(axis=2)
    assert np.flatnonzero(du.max(axis=1))[0] == 100
    assert np.all(du[:101, [0, 2]] == 0)                           # agent 2's gains only (1 and 3 move later)
    assert g.summary()['events'] == [GainEvent(0.1, 2, {'kp': 2.0}).to_dict()]


def test_no_change_is_bit_for_bit_the_run_without_events():
    """Scale 1 and a gains event after the end (one controller per agent instead of the batched one)
    change nothing (np.array_equal on the whole history)."""
    ref = simulate(_sc(), history_every=1)
    for ev in (DisturbanceEvent(t=0.0, agent=2, scale=1.0), GainEvent(5.0, 2, {'kp': 2.0})):
        got = simulate(_sc(faults=[ev]), history_every=1)
        for key in ('g', 'xi_tilde', 'u', 'xi_star'):
            assert np.array_equal(got.history[key], ref.history[key]), (ev, key)
        assert got.agents == ref.agents


def test_gains_each_controller_takes_and_refuses():
    paper, robust = _sc(), _sc(ROBUST)
    nn, pd = make_controller('nn', paper, [2]), make_controller('pd', paper, [2])
    rob = make_controller('nn', robust, [2])
    assert gain_names(nn) == gain_names(pd) == ('kp', 'A_diag') and gain_names(rob)[2:] == ('k_d', 'k_w', 'lam')
    with pytest.raises(FaultError, match=r'k_d: is not a gain of nn.variant paper \(its gains: kp, A_diag\)'):
        check_gains(nn, (('k_d', 300.0),))
    with pytest.raises(FaultError, match=r'kp: = 1e\+07 is outside \[1e-06, 1e\+06\] \(gains.kp\)'):
        check_gains(pd, (('kp', 1e7),))
    apply_gains(rob, (('k_d', 400.0), ('kp', 3.0)))
    fresh = make_controller('nn', robust.replace(kp=3.0, nn=robust.nn.__class__(
        **{**robust.nn.__dict__, 'robust': robust.nn.robust.__class__(**{**robust.nn.robust.__dict__, 'k_d': 400.0})})),
        [2])
    assert (rob.k_d_h, rob.lam_h, rob.k_w_h) == (fresh.k_d_h, fresh.lam_h, fresh.k_w_h) and rob.gains.kp == 3.0
    if rob.backend == 'numba':
        assert rob._rates == fresh._rates and rob._law.kp == 3.0


def test_the_agent_core_applies_gains_as_sim_does():
    """The agent nodes' and verify's AgentCore (one per agent) in the closed loop applies a scenario
    gains event at the same step as sim: every wrench equal to sim's bit for bit."""
    from geonn_ros.groups.so3 import wire_roundtrip_pose
    from geonn_ros.sim import Leader, step_time
    sc = _sc(duration=0.1, faults=[GainEvent(0.05, 2, {'kp': 2.0, 'A_diag': [5.0] * 6}),
                                   DisturbanceEvent(t=0.02, agent=1, scale=4.0)])
    res = simulate(sc, history_every=1)
    cores = {i: AgentCore(sc, 'nn', i, metrics=False) for i in IDS}
    leader, plant = Leader(sc), Plant(sc)
    for k in range(len(res.history['t'])):
        t = step_time(k, sc.dt_ns)
        dxi0 = leader.control(t)
        lead = {'pose': wire_roundtrip_pose(leader.g)[0], 'twist': leader.xi[0], 'accel': dxi0[0]}
        g_meas, xi_meas = plant.measure(k)
        g_seen = wire_roundtrip_pose(g_meas)
        u = np.stack([cores[i].step(k * sc.dt_ns, {'pose': g_seen[j], 'twist': xi_meas[j]}, lead).u
                      for j, i in enumerate(IDS)])
        assert np.array_equal(u, res.history['u'][k]), k
        assert [e.kind for e in cores[2].due] == (['gains'] if k == 50 else [])
        plant.boundary(t)
        leader.advance(t, sc.dt)
        plant.advance(t, sc.dt, u)
    assert k == 99


def test_scenario_entries_of_every_kind(tmp_path):
    doc = yaml.safe_load(PAPER.read_text())
    doc['/**']['ros__parameters']['faults'] = {
        'd1': {'kind': 'disturbance', 't': 2.0, 'agent': 2, 'scale': 3.0, 'axes': [3, 4, 5], 'ramp': 0.5},
        'g1': {'kind': 'gains', 't': 1.0, 'agent': 1, 'kp': 2.0, 'A_diag': [5.0, 5.0, 5.0, 5.0, 5.0, 5.0]},
        'f1': {'t': 3.0, 'agent': 3, 'axes': [0], 'efficiency': 0.5}}
    path = tmp_path / 'e.yaml'
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    sc = load_scenario(path)
    assert [(e.kind, e.t, e.agent) for e in sc.faults] == [('gains', 1.0, 1), ('disturbance', 2.0, 2),
                                                           ('fault', 3.0, 3)]
    doc['/**']['ros__parameters']['faults']['d1']['scale'] = -2.0
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(ConfigError, match=r'`faults.d1.scale` = -2 is outside \[0, 100\]'):
        load_scenario(path)


@pytest.mark.parametrize('args, words', [
    (('disturb', '--agent', '2', '--scale', '500'), 'scale: = 500 is outside [0, 100]'),
    (('disturb', '--agent', '2', '--scale', 'nan'), 'scale: must be a number, got NaN'),
    (('gains', '--agent', '2', '--kp', 'nan'), 'kp: must be a number, got NaN'),
    (('gains', '--agent', '2', '--A-diag', '1', '2'), 'A_diag: must be a list of 6'),
    (('gains', '--agent', '2'), 'a gains event sets at least one of kp'),
])
def test_the_commands_refuse_a_bad_request_before_any_node_is_asked(args, words):
    """In this process: a command that went on to open a DDS participant would raise (support.in_process)."""
    r = in_process([*args, '--domain', '0', '--timeout', '1'])
    assert r.returncode == 2 and r.stderr.count('\n') == 1 and words in r.stderr and 'Traceback' not in r.stderr, \
        r.stderr


def test_a_live_request_is_timed_at_the_next_boundary_or_refused():
    """when_live: the plant's and the agents' one rule for a live request's time (section 5.9)."""
    from geonn_ros.faults import when_live
    ev = check_event({'agent': 1, 'axes': [0], 'efficiency': 0.5}, [1], source='live', need_t=False)
    timed, why = when_live(ev, False, 2.5, 10.0, 'step boundary')
    assert why is None and timed.t == 2.5
    ev4 = check_event({'agent': 1, 'axes': [0], 'efficiency': 0.5, 't': 4.0}, [1], source='live')
    assert when_live(ev4, True, 2.5, 10.0, 'step boundary') == (ev4, None)
    assert when_live(ev4, True, 5.0, 10.0, 'control step') == \
        (None, 't = 4 s is past: the next control step is t = 5 s')
    assert when_live(ev4, True, 1.0, 3.0, 'step boundary') == (None, 't = 4 s is after the end of the run (3 s)')
    assert when_live(ev, False, 11.0, 10.0, 'step boundary') == (None, 't = 11 s is after the end of the run (10 s)')
