"""Write/read throughput of geonn_ros.bag for PoseStamped-sized messages.

Usage: ``.venv/bin/python bench/bench_bag.py [--messages N] [--compression none|lz4]``.
Prints msgs/s written (best of 3, to a file in a temp dir), bytes per message on disk, and
msgs/s read back (raw bytes and decoded with rclpy).
"""
from __future__ import annotations

import argparse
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--messages', type=int, default=200_000)
    parser.add_argument('--compression', default='none', choices=['none', 'lz4'])
    args = parser.parse_args()
    data = pose_cdr()
    n = args.messages
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / 'bench.mcap'
        best = float('inf')
        for _ in range(3):
            t0 = time.perf_counter()
            with BagWriter(path, {'bench': 'bag'}, compression=args.compression) as bag:
                bag.add_topic('/agent_1/pose', 'geometry_msgs/msg/PoseStamped')
                for k in range(n):
                    bag.write('/agent_1/pose', data, 1_000_000 * k)
            best = min(best, time.perf_counter() - t0)
        size = path.stat().st_size
        t0 = time.perf_counter()
        with BagReader(path) as reader:
            n_read = sum(1 for _ in reader.messages())
        read_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        with BagReader(path) as reader:
            n_dec = sum(1 for _ in reader.decoded(end_ns=1_000_000 * min(n, 50_000)))
        dec_s = time.perf_counter() - t0
    assert n_read == n
    print(f'payload            {len(data)} B CDR, compression {args.compression}, {n} messages')
    print(f'write              {n / best:,.0f} msgs/s ({best:.3f} s, best of 3)')
    print(f'file               {size / n:.1f} B/msg ({size / 1e6:.2f} MB)')
    print(f'read (raw)         {n_read / read_s:,.0f} msgs/s')
    print(f'read (decoded)     {n_dec / dec_s:,.0f} msgs/s')


if __name__ == '__main__':
    main()
