#!/usr/bin/env python3
"""The node suite's speed as separate rclpy processes (geonn_ros.nodes, Fast DDS, this host).

Parts (``--parts``):

- ``rtf``: the paper scenario (config/paper.yaml, 3 agents, NN controller, dt = 1 ms) for
  ``--sim-duration`` simulated seconds in lockstep on /clock, every node its own process as
  `geonn-ros run` starts them. Reports the real-time factor (the plant's own count: steps x dt
  over the wall time from its first step to its last) and each process's CPU time per step
  (utime + stime of /proc/<pid>/stat, all threads including Fast DDS's, between the plant's
  "graph up" line and the end of the run), next to the in-process simulator's factor.
- ``latency``: pose -> wrench latency of one agent node. A probe in this process plays plant
  and leader: for step k it publishes /leader/pose, /leader/twist, /leader/accel (the real
  leader trajectory), /agent_1/twist and, last, /agent_1/pose, all stamped t_k, and measures
  the time until /agent_1/wrench stamped t_k arrives. The same probe, interleaved sample by
  sample, drives a trivial echo node (this file, ``--echo``; same executor loop and QoS as the
  nodes, subscribed to the same five kinds of input) that answers each pose with a zero
  wrench at once: agent minus echo is what the controller node adds to the messaging.

DDS stays on this host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, a ROS_DOMAIN_ID in 10..99);
every child runs in its own process group and is stopped by geonn_ros.ros.launcher.ProcessGroup.

Usage: ``.venv/bin/python bench/bench_ros.py [--sim-duration 5] [--samples 2000] [--json OUT]``
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from geonn_ros.graph_spec import GraphSpec  # noqa: E402
from geonn_ros.ros.launcher import ProcessGroup, ros_env  # noqa: E402

CONFIG = ROOT / 'config' / 'paper.yaml'
CLK_TCK = os.sysconf('SC_CLK_TCK')
ECHO_OWN, ECHO_LEAD = '/echo_1', '/echo_leader'


def cpu_seconds(pid: int) -> float | None:
    """utime + stime [s] of a process (all its threads), None once it is gone."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK          # fields 14, 15 of proc(5)


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


# ====================================================================== echo node (child)

def echo_main(args=None):
    from geometry_msgs.msg import AccelStamped, PoseStamped, TwistStamped, WrenchStamped
    from rclpy.node import Node

    from geonn_ros.nodes.common import LOCKSTEP_QOS, run_node

    class EchoNode(Node):
        def __init__(self):
            super().__init__('echo', enable_rosout=False)
            self.pub = self.create_publisher(WrenchStamped, f'{ECHO_OWN}/wrench', LOCKSTEP_QOS)
            self.out = WrenchStamped()
            self.create_subscription(PoseStamped, f'{ECHO_OWN}/pose', self.on_pose, LOCKSTEP_QOS)
            for typ, topic in ((TwistStamped, f'{ECHO_OWN}/twist'), (PoseStamped, f'{ECHO_LEAD}/pose'),
                               (TwistStamped, f'{ECHO_LEAD}/twist'), (AccelStamped, f'{ECHO_LEAD}/accel')):
                self.create_subscription(typ, topic, lambda m: None, LOCKSTEP_QOS)

        def on_pose(self, msg):
            self.out.header.stamp = msg.header.stamp
            self.pub.publish(self.out)

    return run_node(lambda executor: EchoNode(), args, prog='echo')


# ====================================================================== part rtf

