"""Round trips of geonn_ros.bag through our reader and two independent ones (rosbags, mcap_ros2).

No ROS graph and no rclpy.init(): rclpy.serialization works on its own.
"""
from __future__ import annotations

import io
import os
import random
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from support import wait_for_messages

from geonn_ros.bag import (
    BagError,
    BagReader,
    BagSummaryWarning,
    BagTruncatedWarning,
    BagWarning,
    BagWriter,
    Qos,
    message_definition,
    normalize_type_name,
    type_description_hash,
)

rclpy_serialization = pytest.importorskip('rclpy.serialization')
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rosgraph_msgs.msg import Clock

serialize = rclpy_serialization.serialize_message

TYPES = {
    '/agent_1/pose': 'geometry_msgs/msg/PoseStamped',
    '/agent_1/wrench': 'geometry_msgs/msg/WrenchStamped',
    '/clock': 'rosgraph_msgs/msg/Clock',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
}
ALL_TYPES = [
    'geometry_msgs/msg/PoseStamped', 'geometry_msgs/msg/TwistStamped',
    'geometry_msgs/msg/WrenchStamped', 'geometry_msgs/msg/AccelStamped',
    'geometry_msgs/msg/Vector3Stamped', 'rosgraph_msgs/msg/Clock',
    'diagnostic_msgs/msg/DiagnosticArray', 'std_msgs/msg/String', 'std_msgs/msg/Float64MultiArray',
]
META = {'config': 'agents: 3\ndt: 0.001\n', 'seed': '0', 'note': 'ünïcode ok'}


def stamp(t_ns: int) -> Time:
    return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def make_messages(n_steps: int, seed: int = 0) -> list[tuple[str, object, int, bytes]]:
    """(topic, message, log_time_ns, cdr) for n_steps of a 1 kHz loop, with hand-built values.

    The CDR bytes are kept: rclpy leaves alignment padding uninitialized, so serializing the
    same message twice need not give the same bytes.
    """
    rng = random.Random(seed)
    out: list[tuple[str, object, int]] = []
    for k in range(n_steps):
        t = 1_000_000_000 + k * 1_000_000
        out.append(('/clock', Clock(clock=stamp(t)), t))
        pose = PoseStamped()
        pose.header.stamp = stamp(t)
        pose.header.frame_id = f'world_{k}'
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (rng.uniform(-5, 5) for _ in range(3))
        q = [rng.gauss(0, 1) for _ in range(4)]
        nq = sum(v * v for v in q) ** 0.5
        pose.pose.orientation.x, pose.pose.orientation.y, pose.pose.orientation.z, pose.pose.orientation.w = (
            v / nq for v in q)
        out.append(('/agent_1/pose', pose, t))
        wrench = WrenchStamped()
        wrench.header.stamp = stamp(t)
        wrench.header.frame_id = 'agent_1'
        wrench.wrench.torque.x, wrench.wrench.torque.y, wrench.wrench.torque.z = (rng.uniform(-1, 1) for _ in range(3))
        wrench.wrench.force.x, wrench.wrench.force.y, wrench.wrench.force.z = (rng.uniform(-9, 9) for _ in range(3))
        out.append(('/agent_1/wrench', wrench, t))
        if k % 10 == 0:
            diag = DiagnosticArray()
            diag.header.stamp = stamp(t)
            diag.status = [DiagnosticStatus(
                level=DiagnosticStatus.WARN if k % 20 else DiagnosticStatus.OK, name='agent_1/monitor',
                message=f'step {k}', hardware_id='sim',
                values=[KeyValue(key='psi', value=f'{rng.random():.6f}'),
                        KeyValue(key='w_norm', value=f'{rng.random():.6f}')])]
            out.append(('/diagnostics', diag, t))
    return [(topic, msg, t, serialize(msg)) for topic, msg, t in out]


def write_bag(target, msgs, **kw) -> None:
    with BagWriter(target, META, **kw) as bag:
        for topic, type_name in TYPES.items():
            bag.add_topic(topic, type_name)
        for topic, _msg, t, raw in msgs:
            bag.write(topic, raw, t, publish_time_ns=t - 1)


@pytest.fixture(scope='module')
def msgs():
    return make_messages(200)


@pytest.fixture(scope='module')
def bag_file(tmp_path_factory, msgs) -> Path:
    path = tmp_path_factory.mktemp('bag') / 'run.mcap'
    write_bag(path, msgs)
    return path


