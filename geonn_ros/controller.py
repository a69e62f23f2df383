"""Controllers (paper Section IV), written once for any matrix Lie group and batched over agents.

Every controller has ``reset()``, ``step(t, g, xi, g_d, xi_d, dxi_d) -> u`` (arrays with a
leading agent axis) and ``monitor()`` (the stability-monitor quantities of the last step).
Tangent order for SE(3) is [omega; v]; u = [torque; force] in the body frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import fast
from .backend import compiled
from .error_functions import SE3ErrorFunction
from .groups.se3 import SE3Group
from .groups.so3 import rotation_angle


@dataclass(frozen=True)
class NominalGains:
    """The nominal (PD-type) gains: kp >= 1, A symmetric positive-definite (n x n)."""

    kp: float
    A: np.ndarray


UPDATE_ORDERS = ('learn_first', 'act_first')
VARIANTS = ('paper', 'robust', 'adaptive')


@dataclass(frozen=True)
class RobustParams:
    """Gains of ``nn.variant: robust`` (geonn_ros/robust.py, docs/robust_variant.md), one set for every scenario."""

    k_w: float = 20000.0      # learning rate of W_hat on s phi^T [N / (m/s)] per s (eq. r-w)
    k_d: float = 200.0        # damping on s [N s/m] (eq. r-u)
    lam: float = 1.0          # weight of the configuration deviation in s [1/s] (eq. r-s)
    eps: float = 1.0          # normalization of the hidden layer (eq. r-phi)
    nu: float = 1.0           # e-modification rate; ||W_hat|| <= k_w / nu at all times (eq. r-w)
    b_max: float = 3.0        # input gain ||I^-1 E|| the discretization is built for; stable below 2 b_max (eq. r-h)

    def __post_init__(self):
        for name in ('k_w', 'k_d', 'eps', 'nu', 'b_max'):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f'nn.robust.{name} must be a finite number > 0, got {v}')
        if not (np.isfinite(self.lam) and self.lam >= 0):
            raise ValueError(f'nn.robust.lam must be a finite number >= 0, got {self.lam}')


@dataclass(frozen=True)
class AdaptiveParams:
    """Gains of ``nn.variant: adaptive`` (geonn_ros/adaptive.py, docs/robust_variant.md part II): no input-gain
    bound from the user. The gains are in acceleration units; the input gain b = |I^-1 E| is estimated online."""

    k_w: float = 20000.0      # learning rate of W_hat (acceleration units) on s phi^T [1/s^2] (eq. r2-w)
    k_d: float = 200.0        # damping on s [1/s] (eq. r2-u)
    lam: float = 1.0          # weight of the configuration deviation in s [1/s] (eq. r2-s)
    eps: float = 1.0          # normalization of the hidden layer (eq. r-phi)
    nu: float = 1.0           # e-modification rate; ||W_hat|| <= k_w / nu at all times (eq. r2-wk)
    c_d: float = 3.0          # sampled-loop margin of the damping (dimensionless, eq. r2-h)
    c_w: float = 20.0         # sampled-loop margin of the learning loop (dimensionless, eq. r2-h)
    dither: float = 0.05      # Nyquist-rate probe in acceleration units [m/s^2, rad/s^2] (eq. r2-u)
    tau_b: float = 0.1        # time constant of the input-gain estimator [s] (eq. r2-lockin)
    b_init: float = 1.0       # input gain assumed before the first estimate (3 steps) (eq. r2-b)
    u_limit: float = 0.0      # |u_i| <= u_limit on every axis; 0: plant.u_limit per axis (0: none) (eq. r2-aw)
    s_dead: float = 0.0       # dead zone on |s| for learning (0: none; set it to the noise level) (eq. r2-wk)
    guard_n: float = 3.0      # guard: growing sign flips of s_i in a row that fire it (eq. r2-g)

    def __post_init__(self):
        for name in ('k_w', 'k_d', 'eps', 'nu', 'c_d', 'c_w', 'tau_b', 'b_init', 'guard_n'):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f'nn.adaptive.{name} must be a finite number > 0, got {v}')
        for name in ('lam', 'dither', 'u_limit', 's_dead'):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f'nn.adaptive.{name} must be a finite number >= 0, got {v}')


@dataclass(frozen=True)
class NNParams:
    """NN sizes and learning rates (paper Section V-B values as defaults)."""

    hidden: int = 50
    varsigma: float = 0.1
    rho1: float = 800.0
    rho2: float = 2.0
    gamma1: float = 2.0
    gamma2: float = 0.7
    alpha1: float = 0.5
    alpha2: float = 0.5
    varpi: float = 0.0        # assumed bound on the ideal ||W|| for the r1 monitor
    # Discretization of the continuous-time laws at the control period (both forward Euler):
    # 'act_first'  : u_k = W_k sigma_k, then W_{k+1} = W_k + dt W'(t_k)   (the usual explicit ordering)
    # 'learn_first': W_{k+1} = W_k + dt W'(t_k), then u_k = W_{k+1} sigma_k (symplectic-Euler
    #                ordering of the W / xi~ loop: no energy injected by the sampling; stable to 3 ms)
    update_order: str = 'learn_first'
    variant: str = 'paper'    # 'paper': eqs. w3, v3, gradwg1 as printed; 'robust' / 'adaptive': their Params' law
    robust: RobustParams = RobustParams()
    adaptive: AdaptiveParams = AdaptiveParams()

    def __post_init__(self):
        if self.update_order not in UPDATE_ORDERS:
            raise ValueError(f'nn.update_order must be one of {", ".join(UPDATE_ORDERS)}, got {self.update_order!r}')
        if self.variant not in VARIANTS:
            raise ValueError(f'nn.variant must be one of {", ".join(VARIANTS)}, got {self.variant!r}')

    def r1(self) -> float:
        """Theorem 1 ultimate bound on ||W_tilde||."""
        m = self.hidden
        beta = max(self.rho1 * self.alpha1 * np.sqrt(m) / (self.varsigma * self.gamma1),
                   self.rho1 * self.alpha1 / self.gamma1, self.rho1 * self.alpha2 / self.gamma1)
        return float(beta + self.varpi)


def nn_input_size(group) -> int:
    """M = len(x) for x = [breve(g~), xi~, breve(g_d), xi_d, dxi_d] (eq. xx): 42 on SE(3)."""
    return 2 * group.nn_feature_count() + 3 * group.n


def _se3_paper_law(group, err_fn) -> bool:
    """The compiled kernels cover SE(3) with the eq. phi_mlt error function."""
    return isinstance(group, SE3Group) and isinstance(err_fn, SE3ErrorFunction)


_LAWS: dict = {}          # (id(gains), id(err_fn)) -> (gains, err_fn, record): built once, not per step


def nominal_law(gains: NominalGains, err_fn) -> fast.NominalLaw:
    """The record of the nominal gains (kp, A, A^-1) and psi's chi, K that the compiled kernels take."""
    key = (id(gains), id(err_fn))
    hit = _LAWS.get(key)
    if hit is None or hit[0] is not gains or hit[1] is not err_fn:
        if len(_LAWS) > 64:
            _LAWS.clear()
        law = fast.NominalLaw(float(gains.kp), gains.A, np.linalg.inv(gains.A), err_fn.chi, err_fn.K)
        hit = _LAWS[key] = (gains, err_fn, law)
    return hit[2]


