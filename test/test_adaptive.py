"""nn.variant adaptive (geonn_ros/adaptive.py): the input-gain estimator against the plant's finite-difference
sensitivity, the guard, anti-windup, the sampled-loop margins, both backends, and the light / heavy20 cases."""
from dataclasses import replace

import numpy as np
import pytest

from geonn_ros.adaptive import (
    E_KAPPA,
    E_TRUST,
    AdaptiveNNController,
    _lam_trust,
    discrete_gains,
    reduced_loop_radius,
    trusted_lam,
)
from geonn_ros.backend import HAVE_NUMBA
from geonn_ros.controller import AdaptiveParams
from geonn_ros.groups import SE3
from geonn_ros.model import step_rkmk4
from geonn_ros.scenario import ConfigError, load_scenario, read_params_file, scenario_from_params
from geonn_ros.sim import make_controller, simulate


@pytest.fixture(scope='module')
def paper():
    return load_scenario('config/paper.yaml')


def adaptive(sc, **kw):
    return replace(sc, nn=replace(sc.nn, variant='adaptive', adaptive=replace(sc.nn.adaptive, **kw)))


#: both backends of a test that runs each on its own (numba only where it is installed)
BACKENDS = ['numpy', pytest.param('numba', marks=pytest.mark.skipif(not HAVE_NUMBA, reason='numba not installed'))]


def at_rest(c):
    """(g = g_d = I, a zero (B, 6)) for the controller ``c``'s team: the reference the axis tests run on."""
    return np.tile(np.eye(4), (c.batch, 1, 1)), np.zeros((c.batch, 6))


def ctrl(sc, dt, backend='numpy', **kw):
    p = replace(sc.nn.adaptive, **kw)
    V0 = np.stack([sc.initial_V(i) for i in sc.agent_ids])
    return AdaptiveNNController(SE3, sc.error_function(), sc.gains, p, dt, V0, backend=backend)


def close(x, y, tol):
    return np.abs(x - y).max() <= tol * max(np.abs(x).max(), 1.0)


# --- the sampled loop ---------------------------------------------------------------------

def test_discrete_gains_tend_to_the_continuous_law():
    p = AdaptiveParams()
    k_d, lam, k_w = discrete_gains(p, 1e-9)
    assert np.isclose(k_d, p.k_d, rtol=1e-5) and np.isclose(lam, p.lam, rtol=1e-5) and np.isclose(k_w, p.k_w)
    for h in (1e-4, 1e-3, 1e-2, 0.1):
        k_d, lam, k_w = discrete_gains(p, h)
        assert k_d * h < 1 / p.c_d and k_w * h * h < 1 / p.c_w


@pytest.mark.parametrize('h', [0.00025, 0.001, 0.005, 0.01, 0.02])
def test_reduced_loop_is_stable_with_two_periods_of_delay(h):
    """docs/robust_variant.md II.4: rho in [0.1, 3] without delay, [0.8, 1.25] with one or two periods."""
    p = AdaptiveParams()
    for q in (0.05, 0.3, 1.0):
        assert all(reduced_loop_radius(p, h, r, 0, q) < 1 for r in np.geomspace(0.1, 3.0, 9))
        for d in (1, 2):
            assert all(reduced_loop_radius(p, h, r, d, q) < 1 for r in np.linspace(0.8, 1.25, 4))
    assert reduced_loop_radius(p, h, 3.0, max(2, round(0.03 / h))) > 1    # the check can fail: 30 ms of delay
    # trusted (eq. r2-lt, lam_t = min(lam, 6 lam_h) instead of lam_h): rho in [0.13, 3] without delay (the Routh
    # bound 6 x 0.025), [0.8, 1.25] with one or two periods
    assert np.isclose(trusted_lam(p, h), min(p.lam, 6.0 * discrete_gains(p, h)[1]))
    for q in (0.05, 0.3, 1.0):
        assert all(reduced_loop_radius(p, h, r, 0, q, trust=1.0) < 1 for r in np.geomspace(0.13, 3.0, 9))
        for d in (1, 2):
            assert all(reduced_loop_radius(p, h, r, d, q, trust=1.0) < 1 for r in np.linspace(0.8, 1.25, 4))
    assert reduced_loop_radius(p, h, 0.05, 0, 1.0, trust=1.0) > 1 or h < 0.002   # the price: rho 0.05 needs T = 0


