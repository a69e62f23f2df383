"""Actuator fault events: one representation for the scenario's ``faults:`` list, a live request to
the plant (``ros2 param set /plant fault ...``, ``geonn-ros fault``), the ``/plant/events`` topic and
``geonn-ros sim --events-from`` (docs/DESIGN.md section 5.9). No ROS import.

A :class:`FaultEvent` ``(t, agent, axes, efficiency, ramp, duration)`` means: from time ``t`` on,
agent ``agent``'s actuator efficiency on ``axes`` (0..5: torque x y z, then force x y z) is
multiplied by ``efficiency`` in [0, 1], reached linearly over ``ramp`` seconds, and back to 1
after ``duration`` seconds if one is given (eq. fault-event)::

    f_e(t) = 1                                          t < t_e  or  t >= t_e + D_e
    f_e(t) = 1 - (1 - eta_e) min(1, (t - t_e) / r_e)    otherwise (r_e = 0: eta_e)

and the plant's input matrix is B(t) = I(t)^-1 E(t) M(t) with M = diag(m), m_a = prod f_e(t) over
the events of the agent that name axis a (eq. fault-mult). The plant evaluates M at the start of
each control step (t_k = k dt) and holds it over the step, as it holds the wrench: an event applies
from the first step k with t_k >= t_e, in ``sim`` and in every mode of the plant node alike.
Because E and M are diagonal, B u = I^-1 E (m * u): the multiplier scales the wrench the actuators
deliver (after the input delay and the saturation of section 5.8), and the compiled kernels stay as
they are. With no event in its window nothing is multiplied (bit for bit the plant without events).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

#: the fields of an event, as the scenario (``faults.<name>.<field>``), a request and /plant/events name them
FIELDS = ('t', 'agent', 'axes', 'efficiency', 'ramp', 'duration')
REQUIRED = ('agent', 'axes', 'efficiency')           # a live request may leave out t: the next step boundary
N_AXES = 6
MAX_T = 1e5                                           # [s] scenario.MAX_DURATION (below: scenario imports us)
SOURCES = ('scenario', 'live')


class FaultError(ValueError):
    """A fault event that cannot be used; ``field`` names what is wrong, ``reason`` says why (one line)."""

    def __init__(self, field: str, reason: str):
        super().__init__(f'{field}: {reason}' if field else reason)
        self.field, self.reason = field, reason


@dataclass(frozen=True)
class FaultEvent:
    t: float                       # [s] start
    agent: int
    axes: tuple                    # axis indices 0..5, sorted, no duplicates
    efficiency: float              # eta in [0, 1]
    ramp: float = 0.0              # [s] linear ramp from 1 to eta
    duration: float | None = None  # [s] back to 1 at t + duration (None: never)
    source: str = 'scenario'       # 'scenario' (the config's faults: list) or 'live' (injected while running)

    def factor(self, t: float) -> float:
        """f_e(t) (eq. fault-event)."""
        if t < self.t or (self.duration is not None and t >= self.t + self.duration):
            return 1.0
        if self.ramp > 0.0:
            return 1.0 - (1.0 - self.efficiency) * min(1.0, (t - self.t) / self.ramp)
        return self.efficiency

    def active(self, t: float) -> bool:
        return self.t <= t and (self.duration is None or t < self.t + self.duration)

    def to_dict(self) -> dict:
        return {'t': self.t, 'agent': self.agent, 'axes': list(self.axes), 'efficiency': self.efficiency,
                'ramp': self.ramp, 'duration': self.duration, 'source': self.source}

    def describe(self) -> str:
        more = (f', ramp {self.ramp:g} s' if self.ramp else '') + \
               (f', for {self.duration:g} s' if self.duration is not None else '')
        return (f'agent {self.agent} axes {list(self.axes)} efficiency x{self.efficiency:g} from t = {self.t:g} s'
                + more)


def _number(field: str, v, lo: float, hi: float, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise FaultError(field, f'must be a number, got {v!r}')
    v = float(v)
    if math.isnan(v):
        raise FaultError(field, 'must be a number, got NaN')
    if not lo <= v <= hi:
        raise FaultError(field, f'= {v:g} is outside {what}')
    return v


def check_event(raw, agent_ids=None, source: str = 'scenario', need_t: bool = True) -> FaultEvent:
    """A validated :class:`FaultEvent` from a mapping with :data:`FIELDS` (or an event); FaultError
    with one reason otherwise: an unknown field, a missing one, an agent not in ``agent_ids`` (when
    given), an axis outside 0..5, an efficiency outside [0, 1] or NaN, t negative or NaN, a negative
    ramp, a duration that is not positive. ``need_t`` False: ``t`` may be absent (then 0.0: the
    caller sets the time it applies)."""
    if isinstance(raw, FaultEvent):
        raw = raw.to_dict()
    if not isinstance(raw, dict):
        raise FaultError('', f'a fault event is a mapping of {", ".join(FIELDS)}, got {type(raw).__name__}')
    unknown = [k for k in raw if k not in FIELDS and k != 'source']
    if unknown:
        raise FaultError(str(unknown[0]), f'unknown field (the fields: {", ".join(FIELDS)})')
    for k in REQUIRED + (('t',) if need_t else ()):
        if raw.get(k) is None:
            raise FaultError(k, 'is missing')
    agent = raw['agent']
    if isinstance(agent, float) and agent.is_integer():
        agent = int(agent)
    if isinstance(agent, bool) or not isinstance(agent, int):
        raise FaultError('agent', f'must be an agent id (an integer), got {agent!r}')
    if agent_ids is not None and agent not in set(agent_ids):
        raise FaultError('agent', f'{agent} is not an agent of this run (agents: {", ".join(map(str, agent_ids))})')
    axes = raw['axes']
    if isinstance(axes, (int, float)) and not isinstance(axes, bool):
        axes = [axes]
    if not isinstance(axes, (list, tuple)) or not axes:
        raise FaultError('axes', f'must be a non-empty list of axis indices 0..5, got {axes!r}')
    out = []
    for a in axes:
        if isinstance(a, float) and a.is_integer():
            a = int(a)
        if isinstance(a, bool) or not isinstance(a, int) or not 0 <= a < N_AXES:
            raise FaultError('axes', f'axis {a!r} is outside 0..5 (0-2 torque x y z, 3-5 force x y z)')
        out.append(a)
    efficiency = _number('efficiency', raw['efficiency'], 0.0, 1.0, '[0, 1]')
    t = _number('t', raw['t'], 0.0, MAX_T, f'[0, {MAX_T:g}] s') if raw.get('t') is not None else 0.0
    ramp = _number('ramp', raw.get('ramp') or 0.0, 0.0, MAX_T, f'[0, {MAX_T:g}] s')
    duration = raw.get('duration')
    if duration is not None:
        duration = _number('duration', duration, 0.0, MAX_T, f'(0, {MAX_T:g}] s')
        if duration <= 0.0:
            raise FaultError('duration', f'= {duration:g} must be positive (leave it out: the fault stays)')
    src = raw.get('source', source)
    if src not in SOURCES:
        raise FaultError('source', f'must be one of {", ".join(SOURCES)}, got {src!r}')
    return FaultEvent(t=t, agent=agent, axes=tuple(sorted(set(out))), efficiency=efficiency, ramp=ramp,
                      duration=duration, source=src)


def parse_request(text: str) -> dict:
    """A live request: a YAML (or JSON) mapping in one string, e.g. ``{agent: 2, axes: [0, 4], efficiency:
    0.2}``; ``at`` is a synonym of ``t``. FaultError if it is not one."""
    import yaml
    if not isinstance(text, str) or not text.strip():
        raise FaultError('', 'empty request: give a mapping such as {agent: 2, axes: [0, 4], efficiency: 0.2}')
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise FaultError('', f'not a YAML/JSON mapping ({str(exc).splitlines()[0]})') from None
    if not isinstance(raw, dict):
        raise FaultError('', f'not a mapping: {text.strip()[:80]!r} (e.g. {{agent: 2, axes: [0, 4], '
                             'efficiency: 0.2}})')
    raw = {str(k): v for k, v in raw.items()}
    if 'at' in raw:
        if 't' in raw:
            raise FaultError('at', 'give t or at, not both')
        raw['t'] = raw.pop('at')
    return raw


def event_json(ev: FaultEvent, **extra) -> str:
    """The event as one JSON object (the /plant/events payload; floats round-trip exactly)."""
    return json.dumps({**ev.to_dict(), **extra})


def event_from_json(text: str) -> FaultEvent:
    """The event of a /plant/events payload (extra keys such as ``step`` are ignored)."""
    try:
        raw = json.loads(text)
    except ValueError as exc:
        raise FaultError('', f'not JSON ({exc})') from None
    if not isinstance(raw, dict):
        raise FaultError('', 'not a JSON object')
    return check_event({k: v for k, v in raw.items() if k in FIELDS or k == 'source'})


def ordered(events) -> tuple:
    """Events in the order they apply: by t (stable)."""
    return tuple(sorted(events, key=lambda e: e.t))


def multiplier(events, ids, t: float):
    """The (B, 6) multiplier m(t) (eq. fault-mult) of agents ``ids`` (in that order), or None when no
    event is in its window at t (then nothing is multiplied)."""
    row = {a: i for i, a in enumerate(ids)}
    m = None
    for e in events:
        i = row.get(e.agent)
        if i is None or not e.active(t):
            continue
        if m is None:
            m = np.ones((len(ids), N_AXES))
        m[i, list(e.axes)] *= e.factor(t)
    return m


class FaultSchedule:
    """The events of one plant (agents ``ids``): ``multiplier(t)`` at a step boundary, ``due(t)``
    the events that take effect at it (each once: what the plant publishes on /plant/events).
    Events of agents that are not in ``ids`` are ignored (a team cut short by ``--agents N``)."""

    def __init__(self, events=(), ids=()):
        self.ids = list(ids)
        self.events = [e for e in ordered(events) if e.agent in set(self.ids)]
        self._announced = 0                            # events[:n] have taken effect (sorted by t)

    def __bool__(self) -> bool:
        return bool(self.events)

    def add(self, ev: FaultEvent) -> None:
        """A live event (its t not before any step already taken: the caller checks)."""
        self.events.insert(self._announced + sum(1 for e in self.events[self._announced:] if e.t <= ev.t), ev)

    def multiplier(self, t: float):
        return multiplier(self.events, self.ids, t) if self.events else None

    def due(self, t: float) -> list:
        out = []
        while self._announced < len(self.events) and self.events[self._announced].t <= t:
            out.append(self.events[self._announced])
            self._announced += 1
        return out

    def applied(self) -> list:
        """The events that have taken effect so far, in order."""
        return self.events[:self._announced]
