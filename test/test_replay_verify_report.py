"""`geonn-ros replay | verify | report` on a recorded lockstep run, and their bad-input behaviour."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pytest
from support import geonn_ros, in_process

from geonn_ros.bag import BagReader, BagWriter
from geonn_ros.graph_spec import GraphSpec
from geonn_ros.ros.launcher import ProcessGroup, ros_env
from geonn_ros.run import run_graph
from geonn_ros.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'paper.yaml'
CLI = [sys.executable, '-m', 'geonn_ros.cli']
DURATION, SETTLE = 0.3, 0.1                         # settle early so the settled metrics are not null


def cli(*argv, timeout=120):
    """`geonn-ros <argv>` (support.geonn_ros: verify and report in this process, replay as a process)."""
    return geonn_ros(*argv, timeout=timeout, env=ros_env())


def refusal(*argv):
    """A command's answer to bad input, in this process for every command (replay too: going on to its
    DDS setup raises support.WentPastItsChecks)."""
    return in_process(argv)


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp('rvr')
    overrides = {'duration': DURATION, 'settle_time': SETTLE}
    sc = load_scenario(CONFIG).with_overrides(duration=DURATION)
    bag = out / 'run.mcap'
    summary = run_graph(GraphSpec(sc, str(CONFIG), 'nn', record=str(bag), overrides=overrides,
                                  log_dir=str(out / 'logs')))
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

    def edit(m):                                         # by header stamp: log times are the recorder's clock
        if m.topic == '/agent_2/wrench':
            msg = deserialize_message(m.data, WrenchStamped)
            if msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == target:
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
    reader = BagReader(bag)
    start = min(m.log_time_ns for m in reader.messages()) + int(offset * 1e9)
    want = {topic: [m.data for m in reader.messages(src, start_ns=start)]
            for topic, src in (('/agent_1/pose', '/agent_1/pose'), ('/replayed/wrench', '/agent_1/wrench'),
                               ('/clock', '/clock'))}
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
            deadline = time.monotonic() + 30                     # what is still queued for this listener
            while any(len(got[t]) < len(want[t]) for t in got) and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            assert proc.poll() == 0, (tmp_path / 'logs' / 'replay.err').read_text()
        node.destroy_node()
    finally:
        ctx.try_shutdown()
    for topic, expected in want.items():
        # ~200 steps after the offset; a message's log time is the recorder's clock when it arrived,
        # so the message of the step at the offset falls on either side of it (201 seen once in CI)
        assert 199 <= len(expected) <= 201, (topic, len(expected))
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
    # replay meets a corrupt chunk only when it plays it, which may be after its DDS set-up (where the
    # recording put message #150 decides): that one as a process, as a user runs it
    playing = (command, kind) == ('replay', 'corrupt')
    r = cli(*argv) if playing else refusal(*argv)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    if playing:       # set up before it met the chunk, it said what it will not publish (no tf2_msgs here)
        lines = [ln for ln in lines if not ln.startswith('replay: not publishing ')]
    assert len(lines) == 1 and 'Traceback' not in r.stderr, r.stderr
    assert lines[0].startswith(f'geonn-ros {command}: error:'), lines


def test_bad_options_exit_2(recorded):
    bag, _ = recorded
    for argv in (['replay', bag, '--rate', '0'], ['replay', bag, '--remap', 'nonsense'],
                 ['replay', bag, '--topics', '/no/such/topic'], ['replay', bag, '--start-offset', '-1'],
                 ['verify', bag, '--tolerance', 'nan'], ['report', bag, '--out', '/proc/forbidden/x']):
        r = refusal(*argv)
        assert r.returncode == 2 and r.stderr.count('\n') == 1 and 'Traceback' not in r.stderr, (argv, r.stderr)


# ------------------------------------------------------------------------------------- what the data shows

def stamp_of(m) -> int:
    """Header stamp [ns] of a recorded message with a std_msgs/Header first (CDR, little endian)."""
    sec, nanosec = int.from_bytes(m.data[4:8], 'little', signed=True), int.from_bytes(m.data[8:12], 'little')
    return sec * 1_000_000_000 + nanosec


def test_future_header_stamp_is_data(recorded, tmp_path):
    """One pose stamped 1e9 s in the future, logged at the recorder's clock as the recorder now
    does: verify, report and replay see the run's own time span."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import deserialize_message, serialize_message
    bag, _ = recorded
    reader = BagReader(bag)
    rogue = None
    for m in reader.messages('/agent_1/pose'):
        if stamp_of(m) == 150_000_000:
            msg = deserialize_message(m.data, PoseStamped)
            msg.header.stamp.sec += 1_000_000_000
            rogue = (m.log_time_ns, serialize_message(msg))
            break
    out = tmp_path / 'rogue.mcap'
    with BagWriter(out, reader.metadata()) as w:
        for topic, type_name in reader.topics().items():
            w.add_topic(topic, type_name)
        for m in reader.messages():
            w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
            if rogue and m.topic == '/agent_1/pose' and m.log_time_ns == rogue[0]:
                w.write('/agent_1/pose', rogue[1], rogue[0], m.publish_time_ns)
                rogue = None
    assert rogue is None
    span = BagReader(out).time_range()
    assert (span[1] - span[0]) / 1e9 < 0.31
    r = cli('verify', out)
    assert r.returncode == 0, r.stdout + r.stderr
    assert 'OK: 900 wrenches' in r.stdout and 'over 0.299 s' in r.stdout, r.stdout
    r = cli('report', out, '--out', tmp_path / 'rep', '--json')
    assert r.returncode == 0 and json.loads(r.stdout)['duration'] == DURATION, r.stdout + r.stderr
    t0 = time.monotonic()
    r = cli('replay', out, '--topics', '/agent_1/pose', timeout=60)
    assert r.returncode == 0 and 'published 301 messages' in r.stderr, r.stderr
    assert time.monotonic() - t0 < 30


