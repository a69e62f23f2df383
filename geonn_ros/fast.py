"""Compiled kernels (numba) for the SE(3) NN controller step, the model-based law, the RKMK4
plant step and the tracking metrics.

The numpy code in controller.py / model.py / metrics.py is the reference; these kernels follow
it line by line (same equations and ``# eq.`` labels, same names, same order of updates) and
test/test_fast.py checks they give the same numbers. Whether they run is decided in backend.py.
Group formulas (exp, pose products, Ad, ad, quaternions) are the compiled twins that sit next to
their numpy formulas in groups/; this module only imports them (the layers point one way).

Records (NamedTuples; the kernels read them by field name):
  PlantParams   the plant's parameters, leading axis B (model.RigidBodyModel.params())
  NominalLaw    kp, A, A^-1 and the error function's chi, K
  NNRates       the learning rates of eqs. w3 / v3 / gradwg1 and the control period dt
  NNState       W, V, grad_W_g, g_star, xi_star, first: the controller's state, axis B
  BodyParams    PlantParams of one body (row views and scalars), built once per body
The compiled entry points take the records' fields splatted (``*P``) and rebuild the records
inside: numba types a NamedTuple argument in Python on every call (~10 us each, measured).
Call them through the Python wrappers (nn_step_se3, rkmk4_se3, model_control_se3), which take
the records.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .backend import PARALLEL_MIN_AGENTS, njit, njit_parallel, prange
from .backend import announce_compile as _announce
from .groups.se3 import (
    Ad_inv_apply_into,
    ad_apply_into,
    ad_matrix_into,
    exp_se3_elems_into,
    inv_mul_pose_into,
    mul_pose_into,
)
from .groups.so3 import rotation_angle_elems

TWO_PI = 2.0 * np.pi
# NN input x = [breve(g~), xi~, breve(g_d), xi_d, dxi_d] (eq. xx) on SE(3): offsets of its blocks
_NF = 12                       # SE3.nn_feature_count(): the top 3x4 block, column-major
_X_XT, _X_GD, _X_XID, _X_DXID = _NF, _NF + 6, 2 * _NF + 6, 2 * _NF + 12
NN_INPUT_SIZE_SE3 = 2 * _NF + 18


class PlantParams(NamedTuple):
    """The plant's parameters as one record, leading axis B (field meanings: model.RigidBodyModel)."""

    inertia_diag: np.ndarray      # (B, 6)
    inertia_osc: np.ndarray       # (B,)
    inertia_period: float
    gravity: np.ndarray           # (3,)
    com: np.ndarray               # (B, 3)
    drag: np.ndarray              # (B,)
    dist_amp: np.ndarray          # (B, 6)
    dist_period: float
    fault_mask: np.ndarray        # (B, 6) bool
    fault_start: np.ndarray       # (B,)
    fault_base: np.ndarray        # (B,)
    fault_amp: np.ndarray         # (B,)
    fault_period: float


class NominalLaw(NamedTuple):
    """The nominal gains (kp, A, A^-1) and the error function psi's chi, K (eq. phi_mlt)."""

    kp: float
    A: np.ndarray
    A_inv: np.ndarray
    chi: np.ndarray
    K: np.ndarray


class NNRates(NamedTuple):
    """controller.NNParams as the kernels take it, with the control period dt."""

    varsigma: float
    rho1: float
    rho2: float
    gamma1: float
    gamma2: float
    alpha1: float
    alpha2: float
    dt: float
    learn_first: bool


class NNState(NamedTuple):
    """NNController's state, leading axis B: W (n, m), V (m, M), grad_W_g (n, n m), g_star (4, 4),
    xi_star (n,), first (bool: g_star / xi_star not yet set from the first error)."""

    W: np.ndarray
    V: np.ndarray
    grad_W_g: np.ndarray
    g_star: np.ndarray
    xi_star: np.ndarray
    first: np.ndarray


# --- error function psi (error_functions.SE3ErrorFunction) --------------------------------------

# The 3x3 products are written out: numba's `@` calls BLAS, ~0.2 us a call at this size. For the
# diagonal chi and K the scenario builds, every entry is one product plus exact zeros, so these give
# the same bits as BLAS did.

