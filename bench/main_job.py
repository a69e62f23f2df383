"""The main job (`make run`), step by step, timed, with its outputs checked; or its cost on a fresh clone.

    python bench/main_job.py [--out out] [--duration 30] [--venv .venv]
        runs what `make run` runs (the paper graph recorded, node logs in out/logs, verify, report,
        the two sims), prints where the time went, checks every output (out/paper.mcap,
        out/run.json, out/report/*.png, out/report.json, verify OK, run = sim = report, no node
        compiled a kernel itself), writes out/timings.json; exit 1 on any failed step or missing
        output (the step's own status is printed).

    python bench/main_job.py --fresh-clone [--duration 30] [--runs 2] [--hog]
        `git clone` of this checkout's HEAD into a temporary directory (an empty numba cache, as on
        a new machine), then `make setup` timed in its two parts (venv install, kernel compile), then
        `make run` --runs times; prints the table and checks the targets: a fresh clone's first
        `make run` <= 4 min in all, venv included; a second <= 2 min; step 0 within 10 s of `run`
        starting. ``--hog``: one busy loop (`sh -c 'while :; do :; done'`) beside it the whole time.

Stdlib only (it times the setup that installs everything else). Figures vary with the machine
and its load: compare them within one run; README gives one run's figures and its command.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
METRICS = ('id', 'pos_err_max_settled', 'pos_err_rms_settled', 'rot_err_max_settled', 'vel_err_rms_settled',
           'u_max', 'diverged')
TARGETS = {'fresh_make_run_s': 240.0, 'second_make_run_s': 120.0, 'startup_s': 10.0}
FIGURES = ('disturbances', 'rotation_angles', 'positions', 'tracking_errors', 'velocity_error', 'control_input')


class StepFailed(Exception):
    pass


def _env() -> dict:
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')    # DDS stays on this host
    return env


def timed(label: str, argv: list[str], times: dict, stdout=None, cwd=ROOT, quiet=False) -> float:
    """Run one step; its wall time in ``times[label]``; StepFailed (with its status) if it fails."""
    if not quiet:
        print(f'main job: {label} ...', file=sys.stderr, flush=True)
    t0 = time.monotonic()
    out = open(stdout, 'w') if stdout else None
    try:
        rc = subprocess.call(argv, cwd=cwd, env=_env(), stdout=out, stdin=subprocess.DEVNULL)
    finally:
        if out:
            out.close()
    times[label] = round(time.monotonic() - t0, 1)
    if rc != 0:
        raise StepFailed(f'{label} failed with exit status {rc}: {" ".join(argv)}')
    return times[label]


def timed_all(steps: list, times: dict, jobs: int, cwd=ROOT, quiet=False) -> None:
    """Run independent steps ``(label, argv, stdout file)``, at most ``jobs`` at once; each one's wall
    time in ``times[label]``; StepFailed naming the first that failed (after all have ended)."""
    queue, running, failed = list(steps), {}, []
    while queue or running:
        while queue and len(running) < jobs:
            label, argv, stdout = queue.pop(0)
            if not quiet:
                print(f'main job: {label} ...', file=sys.stderr, flush=True)
            out = open(stdout, 'w') if stdout else None
            p = subprocess.Popen(argv, cwd=cwd, env=_env(), stdout=out, stdin=subprocess.DEVNULL)
            running[p] = (label, argv, out, time.monotonic())
        for p in list(running):
            if p.poll() is not None:
                label, argv, out, t0 = running.pop(p)
                times[label] = round(time.monotonic() - t0, 1)
                if out:
                    out.close()
                if p.returncode != 0:
                    failed.append(f'{label} failed with exit status {p.returncode}: {" ".join(argv)}')
        time.sleep(0.05)
    if failed:
        raise StepFailed(failed[0])


def _agents(obj: dict) -> list[dict]:
    return [{k: a.get(k) for k in METRICS} for a in obj.get('agents', [])]


def check_outputs(out: str) -> list[str]:
    """What is missing or unequal among the main job's outputs (empty: all there, run = sim = report)."""
    problems = []
    for name in ('paper.mcap', 'run.json', 'sim.json', 'sim_robust.json', 'report.json'):
        p = os.path.join(out, name)
        if not os.path.isfile(p) or os.path.getsize(p) == 0:
            problems.append(f'{p} is missing or empty')
    for log in glob.glob(os.path.join(out, 'logs', '*.err')):
        with open(log, errors='replace') as f:
            if 'compiling kernels' in f.read():
                problems.append(f'{log}: the node compiled kernels itself (run should have, before it started)')
    pngs = glob.glob(os.path.join(out, 'report', '*.png'))
    if len(pngs) < len(FIGURES):
        problems.append(f'{out}/report/ has {len(pngs)} figures, expected {len(FIGURES)}')
    if problems:
        return problems
    docs = {}
    for name in ('run', 'sim', 'report'):
        try:
            with open(os.path.join(out, f'{name}.json')) as f:
                docs[name] = json.load(f)
        except ValueError as exc:
            problems.append(f'{out}/{name}.json is not JSON: {exc}')
    if problems:
        return problems
    run, sim, rep = (_agents(docs[k]) for k in ('run', 'sim', 'report'))
    if run != sim:
        problems.append(f'run != sim: {run} vs {sim}')
    if run != rep:
        problems.append(f'run != report: {run} vs {rep}')
    return problems


