"""Real time's CPU budget, measured before t = 0: can this machine, now, hold the rates a
``--realtime`` run asks for? (docs/REALTIME.md, "The budget before t = 0")

In real time nothing waits, so a graph that needs more CPU than it gets does not run slower: its
timers slip, states age, wrenches time out and the closed loop can diverge, and the run then blames
the control law for what is CPU starvation. So ``geonn-ros run --realtime`` measures, in its own
process, before any node starts (about a second of wall time):

- the cost of one agent control step (:class:`geonn_ros.lockstep.AgentCore`, the agent node's path,
  warm: median and p90 over a few hundred steps) for the scenario's controller and variant, and
  the leader's tick (its RKMK4 to the next tick and eq. ustar1);
- the cost of one plant integration tick (:func:`geonn_ros.realtime.integrate_elapsed` over one 1 ms substep
  for the N bodies, the wrench hold, the realism stage, the finiteness check);
- the cost of one message delivery (publish + take in one process, a PoseStamped serialized raw
  with :mod:`msg_adapters.cdr` as the nodes do) and of one timer callback, on the nodes' executor;
  the caller passes them in (:func:`geonn_ros.ros.delivery.measure`: rclpy stays out of this layer);
- the CPU the rest of the machine uses right now (``/proc/stat`` over the measurement, this
  process's own CPU taken out) and the usable cores (``os.sched_getaffinity``, a cgroup quota).

:func:`graph_load` turns them into CPU-seconds per wall second per node (eq. B1):

    load(node) = sum over its periodic work  rate x cost
               + sum over the messages it publishes  rate x (1 + 0.5 (readers - 1)) x c_pub
               + sum over the messages it takes  rate x c_take
               + timer callbacks per second x c_timer

with the rates of the graph ``run`` starts (agents and leader at 1/dt, the plant's 1 kHz
integration and its publishes at 1/dt, the agents' fallback timer at 4/dt, the viz node at
``VIZ_RATE_HZ``, the recorder if recording) and, per topic of :func:`geonn_ros.graph_spec.graph_topics`,
its rate and readers (:func:`deliveries`). A writer pays a publish for its first reader and half
of one for each further reader (``EXTRA_READER``, fitted on the leader's measured CPU); a recorded
message costs the recorder one take (its write is of the order of the take: docs/REALTIME.md, the
recorder at 16 % of a core for ~2,700 messages per second).

:func:`judge` decides (eq. B2). The graph's share of the machine is

    available = max(C - B, C P / (P + B))

with C usable cores, B cores busy with other work and P the graph's processes: what is idle, or,
when the others keep the cores busy, the fair share the kernel's scheduler gives P processes
against B busy ones (one scheduling group per process: every node runs in a session of its own).
With ``--rt-priority`` (SCHED_FIFO) the nodes run before any normal work, so available = C x the
kernel's real-time share (``sched_rt_runtime_us / sched_rt_period_us``, 95 % by default), whatever
the others use; only a longer period or fewer agents help beyond that.
Thresholds (utilisation rho = need / available; the worst node's load w, in cores):

- ``cannot hold`` (refused, exit 2): rho > 1, the graph needs more CPU than it can get, so its
  backlog grows without bound whatever the priorities; or w > 0.7, a node that needs more than
  70 % of one core runs its callbacks back to back on every burst (a plant tick, a state arriving
  and the fallback timer at once) and cannot keep a 1 ms or 5 ms grid;
- ``tight`` (one warning that suggests ``--rt-priority``, then runs): rho > 0.7 or w > 0.5. A
  single server's queueing delay grows as rho / (1 - rho) service times (1 at rho = 0.5, 2.3 at
  0.7, 9 at 0.9), so past 0.7 the tail of the state -> wrench latency reaches the control period.
  docs/REALTIME.md ("The budget before t = 0") has the runs behind these numbers: with the default
  scheduler one of ten runs of the default graph ended clean (rho 0.54), the others, at rho
  0.56-0.97, degraded or diverged; one under ``--rt-priority 10`` held at rho 0.79. A refusal from
  0.9 would turn the default graph away on measurement noise alone on an idle machine;
- ``ok`` otherwise.

Pure: no ROS import. Lockstep runs never call it.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from . import topics
from .viz import VIZ_RATE_HZ

FITS, TIGHT, CANNOT = 'ok', 'tight', 'cannot hold'

#: eq. B2's thresholds (module docstring): utilisation of the graph's share, and one node's load [cores]
RHO_TIGHT, RHO_REFUSE = 0.7, 1.0
NODE_TIGHT, NODE_REFUSE = 0.5, 0.7

#: the nodes' defaults the model counts (geonn_ros/nodes/*.py; test_budget checks they agree)
PLANT_TICK_S = 0.001          # the plant's integration_period (and max_substep)
MONITOR_EVERY = 10            # an agent's monitor and /diagnostics every n control steps
TRUTH_EVERY = 10              # the plant's ground truth every n published samples
FALLBACK_PER_PERIOD = 4       # the agent's fallback timer runs at control_period / 4
WATCHDOG_HZ = 2.0             # the agent's and the plant's 0.5 s steady timers
#: what one more reader of a message costs its writer, in publishes (eq. B1's fan-out): fitted on the
#: leader's measured CPU (3 topics, 4-5 readers each: 0.20-0.21 CPU-s per s, docs/REALTIME.md)
EXTRA_READER = 0.5
#: [s] at least this long for /proc/stat, so its 10 ms ticks resolve the others' CPU
MIN_STAT_WINDOW_S = 0.3
#: steps measured per path, and the wall time they may take at most
STEPS = 300
KERNEL_TIME_CAP_S = 0.6


# ---------------------------------------------------------------------------------- the figures

@dataclass
class Costs:
    """Measured CPU costs [ms]. ``agent_step_ms`` / ``_p90_ms``: one control step (median, p90);
    ``agent_mean_ms``: the mean over the steps with the monitor every MONITOR_EVERY-th (what the
    load uses); ``leader_tick_ms``, ``plant_tick_ms``: mean per tick; ``publish_ms`` / ``take_ms``:
    one delivery (publisher side: encode + publish; reader side: take + decode), ``timer_ms``: one
    timer callback; ``viz_frame_ms``: one frame of markers built and published."""

    agent_step_ms: float
    agent_step_p90_ms: float
    agent_mean_ms: float
    leader_tick_ms: float
    plant_tick_ms: float
    publish_ms: float
    take_ms: float
    timer_ms: float
    viz_frame_ms: float = 0.0

    @property
    def delivery_ms(self) -> float:
        return self.publish_ms + self.take_ms


@dataclass
class Machine:
    """``cores``: usable cores; ``others_busy``: cores busy with other work during the measurement;
    ``loadavg``: the 1-minute load average (shown, not used)."""

    cores: float
    others_busy: float
    loadavg: float | None = None
    rt_share: float = 0.95               # of each core, what SCHED_FIFO may use (sched_rt_runtime_us)


@dataclass
class Budget:
    """The verdict and its figures (``--json``: ``budget``, :meth:`as_dict`)."""

    verdict: str
    rate_hz: float
    n_agents: int
    need: float                          # [CPU-s per s] the whole graph
    available: float                     # [cores] its share of the machine (eq. B2)
    free: float                          # [cores] idle now: cores - others_busy
    rho: float
    worst_node: str
    worst_load: float
    nodes: dict = field(default_factory=dict)      # node kind -> [CPU-s per s] one node of that kind
    deliveries_per_s: float = 0.0
    costs: Costs | None = None
    machine: Machine | None = None
    wall_s: float | None = None          # the measurement's own wall time
    phases_s: dict = field(default_factory=dict)   # its parts: kernels, messages, the /proc/stat window
    reasons: list = field(default_factory=list)
    rt_priority: bool = False            # judged for SCHED_FIFO nodes (--rt-priority)

    def as_dict(self) -> dict:
        out = {k: _round(v) for k, v in asdict(self).items() if k not in ('costs', 'machine')}
        out['costs_ms'] = {k: _round(v, 5) for k, v in asdict(self.costs).items()} if self.costs else None
        if self.costs:
            out['costs_ms']['delivery_ms'] = _round(self.costs.delivery_ms, 5)
        out['machine'] = {k: _round(v) for k, v in asdict(self.machine).items()} if self.machine else None
        return out

    def line(self) -> str:
        """The one line of a refusal or a warning (without the ``geonn-ros run:`` prefix)."""
        c, m = self.costs, self.machine
        share = ('SCHED_FIFO may use' if self.rt_priority else 'its fair share')
        figures = (f'the graph needs ~{self.need:.2g} CPU-s per s, {self.free:.2g} of {m.cores:g} cores are free'
                   + (f' ({share} {self.available:.2g})' if abs(self.available - self.free) > 0.05 else '')
                   + f'; busiest node {self.worst_node} ~{self.worst_load:.0%} of a core'
                   + f' (NN step {c.agent_step_ms:.2g} ms, delivery {c.delivery_ms:.2g} ms)')
        what = f'real time at {self.rate_hz:g} Hz with {self.n_agents} agent{"s" if self.n_agents != 1 else ""}'
        advice = ('try a longer control period (dt) or fewer agents' if self.rt_priority else
                  'try --rt-priority 10, a longer control period (dt) or fewer agents')
        if self.verdict == CANNOT:
            return f'this machine cannot hold {what}: {figures}; {advice}; --no-budget runs anyway'
        return f'warning: {what} is tight on this machine: {figures}; if it misses deadlines, {advice}'


def _round(v, nd: int = 4):
    if isinstance(v, float):
        return round(v, nd) if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _round(x, nd) for k, x in v.items()}
    return v


# ---------------------------------------------------------------------------------- the model

@dataclass
class Graph:
    """What ``run`` starts: ``ids``, control period ``dt`` [s], with a recorder, with the viz node,
    and ``topics`` (topic -> publishers, :func:`geonn_ros.graph_spec.graph_topics`)."""

    ids: list
    dt: float
    record: bool
    viz: bool
    topics: dict


def _topic_rate_and_readers(topic: str, g: Graph) -> tuple[float, dict]:
    """(messages per second, reader kind -> readers) of one topic of the graph."""
    f, n = 1.0 / g.dt, len(g.ids)
    rec = {'recorder': 1} if g.record else {}
    viz = {'viz': 1} if g.viz else {}
    if topic == topics.LEADER_POSE:
        return f, {'agent': n, **viz, **rec}
    if topic in topics.LEADER_TOPICS:
        return f, {'agent': n, **rec}
    if topic == topics.DIAGNOSTICS:
        return n * f / MONITOR_EVERY, rec
    if topic == topics.VIZ_MARKERS:
        return VIZ_RATE_HZ, rec
    if topic in (topics.CLOCK, topics.PLANT_EPOCH, topics.PLANT_EVENTS):    # none in real time; once; per fault
        return 0.0, {}
    for i in g.ids:
        if topic in (topics.agent_pose(i), topics.agent_twist(i)):
            return f, {'agent': 1, **rec}
        if topic == topics.agent_wrench(i):
            return f, {'plant': 1, **viz, **rec}
        if topic == topics.agent_monitor(i):
            return f / MONITOR_EVERY, rec
        if topic == topics.agent_events(i):                       # per gains event
            return 0.0, {}
        if topic == topics.plant_truth(i):
            watch = {'run': 1} if i == g.ids[0] else {}           # run's progress line follows agent 1's
            return f / TRUTH_EVERY, {**viz, **rec, **watch}
        if topic == topics.viz_errors(i):
            return VIZ_RATE_HZ, rec
    return f, rec                                                 # an unknown topic: at the control rate


def _publisher(topic: str, g: Graph) -> str:
    if topic in topics.LEADER_TOPICS:
        return 'leader'
    if topic == topics.VIZ_MARKERS or any(topic == topics.viz_errors(i) for i in g.ids):
        return 'viz'
    if topic == topics.DIAGNOSTICS or any(topic in (topics.agent_wrench(i), topics.agent_monitor(i),
                                                    topics.agent_events(i)) for i in g.ids):
        return 'agent'
    return 'plant'


def deliveries(g: Graph) -> dict:
    """Topic -> (publisher kind, messages per second per publisher, reader kind -> readers)."""
    return {t: (_publisher(t, g), *_topic_rate_and_readers(t, g)) for t in g.topics}


def graph_load(g: Graph, c: Costs) -> tuple[dict, float, float]:
    """(node kind -> load of one node of that kind [CPU-s per s], the whole graph's load, deliveries
    per second): eq. B1 of the module docstring."""
    f, n = 1.0 / g.dt, len(g.ids)
    ms = 1e-3
    total_by_kind = {'plant': 0.0, 'leader': 0.0, 'agent': 0.0}
    if g.viz:
        total_by_kind['viz'] = 0.0
    if g.record:
        total_by_kind['recorder'] = 0.0
    total_by_kind['run'] = 0.0
    per_s = 0.0
    for topic, (pub, rate, readers) in deliveries(g).items():
        if rate <= 0:
            continue
        n_readers = sum(readers.values())                  # a writer sends to each matched reader
        fan_out = 1.0 + EXTRA_READER * max(n_readers - 1, 0)
        total_by_kind[pub] += rate * fan_out * c.publish_ms * ms    # (/diagnostics: all agents' rate)
        for kind, k in readers.items():
            total_by_kind[kind] = total_by_kind.get(kind, 0.0) + rate * k * c.take_ms * ms
            per_s += rate * k
    # periodic work and timers
    total_by_kind['agent'] += n * (f * c.agent_mean_ms * ms + (FALLBACK_PER_PERIOD * f + WATCHDOG_HZ) * c.timer_ms * ms)
    total_by_kind['leader'] += f * (c.leader_tick_ms + c.timer_ms) * ms
    total_by_kind['plant'] += (1.0 / PLANT_TICK_S) * (c.plant_tick_ms + c.timer_ms) * ms + WATCHDOG_HZ * c.timer_ms * ms
    if g.viz:
        total_by_kind['viz'] += VIZ_RATE_HZ * c.viz_frame_ms * ms
    per_node = dict(total_by_kind)
    per_node['agent'] = total_by_kind['agent'] / n                # one agent
    need = sum(total_by_kind.values())
    return per_node, need, per_s


def processes(g: Graph) -> int:
    """The graph's node processes (P of eq. B2): plant, leader, agents, viz, recorder."""
    return 2 + len(g.ids) + int(g.viz) + int(g.record)


