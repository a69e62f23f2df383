"""Small helpers shared by test modules (not a test module itself: no test module imports another)."""
import numpy as np


def spd(rng, n, lo=1.0, hi=12.0):
    """A random symmetric positive-definite n x n matrix with eigenvalues in [lo, hi]."""
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return Q @ np.diag(rng.uniform(lo, hi, n)) @ Q.T
