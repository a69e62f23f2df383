"""Plant realism in the ROS graph (docs/DESIGN.md section 5.8): lockstep `run` = `sim` bit for bit with
noise, saturation and delays on; the headline metrics are the true state's (the plant's GroundTruth),
the agents' own are `measured`; `verify` passes on the recording, which holds the measured states.
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from graph_support import IDS, METRICS, ROOT
from support import in_process

from geonn_ros.graph_spec import GraphSpec
from geonn_ros.recording import iter_steps, open_recording
from geonn_ros.ros.launcher import ros_env
from geonn_ros.run import run_graph
from geonn_ros.scenario import load_scenario
from geonn_ros.sim import simulate

CONFIG = ROOT / 'config' / 'realism.yaml'
CLI = [sys.executable, '-m', 'geonn_ros.cli']
DURATION, SETTLE = 0.3, 0.1


def _config(tmp_path):
    """config/realism.yaml, settled early (so the short run's settled metrics are not null)."""
    p = tmp_path / 'realism_short.yaml'
    p.write_text(f'/**:\n  ros__parameters:\n    extends: {CONFIG}\n    settle_time: {SETTLE}\n'
                 f'    duration: {DURATION}\n')
    return p


def test_run_equals_sim_with_realism_and_verify_passes(tmp_path):
    config = _config(tmp_path)
    sc = load_scenario(config)
    assert sc.realism.noisy and sc.realism.saturated and sc.realism.input_delay_steps == 1 \
        and sc.realism.output_delay_steps == 1
    sim = in_process(['sim', '--config', str(config), '--json', '--quiet'])
    assert sim.returncode == 0, sim.stderr
    ref = json.loads(sim.stdout)['agents']
    bag = tmp_path / 'realism.mcap'
    run = run_graph(GraphSpec(sc, str(config), record=str(bag), timeout=150.0, log_dir=str(tmp_path / 'logs')))
    assert run['failed'] == [] and not run['degraded'] and run['steps'] == 300, run
    assert [a['id'] for a in run['agents']] == [a['id'] for a in ref] == list(IDS)
    for ran, want in zip(run['agents'], ref):
        assert ran['missed_steps'] == 0 and ran['bad_input_steps'] == 0
        for key in (*METRICS, 'diverged'):               # true state: the plant's, bit for bit sim's
            assert ran[key] == want[key], (ran['id'], key, ran[key], want[key])
        assert ran['measured'] == want['measured']      # what the agents measured: theirs, = sim's
        assert ran['measured']['pos_err_max_settled'] != ran['pos_err_max_settled']   # noise is on
    r = in_process(['verify', str(bag)])
    assert r.returncode == 0 and 'verify: OK' in r.stdout, r.stdout + r.stderr

    # the recording holds what the agents saw: the measured states of the simulator, step by step
    hist = simulate(sc, 'nn', history_every=1).history
    rec = open_recording(str(bag))
    try:
        n = 0
        for step in iter_steps(rec):
            k = step.stamp // sc.dt_ns
            if k % 50 or k >= len(hist['t']):
                continue
            for idx, i in enumerate(IDS):
                own = step.own[i]
                assert np.array_equal(own['pose'], hist['g_meas'][k, idx]), (k, i)
                assert np.array_equal(own['twist'], hist['xi_meas'][k, idx]), (k, i)
                assert np.array_equal(step.wrench[i], hist['u'][k, idx]), (k, i)
            n += 1
        assert n == 6
    finally:
        rec.close()


@pytest.mark.parametrize('key', ['plant.noise.twist', 'plant.input_delay_steps'])
def test_run_refuses_a_bad_realism_key(tmp_path, key):
    bad = {'plant.noise.twist': '[0.1, 0.2]', 'plant.input_delay_steps': '-1'}[key]
    head, _, leaf = key.rpartition('.')
    p = tmp_path / 'bad.yaml'
    text = f'/**:\n  ros__parameters:\n    extends: {CONFIG}\n    duration: 0.01\n'
    text += ''.join(f'{"  " * (j + 2)}{part}:\n' for j, part in enumerate(head.split('.')))
    text += f'{"  " * (len(head.split(".")) + 2)}{leaf}: {bad}\n'
    p.write_text(text)
    r = subprocess.run(CLI + ['run', '--config', str(p), '--json'], capture_output=True, text=True, env=ros_env(),
                       timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f'`{key}`' in lines[0] and 'Traceback' not in r.stderr, r.stderr