def main_job(out: str, duration: float, venv: str, quiet: bool = False) -> dict:
    """`make run`'s steps, timed; returns the timings (and the run's own start-up figures)."""
    bin_ = os.path.join(venv, 'bin')
    cli = os.path.join(bin_, 'geonn-ros')
    cfg, rcfg = os.path.join('config', 'paper.yaml'), os.path.join('config', 'robust.yaml')
    os.makedirs(out, exist_ok=True)
    d = ['--duration', f'{duration:g}']
    times: dict = {}
    t0 = time.monotonic()
    shutil.rmtree(f'{out}/logs', ignore_errors=True)
    timed('run (the graph, recorded)', [cli, 'run', '--config', cfg, *d, '--record', f'{out}/paper.mcap',
                                        '--overwrite', '--json', '--log-dir', f'{out}/logs'], times,
          stdout=f'{out}/run.json', quiet=quiet)
    t1 = time.monotonic()
    # independent of each other: as many at once as there are cores (each is one process)
    timed_all([('verify', [cli, 'verify', f'{out}/paper.mcap'], None),
               ('report', [cli, 'report', f'{out}/paper.mcap', '--out', f'{out}/report', '--json'],
                f'{out}/report.json'),
               ('sim (paper)', [cli, 'sim', '--config', cfg, *d, '--json', '--quiet'], f'{out}/sim.json'),
               ('sim (robust)', [cli, 'sim', '--config', rcfg, *d, '--json', '--quiet'], f'{out}/sim_robust.json')],
              times, jobs=max(1, min(4, os.cpu_count() or 1)), quiet=quiet)
    times[f'verify + report + sims ({max(1, min(4, os.cpu_count() or 1))} at once)'] = round(time.monotonic() - t1, 1)
    times['total'] = round(time.monotonic() - t0, 1)
    with open(f'{out}/run.json') as f:
        run = json.load(f)
    times['run: start-up to step 0'] = run.get('startup_s')
    times['run: kernel compile (0: all cached)'] = run.get('compile_s')
    times['run: graph stepping'] = run.get('wall_s')
    times['run: real-time factor'] = run.get('realtime_factor')
    return times


def print_table(rows: dict, stream=sys.stderr) -> None:
    width = max(len(k) for k in rows)
    for k, v in rows.items():
        unit = 'x' if 'factor' in k else ' s'
        print(f'  {k.ljust(width)}  {v if v is not None else "-"}{unit if v is not None else ""}', file=stream)


