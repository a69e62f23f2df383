"""SO(3): rotation matrices, tangent vector omega [rad] (body frame), omega^ r = omega x r.

Closed forms follow Sophus (so3.hpp) with Taylor branches near zero angle.
"""
from __future__ import annotations

import math

import numpy as np

from .. import backend
from .base import MatrixLieGroup

_SMALL = 1e-4   # [rad] below this angle use Taylor series


_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


def cross3(a, b):
    """a x b over the last axis (np.cross is ~8x slower on small batches)."""
    return np.einsum('ijk,...j,...k->...i', _LEVI_CIVITA, a, b)


def skew(w):
    """omega^ for w of shape (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -w[..., 2], w[..., 1]
    S[..., 1, 0], S[..., 1, 2] = w[..., 2], -w[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -w[..., 1], w[..., 0]
    return S


def unskew(S):
    """(S)^vee of the skew part of S, (..., 3, 3) -> (..., 3)."""
    return 0.5 * np.stack([S[..., 2, 1] - S[..., 1, 2],
                           S[..., 0, 2] - S[..., 2, 0],
                           S[..., 1, 0] - S[..., 0, 1]], axis=-1)


def _rodrigues_coeffs(theta):
    """A = sin(t)/t, B = (1-cos t)/t^2, C = (t - sin t)/t^3 with Taylor branches."""
    t2 = theta * theta
    small = theta < _SMALL
    ts = np.where(small, 1.0, theta)
    A = np.where(small, 1 - t2 / 6 + t2 * t2 / 120, np.sin(ts) / ts)
    B = np.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - np.cos(ts)) / ts ** 2)
    C = np.where(small, 1 / 6 - t2 / 120 + t2 * t2 / 5040, (ts - np.sin(ts)) / ts ** 3)
    return A, B, C


def exp_so3(w):
    """R = exp(omega^) (Rodrigues), (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)
    A, B, _ = _rodrigues_coeffs(theta)
    S = skew(w)
    return np.eye(3) + A[..., None, None] * S + B[..., None, None] * (S @ S)


def cos_rotation_angle(R):
    """cos(theta) = (tr R - 1)/2, clipped to [-1, 1] against roundoff."""
    return np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)


def rotation_angle(R):
    """theta = arccos((tr R - 1)/2) [rad], the angle of R in [0, pi]."""
    return np.arccos(cos_rotation_angle(R))


def log_so3(R):
    """omega with exp(omega^) = R, |omega| <= pi, (..., 3, 3) -> (..., 3)."""
    R = np.asarray(R, dtype=float)
    cos_t = cos_rotation_angle(R)
    theta = np.arccos(cos_t)
    v = unskew(R)                                  # = sin(theta) * axis
    sin_t = np.sin(theta)
    small = theta < _SMALL
    near_pi = theta > np.pi - 1e-3
    safe = np.where(small | near_pi, 1.0, sin_t)
    factor = np.where(small, 1 + theta ** 2 / 6 + 7 * theta ** 4 / 360, theta / safe)
    w = factor[..., None] * v
    if np.any(near_pi):
        # near pi, sin(theta) ~ 0: axis from the symmetric part, (R + R^T)/2 - cos(t) I = (1 - cos t) a a^T
        for k in zip(*np.nonzero(np.atleast_1d(near_pi))) if R.ndim > 2 else [()]:
            Rk = R[k]
            M = (Rk + Rk.T) / 2 - cos_t[k] * np.eye(3)
            j = int(np.argmax(np.diag(M)))
            a = M[:, j] / np.linalg.norm(M[:, j])
            if np.dot(a, v[k]) < 0:
                a = -a
            w[k] = theta[k] * a
    return w


def left_jacobian_so3(w):
    """J_l(omega) = I + B omega^ + C omega^2, the V matrix of SE(3) exp."""
    theta = np.linalg.norm(w, axis=-1)
    _, B, C = _rodrigues_coeffs(theta)
    S = skew(w)
    return np.eye(3) + B[..., None, None] * S + C[..., None, None] * (S @ S)


def quat_from_rot(R):
    """Unit quaternion (x, y, z, w), w >= 0, from a rotation matrix (Shepperd's method).

    Written elementwise (no reductions) so that its compiled twin quat_from_rot_into gives the same bits.
    """
    R = np.asarray(R, dtype=float)
    if R.shape == (3, 3) and backend.compiled():  # one matrix (a message): the compiled twin, same bits
        q = np.empty(4)
        quat_from_rot_into(np.ascontiguousarray(R), q)
        return q
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    k = np.argmax(np.stack([r00, r11, r22, tr], axis=-1), axis=-1)
    cand = np.stack([
        np.stack([1 + 2 * r00 - tr, r01 + r10, r02 + r20, r21 - r12], axis=-1),
        np.stack([r01 + r10, 1 + 2 * r11 - tr, r12 + r21, r02 - r20], axis=-1),
        np.stack([r02 + r20, r12 + r21, 1 + 2 * r22 - tr, r10 - r01], axis=-1),
        np.stack([r21 - r12, r02 - r20, r10 - r01, 1 + tr], axis=-1)], axis=-2)
    q = np.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    q = q / quat_norm(q)[..., None]
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_norm(q):
    """sqrt(x^2 + y^2 + z^2 + w^2), summed left to right."""
    return np.sqrt(((q[..., 0] * q[..., 0] + q[..., 1] * q[..., 1]) + q[..., 2] * q[..., 2]) + q[..., 3] * q[..., 3])


