#!/usr/bin/env python3
"""The graph across hosts (`geonn-ros run --hosts`, network namespaces) vs on one host.

Parts (``--parts``):

- ``rtf``: the paper scenario (config/paper.yaml, 3 agents, dt = 1 ms) in lockstep for
  ``--lockstep-duration`` sim seconds, one host and across hosts, alternately ``--repeats``
  times. The real-time factor is the plant's own (steps x dt over the wall time of its steps).
- ``latency``: config/realtime.yaml (robust law, 5 ms control period) with ``--realtime`` for
  ``--realtime-duration`` s, recorded (the recorder on a host of its own with ``--hosts``). Per
  agent and wrench: the wrench's receive time at the recorder (its log time, system clock)
  minus the stamp of the newest own pose stamped at or before the wrench's stamp (the state the
  agent acted on; the plant stamps a state with its publish grid time). So it covers the pose's
  trip plant -> agent, the agent's wait and compute, and the wrench's trip agent -> recorder: two
  link crossings across hosts. All namespaces share this machine's clock, so the difference is
  exact. The first second is left out. The agents' own figures (receipt of the state -> wrench
  publish, ``latency_p50/p99_ms``; the state's age when acted on, ``state_age_p50/p99_ms``)
  are printed next to it.

DDS: on one host as `geonn-ros run` (LOCALHOST, shared memory); across hosts UDPv4 over the
veth links (docs/DESIGN.md 7.10). Needs root for ``--hosts``.

Usage: ``.venv/bin/python bench/bench_hosts.py [--parts rtf,latency] [--repeats 2] [--json OUT]``
"""
from __future__ import annotations

import argparse
import bisect
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from geonn_ros.bag import open_bag  # noqa: E402
from geonn_ros.bag.common import cdr_leading_stamp_ns  # noqa: E402
from geonn_ros.ros.netns import unavailable  # noqa: E402

CLI = [sys.executable, '-m', 'geonn_ros.cli']


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


def run(args: list[str], timeout: float = 600) -> dict:
    res = subprocess.run([*CLI, 'run', *args, '--json', '--quiet'], capture_output=True, text=True, timeout=timeout,
                         cwd=ROOT, env={**os.environ, 'PYTHONPATH': str(ROOT)})
    if res.returncode not in (0, 3):
        raise SystemExit(f'bench_hosts: geonn-ros run {" ".join(args)} exited {res.returncode}:\n{res.stderr.strip()}')
    out = json.loads(res.stdout)
    out['exit'] = res.returncode
    return out


def bench_rtf(duration: float, repeats: int) -> dict:
    res = {'one_host': [], 'hosts': []}
    for _ in range(repeats):
        for mode in ('one_host', 'hosts'):
            out = run(['--config', 'config/paper.yaml', '--duration', str(duration),
                       *(['--hosts'] if mode == 'hosts' else [])])
            res[mode].append(out['realtime_factor'])
            print(f'rtf {mode:8s}: {out["realtime_factor"]:.3f}x real time ({out["steps"]} steps, '
                  f'wall {out["wall_s"]:.1f} s, exit {out["exit"]})', flush=True)
    return res


def recorded_latency_ms(path: Path, ids, skip_s: float = 1.0) -> dict:
    """Agent id -> [wrench log time - stamp of the newest own pose stamped <= the wrench's stamp] in ms."""
    reader, _ = open_bag(str(path))
    poses = {i: [] for i in ids}
    wrenches = {i: [] for i in ids}
    topics = [f'/agent_{i}/{k}' for i in ids for k in ('pose', 'wrench')]
    try:
        for m in reader.messages(topics):
            i = int(m.topic.split('/')[1].split('_')[1])
            stamp = cdr_leading_stamp_ns(m.data)
            if stamp is None:
                continue
            (poses if m.topic.endswith('/pose') else wrenches)[i].append((stamp, m.log_time_ns))
    finally:
        reader.close()
    out = {}
    for i in ids:
        stamps = sorted(s for s, _ in poses[i])
        if not stamps:
            out[i] = []
            continue
        t0 = stamps[0] + int(skip_s * 1e9)
        lat = []
        for s_w, log_w in wrenches[i]:
            k = bisect.bisect_right(stamps, s_w) - 1
            if k >= 0 and stamps[k] >= t0:
                lat.append((log_w - stamps[k]) / 1e6)
        out[i] = lat
    return out


def bench_latency(duration: float, tmp: Path) -> dict:
    res = {}
    for mode in ('one_host', 'hosts'):
        rec = tmp / f'{mode}.mcap'
        out = run(['--config', 'config/realtime.yaml', '--realtime', '--duration', str(duration), '--record', str(rec),
                   '--overwrite', *(['--hosts'] if mode == 'hosts' else [])])
        ids = [a['id'] for a in out['agents']]
        lat = recorded_latency_ms(rec, ids)
        everything = [x for i in ids for x in lat[i]]
        entry = {'p50_ms': pct(everything, 50), 'p99_ms': pct(everything, 99), 'max_ms': max(everything),
                 'samples': len(everything), 'exit': out['exit'],
                 'agents': {a['id']: {k: a.get(k) for k in ('latency_p50_ms', 'latency_p99_ms', 'state_age_p50_ms',
                                                            'state_age_p99_ms', 'missed_deadlines',
                                                            'pos_err_max_settled')} for a in out['agents']}}
        res[mode] = entry
        print(f'latency {mode:8s}: pose -> wrench at the recorder p50 {entry["p50_ms"]:.3f} ms, '
              f'p99 {entry["p99_ms"]:.3f} ms, max {entry["max_ms"]:.2f} ms ({entry["samples"]} wrenches, '
              f'exit {out["exit"]})', flush=True)
        for i, a in entry['agents'].items():
            print(f'   agent {i}: in the agent p50 / p99 {a["latency_p50_ms"]} / {a["latency_p99_ms"]} ms, state age '
                  f'p50 / p99 {a["state_age_p50_ms"]} / {a["state_age_p99_ms"]} ms, missed deadlines '
                  f'{a["missed_deadlines"]}', flush=True)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--parts', default='rtf,latency', help='comma-separated: rtf, latency')
    ap.add_argument('--lockstep-duration', type=float, default=2.0, help='rtf: sim seconds per run')
    ap.add_argument('--repeats', type=int, default=2, help='rtf: runs per mode')
    ap.add_argument('--realtime-duration', type=float, default=6.0, help='latency: seconds per run')
    ap.add_argument('--json', help='write the figures here')
    args = ap.parse_args()
    reason = unavailable()
    if reason:
        print(f'bench_hosts: {reason}', file=sys.stderr)
        return 2
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    parts = args.parts.split(',')
    out = {}
    with tempfile.TemporaryDirectory(prefix='bench_hosts_') as tmp:
        if 'rtf' in parts:
            out['rtf'] = bench_rtf(args.lockstep_duration, args.repeats)
        if 'latency' in parts:
            out['latency'] = bench_latency(args.realtime_duration, Path(tmp))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
