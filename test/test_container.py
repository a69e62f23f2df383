"""Several agents in one process (nodes/container.py, `run --hosting container`): each agent is a
node of its own with only its own topics, and the lockstep run equals `sim` bit for bit.

The two graph tests start node processes (conftest.GRAPH_TESTS); the rest is unit: how the team
is split into processes, the container's argument checks, the start-up watch's log of a node
hosted in a container.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest
from graph_support import (
    CONFIG,
    METRICS,
    ROOT,
    UP_TIMEOUT,
    Probe,
    expected_subscriptions,
    log_of,
    stop_each_with,
    wait_stepping,
    write_config,
)
from rosgraph_msgs.msg import Clock
from support import in_process

from geonn_ros.bringup import StartupWatch
from geonn_ros.graph_spec import (
    AUTO_NODE_MAX,
    agent_processes,
    agents_per_process,
    container_argv,
    container_name,
    node_argv,
)
from geonn_ros.nodes.container import parse_ids
from geonn_ros.ros.launcher import ProcessGroup, ros_env


def test_the_team_is_split_into_consecutive_ids_per_process():
    assert agent_processes([1, 2, 3, 4, 5], 2) == [[1, 2], [3, 4], [5]]
    assert agent_processes([1, 2, 3], 1) == [[1], [2], [3]]
    assert agent_processes([1, 2, 3], 10) == [[1, 2, 3]]
    assert agents_per_process('node', 30) == 1
    assert agents_per_process('container', 30, cores=2) == 15
    assert agents_per_process('container', 3, cores=2) == 2
    assert agents_per_process('container', 30, per_process=4, cores=2) == 4
    assert agents_per_process('auto', AUTO_NODE_MAX, cores=2) == 1            # the default: node up to 10 agents,
    assert agents_per_process('auto', AUTO_NODE_MAX + 1, cores=2) == 6        # containers above (one per core)
    assert container_name([1, 2, 3]) == 'agents_1-3' and container_name([7]) == 'agents_7'


def test_container_ids_are_checked():
    assert parse_ids('1,2, 3') == [1, 2, 3]
    for bad in ('', '1,1', 'a', '-1'):
        with pytest.raises(ValueError):
            parse_ids(bad)


def test_container_refuses_bad_ids_and_a_node_name_remap(tmp_path):
    for argv in (['--ids', '1,1'], ['--ids', '1', '--ros-args', '-r', '__node:=x']):
        r = subprocess.run([sys.executable, '-m', 'geonn_ros.nodes.container', *argv], capture_output=True,
                           text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 2 and r.stderr.count('\n') == 1 and r.stderr.startswith('agents: error:'), r.stderr


def test_startup_watch_reads_a_hosted_node_in_its_containers_log(tmp_path):
    (tmp_path / 'agents_1-2.err').write_text('agent_1: starting: loading kernels\nagent_2: starting: loading kernels\n')

    class Group:
        log_dir = tmp_path

        def poll(self):
            return {'agents_1-2': None}

    watch = StartupWatch([Group()], hosted_by={'agent_1': 'agents_1-2', 'agent_2': 'agents_1-2'})
    assert watch.status('agent_2') == 'loading kernels'
    assert watch.status('agent_3') == 'starting Python (nothing logged yet)'


def test_agents_in_a_container_are_nodes_of_their_own_with_only_their_own_topics(tmp_path):
    """One container process with agents 1-3 (one context, one executor): three nodes, each with
    its own name, its own subscriptions (decentralization, docs/DESIGN.md 7.6) and its own summary;
    no node of the process's own; SIGINT ends it with exit 0."""
    config = write_config(tmp_path / 'long.yaml', duration=1000.0)
    ids = (1, 2, 3)
    common = {'config': str(config)}
    with ProcessGroup(env=ros_env(), log_dir=tmp_path / 'logs') as group, Probe() as probe:
        clock = probe.collect(Clock, '/clock')
        group.start('leader', node_argv('leader', common))
        group.start('agents', container_argv(ids, tmp_path, common))
        group.start('plant', node_argv('plant', {**common, 'summary_out': str(tmp_path / 'plant.json')}))
        names = {'leader', 'plant', *(f'agent_{i}' for i in ids)}
        probe.spin_until(lambda: names <= set(probe.node.get_node_names()), UP_TIMEOUT, f'nodes {sorted(names)}')
        wait_stepping(probe, clock, group, min_t=0.02)
        ours = {n for n in probe.node.get_node_names() if n != 'graph_probe'}
        assert ours == names, f'the graph holds {sorted(ours)}'
        for i in ids:
            subs, pubs = probe.wait_topics(f'agent_{i}', expected_subscriptions(i),
                                           {f'/agent_{i}/wrench', '/diagnostics'})
            assert subs == expected_subscriptions(i), f'agent_{i} subscribes to {sorted(subs)}'
            others = [t for t in subs | pubs for j in ids if j != i and t.startswith(f'/agent_{j}/')]
            assert not others, f'agent_{i} touches other agents\' topics: {others}'
        codes, _ = stop_each_with(group, signal.SIGINT)
        assert codes == {n: 0 for n in codes}, f'exit codes: {codes}; logs in {group.log_dir}'
        assert 'Traceback' not in log_of(group, 'agents')
    for i in ids:
        summary = json.loads((tmp_path / f'agent_{i}.json').read_text())
        assert summary['id'] == i and summary['steps'] > 0