def rot_from_quat(q):
    """Rotation matrix from a unit quaternion (x, y, z, w)."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


class SO3Group(MatrixLieGroup):
    """SO(3) with tangent vector omega [rad/s or rad], angular only."""

    n = 3
    N = 3

    def hat(self, xi):
        return skew(xi)

    def vee(self, X):
        return unskew(X)

    def exp(self, xi):
        return exp_so3(xi)

    def log(self, g):
        return log_so3(g)

    def inv(self, g):
        return np.swapaxes(g, -1, -2)

    def Ad(self, g):
        return np.array(g, dtype=float)

    def ad(self, xi):
        return skew(xi)

    def nn_features(self, g):
        return np.swapaxes(g, -1, -2).reshape(g.shape[:-2] + (9,))


SO3 = SO3Group()


QUAT_NORM_TOL = 1e-3   # |1 - |q|| above this: the quaternion is rejected, below it renormalized


class QuaternionError(ValueError):
    """A quaternion that is non-finite or too far from unit norm to be a rotation."""


def rot_from_quat_checked(q, tol=QUAT_NORM_TOL):
    """Rotation matrix from quaternion (x, y, z, w), the one path every received pose takes.

    Renormalizes when ``|1 - |q|| <= tol``, raises :class:`QuaternionError` otherwise or on
    non-finite input. The simulator sends its poses through this same function (see
    :func:`wire_roundtrip_pose`) so that it sees the numbers a ROS node sees.
    """
    q = np.asarray(q, dtype=float)
    if q.shape == (4,) and backend.compiled():    # one quaternion (a message): the compiled twin, same bits
        R = np.empty((3, 3))
        status = rot_from_quat_checked_into(q, float(tol), R)
        if status == 0:
            return R                                 # else fall through for the error message
    if not np.all(np.isfinite(q)):
        raise QuaternionError('quaternion has non-finite entries')
    norm = quat_norm(q)[..., None]
    if np.any(np.abs(norm - 1.0) > tol):
        worst = float(np.ravel(norm)[np.argmax(np.abs(np.ravel(norm) - 1.0))])
        raise QuaternionError(f'quaternion norm {worst:.6g} is not unit (tolerance {tol})')
    return rot_from_quat(q / norm)


def wire_roundtrip_pose(g):
    """g -> (p, quaternion) -> g, exactly as a PoseStamped on the wire transforms it."""
    if backend.compiled():
        out = np.array(g, dtype=float)
        wire_roundtrip_into(out.reshape(-1, 4, 4))
        return out
    out = np.array(g, dtype=float)
    out[..., :3, :3] = rot_from_quat_checked(quat_from_rot(out[..., :3, :3]))
    return out


# --- compiled twins of the quaternion formulas above (one matrix / quaternion at a time) -------
# The same operations in the same order as the numpy code, so both give the same bits.

@backend.njit
def rotation_angle_elems(r00, r11, r22):
    """rotation_angle from the diagonal of one R."""
    return math.acos(min(1.0, max(-1.0, ((r00 + r11 + r22) - 1.0) / 2.0)))


@backend.njit
def quat_norm_elems(q0, q1, q2, q3):
    """quat_norm for one quaternion."""
    return math.sqrt(((q0 * q0 + q1 * q1) + q2 * q2) + q3 * q3)


@backend.njit
def quat_from_rot_elems(r00, r01, r02, r10, r11, r12, r20, r21, r22):
    """quat_from_rot for one matrix (Shepperd's method), returns (x, y, z, w)."""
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
    n = quat_norm_elems(q0, q1, q2, q3)
    q0, q1, q2, q3 = q0 / n, q1 / n, q2 / n, q3 / n
    if q3 < 0:
        q0, q1, q2, q3 = -q0, -q1, -q2, -q3
    return q0, q1, q2, q3


@backend.njit
def rot_from_quat_elems_into(x, y, z, w, R):
    """rot_from_quat for one unit quaternion, written into R (3, 3)."""
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - z * w)
    R[0, 2] = 2 * (x * z + y * w)
    R[1, 0] = 2 * (x * y + z * w)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - x * w)
    R[2, 0] = 2 * (x * z - y * w)
    R[2, 1] = 2 * (y * z + x * w)
    R[2, 2] = 1 - 2 * (x * x + y * y)


@backend.njit
def quat_from_rot_into(R, q):
    q[0], q[1], q[2], q[3] = quat_from_rot_elems(R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2],
                                                 R[2, 0], R[2, 1], R[2, 2])


@backend.njit
def rot_from_quat_checked_into(q, tol, R):
    """rot_from_quat_checked for one quaternion: 0 ok, 1 non-finite, 2 not unit (R untouched)."""
    for i in range(4):
        if not math.isfinite(q[i]):
            return 1
    n = quat_norm_elems(q[0], q[1], q[2], q[3])
    if abs(n - 1.0) > tol:
        return 2
    rot_from_quat_elems_into(q[0] / n, q[1] / n, q[2] / n, q[3] / n, R)
    return 0


@backend.njit
def wire_roundtrip_into(g):
    """wire_roundtrip_pose in place on g (B, 4, 4): quat_from_rot, then the receiver's renormalization
    and rot_from_quat, elementwise in the same order (bit for bit the numpy numbers)."""
    for b in range(g.shape[0]):
        q0, q1, q2, q3 = quat_from_rot_elems(g[b, 0, 0], g[b, 0, 1], g[b, 0, 2], g[b, 1, 0], g[b, 1, 1],
                                             g[b, 1, 2], g[b, 2, 0], g[b, 2, 1], g[b, 2, 2])
        n = quat_norm_elems(q0, q1, q2, q3)
        rot_from_quat_elems_into(q0 / n, q1 / n, q2 / n, q3 / n, g[b, :3, :3])
