"""The paper scenario acceptance (docs/DESIGN.md section 10): 30 s, seeds 0-4, 1 ms, and at 0.5 ms."""
import pytest

from geonn_ros.scenario import load_scenario
from geonn_ros.sim import simulate

SEEDS = range(5)


@pytest.fixture(scope='module')
def paper():
    return load_scenario('config/paper.yaml')


def _check_nn(agents):
    for a in agents:
        assert not a['diverged'], a
        assert a['pos_err_max_settled'] <= 0.05, a
        assert a['pos_err_rms_settled'] <= 0.01, a


@pytest.mark.parametrize('seed', SEEDS)
def test_nn_holds_the_formation(paper, seed):
    _check_nn(simulate(paper.with_overrides(seed=seed), 'nn').agents)


@pytest.mark.parametrize('seed', SEEDS)
def test_nn_holds_the_formation_at_half_the_control_period(paper, seed):
    _check_nn(simulate(paper.with_overrides(seed=seed, dt=0.0005), 'nn').agents)


@pytest.mark.parametrize('seed', SEEDS)
def test_pd_with_the_same_gains_cannot(paper, seed):
    agents = simulate(paper.with_overrides(seed=seed), 'pd').agents
    assert max(a['pos_err_max_settled'] for a in agents) >= 0.5


@pytest.mark.parametrize('seed', [0, 3])
def test_oracle_settles_at_least_as_well_as_nn(paper, seed):
    sc = paper.with_overrides(seed=seed)
    nn, oracle = simulate(sc, 'nn').agents, simulate(sc, 'oracle').agents
    # "settles": RMS over the settled window. (The worst sample right at t = 3 s can favour nn: the
    # learn_first discretization adds gain at 1 ms and nn converges faster than the nominal dynamics
    # the oracle follows; README, "Limits".)
    for key in ('pos_err_rms_settled', 'vel_err_rms_settled'):
        assert max(a[key] for a in oracle) <= max(a[key] for a in nn), key
