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
    """Rigid body attitude (SO(3) only) with unknown inertia, a torque bias and a fault."""
    J = np.array([1.2, 0.8, 1.0])
    E = np.array([0.6, 1.0, 1.0])
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    gains = NominalGains(kp=1.0, A=4 * np.eye(3))
    ef = SO3ErrorFunction(np.diag([10.0, 8.0, 12.0]))
    M = 9 + 3 + 9 + 3 + 3
    if controller_name == 'nn':
        V0 = np.random.default_rng(0).normal(0, 1 / np.sqrt(M), size=(1, 30, M))
        ctrl = NNController(SO3, ef, gains, NNParams(hidden=30), dt, V0)
    else:
        ctrl = PDController(SO3, ef, gains, 1)
    R = SO3.exp(np.array([0.5, -0.3, 0.2]))[None]
    w = np.zeros((1, 3))
    errs = []
    for k in range(int(T / dt)):
        t = k * dt
        Rd = SO3.exp(0.5 * np.sin(t) * axis)[None]
        wd = (0.5 * np.cos(t) * axis)[None]
        dwd = (-0.5 * np.sin(t) * axis)[None]
        u = ctrl.step(t, R, w, Rd, wd, dwd)
        errs.append(np.arccos(np.clip((np.trace((Rd[0].T @ R[0])) - 1) / 2, -1, 1)))

        def f(w):                          # w' = J^-1 ad_w^T J w + J^-1 E u + torque bias
            return np.cross(J * w, w) / J + E * u / J + np.array([0.8, -0.5, 0.3])
        a1 = f(w)                          # kinematics do not enter w': RK4 on w, exp for R
        a2 = f(w + dt / 2 * a1)
        a3 = f(w + dt / 2 * a2)
        a4 = f(w + dt * a3)
        w_new = w + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        R = R @ SO3.exp(dt / 2 * (w + w_new))
        w = w_new
    errs = np.array(errs)
    return errs[int(settle / dt):]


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
