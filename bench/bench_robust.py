"""Robustness bench (issue 12): the stress suite config/stress/ x controller x control period.

    .venv/bin/python bench/bench_robust.py [--seeds 0 1 2 3 4] [--duration 30] [--cases heavy dt_5ms ...]
        [--controllers paper robust pd oracle] [--dt 0.001 0.002 ...] [--jobs 1] [--no-batch] [--json out.json]
        [--plot out.png]

Each run is `geonn-ros sim --config config/stress/<case>.yaml --controller C --seed S --json`, in
process (geonn_ros.sim.simulate); controllers `paper` and `robust` are `nn` with `nn.variant`
paper / robust (a robust row is skipped, with a line on stderr, while the loader does not know
`nn.variant: robust`). `--dt` sweeps the control period over every chosen case (plant kept at
<= 1 ms: plant_substeps = ceil(dt / 1 ms), u held over the control period); without it each file's
own dt is used (the dt_* files are the paper scenario at 0.25..5 ms).

Prints ONE markdown table: per case, controller and control period, the worst agent of the team
over the seeds (a range lo-hi when several seeds): settled max / RMS position error [m], settled
max rotation error [rad], max |u|, diverged seeds; then the acceptance bounds of issue 12, worst
seed: max <= 0.05 m, RMS <= 0.01 m, u_max <= 3x the oracle's u_max on the same case, dt and seed
("ok", or the factor by which the bound is missed); the worst seed over the oracle's; issue 18's acceptance
(`issue 18`: no seed diverges, max <= 0.05 m and RMS <= 0.01 m or within 2x of the oracle's where the oracle
itself is worse, u_max within the largest per-axis limit on a saturated case). Below the table: RMS at
0.25 ms / RMS at 1 ms (bound 2) and robust vs paper on the paper scenario at 1 ms. Progress goes to stderr.

The runs are batched (geonn_ros.batch.simulate_batch: the runs of one controller and control period
advance as one team, one compiled call per step; the same figures as one simulate() each, test_batch);
``--no-batch`` runs one simulate() per run, the old way. With ``--dt`` the dt_* files are one scenario:
it runs once (a line on stderr). The full table, every case x controller x 1, 5, 10 ms x seeds 0-4:

    .venv/bin/python bench/bench_robust.py --dt 0.001 0.005 0.01 --json out/bench_robust.json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

# The compiled kernels' threaded drivers (16+ agents, a batch of runs is that) spin on a shared 2-core host:
# a batch of 75 runs took 16.5 s on them against 5.4 s on one thread (measured here, load average 4-5).
# Set when run as a script (before geonn_ros is imported), not on import: a test importing this module
# must not change the environment of every process the test session starts after it.
if __name__ == '__main__':
    os.environ.setdefault('GEONN_ROS_PARALLEL', '0')
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STRESS = os.path.join(ROOT, 'config', 'stress')
CONTROLLERS = ('paper', 'robust', 'adaptive', 'pd', 'oracle')
NN_VARIANTS = ('paper', 'robust', 'adaptive')
BOUND_MAX, BOUND_RMS, BOUND_U = 0.05, 0.01, 3.0          # issue 12, item 5
PLANT_STEP = 0.001                                        # [s] the plant is integrated at <= this


def die(msg: str):
    print(f'bench_robust: error: {msg}', file=sys.stderr)
    sys.exit(2)


def case_path(name: str) -> str:
    """A case is a file of config/stress (by stem) or the path of any scenario file."""
    if os.path.isfile(name):
        return os.path.abspath(name)
    p = os.path.join(STRESS, name if name.endswith('.yaml') else name + '.yaml')
    if not os.path.isfile(p):
        known = ', '.join(sorted(f[:-5] for f in os.listdir(STRESS) if f.endswith('.yaml')))
        die(f'unknown case {name!r} (cases: {known}, or a scenario file path)')
    return p


def case_label(path: str) -> str:
    """dt_* files are the paper scenario at another control period: their label is `paper`."""
    stem = os.path.splitext(os.path.basename(path))[0]
    return 'paper' if stem.startswith('dt_') else stem


def base_scenario(path: str, controller: str):
    """The scenario of ``path`` for ``controller``; (None, why) for a controller this tree cannot run.

    paper / robust set `nn.variant`; a loader that does not know the key yet (it is ignored, or
    rejected as unknown) runs today's law, which *is* `paper`, and cannot run `robust`.
    """
    from geonn_ros.scenario import ConfigError, load_scenario, scenario_from_params
    sc = load_scenario(path)
    if controller not in NN_VARIANTS:
        return sc, None
    try:
        out = scenario_from_params({**sc.params, 'nn.variant': controller}, source=sc.source)
    except ConfigError as exc:
        out, why = None, str(exc)
    else:
        why = None if getattr(out.nn, 'variant', None) == controller else 'the loader ignores `nn.variant`'
    if why is None:
        return out, None
    if controller == 'paper':
        return sc, None                                   # no variants yet: the one law there is
    return None, why


def job_scenario(job: dict):
    """The scenario of one run: the case's for its controller, with the run's seed, duration and control period."""
    sc, why = base_scenario(job['path'], job['controller'])
    if sc is None:
        raise RuntimeError(why)
    sc = sc.with_overrides(seed=job['seed'], duration=job['duration'])
    return sc if job['dt'] is None else job_scenario_of(sc, job['dt'])


def sim_name(controller: str) -> str:
    return 'nn' if controller in NN_VARIANTS else controller


def run_out(job: dict, sc, res) -> dict:
    """The docs/DESIGN.md section 8 object of one run plus what the bench needs."""
    out = res.summary()
    lim = sc.realism.u_limit
    out.update(case=job['case'], file=os.path.relpath(job['path'], ROOT), bench_controller=job['controller'],
               substeps=sc.substeps, steps=res.steps, worst=worst_agent(out['agents']),
               u_limit=[float(x) for x in lim] if sc.realism.saturated else None)
    return out


def run_one(job: dict) -> dict:
    """One `geonn-ros sim --json` run (geonn_ros.sim.simulate)."""
    from geonn_ros.progress import Progress
    from geonn_ros.sim import simulate
    sc = job_scenario(job)
    prog = Progress(f"  {job['case']} {job['controller']} dt {sc.dt * 1e3:g} ms seed {job['seed']}",
                    enabled=job.get('progress', False), delay_s=10.0)
    return run_out(job, sc, simulate(sc, sim_name(job['controller']), progress=prog))


def run_batch(jobs: list) -> list:
    """The runs of one controller (any cases, seeds, periods) by geonn_ros.batch.simulate_batch: the runs that
    share a control period, plant step and law advance together, one compiled call per step (same figures)."""
    from geonn_ros.batch import simulate_batch
    from geonn_ros.progress import Progress
    scs = [job_scenario(j) for j in jobs]
    c = jobs[0]['controller']
    prog = Progress(f'  {c}: {len(jobs)} runs batched', enabled=jobs[0].get('progress', False), delay_s=10.0)
    res = simulate_batch(scs, sim_name(c), progress=prog,
                         log=lambda line: print(f'bench_robust: {line}', file=sys.stderr, flush=True))
    return [run_out(j, sc, r) for j, sc, r in zip(jobs, scs, res)]


def worst_agent(agents: list) -> dict:
    """Max over the team of each figure (None if an agent has none: no settled window)."""
    out = {}
    for k in ('pos_err_max_settled', 'pos_err_rms_settled', 'rot_err_max_settled', 'u_max'):
        vals = [a[k] for a in agents]
        out[k] = None if any(v is None for v in vals) else max(vals)
    out['diverged'] = any(a['diverged'] for a in agents)
    fires = [a.get('guard_fires') for a in agents]
    out['guard_fires'] = None if any(f is None for f in fires) else sum(fires)   # adaptive only: eq. r2-g
    return out


# --- the table ----------------------------------------------------------------------------

def fmt_range(vals, digits=3):
    vals = [v for v in vals if v is not None]
    if not vals:
        return '—'
    lo, hi = min(vals), max(vals)
    f = (lambda x: f'{x:.{digits}g}')
    return f(hi) if f(lo) == f(hi) else f'{f(lo)}–{f(hi)}'


def bound_cell(ratios):
    """'ok' if every ratio (value / bound) is <= 1, else the worst factor by which it is missed.

    A ratio None is a diverged seed, NaN a seed without figures (no settled window).
    """
    if not ratios:
        return '—'
    if any(r is None for r in ratios):
        return 'miss (div)'
    if any(math.isnan(r) for r in ratios):
        return 'n/a'                                      # no settled window (duration <= settle_time)
    worst = max(ratios)
    return 'ok' if worst <= 1.0 else (f'{worst:.3g}x' if worst < 10 else f'{worst:.0f}x')


def group_rows(runs):
    rows = {}
    for r in runs:
        rows.setdefault((r['case'], r['bench_controller'], r['dt']), []).append(r)
    return rows


def acceptance(rows, key, oracle):
    """The three bound cells of one row; a diverged seed misses every bound."""
    runs = rows[key]
    case, _, dt = key

    def ratio(r, k, bound):
        w = r['worst']
        return None if w['diverged'] else math.nan if w[k] is None else w[k] / bound
    mx = [ratio(r, 'pos_err_max_settled', BOUND_MAX) for r in runs]
    rms = [ratio(r, 'pos_err_rms_settled', BOUND_RMS) for r in runs]
    u = []
    for r in runs:
        o = oracle.get((case, dt, r['seed']))
        if o is None or o['worst']['u_max'] is None:
            continue
        u.append(None if r['worst']['diverged'] else r['worst']['u_max'] / (BOUND_U * o['worst']['u_max']))
    return bound_cell(mx), bound_cell(rms), bound_cell(u) if u else 'no oracle'


def issue18_cell(runs, oracle):
    """Issue 18's acceptance on one row, worst seed: no seed diverges; settled max <= 0.05 m and RMS <= 0.01 m,
    or within 2x of the oracle's (same case, dt and seed) where the oracle itself is worse than that; on a
    saturated case the command's u_max within the largest per-axis limit (the JSON keeps max |u| over the axes:
    a necessary condition; test_adaptive checks every axis). 'ok', or what is missed and by which factor."""
    if any(r['worst']['diverged'] for r in runs):
        return 'miss (div)'
    misses = []
    for k, bound, label in (('pos_err_max_settled', BOUND_MAX, 'max'), ('pos_err_rms_settled', BOUND_RMS, 'RMS')):
        ratios = []
        for r in runs:
            v = r['worst'][k]
            if v is None:
                return 'n/a'                              # no settled window
            o = oracle.get((r['case'], r['dt'], r['seed']))
            ov = None if o is None or o['worst']['diverged'] else o['worst'][k]
            ratios.append(v / (2.0 * ov if ov is not None and ov > bound else bound))
        if max(ratios) > 1.0:
            misses.append(f'{label} {max(ratios):.3g}x')
    sat = [r for r in runs if r.get('u_limit')]
    if sat:
        u = max(math.inf if r['worst']['u_max'] is None else r['worst']['u_max'] / max(r['u_limit']) for r in sat)
        if u > 1.0:
            misses.append(f'u {u:.3g}x limit')
    return ', '.join(misses) if misses else 'ok'


def vs_oracle(runs, oracle):
    """Worst seed's settled max and RMS over the oracle's on the same case, dt and seed ('—' without oracle)."""
    out = []
    for k in ('pos_err_max_settled', 'pos_err_rms_settled'):
        ratios = []
        for r in runs:
            o = oracle.get((r['case'], r['dt'], r['seed']))
            if o is None or o['worst'][k] is None or not o['worst'][k]:
                continue
            w = r['worst']
            ratios.append(math.inf if w['diverged'] or w[k] is None else w[k] / o['worst'][k])
        out.append('—' if not ratios else 'div' if math.isinf(max(ratios)) else f'{max(ratios):.2g}x')
    return ', '.join(out)


def case_order(case):
    return (case != 'paper', case)


def print_table(runs, controllers, out=None):
    out = out or sys.stdout
    rows = group_rows(runs)
    oracle = {(r['case'], r['dt'], r['seed']): r for r in runs if r['bench_controller'] == 'oracle'}
    rank = {c: i for i, c in enumerate(controllers)}
    keys = sorted(rows, key=lambda k: (case_order(k[0]), rank[k[1]], k[2]))
    seeds = sorted({r['seed'] for r in runs})
    print(f"seeds {','.join(map(str, seeds))}; duration {runs[0]['duration']:g} s; worst agent, settled window "
          f"(t >= settle_time); ranges are lo–hi over seeds; bounds: worst seed", file=out)
    print('| case | controller | dt [ms] | max [m] | RMS [m] | rot max [rad] | u_max | diverged | guard fires '
          '| max ≤ 0.05 | RMS ≤ 0.01 | u ≤ 3x oracle | vs oracle (max, RMS) | issue 18 |', file=out)
    print('|---|---|---|---|---|---|---|---|---|---|---|---|---|---|', file=out)
    for key in keys:
        case, ctrl, dt = key
        rs = rows[key]
        w = [r['worst'] for r in rs if not r['worst']['diverged']]
        ndiv = sum(r['worst']['diverged'] for r in rs)
        mx, rms, u = acceptance(rows, key, oracle)
        fires = [r['worst'].get('guard_fires') for r in rs]
        fires = '—' if any(f is None for f in fires) else fmt_range(fires)
        print(f"| {case} | {ctrl} | {dt * 1e3:g} | {fmt_range([x['pos_err_max_settled'] for x in w])} "
              f"| {fmt_range([x['pos_err_rms_settled'] for x in w], 2)} "
              f"| {fmt_range([x['rot_err_max_settled'] for x in w], 2)} | {fmt_range([x['u_max'] for x in w])} "
              f"| {ndiv}/{len(rs)} | {fires} | {mx} | {rms} | {u} | {vs_oracle(rs, oracle)} "
              f"| {issue18_cell(rs, oracle)} |", file=out)
    for line in cross_checks(rows):
        print(line, file=out)


def cross_checks(rows):
    """Issue 12 item 5 bounds that compare rows: RMS(0.25 ms) <= 2 RMS(1 ms); robust >= paper at 1 ms."""
    lines = []

    def worst_rms(key):
        rs = rows.get(key)
        if not rs or any(r['worst']['diverged'] or r['worst']['pos_err_rms_settled'] is None for r in rs):
            return None if not rs else math.inf
        return max(r['worst']['pos_err_rms_settled'] for r in rs)
    for ctrl in NN_VARIANTS:
        fine, ref = worst_rms(('paper', ctrl, 0.00025)), worst_rms(('paper', ctrl, 0.001))
        if fine is not None and ref is not None:
            ratio = fine / ref if ref > 0 else math.inf
            lines.append(f'{ctrl}: paper scenario, worst RMS at 0.25 ms / at 1 ms = {ratio:.3g} '
                         f"(bound 2: {'ok' if ratio <= 2 else 'missed'})")
    p, r = rows.get(('paper', 'paper', 0.001)), rows.get(('paper', 'robust', 0.001))
    if p and r:
        def worst(rs, k):
            return max(math.inf if x['worst']['diverged'] or x['worst'][k] is None else x['worst'][k] for x in rs)
        for k, label in (('pos_err_max_settled', 'max'), ('pos_err_rms_settled', 'RMS')):
            a, b = worst(r, k), worst(p, k)
            lines.append(f"robust vs paper, paper scenario at 1 ms, worst {label}: {a:.4g} vs {b:.4g} m "
                         f"({'ok' if a <= b else 'robust is worse'})")
    return ['', *lines] if lines else []


def plot(runs, path):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullLocator
    rows = group_rows(runs)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    diverged = {0: [], 1: []}                              # (dt [ms], colour) drawn at the top once scaled
    dts = set()
    for case in sorted({k[0] for k in rows}, key=case_order):
        for ctrl in NN_VARIANTS:
            keys = sorted(k for k in rows if k[0] == case and k[1] == ctrl)
            if len(keys) < 2:
                continue
            for i, k in enumerate(('pos_err_max_settled', 'pos_err_rms_settled')):
                xs, ys, xd = [], [], []
                for key in keys:
                    dts.add(key[2] * 1e3)
                    rs = rows[key]
                    if any(r['worst']['diverged'] or r['worst'][k] is None for r in rs):
                        xd.append(key[2] * 1e3)
                    else:
                        xs.append(key[2] * 1e3)
                        ys.append(max(r['worst'][k] for r in rs))
                line, = axes[i].plot(xs, ys, 'o-', label=f'{ctrl} ({case} scenario)')
                diverged[i] += [(x, line.get_color()) for x in xd]
    if not dts:
        print('bench_robust: no case with two or more control periods for paper/robust: no plot', file=sys.stderr)
        plt.close(fig)
        return
    for i, (ax, bound, title) in enumerate(zip(axes, (BOUND_MAX, BOUND_RMS), (
            'worst settled max position error [m]', 'worst settled RMS position error [m]'))):
        ax.axhline(bound, color='grey', ls=':', lw=1)
        ax.set_xscale('log')
        ax.set_yscale('log')
        if diverged[i]:
            lim = ax.get_ylim()
            for x, colour in diverged[i]:
                ax.plot([x], [lim[1]], 'x', ms=11, mew=2, color=colour, clip_on=False)
            ax.set_ylim(lim)
            ax.text(0.01, 0.98, 'x on the top edge: diverged', transform=ax.transAxes, va='top', fontsize=7)
        ax.set_xticks(sorted(dts), [f'{d:g}' for d in sorted(dts)])
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xlabel('control period dt [ms]')
        ax.set_title(title, fontsize=10)
        ax.grid(True, alpha=0.3)
    axes[1].legend(fontsize=7)
    seeds = sorted({r['seed'] for r in runs})
    fig.suptitle(f"error vs control period (worst agent, worst of seeds {','.join(map(str, seeds))}; "
                 'dotted: acceptance bound)', fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f'bench_robust: plot written to {path}', file=sys.stderr)


# --- main ---------------------------------------------------------------------------------

def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2, 3, 4])
    ap.add_argument('--duration', type=float, default=30.0, help='simulated time per run [s] (default 30)')
    ap.add_argument('--cases', nargs='+', help='config/stress file stems or scenario paths (default: all of '
                                               'config/stress)')
    ap.add_argument('--controllers', nargs='+', default=list(CONTROLLERS), choices=CONTROLLERS)
    ap.add_argument('--dt', type=float, nargs='+', help='control periods [s] to run every case at (default: '
                                                        "each file's own)")
    ap.add_argument('--jobs', type=int, default=1, help='processes in parallel (default 1): runs, or batches of '
                                                        'one controller and period')
    ap.add_argument('--no-batch', action='store_true', help='one simulate() per run (the old way, for comparison): '
                                                            'the same figures, slower')
    ap.add_argument('--json', help='write every run (docs/DESIGN.md section 8 object + case) to this file')
    ap.add_argument('--plot', help='write error vs control period (paper, robust) to this PNG')
    ap.add_argument('--load', nargs='+', metavar='JSON', help='no runs: print the table (and --plot) from the '
                                                              'runs of earlier --json files, merged')
    args = ap.parse_args(argv)
    if args.duration <= 0 or not math.isfinite(args.duration):
        die(f'--duration must be a positive number of seconds, got {args.duration}')
    if args.jobs < 1:
        die(f'--jobs must be >= 1, got {args.jobs}')
    if any(s < 0 for s in args.seeds):
        die('--seeds must be >= 0')
    for dt in args.dt or []:
        if not (0 < dt <= 0.1):
            die(f'--dt {dt} is out of range (0, 0.1] s')
    return args


def load_runs(files):
    runs = {}
    for f in files:
        try:
            with open(f) as fh:
                doc = json.load(fh)
            for r in doc['runs']:
                runs[(r['file'], r['bench_controller'], r['dt'], r['seed'], r['duration'])] = r   # later wins
        except (OSError, ValueError, KeyError, TypeError) as exc:
            die(f'{f}: not a bench_robust --json file ({type(exc).__name__}: {str(exc).splitlines()[0]})')
    if len({r['duration'] for r in runs.values()}) > 1:
        die('the loaded files mix run durations')
    return list(runs.values())


def cpu_time() -> float:
    """CPU seconds of this process and of its finished children (the --jobs workers, once the pool is shut)."""
    import resource
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + ch.ru_utime + ch.ru_stime


def load_average() -> str:
    try:
        return ' '.join(f'{x:.2f}' for x in os.getloadavg())
    except OSError:                                       # pragma: no cover - no /proc/loadavg
        return 'unknown'


def unique_cases(paths, dts):
    """``paths`` without the files that give the same runs as an earlier one: the dt_* files are one scenario
    at several control periods, the same scenario once --dt sets the period (one line on stderr each)."""
    from geonn_ros.batch import freeze
    from geonn_ros.scenario import ConfigError, load_scenario
    if not dts:
        return paths
    seen, out = {}, []
    for path in paths:
        try:
            sc = load_scenario(path)
        except ConfigError as exc:
            die(str(exc))
        sig = (case_label(path),) + tuple(
            freeze({f: getattr(s, f) for f in s.__dataclass_fields__ if f not in ('params', 'source')})
            for s in (job_scenario_of(sc, dt) for dt in dts))
        if sig in seen:
            print(f'bench_robust: {os.path.basename(path)}: the same runs as {os.path.basename(seen[sig])} at '
                  f'--dt {" ".join(f"{d:g}" for d in dts)}: run once', file=sys.stderr)
            continue
        seen[sig] = path
        out.append(path)
    return out


def job_scenario_of(sc, dt):
    """sc at control period dt with the plant kept at <= PLANT_STEP (as job_scenario)."""
    return sc.with_overrides(dt=dt).replace(substeps=max(1, math.ceil(round(dt / PLANT_STEP, 9))))


def run_one_unit(jobs: list) -> list:
    return [run_one(j) for j in jobs]


def batch_units(jobs: list) -> list:
    """The runs of one controller and control period (a simulate_batch call each), costliest first."""
    units = {}
    for j in jobs:
        units.setdefault((j['controller'], j['dt'] or j['own_dt']), []).append(j)

    def cost(unit):                                       # plant substeps + control steps, roughly
        dt = unit[0]['dt'] or unit[0]['own_dt']
        return len(unit) * unit[0]['duration'] * (1.0 / min(dt, PLANT_STEP) + 2.0 / dt)
    return sorted(units.values(), key=cost, reverse=True)


def main(argv=None):
    args = parse_args(argv)
    if args.load:
        runs = load_runs(args.load)
        controllers = [c for c in CONTROLLERS if any(r['bench_controller'] == c for r in runs)]
        print_table(runs, controllers)
        if args.plot:
            plot(runs, args.plot)
        return 0
    paths = [case_path(c) for c in args.cases] if args.cases else \
        sorted(os.path.join(STRESS, f) for f in os.listdir(STRESS) if f.endswith('.yaml'))
    from geonn_ros.scenario import ConfigError, load_scenario
    controllers = list(dict.fromkeys(args.controllers))
    skipped = set()
    for c in controllers:
        try:
            sc, why = base_scenario(paths[0], c)
        except ConfigError as exc:
            die(str(exc))
        if sc is None:
            print(f'bench_robust: skipping controller {c}: `nn.variant: {c}` is not supported here ({why})',
                  file=sys.stderr)
            skipped.add(c)
    controllers = [c for c in controllers if c not in skipped]
    if not controllers:
        die('no controller left to run')
    paths = unique_cases(paths, args.dt)
    jobs = []
    for path in paths:
        try:
            own_dt = load_scenario(path).dt
        except ConfigError as exc:
            die(str(exc))
        for dt in (args.dt or [None]):
            for c in controllers:
                for seed in args.seeds:
                    jobs.append(dict(path=path, case=case_label(path), controller=c, seed=seed, dt=dt,
                                     duration=args.duration, progress=args.jobs == 1, own_dt=own_dt))
    # oracle first: its u_max is the reference of the u bound
    jobs.sort(key=lambda j: (j['controller'] != 'oracle', j['dt'] or j['own_dt'], j['path']))
    mode = 'one simulate() per run' if args.no_batch else 'batched (geonn_ros.batch)'
    print(f'bench_robust: {len(jobs)} runs ({len(paths)} cases x {len(controllers)} controllers x '
          f'{len(args.dt or [None])} dt x {len(args.seeds)} seeds, {args.duration:g} s each), {mode}, '
          f'jobs {args.jobs}; load average {load_average()}', file=sys.stderr)
    t0, c0 = time.perf_counter(), cpu_time()
    runs = []

    def done(r):
        w = r['worst']
        f = (lambda x: 'null' if x is None else f'{x:.4g}')
        runs.append(r)
        print(f"[{len(runs)}/{len(jobs)}] {r['case']} {r['bench_controller']} dt {r['dt'] * 1e3:g} ms "
              f"seed {r['seed']}: "
              f"max {f(w['pos_err_max_settled'])} RMS {f(w['pos_err_rms_settled'])} u_max {f(w['u_max'])}"
              f"{' DIVERGED' if w['diverged'] else ''} ({r['wall_s']:.1f} s wall)", file=sys.stderr, flush=True)
    if args.no_batch:
        units, work = [[j] for j in jobs], run_one_unit
    else:
        units, work = batch_units(jobs), run_batch
    if args.jobs == 1:
        for unit in units:
            for r in work(unit):
                done(r)
    else:
        import multiprocessing as mp
        from concurrent.futures import as_completed
        with ProcessPoolExecutor(args.jobs, mp_context=mp.get_context('fork')) as pool:
            futures = [pool.submit(work, unit) for unit in units]
            for fut in as_completed(futures):
                for r in fut.result():
                    done(r)
    wall, cpu = time.perf_counter() - t0, cpu_time() - c0
    by_dt = {}
    for r in runs:
        by_dt.setdefault(r['dt'], []).append(r['wall_s'])
    cost = ', '.join(f'{dt * 1e3:g} ms: {sum(v) / len(v):.1f} s' for dt, v in sorted(by_dt.items()))
    print(f'bench_robust: {len(runs)} runs in {wall:.0f} s wall ({cpu:.0f} s CPU), '
          f'load average {load_average()}; mean wall per {args.duration:g} s run by dt: {cost}', file=sys.stderr)
    print_table(runs, controllers)
    if args.json:
        with open(args.json, 'w') as fh:
            json.dump({'seeds': args.seeds, 'duration': args.duration, 'controllers': controllers,
                       'skipped': sorted(skipped), 'wall_s': round(wall, 1), 'cpu_s': round(cpu, 1),
                       'batched': not args.no_batch,
                       'runs': runs}, fh, indent=1)
        print(f'bench_robust: runs written to {args.json}', file=sys.stderr)
    if args.plot:
        plot(runs, args.plot)
    return 0


if __name__ == '__main__':
    import signal
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)         # `| head` ends quietly
    sys.exit(main())