def judge(need: float, per_node: dict, machine: Machine, n_processes: int, rt_priority: bool = False) \
        -> tuple[str, float, float, float, list]:
    """(verdict, available [cores], idle [cores], rho, reasons): eq. B2 with its thresholds."""
    C, B = float(machine.cores), max(0.0, min(float(machine.others_busy), float(machine.cores)))
    free = max(0.0, C - B)
    available = C * machine.rt_share if rt_priority else max(free, C * n_processes / (n_processes + B))
    rho = need / available if available > 0 else math.inf
    worst_kind = max((k for k in per_node if k != 'run'), key=lambda k: per_node[k])
    w = per_node[worst_kind]
    reasons = []
    if rho > RHO_REFUSE:
        reasons.append(f'needs {need:.2f} of {available:.2f} cores')
    if w > NODE_REFUSE:
        reasons.append(f'{worst_kind} needs {w:.0%} of a core')
    if reasons:
        return CANNOT, available, free, rho, reasons
    if rho > RHO_TIGHT:
        reasons.append(f'needs {need:.2f} of {available:.2f} cores (> {RHO_TIGHT:.0%})')
    if w > NODE_TIGHT:
        reasons.append(f'{worst_kind} needs {w:.0%} of a core (> {NODE_TIGHT:.0%})')
    return (TIGHT if reasons else FITS), available, free, rho, reasons


