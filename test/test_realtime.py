"""Real time on the node processes (issue 10): `geonn-ros run --realtime`, recorded, a short run.

launch_testing style, through the CLI: the run starts every node (plant, leader, three agents,
recorder) as its own process and stops them all, also on failure (its process group; the test's
subprocess timeout kills the run, whose children get SIGTERM from the kernel, PDEATHSIG).

The bounds are loose enough for a loaded 2-core CI host and tight enough to fail on a loop that
diverges, falls behind or acts on stale states (main's real-time mode diverged within 0.1 s):
each agent ticks at >= 80 % of its 200 Hz, misses < 10 % of its deadlines, acts on states younger
than 50 ms at p99, and holds the formation (settled max position error < 0.1 m with the robust
law; `geonn-ros sim --config config/realtime.yaml` gives about 0.02 m); the plant integrates the
whole duration in <= 1 ms substeps and publishes at >= 80 % of its rate; the recording holds
every message each node published.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from geonn_ros import topics
from geonn_ros.recording import open_recording

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'realtime.yaml'
DURATION = 8.0
RATE_HZ = 200.0                       # config/realtime.yaml: dt = 5 ms
IDS = (1, 2, 3)


@pytest.fixture(scope='module')
def rt_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('rt')
    rec = tmp / 'rt.mcap'
    env = {**os.environ, 'PYTHONPATH': str(ROOT)}
    r = subprocess.run([sys.executable, '-m', 'geonn_ros.cli', 'run', '--config', str(CONFIG), '--realtime',
                        '--duration', str(DURATION), '--record', str(rec), '--json', '--quiet',
                        '--log-dir', str(tmp / 'logs')],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=240)
    return r, rec


def test_realtime_run_is_clean_and_holds_the_formation(rt_run):
    r, _ = rt_run
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out['mode'] == 'realtime' and 'Traceback' not in r.stderr
    for a in out['agents']:
        assert a['diverged'] is False, a
        assert a['pos_err_max_settled'] < 0.1, a                 # robust law at 5 ms: ~0.02 m
        assert a['pos_err_rms_settled'] < 0.03, a
        assert a['control_rate_hz'] >= 0.8 * RATE_HZ, a
        assert a['acted_ticks'] >= 0.8 * RATE_HZ * DURATION, a
        assert a['missed_deadlines'] < 0.1 * a['control_ticks'], a
        assert a['state_age_p99_ms'] < 50.0, a
        assert 0.0 <= a['latency_p50_ms'] <= a['latency_p99_ms'] < 50.0, a
        assert a['bad_input_steps'] == 0, a
    timing = out['plant']['timing']
    assert out['plant']['sim_s'] == pytest.approx(DURATION)
    assert timing['substeps'] >= DURATION / 1e-3                 # every substep <= 1 ms
    assert timing['publish_rate_hz'] >= 0.8 * RATE_HZ, timing
    assert timing['tick_rate_hz'] >= 300.0, timing              # the 1 kHz integration timer, loaded host
    assert out['realtime_factor'] == pytest.approx(1.0, abs=0.05)
    w = out['plant']['wrenches']
    assert all(w['wrench_timeouts'][str(i)] == 0 and w['wrenches_received'][str(i)] >= 0.8 * RATE_HZ * DURATION
               for i in IDS), w


def test_realtime_recording_holds_every_published_message(rt_run):
    r, rec = rt_run
    assert r.returncode == 0, r.stderr[-3000:]
    published = json.loads(r.stdout)['published']
    want = {topics.LEADER_POSE, topics.LEADER_TWIST, topics.LEADER_ACCEL, topics.DIAGNOSTICS}
    for i in IDS:
        want |= {topics.agent_pose(i), topics.agent_twist(i), topics.agent_wrench(i), topics.agent_monitor(i),
                 topics.plant_truth(i)}
    assert want <= set(published), sorted(want - set(published))
    recording = open_recording(str(rec))
    try:
        assert recording.realtime
        counts = recording.counts
    finally:
        recording.close()
    assert {t: counts.get(t, 0) for t in want} == {t: published[t] for t in want}
    assert all(published[t] > 0 for t in want), published


def test_realtime_verdict_counts_timing_as_timing():
    """Pure: late wrenches, missed deadlines, dropped half states and the zero before the first wrench
    do not make a real-time run degraded; a wrench timeout (zero applied after silence) does."""
    from geonn_ros.run import degradation, published_counts
    plant = {'missed_steps': {'1': 0}, 'rejected_wrenches': {'1': 0},
             'degraded': {'wrench_timeouts': {'1': 0}, 'zero_wrench_ticks': {'1': 0}, 'ahead_wrenches': {'1': 0},
                          'duplicate_wrenches': {'1': 0}, 'rejected_wrenches': {'1': 0}, 'late_wrenches': {'1': 4},
                          'zero_before_first_wrench': {'1': 3}, 'duplicate_publishers': []}}
    agents = [{'id': 1, 'bad_input_steps': 0, 'missed_deadlines': 12,
               'degraded': {'bad_input_steps': 0, 'dropped_steps': 2, 'resyncs': 0,
                            'rejected_stamps': {'ahead': 0, 'behind': 0, 'stale': 0, 'duplicate': 0}}}]
    assert degradation(plant, agents, {}, realtime=True) == {}
    plant['degraded'].update(wrench_timeouts={'1': 1}, zero_wrench_ticks={'1': 40})
    assert degradation(plant, agents, {}, realtime=True) == {'wrench_timeouts': {'1': 1},
                                                            'zero_wrench_ticks': {'1': 40}}
    pub = published_counts({'published': {'/agent_1/pose': 5}}, {'published': {'/leader/pose': 6}},
                           [{'published': {'/agent_1/wrench': 5, '/diagnostics': 2}},
                            {'published': {'/agent_2/wrench': 4, '/diagnostics': 3}}])
    assert pub == {'/agent_1/pose': 5, '/leader/pose': 6, '/agent_1/wrench': 5, '/agent_2/wrench': 4,
                   '/diagnostics': 5}