@njit
def _mm3(a, g):
    """a (3, 3) times the rotation block g[:, :3] of g (3, 4)."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * g[0, j] + a[i, 1] * g[1, j] + a[i, 2] * g[2, j]
    return out


@njit
def _mv3(a, g):
    """a (3, 3) times the position column g[:, 3] of g (3, 4)."""
    out = np.empty(3)
    for i in range(3):
        out[i] = a[i, 0] * g[0, 3] + a[i, 1] * g[1, 3] + a[i, 2] * g[2, 3]
    return out


@njit
def _dpsi(g, chi, K, out):
    """d^L psi = [sk(chi R)^vee ; R^T K p] at g (3, 4) (SE3ErrorFunction.dpsi)."""
    chiR = _mm3(chi, g)
    out[0] = 0.5 * (chiR[2, 1] - chiR[1, 2])
    out[1] = 0.5 * (chiR[0, 2] - chiR[2, 0])
    out[2] = 0.5 * (chiR[1, 0] - chiR[0, 1])
    Kp = _mv3(K, g)
    for i in range(3):
        out[3 + i] = g[0, i] * Kp[0] + g[1, i] * Kp[1] + g[2, i] * Kp[2]


@njit
def _hess(g, chi, K, H):
    """H^L psi at g (erratum form, docs/DESIGN.md section 2.3) written into H (6, 6); returns psi(g) (eq. phi_mlt)."""
    R = g[:, :3]
    p = g[:, 3]
    chiR = _mm3(chi, g)
    tr = chiR[0, 0] + chiR[1, 1] + chiR[2, 2]
    KR = _mm3(K, g)
    Kp = _mv3(K, g)
    q = np.empty(3)
    for i in range(3):
        q[i] = R[0, i] * Kp[0] + R[1, i] * Kp[1] + R[2, i] * Kp[2]
    for i in range(3):
        for j in range(3):
            H[i, j] = 0.5 * ((tr if i == j else 0.0) - chiR[j, i])
            H[i, 3 + j] = 0.0
            H[3 + i, 3 + j] = R[0, i] * KR[0, j] + R[1, i] * KR[1, j] + R[2, i] * KR[2, j]
    H[3, 0], H[3, 1], H[3, 2] = 0.0, -q[2], q[1]
    H[4, 0], H[4, 1], H[4, 2] = q[2], 0.0, -q[0]
    H[5, 0], H[5, 1], H[5, 2] = -q[1], q[0], 0.0
    return _psi_of(chi, tr, p, Kp)


@njit
def _psi_of(chi, tr, p, Kp):
    """psi = 1/2 tr(chi - chi R) + 1/2 p^T K p (eq. phi_mlt) from tr(chi R), p and K p."""
    return 0.5 * ((chi[0, 0] + chi[1, 1] + chi[2, 2]) - tr) + 0.5 * (p[0] * Kp[0] + p[1] * Kp[1] + p[2] * Kp[2])


@njit
def _psi(g, chi, K):
    """psi(g) (eq. phi_mlt) alone, for the laws that need no Hessian (the same arithmetic as _hess's)."""
    chiR = _mm3(chi, g)
    return _psi_of(chi, chiR[0, 0] + chiR[1, 1] + chiR[2, 2], g[:, 3], _mv3(K, g))


# --- small helpers ----------------------------------------------------------------------------

@njit
def _fro2(a):
    """The sum of squares of a 2-D array's entries, row by row, without temporaries."""
    acc = 0.0
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            acc += a[i, j] * a[i, j]
    return acc


@njit
def _fro(a):
    """Frobenius norm of a 2-D array without temporaries."""
    return math.sqrt(_fro2(a))


@njit
def _mv(A, x, out):
    """out = A x for a square A (written out, each row's sum over x in order: see _mm3)."""
    for i in range(A.shape[0]):
        acc = 0.0
        for q in range(A.shape[1]):
            acc += A[i, q] * x[q]
        out[i] = acc


@njit
def _fro1(a):
    acc = 0.0
    for i in range(a.shape[0]):
        acc += a[i] * a[i]
    return math.sqrt(acc)


@njit
def _tracking_error(g, xi, g_d, xi_d, g_tilde, xi_tilde):
    """g~ = g_d^-1 g (eq. conferr) as a (3, 4) block, xi~ = xi - Ad_{g~^-1} xi_d (eq. velerr)."""
    inv_mul_pose_into(g_d, g, g_tilde)
    Ad_inv_apply_into(g_tilde, xi_d, xi_tilde)
    for i in range(6):
        xi_tilde[i] = xi[i] - xi_tilde[i]


#: the tracking-error row of one agent: every NN kernel writes it (``err_out``) from the errors its
#: law computed, and the metrics and the agent's monitor read it instead of computing them again
#: (controller.error_rows is the numpy twin): |p~| [m], angle(R~) [rad], |v~| [m/s], then xi~ (6)
ERR_POS, ERR_ROT, ERR_VEL, ERR_XI = 0, 1, 2, 3
ERR_SIZE = ERR_XI + 6


@njit
def _error_norms(g_tilde, xi_tilde, out):
    """out[ERR_POS], out[ERR_ROT], out[ERR_VEL] = |p~|, angle(R~), |v~| of g~ ((3, 4) block) and xi~."""
    gt = g_tilde
    out[ERR_POS] = math.sqrt(gt[0, 3] * gt[0, 3] + gt[1, 3] * gt[1, 3] + gt[2, 3] * gt[2, 3])
    out[ERR_ROT] = rotation_angle_elems(gt[0, 0], gt[1, 1], gt[2, 2])
    out[ERR_VEL] = math.sqrt(xi_tilde[3] * xi_tilde[3] + xi_tilde[4] * xi_tilde[4] + xi_tilde[5] * xi_tilde[5])


@njit
def _error_row(g_tilde, xi_tilde, out):
    """out (ERR_SIZE,): the norms of _error_norms, and xi~ from ERR_XI on."""
    _error_norms(g_tilde, xi_tilde, out)
    for i in range(6):
        out[ERR_XI + i] = xi_tilde[i]


# --- building blocks of every NN law (paper, robust, adaptive): one copy each ------------------

@njit
def _nominal_start(first, b, g_star, xi_star, g_tilde, xi_tilde):
    """The nominal error starts at the actual error: g*(0) = g~(0), xi*(0) = xi~(0), at agent b's first step."""
    if first[b]:
        g_star[:3, :] = g_tilde
        xi_star[:] = xi_tilde
        first[b] = False


@njit
def _nn_input(g_tilde, xi_tilde, g_d, xi_d, dxi_d, x):
    """x = [breve(g~), xi~, breve(g_d), xi_d, dxi_d] (eq. xx), blocks at the offsets _X_*."""
    k = 0
    for j in range(4):
        for i in range(3):
            x[k] = g_tilde[i, j]
            x[_X_GD + k] = g_d[i, j]
            k += 1
    for i in range(6):
        x[_X_XT + i] = xi_tilde[i]
        x[_X_XID + i] = xi_d[i]
        x[_X_DXID + i] = dxi_d[i]


@njit
def _tanh_layer(V, x, sigma):
    """sigma = tanh(V x) (eq. sigma, tanh form) into sigma. Four rows at a time: each row's sum over x
    is the same in-order chain as one row at a time, and the core runs the four chains side by side."""
    m, M = V.shape
    j = 0
    while j + 4 <= m:
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        a3 = 0.0
        for kk in range(M):
            xk = x[kk]
            a0 += V[j, kk] * xk
            a1 += V[j + 1, kk] * xk
            a2 += V[j + 2, kk] * xk
            a3 += V[j + 3, kk] * xk
        sigma[j] = math.tanh(a0)
        sigma[j + 1] = math.tanh(a1)
        sigma[j + 2] = math.tanh(a2)
        sigma[j + 3] = math.tanh(a3)
        j += 4
    while j < m:
        acc = 0.0
        for kk in range(M):
            acc += V[j, kk] * x[kk]
        sigma[j] = math.tanh(acc)
        j += 1


@njit
def _sq_norms(G, V, W):
    """(||G||^2 column by column, ||V||^2 and ||W||^2 row by row) of C-contiguous 2-D arrays: each the
    in-order sum _fro2 gives (G: of its transpose). For the NN's shapes (V at least as large as G, W one
    entry per column of G) the three are swept together, so that their add chains, each waiting on its
    own last add, run side by side (15-20 % less time than one after the other, measured)."""
    nr, nc = G.shape
    Vf = V.reshape(V.size)
    Wf = W.reshape(W.size)
    if Vf.shape[0] < nr * nc or Wf.shape[0] != nc:
        sG = 0.0
        for c in range(nc):
            for r in range(nr):
                sG += G[r, c] * G[r, c]
        return sG, _fro2(V), _fro2(W)
    sG = 0.0
    sV = 0.0
    sW = 0.0
    k = 0
    for c in range(nc):
        w = Wf[c]
        sW += w * w
        for r in range(nr):
            a = G[r, c]
            sG += a * a
            v = Vf[k]
            sV += v * v
            k += 1
    for kk in range(k, Vf.shape[0]):
        sV += Vf[kk] * Vf[kk]
    return sG, sV, sW


@njit
def fro_rows(V):
    """||V[b]|| (Frobenius, _fro's order) per agent b of a (B, ., .) array: the monitor's ||V|| of the
    laws whose V stays fixed, computed once instead of every step."""
    out = np.empty(V.shape[0])
    for b in range(V.shape[0]):
        out[b] = _fro(V[b])
    return out


@njit
def _normalize_features(phi, eps):
    """phi <- sigma / sqrt(eps + |sigma|^2) in place (eq. r-phi of the robust and adaptive laws)."""
    sig2 = 0.0
    for j in range(phi.shape[0]):
        sig2 += phi[j] * phi[j]
    scale = 1.0 / math.sqrt(eps + sig2)
    for j in range(phi.shape[0]):
        phi[j] *= scale


@njit
def _nominal_step(g_star, xi_star, A, kp, chi, K, h):
    """One step h of the nominal error dynamics, in place: xi*' = -A xi* - kp d^L psi(g*)
    (eq. ideal-error-dynamicsm2, explicit Euler) and g* <- g* exp(h xi*) (eq. ideal-error-dynamicsm1)."""
    d_s = np.empty(6)
    dxi_star = np.empty(6)
    ex = np.empty((3, 4))
    gnew = np.empty((3, 4))
    _dpsi(g_star[:3, :], chi, K, d_s)
    _mv(A, xi_star, dxi_star)
    for i in range(6):
        dxi_star[i] = -dxi_star[i] - kp * d_s[i]
    exp_se3_elems_into(h * xi_star[0], h * xi_star[1], h * xi_star[2], h * xi_star[3], h * xi_star[4],
                       h * xi_star[5], ex)
    mul_pose_into(g_star[:3, :], ex, gnew)
    g_star[:3, :] = gnew
    for i in range(6):
        xi_star[i] = xi_star[i] + h * dxi_star[i]


# --- the NN controller (controller.NNController.step) --------------------------------------------

@njit
def _nn_agent(S, b, g, xi, g_d, xi_d, dxi_d, law, rates, u_out, mon_out, err_out):
    """NNController.step for agent b of the state S (eqs. w3, v3, gradwg1, ideal-error-dynamics), in place.

    g / g_d (4, 4), xi / xi_d / dxi_d (6,). Out: u_out (6,), mon_out (4,) = ||W||, ||V||, psi(g~),
    ||xi~ - xi*|| before the update, err_out (ERR_SIZE,) the tracking-error row. grad_W_g is swept
    column-wise in vector lanes (G^T(H^T Xi) and G^T dpsi, then L G: each column's sums in order), and
    column by column once for ||G||^2 (with ||V||^2 and ||W||^2: _sq_norms), in the order the law's bits
    were first computed in; V twice.
    """
    W, V, grad_W_g, g_star, xi_star = S.W[b], S.V[b], S.grad_W_g[b], S.g_star[b], S.xi_star[b]
    kp, A, A_inv, chi, K = law.kp, law.A, law.A_inv, law.chi, law.K
    varsigma, rho1, rho2, dt = rates.varsigma, rates.rho1, rates.rho2, rates.dt
    n, m = W.shape
    M = V.shape[1]
    g_tilde = np.empty((3, 4))
    bg = np.empty((3, 4))
    xi_tilde = np.empty(6)
    x = np.empty(M)
    d_bg = np.empty(6)
    H = np.empty((6, 6))
    L = np.empty((6, 6))
    ad_xt = np.empty((6, 6))
    sigma = np.empty(m)
    HtXi = np.empty(6 * m)
    Gtd = np.empty(6 * m)
    c1 = rho1 * rates.alpha1 / varsigma
    c2 = kp * rho1 * rates.alpha1
    c3 = rho1 * rates.alpha2
    _tracking_error(g[:3, :], xi, g_d[:3, :], xi_d, g_tilde, xi_tilde)   # eqs. conferr, velerr
    _error_row(g_tilde, xi_tilde, err_out)
    _nominal_start(S.first, b, g_star, xi_star, g_tilde, xi_tilde)
    _nn_input(g_tilde, xi_tilde, g_d, xi_d, dxi_d, x)              # eq. xx
    _tanh_layer(V, x, sigma)                                        # eq. sigma (tanh form)
    u = np.zeros(6)
    for i in range(6):                                              # eq. opt-con2
        acc = 0.0
        for j in range(m):
            acc += W[i, j] * sigma[j]
        u[i] = acc
    u_out[:] = u
    Xi = xi_tilde - xi_star                                         # Xi = xi~ - xi*
    inv_mul_pose_into(g_star[:3, :], g_tilde, bg)                   # (g*)^-1 g~
    _dpsi(bg, chi, K, d_bg)                                         # d^L psi at (g*)^-1 g~
    psi = _hess(g_tilde, chi, K, H)                                 # H^L psi at g~
    HtX = np.zeros(6)
    for r in range(6):
        for q in range(6):
            HtX[r] += H[q, r] * Xi[q]
    # (H G)^T Xi = G^T (H^T Xi) and G^T dpsi, column by column, each sum over r in order in a register
    # (the columns are independent vector lanes)
    for c in range(6 * m):
        a1 = 0.0
        a2 = 0.0
        for r in range(6):
            v = grad_W_g[r, c]
            a1 += v * HtX[r]
            a2 += v * d_bg[r]
        HtXi[c] = a1
        Gtd[c] = a2
    nG2, nV2, nW2 = _sq_norms(grad_W_g, V, W)                       # ||G||^2 column-major, as before
    norm_G = math.sqrt(nG2)
    norm_H = _fro(H)
    norm_Xi = _fro1(Xi)
    norm_dbg = _fro1(d_bg)
    norm_xt = _fro1(xi_tilde)
    mon_out[0] = math.sqrt(nW2)
    mon_out[1] = math.sqrt(nV2)
    mon_out[2] = psi
    mon_out[3] = norm_Xi
    damping = rates.gamma1 * (norm_dbg * norm_G + norm_Xi * (1 + kp * norm_H * norm_G))
    WtU = np.zeros(m)
    for j in range(m):
        acc = 0.0
        for i in range(6):
            acc += W[i, j] * u[i]
        WtU[j] = acc
    for i in range(n):                                              # eq. w3
        for j in range(m):
            dW = (-c1 * Xi[i] * sigma[j] + c2 * HtXi[6 * j + i] - c3 * Gtd[6 * j + i] - damping * W[i, j])
            W[i, j] = W[i, j] + dt * dW
    if rates.learn_first:                                           # learn, then act: u_k = W_{k+1} sigma_k
        for i in range(6):
            acc = 0.0
            for j in range(m):
                acc += W[i, j] * sigma[j]
            u_out[i] = acc
    for j in range(m):                                              # eq. v3
        a = (1.0 - sigma[j] ** 2) * WtU[j]
        for kk in range(M):
            V[j, kk] = V[j, kk] + dt * (-rho2 * a * x[kk] - rates.gamma2 * norm_xt * V[j, kk])
    # eq. gradwg1: G' = L G + [sigma_j / varsigma A^-1]_j with L = -ad_{xi~} - kp A^-1 H
    ad_matrix_into(xi_tilde, ad_xt)
    for r in range(6):
        for c in range(6):
            acc = 0.0
            for q in range(6):
                acc += A_inv[r, q] * H[q, c]
            L[r, c] = -ad_xt[r, c] - kp * acc
    LG = np.empty((6, 6 * m))                                       # L G, each sum over q in order,
    for r in range(6):                                              # in a register per column (the
        for c in range(6 * m):                                      # columns: vector lanes)
            acc = 0.0
            for q in range(6):
                acc += L[r, q] * grad_W_g[q, c]
            LG[r, c] = acc
    for r in range(6):
        for j in range(m):
            s = sigma[j] / varsigma
            for c in range(6):
                cc = 6 * j + c
                grad_W_g[r, cc] = grad_W_g[r, cc] + dt * (LG[r, cc] + s * A_inv[r, c])
    _nominal_step(g_star, xi_star, A, kp, chi, K, dt)               # eqs. ideal-error-dynamicsm1/m2


@njit
def nn_step_serial(g, xi, g_d, xi_d, dxi_d, u_out, mon_out, err_out, *rec):
    """One NNController.step for every agent b (arrays with a leading agent axis, see _nn_agent);
    rec = (*NNState, *NominalLaw, *NNRates)."""
    S, law, rates = NNState(*rec[0:6]), NominalLaw(*rec[6:11]), NNRates(*rec[11:20])
    for b in range(S.W.shape[0]):
        _nn_agent(S, b, g[b], xi[b], g_d[b], xi_d[b], dxi_d[b], law, rates, u_out[b], mon_out[b], err_out[b])


@njit_parallel
def nn_step_parallel(g, xi, g_d, xi_d, dxi_d, u_out, mon_out, err_out, *rec):
    """nn_step_serial with the agents spread over threads (same per-agent code, same numbers)."""
    S, law, rates = NNState(*rec[0:6]), NominalLaw(*rec[6:11]), NNRates(*rec[11:20])
    for j in prange(S.W.shape[0]):
        b = np.int64(j)                  # prange counts in uint64: as int64 the serial per-agent code is reused
        _nn_agent(S, b, g[b], xi[b], g_d[b], xi_d[b], dxi_d[b], law, rates, u_out[b], mon_out[b], err_out[b])


def nn_step_se3(S, g, xi, g_d, xi_d, dxi_d, law, rates, u_out, mon_out, err_out, parallel=None):
    """The NN step for every agent; large teams take the threaded driver (``parallel`` forces it)."""
    parallel = S.W.shape[0] >= PARALLEL_MIN_AGENTS if parallel is None else parallel
    (nn_step_parallel if parallel else nn_step_serial)(g, xi, g_d, xi_d, dxi_d, u_out, mon_out, err_out,
                                                       *S, *law, *rates)


# --- the plant (model.RigidBodyModel, model.step_rkmk4) -----------------------------------------

class BodyParams(NamedTuple):
    """PlantParams of one body b (row views and scalars), taken once per body in the kernels."""

    inertia_diag: np.ndarray      # (6,)
    inertia_osc: float
    inertia_period: float
    gravity: np.ndarray           # (3,)
    com: np.ndarray               # (3,)
    drag: float
    dist_amp: np.ndarray          # (6,)
    dist_period: float
    fault_mask: np.ndarray        # (6,) bool
    fault_start: float
    fault_base: float
    fault_amp: float
    fault_period: float


@njit
def _body(P, b):
    """The PlantParams record of body b."""
    return BodyParams(P.inertia_diag[b], P.inertia_osc[b], P.inertia_period, P.gravity, P.com[b], P.drag[b],
                      P.dist_amp[b], P.dist_period, P.fault_mask[b], P.fault_start[b], P.fault_base[b],
                      P.fault_amp[b], P.fault_period)


# The time laws take scalars, not the record: they are called per axis, and a record passed by
# value on every call costs (measured).

@njit
def _inertia_shift(inertia_osc, inertia_period, t):
    """a sin(2 pi t / T_I): I(t) = I_0 + this (RigidBodyModel.inertia)."""
    return inertia_osc * math.sin(TWO_PI * t / inertia_period)


@njit
def _fault_level(fault_base, fault_amp, fault_period, t):
    """e(t) = fault_base + fault_amp sin^2(2 pi t / T_f) (RigidBodyModel.efficiency)."""
    return fault_base + fault_amp * math.sin(TWO_PI * t / fault_period) ** 2


@njit
def _efficiency(faulted_axis, fault_start, t, e):
    """diag E(t)[i]: e on a faulted axis strictly after fault_start, else 1 (RigidBodyModel.efficiency)."""
    return e if (faulted_axis and t > fault_start) else 1.0


@njit
def _accel(t, R, xi, u, pb, out, tmp):
    """RigidBodyModel.accel for one body (eq. agentdynamics); pb its BodyParams, tmp (21,) scratch
    (no allocation per call: the plant calls this four times a substep per body)."""
    s = _inertia_shift(pb.inertia_osc, pb.inertia_period, t)
    Id = tmp[0:6]
    for i in range(6):
        Id[i] = pb.inertia_diag[i] + s
    gravity, com = pb.gravity, pb.com
    fg = tmp[6:9]                                                   # f_g = m R^T gravity
    for i in range(3):
        fg[i] = Id[3] * (R[0, i] * gravity[0] + R[1, i] * gravity[1] + R[2, i] * gravity[2])
    mw = Id[:3] * xi[:3]
    mv = Id[3:] * xi[3:]
    w = xi[:3]
    v = xi[3:]
    adT = tmp[9:15]                                                 # ad_xi^T I xi (ad_transpose_apply_se3)
    adT[0] = (mw[1] * w[2] - mw[2] * w[1]) + (mv[1] * v[2] - mv[2] * v[1])
    adT[1] = (mw[2] * w[0] - mw[0] * w[2]) + (mv[2] * v[0] - mv[0] * v[2])
    adT[2] = (mw[0] * w[1] - mw[1] * w[0]) + (mv[0] * v[1] - mv[1] * v[0])
    adT[3] = mv[1] * w[2] - mv[2] * w[1]
    adT[4] = mv[2] * w[0] - mv[0] * w[2]
    adT[5] = mv[0] * w[1] - mv[1] * w[0]
    wext = tmp[15:21]                                               # [r_c x f_g ; f_g]
    wext[0] = com[1] * fg[2] - com[2] * fg[1]
    wext[1] = com[2] * fg[0] - com[0] * fg[2]
    wext[2] = com[0] * fg[1] - com[1] * fg[0]
    wext[3:] = fg
    e = _fault_level(pb.fault_base, pb.fault_amp, pb.fault_period, t)
    ds = math.sin(TWO_PI * t / pb.dist_period)
    drag = pb.drag
    for i in range(6):
        E = _efficiency(pb.fault_mask[i], pb.fault_start, t, e)
        out[i] = (adT[i] + (wext[i] - drag * xi[i])) / Id[i] + pb.dist_amp[i] * ds + (E / Id[i]) * u[i]


@njit
def _dexpinv(th, eta, out, tmp):
    """eta + 1/2 ad_th eta + 1/12 ad_th^2 eta (model.dexpinv_se3_apply); tmp (12,) scratch."""
    a1 = tmp[0:6]
    a2 = tmp[6:12]
    ad_apply_into(th, eta, a1)
    ad_apply_into(th, a1, a2)
    for i in range(6):
        out[i] = eta[i] + 0.5 * a1[i] + a2[i] / 12.0


@njit
def _rkmk4_body(t, h, substeps, g, xi, u, pb):
    """model.step_rkmk4 for one body (BodyParams pb), in place on g (4, 4) and xi (6,)."""
    hs = h / substeps
    a = np.empty((4, 6))
    k = np.empty((4, 6))
    ex = np.empty((3, 4))
    gst = np.empty((3, 4))
    th = np.empty(6)
    xs = np.empty(6)
    tmp = np.empty(21)
    g_old = np.empty((3, 4))
    for s in range(substeps):
        ts = t + s * hs
        gb = g[:3, :]
        _accel(ts, gb[:, :3], xi, u, pb, a[0], tmp)
        k[0] = xi
        for st in range(3):
            c_k = 1.0 if st == 2 else 0.5
            for i in range(6):
                th[i] = c_k * hs * k[st, i]
                xs[i] = xi[i] + c_k * hs * a[st, i]
            exp_se3_elems_into(th[0], th[1], th[2], th[3], th[4], th[5], ex)
            mul_pose_into(gb, ex, gst)
            _accel(ts + c_k * hs, gst[:, :3], xs, u, pb, a[st + 1], tmp)
            _dexpinv(th, xs, k[st + 1], tmp)
        for i in range(6):
            th[i] = hs / 6.0 * (k[0, i] + 2 * k[1, i] + 2 * k[2, i] + k[3, i])
        exp_se3_elems_into(th[0], th[1], th[2], th[3], th[4], th[5], ex)
        g_old[:, :] = gb
        mul_pose_into(g_old, ex, g[:3, :])
        for i in range(6):
            xi[i] = xi[i] + hs / 6.0 * (a[0, i] + 2 * a[1, i] + 2 * a[2, i] + a[3, i])


# The plant entry points spell PlantParams' fields as parameters (star-args typing costs ~2 us a call
# more than plain parameters, measured on 13 arguments); they are packed back into the record at once.

@njit
def rkmk4_serial(t, h, substeps, g, xi, u, inertia_diag, inertia_osc, inertia_period, gravity, com, drag, dist_amp,
                 dist_period, fault_mask, fault_start, fault_base, fault_amp, fault_period):
    """model.step_rkmk4 for every body, in place on g (B, 4, 4) and xi (B, 6); then *PlantParams."""
    P = PlantParams(inertia_diag, inertia_osc, inertia_period, gravity, com, drag, dist_amp, dist_period, fault_mask,
                    fault_start, fault_base, fault_amp, fault_period)
    for b in range(g.shape[0]):
        _rkmk4_body(t, h, substeps, g[b], xi[b], u[b], _body(P, b))


@njit_parallel
def rkmk4_parallel(t, h, substeps, g, xi, u, inertia_diag, inertia_osc, inertia_period, gravity, com, drag,
                   dist_amp, dist_period, fault_mask, fault_start, fault_base, fault_amp, fault_period):
    """rkmk4_serial with the bodies spread over threads (same per-body code, same numbers)."""
    P = PlantParams(inertia_diag, inertia_osc, inertia_period, gravity, com, drag, dist_amp, dist_period, fault_mask,
                    fault_start, fault_base, fault_amp, fault_period)
    for j in prange(g.shape[0]):
        b = np.int64(j)                  # prange counts in uint64: as int64 the serial per-body code is reused
        _rkmk4_body(t, h, substeps, g[b], xi[b], u[b], _body(P, b))


def rkmk4_se3(t, h, substeps, g, xi, u, P, parallel=None):
    """The RKMK4 step for every body; large teams take the threaded driver (``parallel`` forces it)."""
    parallel = g.shape[0] >= PARALLEL_MIN_AGENTS if parallel is None else parallel
    (rkmk4_parallel if parallel else rkmk4_serial)(t, h, substeps, g, xi, u, *P)


# --- the model-based law (controller.model_based_control) ----------------------------------------

def model_control_se3(t, g, xi, g_d, xi_d, dxi_d, P, law, u_out, accel_out):
    """controller.model_based_control (eq. ustar1 with a known model) for every body, and the
    resulting acceleration xi'(t) under that u (the leader publishes it as /leader/accel)."""
    _model_control(t, g, xi, g_d, xi_d, dxi_d, u_out, accel_out, *P, *law)


@njit
def _model_control(t, g, xi, g_d, xi_d, dxi_d, u_out, accel_out, inertia_diag, inertia_osc, inertia_period, gravity,
                   com, drag, dist_amp, dist_period, fault_mask, fault_start, fault_base, fault_amp, fault_period,
                   kp, A, A_inv, chi, K):
    """model_control_se3 with the fields of PlantParams and NominalLaw spelled out (see rkmk4_serial)."""
    P = PlantParams(inertia_diag, inertia_osc, inertia_period, gravity, com, drag, dist_amp, dist_period, fault_mask,
                    fault_start, fault_base, fault_amp, fault_period)
    law = NominalLaw(kp, A, A_inv, chi, K)
    g_tilde = np.empty((3, 4))
    xi_tilde = np.empty(6)
    drift = np.empty(6)
    dps = np.empty(6)
    zero = np.zeros(6)
    ad_x = np.empty(6)
    xd = np.empty(6)
    dxd = np.empty(6)
    Ax = np.empty(6)
    tmp = np.empty(21)
    for b in range(g.shape[0]):
        _tracking_error(g[b, :3, :], xi[b], g_d[b, :3, :], xi_d[b], g_tilde, xi_tilde)   # eqs. conferr, velerr
        pb = _body(P, b)
        _accel(t, g[b, :3, :3], xi[b], zero, pb, drift, tmp)        # model drift: xi' at u = 0
        Ad_inv_apply_into(g_tilde, xi_d[b], xd)                     # Ad_{g~^-1} xi_d
        Ad_inv_apply_into(g_tilde, dxi_d[b], dxd)                   # Ad_{g~^-1} dxi_d
        ad_apply_into(xi_tilde, xd, ad_x)                           # ad_{xi~} Ad_{g~^-1} xi_d
        _dpsi(g_tilde, law.chi, law.K, dps)
        _mv(law.A, xi_tilde, Ax)                                    # A xi~
        s = _inertia_shift(pb.inertia_osc, pb.inertia_period, t)
        e = _fault_level(pb.fault_base, pb.fault_amp, pb.fault_period, t)
        for i in range(6):
            tau = drift[i] + (ad_x[i] - dxd[i])
            v = -tau - Ax[i] - law.kp * dps[i]
            E = _efficiency(pb.fault_mask[i], pb.fault_start, t, e)
            u_out[b, i] = v / (E / (pb.inertia_diag[i] + s))            # u = B^-1 v, B = I^-1 E
        _accel(t, g[b, :3, :3], xi[b], u_out[b], pb, accel_out[b], tmp)


# --- metrics (metrics.Formation, metrics.error_norms, metrics.MetricsAccumulator) ----------------

@njit
def formation_desired(g0, xi0, dxi0, offsets, Ad_inv, g_d, xi_d, dxi_d):
    """metrics.Formation.desired: g_d = g0 g_bar, xi_d = Ad_{g_bar^-1} xi0, dxi_d likewise."""
    for b in range(offsets.shape[0]):
        mul_pose_into(g0[:3, :], offsets[b, :3, :], g_d[b, :3, :])
        g_d[b, 3, 0], g_d[b, 3, 1], g_d[b, 3, 2], g_d[b, 3, 3] = 0.0, 0.0, 0.0, 1.0
        for i in range(6):
            a1 = 0.0
            a2 = 0.0
            for j in range(6):
                a1 += Ad_inv[b, i, j] * xi0[j]
                a2 += Ad_inv[b, i, j] * dxi0[j]
            xi_d[b, i] = a1
            dxi_d[b, i] = a2


@njit
def error_norms_into(g, xi, g_d, xi_d, out):
    """metrics.error_norms: out[b] = |p~| [m], angle(R~) [rad], |v~| [m/s]."""
    g_tilde = np.empty((3, 4))
    xi_tilde = np.empty(6)
    for b in range(g.shape[0]):
        _tracking_error(g[b, :3, :], xi[b], g_d[b, :3, :], xi_d[b], g_tilde, xi_tilde)
        _error_norms(g_tilde, xi_tilde, out[b])


@njit
def accumulate_metrics(t, settle_time, diverge_pos_err, norms, u, pos_max, pos_sq, rot_max, vel_sq, u_max, diverged):
    """metrics.MetricsAccumulator.update_norms for one sample; returns whether it was in the window."""
    settled = t >= settle_time - 1e-12
    for b in range(norms.shape[0]):
        pos, rot, vel = norms[b, 0], norms[b, 1], norms[b, 2]
        ok = math.isfinite(pos) and math.isfinite(vel) and pos <= diverge_pos_err
        um = 0.0
        for i in range(u.shape[1]):
            if not math.isfinite(u[b, i]):
                ok = False
            else:
                um = max(um, abs(u[b, i]))
        if not ok:
            diverged[b] = True
        u_max[b] = max(u_max[b], um)
        if settled:
            if math.isfinite(pos):
                pos_max[b] = max(pos_max[b], pos)
                pos_sq[b] += pos * pos
            else:
                pos_sq[b] = np.inf
            if math.isfinite(rot):
                rot_max[b] = max(rot_max[b], rot)
            vel_sq[b] += vel * vel if math.isfinite(vel) else np.inf
    return settled


def announce_compile():
    """Say on stderr (once per process) when these kernels compile now rather than load from cache."""
    _announce(nn_step_serial, rkmk4_serial, _model_control, error_norms_into)


# the entry points slice the splatted records at these lengths
assert (len(PlantParams._fields), len(NominalLaw._fields), len(NNRates._fields), len(NNState._fields)) == (13, 5, 9, 6)
