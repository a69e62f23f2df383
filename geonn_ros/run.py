"""`geonn-ros run`: the node suite as separate processes (leader, plant, one agent per id).

DDS stays on this host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, a per-run ROS_DOMAIN_ID unless
the caller set one). Runs ``--duration`` of sim time in lockstep on /clock (or ``--realtime``),
then stops every process with SIGINT (SIGTERM, SIGKILL on deadlines) and, with ``--json``,
prints the metrics in the `geonn-ros sim` schema, computed by the same code inside each agent.
"""
from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from . import topics as topic_names
from .ros.launcher import ProcessGroup, ros_env

NODE_MODULES = {'leader': 'geonn_ros.nodes.leader', 'agent': 'geonn_ros.nodes.agent',
                'plant': 'geonn_ros.nodes.plant', 'recorder': 'geonn_ros.nodes.recorder'}


def node_argv(kind: str, params: dict, remap_name: str | None = None) -> list[str]:
    argv = [sys.executable, '-m', NODE_MODULES[kind], '--ros-args']
    if remap_name:
        argv += ['-r', f'__node:={remap_name}']
    for k, v in params.items():
        if isinstance(v, bool):
            v = 'true' if v else 'false'
        elif isinstance(v, (list, tuple)):
            v = '[' + ','.join(str(x) for x in v) + ']'
        argv += ['-p', f'{k}:={v}']
    return argv


def yaml_string(text: str) -> str:
    """A ``-p name:=value`` value that ROS's YAML parser reads back as the string ``text``."""
    return "'" + text.replace("'", "''") + "'"


def start_recorder(group, record: str, common: dict, tmp: Path, run_info: dict, timeout: float = 60.0) -> None:
    """Start the recorder and wait until it has subscribed to the graph's topics (its ready file)."""
    ready = tmp / 'recorder.ready'
    group.start('recorder', node_argv('recorder', {**common, 'output': str(Path(record).resolve()),
                                                   'controller': run_info['controller'],
                                                   'realtime': bool(run_info['realtime']),
                                                   'run_info': yaml_string(json.dumps(run_info)),
                                                   'ready_file': str(ready),
                                                   'status_file': str(tmp / 'recorder.status')}))
    deadline = time.monotonic() + timeout
    while not ready.exists():
        rc = group['recorder'].poll()
        if rc is not None:
            raise RuntimeError(f'the recorder exited with status {rc} before it was ready (logs: {group.log_dir})')
        if time.monotonic() > deadline:
            raise TimeoutError(f'the recorder was not ready within {timeout:.0f} s (logs: {group.log_dir})')
        time.sleep(0.05)


LEADER_TOPICS = topic_names.LEADER_TOPICS


def start_agents(group, common, controller, realtime, ids, tmp: Path) -> None:
    for i in ids:
        group.start(f'agent_{i}', node_argv('agent', {**common, 'id': i, 'controller': controller,
                                                      'realtime': realtime,
                                                      'metrics_out': str(tmp / f'agent_{i}.json')},
                                            remap_name=f'agent_{i}'))


def graph_topics(ids) -> dict[str, int]:
    """Topic -> publishers the recorder must have matched before the plant takes step 0."""
    topics = {topic_names.CLOCK: 1, topic_names.DIAGNOSTICS: len(ids), **{t: 1 for t in LEADER_TOPICS}}
    for i in ids:
        topics.update({t: 1 for t in topic_names.agent_topics(i)})
    return topics


def wait_recorder_matched(group, tmp: Path, topics: dict[str, int], timeout: float = 60.0) -> None:
    """Wait until the recorder (its status file) has matched ``topics`` (topic -> publisher count)."""
    status = tmp / 'recorder.status'
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            matched = json.loads(status.read_text())['matched_publishers']
            if all(matched.get(t, 0) >= n for t, n in topics.items()):
                return
        except (OSError, ValueError, KeyError):
            pass
        if group['recorder'].poll() is not None:
            raise RuntimeError(f'the recorder exited with status {group["recorder"].poll()} (logs: {group.log_dir})')
        time.sleep(0.05)
    print(f'geonn-ros run: warning: the recorder did not see every publisher within {timeout:.0f} s; '
          'the first messages may be missing from the recording', file=sys.stderr)


