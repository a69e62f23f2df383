#!/usr/bin/env python3
"""The node suite at scale: `geonn-ros run --agents N` for N x control period x hosting x recorded.

Each cell is one lockstep `geonn-ros run` (its own leased ROS domain, DDS on this host:
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) of the robust law (``nn.variant: robust``; the paper's law
does not hold at 5 ms): 1 ms is config/robust.yaml, 5 ms is config/realtime.yaml (a 5 ms control
period over 5 plant substeps of 1 ms: one state exchange per 5 ms). Measured per cell:

- ``rtf``: real-time factor, sim seconds per wall second of stepping (the plant's own count);
- ``cpu_ms_per_sim_s`` per node kind (plant, leader, agent: every agent process or container,
  viz, recorder) and in all: utime + stime of each node process (/proc/<pid>/stat, every thread,
  DDS's too), sampled every 50 ms, over the plant's stepping window only (its first to its last
  step, ``stepping_monotonic_s`` in its summary: start-up and the exit's flush left out);
- ``deliveries_per_sim_s``: messages published x their readers (the nodes' own published counts;
  the plant's from its step count; readers from the graph of docs/DESIGN.md section 7.1);
- ``rss_mb`` peak RSS (VmHWM) per node kind (the largest process of the kind) and in all (the sum,
  which counts the shared libraries once per process); ``pss_mb_all``, the peak of the summed PSS
  (shared pages split among the processes that map them: what the graph costs the machine);
- ``ceiling_rtf``: the messaging-only ceiling of the same graph with no math (bench/bench_rclpy_delivery.py
  ``--parts graph``, the EventsExecutor, one process per node, 1 + 7 N deliveries per exchange),
  as exchanges per second x the control period, and ``of_ceiling`` = rtf / ceiling_rtf.

The hosting choices of one (N, period, recorded) group run back to back, in alternating order,
so that they see the same machine load. Writes a JSON, a markdown table (also on stdout) and RTF
vs N (PNG).

Usage: ``.venv/bin/python bench/bench_scale.py [--quick] [--out out/bench_scale]`` (about 20 min
here; ``--quick``: one cell, N = 3 at 5 ms, not recorded, both hostings, a fraction of a second).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from geonn_ros.graph_spec import GraphSpec, agents_per_process  # noqa: E402
from geonn_ros.ros.launcher import LEASE_ENV, DomainLease  # noqa: E402
from geonn_ros.scenario import load_scenario  # noqa: E402

CLK_TCK = os.sysconf('SC_CLK_TCK')
CONFIGS = {1: ROOT / 'config' / 'robust.yaml', 5: ROOT / 'config' / 'realtime.yaml'}
KINDS = {'geonn_ros.nodes.plant': 'plant', 'geonn_ros.nodes.leader': 'leader', 'geonn_ros.nodes.agent': 'agent',
         'geonn_ros.nodes.container': 'agent', 'geonn_ros.nodes.viz': 'viz', 'geonn_ros.nodes.recorder': 'recorder'}
KIND_ORDER = ('plant', 'leader', 'agent', 'viz', 'recorder')
SAMPLE_S = 0.05
TRUTH_EVERY = 10                   # the plant's /plant/agent_<i>/truth every 10 steps (docs/DESIGN.md 7.1)
VIZ_HZ = 25.0                      # the viz node's frames per simulated second (7.11)


def sim_seconds(n: int, period_ms: int, quick: bool) -> float:
    """Simulated seconds of a cell: short enough for the whole bench in ~20 min on 2 shared cores."""
    if quick:
        return 0.3
    if period_ms == 1:
        return {3: 1.0, 10: 0.5}.get(n, 0.3)
    return {3: 2.0, 10: 1.0}.get(n, 1.0)


# ---------------------------------------------------------------------- /proc

def _stat(pid: int):
    """(ppid, cpu seconds) of a process, None once it is gone."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except (OSError, IndexError):
        return None
    return int(fields[1]), (int(fields[11]) + int(fields[12])) / CLK_TCK


