"""Recording access for ``verify``, ``report`` and ``replay``: open a run's MCAP file, rebuild its
scenario from the metadata, and walk its lockstep steps as the agent nodes saw them.

- :func:`open_recording` opens the file (warnings for a truncated file or a damaged summary go to
  ``warn``) and rebuilds the scenario from the recorded parameters; anything unusable raises
  :class:`RecordingError` with one line naming the file.
- :func:`iter_steps` yields one :class:`Step` per **header stamp** (what each agent's
  synchroniser pairs inputs by), decoded from the serialized bytes by the agent's own decoders
  (msg_adapters.cdr; other topics with rclpy). The file's
  log times are the recorder's clock (see ``nodes/recorder.py``), so messages of one stamp can sit
  under neighbouring log times: a stamp's step is emitted once the log time has moved
  :data:`REORDER_WINDOW_NS` past the stamp's first message. A message whose stamp is far off (in
  the future, or long past) is data: it forms a step of its own with incomplete inputs, which no
  agent acted on, and does not disturb the steps around it.
- A payload that cannot be decoded raises :class:`RecordingError` naming the topic and the
  message's index on it.
"""
from __future__ import annotations

import heapq
import json
from dataclasses import dataclass, field

from . import topics as topic_names
from .errors import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_OK, one_line, plain, shown  # noqa: F401 - re-exported (defined in errors only)
from .topics import CLOCK as CLOCK_TOPIC
from .topics import LEADER_TOPICS  # noqa: F401 - re-exported (defined in topics only)
from .units import NS_PER_S, NS_PER_S_FLOAT

#: How far [ns of log time] the recorder's clock may run ahead of a stamp's messages. In lockstep
#: the log time of a stamp's messages lies within a step or two of it (the leader publishes one
#: step ahead); in real time it is the receive time.
REORDER_WINDOW_NS = NS_PER_S
#: controller names a recording may carry in its metadata (the agent node's and the simulator's)
RECORDED_CONTROLLERS = ('nn', 'pd', 'oracle')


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


def open_bag_or_fail(path: str, warn=None):
    """A :class:`geonn_ros.bag.BagReader` for ``path``; its warnings (truncated file, damaged
    summary) go to ``warn('warning: ...')``; RecordingError (one line) if it cannot be read."""
    from .bag import BagError, BagWarning, open_bag
    try:
        reader, caught = open_bag(path)
    except BagError as exc:
        raise RecordingError(str(exc)) from None
    warnings = [str(w.message) for w in caught if issubclass(w.category, BagWarning)]
    if warn is not None:
        for line in warnings:
            warn(f'warning: {line}')
    return reader, warnings


def open_recording(path: str, warn=None) -> Recording:
    """Open ``path`` and rebuild the scenario; RecordingError (one line) for anything unusable.

    A truncated file (recorder killed) or a damaged summary opens with its warning passed to
    ``warn(line)``.
    """
    from .bag import BagError
    from .scenario import ConfigError, flatten, load_yaml, scenario_from_params
    reader, warnings = open_bag_or_fail(path, warn)
    meta = reader.metadata()
    where = shown(path)
    try:
        if 'parameters' in meta:
            params = json.loads(meta['parameters'])
            if not isinstance(params, dict):
                raise ValueError(f'metadata `parameters` is not a JSON object (got {type(params).__name__})')
        elif 'config_yaml' in meta:
            doc = load_yaml(meta['config_yaml'], f'{path} (metadata config_yaml)')
            section = doc.get('/**', doc) if isinstance(doc, dict) else None
            section = section.get('ros__parameters', section) if isinstance(section, dict) else None
            if not isinstance(section, dict):
                raise ValueError('config_yaml is not a ROS params mapping')
            params = flatten(section)
        else:
            reader.close()
            raise RecordingError(f'{where}: no run parameters in the metadata (not recorded by the geonn_ros recorder)')
        scenario = scenario_from_params(params, source=f'{where} (recorded parameters)')
        controller = meta.get('controller', '')
        if controller not in ('', *RECORDED_CONTROLLERS):
            raise ValueError(f'metadata `controller` is {plain(controller)}, not one of '
                             f'{", ".join(RECORDED_CONTROLLERS)}')
        if 'agent_ids' in meta:
            ids = json.loads(meta['agent_ids'])
            if ids != list(scenario.agent_ids):
                raise ValueError(f'metadata `agent_ids` {plain(ids)} is not the recorded parameters\' '
                                 f'{plain(list(scenario.agent_ids))}')
    except (ValueError, ConfigError, AttributeError, TypeError) as exc:
        reader.close()
        raise RecordingError(f'{where}: recorded parameters are unusable: {one_line(str(exc).splitlines()[0])}') \
            from None
    try:
        counts = reader.message_counts()
    except BagError as exc:
        reader.close()
        raise RecordingError(str(exc)) from None
    return Recording(path, reader, meta, scenario, controller,
                     meta.get('realtime', 'false') == 'true', counts, warnings[0] if warnings else None)


