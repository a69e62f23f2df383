"""Scenarios are data: a YAML file in the ROS 2 params-file format (see config/paper.yaml).

``load_scenario(path)`` validates it into a :class:`Scenario`; every error is a
:class:`ConfigError` whose message names the file and the parameter.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml

from . import fast
from .controller import UPDATE_ORDERS, NNParams, NominalGains
from .error_functions import SE3ErrorFunction
from .groups.se3 import exp_se3, inv_se3, make_pose
from .model import RigidBodyModel

NS_PER_S = 1_000_000_000


class ConfigError(ValueError):
    """A scenario file or parameter that cannot be used; the message is one line."""


@dataclass(frozen=True)
class AgentSpec:
    id: int
    offset: np.ndarray            # g_bar_l0, pose of the agent in the leader's frame (4x4)
    g0: np.ndarray                # initial pose (4x4)
    xi0: np.ndarray               # initial body twist [omega; v]
    fault_axes: tuple = ()
    fault_start: float = 0.0
    fault_base: float = 1.0
    fault_amp: float = 0.0
    fault_period: float = 30.0


def _exp_one(xi):
    """exp of one se(3) element, compiled when numba is there (called every step by the leader)."""
    if fast.HAVE_NUMBA:
        g = np.zeros((4, 4))
        g[3, 3] = 1.0
        fast.exp_se3_into(xi, g)
        return g
    return exp_se3(xi)


@dataclass(frozen=True)
class LeaderSpec:
    inertia_diag: np.ndarray
    g0: np.ndarray
    xi0: np.ndarray
    ref_offset: np.ndarray        # c in exp(c^) exp(a sin(w t) eta^)
    ref_amplitude: float
    ref_omega: float
    ref_direction: np.ndarray

    def reference(self, t):
        """Desired leader pose, body velocity and acceleration at time t [s] (left-trivialized)."""
        a, w, eta = self.ref_amplitude, self.ref_omega, self.ref_direction
        g = self._g_offset @ _exp_one(a * math.sin(w * t) * eta)
        return g, a * w * math.cos(w * t) * eta, -a * w * w * math.sin(w * t) * eta

    def __post_init__(self):
        object.__setattr__(self, '_g_offset', exp_se3(self.ref_offset))


@dataclass(frozen=True)
class Scenario:
    seed: int
    dt_ns: int
    duration: float
    substeps: int
    gravity: np.ndarray
    settle_time: float
    diverge_pos_err: float
    kp: float
    Gamma: np.ndarray
    K: np.ndarray
    A: np.ndarray
    nn: NNParams
    leader: LeaderSpec
    inertia_base: np.ndarray
    inertia_random: float
    inertia_osc: float
    inertia_period: float
    com_shift: np.ndarray
    drag: float
    dist_amp: np.ndarray
    dist_period: float
    agents: tuple
    params: dict = field(default_factory=dict, compare=False)   # the flat parameters it came from
    source: str = '<memory>'

    @property
    def dt(self) -> float:
        return self.dt_ns / NS_PER_S

    @property
    def agent_ids(self):
        return [a.id for a in self.agents]

    @property
    def gains(self) -> NominalGains:
        return NominalGains(self.kp, self.A)

    def error_function(self) -> SE3ErrorFunction:
        return SE3ErrorFunction(self.Gamma, self.K)

    def agent(self, agent_id: int) -> AgentSpec:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise ConfigError(f'agent id {agent_id} is not in {self.source} (agent_ids: {self.agent_ids})')

    def replace(self, **kw) -> 'Scenario':
        return replace(self, **kw)

    def with_overrides(self, seed=None, dt=None, duration=None) -> 'Scenario':
        kw = {}
        if seed is not None:
            kw['seed'] = _int('seed', seed, self.source, lo=0)
        if dt is not None:
            kw['dt_ns'] = _dt_ns(dt, self.source)
        if duration is not None:
            kw['duration'] = _float('duration', duration, self.source, lo=0.0, open_lo=True)
        return replace(self, **kw)

    # --- what the scenario draws ---------------------------------------------------------
    def inertia_draws(self, agent_id: int) -> np.ndarray:
        """I1, I2, I3, m ~ U(0, inertia_random) for one agent, from generator (seed, id, 0)."""
        rng = np.random.default_rng([self.seed, agent_id, 0])
        return rng.uniform(0.0, self.inertia_random, size=4)

    def initial_V(self, agent_id: int) -> np.ndarray:
        """V_hat(0) ~ N(0, 1/M) (docs/DESIGN.md section 3.4) from generator (seed, id, 1), shape (m, M)."""
        M = 2 * 12 + 3 * 6
        rng = np.random.default_rng([self.seed, agent_id, 1])
        return rng.normal(0.0, 1.0 / math.sqrt(M), size=(self.nn.hidden, M))

    def agent_model(self, ids=None) -> RigidBodyModel:
        """The true dynamics of the given agents (default all), batched in that order."""
        specs = [self.agent(i) for i in (self.agent_ids if ids is None else ids)]
        base = np.array([np.r_[self.inertia_base[:3], [self.inertia_base[3]] * 3] for _ in specs])
        draws = np.array([self.inertia_draws(a.id) for a in specs])
        inertia = base + np.concatenate([draws[:, :3], np.repeat(draws[:, 3:4], 3, axis=1)], axis=1)
        mask = np.zeros((len(specs), 6), bool)
        for i, a in enumerate(specs):
            mask[i, list(a.fault_axes)] = True
        periods = {a.fault_period for a in specs}
        if len(periods) > 1:
            raise ConfigError(f'{self.source}: fault_period must be the same for all agents')
        return RigidBodyModel(
            inertia_diag=inertia, inertia_osc=np.full(len(specs), self.inertia_osc),
            inertia_period=self.inertia_period, gravity=self.gravity,
            com=np.tile(self.com_shift, (len(specs), 1)), drag=np.full(len(specs), self.drag),
            dist_amp=np.tile(self.dist_amp, (len(specs), 1)), dist_period=self.dist_period,
            fault_mask=mask, fault_start=np.array([a.fault_start for a in specs]),
            fault_base=np.array([a.fault_base for a in specs]),
            fault_amp=np.array([a.fault_amp for a in specs]),
            fault_period=periods.pop() if periods else 30.0)

    def leader_model(self) -> RigidBodyModel:
        """The leader's known model: constant inertia, no gravity, drag, disturbance or fault."""
        return RigidBodyModel(inertia_diag=self.leader.inertia_diag[None, :], inertia_osc=np.zeros(1))

    def generated(self, n_agents: int) -> 'Scenario':
        """A team of n agents: the first n of the file, or (n larger) a ring of n generated agents.

        Generated agent k copies agent ((k-1) mod K)+1 of the file (fault, initial error relative
        to its slot, initial twist); slots lie on a ring in the leader's x-y plane with neighbours
        at least 5 m apart (radius >= 10 m).
        """
        n = _int('agents', n_agents, self.source, lo=1)
        if n <= len(self.agents):
            return replace(self, agents=self.agents[:n])
        radius = max(10.0, 5.0 * n / (2 * math.pi))
        agents = []
        for k in range(1, n + 1):
            tmpl = self.agents[(k - 1) % len(self.agents)]
            ang = 2 * math.pi * (k - 1) / n
            offset = make_pose(p=[radius * math.cos(ang), radius * math.sin(ang), 0.0])
            g0 = offset @ inv_se3(tmpl.offset) @ tmpl.g0
            agents.append(replace(tmpl, id=k, offset=offset, g0=g0))
        return replace(self, agents=tuple(agents))


