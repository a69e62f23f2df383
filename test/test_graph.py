"""ROS graph tests (launch_testing style): real node processes, a probe node, deadlines, exit codes.

Every node runs as its own process through :class:`geonn_ros.ros.launcher.ProcessGroup` (DDS on
this host: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the session's ROS_DOMAIN_ID, see
conftest.py); every ``with`` block stops whatever it started, also when an assertion fails.
The probe is an rclpy node of this pytest process in its own context.

The probe and the graph helpers are in graph_support.py (shared with test_graph_faults and test_colcon).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys

import pytest
from graph_support import (
    IDS,
    METRICS,
    ROOT,
    UP_TIMEOUT,
    Probe,
    expected_subscriptions,
    log_of,
    start_graph,
    stop_each_with,
    wait_stepping,
    write_config,
)
from rosgraph_msgs.msg import Clock
from support import in_process

import msg_adapters as ma
from geonn_ros.graph_spec import GraphSpec
from geonn_ros.ros.launcher import ProcessGroup, ros_env
from geonn_ros.run import END_STOP_GRACE_S, run_graph
from geonn_ros.scenario import load_scenario

# ----------------------------------------------------------------------------------------------
# 1 + 3: the graph comes up decentralized; SIGINT / SIGTERM end every node with exit 0 in < 5 s

@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_graph_is_decentralized_and_stops_cleanly_on(sig, tmp_path):
    config = write_config(tmp_path / 'long.yaml', duration=1000.0)
    with ProcessGroup(env=ros_env(), log_dir=tmp_path / 'logs') as group, Probe() as probe:
        clock = probe.collect(Clock, '/clock')
        start_graph(group, config, tmp_path)
        names = {'leader', 'plant', *(f'agent_{i}' for i in IDS)}
        probe.spin_until(lambda: names <= set(probe.node.get_node_names()), UP_TIMEOUT, f'nodes {sorted(names)}')
        wait_stepping(probe, clock, group, min_t=0.02)
        for i in IDS:
            subs, pubs = probe.wait_topics(f'agent_{i}', expected_subscriptions(i),
                                           {f'/agent_{i}/wrench', '/diagnostics'})
            assert subs == expected_subscriptions(i), f'agent_{i} subscribes to {sorted(subs)}'
            others = [t for t in subs | pubs for j in IDS if j != i and t.startswith(f'/agent_{j}/')]
            assert not others, f'agent_{i} touches other agents\' topics: {others}'
        # the plant drives: it publishes /clock and every agent's state, and reads every wrench
        probe.wait_topics('plant', {f'/agent_{i}/wrench' for i in IDS}, {'/clock'})
        probe.wait_topics('leader', pubs={'/leader/pose', '/leader/twist', '/leader/accel'})
        t_before = ma.clock_to_ns(clock[-1][1])
        probe.spin_for(0.3)
        assert ma.clock_to_ns(clock[-1][1]) > t_before, 'lockstep stalled'

        codes, elapsed = stop_each_with(group, sig)
        assert codes == {n: 0 for n in codes}, f'exit codes after {sig.name}: {codes}; logs in {group.log_dir}'
        assert elapsed < END_STOP_GRACE_S, f'{sig.name}: nodes took {elapsed:.2f} s to exit'
        assert not group.running()
        assert 'Traceback' not in ''.join(log_of(group, n) for n in names)


# ----------------------------------------------------------------------------------------------
# 2: lockstep run == `geonn-ros sim` (same config and seed) on every metric

def test_lockstep_run_matches_in_process_sim(tmp_path):
    config = write_config(tmp_path / 'short.yaml', settle_time=0.5, duration=1.5)
    sim = in_process(['sim', '--config', str(config), '--json'])
    assert sim.returncode == 0, sim.stderr
    sim = json.loads(sim.stdout)
    run = run_graph(GraphSpec(load_scenario(config), str(config), timeout=150.0))
    assert run['failed'] == [] and set(run['exit_codes'].values()) == {0}, run
    assert run['mode'] == 'lockstep' and run['steps'] == 1500
    assert (run['controller'], run['duration'], run['dt'], run['seed']) == \
        (sim['controller'], sim['duration'], sim['dt'], sim['seed'])
    assert [a['id'] for a in run['agents']] == [a['id'] for a in sim['agents']] == list(IDS)
    for ran, ref in zip(run['agents'], sim['agents']):
        assert ran['steps'] == 1500 and ran['missed_steps'] == 0 and ran['bad_input_steps'] == 0
        assert ran['diverged'] is ref['diverged'] is False
        for key in METRICS:
            assert ref[key] is not None and math.isfinite(ref[key]), (key, ref)
            assert ran[key] == pytest.approx(ref[key], rel=0, abs=1e-9), f'agent {ran["id"]} {key}'


# ----------------------------------------------------------------------------------------------
# managed nodes: brought up over the standard lifecycle services, as any orchestrator can

@contextlib.contextmanager
def _serving(served, *others):
    """Spin the private node ``served`` (graph_watch.private_node's triple) in a thread while the block
    runs; then close it and ``others`` (servers nobody spins: their requests are taken by nobody)."""
    import threading

    from geonn_ros.ros.graph_watch import close_private
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            served[2].spin_once(timeout_sec=0.05)
    spinner = threading.Thread(target=spin)
    spinner.start()
    try:
        yield
    finally:
        stop.set()
        spinner.join(5)
        for private in (*others, served):
            close_private(*private)


@pytest.mark.parametrize('state_after, failed', [('inactive', []), ('unconfigured', ['mute (no answer)'])])
def test_a_lost_transition_answer_is_recovered_from_the_nodes_state(monkeypatch, state_after, failed):
    """A change_state call whose response never comes (rmw_fastrtps drops it when the server's
    response writer has not matched the client yet; here: a server nobody spins): after
    LOST_ANSWER_S the watch asks GetState; the goal state counts as done, any other state leaves
    the call unanswered."""
    from lifecycle_msgs.msg import State
    from lifecycle_msgs.srv import ChangeState, GetState

    from geonn_ros.ros import graph_watch
    from geonn_ros.ros.graph_watch import GraphWatch, private_node
    monkeypatch.setattr(graph_watch, 'LOST_ANSWER_S', 0.5)
    mute = private_node('mute_transitions')                 # never spun: requests taken by nobody
    mute[1].create_service(ChangeState, '/mute/change_state', lambda req, resp: resp)
    served = private_node('mute_state')

    def get_state(request, response):
        response.current_state = State(label=state_after)
        return response

    served[1].create_service(GetState, '/mute/get_state', get_state)
    with _serving(served, mute), GraphWatch(int(os.environ['ROS_DOMAIN_ID'])) as watch:
        assert watch.change_state(['mute'], 'configure', 5.0 if failed else 30.0) == failed


def test_a_lost_state_answer_is_asked_again(monkeypatch):
    """A GetState call whose response never comes (its only server at the time is one nobody spins;
    a server that answers joins 1 s later and, volatile, never sees that first request): after
    LOST_ANSWER_S the watch asks again and gets the state, instead of waiting the whole timeout
    out (a graph test once waited 90 s for an agent's first state)."""
    import threading
    import time

    from lifecycle_msgs.msg import State
    from lifecycle_msgs.srv import GetState

    from geonn_ros.ros import graph_watch
    from geonn_ros.ros.graph_watch import GraphWatch, close_private, private_node
    monkeypatch.setattr(graph_watch, 'LOST_ANSWER_S', 0.5)
    mute = private_node('late_mute')                        # never spun: its requests are taken by nobody
    mute[1].create_service(GetState, '/late/get_state', lambda req, resp: resp)
    nodes, stop = [mute], threading.Event()

    def get_state(request, response):
        response.current_state = State(label='inactive')
        return response

    def serve_later():
        if stop.wait(1.0):
            return
        served = private_node('late_served')
        nodes.append(served)
        served[1].create_service(GetState, '/late/get_state', get_state)
        while not stop.is_set():
            served[2].spin_once(timeout_sec=0.05)
    server = threading.Thread(target=serve_later)
    server.start()
    try:
        with GraphWatch(int(os.environ['ROS_DOMAIN_ID'])) as watch:
            t0 = time.monotonic()
            assert watch.state('late', timeout=30.0) == 'inactive'
            assert time.monotonic() - t0 < 20.0
    finally:
        stop.set()
        server.join(5)
        for private in nodes:
            close_private(*private)


REQUEST = '{agent: 2, axes: [0], efficiency: 0.5}'


@pytest.mark.parametrize('values, answer', [
    (['', REQUEST], (True, '')),           # held after the request, not before: it was accepted, its answer lost
    (['', ''], None),                      # never held: refused or not taken, unknown (no answer)
    ([REQUEST, REQUEST], None)])           # held before already: cannot tell (no answer)
def test_a_lost_set_parameter_answer_is_recovered_from_the_parameter(monkeypatch, values, answer):
    """A SetParameters call whose response never comes (here: a server nobody spins): a set is not
    asked twice (`geonn-ros fault` would add a second event); after LOST_ANSWER_S the watch reads the
    parameter (GetParameters), and only a value that is the request now and was not before counts
    as accepted."""
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import GetParameters, SetParameters

    from geonn_ros.ros import graph_watch
    from geonn_ros.ros.graph_watch import GraphWatch, private_node
    monkeypatch.setattr(graph_watch, 'LOST_ANSWER_S', 0.5)
    mute = private_node('mute_params')                      # never spun: its requests are taken by nobody
    mute[1].create_service(SetParameters, '/mute/set_parameters', lambda req, resp: resp)
    served, asked = private_node('mute_params_get'), []

    def get_parameters(request, response):                  # the first answer: before the set; then after
        asked.append(list(request.names))
        value = values[min(len(asked) - 1, len(values) - 1)]
        response.values = [ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)]
        return response
    served[1].create_service(GetParameters, '/mute/get_parameters', get_parameters)
    with _serving(served, mute):
        with GraphWatch(int(os.environ['ROS_DOMAIN_ID'])) as watch:
            assert watch.set_string_parameter('mute', 'fault', REQUEST, 30.0 if answer else 4.0) == answer
        assert asked and all(names == ['fault'] for names in asked), asked
        assert len(asked) >= 2 if values[0] != REQUEST else len(asked) == 1   # read again only if it can tell


def test_managed_nodes_are_brought_up_over_the_lifecycle_services(tmp_path):
    """autostart:=false: every node waits unconfigured; configured, the plant does not step;
    activated (plant last), the run equals `sim`; a shutdown transition ends a node with exit 0."""
    import time

    from geonn_ros.ros.graph_watch import GraphWatch

    config = write_config(tmp_path / 'lc.yaml', settle_time=0.1, duration=0.3)
    sim = in_process(['sim', '--config', str(config), '--json'])
    assert sim.returncode == 0, sim.stderr
    ref = {a['id']: a for a in json.loads(sim.stdout)['agents']}
    env = ros_env()
    names = ['leader', *(f'agent_{i}' for i in IDS), 'plant']
    with ProcessGroup(env=env, log_dir=tmp_path / 'logs') as group, Probe() as probe, \
            GraphWatch(int(env['ROS_DOMAIN_ID'])) as watch:
        clock = probe.collect(Clock, '/clock')
        start_graph(group, config, tmp_path, autostart=False)
        for n in names:
            assert watch.state(n, timeout=UP_TIMEOUT) == 'unconfigured', n
        # every parameter is read once, at start-up: a later set is refused, not silently ignored
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        for node, name, value in (('agent_1', 'gains.kp', 1.0), ('agent_1', 'metrics_out', '/tmp/x.json'),
                                  ('plant', 'wrench_timeout', 0.5), ('leader', 'nn.rho1', 1.0)):
            def request(name=name, value=value):
                return SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
            got = watch._call_all(SetParameters, {node: f'/{node}/set_parameters'}, request, 30.0)[node]
            assert not isinstance(got, str), got
            assert not got.results[0].successful and 'read-only' in got.results[0].reason, (node, name, got)
        assert watch.change_state(names, 'configure', 30.0) == []
        assert {n: watch.state(n, timeout=30.0) for n in names} == dict.fromkeys(names, 'inactive')
        probe.spin_for(1.0)
        assert clock == [], 'an inactive plant stepped'
        assert watch.change_state(names[:-1], 'activate', 30.0) == []
        assert watch.change_state(['plant'], 'activate', 30.0) == []
        assert group.wait_for('plant', timeout=60.0)['plant'] == 0, log_of(group, 'plant')
        probe.spin_until(lambda: len(clock) >= 300, 10.0, 'every /clock of the run')
        assert len(clock) == 300
        assert watch.change_state(names[:-1], 'shutdown', 30.0) == []
        deadline = time.monotonic() + 60.0                  # four exits of ~0.45 CPU-s each, loaded CI
        while any(rc is None for rc in group.poll().values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        codes = group.poll()
    assert codes == dict.fromkeys(names, 0), codes
    for i in IDS:
        ran = json.loads((tmp_path / f'agent_{i}.json').read_text())
        assert ran['steps'] == 300
        for key in METRICS:
            assert ran[key] == pytest.approx(ref[i][key], rel=0, abs=1e-9), (i, key)


def test_run_agents_n_equals_sim_agents_n_and_verifies(tmp_path):
    """`run --agents N` gives every node the same generated team: = `sim --agents N` bit for bit."""
    import os
    env = {k: v for k, v in os.environ.items() if k != 'ROS_DOMAIN_ID'}        # run leases a domain of its own
    env.pop('GEONN_ROS_DOMAIN_LEASE', None)
    args = ['--config', str(ROOT / 'config' / 'paper.yaml'), '--agents', '4', '--duration', '0.3', '--json',
            '--quiet']
    sim = in_process(['sim', *args])
    assert sim.returncode == 0, sim.stderr
    bag = tmp_path / 'four.mcap'
    run = subprocess.run([sys.executable, '-m', 'geonn_ros.cli', 'run', *args, '--record', str(bag)],
                         capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert run.returncode == 0, run.stderr
    assert (json.loads(run.stdout)['hosting'], json.loads(run.stdout)['agents_per_process']) == ('node', 1)
    got, want = json.loads(run.stdout)['agents'], json.loads(sim.stdout)['agents']
    assert [a['id'] for a in got] == [1, 2, 3, 4]
    for a, b in zip(got, want):
        assert {k: a[k] for k in METRICS} == {k: b[k] for k in METRICS}
    ver = in_process(['verify', str(bag)])
    assert ver.returncode == 0 and 'agents [1, 2, 3, 4]' in ver.stdout, ver.stdout + ver.stderr
