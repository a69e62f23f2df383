"""In-process closed loop of the formation study: leader, agents' controllers, true plant.

Each step k (t = k dt): the leader computes its known-model control from its own state; the
agents' controllers see their own pose and the leader's as they arrive over ROS (the
PoseStamped quaternion round trip, :func:`wire_roundtrip_pose`); then leader and plant are
integrated over [t, t + dt] with u held.

Plant realism (``scenario.realism``, docs/DESIGN.md section 5.8; off by default): the controllers
see the *measured* state (noise, output delay) and the plant integrates the *applied* wrench
(input delay, saturation), both from :class:`geonn_ros.realism.PlantRealism`, the class the plant
node uses. The headline metrics stay on the true state; with realism on the JSON adds, per
agent, ``measured``: the same figures on the states the controller saw (what the agent nodes
compute).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .adaptive import AdaptiveNNController
from .controller import NNController, OracleController, PDController, model_based_control, tracking_errors
from .faults import FaultSchedule
from .groups import SE3
from .groups.so3 import wire_roundtrip_pose
from .metrics import Formation, MetricsAccumulator
from .model import step_rkmk4
from .realism import PlantRealism
from .retune import GainSchedule
from .robust import RobustNNController
from .scenario import Scenario
from .summary import METRIC_KEYS
from .units import NS_PER_S

CONTROLLERS = ('nn', 'pd', 'oracle')


def make_controller(name: str, scenario: Scenario, ids=None, dt=None, V0=None, model=None):
    """One controller object for the given agents (batched in the order of ``ids``).

    ``V0`` (nn: V_hat(0), one (m, M) block per agent) and ``model`` (oracle: the true dynamics) replace
    what the scenario draws for ``ids``: geonn_ros.batch stacks the agents of several scenarios."""
    ids = scenario.agent_ids if ids is None else list(ids)
    err_fn = scenario.error_function()
    if name == 'nn':
        V0 = np.stack([scenario.initial_V(i) for i in ids]) if V0 is None else V0
        if scenario.nn.variant == 'robust':
            return RobustNNController(SE3, err_fn, scenario.gains, scenario.nn.robust,
                                      scenario.dt if dt is None else dt, V0)
        if scenario.nn.variant == 'adaptive':
            # the actuator limits: nn.adaptive.u_limit if set, else the plant's (plant.u_limit, 0: none)
            lim = scenario.nn.adaptive.u_limit if scenario.nn.adaptive.u_limit > 0 else scenario.realism.u_limit
            return AdaptiveNNController(SE3, err_fn, scenario.gains, scenario.nn.adaptive,
                                        scenario.dt if dt is None else dt, V0, u_limit=lim)
        return NNController(SE3, err_fn, scenario.gains, scenario.nn, scenario.dt if dt is None else dt, V0)
    if name == 'pd':
        return PDController(SE3, err_fn, scenario.gains, len(ids))
    if name == 'oracle':
        return OracleController(SE3, err_fn, scenario.gains, scenario.agent_model(ids) if model is None else model)
    raise ValueError(f'unknown controller {name!r} (choose from {", ".join(CONTROLLERS)})')


class Leader:
    """The virtual leader: known model, controlled by eq. ustar1 to track its reference."""

    def __init__(self, scenario: Scenario):
        self.spec = scenario.leader
        self.model = scenario.leader_model()
        self.err_fn = scenario.error_function()
        self.gains = scenario.gains
        self.substeps = scenario.substeps
        self.g = self.spec.g0[None].copy()
        self.xi = self.spec.xi0[None].copy()
        self.u = np.zeros((1, 6))

    def control(self, t):
        """Compute u0(t) from the leader's own state; returns its acceleration dxi0(t)."""
        g_ref, xi_ref, dxi_ref = self.spec.reference(t)
        self.u, accel = model_based_control(self.model, SE3, self.err_fn, self.gains, t, self.g, self.xi,
                                            g_ref[None], xi_ref[None], dxi_ref[None], with_accel=True)
        return accel

    def advance(self, t, dt):
        self.g, self.xi = step_rkmk4(self.model, t, dt, self.g, self.xi, self.u, self.substeps)


