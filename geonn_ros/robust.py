"""The robust variant of the NN controller (``nn.variant: robust``), docs/robust_variant.md.

Same structure as the paper's controller (u = W_hat sigma(V_hat x) on the eq. xx input, learning
on the SE(3) errors relative to the nominal error dynamics, no plant model), with a Lyapunov
(certainty-equivalence) learning law instead of the static-approximation gradient w3/gradwg1:

    phi = sigma / sqrt(eps + |sigma|^2)                          # eq. r-phi  (|phi| < 1)
    s   = (xi~ - xi*) + lam (d^L psi((g*)^-1 g~))^T             # eq. r-s    (filtered deviation)
    u   = W_hat phi - k_d s                                      # eq. r-u
    W_hat' = -k_w s phi^T - nu |s| W_hat                         # eq. r-w    (e-modification)

V_hat stays at V_hat(0) (random features). Discretized at the control period h with the gains
of eq. r-h (implicit Euler of the damping and of the W / s loop for input gains up to b_max)
and eq. r-wk (W first, then u; leakage implicit), so that the closed loop is stable for any
h and tends to the continuous law as h -> 0. Tangent order [omega; v]; u = [torque; force].
"""
from __future__ import annotations

import math

import numpy as np

from . import fast
from .controller import NominalGains, RobustParams, tracking_errors
from .error_functions import SE3ErrorFunction
from .groups.se3 import SE3Group


def discrete_gains(p: RobustParams, h: float):
    """(k_d, lam, k_w) applied at control period h [s] (eq. r-h); -> (k_d, lam, k_w) as h -> 0.

    k_d,h = k_d / (1 + h k_d b_max): implicit Euler of s' = -b k_d s for every b <= b_max, so
    b k_d,h h <= b / b_max < 1; lam scales with it (the PID zero lam K stays below the damping);
    k_w,h = k_w / (1 + h^2 k_w b_max) keeps b k_w,h h^2 < 1 (the W / s loop below Nyquist).
    """
    shrink = 1.0 + h * p.k_d * p.b_max
    return p.k_d / shrink, p.lam / shrink, p.k_w / (1.0 + h * h * p.k_w * p.b_max)


