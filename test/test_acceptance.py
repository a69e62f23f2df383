"""The paper scenario acceptance (docs/DESIGN.md section 10): 30 s, seeds 0-4, 1 ms, and at 0.5 ms.

The runs of one controller and period advance together (``geonn_ros.batch.simulate_batch``: run for
run simulate()'s figures bit for bit, test_batch checks it), computed once per module: 19 runs of 30 s
in four compiled loops instead of 19 (on the numpy backend each runs alone through simulate()).
"""
import functools

import pytest

from geonn_ros.batch import simulate_batch
from geonn_ros.scenario import load_scenario

SEEDS = range(5)
ORACLE_SEEDS = (0, 3)


@functools.lru_cache(maxsize=None)
def runs(controller: str, dt: float | None = None, seeds: tuple = tuple(SEEDS)) -> dict:
    """seed -> SimResult of config/paper.yaml (``dt`` overridden if given), every seed in one batch."""
    paper = load_scenario('config/paper.yaml')
    over = {} if dt is None else {'dt': dt}
    results = simulate_batch([paper.with_overrides(seed=s, **over) for s in seeds], controller)
    return dict(zip(seeds, results))


def _check_nn(agents):
    for a in agents:
        assert not a['diverged'], a
        assert a['pos_err_max_settled'] <= 0.05, a
        assert a['pos_err_rms_settled'] <= 0.01, a


@pytest.mark.parametrize('seed', SEEDS)
def test_nn_holds_the_formation(seed):
    _check_nn(runs('nn')[seed].agents)


@pytest.mark.parametrize('seed', SEEDS)
def test_nn_holds_the_formation_at_half_the_control_period(seed):
    _check_nn(runs('nn', 0.0005)[seed].agents)


@pytest.mark.parametrize('seed', SEEDS)
def test_pd_with_the_same_gains_cannot(seed):
    agents = runs('pd')[seed].agents
    assert max(a['pos_err_max_settled'] for a in agents) >= 0.5


@pytest.mark.parametrize('seed', ORACLE_SEEDS)
def test_oracle_settles_at_least_as_well_as_nn(seed):
    nn, oracle = runs('nn')[seed].agents, runs('oracle', None, ORACLE_SEEDS)[seed].agents
    # "settles": RMS over the settled window. (The worst sample right at t = 3 s can favour nn: the
    # learn_first discretization adds gain at 1 ms and nn converges faster than the nominal dynamics
    # the oracle follows; README, "Limits".)
    for key in ('pos_err_rms_settled', 'vel_err_rms_settled'):
        assert max(a[key] for a in oracle) <= max(a[key] for a in nn), key