def fields_pose(m) -> tuple:
    p, o = m.pose.position, m.pose.orientation
    return (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id, p.x, p.y, p.z, o.x, o.y, o.z, o.w)


def fields_wrench(m) -> tuple:
    f, tq = m.wrench.force, m.wrench.torque
    return (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id, f.x, f.y, f.z, tq.x, tq.y, tq.z)


def fields_diag(m) -> tuple:
    return tuple((s.level if isinstance(s.level, int) else ord(s.level), s.name, s.message, s.hardware_id,
                  tuple((kv.key, kv.value) for kv in s.values)) for s in m.status)


def fields(topic: str, m) -> tuple:
    if topic == '/clock':
        return (m.clock.sec, m.clock.nanosec)
    return {'/agent_1/pose': fields_pose, '/agent_1/wrench': fields_wrench,
            '/diagnostics': fields_diag}[topic](m)


def level_as_int(x) -> int:
    return x if isinstance(x, int) else ord(x)


# ----------------------------------------------------------------------------------------------
# message definitions


@pytest.mark.parametrize('type_name', ALL_TYPES)
def test_definitions_resolve_and_rosbags_accepts_them(type_name):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    text = message_definition(type_name)
    types = get_types_from_msg(text, type_name)
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    # Every type rosbags parsed from our text has the Jazzy store's fields, in order.
    for name, (_consts, fields_) in types.items():
        assert [f[0] for f in fields_] == [f[0] for f in jazzy.fielddefs[name][1]], name
    assert type_description_hash(type_name).startswith('RIHS01_')


def test_definition_layout_matches_rosbag2():
    text = message_definition('geometry_msgs/PoseStamped')
    sep = '\n' + '=' * 80 + '\n'
    blocks = text.split(sep)
    headers = [b.split('\n', 1)[0] for b in blocks[1:]]
    # depth first, dependencies of each definition in sorted order, each type once
    assert headers == ['MSG: geometry_msgs/Pose', 'MSG: geometry_msgs/Point', 'MSG: geometry_msgs/Quaternion',
                       'MSG: std_msgs/Header', 'MSG: builtin_interfaces/Time']
    assert blocks[0].startswith('# A Pose with reference coordinate frame')


def test_missing_definition_is_a_clear_error():
    with pytest.raises(BagError, match='no .msg definition for nosuch_msgs/msg/Thing'):
        message_definition('nosuch_msgs/msg/Thing')
    with pytest.raises(BagError, match='not of the form'):
        normalize_type_name('PoseStamped')
    assert normalize_type_name('std_msgs/String') == 'std_msgs/msg/String'


# ----------------------------------------------------------------------------------------------
# round trips


def check_our_reader(reader: BagReader, msgs) -> None:
    assert not reader.truncated
    assert reader.profile == 'ros2'
    assert reader.topics() == TYPES
    expected_counts = {t: sum(1 for m in msgs if m[0] == t) for t in TYPES}
    assert reader.message_counts() == expected_counts
    assert reader.metadata() == META
    got = list(reader.messages())
    assert [(m.topic, m.data, m.log_time_ns, m.publish_time_ns) for m in got] == [
        (topic, raw, t, t - 1) for topic, _, t, raw in msgs]
    assert all(m.type_name == TYPES[m.topic] for m in got)
    decoded = list(reader.decoded())
    assert [fields(d.topic, d.msg) for d in decoded] == [fields(topic, msg) for topic, msg, _, _ in msgs]
    assert type(decoded[1].msg) is PoseStamped  # rclpy classes where available


def test_round_trip_bytesio(msgs):
    buf = io.BytesIO()
    write_bag(buf, msgs, chunk_size=4096)
    with warnings.catch_warnings():
        warnings.simplefilter('error', BagTruncatedWarning)
        check_our_reader(BagReader(io.BytesIO(buf.getvalue())), msgs)


@pytest.mark.parametrize('compression', ['none', 'lz4'])
def test_round_trip_file(tmp_path, msgs, compression):
    if compression == 'lz4':
        pytest.importorskip('lz4')
    path = tmp_path / 'sub' / 'run.mcap'
    write_bag(path, msgs, compression=compression, chunk_size=8192)
    with BagReader(path) as reader:
        check_our_reader(reader, msgs)