def tracking_errors(group, g, xi, g_d, xi_d):
    """g_tilde = g_d^-1 g (eq. conferr), xi_tilde = xi - Ad_{g_tilde^-1} xi_d (eq. velerr)."""
    g_tilde = group.inv(g_d) @ g
    xi_tilde = xi - np.einsum('...ij,...j->...i', group.Ad(group.inv(g_tilde)), xi_d)
    return g_tilde, xi_tilde


def error_rows(group, g_tilde, xi_tilde):
    """(B, fast.ERR_SIZE) tracking-error rows of (g~, xi~) on SE(3): |p~| [m], angle(R~) [rad],
    |v~| [m/s], then xi~ (the numpy twin of fast._error_row). Every controller leaves its last
    step's rows in ``errors`` and the metrics and the agent's monitor read them there, so the
    errors of a step are computed once; None on another group (the metrics are SE(3)'s)."""
    if not isinstance(group, SE3Group):
        return None
    out = np.empty((g_tilde.shape[0], fast.ERR_SIZE))
    out[:, fast.ERR_POS] = np.linalg.norm(g_tilde[..., :3, 3], axis=-1)
    out[:, fast.ERR_ROT] = rotation_angle(g_tilde[..., :3, :3])
    out[:, fast.ERR_VEL] = np.linalg.norm(xi_tilde[..., 3:], axis=-1)
    out[:, fast.ERR_XI:] = xi_tilde
    return out


