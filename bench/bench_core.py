"""Core performance figures (issue: 1 kHz-capable controller step, simulator far faster than real time).

Prints, in one run on this machine:
  1. controller step time (median / p99 [us]) for the paper sizes (42-50-6), nn and pd, batch of one;
  2. the in-process paper scenario (3 agents + leader, 30 s at 1 ms): wall time, real-time factor;
  3. scaling over generated teams (Scenario.generated: slots on a 5 m lattice) N = 3, 10, 30, 100,
     300, 1000: real-time factor, cost per agent-step, peak memory (each N in a fresh process so
     peaks do not mix; above 100 agents the simulated time shrinks as 100 / N, so each cell takes
     about the same wall time).

    .venv/bin/python bench/bench_core.py [--quick] [--only-scaling] [--agents 3 10 ...] [--config F]
        [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.join(ROOT, 'config', 'paper.yaml')


def cpu_model() -> str:
    try:
        for line in open('/proc/cpuinfo'):
            if line.startswith('model name'):
                return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or 'unknown'


def step_times(controller: str, n: int = 5000, backend: str = 'auto'):
    from geonn_ros.controller import NNController
    from geonn_ros.groups import SE3
    from geonn_ros.scenario import load_scenario
    from geonn_ros.sim import make_controller
    sc = load_scenario(CONFIG)
    if controller == 'nn':
        ctrl = NNController(SE3, sc.error_function(), sc.gains, sc.nn, sc.dt, sc.initial_V(1)[None], backend=backend)
    else:
        ctrl = make_controller(controller, sc, [1])
    rng = np.random.default_rng(0)
    g, gd = SE3.exp(0.2 * rng.normal(size=(1, 6))), SE3.exp(0.2 * rng.normal(size=(1, 6)))
    xi, xd, dxd = 0.2 * rng.normal(size=(3, 1, 6))
    for _ in range(200):
        ctrl.step(0.0, g, xi, gd, xd, dxd)
    ts = np.empty(n)
    for k in range(n):
        t0 = time.perf_counter()
        ctrl.step(0.0, g, xi, gd, xd, dxd)
        ts[k] = time.perf_counter() - t0
    return float(np.median(ts) * 1e6), float(np.percentile(ts, 99) * 1e6)


def closed_loop(agents: int | None, duration: float, config: str = CONFIG):
    """One in-process run in a child process: wall, real-time factor, peak RSS."""
    code = f'''
import json, resource, time
from geonn_ros.scenario import load_scenario
from geonn_ros.sim import simulate
sc = load_scenario({config!r}).with_overrides(duration={duration})
if {agents!r} is not None:
    sc = sc.generated({agents!r})
simulate(sc.with_overrides(duration=0.01), 'nn')            # compiled kernels warm
r = simulate(sc, 'nn')
print(json.dumps({{'agents': len(sc.agents), 'wall_s': r.wall_s, 'rtf': r.steps * sc.dt / r.wall_s,
                  'steps': r.steps, 'peak_rss_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  'diverged': any(a['diverged'] for a in r.agents)}}))
'''
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true', help='shorter runs (scaling at 3 s of sim time)')
    ap.add_argument('--json', help='also write the figures here')
    ap.add_argument('--agents', type=int, nargs='+', default=[3, 10, 30, 100, 300, 1000],
                    help='team sizes of part 3 (default: %(default)s)')
    ap.add_argument('--config', default=CONFIG, help='scenario of parts 2 and 3 (default: config/paper.yaml)')
    ap.add_argument('--only-scaling', action='store_true', help='part 3 alone')
    args = ap.parse_args()
    if any(n < 1 for n in args.agents):
        ap.error(f'--agents: team sizes must be at least 1, not {min(args.agents)}')
    from geonn_ros import backend as be
    res = {'machine': {'cpu': cpu_model(), 'cores': os.cpu_count(), 'python': platform.python_version(),
                       'numba': be.compiled()}}
    print(f"machine: {res['machine']['cpu']}, {res['machine']['cores']} cores, Python {res['machine']['python']}, "
          f"compiled kernels: {'yes' if be.compiled() else 'no (numpy reference)'}")
    if not args.only_scaling:
        print('\n1. controller step, one agent, 42-50-6 [us]       median      p99')
        for name, backend in (('nn', 'auto'), ('nn', 'numpy'), ('pd', 'auto')):
            if name == 'nn' and backend == 'auto' and not be.compiled():
                continue
            med, p99 = step_times(name, backend=backend)
            label = f'{name} ({"compiled" if name == "nn" and backend == "auto" else "numpy"})'
            res[f'step_{name}_{backend}'] = {'median_us': med, 'p99_us': p99}
            print(f'   {label:<40} {med:9.1f} {p99:9.1f}')
        print(f'\n2. {os.path.relpath(args.config, ROOT)} in-process (its team + leader, 30 s at its period)')
        r = closed_loop(None, 30.0, args.config)
        res['paper'] = r
        print(f"   wall {r['wall_s']:.2f} s   real-time factor {r['rtf']:.1f}x   peak RSS {r['peak_rss_mb']:.0f} MB")
    dur = 3.0 if args.quick else 10.0
    print(f'\n3. scaling, generated teams of {os.path.relpath(args.config, ROOT)} ({dur:g} s of sim time, '
          f'{dur:g} x 100 / N above 100 agents)')
    print('   agents   sim [s]   wall [s]   real-time factor   us per agent-step   peak RSS [MB]')
    res['scaling'] = []
    for n in args.agents:
        sim_s = dur if n <= 100 else round(dur * 100 / n, 3)
        r = closed_loop(n, sim_s, args.config)
        r['sim_s'] = sim_s
        r['us_per_agent_step'] = r['wall_s'] / r['steps'] / n * 1e6
        res['scaling'].append(r)
        print(f"   {n:6d} {sim_s:9.2f} {r['wall_s']:10.2f} {r['rtf']:18.2f} {r['us_per_agent_step']:19.1f} "
              f"{r['peak_rss_mb']:15.0f}" + ('   DIVERGED' if r['diverged'] else ''))
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(res, f, indent=1)


if __name__ == '__main__':
    main()