def test_input_gain_estimate_is_the_plants_finite_difference_sensitivity(paper):
    """b^ converges to d xi_{k+1} / d u_k / h of the true plant step, computed here by finite differences."""
    sc = adaptive(paper).with_overrides(duration=0.4, dt=0.005)
    sc = sc.replace(substeps=5)
    c = make_controller('nn', sc)
    c.backend = 'numpy'
    c.reset()
    model = sc.agent_model(sc.agent_ids)
    g = np.stack([sc.agent(i).g0 for i in sc.agent_ids])
    xi = np.stack([sc.agent(i).xi0 for i in sc.agent_ids])
    h = sc.dt
    gd, xid, dxid = np.tile(np.eye(4), (3, 1, 1)), np.zeros((3, 6)), np.zeros((3, 6))
    for k in range(80):
        t = k * h
        u = c.step(t, g, xi, gd, xid, dxid)
        g, xi = step_rkmk4(model, t, h, g, xi, u, sc.substeps)
    t = 80 * h
    du = 1e-3
    fd = np.empty((3, 6))
    for i in range(6):
        e = np.zeros((3, 6))
        e[:, i] = du
        xp = step_rkmk4(model, t, h, g, xi, u + e, sc.substeps)[1]
        xm = step_rkmk4(model, t, h, g, xi, u - e, sc.substeps)[1]
        fd[:, i] = (xp - xm)[:, i] / (2 * du * h)
    assert np.allclose(fd, model.input_gain(t), rtol=2e-2)          # the sensitivity is b (B diagonal)
    assert np.allclose(c.b_hat, fd, rtol=5e-2), (c.b_hat, fd)


# --- guard and anti-windup ------------------------------------------------------------------

def _drive(c, s_of_k, n):
    """Feed velocities whose deviation is s_of_k(k) (g = g_d = I, xi_d = 0): s = xi - xi*."""
    eye, z = at_rest(c)
    for k in range(n):
        c.step(0.0, eye, s_of_k(k) + c.xi_star, eye, z, z)
    return c.monitor()


def test_guard_fires_on_a_growing_sampling_rate_oscillation(paper):
    c = ctrl(paper, 0.005)
    mon = _drive(c, lambda k: np.full((3, 6), 1e-3 * (-1.3) ** k), 12)
    assert np.all(mon['guard_fires'] >= 1) and np.all(mon['guard_active'] == 1)
    assert np.all(mon['kappa_min'] <= 0.5)
    W = c.W.copy()
    _drive(c, lambda k: np.full((3, 6), 1e-3), 3)                  # learning frozen after a firing
    assert np.array_equal(W, c.W)


def test_guard_stays_quiet_on_a_converging_loop(paper):
    c = ctrl(paper, 0.005)
    mon = _drive(c, lambda k: np.full((3, 6), 0.1 * (-0.8) ** k), 40)      # decaying alternation
    assert np.all(mon['guard_fires'] == 0) and np.all(mon['kappa_min'] == 1.0)
    sc = adaptive(paper).with_overrides(duration=3.0, dt=0.005).replace(substeps=5)
    mon = {}
    import geonn_ros.sim as sim_mod
    made = []
    orig = sim_mod.make_controller
    try:
        sim_mod.make_controller = lambda *a, **k: made.append(orig(*a, **k)) or made[-1]
        res = simulate(sc, 'nn')
    finally:
        sim_mod.make_controller = orig
    assert not any(a['diverged'] for a in res.agents)
    assert np.all(made[0].monitor()['guard_fires'] == 0)


def _saturating_run(c, n, push=5.0):
    """A double integrator per axis, xi_{k+1} = xi_k + h (u_k - push e_0): axis 0 needs u_0 = push."""
    eye, z = at_rest(c)
    xi = np.zeros((c.batch, 6))
    rows, sat = [], []
    for _ in range(n):
        u = c.step(0.0, eye, xi, eye, z, z)
        xi = xi + c.dt * u
        xi[:, 0] -= c.dt * push
        rows.append(np.linalg.norm(c.W[:, 0], axis=-1))
        sat.append(c.u_lim[0] > 0 and np.all(np.abs(u[:, 0]) >= c.u_lim[0]))
    _saturating_run.first_saturated = sat.index(True) if True in sat else None
    return np.array(rows), u