def bench_rtf(sim_duration: float, log_dir: Path, quiet: bool, dt: float | None = None, record: bool = False) -> dict:
    from geonn_ros.ros.graph_watch import GraphWatch
    from geonn_ros.run import bring_up_graph
    from geonn_ros.scenario import load_scenario
    from geonn_ros.sim import simulate

    overrides = {'duration': sim_duration, **({'dt': dt} if dt else {})}
    sc = load_scenario(CONFIG).with_overrides(**overrides)
    t0 = time.perf_counter()
    simulate(sc, 'nn')
    sim_wall = time.perf_counter() - t0

    # the graph `geonn-ros run --no-viz [--record]` starts; without a recorder the nodes start at once
    spec = GraphSpec(sc, str(CONFIG), overrides={k: float(v) for k, v in overrides.items()}, viz=False,
                     record=log_dir / 'rtf.mcap' if record else None, autostart=not record)
    summary_path = log_dir / 'plant.json'
    log_dir.mkdir(parents=True, exist_ok=True)
    env = ros_env()
    domain = int(env['ROS_DOMAIN_ID'])
    with ProcessGroup(env=env, log_dir=log_dir) as rec_group, ProcessGroup(env=env, log_dir=log_dir) as group:
        for launch in spec.launches(log_dir, domain):
            (rec_group if launch.recorder_group else group).start(launch.name, launch.argv)
        if record:
            with GraphWatch(domain) as watch:                 # run's order: recorder first, plant last
                bring_up_graph(watch, spec, (rec_group, group), log_dir)
        plant_err = group.children['plant'].stderr_path
        deadline = time.monotonic() + 120
        while 'graph up' not in plant_err.read_text(errors='replace'):
            if time.monotonic() > deadline or group['plant'].poll() is not None:
                raise RuntimeError(f'graph did not come up; logs in {log_dir}')
            time.sleep(0.005)
        pids = {n: c.pid for g in (group, rec_group) for n, c in g.children.items()}
        cpu0 = {n: cpu_seconds(p) for n, p in pids.items()}
        last = dict(cpu0)
        deadline = time.monotonic() + 60 + 30 * sim_duration
        while True:                                  # sample before poll(): poll() reaps the plant
            for n, p in pids.items():
                c = cpu_seconds(p)
                if c is not None:
                    last[n] = c
            if group['plant'].poll() is not None:
                break
            if time.monotonic() > deadline:
                raise RuntimeError('run did not finish in time')
            time.sleep(0.02)
        codes = group.stop()
    plant = json.loads(summary_path.read_text())
    steps = plant['steps']
    cpu_us = {n: 1e6 * (last[n] - cpu0[n]) / steps for n in pids}
    res = {'dt': sc.dt, 'recorded': record, 'sim_s': plant['sim_s'], 'steps': steps, 'wall_s': plant['wall_s'],
           'realtime_factor': plant['realtime_factor'], 'missed_steps': plant['missed_steps'], 'exit_codes': codes,
           'cpu_us_per_step': cpu_us,
           'cpu_us_per_step_total': sum(cpu_us.values()), 'inprocess_sim_realtime_factor': sim_duration / sim_wall}
    if not quiet:
        rec = ' (recorded)' if record else ''
        print(f'rtf: {steps} steps of {sc.dt * 1e3:g} ms{rec}, {plant["wall_s"]:.2f} s wall -> '
              f'{plant["realtime_factor"]:.3f}x real time '
              f'(in-process sim: {res["inprocess_sim_realtime_factor"]:.2f}x); missed {plant["missed_steps"]}; '
              f'exit codes {codes}')
        print('     CPU per step [us]: ' + ', '.join(f'{n} {v:.0f}' for n, v in cpu_us.items())
              + f'; total {res["cpu_us_per_step_total"]:.0f}')
    return res


# ====================================================================== part latency

