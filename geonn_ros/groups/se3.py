"""SE(3): g = [[R, p], [0, 1]], body velocity xi = [omega; v] (angular first).

xi^ = [[omega^, v], [0, 0]], Ad_g = [[R, 0], [p^ R, R]], ad_xi = [[omega^, 0], [v^, omega^]]
(docs/DESIGN.md section 1; paper appendix SE(3)).
"""
from __future__ import annotations

import math

import numpy as np

from .. import backend
from .base import MatrixLieGroup
from .so3 import _rodrigues_coeffs, cross3, exp_so3, left_jacobian_so3, log_so3, skew, unskew


def hat_se3(xi):
    xi = np.asarray(xi, dtype=float)
    X = np.zeros(xi.shape[:-1] + (4, 4))
    X[..., :3, :3] = skew(xi[..., :3])
    X[..., :3, 3] = xi[..., 3:]
    return X


def vee_se3(X):
    return np.concatenate([unskew(X[..., :3, :3]), X[..., :3, 3]], axis=-1)


def exp_se3(xi):
    """exp(xi^) = [[exp(omega^), J_l(omega) v], [0, 1]]."""
    xi = np.asarray(xi, dtype=float)
    g = np.zeros(xi.shape[:-1] + (4, 4))
    w = xi[..., :3]
    theta = np.linalg.norm(w, axis=-1)
    A, B, C = _rodrigues_coeffs(theta)
    S = skew(w)
    S2 = S @ S
    g[..., :3, :3] = np.eye(3) + A[..., None, None] * S + B[..., None, None] * S2
    V = np.eye(3) + B[..., None, None] * S + C[..., None, None] * S2
    g[..., :3, 3] = np.einsum('...ij,...j->...i', V, xi[..., 3:])
    g[..., 3, 3] = 1.0
    return g


def log_se3(g):
    w = log_so3(g[..., :3, :3])
    Vinv = np.linalg.inv(left_jacobian_so3(w))
    v = np.einsum('...ij,...j->...i', Vinv, g[..., :3, 3])
    return np.concatenate([w, v], axis=-1)


def inv_se3(g):
    gi = np.zeros_like(np.asarray(g, dtype=float))
    Rt = np.swapaxes(g[..., :3, :3], -1, -2)
    gi[..., :3, :3] = Rt
    gi[..., :3, 3] = -np.einsum('...ij,...j->...i', Rt, g[..., :3, 3])
    gi[..., 3, 3] = 1.0
    return gi


def Ad_se3(g):
    R = g[..., :3, :3]
    out = np.zeros(g.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., 3:, :3] = skew(g[..., :3, 3]) @ R
    return out


def ad_se3(xi):
    xi = np.asarray(xi, dtype=float)
    W = skew(xi[..., :3])
    out = np.zeros(xi.shape[:-1] + (6, 6))
    out[..., :3, :3] = W
    out[..., 3:, 3:] = W
    out[..., 3:, :3] = skew(xi[..., 3:])
    return out


def ad_apply_se3(xi, eta):
    """ad_xi eta = [w x w' ; w x v' + v x w'] for xi = [w; v], eta = [w'; v'] (ad_se3(xi) @ eta)."""
    w, v = xi[..., :3], xi[..., 3:]
    we, ve = eta[..., :3], eta[..., 3:]
    return np.concatenate([cross3(w, we), cross3(w, ve) + cross3(v, we)], axis=-1)


def ad_transpose_apply_se3(xi, mu):
    """ad_xi^T mu for xi = [omega; v], mu = [mu_w; mu_v]: [mu_w x omega + mu_v x v ; mu_v x omega]."""
    w, v = xi[..., :3], xi[..., 3:]
    mw, mv = mu[..., :3], mu[..., 3:]
    return np.concatenate([cross3(mw, w) + cross3(mv, v), cross3(mv, w)], axis=-1)


def make_pose(R=None, p=None, rotvec=None):
    """A 4x4 pose from a rotation matrix or rotation vector [rad] and a position [m]."""
    g = np.eye(4)
    if rotvec is not None:
        R = exp_so3(np.asarray(rotvec, dtype=float))
    if R is not None:
        g[:3, :3] = R
    if p is not None:
        g[:3, 3] = p
    return g


class SE3Group(MatrixLieGroup):
    """SE(3) with tangent vector xi = [omega; v] (angular first)."""

    n = 6
    N = 4

    def hat(self, xi):
        return hat_se3(xi)

    def vee(self, X):
        return vee_se3(X)

    def exp(self, xi):
        return exp_se3(xi)

    def log(self, g):
        return log_se3(g)

    def inv(self, g):
        return inv_se3(g)

    def Ad(self, g):
        return Ad_se3(g)

    def ad(self, xi):
        return ad_se3(xi)

    def nn_features(self, g):
        """Top 3x4 block of g, column-major (docs/DESIGN.md section 1): 12 entries."""
        return np.swapaxes(g[..., :3, :], -1, -2).reshape(g.shape[:-2] + (12,))


