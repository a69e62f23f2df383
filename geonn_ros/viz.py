"""What a viewer draws, without ROS: the frames of the formation, decimation, trails, errors.

Two users (docs/DESIGN.md section 7.11):

- the `viz` node (:mod:`geonn_ros.nodes.viz`) turns :class:`FrameBuilder`'s :class:`Frame` into a
  visualization_msgs/MarkerArray (:func:`msg_adapters.viz.frame_to_marker_array`) and a row of
  tracking errors per agent;
- the recorder (:mod:`geonn_ros.nodes.recorder`) writes ``/tf`` into the recording from
  :class:`TfDeriver`'s transforms (:func:`msg_adapters.viz.tf_message_cdr`).

Both decimate by stamp (:class:`Decimator`): the first sample of every ``period`` of sim time,
so a 1 ms loop gives 25 frames per simulated second at the default rate, whatever the speed of
the run. Everything is computed on the plant's ground truth (``/plant/agent_<i>/truth``: the true
pose and actuator efficiency) and the leader's pose; the desired pose of agent ``i`` (its *slot*)
is ``g0 g_bar_i0``, the leader's pose times the agent's offset (:class:`geonn_ros.metrics.Formation`).
Nothing here feeds back into the run.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from . import topics
from .groups.se3 import inv_se3
from .groups.so3 import rotation_angle
from .units import NS_PER_S

#: [Hz of sim time] markers and transforms (a 1 ms loop: every 40th step)
VIZ_RATE_HZ = 25.0
#: [s] a trail point every this long, kept this long
TRAIL_PERIOD_S = 0.25
TRAIL_LENGTH_S = 10.0
#: an efficiency below 1 - this marks an active actuator fault
FAULT_TOLERANCE = 1e-9


def period_ns(rate_hz: float) -> int:
    """[ns] of one period at ``rate_hz`` (> 0)."""
    return max(1, int(round(NS_PER_S / float(rate_hz))))


class Decimator:
    """True for the first stamp of every ``period_ns`` window of stamps (stamps may come late or twice)."""

    def __init__(self, period_ns: int):
        self.period_ns = int(period_ns)
        self.last: int | None = None

    def window(self, stamp_ns: int) -> int:
        return int(stamp_ns) // self.period_ns

    def peek(self, stamp_ns: int) -> bool:
        return self.last is None or self.window(stamp_ns) > self.last

    def due(self, stamp_ns: int) -> bool:
        if self.peek(stamp_ns):
            self.last = self.window(stamp_ns)
            return True
        return False


def truth_stamp_ns(t: float, epoch_ns: int = 0) -> int:
    """The stamp of a truth row: its ``t`` [s] (k dt, the plant's step_time) as integer ns, plus the
    real-time epoch (0 in lockstep). Exact: ``round(k dt_ns / 1e9 * 1e9) == k dt_ns`` for any run."""
    return int(epoch_ns) + int(round(float(t) * NS_PER_S))


def slot_poses(g0: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(B, 4, 4) desired poses ``g0 g_bar_i0`` of the agents (the leader's pose times each offset)."""
    return np.asarray(g0, dtype=float) @ np.asarray(offsets, dtype=float)


def pose_errors(g: np.ndarray, g_d: np.ndarray) -> tuple[float, float]:
    """(|p~| [m], rotation angle of R~ [rad]) of ``g~ = g_d^-1 g`` (eq. conferr), as the metrics take them."""
    g_tilde = inv_se3(np.asarray(g_d, dtype=float)) @ np.asarray(g, dtype=float)
    return float(np.linalg.norm(g_tilde[:3, 3])), float(rotation_angle(g_tilde[:3, :3]))


@dataclass
class Frame:
    """One instant of the formation, in the world frame: what the markers of one stamp show."""

    stamp_ns: int
    leader: np.ndarray | None                       # (4, 4) or None before the first leader pose
    bodies: dict                                    # id -> (4, 4) true pose
    slots: dict                                     # id -> (4, 4) desired pose (empty without a leader)
    wrench: dict                                    # id -> (6,) u = [torque; force], body frame, or absent
    efficiency: dict                                # id -> (6,) actuator efficiency (1: healthy)
    trails: dict = field(default_factory=dict)      # 'leader' | id -> (n, 3) positions, oldest first

    def errors(self, i: int) -> dict:
        """One row of :data:`geonn_ros.topics.VIZ_ERRORS_LAYOUT` for agent ``i`` as a dict (NaN-free:
        a missing slot or wrench gives 0, and :meth:`row` says so in nothing but zeros)."""
        pos, rot = pose_errors(self.bodies[i], self.slots[i]) if i in self.slots else (0.0, 0.0)
        u = self.wrench.get(i)
        torque = float(np.linalg.norm(u[:3])) if u is not None else 0.0
        force = float(np.linalg.norm(u[3:])) if u is not None else 0.0
        e = self.efficiency.get(i)
        e_min = float(np.min(e)) if e is not None else 1.0
        return {'t': self.stamp_ns / NS_PER_S, 'pos_err': pos, 'rot_err': rot, 'u_norm': math.hypot(torque, force),
                'force_norm': force, 'torque_norm': torque, 'efficiency_min': e_min,
                'fault': 1.0 if e_min < 1.0 - FAULT_TOLERANCE else 0.0}

    def row(self, i: int) -> list[float]:
        e = self.errors(i)
        return [e[name] for name in topics.VIZ_ERRORS_LAYOUT]


class _Pending:
    def __init__(self, stamp_ns: int):
        self.stamp_ns = stamp_ns
        self.truth: dict = {}                       # id -> (g, efficiency)
        self.leader: np.ndarray | None = None
        self.wrench: dict = {}


class FrameBuilder:
    """Collects the pieces of one decimated stamp and hands out finished :class:`Frame` objects.

    A frame's stamp is the first truth stamp of its window. ``exact`` (lockstep): the frame waits
    for the leader pose and every agent's wrench *of that stamp* and is handed out when complete,
    or, with the newest values instead of the missing ones, once a truth row of a later window
    comes (a dead agent delays no frame for more than a period). Not ``exact`` (real time: the
    streams share no stamps): handed out as soon as every agent's truth of the stamp is in, with
    the newest leader pose and wrenches.
    """

    def __init__(self, ids, offsets, rate_hz: float = VIZ_RATE_HZ, trail_period_s: float = TRAIL_PERIOD_S,
                 trail_length_s: float = TRAIL_LENGTH_S, exact: bool = True):
        self.ids = [int(i) for i in ids]
        self.offsets = {i: np.asarray(o, dtype=float) for i, o in zip(self.ids, offsets)}
        self.decimator = Decimator(period_ns(rate_hz))
        self.exact = exact
        self.pending: _Pending | None = None
        self.recent_leader: dict = {}               # stamp -> g0 of a few recent window starts
        self.early_wrench: dict = {}                # stamp -> {id: u}: wrenches of a frame whose truth is not in yet
        self._leader_windows = Decimator(self.decimator.period_ns)
        self.latest_leader: np.ndarray | None = None
        self.latest_wrench: dict = {}
        self.trail_period_ns = int(round(trail_period_s * NS_PER_S))
        n = max(2, int(round(trail_length_s / trail_period_s)) + 1)
        self.trails: dict = {'leader': deque(maxlen=n), **{i: deque(maxlen=n) for i in self.ids}}
        self._trail_last: int | None = None

    # --- what the node asks before decoding a message ---------------------------------------
    def wants_leader(self, stamp_ns: int) -> bool:
        """Decode this leader pose? (the first of its window; every one when not ``exact``)."""
        return not self.exact or self._leader_windows.peek(stamp_ns)

    def wants_wrench(self, stamp_ns: int) -> bool:
        """Decode this wrench? (that of the pending frame's stamp; every one when not ``exact``)."""
        return not self.exact or (self.pending is not None and stamp_ns == self.pending.stamp_ns) or \
            self.decimator.peek(stamp_ns)          # a frame's wrench may come before its truth rows

    def wants_truth(self, stamp_ns: int) -> bool:
        return self.decimator.peek(stamp_ns) or (self.pending is not None and stamp_ns == self.pending.stamp_ns)

    # --- pieces ---------------------------------------------------------------------------
    def leader(self, stamp_ns: int, g0: np.ndarray) -> list[Frame]:
        g0 = np.array(g0, dtype=float)
        self.latest_leader = g0
        if self.exact:
            self._leader_windows.due(stamp_ns)
            self.recent_leader[stamp_ns] = g0
            while len(self.recent_leader) > 8:
                del self.recent_leader[next(iter(self.recent_leader))]
            p = self.pending
            if p is not None and p.stamp_ns == stamp_ns:
                p.leader = g0
                return self._if_complete()
        return []

    def wrench(self, i: int, stamp_ns: int, u: np.ndarray) -> list[Frame]:
        u = np.array(u, dtype=float)
        self.latest_wrench[int(i)] = u
        p = self.pending
        if self.exact and p is not None and p.stamp_ns == stamp_ns:
            p.wrench[int(i)] = u
            return self._if_complete()
        if self.exact and self.decimator.peek(stamp_ns):      # before the frame's first truth row: kept for it
            self.early_wrench.setdefault(stamp_ns, {})[int(i)] = u
            while len(self.early_wrench) > 8:
                del self.early_wrench[next(iter(self.early_wrench))]
        return []

    def truth(self, i: int, stamp_ns: int, g: np.ndarray, efficiency: np.ndarray) -> list[Frame]:
        """The true pose and efficiency of agent ``i`` at ``stamp_ns``: frames ready to publish."""
        out = []
        p = self.pending
        if p is None or stamp_ns != p.stamp_ns:
            if not self.decimator.peek(stamp_ns):
                return []
            if p is not None:
                out.append(self._finish(p))
            self.decimator.due(stamp_ns)
            p = self.pending = _Pending(stamp_ns)
            if self.exact:
                p.leader = self.recent_leader.get(stamp_ns)
                p.wrench.update(self.early_wrench.pop(stamp_ns, {}))
        p.truth[int(i)] = (np.array(g, dtype=float), np.array(efficiency, dtype=float))
        return out + self._if_complete()

    def flush(self) -> list[Frame]:
        """The pending frame, with what it has (at shutdown)."""
        p, self.pending = self.pending, None
        return [self._finish(p)] if p is not None and p.truth else []

    # --- frames ----------------------------------------------------------------------------
    def _if_complete(self) -> list[Frame]:
        p = self.pending
        if len(p.truth) < len(self.ids):
            return []
        if self.exact and (p.leader is None or len(p.wrench) < len(self.ids)):
            return []
        self.pending = None
        return [self._finish(p)]

    def _finish(self, p: _Pending) -> Frame:
        g0 = p.leader if p.leader is not None else self.latest_leader
        bodies = {i: g for i, (g, _) in p.truth.items()}
        slots = {i: g0 @ self.offsets[i] for i in bodies} if g0 is not None else {}
        wrench = {i: p.wrench.get(i, self.latest_wrench.get(i)) for i in bodies}
        wrench = {i: u for i, u in wrench.items() if u is not None}
        if self._trail_last is None or p.stamp_ns - self._trail_last >= self.trail_period_ns:
            self._trail_last = p.stamp_ns
            if g0 is not None:
                self.trails['leader'].append(g0[:3, 3].copy())
            for i, g in bodies.items():
                self.trails[i].append(g[:3, 3].copy())
        trails = {k: np.array(v) for k, v in self.trails.items() if len(v) >= 2}
        return Frame(p.stamp_ns, g0, bodies, slots, wrench, {i: e for i, (_, e) in p.truth.items()}, trails)


class TfDeriver:
    """The transforms the recorder writes on ``/tf``, each from one recorded message, decimated by stamp.

    - a leader pose: ``world -> leader/base_link`` and ``leader/base_link -> agent_<i>/slot`` (the
      constant offsets, repeated so every message is complete on its own);
    - a truth row of agent ``i``: ``world -> agent_<i>/base_link`` (the true pose).

    Returns lists of ``(stamp_ns, parent, child, g (4, 4))``, or ``[]`` when the stamp is not due.
    """

    def __init__(self, ids, offsets, rate_hz: float = VIZ_RATE_HZ):
        self.ids = [int(i) for i in ids]
        self.offsets = [np.asarray(o, dtype=float) for o in offsets]
        p = period_ns(rate_hz)
        self._leader = Decimator(p)
        self._agents = {i: Decimator(p) for i in self.ids}

    def leader_due(self, stamp_ns: int) -> bool:
        return self._leader.peek(stamp_ns)

    def agent_due(self, i: int, stamp_ns: int) -> bool:
        d = self._agents.get(int(i))
        return d is not None and d.peek(stamp_ns)

    def leader(self, stamp_ns: int, g0: np.ndarray) -> list:
        if not self._leader.due(stamp_ns):
            return []
        out = [(stamp_ns, topics.WORLD_FRAME, topics.LEADER_FRAME, np.asarray(g0, dtype=float))]
        out += [(stamp_ns, topics.LEADER_FRAME, topics.slot_frame(i), o) for i, o in zip(self.ids, self.offsets)]
        return out

    def agent(self, i: int, stamp_ns: int, g: np.ndarray) -> list:
        if not self.agent_due(i, stamp_ns):
            return []
        self._agents[int(i)].due(stamp_ns)
        return [(stamp_ns, topics.WORLD_FRAME, topics.agent_frame(i), np.asarray(g, dtype=float))]


def truth_pose(row) -> tuple[np.ndarray, np.ndarray]:
    """(g (4, 4), efficiency (6,)) from a truth row (:data:`geonn_ros.topics.TRUTH_LAYOUT`); the
    quaternion is normalized (it was written from a rotation matrix). ValueError if not finite."""
    from .groups.so3 import rot_from_quat_checked
    row = np.asarray(row, dtype=float)
    if row.shape[0] < topics.layout_width(topics.TRUTH_LAYOUT):
        raise ValueError(f'truth row has {row.shape[0]} values, expected {topics.layout_width(topics.TRUTH_LAYOUT)}')
    p, q = row[topics.TRUTH['position']], row[topics.TRUTH['quaternion']]
    e = row[topics.TRUTH['efficiency']]
    if not (np.isfinite(p).all() and np.isfinite(e).all() and np.isfinite(row[0])):
        raise ValueError('truth row is not finite')
    g = np.eye(4)
    g[:3, :3] = rot_from_quat_checked(q)
    g[:3, 3] = p
    return g, e