def drop(recorded, tmp_path, name, keep) -> Path:
    bag, _ = recorded
    reader = BagReader(bag)
    out = tmp_path / name
    with BagWriter(out, reader.metadata()) as w:
        for topic, type_name in reader.topics().items():
            w.add_topic(topic, type_name)
        for m in reader.messages():
            if keep(m):
                w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
    return out


def test_verify_fails_when_an_agent_stops_answering(recorded, tmp_path):
    """Agent 2's wrenches stop at t = 0.15 s while its inputs go on (an agent that died)."""
    died = drop(recorded, tmp_path, 'died.mcap',
                lambda m: not (m.topic == '/agent_2/wrench' and stamp_of(m) >= 150_000_000))
    r = cli('verify', died)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "agent 2's wrenches stop at step 150 (t=0.150000 s)" in r.stdout, r.stdout
    assert 'last 150 steps' in r.stdout and 'agents [1, 3] answered until t=0.299000 s' in r.stdout, r.stdout
    assert 'Traceback' not in r.stderr


def test_report_duration_is_what_the_data_covers(recorded, tmp_path):
    """A recording whose data ends at 0.2 s of a 0.3 s run: report says 0.2 s (and warns); verify
    fails (the run planned 300 steps) unless --partial."""
    from geonn_ros.bag.common import cdr_leading_stamp_ns

    def before(m) -> bool:                   # by the header stamp: a log time is the recorder's latest /clock,
        stamped = not m.topic.endswith(('/monitor', '/truth', '/errors', '/events', '/markers', '/tf'))
        stamp = cdr_leading_stamp_ns(m.data) if stamped else None     # which lags under load
        return (stamp if stamp is not None else m.log_time_ns) < 200_000_000
    short = drop(recorded, tmp_path, 'short.mcap', before)
    r = cli('report', short, '--out', tmp_path / 'rep', '--json')
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)['duration'] == pytest.approx(0.2, abs=2e-3)
    assert 'the data covers' in r.stderr and 'configured for 0.3 s' in r.stderr, r.stderr
    r = cli('verify', short)
    assert r.returncode == 1 and 'of the 300 planned steps (steps 200-299)' in r.stdout, r.stdout + r.stderr
    r = cli('verify', short, '--partial')
    assert r.returncode == 0 and 'OK (partial)' in r.stdout, r.stdout + r.stderr


# ------------------------------------------------------------------------------------- bad-input table

@pytest.fixture(scope='module')
def undecodable(recorded, tmp_path_factory):
    """Copies of the recording with one pose / one wrench payload cut to 10 bytes (Fast CDR throws)."""
    bag, _ = recorded
    out = tmp_path_factory.mktemp('undecodable')
    files = {}
    for topic in ('/agent_1/pose', '/agent_3/wrench'):
        seen = [0]

        def edit(m, topic=topic, seen=seen):
            if m.topic == topic:
                seen[0] += 1
                if seen[0] == 43:                        # message #42 on that topic
                    return m.data[:10]
            return None
        files[topic] = out / f'{topic.strip("/").replace("/", "_")}.mcap'
        rewrite(bag, files[topic], edit)
    return files


