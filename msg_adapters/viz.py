"""Visualization messages from numpy: a :class:`geonn_ros.viz.Frame` as a MarkerArray, and /tf by hand.

- :func:`frame_to_marker_array`: every body (a box), its slot (the same box, translucent), the
  leader, trails (LINE_STRIP), the line from a body to its slot, the force and the torque as
  arrows from the body's origin (world frame, ``force_scale`` m/N, ``torque_scale`` m/(N m)), a
  label. Every marker is in the ``world`` frame with its pose written out, so a viewer draws it
  with or without /tf. A body under an actuator fault (an efficiency below 1) turns red and its
  label says ``fault``.
- :func:`tf_message_cdr`: a ``tf2_msgs/msg/TFMessage`` serialized as CDR (XCDR1, little endian,
  what rmw_fastrtps writes) without the tf2_msgs package, which has no PyPI wheel; the recorder
  writes it into the MCAP with the schema text of ``geonn_ros/data/share/tf2_msgs/msg/TFMessage.msg``
  (tf2_msgs' own, with its dependencies from the installed geometry_msgs, std_msgs, builtin_interfaces).
- :class:`TfStream`: /tf from the graph's own messages (the leader's pose, the truth rows), as the
  recorder writes it into the MCAP and the live node serves it (one copy of the derivation).

Outgoing values are checked: a non-finite pose, point or scale raises :class:`AdapterError`,
so no NaN reaches a topic or a recording.
"""
from __future__ import annotations

import struct

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from geonn_ros import topics
from geonn_ros.bag.common import cdr_leading_stamp_ns
from geonn_ros.groups.so3 import quat_from_rot
from geonn_ros.viz import TfDeriver, truth_pose, truth_stamp_ns

from . import AdapterError, _checked_vector, matrix_to_pose, ns_to_stamp
from . import cdr as _cdr

#: RGBA per agent (cycled), the leader's, a faulted body's, the torque arrow's
PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.50, 0.05), (0.17, 0.63, 0.17), (0.58, 0.40, 0.74), (0.55, 0.34, 0.29),
           (0.89, 0.47, 0.76), (0.50, 0.50, 0.50), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))
LEADER_COLOR = (0.85, 0.85, 0.85)
FAULT_COLOR = (0.84, 0.15, 0.16)
TORQUE_COLOR = (0.60, 0.20, 0.80)
BODY_SIZE = (0.8, 0.5, 0.3)                          # [m] box of a body (x forward, y left, z up)
LEADER_SIZE = (1.0, 0.6, 0.35)
#: marker namespaces (with the agent id, or 0 for the leader, as the marker id)
NAMESPACES = ('leader', 'body', 'slot', 'trail', 'error', 'force', 'torque', 'label')


def agent_color(i: int) -> tuple:
    return PALETTE[(int(i) - 1) % len(PALETTE)]


def _color(rgb, a: float = 1.0) -> ColorRGBA:
    return ColorRGBA(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))


def _point(p) -> Point:
    p = _checked_vector(p, 3, 'marker point')
    return Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _marker(ns: str, mid: int, mtype: int, stamp_ns: int, rgb, alpha: float = 1.0, scale=(1.0, 1.0, 1.0),
            g=None) -> Marker:
    m = Marker(ns=ns, id=int(mid), type=mtype, action=Marker.ADD, frame_locked=False)
    ns_to_stamp(stamp_ns, m.header.stamp)
    m.header.frame_id = topics.WORLD_FRAME
    s = _checked_vector(scale, 3, f'marker {ns}/{mid} scale')
    m.scale.x, m.scale.y, m.scale.z = float(s[0]), float(s[1]), float(s[2])
    m.color = _color(rgb, alpha)
    m.lifetime = Duration(sec=0, nanosec=0)
    if g is None:
        m.pose.orientation.w = 1.0
    else:
        matrix_to_pose(g, m.pose)                       # checked: finite, a proper quaternion
    return m


def _arrow(ns: str, mid: int, stamp_ns: int, start, vector, rgb, width: float) -> Marker:
    m = _marker(ns, mid, Marker.ARROW, stamp_ns, rgb, 1.0, (width, 2.0 * width, 2.5 * width))
    start = _checked_vector(start, 3, f'{ns} arrow start')
    m.points = [_point(start), _point(start + _checked_vector(vector, 3, f'{ns} arrow'))]
    return m


def frame_to_marker_array(frame, force_scale: float = 0.05, torque_scale: float = 0.2) -> MarkerArray:
    """The markers of one :class:`geonn_ros.viz.Frame` (see the module docstring)."""
    s = frame.stamp_ns
    out = []
    if frame.leader is not None:
        out.append(_marker('leader', 0, Marker.CUBE, s, LEADER_COLOR, 0.9, LEADER_SIZE, frame.leader))
    for i, g in sorted(frame.bodies.items()):
        e = frame.errors(i)
        faulted = e['fault'] > 0
        rgb = FAULT_COLOR if faulted else agent_color(i)
        out.append(_marker('body', i, Marker.CUBE, s, rgb, 1.0, BODY_SIZE, g))
        p = g[:3, 3]
        if i in frame.slots:
            slot = frame.slots[i]
            out.append(_marker('slot', i, Marker.CUBE, s, agent_color(i), 0.3, BODY_SIZE, slot))
            line = _marker('error', i, Marker.LINE_LIST, s, agent_color(i), 0.8, (0.03, 0.0, 0.0))
            line.points = [_point(p), _point(slot[:3, 3])]
            out.append(line)
        u = frame.wrench.get(i)
        if u is not None:
            R = g[:3, :3]
            out.append(_arrow('force', i, s, p, force_scale * (R @ u[3:]), rgb, 0.06))
            out.append(_arrow('torque', i, s, p, torque_scale * (R @ u[:3]), TORQUE_COLOR, 0.04))
        label = _marker('label', i, Marker.TEXT_VIEW_FACING, s, (1.0, 1.0, 1.0), 1.0, (0.0, 0.0, 0.4))
        label.pose.position = _point(p + np.array([0.0, 0.0, 0.7]))
        label.text = (f'agent {i}  |p~| {e["pos_err"]:.3f} m  |u| {e["u_norm"]:.1f}'
                      + (f'  fault (E min {e["efficiency_min"]:.2f})' if faulted else ''))
        out.append(label)
    for key, pts in sorted(frame.trails.items(), key=lambda kv: (kv[0] != 'leader', str(kv[0]))):
        rgb, mid = (LEADER_COLOR, 0) if key == 'leader' else (agent_color(key), int(key))
        trail = _marker('trail', mid, Marker.LINE_STRIP, s, rgb, 0.7, (0.04, 0.0, 0.0))
        trail.points = [_point(q) for q in pts]
        out.append(trail)
    return MarkerArray(markers=out)


