"""The matrix Lie group interface and a generic implementation from a Lie algebra basis.

Every method takes arrays with arbitrary leading batch axes: a group element is ``(..., N, N)``,
a tangent vector ``(..., n)``.
"""
from __future__ import annotations

import numpy as np


class MatrixLieGroup:
    """An n-dimensional matrix Lie group G in R^{N x N}.

    Subclasses provide closed forms; :class:`GenericMatrixLieGroup` provides the generic path.
    """

    n: int  #: dimension of the group (length of a tangent vector)
    N: int  #: matrices are N x N

    def hat(self, xi):
        raise NotImplementedError

    def vee(self, X):
        raise NotImplementedError

    def exp(self, xi):
        raise NotImplementedError

    def log(self, g):
        raise NotImplementedError

    def inv(self, g):
        return np.linalg.inv(g)

    def Ad(self, g):
        """Matrix of Ad_g: Ad_g xi = (g xi^ g^-1)^vee, shape (..., n, n)."""
        raise NotImplementedError

    def ad(self, xi):
        """Matrix of ad_xi: ad_xi eta = [xi^, eta^]^vee, shape (..., n, n)."""
        raise NotImplementedError

    def identity(self, batch=()):
        return np.broadcast_to(np.eye(self.N), tuple(batch) + (self.N, self.N)).copy()

    def nn_features(self, g):
        """Non-constant entries of g, column-major (breve of the free block), shape (..., k)."""
        raise NotImplementedError

    def nn_feature_count(self) -> int:
        return self.nn_features(np.eye(self.N)).shape[-1]


class GenericMatrixLieGroup(MatrixLieGroup):
    """A matrix Lie group given only by a basis {E_i} of its Lie algebra.

    exp and log go through ``scipy.linalg.expm`` / ``logm``; Ad and ad are assembled from the
    basis. Slow, but it makes the controller's code path group-agnostic and serves as a
    reference for the closed forms.
    """

    def __init__(self, basis, features=None):
        basis = np.asarray(basis, dtype=float)
        self.n = basis.shape[0]
        self.N = basis.shape[1]
        self.basis = basis
        self._vee = np.linalg.pinv(basis.reshape(self.n, -1).T)   # (n, N*N): least-squares vee
        self._features = features                          # index array into breve(g), or None

    def hat(self, xi):
        return np.einsum('...i,ijk->...jk', xi, self.basis)

    def vee(self, X):
        X = np.asarray(X, dtype=float)
        return X.reshape(X.shape[:-2] + (-1,)) @ self._vee.T

    def exp(self, xi):
        import scipy.linalg  # here: 0.4 s of every node's start-up, for the generic path only
        X = self.hat(np.asarray(xi, dtype=float))
        out = np.empty_like(X)
        for idx in np.ndindex(X.shape[:-2]):
            out[idx] = scipy.linalg.expm(X[idx])
        return out

    def log(self, g):
        import scipy.linalg
        out = np.empty_like(np.asarray(g, dtype=float))
        for idx in np.ndindex(out.shape[:-2]):
            out[idx] = np.real(scipy.linalg.logm(g[idx]))
        return self.vee(out)

    def Ad(self, g):
        gi = np.linalg.inv(g)
        cols = [self.vee(g @ E @ gi) for E in self.basis]
        return np.stack(cols, axis=-1)

    def ad(self, xi):
        X = self.hat(xi)
        cols = [self.vee(X @ E - E @ X) for E in self.basis]
        return np.stack(cols, axis=-1)

    def nn_features(self, g):
        flat = np.swapaxes(g, -1, -2).reshape(g.shape[:-2] + (-1,))
        return flat if self._features is None else flat[..., self._features]


def left_jacobian_numeric(f, group: MatrixLieGroup, g, eps=1e-6, ambient=True):
    """D^L_g f by the paper's Proposition 1 (eq. derf), by central differences.

    Column i is d/de f(g + e g E_i) (``ambient=True``, the ambient directional derivative) or
    d/de f(g exp(e E_i)) (``ambient=False``). ``f`` maps one (N, N) matrix to an array; the
    result has shape ``f(g).shape + (n,)``. A numerical reference, not for hot paths.
    """
    g = np.asarray(g, dtype=float)
    cols = []
    for i in range(group.n):
        eta = np.zeros(group.n)
        eta[i] = 1.0
        if ambient:
            d = g @ group.hat(eta)
            fp, fm = f(g + eps * d), f(g - eps * d)
        else:
            fp, fm = f(g @ group.exp(eps * eta)), f(g @ group.exp(-eps * eta))
        cols.append((np.asarray(fp) - np.asarray(fm)) / (2 * eps))
    return np.stack(cols, axis=-1)