class RobustNNController:
    """``nn`` with ``nn.variant: robust``: eqs. r-phi, r-s, r-u, r-w at period ``dt``, batched.

    State per agent (leading axis b): W (n, m), V (m, M) (fixed), nominal error (g*, xi*).
    ``monitor()``: ||W||, ||V||, psi(g~), ||xi~ - xi*||, ||s|| and the bound r1 = k_w / nu that
    ||W_hat|| never exceeds (eq. r-wk is a convex combination of W_hat and a matrix of norm <= k_w / nu).
    """

    name = 'nn'

    def __init__(self, group, err_fn, gains: NominalGains, params: RobustParams, dt: float, V0, backend='auto'):
        self.group, self.err_fn, self.gains, self.p, self.dt = group, err_fn, gains, params, dt
        if backend not in ('auto', 'numpy', 'numba'):
            raise ValueError(f'unknown backend {backend!r}')
        eligible = isinstance(group, SE3Group) and isinstance(err_fn, SE3ErrorFunction) and V0.shape[-1] == 42
        if backend == 'numba' and not (fast.HAVE_NUMBA and eligible):
            raise ValueError('numba backend needs numba installed and the SE(3) paper input layout')
        self.backend = 'numba' if (backend != 'numpy' and fast.HAVE_NUMBA and eligible) else 'numpy'
        V0 = np.asarray(V0, dtype=float)
        self.batch, self.m, self.M = V0.shape
        self.n = group.n
        self.V0 = V0.copy()
        self.k_d_h, self.lam_h, self.k_w_h = discrete_gains(params, dt)
        self.reset()

    def reset(self):
        B, n, m = self.batch, self.n, self.m
        self.W = np.zeros((B, n, m))                   # W_hat(0) = 0
        self.V = self.V0.copy()
        self.g_star = None
        self.xi_star = None
        self.k = 0
        self._last = {}
        if self.backend == 'numba':
            self.g_star = np.tile(np.eye(4), (B, 1, 1))
            self.xi_star = np.zeros((B, n))
            self._first = np.ones(B, dtype=np.bool_)
            self._mon = np.zeros((B, 5))
            self._u = np.zeros((B, n))
            p = self.p
            self._rp = np.array([self.gains.kp, self.k_w_h, self.k_d_h, self.lam_h, p.eps, p.nu, self.dt], float)

    def features(self, g_tilde, xi_tilde, g_d, xi_d, dxi_d):
        """NN input x = [breve(g~), xi~, breve(g_d), xi_d, dxi_d] (eq. xx), (B, M)."""
        grp = self.group
        return np.concatenate([grp.nn_features(g_tilde), xi_tilde, grp.nn_features(g_d), xi_d, dxi_d], axis=-1)

    def r1(self) -> float:
        return self.p.k_w / self.p.nu

    def step(self, t, g, xi, g_d, xi_d, dxi_d):
        if self.backend == 'numba':
            return self._step_numba(g, xi, g_d, xi_d, dxi_d)
        grp, ef, p, h = self.group, self.err_fn, self.p, self.dt
        g_tilde, xi_tilde = tracking_errors(grp, g, xi, g_d, xi_d)
        if self.g_star is None:                        # nominal error starts at the actual error
            self.g_star, self.xi_star = g_tilde.copy(), xi_tilde.copy()
        x = self.features(g_tilde, xi_tilde, g_d, xi_d, dxi_d)
        sigma = np.tanh(np.einsum('bij,bj->bi', self.V, x))                        # eq. sigma (tanh form)
        phi = sigma / np.sqrt(p.eps + np.sum(sigma ** 2, axis=-1))[:, None]         # eq. r-phi
        Xi = xi_tilde - self.xi_star                                                 # Xi = xi~ - xi*
        e_g = ef.dpsi(grp.inv(self.g_star) @ g_tilde)                                # d^L psi at (g*)^-1 g~
        s = Xi + self.lam_h * e_g                                                    # eq. r-s
        norm_s = np.linalg.norm(s, axis=-1)
        self._last = {
            'W_norm': np.linalg.norm(self.W, axis=(-2, -1)),
            'V_norm': np.linalg.norm(self.V, axis=(-2, -1)),
            'psi': ef.psi(g_tilde),
            'xi_dev_norm': np.linalg.norm(Xi, axis=-1),
            's_norm': norm_s,
            'r1': np.full(self.batch, self.r1()),
        }
        self.W = ((self.W - h * self.k_w_h * s[:, :, None] * phi[:, None, :])          # eq. r-wk
                  / (1.0 + h * p.nu * norm_s)[:, None, None])
        u = np.einsum('bij,bj->bi', self.W, phi) - self.k_d_h * s                     # eq. r-u, u_k = W_{k+1} phi_k
        dxi_star = -self.xi_star @ self.gains.A.T - self.gains.kp * ef.dpsi(self.g_star)   # eq. ideal-error-dynamicsm2
        self.g_star = self.g_star @ grp.exp(h * self.xi_star)                        # eq. ideal-error-dynamicsm1
        self.xi_star = self.xi_star + h * dxi_star
        self.k += 1
        return u

    def _step_numba(self, g, xi, g_d, xi_d, dxi_d):
        f64 = np.ascontiguousarray
        robust_step_se3(self.W, self.V, self.g_star, self.xi_star, self._first, f64(g, float), f64(xi, float),
                        f64(g_d, float), f64(xi_d, float), f64(dxi_d, float), self.err_fn.chi, self.err_fn.K,
                        self.gains.A, self._rp, self._u, self._mon)
        self.k += 1
        self._last = None                              # built from self._mon on demand
        return self._u.copy()

    def monitor(self):
        """||W||, ||V||, psi(g~), ||xi~ - xi*||, ||s|| of the last step (before its update) and r1, per agent."""
        if self.backend == 'numba' and self._last is None and self.k:
            mon = self._mon
            return {'W_norm': mon[:, 0].copy(), 'V_norm': mon[:, 1].copy(), 'psi': mon[:, 2].copy(),
                    'xi_dev_norm': mon[:, 3].copy(), 's_norm': mon[:, 4].copy(),
                    'r1': np.full(self.batch, self.r1())}
        return dict(self._last or {})


# --- compiled twin (SE(3), the eq. xx layout) -------------------------------------------------

@fast._njit
def _robust_agent(W, V, gs, xs, first, g, xi, gd, xid, dxid, chi, K, A, rp, u_out, mon_out):
    """RobustNNController.step for one agent, in place (same equations and order as the numpy code).

    rp = [kp, k_w,h, k_d,h, lam_h, eps, nu, h]; mon_out (5,) = ||W||, ||V||, psi(g~), ||Xi||, ||s||.
    """
    kp, k_w, k_d, lam, eps, nu, h = rp[0], rp[1], rp[2], rp[3], rp[4], rp[5], rp[6]
    n, m = W.shape
    M = V.shape[1]
    gt = np.empty((3, 4))
    bg = np.empty((3, 4))
    ex = np.empty((3, 4))
    gnew = np.empty((3, 4))
    xt = np.empty(6)
    x = np.empty(M)
    e_g = np.empty(6)
    d_s = np.empty(6)
    phi = np.empty(m)
    H = np.empty((6, 6))
    fast._tracking_error(g[:3, :], xi, gd[:3, :], xid, gt, xt)     # eqs. conferr, velerr
    if first[0]:                                                    # nominal error starts at the actual error
        gs[:3, :] = gt
        xs[:] = xt
        first[0] = False
    k = 0                                                           # NN input, eq. xx
    for j in range(4):
        for i in range(3):
            x[k] = gt[i, j]
            x[18 + k] = gd[i, j]
            k += 1
    for i in range(6):
        x[12 + i] = xt[i]
        x[30 + i] = xid[i]
        x[36 + i] = dxid[i]
    nV2 = 0.0
    sig2 = 0.0
    for j in range(m):                                              # sigma = tanh(V x), and ||V||
        acc = 0.0
        for kk in range(M):
            v = V[j, kk]
            acc += v * x[kk]
            nV2 += v * v
        phi[j] = math.tanh(acc)
        sig2 += phi[j] * phi[j]
    scale = 1.0 / math.sqrt(eps + sig2)
    for j in range(m):                                              # eq. r-phi
        phi[j] *= scale
    fast._inv_mul_pose(gs[:3, :], gt, bg)
    fast._dpsi(bg, chi, K, e_g)                                     # d^L psi at (g*)^-1 g~
    s = np.empty(6)
    Xi2 = 0.0
    s2 = 0.0
    for i in range(6):                                              # eq. r-s
        Xi = xt[i] - xs[i]
        Xi2 += Xi * Xi
        s[i] = Xi + lam * e_g[i]
        s2 += s[i] * s[i]
    ns = math.sqrt(s2)
    nW2 = 0.0
    for i in range(n):
        for j in range(m):
            nW2 += W[i, j] * W[i, j]
    mon_out[0] = math.sqrt(nW2)
    mon_out[1] = math.sqrt(nV2)
    mon_out[2] = fast._hess(gt, chi, K, H)                          # psi(g~) (the Hessian is not used)
    mon_out[3] = math.sqrt(Xi2)
    mon_out[4] = ns
    den = 1.0 + h * nu * ns
    for i in range(n):                                              # eq. r-wk, then eq. r-u
        acc = 0.0
        for j in range(m):
            w = (W[i, j] - h * k_w * s[i] * phi[j]) / den
            W[i, j] = w
            acc += w * phi[j]
        u_out[i] = acc - k_d * s[i]
    fast._dpsi(gs[:3, :], chi, K, d_s)
    dxs = -(A @ xs) - kp * d_s                                      # eq. ideal-error-dynamicsm2
    fast._exp_se3_into(h * xs[0], h * xs[1], h * xs[2], h * xs[3], h * xs[4], h * xs[5], ex)
    fast._mul_pose(gs[:3, :], ex, gnew)                             # eq. ideal-error-dynamicsm1
    gs[:3, :] = gnew
    for i in range(6):
        xs[i] = xs[i] + h * dxs[i]


@fast._njit
def robust_step_se3(W, V, gs, xs, first, g, xi, gd, xid, dxid, chi, K, A, rp, u_out, mon_out):
    """One RobustNNController.step for every agent b (arrays with a leading agent axis)."""
    for b in range(W.shape[0]):
        _robust_agent(W[b], V[b], gs[b], xs[b], first[b:b + 1], g[b], xi[b], gd[b], xid[b], dxid[b],
                      chi, K, A, rp, u_out[b], mon_out[b])