def evaluate(g: Graph, costs: Costs, machine: Machine, wall_s: float | None = None, phases_s: dict | None = None,
             rt_priority: bool = False) -> Budget:
    """The budget from given figures (measured by :func:`measure`, or injected by a test);
    ``rt_priority``: the nodes run under SCHED_FIFO (``--rt-priority``)."""
    per_node, need, per_s = graph_load(g, costs)
    verdict, available, free, rho, reasons = judge(need, per_node, machine, processes(g), rt_priority)
    worst = max((k for k in per_node if k != 'run'), key=lambda k: per_node[k])
    return Budget(verdict, 1.0 / g.dt, len(g.ids), need, available, free, rho, worst, per_node[worst], per_node,
                  per_s, costs, machine, wall_s, dict(phases_s or {}), reasons, bool(rt_priority))


# ---------------------------------------------------------------------------------- measuring

def usable_cores() -> float:
    """Cores this process may run on (affinity), capped by a cgroup v2 CPU quota if there is one."""
    try:
        cores = float(len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        cores = float(os.cpu_count() or 1)
    try:
        quota, period = open('/sys/fs/cgroup/cpu.max').read().split()[:2]
        if quota != 'max':
            cores = min(cores, max(float(quota) / float(period), 0.01))
    except (OSError, ValueError):
        pass
    return cores


def rt_share() -> float:
    """The share of each core SCHED_FIFO threads may use (the kernel's RT throttling; 1 when off)."""
    try:
        runtime = int(open('/proc/sys/kernel/sched_rt_runtime_us').read())
        period = int(open('/proc/sys/kernel/sched_rt_period_us').read())
    except (OSError, ValueError):
        return 0.95
    return 1.0 if runtime < 0 else min(1.0, max(0.0, runtime / period))


def cpu_jiffies() -> tuple[int, int] | None:
    """(busy, total) jiffies of the whole machine from /proc/stat (None where there is none)."""
    try:
        with open('/proc/stat') as f:
            vals = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0)            # idle + iowait
    total = sum(vals[:8])                                         # guest time is inside user already
    return total - idle, total


