"""The plant: on the group, convergent integrator, the scenario terms (docs/DESIGN.md section 5)."""
import numpy as np

from geonn_ros.groups import SE3
from geonn_ros.model import RigidBodyModel, ad_transpose_apply, step_rkmk4
from geonn_ros.scenario import load_scenario


def test_ad_transpose_apply_matches_matrix():
    rng = np.random.default_rng(0)
    xi, mu = rng.normal(size=(2, 4, 6))
    assert np.allclose(ad_transpose_apply(xi, mu), np.einsum('bji,bj->bi', SE3.ad(xi), mu))


def test_scenario_terms_follow_spec():
    sc = load_scenario('config/paper.yaml')
    m = sc.agent_model()
    draws = np.array([sc.inertia_draws(i) for i in sc.agent_ids])
    t = 7.5                                         # sin(2 pi t/30) = 1
    I = m.inertia(t)
    assert np.allclose(I[:, :3], np.array([0.7, 0.8, 0.6]) + draws[:, :3] + 0.5)
    assert np.allclose(I[:, 3:], (0.8 + draws[:, 3:4] + 0.5) * np.ones(3))
    assert np.allclose(m.efficiency(3.9), 1.0)
    E = m.efficiency(15.0)                          # agent 1: e = 0.1 + 0.4 sin^2(pi) = 0.1
    assert np.allclose(E[0], [0.1, 1, 1, 1, 0.1, 1]) and np.allclose(E[1], [0.5, 1, 1, 1, 0.5, 1])
    assert np.allclose(m.disturbance(22.5)[0], [0.5, 0.5, 0.5, 1, 1, 1])       # peak at 22.5 s
    g = SE3.exp(np.array([0.3, -0.2, 0.1, 0, 0, 0]))[None].repeat(3, 0)
    w = m.external_wrench(0.0, g, np.zeros((3, 6)))
    f_g = I[:, 3:4] * 0 + m.inertia(0.0)[:, 3:4] * (g[0, :3, :3].T @ [0, 0, -10.0])
    assert np.allclose(w[:, 3:], f_g) and np.allclose(w[:, :3], np.cross([0.05, 0, 0], f_g))


def test_rkmk4_stays_on_group_and_converges():
    sc = load_scenario('config/paper.yaml')
    m = sc.agent_model()
    rng = np.random.default_rng(1)
    g0 = SE3.exp(rng.normal(size=(3, 6)))
    xi0 = rng.normal(size=(3, 6))
    u = rng.normal(size=(3, 6))

    def run(h, T=1.0):
        g, xi = g0, xi0
        for k in range(int(round(T / h))):
            g, xi = step_rkmk4(m, k * h, h, g, xi, u)
        return g, xi
    g1, x1 = run(1e-2)
    g2, x2 = run(5e-3)
    g3, x3 = run(2.5e-3)
    R = g3[:, :3, :3]
    assert np.allclose(np.swapaxes(R, 1, 2) @ R, np.eye(3), atol=1e-12)
    e12, e23 = np.abs(x1 - x2).max(), np.abs(x2 - x3).max()
    assert e23 < e12 / 10                           # 4th order: ratio ~16


def test_torque_free_body_conserves_momentum():
    m = RigidBodyModel(inertia_diag=np.array([[1.0, 2.0, 3.0, 1.0, 1.0, 1.0]]), inertia_osc=np.zeros(1))
    g = np.eye(4)[None]
    xi = np.array([[0.5, 1.0, -0.7, 0.2, 0.0, 0.1]])
    h0 = np.linalg.norm(m.inertia(0.0)[0, :3] * xi[0, :3])
    for k in range(2000):
        g, xi = step_rkmk4(m, k * 1e-3, 1e-3, g, xi, np.zeros((1, 6)))
    spatial = g[0, :3, :3] @ (m.inertia(0.0)[0, :3] * xi[0, :3])
    assert abs(np.linalg.norm(spatial) - h0) < 1e-9