class Plant:
    """The agents' true dynamics (faults, disturbances) for the given ids, with the scenario's
    realism: :meth:`measure` is what the sensors give, :meth:`advance` applies the commanded wrench
    as the actuators do (delay, saturation; the fault efficiency is in the dynamics)."""

    def __init__(self, scenario: Scenario, ids=None, faults=None):
        self.ids = scenario.agent_ids if ids is None else list(ids)
        self.model = scenario.agent_model(self.ids)
        self.substeps = scenario.substeps
        self.g = np.stack([scenario.agent(i).g0 for i in self.ids])
        self.xi = np.stack([scenario.agent(i).xi0 for i in self.ids])
        self.realism = PlantRealism(scenario.realism, scenario.seed, self.ids)
        self.u_applied = None                       # the wrenches of the last advance
        # fault and disturbance events (docs/DESIGN.md section 5.9): the scenario's `faults:`, or ``faults``
        # (a replay); gains events are the controllers' (GainSchedule)
        self.faults = FaultSchedule(scenario.faults if faults is None else faults, self.ids)
        self._dist_base = self.model.dist_amp.copy()  # the scenario's disturbance amplitudes (eq. dist-scale)

    def boundary(self, t):
        """At the step boundary t: the events that take effect now (each once), and the disturbance
        amplitude s(t) * d_amp held over the step (eq. dist-scale; the scenario's own without an event)."""
        due = self.faults.due(t)
        if self.faults.has('disturbance'):
            s = self.faults.multiplier(t, 'disturbance')
            self.model.dist_amp = self._dist_base if s is None else self._dist_base * s
        return due

    def efficiency(self, t):
        """diag E(t) M(t), (B, 6): the model's efficiency times the fault events' multiplier (eq. fault-mult)."""
        E = self.model.efficiency(t)
        m = self.faults.multiplier(t)
        return E if m is None else E * m

    def measure(self, k: int):
        """(g, xi) as measured at step k (the true state itself on the ideal plant); once per step, in order."""
        return self.realism.measure(k, self.g, self.xi)

    def advance(self, t, dt, u):
        """Integrate over [t, t + dt] with the wrenches the actuators apply for commanded ``u``; the
        fault events' multiplier M(t) is taken at t and held over the step (eq. fault-mult)."""
        self.u_applied = u = self.realism.apply(u)
        self.g, self.xi = step_rkmk4(self.model, t, dt, self.g, self.xi, self.delivered(t, u), self.substeps)

    def delivered(self, t, u):
        """m(t) * u: what the faulted actuators deliver of the applied wrench ``u`` (``u`` itself when no
        fault event is in its window: nothing is multiplied)."""
        m = self.faults.multiplier(t) if self.faults else None
        return u if m is None else u * m


class PerAgent:
    """One controller object per agent behind the batched interface (``step`` on the team's arrays):
    what a gains event needs, as the agent nodes run (a gain of one agent changes, not the team's)."""

    def __init__(self, ctrls):
        self.ctrls = ctrls
        self.name = ctrls[0].name

    def step(self, t, g, xi, g_d, xi_d, dxi_d):
        return np.concatenate([c.step(t, g[j:j + 1], xi[j:j + 1], g_d[j:j + 1], xi_d[j:j + 1], dxi_d[j:j + 1])
                               for j, c in enumerate(self.ctrls)])

    @property
    def xi_star(self):
        return np.concatenate([c.xi_star for c in self.ctrls])

    @property
    def errors(self):
        rows = [c.errors for c in self.ctrls]
        return None if any(r is None for r in rows) else np.concatenate(rows)

    def monitor(self):
        mons = [c.monitor() or {} for c in self.ctrls]
        return {k: np.concatenate([np.atleast_1d(m[k]) for m in mons]) for k in mons[0]} if mons[0] else {}


@dataclass
class SimResult:
    controller: str
    duration: float
    dt: float
    seed: int
    wall_s: float
    steps: int
    agents: list
    history: dict = field(default_factory=dict)
    events: list = field(default_factory=list)      # events that took effect (faults.Event.to_dict)

    def summary(self) -> dict:
        """The `--json` object (docs/DESIGN.md section 8); ``events`` only when a fault event took effect."""
        out = {'controller': self.controller, 'duration': self.duration, 'dt': self.dt, 'seed': self.seed,
               'wall_s': round(self.wall_s, 4),
               'realtime_factor': round(self.duration / self.wall_s, 3) if self.wall_s > 0 else None,
               'agents': self.agents}
        if self.events:
            out['events'] = self.events
        return out


def step_count(duration: float, dt_ns: int) -> int:
    return int(round(duration * NS_PER_S / dt_ns))


def step_time(k: int, dt_ns: int) -> float:
    """t_k [s] from integer nanoseconds, the same number a /clock stamp carries."""
    return (k * dt_ns) / NS_PER_S


