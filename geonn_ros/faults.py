"""Events of a running formation: actuator faults, disturbance changes and controller-gain changes.
One representation for the scenario's ``faults:`` mapping, a live request (the plant's ``fault`` and
``disturbance`` parameters, an agent's ``gains`` parameter; ``geonn-ros fault``), the event topics
(/plant/events, /agent_<i>/events) and ``geonn-ros sim --events-from`` (docs/DESIGN.md section 5.9).
No ROS import.

An :class:`Event` has a ``kind``:

- ``fault`` ``(t, agent, axes, efficiency, ramp, duration)``: from time ``t`` on, agent ``agent``'s
  actuator efficiency on ``axes`` (0..5: torque x y z, then force x y z) is multiplied by
  ``efficiency`` in [0, 1], reached linearly over ``ramp`` seconds, and back to 1 after
  ``duration`` seconds if one is given (eq. fault-event)::

      f_e(t) = 1                                          t < t_e  or  t >= t_e + D_e
      f_e(t) = 1 - (1 - eta_e) min(1, (t - t_e) / r_e)    otherwise (r_e = 0: eta_e)

  and the plant's input matrix is B(t) = I(t)^-1 E(t) M(t) with M = diag(m), m_a = prod f_e(t) over
  the events of the agent that name axis a (eq. fault-mult).
- ``disturbance`` ``(t, agent, axes, scale, ramp, duration)``: the same factor f_e(t) with eta_e =
  ``scale`` in [0, MAX_SCALE] multiplies the scenario's disturbance amplitude of the agent on ``axes``
  (default all six): d(t) = (s(t) * d_amp) sin(2 pi t / T_d), s_a = prod f_e(t) over the disturbance
  events that name axis a (eq. dist-scale).
- ``gains`` ``(t, agent, kp, A_diag, k_d, k_w, lam)``: from the agent's first control step with
  t_k >= t on, its controller runs with these gains (geonn_ros/retune.py; eq. gains-event); the agent
  node owns it and publishes it on /agent_<i>/events.

The plant evaluates M and s at the start of each control step (t_k = k dt) and holds them over the
step, as it holds the wrench: an event applies from the first step k with t_k >= t_e, in ``sim``
and in every mode of the nodes alike. Because E and M are diagonal, B u = I^-1 E (m * u): the
multiplier scales the wrench the actuators deliver (after the input delay and the saturation of
section 5.8), and the compiled kernels stay as they are. With no event in its window nothing is
multiplied (bit for bit the plant without events).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace

import numpy as np

KINDS = ('fault', 'disturbance', 'gains')
#: the fields of each kind of event, as the scenario (``faults.<name>.<field>``), a request and the
#: event topics name them (``kind`` too, default ``fault``)
FIELDS = ('t', 'agent', 'axes', 'efficiency', 'ramp', 'duration')
DISTURBANCE_FIELDS = ('t', 'agent', 'axes', 'scale', 'ramp', 'duration')
#: the controller gains a ``gains`` event may change (scenario keys: gains.kp, gains.A_diag,
#: nn.<variant>.k_d | k_w | lam; which ones a controller has: geonn_ros/retune.py)
GAIN_NAMES = ('kp', 'A_diag', 'k_d', 'k_w', 'lam')
GAIN_FIELDS = ('t', 'agent') + GAIN_NAMES
KIND_FIELDS = {'fault': FIELDS, 'disturbance': DISTURBANCE_FIELDS, 'gains': GAIN_FIELDS}
#: every field any kind has (the scenario's known keys)
ALL_FIELDS = tuple(dict.fromkeys(('kind',) + FIELDS + DISTURBANCE_FIELDS + GAIN_FIELDS))
REQUIRED = {'fault': ('agent', 'axes', 'efficiency'), 'disturbance': ('agent', 'scale'), 'gains': ('agent',)}
N_AXES = 6
MAX_T = 1e5                                           # [s] scenario.MAX_DURATION (below: scenario imports us)
MAX_SCALE = 100.0                                     # the largest disturbance scale a request may ask for
SOURCES = ('scenario', 'live')
EXAMPLE = {'fault': '{agent: 2, axes: [0, 4], efficiency: 0.2}', 'disturbance': '{agent: 2, scale: 3}',
           'gains': '{kp: 2.0}'}


class FaultError(ValueError):
    """An event that cannot be used; ``field`` names what is wrong, ``reason`` says why (one line)."""

    def __init__(self, field: str, reason: str):
        super().__init__(f'{field}: {reason}' if field else reason)
        self.field, self.reason = field, reason


@dataclass(frozen=True)
class Event:
    t: float                       # [s] start
    agent: int
    axes: tuple = ()               # axis indices 0..5, sorted, no duplicates (fault, disturbance)
    value: float = 1.0             # eta: the efficiency (fault) or the scale (disturbance)
    ramp: float = 0.0              # [s] linear ramp from 1 to eta
    duration: float | None = None  # [s] back to 1 at t + duration (None: never)
    source: str = 'scenario'       # 'scenario' (the config's faults: list) or 'live' (set while running)
    kind: str = 'fault'
    gains: tuple = ()              # gains: ((name, value), ...) in GAIN_NAMES order; A_diag a tuple of 6

    @property
    def efficiency(self) -> float:
        return self.value

    @property
    def scale(self) -> float:
        return self.value

    def factor(self, t: float) -> float:
        """f_e(t) (eq. fault-event)."""
        if t < self.t or (self.duration is not None and t >= self.t + self.duration):
            return 1.0
        if self.ramp > 0.0:
            return 1.0 - (1.0 - self.value) * min(1.0, (t - self.t) / self.ramp)
        return self.value

    def active(self, t: float) -> bool:
        return self.t <= t and (self.duration is None or t < self.t + self.duration)

    def to_dict(self) -> dict:
        if self.kind == 'gains':
            return {'kind': 'gains', 't': self.t, 'agent': self.agent,
                    **{k: list(v) if isinstance(v, tuple) else v for k, v in self.gains}, 'source': self.source}
        name = 'efficiency' if self.kind == 'fault' else 'scale'
        return {'kind': self.kind, 't': self.t, 'agent': self.agent, 'axes': list(self.axes), name: self.value,
                'ramp': self.ramp, 'duration': self.duration, 'source': self.source}

    def label(self) -> str:
        """A short mark for a plot: ``a2 x0.2 [0, 4]`` (fault), ``a2 d x3`` (disturbance), ``a2 kp=2``."""
        if self.kind == 'gains':
            return f'a{self.agent} ' + ' '.join(f'{k}={_short(v)}' for k, v in self.gains)
        what = f'x{self.value:g}' if self.kind == 'fault' else f'd x{self.value:g}'
        return f'a{self.agent} {what} {list(self.axes)}'

    def describe(self) -> str:
        when = f' from t = {self.t:g} s'
        if self.kind == 'gains':
            return f'agent {self.agent} gains ' + ', '.join(f'{k} = {_short(v)}' for k, v in self.gains) + when
        more = (f', ramp {self.ramp:g} s' if self.ramp else '') + \
               (f', for {self.duration:g} s' if self.duration is not None else '')
        what = 'efficiency' if self.kind == 'fault' else 'disturbance'
        return f'agent {self.agent} axes {list(self.axes)} {what} x{self.value:g}{when}' + more


def _short(v) -> str:
    return '[' + ', '.join(f'{x:g}' for x in v) + ']' if isinstance(v, (tuple, list)) else f'{v:g}'


def FaultEvent(t, agent, axes, efficiency, ramp=0.0, duration=None, source='scenario') -> Event:
    """An actuator fault event (kind ``fault``)."""
    return Event(t=t, agent=agent, axes=tuple(axes), value=efficiency, ramp=ramp, duration=duration, source=source)


def DisturbanceEvent(t, agent, scale, axes=tuple(range(N_AXES)), ramp=0.0, duration=None,
                     source='scenario') -> Event:
    """A disturbance change (kind ``disturbance``)."""
    return Event(t=t, agent=agent, axes=tuple(axes), value=scale, ramp=ramp, duration=duration, source=source,
                 kind='disturbance')


def GainEvent(t, agent, gains: dict, source='scenario') -> Event:
    """A controller-gain change (kind ``gains``)."""
    return check_event({'kind': 'gains', 't': t, 'agent': agent, **gains, 'source': source})


def _number(field: str, v, lo: float, hi: float, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise FaultError(field, f'must be a number, got {v!r}')
    v = float(v)
    if math.isnan(v):
        raise FaultError(field, 'must be a number, got NaN')
    if not lo <= v <= hi:
        raise FaultError(field, f'= {v:g} is outside {what}')
    return v


def _axes(raw, default=None) -> tuple:
    axes = raw.get('axes', default) if default is not None else raw['axes']
    if axes is None:
        axes = default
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
    return tuple(sorted(set(out)))


def _gains(raw) -> tuple:
    """((name, value), ...) of the gains a ``gains`` event sets; each a finite number (A_diag: 6 of
    them), kp, A_diag, k_d, k_w positive, lam >= 0 (each controller's own ranges: retune.check_gains)."""
    out = []
    for name in GAIN_NAMES:
        v = raw.get(name)
        if v is None:
            continue
        if name == 'A_diag':
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                v = [v] * N_AXES
            if not isinstance(v, (list, tuple)) or len(v) != N_AXES:
                raise FaultError(name, f'must be a list of 6 positive numbers (or one for all six), got {v!r}')
            v = tuple(_number(name, x, 1e-300, math.inf, '(0, inf)') for x in v)
        else:
            v = _number(name, v, 0.0 if name == 'lam' else 1e-300, math.inf,
                        '[0, inf)' if name == 'lam' else '(0, inf)')
        if isinstance(v, float) and math.isinf(v):
            raise FaultError(name, 'must be finite')
        out.append((name, v))
    if not out:
        raise FaultError('', f'a gains event sets at least one of {", ".join(GAIN_NAMES)}')
    return tuple(out)


def check_event(raw, agent_ids=None, source: str = 'scenario', need_t: bool = True, kind: str | None = None) -> Event:
    """A validated :class:`Event` from a mapping with the fields of its kind (``kind``: the mapping's,
    else this argument, else ``fault``); FaultError with one reason otherwise: an unknown field, a
    missing one, an agent not in ``agent_ids`` (when given), an axis outside 0..5, an efficiency
    outside [0, 1], a scale outside [0, MAX_SCALE], a gain that is not a positive number, NaN, t
    negative, a negative ramp, a duration that is not positive. ``need_t`` False: ``t`` may be absent
    (then 0.0: the caller sets the time it applies)."""
    if isinstance(raw, Event):
        raw = raw.to_dict()
    if not isinstance(raw, dict):
        raise FaultError('', f'an event is a mapping of {", ".join(FIELDS)}, got {type(raw).__name__}')
    kind = raw.get('kind', kind or 'fault')
    if kind not in KINDS:
        raise FaultError('kind', f'must be one of {", ".join(KINDS)}, got {kind!r}')
    fields = KIND_FIELDS[kind]
    unknown = [k for k in raw if k not in fields and k not in ('source', 'kind')]
    if unknown:
        raise FaultError(str(unknown[0]), f'unknown field of a {kind} event (its fields: {", ".join(fields)})')
    for k in REQUIRED[kind] + (('t',) if need_t else ()):
        if raw.get(k) is None:
            raise FaultError(k, 'is missing')
    agent = raw['agent']
    if isinstance(agent, float) and agent.is_integer():
        agent = int(agent)
    if isinstance(agent, bool) or not isinstance(agent, int):
        raise FaultError('agent', f'must be an agent id (an integer), got {agent!r}')
    if agent_ids is not None and agent not in set(agent_ids):
        raise FaultError('agent', f'{agent} is not an agent of this run (agents: {", ".join(map(str, agent_ids))})')
    t = _number('t', raw['t'], 0.0, MAX_T, f'[0, {MAX_T:g}] s') if raw.get('t') is not None else 0.0
    src = raw.get('source', source)
    if src not in SOURCES:
        raise FaultError('source', f'must be one of {", ".join(SOURCES)}, got {src!r}')
    if kind == 'gains':
        return Event(t=t, agent=agent, source=src, kind='gains', gains=_gains(raw))
    if kind == 'fault':
        axes = _axes(raw)
        value = _number('efficiency', raw['efficiency'], 0.0, 1.0, '[0, 1]')
    else:
        axes = _axes(raw, default=list(range(N_AXES)))
        value = _number('scale', raw['scale'], 0.0, MAX_SCALE, f'[0, {MAX_SCALE:g}]')
    ramp = _number('ramp', raw.get('ramp') or 0.0, 0.0, MAX_T, f'[0, {MAX_T:g}] s')
    duration = raw.get('duration')
    if duration is not None:
        duration = _number('duration', duration, 0.0, MAX_T, f'(0, {MAX_T:g}] s')
        if duration <= 0.0:
            raise FaultError('duration', f'= {duration:g} must be positive (leave it out: the change stays)')
    return Event(t=t, agent=agent, axes=axes, value=value, ramp=ramp, duration=duration, source=src, kind=kind)


def parse_request(text: str, kind: str = 'fault') -> dict:
    """A live request: a YAML (or JSON) mapping in one string, e.g. ``{agent: 2, axes: [0, 4], efficiency:
    0.2}``; ``at`` is a synonym of ``t``. FaultError if it is not one."""
    import yaml
    example = EXAMPLE[kind]
    if not isinstance(text, str) or not text.strip():
        raise FaultError('', f'empty request: give a mapping such as {example}')
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise FaultError('', f'not a YAML/JSON mapping ({str(exc).splitlines()[0]})') from None
    if not isinstance(raw, dict):
        raise FaultError('', f'not a mapping: {text.strip()[:80]!r} (e.g. {example})')
    raw = {str(k): v for k, v in raw.items()}
    if 'at' in raw:
        if 't' in raw:
            raise FaultError('at', 'give t or at, not both')
        raw['t'] = raw.pop('at')
    if raw.get('kind', kind) != kind:
        raise FaultError('kind', f'this parameter takes {kind} events, got {raw["kind"]!r}')
    raw['kind'] = kind
    return raw


def when_live(ev: Event, timed: bool, now: float, duration: float, next_what: str):
    """The time of a live request (docs/DESIGN.md section 5.9): ``(ev, None)`` with ``ev.t`` set to ``now``
    (the next step boundary) when the request gave none (``timed`` false); ``(None, why)`` when its t is past
    (``next_what``: what ``now`` is, in the refusal) or it falls after the end of the run."""
    if not timed:
        ev = replace(ev, t=now)
    elif ev.t < now:
        return None, f't = {ev.t:g} s is past: the next {next_what} is t = {now:g} s'
    if ev.t > duration:
        return None, f't = {ev.t:g} s is after the end of the run ({duration:g} s)'
    return ev, None


def event_json(ev: Event, **extra) -> str:
    """The event as one JSON object (the event topics' payload; floats round-trip exactly)."""
    return json.dumps({**ev.to_dict(), **extra})


def event_from_json(text: str) -> Event:
    """The event of an event-topic payload (extra keys such as ``step`` are ignored; no ``kind``: a fault)."""
    try:
        raw = json.loads(text)
    except ValueError as exc:
        raise FaultError('', f'not JSON ({exc})') from None
    if not isinstance(raw, dict):
        raise FaultError('', 'not a JSON object')
    fields = KIND_FIELDS.get(raw.get('kind', 'fault'), ())
    return check_event({k: v for k, v in raw.items() if k in fields or k in ('source', 'kind')})


def ordered(events) -> tuple:
    """Events in the order they apply: by t (stable)."""
    return tuple(sorted(events, key=lambda e: e.t))


def multiplier(events, ids, t: float, kind: str = 'fault'):
    """The (B, 6) product of the factors of the ``kind`` events of agents ``ids`` (in that order)
    (eq. fault-mult; disturbance: eq. dist-scale), or None when no such event is in its window at t
    (then nothing is multiplied)."""
    row = {a: i for i, a in enumerate(ids)}
    m = None
    for e in events:
        i = row.get(e.agent)
        if i is None or e.kind != kind or not e.active(t):
            continue
        if m is None:
            m = np.ones((len(ids), N_AXES))
        m[i, list(e.axes)] *= e.factor(t)
    return m


class FaultSchedule:
    """The events of one plant or agent (agents ``ids``, kinds ``kinds``): ``multiplier(t)`` at a step
    boundary, ``due(t)`` the events that take effect at it (each once: what the node publishes on its
    event topic). Events of agents that are not in ``ids`` or of other kinds are ignored (a team cut
    short by ``--agents N``; the plant's faults and disturbances, an agent's gains)."""

    def __init__(self, events=(), ids=(), kinds=('fault', 'disturbance')):
        self.ids = list(ids)
        self.kinds = tuple(kinds)
        self.events = [e for e in ordered(events) if e.agent in set(self.ids) and e.kind in self.kinds]
        self._announced = 0                            # events[:n] have taken effect (sorted by t)

    def __bool__(self) -> bool:
        return bool(self.events)

    def has(self, kind: str) -> bool:
        return any(e.kind == kind for e in self.events)

    def add(self, ev: Event) -> None:
        """A live event (its t not before any step already taken: the caller checks)."""
        self.events.insert(self._announced + sum(1 for e in self.events[self._announced:] if e.t <= ev.t), ev)

    def multiplier(self, t: float, kind: str = 'fault'):
        return multiplier(self.events, self.ids, t, kind) if self.events else None

    def due(self, t: float) -> list:
        out = []
        while self._announced < len(self.events) and self.events[self._announced].t <= t:
            out.append(self.events[self._announced])
            self._announced += 1
        return out

    def applied(self) -> list:
        """The events that have taken effect so far, in order."""
        return self.events[:self._announced]
