"""Configuration error functions psi: G -> R>=0 with their left-trivialized derivatives.

``dpsi(g)`` is d^L_g psi as a vector (the paper's row vector, stored 1-D), ``hess(g)`` is the
left-translated Hessian H^L_g psi = D^L_g((d^L psi)^T), column i = derivative along g exp(e eta_i^).
All take batched arrays with leading axes.
"""
from __future__ import annotations

import numpy as np

from .groups.so3 import skew, unskew


def chi_from_gamma(Gamma):
    """chi = tr(Gamma)/2 I - Gamma (eq. phi_mlt)."""
    Gamma = np.asarray(Gamma, dtype=float)
    return 0.5 * np.trace(Gamma) * np.eye(3) - Gamma


def _rot_parts(chi, R):
    chiR = chi @ R
    psi_rot = 0.5 * np.trace(chi - chiR, axis1=-2, axis2=-1)          # 1/2 tr(chi (I - R))
    d_rot = unskew(chiR)                                                # sk(chi R)^vee
    tr = np.trace(chiR, axis1=-2, axis2=-1)
    # Erratum (docs/DESIGN.md section 2.3): 1/2 (tr(chi R) I - (chi R)^T), not (chi R) as printed.
    H_rot = 0.5 * (tr[..., None, None] * np.eye(3) - np.swapaxes(chiR, -1, -2))
    return psi_rot, d_rot, H_rot


class SE3ErrorFunction:
    """psi(g) = 1/2 tr(chi (I - R)) + 1/2 p^T K p on SE(3) (eq. phi_mlt), tangent [omega; v].

    Gamma, K: symmetric positive-definite 3x3. Smallest positive critical value
    Theta = lambda_min(Gamma) + tr(Gamma).
    """

    n = 6

    def __init__(self, Gamma, K):
        self.Gamma = np.array(Gamma, dtype=float)
        self.K = np.array(K, dtype=float)
        self.chi = chi_from_gamma(self.Gamma)

    @property
    def theta_crit(self) -> float:
        return float(np.linalg.eigvalsh(self.Gamma).min() + np.trace(self.Gamma))

    def psi(self, g):
        R, p = g[..., :3, :3], g[..., :3, 3]
        psi_rot = 0.5 * np.trace(self.chi - self.chi @ R, axis1=-2, axis2=-1)
        return psi_rot + 0.5 * np.einsum('...i,ij,...j->...', p, self.K, p)

    def dpsi(self, g):
        """d^L psi = [sk(chi R)^vee ; R^T K p], shape (..., 6)."""
        R, p = g[..., :3, :3], g[..., :3, 3]
        d = np.empty(g.shape[:-2] + (6,))
        d[..., :3] = unskew(self.chi @ R)
        d[..., 3:] = np.einsum('...ji,jk,...k->...i', R, self.K, p)
        return d

    def hess(self, g):
        """H^L psi = [[1/2(tr(chi R) I - (chi R)^T), 0], [(R^T K p)^, R^T K R]], (..., 6, 6)."""
        R, p = g[..., :3, :3], g[..., :3, 3]
        _, _, H_rot = _rot_parts(self.chi, R)
        Rt = np.swapaxes(R, -1, -2)
        H = np.zeros(g.shape[:-2] + (6, 6))
        H[..., :3, :3] = H_rot
        H[..., 3:, :3] = skew(np.einsum('...ij,jk,...k->...i', Rt, self.K, p))
        H[..., 3:, 3:] = Rt @ self.K @ R
        return H


class SO3ErrorFunction:
    """psi(R) = 1/2 tr(chi (I - R)) on SO(3), tangent omega."""

    n = 3

    def __init__(self, Gamma):
        self.Gamma = np.array(Gamma, dtype=float)
        self.chi = chi_from_gamma(self.Gamma)

    def psi(self, R):
        return _rot_parts(self.chi, R)[0]

    def dpsi(self, R):
        return _rot_parts(self.chi, R)[1]

    def hess(self, R):
        return _rot_parts(self.chi, R)[2]
