"""What a node process costs before its first step, and what a warm parent that forks it would save.

Prints, for one agent node (config/paper.yaml, `autostart:=false`), from start to its "ready, waiting
to be configured" log line and out again on SIGINT:
  1. exec'd fresh, as `run` starts it today (`python -m geonn_ros.nodes.agent --ros-args ...`): wall
     time to ready and CPU-s (user + sys, from the kernel's rusage of the child);
  2. forked from this process after it imported the agent node, made numba's first kernel call and
     loaded the agent's kernels (a fork server's work, done once), the child running the same
     `cli.main(['agent', ...])`: the same two figures; then one forked node asked its lifecycle state
     and configured over DDS, to show that it is a working node;
  2b. what `run` does since the fork server (geonn_ros/ros/forkserver.py): a ProcessGroup forks the
     node from its server: wall to ready and the node's CPU-s at ready (from /proc), and once the
     server's own start;
  the exit of 1 and 2b: from SIGINT to the node's end, wall and CPU-s (both end in the interpreter's
     own exit, most of it numba's teardown: a node has a DDS participant, geonn_ros/exiting.py);
  3. the parts of the fresh start measured in this process: the imports, and the first kernel calls
     (numba's set-up of its target, which imports scipy.linalg to find BLAS, and the agent's kernels).

DDS stays on this host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) in a domain leased for the bench;
every child is ended by its PID and waited for.

    .venv/bin/python bench/bench_startup.py [--repeat 3] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.join(ROOT, 'config', 'paper.yaml')
READY = 'waiting to be configured'


def _wait_ready(log: str, pid: int, timeout: float = 60.0) -> float:
    t0 = time.monotonic()
    while READY not in open(log, errors='replace').read():
        if time.monotonic() - t0 > timeout:
            raise SystemExit(f'bench_startup: node {pid} not ready within {timeout:.0f} s (log {log})')
        time.sleep(0.005)
    return time.monotonic() - t0


def _cpu(ru) -> float:
    return ru.ru_utime + ru.ru_stime


def fresh(argv, logs: str, n: int) -> list[tuple[float, float, float, float]]:
    """Per start: (wall to ready, CPU-s in all, wall of the exit, CPU-s of the exit)."""
    out = []
    for i in range(n):
        log = os.path.join(logs, f'fresh_{i}.err')
        with open(log, 'w') as err:
            t0 = time.monotonic()
            p = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
        try:
            while READY not in open(log, errors='replace').read():
                if p.poll() is not None or time.monotonic() - t0 > 60:
                    raise SystemExit(f'bench_startup: the fresh node did not start (log {log})')
                time.sleep(0.005)
            wall = time.monotonic() - t0
            at_ready = _proc_cpu(p.pid)
        finally:
            t_stop = time.monotonic()
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
            _, _, ru = os.wait4(p.pid, 0)
            p.returncode = 0                       # reaped here; keep Popen from waiting again
        out.append((wall, _cpu(ru), time.monotonic() - t_stop, _cpu(ru) - at_ready))
    return out


def _fork_node(ros_args, log: str) -> int:
    from geonn_ros import cli
    open(log, 'w').close()
    pid = os.fork()
    if pid == 0:                                   # the child: stderr to its log, then the node's main
        try:
            os.setsid()
            fd = os.open(log, os.O_WRONLY | os.O_TRUNC)
            os.dup2(fd, 2)
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 1)
            code = cli.main(['agent', *ros_args])
        except BaseException:                      # noqa: BLE001 - a child never returns into the parent's code
            code = 1
        os._exit(code or 0)
    return pid


def forked(ros_args, logs: str, n: int) -> tuple[list[tuple[float, float]], dict]:
    out = []
    for i in range(n):
        log = os.path.join(logs, f'forked_{i}.err')
        pid = _fork_node(ros_args, log)
        try:
            wall = _wait_ready(log, pid)
        finally:
            os.kill(pid, signal.SIGINT)
            _, _, ru = os.wait4(pid, 0)
        out.append((wall, _cpu(ru)))
    # a forked node is a working node: its lifecycle state and a configure over DDS
    log = os.path.join(logs, 'forked_dds.err')
    pid = _fork_node(ros_args, log)
    try:
        _wait_ready(log, pid)
        from geonn_ros.ros.graph_watch import GraphWatch
        with GraphWatch(int(os.environ['ROS_DOMAIN_ID']), name='_bench_startup') as watch:
            before = watch.state('agent', timeout=30.0)
            failed = watch.change_state(['agent'], 'configure', 30.0)
            after = watch.state('agent', timeout=30.0)
    finally:
        os.kill(pid, signal.SIGINT)
        _, status, _ = os.wait4(pid, 0)
    return out, {'state_before': before, 'configure_failed': failed, 'state_after': after,
                 'exit_status': os.waitstatus_to_exitcode(status)}


def _proc_cpu(pid: int) -> float:
    """user + sys CPU-s of a live process (/proc/<pid>/stat), for a process that is not our child."""
    fields = open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def via_server(argv, logs: str, n: int) -> tuple[list[tuple[float, float, float, float]], dict]:
    """What `run` does now: a ProcessGroup forks each node from its fork server (ros.forkserver).
    Per node: wall to ready, its CPU-s at ready (from /proc: the node is the server's child), the
    exit's wall and CPU-s;
    once: the server's start (wall, and its CPU-s when ready)."""
    from geonn_ros.ros import forkserver
    from geonn_ros.ros.launcher import ProcessGroup
    env = dict(os.environ)
    t0 = time.monotonic()
    server = forkserver.server_for(env)
    if server is None:
        raise SystemExit('bench_startup: the fork server did not start')
    server_once = {'wall_s': round(time.monotonic() - t0, 3), 'cpu_s': round(_proc_cpu(server.pid), 3)}
    out = []
    with ProcessGroup(env=env, log_dir=logs, fork_server=True) as group:
        for i in range(n):
            name = f'served_{i}'
            t1 = time.monotonic()
            p = group.start(name, argv)
            _wait_ready(os.path.join(logs, f'{name}.err'), p.pid)
            wall = time.monotonic() - t1
            at_ready = _proc_cpu(p.pid)
            t_stop = time.monotonic()
            p.send_signal(signal.SIGINT)
            last = at_ready
            while p.poll() is None:                # the node is the server's child: its CPU from /proc
                try:
                    last = _proc_cpu(p.pid)
                except OSError:
                    pass
                time.sleep(0.001)
            out.append((wall, at_ready, time.monotonic() - t_stop, last - at_ready))
            if p.wait(30) != 0:
                raise SystemExit(f'bench_startup: a served node exited {p.returncode} (log {logs}/{name}.err)')
    return out, server_once


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--repeat', type=int, default=3, help='node starts of each kind (default 3)')
    ap.add_argument('--json', help='also write the figures here')
    args = ap.parse_args(argv)
    if not 1 <= args.repeat <= 50:
        ap.error('--repeat must be in 1..50')
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    from geonn_ros.ros.launcher import DomainLease
    lease = DomainLease()
    os.environ.update(lease.env)
    from geonn_ros.graph_spec import node_argv
    argv_node = node_argv('agent', {'id': 1, 'config': CONFIG, 'autostart': False})
    ros_args = argv_node[argv_node.index('--ros-args'):]
    logs = tempfile.mkdtemp(prefix='geonn_bench_startup_')
    try:
        fresh_runs = fresh(argv_node, logs, args.repeat)
        t0 = time.process_time()
        import geonn_ros.nodes.agent  # noqa: F401  (what the node imports)
        t_imports = time.process_time() - t0
        from geonn_ros.lockstep import AgentCore
        from geonn_ros.scenario import load_scenario
        sc = load_scenario(CONFIG)
        t0 = time.process_time()
        AgentCore.warm_up(sc, 'nn', 1)      # numba's first call (its target's set-up) and the agent's kernels
        t_kernels = time.process_time() - t0
        scipy_linalg = 'scipy.linalg' in sys.modules               # imported there by numba, looking for BLAS
        forked_runs, dds = forked(ros_args, logs, args.repeat)
        served_runs, server_once = via_server(argv_node, logs, args.repeat)
    finally:
        lease.release()
    med = lambda xs: sorted(xs)[len(xs) // 2]                  # noqa: E731
    res = {'fresh': {'wall_s': [round(r[0], 3) for r in fresh_runs], 'cpu_s': [round(r[1], 3) for r in fresh_runs],
                     'exit_wall_s': [round(r[2], 3) for r in fresh_runs],
                     'exit_cpu_s': [round(r[3], 3) for r in fresh_runs]},
           'forked': {'wall_s': [round(w, 3) for w, _ in forked_runs], 'cpu_s': [round(c, 3) for _, c in forked_runs]},
           'fork_server': {'wall_s': [round(r[0], 3) for r in served_runs],
                           'cpu_s': [round(r[1], 3) for r in served_runs],
                           'exit_wall_s': [round(r[2], 3) for r in served_runs],
                           'exit_cpu_s': [round(r[3], 3) for r in served_runs], 'server_start': server_once},
           'parts_cpu_s': {'imports': round(t_imports, 3), 'first_kernel_calls': round(t_kernels, 3)},
           'scipy_linalg_imported_by_the_first_call': scipy_linalg,
           'forked_node_over_dds': dds, 'logs': logs}
    print('agent node, start to "ready, waiting to be configured" and out on SIGINT (median of '
          f'{args.repeat}; load {os.getloadavg()[0]:.1f}):')
    for kind in ('fresh', 'forked'):
        print(f'  {kind:7s} wall {med(res[kind]["wall_s"]):5.2f} s   CPU {med(res[kind]["cpu_s"]):5.2f} s   '
              f'(each: {res[kind]["cpu_s"]} CPU-s)')
    srv = res['fork_server']
    print(f'  fork server (what run does): wall {med(srv["wall_s"]):5.2f} s   CPU {med(srv["cpu_s"]):5.2f} s   '
          f'(each: {srv["cpu_s"]} CPU-s at ready; the server itself once: {srv["server_start"]["wall_s"]:.2f} s wall, '
          f'{srv["server_start"]["cpu_s"]:.2f} CPU-s)')
    print(f'  out on SIGINT, to its end: fresh wall {med(res["fresh"]["exit_wall_s"]):5.2f} s, '
          f'CPU {med(res["fresh"]["exit_cpu_s"]):5.2f} s; forked from the server wall '
          f'{med(srv["exit_wall_s"]):5.2f} s, CPU {med(srv["exit_cpu_s"]):5.2f} s')
    p = res['parts_cpu_s']
    print(f'  parts of a fresh start, in this process: imports {p["imports"]:.2f} CPU-s; the first kernel calls '
          f'(numba\'s set-up{" with scipy.linalg" if scipy_linalg else ""}, the agent\'s kernels) '
          f'{p["first_kernel_calls"]:.2f}')
    print(f'  a forked node over DDS: state {dds["state_before"]}, configure -> {dds["state_after"]} '
          f'(failed: {dds["configure_failed"] or "none"}), exit {dds["exit_status"]} on SIGINT')
    if args.json:
        with open(args.json, 'w') as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == '__main__':
    sys.exit(main())
