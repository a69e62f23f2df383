"""`geonn-ros fault | disturb | gains`: change a running graph (docs/DESIGN.md section 5.9).

Each sets one writable parameter over the node's standard parameter service
(``/<node>/set_parameters``, rcl_interfaces/SetParameters), as ``ros2 param set`` does on a
system-ROS machine, and prints the node's answer in one line:

- ``fault``: the plant's ``fault`` (``ros2 param set /plant fault '{agent: 2, axes: [0, 4], efficiency: 0.2}'``);
- ``disturb``: the plant's ``disturbance`` (``ros2 param set /plant disturbance '{agent: 2, scale: 3}'``);
- ``gains``: agent i's ``gains`` (``ros2 param set /agent_2 gains '{kp: 2.0}'``).

The domain: ``--domain``, else ROS_DOMAIN_ID, else the one domain on this host that a ``geonn-ros
run`` holds (domain_coordinator's lease) with that node in it. Exit status: 0 accepted, 2 a bad
request (refused here or by the node, one line), 1 no node answered.
"""
from __future__ import annotations

import json
import os
import sys
import time

from .errors import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_OK, one_line
from .faults import FaultError, check_event
from .topics import AGENT_GAINS_PARAM, PLANT_DISTURBANCE_PARAM, PLANT_EVENTS, PLANT_FAULT_PARAM, agent_events

PROG = 'geonn-ros fault'
#: [s] listen this long in a held domain for its plant (discovery on one host)
SCAN_S = 1.5


def add_arguments(sub):
    p = sub.add_parser('fault', help='inject an actuator fault into a running graph (the plant\'s `fault` parameter)',
                       description='Multiply agent AGENT\'s actuator efficiency on AXES by EFFICIENCY from the next '
                       'step boundary (or --at T), reached over --ramp R s, for --lasting D s; the plant publishes '
                       'the event on /plant/events when it takes effect. Same as `ros2 param set /plant fault '
                       '"{agent: 2, axes: [0, 4], efficiency: 0.2}"`.')
    p.add_argument('--agent', type=int, required=True, help='agent id')
    p.add_argument('--axes', type=int, nargs='+', required=True, help='axes 0..5 (0-2 torque x y z, 3-5 force x y z)')
    p.add_argument('--efficiency', type=float, required=True, help='multiplier of the efficiency, in [0, 1]')
    _timing(p, 'the efficiency')
    _where(p, 'plant')
    p.set_defaults(func=cmd_fault, kind='fault', param=PLANT_FAULT_PARAM)

    p = sub.add_parser('disturb', help='scale an agent\'s disturbance in a running graph (the plant\'s '
                       '`disturbance` parameter)',
                       description='Multiply agent AGENT\'s disturbance amplitude on AXES (default all six) by '
                       'SCALE from the next step boundary (or --at T), reached over --ramp R s, for --lasting D s; '
                       'the plant publishes the event on /plant/events when it takes effect. Same as `ros2 param '
                       'set /plant disturbance "{agent: 2, scale: 3}"`.')
    p.add_argument('--agent', type=int, required=True, help='agent id')
    p.add_argument('--scale', type=float, required=True, help='multiplier of the disturbance, in [0, 100]')
    p.add_argument('--axes', type=int, nargs='+', help='axes 0..5 (default: all six)')
    _timing(p, 'the scale')
    _where(p, 'plant')
    p.set_defaults(func=cmd_fault, kind='disturbance', param=PLANT_DISTURBANCE_PARAM)

    p = sub.add_parser('gains', help='change an agent\'s controller gains in a running graph (its `gains` '
                       'parameter)',
                       description='Run agent AGENT\'s controller with these gains from its next control step (or '
                       'the first at or after --at T); the agent publishes the event on /agent_<AGENT>/events when '
                       'it takes effect. Same as `ros2 param set /agent_2 gains "{kp: 2.0}"`.')
    p.add_argument('--agent', type=int, required=True, help='agent id (the node agent_<AGENT>)')
    p.add_argument('--kp', type=float, help='gains.kp (every controller)')
    p.add_argument('--A-diag', dest='A_diag', type=float, nargs='+', metavar='A',
                   help='gains.A_diag: 6 values, or one for all six (every controller)')
    p.add_argument('--k-d', dest='k_d', type=float, help='nn.<variant>.k_d (nn.variant robust, adaptive)')
    p.add_argument('--k-w', dest='k_w', type=float, help='nn.<variant>.k_w (nn.variant robust, adaptive)')
    p.add_argument('--lam', type=float, help='nn.<variant>.lam (nn.variant robust, adaptive)')
    p.add_argument('--at', type=float, help='sim time [s] to apply them (default: the next control step)')
    _where(p, None)
    p.set_defaults(func=cmd_fault, kind='gains', param=AGENT_GAINS_PARAM)


def _timing(p, what: str) -> None:
    p.add_argument('--at', type=float, help='sim time [s] to apply it (default: the next step boundary)')
    p.add_argument('--ramp', type=float, default=0.0, help=f'reach {what} linearly over this long [s]')
    # not --duration: that option name is the scenario's sim duration (scenario.OPTION_NAMES)
    p.add_argument('--lasting', dest='duration', type=float, metavar='D',
                   help='back to 1 after D seconds (default: for the rest of the run)')


def _where(p, node: str | None) -> None:
    p.add_argument('--domain', type=int, help='ROS_DOMAIN_ID of the running graph (default: ROS_DOMAIN_ID, else '
                   'the one held by a `geonn-ros run` on this host)')
    p.add_argument('--node', default=node, help=f'the node\'s name (default: {node or "agent_<AGENT>"})')
    p.add_argument('--timeout', type=float, default=30.0, help='wait this long for the node [s]')


