"""Independent from-scratch reference of one NN-controller step on SE(3) (paper Sec. IV).

Written from the paper (eqs. w3, v3, gradwg1, ideal-error-dynamicsm1/2, xx, conferr, velerr,
phi_mlt) and docs/DESIGN.md sections 1-3 only, without looking at the project's controller/fast/
error_functions code.  Plain numpy, one agent, no batch axis.  The project's NNController
(numpy backend) is then compared against it, step by step, for both update orders.
"""

from __future__ import annotations

import numpy as np
import pytest

# --------------------------------------------------------------------------------------
# SE(3) primitives, xi = [omega; v] (angular first)
# --------------------------------------------------------------------------------------


def skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def unskew(S):
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def hat6(xi):
    X = np.zeros((4, 4))
    X[:3, :3] = skew(xi[:3])
    X[:3, 3] = xi[3:]
    return X


def so3_exp(w):
    th = np.linalg.norm(w)
    W = skew(w)
    if th < 1e-6:
        a = 1.0 - th**2 / 6.0 + th**4 / 120.0
        b = 0.5 - th**2 / 24.0 + th**4 / 720.0
    else:
        a = np.sin(th) / th
        b = (1.0 - np.cos(th)) / th**2
    return np.eye(3) + a * W + b * W @ W


def se3_exp(xi):
    w, v = xi[:3], xi[3:]
    th = np.linalg.norm(w)
    W = skew(w)
    R = so3_exp(w)
    if th < 1e-6:
        b = 0.5 - th**2 / 24.0 + th**4 / 720.0
        c = 1.0 / 6.0 - th**2 / 120.0 + th**4 / 5040.0
    else:
        b = (1.0 - np.cos(th)) / th**2
        c = (th - np.sin(th)) / th**3
    Jl = np.eye(3) + b * W + c * W @ W  # left Jacobian of SO(3)
    g = np.eye(4)
    g[:3, :3] = R
    g[:3, 3] = Jl @ v
    return g


def se3_inv(g):
    R, p = g[:3, :3], g[:3, 3]
    h = np.eye(4)
    h[:3, :3] = R.T
    h[:3, 3] = -R.T @ p
    return h


def Ad(g):
    R, p = g[:3, :3], g[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, :3] = skew(p) @ R
    A[3:, 3:] = R
    return A


def ad(xi):
    a = np.zeros((6, 6))
    a[:3, :3] = skew(xi[:3])
    a[3:, :3] = skew(xi[3:])
    a[3:, 3:] = skew(xi[:3])
    return a


def breve_pose(g):
    """Top 3x4 block, column-major (12 entries)."""
    return g[:3, :].reshape(-1, order="F")


# --------------------------------------------------------------------------------------
# Configuration error function psi (eq. phi_mlt), its left derivative and Hessian
# --------------------------------------------------------------------------------------


class Psi:
    def __init__(self, Gamma, K):
        self.Gamma = np.asarray(Gamma, float)
        self.K = np.asarray(K, float)
        self.chi = 0.5 * np.trace(self.Gamma) * np.eye(3) - self.Gamma

    def value(self, g):
        R, p = g[:3, :3], g[:3, 3]
        return 0.5 * np.trace(self.chi @ (np.eye(3) - R)) + 0.5 * p @ self.K @ p

    def d(self, g):
        """d^L psi as a length-6 vector [sk(chi R)^vee ; R^T K p]."""
        R, p = g[:3, :3], g[:3, 3]
        C = self.chi @ R
        return np.concatenate([unskew(0.5 * (C - C.T)), R.T @ self.K @ p])

    def H(self, g):
        """Left-translated Hessian D^L((d^L psi)^T); rotational block per the erratum (docs/DESIGN.md 2.3)."""
        R, p = g[:3, :3], g[:3, 3]
        C = self.chi @ R
        H = np.zeros((6, 6))
        H[:3, :3] = 0.5 * (np.trace(C) * np.eye(3) - C.T)
        H[3:, :3] = R.T @ skew(self.K @ p) @ R
        H[3:, 3:] = R.T @ self.K @ R
        return H


# --------------------------------------------------------------------------------------
# Reference controller, one agent
# --------------------------------------------------------------------------------------


