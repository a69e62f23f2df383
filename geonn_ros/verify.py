"""`geonn-ros verify FILE.mcap`: recompute every agent's wrench from the recorded inputs.

Each agent's controller is rebuilt from the recording's own parameters (the ``geonn_ros``
metadata: effective scenario parameters and controller name), then fed, stamp by stamp, what the
agent node received (its own pose and twist, the leader's pose, twist and accel), converted by
msg_adapters and :class:`geonn_ros.metrics.Formation` exactly as ``geonn_ros/nodes/agent.py``
does. Every recomputed output is compared with the recorded ``/agent_<id>/wrench``.

Exit status: 0 when all match to ``--tolerance`` (default 1e-9), 1 naming the first mismatch
(topic, time, difference), 2 for a file that cannot be used (not MCAP, corrupt, no metadata or
missing topics), with one line on stderr. Wrenches missing only at the end of a recording (a run
stopped early, or a recorder killed) are reported, not failed.

This module also holds what ``report`` shares: :func:`open_recording` and :func:`iter_steps`.
"""
from __future__ import annotations

import itertools
import json
import sys
from dataclasses import dataclass, field

import numpy as np

from . import topics as topic_names
from .errors import EXIT_BAD_INPUT, EXIT_OK
from .errors import EXIT_FAILURE as EXIT_MISMATCH

LEADER_TOPICS = topic_names.LEADER_TOPICS


class RecordingError(Exception):
    """A recording that cannot be used; the message is one line naming the file and the problem."""


@dataclass
class Recording:
    """An opened recording with the run's parameters rebuilt from its metadata."""

    path: str
    reader: object
    metadata: dict
    scenario: object
    controller: str
    realtime: bool
    counts: dict = field(default_factory=dict)
    warning: str | None = None

    @property
    def agent_ids(self) -> list[int]:
        return list(self.scenario.agent_ids)

    def need(self, topics, what: str) -> None:
        """RecordingError unless every topic has messages."""
        missing = [t for t in topics if not self.counts.get(t)]
        if missing:
            raise RecordingError(f'{self.path}: no {missing[0]} messages in the recording (needed by {what})')

    def close(self) -> None:
        self.reader.close()


def open_recording(path: str, warn=None) -> Recording:
    """Open ``path`` and rebuild the scenario; RecordingError (one line) for anything unusable.

    A truncated file (recorder killed) opens with its warning passed to ``warn(line)``.
    """
    from .bag import BagError, BagTruncatedWarning, open_bag
    from .scenario import ConfigError, flatten, scenario_from_params
    try:
        reader, caught = open_bag(path)
    except BagError as exc:
        raise RecordingError(str(exc)) from None
    warning = next((str(w.message) for w in caught if issubclass(w.category, BagTruncatedWarning)), None)
    if warning and warn is not None:
        warn(f'warning: {warning}')
    meta = reader.metadata()
    try:
        if 'parameters' in meta:
            params = json.loads(meta['parameters'])
        elif 'config_yaml' in meta:
            import yaml
            doc = yaml.safe_load(meta['config_yaml'])
            section = doc.get('/**', doc) if isinstance(doc, dict) else None
            section = section.get('ros__parameters', section) if isinstance(section, dict) else None
            if not isinstance(section, dict):
                raise ValueError('config_yaml is not a ROS params mapping')
            params = flatten(section)
        else:
            reader.close()
            raise RecordingError(f'{path}: no run parameters in the metadata (not recorded by the geonn_ros recorder)')
        scenario = scenario_from_params(params, source=f'{path} (recorded parameters)')
    except (ValueError, ConfigError, AttributeError) as exc:
        reader.close()
        raise RecordingError(f'{path}: recorded parameters are unusable: {str(exc).splitlines()[0]}') from None
    try:
        counts = reader.message_counts()
    except BagError as exc:
        reader.close()
        raise RecordingError(str(exc)) from None
    return Recording(path, reader, meta, scenario, meta.get('controller', ''),
                     meta.get('realtime', 'false') == 'true', counts, warning)


# --------------------------------------------------------------------------------------------
# The recorded inputs, as the agent nodes saw them
# --------------------------------------------------------------------------------------------

