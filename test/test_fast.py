"""The compiled kernels (fast.py) give the numpy reference's numbers."""
import numpy as np
import pytest

from geonn_ros import backend, fast
from geonn_ros.controller import NNController, model_based_control
from geonn_ros.groups import SE3, so3
from geonn_ros.metrics import Formation, error_norms
from geonn_ros.model import step_rkmk4
from geonn_ros.scenario import load_scenario

pytestmark = pytest.mark.skipif(not backend.HAVE_NUMBA, reason='numba not installed')


@pytest.fixture(scope='module')
def sc():
    return load_scenario('config/paper.yaml')


def close(x, y, tol):
    """Agreement relative to the array's own scale (entries near zero would defeat rtol)."""
    return np.abs(x - y).max() <= tol * max(np.abs(x).max(), 1.0)


def near_identity_inputs(rng, B):
    g = SE3.exp(rng.normal(scale=0.3, size=(B, 6)))
    gd = SE3.exp(rng.normal(scale=0.3, size=(B, 6)))
    return g, rng.normal(scale=0.3, size=(B, 6)), gd, rng.normal(scale=0.3, size=(B, 6)), \
        rng.normal(scale=0.3, size=(B, 6))


@pytest.mark.parametrize('order', ['learn_first', 'act_first'])
def test_nn_step_kernel_matches_numpy(sc, order):
    from dataclasses import replace
    nn = replace(sc.nn, update_order=order)
    V0 = np.stack([sc.initial_V(i) for i in sc.agent_ids])
    a = NNController(SE3, sc.error_function(), sc.gains, nn, sc.dt, V0, backend='numpy')
    b = NNController(SE3, sc.error_function(), sc.gains, nn, sc.dt, V0, backend='numba')
    rng = np.random.default_rng(4)
    for k in range(40):
        args = near_identity_inputs(rng, 3)
        ua, ub = a.step(0.0, *args), b.step(0.0, *args)
        assert close(ua, ub, 1e-10)
        for key in ('W_norm', 'V_norm', 'psi', 'xi_dev_norm'):
            assert close(a.monitor()[key], b.monitor()[key], 1e-10)
    for x, y in ((a.W, b.W), (a.V, b.V), (a.grad_W_g, b.grad_W_g), (a.g_star, b.g_star), (a.xi_star, b.xi_star)):
        assert close(x, y, 1e-10)
    assert np.abs(a.W).max() > 1.0


def test_plant_kernel_matches_numpy(sc):
    m = sc.agent_model()
    rng = np.random.default_rng(5)
    for t in (0.3, 4.0, 4.0005, 15.0, 22.5):
        g, xi, u = SE3.exp(rng.normal(size=(3, 6))), rng.normal(size=(3, 6)), 10 * rng.normal(size=(3, 6))
        ga, xa = step_rkmk4(m, t, 1e-3, g, xi, u, 2, backend='numpy')
        gb, xb = step_rkmk4(m, t, 1e-3, g, xi, u, 2)
        assert np.allclose(ga, gb, rtol=0, atol=1e-13) and np.allclose(xa, xb, rtol=1e-13, atol=1e-13)


def test_model_control_kernel_matches_numpy(sc):
    m = sc.agent_model()
    rng = np.random.default_rng(6)
    for t in (1.0, 16.0):
        args = near_identity_inputs(rng, 3)
        ua, aa = model_based_control(m, SE3, sc.error_function(), sc.gains, t, *args, backend='numpy',
                                     with_accel=True)
        ub, ab = model_based_control(m, SE3, sc.error_function(), sc.gains, t, *args, with_accel=True)
        assert np.allclose(ua, ub, rtol=1e-12, atol=1e-12) and np.allclose(aa, ab, rtol=1e-12, atol=1e-12)


def test_wire_roundtrip_is_bit_identical(monkeypatch):
    g = SE3.exp(np.random.default_rng(7).normal(scale=2.0, size=(5000, 6)))
    g[:10, :3, :3] = np.eye(3)                       # exact identity and other ties of Shepperd's branches
    g[10, :3, :3] = np.diag([1.0, -1.0, -1.0])
    fast_out = so3.wire_roundtrip_pose(g)
    monkeypatch.setattr(backend, 'DEFAULT', 'numpy')
    assert np.array_equal(fast_out, so3.wire_roundtrip_pose(g))


