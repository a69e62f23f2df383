"""Real time's budget before t = 0 (geonn_ros/budget.py; issue 17, item 9): the arithmetic on given
figures, the measurement on this machine, `run --realtime` refusing a graph the machine cannot hold,
and every real-time node warm before t = 0."""
from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from geonn_ros import budget, topics
from geonn_ros.graph_spec import graph_topics

ROOT = Path(__file__).resolve().parents[1]

#: figures of the order measured on this 2-core machine, idle (docs/REALTIME.md, the budget)
IDLE = budget.Costs(agent_step_ms=0.05, agent_step_p90_ms=0.09, agent_mean_ms=0.07, leader_tick_ms=0.06,
                    plant_tick_ms=0.035, publish_ms=0.09, take_ms=0.04, timer_ms=0.09, viz_frame_ms=2.5)


def graph(n: int = 3, dt: float = 0.005, record: bool = False, viz: bool = True) -> budget.Graph:
    ids = list(range(1, n + 1))
    return budget.Graph(ids, dt, record, viz, graph_topics(ids, True, viz))


def own_domain_env(domain_id: int) -> dict:
    from geonn_ros.ros.launcher import LEASE_ENV
    return {**os.environ, 'PYTHONPATH': str(ROOT), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
            'ROS_DOMAIN_ID': str(domain_id), LEASE_ENV: str(domain_id)}


# ---------------------------------------------------------------------------------- arithmetic

def test_one_agent_load_is_eq_b1_by_hand():
    """One agent, no viz, no recorder: its five inputs taken, its wrench (read by the plant), monitor
    and /diagnostics (read by nobody) published, its step, its fallback timer and watchdog."""
    c = budget.Costs(agent_step_ms=0.1, agent_step_p90_ms=0.2, agent_mean_ms=0.1, leader_tick_ms=0.2,
                     plant_tick_ms=0.05, publish_ms=0.1, take_ms=0.05, timer_ms=0.02)
    g = graph(1, 0.01, viz=False)
    per_node, need, per_s = budget.graph_load(g, c)
    f = 100.0
    agent = 1e-3 * (5 * f * 0.05 + f * (1 + 0.1 + 0.1) * 0.1 + f * 0.1 + (4 * f + 2) * 0.02)
    assert per_node['agent'] == pytest.approx(agent)
    # the leader publishes 3 topics to one agent at f, ticks at f
    assert per_node['leader'] == pytest.approx(1e-3 * (3 * f * 0.1 + f * (0.2 + 0.02)))
    # the plant: 1 kHz ticks, pose + twist (one reader each) and truth (the run's progress line) at f / 10,
    # one wrench taken per period, its watchdog
    plant = 1e-3 * (1000 * (0.05 + 0.02) + 2 * f * 0.1 + f / 10 * 0.1 + f * 0.05 + 2 * 0.02)
    assert per_node['plant'] == pytest.approx(plant)
    assert need == pytest.approx(sum(per_node.values()))
    assert per_s == pytest.approx(5 * f + f + f / 10)             # the agent's five, the plant's wrench, truth


def test_every_graph_topic_has_a_rate_and_readers():
    g = graph(3, 0.005, record=True)
    table = budget.deliveries(g)
    assert set(table) == set(g.topics)
    pub, rate, readers = table[topics.LEADER_POSE]
    assert (pub, rate, readers) == ('leader', 200.0, {'agent': 3, 'viz': 1, 'recorder': 1})
    assert table[topics.agent_wrench(2)] == ('agent', 200.0, {'plant': 1, 'viz': 1, 'recorder': 1})
    assert table[topics.DIAGNOSTICS][1] == pytest.approx(3 * 200 / budget.MONITOR_EVERY)
    # the leader's writers: /leader/pose to 5 readers, twist and accel to 4 each (eq. B1's fan-out)
    c = budget.Costs(agent_step_ms=0, agent_step_p90_ms=0, agent_mean_ms=0, leader_tick_ms=0, plant_tick_ms=0,
                     publish_ms=1.0, take_ms=0, timer_ms=0)
    fan = [1 + budget.EXTRA_READER * (k - 1) for k in (5, 4, 4)]
    assert budget.graph_load(g, c)[0]['leader'] == pytest.approx(200 * sum(fan) * 1e-3)


