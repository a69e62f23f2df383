"""geonn_ros.batch: many scenarios advanced as one team give, run for run, simulate()'s figures bit for bit."""
from __future__ import annotations

import math

import numpy as np
import pytest

from geonn_ros import backend
from geonn_ros.batch import plan, simulate_batch
from geonn_ros.faults import check_event
from geonn_ros.scenario import load_scenario, scenario_from_params
from geonn_ros.sim import simulate

pytestmark = pytest.mark.skipif(not backend.HAVE_NUMBA, reason='batching runs the compiled kernels')

# a fault case, the realism cases (noise, saturation, input delay, all three on wide faults), a shared field
# that splits batches (disturbance_strong: another disturbance period), and a loop that diverges (light at 10 ms)
CASES = ('faults_deep', 'noise', 'sat10', 'delay2', 'combo', 'disturbance_strong', 'light')
KINDS = (('nn', 'paper'), ('nn', 'robust'), ('nn', 'adaptive'), ('pd', None), ('oracle', None))


def scenarios(variant, dt, duration, seeds=(0, 1), cases=CASES):
    out = []
    for case in cases:
        sc = load_scenario(f'config/stress/{case}.yaml')
        if variant is not None:
            sc = scenario_from_params({**sc.params, 'nn.variant': variant}, source=sc.source)
        for seed in seeds:
            s = sc.with_overrides(seed=seed, dt=dt, duration=duration)
            # a settled window inside the short run, so the settled figures are compared too
            out.append(s.replace(substeps=max(1, math.ceil(round(dt / 0.001, 9))), settle_time=0.1))
    return out


def same(single, batched):
    """Every figure the --json object and the bench report: per agent, steps, events."""
    assert len(single) == len(batched)
    for a, b in zip(single, batched):
        assert (a.controller, a.duration, a.dt, a.seed, a.steps, a.events) == \
            (b.controller, b.duration, b.dt, b.seed, b.steps, b.events)
        assert a.agents == b.agents                     # dicts of floats: == is bit for bit (None for non-finite)
        sa, sb = a.summary(), b.summary()
        for s in (sa, sb):
            s.pop('wall_s'), s.pop('realtime_factor')
        assert sa == sb


@pytest.mark.parametrize('controller, variant', KINDS)
def test_batched_runs_are_the_single_runs(controller, variant):
    scs = scenarios(variant, 0.005, 0.4)
    batches, alone, _ = plan(scs, controller)
    assert not alone and len(batches) >= 2                # disturbance_strong's period: a batch of its own
    assert max(len(b) for b in batches) > 2
    same([simulate(s, controller) for s in scs], simulate_batch(scs, controller))


def test_a_diverging_run_stops_as_alone_and_the_others_go_on():
    scs = scenarios('robust', 0.01, 0.6, cases=('light', 'faults_wide'))
    single = [simulate(s, 'nn') for s in scs]
    assert any(r.agents[0]['diverged'] or any(a['diverged'] for a in r.agents) for r in single)
    assert any(not any(a['diverged'] for a in r.agents) for r in single)
    batched = simulate_batch(scs, 'nn')
    same(single, batched)
    assert {r.steps for r in batched} != {60}             # the diverged runs stopped early


def test_one_millisecond_and_measured_figures():
    scs = scenarios('adaptive', 0.001, 0.15, seeds=(3,), cases=('combo', 'noise', 'heavy'))
    batched = simulate_batch(scs, 'nn')
    same([simulate(s, 'nn') for s in scs], batched)
    assert batched[0].agents[0]['measured'] is not None and 'measured' not in batched[2].agents[0]


def test_what_cannot_be_batched_runs_alone_and_says_why(monkeypatch):
    scs = scenarios('robust', 0.005, 0.1, cases=('heavy',))
    ev = check_event({'t': 0.05, 'agent': 1, 'axes': [0], 'efficiency': 0.5}, scs[0].agent_ids)
    scs[0] = scs[0].replace(faults=(ev,))
    batches, alone, _ = plan(scs, 'nn')
    assert alone == {0: 'scheduled fault events (faults:) run alone'} and batches == [[1]]
    lines = []
    same([simulate(s, 'nn') for s in scs], simulate_batch(scs, 'nn', log=lines.append))
    assert len(lines) == 1 and 'runs alone (scheduled fault events' in lines[0]
    monkeypatch.setattr(backend, 'DEFAULT', 'numpy')
    _, alone, _ = plan(scs[1:], 'nn')
    assert alone == {0: 'batching needs the compiled kernels (numpy backend)'}


def test_runs_that_differ_in_a_shared_value_are_not_mixed():
    a, b = scenarios('robust', 0.005, 0.1, seeds=(0,), cases=('heavy',)) * 2
    b = b.replace(kp=a.kp * 2)                            # a nominal gain: one value for the whole compiled call
    c = a.replace(dt_ns=a.dt_ns * 2)
    batches, alone, _ = plan([a, b, c, a], 'nn')
    assert sorted(batches) == [[0, 3], [1], [2]] and not alone
    progress = []
    res = simulate_batch([a, b, c, a], 'nn', progress=progress.append)
    assert progress[-1] == 1.0 and all(0 <= f <= 1 for f in progress)
    assert res[0].agents == res[3].agents and np.isclose(res[2].dt, 2 * a.dt)