def nn_input(group, g_tilde, xi_tilde, g_d, xi_d, dxi_d):
    """NN input x = [breve(g~), xi~, breve(g_d), xi_d, dxi_d] (eq. xx), (B, M); every NN law's
    (the numba kernels: fast._nn_input, the same blocks at the offsets fast._X_*)."""
    return np.concatenate([group.nn_features(g_tilde), xi_tilde, group.nn_features(g_d), xi_d, dxi_d], axis=-1)


def hidden(V, x):
    """sigma = tanh(V x) (eq. sigma, tanh form), (B, m); numba: fast._hidden."""
    return np.tanh(np.einsum('bij,bj->bi', V, x))


def normalize_features(sigma, eps: float):
    """phi = sigma / sqrt(eps + |sigma|^2) (eq. r-phi, robust and adaptive laws); numba: fast._normalize_features."""
    return sigma / np.sqrt(eps + np.sum(sigma ** 2, axis=-1))[:, None]


def nominal_step(group, err_fn, gains: NominalGains, g_star, xi_star, h: float):
    """(g*, xi*) after one step h of the nominal error dynamics: xi*' = -A xi* - kp d^L psi(g*)
    (eq. ideal-error-dynamicsm2, explicit Euler), g* <- g* exp(h xi*) (eq. ideal-error-dynamicsm1).
    Every NN law's (numba: fast._nominal_step)."""
    dxi_star = -xi_star @ gains.A.T - gains.kp * err_fn.dpsi(g_star)
    return g_star @ group.exp(h * xi_star), xi_star + h * dxi_star


def error_feedforward(group, g_tilde, xi_tilde, xi_d, dxi_d):
    """The kinematic part of tau: ad_{xi~} Ad_{g~^-1} xi_d - Ad_{g~^-1} dxi_d."""
    Ad_inv = group.Ad(group.inv(g_tilde))
    xd = np.einsum('...ij,...j->...i', Ad_inv, xi_d)
    dxd = np.einsum('...ij,...j->...i', Ad_inv, dxi_d)
    return np.einsum('...ij,...j->...i', group.ad(xi_tilde), xd) - dxd


def model_based_control(model, group, err_fn, gains: NominalGains, t, g, xi, g_d, xi_d, dxi_d,
                        backend='auto', with_accel=False):
    """eq. ustar1 with a known model: u = B^-1 (-tau - A xi~ - kp (d^L psi)^T), B = I^-1 E.

    tau = model drift (I^-1 ad^T I xi + mu + d) + ad_{xi~} Ad_{g~^-1} xi_d - Ad_{g~^-1} dxi_d.
    Serves the virtual leader (its own known model) and the ``oracle`` baseline (true model).
    ``with_accel`` also returns xi'(t) under that u.
    """
    if compiled(backend) and _se3_paper_law(group, err_fn):
        f64 = np.ascontiguousarray
        fast.announce_compile()
        u, acc = np.empty((model.batch, 6)), np.empty((model.batch, 6))
        fast.model_control_se3(float(t), f64(g, float), f64(xi, float), f64(g_d, float), f64(xi_d, float),
                               f64(dxi_d, float), model.params(), nominal_law(gains, err_fn), u, acc)
        return (u, acc) if with_accel else u
    g_tilde, xi_tilde = tracking_errors(group, g, xi, g_d, xi_d)
    tau = model.drift(t, g, xi) + error_feedforward(group, g_tilde, xi_tilde, xi_d, dxi_d)
    v = -tau - xi_tilde @ gains.A.T - gains.kp * err_fn.dpsi(g_tilde)
    u = v / model.input_gain(t)
    return (u, model.accel(t, g, xi, u)) if with_accel else u


