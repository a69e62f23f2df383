"""Fault events in the graph (docs/DESIGN.md section 5.9): a scenario `faults:` list in a lockstep
`geonn-ros run` = `geonn-ros sim` bit for bit; a fault injected live with `geonn-ros fault` (the
plant's `fault` parameter over its standard parameter service) is applied, published on
/plant/events, recorded, marks the run as poked, and `sim --events-from` the recording reproduces
the run's metrics exactly; bad requests are refused with the reason; verify passes.

Every process: DDS on this host and the session's domain (conftest.py); `run` stops its own nodes,
and every process started here is waited for or killed in a finally block.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import yaml
from graph_support import CONFIG, METRICS, ROOT
from support import geonn_ros, in_process

CLI = [sys.executable, '-m', 'geonn_ros.cli']


def _config(tmp_path, **params):
    doc = yaml.safe_load(CONFIG.read_text())
    doc['/**']['ros__parameters'].update({'settle_time': 0.1, **params})
    path = tmp_path / 'faults.yaml'
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _cli(*args, timeout=300, **kw):
    """`geonn-ros <args>` (support.geonn_ros: sim, verify and report in this process; run, and fault /
    disturb / gains asking the running graph's nodes, as processes)."""
    return geonn_ros(*args, timeout=timeout, cwd=ROOT, **kw)


def _metrics(summary):
    return {a['id']: {k: a[k] for k in METRICS} for a in summary['agents']}


def _recorded_events(bag):
    from geonn_ros.recording import open_recording, recorded_events
    rec = open_recording(str(bag))
    try:
        return recorded_events(rec), rec.counts.get('/plant/events', 0)
    finally:
        rec.close()


def test_scenario_faults_in_a_lockstep_run_equal_sim_and_are_recorded(tmp_path):
    config = _config(tmp_path, duration=0.6, faults={
        'f1': {'t': 0.2, 'agent': 2, 'axes': [0, 4], 'efficiency': 0.2},
        'f2': {'t': 0.3, 'agent': 1, 'axes': [3], 'efficiency': 0.5, 'ramp': 0.1, 'duration': 0.2}})
    sim = _cli('sim', '--config', config, '--json', '--quiet')
    assert sim.returncode == 0, sim.stderr
    bag = tmp_path / 'sched.mcap'
    run = _cli('run', '--config', config, '--json', '--quiet', '--record', bag)
    assert run.returncode == 0, run.stderr
    got, want = json.loads(run.stdout), json.loads(sim.stdout)
    assert _metrics(got) == _metrics(want)                          # bit for bit
    assert [(e['agent'], e['t'], e['step'], e['source']) for e in got['events']] == \
        [(2, 0.2, 200, 'scenario'), (1, 0.3, 300, 'scenario')]
    assert 'poked' not in got and [e['t'] for e in want['events']] == [0.2, 0.3]
    events, n = _recorded_events(bag)
    assert n == 2 and [(e.agent, e.t, e.efficiency) for e in events] == [(2, 0.2, 0.2), (1, 0.3, 0.5)]
    ver = _cli('verify', bag, timeout=120)
    assert ver.returncode == 0, ver.stdout + ver.stderr
    rep = _cli('report', bag, '--out', tmp_path / 'report', '--json', '--animation')
    assert rep.returncode == 0, rep.stderr
    assert [e['t'] for e in json.loads(rep.stdout)['events']] == [0.2, 0.3]
    from PIL import Image  # the formation flying, 10 frames per s: t = 0, 0.1, ..., 0.5 (the last step is 0.599 s)
    assert Image.open(tmp_path / 'report' / 'formation.gif').n_frames == 6


def _plant_stepping(log_dir) -> bool:
    return any('graph up' in p.read_text(errors='replace') for p in log_dir.glob('plant.*'))


def test_a_fault_injected_live_is_applied_recorded_and_replayed_by_sim(tmp_path):
    config = _config(tmp_path, duration=3.0)
    bag, logs = tmp_path / 'poked.mcap', tmp_path / 'logs'
    env = dict(os.environ)
    run = subprocess.Popen([*CLI, 'run', '--config', str(config), '--json', '--quiet', '--record', str(bag),
                            '--log-dir', str(logs)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           cwd=ROOT, env=env)
    try:
        deadline = time.monotonic() + 120.0
        while not (logs.is_dir() and _plant_stepping(logs)):        # a node of ours before step 0 would be foreign
            assert run.poll() is None, run.communicate()[1]
            assert time.monotonic() < deadline, 'the plant did not start stepping'
            time.sleep(0.1)
        # the good request first: the run is short (the bad one is refused before any node is asked)
        ok = _cli('fault', '--agent', 2, '--axes', 0, 4, '--efficiency', 0.2, timeout=60)
        assert ok.returncode == 0 and ok.stdout.startswith('plant (ROS_DOMAIN_ID=') and 'accepted: agent 2' in \
            ok.stdout and ok.stdout.count('\n') == 1, ok.stdout + ok.stderr
        bad = in_process(['fault', '--agent', 2, '--axes', 0, 4, '--efficiency', 1.5])   # refused first
        assert bad.returncode == 2 and bad.stderr.count('\n') == 1 and 'efficiency' in bad.stderr, bad.stderr
        out, err = run.communicate(timeout=300)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 0, err
    assert '1 event(s) set while the run went on' in err
    got = json.loads(out)
    assert got['poked'] == 1 and len(got['events']) == 1
    live = got['events'][0]
    assert (live['agent'], live['axes'], live['efficiency'], live['source']) == (2, [0, 4], 0.2, 'live')
    assert 0 < live['t'] < 3.0 and live['step'] == round(live['t'] * 1000)
    events, n = _recorded_events(bag)
    assert n == 1 and events[0].t == live['t']
    plain = _cli('sim', '--config', config, '--json', '--quiet')
    replay = _cli('sim', '--config', config, '--json', '--quiet', '--events-from', bag)
    assert replay.returncode == 0, replay.stderr
    assert _metrics(json.loads(replay.stdout)) == _metrics(got)        # the poked run, reproduced in-process
    assert _metrics(json.loads(plain.stdout))[2] != _metrics(got)[2]   # and it is not the scenario's run
    ver = _cli('verify', bag, timeout=120)
    assert ver.returncode == 0, ver.stdout + ver.stderr
    rep = _cli('report', bag, '--out', tmp_path / 'report', '--json')     # --animation: the scenario-faults test
    assert rep.returncode == 0, rep.stderr
    assert json.loads(rep.stdout)['events'][0]['t'] == live['t']
    assert (tmp_path / 'report' / 'tracking_errors.png').is_file()


def test_the_plant_refuses_bad_requests_with_the_reason(tmp_path):
    """A plant waiting to be configured serves its parameters: `geonn-ros fault` and SetParameters get
    the reason for a bad request; every other parameter stays read-only; a good one is accepted."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    from geonn_ros.graph_spec import node_argv
    from geonn_ros.ros.graph_watch import GraphWatch
    from geonn_ros.ros.launcher import ProcessGroup, ros_env
    env = ros_env()
    domain = int(env['ROS_DOMAIN_ID'])
    with ProcessGroup(env=env, log_dir=tmp_path / 'logs') as group, GraphWatch(domain) as watch:
        group.start('plant', node_argv('plant', {'config': str(CONFIG), 'autostart': False}))
        assert watch.state('plant', timeout=60.0) == 'unconfigured'
        unknown = _cli('fault', '--domain', domain, '--agent', 9, '--axes', 0, '--efficiency', 0.5, timeout=60)
        assert unknown.returncode == 2 and unknown.stderr.count('\n') == 1 and \
            'refused: agent: 9 is not an agent of this run (agents: 1, 2, 3)' in unknown.stderr, unknown.stderr

        def ask(name, value):
            def request():
                return SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
            got = watch._call_all(SetParameters, {'plant': '/plant/set_parameters'}, request, 30.0)['plant']
            assert not isinstance(got, str), got
            return got.results[0]
        for value, words in (('{agent: 2, axes: [0, 6], efficiency: 0.2}', 'axis 6 is outside 0..5'),
                             ('{agent: 2, axes: [0], efficiency: .nan}', 'efficiency: must be a number, got NaN'),
                             ('{agent: 2, axes: [0], efficiency: 0.2, t: -1}', 't: = -1 is outside'),
                             ('agent: [', 'not a YAML/JSON mapping'),
                             ('{agent: 2, axes: [0], efficiency: 0.2, t: 99}', 'after the end of the run')):
            r = ask('fault', value)
            assert not r.successful and words in r.reason, (value, r.reason)
        r = ask('fault', 0.5)                                           # not a string: ROS refuses the type
        assert not r.successful and 'type' in r.reason.lower(), r.reason
        r = ask('wrench_timeout', 0.5)
        assert not r.successful and 'read-only' in r.reason, r.reason
        assert ask('fault', '{"agent": 2, "axes": [0, 4], "efficiency": 0.2, "ramp": 0.5}').successful
        ok = _cli('fault', '--domain', domain, '--agent', 1, '--axes', 3, '--efficiency', 0.5, '--at', 10, timeout=60)
        assert ok.returncode == 0 and 'accepted: agent 1 axes [3] efficiency x0.5 from t = 10 s' in ok.stdout, \
            ok.stdout + ok.stderr


def test_a_disturbance_and_a_gain_set_live_through_set_parameters_are_applied_recorded_and_replayed(tmp_path):
    """Lockstep, 4 s: the plant's `disturbance` and agent 2's `gains` set over their SetParameters
    services while the graph runs (bad requests refused with the reason); each applies at a step
    boundary, is on its event topic in the recording, in `run --json` (poked 2), verify recomputes
    every wrench with the gain change at its step, and `sim --events-from` the recording reproduces
    the run's metrics exactly (the requests come first in one node: a short run ends quickly)."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    from geonn_ros.ros.graph_watch import GraphWatch
    config = _config(tmp_path, duration=4.0)
    bag, logs = tmp_path / 'poked.mcap', tmp_path / 'logs'
    domain = int(os.environ['ROS_DOMAIN_ID'])
    run = subprocess.Popen([*CLI, 'run', '--config', str(config), '--json', '--quiet', '--record', str(bag),
                            '--log-dir', str(logs)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           cwd=ROOT, env=dict(os.environ))
    try:
        deadline = time.monotonic() + 120.0
        while not (logs.is_dir() and _plant_stepping(logs)):
            assert run.poll() is None, run.communicate()[1]
            assert time.monotonic() < deadline, 'the plant did not start stepping'
            time.sleep(0.1)
        with GraphWatch(domain) as watch:                           # one node for every call: quick

            def ask(node, param, value):
                def request():
                    return SetParameters.Request(parameters=[Parameter(param, value=value).to_parameter_msg()])
                got = watch._call_all(SetParameters, {node: f'/{node}/set_parameters'}, request, 30.0)[node]
                assert not isinstance(got, str), (node, got)
                return got.results[0].successful, got.results[0].reason
            assert ask('plant', 'disturbance', '{agent: 2, scale: 4, ramp: 0.2}')[0]       # first: the run is short
            assert ask('agent_2', 'gains', '{kp: 2.0, A_diag: 6.0}')[0]
            for node, param, value, words in (
                    ('plant', 'disturbance', '{agent: 7, scale: 2}', 'agent: 7 is not an agent of this run'),
                    ('plant', 'disturbance', '{agent: 2, scale: .nan}', 'scale: must be a number, got NaN'),
                    ('plant', 'disturbance', '{agent: 2, scale: 1000}', 'scale: = 1000 is outside [0, 100]'),
                    ('agent_2', 'gains', '{kp: -1}', 'kp: = -1 is outside'),
                    ('agent_2', 'gains', '{kp: 1.0e+7}', 'kp: = 1e+07 is outside [1e-06, 1e+06] (gains.kp)'),
                    ('agent_2', 'gains', '{k_d: 300}', 'k_d: is not a gain of nn.variant paper'),
                    ('agent_2', 'gains', '{kp: 2, agent: 3}', "3 is not this node's agent (2)")):
                ok, reason = ask(node, param, value)
                assert not ok and words in reason, (value, reason)
        out, err = run.communicate(timeout=300)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 0, err
    assert '2 event(s) set while the run went on' in err
    got = json.loads(out)
    assert got['poked'] == 2 and 'degraded' not in got and [e['kind'] for e in got['events']] in (
        ['disturbance', 'gains'], ['gains', 'disturbance'])
    by = {e['kind']: e for e in got['events']}
    for e in by.values():                                            # at a step boundary of the run
        assert e['source'] == 'live' and 0 < e['t'] < 4.0 and e['step'] == round(e['t'] * 1000) and \
            e['applied_t'] == e['t']
    assert (by['disturbance']['agent'], by['disturbance']['scale']) == (2, 4.0)
    assert (by['gains']['agent'], by['gains']['kp'], by['gains']['A_diag']) == (2, 2.0, [6.0] * 6)
    assert all('events' not in a for a in got['agents'])
    from geonn_ros.recording import open_recording, recorded_events
    rec = open_recording(str(bag))
    try:
        events, counts = recorded_events(rec), (rec.counts.get('/plant/events'), rec.counts.get('/agent_2/events'))
    finally:
        rec.close()
    assert counts == (1, 1) and sorted((e.kind, e.t) for e in events) == sorted((k, e['t']) for k, e in by.items())
    ver = _cli('verify', bag, timeout=120)
    assert ver.returncode == 0, ver.stdout + ver.stderr
    replay = _cli('sim', '--config', config, '--json', '--quiet', '--events-from', bag)
    assert replay.returncode == 0, replay.stderr
    assert _metrics(json.loads(replay.stdout)) == _metrics(got)        # the poked run, reproduced in-process
    plain = _cli('sim', '--config', config, '--json', '--quiet')
    assert _metrics(json.loads(plain.stdout))[2] != _metrics(got)[2]
