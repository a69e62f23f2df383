"""What the graph's nodes decide in real time (``realtime:=true``), without ROS: plain numbers.

Real time: nothing waits for anything. Every node runs on its own wall-clock timer:

- the plant integrates on a timer at ``integration_period`` (<= 1 ms): each tick integrates
  exactly the wall time elapsed since the last one, in substeps of at most ``max_substep``
  (:func:`integrate_elapsed`, the leader's ticks too), so the physics stays right when a tick is
  late; it publishes the states on its own grid (``publish_period``) and applies each agent's
  latest wrench (:class:`WrenchHold`: zero-order hold; zero before the first wrench and after
  ``wrench_timeout`` of silence);
- each agent acts on its own timer (``control_period``) on its latest own state and the latest
  leader state (the bounds of :class:`geonn_ros.lockstep.AgentSync`, realtime=True);
- the leader integrates its known model to the wall time on its own timer (``period``).

Times: every node shares the scenario time origin ``epoch`` [ns, system clock]: the plant publishes
it once on ``/plant/epoch`` (transient local) when it starts, and leader and agents started with
``epoch_from_plant:=true`` take it from there (a node started by hand takes its own start). Stamps are system time
(``epoch + t``), so an agent's clock bounds them (AgentSync's *ahead*), and the age of a state is
the agent's clock minus its stamp.

:class:`TickStats` measures a periodic timer: the lateness of each tick against its ideal grid,
the ticks later than one period (missed deadlines), the achieved rate. :class:`Samples` keeps
samples for percentiles (latency, state age). :class:`CpuWait` measures how long the node's
process waited for a CPU (the kernel's run-queue wait): starvation by the rest of the machine,
named as such in the run's verdict.
"""
from __future__ import annotations

import math
import os

import numpy as np

from .topics import OK, WARN
from .units import NS_PER_S

#: real-time counts that are timing, not faults: they never make a run degraded (a late wrench
#: was overtaken by a newer one, a deadline missed by a control tick, a half-received state
#: dropped, zero applied before an agent's first wrench, a plant tick that came late)
TIMING_NOT_DEGRADATION = ('late_wrenches', 'missed_deadlines', 'dropped_steps', 'zero_before_first_wrench',
                          'plant_stalls')


#: [s] the longest RKMK4 substep of real-time integration, the plant's (its ``max_substep`` default
#: and bound) and the leader's: the lockstep twin integrates at 1 ms too
MAX_SUBSTEP_S = 0.001