class RefNN:
    def __init__(self, Gamma, K, kp, A, V0, dt, *, varsigma, rho1, rho2, gamma1, gamma2,
                 alpha1, alpha2, order="act_first"):
        self.psi = Psi(Gamma, K)
        self.kp = float(kp)
        self.A = np.asarray(A, float)
        self.Ainv = np.linalg.inv(self.A)
        self.dt = float(dt)
        self.V = np.array(V0, float)
        self.m = self.V.shape[0]
        self.W = np.zeros((6, self.m))
        self.G = np.zeros((6, 6 * self.m))
        self.g_star = None
        self.xi_star = None
        self.varsigma, self.rho1, self.rho2 = varsigma, rho1, rho2
        self.gamma1, self.gamma2, self.alpha1, self.alpha2 = gamma1, gamma2, alpha1, alpha2
        self.order = order
        self.terms = {}

    def step(self, g, xi, g_d, xi_d, dxi_d):
        dt, kp, A = self.dt, self.kp, self.A
        # errors (conferr, velerr)
        g_t = se3_inv(g_d) @ g
        xi_t = xi - Ad(se3_inv(g_t)) @ xi_d
        if self.g_star is None:  # nominal dynamics start from the actual initial errors
            self.g_star = g_t.copy()
            self.xi_star = xi_t.copy()
        # NN input (xx) and output
        x = np.concatenate([breve_pose(g_t), xi_t, breve_pose(g_d), xi_d, dxi_d])
        assert x.shape == (42,)
        sigma = np.tanh(self.V @ x)
        u_act = self.W @ sigma

        W, V, G = self.W, self.V, self.G
        e = xi_t - self.xi_star
        H = self.psi.H(g_t)
        d2 = self.psi.d(se3_inv(self.g_star) @ g_t)
        nG = np.linalg.norm(G)  # Frobenius
        # eq. w3
        t1 = -(self.rho1 * self.alpha1 / self.varsigma) * np.outer(e, sigma)
        t2 = kp * self.rho1 * self.alpha1 * ((H @ G).T @ e).reshape(6, self.m, order="F")
        t3 = -self.rho1 * self.alpha2 * (d2 @ G).reshape(6, self.m, order="F")
        t4 = -self.gamma1 * (np.linalg.norm(d2) * nG
                             + np.linalg.norm(e) * (1.0 + kp * np.linalg.norm(H) * nG)) * W
        Wdot = t1 + t2 + t3 + t4
        # eq. v3
        Pi = np.diag(1.0 - sigma**2)
        Vdot = -self.rho2 * Pi @ W.T @ W @ np.outer(sigma, x) - self.gamma2 * np.linalg.norm(xi_t) * V
        # eq. gradwg1 (forcing kron(sigma^T, I6)/varsigma, premultiplied by A^-1)
        F = np.kron(sigma[None, :], np.eye(6)) / self.varsigma
        Gdot = -ad(xi_t) @ G - self.Ainv @ (kp * H @ G - F)
        self.terms = dict(t1=t1, t2=t2, t3=t3, t4=t4, Vdot=Vdot, Gdot=Gdot)

        self.W = W + dt * Wdot
        self.V = V + dt * Vdot
        self.G = G + dt * Gdot
        # nominal error dynamics (ideal-error-dynamicsm1/2), forward Euler on the group
        gs, xs = self.g_star, self.xi_star
        self.g_star = gs @ se3_exp(dt * xs)
        self.xi_star = xs + dt * (-A @ xs - kp * self.psi.d(gs))

        if self.order == "act_first":
            return u_act
        return self.W @ sigma  # learn_first: W_{k+1} sigma_k (sigma from V_k)


# --------------------------------------------------------------------------------------
# Self-checks of the reference's own math against finite differences
# --------------------------------------------------------------------------------------


def _spd(rng, n, lo=0.5, hi=3.0):
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return Q @ np.diag(rng.uniform(lo, hi, n)) @ Q.T


def _gains(rng):
    Gamma = _spd(rng, 3, 1.0, 6.0)
    K = _spd(rng, 3, 1.0, 5.0)
    A = _spd(rng, 6, 1.0, 5.0)
    return Gamma, K, A


def test_reference_math_selfcheck():
    rng = np.random.default_rng(11)
    Gamma, K, _ = _gains(rng)
    psi = Psi(Gamma, K)
    E = np.eye(6)
    for _ in range(5):
        g = se3_exp(rng.normal(0, 0.8, 6))
        # exp vs. matrix exponential, Ad/ad definitions
        from scipy.linalg import expm
        z, y = rng.normal(size=6), rng.normal(size=6)
        assert np.allclose(se3_exp(z), expm(hat6(z)), atol=1e-12)
        Xz = g @ hat6(z) @ se3_inv(g)
        assert np.allclose(hat6(Ad(g) @ z), Xz, atol=1e-12)
        assert np.allclose(hat6(ad(z) @ y), hat6(z) @ hat6(y) - hat6(y) @ hat6(z), atol=1e-12)
        h = 1e-6
        d_fd = np.array([(psi.value(g @ se3_exp(h * E[i])) - psi.value(g @ se3_exp(-h * E[i])))
                         / (2 * h) for i in range(6)])
        assert np.allclose(psi.d(g), d_fd, atol=1e-7)
        H_fd = np.stack([(psi.d(g @ se3_exp(h * E[i])) - psi.d(g @ se3_exp(-h * E[i]))) / (2 * h)
                         for i in range(6)], axis=1)
        assert np.allclose(psi.H(g), H_fd, atol=1e-7)


