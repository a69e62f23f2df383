"""Optional compiled kernels (numba) for the SE(3) NN controller step and the RKMK4 plant step.

The numpy code in controller.py / model.py is the reference; these kernels follow it line by
line (same equations, same order of updates) and the tests check they give the same numbers.
Used when numba is installed and the group is SE(3); ``GEONN_ROS_BACKEND=numpy`` disables them.
"""
from __future__ import annotations

import math
import os
import warnings

import numpy as np

try:                                   # pragma: no cover - depends on the install
    import numba
    from numba.core.errors import NumbaPerformanceWarning
    warnings.filterwarnings('ignore', category=NumbaPerformanceWarning)   # 3x3 products on views
    HAVE_NUMBA = os.environ.get('GEONN_ROS_BACKEND', 'auto') != 'numpy'
except ImportError:                    # pragma: no cover
    numba = None
    HAVE_NUMBA = False


def _njit(f):
    return numba.njit(cache=True, fastmath=False, nogil=True)(f) if numba is not None else f


@_njit
def _exp_se3_into(w0, w1, w2, v0, v1, v2, out):
    """out[:3,:4] = exp([w; v]^) top block (same closed form and Taylor branch as groups.so3)."""
    t2 = w0 * w0 + w1 * w1 + w2 * w2
    th = math.sqrt(t2)
    if th < 1e-4:
        A = 1 - t2 / 6 + t2 * t2 / 120
        B = 0.5 - t2 / 24 + t2 * t2 / 720
        C = 1 / 6 - t2 / 120 + t2 * t2 / 5040
    else:
        A = math.sin(th) / th
        B = (1 - math.cos(th)) / th ** 2
        C = (th - math.sin(th)) / th ** 3
    S = np.empty((3, 3))
    S[0, 0], S[0, 1], S[0, 2] = 0.0, -w2, w1
    S[1, 0], S[1, 1], S[1, 2] = w2, 0.0, -w0
    S[2, 0], S[2, 1], S[2, 2] = -w1, w0, 0.0
    S2 = S @ S
    v = np.array([v0, v1, v2])
    for i in range(3):
        acc = 0.0
        for j in range(3):
            e = 1.0 if i == j else 0.0
            out[i, j] = e + A * S[i, j] + B * S2[i, j]
            acc += (e + B * S[i, j] + C * S2[i, j]) * v[j]
        out[i, 3] = acc


@_njit
def _mul_pose(a, b, out):
    """out = a b for poses stored as (3, 4) top blocks (out may not alias)."""
    for i in range(3):
        for j in range(4):
            s = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
            out[i, j] = s + (a[i, 3] if j == 3 else 0.0)


@_njit
def _inv_mul_pose(a, b, out):
    """out = a^-1 b for (3, 4) top blocks."""
    for i in range(3):
        for j in range(4):
            s = a[0, i] * b[0, j] + a[1, i] * b[1, j] + a[2, i] * b[2, j]
            if j == 3:
                s -= a[0, i] * a[0, 3] + a[1, i] * a[1, 3] + a[2, i] * a[2, 3]
            out[i, j] = s


@_njit
def _dpsi(g, chi, K, out):
    """d^L psi = [sk(chi R)^vee ; R^T K p] (error_functions.SE3ErrorFunction.dpsi)."""
    chiR = chi @ g[:, :3]
    out[0] = 0.5 * (chiR[2, 1] - chiR[1, 2])
    out[1] = 0.5 * (chiR[0, 2] - chiR[2, 0])
    out[2] = 0.5 * (chiR[1, 0] - chiR[0, 1])
    Kp = K @ g[:, 3]
    for i in range(3):
        out[3 + i] = g[0, i] * Kp[0] + g[1, i] * Kp[1] + g[2, i] * Kp[2]


@_njit
def _fro(a):
    """Frobenius norm of a 2-D array without temporaries."""
    acc = 0.0
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            acc += a[i, j] * a[i, j]
    return math.sqrt(acc)


@_njit
def _fro1(a):
    acc = 0.0
    for i in range(a.shape[0]):
        acc += a[i] * a[i]
    return math.sqrt(acc)


