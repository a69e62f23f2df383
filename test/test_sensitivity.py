"""Lemma 3 (eqs. gradwg, gradwxi, exact form with the true B) against a finite-difference
perturbation of one weight in the closed loop with learning frozen.

Closed loop (eq. er-2 with the ideal part folded into the nominal feedback):
    g~' = g~ xi~^,   xi~' = -A xi~ - kp (d^L psi(g~))^T + B W sigma(t) + d(t),
with sigma(t) = tanh(V x(t)) along an exogenous input x(t), W and V frozen.
"""
import numpy as np
import pytest
from support import spd

from geonn_ros.controller import NominalGains, lemma3_rhs
from geonn_ros.error_functions import SE3ErrorFunction
from geonn_ros.groups import SE3

N, M_HID, M_IN = 6, 5, 4


def make_problem(seed):
    rng = np.random.default_rng(seed)
    A = spd(rng, 6, 2.0, 6.0)
    gains = NominalGains(kp=1.5, A=A)
    ef = SE3ErrorFunction(spd(rng, 3, 2.0, 10.0), spd(rng, 3, 1.0, 6.0))
    B = rng.uniform(0.3, 1.5, 6)
    V = rng.normal(size=(M_HID, M_IN))
    W = rng.normal(scale=0.5, size=(N, M_HID))
    om, ph = rng.uniform(0.5, 3, M_IN), rng.uniform(0, 6, M_IN)
    d_amp = rng.normal(scale=0.2, size=6)
    g0 = SE3.exp(rng.normal(scale=0.6, size=6))
    xi0 = rng.normal(scale=0.5, size=6)
    return gains, ef, B, V, W, om, ph, d_amp, g0, xi0


def sigma_at(t, V, om, ph):
    return np.tanh(V @ np.sin(om * t + ph))


def simulate(problem, W, T=1.0, h=2e-3, with_sens=False):
    """RK4 at h = 2 ms: the sensitivity and the finite difference agree to ~4e-8 (~1e-8 at 1 ms, twice the time),
    250x inside the test's tolerance; a wrong term in lemma3_rhs is off by O(|S|) ~ 0.1."""
    gains, ef, B, V, _, om, ph, d_amp, g, xi = problem
    Sg = np.zeros((N, N * M_HID))
    Sx = np.zeros((N, N * M_HID))

    def f(t, g, xi, Sg, Sx):
        s = sigma_at(t, V, om, ph)
        dxi = -gains.A @ xi - gains.kp * ef.dpsi(g) + B * (W @ s) + d_amp * np.sin(2 * t)
        if with_sens:
            return (xi, dxi) + lemma3_rhs(SE3, ef, gains, g, xi, Sg, Sx, s, B)
        return xi, dxi, 0 * Sg, 0 * Sx

    t = 0.0
    for _ in range(int(round(T / h))):        # RKMK-style RK4: g via exp of the averaged increment
        k1 = f(t, g, xi, Sg, Sx)
        k2 = f(t + h / 2, g @ SE3.exp(h / 2 * k1[0]), xi + h / 2 * k1[1], Sg + h / 2 * k1[2], Sx + h / 2 * k1[3])
        k3 = f(t + h / 2, g @ SE3.exp(h / 2 * k2[0]), xi + h / 2 * k2[1], Sg + h / 2 * k2[2], Sx + h / 2 * k2[3])
        k4 = f(t + h, g @ SE3.exp(h * k3[0]), xi + h * k3[1], Sg + h * k3[2], Sx + h * k3[3])
        inc = [(a + 2 * b + 2 * c + d) / 6 for a, b, c, d in zip(k1, k2, k3, k4)]
        g = g @ SE3.exp(h * inc[0])
        xi, Sg, Sx = xi + h * inc[1], Sg + h * inc[2], Sx + h * inc[3]
        t += h
    return g, xi, Sg, Sx


@pytest.mark.parametrize('seed,i,j', [(0, 3, 1), (1, 0, 4), (2, 5, 2)])
def test_lemma3_sensitivity_matches_weight_perturbation(seed, i, j):
    problem = make_problem(seed)
    W = problem[4]
    _, _, Sg, Sx = simulate(problem, W, with_sens=True)
    eps = 1e-5
    Wp, Wm = W.copy(), W.copy()
    Wp[i, j] += eps
    Wm[i, j] -= eps
    gp, xp, _, _ = simulate(problem, Wp)
    gm, xm, _, _ = simulate(problem, Wm)
    col = N * j + i                                   # breve order: block j, row i
    fd_g = SE3.log(SE3.inv(gm) @ gp) / (2 * eps)      # left-trivialized
    fd_xi = (xp - xm) / (2 * eps)
    assert np.linalg.norm(Sg[:, col]) > 1e-3          # the test has something to compare
    assert np.allclose(Sg[:, col], fd_g, rtol=1e-4, atol=1e-6)
    assert np.allclose(Sx[:, col], fd_xi, rtol=1e-4, atol=1e-6)
    # the other columns respond to their own weights, not to this one
    assert np.linalg.norm(Sg[:, col] - Sg[:, (col + 7) % (N * M_HID)]) > 1e-4