@dataclass
class Step:
    """One stamp: each agent's inputs and recorded wrench; values are arrays or an error string."""

    stamp: int                      # [ns]
    leader: dict                    # 'pose' (4, 4), 'twist' (6,), 'accel' (6,), or str on bad input
    own: dict                       # agent id -> {'pose', 'twist'}
    wrench: dict                    # agent id -> u (6,) recorded
    extra: dict                     # other requested topics -> decoded message


def _decoders():
    import msg_adapters as ma
    return {'pose': ma.pose_to_matrix, 'twist': ma.twist_to_xi, 'accel': ma.accel_to_dxi, 'wrench': ma.wrench_to_u}


def _convert(conv, msg):
    """What agent.py's ``_decode`` keeps: the array, or a one-line error string."""
    import msg_adapters as ma
    try:
        return conv(msg)
    except (ma.AdapterError, ValueError) as exc:
        return f'{type(msg).__name__}: {exc}'


def iter_steps(rec: Recording, ids=None, extra_topics=()):
    """Yield a :class:`Step` per recorded stamp (log time), in time order.

    Decodes the leader's and agents' topics with rclpy and msg_adapters; ``extra_topics`` come
    decoded, unconverted, in ``Step.extra`` (topic -> message, the first of that stamp).
    """
    from .bag import BagError
    ids = rec.agent_ids if ids is None else list(ids)
    dec = _decoders()
    route = {topic_names.LEADER_POSE: ('leader', None, 'pose'), topic_names.LEADER_TWIST: ('leader', None, 'twist'),
             topic_names.LEADER_ACCEL: ('leader', None, 'accel')}
    for i in ids:
        route[topic_names.agent_pose(i)] = ('own', i, 'pose')
        route[topic_names.agent_twist(i)] = ('own', i, 'twist')
        route[topic_names.agent_wrench(i)] = ('wrench', i, 'wrench')
    topics = [t for t in (*route, *extra_topics) if t in rec.counts]
    try:
        for stamp, group in itertools.groupby(rec.reader.decoded(topics, backend='rclpy'), key=lambda m: m.log_time_ns):
            step = Step(stamp, {}, {}, {}, {})
            for m in group:
                r = route.get(m.topic)
                if r is None:
                    step.extra.setdefault(m.topic, m.msg)
                    continue
                kind, i, what = r
                value = _convert(dec[what], m.msg)
                if kind == 'leader':
                    step.leader.setdefault(what, value)
                elif kind == 'own':
                    step.own.setdefault(i, {}).setdefault(what, value)
                else:
                    step.wrench.setdefault(i, value)
            yield step
    except BagError as exc:
        raise RecordingError(str(exc)) from None


def complete_inputs(step: Step, agent_id: int):
    """(own, leader) when the agent node would act at this stamp (lockstep), else None."""
    own = step.own.get(agent_id)
    if own is None or len(own) != 2 or len(step.leader) != 3:
        return None
    return own, step.leader


def bad_inputs(own: dict, leader: dict) -> list[str]:
    return [v for v in (*own.values(), *leader.values()) if isinstance(v, str)]


# --------------------------------------------------------------------------------------------
# verify
# --------------------------------------------------------------------------------------------

@dataclass
class Mismatch:
    topic: str
    stamp: int
    difference: float
    detail: str

    def line(self) -> str:
        return (f'verify: mismatch on {self.topic} at t={self.stamp / 1e9:.6f} s: '
                f'max |difference| = {self.difference:.3e} ({self.detail})')


@dataclass
class VerifyResult:
    compared: dict                  # agent id -> wrenches compared
    max_difference: float
    mismatch: Mismatch | None
    tail_missing: dict              # agent id -> stamps at the end with inputs but no wrench
    t_end: float


