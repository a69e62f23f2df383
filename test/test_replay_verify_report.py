"""`geonn-ros replay | verify | report` on a recorded lockstep run, and their bad-input behaviour."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from geonn_ros.bag import BagReader, BagWriter
from geonn_ros.ros.launcher import ProcessGroup, ros_env
from geonn_ros.run import run_graph
from geonn_ros.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'paper.yaml'
CLI = [sys.executable, '-m', 'geonn_ros.cli']
DURATION, SETTLE = 0.3, 0.1                         # settle early so the settled metrics are not null


def cli(*argv, timeout=120):
    return subprocess.run(CLI + [str(a) for a in argv], capture_output=True, text=True, env=ros_env(),
                          timeout=timeout)


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp('rvr')
    overrides = {'duration': DURATION, 'settle_time': SETTLE}
    sc = load_scenario(CONFIG).with_overrides(duration=DURATION)
    bag = out / 'run.mcap'
    summary = run_graph(sc, str(CONFIG), 'nn', record=str(bag), overrides=overrides, log_dir=str(out / 'logs'))
    assert not summary['failed'], summary
    return bag, summary


def rewrite(src: Path, dst: Path, edit=None, keep=None) -> None:
    """Copy a bag (metadata, topics, messages) with ``edit(msg) -> bytes | None`` applied to messages."""
    reader = BagReader(src)
    with BagWriter(dst, reader.metadata()) as w:
        for topic, type_name in reader.topics().items():
            if keep is None or topic in keep:
                w.add_topic(topic, type_name)
        for m in reader.messages(keep):
            data = edit(m) if edit is not None else None
            w.write(m.topic, m.data if data is None else data, m.log_time_ns, m.publish_time_ns)


# ------------------------------------------------------------------------------------- verify

def test_verify_passes_on_the_recording(recorded):
    bag, _ = recorded
    r = cli('verify', bag)
    assert r.returncode == 0, r.stdout + r.stderr
    assert 'OK: 900 wrenches' in r.stdout


def test_verify_fails_on_one_altered_wrench(recorded, tmp_path):
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import deserialize_message, serialize_message
    bag, _ = recorded
    target = 150_000_000                             # t = 0.15 s

    def edit(m):
        if m.topic == '/agent_2/wrench' and m.log_time_ns == target:
            msg = deserialize_message(m.data, WrenchStamped)
            msg.wrench.force.y += 1e-6
            return serialize_message(msg)
        return None
    altered = tmp_path / 'altered.mcap'
    rewrite(bag, altered, edit)
    r = cli('verify', altered)
    assert r.returncode == 1, r.stdout + r.stderr
    assert '/agent_2/wrench' in r.stdout and 't=0.150000 s' in r.stdout and 'component 4' in r.stdout, r.stdout
    assert float(r.stdout.split('max |difference| = ')[1].split()[0]) == pytest.approx(1e-6, rel=1e-3)


# ------------------------------------------------------------------------------------- report

def test_report_metrics_equal_the_runs_own(recorded, tmp_path):
    bag, summary = recorded
    r = cli('report', bag, '--out', tmp_path / 'rep', '--json', '--compare', bag)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert set(doc) >= {'controller', 'duration', 'dt', 'seed', 'wall_s', 'realtime_factor', 'agents'}
    assert doc['controller'] == 'nn' and doc['duration'] == DURATION and doc['dt'] == 0.001
    keys = ('id', 'pos_err_max_settled', 'pos_err_rms_settled', 'rot_err_max_settled', 'vel_err_rms_settled',
            'u_max', 'diverged')
    run_agents = [{k: a[k] for k in keys} for a in summary['agents']]
    assert all(a['pos_err_max_settled'] is not None for a in run_agents)
    assert doc['agents'] == run_agents                # exact equality: same code on the same numbers
    assert json.loads((tmp_path / 'rep' / 'metrics.json').read_text())['agents'] == run_agents
    for name in ('disturbances', 'rotation_angles', 'positions_leader_frame', 'tracking_errors',
                 'velocity_error_agent1', 'control_input_agent1', 'compare'):
        assert (tmp_path / 'rep' / f'{name}.png').stat().st_size > 5000, name


# ------------------------------------------------------------------------------------- replay

def test_replay_publishes_the_recorded_bytes(recorded, tmp_path):
    import rclpy
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    bag, _ = recorded
    offset = 0.1
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    got = {'/agent_1/pose': [], '/replayed/wrench': [], '/clock': []}
    try:
        node = rclpy.create_node('listener', context=ctx)
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        for topic, typ in (('/agent_1/pose', PoseStamped), ('/replayed/wrench', WrenchStamped), ('/clock', Clock)):
            node.create_subscription(typ, topic, got[topic].append, qos, raw=True)
        executor = rclpy.executors.SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        with ProcessGroup(env=ros_env(), log_dir=tmp_path / 'logs') as group:
            proc = group.start('replay', CLI + ['replay', str(bag), '--topics', '/agent_1/pose', '/agent_1/wrench',
                                                '--remap', '/agent_1/wrench:=/replayed/wrench', '--clock',
                                                '--rate', '2', '--start-offset', str(offset),
                                                '--wait-for-subscribers', '20'])
            deadline = time.monotonic() + 60
            while proc.poll() is None and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            for _ in range(20):
                executor.spin_once(timeout_sec=0.05)
            assert proc.poll() == 0, (tmp_path / 'logs' / 'replay.err').read_text()
        node.destroy_node()
    finally:
        ctx.try_shutdown()
    reader = BagReader(bag)
    start = min(m.log_time_ns for m in reader.messages()) + int(offset * 1e9)
    for topic, src in (('/agent_1/pose', '/agent_1/pose'), ('/replayed/wrench', '/agent_1/wrench'),
                       ('/clock', '/clock')):
        expected = [m.data for m in reader.messages(src, start_ns=start)]
        assert len(expected) == 200, src
        assert got[topic] == expected, topic


# ------------------------------------------------------------------------------------- bad input

@pytest.fixture(scope='module')
def bad_files(recorded, tmp_path_factory):
    bag, _ = recorded
    out = tmp_path_factory.mktemp('bad')
    data = bag.read_bytes()
    files = {'not_mcap': out / 'hello.mcap', 'truncated': out / 'cut.mcap', 'corrupt': out / 'corrupt.mcap',
             'no_topics': out / 'clock_only.mcap', 'missing': out / 'missing.mcap', 'empty': out / 'empty.mcap'}
    files['not_mcap'].write_text('key: value\n')
    files['truncated'].write_bytes(data[:12])
    files['empty'].write_bytes(b'')
    pose = [m.data for m in BagReader(bag).messages('/agent_1/pose')][150]
    at = data.find(pose)                                 # flip a message's bytes inside its chunk: CRC fails
    assert at > 0
    files['corrupt'].write_bytes(data[:at] + bytes(b ^ 0xFF for b in pose) + data[at + len(pose):])
    rewrite(bag, files['no_topics'], keep=['/clock'])
    return files


@pytest.mark.parametrize('kind', ['not_mcap', 'truncated', 'corrupt', 'no_topics', 'missing', 'empty'])
@pytest.mark.parametrize('command', ['verify', 'report', 'replay'])
def test_bad_input_one_line_exit_2(bad_files, command, kind, tmp_path):
    argv = [command, bad_files[kind]]
    if command == 'report':
        argv += ['--out', tmp_path / 'rep']
    if command == 'replay':
        if kind == 'no_topics':
            argv += ['--topics', '/agent_1/pose']
        argv += ['--rate', '1000']
    r = cli(*argv)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and 'Traceback' not in r.stderr, r.stderr
    assert lines[0].startswith(f'geonn-ros {command}: error:'), lines


def test_bad_options_exit_2(recorded):
    bag, _ = recorded
    for argv in (['replay', bag, '--rate', '0'], ['replay', bag, '--remap', 'nonsense'],
                 ['replay', bag, '--topics', '/no/such/topic'], ['replay', bag, '--start-offset', '-1'],
                 ['verify', bag, '--tolerance', 'nan'], ['report', bag, '--out', '/proc/forbidden/x']):
        r = cli(*argv)
        assert r.returncode == 2 and r.stderr.count('\n') == 1 and 'Traceback' not in r.stderr, (argv, r.stderr)
