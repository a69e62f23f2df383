"""Scenarios are data: a YAML file in the ROS 2 params-file format (see config/paper.yaml).

``load_scenario(path)`` validates it into a :class:`Scenario`; every error is a
:class:`ConfigError` whose message names the file and the parameter (or, for a value given on
the command line, the option). A file may hold only its changes over another one, named by
``extends`` (config/stress/ does this over config/paper.yaml; see :func:`read_params_file`).
The same validation serves ``geonn-ros sim``, ``run`` (before any node starts), every node
(:func:`geonn_ros.nodes.common.declare_scenario`) and ``verify``;
:data:`FLOAT_RANGES` / :data:`INT_RANGES` are also the ranges of the nodes' parameter descriptors.

Limits and why: a run is at most :data:`MAX_DURATION` s of simulated time and
:data:`MAX_STEPS` control steps (1e8 steps is hours of wall time even on the compiled path); a
team has at most :data:`MAX_AGENTS` agents (agent ids 1..MAX_AGENTS). Unknown keys are refused
with the closest known key (a typo would otherwise run with the default).

The file itself (docs/DESIGN.md section 5.3): at most :data:`MAX_CONFIG_BYTES` bytes, YAML nested
at most :data:`MAX_YAML_DEPTH` levels, at most :data:`MAX_YAML_ITEMS` items in one list or
mapping, an ``extends`` chain at most :data:`MAX_EXTENDS` files long; no anchors or aliases, no
key given twice (in one mapping, or once nested and once dotted), and only the ``/**`` section:
another node's section (``/plant: ros__parameters: ...``) is refused, because the scenario
loader does not read it (and ``geonn-ros run`` passes node parameters with ``-p``). The paper's
files are 0.3-5 KB, 5 levels deep, with lists of at most 6 items; the limits are far above any
real scenario and keep a hostile file from costing minutes of parsing or a RecursionError.
Every number, also each component of a vector and each agent's own keys, has a physical range
(:data:`FLOAT_RANGES`, :data:`VECTOR_RANGES`, :data:`AGENT_FLOAT_RANGES`): nothing the
downstream math can overflow on gets in.
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np
import yaml

from .backend import compiled
from .controller import UPDATE_ORDERS, VARIANTS, AdaptiveParams, NNParams, NominalGains, RobustParams, nn_input_size
from .error_functions import SE3ErrorFunction
from .errors import plain, shown
from .faults import ALL_FIELDS as FAULT_FIELDS
from .faults import FaultError, check_event
from .groups import SE3
from .groups.se3 import exp_se3, exp_se3_into, inv_se3, make_pose
from .model import RigidBodyModel
from .realism import RealismSpec
from .units import NS_PER_S

MAX_DURATION = 1e5          # [s] simulated time of one run
MAX_STEPS = 10 ** 8         # control steps of one run (duration / dt)
MAX_AGENTS = 100_000        # agents of one team, and the largest agent id

MAX_CONFIG_BYTES = 1 << 20  # a scenario file [bytes]: 1 MiB (paper.yaml is 5 KB; ~2,500 agents written out)
MAX_YAML_DEPTH = 32         # nesting of mappings and lists (paper.yaml: 5)
MAX_YAML_ITEMS = MAX_AGENTS  # items of one list or mapping (an `agent_ids` of every allowed id fits)
MAX_EXTENDS = 16            # files in one `extends` chain (config/stress/: 2)

#: closed ranges [lo, hi] of the numeric scenario parameters: checked by :func:`scenario_from_params`
#: (and so by sim, run, verify) and set as the nodes' ParameterDescriptor ranges (ROS enforces them)
FLOAT_RANGES = {
    'dt': (1e-6, 0.1), 'duration': (1e-3, MAX_DURATION), 'settle_time': (0.0, MAX_DURATION),
    'diverge_pos_err': (1e-6, 1e9),
    'gains.kp': (1e-6, 1e6), 'nn.varsigma': (1e-9, 1e6), 'nn.rho1': (0.0, 1e9), 'nn.rho2': (0.0, 1e9),
    'nn.gamma1': (1e-9, 1e9), 'nn.gamma2': (0.0, 1e9), 'nn.alpha1': (0.0, 1e6), 'nn.alpha2': (0.0, 1e6),
    'nn.varpi': (0.0, 1e9), 'plant.drag': (0.0, 1e6), 'plant.inertia_random': (0.0, 1e6),
    'nn.robust.k_w': (1e-9, 1e12), 'nn.robust.k_d': (1e-9, 1e9), 'nn.robust.lam': (0.0, 1e6),
    'nn.robust.eps': (1e-9, 1e6), 'nn.robust.nu': (1e-9, 1e9), 'nn.robust.b_max': (1e-9, 1e9),
    **{f'nn.adaptive.{k}': (0.0 if k in ('lam', 'dither', 'u_limit', 's_dead') else 1e-9, 1e12)
       for k in ('k_w', 'k_d', 'lam', 'eps', 'nu', 'c_d', 'c_w', 'dither', 'tau_b', 'b_init', 'u_limit', 's_dead',
                 'guard_n')},
    'plant.inertia_osc': (0.0, 1e6), 'plant.inertia_period': (1e-6, 1e9), 'plant.disturbance_period': (1e-6, 1e9),
    # plant realism (docs/DESIGN.md section 5.8): noise std per axis (a number: every axis; else a
    # list, each entry in this range), per-axis wrench limits (0: unlimited)
    'plant.noise.position': (0.0, 1e3), 'plant.noise.attitude': (0.0, math.pi), 'plant.noise.twist': (0.0, 1e6),
    'plant.u_limit': (0.0, 1e12),
    'leader.ref_amplitude': (-1e3, 1e3), 'leader.ref_omega': (-1e3, 1e3),
}
INT_RANGES = {'seed': (0, 2 ** 31 - 1), 'plant_substeps': (1, 1000), 'nn.hidden': (1, 10000),
              'agents': (1, MAX_AGENTS),
              'plant.input_delay_steps': (0, 10000), 'plant.output_delay_steps': (0, 10000)}
#: plant realism keys: (key, vector width); the noise keys also take one number for every axis
REALISM_VECTORS = (('plant.noise.position', 3), ('plant.noise.attitude', 3), ('plant.noise.twist', 6),
                   ('plant.u_limit', 6))

_ROT = (-2 * math.pi, 2 * math.pi)   # a rotation vector's component [rad]: every rotation, twice over
_POS = (-1e6, 1e6)                   # a position [m]: 1000 km
_VEL = (-1e3, 1e3)                   # a body twist's component [rad/s, m/s]
#: closed range [lo, hi] of every component of a vector parameter (``agent_<id>.`` keys by their
#: suffix); a 6-vector [omega; v] may give two ranges, rotation part then translation part
VECTOR_RANGES = {
    'gravity': (-1e3, 1e3), 'plant.com_shift': (-1e3, 1e3), 'plant.disturbance_amplitude': (-1e6, 1e6),
    'gains.Gamma_diag': (1e-9, 1e9), 'gains.K_diag': (1e-9, 1e9), 'gains.A_diag': (1e-9, 1e9),
    'plant.inertia_base': (1e-6, 1e9), 'leader.inertia_diag': (1e-6, 1e9),
    'leader.initial_position': _POS, 'leader.initial_rotvec': _ROT, 'leader.initial_twist': _VEL,
    'leader.ref_offset': (_ROT, _POS), 'leader.ref_direction': (-1e3, 1e3),
    'offset_position': _POS, 'offset_rotvec': _ROT, 'initial_position': _POS, 'initial_rotvec': _ROT,
    'initial_twist': _VEL,
}
#: closed ranges of each agent's scalar keys (``agent_<id>.fault_*``); fault_base is also > 0
AGENT_FLOAT_RANGES = {'fault_start': (0.0, MAX_DURATION), 'fault_base': (0.0, 1.0), 'fault_amp': (0.0, 1.0),
                      'fault_period': (1e-6, 1e9)}

#: every key of the `/**` section (``agent_<id>.`` keys in AGENT_KEYS); ``extends`` names a base file
ROBUST_KEYS = ('k_w', 'k_d', 'lam', 'eps', 'nu', 'b_max')     # nn.robust.* (nn.variant: robust)
_ROBUST_DEFAULTS = RobustParams()
ADAPTIVE_KEYS = ('k_w', 'k_d', 'lam', 'eps', 'nu', 'c_d', 'c_w', 'dither', 'tau_b', 'b_init', 'u_limit', 's_dead',
                 'guard_n')                                  # nn.adaptive.* (nn.variant: adaptive)
_ADAPTIVE_DEFAULTS = AdaptiveParams()
SCENARIO_KEYS = frozenset({
    'extends', 'agents', 'seed', 'dt', 'duration', 'plant_substeps', 'gravity', 'settle_time', 'diverge_pos_err',
    'gains.kp', 'gains.Gamma_diag', 'gains.K_diag', 'gains.A_diag',
    'nn.hidden', 'nn.varsigma', 'nn.rho1', 'nn.rho2', 'nn.gamma1', 'nn.gamma2', 'nn.alpha1', 'nn.alpha2',
    'nn.varpi', 'nn.update_order', 'nn.variant', *(f'nn.robust.{k}' for k in ROBUST_KEYS),
    *(f'nn.adaptive.{k}' for k in ADAPTIVE_KEYS),
    'leader.inertia_diag', 'leader.initial_position', 'leader.initial_rotvec', 'leader.initial_twist',
    'leader.ref_offset', 'leader.ref_amplitude', 'leader.ref_omega', 'leader.ref_direction',
    'plant.inertia_base', 'plant.inertia_random', 'plant.inertia_osc', 'plant.inertia_period', 'plant.com_shift',
    'plant.drag', 'plant.disturbance_amplitude', 'plant.disturbance_period', 'agent_ids',
    *(k for k, _ in REALISM_VECTORS), 'plant.input_delay_steps', 'plant.output_delay_steps'})
AGENT_KEYS = frozenset({'offset_position', 'offset_rotvec', 'initial_position', 'initial_rotvec', 'initial_twist',
                        'fault_axes', 'fault_start', 'fault_base', 'fault_amp', 'fault_period'})

#: ``source`` of values given on the command line: messages name the option, not the file
COMMAND_LINE = '<command line>'
OPTION_NAMES = {'duration': '--duration', 'seed': '--seed', 'dt': '--dt', 'agents': '--agents'}


class ConfigError(ValueError):
    """A scenario file or parameter that cannot be used; the message is one line."""


def _where(key: str, src: str) -> str:
    """Who the message blames: ``option --duration`` or ``config.yaml: parameter `duration```."""
    if src == COMMAND_LINE:
        return f'option {OPTION_NAMES.get(key, key)}'
    return f'{shown(src)}: parameter `{shown(key)}`'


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
    if compiled():
        g = np.zeros((4, 4))
        g[3, 3] = 1.0
        exp_se3_into(xi, g)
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
    realism: RealismSpec = field(default_factory=RealismSpec)   # ideal plant unless plant.noise.* etc. are set
    faults: tuple = ()             # scheduled FaultEvents (``faults.<name>.*``, geonn_ros/faults.py), by t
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

    @cached_property
    def _by_id(self) -> dict:
        return {a.id: a for a in self.agents}

    def agent(self, agent_id: int) -> AgentSpec:
        a = self._by_id.get(agent_id)
        if a is not None:
            return a
        raise ConfigError(f'agent id {agent_id} is not in {self.source} (agent_ids: {self.agent_ids})')

    def replace(self, **kw) -> 'Scenario':
        return replace(self, **kw)

    def with_overrides(self, seed=None, dt=None, duration=None, source: str = COMMAND_LINE) -> 'Scenario':
        """The scenario with these values replaced; errors blame ``source`` (default: the options)."""
        kw = {}
        if seed is not None:
            kw['seed'] = _ranged_int('seed', seed, source)
        if dt is not None:
            kw['dt_ns'] = _dt_ns(dt, source)
        if duration is not None:
            kw['duration'] = _ranged_float('duration', duration, source)
        if not kw:
            return self
        _check_steps(kw.get('duration', self.duration), kw.get('dt_ns', self.dt_ns),
                     source if (duration is not None or dt is not None) else self.source,
                     'dt' if duration is None else 'duration')
        return replace(self, **kw)

    # --- what the scenario draws ---------------------------------------------------------
    def inertia_draws(self, agent_id: int) -> np.ndarray:
        """I1, I2, I3, m ~ U(0, inertia_random) for one agent, from generator (seed, id, 0)."""
        rng = np.random.default_rng([self.seed, agent_id, 0])
        return rng.uniform(0.0, self.inertia_random, size=4)

    def initial_V(self, agent_id: int) -> np.ndarray:
        """V_hat(0) ~ N(0, 1/M) (docs/DESIGN.md section 3.4) from generator (seed, id, 1), shape (m, M)."""
        M = nn_input_size(SE3)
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

    def generated(self, n_agents: int, source: str = COMMAND_LINE) -> 'Scenario':
        """A team of n agents: the first n of the file, or (n larger) n generated agents.

        Generated agent k copies agent ((k-1) mod K)+1 of the file (fault, initial error relative
        to its slot, initial twist); the slots are :func:`lattice_slots`.
        """
        n = _ranged_int('agents', n_agents, source)
        if n <= len(self.agents):
            return replace(self, agents=self.agents[:n])
        agents = []
        for k, p in enumerate(lattice_slots(n), start=1):
            tmpl = self.agents[(k - 1) % len(self.agents)]
            offset = make_pose(p=p)
            g0 = offset @ inv_se3(tmpl.offset) @ tmpl.g0
            agents.append(replace(tmpl, id=k, offset=offset, g0=g0))
        return replace(self, agents=tuple(agents))


#: generated slots: the lattice spacing (the least distance between two agents) and the least
#: distance of a slot from the leader [m]
SLOT_SPACING, SLOT_MIN_RADIUS = 5.0, 10.0


def lattice_slots(n: int) -> list:
    """n slot positions [m] in the leader's frame: the points of a cubic lattice of spacing 5 m
    that lie at least 10 m from the leader, nearest first (ties: larger x, then y, then z first).
    Neighbours are at least 5 m apart and the team's radius grows as n^(1/3): about 31 m for 1000
    agents. (A single ring grows as n: 796 m for 1000, and the leader's first angular acceleration,
    4.3 rad/s^2, then asks thousands of m/s^2 of its far slots: docs/DESIGN.md section 5.7.)"""
    lo = (SLOT_MIN_RADIUS / SLOT_SPACING) ** 2                   # in lattice units, squared
    half = int(SLOT_MIN_RADIUS / SLOT_SPACING) + int((3 * n / (4 * math.pi)) ** (1 / 3)) + 1
    while True:
        pts = sorted(((i * i + j * j + k * k, -i, -j, -k)
                      for i in range(-half, half + 1) for j in range(-half, half + 1)
                      for k in range(-half, half + 1) if i * i + j * j + k * k >= lo))
        # every point nearer than the cube's half-width is in: the first n are the nearest n
        inside = [q for q in pts if q[0] <= half * half]
        if len(inside) >= n:
            return [[SLOT_SPACING * -q[1], SLOT_SPACING * -q[2], SLOT_SPACING * -q[3]] for q in inside[:n]]
        half += 1


# --- loading and validation ------------------------------------------------------------------

def flatten(d: dict, prefix: str = '', src: str | None = None) -> dict:
    """Nested dict -> {'a.b.c': value} as ROS 2 flattens a params file. A key given twice, once
    nested (``nn: {rho1: ...}``) and once dotted (``nn.rho1: ...``), is a ConfigError."""
    out = {}
    for k, v in d.items():
        key = f'{prefix}{k}'
        items = flatten(v, key + '.', src).items() if isinstance(v, dict) else ((key, v),)
        for kk, vv in items:
            if kk in out:
                raise ConfigError(f'{shown(src or "<memory>")}: parameter `{shown(kk)}` is given twice '
                                  '(once nested, once as a dotted key)')
            out[kk] = vv
    return out


_YAML_BASE = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)      # libyaml when PyYAML has it: 5x faster


class DuplicateKeyError(yaml.YAMLError):
    def __init__(self, key, line: int, first: int):
        super().__init__(f'line {line}: key `{shown(key)}` is given twice (first at line {first}); '
                         'YAML would keep the last one silently')


class ScenarioLoader(_YAML_BASE):
    """PyYAML's safe loader, refusing a key given twice in one mapping (PyYAML keeps the last)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: dict = {}
            for key_node, _value in node.value:
                if key_node.tag == 'tag:yaml.org,2002:merge':
                    continue
                key = self.construct_object(key_node, deep=True)
                line = key_node.start_mark.line + 1
                try:
                    if key in seen:
                        raise DuplicateKeyError(key, line, seen[key])
                    seen[key] = line
                except TypeError:                         # unhashable key: the base class says so
                    break
        return super().construct_mapping(node, deep)


