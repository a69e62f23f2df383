"""The `geonn-ros run` command line: its options, stop signals, the progress line, and the exit
status and messages from the run's summary (:func:`geonn_ros.run.run_graph` does the run).

Exit statuses: 0 clean, 1 failed (a node failed, the loop diverged, ``--timeout``), 2 bad input
or a shared domain (nothing run), 3 degraded, 130 interrupted (:mod:`geonn_ros.run`'s docstring).
"""
from __future__ import annotations

import json
import sys

from . import signals
from .bringup import STALL_S
from .errors import EXIT_BAD_INPUT, EXIT_DEGRADED, EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_OK, one_line
from .graph_spec import AUTO_NODE_MAX, HOSTINGS, GraphSpec, agents_per_process
from .run import RunFailed, RunInterrupted, RunRefused, run_graph
from .verdict import describe_degradation, describe_starvation

RUN_EPILOG = """\
exit status: 0 clean; 1 failed (a node failed, the closed loop diverged, --timeout);
2 bad input or a shared ROS domain (nothing was run); 3 degraded: a lockstep run that
applied a zero (timed-out) wrench, had a bad-input step or a rejected wrench, lost an agent
or saw a duplicate publisher on its topics (its metrics are not those of `geonn-ros sim`;
the counts on stderr, the logs kept); with --realtime also a wrench timeout (the plant applied
zero after wrench_timeout of silence), while late wrenches and missed deadlines are timing, not
degradation (reported in --json: agents[i].missed_deadlines, plant.timing); 130 interrupted
(SIGINT, SIGTERM, SIGHUP: every node stopped, the recording finalized).
ROS_DOMAIN_ID: unset, a free domain is leased (domain_coordinator); set, it is used if no
other run holds it. Either way a domain with nodes that are not this run's is refused."""