def test_write_msg_and_filters(tmp_path, msgs):
    path = tmp_path / 'f.mcap'
    with BagWriter(path) as bag:
        for topic, type_name in TYPES.items():
            bag.add_topic(topic, type_name)
        for topic, msg, t, _ in msgs:
            bag.write_msg(topic, msg, t)
    reader = BagReader(path)
    assert reader.metadata() == {}
    only = list(reader.messages('/clock'))
    assert [m.log_time_ns for m in only] == [t for topic, _, t, _ in msgs if topic == '/clock']
    assert all(m.publish_time_ns == m.log_time_ns for m in only)
    t0, t1 = msgs[30][2], msgs[90][2]
    window = list(reader.messages(['/agent_1/pose', '/diagnostics'], start_ns=t0, end_ns=t1))
    assert window and all(t0 <= m.log_time_ns < t1 for m in window)
    assert len(window) == sum(1 for topic, _, t, _ in msgs
                              if topic in ('/agent_1/pose', '/diagnostics') and t0 <= t < t1)
    dyn = list(reader.decoded('/agent_1/pose', backend='mcap_ros2'))
    assert [fields_pose(d.msg) for d in dyn] == [
        fields_pose(m) for topic, m, _, _ in msgs if topic == '/agent_1/pose']


def test_log_time_order_with_out_of_order_writes():
    rng = random.Random(3)
    times = list(range(0, 5000 * 1000, 1000))
    rng.shuffle(times)
    buf = io.BytesIO()
    with BagWriter(buf, chunk_size=2048) as bag:
        bag.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        for t in times:
            bag.write('/clock', serialize(Clock(clock=stamp(t))), t)
    got = [m.log_time_ns for m in BagReader(io.BytesIO(buf.getvalue()))]
    assert got == sorted(times)


def test_rosbags_anyreader_reads_it(bag_file, msgs):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([bag_file], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert {t: c.msgtype for t, c in conns.items()} == TYPES
        assert {t: c.msgcount for t, c in conns.items()} == {
            t: sum(1 for m in msgs if m[0] == t) for t in TYPES}
        qos = conns['/agent_1/pose'].ext.offered_qos_profiles[0]
        assert qos.reliability.name == 'RELIABLE' and qos.durability.name == 'VOLATILE'
        got = []
        for conn, t, raw in reader.messages():
            m = reader.deserialize(raw, conn.msgtype)
            if conn.topic == '/diagnostics':
                got.append((conn.topic, t, tuple(
                    (level_as_int(s.level), s.name, s.message, s.hardware_id,
                     tuple((kv.key, kv.value) for kv in s.values)) for s in m.status)))
            else:
                got.append((conn.topic, t, fields(conn.topic, m)))
    assert got == [(topic, t, fields(topic, msg)) for topic, msg, t, _ in msgs]


def test_mcap_ros2_reads_it(bag_file, msgs):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(bag_file, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        got = [(channel.topic, message.log_time, fields(channel.topic, decoded))
               for _schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True)]
    assert got == [(topic, t, fields(topic, msg)) for topic, msg, t, _ in msgs]


def test_rosbag2_metadata_record(bag_file, msgs):
    reader = BagReader(bag_file)
    info = reader.rosbag2_metadata()
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap' and info['ros_distro'] == 'jazzy'
    assert info['message_count'] == len(msgs)
    assert info['starting_time'] == {'nanoseconds_since_epoch': msgs[0][2]}
    assert info['duration'] == {'nanoseconds': msgs[-1][2] - msgs[0][2]}
    assert info['relative_file_paths'] == ['run.mcap']
    assert info['files'][0]['path'] == 'run.mcap' and info['files'][0]['message_count'] == len(msgs)
    assert info['compression_format'] == '' and info['compression_mode'] == ''
    topics = {x['topic_metadata']['name']: x for x in info['topics_with_message_count']}
    assert {k: v['topic_metadata']['type'] for k, v in topics.items()} == TYPES
    assert topics['/clock']['message_count'] == 200
    pose_meta = topics['/agent_1/pose']['topic_metadata']
    assert pose_meta['serialization_format'] == 'cdr'
    assert pose_meta['type_description_hash'] == type_description_hash('geometry_msgs/msg/PoseStamped')
    assert pose_meta['offered_qos_profiles'] == [Qos().to_dict()]  # v9: a YAML sequence, not a string


def test_channel_metadata_offered_qos(tmp_path):
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    path = tmp_path / 'q.mcap'
    with BagWriter(path) as bag:
        bag.add_topic('/a', 'std_msgs/msg/String', qos=QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT))
        bag.add_topic('/b', 'std_msgs/msg/Float64MultiArray')
        bag.add_topic('/b', 'std_msgs/Float64MultiArray')  # same again: no-op
        with pytest.raises(BagError, match='already has type'):
            bag.add_topic('/b', 'std_msgs/msg/String')
    reader = BagReader(path)
    meta = reader.channel_metadata('/b')
    assert set(meta) == {'offered_qos_profiles', 'topic_type_hash'}
    assert meta['topic_type_hash'] == type_description_hash('std_msgs/msg/Float64MultiArray')
    (profile,) = yaml.safe_load(meta['offered_qos_profiles'])
    assert list(profile) == ['history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
                             'liveliness', 'liveliness_lease_duration', 'avoid_ros_namespace_conventions']
    assert profile['deadline'] == {'sec': 9223372036, 'nsec': 854775807}
    (a,) = reader.offered_qos_profiles('/a')
    assert (a['history'], a['depth'], a['reliability'], a['durability']) == (
        'keep_last', 5, 'best_effort', 'volatile')
    assert reader.message_counts() == {'/a': 0, '/b': 0}