# --------------------------------------------------------------------------------------------
# The recorded inputs, as the agent nodes saw them
# --------------------------------------------------------------------------------------------

@dataclass
class Step:
    """One stamp: each agent's inputs and recorded wrench; values are arrays or an error string."""

    stamp: int                      # header stamp [ns]
    leader: dict                    # 'pose' (4, 4), 'twist' (6,), 'accel' (6,), or str on bad input
    own: dict                       # agent id -> {'pose', 'twist'}
    wrench: dict                    # agent id -> u (6,) recorded
    extra: dict                     # other requested topics -> decoded message
    log_time: int = 0               # log time of the stamp's first message [ns]
    duplicates: dict = field(default_factory=dict)   # topic -> messages of this stamp beyond the first


#: the inputs and wrenches: the serialized-CDR decoders the agent node itself uses (msg_adapters.cdr:
#: the numbers and checks of the message-object path, without building rclpy objects)
_RAW_TYPES = {'pose': 'geometry_msgs/msg/PoseStamped', 'twist': 'geometry_msgs/msg/TwistStamped',
              'accel': 'geometry_msgs/msg/AccelStamped', 'wrench': 'geometry_msgs/msg/WrenchStamped'}


def _raw_decoders():
    from msg_adapters import cdr
    return {'pose': cdr.pose_stamped_cdr, 'twist': cdr.twist_stamped_cdr, 'accel': cdr.accel_stamped_cdr,
            'wrench': cdr.wrench_stamped_cdr}


def _decode_raw(conv, data: bytes):
    """What agent.py's ``_decode`` keeps: (stamp, array), or (stamp, one-line error string) for bad
    content; None when not even the header can be read (the agent drops such a message)."""
    import msg_adapters as ma
    from msg_adapters import cdr
    try:
        return conv(data)
    except (ma.AdapterError, ValueError) as exc:
        try:
            return cdr.stamp_cdr(data), str(exc)
        except ma.AdapterError:
            return None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:200]


def decode_messages(rec: Recording, topics, raw=()):
    """(BagMessage, decoded rclpy message) in log-time order; RecordingError naming topic and index
    for a payload rclpy cannot decode (e.g. a Fast CDR ``NotEnoughMemoryException``). Topics in
    ``raw`` come undecoded (message None): the caller decodes their bytes."""
    from rclpy.serialization import deserialize_message

    from .bag import BagError, message_class
    types = rec.reader.topics()
    classes = {}
    for t in topics:
        if t in raw:
            continue
        try:
            classes[t] = message_class(types[t])
        except (ImportError, AttributeError, BagError, KeyError):
            raise RecordingError(f'{rec.path}: no message class for {types.get(t)!r} (topic {t})') from None
    index = dict.fromkeys(topics, 0)
    try:
        for m in rec.reader.messages(topics):
            k = index[m.topic]
            index[m.topic] = k + 1
            if m.topic in raw:
                yield m, None
                continue
            try:
                msg = deserialize_message(m.data, classes[m.topic])
            except Exception as exc:                   # noqa: BLE001 - rclpy raises whatever Fast CDR threw
                raise RecordingError(f'{rec.path}: {m.topic} message #{k} '
                                     f'(log time {m.log_time_ns / NS_PER_S_FLOAT:.6f} s) cannot be decoded as '
                                     f'{types[m.topic]}: {_first_line(exc)}') from None
            yield m, msg
    except BagError as exc:
        raise RecordingError(str(exc)) from None