def test_anti_windup_stops_learning_into_a_saturated_axis(paper):
    """|u_0| held at the limit while s_0 asks for more: row 0 of W no longer grows (eq. r2-aw)."""
    c = ctrl(paper, 0.001, u_limit=0.5)
    rows, u = _saturating_run(c, 300)
    assert np.allclose(u[:, 0], 0.5) and np.all(c.E[:, 10, 0] == 1.0)      # E_SAT: saturated high
    assert np.allclose(c.b_hat, 1.0, rtol=1e-3)                            # the estimator sees b = 1
    k_sat = _saturating_run.first_saturated                                # after the cautious start (eq. r2-g0)
    assert k_sat is not None and k_sat < 50
    assert np.all(rows[-1] <= rows[k_sat + 1] + 1e-12)                      # leakage only once saturated
    free = ctrl(paper, 0.001)                                               # no limit: u_0 reaches push
    rows_free, u_free = _saturating_run(free, 300)
    assert u_free[:, 0].max() > 4.0 and rows_free[-1].min() > 4 * rows[-1].max()   # 4.6x measured


def test_w_stays_in_the_ball_k_w_over_nu(paper):
    c = ctrl(paper, 1e-4, nu=50.0)
    rng = np.random.default_rng(3)
    r1 = c.p.k_w / c.p.nu
    for _ in range(300):
        _drive(c, lambda k: rng.normal(scale=3.0, size=(3, 6)), 1)
        assert np.linalg.norm(c.W, axis=(-2, -1)).max() <= r1 * (1 + 1e-12)


# --- both backends ------------------------------------------------------------------------

@pytest.mark.skipif(not HAVE_NUMBA, reason='numba not installed')
@pytest.mark.parametrize('kw', [{}, {'u_limit': 2.0, 's_dead': 0.05}])
def test_adaptive_kernel_matches_numpy_per_step(paper, kw):
    a, b = ctrl(paper, 0.002, 'numpy', **kw), ctrl(paper, 0.002, 'numba', **kw)
    assert b.backend == 'numba'
    rng = np.random.default_rng(4)
    for k in range(60):
        g, gd = SE3.exp(rng.normal(scale=0.3, size=(3, 6))), SE3.exp(rng.normal(scale=0.3, size=(3, 6)))
        scale = 1e-3 * 1.5 ** k if 20 <= k < 35 else 0.3                 # a stretch that fires the guard
        xi = rng.normal(scale=scale, size=(3, 6)) * (-1) ** k
        args = (g, xi, gd, rng.normal(scale=0.3, size=(3, 6)), rng.normal(scale=0.3, size=(3, 6)))
        assert close(a.step(0.0, *args), b.step(0.0, *args), 1e-9)
        ma, mb = a.monitor(), b.monitor()
        assert set(ma) == set(mb)
        for key in ma:
            assert close(ma[key], mb[key], 1e-9), key
    for x, y in ((a.W, b.W), (a.E, b.E), (a.C, b.C), (a.g_star, b.g_star), (a.xi_star, b.xi_star)):
        assert close(x, y, 1e-9)


@pytest.mark.skipif(not HAVE_NUMBA, reason='numba not installed')
@pytest.mark.parametrize('dt,duration', [(0.001, 0.15), (0.01, 2.0)])     # 2 s at 10 ms: the trust (eq. r2-lt) at 1
def test_adaptive_kernel_matches_numpy_in_closed_loop(paper, monkeypatch, dt, duration):
    import geonn_ros.sim as sim_mod
    sc = adaptive(paper).with_overrides(duration=duration, dt=dt)
    sc = sc.replace(substeps=round(dt / 0.001))
    results = {}
    for backend in ('numpy', 'numba'):
        def make(name, scenario, ids=None, dt=None, _b=backend):
            return ctrl(scenario, scenario.dt, _b)
        monkeypatch.setattr(sim_mod, 'make_controller', make)
        results[backend] = simulate(sc, 'nn', history_every=1).history
    for key in ('u', 'xi_star', 'xi_tilde'):
        assert close(results['numpy'][key], results['numba'][key], 1e-8), key


# --- configuration and the new stress cases -------------------------------------------------

def test_adaptive_keys_parse_and_bad_values_are_one_line_errors():
    P = read_params_file('config/paper.yaml')
    sc = scenario_from_params({**P, 'nn.variant': 'adaptive', 'nn.adaptive.u_limit': 50.0})
    assert sc.nn.variant == 'adaptive' and sc.nn.adaptive.u_limit == 50.0
    assert isinstance(make_controller('nn', sc), AdaptiveNNController)
    for key, value in (('nn.adaptive.c_d', 0.0), ('nn.adaptive.dither', -1.0), ('nn.adaptive.tau_b', float('nan'))):
        with pytest.raises(ConfigError) as exc:
            scenario_from_params({**P, key: value}, source='x.yaml')
        assert key in str(exc.value) and '\n' not in str(exc.value)