def test_default_realtime_graph_is_ok_on_an_idle_machine_and_tight_on_a_busy_one():
    idle = budget.evaluate(graph(), IDLE, budget.Machine(2.0, 0.05))
    assert idle.verdict == budget.FITS, idle.as_dict()
    assert 0.5 < idle.need < 1.4 and idle.worst_node == 'plant'
    recorded = budget.evaluate(graph(record=True), IDLE, budget.Machine(2.0, 0.05))
    assert recorded.verdict in (budget.FITS, budget.TIGHT) and recorded.need > idle.need
    busy = budget.evaluate(graph(record=True), IDLE, budget.Machine(2.0, 1.5))
    assert busy.verdict == budget.TIGHT, busy.as_dict()
    line = busy.line()
    assert line.startswith('warning: real time at 200 Hz with 3 agents is tight on this machine: ')
    assert '0.5 of 2 cores are free' in line and '--rt-priority' in line and '\n' not in line


def test_a_machine_five_times_slower_cannot_hold_the_default_graph():
    """Issue 17 item 9: bench_core's NN step 73 us instead of 14 us; everything else as much slower."""
    slow = budget.Costs(**{k: 5 * v for k, v in vars(IDLE).items()})
    b = budget.evaluate(graph(), slow, budget.Machine(2.0, 0.0))
    assert b.verdict == budget.CANNOT and b.rho > budget.RHO_REFUSE, b.as_dict()


def test_refusal_line_names_the_figures():
    b = budget.evaluate(graph(40, 0.001), IDLE, budget.Machine(2.0, 0.9))
    assert b.verdict == budget.CANNOT
    line = b.line()
    assert re.match(r'this machine cannot hold real time at 1000 Hz with 40 agents: the graph needs ~[0-9.]+ '
                    r'CPU-s per s, 1\.1 of 2 cores are free', line), line
    assert re.search(r'; busiest node (leader|plant) ~\d+% of a core \(', line), line
    for needle in ('NN step 0.05 ms', 'delivery 0.13 ms', 'try --rt-priority 10',
                   'a longer control period (dt) or fewer agents', '--no-budget runs anyway'):
        assert needle in line, (needle, line)
    assert '\n' not in line
    assert json.loads(json.dumps(b.as_dict()))['verdict'] == 'cannot hold'


def test_one_node_over_70_percent_of_a_core_cannot_hold_even_with_cores_to_spare():
    b = budget.evaluate(graph(1, 0.0005, viz=False), IDLE, budget.Machine(64.0, 0.0))
    assert b.rho < budget.RHO_TIGHT and b.worst_load > budget.NODE_REFUSE
    assert b.verdict == budget.CANNOT and any('of a core' in r for r in b.reasons)


def test_the_fair_share_of_a_busy_machine():
    """eq. B2: with both cores busy, 6 node processes against 2 busy ones get 6 / 8 of the machine."""
    verdict, available, free, rho, _ = budget.judge(1.0, {'plant': 0.3, 'agent': 0.2}, budget.Machine(2.0, 2.0), 6)
    assert free == 0.0 and available == pytest.approx(1.5) and rho == pytest.approx(1 / 1.5)
    assert verdict == budget.FITS
    assert budget.judge(1.0, {'plant': 0.3}, budget.Machine(2.0, 0.0), 6)[1] == pytest.approx(2.0)


def test_under_rt_priority_the_others_load_does_not_count():
    """SCHED_FIFO nodes run before any normal work: C x the kernel's RT share, whatever B is; a
    refusal then suggests no --rt-priority."""
    busy = budget.Machine(2.0, 2.0, rt_share=0.95)
    b = budget.evaluate(graph(record=True), IDLE, busy, rt_priority=True)
    assert b.available == pytest.approx(1.9) and b.verdict in (budget.FITS, budget.TIGHT), b.as_dict()
    big = budget.evaluate(graph(40, 0.001), IDLE, busy, rt_priority=True)
    assert big.verdict == budget.CANNOT and '--rt-priority' not in big.line()
    assert 'SCHED_FIFO may use 1.9' in big.line()


