"""The robust variant of the NN controller (``nn.variant: robust``), docs/robust_variant.md.

Same structure as the paper's controller (u = W_hat sigma(V_hat x) on the eq. xx input, learning
on the SE(3) errors relative to the nominal error dynamics, no plant model), with a Lyapunov
(certainty-equivalence) learning law instead of the static-approximation gradient w3/gradwg1:

    phi = sigma / sqrt(eps + |sigma|^2)                          # eq. r-phi  (|phi| < 1)
    s   = (xi~ - xi*) + lam (d^L psi((g*)^-1 g~))^T             # eq. r-s    (filtered deviation)
    u   = W_hat phi - k_d s                                      # eq. r-u
    W_hat' = -k_w s phi^T - nu |s| W_hat                         # eq. r-w    (e-modification)

V_hat stays at V_hat(0) (random features). Discretized at the control period h with the gains
of eq. r-h (implicit Euler of the damping and of the W / s loop, stable for input gains below 2 b_max)
and eq. r-wk (W first, then u; leakage implicit), so that the closed loop is stable for any
h and tends to the continuous law as h -> 0. Tangent order [omega; v]; u = [torque; force].
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import fast
from .backend import PARALLEL_MIN_AGENTS, njit, njit_parallel, prange
from .backend import announce_compile as _announce
from .controller import (
    NominalGains,
    RobustParams,
    error_rows,
    hidden,
    init_nn,
    nn_input,
    nn_monitor,
    nominal_law,
    nominal_step,
    normalize_features,
    tracking_errors,
)
from .fast import NominalLaw  # by name: a prange body is typed in this module's globals
from .groups.se3 import inv_mul_pose_into


def discrete_gains(p: RobustParams, h: float):
    """(k_d, lam, k_w) applied at control period h [s] (eq. r-h); -> (k_d, lam, k_w) as h -> 0.

    k_d,h = k_d / (1 + h k_d b_max) is the implicit-Euler gain of s' = -b_max k_d s, so that
    b k_d,h h < b / b_max: the sampled damping loop is monotone for b <= b_max and stable for
    b < 2 b_max at every h. lam scales with it (the PID zero lam K moves with the damping), and
    k_w,h = k_w / (1 + h^2 k_w b_max) keeps b k_w,h h^2 < b / b_max (the W / s loop below Nyquist).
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
        init_nn(self, group, err_fn, gains, params, dt, V0, backend)
        self.reset()

    def reset(self):
        B, n, m = self.batch, self.n, self.m
        self.W = np.zeros((B, n, m))                   # W_hat(0) = 0
        self.V = self.V0.copy()
        self.g_star = None
        self.xi_star = None
        self.k = 0
        self._last = {}
        self.errors = None                             # the last step's error_rows (numba: fast._error_row)
        if self.backend == 'numba':
            self._err = np.zeros((B, fast.ERR_SIZE))
            self.g_star = np.tile(np.eye(4), (B, 1, 1))
            self.xi_star = np.zeros((B, n))
            self._state = RobustState(self.W, self.V, self.g_star, self.xi_star, np.ones(B, np.bool_),
                                      fast.fro_rows(self.V))
            self._law = nominal_law(self.gains, self.err_fn)
            self._mon = np.zeros((B, 5))
            self._u = np.zeros((B, n))
        self.set_params(self.p)

    def set_params(self, params: RobustParams) -> None:
        """Run with ``params`` from the next step on (the state carried on): k_d, lam, k_w discretized at
        the control period (eq. r-h) and, on numba, the kernel's rates record rebuilt from them."""
        self.p = params
        self.k_d_h, self.lam_h, self.k_w_h = discrete_gains(params, self.dt)
        if self.backend == 'numba':
            self._rates = RobustRates(self.k_w_h, self.k_d_h, self.lam_h, params.eps, params.nu, float(self.dt))

    def r1(self) -> float:
        return self.p.k_w / self.p.nu

    def step(self, t, g, xi, g_d, xi_d, dxi_d):
        if self.backend == 'numba':
            return self._step_numba(g, xi, g_d, xi_d, dxi_d)
        grp, ef, p, h = self.group, self.err_fn, self.p, self.dt
        g_tilde, xi_tilde = tracking_errors(grp, g, xi, g_d, xi_d)
        self.errors = error_rows(grp, g_tilde, xi_tilde)
        if self.g_star is None:                        # nominal error starts at the actual error
            self.g_star, self.xi_star = g_tilde.copy(), xi_tilde.copy()
        x = nn_input(grp, g_tilde, xi_tilde, g_d, xi_d, dxi_d)     # eq. xx
        sigma = hidden(self.V, x)                                                     # eq. sigma (tanh form)
        phi = normalize_features(sigma, p.eps)                                        # eq. r-phi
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
        self.g_star, self.xi_star = nominal_step(grp, ef, self.gains, self.g_star, self.xi_star, h)
        self.k += 1
        return u

    def _step_numba(self, g, xi, g_d, xi_d, dxi_d):
        f64 = np.ascontiguousarray
        _announce(robust_step_serial)
        robust_step_se3(self._state, f64(g, float), f64(xi, float), f64(g_d, float), f64(xi_d, float),
                        f64(dxi_d, float), self._law, self._rates, self._u, self._mon, self._err)
        self.k += 1
        self._last = None                              # built from self._mon on demand
        self.errors = self._err
        return self._u.copy()

    #: the columns of the compiled kernel's monitor rows, in order
    MONITOR_COLUMNS = ('W_norm', 'V_norm', 'psi', 'xi_dev_norm', 's_norm')

    def monitor(self):
        """||W||, ||V||, psi(g~), ||xi~ - xi*||, ||s|| of the last step (before its update) and r1, per agent."""
        return nn_monitor(self)


