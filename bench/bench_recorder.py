"""Recorder benchmark: sustained messages/s without loss, and file size per simulated second.

1. Flood: one publisher process sends N messages of each of a few topic kinds (PoseStamped,
   WrenchStamped, Float64MultiArray) at a target rate into the recorder; after SIGINT the file
   must hold all of them. The rate is raised until a message is lost; the best lossless rate is
   reported. The publisher waits for all acks before exiting; a sample dropped in transport is
   only resent while it is still in the publisher's KEEP_LAST history (``--pub-depth``).
2. Paper scenario: ``geonn-ros run --record`` for ``--duration`` simulated seconds: file size per
   simulated second, messages per simulated second, and whether every lockstep topic has exactly
   one message per step.

    .venv/bin/python bench/bench_recorder.py                  # both, ~2 min on 2 vCPUs
    .venv/bin/python bench/bench_recorder.py --parts flood --rates 2000 5000 10000
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from geonn_ros import topics  # noqa: E402
from geonn_ros.bag import BagReader  # noqa: E402
from geonn_ros.graph_spec import GraphSpec, node_argv  # noqa: E402
from geonn_ros.nodes.common import LOCKSTEP_QOS  # noqa: E402
from geonn_ros.ros.launcher import ProcessGroup, ros_env  # noqa: E402
from geonn_ros.run import run_graph  # noqa: E402
from geonn_ros.scenario import load_scenario  # noqa: E402

CONFIG = ROOT / 'config' / 'paper.yaml'
LOCKSTEP_DEPTH = LOCKSTEP_QOS.depth          # what every publisher of the graph uses

PUBLISHER = r'''
import sys, time, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from geometry_msgs.msg import PoseStamped, WrenchStamped
from std_msgs.msg import Float64MultiArray
n, rate, depth = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
rclpy.init()
node = rclpy.create_node('flood', enable_rosout=False)
qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
pubs = [(node.create_publisher(PoseStamped, '/agent_1/pose', qos), PoseStamped()),
        (node.create_publisher(WrenchStamped, '/agent_1/wrench', qos), WrenchStamped()),
        (node.create_publisher(Float64MultiArray, '/agent_1/monitor', qos), Float64MultiArray(data=[0.0] * 20))]
deadline = time.monotonic() + 20
while any(p.get_subscription_count() < 1 for p, _ in pubs) and time.monotonic() < deadline:
    time.sleep(0.02)
t0 = time.monotonic()
for k in range(n):
    for p, m in pubs:
        if hasattr(m, 'header'):
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * 1_000_000, 1_000_000_000)
        else:
            m.data[0] = k * 1e-3
        p.publish(m)
    target = t0 + (k + 1) * len(pubs) / rate
    while time.monotonic() < target:
        pass
wall = time.monotonic() - t0
for p, _ in pubs:
    p.wait_for_all_acked(rclpy.duration.Duration(seconds=10))
print(wall)
'''


def flood(rate: float, n: int, tmp: Path, depth: int = LOCKSTEP_DEPTH) -> dict:
    bag = tmp / f'flood_{int(rate)}.mcap'
    with ProcessGroup(env=ros_env(), log_dir=tmp / 'logs') as group:
        # autostart: the recorder subscribes and writes at once; the publisher waits for its match
        group.start(f'recorder_{int(rate)}', node_argv('recorder', {'config': str(CONFIG), 'output': str(bag)}))
        pub = group.start(f'flood_{int(rate)}', [sys.executable, '-c', PUBLISHER, str(n), str(rate), str(depth)],
                          stdout='pipe')
        out, _ = pub.communicate(timeout=600)
        wall = float(out.decode().strip().splitlines()[-1])
        time.sleep(0.5)
        group.stop()
    counts = BagReader(bag).message_counts()
    got = sum(counts.get(t, 0) for t in ('/agent_1/pose', '/agent_1/wrench', '/agent_1/monitor'))
    return {'target_rate': rate, 'publisher_depth': depth, 'sent': 3 * n, 'recorded': got, 'lost': 3 * n - got,
            'achieved_rate': round(3 * n / wall, 1)}


def paper(duration: float, tmp: Path) -> dict:
    sc = load_scenario(CONFIG).with_overrides(duration=duration)
    bag = tmp / 'paper.mcap'
    t0 = time.perf_counter()
    summary = run_graph(GraphSpec(sc, str(CONFIG), 'nn', record=str(bag), overrides={'duration': duration}))
    wall = time.perf_counter() - t0
    reader = BagReader(bag)
    counts = reader.message_counts()
    n = round(duration / sc.dt)
    lockstep = [topics.agent(i, k) for i in sc.agent_ids for k in ('pose', 'twist', 'wrench')] + [topics.CLOCK]
    size = bag.stat().st_size
    total = reader.message_count
    return {'duration_s': duration, 'steps': summary['steps'], 'failed': summary['failed'],
            'file_bytes': size, 'bytes_per_sim_s': round(size / duration),
            'messages': total, 'messages_per_sim_s': round(total / duration),
            'messages_per_wall_s': round(total / summary['wall_s']) if summary['wall_s'] else None,
            'realtime_factor': summary['realtime_factor'], 'wall_s_total': round(wall, 1),
            'lockstep_complete': all(counts.get(t) == n for t in lockstep)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--parts', nargs='+', default=['flood', 'paper'], choices=['flood', 'paper'])
    ap.add_argument('--rates', nargs='+', type=float, default=[5000, 10000, 20000, 30000],
                    help='total messages/s offered in the flood')
    ap.add_argument('--seconds', type=float, default=3.0, help='flood length at each rate [s]')
    ap.add_argument('--duration', type=float, default=3.0, help='paper scenario simulated time [s]')
    ap.add_argument('--pub-depth', type=int, default=LOCKSTEP_DEPTH,
                    help=f'flood publisher KEEP_LAST depth (default: the graph\'s LOCKSTEP_QOS, {LOCKSTEP_DEPTH})')
    ap.add_argument('--json', help='write the results here')
    args = ap.parse_args()
    results = {}
    with tempfile.TemporaryDirectory(prefix='bench_recorder_') as d:
        tmp = Path(d)
        if 'flood' in args.parts:
            results['flood'] = []
            for rate in args.rates:
                r = flood(rate, int(rate * args.seconds / 3), tmp, args.pub_depth)
                results['flood'].append(r)
                print(f"flood {r['target_rate']:>8.0f} msg/s offered (publisher depth {args.pub_depth}): "
                      f"achieved {r['achieved_rate']:>8.0f} msg/s, "
                      f"recorded {r['recorded']}/{r['sent']} (lost {r['lost']})", flush=True)
            ok = [r['achieved_rate'] for r in results['flood'] if r['lost'] == 0]
            results['max_lossless_rate'] = max(ok) if ok else None
            print(f"sustained without loss: {results['max_lossless_rate']} msg/s")
        if 'paper' in args.parts:
            r = paper(args.duration, tmp)
            results['paper'] = r
            print(f"paper scenario, {r['duration_s']} s sim: {r['file_bytes'] / 1e6:.2f} MB, "
                  f"{r['bytes_per_sim_s'] / 1e6:.3f} MB per sim s, {r['messages_per_sim_s']} msg per sim s, "
                  f"{r['messages_per_wall_s']} msg per wall s at {r['realtime_factor']}x real time, "
                  f"lockstep complete: {r['lockstep_complete']}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == '__main__':
    main()