def iter_steps(rec: Recording, ids=None, extra_topics=(), window_ns: int = REORDER_WINDOW_NS):
    """Yield a :class:`Step` per header stamp (see the module docstring).

    Decodes the leader's and agents' topics with msg_adapters.cdr, as the agent does; ``extra_topics`` come
    decoded, unconverted, in ``Step.extra`` (topic -> message, the first of that stamp; a
    message without a header is filed under its log time).
    """
    ids = rec.agent_ids if ids is None else list(ids)
    dec = _raw_decoders()
    route = {topic_names.LEADER_POSE: ('leader', None, 'pose'), topic_names.LEADER_TWIST: ('leader', None, 'twist'),
             topic_names.LEADER_ACCEL: ('leader', None, 'accel')}
    for i in ids:
        route[topic_names.agent_pose(i)] = ('own', i, 'pose')
        route[topic_names.agent_twist(i)] = ('own', i, 'twist')
        route[topic_names.agent_wrench(i)] = ('wrench', i, 'wrench')
    topics = [t for t in (*route, *extra_topics) if rec.counts.get(t)]
    types = rec.reader.topics()
    for t in topics:
        if t in route and types.get(t) != _RAW_TYPES[route[t][2]]:
            raise RecordingError(f'{rec.path}: topic {t} is recorded as {types.get(t)!r}, not '
                                 f'{_RAW_TYPES[route[t][2]]}')
    index = dict.fromkeys(route, 0)
    pending: dict[int, Step] = {}
    opened: list[tuple[int, int]] = []               # heap of (first log time, stamp) of pending steps

    def due(now: int | None):
        ready = []
        while opened and (now is None or opened[0][0] < now - window_ns):
            ready.append(heapq.heappop(opened)[1])
        for stamp in sorted(ready):
            yield pending.pop(stamp)

    for m, msg in decode_messages(rec, topics, raw=route):
        yield from due(m.log_time_ns)
        r = route.get(m.topic)
        if r is None:
            header = getattr(msg, 'header', None)
            stamp = header.stamp.sec * NS_PER_S + header.stamp.nanosec if header is not None else m.log_time_ns
            value = msg
        else:
            kind, i, what = r
            decoded = _decode_raw(dec[what], m.data)
            index[m.topic] += 1
            if decoded is None:
                raise RecordingError(f'{rec.path}: {m.topic} message #{index[m.topic] - 1} (log time '
                                     f'{m.log_time_ns / NS_PER_S_FLOAT:.6f} s) cannot be decoded as {types[m.topic]}: '
                                     'no readable header')
            stamp, value = decoded
        step = pending.get(stamp)
        if step is None:
            step = pending[stamp] = Step(stamp, {}, {}, {}, {}, m.log_time_ns)
            heapq.heappush(opened, (m.log_time_ns, stamp))
        if r is None:
            step.extra.setdefault(m.topic, value)
            continue
        slot = step.leader if kind == 'leader' else step.own.setdefault(i, {}) if kind == 'own' else step.wrench
        key = what if kind != 'wrench' else i
        if key in slot:                              # a second message of this stamp: kept out, counted
            step.duplicates[m.topic] = step.duplicates.get(m.topic, 0) + 1
            continue
        slot[key] = value
    yield from due(None)


def complete_inputs(step: Step, agent_id: int):
    """(own, leader) when the agent node would act at this stamp (lockstep), else None."""
    own = step.own.get(agent_id)
    if own is None or len(own) != 2 or len(step.leader) != 3:
        return None
    return own, step.leader


def clock_span(rec: Recording):
    """(sim seconds, wall seconds) between the first and last recorded ``/clock``: sim time from
    the clock payloads, wall time from the publish (wall receive) times; None without two."""
    from .bag import BagError, cdr_leading_stamp_ns
    if not rec.counts.get(CLOCK_TOPIC):
        return None
    first = last = None
    try:
        for m in rec.reader.messages(CLOCK_TOPIC):
            t = cdr_leading_stamp_ns(m.data)
            if t is None:
                continue
            if first is None:
                first = (t, m.publish_time_ns)
            last = (t, m.publish_time_ns)
    except BagError as exc:
        raise RecordingError(str(exc)) from None
    if first is None or last == first:
        return None
    return (last[0] - first[0]) / NS_PER_S_FLOAT, (last[1] - first[1]) / NS_PER_S_FLOAT


def event_topics(rec: Recording) -> list:
    """The event topics the recording holds messages of: /plant/events, /agent_<id>/events."""
    names = [topic_names.PLANT_EVENTS, *(topic_names.agent_events(i) for i in rec.agent_ids)]
    return [t for t in names if rec.counts.get(t)]


def recorded_events(rec: Recording) -> list:
    """The events that took effect in the recorded run (/plant/events: faults and disturbances;
    /agent_<id>/events: gains; docs/DESIGN.md section 5.9), as :class:`geonn_ros.faults.Event` in the
    order they applied; empty when there were none. RecordingError names a payload that is not an event."""
    from .faults import FaultError, event_from_json
    out = []
    for topic in event_topics(rec):
        for k, (_m, msg) in enumerate(decode_messages(rec, [topic])):
            try:
                out.append(event_from_json(msg.data))
            except FaultError as exc:
                raise RecordingError(f'{rec.path}: {topic} message #{k} is not an event: '
                                     f'{one_line(str(exc))}') from None
    return sorted(out, key=lambda e: e.t)