def lemma3_rhs(group, err_fn, gains: NominalGains, g_tilde, xi_tilde, S_g, S_xi, sigma, B_diag):
    """Time derivatives of the exact sensitivities (Lemma 3, eqs. gradwg and gradwxi).

    S_g = grad^L_W g~, S_xi = grad_W xi~, both (..., n, n m) in breve column order; the forcing
    [sigma_1 B ... sigma_m B] uses the true input matrix B = I^-1 E (diagonal ``B_diag``).
    A reference for tests and analysis; the controller integrates the static form gradwg1.
    """
    H = err_fn.hess(g_tilde)
    dS_g = -group.ad(xi_tilde) @ S_g + S_xi                                      # eq. gradwg
    forcing = np.einsum('...j,...r,rc->...rjc', sigma, B_diag, np.eye(group.n)).reshape(S_xi.shape)
    dS_xi = -gains.A @ S_xi - gains.kp * (H @ S_g) + forcing                       # eq. gradwxi
    return dS_g, dS_xi


class PDController:
    """Baseline ``pd``: u = -A xi~ - kp (d^L psi(g~))^T; no model, no fault knowledge."""

    name = 'pd'

    def __init__(self, group, err_fn, gains: NominalGains, batch: int):
        self.group, self.err_fn, self.gains, self.batch = group, err_fn, gains, batch
        self._last = {}
        # no error rows: the baseline's numpy errors would differ in the last bits from the compiled
        # metrics they would replace (the metrics compute their own; a baseline, not the product's law)
        self.errors = None

    def reset(self):
        self._last = {}

    def step(self, t, g, xi, g_d, xi_d, dxi_d):
        g_tilde, xi_tilde = tracking_errors(self.group, g, xi, g_d, xi_d)
        u = -xi_tilde @ self.gains.A.T - self.gains.kp * self.err_fn.dpsi(g_tilde)
        self._last = {'psi': self.err_fn.psi(g_tilde), 'xi_tilde_norm': np.linalg.norm(xi_tilde, axis=-1)}
        return u

    def monitor(self):
        return dict(self._last)


class OracleController:
    """Baseline ``oracle``: eq. ustar1 with the true tau, I, mu, d and E."""

    name = 'oracle'

    def __init__(self, group, err_fn, gains: NominalGains, model):
        self.group, self.err_fn, self.gains, self.model = group, err_fn, gains, model
        self.batch = model.batch
        self.errors = None                             # no error rows (as pd): the metrics compute them

    def reset(self):
        pass

    def step(self, t, g, xi, g_d, xi_d, dxi_d):
        return model_based_control(self.model, self.group, self.err_fn, self.gains, t, g, xi, g_d, xi_d, dxi_d)

    def monitor(self):
        return {}