def test_container_hosting_lockstep_run_equals_sim_bit_for_bit(tmp_path):
    """`run --agents 4 --hosting container --agents-per-process 2` (two containers of two agents),
    recorded, = `sim --agents 4` on every metric, bit for bit (settle_time 0.1 s, so that every
    settled metric is a number), and verify passes on its recording."""
    config = write_config(tmp_path / 'short.yaml', settle_time=0.1)
    env = {k: v for k, v in os.environ.items() if k not in ('ROS_DOMAIN_ID', 'GEONN_ROS_DOMAIN_LEASE')}
    args = ['--config', str(config), '--agents', '4', '--duration', '0.3', '--json', '--quiet']
    sim = in_process(['sim', *args])
    assert sim.returncode == 0, sim.stderr
    bag = tmp_path / 'four.mcap'
    run = subprocess.run([sys.executable, '-m', 'geonn_ros.cli', 'run', *args, '--hosting', 'container',
                          '--agents-per-process', '2', '--record', str(bag), '--log-dir', str(tmp_path / 'logs')],
                         capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert run.returncode == 0, run.stderr
    assert sorted(p.name for p in (tmp_path / 'logs').glob('agents_*.err')) == ['agents_1-2.err', 'agents_3-4.err']
    assert not list((tmp_path / 'logs').glob('agent_?.err')), 'an agent ran in a process of its own'
    out = json.loads(run.stdout)
    assert (out['hosting'], out['agents_per_process']) == ('container', 2)     # what ran, in the JSON
    got, want = out['agents'], json.loads(sim.stdout)['agents']
    assert [a['id'] for a in got] == [b['id'] for b in want] == [1, 2, 3, 4]
    for a, b in zip(got, want):
        assert all(b[k] is not None for k in METRICS), b
        assert {k: a[k] for k in (*METRICS, 'diverged')} == {k: b[k] for k in (*METRICS, 'diverged')}
    ver = in_process(['verify', str(bag)])
    assert ver.returncode == 0 and 'agents [1, 2, 3, 4]' in ver.stdout, ver.stdout + ver.stderr


def test_run_refuses_agents_per_process_without_container_hosting_and_with_hosts():
    for extra, words in ((['--agents-per-process', '2'], '--hosting container'),
                         (['--hosting', 'container', '--hosts'], '--hosting node')):
        r = in_process(['run', '--config', str(CONFIG), '--duration', '0.01', *extra])   # raises past the checks
        assert r.returncode == 2 and words in r.stderr, r.stderr