def _yaml_shape_error(root, path) -> str | None:
    """What makes the composed document unusable (too deep, too long, an alias), or None."""
    stack, seen = [(root, 1)], set()
    while stack:
        node, depth = stack.pop()
        if id(node) in seen:
            return (f'line {node.start_mark.line + 1}: YAML aliases (`*name`) are not supported in a scenario '
                    'file; write the value out')
        seen.add(id(node))
        if isinstance(node, yaml.ScalarNode):
            continue
        line = node.start_mark.line + 1
        if depth > MAX_YAML_DEPTH:
            return f'line {line}: YAML nested deeper than {MAX_YAML_DEPTH} levels (the limit of a scenario file)'
        if len(node.value) > MAX_YAML_ITEMS:
            what = 'list' if isinstance(node, yaml.SequenceNode) else 'mapping'
            return (f'line {line}: a {what} of {len(node.value)} items (a scenario file allows at most '
                    f'{MAX_YAML_ITEMS} in one list or mapping)')
        children = node.value if isinstance(node, yaml.SequenceNode) else [n for kv in node.value for n in kv]
        stack.extend((c, depth + 1) for c in children)
    return None


def load_yaml(text: str, path) -> object:
    """The YAML document of a scenario file, with the limits of the module docstring; ConfigError
    (one line, naming the file and the line) for anything malformed or beyond them."""
    where = shown(path)
    loader = ScenarioLoader(text)
    try:
        root = loader.get_single_node()
        if root is None:
            return None
        problem = _yaml_shape_error(root, path)
        if problem:
            raise ConfigError(f'{where}: {problem}')
        return loader.construct_document(root)
    except ConfigError:
        raise
    except DuplicateKeyError as exc:
        raise ConfigError(f'{where}: {exc}') from None
    except RecursionError:                                # the pure-Python composer, without libyaml
        raise ConfigError(f'{where}: YAML nested deeper than {MAX_YAML_DEPTH} levels '
                          '(the limit of a scenario file)') from None
    except ValueError:                                    # int() of a scalar past Python's 4300 digits
        raise ConfigError(f'{where}: malformed YAML: a number too long to read') from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        line = f' at line {mark.line + 1}' if mark is not None else ''
        if 'nesting depth' in str(getattr(exc, 'problem', '')):       # libyaml's own limit (1000)
            raise ConfigError(f'{where}:{line.replace(" at", "")}: YAML nested deeper than {MAX_YAML_DEPTH} levels '
                              '(the limit of a scenario file)') from None
        raise ConfigError(f'{where}: malformed YAML{line}') from None
    finally:
        loader.dispose()


