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

Real time must hold or say clearly why not: on a shared machine another process can take the cores
for longer than a control period (the CI host once gave an agent no CPU for ~0.9 s). The nodes
measure that themselves (the kernel's run-queue wait, ``realtime.CpuWait``) and the run names it.
When the run was starved by that measure, or its budget check refused before t = 0 (the machine
cannot give the CPU, geonn_ros/budget.py), the fixture runs it once more with ``--rt-priority 10
--no-budget`` (the graph given the CPU, the budget's answer already had); starved again, the tests of
the formation's timing skip with the run's line. A run that fails or degrades without measured
starvation fails them; the recording test holds in either case.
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


def _refused(r) -> bool:
    """The run's budget check (geonn_ros/budget.py) refused before t = 0: exit 2, one line, nothing run."""
    return r.returncode == 2 and 'cannot hold' in r.stderr and 'Traceback' not in r.stderr


def _starved(r) -> dict:
    """The run's own starvation verdict (empty: none measured, or the run printed no JSON); a budget
    refusal counts (the machine said before t = 0 that it cannot give the CPU)."""
    if _refused(r):
        return {'budget': r.stderr.strip().splitlines()[-1]}
    try:
        return json.loads(r.stdout).get('starvation') or {}
    except (ValueError, AttributeError):
        return {}


@pytest.fixture(scope='module')
def rt_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('rt')
    env = {**os.environ, 'PYTHONPATH': str(ROOT)}
    # the retry skips the budget check (its own tests are test_budget.py): a refusal before t = 0 was the
    # first run's clear answer; the retry asks whether the graph holds when it is given the CPU
    for attempt, extra in enumerate(([], ['--rt-priority', '10', '--no-budget'])):
        rec = tmp / f'rt{attempt}.mcap'
        r = subprocess.run([sys.executable, '-m', 'geonn_ros.cli', 'run', '--config', str(CONFIG), '--realtime',
                            '--duration', str(DURATION), '--record', str(rec), '--json', '--quiet',
                            '--log-dir', str(tmp / f'logs{attempt}'), *extra],
                           capture_output=True, text=True, cwd=ROOT, env=env, timeout=240)
        if _holds(r) or not _starved(r):
            break
        assert _refused(r) or 'the machine starved the graph of CPU' in r.stderr, r.stderr[-3000:]   # named
    return r, rec


def _check_holds(r) -> None:
    """The run is clean and holds the formation and its rates (AssertionError naming what does not)."""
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


def _holds(r) -> bool:
    try:
        _check_holds(r)
    except (AssertionError, ValueError, KeyError, TypeError):
        return False
    return True


def test_realtime_run_is_clean_and_holds_the_formation(rt_run):
    """Holds; or, where it does not, the run measured starvation (the nodes' run-queue waits) or its
    budget refused: skip with the run's line. A run that does not hold without either fails."""
    r, _ = rt_run
    if not _holds(r) and _starved(r):
        assert r.returncode in (0, 1, 2, 3) and 'Traceback' not in r.stderr, r.stderr[-3000:]
        line = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f'starved: {_starved(r)}'
        pytest.skip('real time did not hold: ' + line)
    _check_holds(r)


def test_realtime_recording_holds_every_published_message(rt_run):
    """Every message published is in the file; on a starved machine a recorder that fell more than a
    queue behind may lose samples, and then the run counts each loss (``recording_lost``), exactly."""
    r, rec = rt_run
    if _refused(r):
        pytest.skip('nothing was recorded: ' + r.stderr.strip().splitlines()[-1])
    assert r.returncode == 0 or (r.returncode in (1, 3) and _starved(r)), r.stderr[-3000:]
    out = json.loads(r.stdout)
    published = out['published']
    lost = (out.get('degraded') or {}).get('recording_lost', {})
    assert not lost or (_starved(r) and r.returncode != 0 and 'recording lost' in r.stderr), r.stderr[-3000:]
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
    assert {t: counts.get(t, 0) + lost.get(t, 0) for t in want} == {t: published[t] for t in want}
    assert all(published[t] > 0 for t in want), published


def test_realtime_verdict_counts_timing_as_timing():
    """Pure: late wrenches, missed deadlines, dropped half states and the zero before the first wrench
    do not make a real-time run degraded; a wrench timeout (zero applied after silence) does."""
    from geonn_ros.verdict import degradation, published_counts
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


def test_cpu_wait_measures_the_run_queue_wait_between_ticks():
    """Pure (injected reader): the total and the longest wait between two samples; None, not 0,
    when the kernel does not say; a stall longer than a period (or > 5 % of the run) is starvation."""
    from geonn_ros.realtime import CpuWait, TickStats, starved
    waits = iter([100, 150, 150, 900_150, 1_000_100])
    w = CpuWait(read=lambda: next(waits))
    for _ in range(5):
        w.sample()
    assert w.summary() == {'cpu_wait_s': 0.001, 'cpu_wait_max_ms': 0.9}
    assert CpuWait(read=lambda: None).summary() == {'cpu_wait_s': None, 'cpu_wait_max_ms': None}
    ticks = TickStats(1_000_000, CpuWait(read=iter([0, 6_000_000]).__next__))
    ticks.tick(0)
    ticks.tick(1_000_000)
    assert ticks.summary('tick_')['cpu_wait_max_ms'] == 6.0                    # a 6 ms stall at 1 kHz
    assert starved({'cpu_wait_max_ms': 6.0, 'cpu_wait_s': 0.006}, 0.005, 8.0)
    assert not starved({'cpu_wait_max_ms': 4.0, 'cpu_wait_s': 0.3}, 0.005, 8.0)
    assert starved({'cpu_wait_max_ms': 4.0, 'cpu_wait_s': 0.5}, 0.005, 8.0)    # > 5 % of the run
    assert not starved({'cpu_wait_max_ms': None, 'cpu_wait_s': None}, 0.005, 8.0)
    assert not starved(None, 0.005, 8.0)


def test_cpu_wait_reads_this_process_from_the_kernel():
    """The real reader: the run-queue wait only grows; a process that shares one core with a busy
    sibling waits for it (Linux; skipped where the kernel keeps no schedstat)."""
    import os as _os
    import time as _time

    from geonn_ros.realtime import CpuWait
    w = CpuWait()
    w.sample()
    if w.last is None:
        pytest.skip('no /proc/self/schedstat here')
    cpu = sorted(_os.sched_getaffinity(0))[0]
    me = _os.sched_getaffinity(0)
    sibling = subprocess.Popen([sys.executable, '-c', 'import os,time\nos.sched_setaffinity(0, {%d})\n'
                                'end = time.monotonic() + 1.5\nwhile time.monotonic() < end: pass' % cpu])
    try:
        _os.sched_setaffinity(0, {cpu})
        end = _time.monotonic() + 1.0
        while _time.monotonic() < end:
            w.sample()
    finally:
        _os.sched_setaffinity(0, me)
        sibling.wait(timeout=30)
    s = w.summary()
    assert s['cpu_wait_s'] > 0.05 and s['cpu_wait_max_ms'] > 0, s


def test_the_starvation_line_names_the_worst_node_and_what_to_try():
    from geonn_ros.verdict import describe_starvation, starvation
    plant = {'wall_s': 8.0, 'timing': {'cpu_wait_max_ms': 1.0, 'cpu_wait_s': 0.01}}
    agents = [{'id': 1, 'cpu_wait_max_ms': 2.0, 'cpu_wait_s': 0.02},
              {'id': 2, 'cpu_wait_max_ms': 870.0, 'cpu_wait_s': 1.2}]
    got = starvation(plant, {'cpu_wait_max_ms': 9.0, 'cpu_wait_s': 0.05}, agents, 0.005)
    assert got == {'leader': {'cpu_wait_max_ms': 9.0, 'cpu_wait_s': 0.05},
                   'agent_2': {'cpu_wait_max_ms': 870.0, 'cpu_wait_s': 1.2}}
    line = describe_starvation(got)
    assert line.startswith('the machine starved the graph of CPU: agent_2 waited 870 ms at once') and \
        'leader too' in line and '--rt-priority' in line, line


def test_recording_losses_count_what_the_file_lacks(tmp_path):
    """Pure (a small file written here): published minus held, per topic, only where something is
    missing; nothing to compare (no file, no counts, an unreadable file) is no loss claimed."""
    from std_msgs.msg import String

    from geonn_ros.bag import BagWriter
    from geonn_ros.verdict import recording_losses
    path = tmp_path / 'r.mcap'
    with BagWriter(path) as bag:
        bag.add_topic('/a', 'std_msgs/msg/String')
        bag.add_topic('/b', 'std_msgs/msg/String')
        for k in range(5):
            bag.write_msg('/a', String(data=str(k)), k)
        bag.write_msg('/b', String(data='x'), 0)
    assert recording_losses(path, {'/a': 5, '/b': 1}) == {}
    assert recording_losses(path, {'/a': 8, '/b': 1, '/c': 2}) == {'/a': 3, '/c': 2}
    assert recording_losses(None, {'/a': 8}) == {} and recording_losses(path, {}) == {}
    (tmp_path / 'bad.mcap').write_bytes(b'not a bag')
    assert recording_losses(tmp_path / 'bad.mcap', {'/a': 1}) == {}
