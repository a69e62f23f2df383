"""nn.variant robust (geonn_ros/robust.py): its discretization, its W bound, both backends, the
config keys, and issue 12's acceptance bounds on a CI-sized subset of the stress suite."""
from dataclasses import replace

import numpy as np
import pytest

from geonn_ros.backend import HAVE_NUMBA
from geonn_ros.batch import simulate_batch
from geonn_ros.controller import RobustParams
from geonn_ros.groups import SE3
from geonn_ros.groups.se3 import make_pose
from geonn_ros.robust import RobustNNController, discrete_gains
from geonn_ros.scenario import ConfigError, load_scenario, read_params_file, scenario_from_params
from geonn_ros.sim import make_controller, simulate


@pytest.fixture(scope='module')
def paper():
    return load_scenario('config/paper.yaml')


def robust(sc):
    return replace(sc, nn=replace(sc.nn, variant='robust'))


def close(x, y, tol):
    return np.abs(x - y).max() <= tol * max(np.abs(x).max(), 1.0)


# --- the law -----------------------------------------------------------------------------

def test_discrete_gains_tend_to_the_continuous_law_and_bound_the_sampled_loops():
    p = RobustParams()
    k_d, lam, k_w = discrete_gains(p, 1e-9)
    assert np.isclose(k_d, p.k_d, rtol=1e-5) and np.isclose(lam, p.lam, rtol=1e-5) and np.isclose(k_w, p.k_w)
    for h in (1e-4, 1e-3, 5e-3, 1e-2, 0.1):
        k_d, lam, k_w = discrete_gains(p, h)
        assert p.b_max * k_d * h < 1.0                 # implicit damping: 1 - b k_d,h h in (-1, 1) for b < 2 b_max
        assert p.b_max * k_w * h * h < 1.0             # W / s loop: b k_w,h h^2 < 2 for b < 2 b_max
        assert np.isclose(lam / p.lam, k_d / p.k_d)    # PID zero moves with the damping


def test_w_update_never_leaves_the_ball_k_w_over_nu(paper):
    """eq. r-wk: ||W_{k+1}|| <= max(||W_k||, k_w / nu) for any s, phi (here driven hard, nu large)."""
    p = RobustParams(nu=50.0)
    sc = robust(paper)
    V0 = np.stack([sc.initial_V(i) for i in sc.agent_ids])
    c = RobustNNController(SE3, sc.error_function(), sc.gains, p, 1e-4, V0, backend='numpy')
    rng = np.random.default_rng(1)
    peak = 0.0
    held = None
    for k in range(600):
        if k % 200 == 0:                               # hold each input a while: W is pushed one way
            held = (SE3.exp(rng.normal(scale=1.0, size=(3, 6))), rng.normal(scale=3, size=(3, 6)),
                    SE3.exp(rng.normal(scale=1.0, size=(3, 6))), rng.normal(size=(3, 6)), rng.normal(size=(3, 6)))
        c.step(0.0, *held)
        peak = max(peak, np.linalg.norm(c.W, axis=(-2, -1)).max())
        assert np.all(c.monitor()['W_norm'] <= p.k_w / p.nu * (1 + 1e-12))
    assert np.all(np.linalg.norm(c.W, axis=(-2, -1)) <= p.k_w / p.nu * (1 + 1e-12))
    assert peak > 0.5 * p.k_w / p.nu                   # the bound was approached, so the check could fail


def test_phi_is_a_bounded_basis_and_u_follows_eq_r_u(paper):
    """One numpy step by hand: phi = sigma / sqrt(eps + |sigma|^2), u = W_{k+1} phi - k_d,h s."""
    sc = robust(paper)
    V0 = np.stack([sc.initial_V(i) for i in sc.agent_ids])[:1]
    c = RobustNNController(SE3, sc.error_function(), sc.gains, sc.nn.robust, 0.002, V0, backend='numpy')
    rng = np.random.default_rng(2)
    W = rng.normal(size=(1, 6, V0.shape[1]))
    c.W = W.copy()
    c.g_star, c.xi_star = SE3.exp(rng.normal(scale=0.2, size=(1, 6))), rng.normal(size=(1, 6))
    gs, xs = c.g_star.copy(), c.xi_star.copy()
    g, gd = SE3.exp(rng.normal(scale=0.3, size=(1, 6))), SE3.exp(rng.normal(scale=0.3, size=(1, 6)))
    xi, xid, dxid = rng.normal(size=(1, 6)), rng.normal(size=(1, 6)), rng.normal(size=(1, 6))
    u = c.step(0.0, g, xi, gd, xid, dxid)
    from geonn_ros.controller import tracking_errors
    gt, xt = tracking_errors(SE3, g, xi, gd, xid)
    x = np.concatenate([SE3.nn_features(gt), xt, SE3.nn_features(gd), xid, dxid], axis=-1)[0]
    sig = np.tanh(V0[0] @ x)
    phi = sig / np.sqrt(sc.nn.robust.eps + sig @ sig)
    assert np.linalg.norm(phi) < 1.0
    k_d, lam, k_w = discrete_gains(sc.nn.robust, 0.002)
    s = (xt - xs)[0] + lam * sc.error_function().dpsi(SE3.inv(gs) @ gt)[0]
    W1 = (W[0] - 0.002 * k_w * np.outer(s, phi)) / (1 + 0.002 * sc.nn.robust.nu * np.linalg.norm(s))
    assert np.allclose(c.W[0], W1, rtol=1e-13, atol=1e-12)
    assert np.allclose(u[0], W1 @ phi - k_d * s, rtol=1e-13, atol=1e-12)
    assert np.isclose(c.monitor()['s_norm'][0], np.linalg.norm(s))


