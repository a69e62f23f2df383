"""`geonn-ros verify FILE.mcap`: recompute every agent's wrench from the recorded inputs.

Each agent's controller is rebuilt from the recording's own parameters (the ``geonn_ros``
metadata: effective scenario parameters and controller name), then fed, stamp by stamp, what the
agent node received (its own pose and twist, the leader's pose, twist and accel), converted by
msg_adapters and stepped by :class:`geonn_ros.lockstep.AgentCore`, the class the agent node
acts with. Every recomputed output is compared with the recorded ``/agent_<id>/wrench``.

Exit status: 0 when the recording is complete and all match to ``--tolerance`` (default 1e-9);
1 naming the first mismatch (topic, time, difference), or a recording that does not hold the run
it says was planned; 2 for a file that cannot be used (not MCAP, corrupt, no metadata or missing
topics, an undecodable payload), with one line on stderr.

Complete means: the recorded parameters (the ``geonn_ros`` metadata the recorder writes: the
effective ``duration`` and ``dt``, ``agent_ids``) plan ``round(duration / dt)`` steps at stamps
``k dt``; every one of them has exactly one ``/agent_<id>/wrench`` per agent, and no message of
an agent's or the leader's inputs comes twice for a stamp. verify says what is missing (which
agents, which steps) or duplicated. A recording cut short (a run stopped early, a recorder killed,
a truncated file) fails unless ``--partial``: then the steps it holds are checked, and what is
missing at the end is reported, not failed; holes and duplicates fail either way.

Wrenches missing at the end for more than a few steps (:data:`TAIL_STEPS_ALLOWED`) while the
agent's inputs go on are what an agent that died or stopped answering leaves: verify fails (exit 1)
and says which agent's wrenches stop at which step.

Recording access (opening, the steps of a run) is :mod:`geonn_ros.recording`, shared with
``report`` and ``replay``.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field

import numpy as np

from . import topics as topic_names
from .errors import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_OK, one_line, plain
from .faults import FaultError
from .recording import (  # noqa: F401 - iter_steps, open_recording, Step: re-exported
    Recording,
    RecordingError,
    Step,
    complete_inputs,
    event_topics,
    iter_steps,
    open_recording,
    recorded_events,
)
from .units import NS_PER_S_FLOAT

EXIT_MISMATCH = EXIT_FAILURE                      # a recomputed wrench differs from the recorded one
#: Steps at the very end without a wrench that are put down to the recording ending (a recorder
#: stopped or killed between an agent's inputs and its answer); more than this is an agent that
#: stopped answering, and verify fails.
TAIL_STEPS_ALLOWED = 3
#: step ranges named in one line about missing wrenches
RANGES_SHOWN = 4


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
        return (f'verify: mismatch on {self.topic} at t={self.stamp / NS_PER_S_FLOAT:.6f} s: '
                f'max |difference| = {self.difference:.3e} ({self.detail})')


@dataclass
class VerifyResult:
    compared: dict                  # agent id -> wrenches compared
    max_difference: float
    mismatch: Mismatch | None
    tail_missing: dict              # agent id -> stamps at the end with inputs but no wrench
    t_end: float                    # last stamp with a complete set of inputs [s]
    last_wrench: dict = field(default_factory=dict)   # agent id -> stamp of its last compared wrench [ns]
    planned_steps: int = 0          # round(duration / dt) of the recorded parameters
    answered: dict = field(default_factory=dict)      # agent id -> bool array (planned_steps,): wrench compared
    off_plan: dict = field(default_factory=dict)      # agent id -> wrenches at stamps the plan does not have
    duplicates: dict = field(default_factory=dict)    # topic -> [(stamp, extra messages)]

    def missing_steps(self) -> dict:
        """agent id -> sorted planned step indices without a compared wrench."""
        return {i: np.flatnonzero(~a) for i, a in self.answered.items() if not a.all()}

    def incomplete(self, dt_ns: int, partial: bool) -> list[str]:
        """One line per way the recording falls short of its plan (empty: complete). With
        ``partial``, steps missing after the last answered one of every agent are allowed."""
        lines = []
        dup_topics = sorted(self.duplicates)
        for topic in dup_topics[:RANGES_SHOWN]:
            dups = self.duplicates[topic]
            stamp, extra = dups[0]
            lines.append(f'{topic} has {extra + 1} messages stamped t={stamp / NS_PER_S_FLOAT:.6f} s '
                         f'(step {stamp // dt_ns})'
                         + (f' and duplicates at {len(dups) - 1} more stamps' if len(dups) > 1 else '')
                         + '; a step has exactly one per topic')
        if len(dup_topics) > RANGES_SHOWN:
            lines.append(f'duplicated messages on {len(dup_topics) - RANGES_SHOWN} more topics: '
                         + ', '.join(dup_topics[RANGES_SHOWN:]))
        for i, n in sorted(self.off_plan.items()):
            lines.append(f'agent {i}: {n} wrenches at stamps outside the planned {self.planned_steps} steps '
                         f'(0 .. {(self.planned_steps - 1) * dt_ns / NS_PER_S_FLOAT:.6f} s, '
                         f'every {dt_ns / NS_PER_S_FLOAT:g} s)')
        missing = self.missing_steps()
        if partial and missing:
            last = max((int(np.flatnonzero(a)[-1]) for a in self.answered.values() if a.any()), default=-1)
            missing = {i: k[k <= last] for i, k in missing.items()}
            missing = {i: k for i, k in missing.items() if len(k)}
        groups: dict[bytes, list] = {}                  # agents missing the same steps: one line
        for i, k in sorted(missing.items()):
            groups.setdefault(k.tobytes(), [k, []])[1].append(i)
        for k, agents in groups.values():
            who = f'agent {agents[0]}' if len(agents) == 1 else f'agents {agents}'
            lines.append(f'{who}: no wrench for {len(k)} of the {self.planned_steps} planned steps '
                         f'({_ranges(k)})')
        return lines


    def stopped_agents(self, dt_ns: int) -> list[str]:
        """What the data shows for agents whose wrenches stop before their inputs do (one line each)."""
        lines = []
        for i, stamps in sorted(self.tail_missing.items()):
            if len(stamps) <= TAIL_STEPS_ALLOWED:
                continue
            others = {j: t for j, t in self.last_wrench.items() if j != i and t > stamps[0]}
            answered = (f'; agents {sorted(others)} answered until t={max(others.values()) / NS_PER_S_FLOAT:.6f} s'
                        if others else '; no other agent answered after it either')
            lines.append(f'agent {i}\'s wrenches stop at step {stamps[0] // dt_ns} '
                         f'(t={stamps[0] / NS_PER_S_FLOAT:.6f} s): '
                         f'no /agent_{i}/wrench for its inputs of the last {len(stamps)} steps '
                         f'(to t={stamps[-1] / NS_PER_S_FLOAT:.6f} s){answered}')
        return lines


def _ranges(steps) -> str:
    """``steps 12-299`` / ``steps 3, 7-9 and 2 more ranges`` for sorted step indices."""
    runs, start, prev = [], None, None
    for k in map(int, steps):
        if start is None:
            start = prev = k
        elif k == prev + 1:
            prev = k
        else:
            runs.append((start, prev))
            start = prev = k
    if start is not None:
        runs.append((start, prev))
    text = ', '.join(f'{a}' if a == b else f'{a}-{b}' for a, b in runs[:RANGES_SHOWN])
    more = f' and {len(runs) - RANGES_SHOWN} more ranges' if len(runs) > RANGES_SHOWN else ''
    return f'step{"s" if len(steps) > 1 else ""} {text}{more}'


def verify_recording(rec: Recording, controller: str | None = None, tolerance: float = 1e-9) -> VerifyResult:
    """Recompute every wrench; stops at the first mismatch."""
    from .lockstep import AgentCore
    name = controller or rec.controller
    if name not in ('nn', 'pd', 'oracle'):
        raise RecordingError(f'{rec.path}: no controller name in the metadata (give --controller nn|pd)'
                             if not name else f'{rec.path}: unknown controller {plain(name)} in the metadata')
    if rec.realtime:
        raise RecordingError(f'{rec.path}: recorded with --realtime; verify needs a lockstep recording '
                             '(real-time agents act on the latest leader state, which the bag does not pin down)')
    ids = rec.agent_ids
    rec.need(topic_names.LEADER_TOPICS, 'verify')
    rec.need([topic_names.agent(i, k) for i in ids for k in ('pose', 'twist', 'wrench')], 'verify')
    sc = rec.scenario
    # the agent node's step (no metrics); check_finite=False as there: msg_adapters decoded every value.
    # The gains events the agents published (docs/DESIGN.md section 5.9: scheduled and set live) apply
    # at the step they did; a recording without event topics: the scenario's own
    events = recorded_events(rec) if event_topics(rec) else None
    try:
        core = {i: AgentCore(sc, name, i, metrics=False, check_finite=False, events=events) for i in ids}
    except FaultError as exc:
        raise RecordingError(f'{rec.path}: a recorded gains event does not fit the controller: {exc}') from None
    compared = {i: 0 for i in ids}
    missing = {i: [] for i in ids}                 # inputs without a wrench, not yet followed by one
    max_diff = 0.0
    t_end = 0.0
    last_wrench: dict[int, int] = {}
    planned = _check_plan(rec)
    answered = {i: np.zeros(planned, bool) for i in ids}
    off_plan: dict[int, int] = {}
    duplicates: dict[str, list] = {}
    dt_ns = sc.dt_ns

    def result(mismatch=None):
        return VerifyResult(compared, max_diff, mismatch, missing, t_end, last_wrench, planned, answered, off_plan,
                            duplicates)
    for step in iter_steps(rec, ids):
        for topic, extra in step.duplicates.items():
            duplicates.setdefault(topic, []).append((step.stamp, extra))
        t = step.stamp / NS_PER_S_FLOAT
        if any(complete_inputs(step, i) is not None for i in ids):
            t_end = max(t_end, t)
        for i in ids:
            topic = topic_names.agent_wrench(i)
            recorded = step.wrench.get(i)
            if recorded is not None and missing[i]:
                s = missing[i][0]
                return result(Mismatch(topic, s, float('inf'), 'no wrench recorded although the inputs were'))
            inputs = complete_inputs(step, i)
            if inputs is None:
                if recorded is not None:
                    return result(Mismatch(topic, step.stamp, float('inf'),
                                           'wrench recorded without a complete set of inputs of that stamp'))
                continue
            u = core[i].step(step.stamp, *inputs).u          # zero wrench, no learning step on bad input
            if recorded is None:
                missing[i].append(step.stamp)
                continue
            if isinstance(recorded, str):
                return result(Mismatch(topic, step.stamp, float('inf'), f'recorded wrench unreadable: {recorded}'))
            diff = np.abs(np.asarray(recorded) - u)
            d = float(np.max(diff))
            compared[i] += 1
            last_wrench[i] = step.stamp
            k, on_grid = divmod(step.stamp, dt_ns)
            if on_grid == 0 and 0 <= k < planned:
                answered[i][k] = True
            else:
                off_plan[i] = off_plan.get(i, 0) + 1
            if not d <= tolerance:
                c = int(np.argmax(diff))
                max_diff = max(max_diff, d)
                return result(Mismatch(topic, step.stamp, d,
                                       f'component {c}: recorded {plain(recorded[c])}, recomputed {plain(u[c])}'))
            max_diff = max(max_diff, d)
    return result()


def _check_plan(rec: Recording) -> int:
    """The number of steps the recording says were planned: round(duration / dt) of its recorded
    parameters (also in ``run_info.overrides`` when ``run`` set them); RecordingError if the
    metadata contradicts itself."""
    import json
    sc = rec.scenario
    planned = int(round(sc.duration * NS_PER_S_FLOAT / sc.dt_ns))
    try:
        info = json.loads(rec.metadata.get('run_info', '{}'))
    except ValueError:
        raise RecordingError(f'{rec.path}: metadata `run_info` is not JSON') from None
    if not isinstance(info, dict):
        raise RecordingError(f'{rec.path}: metadata `run_info` is not a JSON object')
    ids = info.get('agent_ids')
    if ids is not None and ids != list(sc.agent_ids):
        raise RecordingError(f'{rec.path}: metadata `run_info` plans agents {plain(ids)}, the recorded '
                             f'parameters {plain(list(sc.agent_ids))}')
    over = info.get('overrides') if isinstance(info.get('overrides'), dict) else {}
    for key, have in (('duration', sc.duration), ('dt', sc.dt)):
        want = over.get(key)
        if want is not None and not (isinstance(want, (int, float)) and abs(want - have) <= 1e-12 * max(1, abs(have))):
            raise RecordingError(f'{rec.path}: metadata `run_info` plans {key} {plain(want)}, the recorded '
                                 f'parameters {plain(have)}')
    return planned


def add_arguments(sub):
    p = sub.add_parser('verify', help='recompute every recorded wrench from the recorded inputs')
    p.add_argument('bag', metavar='FILE.mcap')
    p.add_argument('--controller', choices=['nn', 'pd', 'oracle'], help='override the recorded controller name')
    p.add_argument('--tolerance', type=float, default=1e-9, help='largest allowed |difference| (default 1e-9)')
    p.add_argument('--partial', action='store_true',
                   help='accept a recording that ends before its planned duration (holes still fail)')
    p.set_defaults(func=cmd_verify)


def cmd_verify(args):
    def warn(line):
        print(f'verify: {one_line(line)}', file=sys.stderr)
    try:
        if not (args.tolerance >= 0):
            raise RecordingError(f'--tolerance must be >= 0, got {plain(args.tolerance)}')
        rec = open_recording(args.bag, warn)
        try:
            res = verify_recording(rec, args.controller, args.tolerance)
        finally:
            rec.close()
    except RecordingError as exc:
        print(f'geonn-ros verify: error: {one_line(exc)}', file=sys.stderr)
        return EXIT_BAD_INPUT
    bag = one_line(args.bag)
    if res.mismatch is not None:
        print(one_line(res.mismatch.line()))
        return EXIT_MISMATCH
    dt_ns = rec.scenario.dt_ns
    stopped = res.stopped_agents(dt_ns)
    if stopped:
        for line in stopped:
            print(f'verify: FAILED: {line}')
        print(f'verify: FAILED: {len(stopped)} agent(s) stopped answering; '
              f'{sum(res.compared.values())} wrenches compared before that matched to {args.tolerance:g}')
        return EXIT_FAILURE
    total = sum(res.compared.values())
    plan = (f'{res.planned_steps} steps planned ({rec.scenario.duration:g} s at dt {rec.scenario.dt:g} s) '
            f'for agents {sorted(res.compared)}')
    short = res.incomplete(dt_ns, args.partial)
    if short:
        for line in short:
            print(f'verify: FAILED: {line}')
        cut = f'; the file is truncated ({rec.warning})' if rec.warning else ''
        hint = '' if args.partial or not res.missing_steps() else '; --partial checks only the steps it holds'
        print(f'verify: FAILED: the recording does not hold the run it planned: {plan}; {total} wrenches '
              f'compared matched to {args.tolerance:g}{cut}{hint}')
        return EXIT_FAILURE
    if total == 0:
        print(f'geonn-ros verify: error: {bag}: no wrench could be compared', file=sys.stderr)
        return EXIT_BAD_INPUT
    tail = {i: len(v) for i, v in res.tail_missing.items() if v}
    if tail:
        warn(f'warning: the recording ends before the wrenches of the last steps (agent: steps {tail}); '
             'not compared')
    missing = res.missing_steps()
    if missing:                                      # --partial: the end is missing
        n = min(int(np.flatnonzero(~a)[0]) for a in res.answered.values() if not a.all())
        print(f'verify: OK (partial): {total} wrenches of agents {sorted(res.compared)} match to {args.tolerance:g} '
              f'(max |difference| {res.max_difference:.3e}) over steps 0-{n - 1} of {plan}; the recording ends '
              f'before step {n} (t={n * dt_ns / NS_PER_S_FLOAT:.6f} s) of {bag}')
        return EXIT_OK
    print(f'verify: OK: {total} wrenches of agents {sorted(res.compared)} match to {args.tolerance:g} '
          f'(max |difference| {res.max_difference:.3e}) over {res.t_end:.3f} s of {bag}: all {plan}')
    return EXIT_OK