def bench_latency(samples: int, warmup: int, log_dir: Path, quiet: bool) -> dict:
    import rclpy
    from geometry_msgs.msg import AccelStamped, PoseStamped, TwistStamped, WrenchStamped
    from rclpy.experimental import EventsExecutor

    import msg_adapters as ma
    from geonn_ros.metrics import Formation
    from geonn_ros.nodes.common import LOCKSTEP_QOS
    from geonn_ros.scenario import load_scenario
    from geonn_ros.sim import Leader, make_controller

    sc = load_scenario(CONFIG)
    n = samples + warmup
    leader, formation = Leader(sc), Formation(sc.agent(1).offset[None])
    steps = []                                        # the five inputs of each stamp, precomputed
    for k in range(n):
        t, stamp = k * sc.dt, k * sc.dt_ns
        dxi0 = leader.control(t)
        # the agent exactly on its formation reference: an open loop held elsewhere lets the NN
        # weights grow until the output is non-finite (then the agent takes its bad-input path)
        g_d, xi_d, _ = formation.desired(leader.g[0], leader.xi[0], dxi0[0])
        steps.append((ma.matrix_to_pose_stamped(leader.g[0], stamp), ma.xi_to_twist_stamped(leader.xi[0], stamp),
                      ma.dxi_to_accel_stamped(dxi0[0], stamp), ma.xi_to_twist_stamped(xi_d[0], stamp),
                      ma.matrix_to_pose_stamped(g_d[0], stamp)))
        leader.advance(t, sc.dt)

    env = ros_env()
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID')})
    with ProcessGroup(env=env, log_dir=log_dir) as group:
        agent = next(launch for launch in GraphSpec(sc, str(CONFIG), autostart=True).launches(log_dir)
                     if launch.name == 'agent_1')                # agent 1 as `geonn-ros run` starts it
        group.start('agent_1', agent.argv)
        group.start('echo', [sys.executable, __file__, '--echo'])
        rclpy.init()
        try:
            node = rclpy.create_node('latency_probe', enable_rosout=False, start_parameter_services=False)
            executor = EventsExecutor()
            executor.add_node(node)
            targets = {}
            for name, own, lead in (('agent', '/agent_1', '/leader'), ('echo', ECHO_OWN, ECHO_LEAD)):
                pubs = [node.create_publisher(typ, topic, LOCKSTEP_QOS) for typ, topic in
                        ((PoseStamped, f'{lead}/pose'), (TwistStamped, f'{lead}/twist'),
                         (AccelStamped, f'{lead}/accel'), (TwistStamped, f'{own}/twist'),
                         (PoseStamped, f'{own}/pose'))]
                box = {'stamp': -1, 't': 0}

                def on_wrench(msg, box=box):
                    box['t'] = time.perf_counter_ns()
                    box['stamp'] = ma.header_ns(msg)
                node.create_subscription(WrenchStamped, f'{own}/wrench', on_wrench, LOCKSTEP_QOS)
                targets[name] = (pubs, box, own)
            deadline = time.monotonic() + 120
            while not all(all(p.get_subscription_count() >= 1 for p in pubs) and
                          node.count_publishers(f'{own}/wrench') >= 1 for pubs, _, own in targets.values()):
                if time.monotonic() > deadline or any(rc is not None for rc in group.poll().values()):
                    raise RuntimeError(f'agent/echo not up; logs in {log_dir}')
                executor.spin_once(timeout_sec=0.05)
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)

            lat = {name: [] for name in targets}
            pids = {'agent': group['agent_1'].pid, 'echo': group['echo'].pid}
            cpu0 = {}
            for k, msgs in enumerate(steps):
                if k == warmup:
                    cpu0 = {name: cpu_seconds(p) for name, p in pids.items()}
                    wall0 = time.perf_counter()
                stamp = ma.header_ns(msgs[0])
                for name, (pubs, box, _) in targets.items():
                    t0 = time.perf_counter_ns()
                    for pub, msg in zip(pubs, msgs):
                        pub.publish(msg)
                    limit = time.monotonic() + 5.0
                    while box['stamp'] != stamp:
                        if time.monotonic() > limit:
                            raise RuntimeError(f'{name}: no wrench for stamp {stamp}')
                        executor.spin_once(timeout_sec=0.5)
                    if k >= warmup:
                        lat[name].append((box['t'] - t0) / 1e3)
            wall = time.perf_counter() - wall0
            cpu = {name: 1e6 * (cpu_seconds(p) - cpu0[name]) / samples for name, p in pids.items()}
        finally:
            node.destroy_node()
            rclpy.try_shutdown()
        codes = group.stop()
    agent = json.loads((log_dir / 'agent_1.json').read_text())
    # the controller law alone, in this process, on the same inputs
    ctrl, law = make_controller('nn', sc, [1]), []
    for k, msgs in enumerate(steps[:500]):
        g_d, xi_d, dxi_d = formation.desired(*(f(m) for f, m in zip((ma.pose_to_matrix, ma.twist_to_xi,
                                                                       ma.accel_to_dxi), msgs)))
        g, xi = ma.pose_to_matrix(msgs[4])[None], ma.twist_to_xi(msgs[3])[None]
        t0 = time.perf_counter_ns()
        ctrl.step(k * sc.dt, g, xi, g_d, xi_d, dxi_d)
        law.append((time.perf_counter_ns() - t0) / 1e3)

    res = {'samples': samples, 'wall_s': wall, 'exit_codes': codes, 'agent_steps': agent['steps'],
           'agent_bad_input_steps': agent['bad_input_steps'], 'controller_step_us_median': statistics.median(law[100:])}
    for name, xs in lat.items():
        res[name] = {'p50_us': pct(xs, 50), 'p90_us': pct(xs, 90), 'p99_us': pct(xs, 99), 'max_us': max(xs),
                     'mean_us': statistics.fmean(xs), 'cpu_us_per_sample': cpu[name]}
    if not quiet:
        for name in lat:
            r = res[name]
            print(f'latency {name:5s}: p50 {r["p50_us"]:.0f} us, p90 {r["p90_us"]:.0f}, p99 {r["p99_us"]:.0f}, '
                  f'max {r["max_us"]:.0f} (n = {samples}); its CPU per answer {r["cpu_us_per_sample"]:.0f} us')
        print(f'        agent - echo: p50 {res["agent"]["p50_us"] - res["echo"]["p50_us"]:.0f} us; '
              f'NN controller step alone (in process): {res["controller_step_us_median"]:.0f} us; exit codes {codes}; '
              f'agent bad-input steps {res["agent_bad_input_steps"]} of {res["agent_steps"]}')
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--parts', default='rtf,latency', help='comma-separated: rtf, latency')
    ap.add_argument('--sim-duration', type=float, default=5.0, help='rtf: simulated seconds [s]')
    ap.add_argument('--dt', type=float, default=None, help='rtf: control period [s] (default: the config\'s, 1 ms)')
    ap.add_argument('--record', action='store_true', help='rtf: with the recorder, as `geonn-ros run --record`')
    ap.add_argument('--samples', type=int, default=2000, help='latency: measured samples per node')
    ap.add_argument('--warmup', type=int, default=200)
    ap.add_argument('--json', help='write the results here')
    ap.add_argument('--log-dir', help='keep node logs here (default: a temporary directory)')
    ap.add_argument('--quiet', action='store_true')
    ap.add_argument('--echo', action='store_true', help=argparse.SUPPRESS)
    args, ros_args = ap.parse_known_args()
    if args.echo:
        return echo_main(ros_args)
    parts = [p.strip() for p in args.parts.split(',') if p.strip()]
    out = {'host': {'cpus': os.cpu_count(), 'loadavg': os.getloadavg()}, 'python': sys.version.split()[0]}
    with tempfile.TemporaryDirectory(prefix='bench_ros_') as tmp:
        logs = Path(args.log_dir or tmp)
        if 'rtf' in parts:
            out['rtf'] = bench_rtf(args.sim_duration, logs / 'rtf', args.quiet, args.dt, args.record)
        if 'latency' in parts:
            out['latency'] = bench_latency(args.samples, args.warmup, logs / 'latency', args.quiet)
    out['host']['loadavg_end'] = os.getloadavg()
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
    if not args.quiet:
        print(f'load average before/after: {out["host"]["loadavg"]} / {out["host"]["loadavg_end"]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