def simulate(scenario: Scenario, controller: str = 'nn', progress=None, history_every: int = 0,
             faults=None) -> SimResult:
    """Run the closed loop for scenario.duration; ``progress(fraction)`` is called now and then.

    ``history_every`` > 0 keeps every n-th sample of errors, inputs and the nominal error (with
    realism on, ``g`` and ``xi_tilde`` are the true state's; ``g_meas``, ``xi_meas``: what the
    controllers saw; ``u``: commanded, ``u_applied``: applied by the actuators, before the fault
    events' multiplier). ``faults``: fault events to apply instead of the scenario's ``faults:`` (a
    recording's, ``sim --events-from``); the summary lists those that took effect (``events``).
    """
    ids = scenario.agent_ids
    leader, plant = Leader(scenario), Plant(scenario, ids, faults)
    retune = GainSchedule(scenario.faults if faults is None else faults, ids)   # gains events (section 5.9)
    if retune:                                        # one controller per agent, as the agent nodes
        ctrl = PerAgent([make_controller(controller, scenario, [i]) for i in ids])
        retune.check(ctrl.ctrls)                      # FaultError: a gain this controller does not have
        law = type(ctrl.ctrls[0])
    else:
        ctrl = make_controller(controller, scenario, ids)
        law = type(ctrl)
    formation = Formation(np.stack([scenario.agent(i).offset for i in ids]))
    metrics = MetricsAccumulator(ids, scenario.settle_time, scenario.diverge_pos_err)
    real = plant.realism.active
    measured = MetricsAccumulator(ids, scenario.settle_time, scenario.diverge_pos_err) if real else None
    n_steps = step_count(scenario.duration, scenario.dt_ns)
    dt = scenario.dt
    keys = ('t', 'g', 'g_d', 'xi_tilde', 'u', 'xi_star', 'g0') + (('g_meas', 'xi_meas', 'u_applied') if real else ())
    hist = {k: [] for k in keys} if history_every else {}
    report_every = max(1, n_steps // 100)
    t0 = time.perf_counter()
    k = 0
    for k in range(n_steps):
        t = step_time(k, scenario.dt_ns)
        dxi0 = leader.control(t)
        g0_seen = wire_roundtrip_pose(leader.g)
        g_meas, xi_meas = plant.measure(k)
        g_seen = wire_roundtrip_pose(g_meas)
        g_d, xi_d, dxi_d = formation.desired(g0_seen, leader.xi, dxi0)
        if retune:
            retune.at(t, ctrl.ctrls)                # from the first step with t_k >= t_e (eq. gains-event)
        u = ctrl.step(t, g_seen, xi_meas, g_d, xi_d, dxi_d)
        # the metrics on the true state through the same wire (ideal plant: the state the controller
        # saw, so its tracking errors are read from the controller, not computed again)
        g_true = wire_roundtrip_pose(plant.g) if real else g_seen
        errors = ctrl.errors
        ok = metrics.update(t, g_true, plant.xi, g_d, xi_d, u, errors=None if real else errors)
        if real:
            measured.update(t, g_seen, xi_meas, g_d, xi_d, u, errors=errors)
        if history_every and k % history_every == 0:
            hist['t'].append(t)
            hist['g'].append(g_true.copy())
            hist['g_d'].append(g_d.copy())
            hist['g0'].append(g0_seen[0].copy())
            hist['xi_tilde'].append(tracking_errors(SE3, g_true, plant.xi, g_d, xi_d)[1])
            hist['u'].append(u.copy())
            if issubclass(law, (NNController, RobustNNController, AdaptiveNNController)):
                hist['xi_star'].append(ctrl.xi_star.copy())
            if real:
                hist['g_meas'].append(g_seen.copy())
                hist['xi_meas'].append(np.array(xi_meas))
        if not ok:
            break
        if plant.faults:
            plant.boundary(t)                       # the events that take effect at this step (as the plant node)
        leader.advance(t, dt)
        plant.advance(t, dt, u)
        if history_every and real and k % history_every == 0:
            hist['u_applied'].append(plant.u_applied.copy())
        if progress is not None and k % report_every == 0:
            progress(k / n_steps)
    wall = time.perf_counter() - t0
    if progress is not None:
        progress(1.0)
    history = {key: np.array(v) for key, v in hist.items() if v}
    agents = metrics.agents()
    if real:
        with_measured(agents, measured.agents())
    if issubclass(law, AdaptiveNNController):        # the guard's firings (eq. r2-g), as in the agent's summary
        fires = (ctrl.monitor() or {}).get('guard_fires')
        for i, a in enumerate(agents):
            a['guard_fires'] = None if fires is None else int(fires[i])
    applied = plant.faults.applied() + (retune.schedule.applied() if retune else [])
    events = [e.to_dict() for e in sorted(applied, key=lambda e: e.t)]
    return SimResult(controller, scenario.duration, dt, scenario.seed, wall, k + 1, agents, history, events)


def with_measured(agents: list, measured: list) -> list:
    """Add to each agent's (true-state) metrics ``measured``: its figures on the measured states."""
    by_id = {m['id']: m for m in measured}
    for a in agents:
        m = by_id.get(a['id'])
        a['measured'] = {k: m.get(k) for k in METRIC_KEYS} if m is not None else None
    return agents


__all__ = ['simulate', 'SimResult', 'make_controller', 'Leader', 'Plant', 'CONTROLLERS', 'PDController',
           'OracleController', 'NNController', 'step_time', 'step_count']
