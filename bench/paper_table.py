"""The README metrics table: the paper scenario (30 s) for nn / pd / oracle over seeds, and nn at 0.5 ms.

    .venv/bin/python bench/paper_table.py [--seeds 0 1 2 3 4]

Each row is `geonn-ros sim --config config/paper.yaml --controller C --seed S [--dt DT] --json`,
run in-process; the figures are the worst agent of the team (max over agents).
"""
from __future__ import annotations

import argparse
import os

from geonn_ros.scenario import load_scenario
from geonn_ros.sim import simulate

CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'config', 'paper.yaml')


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2, 3, 4])
    args = ap.parse_args()
    sc = load_scenario(CONFIG)
    print('| controller | dt [ms] | seed | max pos err [m] | RMS pos err [m] | max rot err [rad] | RMS vel err [m/s] '
          '| max abs u | diverged |')
    print('|---|---|---|---|---|---|---|---|---|')
    for name, dt in (('nn', 0.001), ('nn', 0.0005), ('oracle', 0.001), ('pd', 0.001)):
        for seed in args.seeds:
            r = simulate(sc.with_overrides(seed=seed, dt=dt), name)
            a = r.agents

            def worst(k):
                vals = [x[k] for x in a]
                return max(vals) if None not in vals else None
            print(f"| {name} | {dt * 1e3:g} | {seed} | {worst('pos_err_max_settled'):.4f} | "
                  f"{worst('pos_err_rms_settled'):.4f} | {worst('rot_err_max_settled'):.4f} | "
                  f"{worst('vel_err_rms_settled'):.4f} | {worst('u_max'):.1f} | {any(x['diverged'] for x in a)} |",
                  flush=True)


if __name__ == '__main__':
    main()
