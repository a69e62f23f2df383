"""Fault events (geonn_ros/faults.py, docs/DESIGN.md section 5.9): validation, the multiplier, the
scenario's `faults:` mappings, and sim with them. No ROS."""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from geonn_ros.faults import (
    FaultError,
    FaultEvent,
    FaultSchedule,
    check_event,
    event_from_json,
    event_json,
    multiplier,
    parse_request,
)
from geonn_ros.model import step_rkmk4
from geonn_ros.scenario import ConfigError, load_scenario
from geonn_ros.sim import Plant, simulate

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / 'config' / 'paper.yaml'
IDS = (1, 2, 3)
OK = {'t': 1.0, 'agent': 2, 'axes': [0, 4], 'efficiency': 0.2}


@pytest.mark.parametrize('change, field, words', [
    ({'agent': 7}, 'agent', 'not an agent of this run'),
    ({'agent': 'two'}, 'agent', 'integer'),
    ({'axes': [0, 6]}, 'axes', 'outside 0..5'),
    ({'axes': [-1]}, 'axes', 'outside 0..5'),
    ({'axes': []}, 'axes', 'non-empty'),
    ({'efficiency': 1.5}, 'efficiency', 'outside [0, 1]'),
    ({'efficiency': -0.1}, 'efficiency', 'outside [0, 1]'),
    ({'efficiency': math.nan}, 'efficiency', 'NaN'),
    ({'efficiency': 'low'}, 'efficiency', 'must be a number'),
    ({'t': -1.0}, 't', 'outside'),
    ({'t': math.nan}, 't', 'NaN'),
    ({'ramp': -1.0}, 'ramp', 'outside'),
    ({'duration': 0.0}, 'duration', 'positive'),
    ({'efficency': 0.3}, 'efficency', 'unknown field'),
])
def test_bad_events_are_refused_with_one_reason(change, field, words):
    with pytest.raises(FaultError) as exc:
        check_event({**OK, **change}, IDS)
    assert exc.value.field == field and words in exc.value.reason, str(exc.value)
    assert '\n' not in str(exc.value)


def test_missing_fields_and_t_optional_for_live_requests():
    for k in ('agent', 'axes', 'efficiency', 't'):
        with pytest.raises(FaultError, match=f'^{k}: is missing'):
            check_event({f: v for f, v in OK.items() if f != k}, IDS)
    ev = check_event({k: v for k, v in OK.items() if k != 't'}, IDS, source='live', need_t=False)
    assert ev.t == 0.0 and ev.source == 'live' and ev.axes == (0, 4)


def test_multiplier_step_ramp_duration_and_products():
    step = FaultEvent(t=1.0, agent=2, axes=(0, 4), efficiency=0.2)
    assert multiplier([step], IDS, 0.999) is None                        # nothing multiplied before t
    m = multiplier([step], IDS, 1.0)                                      # from t itself (t_k >= t)
    want = np.ones((3, 6))
    want[1, [0, 4]] = 0.2
    assert np.array_equal(m, want)
    ramp = FaultEvent(t=1.0, agent=1, axes=(3,), efficiency=0.0, ramp=2.0, duration=5.0)
    assert multiplier([ramp], IDS, 2.0)[0, 3] == pytest.approx(0.5)      # halfway down the ramp
    assert multiplier([ramp], IDS, 3.5)[0, 3] == 0.0                     # ramp done
    assert multiplier([ramp], IDS, 6.0) is None                          # back to 1 after the duration
    both = multiplier([step, FaultEvent(t=0.0, agent=2, axes=(4,), efficiency=0.5)], IDS, 1.5)
    assert both[1, 4] == pytest.approx(0.1) and both[1, 0] == 0.2         # events on one axis multiply
    assert multiplier([FaultEvent(t=0.0, agent=9, axes=(0,), efficiency=0.1)], IDS, 1.0) is None   # not in ids


def test_schedule_announces_each_event_once_in_order_and_takes_live_ones():
    a = FaultEvent(t=2.0, agent=1, axes=(0,), efficiency=0.5)
    b = FaultEvent(t=1.0, agent=3, axes=(5,), efficiency=0.7)
    s = FaultSchedule([a, b], IDS)
    assert s.due(0.5) == [] and s.due(1.0) == [b] and s.due(1.5) == []
    live = FaultEvent(t=1.5, agent=2, axes=(1,), efficiency=0.9, source='live')
    s.add(live)
    assert s.due(2.0) == [live, a] and s.applied() == [b, live, a]


def test_requests_and_payloads_round_trip():
    raw = parse_request('{agent: 2, axes: [0, 4], efficiency: 0.2, at: 0.5, ramp: 0.1}')
    ev = check_event(raw, IDS, source='live')
    assert (ev.t, ev.ramp, ev.source) == (0.5, 0.1, 'live')
    assert check_event(parse_request('{"agent": 2, "axes": [1], "efficiency": 1}'), IDS, need_t=False).axes == (1,)
    back = event_from_json(event_json(ev, step=500, applied_t=0.5))
    assert back == ev
    for bad in ('', 'agent: [', '0.2', '[1, 2]'):
        with pytest.raises(FaultError):
            parse_request(bad)
    with pytest.raises(FaultError, match='not both'):
        parse_request('{t: 1, at: 2, agent: 1, axes: [0], efficiency: 0.5}')