def test_writer_errors(tmp_path):
    with BagWriter(tmp_path / 'e.mcap') as bag:
        with pytest.raises(BagError, match='was not added'):
            bag.write('/nope', b'\x00\x01\x00\x00', 0)
        with pytest.raises(BagError, match='no .msg definition'):
            bag.add_topic('/x', 'nosuch_msgs/msg/Thing')
        with pytest.raises(BagError, match='absolute'):
            bag.add_topic('relative', 'std_msgs/msg/String')
        with pytest.raises(TypeError):
            bag.add_metadata({'k': 1})
    with pytest.raises(BagError, match='closed'):
        bag.add_topic('/y', 'std_msgs/msg/String')
    with pytest.raises(TypeError):
        BagWriter(io.BytesIO(), {'k': 1.0})
    with pytest.raises(BagError, match='cannot open'):
        BagWriter(tmp_path / 'e.mcap' / 'under_a_file.mcap')


def test_additional_metadata_records_merge():
    buf = io.BytesIO()
    with BagWriter(buf, {'a': '1', 'b': '2'}) as bag:
        bag.add_metadata({'b': '3', 'result': 'ok'})
        bag.add_metadata({'other': 'x'}, name='other')
    reader = BagReader(io.BytesIO(buf.getvalue()))
    assert reader.metadata() == {'a': '1', 'b': '3', 'result': 'ok'}
    assert reader.metadata('other') == {'other': 'x'}
    assert reader.message_counts() == {}
    assert list(reader.messages()) == []


# ----------------------------------------------------------------------------------------------
# truncated and bad files


@pytest.fixture(scope='module')
def cut_source(msgs):
    """An uncompressed multi-chunk bag, and where each message's record ends in it."""
    buf = io.BytesIO()
    write_bag(buf, msgs, chunk_size=3000)
    data = buf.getvalue()
    expected = [(topic, raw, t) for topic, _, t, raw in msgs]
    ends, pos = [], 0
    for _, payload, _ in expected:  # payloads are unique (frame ids, stamps) and stored verbatim
        at = data.index(payload, pos)
        ends.append(at + len(payload))
        pos = at
    header_end = 8 + 9 + int.from_bytes(data[9:17], 'little')
    return data, expected, ends, header_end


def check_cut(cut_source, cut: int) -> None:
    data, expected, ends, header_end = cut_source
    if cut < header_end:
        with pytest.raises(BagError) as err:
            BagReader(io.BytesIO(data[:cut]))
        assert '\n' not in str(err.value)
        return
    with pytest.warns(BagTruncatedWarning, match='truncated'):
        reader = BagReader(io.BytesIO(data[:cut]))
    assert reader.truncated
    n_complete = sum(1 for e in ends if e <= cut)
    got = [(m.topic, m.data, m.log_time_ns) for m in reader.messages()]
    assert got == expected[:n_complete]
    assert sum(reader.message_counts().values()) == n_complete
    if n_complete:
        assert reader.metadata() == META  # written first: survives any cut after it