def init_nn(ctrl, group, err_fn, gains, params, dt: float, V0, backend: str) -> None:
    """What both NN variants set up alike: the law's objects, the backend (compiled kernels for the
    SE(3) paper input layout), the sizes batch, m (hidden), M (input, eq. xx), n, and V0."""
    ctrl.group, ctrl.err_fn, ctrl.gains, ctrl.p, ctrl.dt = group, err_fn, gains, params, dt
    eligible = _se3_paper_law(group, err_fn) and np.shape(V0)[-1] == fast.NN_INPUT_SIZE_SE3
    use_kernels = compiled(backend)                # checks the name (BackendError is a ValueError)
    if backend == 'numba' and not eligible:
        raise ValueError('numba backend needs the SE(3) paper input layout')
    ctrl.backend = 'numba' if (use_kernels and eligible) else 'numpy'
    V0 = np.asarray(V0, dtype=float)
    ctrl.batch, ctrl.m, ctrl.M = V0.shape
    ctrl.n = group.n
    if ctrl.M != nn_input_size(group):
        raise ValueError(f'V0 has {ctrl.M} inputs, the NN input on this group has {nn_input_size(group)} (eq. xx)')
    ctrl.V0 = V0.copy()


def nn_monitor(ctrl) -> dict:
    """The monitor of an NN controller: from the compiled kernels' rows (``ctrl._mon``, columns
    ``ctrl.MONITOR_COLUMNS``) or the numpy step's dict (``ctrl._last``), plus the bound r1."""
    if ctrl.backend == 'numba' and ctrl._last is None and ctrl.k:
        out = {name: ctrl._mon[:, j].copy() for j, name in enumerate(ctrl.MONITOR_COLUMNS)}
        out['r1'] = np.full(ctrl.batch, ctrl.r1())
        return out
    return dict(ctrl._last or {})