def request_of(args) -> dict:
    """The request the node gets (its JSON text is the parameter's value); FaultError if it is bad."""
    kind = getattr(args, 'kind', 'fault')
    if kind == 'gains':
        raw = {k: getattr(args, k) for k in ('kp', 'k_d', 'k_w', 'lam') if getattr(args, k) is not None}
        if args.A_diag is not None:
            raw['A_diag'] = args.A_diag[0] if len(args.A_diag) == 1 else list(args.A_diag)
        raw['agent'] = args.agent
    elif kind == 'disturbance':
        raw = {'agent': args.agent, 'scale': args.scale, 'ramp': args.ramp}
        if args.axes is not None:
            raw['axes'] = list(args.axes)
    else:
        raw = {'agent': args.agent, 'axes': list(args.axes), 'efficiency': args.efficiency, 'ramp': args.ramp}
    if args.at is not None:
        raw['t'] = args.at
    if getattr(args, 'duration', None) is not None:
        raw['duration'] = args.duration
    check_event(raw, None, source='live', need_t=False, kind=kind)   # everything but the agent's existence
    return raw


def held_domains() -> list[int]:
    """Domains 1..100 whose domain_coordinator lease is held on this host (as `geonn-ros run` holds its own)."""
    import socket

    from domain_coordinator import impl
    out = []
    for d in range(1, 101):
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.bind(('127.0.0.1', impl.PORT_BASE + d))
        except OSError:
            out.append(d)
        finally:
            s.close()
    return out


def _has_node(node, name: str) -> bool:
    return any(n == name for n, _ns in node.get_node_names_and_namespaces())


def find_domain(node_name: str) -> int:
    """The one held domain with ``node_name`` in it; FaultError if none or several."""
    from .ros.graph_watch import private_node
    found = []
    for d in held_domains():
        context, node, executor = private_node('_geonn_fault_scan', domain_id=d)
        try:
            end = time.monotonic() + SCAN_S
            while time.monotonic() < end and not _has_node(node, node_name):
                executor.spin_once(timeout_sec=0.05)
            if _has_node(node, node_name):
                found.append(d)
        finally:
            executor.shutdown(timeout_sec=1.0)
            node.destroy_node()
            import rclpy
            rclpy.try_shutdown(context=context)
    if len(found) != 1:
        what = 'no running graph' if not found else f'graphs in domains {found}'
        raise FaultError('domain', f'{what} with a /{node_name} on this host: give --domain N (or ROS_DOMAIN_ID; '
                                   '`geonn-ros run --json` prints ros_domain_id)')
    return found[0]


def set_fault(domain: int, node_name: str, text: str, timeout: float, param: str = PLANT_FAULT_PARAM):
    """(successful, reason) from the node's parameter service; None if no node answered in time (an
    answer Fast DDS dropped is recovered from the parameter's value: GraphWatch.set_string_parameter)."""
    from .ros.graph_watch import GraphWatch
    # dds_env={}: DDS as node_environment() left it (the user's choice, else on this host)
    with GraphWatch(domain, name='_geonn_fault', dds_env={}) as watch:
        return watch.set_string_parameter(node_name, param, text, timeout)


def cmd_fault(args) -> int:
    """`geonn-ros fault`, `disturb` and `gains` (``args.kind``, ``args.param``)."""
    from .dds import node_environment
    node_environment()                                    # DDS on this host unless the user chose otherwise
    kind, param = getattr(args, 'kind', 'fault'), getattr(args, 'param', PLANT_FAULT_PARAM)
    prog = f'geonn-ros {args.command}' if getattr(args, 'command', None) else PROG
    if args.node is None:
        args.node = f'agent_{args.agent}'
    try:
        raw = request_of(args)
        if args.timeout is None or not args.timeout > 0:
            raise FaultError('timeout', 'must be a positive number of seconds')
        domain = args.domain
        if domain is None and os.environ.get('ROS_DOMAIN_ID', '').strip():
            text = os.environ['ROS_DOMAIN_ID'].strip()
            if not text.isdigit():
                raise FaultError('ROS_DOMAIN_ID', f'must be an integer in 0..232, got {text!r}')
            domain = int(text)
        if domain is not None and not 0 <= domain <= 232:
            raise FaultError('domain', f'must be in 0..232, got {domain}')
        if domain is None:
            domain = find_domain(args.node)
    except FaultError as exc:
        print(one_line(f'{prog}: error: {exc}'), file=sys.stderr)
        return EXIT_BAD_INPUT
    answer = set_fault(domain, args.node, json.dumps(raw), args.timeout, param)
    if answer is None:
        print(one_line(f'{prog}: error: no /{args.node} answered on its parameter service in ROS_DOMAIN_ID={domain} '
                       f'within {args.timeout:g} s (is a run going on?)'), file=sys.stderr)
        return EXIT_FAILURE
    ok, reason = answer
    if ok:                                                # rclpy keeps no reason on success: say what was asked
        ev = check_event(raw, None, source='live', need_t=False, kind=kind)
        step = 'control step' if kind == 'gains' else 'step boundary'
        when = f'from t = {ev.t:g} s' if args.at is not None else f'from the next {step}'
        what = ev.describe().split(' from t = ')[0]
        topic = agent_events(args.agent) if kind == 'gains' else PLANT_EVENTS
        print(one_line(f'{args.node} (ROS_DOMAIN_ID={domain}): accepted: {what} {when}; published on '
                       f'{topic} when applied'))
        return EXIT_OK
    print(one_line(f'{prog}: error: {args.node} (ROS_DOMAIN_ID={domain}) {reason or "refused"}'), file=sys.stderr)
    return EXIT_BAD_INPUT