def _node_section_error(doc: dict) -> str | None:
    """A section the scenario loader would not read: another node's, or a key beside `ros__parameters`."""
    why = ('a scenario file is read from its `/**: ros__parameters:` section only; give a node\'s own '
           'parameters with -p (`--ros-args -p name:=value`) or a --params-file of their own')
    if '/**' in doc:
        for k in doc:
            if k != '/**':
                return f'section `{shown(k)}` is not read: {why}'
        section = doc['/**']
        if isinstance(section, dict) and 'ros__parameters' in section:
            for k in section:
                if k != 'ros__parameters':
                    return f'`/**` holds `{shown(k)}` beside `ros__parameters`; it is not read: {why}'
        return None
    for k, v in doc.items():
        if k != 'ros__parameters' and isinstance(v, dict) and 'ros__parameters' in v:
            return f'section `{shown(k)}` is not read: {why}'
    return None


def read_params_file(path, _chain=()) -> dict:
    """The flat parameters of a ROS 2 params file: its `/**: ros__parameters:` section (a plain
    mapping without `ros__parameters` also works). Any other node's section is refused (see the
    module docstring), as are the YAML limits there.

    ``extends: <path>`` in that section (relative to the directory of the file that names it)
    makes the file a set of changes over another scenario file: the named file's parameters are
    read first (its own ``extends`` too; a cycle is an error) and this file's are merged over them
    key by key, as a deep merge of the mappings (a list or scalar replaces the base's value whole).
    ``extends`` names a file, not a parameter: it is not in the result.
    """
    p = Path(path)
    where = shown(path)
    if not p.is_file():
        raise ConfigError(f'config file not found: {where}')
    try:
        size = p.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise ConfigError(f'{where}: {size} bytes, larger than a scenario file may be '
                              f'({MAX_CONFIG_BYTES} bytes = {MAX_CONFIG_BYTES >> 20} MiB)')
        with p.open('rb') as f:
            data = f.read(MAX_CONFIG_BYTES + 1)
        if len(data) > MAX_CONFIG_BYTES:
            raise ConfigError(f'{where}: larger than a scenario file may be ({MAX_CONFIG_BYTES} bytes)')
        text = data.decode('utf-8')
    except OSError as exc:
        raise ConfigError(f'{where}: cannot read: {exc.strerror}') from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f'{where}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start})') \
            from None
    doc = load_yaml(text, path)
    if not isinstance(doc, dict):
        raise ConfigError(f'{where}: expected a mapping at top level')
    problem = _node_section_error(doc)
    if problem:
        raise ConfigError(f'{where}: {problem}')
    section = doc.get('/**', doc)
    if isinstance(section, dict) and 'ros__parameters' in section:
        section = section['ros__parameters']
    if not isinstance(section, dict):
        raise ConfigError(f'{where}: `/**: ros__parameters:` must be a mapping')
    flat = flatten(section, src=where)
    return _extend(flat, p, _chain) if 'extends' in flat else flat