def test_truncated_at_chosen_points(cut_source):
    data, _, ends, header_end = cut_source
    points = [0, 3, 8, 12, header_end - 1, header_end, header_end + 5, ends[0] - 1, ends[0],
              ends[len(ends) // 2], ends[len(ends) // 2] + 1, ends[-1], ends[-1] + 1, len(data) - 8,
              len(data) - 1]
    points += list(range(header_end, len(data), len(data) // 37))
    for cut in points:
        check_cut(cut_source, cut)


@settings(max_examples=60, deadline=None)
@given(frac=st.floats(min_value=0.0, max_value=1.0, exclude_max=True))
def test_truncated_anywhere(cut_source, frac):
    check_cut(cut_source, int(frac * len(cut_source[0])))


def test_truncated_compressed_chunk_keeps_complete_chunks(msgs):
    pytest.importorskip('lz4')
    buf = io.BytesIO()
    write_bag(buf, msgs, chunk_size=3000, compression='lz4')
    data = buf.getvalue()
    expected = [(topic, raw, t) for topic, _, t, raw in msgs]
    previous = -1
    for cut in range(len(data) // 10, len(data), len(data) // 10):
        with pytest.warns(BagTruncatedWarning):
            reader = BagReader(io.BytesIO(data[:cut]))
        got = [(m.topic, m.data, m.log_time_ns) for m in reader.messages()]
        assert got == expected[:len(got)] and len(got) >= previous
        previous = len(got)
    assert previous > 0


def test_flushed_but_unclosed_writer_is_readable(msgs):
    buf = io.BytesIO()
    bag = BagWriter(buf, META, flush_period_s=None)
    for topic, type_name in TYPES.items():
        bag.add_topic(topic, type_name)
    for topic, _, t, raw in msgs[:100]:
        bag.write(topic, raw, t)
    bag.flush()
    with pytest.warns(BagTruncatedWarning):
        reader = BagReader(io.BytesIO(buf.getvalue()))
    assert len(list(reader.messages())) == 100 and reader.metadata() == META
    assert reader.topics() == TYPES


def test_sigkilled_writer_process(tmp_path):
    """A recorder killed with SIGKILL leaves a file readable up to its last flush."""
    path = tmp_path / 'killed.mcap'
    script = textwrap.dedent(f"""
        import sys, time
        from geonn_ros.bag import BagWriter
        bag = BagWriter({str(path)!r}, {{'config': 'x'}}, flush_period_s=0.02)
        bag.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
        k = 0
        while True:
            bag.write('/clock', bytes([0, 1, 0, 0]) + k.to_bytes(4, 'little') + bytes(4), k * 1000)
            k += 1
            if k == 2000:
                print('ready', flush=True)
            if k % 100 == 0:
                time.sleep(0.001)
    """)
    env = dict(os.environ)
    proc = subprocess.Popen([sys.executable, '-c', script], stdout=subprocess.PIPE, env=env)
    try:
        assert proc.stdout.readline().strip() == b'ready'
        wait_for_messages(path, 2000, 60, alive=lambda: proc.poll() is None)   # flushed past message 2000
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    with pytest.warns(BagTruncatedWarning):
        reader = BagReader(path)
    times = [m.log_time_ns for m in reader.messages()]
    assert len(times) >= 2000 and times == [k * 1000 for k in range(len(times))]
    assert reader.metadata() == {'config': 'x'}
    assert reader.topics() == {'/clock': 'rosgraph_msgs/msg/Clock'}


@pytest.mark.parametrize('content, problem', [
    (b'', 'empty file'),
    (b'hello, this is a text file\n' * 10, 'not an MCAP file'),
    (bytes(random.Random(1).randrange(256) for _ in range(4096)), 'not an MCAP file'),
    (b'\x89MCAP0\r\n' + bytes(random.Random(2).randrange(256) for _ in range(4096)), 'corrupt'),
    (b'\x89MCAP', 'truncated before the MCAP header'),
])
def test_bad_files_raise_one_line_bag_error(tmp_path, content, problem):
    path = tmp_path / 'bad.mcap'
    path.write_bytes(content)
    with pytest.raises(BagError, match=problem) as err:
        BagReader(path)
    message = str(err.value)
    assert '\n' not in message and str(path) in message
    assert isinstance(err.value, ValueError)


def test_corrupt_chunk_fails_crc(tmp_path, bag_file):
    data = bytearray(bag_file.read_bytes())
    at = data.index(b'world_50')  # inside a chunk's records
    data[at] ^= 0xFF
    path = tmp_path / 'flipped.mcap'
    path.write_bytes(bytes(data))
    with pytest.raises(BagError, match='CRC') as err:
        list(BagReader(path).messages())
    assert '\n' not in str(err.value)


def test_missing_file():
    with pytest.raises(BagError, match='cannot open'):
        BagReader('/nonexistent/dir/run.mcap')



def summary_section(data: bytes) -> tuple[int, int]:
    """(summary start, end of the footer's CRC-covered fields) from a finished file's footer."""
    footer_at = len(data) - 8 - 29
    assert data[footer_at] == 0x02
    start = int.from_bytes(data[footer_at + 9:footer_at + 17], 'little')
    assert 0 < start < footer_at
    return start, len(data) - 8 - 4


def test_summary_crc_flip_every_byte_falls_back_to_the_data():
    """A flipped byte anywhere in the summary (statistics, channels, indexes, footer) never loses messages.
    30 messages in 6 chunks: the summary is ~9 kB either way (the schemas' text is most of it), and
    each of its bytes costs a full scan of the data (200 messages: 12 s, 60: 5 s; 30: 4.3 s on 2026-12-18)."""
    msgs = make_messages(30)
    buf = io.BytesIO()
    write_bag(buf, msgs, chunk_size=1500)
    data = buf.getvalue()
    start, crc_end = summary_section(data)
    expected_counts = {t: sum(1 for m in msgs if m[0] == t) for t in TYPES}
    expected = [(topic, raw, t) for topic, _, t, raw in msgs]
    flagged = 0
    for at in range(start, len(data) - 8):                     # every byte but the closing magic
        bad = bytearray(data)
        bad[at] ^= 0x10
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter('always')
            reader = BagReader(io.BytesIO(bytes(bad)))
            counts = reader.message_counts()
        assert counts == expected_counts, (at, counts)
        assert reader.topics() == TYPES, at
        if at < crc_end:                                       # the CRC covers it: always noticed
            assert any(issubclass(w.category, BagWarning) for w in caught), at
            flagged += 1
        if at % 97 == 0:
            assert [(m.topic, m.data, m.log_time_ns) for m in reader.messages()] == expected, at
    assert flagged == crc_end - start > 100


def test_summary_crc_warning_names_the_problem(tmp_path, bag_file):
    data = bytearray(bag_file.read_bytes())
    start, _ = summary_section(bytes(data))
    stats_at = data.index(bytes([0x0B]), start)                # the statistics record opens the summary here
    data[stats_at + 9 + 8 + 2 + 4 + 4 + 4 + 4 + 8 + 8 + 4] ^= 0x01   # first channel id of the per-channel counts
    path = tmp_path / 'flipped_summary.mcap'
    path.write_bytes(bytes(data))
    with pytest.warns(BagSummaryWarning, match='summary section fails its CRC check'):
        reader = BagReader(path)
    assert reader.summary_problem and not reader.truncated
    assert all(n > 0 for n in reader.message_counts().values())


def test_time_range_and_package_names(bag_file, msgs):
    import geonn_ros.bag as bag
    from geonn_ros.bag import cdr_leading_stamp_ns
    assert BagReader(bag_file).time_range() == (msgs[0][2], msgs[-1][2])
    assert BagReader(io.BytesIO(_empty_bag())).time_range() is None
    assert bag._message_class is bag.message_class                   # the name callers used before the split
    assert set(bag.__all__) <= set(dir(bag))
    raw = serialize(Clock(clock=stamp(1_234_567_890_123)))
    assert cdr_leading_stamp_ns(raw) == 1_234_567_890_123
    assert cdr_leading_stamp_ns(raw[:11]) is None
    assert cdr_leading_stamp_ns(raw[:8] + (1_000_000_000).to_bytes(4, 'little')) is None


def _empty_bag() -> bytes:
    buf = io.BytesIO()
    with BagWriter(buf) as w:
        w.add_topic('/clock', 'rosgraph_msgs/msg/Clock')
    return buf.getvalue()
