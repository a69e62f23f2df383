"""`geonn-ros replay FILE.mcap`: publish a recording's messages again, bytes unchanged.

Options: ``--rate R`` (R times the recorded pace; log times are sim time), ``--loop``,
``--topics T [T ...]``, ``--remap old:=new``, ``--clock`` (also publish /clock: the recorded
/clock messages, or, if the bag has none, a rosgraph_msgs/Clock at each new log time; without
``--clock`` a recorded /clock is not replayed, so a live sim clock is never contradicted),
``--start-offset S`` [s after the first message], ``--wait-for-subscribers S`` (wait up to S
wall seconds until every topic has a subscriber before the first message).

Each message is published raw (``Publisher.publish(bytes)``): exactly the CDR bytes in the file.
Publishers are reliable, volatile, KEEP_LAST ``--qos-depth``; before exiting the replay waits
(up to 5 s) until every subscriber acknowledged everything. DDS stays on this host
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``; the caller's ``ROS_DOMAIN_ID`` or ``--domain-id``).

Exit status: 0 when done; 130 when interrupted (SIGINT, SIGTERM, SIGHUP: publishing stops, the
subscribers get up to 5 s to acknowledge what was sent, one line on stderr says how much), as
``run``; 2 for a file or option that cannot be used (one line on stderr): ``--rate`` outside
[0.001, 1000], a ``--start-offset`` that is not a finite number >= 0 or lies past the last
message, ``--qos-depth`` outside [1, 1000000], a ``--remap`` whose names are not valid ROS topic
names.
"""
from __future__ import annotations

import math
import os
import signal
import sys
import time

from .errors import EXIT_BAD_INPUT, EXIT_INTERRUPTED, EXIT_OK, one_line, plain, shown
from .recording import RecordingError, open_bag_or_fail
from .topics import CLOCK as CLOCK_TOPIC
from .topics import CLOCK_TYPE
from .units import NS_PER_S, NS_PER_S_FLOAT

RATE_RANGE = (1e-3, 1e3)                 # --rate: slower would never end, faster is no longer paced
QOS_DEPTH_RANGE = (1, 1_000_000)         # --qos-depth: the recorder's own upper bound


class ReplayError(Exception):
    """Unusable bag or options; one line."""


class ReplayInterrupted(Exception):
    """SIGINT, SIGTERM or SIGHUP stopped the replay; the message is the one line to print."""

#: the signals that stop a replay (exit 130)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def check_topic_name(name: str, what: str) -> None:
    """ReplayError unless ``name`` is a valid fully qualified ROS topic name (rcl's rules)."""
    from rclpy.validate_full_topic_name import InvalidTopicNameException, validate_full_topic_name
    try:
        validate_full_topic_name(name)
    except InvalidTopicNameException as exc:
        why = str(exc).splitlines()[0].removeprefix('Invalid topic name: ').rstrip(':')
        raise ReplayError(f'{what}: {name!r} is not a valid ROS topic name ({why})') from None


def parse_remaps(items) -> dict[str, str]:
    out = {}
    for item in items or ():
        old, sep, new = item.partition(':=')
        if not sep or not old.startswith('/') or not new.startswith('/'):
            raise ReplayError(f'--remap {item!r}: expected /old:=/new (absolute topic names)')
        check_topic_name(old, f'--remap {item!r}')
        check_topic_name(new, f'--remap {item!r}')
        out[old] = new
    return out


def check_options(rate: float, start_offset: float, qos_depth: int) -> None:
    """ReplayError (one line) for an option replay cannot honour."""
    if not RATE_RANGE[0] <= rate <= RATE_RANGE[1]:
        raise ReplayError(f'--rate must be in [{RATE_RANGE[0]:g}, {RATE_RANGE[1]:g}], got {rate:g}')
    if not (math.isfinite(start_offset) and start_offset >= 0):
        raise ReplayError(f'--start-offset must be a finite number of seconds >= 0, got {start_offset:g}')
    if not QOS_DEPTH_RANGE[0] <= qos_depth <= QOS_DEPTH_RANGE[1]:
        raise ReplayError(f'--qos-depth must be in [{QOS_DEPTH_RANGE[0]}, {QOS_DEPTH_RANGE[1]}], got {qos_depth}')