SE3 = SE3Group()


# --- compiled twins of the formulas above, for the kernels in fast.py ----------------------------
# Poses are (3, 4) top blocks [R p] there; the same closed forms as the numpy code.

@backend.njit
def exp_se3_elems_into(w0, w1, w2, v0, v1, v2, out):
    """out[:3, :4] = exp([w; v]^) top block (same closed form and Taylor branch as exp_se3)."""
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


@backend.njit
def exp_se3_into(xi, g):
    """g[:3, :] = exp(xi^) top block (exp_se3 for one element)."""
    exp_se3_elems_into(xi[0], xi[1], xi[2], xi[3], xi[4], xi[5], g[:3, :])


@backend.njit
def mul_pose_into(a, b, out):
    """out = a b for poses stored as (3, 4) top blocks (out may not alias)."""
    for i in range(3):
        for j in range(4):
            s = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
            out[i, j] = s + (a[i, 3] if j == 3 else 0.0)


@backend.njit
def inv_mul_pose_into(a, b, out):
    """out = a^-1 b for (3, 4) top blocks."""
    for i in range(3):
        for j in range(4):
            s = a[0, i] * b[0, j] + a[1, i] * b[1, j] + a[2, i] * b[2, j]
            if j == 3:
                s -= a[0, i] * a[0, 3] + a[1, i] * a[1, 3] + a[2, i] * a[2, 3]
            out[i, j] = s


@backend.njit
def Ad_inv_apply_into(g, src, dst):
    """dst = Ad_{g^-1} src for g a (3, 4) top block: [R^T w ; (-R^T p) x (R^T w) + R^T v]."""
    R = g[:, :3]
    p = g[:, 3]
    for i in range(3):
        dst[i] = R[0, i] * src[0] + R[1, i] * src[1] + R[2, i] * src[2]
        dst[3 + i] = R[0, i] * src[3] + R[1, i] * src[4] + R[2, i] * src[5]
    ph0 = -(R[0, 0] * p[0] + R[1, 0] * p[1] + R[2, 0] * p[2])      # -R^T p, without a heap temporary
    ph1 = -(R[0, 1] * p[0] + R[1, 1] * p[1] + R[2, 1] * p[2])
    ph2 = -(R[0, 2] * p[0] + R[1, 2] * p[1] + R[2, 2] * p[2])
    c0 = ph1 * dst[2] - ph2 * dst[1]
    c1 = ph2 * dst[0] - ph0 * dst[2]
    c2 = ph0 * dst[1] - ph1 * dst[0]
    dst[3] += c0
    dst[4] += c1
    dst[5] += c2


@backend.njit
def ad_apply_into(xi, eta, dst):
    """dst = ad_xi eta = [w x w' ; w x v' + v x w'] (ad_se3(xi) @ eta, summed per cross product)."""
    w, v = xi[:3], xi[3:]
    dst[0] = w[1] * eta[2] - w[2] * eta[1]
    dst[1] = w[2] * eta[0] - w[0] * eta[2]
    dst[2] = w[0] * eta[1] - w[1] * eta[0]
    dst[3] = (w[1] * eta[5] - w[2] * eta[4]) + (v[1] * eta[2] - v[2] * eta[1])
    dst[4] = (w[2] * eta[3] - w[0] * eta[5]) + (v[2] * eta[0] - v[0] * eta[2])
    dst[5] = (w[0] * eta[4] - w[1] * eta[3]) + (v[0] * eta[1] - v[1] * eta[0])


@backend.njit
def ad_matrix_into(xi, out):
    """out (6, 6) = ad_se3(xi) = [[w^, 0], [v^, w^]]."""
    w0, w1, w2, v0, v1, v2 = xi[0], xi[1], xi[2], xi[3], xi[4], xi[5]
    out[:, :] = 0.0
    for o in (0, 3):
        out[o + 0, o + 1], out[o + 0, o + 2] = -w2, w1
        out[o + 1, o + 0], out[o + 1, o + 2] = w2, -w0
        out[o + 2, o + 0], out[o + 2, o + 1] = -w1, w0
    out[3, 1], out[3, 2] = -v2, v1
    out[4, 0], out[4, 2] = v2, -v0
    out[5, 0], out[5, 1] = -v1, v0