# --- loading and validation ------------------------------------------------------------------

def flatten(d: dict, prefix: str = '') -> dict:
    """Nested dict -> {'a.b.c': value} as ROS 2 flattens a params file."""
    out = {}
    for k, v in d.items():
        key = f'{prefix}{k}'
        if isinstance(v, dict):
            out.update(flatten(v, key + '.'))
        else:
            out[key] = v
    return out


def read_params_file(path) -> dict:
    """The flat parameters of a ROS 2 params file: the `/**` section, then any other node sections
    are ignored here (nodes read their own). A plain mapping without `ros__parameters` also works.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f'config file not found: {path}')
    try:
        doc = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        where = getattr(exc, 'problem_mark', None)
        line = f' at line {where.line + 1}' if where is not None else ''
        raise ConfigError(f'{path}: malformed YAML{line}') from None
    if not isinstance(doc, dict):
        raise ConfigError(f'{path}: expected a mapping at top level')
    section = doc.get('/**', doc)
    if isinstance(section, dict) and 'ros__parameters' in section:
        section = section['ros__parameters']
    if not isinstance(section, dict):
        raise ConfigError(f'{path}: `/**: ros__parameters:` must be a mapping')
    return flatten(section)


def load_scenario(path) -> Scenario:
    return scenario_from_params(read_params_file(path), source=str(path))


def _get(params, key, src):
    if key not in params:
        raise ConfigError(f'{src}: missing parameter `{key}`')
    return params[key]


def _float(key, v, src, lo=None, hi=None, open_lo=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f'{src}: parameter `{key}` must be a number, got {v!r}') from None
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(f'{src}: parameter `{key}` must be finite, got {v}')
    if lo is not None and (v < lo or (open_lo and v == lo)):
        raise ConfigError(f'{src}: parameter `{key}` = {v} is out of range (must be {">" if open_lo else ">="} {lo})')
    if hi is not None and v > hi:
        raise ConfigError(f'{src}: parameter `{key}` = {v} is out of range (must be <= {hi})')
    return v


def _int(key, v, src, lo=None, hi=None):
    if isinstance(v, bool) or not (isinstance(v, int) or (isinstance(v, float) and v.is_integer())):
        try:
            if isinstance(v, str) and v.strip().lstrip('-').isdigit():
                v = int(v)
            else:
                raise ValueError
        except ValueError:
            raise ConfigError(f'{src}: parameter `{key}` must be an integer, got {v!r}') from None
    v = int(v)
    if lo is not None and v < lo or hi is not None and v > hi:
        rng = f'>= {lo}' if hi is None else f'in [{lo}, {hi}]'
        raise ConfigError(f'{src}: parameter `{key}` = {v} is out of range (must be {rng})')
    return v


def _choice(key, v, choices, src):
    if v not in choices:
        raise ConfigError(f'{src}: parameter `{key}` must be one of {", ".join(choices)}, got {v!r}')
    return v


def _vec(key, v, n, src, positive=False):
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise ConfigError(f'{src}: parameter `{key}` must be a list of {n} numbers, got {v!r}')
    out = np.array([_float(f'{key}[{i}]', x, src) for i, x in enumerate(v)])
    if positive and np.any(out <= 0):
        raise ConfigError(f'{src}: parameter `{key}` must be positive, got {list(out)}')
    return out


def _dt_ns(dt, src):
    dt = _float('dt', dt, src, lo=0.0, open_lo=True)
    if dt > 0.1:
        raise ConfigError(f'{src}: parameter `dt` = {dt} is out of range (0, 0.1] s')
    ns = round(dt * NS_PER_S)
    if ns < 1000:
        raise ConfigError(f'{src}: parameter `dt` = {dt} is below 1 us')
    return ns


def scenario_from_params(params: dict, source: str = '<memory>') -> Scenario:
    P, s = params, source

    def g(key):
        return _get(P, key, s)

    nn = NNParams(
        hidden=_int('nn.hidden', g('nn.hidden'), s, lo=1, hi=10000),
        varsigma=_float('nn.varsigma', g('nn.varsigma'), s, lo=0, open_lo=True),
        rho1=_float('nn.rho1', g('nn.rho1'), s, lo=0), rho2=_float('nn.rho2', g('nn.rho2'), s, lo=0),
        gamma1=_float('nn.gamma1', g('nn.gamma1'), s, lo=0, open_lo=True),
        gamma2=_float('nn.gamma2', g('nn.gamma2'), s, lo=0),
        alpha1=_float('nn.alpha1', g('nn.alpha1'), s, lo=0), alpha2=_float('nn.alpha2', g('nn.alpha2'), s, lo=0),
        varpi=_float('nn.varpi', P.get('nn.varpi', 0.0), s, lo=0),
        update_order=_choice('nn.update_order', P.get('nn.update_order', 'learn_first'), UPDATE_ORDERS, s))
    leader = LeaderSpec(
        inertia_diag=_vec('leader.inertia_diag', g('leader.inertia_diag'), 6, s, positive=True),
        g0=make_pose(p=_vec('leader.initial_position', g('leader.initial_position'), 3, s),
                     rotvec=_vec('leader.initial_rotvec', g('leader.initial_rotvec'), 3, s)),
        xi0=_vec('leader.initial_twist', g('leader.initial_twist'), 6, s),
        ref_offset=_vec('leader.ref_offset', g('leader.ref_offset'), 6, s),
        ref_amplitude=_float('leader.ref_amplitude', g('leader.ref_amplitude'), s),
        ref_omega=_float('leader.ref_omega', g('leader.ref_omega'), s),
        ref_direction=_vec('leader.ref_direction', g('leader.ref_direction'), 6, s))
    ids = g('agent_ids')
    if not isinstance(ids, (list, tuple)) or not ids:
        raise ConfigError(f'{s}: parameter `agent_ids` must be a non-empty list of integers')
    ids = [_int('agent_ids', i, s, lo=1, hi=100000) for i in ids]
    if len(set(ids)) != len(ids):
        raise ConfigError(f'{s}: parameter `agent_ids` has duplicates: {ids}')
    agents = []
    for i in ids:
        pre = f'agent_{i}.'
        axes = P.get(pre + 'fault_axes', [])
        if not isinstance(axes, (list, tuple)):
            raise ConfigError(f'{s}: parameter `{pre}fault_axes` must be a list of axis indices 0..5')
        axes = tuple(_int(pre + 'fault_axes', a, s, lo=0, hi=5) for a in axes)
        base = _float(pre + 'fault_base', P.get(pre + 'fault_base', 1.0), s, lo=0, open_lo=True, hi=1.0)
        amp = _float(pre + 'fault_amp', P.get(pre + 'fault_amp', 0.0), s, lo=0)
        if base + amp > 1.0 + 1e-12:
            raise ConfigError(f'{s}: agent_{i} fault efficiency base + amp = {base + amp} exceeds 1')
        agents.append(AgentSpec(
            id=i,
            offset=make_pose(p=_vec(pre + 'offset_position', g(pre + 'offset_position'), 3, s),
                             rotvec=_vec(pre + 'offset_rotvec', P.get(pre + 'offset_rotvec', [0, 0, 0]), 3, s)),
            g0=make_pose(p=_vec(pre + 'initial_position', g(pre + 'initial_position'), 3, s),
                         rotvec=_vec(pre + 'initial_rotvec', P.get(pre + 'initial_rotvec', [0, 0, 0]), 3, s)),
            xi0=_vec(pre + 'initial_twist', P.get(pre + 'initial_twist', [0] * 6), 6, s),
            fault_axes=axes,
            fault_start=_float(pre + 'fault_start', P.get(pre + 'fault_start', 0.0), s),
            fault_base=base, fault_amp=amp,
            fault_period=_float(pre + 'fault_period', P.get(pre + 'fault_period', 30.0), s, lo=0, open_lo=True)))
    A = np.diag(_vec('gains.A_diag', g('gains.A_diag'), 6, s, positive=True))
    return Scenario(
        seed=_int('seed', g('seed'), s, lo=0),
        dt_ns=_dt_ns(g('dt'), s),
        duration=_float('duration', g('duration'), s, lo=0, open_lo=True),
        substeps=_int('plant_substeps', P.get('plant_substeps', 1), s, lo=1, hi=1000),
        gravity=_vec('gravity', g('gravity'), 3, s),
        settle_time=_float('settle_time', P.get('settle_time', 3.0), s, lo=0),
        diverge_pos_err=_float('diverge_pos_err', P.get('diverge_pos_err', 1000.0), s, lo=0, open_lo=True),
        kp=_float('gains.kp', g('gains.kp'), s, lo=0, open_lo=True),
        Gamma=np.diag(_vec('gains.Gamma_diag', g('gains.Gamma_diag'), 3, s, positive=True)),
        K=np.diag(_vec('gains.K_diag', g('gains.K_diag'), 3, s, positive=True)),
        A=A, nn=nn, leader=leader,
        inertia_base=_vec('plant.inertia_base', g('plant.inertia_base'), 4, s, positive=True),
        inertia_random=_float('plant.inertia_random', g('plant.inertia_random'), s, lo=0),
        inertia_osc=_float('plant.inertia_osc', g('plant.inertia_osc'), s, lo=0),
        inertia_period=_float('plant.inertia_period', g('plant.inertia_period'), s, lo=0, open_lo=True),
        com_shift=_vec('plant.com_shift', g('plant.com_shift'), 3, s),
        drag=_float('plant.drag', g('plant.drag'), s, lo=0),
        dist_amp=_vec('plant.disturbance_amplitude', g('plant.disturbance_amplitude'), 6, s),
        dist_period=_float('plant.disturbance_period', g('plant.disturbance_period'), s, lo=0, open_lo=True),
        agents=tuple(agents), params=dict(P), source=s)
