"""Serialized (CDR) stamped messages <-> numpy, without building rclpy message objects.

The agent subscribes with ``raw=True`` and decodes its five inputs here: the same numbers, the
same validation and the same quaternion path (``pose_from_parts``) as
:func:`msg_adapters.pose_to_matrix` and friends, at a fraction of the cost of rclpy's
deserialization into Python objects. Layout (XCDR1, the rmw default): a 4-byte encapsulation
header (byte 1: 1 little endian, 0 big endian), then the fields with alignment relative to
byte 4; ``std_msgs/Header`` = int32 sec, uint32 nanosec, string frame_id (uint32 length incl. NUL).
"""
from __future__ import annotations

import math
import struct

import numpy as np

from geonn_ros.units import NS_PER_S

from . import (
    _INT32_MAX,
    _INT32_MIN,
    DEFAULT_FRAME_ID,
    AdapterError,
    _checked_pose_matrix,
    _checked_vector,
    ns_to_stamp,
    pose_from_parts,
    quat_from_rot,
)


def _header(data: bytes, what: str):
    """(byte order '<' or '>', stamp [ns], offset of the first 8-aligned field after the header)."""
    if len(data) < 16 or data[0] != 0 or data[1] not in (0, 1):
        raise AdapterError(f'{what}: not a CDR-encoded message ({len(data)} bytes)')
    bo = '<' if data[1] == 1 else '>'
    sec, nsec, n = struct.unpack_from(bo + 'iII', data, 4)
    if nsec >= NS_PER_S:
        raise AdapterError(f'{what}.header.stamp.nanosec = {nsec} is out of range')
    rel = 12 + n                                           # end of frame_id, relative to byte 4
    rel = (rel + 7) & ~7
    return bo, sec * NS_PER_S + nsec, 4 + rel


def _doubles(data: bytes, bo: str, off: int, count: int, what: str):
    if len(data) < off + 8 * count:
        raise AdapterError(f'{what}: truncated message ({len(data)} bytes)')
    return struct.unpack_from(f'{bo}{count}d', data, off)


def _finite(vals, names, what):
    for name, v in zip(names, vals):
        if not math.isfinite(v):
            raise AdapterError(f'{what}.{name} is not finite ({v})')


_POSE_NAMES = ('position.x', 'position.y', 'position.z')
_SIX = ('x', 'y', 'z')


def pose_stamped_cdr(data: bytes) -> tuple[int, np.ndarray]:
    """Serialized PoseStamped -> (stamp [ns], g (4, 4)); as ``pose_to_matrix`` (same bits)."""
    what = 'PoseStamped.pose'
    bo, stamp, off = _header(data, 'PoseStamped')
    v = _doubles(data, bo, off, 7, what)
    _finite(v[:3], _POSE_NAMES, what)
    return stamp, pose_from_parts(v[:3], v[3:], what)


def _six_stamped(data: bytes, type_name: str, field: str, first: str, second: str, swap: bool):
    what = f'{type_name}.{field}'
    bo, stamp, off = _header(data, type_name)
    v = _doubles(data, bo, off, 6, what)
    _finite(v[:3], [f'{first}.{n}' for n in _SIX], what)
    _finite(v[3:], [f'{second}.{n}' for n in _SIX], what)
    out = np.array(v[3:] + v[:3] if swap else v, dtype=np.float64)
    return stamp, out


def twist_stamped_cdr(data: bytes) -> tuple[int, np.ndarray]:
    """Serialized TwistStamped -> (stamp [ns], xi = [omega; v]); Twist stores linear first."""
    return _six_stamped(data, 'TwistStamped', 'twist', 'linear', 'angular', swap=True)


def accel_stamped_cdr(data: bytes) -> tuple[int, np.ndarray]:
    """Serialized AccelStamped -> (stamp [ns], dxi = [d omega; d v]); Accel stores linear first."""
    return _six_stamped(data, 'AccelStamped', 'accel', 'linear', 'angular', swap=True)


def wrench_stamped_cdr(data: bytes) -> tuple[int, np.ndarray]:
    """Serialized WrenchStamped -> (stamp [ns], u = [torque; force]); Wrench stores force first."""
    return _six_stamped(data, 'WrenchStamped', 'wrench', 'force', 'torque', swap=True)


def clock_cdr(data: bytes) -> int:
    """Serialized rosgraph_msgs/Clock -> int nanoseconds; as ``clock_to_ns``."""
    if len(data) < 12 or data[0] != 0 or data[1] not in (0, 1):
        raise AdapterError(f'Clock: not a CDR-encoded message ({len(data)} bytes)')
    sec, nsec = struct.unpack_from('<iI' if data[1] == 1 else '>iI', data, 4)
    if nsec >= NS_PER_S:
        raise AdapterError(f'Time.nanosec out of range [0, 1e9): {nsec}')
    return sec * NS_PER_S + nsec


def stamp_cdr(data: bytes) -> int:
    """Stamp [ns] of any serialized message that starts with a std_msgs/Header."""
    return _header(data, 'message')[1]