BAD_INPUT = [
    # (id, argv after the command's bag, what the one line must say); '{pose}' / '{wrench}': undecodable bags
    ('verify-pose-undecodable', ['verify', '{pose}'], '/agent_1/pose message #42'),
    ('verify-wrench-undecodable', ['verify', '{wrench}'], '/agent_3/wrench message #42'),
    ('report-pose-undecodable', ['report', '{pose}', '--out', '{tmp}/rep'], '/agent_1/pose message #42'),
    ('report-wrench-undecodable', ['report', '{wrench}', '--out', '{tmp}/rep'], '/agent_3/wrench message #42'),
    ('report-out-empty', ['report', '{bag}', '--out', ''], '--out must name a directory'),
    ('report-out-under-a-file', ['report', '{bag}', '--out', '{tmp}/a_file/rep'], 'cannot write --out'),
    ('report-out-is-a-file', ['report', '{bag}', '--out', '{tmp}/a_file'], 'is not a directory'),
    ('replay-start-offset-inf', ['replay', '{bag}', '--start-offset', 'inf'], '--start-offset must be a finite'),
    ('replay-start-offset-nan', ['replay', '{bag}', '--start-offset', 'nan'], '--start-offset must be a finite'),
    ('replay-start-offset-past-end', ['replay', '{bag}', '--start-offset', '5'], 'past the last message'),
    ('replay-qos-depth-huge', ['replay', '{bag}', '--qos-depth', '100000000000'], '--qos-depth must be in'),
    ('replay-qos-depth-zero', ['replay', '{bag}', '--qos-depth', '0'], '--qos-depth must be in'),
    ('replay-remap-bad-name', ['replay', '{bag}', '--remap', '/agent_1/pose:=/bad name!'],
     "'/bad name!' is not a valid ROS topic name"),
    ('replay-remap-token-digit', ['replay', '{bag}', '--remap', '/agent_1/pose:=/1pose'],
     'is not a valid ROS topic name'),
    ('replay-rate-tiny', ['replay', '{bag}', '--rate', '1e-300'], '--rate must be in [0.001, 1000]'),
    ('replay-rate-huge', ['replay', '{bag}', '--rate', '1e300'], '--rate must be in [0.001, 1000]'),
    ('replay-rate-nan', ['replay', '{bag}', '--rate', 'nan'], '--rate must be in'),
]


@pytest.mark.parametrize('argv, says', [c[1:] for c in BAD_INPUT], ids=[c[0] for c in BAD_INPUT])
def test_bad_input_table(recorded, undecodable, tmp_path, argv, says):
    bag, _ = recorded
    (tmp_path / 'a_file').write_text('not a directory\n')
    subs = {'{bag}': str(bag), '{pose}': str(undecodable['/agent_1/pose']),
            '{wrench}': str(undecodable['/agent_3/wrench']), '{tmp}': str(tmp_path)}
    args = []
    for a in argv:
        for k, v in subs.items():
            a = a.replace(k, v)
        args.append(a)
    r = refusal(*args)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert len(lines) == 1 and 'Traceback' not in r.stderr, r.stderr
    assert lines[0].startswith(f'geonn-ros {args[0]}: error:') and says in lines[0], lines
    assert not (tmp_path / 'rep').exists()
    assert [p.name for p in tmp_path.iterdir()] == ['a_file']          # no temporary directory left


def test_report_full_disk_leaves_nothing(recorded, tmp_path, monkeypatch, capsys):
    """ENOSPC while writing the figures: one line, exit 2, no --out directory, no temporary directory."""
    import errno
    import types

    from geonn_ros import report
    bag, _ = recorded
    real_save = report._save
    calls = [0]

    def save(fig, out, name, written):
        calls[0] += 1
        if calls[0] == 3:
            raise OSError(errno.ENOSPC, 'No space left on device')
        real_save(fig, out, name, written)
    monkeypatch.setattr(report, '_save', save)
    args = types.SimpleNamespace(bag=str(bag), out=str(tmp_path / 'rep'), json=False, compare=None, agent=None,
                                 plot_every=10, animation=False)
    assert report.cmd_report(args) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'the disk is full' in err, err
    assert calls[0] == 3 and list(tmp_path.iterdir()) == []
    monkeypatch.setattr(report, '_save', real_save)
    (tmp_path / 'rep').mkdir()
    (tmp_path / 'rep' / 'keep.txt').write_text('x')
    assert report.cmd_report(args) == 0                              # into an existing directory: files replaced
    names = sorted(p.name for p in (tmp_path / 'rep').iterdir())
    assert 'keep.txt' in names and 'metrics.json' in names and 'rotation_angles.png' in names
    assert [p.name for p in tmp_path.iterdir()] == ['rep']