class MachineSampler:
    """The others' CPU over a window: /proc/stat's busy time minus this process's own CPU."""

    def __init__(self):
        self.t0 = time.monotonic()
        self.own0 = time.process_time()
        self.j0 = cpu_jiffies()

    def wait_min_window(self) -> None:
        left = MIN_STAT_WINDOW_S - (time.monotonic() - self.t0)
        if left > 0:
            time.sleep(left)

    def machine(self) -> Machine:
        self.wait_min_window()
        wall = time.monotonic() - self.t0
        own = time.process_time() - self.own0
        j1 = cpu_jiffies()
        cores = usable_cores()
        others = 0.0
        if self.j0 is not None and j1 is not None and j1[1] > self.j0[1]:
            busy_frac = (j1[0] - self.j0[0]) / (j1[1] - self.j0[1])   # of all the machine's cores
            n_cpu = os.cpu_count() or cores
            others = max(0.0, busy_frac * n_cpu - own / wall)
            others = min(others, cores)
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = None
        return Machine(cores, others, load, rt_share())


def _timed(fn, n: int, cap_s: float) -> np.ndarray:
    """CPU time [ms] of ``fn(k)`` for k = 0.. up to ``n`` calls or ``cap_s`` of wall time (>= 20 calls)."""
    out = []
    end = time.monotonic() + cap_s
    clock = time.thread_time_ns
    for k in range(n):
        t0 = clock()
        fn(k)
        out.append((clock() - t0) / 1e6)
        if k >= 20 and time.monotonic() > end:
            break
    return np.asarray(out)