# --------------------------------------------------------------------------------------
# Comparison with the project implementation
# --------------------------------------------------------------------------------------


def _close(a, b, rtol=1e-9):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape, (a.shape, b.shape)
    diff = np.abs(a - b).max()
    scale = max(np.abs(a).max(), np.abs(b).max(), 1.0)
    return diff, diff <= rtol * scale


PARAM_SETS = [
    # moderate gains, larger dt so that every term of w3 / gradwg1 matters within 20 steps
    dict(dt=0.01, m=7, varsigma=0.3, rho1=5.0, rho2=2.0, gamma1=2.0, gamma2=0.7,
         alpha1=0.5, alpha2=0.7),
    # paper gains at the scenario's control period
    dict(dt=0.001, m=50, varsigma=0.1, rho1=800.0, rho2=2.0, gamma1=2.0, gamma2=0.7,
         alpha1=0.5, alpha2=0.5),
]


@pytest.mark.parametrize("order", ["act_first", "learn_first"])
@pytest.mark.parametrize("pset", range(len(PARAM_SETS)))
def test_project_matches_independent_reference(order, pset):
    from geonn_ros.controller import NNController, NNParams, NominalGains
    from geonn_ros.error_functions import SE3ErrorFunction
    from geonn_ros.groups import SE3

    P = PARAM_SETS[pset]
    rng = np.random.default_rng(1234 + pset)
    Gamma, K, A = _gains(rng)
    kp = 1.3
    m, M = P["m"], 42
    V0 = rng.normal(0.0, 1.0 / np.sqrt(M), (m, M))
    lp = {k: P[k] for k in ("varsigma", "rho1", "rho2", "gamma1", "gamma2", "alpha1", "alpha2")}

    ref = RefNN(Gamma, K, kp, A, V0, P["dt"], order=order, **lp)
    ctl = NNController(SE3, SE3ErrorFunction(Gamma, K), NominalGains(kp, A),
                       NNParams(hidden=m, update_order=order, **lp), P["dt"], V0[None].copy(),
                       backend="numpy")

    worst = {}
    term_mag = {k: 0.0 for k in ("t1", "t2", "t3", "t4", "Vdot", "Gdot")}
    for k in range(20):
        t = k * P["dt"]
        g = se3_exp(rng.normal(0, 0.3, 6))
        g_d = se3_exp(rng.normal(0, 0.3, 6))
        xi, xi_d, dxi_d = (rng.normal(0, 0.3, 6) for _ in range(3))

        u_ref = ref.step(g, xi, g_d, xi_d, dxi_d)
        u = np.asarray(ctl.step(t, g[None], xi[None], g_d[None], xi_d[None], dxi_d[None]))
        for name in term_mag:
            term_mag[name] = max(term_mag[name], np.abs(ref.terms[name]).max())

        pairs = {
            "u": (u_ref, u[0]),
            "W": (ref.W, np.asarray(ctl.W)[0]),
            "V": (ref.V, np.asarray(ctl.V)[0]),
            "grad_W_g": (ref.G, np.asarray(ctl.grad_W_g)[0]),
            "g_star": (ref.g_star, np.asarray(ctl.g_star)[0]),
            "xi_star": (ref.xi_star, np.asarray(ctl.xi_star)[0]),
        }
        for name, (a, b) in pairs.items():
            diff, ok = _close(a, b)
            worst[name] = max(worst.get(name, 0.0), diff)
            assert ok, f"step {k}: {name} differs by {diff:.3e}\nref={a}\nproject={b}"
    print(f"\n[{order}, set {pset}] max |diff|: "
          + ", ".join(f"{n}={d:.2e}" for n, d in worst.items())
          + " | max term magnitudes: "
          + ", ".join(f"{n}={v:.2e}" for n, v in term_mag.items()))
    # the comparison is only meaningful if every term actually contributed
    assert all(v > 1e-6 for v in term_mag.values()), term_mag
