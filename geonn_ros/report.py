"""`geonn-ros report FILE.mcap --out DIR [--json] [--compare OTHER.mcap]`: figures and metrics.

Figures (PNG, matplotlib Agg) after the paper's Section V-B (leader black, agents 1, 2, 3 blue,
green, red):

- ``disturbances.png``: d_l(t) and the actuator efficiency diag E_l(t) from ``/plant/agent_<id>/truth``;
- ``rotation_angles.png``: theta = arccos((tr R - 1)/2) of the leader and every agent;
- ``positions_leader_frame.png``: 3D positions in the leader's frame, R0^T (p_l - p0), with the
  desired offsets;
- ``tracking_errors.png``: |p~| and the rotation angle of g~ per agent (log scale);
- ``velocity_error_agent<id>.png``: xi~ against the nominal xi* from ``/agent_<id>/monitor``;
- ``control_input_agent<id>.png``: the recorded wrench u = [torque; force];
- ``compare.png`` (with ``--compare``): |p~| and u of both runs (e.g. nn against pd);
- ``formation.gif`` (with ``--animation``): the formation flying (:mod:`geonn_ros.animation`).

``metrics.json`` (the `--json` schema, docs/DESIGN.md section 8) is computed from the recorded topics with
:class:`geonn_ros.metrics.MetricsAccumulator` on exactly the numbers the agents used, so it equals
the run's own metrics. ``--json`` prints it on stdout. Its ``duration`` is what the data covers
(first to last stamp with a complete set of inputs, plus one step), not the configured duration:
a run cut short says so (and a warning on stderr names both). Steps whose inputs the agent node
would refuse (a NaN or non-unit pose, an unreadable wrench) are left out of the metrics as the
agent leaves them, counted in ``bad_input_steps`` (agent id -> steps, present only when there are
any) and named in a warning on stderr.

The files are written into a temporary directory beside ``--out`` and moved into place at the
end, so a failure (unwritable directory, full disk) leaves no half-written report; the error is
one line on stderr, exit 2.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import topics as topic_names
from .errors import EXIT_BAD_INPUT, EXIT_OK, one_line
from .recording import (
    RecordingError,
    clock_span,
    complete_inputs,
    iter_steps,
    open_recording,
    recorded_events,
)
from .units import NS_PER_S_FLOAT

COLORS = {0: 'black', 1: 'tab:blue', 2: 'tab:green', 3: 'tab:red'}
AXES6 = ('omega_x', 'omega_y', 'omega_z', 'v_x', 'v_y', 'v_z')
WRENCH6 = ('tau_x', 'tau_y', 'tau_z', 'f_x', 'f_y', 'f_z')


def color(i: int) -> str:
    return COLORS.get(i, f'C{(i + 3) % 10}')


@dataclass
class AgentSeries:
    t: list = field(default_factory=list)          # plotted samples [s]
    p: list = field(default_factory=list)          # position (3,) world [m]
    theta: list = field(default_factory=list)      # rotation angle of R [rad]
    p_lead: list = field(default_factory=list)     # R0^T (p - p0) [m]
    p_d: list = field(default_factory=list)        # desired position (3,), the slot, world [m]
    x_axis: list = field(default_factory=list)     # body x axis R e_1 (3,), world
    pos_err: list = field(default_factory=list)    # |p~| [m]
    rot_err: list = field(default_factory=list)    # angle of R~ [rad]
    u: list = field(default_factory=list)          # recorded wrench (6,)
    mon_t: list = field(default_factory=list)
    xi_tilde: list = field(default_factory=list)
    xi_star: list = field(default_factory=list)
    truth_t: list = field(default_factory=list)
    disturbance: list = field(default_factory=list)
    efficiency: list = field(default_factory=list)


@dataclass
class RunData:
    path: str
    controller: str
    summary: dict
    agents: dict                                   # id -> AgentSeries
    leader_t: list
    leader_theta: list
    offsets: dict                                  # id -> offset position (3,)
    events: list = field(default_factory=list)     # fault events that took effect (/plant/events, section 5.9)
    leader_p: list = field(default_factory=list)   # leader position (3,) world [m], at leader_t


def _rotation_angle(R) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def collect(rec, plot_every: int = 10, warn=None) -> RunData:
    """One pass over the recording: metrics on every step, plotted series every ``plot_every`` steps."""
    from .lockstep import AgentCore, input_problem
    from .metrics import error_norms
    sc = rec.scenario
    ids = rec.agent_ids
    rec.need(topic_names.LEADER_TOPICS, 'report')
    rec.need([topic_names.agent(i, k) for i in ids for k in ('pose', 'twist', 'wrench')], 'report')
    extra = [topic_names.agent_monitor(i) for i in ids] + [topic_names.plant_truth(i) for i in ids]
    # the metrics part of the agent node's step, on the recorded wrenches (controller not re-run)
    core = {i: AgentCore(sc, None, i, check_finite=False) for i in ids}   # values decoded by msg_adapters
    series = {i: AgentSeries() for i in ids}
    MON, TRUTH = topic_names.MONITOR, topic_names.TRUTH   # row layouts
    leader_t, leader_theta, leader_p = [], [], []
    k = 0
    missing: dict[int, int] = {}                    # agent id -> steps with inputs but no recorded wrench
    bad: dict[int, list] = {}                       # agent id -> [(stamp, problem)]: bad input, no metrics
    span: list[int] = []                            # first and last stamp with a complete set of inputs [ns]
    for step in iter_steps(rec, ids, extra):
        t = step.stamp / NS_PER_S_FLOAT
        if any(complete_inputs(step, i) is not None for i in ids):
            span[:] = [min(span[0], step.stamp), max(span[1], step.stamp)] if span else [step.stamp, step.stamp]
        plot = k % plot_every == 0
        lead = step.leader
        if plot and isinstance(lead.get('pose'), np.ndarray):
            leader_t.append(t)
            leader_theta.append(_rotation_angle(lead['pose'][:3, :3]))
            leader_p.append(lead['pose'][:3, 3].copy())
        for i in ids:
            s = series[i]
            mon = step.extra.get(topic_names.agent_monitor(i))
            if mon is not None and len(mon.data) >= MON['xi_star'].stop:
                s.mon_t.append(float(mon.data[MON['t'].start]))
                s.xi_tilde.append(np.array(mon.data[MON['xi_tilde']]))
                s.xi_star.append(np.array(mon.data[MON['xi_star']]))
            truth = step.extra.get(topic_names.plant_truth(i))
            if truth is not None and len(truth.data) >= TRUTH['efficiency'].stop:
                s.truth_t.append(float(truth.data[TRUTH['t'].start]))
                s.disturbance.append(np.array(truth.data[TRUTH['disturbance']]))
                s.efficiency.append(np.array(truth.data[TRUTH['efficiency']]))
            inputs = complete_inputs(step, i)
            u = step.wrench.get(i)
            if inputs is not None and u is None:
                missing[i] = missing.get(i, 0) + 1
            if inputs is None or u is None:
                continue
            problem = f'recorded wrench unreadable: {u}' if isinstance(u, str) else input_problem(*inputs, False)
            if problem is not None:                 # the agent took no step (zero wrench): no metrics, counted
                bad.setdefault(i, []).append((step.stamp, problem))
                continue
            obs = core[i].observe(step.stamp, *inputs, u)
            if obs is None:
                continue
            g, xi, g_d, xi_d = obs.g, obs.xi, obs.g_d, obs.xi_d
            if plot:
                g0 = inputs[1]['pose']
                pos, rot, _vel = error_norms(g, xi, g_d, xi_d)
                s.t.append(t)
                s.p.append(g[0, :3, 3].copy())
                s.theta.append(_rotation_angle(g[0, :3, :3]))
                s.p_lead.append(g0[:3, :3].T @ (g[0, :3, 3] - g0[:3, 3]))
                s.p_d.append(g_d[0, :3, 3].copy())
                s.x_axis.append(g[0, :3, 0].copy())
                s.pos_err.append(float(pos[0]))
                s.rot_err.append(float(rot[0]))
                s.u.append(np.array(u))
        k += 1
    agents = [core[i].metrics.agents()[0] for i in ids]
    if missing and warn is not None:
        warn(f'warning: {rec.path}: steps with inputs but no recorded wrench (agent: steps) {missing}; '
             'the metrics leave them out')
    duration = (span[1] - span[0] + sc.dt_ns) / NS_PER_S_FLOAT if span else 0.0
    if warn is not None and abs(duration - sc.duration) > 0.5 * sc.dt:
        warn(f'warning: {rec.path}: the data covers {duration:.6g} s of inputs; the run was configured for '
             f'{sc.duration:.6g} s')
    summary = {'controller': rec.controller or None, 'duration': duration, 'dt': float(sc.dt),
               'seed': int(sc.seed), 'wall_s': None, 'realtime_factor': None, 'agents': agents}
    if bad:
        summary['bad_input_steps'] = {str(i): len(v) for i, v in sorted(bad.items())}
        if warn is not None:
            first = min((v[0] + (i,) for i, v in bad.items()))
            counts = ', '.join(f'agent {i}: {len(v)}' for i, v in sorted(bad.items()))
            warn(f'warning: {rec.path}: steps with bad input ({counts}) are left out of the metrics, as the agent '
                 f'node leaves them (zero wrench, no step); the first: agent {first[2]} at '
                 f't={first[0] / NS_PER_S_FLOAT:.6f} s: {first[1]}')
    wall = clock_span(rec)
    if wall is not None:
        sim_s, wall_s = wall
        summary['wall_s'] = round(wall_s, 4)
        summary['realtime_factor'] = round(sim_s / wall_s, 3) if wall_s > 0 else None
    events = recorded_events(rec)
    if events:
        summary['events'] = [e.to_dict() for e in events]
    return RunData(rec.path, rec.controller, summary, series, leader_t, leader_theta,
                   {i: sc.agent(i).offset[:3, 3].copy() for i in ids}, events, leader_p)


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------

def _plt():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _save(fig, out: Path, name: str, written: list) -> None:
    path = out / name
    fig.savefig(path, dpi=110, bbox_inches='tight')
    written.append(str(path))


#: the line style of each kind of event (geonn_ros/faults.py)
EVENT_LINES = {'fault': '-.', 'disturbance': '--', 'gains': '-'}


def mark_events(ax, events, labels: bool = True) -> None:
    """The events on a time plot: a vertical line at each start (the agent's colour; a fault dash-dot,
    a disturbance change dashed, a gains change solid; labelled with agent and what changed, e.g.
    ``a2 x0.2 [0, 4]``, ``a2 d x3 [0..5]``, ``a2 kp=2``), a dotted one where an event with a duration ends."""
    seen: dict = {}
    for e in events:
        n = seen[e.t] = seen.get(e.t, -1) + 1              # events at one t: their labels side by side
        ax.axvline(e.t, color=color(e.agent), ls=EVENT_LINES.get(e.kind, '-.'), lw=1.0, alpha=0.8)
        if e.duration is not None:
            ax.axvline(e.t + e.duration, color=color(e.agent), ls=':', lw=1.0, alpha=0.8)
        if labels:
            live = ' (live)' if e.source == 'live' else ''
            ax.annotate(f'{e.label()}{live}', xy=(e.t, 1.0),
                        xycoords=('data', 'axes fraction'), xytext=(2 + 8 * n, -2), textcoords='offset points',
                        fontsize=6, color=color(e.agent), va='top', rotation=90)


def figures(run: RunData, out: Path, other: RunData | None = None, focus: int | None = None) -> list[str]:
    plt = _plt()
    written: list[str] = []
    ids = sorted(run.agents)
    focus = ids[0] if focus is None else focus
    tag = f' ({run.controller})' if run.controller else ''

    # disturbances and efficiency (ground truth)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    s = run.agents[focus]
    if s.truth_t:
        d = np.array(s.disturbance)
        for j in range(6):
            ax1.plot(s.truth_t, d[:, j], label=f'd[{j}] ({AXES6[j]})')
        for i in ids:
            si = run.agents[i]
            if si.truth_t:
                Ei = np.array(si.efficiency)
                for j in range(6):
                    if np.ptp(Ei[:, j]) > 0 or Ei[0, j] != 1.0:
                        ax2.plot(si.truth_t, Ei[:, j], color=color(i), ls='-' if j == 0 else '--',
                                 label=f'agent {i} E[{j}]')
    ax1.set_ylabel('disturbance d(t) [m/s², rad/s²]')
    ax1.set_title(f'Unknown time-dependent external disturbance (agent {focus}){tag}')
    if ax1.get_legend_handles_labels()[0]:
        ax1.legend(fontsize=7, ncol=3)
    ax1.grid(alpha=0.3)
    ax2.set_ylabel('actuator efficiency')
    ax2.set_xlabel('t [s]')
    if ax2.get_legend_handles_labels()[0]:
        ax2.legend(fontsize=7, ncol=3)
    ax2.grid(alpha=0.3)
    mark_events(ax1, run.events, labels=False)
    mark_events(ax2, run.events)
    _save(fig, out, 'disturbances.png', written)
    plt.close(fig)

    # rotation angles
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(run.leader_t, run.leader_theta, color='black', label='leader')
    for i in ids:
        ax.plot(run.agents[i].t, run.agents[i].theta, color=color(i), label=f'agent {i}')
    ax.set_xlabel('t [s]')
    ax.set_ylabel(r'$\theta = \arccos((\mathrm{tr}\,R - 1)/2)$ [rad]')
    ax.set_title(f'Rotation angles{tag}')
    ax.legend()
    ax.grid(alpha=0.3)
    mark_events(ax, run.events)
    _save(fig, out, 'rotation_angles.png', written)
    plt.close(fig)

    # 3D positions in the leader's frame
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection='3d')
    ax.scatter([0], [0], [0], color='black', marker='o', s=30, label='leader')
    for i in ids:
        P = np.array(run.agents[i].p_lead)
        if len(P):
            ax.plot(P[:, 0], P[:, 1], P[:, 2], color=color(i), label=f'agent {i}')
            ax.scatter(*P[0], color=color(i), marker='^', s=25)
        o = run.offsets[i]
        ax.scatter(*o, color='black', marker='x', s=60)
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    ax.set_zlabel('z [m]')
    ax.set_title(f'Positions in the leader frame $R_0^T(p_l - p_0)$ (x: desired offsets, ^: start){tag}')
    ax.legend(fontsize=8)
    _save(fig, out, 'positions_leader_frame.png', written)
    plt.close(fig)

    # tracking errors
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    for i in ids:
        si = run.agents[i]
        ax1.semilogy(si.t, np.maximum(si.pos_err, 1e-12), color=color(i), label=f'agent {i}')
        ax2.semilogy(si.t, np.maximum(si.rot_err, 1e-12), color=color(i), label=f'agent {i}')
    ax1.set_ylabel(r'$|\tilde p|$ [m]')
    ax2.set_ylabel(r'angle of $\tilde R$ [rad]')
    ax2.set_xlabel('t [s]')
    ax1.set_title(f'Formation tracking errors{tag}')
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3, which='both')
        ax.legend(fontsize=8)
        mark_events(ax, run.events, labels=ax is ax1)
    _save(fig, out, 'tracking_errors.png', written)
    plt.close(fig)

    # velocity error against its nominal
    s = run.agents[focus]
    fig, axes = plt.subplots(3, 2, figsize=(8, 6.5), sharex=True)
    if s.mon_t:
        X, Xs = np.array(s.xi_tilde), np.array(s.xi_star)
        for j, ax in enumerate(axes.T.flat):
            ax.plot(s.mon_t, X[:, j], color=color(focus), label=r'$\tilde\xi$')
            ax.plot(s.mon_t, Xs[:, j], color='black', ls='--', lw=1, label=r'$\tilde\xi^*$ (nominal)')
            ax.set_ylabel(AXES6[j])
            ax.grid(alpha=0.3)
            mark_events(ax, [e for e in run.events if e.agent == focus], labels=False)
        axes[0, 0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel('t [s]')
    fig.suptitle(f'Agent {focus}: velocity error against the nominal velocity error{tag}')
    _save(fig, out, f'velocity_error_agent{focus}.png', written)
    plt.close(fig)

    # control input
    fig, axes = plt.subplots(3, 2, figsize=(8, 6.5), sharex=True)
    if s.t:
        U = np.array(s.u)
        for j, ax in enumerate(axes.T.flat):
            ax.plot(s.t, U[:, j], color=color(focus), lw=0.8)
            ax.set_ylabel(WRENCH6[j] + (' [N m]' if j < 3 else ' [N]'))
            ax.grid(alpha=0.3)
            mark_events(ax, [e for e in run.events if e.agent == focus and (j in e.axes or e.kind == 'gains')],
                        labels=False)
    for ax in axes[-1]:
        ax.set_xlabel('t [s]')
    fig.suptitle(f'Agent {focus}: control input u = [torque; force]{tag}')
    _save(fig, out, f'control_input_agent{focus}.png', written)
    plt.close(fig)

    if other is not None:
        fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
        for r, ls in ((run, '-'), (other, '--')):
            name = r.controller or Path(r.path).stem
            for i in sorted(r.agents):
                si = r.agents[i]
                axes[0].semilogy(si.t, np.maximum(si.pos_err, 1e-12), color=color(i), ls=ls,
                                 label=f'{name} agent {i}')
            sf = r.agents.get(focus)
            if sf is not None and sf.u:
                axes[1].plot(sf.t, np.linalg.norm(np.array(sf.u), axis=1), ls=ls, color=color(focus),
                             label=f'{name} agent {focus}')
        axes[0].set_ylabel(r'$|\tilde p|$ [m]')
        axes[1].set_ylabel(r'$\|u\|$')
        axes[1].set_xlabel('t [s]')
        axes[0].set_title('Comparison: ' + ' vs '.join(r.controller or Path(r.path).stem for r in (run, other)))
        for ax in axes:
            ax.grid(alpha=0.3, which='both')
            ax.legend(fontsize=7, ncol=2)
        _save(fig, out, 'compare.png', written)
        plt.close(fig)
    return written


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------

def add_arguments(sub):
    p = sub.add_parser('report', help='figures (PNG) and metrics JSON of a recording')
    p.add_argument('bag', metavar='FILE.mcap')
    p.add_argument('--out', required=True, metavar='DIR', help='write the PNGs and metrics.json here')
    p.add_argument('--json', action='store_true', help='print the metrics JSON object on stdout')
    p.add_argument('--compare', metavar='OTHER.mcap', help='a second run (e.g. pd) for the comparison figure')
    p.add_argument('--agent', type=int, help='agent for the velocity-error and input figures (default: the first)')
    p.add_argument('--plot-every', type=int, default=10, help='plot every n-th step (metrics use all steps)')
    p.add_argument('--animation', action='store_true',
                   help='also write formation.gif: the formation flying, 10 frames per s of sim time')
    p.set_defaults(func=cmd_report)


def _load(path: str, plot_every: int) -> RunData:
    def warn(line):
        print(f'report: {one_line(line)}', file=sys.stderr)
    rec = open_recording(path, warn)
    try:
        return collect(rec, plot_every, warn)
    finally:
        rec.close()


def _check_out(text: str) -> Path:
    """The --out directory: refuse '' (it would mean the current directory) and a non-directory."""
    if not text.strip():
        raise RecordingError('--out must name a directory (got an empty string)')
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise RecordingError(f'--out {text}: exists and is not a directory')
    for parent in out.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise RecordingError(f'cannot write --out {text}: {parent} is not a directory')
            break
    return out


def _write_report(out: Path, run: RunData, other: RunData | None, focus: int | None, doc: dict,
                  animation: bool = False) -> list[str]:
    """Write the figures and metrics.json into a temporary directory beside ``out``, then move
    them into place; on any OSError nothing is left behind (RecordingError, one line)."""
    parent = out.parent if str(out.parent) else Path('.')
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f'.{out.name}.', suffix='.tmp', dir=parent))
    except OSError as exc:
        raise RecordingError(f'cannot write --out {out}: {exc.strerror or exc}') from None
    try:
        written = figures(run, tmp, other, focus)
        if animation:
            from .animation import write_gif
            if write_gif(run, tmp / 'formation.gif', color):
                written.append(str(tmp / 'formation.gif'))
        (tmp / 'metrics.json').write_text(json.dumps(doc, indent=2) + '\n')
        names = [Path(w).name for w in written] + ['metrics.json']
        if not out.exists():
            os.rename(tmp, out)
        else:                                       # an existing directory: replace our files one by one
            for name in names:
                os.replace(tmp / name, out / name)
            tmp.rmdir()
        return [str(out / n) for n in names]
    except OSError as exc:
        why = 'the disk is full' if exc.errno in (errno.ENOSPC, errno.EDQUOT) else (exc.strerror or str(exc))
        raise RecordingError(f'cannot write --out {out}: {why}') from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def cmd_report(args):
    try:
        if args.plot_every < 1:
            raise RecordingError(f'--plot-every must be >= 1, got {args.plot_every}')
        out = _check_out(args.out)
        run = _load(args.bag, args.plot_every)
        other = _load(args.compare, args.plot_every) if args.compare else None
        if args.agent is not None and args.agent not in run.agents:
            raise RecordingError(f'{args.bag}: agent {args.agent} is not in the recording '
                                 f'(agents: {sorted(run.agents)})')
        doc = dict(run.summary)
        if other is not None:
            doc['compare'] = other.summary
        written = _write_report(out, run, other, args.agent, doc, args.animation)
    except RecordingError as exc:
        print(f'geonn-ros report: error: {one_line(exc)}', file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.json:
        print(json.dumps(doc))
    else:
        print(f'report: {len(written)} files in {one_line(out)}: ' + ', '.join(Path(w).name for w in written))
    return EXIT_OK