@_njit
def _tracking_error(g, xi, gd, xid, gt, xt):
    """g~ = g_d^-1 g (eq. conferr) as a (3, 4) block, xi~ = xi - Ad_{g~^-1} xi_d (eq. velerr)."""
    _inv_mul_pose(gd, g, gt)
    R = gt[:, :3]
    p = gt[:, 3]
    Rw = np.empty(3)
    Rv = np.empty(3)
    ph = np.empty(3)
    for i in range(3):
        Rw[i] = R[0, i] * xid[0] + R[1, i] * xid[1] + R[2, i] * xid[2]
        Rv[i] = R[0, i] * xid[3] + R[1, i] * xid[4] + R[2, i] * xid[5]
        ph[i] = -(R[0, i] * p[0] + R[1, i] * p[1] + R[2, i] * p[2])
    xt[0] = xi[0] - Rw[0]
    xt[1] = xi[1] - Rw[1]
    xt[2] = xi[2] - Rw[2]
    xt[3] = xi[3] - ((ph[1] * Rw[2] - ph[2] * Rw[1]) + Rv[0])
    xt[4] = xi[4] - ((ph[2] * Rw[0] - ph[0] * Rw[2]) + Rv[1])
    xt[5] = xi[5] - ((ph[0] * Rw[1] - ph[1] * Rw[0]) + Rv[2])


@_njit
def _hess(g, chi, K, H):
    """H^L psi at g (erratum form, docs/DESIGN.md section 2.3), written into H (6, 6)."""
    R = g[:, :3]
    p = g[:, 3]
    chiR = chi @ R
    tr = chiR[0, 0] + chiR[1, 1] + chiR[2, 2]
    KR = K @ R
    Kp = K @ p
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
    return 0.5 * ((chi[0, 0] + chi[1, 1] + chi[2, 2]) - tr) + 0.5 * (p[0] * Kp[0] + p[1] * Kp[1] + p[2] * Kp[2])


@_njit
def _nn_agent(W, V, G, gs, xs, first, g, xi, gd, xid, dxid, chi, K, A, A_inv, sp, u_out, mon_out):
    """NNController.step for one agent (eqs. w3, v3, gradwg1, ideal-error-dynamics), in place.

    W (6,m), V (m,M), G = grad^L_W g~ (6,6m), gs = g* (4,4), xs = xi* (6,), first (1,) bool;
    g/gd (4,4), xi/xid/dxid (6,). sp = [kp, varsigma, rho1, rho2, gamma1, gamma2, alpha1, alpha2, dt,
    learn_first]. Out: u_out (6,), mon_out (4,) = ||W||, ||V||, psi(g~), ||xi~ - xi*|| before the update.
    Each of G and V is swept twice (a read pass, then the update), the memory-bound minimum.
    """
    kp, varsigma, rho1, rho2, gamma1, gamma2, alpha1, alpha2, dt = (sp[0], sp[1], sp[2], sp[3], sp[4],
                                                                   sp[5], sp[6], sp[7], sp[8])
    n, m = W.shape
    M = V.shape[1]
    gt = np.empty((3, 4))
    bg = np.empty((3, 4))
    ex = np.empty((3, 4))
    gnew = np.empty((3, 4))
    xt = np.empty(6)
    x = np.empty(M)
    d_bg = np.empty(6)
    d_s = np.empty(6)
    H = np.empty((6, 6))
    L = np.empty((6, 6))
    adm = np.zeros((6, 6))
    sig = np.empty(m)
    HtXi = np.empty(6 * m)
    Gtd = np.empty(6 * m)
    col = np.empty(6)
    c1 = rho1 * alpha1 / varsigma
    c2 = kp * rho1 * alpha1
    c3 = rho1 * alpha2
    _tracking_error(g[:3, :], xi, gd[:3, :], xid, gt, xt)           # eqs. conferr, velerr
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
    for j in range(m):                                              # sigma = tanh(V x), and ||V||
        acc = 0.0
        for kk in range(M):
            v = V[j, kk]
            acc += v * x[kk]
            nV2 += v * v
        sig[j] = math.tanh(acc)
    u = np.zeros(6)
    nW2 = 0.0
    for i in range(6):                                              # eq. opt-con2
        acc = 0.0
        for j in range(m):
            acc += W[i, j] * sig[j]
            nW2 += W[i, j] * W[i, j]
        u[i] = acc
    u_out[:] = u
    Xi = xt - xs
    _inv_mul_pose(gs[:3, :], gt, bg)
    _dpsi(bg, chi, K, d_bg)                                         # d^L psi at (g*)^-1 g~
    psi = _hess(gt, chi, K, H)                                      # H^L psi at g~
    HtX = np.zeros(6)
    for r in range(6):
        for q in range(6):
            HtX[r] += H[q, r] * Xi[q]
    nG2 = 0.0
    for c in range(6 * m):                                          # (H G)^T Xi = G^T (H^T Xi), G^T dpsi, ||G||
        a1 = 0.0
        a2 = 0.0
        for r in range(6):
            v = G[r, c]
            a1 += v * HtX[r]
            a2 += v * d_bg[r]
            nG2 += v * v
        HtXi[c] = a1
        Gtd[c] = a2
    nG = math.sqrt(nG2)
    nH = _fro(H)
    nXi = _fro1(Xi)
    ndb = _fro1(d_bg)
    nxt = _fro1(xt)
    mon_out[0] = math.sqrt(nW2)
    mon_out[1] = math.sqrt(nV2)
    mon_out[2] = psi
    mon_out[3] = nXi
    damping = gamma1 * (ndb * nG + nXi * (1 + kp * nH * nG))
    WtU = np.zeros(m)
    for j in range(m):
        acc = 0.0
        for i in range(6):
            acc += W[i, j] * u[i]
        WtU[j] = acc
    for i in range(n):                                              # eq. w3
        for j in range(m):
            dW = (-c1 * Xi[i] * sig[j] + c2 * HtXi[6 * j + i] - c3 * Gtd[6 * j + i] - damping * W[i, j])
            W[i, j] = W[i, j] + dt * dW
    if sp[9] != 0.0:                                                # learn, then act: u_k = W_{k+1} sigma_k
        for i in range(6):
            acc = 0.0
            for j in range(m):
                acc += W[i, j] * sig[j]
            u_out[i] = acc
    for j in range(m):                                              # eq. v3
        a = (1.0 - sig[j] ** 2) * WtU[j]
        for kk in range(M):
            V[j, kk] = V[j, kk] + dt * (-rho2 * a * x[kk] - gamma2 * nxt * V[j, kk])
    # eq. gradwg1: G' = L G + [sigma_j / varsigma A^-1]_j with L = -ad_{xi~} - kp A^-1 H
    w0, w1, w2, v0, v1, v2 = xt[0], xt[1], xt[2], xt[3], xt[4], xt[5]
    for o in (0, 3):
        adm[o + 0, o + 1], adm[o + 0, o + 2] = -w2, w1
        adm[o + 1, o + 0], adm[o + 1, o + 2] = w2, -w0
        adm[o + 2, o + 0], adm[o + 2, o + 1] = -w1, w0
    adm[3, 1], adm[3, 2] = -v2, v1
    adm[4, 0], adm[4, 2] = v2, -v0
    adm[5, 0], adm[5, 1] = -v1, v0
    for r in range(6):
        for c in range(6):
            acc = 0.0
            for q in range(6):
                acc += A_inv[r, q] * H[q, c]
            L[r, c] = -adm[r, c] - kp * acc
    for j in range(m):
        s = sig[j] / varsigma
        for c in range(6):
            cc = 6 * j + c
            for r in range(6):
                acc = 0.0
                for q in range(6):
                    acc += L[r, q] * G[q, cc]
                col[r] = acc + s * A_inv[r, c]
            for r in range(6):
                G[r, cc] = G[r, cc] + dt * col[r]
    _dpsi(gs[:3, :], chi, K, d_s)
    dxs = -(A @ xs) - kp * d_s                                      # eq. ideal-error-dynamicsm2
    _exp_se3_into(dt * xs[0], dt * xs[1], dt * xs[2], dt * xs[3], dt * xs[4], dt * xs[5], ex)
    _mul_pose(gs[:3, :], ex, gnew)                                  # eq. ideal-error-dynamicsm1
    gs[:3, :] = gnew
    for i in range(6):
        xs[i] = xs[i] + dt * dxs[i]


@_njit
def nn_step_se3(W, V, G, gs, xs, first, g, xi, gd, xid, dxid, chi, K, A, A_inv, sp, u_out, mon_out):
    """One NNController.step for every agent b: arrays with a leading agent axis (see _nn_agent)."""
    for b in range(W.shape[0]):
        _nn_agent(W[b], V[b], G[b], gs[b], xs[b], first[b:b + 1], g[b], xi[b], gd[b], xid[b], dxid[b],
                  chi, K, A, A_inv, sp, u_out[b], mon_out[b])


def _prange_driver():
    if numba is None:
        return nn_step_se3

    @numba.njit(cache=True, parallel=True, nogil=True)
    def nn_step_se3_parallel(W, V, G, gs, xs, first, g, xi, gd, xid, dxid, chi, K, A, A_inv, sp, u_out, mon_out):
        """nn_step_se3 with the agents spread over threads (same per-agent code, same numbers)."""
        for b in numba.prange(W.shape[0]):
            _nn_agent(W[b], V[b], G[b], gs[b], xs[b], first[b:b + 1], g[b], xi[b], gd[b], xid[b], dxid[b],
                      chi, K, A, A_inv, sp, u_out[b], mon_out[b])
    return nn_step_se3_parallel


nn_step_se3_parallel = _prange_driver()
# Teams this large use the prange drivers (below, the thread hand-off costs more than it saves);
# GEONN_ROS_PARALLEL=0 keeps every kernel on one thread (shared or busy machines).
PARALLEL_MIN_AGENTS = 16 if os.environ.get('GEONN_ROS_PARALLEL', '1') != '0' else 1 << 62


@_njit
def _accel(t, R, xi, u, inertia_diag, inertia_osc, inertia_period, gravity, com, drag, dist_amp,
           dist_period, fault_mask, fault_start, fault_base, fault_amp, fault_period, out):
    """model.RigidBodyModel.accel for one body b (index folded into the 1-D arguments)."""
    two_pi = 2.0 * np.pi
    s = inertia_osc * math.sin(two_pi * t / inertia_period)
    Id = np.empty(6)
    for i in range(6):
        Id[i] = inertia_diag[i] + s
    fg = np.empty(3)
    for i in range(3):
        fg[i] = Id[3] * (R[0, i] * gravity[0] + R[1, i] * gravity[1] + R[2, i] * gravity[2])
    mw = Id[:3] * xi[:3]
    mv = Id[3:] * xi[3:]
    w = xi[:3]
    v = xi[3:]
    adT = np.empty(6)
    adT[0] = (mw[1] * w[2] - mw[2] * w[1]) + (mv[1] * v[2] - mv[2] * v[1])
    adT[1] = (mw[2] * w[0] - mw[0] * w[2]) + (mv[2] * v[0] - mv[0] * v[2])
    adT[2] = (mw[0] * w[1] - mw[1] * w[0]) + (mv[0] * v[1] - mv[1] * v[0])
    adT[3] = mv[1] * w[2] - mv[2] * w[1]
    adT[4] = mv[2] * w[0] - mv[0] * w[2]
    adT[5] = mv[0] * w[1] - mv[1] * w[0]
    wext = np.empty(6)
    wext[0] = com[1] * fg[2] - com[2] * fg[1]
    wext[1] = com[2] * fg[0] - com[0] * fg[2]
    wext[2] = com[0] * fg[1] - com[1] * fg[0]
    wext[3:] = fg
    e = fault_base + fault_amp * math.sin(two_pi * t / fault_period) ** 2
    ds = math.sin(two_pi * t / dist_period)
    for i in range(6):
        E = e if (fault_mask[i] and t > fault_start) else 1.0
        out[i] = (adT[i] + (wext[i] - drag * xi[i])) / Id[i] + dist_amp[i] * ds + (E / Id[i]) * u[i]


@_njit
def _ad_into(th, src, dst):
    """dst = ad_th src (model._ad_apply)."""
    w, v = th[:3], th[3:]
    dst[0] = w[1] * src[2] - w[2] * src[1]
    dst[1] = w[2] * src[0] - w[0] * src[2]
    dst[2] = w[0] * src[1] - w[1] * src[0]
    dst[3] = (w[1] * src[5] - w[2] * src[4]) + (v[1] * src[2] - v[2] * src[1])
    dst[4] = (w[2] * src[3] - w[0] * src[5]) + (v[2] * src[0] - v[0] * src[2])
    dst[5] = (w[0] * src[4] - w[1] * src[3]) + (v[0] * src[1] - v[1] * src[0])