def verify_recording(rec: Recording, controller: str | None = None, tolerance: float = 1e-9) -> VerifyResult:
    """Recompute every wrench; stops at the first mismatch."""
    from .metrics import Formation
    from .sim import make_controller
    name = controller or rec.controller
    if name not in ('nn', 'pd', 'oracle'):
        raise RecordingError(f'{rec.path}: no controller name in the metadata (give --controller nn|pd)'
                             if not name else f'{rec.path}: unknown controller {name!r} in the metadata')
    if rec.realtime:
        raise RecordingError(f'{rec.path}: recorded with --realtime; verify needs a lockstep recording '
                             '(real-time agents act on the latest leader state, which the bag does not pin down)')
    ids = rec.agent_ids
    rec.need(LEADER_TOPICS, 'verify')
    rec.need([topic_names.agent(i, k) for i in ids for k in ('pose', 'twist', 'wrench')], 'verify')
    sc = rec.scenario
    ctrl = {i: make_controller(name, sc, [i]) for i in ids}
    formation = {i: Formation(sc.agent(i).offset[None]) for i in ids}
    compared = {i: 0 for i in ids}
    missing = {i: [] for i in ids}                 # inputs without a wrench, not yet followed by one
    max_diff = 0.0
    t_end = 0.0
    for step in iter_steps(rec, ids):
        t = step.stamp / 1e9
        t_end = t
        for i in ids:
            topic = topic_names.agent_wrench(i)
            recorded = step.wrench.get(i)
            if recorded is not None and missing[i]:
                s = missing[i][0]
                return VerifyResult(compared, max_diff, Mismatch(topic, s, float('inf'),
                                    'no wrench recorded although the inputs were'), missing, t_end)
            inputs = complete_inputs(step, i)
            if inputs is None:
                if recorded is not None:
                    return VerifyResult(compared, max_diff, Mismatch(topic, step.stamp, float('inf'),
                                        'wrench recorded without a complete set of inputs of that stamp'),
                                        missing, t_end)
                continue
            own, lead = inputs
            # agent.py _act: zero wrench and no learning step on bad input
            u = np.zeros(6)
            if not bad_inputs(own, lead):
                g_d, xi_d, dxi_d = formation[i].desired(lead['pose'], lead['twist'], lead['accel'])
                u_try = ctrl[i].step(t, own['pose'][None], own['twist'][None], g_d, xi_d, dxi_d)
                if np.all(np.isfinite(u_try)):
                    u = u_try[0]
            if recorded is None:
                missing[i].append(step.stamp)
                continue
            if isinstance(recorded, str):
                return VerifyResult(compared, max_diff, Mismatch(topic, step.stamp, float('inf'),
                                    f'recorded wrench unreadable: {recorded}'), missing, t_end)
            diff = np.abs(np.asarray(recorded) - u)
            d = float(np.max(diff))
            compared[i] += 1
            if not d <= tolerance:
                k = int(np.argmax(diff))
                return VerifyResult(compared, max(max_diff, d), Mismatch(
                    topic, step.stamp, d, f'component {k}: recorded {recorded[k]!r}, recomputed {u[k]!r}'),
                    missing, t_end)
            max_diff = max(max_diff, d)
    return VerifyResult(compared, max_diff, None, missing, t_end)


def add_arguments(sub):
    p = sub.add_parser('verify', help='recompute every recorded wrench from the recorded inputs')
    p.add_argument('bag', metavar='FILE.mcap')
    p.add_argument('--controller', choices=['nn', 'pd', 'oracle'], help='override the recorded controller name')
    p.add_argument('--tolerance', type=float, default=1e-9, help='largest allowed |difference| (default 1e-9)')
    p.set_defaults(func=cmd_verify)


def cmd_verify(args):
    def warn(line):
        print(f'verify: {line}', file=sys.stderr)
    try:
        if not (args.tolerance >= 0):
            raise RecordingError(f'--tolerance must be >= 0, got {args.tolerance}')
        rec = open_recording(args.bag, warn)
        try:
            res = verify_recording(rec, args.controller, args.tolerance)
        finally:
            rec.close()
    except RecordingError as exc:
        print(f'geonn-ros verify: error: {exc}', file=sys.stderr)
        return EXIT_BAD_INPUT
    if res.mismatch is not None:
        print(res.mismatch.line())
        return EXIT_MISMATCH
    tail = {i: len(v) for i, v in res.tail_missing.items() if v}
    if tail:
        warn(f'warning: the recording ends before the wrenches of the last steps (agents: {tail}); not compared')
    total = sum(res.compared.values())
    if total == 0:
        print(f'geonn-ros verify: error: {args.bag}: no wrench could be compared', file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f'verify: OK: {total} wrenches of agents {sorted(res.compared)} match to {args.tolerance:g} '
          f'(max |difference| {res.max_difference:.3e}) over {res.t_end:.3f} s of {args.bag}')
    return EXIT_OK