# --- both backends -----------------------------------------------------------------------

@pytest.mark.skipif(not HAVE_NUMBA, reason='numba not installed')
def test_robust_kernel_matches_numpy_per_step(paper):
    sc = robust(paper)
    V0 = np.stack([sc.initial_V(i) for i in sc.agent_ids])
    a = RobustNNController(SE3, sc.error_function(), sc.gains, sc.nn.robust, sc.dt, V0, backend='numpy')
    b = RobustNNController(SE3, sc.error_function(), sc.gains, sc.nn.robust, sc.dt, V0, backend='numba')
    rng = np.random.default_rng(4)
    for _ in range(40):
        g, gd = SE3.exp(rng.normal(scale=0.3, size=(3, 6))), SE3.exp(rng.normal(scale=0.3, size=(3, 6)))
        args = (g, rng.normal(scale=0.3, size=(3, 6)), gd, rng.normal(scale=0.3, size=(3, 6)),
                rng.normal(scale=0.3, size=(3, 6)))
        assert close(a.step(0.0, *args), b.step(0.0, *args), 1e-10)
        ma, mb = a.monitor(), b.monitor()
        assert set(ma) == set(mb)
        for key in ma:
            assert close(ma[key], mb[key], 1e-10), key
    for x, y in ((a.W, b.W), (a.g_star, b.g_star), (a.xi_star, b.xi_star)):
        assert close(x, y, 1e-10)
    assert np.abs(a.W).max() > 1.0


@pytest.mark.skipif(not HAVE_NUMBA, reason='numba not installed')
def test_robust_kernel_matches_numpy_in_closed_loop(paper, monkeypatch):
    """0.15 s of the paper scenario at 1 ms with either backend inside the simulator."""
    import geonn_ros.sim as sim_mod
    sc = robust(paper).with_overrides(duration=0.15)
    results = {}
    for backend in ('numpy', 'numba'):
        def make(name, scenario, ids=None, dt=None, _b=backend):
            ids = scenario.agent_ids if ids is None else ids
            V0 = np.stack([scenario.initial_V(i) for i in ids])
            return RobustNNController(SE3, scenario.error_function(), scenario.gains, scenario.nn.robust,
                                      scenario.dt, V0, backend=_b)
        monkeypatch.setattr(sim_mod, 'make_controller', make)
        results[backend] = simulate(sc, 'nn', history_every=1).history
    for key in ('u', 'xi_star', 'xi_tilde'):
        assert close(results['numpy'][key], results['numba'][key], 1e-9), key
    assert np.abs(results['numpy']['u']).max() > 10.0


# --- configuration -----------------------------------------------------------------------

def test_variant_keys_parse_and_bad_values_are_one_line_errors():
    P = read_params_file('config/paper.yaml')
    assert scenario_from_params(P).nn.variant == 'paper'
    assert load_scenario('config/robust.yaml').nn.variant == 'robust'
    sc = scenario_from_params({**P, 'nn.variant': 'robust', 'nn.robust.k_d': 150.0})
    assert sc.nn.variant == 'robust' and sc.nn.robust.k_d == 150.0
    assert isinstance(make_controller('nn', sc), RobustNNController)
    for key, value, words in (('nn.variant', 'fancy', 'nn.variant'), ('nn.robust.k_w', -1.0, 'nn.robust.k_w'),
                              ('nn.robust.nu', 0.0, 'nn.robust.nu'), ('nn.robust.b_max', float('nan'), 'finite'),
                              ('nn.robust.lam', -0.1, 'nn.robust.lam'), ('nn.robust.kw', 1.0, 'nn.robust.kw')):
        with pytest.raises(ConfigError) as exc:
            scenario_from_params({**P, key: value}, source='x.yaml')
        assert words in str(exc.value) and '\n' not in str(exc.value)