@_njit
def _dexpinv(th, eta, out):
    """eta + 1/2 ad_th eta + 1/12 ad_th^2 eta (model.dexpinv_se3_apply)."""
    a1 = np.empty(6)
    a2 = np.empty(6)
    _ad_into(th, eta, a1)
    _ad_into(th, a1, a2)
    for i in range(6):
        out[i] = eta[i] + 0.5 * a1[i] + a2[i] / 12.0


@_njit
def _rkmk4_body(t, h, substeps, g, xi, u, inertia_diag, inertia_osc, inertia_period, gravity, com, drag,
                dist_amp, dist_period, fault_mask, fault_start, fault_base, fault_amp, fault_period):
    """model.step_rkmk4 for one body, in place on g (4,4) and xi (6,)."""
    hs = h / substeps
    a = np.empty((4, 6))
    k = np.empty((4, 6))
    ex = np.empty((3, 4))
    gst = np.empty((3, 4))
    th = np.empty(6)
    xs = np.empty(6)
    args = (inertia_diag, inertia_osc, inertia_period, gravity, com, drag, dist_amp,
            dist_period, fault_mask, fault_start, fault_base, fault_amp, fault_period)
    for s in range(substeps):
        ts = t + s * hs
        gb = g[:3, :]
        _accel(ts, gb[:, :3], xi, u, *args, a[0])
        k[0] = xi
        for st in range(3):
            c_k = 1.0 if st == 2 else 0.5
            for i in range(6):
                th[i] = c_k * hs * k[st, i]
                xs[i] = xi[i] + c_k * hs * a[st, i]
            _exp_se3_into(th[0], th[1], th[2], th[3], th[4], th[5], ex)
            _mul_pose(gb, ex, gst)
            _accel(ts + c_k * hs, gst[:, :3], xs, u, *args, a[st + 1])
            _dexpinv(th, xs, k[st + 1])
        for i in range(6):
            th[i] = hs / 6.0 * (k[0, i] + 2 * k[1, i] + 2 * k[2, i] + k[3, i])
        _exp_se3_into(th[0], th[1], th[2], th[3], th[4], th[5], ex)
        _mul_pose(gb.copy(), ex, g[:3, :])
        for i in range(6):
            xi[i] = xi[i] + hs / 6.0 * (a[0, i] + 2 * a[1, i] + 2 * a[2, i] + a[3, i])


@_njit
def rkmk4_se3(t, h, substeps, g, xi, u, inertia_diag, inertia_osc, inertia_period, gravity, com, drag,
              dist_amp, dist_period, fault_mask, fault_start, fault_base, fault_amp, fault_period):
    """model.step_rkmk4 for every body, in place on g (B,4,4) and xi (B,6)."""
    for b in range(g.shape[0]):
        _rkmk4_body(t, h, substeps, g[b], xi[b], u[b], inertia_diag[b], inertia_osc[b], inertia_period, gravity,
                    com[b], drag[b], dist_amp[b], dist_period, fault_mask[b], fault_start[b], fault_base[b],
                    fault_amp[b], fault_period)


def _rkmk4_parallel():
    if numba is None:
        return rkmk4_se3

    @numba.njit(cache=True, parallel=True, nogil=True)
    def rkmk4_se3_parallel(t, h, substeps, g, xi, u, inertia_diag, inertia_osc, inertia_period, gravity, com, drag,
                           dist_amp, dist_period, fault_mask, fault_start, fault_base, fault_amp, fault_period):
        """rkmk4_se3 with the bodies spread over threads (same per-body code, same numbers)."""
        for b in numba.prange(g.shape[0]):
            _rkmk4_body(t, h, substeps, g[b], xi[b], u[b], inertia_diag[b], inertia_osc[b], inertia_period,
                        gravity, com[b], drag[b], dist_amp[b], dist_period, fault_mask[b], fault_start[b],
                        fault_base[b], fault_amp[b], fault_period)
    return rkmk4_se3_parallel


rkmk4_se3_parallel = _rkmk4_parallel()