def test_formation_and_error_norms_match_numpy(sc, monkeypatch):
    F = Formation(np.stack([a.offset for a in sc.agents]))
    rng = np.random.default_rng(8)
    g0 = SE3.exp(rng.normal(size=6))
    xi0, dxi0 = rng.normal(size=(2, 6))
    fast_d = F.desired(g0, xi0, dxi0)
    g, xi = SE3.exp(rng.normal(size=(3, 6))), rng.normal(size=(3, 6))
    fast_e = error_norms(g, xi, fast_d[0], fast_d[1])
    monkeypatch.setattr(backend, 'DEFAULT', 'numpy')
    for x, y in zip(fast_d, F.desired(g0, xi0, dxi0)):
        assert np.allclose(x, y, rtol=1e-13, atol=1e-13)
    for x, y in zip(fast_e, error_norms(g, xi, fast_d[0], fast_d[1], backend='numpy')):
        assert np.allclose(x, y, rtol=1e-12, atol=1e-13)


def test_closed_loop_short_horizon_matches_numpy(sc, monkeypatch):
    """The closed loop amplifies roundoff (see README): the backends agree to 1e-9 over 0.15 s."""
    from geonn_ros.sim import simulate
    short = sc.with_overrides(duration=0.15)
    a = simulate(short, 'nn', history_every=1)
    monkeypatch.setattr(backend, 'DEFAULT', 'numpy')
    b = simulate(short, 'nn', history_every=1)
    scale = np.abs(b.history['u']).max()
    assert np.abs(a.history['u'] - b.history['u']).max() <= 1e-9 * scale
    assert np.abs(a.history['g'] - b.history['g']).max() <= 1e-9


def test_parallel_kernels_give_the_serial_numbers(sc):
    """Large teams use the prange drivers: the same per-agent code, bit for bit."""
    big = sc.generated(20)
    ids = big.agent_ids
    V0 = np.stack([big.initial_V(i) for i in ids])
    rng = np.random.default_rng(9)
    states = []
    for kernel in (fast.nn_step_serial, fast.nn_step_parallel):
        c = NNController(SE3, big.error_function(), big.gains, big.nn, big.dt, V0, backend='numba')
        r = np.random.default_rng(9)
        for _ in range(5):
            args = [np.ascontiguousarray(a) for a in near_identity_inputs(r, len(ids))]
            kernel(c._state, *args, c._law, c._rates, c._u, c._mon)
        states.append((c.W.copy(), c.V.copy(), c.grad_W_g.copy(), c._u.copy()))
    for x, y in zip(*states):
        assert np.array_equal(x, y)
    m = big.agent_model()
    g, xi, u = SE3.exp(rng.normal(size=(20, 6))), rng.normal(size=(20, 6)), rng.normal(size=(20, 6))
    outs = []
    for kernel in (fast.rkmk4_serial, fast.rkmk4_parallel):
        gg, xx = g.copy(), xi.copy()
        kernel(5.0, 1e-3, 1, gg, xx, u, m.params())
        outs.append((gg, xx))
    assert np.array_equal(outs[0][0], outs[1][0]) and np.array_equal(outs[0][1], outs[1][1])


def test_single_quaternion_paths_are_bit_identical(monkeypatch):
    """Messages take the one-matrix / one-quaternion compiled paths; batches take numpy: same bits."""
    g = SE3.exp(np.random.default_rng(10).normal(scale=2.0, size=(2000, 6)))
    Rs = g[:, :3, :3]
    Rs[:3] = np.eye(3)
    Rs[3] = np.diag([1.0, -1.0, -1.0])
    qa = np.stack([so3.quat_from_rot(R) for R in Rs])
    Ra = np.stack([so3.rot_from_quat_checked(q * (1 + 3e-4)) for q in qa])
    with pytest.raises(so3.QuaternionError):
        so3.rot_from_quat_checked(qa[0] * 2)
    with pytest.raises(so3.QuaternionError):
        so3.rot_from_quat_checked(np.array([np.nan, 0, 0, 1.0]))
    monkeypatch.setattr(backend, 'DEFAULT', 'numpy')
    assert np.array_equal(qa, so3.quat_from_rot(Rs))
    assert np.array_equal(Ra, so3.rot_from_quat_checked(qa * (1 + 3e-4)))