# --------------------------------------------------------------- numpy -> serialized (publish_raw)
# The same numbers and checks as msg_adapters.matrix_to_pose_stamped & co. (a non-finite value is
# refused, the quaternion is quat_from_rot's), laid out as rmw_fastrtps serializes them (little
# endian, XCDR1); the padding bytes are zero (Fast CDR leaves them as they were). A node publishes
# these bytes with ``Publisher.publish(bytes)``: no rclpy message object is built per message.

_ENCAPSULATION = b'\x00\x01\x00\x00'                  # CDR, little endian
_HEADERS: dict = {}                                     # frame_id -> (struct, frame bytes, padding)


def _header_struct(frame_id: str):
    got = _HEADERS.get(frame_id)
    if got is None:
        frame = frame_id.encode('utf-8') + b'\0'
        pad = (-(12 + len(frame))) % 8                  # the body's doubles align to 8 (from byte 4)
        got = _HEADERS[frame_id] = (struct.Struct(f'<iII{len(frame)}s{pad}x'), frame)
    return got


def _stamp_parts(stamp_ns) -> tuple[int, int]:
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)):
        ns_to_stamp(stamp_ns)                             # raises the message-object path's AdapterError
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise AdapterError(f'time stamp {stamp_ns} ns does not fit builtin_interfaces/Time (int32 sec)')
    return sec, nanosec


def _stamped(stamp_ns, frame_id: str, body: bytes) -> bytes:
    head, frame = _header_struct(frame_id)
    sec, nanosec = _stamp_parts(stamp_ns)
    return _ENCAPSULATION + head.pack(sec, nanosec, len(frame), frame) + body


_SEVEN = struct.Struct('<7d')
_SIX_D = struct.Struct('<6d')
_TIME = struct.Struct('<iI')


def pose_stamped_to_cdr(g, stamp_ns: int, frame_id: str = DEFAULT_FRAME_ID) -> bytes:
    """g (4, 4) and a stamp [ns] -> serialized PoseStamped (as ``matrix_to_pose_stamped``)."""
    g = _checked_pose_matrix(g)
    q = quat_from_rot(g[:3, :3])
    if not np.all(np.isfinite(q)):
        raise AdapterError('pose: rotation block gives a non-finite quaternion, refusing to publish it')
    p = g[:3, 3]
    return _stamped(stamp_ns, frame_id, _SEVEN.pack(p[0], p[1], p[2], q[0], q[1], q[2], q[3]))


def _six_cdr(x, stamp_ns, frame_id, what) -> bytes:
    """[a; b] (6,) -> the body ``b, a`` (Twist/Accel store linear first, Wrench force first)."""
    x = _checked_vector(x, 6, what)
    return _stamped(stamp_ns, frame_id, _SIX_D.pack(x[3], x[4], x[5], x[0], x[1], x[2]))


def twist_stamped_to_cdr(xi, stamp_ns: int, frame_id: str = DEFAULT_FRAME_ID) -> bytes:
    """xi = [omega; v] -> serialized TwistStamped (as ``xi_to_twist_stamped``)."""
    return _six_cdr(xi, stamp_ns, frame_id, 'twist xi = [omega; v]')


def accel_stamped_to_cdr(dxi, stamp_ns: int, frame_id: str = DEFAULT_FRAME_ID) -> bytes:
    """dxi = [d omega; d v] -> serialized AccelStamped (as ``dxi_to_accel_stamped``)."""
    return _six_cdr(dxi, stamp_ns, frame_id, 'accel dxi = [d omega; d v]')


def wrench_stamped_to_cdr(u, stamp_ns: int, frame_id: str = DEFAULT_FRAME_ID) -> bytes:
    """u = [torque; force] -> serialized WrenchStamped (as ``u_to_wrench_stamped``)."""
    return _six_cdr(u, stamp_ns, frame_id, 'wrench u = [torque; force]')


def clock_to_cdr(ns: int) -> bytes:
    """int nanoseconds -> serialized rosgraph_msgs/Clock (as ``ns_to_clock``)."""
    return _ENCAPSULATION + _TIME.pack(*_stamp_parts(ns))


def float64_multiarray_cdr(data: bytes) -> np.ndarray:
    """Serialized std_msgs/Float64MultiArray -> its ``data`` (n,) float64 (values as they are: the
    caller checks what it needs to be finite). Layout: ``layout.dim`` (label, size, stride each),
    ``layout.data_offset``, then ``data``."""
    what = 'Float64MultiArray'
    if len(data) < 16 or data[0] != 0 or data[1] not in (0, 1):
        raise AdapterError(f'{what}: not a CDR-encoded message ({len(data)} bytes)')
    bo = '<' if data[1] == 1 else '>'
    try:
        (n_dim,) = struct.unpack_from(bo + 'I', data, 4)
        rel = 4
        for _ in range(n_dim):
            (n,) = struct.unpack_from(bo + 'I', data, 4 + rel)
            rel = (rel + 4 + n + 3) & ~3                   # label, then size and stride (uint32)
            rel += 8
        rel += 4                                           # data_offset
        (count,) = struct.unpack_from(bo + 'I', data, 4 + rel)
        rel = (rel + 4 + 7) & ~7
        return np.array(struct.unpack_from(f'{bo}{count}d', data, 4 + rel), dtype=np.float64)
    except struct.error:
        raise AdapterError(f'{what}: truncated message ({len(data)} bytes)') from None