def plan(reader, topics=None, clock=False, remaps=None) -> tuple[dict[str, str], dict[str, str]]:
    """Selected bag topics -> type, and bag topic -> published name."""
    available = {t: ty for t, ty in reader.topics().items() if ty}
    counts = reader.message_counts()
    if topics:
        unknown = [t for t in topics if t not in available]
        if unknown:
            raise ReplayError(f'no topic {unknown[0]} in the bag (topics: {", ".join(sorted(available))})')
        selected = {t: available[t] for t in topics}
    else:
        selected = {t: ty for t, ty in available.items() if t != CLOCK_TOPIC}
    if clock and CLOCK_TOPIC in available:
        selected[CLOCK_TOPIC] = available[CLOCK_TOPIC]
    selected = {t: ty for t, ty in selected.items() if counts.get(t)}
    if not selected:
        raise ReplayError('nothing to replay: the selected topics have no messages')
    remaps = remaps or {}
    unknown = [old for old in remaps if old not in selected and not (old == CLOCK_TOPIC and clock)]
    if unknown:
        raise ReplayError(f'--remap {unknown[0]}: no such topic among those replayed')
    return selected, {t: remaps.get(t, t) for t in selected}


class _Stop:
    def __init__(self):
        self.requested = False
        self.signal = None

    def __call__(self, signum, frame):
        self.requested = True
        self.signal = self.signal or signal.Signals(signum).name


def replay(path: str, rate: float = 1.0, loop: bool = False, topics=None, remaps=None, clock: bool = False,
           start_offset: float = 0.0, wait_for_subscribers: float = 0.0, qos_depth: int = 1000,
           domain_id: int | None = None, log=None) -> int:
    """Publish the bag's messages; returns the number published. ReplayInterrupted (after the
    same cleanup) when a stop signal came."""
    check_options(rate, start_offset, qos_depth)
    stop = _Stop()                                       # from here on a signal stops, never a traceback
    old = {s: signal.signal(s, stop) for s in STOP_SIGNALS}
    try:
        n, topics_n, seconds = _replay(path, rate, loop, topics, remaps, clock, start_offset, wait_for_subscribers,
                                       qos_depth, domain_id, log, stop)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if stop.requested:
        raise ReplayInterrupted(f'interrupted by {stop.signal}: published {n} messages on {topics_n} topics in '
                                f'{seconds:.2f} s')
    return n


def _replay(path, rate, loop, topics, remaps, clock, start_offset, wait_for_subscribers, qos_depth, domain_id, log,
            stop) -> tuple[int, int, float]:
    from .bag import BagError, message_class
    from .ros.launcher import ros_env
    log = log or (lambda line: print(one_line(line), file=sys.stderr))
    try:
        reader, _warnings = open_bag_or_fail(path, lambda line: log(f'replay: {line}'))
    except RecordingError as exc:
        raise ReplayError(str(exc)) from None
    try:
        selected, names = plan(reader, topics, clock, remaps)
        synth_clock = clock and CLOCK_TOPIC not in selected
        if synth_clock:
            names[CLOCK_TOPIC] = (remaps or {}).get(CLOCK_TOPIC, CLOCK_TOPIC)
        classes, skipped = {}, []
        for t, ty in {**selected, **({CLOCK_TOPIC: CLOCK_TYPE} if synth_clock else {})}.items():
            try:
                classes[t] = message_class(ty)
            except (ImportError, AttributeError, BagError):
                if topics:                                # asked for by name: refused
                    raise ReplayError(f'{shown(path)}: no message class for {ty} (topic {t})') from None
                # every topic: one that cannot be published here is left out, saying so (e.g. /tf,
                # which the recorder derives into the file: no tf2_msgs wheel, docs/DESIGN.md 7.11)
                skipped.append(f'replay: not publishing {t}: no message class for {ty} here')
                del selected[t]
                names.pop(t, None)
        if not selected:
            raise ReplayError('nothing to replay: no selected topic can be published here')
        starts = [m.log_time_ns for m in _first(reader)]
        t_first = min(starts) if starts else 0
        t_start = t_first + int(round(start_offset * NS_PER_S_FLOAT))
        span = reader.time_range()
        if span is not None and t_start > span[1]:
            raise ReplayError(f'--start-offset {start_offset:g} s is past the last message '
                              f'({(span[1] - t_first) / NS_PER_S_FLOAT:.6g} s after the first)')
        if stop.requested:
            return 0, 0, 0.0
        for line in skipped:                              # said once the input is known to be good
            log(line)
        if domain_id is None and not os.environ.get('ROS_DOMAIN_ID', '').strip():
            log(f'replay: ROS_DOMAIN_ID is not set; publishing in domain {ros_env()["ROS_DOMAIN_ID"]}')
        os.environ.update(ros_env(domain_id))            # DDS on this host, before rclpy.init
        import rclpy
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=qos_depth, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        context = rclpy.Context()
        rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        node = rclpy.create_node('replay', context=context, enable_rosout=False)
        try:
            pubs = {t: node.create_publisher(classes[t], names[t], qos) for t in classes}
            if wait_for_subscribers > 0:
                deadline = time.monotonic() + wait_for_subscribers
                while not stop.requested and time.monotonic() < deadline and \
                        any(p.get_subscription_count() < 1 for p in pubs.values()):
                    time.sleep(0.02)
                lonely = [names.get(t, t) for t, p in pubs.items() if p.get_subscription_count() < 1]
                if lonely and not stop.requested:
                    log(f'replay: no subscriber on {", ".join(lonely)} after {plain(wait_for_subscribers)} s; '
                        'publishing anyway')
            n = 0
            t_wall0 = time.monotonic()
            while not stop.requested:
                n += _play_once(reader, list(selected), pubs, t_start, rate, stop, synth_clock, classes)
                if not loop:
                    break
            for p in pubs.values():
                p.wait_for_all_acked(rclpy.duration.Duration(seconds=5.0))
            seconds = time.monotonic() - t_wall0
            if not stop.requested:
                log(f'replay: published {n} messages on {len(pubs)} topics in {seconds:.2f} s')
            return n, len(pubs), seconds
        finally:
            node.destroy_node()
            context.try_shutdown()
    except BagError as exc:
        raise ReplayError(str(exc)) from None
    finally:
        reader.close()


