"""Many scenarios in one closed loop: the runs of a batch advance together, one compiled call per step.

``simulate_batch(scenarios, controller)`` returns, run for run, what ``simulate(scenario, controller)``
returns (the same metrics bit for bit, test_batch checks it; ``wall_s`` is the batch's wall time shared
out over its runs), but stacks the agents of every run into one team: per step the leader, the wire
round trip, the formation references, the controller, the metrics and the plant each take one call for
the whole batch instead of one per run (at 3 agents a run the per-step Python overhead of
:func:`geonn_ros.sim.simulate` is most of its time). Each agent keeps its own parameters (inertia, com,
drag, disturbance, faults, V_hat(0), seed) and its own noise streams; the runs of one realism spec (noise,
delays, limits) share one :class:`geonn_ros.realism.PlantRealism` over their rows (streams per agent and
seed). The laws are the ones ``simulate`` runs: this module builds the controller with
:func:`geonn_ros.sim.make_controller` and calls its ``step``.

What a compiled call takes as one value for all its agents must be the same in every run of a batch:
control period, plant substeps, duration, nominal gains and error function, the NN parameters and the
controller's rates (e.g. ``nn.variant: adaptive``'s actuator limits), the leader, settle time, and the
plant's shared periods and gravity. :func:`plan` splits the runs into batches on exactly that: every
Scenario field that is not per agent or per run (``RUN_FIELDS``) is part of the key, so a field added
later splits batches rather than mixing them. Runs that cannot be batched at all (numpy backend, an
NN controller without compiled state, scheduled fault events) run alone through ``simulate``; ``plan``
says why.

A run whose agent diverges stops counting at that step, as ``simulate`` stops (its metrics, ``steps``
and guard firings are taken then); its rows keep being integrated, reset to their initial state with
zero input every step, until the whole batch is done or dead.
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from . import sim
from .adaptive import AdaptiveNNController
from .backend import compiled
from .groups.so3 import wire_roundtrip_pose
from .metrics import Formation, MetricsAccumulator
from .model import RigidBodyModel, step_rkmk4
from .realism import PlantRealism
from .scenario import Scenario

#: Scenario fields that may differ between the runs of one batch: carried per agent (plant parameters,
#: agents' slots, initial states and faults, seed: inertia draws, V_hat(0), noise streams) or per run
#: (realism: each run's PlantRealism). Every other field is shared by a batch.
RUN_FIELDS = ('seed', 'inertia_base', 'inertia_random', 'inertia_osc', 'com_shift', 'drag', 'dist_amp', 'agents',
              'realism', 'params', 'source')
#: RigidBodyModel fields with one row per body (stacked) and the ones the plant kernel takes once (shared)
MODEL_PER_BODY = ('inertia_diag', 'inertia_osc', 'com', 'drag', 'dist_amp', 'fault_mask', 'fault_start', 'fault_base',
                  'fault_amp')
MODEL_SHARED = ('inertia_period', 'gravity', 'dist_period', 'fault_period')


class NotBatchable(Exception):
    """Why a run (or a batch) runs alone through simulate()."""


def freeze(x):
    """A hashable, exact image of a scenario value (arrays by dtype, shape and bytes; dataclasses and
    records field by field), for the batch key."""
    if isinstance(x, np.ndarray):
        return ('nd', x.dtype.str, x.shape, x.tobytes())
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return (type(x).__name__,) + tuple((f.name, freeze(getattr(x, f.name))) for f in dataclasses.fields(x))
    if isinstance(x, tuple) and hasattr(x, '_fields'):                      # a NamedTuple record
        return (type(x).__name__,) + tuple(freeze(v) for v in x)
    if isinstance(x, (list, tuple)):
        return tuple(freeze(v) for v in x)
    if isinstance(x, dict):
        return tuple(sorted((k, freeze(v)) for k, v in x.items()))
    if isinstance(x, (float, np.floating)) and math.isnan(x):
        return 'nan'
    return x


def scenario_key(sc: Scenario):
    """Every Scenario field a batch shares (all but RUN_FIELDS)."""
    return tuple((f.name, freeze(getattr(sc, f.name))) for f in dataclasses.fields(sc) if f.name not in RUN_FIELDS)


def controller_key(ctrl):
    """What a compiled controller call takes once for all agents: its class, backend, law and rates records."""
    return (type(ctrl).__name__, getattr(ctrl, 'backend', None), freeze(getattr(ctrl, '_law', None)),
            freeze(getattr(ctrl, '_rates', None)), freeze(getattr(ctrl, 'dt', None)))


def model_key(model: RigidBodyModel):
    names = {f.name for f in dataclasses.fields(model)}
    if names != set(MODEL_PER_BODY) | set(MODEL_SHARED):
        raise NotBatchable(f'the plant model has fields this batch does not know: '
                           f'{sorted(names - set(MODEL_PER_BODY) - set(MODEL_SHARED))}')
    return tuple((n, freeze(np.asarray(getattr(model, n)))) for n in MODEL_SHARED)


def stack_models(models) -> RigidBodyModel:
    """One RigidBodyModel with the bodies of ``models`` in order (their shared fields are equal: model_key)."""
    m0 = models[0]
    return RigidBodyModel(**{n: np.concatenate([getattr(m, n) for m in models]) for n in MODEL_PER_BODY},
                          **{n: getattr(m0, n) for n in MODEL_SHARED})


class _Run:
    """One scenario as simulate() would set it up: its plant, formation slots and (unbatched) controller."""

    def __init__(self, index: int, sc: Scenario, controller: str):
        self.index, self.sc = index, sc
        self.plant = sim.Plant(sc)
        self.ids = self.plant.ids
        self.ctrl = sim.make_controller(controller, sc, self.ids)
        self.offsets = np.stack([sc.agent(i).offset for i in self.ids])
        self.result = None

    def key(self, controller: str):
        if not compiled():
            raise NotBatchable('batching needs the compiled kernels (numpy backend)')
        if self.sc.faults:
            raise NotBatchable('scheduled fault events (faults:) run alone')
        if controller == 'nn' and (getattr(self.ctrl, 'backend', None) != 'numba' or not hasattr(self.ctrl, '_state')):
            raise NotBatchable('this NN controller has no compiled state to stack')
        return scenario_key(self.sc), controller_key(self.ctrl), model_key(self.plant.model)


def plan(scenarios, controller: str = 'nn'):
    """([batches: lists of indices into ``scenarios``], {index: why it runs alone}), batches in input order."""
    batches, alone, runs = {}, {}, []
    for i, sc in enumerate(scenarios):
        run = _Run(i, sc, controller)
        runs.append(run)
        try:
            batches.setdefault(run.key(controller), []).append(i)
        except NotBatchable as exc:
            alone[i] = str(exc)
    return list(batches.values()), alone, runs


def simulate_batch(scenarios, controller: str = 'nn', progress=None, log=None) -> list:
    """simulate(sc, controller) for every scenario (a list of SimResult, in order), batched (see the module text).

    ``progress(fraction)`` is called now and then over the whole list; ``log(line)`` gets one line per
    run or batch that runs alone through simulate() and why.
    """
    scenarios = list(scenarios)
    batches, alone, runs = plan(scenarios, controller)
    work = {i: len(r.ids) * sim.step_count(r.sc.duration, r.sc.dt_ns) * r.sc.substeps for i, r in enumerate(runs)}
    total = max(sum(work.values()), 1)
    done = 0.0

    def part(w):
        return None if progress is None else (lambda f: progress(min(1.0, (done + f * w) / total)))
    for i, why in alone.items():
        if log is not None:
            log(f'{runs[i].sc.source}: runs alone ({why})')
        runs[i].result = sim.simulate(scenarios[i], controller, progress=part(work[i]))
        done += work[i]
    for idx in batches:
        w = sum(work[i] for i in idx)
        group = [runs[i] for i in idx]
        try:
            _run_batch(group, controller, part(w))
        except NotBatchable as exc:
            if log is not None:
                log(f'a batch of {len(idx)} runs ({group[0].sc.source} ...) runs alone ({exc})')
            for r in group:
                r.result = sim.simulate(scenarios[r.index], controller)
        done += w
    if progress is not None:
        progress(1.0)
    return [r.result for r in runs]


def _stacked_controller(runs, controller: str):
    """One controller for the agents of every run, by make_controller, checked against the runs' own."""
    sc0 = runs[0].sc
    ids = [i for r in runs for i in r.ids]
    V0 = np.concatenate([r.ctrl.V0 for r in runs]) if controller == 'nn' else None
    model = stack_models([r.ctrl.model for r in runs]) if controller == 'oracle' else None
    ctrl = sim.make_controller(controller, sc0, ids, V0=V0, model=model)
    state = getattr(ctrl, '_state', None)
    if state is not None:                          # the compiled state: the runs' own, stacked, or no batch
        for j, field in enumerate(state):
            own = np.concatenate([np.asarray(r.ctrl._state[j]) for r in runs])
            if np.shape(field) != own.shape or not np.array_equal(field, own, equal_nan=True):
                raise NotBatchable(f'the stacked controller state {type(state).__name__}.{state._fields[j]} '
                                   "is not the runs' own")
    return ctrl