class NNController:
    """The geometric NN controller u = W sigma(V x) with learning laws w3, v3, gradwg1.

    State per agent (leading axis b): W (n, m), V (m, M), grad_W g~ (n, n m) with block j
    (columns n j .. n j + n - 1) = d g~ / d W[:, j] (breve order), nominal error (g*, xi*).
    Forward-Euler updates at the control period ``dt`` (the paper's laws are continuous-time;
    with its gains it diverges from dt = 4 ms, docs/DESIGN.md section 3.5).
    """

    name = 'nn'

    def __init__(self, group, err_fn, gains: NominalGains, params: NNParams, dt: float, V0, backend='auto'):
        init_nn(self, group, err_fn, gains, params, dt, V0, backend)
        self.A_inv = np.linalg.inv(gains.A)
        self.reset()

    def reset(self):
        B, n, m = self.batch, self.n, self.m
        self.W = np.zeros((B, n, m))                   # W_hat(0) = 0 (docs/DESIGN.md section 3.4)
        self.V = self.V0.copy()
        self.grad_W_g = np.zeros((B, n, n * m))        # grad^L_W g~ (0) = 0
        self.g_star = None
        self.xi_star = None
        self.k = 0
        self._last = {}
        self.errors = None                             # the last step's error_rows (numba: fast._error_row)
        if self.backend == 'numba':
            self._err = np.zeros((B, fast.ERR_SIZE))
            self.g_star = np.tile(np.eye(4), (B, 1, 1))
            self.xi_star = np.zeros((B, n))
            p = self.p
            self._state = fast.NNState(self.W, self.V, self.grad_W_g, self.g_star, self.xi_star, np.ones(B, np.bool_))
            self._law = nominal_law(self.gains, self.err_fn)
            self._rates = fast.NNRates(p.varsigma, p.rho1, p.rho2, p.gamma1, p.gamma2, p.alpha1, p.alpha2,
                                       float(self.dt), p.update_order == 'learn_first')
            self._mon = np.zeros((B, 4))
            self._u = np.zeros((B, n))

    def step(self, t, g, xi, g_d, xi_d, dxi_d):
        if self.backend == 'numba':
            return self._step_numba(g, xi, g_d, xi_d, dxi_d)
        grp, ef, p, kp, dt = self.group, self.err_fn, self.p, self.gains.kp, self.dt
        n, m = self.n, self.m
        g_tilde, xi_tilde = tracking_errors(grp, g, xi, g_d, xi_d)
        self.errors = error_rows(grp, g_tilde, xi_tilde)
        if self.g_star is None:                        # nominal error starts at the actual error
            self.g_star, self.xi_star = g_tilde.copy(), xi_tilde.copy()
        x = nn_input(grp, g_tilde, xi_tilde, g_d, xi_d, dxi_d)     # eq. xx
        sigma = hidden(self.V, x)                                    # eq. sigma (tanh form)
        u = np.einsum('bij,bj->bi', self.W, sigma)                   # eq. opt-con2

        Xi = xi_tilde - self.xi_star                                 # Xi = xi~ - xi*
        bg = grp.inv(self.g_star) @ g_tilde                          # (g*)^-1 g~
        d_bg = ef.dpsi(bg)                                           # d^L psi at (g*)^-1 g~
        H = ef.hess(g_tilde)                                         # H^L psi at g~
        G = self.grad_W_g
        HG = H @ G
        norm_G = np.linalg.norm(G, axis=(-2, -1))
        norm_H = np.linalg.norm(H, axis=(-2, -1))
        norm_Xi = np.linalg.norm(Xi, axis=-1)

        def unbreve(vec):                                            # R^{nm} -> R^{n x m}, column-major
            return np.swapaxes(vec.reshape(vec.shape[0], m, n), -1, -2)

        damping = p.gamma1 * (np.linalg.norm(d_bg, axis=-1) * norm_G + norm_Xi * (1 + kp * norm_H * norm_G))
        dW = (-(p.rho1 * p.alpha1 / p.varsigma) * Xi[:, :, None] * sigma[:, None, :]   # eq. w3
              + kp * p.rho1 * p.alpha1 * unbreve(np.einsum('bij,bi->bj', HG, Xi))
              - p.rho1 * p.alpha2 * unbreve(np.einsum('bij,bi->bj', G, d_bg))
              - damping[:, None, None] * self.W)
        Pi_WtWs = (1.0 - sigma ** 2) * np.einsum('bji,bj->bi', self.W, u)          # Pi W^T W sigma
        dV = (-p.rho2 * Pi_WtWs[:, :, None] * x[:, None, :]                         # eq. v3
              - p.gamma2 * np.linalg.norm(xi_tilde, axis=-1)[:, None, None] * self.V)
        forcing = np.einsum('bj,rc->brjc', sigma / p.varsigma, self.A_inv).reshape(G.shape)
        dG = -grp.ad(xi_tilde) @ G - self.A_inv @ (kp * HG) + forcing                 # eq. gradwg1

        self._last = {
            'W_norm': np.linalg.norm(self.W, axis=(-2, -1)),
            'V_norm': np.linalg.norm(self.V, axis=(-2, -1)),
            'psi': ef.psi(g_tilde),
            'xi_dev_norm': norm_Xi,
            'r1': np.full(self.batch, p.r1()),
        }
        self.W = self.W + dt * dW
        if p.update_order == 'learn_first':                                        # u_k = W_{k+1} sigma_k
            u = np.einsum('bij,bj->bi', self.W, sigma)
        self.V = self.V + dt * dV
        self.grad_W_g = G + dt * dG
        self.g_star, self.xi_star = nominal_step(grp, ef, self.gains, self.g_star, self.xi_star, dt)
        self.k += 1
        return u

    def _step_numba(self, g, xi, g_d, xi_d, dxi_d):
        f64 = np.ascontiguousarray
        fast.announce_compile()
        fast.nn_step_se3(self._state, f64(g, float), f64(xi, float), f64(g_d, float), f64(xi_d, float),
                         f64(dxi_d, float), self._law, self._rates, self._u, self._mon, self._err)
        self.k += 1
        self._last = None                              # built from self._mon on demand
        self.errors = self._err
        return self._u.copy()

    #: the columns of the compiled kernels' monitor rows, in order
    MONITOR_COLUMNS = ('W_norm', 'V_norm', 'psi', 'xi_dev_norm')

    def r1(self) -> float:
        return self.p.r1()

    def monitor(self):
        """||W||, ||V||, psi(g~), ||xi~ - xi*|| of the last step (before its update) and r1, per agent."""
        return nn_monitor(self)
