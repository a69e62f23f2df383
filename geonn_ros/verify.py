"""`geonn-ros verify FILE.mcap`: recompute every agent's wrench from the recorded inputs.

Each agent's controller is rebuilt from the recording's own parameters (the ``geonn_ros``
metadata: effective scenario parameters and controller name), then fed, stamp by stamp, what the
agent node received (its own pose and twist, the leader's pose, twist and accel), converted by
msg_adapters and stepped by :class:`geonn_ros.lockstep.AgentCore`, the class the agent node
acts with. Every recomputed output is compared with the recorded ``/agent_<id>/wrench``.

Exit status: 0 when all match to ``--tolerance`` (default 1e-9), 1 naming the first mismatch
(topic, time, difference), 2 for a file that cannot be used (not MCAP, corrupt, no metadata or
missing topics, an undecodable payload), with one line on stderr. Wrenches missing only in the
last steps of a recording (a run stopped early, or a recorder killed) are reported, not failed.

Wrenches missing at the end for more than a few steps (:data:`TAIL_STEPS_ALLOWED`) are what
an agent that died or stopped answering leaves: verify fails (exit 1) and says which agent's
wrenches stop at which step while its inputs go on.

Recording access (opening, the steps of a run) is :mod:`geonn_ros.recording`, shared with
``report`` and ``replay``.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field

import numpy as np

from . import topics as topic_names
from .errors import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_OK
from .recording import (  # noqa: F401 - iter_steps, open_recording, Step: re-exported
    Recording,
    RecordingError,
    Step,
    complete_inputs,
    iter_steps,
    open_recording,
)

EXIT_MISMATCH = EXIT_FAILURE                      # a recomputed wrench differs from the recorded one
#: Steps at the very end without a wrench that are put down to the recording ending (a recorder
#: stopped or killed between an agent's inputs and its answer); more than this is an agent that
#: stopped answering, and verify fails.
TAIL_STEPS_ALLOWED = 3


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
        return (f'verify: mismatch on {self.topic} at t={self.stamp / 1e9:.6f} s: '
                f'max |difference| = {self.difference:.3e} ({self.detail})')


@dataclass
class VerifyResult:
    compared: dict                  # agent id -> wrenches compared
    max_difference: float
    mismatch: Mismatch | None
    tail_missing: dict              # agent id -> stamps at the end with inputs but no wrench
    t_end: float                    # last stamp with a complete set of inputs [s]
    last_wrench: dict = field(default_factory=dict)   # agent id -> stamp of its last compared wrench [ns]

    def stopped_agents(self, dt_ns: int) -> list[str]:
        """What the data shows for agents whose wrenches stop before their inputs do (one line each)."""
        lines = []
        for i, stamps in sorted(self.tail_missing.items()):
            if len(stamps) <= TAIL_STEPS_ALLOWED:
                continue
            others = {j: t for j, t in self.last_wrench.items() if j != i and t > stamps[0]}
            answered = (f'; agents {sorted(others)} answered until t={max(others.values()) / 1e9:.6f} s'
                        if others else '; no other agent answered after it either')
            lines.append(f'agent {i}\'s wrenches stop at step {stamps[0] // dt_ns} (t={stamps[0] / 1e9:.6f} s): '
                         f'no /agent_{i}/wrench for its inputs of the last {len(stamps)} steps '
                         f'(to t={stamps[-1] / 1e9:.6f} s){answered}')
        return lines


def verify_recording(rec: Recording, controller: str | None = None, tolerance: float = 1e-9) -> VerifyResult:
    """Recompute every wrench; stops at the first mismatch."""
    from .lockstep import AgentCore
    name = controller or rec.controller
    if name not in ('nn', 'pd', 'oracle'):
        raise RecordingError(f'{rec.path}: no controller name in the metadata (give --controller nn|pd)'
                             if not name else f'{rec.path}: unknown controller {name!r} in the metadata')
    if rec.realtime:
        raise RecordingError(f'{rec.path}: recorded with --realtime; verify needs a lockstep recording '
                             '(real-time agents act on the latest leader state, which the bag does not pin down)')
    ids = rec.agent_ids
    rec.need(topic_names.LEADER_TOPICS, 'verify')
    rec.need([topic_names.agent(i, k) for i in ids for k in ('pose', 'twist', 'wrench')], 'verify')
    sc = rec.scenario
    # the agent node's step (no metrics); check_finite=False as there: msg_adapters decoded every value
    core = {i: AgentCore(sc, name, i, metrics=False, check_finite=False) for i in ids}
    compared = {i: 0 for i in ids}
    missing = {i: [] for i in ids}                 # inputs without a wrench, not yet followed by one
    max_diff = 0.0
    t_end = 0.0
    last_wrench: dict[int, int] = {}
    for step in iter_steps(rec, ids):
        t = step.stamp / 1e9
        if any(complete_inputs(step, i) is not None for i in ids):
            t_end = max(t_end, t)
        for i in ids:
            topic = topic_names.agent_wrench(i)
            recorded = step.wrench.get(i)
            if recorded is not None and missing[i]:
                s = missing[i][0]
                return VerifyResult(compared, max_diff, Mismatch(topic, s, float('inf'),
                                    'no wrench recorded although the inputs were'), missing, t_end)
            inputs = complete_inputs(step, i)
            if inputs is None:
                if recorded is not None:
                    return VerifyResult(compared, max_diff, Mismatch(topic, step.stamp, float('inf'),
                                        'wrench recorded without a complete set of inputs of that stamp'),
                                        missing, t_end)
                continue
            u = core[i].step(step.stamp, *inputs).u          # zero wrench, no learning step on bad input
            if recorded is None:
                missing[i].append(step.stamp)
                continue
            if isinstance(recorded, str):
                return VerifyResult(compared, max_diff, Mismatch(topic, step.stamp, float('inf'),
                                    f'recorded wrench unreadable: {recorded}'), missing, t_end)
            diff = np.abs(np.asarray(recorded) - u)
            d = float(np.max(diff))
            compared[i] += 1
            last_wrench[i] = step.stamp
            if not d <= tolerance:
                k = int(np.argmax(diff))
                return VerifyResult(compared, max(max_diff, d), Mismatch(
                    topic, step.stamp, d, f'component {k}: recorded {recorded[k]!r}, recomputed {u[k]!r}'),
                    missing, t_end)
            max_diff = max(max_diff, d)
    return VerifyResult(compared, max_diff, None, missing, t_end, last_wrench)


def add_arguments(sub):
    p = sub.add_parser('verify', help='recompute every recorded wrench from the recorded inputs')
    p.add_argument('bag', metavar='FILE.mcap')
    p.add_argument('--controller', choices=['nn', 'pd', 'oracle'], help='override the recorded controller name')
    p.add_argument('--tolerance', type=float, default=1e-9, help='largest allowed |difference| (default 1e-9)')
    p.set_defaults(func=cmd_verify)


def cmd_verify(args):
    def warn(line):
        print(f'verify: {line}', file=sys.stderr)
    try:
        if not (args.tolerance >= 0):
            raise RecordingError(f'--tolerance must be >= 0, got {args.tolerance}')
        rec = open_recording(args.bag, warn)
        try:
            res = verify_recording(rec, args.controller, args.tolerance)
        finally:
            rec.close()
    except RecordingError as exc:
        print(f'geonn-ros verify: error: {exc}', file=sys.stderr)
        return EXIT_BAD_INPUT
    if res.mismatch is not None:
        print(res.mismatch.line())
        return EXIT_MISMATCH
    stopped = res.stopped_agents(rec.scenario.dt_ns)
    if stopped:
        for line in stopped:
            print(f'verify: FAILED: {line}')
        print(f'verify: FAILED: {len(stopped)} agent(s) stopped answering; '
              f'{sum(res.compared.values())} wrenches compared before that matched to {args.tolerance:g}')
        return EXIT_FAILURE
    tail = {i: len(v) for i, v in res.tail_missing.items() if v}
    if tail:
        warn(f'warning: the recording ends before the wrenches of the last steps (agent: steps {tail}); '
             'not compared')
    total = sum(res.compared.values())
    if total == 0:
        print(f'geonn-ros verify: error: {args.bag}: no wrench could be compared', file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f'verify: OK: {total} wrenches of agents {sorted(res.compared)} match to {args.tolerance:g} '
          f'(max |difference| {res.max_difference:.3e}) over {res.t_end:.3f} s of {args.bag}')
    return EXIT_OK