def _first(reader):
    """The first message of the bag (any topic), as a one-element list (or empty)."""
    for m in reader.messages():
        return [m]
    return []


def _play_once(reader, topics, pubs, t_start, rate, stop, synth_clock, classes) -> int:
    n = 0
    t0 = None
    wall0 = time.monotonic()
    last_clock = None
    for m in reader.messages(topics, start_ns=t_start):
        if stop.requested:
            break
        if t0 is None:
            t0 = m.log_time_ns
        target = wall0 + (m.log_time_ns - t0) / NS_PER_S_FLOAT / rate
        while not stop.requested:
            dt = target - time.monotonic()
            if dt <= 0:
                break
            time.sleep(min(dt, 0.05))
        if stop.requested:
            break
        if synth_clock and m.log_time_ns != last_clock:
            msg = classes[CLOCK_TOPIC]()
            msg.clock.sec, msg.clock.nanosec = divmod(m.log_time_ns, NS_PER_S)
            pubs[CLOCK_TOPIC].publish(msg)
            last_clock = m.log_time_ns
        pubs[m.topic].publish(m.data)
        n += 1
    return n


def add_arguments(sub):
    p = sub.add_parser('replay', help='publish a recording again (raw bytes, recorded pace)')
    p.add_argument('bag', metavar='FILE.mcap')
    p.add_argument('--rate', type=float, default=1.0, help='playback speed factor (default 1)')
    p.add_argument('--loop', action='store_true', help='start again at the end, until interrupted')
    p.add_argument('--topics', nargs='+', metavar='TOPIC', help='only these topics')
    p.add_argument('--remap', action='append', metavar='OLD:=NEW', help='publish topic OLD as NEW (repeatable)')
    p.add_argument('--clock', action='store_true', help='publish /clock (recorded, or synthesized from log times)')
    p.add_argument('--start-offset', type=float, default=0.0, metavar='S', help='skip the first S seconds')
    p.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                   help='wait up to S wall seconds for a subscriber on every topic before publishing')
    p.add_argument('--qos-depth', type=int, default=1000, help='publisher KEEP_LAST depth (default 1000)')
    p.add_argument('--domain-id', type=int, help='ROS_DOMAIN_ID (default: the environment\'s)')
    p.set_defaults(func=cmd_replay)


def cmd_replay(args):
    try:
        check_options(args.rate, args.start_offset, args.qos_depth)
        if args.domain_id is not None and not 0 <= args.domain_id <= 232:
            raise ReplayError(f'--domain-id must be in 0..232, got {args.domain_id}')
        replay(args.bag, args.rate, args.loop, args.topics, parse_remaps(args.remap), args.clock, args.start_offset,
               args.wait_for_subscribers, args.qos_depth, args.domain_id)
    except ReplayError as exc:
        print(f'geonn-ros replay: error: {one_line(exc)}', file=sys.stderr)
        return EXIT_BAD_INPUT
    except ReplayInterrupted as exc:
        print(f'geonn-ros replay: {exc}', file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK
