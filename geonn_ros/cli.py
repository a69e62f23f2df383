"""`geonn-ros` command line (docs/DESIGN.md section 8). Bad input: one line on stderr, exit status 2."""
from __future__ import annotations

import argparse
import json
import sys

EXIT_BAD_INPUT = 2
NODE_COMMANDS = ('leader', 'agent', 'plant')


class UsageError(Exception):
    """Bad command-line input; the message is printed as one line and the exit status is 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(f'{self.prog}: {message}')


def _add_sim(sub):
    p = sub.add_parser('sim', help='in-process closed loop of a scenario, no ROS')
    p.add_argument('--config', required=True, help='scenario YAML (ROS params format)')
    p.add_argument('--controller', default='nn', choices=['nn', 'pd', 'oracle'])
    p.add_argument('--duration', type=float, help='simulated time [s] (default: the config)')
    p.add_argument('--seed', type=int, help='seed for inertia draws and V_hat(0) (default: the config)')
    p.add_argument('--dt', type=float, help='control period [s] (default: the config)')
    p.add_argument('--agents', type=int,
                   help='team size: the first N agents of the config, or a generated ring of N if N is larger')
    p.add_argument('--json', action='store_true', help='print the metrics JSON object on stdout')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    p.set_defaults(func=cmd_sim)


def build_parser():
    parser = _Parser(prog='geonn-ros', description='Geometric fault-tolerant NN formation control on SE(3).')
    sub = parser.add_subparsers(dest='command', required=True, parser_class=_Parser)
    _add_sim(sub)
    from . import replay, report, run, verify
    run.add_arguments(sub)
    report.add_arguments(sub)
    replay.add_arguments(sub)
    verify.add_arguments(sub)
    try:
        from .nodes import recorder
    except ImportError:                                   # no rclpy here: no recorder subcommand
        recorder = None
    if recorder is not None:
        recorder.add_arguments(sub)
    for name in ('leader', 'agent', 'plant'):
        p = sub.add_parser(name, help=f'the {name} node alone, as `ros2 run geonn_ros {name}` starts it',
                           description=f'Start the {name} node; everything after the name goes to rclpy, e.g. '
                                       f'`geonn-ros {name} --ros-args -p config:=config/paper.yaml`.')
        p.add_argument('ros_args', nargs=argparse.REMAINDER, help='--ros-args ...')   # for --help only:
        # main() hands `geonn-ros <node> ...` to rclpy before argparse sees it
    return parser


def node_environment():
    """DDS on this host unless the user chose a discovery range; the user's ROS_DOMAIN_ID (nodes
    started one by one must share it, so none is invented here)."""
    import os
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')


def run_node_command(name, ros_args):
    import importlib
    node_environment()
    mod = importlib.import_module(f'geonn_ros.nodes.{name}')
    return mod.main([f'geonn-ros-{name}', *ros_args])


def scenario_from_args(args):
    from .scenario import load_scenario
    sc = load_scenario(args.config).with_overrides(seed=args.seed, dt=getattr(args, 'dt', None),
                                                   duration=args.duration)
    if getattr(args, 'agents', None) is not None:
        sc = sc.generated(args.agents)
    return sc


def cmd_sim(args):
    from .progress import Progress
    from .sim import simulate
    sc = scenario_from_args(args)
    res = simulate(sc, args.controller, progress=Progress(f'sim {args.controller}', enabled=not args.quiet))
    summary = res.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_table(summary))
    return 0


def format_table(summary: dict) -> str:
    lines = [f"controller {summary['controller']}  duration {summary['duration']} s  dt {summary['dt']} s  "
             f"seed {summary['seed']}  wall {summary['wall_s']} s  ({summary['realtime_factor']}x real time)",
             f"{'agent':>5} {'pos max [m]':>12} {'pos rms [m]':>12} {'rot max [rad]':>14} {'vel rms [m/s]':>14} "
             f"{'u max':>10} diverged"]

    def f(x):
        return f'{x:.4g}' if isinstance(x, float) else str(x)
    for a in summary['agents']:
        lines.append(f"{a['id']:>5} {f(a['pos_err_max_settled']):>12} {f(a['pos_err_rms_settled']):>12} "
                     f"{f(a['rot_err_max_settled']):>14} {f(a['vel_err_rms_settled']):>14} {f(a['u_max']):>10} "
                     f"{a['diverged']}")
    return '\n'.join(lines)


def main(argv=None):
    from .scenario import ConfigError
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in NODE_COMMANDS and not {'-h', '--help'} & set(argv[1:2]):
        return int(run_node_command(argv[0], argv[1:]) or 0)     # rclpy parses --ros-args, not argparse
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return int(args.func(args) or 0)
    except (UsageError, ConfigError) as exc:
        print(f'geonn-ros: error: {exc}' if not str(exc).startswith('geonn-ros') else f'{exc}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print('geonn-ros: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