# --- issue 12 acceptance (CI subset; the full table: docs/robust_variant.md) ----------------

#: the seeds of the issue 12 subset (their runs advance together)
BOUND_SEEDS = (0, 1)


def _stress(paper, case):
    if case == 'paper':
        return paper
    if case == 'heavy':
        return replace(paper, inertia_base=paper.inertia_base * 3, inertia_random=paper.inertia_random * 3,
                       inertia_osc=paper.inertia_osc * 3, com_shift=np.array([0.15, 0.0, 0.0]))
    if case == 'slots_yaw':
        return replace(paper, agents=tuple(replace(a, offset=make_pose(p=a.offset[:3, 3], rotvec=[0, 0, 0.6]))
                                           for a in paper.agents))
    if case == 'faults_wide':
        return replace(paper, agents=tuple(replace(a, fault_axes=(0, 2, 3, 4, 5), fault_base=0.5, fault_amp=0.0,
                                                   fault_start=4.0) for a in paper.agents))
    raise ValueError(case)


_RUNS: dict = {}


def _runs(paper, case, dt, seeds, controller, duration=30.0) -> list:
    """Worst-agent metrics of each seed's run; controller 'paper' / 'robust' (nn.variant) or 'oracle'.
    Each run once per module; the seeds not run yet advance together (simulate_batch: simulate()'s
    figures bit for bit, test_batch)."""
    todo = [s for s in seeds if (case, dt, s, controller, duration) not in _RUNS]
    if todo:
        base = _stress(paper, case)
        if controller != 'oracle':
            base = replace(base, nn=replace(base.nn, variant=controller))
        scs = [replace(base.with_overrides(seed=s, dt=dt, duration=duration), substeps=max(1, round(dt / 0.001)))
               for s in todo]
        for s, result in zip(todo, simulate_batch(scs, 'oracle' if controller == 'oracle' else 'nn')):
            _RUNS[case, dt, s, controller, duration] = result.agents
    return [_RUNS[case, dt, s, controller, duration] for s in seeds]


def _run(paper, case, dt, seed, controller, duration=30.0):
    return _runs(paper, case, dt, (seed,), controller, duration)[0]


def oracle_u_max(paper, case, seed):
    """The oracle's u_max on the same case and seed (at 1 ms: its peak is the t = 0 transient)."""
    return max(a['u_max'] for a in _runs(paper, case, 0.001, BOUND_SEEDS, 'oracle')[BOUND_SEEDS.index(seed)])


def _within_bounds(agents, u_oracle):
    """Issue 12 item 5 for every agent; a run stopped before the settled window (metrics None) misses."""
    return all(not a['diverged'] and a['pos_err_max_settled'] is not None and a['pos_err_max_settled'] <= 0.05
               and a['pos_err_rms_settled'] <= 0.01 and a['u_max'] <= 3 * u_oracle for a in agents)


@pytest.mark.parametrize('case,dt', [('paper', 0.00025), ('paper', 0.005), ('heavy', 0.005), ('heavy', 0.01),
                                     ('slots_yaw', 0.001), ('faults_wide', 0.002)])
@pytest.mark.parametrize('seed', BOUND_SEEDS)
def test_robust_meets_the_issue_12_bounds(paper, case, dt, seed):
    agents = _runs(paper, case, dt, BOUND_SEEDS, 'robust')[BOUND_SEEDS.index(seed)]
    assert _within_bounds(agents, oracle_u_max(paper, case, seed)), agents


def test_robust_rms_at_a_quarter_ms_within_twice_the_1_ms_rms(paper):
    rms = {dt: max(a['pos_err_rms_settled'] for a in _run(paper, 'paper', dt, 0, 'robust')) for dt in (0.00025, 0.001)}
    assert rms[0.00025] <= 2 * rms[0.001], rms


@pytest.mark.parametrize('dt', [0.00025, 0.005])
def test_the_paper_law_misses_the_same_bounds(paper, dt):
    """The test above can fail: the paper's law, same cases, misses them (dt -> 0 limit, 5 ms divergence)."""
    assert not _within_bounds(_run(paper, 'paper', dt, 0, 'paper'), oracle_u_max(paper, 'paper', 0))