def _extend(flat: dict, p: Path, chain) -> dict:
    """``flat`` (the parameters of file p, with its `extends`) merged over the file it extends."""
    ext = flat.pop('extends')
    if not isinstance(ext, str) or not ext.strip():
        raise ConfigError(f'{shown(p)}: `extends` must be the path of a scenario file, got {plain(ext)}')
    base_path, chain = p.parent / ext, (*chain, p.resolve())
    if len(chain) >= MAX_EXTENDS:
        raise ConfigError(f'{shown(p)}: `extends` chain longer than {MAX_EXTENDS} files')
    if base_path.resolve() in chain:
        raise ConfigError(f'{shown(p)}: `extends: {shown(ext)}` makes a cycle')
    if not base_path.is_file():
        raise ConfigError(f'{shown(p)}: `extends` file not found: {shown(ext)} (looked for {shown(base_path)})')
    base = read_params_file(base_path, chain)
    for k in flat:                 # a key set here replaces the base's whole subtree and its parents' values
        for b in [b for b in base if b.startswith(k + '.') or k.startswith(b + '.')]:
            del base[b]
    return {**base, **flat}


def packaged_config(name: str = 'paper.yaml') -> str:
    """A config file shipped with the package: the install's share directory (pip, colcon), else the
    source tree's config/ (an editable install)."""
    import sys
    for p in (Path(sys.prefix) / 'share' / 'geonn_ros' / 'config' / name,
              Path(__file__).resolve().parents[1] / 'config' / name):
        if p.is_file():
            return str(p)
    return str(Path('config') / name)


