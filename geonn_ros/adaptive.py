"""The adaptive variant of the NN controller (``nn.variant: adaptive``), docs/robust_variant.md part II.

The robust law (geonn_ros/robust.py) written in acceleration units, with the input gain b = |I^-1 E|
of each axis estimated online from the measured response instead of bounded by the user:

    phi = sigma / sqrt(eps + |sigma|^2)                                   # eq. r-phi
    s_i = (xi~ - xi*)_i + lam_i (d^L psi((g*)^-1 g~))^T_i                # eq. r2-s
    1 / lam_i = (1 - T_i) / lam_h + T_i / lam_t,  lam_t = min(lam, LAM_TRUST lam_h): the trust T_i rises by
        h / (TRUST tau_b) per step while kappa_i = 1, nothing is frozen and the warm-up is over; a firing on
        axis i sets it to 0                                                                         # eq. r2-lt
    z_k = D^3 xi_k,  du_k = D^2 u_{k-1}   (D: backward difference, u as applied, per axis)          # eq. r2-z
    |z_k| > OUTLIER zbar_k or |du_k| > OUTLIER dubar_k: that sample and the next D_MAX are skipped;
        zbar <- (1-beta) zbar + beta min(|z|, OUTLIER zbar)  (the same for dubar)                  # eq. r2-out
    q_k = (p_k z_k + p_{k-1} z_{k-1}) / 2 (same for du), p_k = (-1)^k: the demodulated pair average
    Z <- (1 - beta) Z + beta q^z_k,  U <- (1 - beta) U + beta q^u_k,  V <- (1 - beta_v) V + beta_v (q - mean)^2
                                                                          # eq. r2-lockin
    significant: Z^2 >= LRV SIGNIF^2 beta/(2-beta) V_Z  and the same for U                          # eq. r2-sig
    a fall is also significant when z follows du sample by sample: with a = Z / U and C the covariance of q^z, q^u,
        V_r = V_Z - 2 a C + a^2 V_U <= COH^2 V_Z  and  Z^2 >= LRV SIGNIF^2 beta/(2-beta) V_r        # eq. r2-coh
    b^ = clip(|Z| / (h |U|), B_LO, B_HI)    when significant and |U| >= dither kappa / (2 b^)        # eq. r2-b
         (during warm-up, max(3 tau_b, WARM_STEPS) from the end of the cautious start: a fall of b^ needs only
         SIGNIF_WARM; b^ falls by at most min(FALL h / tau_b, FALL_STEP) per step: the safe side is high)  # eq. r2-fall
         an estimate below FAR b^, significant at SIGNIF, falls by up to FALL_FAR per step instead     # eq. r2-far
    a rise of b^ while kappa < 1: kappa <- min(1, kappa b^_new / b^_old) (rho never rises with b^)  # eq. r2-abs
    W_{k+1} = (W_k - h k_w,h dz(|s|) [not wound up] s phi^T) / (1 + h nu |s|)              # eq. r2-wk
    nu_k = W_{k+1} phi - k_d,h s + dither p_k,   u_k = clip(kappa nu_k / b^, +-u_limit_i)  # eq. r2-u, r2-aw
    k_d,h = k_d / (1 + c_d h k_d), lam_h = lam / (1 + c_d h k_d), k_w,h = k_w / (1 + c_w h^2 k_w)   # eq. r2-h

and a guard (eqs. r2-g, r2-gw, r2-g0): growing sign flips of s_i at the sampling rate (|s_i,k| = r |s_i,k-1|,
r > 1.1, opposite signs, |s_i,k| above FLOOR x its RMS over TAU_V tau_b outside such flips, guard_n steps in
a row) divide kappa_i by 1 + r (the loop gain such a flip shows); an oscillation of any period up to GW steps
(a delay's), seen in windows of GW steps as RMS(D s_i) that is oscillatory (> OSC RMS(s_i - mean)), above
FLOOR x the quietest window's and growing by GROW_W for GUARD_WIN windows or staying above for GUARD_SUST,
halves it; a firing freezes learning for tau_b and is counted. kappa_i starts at KAPPA_START and rises by
KAPPA_RISE per step until the guard first fires or it reaches 1 (the cautious start: nothing is learnt of b
meanwhile); after that it recovers to 1 over 10 tau_b. The gains depend on h only through dimensionless margins, the
loop gain on the vehicle only through rho = kappa b / b^ (-> 1): the sampled loop is scale-invariant.
Tangent order [omega; v]; u = [torque; force].
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import fast
from .backend import PARALLEL_MIN_AGENTS, njit, njit_parallel, prange
from .backend import announce_compile as _announce
from .controller import (
    AdaptiveParams,
    NominalGains,
    error_rows,
    hidden,
    init_nn,
    nn_input,
    nominal_law,
    nominal_step,
    normalize_features,
    tracking_errors,
)
from .fast import NominalLaw  # by name: a prange body is typed in this module's globals
from .groups.se3 import inv_mul_pose_into

B_LO, B_HI = 1e-6, 1e6          # projection of the input-gain estimate (no vehicle knowledge: 12 decades)
GROWTH = 1.1                    # guard: a flip counts when |s_i| grew by this factor over one step
KAPPA_START = 0.02              # guard: the gain multiplier at start (a vehicle 50x lighter than b_init holds) ...
KAPPA_RISE = 0.3                # ... rising by this fraction per step until the guard first fires or it reaches 1
KAPPA_MIN = 1e-3                # guard: floor of the gain multiplier
W_NEAR = 0.9                    # guard: ||W_hat|| above this fraction of k_w / nu is reported
D_MAX = 2                       # estimator: after an outlier the next D_MAX samples are skipped too (delay)
OUTLIER = 4.0                   # estimator: a sample with |z| above this multiple of its running mean is skipped
SIGNIF = 4.0                    # estimator: b^ moves only when |Z|, |U| exceed this many standard errors
SIGNIF_WARM = 1.5               # estimator: ... during warm-up (3 tau_b) for a fall of b^
LRV = 3.7                       # long-run / one-sample variance of white noise through the pair-averaged lock-in
TAU_V = 3.0                     # the sample variance is averaged over TAU_V tau_b (enough samples for a 5 sigma test)
FLOOR = 3.0                     # guard: a flip counts only when |s_i| is above FLOOR x its RMS over TAU_V tau_b
FALL = 5.0                      # estimator: after warm-up b^ falls by at most FALL h / tau_b per step
FALL_STEP = 0.05                # estimator: b^ falls by at most this fraction per step, warm-up too (eq. r2-fall)
WARM_STEPS = 90                 # estimator: the warm-up lasts 3 tau_b, and at least the steps of a 100x fall
GW = 16                         # guard, eq. r2-gw: window [steps] of the mean square of D s (periods of 2..16 steps)
GROW_W = 1.2                    # guard, eq. r2-gw: a window counts when its RMS of D s grew by this factor
GUARD_WIN = 3                   # guard, eq. r2-gw: growing windows above the floor in a row that fire it
GUARD_SUST = 6                  # guard, eq. r2-gw: windows above the floor in a row that fire it (a limit cycle)
OSC = 0.45                      # guard, eq. r2-gw: a window counts only when RMS(D s) > OSC RMS(s - its mean)
TAU_FLOOR = 10.0                # guard, eq. r2-gw: the floor (the quietest window) rises by e per TAU_FLOOR tau_b
FAR = 0.5                       # estimator, eq. r2-far: an estimate below FAR b^ is a real fall, not the delay's ...
FALL_FAR = 0.2                  # ... falling by up to this per step (self-fed it ends at b^ >= 1.02 b for L = 3)
COH = 0.2                       # estimator, eq. r2-coh: residual RMS of q^z - (Z/U) q^u below COH x RMS(q^z)
TRUST = 5.0                     # eq. r2-lt: the trust T_i rises from 0 to 1 over TRUST tau_b of a settled loop ...
LAM_TRUST = 6.0                 # ... to lam_t = min(lam, LAM_TRUST lam_h): Routh's rho > lam K / k_d (0.025), x 6

# rows of the per-axis estimator / guard state E (B, N_EST, 6)
(E_BHAT, E_KAPPA, E_Z, E_U, E_XI1, E_Y1, E_U1, E_U2, E_S1, E_FLIPS, E_SAT, E_ZA, E_VZ, E_VU, E_Z1,
 E_DU1, E_S2, E_PZ1, E_PU1, E_UA, E_GSUM, E_GPREV, E_GBASE, E_GN, E_GS, E_GM1, E_GM2, E_HOLD, E_RISE,
 E_WARM, E_CZU, E_TRUST) = range(32)
N_EST = 32
# entries of the per-agent counters C (B, 3)
C_STEPS, C_FREEZE, C_FIRES = range(3)


def discrete_gains(p: AdaptiveParams, h: float):
    """(k_d,h, lam_h, k_w,h) at control period h (eq. r2-h); -> (k_d, lam, k_w) as h -> 0.

    In acceleration units with rho = kappa b / b^ the sampled loops' gains are rho k_d,h h < rho / c_d
    and rho k_w,h h^2 < rho / c_w at every h: c_d = 3, c_w = 20 keep the reduced loop stable from 0.25 to
    20 ms for rho in [0.1, 3] without delay and rho in [0.8, 1.25] with two periods of delay (reduced_loop_radius).
    """
    shrink = 1.0 + p.c_d * h * p.k_d
    return p.k_d / shrink, p.lam / shrink, p.k_w / (1.0 + p.c_w * h * h * p.k_w)


def trusted_lam(p: AdaptiveParams, h: float) -> float:
    """The weight of s on a trusted axis (eq. r2-lt): min(lam, LAM_TRUST lam_h). lam_h keeps Part I's Routh
    bound rho > lam_h K / k_d,h = lam K / k_d (0.025) at every h; trusted, the bound is LAM_TRUST times that
    (0.15), and lam_t = lam wherever c_d h k_d <= LAM_TRUST - 1 (h <= 8.3 ms at the defaults)."""
    return min(p.lam, LAM_TRUST * discrete_gains(p, h)[1])


def reduced_loop_radius(p: AdaptiveParams, h: float, rho: float, delay: int = 0, q: float = 1.0, K: float = 5.0,
                        trust: float = 0.0):
    """Spectral radius of the one-axis sampled loop (docs/robust_variant.md II.4): position deviation delta,
    velocity deviation Xi, U = W phi (|phi|^2 = q), exact zero-order hold of delta' = Xi, Xi' = rho u,
    the controller's order (W first, then u), the measurement ``delay`` control periods old; the weight of s
    at trust T (eq. r2-lt: lam_h at 0, lam_t at 1)."""
    kd, lm, kw = discrete_gains(p, h)
    lm = _lam_trust(lm, trusted_lam(p, h), trust)
    n = 3 + 2 * delay
    A = np.zeros((n, n))
    im = (0, 1) if delay == 0 else (3 + 2 * (delay - 1), 4 + 2 * (delay - 1))
    srow = np.zeros(n)
    srow[im[1]] += 1.0
    srow[im[0]] += lm * K
    Urow = -h * kw * q * srow
    Urow[2] += 1.0
    urow = Urow - kd * srow
    A[0, 0], A[0, 1] = 1.0, h
    A[0] += 0.5 * h * h * rho * urow
    A[1, 1] = 1.0
    A[1] += h * rho * urow
    A[2] = Urow
    for j in range(delay):
        A[3 + 2 * j, 0 if j == 0 else 3 + 2 * (j - 1)] = 1.0
        A[4 + 2 * j, 1 if j == 0 else 4 + 2 * (j - 1)] = 1.0
    return float(np.max(np.abs(np.linalg.eigvals(A))))


class AdaptiveNNController:
    """``nn`` with ``nn.variant: adaptive``: eqs. r2-* at period ``dt``, batched over agents.

    State per agent: W (n, m) [acceleration units], V (m, M) (fixed), nominal error (g*, xi*), the
    estimator / guard rows E (N_EST, 6) and counters C (3,). ``monitor()``: MONITOR_COLUMNS and r1.
    """

    name = 'nn'

    #: the columns of the compiled kernel's monitor rows, in order
    MONITOR_COLUMNS = ('W_norm', 'V_norm', 'psi', 'xi_dev_norm', 's_norm', 'b_hat_min', 'b_hat_max', 'kappa_min',
                       'guard_fires', 'guard_active')

    def __init__(self, group, err_fn, gains: NominalGains, params: AdaptiveParams, dt: float, V0, backend='auto',
                 u_limit=None):
        init_nn(self, group, err_fn, gains, params, dt, V0, backend)
        # per-axis actuator limits (eq. r2-aw): ``u_limit`` (6 values, 0: none) if given, else nn.adaptive.u_limit
        lim = np.full(self.n, params.u_limit) if u_limit is None else np.broadcast_to(
            np.asarray(u_limit, float), (self.n,)).copy()
        self.u_lim = np.where(lim > 0, lim, 0.0)
        self.reset()

    def reset(self):
        B, n, m = self.batch, self.n, self.m
        self.W = np.zeros((B, n, m))
        self.V = self.V0.copy()
        self.E = np.zeros((B, N_EST, n))
        self.E[:, E_BHAT] = self.p.b_init
        self.E[:, E_KAPPA] = KAPPA_START
        self.E[:, E_RISE] = 1.0
        self.C = np.zeros((B, 3))
        self.g_star = np.tile(np.eye(4), (B, 1, 1))
        self.xi_star = np.zeros((B, n))
        self.first = np.ones(B, np.bool_)
        self.k = 0
        self._last = {}
        self._mon = np.zeros((B, len(self.MONITOR_COLUMNS)))
        self._u = np.zeros((B, n))
        self._err = np.zeros((B, fast.ERR_SIZE))
        self.errors = None                             # the last step's error_rows (numba: fast._error_row)
        if self.backend == 'numba':
            self._state = AdaptiveState(self.W, self.V, self.g_star, self.xi_star, self.first, self.E, self.C,
                                        fast.fro_rows(self.V))
            self._law = nominal_law(self.gains, self.err_fn)
        self.set_params(self.p)

    def set_params(self, params: AdaptiveParams) -> None:
        """Run with ``params`` from the next step on (the state carried on): k_d, lam, k_w discretized at
        the control period (eq. r2-h), the trusted lam_t (eq. r2-lt) and, on numba, the kernel's rates
        record rebuilt from them."""
        self.p = p = params
        self.k_d_h, self.lam_h, self.k_w_h = discrete_gains(p, self.dt)
        self.lam_t = trusted_lam(p, self.dt)
        if self.backend == 'numba':
            self._rates = AdaptiveRates(self.k_w_h, self.k_d_h, self.lam_h, p.eps, p.nu, float(self.dt), p.dither,
                                        p.tau_b, self.u_lim, p.s_dead, p.guard_n, self.r1(), self.lam_t)

    def r1(self) -> float:
        return self.p.k_w / self.p.nu

    @property
    def b_hat(self):
        """The input-gain estimate per agent and axis, (B, 6)."""
        return self.E[:, E_BHAT].copy()

    def step(self, t, g, xi, g_d, xi_d, dxi_d):
        if self.backend == 'numba':
            f64 = np.ascontiguousarray
            _announce(adaptive_step_serial)
            adaptive_step_se3(self._state, f64(g, float), f64(xi, float), f64(g_d, float), f64(xi_d, float),
                              f64(dxi_d, float), self._law, self._rates, self._u, self._mon, self._err)
            self.k += 1
            self._last = None
            self.errors = self._err
            return self._u.copy()
        grp, ef, p, h = self.group, self.err_fn, self.p, self.dt
        E, C = self.E, self.C
        xi = np.asarray(xi, dtype=float)
        g_tilde, xi_tilde = tracking_errors(grp, g, xi, g_d, xi_d)
        self.errors = error_rows(grp, g_tilde, xi_tilde)
        first = self.first
        self.g_star[first], self.xi_star[first] = g_tilde[first], xi_tilde[first]
        self.first[:] = False
        x = nn_input(grp, g_tilde, xi_tilde, g_d, xi_d, dxi_d)     # eq. xx
        sigma = hidden(self.V, x)                                                     # eq. sigma (tanh form)
        phi = normalize_features(sigma, p.eps)                                        # eq. r-phi
        Xi = xi_tilde - self.xi_star
        T = E[:, E_TRUST]                                                                # eq. r2-lt
        lam_i = 1.0 / ((1.0 - T) / self.lam_h + T / self.lam_t) if self.lam_t > 0 else np.zeros_like(T)
        s = Xi + lam_i * ef.dpsi(grp.inv(self.g_star) @ g_tilde)                         # eq. r2-s
        norm_s = np.linalg.norm(s, axis=-1)
        W_norm = np.linalg.norm(self.W, axis=(-2, -1))
        steps = C[:, C_STEPS]
        par = np.where(steps % 2 == 0, 1.0, -1.0)                                        # p_k = (-1)^k
        # input-gain estimator, eqs. r2-z, r2-out, r2-lockin, r2-sig, r2-b
        y = xi - E[:, E_XI1]
        has2 = steps >= 2
        z2 = y - E[:, E_Y1]
        du2 = E[:, E_U1] - E[:, E_U2]
        z = np.where(has2[:, None], z2 - E[:, E_Z1], 0.0)                              # eq. r2-z
        du = np.where(has2[:, None], du2 - E[:, E_DU1], 0.0)
        E[:, E_Z1] = np.where(has2[:, None], z2, 0.0)
        E[:, E_DU1] = np.where(has2[:, None], du2, 0.0)
        has2 = steps >= 3
        beta = np.maximum(h / p.tau_b, 1.0 / np.maximum(steps - 2.0, 1.0))[:, None]
        za, ua = E[:, E_ZA], E[:, E_UA]
        out = ((za > 0) & (np.abs(z) > OUTLIER * za)) | ((ua > 0) & (np.abs(du) > OUTLIER * ua))   # eq. r2-out
        # a delayed response to an outlier is skipped too; nothing is learnt of b during the cautious start
        keep = has2[:, None] & ~out & (E[:, E_HOLD] <= 0) & (E[:, E_RISE] <= 0)
        E[:, E_HOLD] = np.where(has2[:, None], np.where(out, float(D_MAX), np.maximum(E[:, E_HOLD] - 1.0, 0.0)),
                                E[:, E_HOLD])
        E[:, E_ZA] = np.where(has2[:, None], (1 - beta) * za + beta * np.where(za > 0, np.minimum(
            np.abs(z), OUTLIER * za), np.abs(z)), za)
        E[:, E_UA] = np.where(has2[:, None], (1 - beta) * ua + beta * np.where(ua > 0, np.minimum(
            np.abs(du), OUTLIER * ua), np.abs(du)), ua)
        pz, pu = par[:, None] * z, par[:, None] * du
        # pair average of consecutive demodulated samples: keeps the Nyquist component, cancels what the
        # demodulation turned into an alternation (smooth trends of z and du: the loop's own transients)
        pz, E[:, E_PZ1] = np.where(keep, 0.5 * (pz + E[:, E_PZ1]), pz), np.where(keep, pz, E[:, E_Z])
        pu, E[:, E_PU1] = np.where(keep, 0.5 * (pu + E[:, E_PU1]), pu), np.where(keep, pu, E[:, E_U])
        beta_v = np.maximum(h / (TAU_V * p.tau_b), 1.0 / np.maximum(steps - 2.0, 1.0))[:, None]
        for row, x, b_ in ((E_VZ, (pz - E[:, E_Z]) ** 2, beta_v), (E_VU, (pu - E[:, E_U]) ** 2, beta_v),
                           (E_CZU, (pz - E[:, E_Z]) * (pu - E[:, E_U]), beta_v),
                           (E_Z, pz, beta), (E_U, pu, beta)):                            # eq. r2-lockin
            E[:, row] = np.where(keep, (1 - b_) * E[:, row] + b_ * x, E[:, row])
        absU, absZ = np.abs(E[:, E_U]), np.abs(E[:, E_Z])
        # squared standard error of a lock-in mean per unit sample variance: 1 / (n - 1) while it is the plain
        # mean of n samples (beta = 1 / n), beta / (2 - beta) once exponential; no update on a single sample
        uni = beta > h / p.tau_b
        se = LRV * SIGNIF ** 2 * np.where(uni, beta / np.maximum(1.0 - beta, 1e-300), beta / (2.0 - beta))  # eq. r2-sig
        sig = (absZ ** 2 >= se * E[:, E_VZ]) & (absU ** 2 >= se * E[:, E_VU])
        # eq. r2-coh: z follows du sample by sample (the loop's own Nyquist content, not noise): the residual of
        # the ratio, not z's own spread, is the standard error of b^
        a = E[:, E_Z] / np.where(absU > 0, E[:, E_U], 1.0)
        vr = np.maximum(E[:, E_VZ] - 2.0 * a * E[:, E_CZU] + a * a * E[:, E_VU], 0.0)
        coh = (absU > 0) & (vr <= COH * COH * E[:, E_VZ]) & (absZ ** 2 >= se * vr)
        est = np.clip(absZ / (h * np.where(absU > 0, absU, 1.0)), B_LO, B_HI)
        sig = sig | (coh & (est < E[:, E_BHAT]))
        far = sig & (est < FAR * E[:, E_BHAT])                          # eq. r2-far: a real fall, at SIGNIF
        warm = E[:, E_WARM] > max(3.0 * p.tau_b / h, WARM_STEPS)  # counted from the end of the start
        sig_w = absZ ** 2 * SIGNIF ** 2 >= SIGNIF_WARM ** 2 * se * E[:, E_VZ]
        sig = sig | (~warm & (est < E[:, E_BHAT]) & sig_w)             # warm-up: falls need SIGNIF_WARM
        upd = keep & sig & (beta < 1.0) & (absU > 0) & (absZ > 0) & \
            (absU >= 0.5 * p.dither * E[:, E_KAPPA] / E[:, E_BHAT])
        step_ = np.where(far, FALL_FAR, FALL_STEP)                                      # eq. r2-far
        fall = np.where(warm, np.minimum(FALL * h / p.tau_b, step_), step_)            # eq. r2-fall
        est = np.maximum(est, E[:, E_BHAT] * (1.0 - fall))
        # eq. r2-abs: a rise of b^ keeps kappa / b^ while kappa < 1 (rho never rises with b^)
        E[:, E_KAPPA] = np.where(upd & (est > E[:, E_BHAT]), np.minimum(
            1.0, E[:, E_KAPPA] * est / E[:, E_BHAT]), E[:, E_KAPPA])
        E[:, E_BHAT] = np.where(upd, est, E[:, E_BHAT])
        E[:, E_Y1] = np.where((steps >= 1)[:, None], y, 0.0)
        E[:, E_XI1] = xi
        # guard, eq. r2-g
        s1 = E[:, E_S1]
        grow = (steps >= 2)[:, None] & (s * s1 < 0) & (np.abs(s) > GROWTH * np.abs(s1))
        flip = grow & (s * s > FLOOR * FLOOR * E[:, E_S2])                              # above the noise floor
        b_s = np.maximum(h / (TAU_V * p.tau_b), 1.0 / (steps + 1.0))[:, None]
        E[:, E_S2] = np.where(grow, E[:, E_S2], (1 - b_s) * E[:, E_S2] + b_s * s * s)  # floor: without growth
        E[:, E_FLIPS] = np.where(flip, E[:, E_FLIPS] + 1.0, 0.0)
        # eq. r2-gw: a growing oscillation of any period up to GW steps (delay), window by window
        E[:, E_GSUM] += np.where((steps >= 1)[:, None], (s - s1) ** 2, 0.0)
        E[:, E_GM1] += s
        E[:, E_GM2] += s * s
        close = (steps % GW == GW - 1)[:, None]
        ms, prev = E[:, E_GSUM] / GW, E[:, E_GPREV]
        mean = E[:, E_GM1] / GW
        osc = ms > OSC * OSC * np.maximum(E[:, E_GM2] / GW - mean * mean, 0.0)   # an oscillation, not a trend
        E[:, E_GM1] = np.where(close, 0.0, E[:, E_GM1])
        E[:, E_GM2] = np.where(close, 0.0, E[:, E_GM2])
        base = E[:, E_GBASE]
        growing = (prev > 0) & (ms > GROW_W * GROW_W * prev)
        above = osc & (base > 0) & (ms > FLOOR * FLOOR * base)
        E[:, E_GN] = np.where(close, np.where(growing & above, E[:, E_GN] + 1.0, 0.0), E[:, E_GN])
        E[:, E_GS] = np.where(close, np.where(above, E[:, E_GS] + 1.0, 0.0), E[:, E_GS])
        # the floor: the quietest window so far, rising by e per TAU_FLOOR tau_b
        E[:, E_GBASE] = np.where(close, np.where((base <= 0) | (ms < base), ms,
                                                 base * (1.0 + GW * h / (TAU_FLOOR * p.tau_b))), base)
        E[:, E_GPREV] = np.where(close, ms, prev)
        E[:, E_GSUM] = np.where(close, 0.0, E[:, E_GSUM])
        win = close & ((E[:, E_GN] >= GUARD_WIN) | (E[:, E_GS] >= GUARD_SUST))
        E[:, E_GN] = np.where(win, 0.0, E[:, E_GN])
        E[:, E_GS] = np.where(win, 0.0, E[:, E_GS])
        flips = E[:, E_FLIPS] >= p.guard_n
        fire = flips | win
        # a sampling-rate flip s_k = -r s_{k-1} is a loop gain 1 + r: divide it by that (eq. r2-g); else halve
        cut = np.where(flips, 1.0 + np.abs(s) / np.maximum(np.abs(s1), 1e-300), 2.0)
        rise = np.where(E[:, E_RISE] > 0, KAPPA_RISE, h / (10.0 * p.tau_b))        # a cautious start (eq. r2-g0)
        kap = np.where(fire, np.maximum(E[:, E_KAPPA] / cut, KAPPA_MIN), np.minimum(1.0, E[:, E_KAPPA] * (1.0 + rise)))
        # eq. r2-lt: trust rises on a settled loop (kappa 1, nothing frozen, warm-up over); a firing withdraws it
        settled = (E[:, E_KAPPA] >= 1.0) & (C[:, C_FREEZE] <= 0)[:, None] & warm
        E[:, E_TRUST] = np.where(fire, 0.0, np.where(settled, np.minimum(1.0, E[:, E_TRUST] + h / (TRUST * p.tau_b)),
                                                     E[:, E_TRUST]))
        E[:, E_RISE] = np.where(fire | (kap >= 1.0), 0.0, E[:, E_RISE])
        E[:, E_WARM] += np.where(E[:, E_RISE] <= 0, 1.0, 0.0)
        E[:, E_KAPPA] = kap
        E[:, E_FLIPS] = np.where(fire, 0.0, E[:, E_FLIPS])
        fired = fire.any(axis=-1)
        C[:, C_FIRES] += fire.sum(axis=-1)
        C[:, C_FREEZE] = np.where(fired, np.ceil(p.tau_b / h), C[:, C_FREEZE])
        E[:, E_S1] = s
        # learning, eq. r2-wk, with anti-windup (eq. r2-aw) and dead zone
        learn = C[:, C_FREEZE] <= 0
        wound = ((E[:, E_SAT] > 0) & (s < 0)) | ((E[:, E_SAT] < 0) & (s > 0))
        dz = np.ones_like(norm_s) if p.s_dead <= 0 else np.maximum(0.0, 1.0 - p.s_dead / np.maximum(norm_s, 1e-300))
        gain = (h * self.k_w_h * dz)[:, None] * np.where(wound, 0.0, s)
        Wn = (self.W - gain[:, :, None] * phi[:, None, :]) / (1.0 + h * p.nu * norm_s)[:, None, None]
        self.W = np.where(learn[:, None, None], Wn, self.W)
        nu_k = np.einsum('bij,bj->bi', self.W, phi) - self.k_d_h * s + p.dither * par[:, None]    # eq. r2-u
        u = E[:, E_KAPPA] * nu_k / E[:, E_BHAT]
        lim = np.where(self.u_lim > 0, self.u_lim, np.inf)                              # eq. r2-aw
        E[:, E_SAT] = np.where(u > lim, 1.0, np.where(u < -lim, -1.0, 0.0))
        u = np.clip(u, -lim, lim)
        E[:, E_U2] = E[:, E_U1]
        E[:, E_U1] = u
        mon = self._mon
        mon[:, 0] = W_norm
        mon[:, 1] = np.linalg.norm(self.V, axis=(-2, -1))
        mon[:, 2] = ef.psi(g_tilde)
        mon[:, 3] = np.linalg.norm(Xi, axis=-1)
        mon[:, 4] = norm_s
        mon[:, 5] = E[:, E_BHAT].min(axis=-1)
        mon[:, 6] = E[:, E_BHAT].max(axis=-1)
        mon[:, 7] = E[:, E_KAPPA].min(axis=-1)
        mon[:, 8] = C[:, C_FIRES]
        mon[:, 9] = ((C[:, C_FREEZE] > 0) | (W_norm > W_NEAR * self.r1())).astype(float)
        C[:, C_FREEZE] = np.maximum(C[:, C_FREEZE] - 1.0, 0.0)
        C[:, C_STEPS] += 1.0
        self.g_star, self.xi_star = nominal_step(grp, ef, self.gains, self.g_star, self.xi_star, h)
        self.k += 1
        self._last = None
        return u

    def monitor(self):
        """MONITOR_COLUMNS of the last step (||W|| before its update) and r1 = k_w / nu, per agent."""
        if not self.k:
            return {}
        out = {name: self._mon[:, j].copy() for j, name in enumerate(self.MONITOR_COLUMNS)}
        out['r1'] = np.full(self.batch, self.r1())
        return out


# --- compiled twin (SE(3), the eq. xx layout; same names and order as the numpy code) ----------

class AdaptiveRates(NamedTuple):
    """The gains of eq. r2-h at the control period dt and the other AdaptiveParams the kernel reads."""

    k_w_h: float
    k_d_h: float
    lam_h: float
    eps: float
    nu: float
    dt: float
    dither: float
    tau_b: float
    u_limit: np.ndarray           # (6,) per-axis actuator limit, 0: none (eq. r2-aw)
    s_dead: float
    guard_n: float
    r1: float                     # k_w / nu, the bound of ||W_hat|| (eq. r2-wk)
    lam_t: float                  # the trusted weight of s, min(lam, LAM_TRUST lam_h) (eq. r2-lt)


class AdaptiveState(NamedTuple):
    """AdaptiveNNController's state, leading axis B: W, V, g_star, xi_star, first, E (N_EST, 6), C (3,),
    and V_norm = ||V|| (V stays fixed: its monitor norm is computed once, fast.fro_rows)."""

    W: np.ndarray
    V: np.ndarray
    g_star: np.ndarray
    xi_star: np.ndarray
    first: np.ndarray
    E: np.ndarray
    C: np.ndarray
    V_norm: np.ndarray


@njit
def _lam_trust(lam_h, lam_t, trust):
    """eq. r2-lt: 1 / lam_i = (1 - T_i) / lam_h + T_i / lam_t (lam_h at T = 0, lam_t at T = 1)."""
    if lam_t <= 0:
        return 0.0
    return 1.0 / ((1.0 - trust) / lam_h + trust / lam_t)


@njit
def _adaptive_agent(S, b, g, xi, g_d, xi_d, dxi_d, law, rates, u_out, mon_out, err_out):
    """AdaptiveNNController.step for agent b of the state S, in place (u_out (6,), mon_out (10,),
    err_out (fast.ERR_SIZE,) the tracking-error row)."""
    W, V, g_star, xi_star, E, C = S.W[b], S.V[b], S.g_star[b], S.xi_star[b], S.E[b], S.C[b]
    kp, A, chi, K = law.kp, law.A, law.chi, law.K
    h = rates.dt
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
    fast._normalize_features(phi, rates.eps)                        # eq. r-phi
    inv_mul_pose_into(g_star[:3, :], g_tilde, bg)
    fast._dpsi(bg, chi, K, e_g)
    Xi2 = 0.0
    s2 = 0.0
    for i in range(6):                                              # eq. r2-s
        Xi = xi_tilde[i] - xi_star[i]
        Xi2 += Xi * Xi
        s[i] = Xi + _lam_trust(rates.lam_h, rates.lam_t, E[E_TRUST, i]) * e_g[i]   # eq. r2-lt
        s2 += s[i] * s[i]
    norm_s = math.sqrt(s2)
    W_norm = fast._fro(W)
    steps = C[C_STEPS]
    par = 1.0 if steps % 2 == 0 else -1.0                           # p_k = (-1)^k
    beta = max(h / rates.tau_b, 1.0 / max(steps - 2.0, 1.0))
    beta_v = max(h / (TAU_V * rates.tau_b), 1.0 / max(steps - 2.0, 1.0))
    b_s = max(h / (TAU_V * rates.tau_b), 1.0 / (steps + 1.0))
    fires = 0.0
    for i in range(6):
        y = xi[i] - E[E_XI1, i]                                     # eqs. r2-z, r2-out, r2-lockin, r2-sig, r2-b
        z = 0.0
        du = 0.0
        if steps >= 2:                                              # eq. r2-z
            z2 = y - E[E_Y1, i]
            du2 = E[E_U1, i] - E[E_U2, i]
            z = z2 - E[E_Z1, i]
            du = du2 - E[E_DU1, i]
            E[E_Z1, i] = z2
            E[E_DU1, i] = du2
        if steps >= 3:
            za = E[E_ZA, i]
            ua = E[E_UA, i]
            out = (za > 0 and abs(z) > OUTLIER * za) or (ua > 0 and abs(du) > OUTLIER * ua)   # eq. r2-out
            # a delayed response to an outlier is skipped too; nothing is learnt of b during the cautious start
            keep = not out and E[E_HOLD, i] <= 0 and E[E_RISE, i] <= 0
            E[E_HOLD, i] = D_MAX if out else max(E[E_HOLD, i] - 1.0, 0.0)
            E[E_ZA, i] = (1 - beta) * za + beta * (min(abs(z), OUTLIER * za) if za > 0 else abs(z))
            E[E_UA, i] = (1 - beta) * ua + beta * (min(abs(du), OUTLIER * ua) if ua > 0 else abs(du))
            if not keep:
                E[E_PZ1, i] = E[E_Z, i]
                E[E_PU1, i] = E[E_U, i]
            else:
                pz = par * z
                pu = par * du
                pz, E[E_PZ1, i] = 0.5 * (pz + E[E_PZ1, i]), pz      # pair average (see the numpy code)
                pu, E[E_PU1, i] = 0.5 * (pu + E[E_PU1, i]), pu
                dz_ = pz - E[E_Z, i]
                du_ = pu - E[E_U, i]
                E[E_VZ, i] = (1 - beta_v) * E[E_VZ, i] + beta_v * dz_ * dz_
                E[E_VU, i] = (1 - beta_v) * E[E_VU, i] + beta_v * du_ * du_
                E[E_CZU, i] = (1 - beta_v) * E[E_CZU, i] + beta_v * dz_ * du_
                E[E_Z, i] = (1 - beta) * E[E_Z, i] + beta * pz     # eq. r2-lockin
                E[E_U, i] = (1 - beta) * E[E_U, i] + beta * pu
                absU = abs(E[E_U, i])
                absZ = abs(E[E_Z, i])
                if beta > h / rates.tau_b:                          # eq. r2-sig
                    se = LRV * SIGNIF * SIGNIF * beta / max(1.0 - beta, 1e-300)
                else:
                    se = LRV * SIGNIF * SIGNIF * beta / (2.0 - beta)
                sig = absZ * absZ >= se * E[E_VZ, i] and absU * absU >= se * E[E_VU, i]
                if absU > 0:                                        # eq. r2-coh (see the numpy code)
                    a = E[E_Z, i] / E[E_U, i]
                    vr = max(E[E_VZ, i] - 2.0 * a * E[E_CZU, i] + a * a * E[E_VU, i], 0.0)
                    coh = vr <= COH * COH * E[E_VZ, i] and absZ * absZ >= se * vr
                else:
                    coh = False
                warm = E[E_WARM, i] > max(3.0 * rates.tau_b / h, WARM_STEPS)   # counted from the end of the start
                est = min(max(absZ / (h * absU), B_LO), B_HI) if absU > 0 else B_HI
                if coh and est < E[E_BHAT, i]:
                    sig = True
                far = sig and est < FAR * E[E_BHAT, i]              # eq. r2-far: a real fall, at SIGNIF
                if not warm and est < E[E_BHAT, i] and \
                        absZ * absZ * SIGNIF * SIGNIF >= SIGNIF_WARM * SIGNIF_WARM * se * E[E_VZ, i]:
                    sig = True                                      # warm-up: falls need SIGNIF_WARM
                if sig and beta < 1.0 and absU > 0 and absZ > 0 and \
                        absU >= 0.5 * rates.dither * E[E_KAPPA, i] / E[E_BHAT, i]:
                    step_ = FALL_FAR if far else FALL_STEP                                # eq. r2-far
                    fall = min(FALL * h / rates.tau_b, step_) if warm else step_          # eq. r2-fall
                    est = max(est, E[E_BHAT, i] * (1.0 - fall))
                    if est > E[E_BHAT, i]:                          # eq. r2-abs (see the numpy code)
                        E[E_KAPPA, i] = min(1.0, E[E_KAPPA, i] * est / E[E_BHAT, i])
                    E[E_BHAT, i] = est
        E[E_Y1, i] = y if steps >= 1 else 0.0
        E[E_XI1, i] = xi[i]
        s1 = E[E_S1, i]                                             # guard, eq. r2-g
        grow = steps >= 2 and s[i] * s1 < 0 and abs(s[i]) > GROWTH * abs(s1)
        if grow and s[i] * s[i] > FLOOR * FLOOR * E[E_S2, i]:
            E[E_FLIPS, i] += 1.0
        else:
            E[E_FLIPS, i] = 0.0
        if not grow:                                                # the noise floor, without the growth
            E[E_S2, i] = (1 - b_s) * E[E_S2, i] + b_s * s[i] * s[i]
        # eq. r2-gw: a growing oscillation of any period up to GW steps (delay), window by window
        if steps >= 1:
            ds = s[i] - s1
            E[E_GSUM, i] += ds * ds
        E[E_GM1, i] += s[i]
        E[E_GM2, i] += s[i] * s[i]
        win = False
        if steps % GW == GW - 1:
            ms = E[E_GSUM, i] / GW
            mean = E[E_GM1, i] / GW
            osc = ms > OSC * OSC * max(E[E_GM2, i] / GW - mean * mean, 0.0)   # an oscillation, not a trend
            E[E_GM1, i] = 0.0
            E[E_GM2, i] = 0.0
            prev = E[E_GPREV, i]
            base = E[E_GBASE, i]
            growing = prev > 0 and ms > GROW_W * GROW_W * prev
            above = osc and base > 0 and ms > FLOOR * FLOOR * base
            E[E_GN, i] = E[E_GN, i] + 1.0 if growing and above else 0.0
            E[E_GS, i] = E[E_GS, i] + 1.0 if above else 0.0
            # the floor: the quietest window so far, rising by e per TAU_FLOOR tau_b
            E[E_GBASE, i] = ms if (base <= 0 or ms < base) else base * (1.0 + GW * h / (TAU_FLOOR * rates.tau_b))
            E[E_GPREV, i] = ms
            E[E_GSUM, i] = 0.0
            if E[E_GN, i] >= GUARD_WIN or E[E_GS, i] >= GUARD_SUST:
                win = True
                E[E_GN, i] = 0.0
                E[E_GS, i] = 0.0
        flips = E[E_FLIPS, i] >= rates.guard_n
        if flips or win:
            # a sampling-rate flip s_k = -r s_{k-1} is a loop gain 1 + r: divide it by that (eq. r2-g); else halve
            cut = 1.0 + abs(s[i]) / max(abs(s1), 1e-300) if flips else 2.0
            E[E_KAPPA, i] = max(E[E_KAPPA, i] / cut, KAPPA_MIN)
            E[E_RISE, i] = 0.0
            E[E_FLIPS, i] = 0.0
            E[E_TRUST, i] = 0.0                                     # eq. r2-lt: a firing withdraws the trust
            fires += 1.0
        else:
            if E[E_KAPPA, i] >= 1.0 and C[C_FREEZE] <= 0 and E[E_WARM, i] > max(3.0 * rates.tau_b / h, WARM_STEPS):
                E[E_TRUST, i] = min(1.0, E[E_TRUST, i] + h / (TRUST * rates.tau_b))   # eq. r2-lt
            rise = KAPPA_RISE if E[E_RISE, i] > 0 else h / (10.0 * rates.tau_b)   # a cautious start (eq. r2-g0)
            E[E_KAPPA, i] = min(1.0, E[E_KAPPA, i] * (1.0 + rise))
            if E[E_KAPPA, i] >= 1.0:
                E[E_RISE, i] = 0.0
        if E[E_RISE, i] <= 0:
            E[E_WARM, i] += 1.0
        E[E_S1, i] = s[i]
    C[C_FIRES] += fires
    if fires > 0:
        C[C_FREEZE] = math.ceil(rates.tau_b / h)
    learn = C[C_FREEZE] <= 0
    dz = 1.0
    if rates.s_dead > 0:
        dz = max(0.0, 1.0 - rates.s_dead / max(norm_s, 1e-300))
    den = 1.0 + h * rates.nu * norm_s
    for i in range(n):                                              # eqs. r2-wk, r2-u, r2-aw
        sat = E[E_SAT, i]
        gi = 0.0 if (sat > 0 and s[i] < 0) or (sat < 0 and s[i] > 0) else h * rates.k_w_h * dz * s[i]
        acc = 0.0
        for j in range(m):
            w = W[i, j]
            if learn:
                w = (w - gi * phi[j]) / den
                W[i, j] = w
            acc += w * phi[j]
        u = E[E_KAPPA, i] * (acc - rates.k_d_h * s[i] + rates.dither * par) / E[E_BHAT, i]
        lim = rates.u_limit[i]
        if lim > 0:
            E[E_SAT, i] = 1.0 if u > lim else (-1.0 if u < -lim else 0.0)
            u = min(max(u, -lim), lim)
        u_out[i] = u
        E[E_U2, i] = E[E_U1, i]
        E[E_U1, i] = u
    bmin = E[E_BHAT, 0]
    bmax = E[E_BHAT, 0]
    kmin = E[E_KAPPA, 0]
    for i in range(1, 6):
        bmin = min(bmin, E[E_BHAT, i])
        bmax = max(bmax, E[E_BHAT, i])
        kmin = min(kmin, E[E_KAPPA, i])
    mon_out[0] = W_norm
    mon_out[1] = S.V_norm[b]
    mon_out[2] = fast._psi(g_tilde, chi, K)
    mon_out[3] = math.sqrt(Xi2)
    mon_out[4] = norm_s
    mon_out[5] = bmin
    mon_out[6] = bmax
    mon_out[7] = kmin
    mon_out[8] = C[C_FIRES]
    mon_out[9] = 1.0 if (C[C_FREEZE] > 0 or W_norm > W_NEAR * rates.r1) else 0.0
    C[C_FREEZE] = max(C[C_FREEZE] - 1.0, 0.0)
    C[C_STEPS] = steps + 1.0
    fast._nominal_step(g_star, xi_star, A, kp, chi, K, h)           # eqs. ideal-error-dynamicsm1/m2


@njit
def adaptive_step_serial(g, xi, g_d, xi_d, dxi_d, u_out, mon_out, err_out, *rec):
    """One AdaptiveNNController.step for every agent b; rec = (*AdaptiveState, *NominalLaw, *AdaptiveRates)."""
    S, law, rates = AdaptiveState(*rec[0:8]), NominalLaw(*rec[8:13]), AdaptiveRates(*rec[13:26])
    for b in range(S.W.shape[0]):
        _adaptive_agent(S, b, g[b], xi[b], g_d[b], xi_d[b], dxi_d[b], law, rates, u_out[b], mon_out[b],
                        err_out[b])


@njit_parallel
def adaptive_step_parallel(g, xi, g_d, xi_d, dxi_d, u_out, mon_out, err_out, *rec):
    """adaptive_step_serial with the agents spread over threads (same per-agent code, same numbers)."""
    S, law, rates = AdaptiveState(*rec[0:8]), NominalLaw(*rec[8:13]), AdaptiveRates(*rec[13:26])
    for j in prange(S.W.shape[0]):
        b = np.int64(j)
        _adaptive_agent(S, b, g[b], xi[b], g_d[b], xi_d[b], dxi_d[b], law, rates, u_out[b], mon_out[b],
                        err_out[b])


def adaptive_step_se3(S, g, xi, g_d, xi_d, dxi_d, law, rates, u_out, mon_out, err_out, parallel=None):
    """The adaptive step for every agent; large teams take the threaded driver (``parallel`` forces it)."""
    parallel = S.W.shape[0] >= PARALLEL_MIN_AGENTS if parallel is None else parallel
    (adaptive_step_parallel if parallel else adaptive_step_serial)(g, xi, g_d, xi_d, dxi_d, u_out, mon_out,
                                                                   err_out, *S, *law, *rates)


assert (len(AdaptiveState._fields), len(NominalLaw._fields), len(AdaptiveRates._fields)) == (8, 5, 13)