@_njit
def wire_roundtrip_into(g):
    """groups.so3.wire_roundtrip_pose in place on g (B, 4, 4), bit for bit the same numbers:
    quat_from_rot, then rot_from_quat_checked (renormalize), elementwise in the same order."""
    for b in range(g.shape[0]):
        q0, q1, q2, q3 = _quat_from_rot(g[b, 0, 0], g[b, 0, 1], g[b, 0, 2], g[b, 1, 0], g[b, 1, 1], g[b, 1, 2],
                                        g[b, 2, 0], g[b, 2, 1], g[b, 2, 2])
        n = math.sqrt(((q0 * q0 + q1 * q1) + q2 * q2) + q3 * q3)     # the receiver renormalizes
        x, y, z, w = q0 / n, q1 / n, q2 / n, q3 / n
        g[b, 0, 0] = 1 - 2 * (y * y + z * z)
        g[b, 0, 1] = 2 * (x * y - z * w)
        g[b, 0, 2] = 2 * (x * z + y * w)
        g[b, 1, 0] = 2 * (x * y + z * w)
        g[b, 1, 1] = 1 - 2 * (x * x + z * z)
        g[b, 1, 2] = 2 * (y * z - x * w)
        g[b, 2, 0] = 2 * (x * z - y * w)
        g[b, 2, 1] = 2 * (y * z + x * w)
        g[b, 2, 2] = 1 - 2 * (x * x + y * y)


@_njit
def model_control_se3(t, g, xi, gd, xid, dxid, inertia_diag, inertia_osc, inertia_period, gravity, com, drag,
                      dist_amp, dist_period, fault_mask, fault_start, fault_base, fault_amp, fault_period,
                      chi, K, A, kp, u_out, accel_out):
    """controller.model_based_control (eq. ustar1 with a known model) for every body, and the
    resulting acceleration xi'(t) under that u (the leader publishes it as /leader/accel)."""
    gt = np.empty((3, 4))
    xt = np.empty(6)
    drift = np.empty(6)
    dps = np.empty(6)
    zero = np.zeros(6)
    ad_x = np.empty(6)
    for b in range(g.shape[0]):
        args = (inertia_diag[b], inertia_osc[b], inertia_period, gravity, com[b], drag[b], dist_amp[b],
                dist_period, fault_mask[b], fault_start[b], fault_base[b], fault_amp[b], fault_period)
        _tracking_error(g[b, :3, :], xi[b], gd[b, :3, :], xid[b], gt, xt)
        _accel(t, g[b, :3, :3], xi[b], zero, *args, drift)
        # Ad_{g~^-1} xi_d and Ad_{g~^-1} dxi_d, then ad_{xi~} (Ad xi_d) - Ad dxi_d
        R = gt[:, :3]
        p = gt[:, 3]
        ph = np.empty(3)
        for i in range(3):
            ph[i] = -(R[0, i] * p[0] + R[1, i] * p[1] + R[2, i] * p[2])
        xd = np.empty(6)
        dxd = np.empty(6)
        for src, dst in ((xid[b], xd), (dxid[b], dxd)):
            for i in range(3):
                dst[i] = R[0, i] * src[0] + R[1, i] * src[1] + R[2, i] * src[2]
                dst[3 + i] = R[0, i] * src[3] + R[1, i] * src[4] + R[2, i] * src[5]
            c0 = ph[1] * dst[2] - ph[2] * dst[1]
            c1 = ph[2] * dst[0] - ph[0] * dst[2]
            c2 = ph[0] * dst[1] - ph[1] * dst[0]
            dst[3] += c0
            dst[4] += c1
            dst[5] += c2
        _ad_into(xt, xd, ad_x)
        _dpsi(gt, chi, K, dps)
        Ax = A @ xt
        s = inertia_osc[b] * math.sin(2.0 * np.pi * t / inertia_period)
        e = fault_base[b] + fault_amp[b] * math.sin(2.0 * np.pi * t / fault_period) ** 2
        for i in range(6):
            tau = drift[i] + (ad_x[i] - dxd[i])
            v = -tau - Ax[i] - kp * dps[i]
            E = e if (fault_mask[b, i] and t > fault_start[b]) else 1.0
            u_out[b, i] = v / (E / (inertia_diag[b, i] + s))
        _accel(t, g[b, :3, :3], xi[b], u_out[b], *args, accel_out[b])