def test_the_model_counts_the_nodes_defaults():
    """MONITOR_EVERY, TRUTH_EVERY, PLANT_TICK_S and the fallback timer are the nodes' own defaults."""
    agent = (ROOT / 'geonn_ros' / 'nodes' / 'agent.py').read_text()
    plant = (ROOT / 'geonn_ros' / 'nodes' / 'plant.py').read_text()
    assert re.search(rf"declare\(self, 'monitor_every', {budget.MONITOR_EVERY},", agent)
    assert re.search(rf"create_timer\(self\.control_period / {budget.FALLBACK_PER_PERIOD},", agent)
    assert re.search(rf"declare\(self, 'truth_every', {budget.TRUTH_EVERY},", plant)
    assert re.search(rf"declare\(self, 'integration_period', {budget.PLANT_TICK_S},", plant)
    assert f'create_timer({1 / budget.WATCHDOG_HZ}, self._watchdog' in agent
    assert f'create_timer({1 / budget.WATCHDOG_HZ}, self._check_publishers' in plant


def test_kernel_costs_are_measured_warm_and_quickly():
    from geonn_ros.scenario import load_scenario
    sc = load_scenario(ROOT / 'config' / 'realtime.yaml')
    t0 = time.monotonic()
    k = budget.measure_kernels(sc, 'nn', sc.dt)
    assert time.monotonic() - t0 < 10.0
    assert all(math.isfinite(v) and v > 0 for v in k.values()), k
    assert k['agent_step_ms'] <= k['agent_step_p90_ms'] and k['agent_step_ms'] < 5.0


# ---------------------------------------------------------------------------------- on this machine

def test_measurement_on_this_machine_is_quick_finite_and_positive():
    """The whole measurement (kernels, rclpy delivery in a domain of its own, /proc/stat) as
    `run --realtime` makes it: a few seconds at most, every figure finite and positive."""
    from geonn_ros.ros import delivery
    from geonn_ros.scenario import load_scenario
    sc = load_scenario(ROOT / 'config' / 'realtime.yaml')
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    t0 = time.monotonic()
    b = budget.measure(sc, 'nn', graph(), lambda: delivery.measure(3, True))
    wall = time.monotonic() - t0
    assert wall < 30.0 and b.wall_s <= wall          # 2.1 s here; guards against minutes, not load
    costs = vars(b.costs)
    assert all(math.isfinite(v) and v > 0 for v in costs.values()), costs
    assert b.machine.cores >= 1 and 0 <= b.machine.others_busy <= b.machine.cores
    assert b.need > 0 and math.isfinite(b.rho) and b.verdict in (budget.FITS, budget.TIGHT, budget.CANNOT)


def test_run_refuses_a_realtime_graph_this_machine_cannot_hold(tmp_path):
    """40 agents at 1 kHz: one line, exit 2, within seconds, and no node was started."""
    from geonn_ros.ros.launcher import DomainLease
    cfg = tmp_path / 'big.yaml'
    cfg.write_text(f'/**:\n  ros__parameters:\n    extends: {ROOT / "config" / "realtime.yaml"}\n'
                   '    dt: 0.001\n    plant_substeps: 1\n    agents: 40\n')
    logs = tmp_path / 'logs'
    with DomainLease() as lease:
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, '-m', 'geonn_ros.cli', 'run', '--config', str(cfg), '--realtime',
                            '--duration', '2', '--log-dir', str(logs), '--json'], capture_output=True, text=True,
                           cwd=ROOT, env=own_domain_env(lease.domain_id), timeout=400)
        wall = time.monotonic() - t0
    # a cold kernel cache (sources changed since `geonn-ros compile`) adds the two compile lines first
    lines = [ln for ln in r.stderr.strip().splitlines()
             if not re.match(r"geonn-ros run: (compiling \d+ kernels into numba's cache|kernels compiled in )", ln)]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith('geonn-ros run: error: this machine cannot hold real time at '
                                                   '1000 Hz with 40 agents: the graph needs ~'), r.stderr
    assert '--no-budget runs anyway' in lines[0] and r.stdout == ''
    assert not list(logs.iterdir()), 'a node was started'                # nodes log here: none started
    compiled = re.search(r'kernels compiled in (\d+) s', r.stderr)   # a cold cache's one-off, not the check's
    assert wall - (float(compiled.group(1)) + 1.0 if compiled else 0.0) < 60.0, wall


def test_every_realtime_node_is_warm_before_t0():
    """Plant, leader, agent and viz call every kernel their real-time callbacks use while they start
    (test/warm_check.py: each node in a fresh interpreter, its callbacks called after its warm-up)."""
    r = subprocess.run([sys.executable, str(ROOT / 'test' / 'warm_check.py')], capture_output=True, text=True,
                       cwd=ROOT, env={**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    late = json.loads(r.stdout.strip().splitlines()[-1])
    assert late == {'plant': [], 'leader': [], 'agent': [], 'viz': []}, late