def load_scenario(path) -> Scenario:
    return scenario_from_params(read_params_file(path), source=shown(path))


def scenario_from_args(args) -> Scenario:
    """The scenario of a command: ``args.config`` with the options ``--seed``, ``--dt``,
    ``--duration`` and ``--agents`` (any of them may be absent or None) applied; an option's bad
    value is blamed on the option."""
    sc = load_scenario(args.config).with_overrides(seed=getattr(args, 'seed', None), dt=getattr(args, 'dt', None),
                                                   duration=getattr(args, 'duration', None))
    if getattr(args, 'agents', None) is not None:
        sc = sc.generated(args.agents)
    return sc


def _get(params, key, src):
    if key not in params:
        raise ConfigError(f'{src}: missing parameter `{key}`')
    return params[key]


def _float(key, v, src, lo=None, hi=None, open_lo=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        try:
            v = float(v)
        except (TypeError, ValueError, OverflowError):
            raise ConfigError(f'{_where(key, src)} must be a number, got {plain(v)}') from None
    try:
        v = float(v)
    except OverflowError:                                 # an int beyond the double range
        raise ConfigError(f'{_where(key, src)} must be finite, got an integer of {len(str(v))} digits') from None
    if not math.isfinite(v):
        raise ConfigError(f'{_where(key, src)} must be finite, got {plain(v)}')
    if lo is not None and hi is not None and not open_lo and not (lo <= v <= hi):
        raise ConfigError(f'{_where(key, src)} = {plain(v)} is out of range (must be in [{plain(lo)}, {plain(hi)}])')
    if lo is not None and (v < lo or (open_lo and v == lo)):
        raise ConfigError(f'{_where(key, src)} = {plain(v)} is out of range '
                          f'(must be {">" if open_lo else ">="} {plain(lo)})')
    if hi is not None and v > hi:
        raise ConfigError(f'{_where(key, src)} = {plain(v)} is out of range (must be <= {plain(hi)})')
    return v


def _int(key, v, src, lo=None, hi=None):
    if isinstance(v, bool) or not (isinstance(v, int) or (isinstance(v, float) and v.is_integer())):
        try:
            if isinstance(v, str) and v.strip().lstrip('-').isdigit():
                v = int(v)
            else:
                raise ValueError
        except ValueError:
            raise ConfigError(f'{_where(key, src)} must be an integer, got {plain(v)}') from None
    v = int(v)
    if lo is not None and v < lo or hi is not None and v > hi:
        rng = f'>= {lo}' if hi is None else f'in [{lo}, {hi}]'
        shown = v if len(str(v)) <= 30 else f'an integer of {len(str(abs(v)))} digits'
        raise ConfigError(f'{_where(key, src)} = {shown} is out of range (must be {rng})')
    return v


def _ranged_float(key, v, src):
    lo, hi = FLOAT_RANGES[key]
    return _float(key, v, src, lo=lo, hi=hi)


def _ranged_int(key, v, src):
    lo, hi = INT_RANGES[key]
    return _int(key, v, src, lo=lo, hi=hi)


def _choice(key, v, choices, src):
    if v not in choices:
        raise ConfigError(f'{_where(key, src)} must be one of {", ".join(choices)}, got {plain(v)}')
    return v


def _component_ranges(key: str, n: int):
    """[(lo, hi)] * n for a vector parameter from VECTOR_RANGES (by its suffix for agent keys)."""
    ak = _agent_key(key)
    rng = VECTOR_RANGES.get(ak[1] if ak is not None else key)
    if rng is None:
        return [None] * n
    if isinstance(rng[0], tuple):                          # (rotation part, translation part)
        return [rng[0]] * (n // 2) + [rng[1]] * (n - n // 2)
    return [rng] * n


def _vec(key, v, n, src, positive=False):
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise ConfigError(f'{_where(key, src)} must be a list of {n} numbers, got {plain(v)}')
    out = np.array([_float(f'{key}[{i}]', x, src) for i, x in enumerate(v)])
    if positive and np.any(out <= 0):
        raise ConfigError(f'{_where(key, src)} must be positive, got {plain(out)}')
    for i, (x, rng) in enumerate(zip(out, _component_ranges(key, n))):
        if rng is not None and not rng[0] <= x <= rng[1]:
            raise ConfigError(f'{_where(f"{key}[{i}]", src)} = {plain(x)} is out of range '
                              f'(must be in [{plain(rng[0])}, {plain(rng[1])}])')
    return out


def _realism(P: dict, src: str) -> RealismSpec:
    """plant.noise.*, plant.u_limit, plant.{input,output}_delay_steps (absent: the ideal plant)."""
    vecs = {}
    for key, n in REALISM_VECTORS:
        v = P.get(key, 0.0)
        lo, hi = FLOAT_RANGES[key]
        if isinstance(v, (list, tuple)):
            if len(v) != n:
                one = ' or one number' if key != 'plant.u_limit' else ''
                raise ConfigError(f'{_where(key, src)} must be a list of {n} numbers{one}, got {plain(v)}')
            vecs[key] = np.array([_float(f'{key}[{i}]', x, src, lo=lo, hi=hi) for i, x in enumerate(v)])
        elif key == 'plant.u_limit' and not (v == 0 and not isinstance(v, bool)):
            raise ConfigError(f'{_where(key, src)} must be a list of 6 numbers (torque then force; 0: unlimited), '
                              f'got {plain(v)}')
        else:
            vecs[key] = np.full(n, _float(key, v, src, lo=lo, hi=hi))
    return RealismSpec(
        noise_position=vecs['plant.noise.position'], noise_attitude=vecs['plant.noise.attitude'],
        noise_twist=vecs['plant.noise.twist'], u_limit=vecs['plant.u_limit'],
        input_delay_steps=_ranged_int('plant.input_delay_steps', P.get('plant.input_delay_steps', 0), src),
        output_delay_steps=_ranged_int('plant.output_delay_steps', P.get('plant.output_delay_steps', 0), src))


def _agent_float(a: int, key: str, P: dict, default: float, src: str, open_lo: bool = False) -> float:
    lo, hi = AGENT_FLOAT_RANGES[key]
    name = f'agent_{a}.{key}'
    return _float(name, P.get(name, default), src, lo=lo, hi=hi, open_lo=open_lo)


def _dt_ns(dt, src):
    lo, hi = FLOAT_RANGES['dt']
    dt = _float('dt', dt, src, lo=lo, hi=hi)
    return round(dt * NS_PER_S)


def _check_steps(duration: float, dt_ns: int, src: str, key: str = 'duration') -> int:
    """duration / dt must be 1 .. MAX_STEPS control steps; returns the step count."""
    n = duration * NS_PER_S / dt_ns
    if round(n) < 1:
        raise ConfigError(f'{_where(key, src)}: duration {plain(duration)} s is shorter than one control '
                          f'period dt = {plain(dt_ns / NS_PER_S)} s')
    if n > MAX_STEPS:
        raise ConfigError(f'{_where(key, src)}: duration {plain(duration)} s at dt {plain(dt_ns / NS_PER_S)} s is '
                          f'{n:.3g} control steps, above the limit of {MAX_STEPS:.0e} (hours of wall time)')
    return int(round(n))


def _agent_key(key: str):
    """``agent_12.fault_axes`` -> (12, 'fault_axes'); None for any other key."""
    head, dot, tail = key.partition('.')
    if dot and head.startswith('agent_') and head[6:].isdigit():
        return int(head[6:]), tail
    return None


def _fault_key(key: str):
    """``faults.f1.efficiency`` -> ('f1', 'efficiency'); None for any other key."""
    parts = key.split('.')
    if len(parts) == 3 and parts[0] == 'faults' and parts[1]:
        return parts[1], parts[2]
    return None


def _faults(P: dict, ids, src: str) -> tuple:
    """The scheduled fault events, ``faults.<name>.<field>`` (a ROS params file holds no list of
    mappings: each event is a named mapping), validated against the team ``ids``; sorted by t."""
    by_name: dict = {}
    for key, v in P.items():
        fk = _fault_key(key)
        if fk is not None:
            by_name.setdefault(fk[0], {})[fk[1]] = v
    events = []
    for name, raw in sorted(by_name.items()):
        try:
            events.append(check_event(raw, ids))
        except FaultError as exc:
            where = f'faults.{name}.{exc.field}' if exc.field else f'faults.{name}'
            raise ConfigError(f'{shown(src)}: parameter `{shown(where)}` {exc.reason}') from None
    return tuple(sorted(events, key=lambda e: e.t))


def check_known_keys(params: dict, src: str) -> None:
    """Refuse a key no part of the scenario reads, naming the closest known one (a typo such as
    ``nn.rho_1`` would otherwise run with the default)."""
    for key in params:
        if key in SCENARIO_KEYS:
            continue
        ak = _agent_key(key)
        if ak is not None and ak[1] in AGENT_KEYS:
            continue
        fk = _fault_key(key)
        if fk is not None and fk[1] in FAULT_FIELDS:
            continue
        if fk is None and (key == 'faults' or key.startswith('faults.')):
            raise ConfigError(f'{shown(src)}: parameter `{shown(key)}`: write each fault as a named mapping, '
                              'faults: {f1: {t: 5.0, agent: 2, axes: [0, 4], efficiency: 0.2}} (a ROS params '
                              'file holds no list of mappings; docs/DESIGN.md section 5.9)')
        if fk is not None:
            close = difflib.get_close_matches(fk[1], FAULT_FIELDS, n=1, cutoff=0.5)
            hint = f' (did you mean `faults.{fk[0]}.{close[0]}`?)' if close else ''
            raise ConfigError(f'{shown(src)}: unknown parameter `{shown(key)}`{hint} (a fault event has '
                              f'{", ".join(FAULT_FIELDS)}: docs/DESIGN.md section 5.9)')
        if ak is not None:
            pool = [f'agent_{ak[0]}.{k}' for k in sorted(AGENT_KEYS)]
        else:
            pool = sorted(SCENARIO_KEYS - {'extends'})
        close = difflib.get_close_matches(key, pool, n=1, cutoff=0.5)
        hint = f' (did you mean `{close[0]}`?)' if close else ''
        raise ConfigError(f'{shown(src)}: unknown parameter `{shown(key)}`{hint}')


def scenario_from_params(params: dict, source: str = '<memory>') -> Scenario:
    P, s = params, source
    check_known_keys(P, s)

    def g(key):
        return _get(P, key, s)

    def f(key, default=None):                              # a number in its FLOAT_RANGES range
        return _ranged_float(key, g(key) if default is None else P.get(key, default), s)

    def i(key, default=None):
        return _ranged_int(key, g(key) if default is None else P.get(key, default), s)

    nn = NNParams(
        hidden=i('nn.hidden'), varsigma=f('nn.varsigma'), rho1=f('nn.rho1'), rho2=f('nn.rho2'),
        gamma1=f('nn.gamma1'), gamma2=f('nn.gamma2'), alpha1=f('nn.alpha1'), alpha2=f('nn.alpha2'),
        varpi=f('nn.varpi', 0.0),
        update_order=_choice('nn.update_order', P.get('nn.update_order', 'learn_first'), UPDATE_ORDERS, s),
        variant=_choice('nn.variant', P.get('nn.variant', 'paper'), VARIANTS, s),
        robust=RobustParams(**{k: f(f'nn.robust.{k}', getattr(_ROBUST_DEFAULTS, k)) for k in ROBUST_KEYS}),
        adaptive=AdaptiveParams(**{k: f(f'nn.adaptive.{k}', getattr(_ADAPTIVE_DEFAULTS, k)) for k in ADAPTIVE_KEYS}))
    leader = LeaderSpec(
        inertia_diag=_vec('leader.inertia_diag', g('leader.inertia_diag'), 6, s, positive=True),
        g0=make_pose(p=_vec('leader.initial_position', g('leader.initial_position'), 3, s),
                     rotvec=_vec('leader.initial_rotvec', g('leader.initial_rotvec'), 3, s)),
        xi0=_vec('leader.initial_twist', g('leader.initial_twist'), 6, s),
        ref_offset=_vec('leader.ref_offset', g('leader.ref_offset'), 6, s),
        ref_amplitude=f('leader.ref_amplitude'), ref_omega=f('leader.ref_omega'),
        ref_direction=_vec('leader.ref_direction', g('leader.ref_direction'), 6, s))
    ids = g('agent_ids')
    if not isinstance(ids, (list, tuple)) or not ids:
        raise ConfigError(f'{s}: parameter `agent_ids` must be a non-empty list of integers')
    ids = [_int('agent_ids', a, s, lo=1, hi=MAX_AGENTS) for a in ids]
    if len(set(ids)) != len(ids):
        raise ConfigError(f'{s}: parameter `agent_ids` has duplicates: {plain(ids)}')
    agents = []
    for a in ids:
        pre = f'agent_{a}.'
        axes = P.get(pre + 'fault_axes', [])
        if not isinstance(axes, (list, tuple)):
            raise ConfigError(f'{s}: parameter `{pre}fault_axes` must be a list of axis indices 0..5')
        axes = tuple(_int(pre + 'fault_axes', x, s, lo=0, hi=5) for x in axes)
        base = _agent_float(a, 'fault_base', P, 1.0, s, open_lo=True)
        amp = _agent_float(a, 'fault_amp', P, 0.0, s)
        if base + amp > 1.0 + 1e-12:
            raise ConfigError(f'{s}: agent_{a} fault efficiency base + amp = {plain(base + amp)} exceeds 1')
        agents.append(AgentSpec(
            id=a,
            offset=make_pose(p=_vec(pre + 'offset_position', g(pre + 'offset_position'), 3, s),
                             rotvec=_vec(pre + 'offset_rotvec', P.get(pre + 'offset_rotvec', [0, 0, 0]), 3, s)),
            g0=make_pose(p=_vec(pre + 'initial_position', g(pre + 'initial_position'), 3, s),
                         rotvec=_vec(pre + 'initial_rotvec', P.get(pre + 'initial_rotvec', [0, 0, 0]), 3, s)),
            xi0=_vec(pre + 'initial_twist', P.get(pre + 'initial_twist', [0] * 6), 6, s),
            fault_axes=axes,
            fault_start=_agent_float(a, 'fault_start', P, 0.0, s),
            fault_base=base, fault_amp=amp,
            fault_period=_agent_float(a, 'fault_period', P, 30.0, s)))
    A = np.diag(_vec('gains.A_diag', g('gains.A_diag'), 6, s, positive=True))
    inertia_base = _vec('plant.inertia_base', g('plant.inertia_base'), 4, s, positive=True)
    inertia_osc = f('plant.inertia_osc')
    if inertia_osc >= inertia_base.min():
        # I(t) = I + inertia_osc sin(2 pi t / T) I6 with I >= inertia_base (the draws are >= 0):
        # positive for every draw and seed only if inertia_osc is below the smallest base entry
        raise ConfigError(f'{_where("plant.inertia_osc", s)} = {plain(inertia_osc)} must be below the smallest '
                          f'`plant.inertia_base` entry {plain(inertia_base.min())}: the inertia '
                          f'I + inertia_osc sin(2 pi t / inertia_period) would turn non-positive')
    dt_ns = _dt_ns(g('dt'), s)
    duration = f('duration')
    _check_steps(duration, dt_ns, s)
    sc = Scenario(
        seed=i('seed'), dt_ns=dt_ns, duration=duration, substeps=i('plant_substeps', 1),
        gravity=_vec('gravity', g('gravity'), 3, s),
        settle_time=f('settle_time', 3.0), diverge_pos_err=f('diverge_pos_err', 1000.0),
        kp=f('gains.kp'),
        Gamma=np.diag(_vec('gains.Gamma_diag', g('gains.Gamma_diag'), 3, s, positive=True)),
        K=np.diag(_vec('gains.K_diag', g('gains.K_diag'), 3, s, positive=True)),
        A=A, nn=nn, leader=leader,
        inertia_base=inertia_base, inertia_random=f('plant.inertia_random'), inertia_osc=inertia_osc,
        inertia_period=f('plant.inertia_period'),
        com_shift=_vec('plant.com_shift', g('plant.com_shift'), 3, s),
        drag=f('plant.drag'),
        dist_amp=_vec('plant.disturbance_amplitude', g('plant.disturbance_amplitude'), 6, s),
        dist_period=f('plant.disturbance_period'),
        agents=tuple(agents), realism=_realism(P, s), params=dict(P), source=s)
    # `agents: N` (`run --agents N` passes it to every node): the team of Scenario.generated
    sc = sc.generated(P['agents'], s) if P.get('agents') else sc
    faults = _faults(P, sc.agent_ids, s)
    return replace(sc, faults=faults) if faults else sc