def run_graph(scenario, config_path: str, controller: str = 'nn', realtime: bool = False, record: str | None = None,
              log_dir: str | None = None, timeout: float | None = None, overrides: dict | None = None,
              progress=None, keep_logs: bool = False) -> dict:
    """Start the graph, run it to the end, stop it; returns the summary dict (docs/DESIGN.md section 8 + extras)."""
    tmp = Path(tempfile.mkdtemp(prefix='geonn_run_'))
    logs = Path(log_dir) if log_dir else tmp / 'logs'
    common = {'config': str(Path(config_path).resolve()), **(overrides or {})}
    env = ros_env()
    env.setdefault('PYTHONUNBUFFERED', '1')
    ids = scenario.agent_ids
    expected = scenario.duration * (2.0 if realtime else 10.0)
    timeout = timeout if timeout is not None else 120.0 + expected
    t0 = time.perf_counter()
    failed = []
    rec_group = ProcessGroup(env=env, log_dir=logs)      # stopped after the rest: it drains last
    try:
        with rec_group, ProcessGroup(env=env, log_dir=logs) as group:
            plant_params = {**common, 'realtime': realtime, 'summary_out': str(tmp / 'plant.json')}
            if record:
                # The recorder must know every publisher before its first message (a volatile
                # subscription misses what comes before): the plant takes step 0 only once the
                # recorder has matched every publisher of the graph (the start file).
                start_recorder(rec_group, record, common, tmp, {'controller': controller, 'realtime': realtime,
                                                                'agent_ids': list(ids), 'overrides': overrides or {}})
                plant_params['start_file'] = str(tmp / 'start')
            group.start('leader', node_argv('leader', common))
            start_agents(group, common, controller, realtime, ids, tmp)
            group.start('plant', node_argv('plant', plant_params))
            if record:
                wait_recorder_matched(rec_group, tmp, graph_topics(ids))
                (tmp / 'start').touch()
            deadline = time.monotonic() + timeout
            while group['plant'].poll() is None:
                if time.monotonic() > deadline:
                    raise TimeoutError(f'the run did not finish within {timeout:.0f} s (logs: {logs})')
                dead = [n for n, rc in group.poll().items() if rc not in (None, 0) and n != 'plant']
                for n in dead:
                    if n not in failed:
                        failed.append(n)
                if progress is not None:
                    progress(time.perf_counter() - t0)
                time.sleep(0.1)
            codes = group.stop()
            codes.update(rec_group.stop())
        for name, rc in codes.items():
            if rc != 0 and name not in failed:
                failed.append(name)
        plant = json.loads((tmp / 'plant.json').read_text()) if (tmp / 'plant.json').exists() else {}
        agents = []
        for i in ids:
            f = tmp / f'agent_{i}.json'
            if f.exists():
                a = json.loads(f.read_text())
            else:
                a = {'id': i, 'pos_err_max_settled': None, 'pos_err_rms_settled': None, 'rot_err_max_settled': None,
                     'vel_err_rms_settled': None, 'u_max': None, 'diverged': None, 'missing': True}
            a['missed_steps'] = plant.get('missed_steps', {}).get(str(i))
            if i in plant.get('diverged', []):
                a['diverged'] = True                     # the plant stopped the run on a non-finite state
            agents.append(a)
        wall = plant.get('wall_s') or (time.perf_counter() - t0)
        return {'controller': controller, 'duration': scenario.duration, 'dt': scenario.dt, 'seed': scenario.seed,
                'wall_s': round(wall, 4), 'realtime_factor': round(plant['realtime_factor'], 3)
                if plant.get('realtime_factor') else None, 'agents': agents,
                'mode': plant.get('mode', 'realtime' if realtime else 'lockstep'),
                'diverged_agents': plant.get('diverged', []),
                'steps': plant.get('steps'), 'exit_codes': codes, 'failed': failed,
                'logs': str(logs) if (failed or keep_logs) else None}
    finally:
        if not failed and not keep_logs and not log_dir:
            shutil.rmtree(tmp, ignore_errors=True)


def add_arguments(sub):
    p = sub.add_parser('run', help='the node suite, every node its own process (lockstep on /clock)')
    p.add_argument('--config', required=True, help='scenario YAML (ROS params format)')
    p.add_argument('--controller', default='nn', choices=['nn', 'pd'])
    p.add_argument('--duration', type=float, help='simulated time [s] (default: the config)')
    p.add_argument('--seed', type=int, help='seed (default: the config)')
    p.add_argument('--dt', type=float, help='control period [s] (default: the config)')
    p.add_argument('--record', metavar='FILE.mcap', help='record every topic to this MCAP file')
    p.add_argument('--realtime', action='store_true', help='step on wall-clock time, agents on the latest state')
    p.add_argument('--json', action='store_true', help='print the metrics JSON object on stdout')
    p.add_argument('--log-dir', help='keep node logs here')
    p.add_argument('--timeout', type=float, help='give up after this many wall seconds')
    p.add_argument('--quiet', action='store_true')
    p.set_defaults(func=cmd_run)


def cmd_run(args):
    from .scenario import scenario_from_args
    from .summary import format_table
    args.agents = None
    sc = scenario_from_args(args)
    overrides = {}
    if args.duration is not None:
        overrides['duration'] = float(sc.duration)
    if args.seed is not None:
        overrides['seed'] = int(sc.seed)
    if args.dt is not None:
        overrides['dt'] = sc.dt
    tty = sys.stderr.isatty() and not args.quiet

    def progress(elapsed):
        if tty:
            sys.stderr.write(f'\rrun: {elapsed:6.1f} s wall ')
            sys.stderr.flush()
    summary = run_graph(sc, args.config, args.controller, args.realtime, args.record, args.log_dir, args.timeout,
                        overrides, progress)
    if tty:
        sys.stderr.write('\n')
    if summary['diverged_agents']:
        print(f"geonn-ros run: the closed loop diverged (agents {summary['diverged_agents']}) after "
              f"{summary['steps']} steps; the plant stopped the run", file=sys.stderr)
    elif summary['failed']:
        print(f"geonn-ros run: nodes failed: {', '.join(summary['failed'])} (exit codes {summary['exit_codes']}; "
              f"logs in {summary['logs']})", file=sys.stderr)
    out = {k: summary[k] for k in ('controller', 'duration', 'dt', 'seed', 'wall_s', 'realtime_factor', 'agents',
                                   'mode', 'steps')}
    if args.json:
        print(json.dumps(out))
    else:
        print(format_table(out))
    return 1 if summary['failed'] else 0