def substeps(elapsed_ns: int, max_substep_ns: int) -> tuple[int, int]:
    """(n, h_ns): integrate ``elapsed_ns`` exactly in n equal substeps of at most ``max_substep_ns``.

    n = ceil(elapsed / max_substep); the substep ``h = elapsed / n`` is returned rounded only for
    display: the caller integrates ``elapsed_ns`` in ``n`` substeps (n >= 1 for elapsed > 0; n = 0
    for nothing to integrate).
    """
    if elapsed_ns <= 0:
        return 0, 0
    n = -(-int(elapsed_ns) // int(max_substep_ns))
    return n, int(elapsed_ns) // n


#: [ns] MAX_SUBSTEP_S
MAX_SUBSTEP_NS = int(round(MAX_SUBSTEP_S * NS_PER_S))


def integrate_elapsed(model, t_ns: int, target_ns: int, g, xi, u, max_substep_ns: int = MAX_SUBSTEP_NS):
    """(g, xi, n): the real-time integration of the plant's and the leader's ticks: (g, xi) at
    scenario time ``t_ns`` advanced exactly to ``target_ns`` with ``u`` held, by RKMK4
    (:func:`geonn_ros.model.step_rkmk4`) in the n substeps of :func:`substeps` (each at most
    ``max_substep_ns``); nothing to integrate (``target_ns <= t_ns``): the arrays as given, n = 0."""
    n, _ = substeps(target_ns - t_ns, max_substep_ns)
    if n:
        # imported here: `import geonn_ros.realtime` (the verdict's, run's) stays without numba (0.3 s, not 1.1 s)
        from .model import step_rkmk4
        g, xi = step_rkmk4(model, t_ns / NS_PER_S, (target_ns - t_ns) / NS_PER_S, g, xi, u, n)
    return g, xi, n


class CpuWait:
    """How long this process was ready to run and got no CPU: the kernel's run-queue wait of its
    main thread (the executor's), ``/proc/self/schedstat`` field 2 [ns].

    A real-time node calls :meth:`sample` on every tick; the wait between two samples is one stall
    of the machine (other processes had the cores), not of the node's own work, which is CPU time
    (field 1) and never counts here. ``cpu_wait_max_ms`` is the longest such stall; a stall longer
    than a control period starves the loop whatever the law does. Where the file cannot be read
    (not Linux, no schedstats) the figures are None: unknown, never 0. ``read`` is injectable (tests).
    """

    PATH = '/proc/self/schedstat'

    def __init__(self, read=None):
        self._fd = None
        if read is None:
            try:
                self._fd = os.open(self.PATH, os.O_RDONLY)
            except OSError:
                self._fd = None
            read = self._read_proc
        self._read = read
        self.first = self.last = None
        self.max_ns = 0
        self.samples = 0

    def _read_proc(self) -> int | None:
        if self._fd is None:
            return None
        try:                                         # pread at 0 regenerates the proc file (~3 us)
            return int(os.pread(self._fd, 128, 0).split()[1])
        except (OSError, ValueError, IndexError):
            return None

    def sample(self) -> None:
        now = self._read()
        if now is None:
            return
        if self.last is not None and now - self.last > self.max_ns:
            self.max_ns = now - self.last
        if self.first is None:
            self.first = now
        self.last = now
        self.samples += 1

    def summary(self) -> dict:
        known = self.samples >= 2
        return {'cpu_wait_s': _r((self.last - self.first) / NS_PER_S, 6) if known else None,
                'cpu_wait_max_ms': _r(self.max_ns / 1e6, 3) if known else None}


class Samples:
    """Samples of one quantity (e.g. milliseconds) for percentiles; the newest ``cap`` are kept."""

    def __init__(self, cap: int = 1_000_000):
        self.cap = int(cap)
        self.values: list = []
        self.count = 0

    def add(self, x: float) -> None:
        self.count += 1
        if len(self.values) >= self.cap:
            del self.values[:self.cap // 2]          # amortised: memory stays bounded on long runs
        self.values.append(float(x))

    def percentile(self, q: float, last: int | None = None) -> float | None:
        vals = self.values[-last:] if last else self.values
        if not vals:
            return None
        return float(np.percentile(np.asarray(vals), q))


class TickStats:
    """One periodic timer: the lateness of each tick against its ideal grid ``start + k period``.

    ``tick(now_ns)`` returns the tick's lateness [ns] (>= 0 up to timer rounding). A tick later
    than one period is a missed deadline (``missed``); the grid then moves on to the next point
    after ``now`` (``skipped`` counts the grid points that never got a tick), so one stall is one
    miss plus its skipped periods, not a miss on every later tick.
    """

    def __init__(self, period_ns: int, cpu_wait: CpuWait | None = None):
        self.period_ns = int(period_ns)
        self.cpu_wait = cpu_wait                     # sampled on every tick, if given
        self.start = None
        self.expected = None
        self.ticks = 0
        self.missed = 0
        self.skipped = 0
        self.last = None
        self.lateness_ms = Samples()

    def tick(self, now_ns: int) -> int:
        now_ns = int(now_ns)
        if self.cpu_wait is not None:
            self.cpu_wait.sample()
        if self.start is None:
            self.start = self.expected = now_ns
        late = now_ns - self.expected
        self.ticks += 1
        self.last = now_ns
        self.lateness_ms.add(max(late, 0) / 1e6)
        if late > self.period_ns:
            self.missed += 1
        behind = max(late, 0) // self.period_ns      # grid points passed without a tick
        self.skipped += behind
        self.expected += self.period_ns * (behind + 1)
        return late

    def rate_hz(self) -> float | None:
        """Achieved tick rate over the ticks so far (None before two ticks)."""
        if self.ticks < 2 or self.last == self.start:
            return None
        return (self.ticks - 1) * NS_PER_S / (self.last - self.start)

    def summary(self, prefix: str = '') -> dict:
        p50, p99 = self.lateness_ms.percentile(50), self.lateness_ms.percentile(99)
        rate = self.rate_hz()
        return {f'{prefix}rate_hz': round(rate, 3) if rate else None, f'{prefix}ticks': self.ticks,
                f'{prefix}missed_deadlines': self.missed, f'{prefix}skipped_periods': self.skipped,
                f'{prefix}jitter_p50_ms': _r(p50), f'{prefix}jitter_p99_ms': _r(p99),
                f'{prefix}jitter_max_ms': _r(max(self.lateness_ms.values, default=None)),
                **(self.cpu_wait.summary() if self.cpu_wait is not None else {})}


def _r(x, nd: int = 4):
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


class WrenchHold:
    """The plant's wrenches in real time: each agent's newest, held (zero-order hold).

    ``offer(idx, stamp, u, now_ns)``: kept if its stamp is newer than the held one (older: *late*,
    overtaken on the way; equal: *duplicate*) and not more than ``tolerance_ns`` past the plant's
    clock ``now_ns`` (*ahead*: a rogue stamp would otherwise shadow every later wrench); ``u`` None
    (content rejected) holds zero (*rejected*). ``wrenches(now_ns)`` returns the (n, 6) wrenches to
    apply: zero for an agent never heard from (``zero_before_first``) or silent for more than
    ``timeout_ns`` (``timeouts``: silences, ``zero_ticks``: ticks applied as zero after one).
    Silence is counted while the plant runs: after a gap of more than half the timeout between two
    of its own ticks (the plant stalled, the wrenches that came meanwhile are still in its queue)
    every agent's silence starts again at that tick (``plant_stalls`` counts these).
    """

    def __init__(self, ids, timeout_ns: int, tolerance_ns: int = NS_PER_S):
        self.ids = list(ids)
        n = len(self.ids)
        self.timeout_ns = int(timeout_ns)
        self.tolerance_ns = int(tolerance_ns)
        self.u = np.zeros((n, 6))
        self.out = np.zeros((n, 6))
        self.held = [None] * n                       # stamp of the held wrench
        self.received = [None] * n                   # plant clock when it came
        self.silent = [False] * n                    # in a timeout now
        self.wrenches_received = [0] * n
        self.late_wrenches = [0] * n
        self.duplicate_wrenches = [0] * n
        self.ahead_wrenches = [0] * n
        self.rejected_wrenches = [0] * n
        self.timeouts = [0] * n
        self.zero_ticks = [0] * n
        self.zero_before_first = [0] * n
        self.last_tick = None
        self.grace_from = None                       # the tick after the plant's last own stall
        self.plant_stalls = 0
        self.events: list = []

    def offer(self, idx: int, stamp: int, u, now_ns: int) -> bool:
        held = self.held[idx]
        name = f'agent_{self.ids[idx]}'
        if stamp > now_ns + self.tolerance_ns:
            self.ahead_wrenches[idx] += 1
            self.events.append((WARN, ('ahead', idx), f'{name}: wrench stamped t={stamp / NS_PER_S:.9g} s, more than '
                                                      f'{self.tolerance_ns / NS_PER_S:g} s past the clock; ignored'))
            return False
        if held is not None and stamp <= held:
            if stamp == held:
                self.duplicate_wrenches[idx] += 1
            else:
                self.late_wrenches[idx] += 1
            return False
        if u is None:
            self.rejected_wrenches[idx] += 1
            u = 0.0
        self.u[idx] = u
        self.held[idx] = int(stamp)
        self.received[idx] = int(now_ns)
        self.wrenches_received[idx] += 1
        if self.silent[idx]:
            self.silent[idx] = False
            self.events.append((OK, None, f'{name} answers again'))
        return True

    def wrenches(self, now_ns: int) -> np.ndarray:
        out = self.out
        if self.last_tick is not None and now_ns - self.last_tick > self.timeout_ns // 2:
            self.grace_from = now_ns                 # our own stall: the agents' answers are queued
            self.plant_stalls += 1
        self.last_tick = now_ns
        for idx in range(len(self.ids)):
            got = self.received[idx]
            if got is None:
                self.zero_before_first[idx] += 1
                out[idx] = 0.0
            elif now_ns - max(got, self.grace_from or got) > self.timeout_ns:
                if not self.silent[idx]:
                    self.silent[idx] = True
                    self.timeouts[idx] += 1
                    self.events.append((WARN, None, f'agent_{self.ids[idx]}: no wrench for more than '
                                                 f'{self.timeout_ns / 1e6:g} ms; applying zero until it answers'))
                self.zero_ticks[idx] += 1
                out[idx] = 0.0
            else:
                out[idx] = self.u[idx]
        return out

    def counts(self) -> dict:
        per = lambda xs: {str(i): int(n) for i, n in zip(self.ids, xs)}  # noqa: E731
        return {'wrenches_received': per(self.wrenches_received), 'wrench_timeouts': per(self.timeouts),
                'zero_wrench_ticks': per(self.zero_ticks), 'zero_before_first_wrench': per(self.zero_before_first),
                'rejected_wrenches': per(self.rejected_wrenches), 'duplicate_wrenches': per(self.duplicate_wrenches),
                'ahead_wrenches': per(self.ahead_wrenches), 'late_wrenches': per(self.late_wrenches),
                'plant_stalls': self.plant_stalls}


class PublishGrid:
    """When to publish on a grid of ``period_ns`` from time 0: ``due(t_ns)`` True once per grid point
    reached (a late check publishes once, not once per point passed)."""

    def __init__(self, period_ns: int):
        self.period_ns = int(period_ns)
        self.next = 0
        self.published = 0

    def due(self, t_ns: int) -> bool:
        if t_ns < self.next:
            return False
        self.next = (t_ns // self.period_ns + 1) * self.period_ns
        self.published += 1
        return True


class ControlGate:
    """When a real-time agent acts: its control loop runs on a grid of ``period``, phase-locked to its
    state stream, and never waits.

    A timer of free phase adds up to a period of delay between a state's arrival and the control
    step acting on it (the robust law at 5 ms then limit-cycled on a light axis). So step k is due
    at ``due_k = t_0 + k period`` (t_0: the first step, on the first state) and is released by the
    first fresh own state in ``[due_k - window, ...)`` (:meth:`on_state`: latency ~0 when the states
    come at the control rate, whatever their jitter up to ``window``), or, without one, by a fallback
    timer at ``due_k + slack``, on the latest state (:meth:`on_timer`). The grid keeps the average
    rate at exactly 1 / period whatever rate the states come at. A fallback step on a fresh state
    (it came before the window: the grid's phase is off, e.g. anchored on a late first state)
    re-phases the grid onto that state's arrival (``rephased``).

    Deadlines: a step later than one period past its due time is a missed deadline (the grid then
    moves to the next point after it; ``skipped`` counts the points passed). ``lateness_ms``:
    max(0, step - due).
    """

    def __init__(self, period_ns: int, window_ns: int | None = None, slack_ns: int | None = None):
        self.period_ns = int(period_ns)
        self.window_ns = int(period_ns // 2 if window_ns is None else window_ns)
        self.slack_ns = int(period_ns // 10 if slack_ns is None else slack_ns)
        self.due = None
        self.first = None
        self.last = None
        self.ticks = 0
        self.missed = 0
        self.skipped = 0
        self.by_state = 0
        self.by_timer = 0
        self.rephased = 0
        self.lateness_ms = Samples()

    def on_state(self, now_ns: int) -> bool:
        return self.due is None or now_ns >= self.due - self.window_ns

    def on_timer(self, now_ns: int) -> bool:
        return self.due is not None and now_ns >= self.due + self.slack_ns

    def acted(self, now_ns: int, by_state: bool, received_ns: int | None = None) -> None:
        """A control step at ``now_ns`` on the state received at ``received_ns``."""
        now_ns = int(now_ns)
        if self.due is None:
            self.due = self.first = now_ns
        late = now_ns - self.due
        self.lateness_ms.add(max(late, 0) / 1e6)
        if late > self.period_ns:
            self.missed += 1
        behind = max(late, 0) // self.period_ns
        self.skipped += behind
        self.due += self.period_ns * (behind + 1)
        if not by_state and received_ns is not None and self.last is not None and received_ns > self.last:
            self.due = int(received_ns) + self.period_ns * (behind + 1)      # the states come earlier: follow
            self.rephased += 1
        self.last = now_ns
        self.ticks += 1
        if by_state:
            self.by_state += 1
        else:
            self.by_timer += 1

    def rate_hz(self) -> float | None:
        if self.ticks < 2 or self.last == self.first:
            return None
        return (self.ticks - 1) * NS_PER_S / (self.last - self.first)


class ControlTiming:
    """An agent's real-time figures: control steps (:class:`ControlGate`), the latency from the
    receipt of the own state acted on to the wrench publish, and the age of that state (the agent's
    clock when it acts minus the state's stamp), both in ms."""

    def __init__(self, period_ns: int, slack_ns: int | None = None, cpu_wait: CpuWait | None = None):
        self.ticks = ControlGate(period_ns, slack_ns=slack_ns)
        self.cpu_wait = cpu_wait                     # the agent samples it on every timer tick
        self.latency_ms = Samples()
        self.state_age_ms = Samples()
        self.acted = 0
        self.no_state = 0                            # ticks without a complete own + leader state yet
        self.stale_skipped = 0                       # ticks whose state was older than state_timeout

    def acted_on(self, received_ns: int, published_ns: int, age_ns: int) -> None:
        self.acted += 1
        self.latency_ms.add((published_ns - received_ns) / 1e6)
        self.state_age_ms.add(age_ns / 1e6)

    def summary(self, last: int | None = None) -> dict:
        t = self.ticks
        rate = t.rate_hz()
        return {'control_rate_hz': _r(rate, 3), 'control_ticks': t.ticks, 'acted_ticks': self.acted,
                'released_by_state': t.by_state, 'released_by_timer': t.by_timer, 'rephased': t.rephased,
                'missed_deadlines': t.missed, 'skipped_periods': t.skipped,
                'missed_deadline_frac': _r(t.missed / t.ticks, 6) if t.ticks else None,
                'tick_lateness_p99_ms': _r(t.lateness_ms.percentile(99, last)),
                'latency_p50_ms': _r(self.latency_ms.percentile(50, last)),
                'latency_p99_ms': _r(self.latency_ms.percentile(99, last)),
                'state_age_p50_ms': _r(self.state_age_ms.percentile(50, last)),
                'state_age_p99_ms': _r(self.state_age_ms.percentile(99, last)),
                'no_state_ticks': self.no_state, 'stale_state_ticks': self.stale_skipped,
                **(self.cpu_wait.summary() if self.cpu_wait is not None else {})}


def starved(timing: dict | None, period_s: float, wall_s: float | None) -> bool:
    """A node whose measured run-queue wait (:class:`CpuWait`) starved a loop of ``period_s``: one
    stall longer than a period, or more than 5 % of the run's wall time waiting for a CPU."""
    if not timing:
        return False
    worst, total = timing.get('cpu_wait_max_ms'), timing.get('cpu_wait_s')
    return bool((worst is not None and worst > period_s * 1e3)
                or (total is not None and wall_s and total > 0.05 * wall_s))


def set_sched_priority(priority: int) -> str | None:
    """Run this process (all its threads; later ones inherit it) under SCHED_FIFO at ``priority``
    (1..99; 0: leave it as it is); the error text
    if the OS refuses (no CAP_SYS_NICE / rtprio limit), else None. The kernel's RT throttling
    (sched_rt_runtime_us, 95 % by default) still leaves the rest of the machine some CPU."""
    if priority <= 0:
        return None
    try:                                             # every thread of the process (the DDS ones too)
        tids = [int(t) for t in os.listdir('/proc/self/task')]
    except OSError:
        tids = [0]
    try:
        for tid in tids:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(priority)))
            except ProcessLookupError:
                pass                                 # a thread that ended meanwhile
    except (OSError, AttributeError) as exc:
        return f'SCHED_FIFO priority {priority} refused: {exc}'
    return None
