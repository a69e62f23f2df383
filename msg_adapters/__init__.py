"""The only place ROS messages meet numpy.

Every function takes or returns numpy float64 arrays and needs no ``rclpy.init`` (message
classes import and construct without a ROS context). Conventions (docs/DESIGN.md section 1, REP-103):

- pose ``g`` (4, 4) in SE(3): body pose in the world frame, position [m], quaternion
  ``(x, y, z, w)`` as geometry_msgs orders it;
- body twist ``xi = [omega; v]`` (6,) [rad/s, m/s]: ``Twist.angular = omega``,
  ``Twist.linear = v``;
- body wrench ``u = [torque; force]`` (6,) [N m, N]: ``Wrench.torque = u[0:3]``,
  ``Wrench.force = u[3:6]``;
- body acceleration ``dxi = [d omega; d v]`` (6,) [rad/s^2, m/s^2]: ``Accel.angular``,
  ``Accel.linear``;
- time stamps as ``int`` nanoseconds (``builtin_interfaces/Time`` sec/nanosec, ``/clock``).

Validation: a non-finite number in an incoming message raises :class:`AdapterError` naming the
field; outgoing conversions refuse to build a message holding NaN or inf, so none goes on a
topic. Received orientations all take :func:`geonn_ros.groups.so3.rot_from_quat_checked`, the
same path :func:`geonn_ros.groups.so3.wire_roundtrip_pose` takes in the in-process simulator.
"""
from __future__ import annotations

import math
from numbers import Integral

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import (
    Accel,
    AccelStamped,
    Pose,
    PoseStamped,
    Twist,
    TwistStamped,
    Wrench,
    WrenchStamped,
)
from rosgraph_msgs.msg import Clock

from geonn_ros.groups.so3 import QuaternionError, quat_from_rot, rot_from_quat_checked
from geonn_ros.topics import ERROR, LEVEL_NAMES, OK, STALE, WARN
from geonn_ros.units import NS_PER_S

__all__ = [
    'DEFAULT_FRAME_ID',
    'AdapterError',
    'QuaternionAdapterError',
    'accel_to_dxi',
    'clock_to_ns',
    'diagnostic_array',
    'dxi_to_accel',
    'dxi_to_accel_stamped',
    'header_ns',
    'matrix_to_pose',
    'matrix_to_pose_stamped',
    'monitor_to_diagnostic_status',
    'ns_to_clock',
    'ns_to_stamp',
    'pose_from_parts',
    'pose_to_matrix',
    'stamp_to_ns',
    'twist_to_xi',
    'u_to_wrench',
    'u_to_wrench_stamped',
    'wrench_to_u',
    'xi_to_twist',
    'xi_to_twist_stamped',
]

DEFAULT_FRAME_ID = 'world'
_INT32_MIN, _INT32_MAX = -2 ** 31, 2 ** 31 - 1


class AdapterError(ValueError):
    """A message or array that cannot cross the ROS/numpy edge (non-finite, wrong shape, ...)."""


class QuaternionAdapterError(AdapterError, QuaternionError):
    """A received orientation that is non-finite or too far from unit norm (both error kinds)."""


# ---------------------------------------------------------------- helpers