def _run_metrics(acc: MetricsAccumulator, rows: slice, ids) -> list:
    """The per-agent `--json` figures of the rows ``rows`` of a stacked accumulator, as of now."""
    n = len(acc.ids)
    one = MetricsAccumulator(ids, acc.settle_time, acc.diverge_pos_err)
    for name, value in vars(acc).items():
        if isinstance(value, np.ndarray) and value.shape[:1] == (n,):
            setattr(one, name, value[rows].copy())
        elif name != 'ids':
            setattr(one, name, value)
    return one.agents()


def _by_spec(runs, which):
    """The runs ``which`` grouped by equal RealismSpec (lists of indices, in order)."""
    out = {}
    for j in which:
        out.setdefault(freeze(runs[j].sc.realism), []).append(j)
    return list(out.values())


def _run_batch(runs, controller: str, progress=None):
    """The loop of simulate() over the stacked agents of ``runs`` (same key); sets each run's result."""
    sc0 = runs[0].sc
    sizes = [len(r.ids) for r in runs]
    edges = np.cumsum([0] + sizes)
    rows = [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]
    row_run = np.repeat(np.arange(len(runs)), sizes)
    plants = [r.plant for r in runs]
    leader = sim.Leader(sc0)
    model = stack_models([p.model for p in plants])
    ctrl = _stacked_controller(runs, controller)
    g = np.concatenate([p.g for p in plants])
    xi = np.concatenate([p.xi for p in plants])
    g_init, xi_init = g.copy(), xi.copy()
    formation = Formation(np.concatenate([r.offsets for r in runs]))
    all_ids = [i for r in runs for i in r.ids]
    metrics = MetricsAccumulator(all_ids, sc0.settle_time, sc0.diverge_pos_err)
    real = [j for j, p in enumerate(plants) if p.realism.active]
    realism = []                                   # (rows, PlantRealism): one per distinct spec, its runs' rows
    for spec_runs in _by_spec(runs, real):
        idx = np.concatenate([np.arange(rows[j].start, rows[j].stop) for j in spec_runs])
        realism.append((idx, PlantRealism(runs[spec_runs[0]].sc.realism, 0, [all_ids[i] for i in idx],
                                          seeds=[runs[row_run[i]].sc.seed for i in idx])))
    measured = MetricsAccumulator(all_ids, sc0.settle_time, sc0.diverge_pos_err) if real else None
    n_steps = sim.step_count(sc0.duration, sc0.dt_ns)
    dt, dt_ns, substeps = sc0.dt, sc0.dt_ns, sc0.substeps
    adaptive = isinstance(ctrl, AdaptiveNNController)
    report_every = max(1, n_steps // 100)
    finished = [None] * len(runs)                  # (agents, steps) once a run has stopped
    dead = np.zeros(len(g), bool)                  # rows of the runs that have stopped

    def finish(j, k):
        agents = _run_metrics(metrics, rows[j], runs[j].ids)
        if plants[j].realism.active:
            sim.with_measured(agents, _run_metrics(measured, rows[j], runs[j].ids))
        if adaptive:                               # the guard's firings (eq. r2-g), as simulate() reports them
            fires = (ctrl.monitor() or {}).get('guard_fires')
            for i, a in enumerate(agents):
                a['guard_fires'] = None if fires is None else int(fires[rows[j]][i])
        finished[j] = (agents, k + 1)

    t0 = time.perf_counter()
    k = 0
    for k in range(n_steps):
        t = sim.step_time(k, dt_ns)
        dxi0 = leader.control(t)
        g0_seen = wire_roundtrip_pose(leader.g)
        g_meas, xi_meas = g, xi
        if realism:
            g_meas, xi_meas = g.copy(), xi.copy()
            for idx, r in realism:
                g_meas[idx], xi_meas[idx] = r.measure(k, g[idx], xi[idx])
        g_seen = wire_roundtrip_pose(g_meas)
        g_d, xi_d, dxi_d = formation.desired(g0_seen, leader.xi, dxi0)
        u = ctrl.step(t, g_seen, xi_meas, g_d, xi_d, dxi_d)
        g_true = wire_roundtrip_pose(g) if real else g_seen
        errors = ctrl.errors                       # the controller's, on what it saw (as in simulate)
        metrics.update(t, g_true, xi, g_d, xi_d, u, errors=None if real else errors)
        if real:
            measured.update(t, g_seen, xi_meas, g_d, xi_d, u, errors=errors)
        new = metrics.diverged & ~dead
        if new.any():                              # simulate() stops a run at the step one of its agents diverged
            for j in np.unique(row_run[new]):
                finish(j, k)
                dead[rows[j]] = True
            if dead.all():
                break
        leader.advance(t, dt)
        u_applied = u
        if realism:
            u_applied = u.copy()
            for idx, r in realism:
                u_applied[idx] = r.apply(u[idx])
        if dead.any():
            u_applied = np.where(dead[:, None], 0.0, u_applied)
        g, xi = step_rkmk4(model, t, dt, g, xi, u_applied, substeps)
        if dead.any():                             # a stopped run's rows: held at their initial state
            g[dead], xi[dead] = g_init[dead], xi_init[dead]
        if progress is not None and k % report_every == 0:
            progress(k / n_steps)
    for j in range(len(runs)):
        if finished[j] is None:
            finish(j, k)
    wall = (time.perf_counter() - t0) / len(runs)
    for r, (agents, steps) in zip(runs, finished):
        r.result = sim.SimResult(controller, r.sc.duration, r.sc.dt, r.sc.seed, wall, steps, agents, {}, [])


__all__ = ['simulate_batch', 'plan', 'NotBatchable', 'RUN_FIELDS', 'scenario_key', 'stack_models']