@pytest.mark.parametrize('case,lo,hi', [('light', 4.0, 12.0), ('heavy20', 0.035, 0.07)])
def test_light_and_heavy20_input_gains(case, lo, hi):
    sc = load_scenario(f'config/stress/{case}.yaml')
    m = sc.agent_model(sc.agent_ids)
    b = np.stack([m.input_gain(t) for t in np.linspace(0, 3.9, 40)])           # before the faults
    assert lo <= b.min() and b.max() <= hi, (b.min(), b.max())


@pytest.mark.parametrize('case,dt', [('light', 0.005), ('light', 0.01), ('heavy20', 0.005), ('dt_1ms', 0.01)])
def test_adaptive_holds_the_bounds_where_robust_needs_b_max(case, dt):
    sc = adaptive(load_scenario(f'config/stress/{case}.yaml')).with_overrides(dt=dt, duration=12.0)
    sc = sc.replace(substeps=round(dt / 0.001))
    agents = simulate(sc, 'nn').agents
    assert all(not a['diverged'] and a['pos_err_max_settled'] <= 0.05 and a['pos_err_rms_settled'] <= 0.01
               for a in agents), agents


# --- the estimator under faults and sensor noise (eqs. r2-out, r2-sig), the guard's noise floor -------------

def _axis_plant(c, n, b_of_k, noise=0.0, push=5.0, seed=0):
    """xi_{k+1} = xi_k + h (b_k u_k - push) per axis (g = g_d = I), measured with white noise of std ``noise``.

    Returns b^ after every step (n, B, 6)."""
    rng = np.random.default_rng(seed)
    eye, z = at_rest(c)
    xi = np.zeros((c.batch, 6))
    out = []
    for k in range(n):
        u = c.step(0.0, eye, xi + noise * rng.normal(size=xi.shape), eye, z, z)
        xi = xi + c.dt * (b_of_k(k) * u - push)
        out.append(c.b_hat)
    return np.array(out)


@pytest.mark.parametrize('backend', BACKENDS)
def test_estimator_skips_the_outlier_of_a_step_in_the_input_gain(paper, backend):
    """b halves at k = 200 while u holds a large drift: the step's one-sample spike in z no longer throws b^ up
    (it went to 30x b at 10 ms; now at most 1.07x). b^ then falls to the new b within 4 s: slowly, on the safe side
    (eq. r2-sig holds it while the loop's own transient is in z; measured: 1.27-1.0 after 3 s, 1.0 after 4 s)."""
    c = ctrl(paper, 0.01, backend)
    bh = _axis_plant(c, 600, lambda k: 2.0 if k < 200 else 1.0, push=20.0)
    assert np.allclose(bh[199], 2.0, rtol=0.05)
    assert bh[200:].max() <= 2.0 * 1.1
    assert np.allclose(bh[-1], 1.0, rtol=0.1), bh[-1]


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('push', [5.0, 20.0])
def test_estimate_of_a_heavy_body_falls_within_a_second_at_10ms(paper, backend, push):
    """b = 0.05, 20x below b_init (config/stress/heavy20.yaml), at 10 ms: z follows du sample by sample, so the
    residual of the ratio (eq. r2-coh), not z's own spread, decides, and an estimate below FAR b^ falls by FALL_FAR
    per step (eq. r2-far). Measured: within 10 % of b on every axis from step 75-79 (0.8 s); before, still 12-18x
    after 3 s. The fall stays on the safe side: b^ never below 0.9 b."""
    c = ctrl(paper, 0.01, backend)
    bh = _axis_plant(c, 300, lambda k: 0.05, push=push)
    assert np.all(np.abs(bh[120:] / 0.05 - 1.0) < 0.1), bh[120:].max() / 0.05
    assert bh.min() >= 0.9 * 0.05