def _config(tmp_path, faults=None, **flat):
    doc = yaml.safe_load(PAPER.read_text())
    p = doc['/**']['ros__parameters']
    p.update(flat)
    if faults is not None:
        p['faults'] = faults
    path = tmp_path / 'f.yaml'
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_scenario_faults_are_named_mappings_validated_and_sorted(tmp_path):
    sc = load_scenario(_config(tmp_path, {'late': {'t': 5.0, 'agent': 2, 'axes': [0, 4], 'efficiency': 0.2},
                                          'early': {'t': 1.0, 'agent': 1, 'axes': [3], 'efficiency': 0.5,
                                                    'ramp': 0.5, 'duration': 2.0}}))
    assert [(e.t, e.agent, e.axes) for e in sc.faults] == [(1.0, 1, (3,)), (5.0, 2, (0, 4))]
    assert load_scenario(PAPER).faults == ()
    with pytest.raises(ConfigError, match=r'`faults.f1.efficiency` = 1.5 is outside \[0, 1\]'):
        load_scenario(_config(tmp_path, {'f1': {'t': 1.0, 'agent': 2, 'axes': [0], 'efficiency': 1.5}}))
    with pytest.raises(ConfigError, match=r'`faults.f1.agent` 9 is not an agent'):
        load_scenario(_config(tmp_path, {'f1': {'t': 1.0, 'agent': 9, 'axes': [0], 'efficiency': 0.5}}))
    with pytest.raises(ConfigError, match='did you mean `faults.f1.efficiency`'):
        load_scenario(_config(tmp_path, {'f1': {'t': 1.0, 'agent': 2, 'axes': [0], 'eficiency': 0.5}}))
    with pytest.raises(ConfigError, match='named mapping'):
        load_scenario(_config(tmp_path, [{'t': 1.0, 'agent': 2, 'axes': [0], 'efficiency': 0.5}]))


def test_no_event_in_its_window_is_bit_for_bit_the_plant_without_events(tmp_path):
    """2 s of sim: a `faults:` event after the end, and one of efficiency 1, change nothing (np.array_equal)."""
    base = load_scenario(_config(tmp_path, duration=2.0))
    ref = simulate(base, history_every=1)
    for ev in (FaultEvent(t=2.5, agent=2, axes=(0, 4), efficiency=0.2),
               FaultEvent(t=0.0, agent=2, axes=(0, 4), efficiency=1.0)):
        got = simulate(base.replace(faults=(ev,)), history_every=1)
        for key in ('g', 'xi_tilde', 'u'):
            assert np.array_equal(got.history[key], ref.history[key]), (ev, key)
        assert got.agents == ref.agents


def test_event_equals_the_old_per_agent_keys_where_they_coincide(tmp_path):
    """A constant fault of the old keys (fault_base, fault_amp 0, active over the whole step) against the
    same fault as an event: the plant's E M and its open-loop integration agree (B u = I^-1 E (m u))."""
    base = load_scenario(PAPER)
    old = base.replace(agents=tuple(replace(a, fault_start=0.5, fault_base=0.2, fault_amp=0.0) if a.id == 2 else
                                    replace(a, fault_axes=()) for a in base.agents))
    new = old.replace(agents=tuple(replace(a, fault_axes=()) for a in old.agents),
                      faults=(FaultEvent(t=0.5, agent=2, axes=(0, 4), efficiency=0.2),))
    po, pn = Plant(old), Plant(new)
    for t in (0.25, 1.0, 3.0):
        assert np.array_equal(po.efficiency(t) if t > 0.5 else np.ones((3, 6)), pn.efficiency(t)), t
    rng = np.random.default_rng(0)
    g, xi = po.g.copy(), po.xi.copy()
    go, xio, gn, xin = g, xi, g, xi
    for k in range(200):                                  # 0.2 s open loop from t = 1 s, u held per step
        t = 1.0 + k * 1e-3
        u = rng.normal(0.0, 5.0, size=(3, 6))
        go, xio = step_rkmk4(po.model, t, 1e-3, go, xio, u)
        gn, xin = step_rkmk4(pn.model, t, 1e-3, gn, xin, pn.delivered(t, u))
    assert np.allclose(gn, go, rtol=0, atol=1e-12) and np.allclose(xin, xio, rtol=0, atol=1e-11)


def test_sim_applies_events_at_step_boundaries_and_lists_them(tmp_path):
    sc = load_scenario(_config(tmp_path, duration=0.3, settle_time=0.1))
    ev = FaultEvent(t=0.1, agent=2, axes=(0, 4), efficiency=0.2)
    res = simulate(sc.replace(faults=(ev,)))
    assert res.summary()['events'] == [ev.to_dict()]
    assert res.agents != simulate(sc).agents                            # the fault changed the run
    assert 'events' not in simulate(sc).summary()
