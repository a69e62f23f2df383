"""Property-based tests of the matrix Lie groups: axioms, exp/log, Ad/ad identities."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from geonn_ros.groups import SE3, SO3, GenericMatrixLieGroup
from geonn_ros.groups.so3 import (
    QuaternionError,
    quat_from_rot,
    rot_from_quat,
    rot_from_quat_checked,
    wire_roundtrip_pose,
)

finite = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
vec6 = arrays(np.float64, 6, elements=finite)
vec3 = arrays(np.float64, 3, elements=finite)
tiny = arrays(np.float64, 6, elements=st.floats(-1e-6, 1e-6, allow_nan=False))

SE3_GENERIC = GenericMatrixLieGroup(np.stack([SE3.hat(e) for e in np.eye(6)]))
SO3_GENERIC = GenericMatrixLieGroup(np.stack([SO3.hat(e) for e in np.eye(3)]))
CASES = [(SE3, SE3_GENERIC, 6), (SO3, SO3_GENERIC, 3)]


def _within_pi(xi, n):
    w = xi[:3]
    th = np.linalg.norm(w)
    if th > np.pi - 1e-2:
        xi = xi.copy()
        xi[:3] = w / th * (np.pi - 0.5)
    return xi


@pytest.mark.parametrize('grp,gen,n', CASES)
@settings(max_examples=60, deadline=None)
@given(a=vec6, b=vec6)
def test_group_axioms_and_exp(grp, gen, n, a, b):
    a, b = a[:n], b[:n]
    g, h = grp.exp(a), grp.exp(b)
    assert np.allclose(g, gen.exp(a), atol=1e-11)              # closed form == expm
    assert np.allclose(grp.inv(g) @ g, np.eye(grp.N), atol=1e-12)
    assert np.allclose(grp.inv(g @ h), grp.inv(h) @ grp.inv(g), atol=1e-11)
    R = g[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(grp.exp(-a), grp.inv(g), atol=1e-11)


@pytest.mark.parametrize('grp,gen,n', CASES)
@settings(max_examples=60, deadline=None)
@given(a=vec6)
def test_exp_log_roundtrip(grp, gen, n, a):
    a = _within_pi(a[:n].copy(), n)
    assert np.allclose(grp.log(grp.exp(a)), a, atol=1e-9)
    g = grp.exp(a)
    assert np.allclose(grp.exp(grp.log(g)), g, atol=1e-10)


@pytest.mark.parametrize('grp,gen,n', CASES)
@settings(max_examples=40, deadline=None)
@given(a=tiny)
def test_small_angle_branches(grp, gen, n, a):
    a = a[:n]
    assert np.allclose(grp.exp(a), gen.exp(a), atol=1e-15, rtol=0)
    assert np.allclose(grp.log(grp.exp(a)), a, atol=1e-15, rtol=1e-9)


@pytest.mark.parametrize('grp,gen,n', CASES)
@settings(max_examples=60, deadline=None)
@given(a=vec6, b=vec6, c=vec6)
def test_adjoint_identities(grp, gen, n, a, b, c):
    a, b, c = a[:n], b[:n], c[:n]
    g, h = grp.exp(a), grp.exp(b)
    # Ad_g xi = (g xi^ g^-1)^vee, Ad_{gh} = Ad_g Ad_h, exp(Ad_g xi) = g exp(xi) g^-1
    assert np.allclose(grp.Ad(g) @ c, grp.vee(g @ grp.hat(c) @ grp.inv(g)), atol=1e-10)
    assert np.allclose(grp.Ad(g @ h), grp.Ad(g) @ grp.Ad(h), atol=1e-9)
    assert np.allclose(grp.exp(grp.Ad(g) @ c), g @ grp.exp(c) @ grp.inv(g), atol=1e-9)
    # ad_xi eta = [xi^, eta^]^vee, Jacobi identity, ad_{Ad_g xi} = Ad_g ad_xi Ad_g^-1
    assert np.allclose(grp.ad(a) @ b, grp.vee(grp.hat(a) @ grp.hat(b) - grp.hat(b) @ grp.hat(a)), atol=1e-10)
    jac = grp.ad(a) @ grp.ad(b) @ c + grp.ad(b) @ grp.ad(c) @ a + grp.ad(c) @ grp.ad(a) @ b
    assert np.allclose(jac, 0, atol=1e-9)
    assert np.allclose(grp.ad(grp.Ad(g) @ a), grp.Ad(g) @ grp.ad(a) @ grp.Ad(grp.inv(g)), atol=1e-8)
    assert np.allclose(gen.Ad(g), grp.Ad(g), atol=1e-10)
    assert np.allclose(gen.ad(a), grp.ad(a), atol=1e-12)
    assert np.allclose(gen.vee(grp.hat(a)), a, atol=1e-12)


def test_se3_conventions():
    """docs/DESIGN.md section 1: xi = [omega; v], Ad_g = [[R, 0], [p^ R, R]], ad = [[w^, 0], [v^, w^]]."""
    xi = np.array([0.1, -0.2, 0.3, 1.0, 2.0, 3.0])
    X = SE3.hat(xi)
    assert np.allclose(X[:3, 3], xi[3:]) and np.allclose(X[:3, :3] @ [1, 0, 0], np.cross(xi[:3], [1, 0, 0]))
    g = SE3.exp(np.array([0.3, 0.2, -0.1, 0.5, -1.0, 2.0]))
    R, p = g[:3, :3], g[:3, 3]
    Ad = SE3.Ad(g)
    assert np.allclose(Ad[:3, :3], R) and np.allclose(Ad[:3, 3:], 0) and np.allclose(Ad[3:, :3], SO3.hat(p) @ R)
    assert np.allclose(SE3.nn_features(g), g[:3, :].flatten(order='F'))


def test_batched_equals_single():
    rng = np.random.default_rng(3)
    xi = rng.normal(size=(5, 6))
    G = SE3.exp(xi)
    for i in range(5):
        assert np.array_equal(G[i], SE3.exp(xi[i]))
        assert np.array_equal(SE3.Ad(G)[i], SE3.Ad(G[i]))


def test_log_near_pi():
    for axis in np.eye(3):
        w = axis * (np.pi - 1e-7)
        assert np.allclose(SO3.exp(SO3.log(SO3.exp(w))), SO3.exp(w), atol=1e-8)
    w = np.array([1.0, 2.0, -0.5])
    w = w / np.linalg.norm(w) * np.pi
    assert np.allclose(SO3.exp(SO3.log(SO3.exp(w))), SO3.exp(w), atol=1e-8)


@settings(max_examples=80, deadline=None)
@given(a=vec3)
def test_quaternion_roundtrip(a):
    R = SO3.exp(a)
    q = quat_from_rot(R)
    assert np.isclose(np.linalg.norm(q), 1.0) and q[3] >= 0
    assert np.allclose(rot_from_quat(q), R, atol=1e-13)
    g = SE3.exp(np.r_[a, a])
    assert np.allclose(wire_roundtrip_pose(g), g, atol=1e-13)


def test_quaternion_checks():
    q = np.array([0.1, 0.2, 0.3, 0.9])
    q1 = q / np.linalg.norm(q) * (1 + 5e-4)          # near unit: renormalized
    assert np.allclose(rot_from_quat_checked(q1), rot_from_quat(q / np.linalg.norm(q)))
    with pytest.raises(QuaternionError):
        rot_from_quat_checked(q / np.linalg.norm(q) * 1.1)
    with pytest.raises(QuaternionError):
        rot_from_quat_checked(np.array([np.nan, 0, 0, 1.0]))