@_njit
def formation_desired(g0, xi0, dxi0, offsets, Ad_inv, gd, xid, dxid):
    """metrics.Formation.desired: g_d = g0 g_bar, xi_d = Ad_{g_bar^-1} xi0, dxi_d likewise."""
    for b in range(offsets.shape[0]):
        _mul_pose(g0[:3, :], offsets[b, :3, :], gd[b, :3, :])
        gd[b, 3, 0], gd[b, 3, 1], gd[b, 3, 2], gd[b, 3, 3] = 0.0, 0.0, 0.0, 1.0
        for i in range(6):
            a1 = 0.0
            a2 = 0.0
            for j in range(6):
                a1 += Ad_inv[b, i, j] * xi0[j]
                a2 += Ad_inv[b, i, j] * dxi0[j]
            xid[b, i] = a1
            dxid[b, i] = a2


@_njit
def error_norms_into(g, xi, gd, xid, out):
    """metrics.error_norms: out[b] = |p~| [m], angle(R~) [rad], |v~| [m/s]."""
    gt = np.empty((3, 4))
    xt = np.empty(6)
    for b in range(g.shape[0]):
        _tracking_error(g[b, :3, :], xi[b], gd[b, :3, :], xid[b], gt, xt)
        out[b, 0] = math.sqrt(gt[0, 3] * gt[0, 3] + gt[1, 3] * gt[1, 3] + gt[2, 3] * gt[2, 3])
        c = ((gt[0, 0] + gt[1, 1] + gt[2, 2]) - 1.0) / 2.0
        out[b, 1] = math.acos(min(1.0, max(-1.0, c)))
        out[b, 2] = math.sqrt(xt[3] * xt[3] + xt[4] * xt[4] + xt[5] * xt[5])


@_njit
def exp_se3_into(xi, g):
    """g[:3, :] = exp(xi^) top block (groups.se3.exp_se3 for one element)."""
    _exp_se3_into(xi[0], xi[1], xi[2], xi[3], xi[4], xi[5], g[:3, :])


@_njit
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


@_njit
def _quat_from_rot(r00, r01, r02, r10, r11, r12, r20, r21, r22):
    """groups.so3.quat_from_rot for one matrix, the same operations in the same order."""
    tr = r00 + r11 + r22
    k = 0
    best = r00
    if r11 > best:
        k, best = 1, r11
    if r22 > best:
        k, best = 2, r22
    if tr > best:
        k = 3
    if k == 0:
        q0, q1, q2, q3 = 1 + 2 * r00 - tr, r01 + r10, r02 + r20, r21 - r12
    elif k == 1:
        q0, q1, q2, q3 = r01 + r10, 1 + 2 * r11 - tr, r12 + r21, r02 - r20
    elif k == 2:
        q0, q1, q2, q3 = r02 + r20, r12 + r21, 1 + 2 * r22 - tr, r10 - r01
    else:
        q0, q1, q2, q3 = r21 - r12, r02 - r20, r10 - r01, 1 + tr
    n = math.sqrt(((q0 * q0 + q1 * q1) + q2 * q2) + q3 * q3)
    q0, q1, q2, q3 = q0 / n, q1 / n, q2 / n, q3 / n
    if q3 < 0:
        q0, q1, q2, q3 = -q0, -q1, -q2, -q3
    return q0, q1, q2, q3


@_njit
def quat_from_rot_into(R, q):
    q[0], q[1], q[2], q[3] = _quat_from_rot(R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2],
                                            R[2, 0], R[2, 1], R[2, 2])


@_njit
def rot_from_quat_checked_into(q, tol, R):
    """groups.so3.rot_from_quat_checked for one quaternion: 0 ok, 1 non-finite, 2 not unit (R untouched)."""
    for i in range(4):
        if not math.isfinite(q[i]):
            return 1
    n = math.sqrt(((q[0] * q[0] + q[1] * q[1]) + q[2] * q[2]) + q[3] * q[3])
    if abs(n - 1.0) > tol:
        return 2
    x, y, z, w = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - z * w)
    R[0, 2] = 2 * (x * z + y * w)
    R[1, 0] = 2 * (x * y + z * w)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - x * w)
    R[2, 0] = 2 * (x * z - y * w)
    R[2, 1] = 2 * (y * z + x * w)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    return 0
