"""Every analytic derivative against finite differences at random, non-symmetric points."""
import numpy as np
import pytest
from support import spd

from geonn_ros.error_functions import SE3ErrorFunction, SO3ErrorFunction
from geonn_ros.groups import SE3, SO3, left_jacobian_numeric


def random_points(seed, count=6):
    rng = np.random.default_rng(seed)
    Gamma, K = spd(rng, 3), spd(rng, 3)
    pts = [SE3.exp(rng.normal(scale=1.2, size=6)) for _ in range(count)]
    return SE3ErrorFunction(Gamma, K), pts


@pytest.mark.parametrize('seed', range(4))
@pytest.mark.parametrize('ambient', [True, False])
def test_se3_dpsi_matches_finite_differences(seed, ambient):
    ef, pts = random_points(seed)
    for g in pts:
        num = left_jacobian_numeric(ef.psi, SE3, g, eps=1e-6, ambient=ambient)
        assert np.allclose(ef.dpsi(g), num, atol=1e-7, rtol=1e-7)


@pytest.mark.parametrize('seed', range(4))
def test_se3_hessian_matches_finite_differences(seed):
    ef, pts = random_points(seed)
    for g in pts:
        num = left_jacobian_numeric(ef.dpsi, SE3, g, eps=1e-6, ambient=False)
        assert np.allclose(ef.hess(g), num, atol=1e-6, rtol=1e-6)


def test_printed_hessian_is_wrong_where_chi_R_is_not_symmetric():
    """The erratum (docs/DESIGN.md section 2.3): the paper's 1/2 (tr(chi R) I - chi R) fails at generic points."""
    ef, pts = random_points(11, count=1)
    g = pts[0]
    chiR = ef.chi @ g[:3, :3]
    assert not np.allclose(chiR, chiR.T)
    printed = 0.5 * (np.trace(chiR) * np.eye(3) - chiR)
    num = left_jacobian_numeric(ef.dpsi, SE3, g, eps=1e-6, ambient=False)[:3, :3]
    assert np.abs(printed - num).max() > 1e-3
    assert np.allclose(ef.hess(g)[:3, :3], num, atol=1e-6)


def test_se3_psi_properties():
    ef, pts = random_points(5)
    assert ef.psi(np.eye(4)) == 0.0 and np.allclose(ef.dpsi(np.eye(4)), 0)
    H0 = ef.hess(np.eye(4))
    assert np.allclose(H0, H0.T) and np.all(np.linalg.eigvalsh(H0) > 0)
    for g in pts:
        assert ef.psi(g) > 0
    batch = np.stack(pts)
    assert np.allclose(ef.dpsi(batch), np.stack([ef.dpsi(g) for g in pts]))
    assert np.allclose(ef.hess(batch), np.stack([ef.hess(g) for g in pts]))


@pytest.mark.parametrize('seed', range(4))
def test_so3_derivatives_match_finite_differences(seed):
    rng = np.random.default_rng(100 + seed)
    ef = SO3ErrorFunction(spd(rng, 3))
    for _ in range(6):
        R = SO3.exp(rng.normal(scale=1.2, size=3))
        assert np.allclose(ef.dpsi(R), left_jacobian_numeric(ef.psi, SO3, R), atol=1e-7)
        assert np.allclose(ef.hess(R), left_jacobian_numeric(ef.dpsi, SO3, R, ambient=False), atol=1e-6)