def _hwm_mb(pid: int) -> float | None:
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmHWM:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _pss_mb(pid: int) -> float | None:
    """Proportional set size [MB]: shared pages (libraries, numba's code) split among their users."""
    try:
        for line in Path(f'/proc/{pid}/smaps_rollup').read_text().splitlines():
            if line.startswith('Pss:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _kind(pid: int) -> str | None:
    try:
        argv = Path(f'/proc/{pid}/cmdline').read_bytes().split(b'\0')
    except OSError:
        return None
    for a in argv:
        k = KINDS.get(a.decode(errors='replace'))
        if k:
            return k
    return None


def _children(pid: int) -> list[int]:
    out = []
    try:
        for t in os.listdir(f'/proc/{pid}/task'):
            out += [int(p) for p in Path(f'/proc/{pid}/task/{t}/children').read_text().split()]
    except OSError:
        pass
    return out


class Sampler:
    """CPU series and peak RSS of every node process (the run's children, or its fork server's)."""

    def __init__(self, run_pid: int):
        self.run_pid = run_pid
        self.series: dict[int, list[tuple[float, float]]] = {}
        self.kind: dict[int, str] = {}
        self.hwm: dict[int, float] = {}
        self.pss_peak = 0.0                            # [MB] the largest sum of every node process's PSS
        self._pss_at = 0.0

    def sample(self) -> None:
        now = time.monotonic()
        pss = now - self._pss_at >= 0.5                # smaps_rollup walks the page tables: twice a second
        pss_sum = 0.0
        parents = {self.run_pid, *_children(self.run_pid)}     # the run and its fork server
        for entry in os.scandir('/proc'):
            if not entry.name.isdigit():
                continue
            pid = int(entry.name)
            if pid not in self.kind:
                st = _stat(pid)
                if st is None or st[0] not in parents:
                    continue
                k = _kind(pid)
                if k is None:
                    continue
                self.kind[pid] = k
            st = _stat(pid)
            if st is None:
                continue
            self.series.setdefault(pid, []).append((now, st[1]))
            h = _hwm_mb(pid)
            if h is not None:
                self.hwm[pid] = max(self.hwm.get(pid, 0.0), h)
            if pss:
                pss_sum += _pss_mb(pid) or 0.0
        if pss:
            self._pss_at = now
            self.pss_peak = max(self.pss_peak, pss_sum)

    def cpu_between(self, pid: int, t0: float, t1: float) -> float:
        return _interp(self.series.get(pid, []), t1) - _interp(self.series.get(pid, []), t0)


def _interp(series, t: float) -> float:
    if not series:
        return 0.0
    if t <= series[0][0]:
        return series[0][1]
    for (ta, ca), (tb, cb) in zip(series, series[1:]):
        if ta <= t <= tb:
            return ca + (cb - ca) * (t - ta) / (tb - ta) if tb > ta else cb
    return series[-1][1]


# ---------------------------------------------------------------------- deliveries

def deliveries(logs: Path, ids, steps: int, sim_s: float, recorded: bool, viz: bool = True) -> int:
    """Messages x readers over the run (docs/DESIGN.md 7.1)."""
    n, rec, vz = len(ids), int(recorded), int(viz)
    total = steps * (1 + rec)                                  # /clock: leader (+ recorder)
    total += steps * n * 2 * (1 + rec)                         # /agent_<i>/pose, twist: agent (+ recorder)
    total += (steps // TRUTH_EVERY) * n * (vz + rec)           # truth rows: viz, recorder
    leader = _read(logs / 'leader.json').get('published') or {}
    for topic, k in leader.items():
        total += k * (n + rec + (vz if topic.endswith('/pose') else 0))
    for i in ids:
        for topic, k in (_read(logs / f'agent_{i}.json').get('published') or {}).items():
            readers = (1 + vz + rec) if topic.endswith('/wrench') else rec
            total += k * readers
    if viz and recorded:
        total += int(sim_s * VIZ_HZ) * (1 + n)                 # markers and error rows: recorder
    return total


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


# ---------------------------------------------------------------------- one cell

def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ('ROS_DOMAIN_ID', LEASE_ENV)}   # run leases its own
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


def run_cell(n: int, period_ms: int, hosting: str, recorded: bool, sim_s: float, work: Path,
             timeout: float = 900.0) -> dict:
    tag = {'agents': n, 'period_ms': period_ms, 'hosting': hosting, 'recorded': recorded, 'sim_s': sim_s}
    logs = work / f'n{n}_p{period_ms}_{hosting}_{"rec" if recorded else "norec"}'
    sc = load_scenario(CONFIGS[period_ms]).with_overrides(duration=sim_s).generated(n)
    # the cell as a run spec; its command line explicit about the hosting (run's default, auto, follows N)
    spec = GraphSpec(sc, str(CONFIGS[period_ms]), overrides={'agents': n, 'duration': sim_s},
                     agents_per_process=agents_per_process(hosting, n), log_dir=logs,
                     record=logs / 'run.mcap' if recorded else None, overwrite=True)
    argv = [sys.executable, '-m', 'geonn_ros.cli', 'run', *spec.cli_argv(), '--json', '--quiet']
    t0 = time.monotonic()
    p = subprocess.Popen(argv, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    sampler = Sampler(p.pid)
    try:
        while p.poll() is None:
            sampler.sample()
            if time.monotonic() - t0 > timeout:
                raise TimeoutError
            time.sleep(SAMPLE_S)
        out, err = p.communicate(timeout=30)
    except BaseException:
        _stop(p)
        raise
    wall = time.monotonic() - t0
    last = err.strip().splitlines()[-1] if err.strip() else ''
    try:
        summary = json.loads(out)                     # run prints its JSON whatever its exit status
    except ValueError:
        summary = None
    if summary is None or not summary.get('steps'):
        return {**tag, 'error': f'exit {p.returncode}: {last[:300]}', 'wall_total_s': round(wall, 1)}
    plant = _read(logs / 'plant.json')
    t_start, t_end = plant.get('stepping_monotonic_s') or (None, None)
    if t_start is None or t_end is None:
        return {**tag, 'error': 'the plant wrote no stepping window', 'wall_total_s': round(wall, 1)}
    step_wall = t_end - t_start
    cpu: dict[str, float] = {}
    rss: dict[str, float] = {}
    procs: dict[str, int] = {}
    for pid, kind in sampler.kind.items():
        cpu[kind] = cpu.get(kind, 0.0) + sampler.cpu_between(pid, t_start, t_end)
        rss[kind] = max(rss.get(kind, 0.0), sampler.hwm.get(pid, 0.0))
        procs[kind] = procs.get(kind, 0) + 1
    ids = [a['id'] for a in summary['agents']]
    steps = summary['steps'] or 0
    sim_done = steps * summary['dt']
    row = {**tag, 'rtf': summary['realtime_factor'], 'step_wall_s': round(step_wall, 2),
           'wall_total_s': round(wall, 1), 'startup_s': summary.get('startup_s'), 'steps': steps,
           'processes': sum(procs.values()), 'agent_processes': procs.get('agent', 0),
           'cpu_ms_per_sim_s': {k: round(v / sim_done * 1e3, 1) for k, v in sorted(cpu.items())},
           'cpu_ms_per_sim_s_all': round(sum(cpu.values()) / sim_done * 1e3, 1),
           'cpu_per_agent_ms_per_sim_s': round(cpu.get('agent', 0.0) / sim_done * 1e3 / n, 1),
           'rss_mb': {k: round(v) for k, v in sorted(rss.items())},
           'rss_mb_all': round(sum(sampler.hwm.values())), 'pss_mb_all': round(sampler.pss_peak),
           'deliveries_per_sim_s': round(deliveries(logs, ids, steps, sim_done, recorded) / sim_done),
           'diverged': [a['id'] for a in summary['agents'] if a.get('diverged')],
           'degraded': summary.get('degraded') or {},   # zero (timed-out) wrenches, lost agents...
           'loadavg': os.getloadavg()[0], 'exit': p.returncode}
    if p.returncode != 0:                              # e.g. nodes slower to exit than run's stop deadline
        row['exit_error'] = last[:300]
    if recorded:
        ver = subprocess.run([sys.executable, '-m', 'geonn_ros.cli', 'verify', str(logs / 'run.mcap')], cwd=ROOT,
                             capture_output=True, text=True, timeout=600)
        row['verify'] = ver.returncode == 0
        (logs / 'run.mcap').unlink(missing_ok=True)
    return row


def _stop(p: subprocess.Popen) -> None:
    """SIGINT to the run (it stops its nodes, the recorder last), then SIGTERM, then SIGKILL."""
    for sig, wait in ((signal.SIGINT, 30.0), (signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        if p.poll() is not None:
            return
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            return
        try:
            p.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            pass


# ---------------------------------------------------------------------- the ceiling

def ceiling(n: int, steps: int = 400) -> dict:
    """Exchanges per second of the same graph's messaging with no math (bench_rclpy_delivery.py graph,
    events_spin, lean nodes, leader one step ahead), in a domain leased for it alone."""
    with DomainLease(skip=set(range(10)) | {100}) as lease, tempfile.TemporaryDirectory() as d:   # its 10..99
        out = Path(d) / 'graph.json'
        env = {**_env(), 'ROS_DOMAIN_ID': str(lease.domain_id)}
        argv = [sys.executable, str(ROOT / 'bench' / 'bench_rclpy_delivery.py'), '--parts', 'graph',
                '--graph-variants', 'events_spin', '--repeat', '1', '--agents', str(n), '--n', str(steps),
                '--domain', str(lease.domain_id), '--json', str(out)]
        p = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
        try:
            p.wait(timeout=600)
        except BaseException:
            _stop(p)
            raise
        err = p.stderr.read() if p.stderr else ""
        rows = (_read(out).get("graph") or [])
        ok = [r for r in rows if r.get('steps_per_s')]
        if not ok:
            return {'agents': n, 'error': (rows[0].get('error') if rows else f'no result: {err.strip()[-300:]}')}
        r = ok[0]
        return {'agents': n, 'steps_per_s': round(r['steps_per_s'], 1), 'deliveries_per_step': r['deliveries_per_step'],
                'cpu_us_per_step': round(r.get('plant_cpu_us_per_step', 0) + r.get('others_cpu_us_per_step', 0))}


# ---------------------------------------------------------------------- output

def _fmt(v, nd=2):
    if v is None:
        return '–'
    if isinstance(v, bool):
        return 'ok' if v else 'FAIL'
    if isinstance(v, float):
        return f'{v:.{nd}f}' if abs(v) < 100 else f'{v:.0f}'
    return str(v)


def table(rows) -> str:
    head = ['N', 'period', 'hosting', 'rec', 'procs', 'RTF', 'ceiling', 'of ceiling', 'CPU ms/sim s all',
            'plant', 'leader', 'agents (per agent)', 'viz', 'recorder', 'deliveries/sim s', 'RSS MB all', 'PSS MB all',
            'RSS MB agent proc', 'verify']
    out = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for r in rows:
        if 'error' in r:
            error = re.sub(r'[;(]? ?(nodes stopped, )?logs in \S+\)?', '', r['error'])   # no temporary paths
            error = re.sub(r' \(exit codes \{.*\}\)', '', error)[:160]
            out.append(f"| {r['agents']} | {r['period_ms']} ms | {r['hosting']} | {'yes' if r['recorded'] else 'no'} | "
                       f"{error} |" + ' |' * (len(head) - 5))
            continue
        c = r['cpu_ms_per_sim_s']
        out.append('| ' + ' | '.join([
            str(r['agents']), f"{r['period_ms']} ms", r['hosting'] + (f" ({r['agent_processes']})"
                                                                         if r['hosting'] != 'node' else ''),
            'yes' if r['recorded'] else 'no', str(r['processes']), _fmt(r['rtf'], 3), _fmt(r.get('ceiling_rtf'), 3),
            _fmt(r.get('of_ceiling')), _fmt(r['cpu_ms_per_sim_s_all'], 0), _fmt(c.get('plant'), 0),
            _fmt(c.get('leader'), 0), f"{_fmt(c.get('agent'), 0)} ({_fmt(r['cpu_per_agent_ms_per_sim_s'], 0)})",
            _fmt(c.get('viz'), 0), _fmt(c.get('recorder'), 0), str(r['deliveries_per_sim_s']),
            str(r['rss_mb_all']), str(r['pss_mb_all']), str(r['rss_mb'].get('agent', '–')),
            (_fmt(r.get('verify')) if r['recorded'] else '–') + (f" (exit {r['exit']})" if r.get('exit') else '')])
            + ' |')
    return '\n'.join(out)


def plot(rows, path: Path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    keys = sorted({(r['period_ms'], r['hosting'], r['recorded']) for r in rows if 'rtf' in r})
    for period, hosting, rec in keys:
        pts = sorted((r['agents'], r['rtf']) for r in rows if 'rtf' in r and (r['period_ms'], r['hosting'],
                                                                             r['recorded']) == (period, hosting, rec))
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker='o', ls='-' if hosting == 'node' else '--',
                label=f"{period} ms, {hosting}{', recorded' if rec else ''}")
    ceil = sorted({(r['agents'], r['period_ms'], r['ceiling_rtf']) for r in rows if r.get('ceiling_rtf')})
    for period in sorted({c[1] for c in ceil}):
        pts = [(c[0], c[2]) for c in ceil if c[1] == period]
        ax.plot([p[0] for p in pts], [p[1] for p in pts], color='grey', ls=':', marker='x',
                label=f'{period} ms messaging-only ceiling')
    ax.axhline(0.5, color='k', lw=0.6)
    ax.set_xscale('log')
    ax.set_yscale('log')
    ns = sorted({r['agents'] for r in rows})
    ax.set_xticks(ns, [str(n) for n in ns])
    ax.minorticks_off()
    ax.set_xlabel('agents N')
    ax.set_ylabel('real-time factor (sim s / wall s)')
    ax.set_title('geonn-ros run, lockstep, robust law')
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def machine() -> dict:
    commit = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=ROOT, capture_output=True, text=True).stdout
    return {'date': datetime.datetime.now().isoformat(timespec='minutes'), 'commit': commit.strip(),
            'cpus': os.cpu_count(), 'loadavg_before': [round(x, 2) for x in os.getloadavg()]}


def write(rows, info: dict, ceilings: dict, out: Path) -> str:
    """The JSON, the markdown table (returned) and the plot in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    order = {'node': 0, 'container': 1}
    rows = sorted(rows, key=lambda r: (r['period_ms'], r['recorded'], r['agents'], order.get(r['hosting'], 9)))
    runs = info.get('runs') or [info]
    head = '; '.join(f"bench_scale {m['date']}, commit {m['commit']}, {m['cpus']} CPUs, load average "
                     f"{m['loadavg_before'][0]:.1f} before / {m.get('loadavg_after', [float('nan')])[0]:.1f} after"
                     for m in runs)
    md = head + '\n\n' + table(rows) + '\n'
    (out / 'bench_scale.json').write_text(json.dumps({'machine': info, 'ceilings': ceilings, 'rows': rows}, indent=1))
    (out / 'bench_scale.md').write_text(md)
    if any('rtf' in r for r in rows):
        plot(rows, out / 'bench_scale_rtf.png')
    return md


def merge(files, out: Path) -> int:
    cells, runs, ceilings = {}, [], {}
    for f in files:
        data = json.loads(f.read_text())
        m = data['machine']
        runs += m.get('runs') or [m]
        ceilings.update(data.get('ceilings') or {})
        for r in data['rows']:
            if r['hosting'] == 'node' and r.get('agent_processes') not in (None, r['agents']):
                continue                               # not hosted as labelled (run's default changed under it)
            cells[(r['agents'], r['period_ms'], r['hosting'], r['recorded'])] = r
    print(write(list(cells.values()), {'runs': runs}, ceilings, out))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--agents', type=int, nargs='+', default=[3, 10, 30])
    ap.add_argument('--periods', type=int, nargs='+', default=[1, 5], choices=sorted(CONFIGS))
    ap.add_argument('--hosting', nargs='+', default=['node', 'container'], choices=['node', 'container'])
    ap.add_argument('--recorded', nargs='+', default=['no', 'yes'], choices=['no', 'yes'])
    ap.add_argument('--sim-s', type=float, help='simulated seconds of every cell (default: by N and period)')
    ap.add_argument('--quick', action='store_true', help='one cell: N = 3 at 5 ms, not recorded, 0.3 s, no ceiling')
    ap.add_argument('--no-ceiling', action='store_true', help='skip the messaging-only ceiling runs')
    ap.add_argument('--out', default=str(ROOT / 'out' / 'bench_scale'), help='directory of the JSON, table, PNG')
    ap.add_argument('--merge', nargs='+', metavar='JSON', help='run nothing: merge the rows of these bench_scale.json '
                    'files (a later file\'s cell replaces an earlier one\'s) into one table and plot in --out')
    args = ap.parse_args(argv)
    if args.merge:
        return merge([Path(f) for f in args.merge], Path(args.out))
    if args.quick:
        args.agents, args.periods, args.recorded, args.no_ceiling = [3], [5], ['no'], True
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    info = machine()
    print(f"# bench_scale {info['date']} commit {info['commit']}, {info['cpus']} CPUs, load {info['loadavg_before']}",
          file=sys.stderr, flush=True)
    rows = []
    ceilings = {}
    with tempfile.TemporaryDirectory(prefix='bench_scale_') as work:
        if not args.no_ceiling:
            for n in args.agents:
                ceilings[n] = ceiling(n)
                print(f'# ceiling N={n}: {ceilings[n]}', file=sys.stderr, flush=True)
        flip = False
        for n in args.agents:
            for period in args.periods:
                for rec in args.recorded:
                    order = list(args.hosting)[::-1] if flip else list(args.hosting)
                    flip = not flip
                    sim_s = args.sim_s or sim_seconds(n, period, args.quick)
                    for hosting in order:
                        row = run_cell(n, period, hosting, rec == 'yes', sim_s, Path(work))
                        c = ceilings.get(n) or {}
                        if c.get('steps_per_s') and 'rtf' in row:
                            row['ceiling_rtf'] = round(c['steps_per_s'] * period * 1e-3, 3)
                            row['of_ceiling'] = round(row['rtf'] / row['ceiling_rtf'], 3)
                        rows.append(row)
                        print(json.dumps(row), file=sys.stderr, flush=True)
    info['loadavg_after'] = [round(x, 2) for x in os.getloadavg()]
    print(write(rows, info, ceilings, out))
    failed = [r for r in rows if 'error' in r or r.get('verify') is False]
    return 1 if failed else 0


if __name__ == '__main__':
    sys.exit(main())