def fresh_clone(duration: float, runs: int, hog: bool) -> int:
    tmp = tempfile.mkdtemp(prefix='geonn_fresh_')
    clone = os.path.join(tmp, 'geonn_ros')
    hog_p = subprocess.Popen(['sh', '-c', 'while :; do :; done'], start_new_session=True) if hog else None
    rows: dict = {}
    try:
        subprocess.check_call(['git', 'clone', '-q', ROOT, clone])
        py = sys.executable
        t_all = time.monotonic()
        timed('venv install', ['sh', '-c', f'({py} -m venv .venv && .venv/bin/python -m pip install -q -U pip && '
                               ".venv/bin/python -m pip install -q -e '.[ros,test,fast,live]') > pip.log 2>&1"],
              rows, cwd=clone)
        timed('kernel compile (cold)', ['.venv/bin/geonn-ros', 'compile', '--quiet'], rows, cwd=clone)
        subprocess.check_call(['touch', os.path.join(clone, '.venv', '.installed')])   # what make setup ends with
        timed('kernel compile (warm: load only)', ['.venv/bin/geonn-ros', 'compile', '--quiet'], rows, cwd=clone)
        for k in range(runs):
            label = 'make run (first)' if k == 0 else f'make run ({k + 1})'
            timed(label, ['make', 'run', f'DURATION={duration:g}'], rows, cwd=clone,
                  stdout=os.path.join(tmp, f'make_run_{k}.out'))
            if k == 0:
                rows['fresh clone to outputs (venv + compile + make run)'] = round(time.monotonic() - t_all, 1)
                with open(os.path.join(clone, 'out', 'timings.json')) as f:
                    steps = json.load(f)
                rows.update({f'  {k2}': v for k2, v in steps.items()})
        missing = check_outputs(os.path.join(clone, 'out'))
    finally:
        if hog_p is not None:
            os.killpg(hog_p.pid, signal.SIGKILL)
            hog_p.wait()
    head = subprocess.check_output(['git', 'rev-parse', '--short', 'HEAD'], cwd=ROOT, text=True).strip()
    print(f'fresh clone of {ROOT} at {head}, DURATION={duration:g}{", one busy loop beside it" if hog else ""}:',
          file=sys.stderr)
    print_table(rows)
    verdict = []
    first = rows.get('fresh clone to outputs (venv + compile + make run)')
    if first is not None:
        verdict.append(('fresh clone make run (venv included)', first, TARGETS['fresh_make_run_s']))
    if 'make run (2)' in rows:
        verdict.append(('second make run', rows['make run (2)'], TARGETS['second_make_run_s']))
    if rows.get('  run: start-up to step 0') is not None:
        verdict.append(('run start-up to step 0 (warm)', rows['  run: start-up to step 0'], TARGETS['startup_s']))
    for what, got, want in verdict:
        verdict_text = 'met' if got <= want else f'MISSED by {got - want:.0f} s'
        print(f'target {what}: {got:.0f} s (<= {want:.0f} s: {verdict_text})', file=sys.stderr)
    for m in missing:
        print(f'missing: {m}', file=sys.stderr)
    shutil.rmtree(tmp, ignore_errors=True)
    return 1 if missing else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n', 1)[0])
    ap.add_argument('--out', default='out')
    ap.add_argument('--duration', type=float, default=30.0, help='sim time of the graph and the sims [s]')
    ap.add_argument('--venv', default=os.path.join(ROOT, '.venv'))
    ap.add_argument('--fresh-clone', action='store_true')
    ap.add_argument('--runs', type=int, default=2, help='with --fresh-clone: make run this many times')
    ap.add_argument('--hog', action='store_true', help='with --fresh-clone: a busy loop beside it')
    args = ap.parse_args(argv)
    if args.fresh_clone:
        try:
            return fresh_clone(args.duration, args.runs, args.hog)
        except StepFailed as exc:
            print(f'main job: error: {exc}', file=sys.stderr)
            return 1
    try:
        times = main_job(args.out, args.duration, args.venv)
    except StepFailed as exc:
        print(f'main job: error: {exc}', file=sys.stderr)
        return 1
    with open(os.path.join(args.out, 'timings.json'), 'w') as f:
        json.dump(times, f, indent=1)
    print('main job: where the time went:', file=sys.stderr)
    print_table(times)
    problems = check_outputs(args.out)
    for p in problems:
        print(f'main job: error: {p}', file=sys.stderr)
    if problems:
        return 1
    print(f'main job: every output written and checked (verify OK, run = sim = report); {args.out}/timings.json',
          file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
