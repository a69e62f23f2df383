"""`geonn-ros` command line (docs/DESIGN.md section 8). Bad input: one line on stderr, exit status 2.

The top of the package's layers: this module owns the parser and nothing imports it (the
subcommand modules register their options through ``add_arguments(sub)`` and take what they
share from lower modules: :mod:`geonn_ros.scenario`, :mod:`geonn_ros.summary`, :mod:`geonn_ros.errors`).
Exit statuses: :mod:`geonn_ros.errors`.
"""
from __future__ import annotations

import argparse
import json
import sys

from .errors import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_OK, UsageError, one_line
from .scenario import MAX_AGENTS, MAX_DURATION, OPTION_NAMES, ConfigError, scenario_from_args
from .summary import diverged_agents, format_table

NODE_COMMANDS = ('leader', 'agent', 'plant')


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(f'{self.prog}: {message}')


def _add_sim(sub):
    p = sub.add_parser('sim', help='in-process closed loop of a scenario, no ROS')
    p.add_argument('--config', required=True, help='scenario YAML (ROS params format)')
    p.add_argument('--controller', default='nn', choices=['nn', 'pd', 'oracle'])
    p.add_argument(OPTION_NAMES['duration'], type=float,
                   help=f'simulated time [s], at most {MAX_DURATION:g} (default: the config)')
    p.add_argument(OPTION_NAMES['seed'], type=int, help='seed for inertia draws and V_hat(0) (default: the config)')
    p.add_argument(OPTION_NAMES['dt'], type=float, help='control period [s] (default: the config)')
    p.add_argument(OPTION_NAMES['agents'], type=int,
                   help='team size: the first N agents of the config, or N generated agents (slots on a 5 m '
                        f'lattice) if N is larger (at most {MAX_AGENTS})')
    p.add_argument('--json', action='store_true', help='print the metrics JSON object on stdout')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    p.add_argument('--events-from', metavar='REC.mcap', help='apply the events of this recording (faults and '
                   'disturbances on /plant/events, gains on /agent_<id>/events: scheduled and set live) instead of '
                   'the config\'s `faults:`, so a run poked while it went on is reproduced in-process '
                   '(docs/DESIGN.md section 5.9)')
    p.set_defaults(func=cmd_sim)


def build_parser():
    parser = _Parser(prog='geonn-ros', description='Geometric fault-tolerant NN formation control on SE(3).')
    sub = parser.add_subparsers(dest='command', required=True, parser_class=_Parser)
    _add_sim(sub)
    from . import inject, kernels, replay, report, run_cli, verify
    run_cli.add_arguments(sub)
    inject.add_arguments(sub)
    kernels.add_arguments(sub)
    report.add_arguments(sub)
    replay.add_arguments(sub)
    verify.add_arguments(sub)
    _add_recorder(sub)
    for name in ('leader', 'agent', 'plant'):
        p = sub.add_parser(name, help=f'the {name} node alone, as `ros2 run geonn_ros {name}` starts it',
                           description=f'Start the {name} node; everything after the name goes to rclpy, e.g. '
                                       f'`geonn-ros {name} --ros-args -p config:=config/paper.yaml`.')
        p.add_argument('ros_args', nargs=argparse.REMAINDER, help='--ros-args ...')   # for --help only:
        # main() hands `geonn-ros <node> ...` to rclpy before argparse sees it
    return parser


def _add_recorder(sub):
    """The recorder's subcommand; parsing it imports no rclpy (the node module does, when it runs), so
    `sim`, `verify` and `report` start and end without it (geonn_ros/exiting.py)."""
    p = sub.add_parser('recorder', help='record every topic of the graph to an MCAP file (the recorder node)')
    p.add_argument('output', metavar='FILE.mcap')
    p.add_argument('--config', default='', help='scenario YAML (ROS params format; default: the packaged '
                                                 'config/paper.yaml)')
    p.add_argument('--controller', default='', help='controller name to note in the metadata')
    p.add_argument('--compression', default='none', choices=['none', 'lz4', 'zstd'])
    p.set_defaults(func=_cmd_recorder)


def _cmd_recorder(args):
    try:
        from .nodes import recorder
    except ModuleNotFoundError as exc:                    # no rclpy or ROS message packages here
        if exc.name is None or exc.name.split('.')[0] in ('geonn_ros', 'msg_adapters'):
            raise
        raise UsageError(f'geonn-ros recorder: error: needs rclpy and the ROS 2 message packages '
                         f"(pip install -e '.[ros]', or a sourced ROS 2 Jazzy): no module {exc.name!r}") from None
    return recorder.cmd_recorder(args)


def run_node_command(name, args):
    import importlib

    from .dds import node_arguments, node_environment
    node_environment()
    argv = node_arguments(name, args)
    mod = importlib.import_module(f'geonn_ros.nodes.{name}')
    return mod.main(argv)


def cmd_sim(args):
    from .progress import Progress
    from .sim import simulate
    sc = scenario_from_args(args)
    from .faults import FaultError
    faults = _events_from(args.events_from, sc) if getattr(args, 'events_from', None) else None
    try:
        res = simulate(sc, args.controller, progress=Progress(f'sim {args.controller}', enabled=not args.quiet),
                       faults=faults)
    except FaultError as exc:                             # a gains event naming a gain this controller lacks
        where = f'--events-from {args.events_from}' if faults is not None else sc.source
        raise UsageError(f'geonn-ros sim: error: {where}: a gains event does not fit the {args.controller} '
                         f'controller: {exc}') from None
    summary = res.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_table(summary))
    diverged = diverged_agents(summary)
    if diverged:                                          # as `geonn-ros run` does for the same run
        print(f'geonn-ros sim: the closed loop diverged (agents {diverged}) after {res.steps} steps '
              f'({res.steps * sc.dt:g} s of {sc.duration:g} s)', file=sys.stderr)
        return EXIT_FAILURE
    return EXIT_OK


def _events_from(path: str, sc) -> list:
    """The events recorded in ``path`` (``sim --events-from``); UsageError (exit 2) if the file is
    unusable or names an agent the scenario does not have."""
    from .faults import FaultError, check_event
    from .recording import RecordingError, open_recording, recorded_events
    try:
        rec = open_recording(path)
        try:
            events = recorded_events(rec)
        finally:
            rec.close()
        return [check_event(e, sc.agent_ids, source=e.source) for e in events]
    except RecordingError as exc:
        raise UsageError(f'geonn-ros sim: error: --events-from: {exc}') from None
    except FaultError as exc:
        raise UsageError(f'geonn-ros sim: error: --events-from {path}: a recorded event does not fit the scenario: '
                         f'{exc}') from None


def _print_error(exc) -> None:
    msg = one_line(exc)                                   # control characters escaped: always one line
    print(msg if msg.startswith('geonn-ros') else f'geonn-ros: error: {msg}', file=sys.stderr)


def main(argv=None):
    from .backend import BackendError
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        if argv and argv[0] in NODE_COMMANDS and not {'-h', '--help'} & set(argv[1:2]):
            return int(run_node_command(argv[0], argv[1:]) or 0)     # rclpy parses --ros-args, not argparse
        parser = build_parser()
        args = parser.parse_args(argv)
        return int(args.func(args) or 0)
    except (UsageError, ConfigError, BackendError) as exc:
        _print_error(exc)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print('geonn-ros: interrupted', file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == '__main__':
    sys.exit(main())
