"""Write/read throughput of geonn_ros.bag for PoseStamped-sized messages, against the mcap library.

Usage: ``.venv/bin/python bench/bench_bag.py [--messages N] [--compression none|lz4] [--min-write-rate R]
[--cpu-time]``.
Prints msgs/s written (best of 3, to a file in a temp dir), bytes per message on disk, msgs/s
read back by our BagReader (raw bytes; decoded with rclpy), and, for comparison, by the mcap
library's own readers on the same file: ``make_reader(...).iter_messages(log_time_order=True)``
(the seeking reader, which needs the summary) and ``StreamReader(validate_crcs=True)`` (the
sequential reader, file order). Exits 1 when the write rate is below ``--min-write-rate``
(default 20,000 msgs/s, the recorder's budget: 6 topics x 3 agents at 1 kHz is ~16,000 msgs/s).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from geonn_ros.bag import BagReader, BagWriter


def pose_cdr() -> bytes:
    """A PoseStamped with a typical frame id, CDR-serialized (rclpy if present, else a stand-in)."""
    try:
        from geometry_msgs.msg import PoseStamped
        from rclpy.serialization import serialize_message
    except ImportError:
        return bytes(4) + bytes(80)
    msg = PoseStamped()
    msg.header.frame_id = 'world'
    msg.pose.position.x, msg.pose.orientation.w = 1.0, 1.0
    return serialize_message(msg)


CLOCK = time.perf_counter


def best_of(n: int, fn) -> tuple[float, int]:
    best, out = float('inf'), 0
    for _ in range(n):
        t0 = CLOCK()
        out = fn()
        best = min(best, CLOCK() - t0)
    return best, out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--messages', type=int, default=200_000)
    parser.add_argument('--compression', default='none', choices=['none', 'lz4'])
    parser.add_argument('--repeat', type=int, default=3, help='best of this many runs per figure')
    parser.add_argument('--min-write-rate', type=float, default=20_000.0,
                        help='exit 1 when writing is slower than this [msgs/s]')
    parser.add_argument('--cpu-time', action='store_true',
                        help='time with this process\'s CPU time instead of wall time (steadier on a loaded host)')
    args = parser.parse_args()
    global CLOCK
    if args.cpu_time:
        CLOCK = time.process_time
    data = pose_cdr()
    n = args.messages
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / 'bench.mcap'

        def write() -> int:
            with BagWriter(path, {'bench': 'bag'}, compression=args.compression) as bag:
                bag.add_topic('/agent_1/pose', 'geometry_msgs/msg/PoseStamped')
                for k in range(n):
                    bag.write('/agent_1/pose', data, 1_000_000 * k)
            return n

        write_s, _ = best_of(args.repeat, write)
        size = path.stat().st_size

        def read_ours() -> int:
            with BagReader(path) as reader:
                return sum(1 for _ in reader.messages())

        def read_decoded() -> int:
            with BagReader(path) as reader:
                return sum(1 for _ in reader.decoded(end_ns=1_000_000 * min(n, 50_000)))

        def read_mcap_seeking() -> int:
            from mcap.reader import make_reader
            with open(path, 'rb') as f:
                return sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages(log_time_order=True))

        def read_mcap_stream() -> int:
            from mcap.records import Message
            from mcap.stream_reader import StreamReader
            with open(path, 'rb') as f:
                return sum(1 for r in StreamReader(f, validate_crcs=True).records if isinstance(r, Message))

        rows = [('ours (BagReader.messages)', read_ours), ('ours, decoded (rclpy)', read_decoded),
                ('mcap make_reader, log-time order', read_mcap_seeking),
                ('mcap StreamReader, file order', read_mcap_stream)]
        results = [(name, *best_of(args.repeat, fn)) for name, fn in rows]
    print(f'payload            {len(data)} B CDR, compression {args.compression}, {n} messages, '
          f'{"CPU" if args.cpu_time else "wall"} time')
    print(f'write              {n / write_s:,.0f} msgs/s ({write_s:.3f} s, best of {args.repeat})')
    print(f'file               {size / n:.1f} B/msg ({size / 1e6:.2f} MB)')
    for name, secs, count in results:
        print(f'read {name:<34} {count / secs:>10,.0f} msgs/s ({count} in {secs:.3f} s)')
    if results[0][2] != n:
        print(f'bench_bag: error: read back {results[0][2]} of {n} messages', file=sys.stderr)
        return 1
    if n / write_s < args.min_write_rate:
        print(f'bench_bag: FAIL: write {n / write_s:,.0f} msgs/s < {args.min_write_rate:,.0f}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