@pytest.mark.parametrize('backend', BACKENDS)
def test_a_rise_of_the_estimate_gives_back_the_guards_cut(paper, backend):
    """kappa cut to 0.25 (as by the guard) when b quadruples: each rise of b^ multiplies kappa by the same factor
    up to 1 (eq. r2-abs), so the loop gain rho = kappa b / b^ does not drop to 0.25 as b^ catches up (it did: kappa
    then recovered at h / (10 tau_b) per step, 0.42 after 0.5 s). Measured: kappa 1 and b^ >= 3.33 on every axis at
    0.5 s (before: kappa 0.42, b^ 1.71 on axis 0), rho <= 1.34 throughout."""
    c = ctrl(paper, 0.01, backend)
    eye, z = at_rest(c)
    xi = np.zeros((c.batch, 6))
    rho = []
    for k in range(400):
        b = 1.0 if k < 200 else 4.0
        if k == 200:
            c.E[:, E_KAPPA] = 0.25                  # the compiled state holds the same array
        u = c.step(0.0, eye, xi, eye, z, z)
        xi = xi + c.dt * (b * u - 5.0)
        if k == 250:
            assert np.all(c.E[:, E_KAPPA] == 1.0) and c.b_hat.min() >= 0.75 * 4.0, c.b_hat.min()
        rho.append(c.E[:, E_KAPPA] * b / c.b_hat)
    assert np.max(rho[201:]) <= 1.5 and np.allclose(c.b_hat, 4.0, rtol=0.05)


@pytest.mark.parametrize('backend', BACKENDS)
def test_trust_gives_the_settled_loop_lam_and_a_firing_withdraws_it(paper, backend):
    """eq. r2-lt at 10 ms: on a settled axis (kappa 1, warm-up over) the trust T rises to 1 over TRUST tau_b, so
    the weight of s goes from lam_h = lam / 7 to lam_t = 6 lam_h; a growing sampling-rate flip fires the guard and
    sets T to 0.
    (Step-by-step agreement of the backends: test_adaptive_kernel_matches_numpy_per_step; this loop amplifies
    rounding, so each backend runs its own.)"""
    c = ctrl(paper, 0.01, backend)
    eye, z = at_rest(c)
    xi = np.zeros((c.batch, 6))
    trust = []
    for k in range(400):
        flip = 1e-3 * 1.6 ** (k - 300) * (-1) ** k if 300 <= k < 320 else 0.0   # fires the guard after k = 300
        u = c.step(0.0, eye, xi + flip, eye, z, z)
        xi = xi + c.dt * (1.0 * u - 5.0)
        trust.append(c.E[:, E_TRUST].copy())
    trust = np.array(trust)
    assert np.all(trust[:60] == 0.0) and np.all(trust[250:300] == 1.0), trust[250]
    assert np.all(c.monitor()['guard_fires'] > 0) and np.all(trust[300:].min(axis=0) == 0.0)
    lam_h, lam_t = discrete_gains(c.p, 0.01)[1], trusted_lam(c.p, 0.01)
    assert np.isclose(lam_t, 6.0 * lam_h) and np.isclose(trusted_lam(c.p, 0.005), c.p.lam)
    assert np.isclose(_lam_trust(lam_h, lam_t, 0.0), lam_h) and np.isclose(_lam_trust(lam_h, lam_t, 1.0), lam_t)
    assert _lam_trust(0.0, 0.0, 0.5) == 0.0


@pytest.mark.parametrize('h', [0.001, 0.01])
def test_estimator_and_guard_hold_under_sensor_noise(paper, h):
    """0.02 std of white noise on the measured twist (config/stress/noise.yaml): the estimate cannot be resolved
    from the dither there, and it must not run away (it reached the 1e6 clip before eq. r2-sig); the guard does
    not take the noise for a sampling-rate oscillation (its floor). On the compiled backend where there is one
    (3000 steps at 1 ms: 6 s on numpy; per-step agreement of the two: test_adaptive_kernel_matches_numpy_per_step)."""
    c = ctrl(paper, h, 'auto')
    bh = _axis_plant(c, int(3.0 / h), lambda k: 2.0, noise=0.02)
    assert 0.5 <= bh.min() and bh.max() <= 5 * 2.0, (bh.min(), bh.max())      # b = 2, b_init = 1
    assert np.all(c.monitor()['guard_fires'] == 0)


@pytest.mark.skipif(not HAVE_NUMBA, reason='numba not installed')
def test_per_axis_limits_from_the_plant_and_both_backends_agree():
    """nn.adaptive.u_limit 0 takes plant.u_limit per axis (config/stress/sat10.yaml); both backends clip alike."""
    sc = adaptive(load_scenario('config/stress/sat10.yaml'))
    c = make_controller('nn', sc)
    assert np.array_equal(c.u_lim, sc.realism.u_limit)
    lim = np.array([0.5, 0.0, 2.0, 1.0, 0.0, 3.0])
    V0 = np.stack([sc.initial_V(i) for i in sc.agent_ids])
    a, b = (AdaptiveNNController(SE3, sc.error_function(), sc.gains, sc.nn.adaptive, 0.005, V0, backend=be,
                                 u_limit=lim) for be in ('numpy', 'numba'))
    rng = np.random.default_rng(5)
    for _ in range(40):
        g, gd = SE3.exp(rng.normal(scale=0.5, size=(3, 6))), SE3.exp(rng.normal(scale=0.5, size=(3, 6)))
        args = (g, rng.normal(size=(3, 6)), gd, rng.normal(size=(3, 6)), rng.normal(size=(3, 6)))
        ua, ub = a.step(0.0, *args), b.step(0.0, *args)
        assert close(ua, ub, 1e-9)
        assert np.all(np.abs(ua[:, lim > 0]) <= lim[lim > 0] + 1e-12)
    assert close(a.E, b.E, 1e-9) and close(a.W, b.W, 1e-9)


# --- acceptance, a CI subset of bench/bench_robust.py (a few seconds of sim each) ----------------------------

@pytest.mark.parametrize('case,dt,duration', [('tiny', 0.005, 10.0), ('noise', 0.001, 8.0), ('sat10', 0.005, 5.0)])
def test_adaptive_acceptance_subset(case, dt, duration, monkeypatch):
    """Bounds of issue 18 on the true position error (settled window t >= 3 s); on saturated cases every
    commanded |u_i| is within plant.u_limit_i and ||W|| within k_w / nu; the guard's count is reported."""
    _acceptance(case, dt, duration, monkeypatch)


@pytest.mark.parametrize('case', ['slots_yaw', 'faults_wide', 'light', 'delay1', 'delay2', 'heavy', 'heavy20', 'tiny'])
def test_adaptive_acceptance_at_10_ms_over_the_benchs_30_s(case, monkeypatch):
    """The same bounds at 10 ms over the bench's 30 s (paper-length runs, about a second each: marked slow).
    The 6 s runs of before put the slower fall of b^ after the faults at 4 s (eq. r2-fall) in a 3 s window,
    RMS 0.012 m where the 30 s run has 0.004-0.006 m."""
    _acceptance(case, 0.01, 30.0, monkeypatch)


def _acceptance(case, dt, duration, monkeypatch):
    import geonn_ros.sim as sim_mod
    sc = adaptive(load_scenario(f'config/stress/{case}.yaml')).with_overrides(dt=dt, duration=duration)
    sc = sc.replace(substeps=round(dt / 0.001))
    made = []
    orig = sim_mod.make_controller
    monkeypatch.setattr(sim_mod, 'make_controller', lambda *a, **k: made.append(orig(*a, **k)) or made[-1])
    res = simulate(sc, 'nn', history_every=1)
    for a in res.agents:
        assert not a['diverged'] and a['pos_err_max_settled'] <= 0.05 and a['pos_err_rms_settled'] <= 0.01, a
        assert isinstance(a['guard_fires'], int), a
    lim = sc.realism.u_limit
    if np.any(lim > 0):
        assert np.all(np.abs(res.history['u']) <= lim + 1e-9)
    assert np.all(made[0].monitor()['W_norm'] <= made[0].r1())


def test_config_adaptive_is_the_paper_scenario_with_the_adaptive_law():
    sc, paper = load_scenario('config/adaptive.yaml'), load_scenario('config/paper.yaml')
    assert sc.nn.variant == 'adaptive' and paper.nn.variant == 'paper'
    assert {k: v for k, v in sc.params.items() if k != 'nn.variant'} == \
        {k: v for k, v in paper.params.items() if k != 'nn.variant'}


def test_a_gains_event_rediscretizes_the_trusted_weight(paper):
    """A gains event (geonn_ros/retune.py) on lam / k_d sets lam_h and lam_t (eq. r2-lt) as a fresh controller's."""
    from geonn_ros.retune import apply_gains
    c = ctrl(paper, 0.01, 'auto')
    apply_gains(c, (('lam', 2.0), ('k_d', 100.0)))
    fresh = ctrl(paper, 0.01, 'auto', lam=2.0, k_d=100.0)
    assert (c.lam_h, c.lam_t) == (fresh.lam_h, fresh.lam_t) and c.lam_t == trusted_lam(fresh.p, 0.01)
    if c.backend == 'numba':
        assert c._rates.lam_t == fresh._rates.lam_t