# --- compiled twin (SE(3), the eq. xx layout; same names and order as the numpy code) ----------

class RobustRates(NamedTuple):
    """The gains of eq. r-h as applied at the control period dt, and eps, nu."""

    k_w_h: float
    k_d_h: float
    lam_h: float
    eps: float
    nu: float
    dt: float


class RobustState(NamedTuple):
    """RobustNNController's state, leading axis B: W (n, m), V (m, M), g_star (4, 4), xi_star (n,), first,
    and V_norm = ||V|| (V stays fixed: its monitor norm is computed once, fast.fro_rows)."""

    W: np.ndarray
    V: np.ndarray
    g_star: np.ndarray
    xi_star: np.ndarray
    first: np.ndarray
    V_norm: np.ndarray


@njit
def _robust_agent(S, b, g, xi, g_d, xi_d, dxi_d, law, rates, u_out, mon_out, err_out):
    """RobustNNController.step for agent b of the state S, in place.

    Out: u_out (6,), mon_out (5,) = ||W||, ||V||, psi(g~), ||Xi||, ||s|| before the update,
    err_out (fast.ERR_SIZE,) the tracking-error row.
    """
    W, V, g_star, xi_star = S.W[b], S.V[b], S.g_star[b], S.xi_star[b]
    kp, A, chi, K = law.kp, law.A, law.chi, law.K
    k_w_h, k_d_h, lam_h, eps, nu, dt = rates.k_w_h, rates.k_d_h, rates.lam_h, rates.eps, rates.nu, rates.dt
    n, m = W.shape
    M = V.shape[1]
    g_tilde = np.empty((3, 4))
    bg = np.empty((3, 4))
    xi_tilde = np.empty(6)
    x = np.empty(M)
    e_g = np.empty(6)
    phi = np.empty(m)
    s = np.empty(6)
    fast._tracking_error(g[:3, :], xi, g_d[:3, :], xi_d, g_tilde, xi_tilde)   # eqs. conferr, velerr
    fast._error_row(g_tilde, xi_tilde, err_out)                    # the tracking-error row (metrics, monitor)
    fast._nominal_start(S.first, b, g_star, xi_star, g_tilde, xi_tilde)
    fast._nn_input(g_tilde, xi_tilde, g_d, xi_d, dxi_d, x)         # eq. xx
    fast._tanh_layer(V, x, phi)                                     # sigma = tanh(V x)
    fast._normalize_features(phi, eps)                              # eq. r-phi
    inv_mul_pose_into(g_star[:3, :], g_tilde, bg)
    fast._dpsi(bg, chi, K, e_g)                                     # d^L psi at (g*)^-1 g~
    Xi2 = 0.0
    s2 = 0.0
    for i in range(6):                                              # eq. r-s
        Xi = xi_tilde[i] - xi_star[i]
        Xi2 += Xi * Xi
        s[i] = Xi + lam_h * e_g[i]
        s2 += s[i] * s[i]
    norm_s = math.sqrt(s2)
    mon_out[0] = fast._fro(W)
    mon_out[1] = S.V_norm[b]
    mon_out[2] = fast._psi(g_tilde, chi, K)                         # psi(g~)
    mon_out[3] = math.sqrt(Xi2)
    mon_out[4] = norm_s
    den = 1.0 + dt * nu * norm_s
    for i in range(n):                                              # eq. r-wk, then eq. r-u
        acc = 0.0
        for j in range(m):
            w = (W[i, j] - dt * k_w_h * s[i] * phi[j]) / den
            W[i, j] = w
            acc += w * phi[j]
        u_out[i] = acc - k_d_h * s[i]
    fast._nominal_step(g_star, xi_star, A, kp, chi, K, dt)          # eqs. ideal-error-dynamicsm1/m2


@njit
def robust_step_serial(g, xi, g_d, xi_d, dxi_d, u_out, mon_out, err_out, *rec):
    """One RobustNNController.step for every agent b; rec = (*RobustState, *NominalLaw, *RobustRates)."""
    S, law, rates = RobustState(*rec[0:6]), NominalLaw(*rec[6:11]), RobustRates(*rec[11:17])
    for b in range(S.W.shape[0]):
        _robust_agent(S, b, g[b], xi[b], g_d[b], xi_d[b], dxi_d[b], law, rates, u_out[b], mon_out[b],
                      err_out[b])


@njit_parallel
def robust_step_parallel(g, xi, g_d, xi_d, dxi_d, u_out, mon_out, err_out, *rec):
    """robust_step_serial with the agents spread over threads (same per-agent code, same numbers)."""
    S, law, rates = RobustState(*rec[0:6]), NominalLaw(*rec[6:11]), RobustRates(*rec[11:17])
    for j in prange(S.W.shape[0]):
        b = np.int64(j)                  # prange counts in uint64: as int64 the serial per-agent code is reused
        _robust_agent(S, b, g[b], xi[b], g_d[b], xi_d[b], dxi_d[b], law, rates, u_out[b], mon_out[b],
                      err_out[b])


def robust_step_se3(S, g, xi, g_d, xi_d, dxi_d, law, rates, u_out, mon_out, err_out, parallel=None):
    """The robust step for every agent; large teams take the threaded driver (``parallel`` forces it)."""
    parallel = S.W.shape[0] >= PARALLEL_MIN_AGENTS if parallel is None else parallel
    (robust_step_parallel if parallel else robust_step_serial)(g, xi, g_d, xi_d, dxi_d, u_out, mon_out, err_out,
                                                               *S, *law, *rates)


assert (len(RobustState._fields), len(NominalLaw._fields), len(RobustRates._fields)) == (6, 5, 6)