def measure_kernels(scenario, controller: str, dt: float, steps: int = STEPS) -> dict:
    """The warm costs [ms] of the agent's control step, the leader's tick and the plant's 1 ms tick,
    on this machine, in this process: the classes and kernels the nodes call, with their arguments."""
    from .lockstep import AgentCore
    from .realtime import WrenchHold, integrate_elapsed
    from .sim import Leader, Plant
    from .units import NS_PER_S
    cap = KERNEL_TIME_CAP_S / 3
    ids = scenario.agent_ids
    first = ids[0]
    agent = scenario.agent(first)
    # --- the leader's tick (leader node, realtime): RKMK4 to now with u held, eq. ustar1, at 1/dt
    lead = Leader(scenario)
    lead.control(0.0)
    dt_ns = int(round(dt * NS_PER_S))
    leads = []

    def leader_tick(k):
        lead.g, lead.xi, _ = integrate_elapsed(lead.model, k * dt_ns, (k + 1) * dt_ns, lead.g, lead.xi, lead.u)
        leads.append((lead.g[0].copy(), lead.xi[0].copy(), lead.control((k + 1) * dt)[0].copy()))
    leader_tick(0)                                                # warm (the nodes warm up in __init__)
    leader_ms = _timed(leader_tick, steps, cap)
    # --- the agent's control step (AgentCore, as the agent node builds it), monitor every 10th
    AgentCore.warm_up(scenario, controller, first)
    core = AgentCore(scenario, controller, first, check_finite=False, dt=dt)
    g, xi = agent.g0.copy(), agent.xi0.copy()
    step_ms, all_ms = [], []
    end = time.monotonic() + cap
    clock = time.thread_time_ns
    for k in range(steps):
        g0, xi0, dxi0 = leads[k % len(leads)]
        t0 = clock()
        s = core.step(int(round(k * dt * NS_PER_S)), {'pose': g, 'twist': xi},
                      {'pose': g0, 'twist': xi0, 'accel': dxi0})
        t1 = clock()
        if s.bad is None and k % MONITOR_EVERY == 1:
            core.monitor(s)
        t2 = clock()
        step_ms.append((t1 - t0) / 1e6)
        all_ms.append((t2 - t0) / 1e6)
        if k >= 20 and time.monotonic() > end:
            break
    # --- the plant's tick (plant node, realtime): hold, realism, one 1 ms RKMK4 substep, finite check
    plant = Plant(scenario, ids)
    hold = WrenchHold(ids, 100_000_000)
    u = np.zeros((len(ids), 6))
    for idx in range(len(ids)):
        hold.offer(idx, 1, u[idx], 0)
    tick_ns = int(round(PLANT_TICK_S * NS_PER_S))

    def plant_tick(k):
        t_ns = k * tick_ns
        w = hold.wrenches(t_ns)
        w = plant.realism.apply_at(t_ns, w, 0)
        plant.g, plant.xi, _ = integrate_elapsed(plant.model, t_ns, t_ns + tick_ns, plant.g, plant.xi, w)
        bool((np.isfinite(plant.g).all(axis=(1, 2)) & np.isfinite(plant.xi).all(axis=1)).all())
    plant_tick(0)
    plant_ms = _timed(plant_tick, steps, cap)
    step_ms = np.asarray(step_ms)
    return {'agent_step_ms': float(np.median(step_ms)), 'agent_step_p90_ms': float(np.percentile(step_ms, 90)),
            'agent_mean_ms': float(np.mean(all_ms)), 'leader_tick_ms': float(np.mean(leader_ms)),
            'plant_tick_ms': float(np.mean(plant_ms))}


def measure(scenario, controller: str, graph: Graph, delivery, rt_priority: bool = False) -> Budget:
    """Measure on this machine, now, and judge: ``delivery()`` returns the message figures
    (``publish_ms``, ``take_ms``, ``timer_ms``, ``viz_frame_ms``; :func:`geonn_ros.ros.delivery.measure`);
    ``rt_priority``: the nodes will run under SCHED_FIFO."""
    t0 = time.monotonic()
    sampler = MachineSampler()
    kernels = measure_kernels(scenario, controller, graph.dt)
    t1 = time.monotonic()
    messages = delivery()
    t2 = time.monotonic()
    machine = sampler.machine()
    t3 = time.monotonic()
    costs = Costs(**kernels, **messages)
    return evaluate(graph, costs, machine, wall_s=t3 - t0,
                    phases_s={'kernels': t1 - t0, 'messages': t2 - t1, 'stat_wait': t3 - t2}, rt_priority=rt_priority)