# ---------------------------------------------------------------- /tf without tf2_msgs

_CDR_LE = b'\x00\x01\x00\x00'


class _Cdr:
    """XCDR1 little-endian writer: alignment counted from the end of the 4-byte encapsulation header."""

    def __init__(self):
        self.buf = bytearray(_CDR_LE)

    def align(self, n: int) -> None:
        self.buf += b'\x00' * (-(len(self.buf) - 4) % n)

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack('<I', v)

    def i32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack('<i', v)

    def string(self, s: str) -> None:
        b = s.encode('utf-8')
        self.u32(len(b) + 1)
        self.buf += b + b'\x00'

    def f64(self, values) -> None:
        self.align(8)
        self.buf += struct.pack(f'<{len(values)}d', *values)


def transform_parts(g) -> tuple[np.ndarray, np.ndarray]:
    """(translation (3,), quaternion (x, y, z, w) with w >= 0) of a pose g (4, 4); AdapterError if not finite."""
    g = np.asarray(g, dtype=np.float64)
    if g.shape != (4, 4) or not np.isfinite(g).all():
        raise AdapterError('transform: expected a finite (4, 4) pose')
    R = g[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) <= 0:
        raise AdapterError('transform: the rotation block is not a rotation')
    q = quat_from_rot(R)
    return g[:3, 3].copy(), q


def tf_message_cdr(transforms) -> bytes:
    """``[(stamp_ns, parent, child, g (4, 4)), ...]`` -> a serialized tf2_msgs/msg/TFMessage."""
    w = _Cdr()
    items = list(transforms)
    w.u32(len(items))
    for stamp_ns, parent, child, g in items:
        p, q = transform_parts(g)
        stamp = ns_to_stamp(int(stamp_ns))
        w.i32(stamp.sec)                               # TransformStamped.header (std_msgs/Header)
        w.u32(stamp.nanosec)
        w.string(parent)
        w.string(child)                                # child_frame_id
        w.f64([*p, *q])                                # transform: translation, rotation (x y z w)
    return bytes(w.buf)


class TfStream:
    """``/tf`` (serialized TFMessages) derived from the graph's raw CDR messages, decimated by stamp
    (:class:`geonn_ros.viz.TfDeriver`): from ``/leader/pose`` and ``/plant/agent_<i>/truth``.

    ``handler(topic)`` is the function that takes one message of ``topic`` (bytes) and returns the
    TFMessage to write, or None (not due, or a bad message: counted in ``dropped``, never a NaN);
    None for a topic that gives no transform. In real time truth rows are stamped epoch + t: the
    ``/plant/epoch`` handler takes the epoch, and truth rows before it give nothing."""

    def __init__(self, ids, offsets, rate_hz: float, realtime: bool = False):
        self.ids = [int(i) for i in ids]
        self.deriver = TfDeriver(self.ids, offsets, rate_hz)
        self.realtime = bool(realtime)
        self.epoch_ns: int | None = None if realtime else 0
        self.dropped = 0
        self._truth = {topics.plant_truth(i): i for i in self.ids}

    def handler(self, topic: str):
        if topic == topics.PLANT_EPOCH and self.realtime:
            return self._epoch
        if topic == topics.LEADER_POSE:
            return self._leader
        if topic in self._truth:
            i = self._truth[topic]
            return lambda data: self._agent(i, data)
        return None

    def _epoch(self, data) -> None:
        self.epoch_ns = cdr_leading_stamp_ns(data)

    def _leader(self, data) -> bytes | None:
        stamp = cdr_leading_stamp_ns(data)
        if stamp is None or not self.deriver.leader_due(stamp):
            return None
        try:
            _, g0 = _cdr.pose_stamped_cdr(data)
        except (AdapterError, ValueError):
            self.dropped += 1                             # a bad pose gives no transform, never a NaN
            return None
        return self._encode(self.deriver.leader(stamp, g0))

    def _agent(self, i: int, data) -> bytes | None:
        if self.epoch_ns is None:
            return None                                   # real time, before /plant/epoch
        try:
            row = _cdr.float64_multiarray_cdr(data)
            if row.size == 0:
                raise ValueError('empty row')
            stamp = truth_stamp_ns(row[0], self.epoch_ns)
            if not self.deriver.agent_due(i, stamp):
                return None
            g, _ = truth_pose(row)
        except (AdapterError, ValueError, OverflowError):
            self.dropped += 1
            return None
        return self._encode(self.deriver.agent(i, stamp, g))

    def _encode(self, transforms) -> bytes | None:
        if not transforms:
            return None
        try:
            return tf_message_cdr(transforms)
        except (AdapterError, ValueError):
            self.dropped += 1
            return None