def _checked_vector(values, n: int, what: str) -> np.ndarray:
    """``values`` as a float64 (n,) array; AdapterError naming ``what`` if wrong shape or non-finite."""
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise AdapterError(f'{what}: not a numeric array ({exc})') from None
    if arr.shape != (n,):
        raise AdapterError(f'{what}: expected shape ({n},), got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        bad = [i for i in range(n) if not math.isfinite(arr[i])]
        raise AdapterError(f'{what}: non-finite value(s) at index {bad}: {arr.tolist()}')
    return arr


def _read3(vec, what: str) -> tuple[float, float, float]:
    """(x, y, z) of a Point/Vector3, AdapterError naming ``what.x`` etc. if non-finite."""
    x, y, z = vec.x, vec.y, vec.z
    for name, val in (('x', x), ('y', y), ('z', z)):
        if not math.isfinite(val):
            raise AdapterError(f'{what}.{name} is not finite ({val})')
    return x, y, z


def _write3(vec, a: np.ndarray) -> None:
    vec.x, vec.y, vec.z = float(a[0]), float(a[1]), float(a[2])


def _pair_in(msg, plain_type, stamped_type, field: str):
    """(inner message, field path prefix) for a plain or stamped message."""
    if isinstance(msg, stamped_type):
        return getattr(msg, field), f'{stamped_type.__name__}.{field}'
    if isinstance(msg, plain_type):
        return msg, plain_type.__name__
    raise AdapterError(f'expected {plain_type.__name__} or {stamped_type.__name__}, '
                       f'got {type(msg).__name__}')


def _pair_out(msg, plain_type, stamped_type, field: str):
    """Inner message to fill: a new plain one if ``msg`` is None, else ``msg`` or ``msg.field``."""
    if msg is None:
        return plain_type(), None
    if isinstance(msg, stamped_type):
        return getattr(msg, field), msg
    if isinstance(msg, plain_type):
        return msg, msg
    raise AdapterError(f'expected {plain_type.__name__} or {stamped_type.__name__}, '
                       f'got {type(msg).__name__}')


def _fill_header(msg, stamp_ns: int, frame_id: str):
    ns_to_stamp(stamp_ns, msg.header.stamp)
    msg.header.frame_id = frame_id
    return msg


# ---------------------------------------------------------------- time

def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> int nanoseconds; AdapterError if ``nanosec`` >= 1e9."""
    if not 0 <= stamp.nanosec < NS_PER_S:
        raise AdapterError(f'Time.nanosec out of range [0, 1e9): {stamp.nanosec}')
    return stamp.sec * NS_PER_S + stamp.nanosec


def ns_to_stamp(ns: int, stamp: Time | None = None) -> Time:
    """int nanoseconds -> builtin_interfaces/Time (filled in place when ``stamp`` is given).

    Negative times are allowed (sec < 0, 0 <= nanosec < 1e9); floats are refused so that no
    rounding hides in a stamp.
    """
    if isinstance(ns, bool) or not isinstance(ns, Integral):
        raise AdapterError(f'time stamp must be an integer number of nanoseconds, got {ns!r}')
    sec, nanosec = divmod(int(ns), NS_PER_S)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise AdapterError(f'time stamp {ns} ns does not fit builtin_interfaces/Time (int32 sec)')
    if stamp is None:
        stamp = Time()
    stamp.sec, stamp.nanosec = sec, nanosec
    return stamp


def header_ns(msg) -> int:
    """Stamp of a stamped message (anything with ``header.stamp``) in int nanoseconds."""
    return stamp_to_ns(msg.header.stamp)


def clock_to_ns(msg: Clock) -> int:
    """rosgraph_msgs/Clock -> int nanoseconds."""
    return stamp_to_ns(msg.clock)


def ns_to_clock(ns: int, msg: Clock | None = None) -> Clock:
    """int nanoseconds -> rosgraph_msgs/Clock."""
    msg = Clock() if msg is None else msg
    ns_to_stamp(ns, msg.clock)
    return msg


# ---------------------------------------------------------------- pose

def pose_to_matrix(msg: Pose | PoseStamped) -> np.ndarray:
    """Pose or PoseStamped -> g (4, 4) float64 in SE(3).

    The quaternion goes through ``rot_from_quat_checked``: renormalized when near unit, else
    :class:`QuaternionAdapterError` (an AdapterError and a QuaternionError). A non-finite
    position raises :class:`AdapterError`.
    """
    pose, what = _pair_in(msg, Pose, PoseStamped, 'pose')
    p = _read3(pose.position, f'{what}.position')
    o = pose.orientation
    return pose_from_parts(p, (o.x, o.y, o.z, o.w), what)


def pose_from_parts(p, q, what: str) -> np.ndarray:
    """Checked position (3,) and quaternion (x, y, z, w) -> g (4, 4): the one path every received
    pose takes (``pose_to_matrix`` and ``cdr.pose_stamped_cdr``)."""
    q = np.array(q, dtype=np.float64)
    try:
        R = rot_from_quat_checked(q)
    except QuaternionError as exc:
        raise QuaternionAdapterError(f'{what}.orientation (x, y, z, w) = {q.tolist()}: {exc}') from None
    g = np.eye(4)
    g[:3, :3] = R
    g[:3, 3] = p
    return g


def _checked_pose_matrix(g) -> np.ndarray:
    try:
        g = np.asarray(g, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise AdapterError(f'pose: not a numeric array ({exc})') from None
    if g.shape != (4, 4):
        raise AdapterError(f'pose: expected shape (4, 4), got {g.shape}')
    if not np.all(np.isfinite(g)):
        raise AdapterError('pose: matrix has non-finite entries, refusing to publish it')
    return g


def matrix_to_pose(g, msg: Pose | PoseStamped | None = None) -> Pose | PoseStamped:
    """g (4, 4) -> Pose (new), or fills ``msg`` (Pose, or PoseStamped's pose; header untouched).

    Orientation is ``quat_from_rot(R)``, ``(x, y, z, w)`` with ``w >= 0``; the bottom row of g
    is not checked. Returns the filled message.
    """
    g = _checked_pose_matrix(g)
    pose, out = _pair_out(msg, Pose, PoseStamped, 'pose')
    q = quat_from_rot(g[:3, :3])
    if not np.all(np.isfinite(q)):
        raise AdapterError('pose: rotation block gives a non-finite quaternion, refusing to publish it')
    _write3(pose.position, g[:3, 3])
    o = pose.orientation
    o.x, o.y, o.z, o.w = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    return pose if out is None else out


def matrix_to_pose_stamped(g, stamp_ns: int, frame_id: str = DEFAULT_FRAME_ID,
                           msg: PoseStamped | None = None) -> PoseStamped:
    """g (4, 4) and a stamp [ns] -> PoseStamped in ``frame_id`` (filled in place if given)."""
    msg = PoseStamped() if msg is None else msg
    matrix_to_pose(g, msg)
    return _fill_header(msg, stamp_ns, frame_id)


# ---------------------------------------------------------------- 6-vectors

def _six_to_array(msg, plain_type, stamped_type, field, first, second) -> np.ndarray:
    inner, what = _pair_in(msg, plain_type, stamped_type, field)
    a = _read3(getattr(inner, first), f'{what}.{first}')
    b = _read3(getattr(inner, second), f'{what}.{second}')
    return np.array(a + b, dtype=np.float64)


def _array_to_six(x, msg, plain_type, stamped_type, field, first, second, what):
    x = _checked_vector(x, 6, what)
    inner, out = _pair_out(msg, plain_type, stamped_type, field)
    _write3(getattr(inner, first), x[:3])
    _write3(getattr(inner, second), x[3:])
    return inner if out is None else out


def twist_to_xi(msg: Twist | TwistStamped) -> np.ndarray:
    """Twist or TwistStamped -> xi = [omega; v] (6,) [rad/s, m/s], body frame."""
    return _six_to_array(msg, Twist, TwistStamped, 'twist', 'angular', 'linear')


def xi_to_twist(xi, msg: Twist | TwistStamped | None = None) -> Twist | TwistStamped:
    """xi = [omega; v] (6,) -> Twist (new), or fills ``msg`` (Twist, or TwistStamped's twist)."""
    return _array_to_six(xi, msg, Twist, TwistStamped, 'twist', 'angular', 'linear',
                         'twist xi = [omega; v]')


def xi_to_twist_stamped(xi, stamp_ns: int, frame_id: str = DEFAULT_FRAME_ID,
                        msg: TwistStamped | None = None) -> TwistStamped:
    """xi = [omega; v] (6,) and a stamp [ns] -> TwistStamped in ``frame_id``."""
    msg = TwistStamped() if msg is None else msg
    xi_to_twist(xi, msg)
    return _fill_header(msg, stamp_ns, frame_id)


def wrench_to_u(msg: Wrench | WrenchStamped) -> np.ndarray:
    """Wrench or WrenchStamped -> u = [torque; force] (6,) [N m, N], body frame."""
    return _six_to_array(msg, Wrench, WrenchStamped, 'wrench', 'torque', 'force')


def u_to_wrench(u, msg: Wrench | WrenchStamped | None = None) -> Wrench | WrenchStamped:
    """u = [torque; force] (6,) -> Wrench (new), or fills ``msg`` (Wrench, or WrenchStamped's)."""
    return _array_to_six(u, msg, Wrench, WrenchStamped, 'wrench', 'torque', 'force',
                         'wrench u = [torque; force]')


def u_to_wrench_stamped(u, stamp_ns: int, frame_id: str = DEFAULT_FRAME_ID,
                        msg: WrenchStamped | None = None) -> WrenchStamped:
    """u = [torque; force] (6,) and a stamp [ns] -> WrenchStamped in ``frame_id``."""
    msg = WrenchStamped() if msg is None else msg
    u_to_wrench(u, msg)
    return _fill_header(msg, stamp_ns, frame_id)


def accel_to_dxi(msg: Accel | AccelStamped) -> np.ndarray:
    """Accel or AccelStamped -> dxi = [d omega; d v] (6,) [rad/s^2, m/s^2], body frame."""
    return _six_to_array(msg, Accel, AccelStamped, 'accel', 'angular', 'linear')


def dxi_to_accel(dxi, msg: Accel | AccelStamped | None = None) -> Accel | AccelStamped:
    """dxi = [d omega; d v] (6,) -> Accel (new), or fills ``msg`` (Accel, or AccelStamped's)."""
    return _array_to_six(dxi, msg, Accel, AccelStamped, 'accel', 'angular', 'linear',
                         'accel dxi = [d omega; d v]')


def dxi_to_accel_stamped(dxi, stamp_ns: int, frame_id: str = DEFAULT_FRAME_ID,
                         msg: AccelStamped | None = None) -> AccelStamped:
    """dxi = [d omega; d v] (6,) and a stamp [ns] -> AccelStamped in ``frame_id``."""
    msg = AccelStamped() if msg is None else msg
    dxi_to_accel(dxi, msg)
    return _fill_header(msg, stamp_ns, frame_id)


# ---------------------------------------------------------------- diagnostics

_LEVELS = {OK: DiagnosticStatus.OK, WARN: DiagnosticStatus.WARN, ERROR: DiagnosticStatus.ERROR,
           STALE: DiagnosticStatus.STALE}


def _level_byte(level) -> bytes:
    if isinstance(level, str):
        level = LEVEL_NAMES.get(level.upper(), level)
    if isinstance(level, (bytes, bytearray)) and len(level) == 1:
        level = level[0]
    if isinstance(level, Integral) and int(level) in _LEVELS:
        return _LEVELS[int(level)]
    raise AdapterError(f'diagnostic level must be 0..3 (OK, WARN, ERROR, STALE), got {level!r}')


def monitor_to_diagnostic_status(name: str, hardware_id: str, level, message: str,
                                 values: dict[str, float]) -> DiagnosticStatus:
    """One DiagnosticStatus from a monitor's numbers.

    ``level``: 0..3, ``'OK'``/``'WARN'``/``'ERROR'``/``'STALE'`` or a DiagnosticStatus byte.
    ``values``: name -> float, written as ``repr(float)`` (round-trips exactly). A non-finite
    value raises AdapterError naming the key: report divergence through ``level``/``message``.
    """
    kvs = []
    for key, value in values.items():
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise AdapterError(f'diagnostic value {key!r} is not a number: {value!r}') from None
        if not math.isfinite(v):
            raise AdapterError(f'diagnostic value {key!r} is not finite ({v})')
        kvs.append(KeyValue(key=str(key), value=repr(v)))
    return DiagnosticStatus(level=_level_byte(level), name=name, message=message,
                            hardware_id=hardware_id, values=kvs)


def diagnostic_array(statuses, stamp_ns: int, frame_id: str = '') -> DiagnosticArray:
    """DiagnosticArray with header stamp [ns] holding ``statuses`` (iterable of DiagnosticStatus)."""
    msg = DiagnosticArray(status=list(statuses))
    return _fill_header(msg, stamp_ns, frame_id)


def counts_to_diagnostic_array(name: str, hardware_id: str, message: str, counts: dict[str, int],
                               stamp_ns: int) -> DiagnosticArray:
    """One DiagnosticStatus (level OK) whose key-values are ``counts`` (name -> int), in an array."""
    kvs = [KeyValue(key=str(k), value=str(int(v))) for k, v in counts.items()]
    status = DiagnosticStatus(level=_level_byte('OK'), name=name, message=message, hardware_id=hardware_id,
                              values=kvs)
    return diagnostic_array([status], stamp_ns)


def diagnostic_array_to_counts(msg: DiagnosticArray, name: str) -> dict[str, int]:
    """The key-values of the status called ``name`` as ints (inverse of counts_to_diagnostic_array)."""
    for status in msg.status:
        if status.name == name:
            try:
                return {kv.key: int(kv.value) for kv in status.values}
            except ValueError:
                raise AdapterError(f'diagnostic status {name!r}: a value is not an integer') from None
    raise AdapterError(f'no diagnostic status {name!r} in the array')
