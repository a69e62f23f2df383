"""Serialized (CDR) stamped messages -> numpy, without building rclpy message objects.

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

from . import AdapterError, pose_from_parts

_NS_PER_S = 1_000_000_000


def _header(data: bytes, what: str):
    """(byte order '<' or '>', stamp [ns], offset of the first 8-aligned field after the header)."""
    if len(data) < 16 or data[0] != 0 or data[1] not in (0, 1):
        raise AdapterError(f'{what}: not a CDR-encoded message ({len(data)} bytes)')
    bo = '<' if data[1] == 1 else '>'
    sec, nsec, n = struct.unpack_from(bo + 'iII', data, 4)
    if nsec >= _NS_PER_S:
        raise AdapterError(f'{what}.header.stamp.nanosec = {nsec} is out of range')
    rel = 12 + n                                           # end of frame_id, relative to byte 4
    rel = (rel + 7) & ~7
    return bo, sec * _NS_PER_S + nsec, 4 + rel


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


def stamp_cdr(data: bytes) -> int:
    """Stamp [ns] of any serialized message that starts with a std_msgs/Header."""
    return _header(data, 'message')[1]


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
