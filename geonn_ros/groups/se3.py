"""SE(3): g = [[R, p], [0, 1]], body velocity xi = [omega; v] (angular first).

xi^ = [[omega^, v], [0, 0]], Ad_g = [[R, 0], [p^ R, R]], ad_xi = [[omega^, 0], [v^, omega^]]
(docs/DESIGN.md section 1; paper appendix SE(3)).
"""
from __future__ import annotations

import numpy as np

from .base import MatrixLieGroup
from .so3 import _rodrigues_coeffs, exp_so3, left_jacobian_so3, log_so3, skew, unskew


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