def add_arguments(sub):
    import argparse

    from .live import DEFAULT_PORT
    from .scenario import OPTION_NAMES
    p = sub.add_parser('run', help='the node suite, every node its own process (lockstep on /clock)',
                       epilog=RUN_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--config', required=True, help='scenario YAML (ROS params format)')
    p.add_argument('--controller', default='nn', choices=['nn', 'pd'])
    p.add_argument(OPTION_NAMES['duration'], type=float, help='simulated time [s] (default: the config)')
    p.add_argument(OPTION_NAMES['seed'], type=int, help='seed (default: the config)')
    p.add_argument(OPTION_NAMES['dt'], type=float, help='control period [s] (default: the config)')
    p.add_argument(OPTION_NAMES['agents'], type=int, help='team size: the first N agents of the config, or a '
                   'generated team of N if N is larger (as `geonn-ros sim --agents N`)')
    p.add_argument('--record', metavar='FILE.mcap', help='record every topic to this MCAP file (not an existing '
                   'file unless --overwrite)')
    p.add_argument('--overwrite', action='store_true', help='let --record replace an existing file')
    p.add_argument('--realtime', action='store_true', help='step on wall-clock time, agents on the latest state')
    p.add_argument('--json', action='store_true', help='print the metrics JSON object on stdout')
    p.add_argument('--log-dir', help='keep node logs (and the nodes\' summaries) here')
    p.add_argument('--timeout', type=float, help='give up after this many wall seconds, start-up included '
                   '(a first run\'s kernel compile is not counted; default: 120 + 10 x duration; 120 + 2 x duration '
                   'with --realtime)')
    p.add_argument('--stall-timeout', type=float, metavar='S', help='fail the run when a starting node makes no '
                   'progress (no new line in its log), or the running graph takes no step, for S wall seconds '
                   f'(default {STALL_S:g})')
    p.add_argument('--quiet', action='store_true', help='no progress on stderr')
    p.add_argument('--no-viz', action='store_true', help='do not start the viz node (no /viz/markers, no '
                   '/viz/agent_<i>/errors; the recorder still derives /tf)')
    p.add_argument('--live', nargs='?', type=int, const=DEFAULT_PORT, metavar='PORT', help='serve the running '
                   f'graph to Foxglove on ws://localhost:PORT (default {DEFAULT_PORT}; 127.0.0.1 only; the layout '
                   'config/foxglove_layout.json; needs the extra [live], foxglove-sdk)')
    p.add_argument('--hosting', choices=HOSTINGS, default='auto', help='how the agents are hosted: node, '
                   'each agent its own process; container, several agent nodes per process, one context and one '
                   'executor each (nodes/container.py; by default one container per core); auto (the default): '
                   f'node up to {AUTO_NODE_MAX} agents, container above (measured: docs/DESIGN.md 7.13)')
    p.add_argument('--agents-per-process', type=int, metavar='K', help='with --hosting container: K agents in '
                   'each process (default: the team split evenly over the cores)')
    p.add_argument('--hosts', action='store_true', help='every node on a host of its own: Linux network namespaces '
                   'joined by a bridge, DDS across them (needs root; docs/DESIGN.md section 7.10)')
    p.add_argument('--rt-priority', type=int, default=0, metavar='N',
                   help='with --realtime: run plant, leader and agents under SCHED_FIFO priority N (1..99; needs '
                   'CAP_SYS_NICE or an rtprio limit; default 0: the normal scheduler)')
    p.add_argument('--no-budget', action='store_true', help='with --realtime: skip the check, before any node '
                   'starts, that this machine can hold the run\'s rates (it refuses a run that cannot, exit 2, and '
                   'warns when it is tight; docs/REALTIME.md)')
    p.set_defaults(func=cmd_run)


class _StopOnSignals:
    """SIGTERM and SIGHUP stop the run as SIGINT does (KeyboardInterrupt, once; repeats are ignored
    while the nodes stop): :mod:`geonn_ros.signals`'s handler, held for the run and released after
    it. A signal the caller ignores (nohup, ``trap '' INT``) stays ignored."""

    def __init__(self):
        self.old = {}

    @property
    def received(self) -> str | None:
        """The first stop signal taken (``'SIGTERM'``...), also one that came during the imports."""
        return signals.received()

    def recheck(self) -> None:
        """Called from the run's waiting loops (about ten times a second): a signal already received
        means its KeyboardInterrupt was swallowed (an asynchronous exception can be, e.g. in
        ``logging``'s lock release while ``run`` forks a node), so raise it again here, where it
        cannot be lost."""
        if self.received is not None:
            raise KeyboardInterrupt

    def __enter__(self):
        self.old = signals.hold()
        if self.received is not None:                # one that came during the imports (geonn_ros.entry)
            signals.release(self.old, forget=False)
            raise KeyboardInterrupt
        return self

    def __exit__(self, *exc):
        signals.release(self.old)


class _ProgressLine:
    """``run: t = 12.30 / 30 s sim, 0.41x real time, 31 s wall`` on stderr: rewritten twice a second
    on a terminal, a line every 15 s otherwise."""

    def __init__(self, enabled: bool, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = hasattr(self.stream, 'isatty') and self.stream.isatty()
        self.period = 0.5 if self.tty else 15.0
        self.last = None
        self.shown = False

    def __call__(self, state):
        if not self.enabled:
            return
        now = state['wall_s']
        if self.last is not None and now - self.last < self.period or (not self.tty and now < self.period):
            return
        self.last = now
        if state['sim_t'] is None:
            text = f'run: starting the graph ({now:.0f} s wall)'
        else:
            rtf = state['realtime_factor']
            text = (f'run: t = {state["sim_t"]:.2f} / {state["duration"]:g} s sim, '
                    f'{f"{rtf:.2f}x" if rtf else "-"} real time, {now:.0f} s wall')
        self.stream.write(('\r' + text.ljust(64)) if self.tty else text + '\n')
        self.stream.flush()
        self.shown = True

    def end(self):
        if self.enabled and self.tty and self.shown:
            self.stream.write('\n')
            self.stream.flush()


def spec_from_args(args, sc) -> GraphSpec:
    """The run ``args`` (`geonn-ros run`'s options) ask for, ``sc`` their scenario
    (:func:`geonn_ros.scenario.scenario_from_args`); RunRefused for options that do not go together."""
    if not 0 <= args.rt_priority <= 99:
        raise RunRefused(f'--rt-priority must be in 0..99, got {args.rt_priority}')
    if args.rt_priority and not args.realtime:
        raise RunRefused('--rt-priority needs --realtime')
    if args.agents_per_process is not None and args.hosting != 'container':
        raise RunRefused('--agents-per-process needs --hosting container')
    if args.hosts and args.hosting == 'container':
        raise RunRefused('--hosts puts every node on a host of its own: use it with --hosting node')
    hosting = 'node' if args.hosts else args.hosting           # --hosts: every agent on its own host
    overrides = {}
    if args.duration is not None:
        overrides['duration'] = float(sc.duration)
    if args.seed is not None:
        overrides['seed'] = int(sc.seed)
    if args.dt is not None:
        overrides['dt'] = sc.dt
    if args.agents is not None:
        overrides['agents'] = len(sc.agent_ids)     # every node builds the same team (Scenario.generated)
    return GraphSpec(sc, args.config, args.controller, args.realtime, overrides, record=args.record,
                     viz=not args.no_viz, live=args.live, hosts=args.hosts, rt_priority=args.rt_priority,
                     agents_per_process=agents_per_process(hosting, len(sc.agent_ids), args.agents_per_process),
                     timeout=args.timeout, stall_timeout=args.stall_timeout, budget=not args.no_budget,
                     log_dir=args.log_dir, overwrite=args.overwrite)


def cmd_run(args):
    from .scenario import scenario_from_args
    sc = scenario_from_args(args)
    progress = _ProgressLine(enabled=not args.quiet)
    with _StopOnSignals() as signals:
        try:
            spec = spec_from_args(args, sc)

            def progress_and_signals(state):
                signals.recheck()
                progress(state)
            summary = run_graph(spec, progress_and_signals)
        except RunRefused as exc:
            progress.end()
            print(one_line(f'geonn-ros run: error: {exc}'), file=sys.stderr)
            return EXIT_BAD_INPUT
        except RunFailed as exc:
            progress.end()
            print(one_line(f'geonn-ros run: error: {exc}'), file=sys.stderr)
            return EXIT_FAILURE
        except (RunInterrupted, RuntimeError) as exc:
            # the signal handler's KeyboardInterrupt, raised while rclpy was inside a C++ call, can
            # come out of pybind11 as a RuntimeError; the process groups have stopped every node
            if not isinstance(exc, RunInterrupted):
                if signals.received is None:
                    raise
                exc = RunInterrupted(None)
            progress.end()
            rec = ''
            if args.record and exc.recorder_rc is not None:
                rec = (f'; the recording {args.record} was finalized' if exc.recorder_rc == 0 else
                       f'; the recorder exited with status {exc.recorder_rc}')
            print(f'geonn-ros run: interrupted by {signals.received or "SIGINT"}: every node stopped{rec}',
                  file=sys.stderr)
            return EXIT_INTERRUPTED
    progress.end()
    return _report(summary, args.json)


def _report(summary: dict, as_json: bool) -> int:
    """The exit status of a run that ended (EXIT_OK, EXIT_FAILURE, EXIT_DEGRADED), its messages on
    stderr, and its summary on stdout (``--json``: one JSON object; else a table)."""
    from .summary import format_table
    code = EXIT_OK
    if summary['diverged_agents']:
        print(f"geonn-ros run: the closed loop diverged (agents {summary['diverged_agents']}) after "
              f"{summary['steps']} steps; the plant stopped the run (logs in {summary['logs']})", file=sys.stderr)
        code = EXIT_FAILURE
    elif summary['steps_planned'] is not None and summary['steps'] != summary['steps_planned']:
        print(f"geonn-ros run: error: the plant ended after {summary['steps']} of {summary['steps_planned']} steps "
              f"(shut down or stopped from outside the run?); logs in {summary['logs']}", file=sys.stderr)
        code = EXIT_FAILURE
    elif summary['failed']:
        print(f"geonn-ros run: nodes failed: {', '.join(summary['failed'])} (exit codes {summary['exit_codes']}; "
              f"logs in {summary['logs']})", file=sys.stderr)
        code = EXIT_FAILURE
    if summary['degraded']:
        print(f"geonn-ros run: degraded {summary['mode']} run, its metrics are not those of `geonn-ros sim`: "
              f"{describe_degradation(summary['degraded'])}; logs kept in {summary['logs']}", file=sys.stderr)
        code = code or EXIT_DEGRADED
    if summary['missed_deadlines']:
        print(f"geonn-ros run: {summary['missed_deadlines']} missed deadlines (agent control ticks later than "
              "one control period; the plant held the last wrench)", file=sys.stderr)
    if summary.get('starvation') and (code != EXIT_OK or summary['degraded'] or summary['missed_deadlines']):
        print(f"geonn-ros run: {describe_starvation(summary['starvation'])}", file=sys.stderr)
    out = {k: summary[k] for k in ('controller', 'duration', 'dt', 'seed', 'wall_s', 'startup_s', 'compile_s',
                                   'realtime_factor', 'agents', 'mode', 'steps', 'hosting', 'agents_per_process')}
    for k in ('plant', 'leader', 'published', 'starvation', 'budget', 'hosts'):   # --realtime; --hosts: links
        if k in summary:
            out[k] = summary[k]
    if summary['degraded']:
        out['degraded'] = summary['degraded']
    out.update({k: summary[k] for k in ('events', 'poked') if k in summary})     # fault events (section 5.9)
    if summary.get('poked'):
        print(f"geonn-ros run: note: {summary['poked']} event(s) set while the run went on, not in the "
              "scenario: its metrics are those of `geonn-ros sim --events-from` the recording", file=sys.stderr)
    if as_json:
        print(json.dumps(out))
    else:
        print(format_table(out))
    return code
