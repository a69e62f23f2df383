"""The controller code is group-generic: SO(3) attitude tracking, and the generic (expm) SE(3)
path gives the closed-form path's numbers."""
import numpy as np
import pytest

from geonn_ros.backend import resolve
from geonn_ros.controller import NNController, NNParams, NominalGains, PDController
from geonn_ros.error_functions import SE3ErrorFunction, SO3ErrorFunction
from geonn_ros.groups import SE3, SO3, GenericMatrixLieGroup
from geonn_ros.scenario import load_scenario
from geonn_ros.sim import simulate


def attitude_run(controller_name, T=10.0, dt=1e-3, settle=6.0):
    """Rigid body attitude (SO(3) only) with unknown inertia, a torque bias and a fault: the angle [rad]
    between R and R_d from t = settle on. The reference is made for every step at once and the body's
    rate is integrated in floats (the test's plant, not the controller, was most of its time)."""
    J = (1.2, 0.8, 1.0)
    E = (0.6, 1.0, 1.0)
    bias = (0.8, -0.5, 0.3)
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    gains = NominalGains(kp=1.0, A=4 * np.eye(3))
    ef = SO3ErrorFunction(np.diag([10.0, 8.0, 12.0]))
    M = 9 + 3 + 9 + 3 + 3
    if controller_name == 'nn':
        V0 = np.random.default_rng(0).normal(0, 1 / np.sqrt(M), size=(1, 30, M))
        ctrl = NNController(SO3, ef, gains, NNParams(hidden=30), dt, V0)
    else:
        ctrl = PDController(SO3, ef, gains, 1)
    n = int(T / dt)
    t = np.arange(n) * dt
    Rd = SO3.exp(0.5 * np.sin(t)[:, None] * axis)           # (n, 3, 3)
    wd = 0.5 * np.cos(t)[:, None] * axis
    dwd = -0.5 * np.sin(t)[:, None] * axis
    R = SO3.exp(np.array([0.5, -0.3, 0.2]))[None]
    w = (0.0, 0.0, 0.0)
    Rs = np.empty((n, 3, 3))

    def f(w, u):                           # w' = J^-1 (J w) x w + J^-1 E u + torque bias
        a, b, c = J[0] * w[0], J[1] * w[1], J[2] * w[2]
        cross = (b * w[2] - c * w[1], c * w[0] - a * w[2], a * w[1] - b * w[0])
        return tuple(cross[i] / J[i] + E[i] * u[i] / J[i] + bias[i] for i in range(3))

    for k in range(n):
        u = ctrl.step(k * dt, R, np.array([w]), Rd[k:k + 1], wd[k:k + 1], dwd[k:k + 1])[0].tolist()
        Rs[k] = R[0]
        a1 = f(w, u)                       # kinematics do not enter w': RK4 on w, exp for R
        a2 = f(tuple(w[i] + dt / 2 * a1[i] for i in range(3)), u)
        a3 = f(tuple(w[i] + dt / 2 * a2[i] for i in range(3)), u)
        a4 = f(tuple(w[i] + dt * a3[i] for i in range(3)), u)
        w_new = tuple(w[i] + dt / 6 * (a1[i] + 2 * a2[i] + 2 * a3[i] + a4[i]) for i in range(3))
        R = R @ SO3.exp(dt / 2 * (np.array(w) + np.array(w_new)))
        w = w_new
    cos = (np.einsum('kij,kij->k', Rd, Rs) - 1) / 2         # trace(Rd^T R) = sum of the elementwise product
    return np.arccos(np.clip(cos, -1, 1))[int(settle / dt):]


def test_nn_tracks_attitude_on_so3():
    nn, pd = attitude_run('nn', dt=2e-3), attitude_run('pd', dt=2e-3)   # nn: 0.012 at 2 ms (0.008 at 1 ms)
    assert np.all(np.isfinite(nn))
    assert nn.max() < 0.02, nn.max()
    assert pd.max() > 3 * nn.max()           # unknown torque bias: PD keeps an offset, NN learns it


def test_generic_group_path_matches_closed_forms():
    sc = load_scenario('config/paper.yaml')
    G = GenericMatrixLieGroup(np.stack([SE3.hat(e) for e in np.eye(6)]),
                              features=np.array([r + 4 * c for c in range(4) for r in range(3)]))
    ef = SE3ErrorFunction(sc.Gamma, sc.K)
    V0 = sc.initial_V(1)[None]
    a = NNController(SE3, ef, sc.gains, sc.nn, sc.dt, V0)
    b = NNController(G, ef, sc.gains, sc.nn, sc.dt, V0)
    rng = np.random.default_rng(1)
    for k in range(30):
        g = SE3.exp(rng.normal(size=(1, 6)))
        gd = SE3.exp(rng.normal(size=(1, 6)))
        xi, xd, dxd = rng.normal(size=(3, 1, 6))
        ua, ub = a.step(k * 1e-3, g, xi, gd, xd, dxd), b.step(k * 1e-3, g, xi, gd, xd, dxd)
        assert np.allclose(ua, ub, rtol=1e-9, atol=1e-9)
    assert np.abs(a.W).max() > 0


@pytest.mark.parametrize('backend', ['numpy', 'auto'])
def test_batch_of_one_equals_batch_of_three(backend):
    """One implementation serves a node (batch 1) and the simulator (batch N), on either backend."""
    sc = load_scenario('config/paper.yaml').with_overrides(duration=0.05)
    ef = sc.error_function()
    V0 = np.stack([sc.initial_V(i) for i in sc.agent_ids])
    team = NNController(SE3, ef, sc.gains, sc.nn, sc.dt, V0, backend=backend)
    solo = NNController(SE3, ef, sc.gains, sc.nn, sc.dt, V0[1:2], backend=backend)
    assert team.backend == solo.backend == ('numpy' if backend == 'numpy' else resolve())
    rng = np.random.default_rng(2)
    for k in range(20):
        g, gd = SE3.exp(rng.normal(size=(3, 6))), SE3.exp(rng.normal(size=(3, 6)))
        xi, xd, dxd = rng.normal(size=(3, 3, 6))
        ut = team.step(0, g, xi, gd, xd, dxd)
        us = solo.step(0, g[1:2], xi[1:2], gd[1:2], xd[1:2], dxd[1:2])
        assert np.allclose(ut[1:2], us, rtol=1e-12, atol=1e-12)


def test_short_paper_run_learns_and_stays_finite():
    sc = load_scenario('config/paper.yaml').with_overrides(duration=0.5)
    res = simulate(sc, 'nn', history_every=10)
    assert all(not a['diverged'] for a in res.agents)
    assert np.all(np.isfinite(res.history['u'])) and np.abs(res.history['u'][-1]).max() > 1.0
