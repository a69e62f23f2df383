"""The recorder node: no loss in lockstep, metadata, raw bytes, interop (rosbags, mcap_ros2), SIGINT/SIGKILL.

Graph tests start real processes (geonn_ros.ros.launcher.ProcessGroup, which stops them all even
when a test fails); DDS stays on this host (test/conftest.py).
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
from support import geonn_ros

from geonn_ros.bag import BagReader, BagTruncatedWarning
from geonn_ros.graph_spec import GraphSpec, graph_topics, node_argv
from geonn_ros.recording import REORDER_WINDOW_NS
from geonn_ros.ros.graph_watch import GraphWatch
from geonn_ros.ros.launcher import ProcessGroup, ros_env
from geonn_ros.run import run_graph, wait_recorder_matched
from geonn_ros.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'paper.yaml'
DURATION = 0.3
CLI = [sys.executable, '-m', 'geonn_ros.cli']


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    """A 0.3 s lockstep run of the paper scenario, recorded (the orchestrator stops it with SIGINT)."""
    out = tmp_path_factory.mktemp('rec')
    sc = load_scenario(CONFIG).with_overrides(duration=DURATION)
    bag = out / 'run.mcap'
    summary = run_graph(GraphSpec(sc, str(CONFIG), 'nn', record=str(bag), overrides={'duration': DURATION},
                                  log_dir=str(out / 'logs')))
    assert not summary['failed'], summary
    return bag, summary, sc


def header_stamp(data: bytes) -> int:
    """std_msgs/Header stamp at the start of a little-endian CDR payload [ns]."""
    return int.from_bytes(data[4:8], 'little', signed=True) * 1_000_000_000 + int.from_bytes(data[8:12], 'little')


def test_lockstep_records_every_message(recorded):
    bag, summary, sc = recorded
    n = round(DURATION / sc.dt)
    assert summary['steps'] == n and summary['exit_codes']['recorder'] == 0
    with warnings.catch_warnings():
        warnings.simplefilter('error', BagTruncatedWarning)    # SIGINT finalized the file
        reader = BagReader(bag)
    counts = reader.message_counts()
    every = math.ceil(n / 10)                                  # monitor_every = truth_every = 10
    for i in sc.agent_ids:
        for topic in (f'/agent_{i}/pose', f'/agent_{i}/twist', f'/agent_{i}/wrench'):
            assert counts[topic] == n, topic
            msgs = list(reader.messages(topic))
            assert [header_stamp(m.data) for m in msgs] == [k * sc.dt_ns for k in range(n)], topic
            # log time: the recorder's /clock when the message came; near its stamp (what the
            # steps of geonn_ros.recording rely on), not equal to it
            assert all(abs(m.log_time_ns - header_stamp(m.data)) < REORDER_WINDOW_NS for m in msgs), topic
            assert [m.log_time_ns for m in msgs] == sorted(m.log_time_ns for m in msgs)
        assert counts[f'/agent_{i}/monitor'] == every
        assert counts[f'/plant/agent_{i}/truth'] == every
    assert counts['/clock'] == n
    clock = [m.log_time_ns for m in reader.messages('/clock')]
    assert clock == [k * sc.dt_ns for k in range(n)]
    span = reader.time_range()
    assert span[0] >= 0 and span[1] <= clock[-1]
    for topic in ('/leader/pose', '/leader/twist', '/leader/accel'):
        assert counts[topic] == n + 1, topic                   # the leader publishes one step ahead
    assert counts['/diagnostics'] == every * len(sc.agent_ids)
    assert reader.rosbag2_metadata()['message_count'] == reader.message_count


def test_metadata_describes_the_run(recorded):
    bag, _, sc = recorded
    meta = BagReader(bag).metadata()
    assert meta['config_yaml'] == CONFIG.read_text()
    params = json.loads(meta['parameters'])
    assert params['duration'] == DURATION and params['agent_ids'] == [1, 2, 3]
    assert meta['controller'] == 'nn' and meta['realtime'] == 'false'
    info = json.loads(meta['run_info'])
    assert info['controller'] == 'nn' and info['agent_ids'] == [1, 2, 3]
    assert json.loads(meta['message_counts'])['/clock'] == round(DURATION / sc.dt)


def test_recorded_fields_read_by_rosbags_and_mcap_ros2(recorded):
    """Independent readers see the same counts and the same field values as rclpy's decoder."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag, _, sc = recorded
    ours = BagReader(bag)
    topics = ['/agent_1/pose', '/agent_2/wrench', '/leader/accel', '/clock', '/agent_3/monitor']

    def fields(topic, m):
        if topic.endswith('pose'):
            p, q = m.pose.position, m.pose.orientation
            return (m.header.stamp.sec, m.header.stamp.nanosec, p.x, p.y, p.z, q.x, q.y, q.z, q.w)
        if topic.endswith('wrench'):
            w = m.wrench
            return (m.header.frame_id, w.torque.x, w.torque.y, w.torque.z, w.force.x, w.force.y, w.force.z)
        if topic.endswith('accel'):
            a = m.accel
            return (a.angular.x, a.angular.y, a.angular.z, a.linear.x, a.linear.y, a.linear.z)
        if topic == '/clock':
            return (m.clock.sec, m.clock.nanosec)
        return tuple(float(x) for x in m.data)

    expected = {t: [(d.log_time_ns, fields(t, d.msg)) for d in ours.decoded(t, backend='rclpy')] for t in topics}
    first = expected['/agent_1/pose'][0][1]
    assert first[:2] == (0, 0) and first[2:5] == (0.0, 1.0, 4.0)      # agent 1's initial pose from the config
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert {t: conns[t].msgcount for t in topics} == {t: len(v) for t, v in expected.items()}
        got = {t: [] for t in topics}
        for conn, t, raw in reader.messages(connections=[conns[t] for t in topics]):
            got[conn.topic].append((t, fields(conn.topic, reader.deserialize(raw, conn.msgtype))))
    assert got == expected
    with open(bag, 'rb') as f:
        got = {t: [] for t in topics}
        for _s, channel, message, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=topics, log_time_order=True):
            got[channel.topic].append((message.log_time, fields(channel.topic, decoded)))
    assert got == expected


def test_recorder_standalone_fields_and_discovery(tmp_path):
    """Messages published by this test (known topics, a discovered one) are all in the file, unchanged."""
    import numpy as np
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64MultiArray, String

    import msg_adapters as ma

    bag = tmp_path / 'alone.mcap'
    with ProcessGroup(env=ros_env(), log_dir=tmp_path / 'logs') as group:
        group.start('recorder', node_argv('recorder', {'config': str(CONFIG), 'output': str(bag),
                                                       'discovery_period': 0.1}))   # autostart: active
        ctx = rclpy.Context()
        rclpy.init(context=ctx)
        try:
            node = rclpy.create_node('pub', context=ctx)
            qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
            pubs = {'/clock': node.create_publisher(Clock, '/clock', qos),
                    '/agent_1/pose': node.create_publisher(PoseStamped, '/agent_1/pose', qos),
                    '/agent_1/monitor': node.create_publisher(Float64MultiArray, '/agent_1/monitor', qos),
                    '/extra/chatter': node.create_publisher(String, '/extra/chatter', qos)}
            deadline = time.monotonic() + 20
            while any(p.get_subscription_count() < 1 for p in pubs.values()):
                assert time.monotonic() < deadline, 'recorder did not subscribe to every topic'
                time.sleep(0.05)
            sent = {t: [] for t in pubs}
            for k in range(50):
                stamp = 1_000_000_000 + k * 1_000_000
                msgs = {'/clock': ma.ns_to_clock(stamp),
                        '/agent_1/pose': ma.matrix_to_pose_stamped(np.eye(4), stamp),
                        '/agent_1/monitor': Float64MultiArray(data=[stamp / 1e9, float(k)]),
                        '/extra/chatter': String(data=f'hello {k}')}
                msgs['/agent_1/pose'].pose.position.x = 0.1 * k
                for t, m in msgs.items():
                    pubs[t].publish(m)
                    sent[t].append((stamp, m))
            # a header stamp 1e9 s in the future is data: logged at the recorder's clock
            rogue = ma.matrix_to_pose_stamped(np.eye(4), 1_000_000_000 * 1_000_000_000 + 1_049_000_000)
            rogue.header.frame_id = 'rogue'
            # so is a rogue /clock 1e6 s ahead: recorded, not taken as the log time
            rogue_clock = ma.ns_to_clock(1_000_000 * 1_000_000_000)
            pubs['/clock'].publish(rogue_clock)
            pubs['/agent_1/pose'].publish(rogue)
            for t, p in pubs.items():                   # in the recorder's queues (it drains them at exit)
                assert p.wait_for_all_acked(rclpy.duration.Duration(seconds=30)), t
            node.destroy_node()
        finally:
            ctx.try_shutdown()
        codes = group.stop()                  # every sample acknowledged: the recorder drains its queues at exit
    assert codes['recorder'] == 0
    reader = BagReader(bag)
    clock = {s for s, _ in sent['/clock']}
    for t, items in sent.items():
        got = [(m.log_time_ns, deserialize_message(m.data, type(items[0][1]))) for m in reader.messages(t)]
        if t == '/agent_1/pose':
            # the rogue stamp: data, not time (logged at the recorder's clock: 0 if its /clock queue
            # had not been taken yet when the pose's was; the topics' callbacks come in any order)
            assert got[-1][1] == rogue and (got[-1][0] in clock or got[-1][0] == 0), got[-1][0]
            got = got[:-1]
        if t == '/clock':
            assert got[-1][1] == rogue_clock and got[-1][0] == max(clock)  # the rogue clock: data, not time
            got = got[:-1]
        assert [d for _, d in got] == [d for _, d in items], t      # every field of every message
        # log times are the recorder's clock: the latest /clock when the message came (0 before one)
        assert all(s in clock or s == 0 for s, _ in got), t
        if t == '/clock':
            assert [s for s, _ in got] == [s for s, _ in items]
    span = reader.time_range()
    assert span[1] <= max(clock), span                                # the file's time stays the run's
    assert reader.topics()['/extra/chatter'] == 'std_msgs/msg/String'
    r = subprocess.run(CLI + ['replay', str(bag), '--rate', '1', '--topics', '/agent_1/pose'], capture_output=True,
                       text=True, env=ros_env(), timeout=60)
    assert r.returncode == 0 and 'published 51 messages' in r.stderr, r.stderr


def test_sigkill_leaves_a_readable_file(tmp_path):
    """A recorder killed mid-run: report, replay and verify read up to the last complete record, warning."""
    bag = tmp_path / 'killed.mcap'
    env = ros_env()
    common = {'config': str(CONFIG), 'duration': 3.0}
    with ProcessGroup(env=env, log_dir=tmp_path / 'logs') as group, GraphWatch(int(env['ROS_DOMAIN_ID'])) as watch:
        rec = group.start('recorder', node_argv('recorder', {**common, 'output': str(bag), 'controller': 'nn',
                                                             'flush_period': 0.1}))        # autostart: active
        group.start('leader', node_argv('leader', {**common, 'extra_readers': 1}))
        for i in (1, 2, 3):
            group.start(f'agent_{i}', node_argv('agent', {**common, 'id': i}, remap_name=f'agent_{i}'))
        # the plant is brought up as geonn-ros run does it: configured (its publishers exist from
        # then on), activated once the recorder has matched every publisher (its /recorder/status)
        group.start('plant', node_argv('plant', {**common, 'extra_readers': 1, 'autostart': False}))
        assert watch.change_state(['plant'], 'configure', 30.0) == []
        wait_recorder_matched(watch, (group,), graph_topics([1, 2, 3]), timeout=30.0)
        assert watch.recorder_matched(graph_topics([1, 2, 3])), 'the recorder did not match every publisher'
        assert watch.change_state(['plant'], 'activate', 30.0) == []
        deadline = time.monotonic() + 60
        while not bag.exists() or bag.stat().st_size < 300_000:
            assert time.monotonic() < deadline and rec.poll() is None
            time.sleep(0.1)
        os.kill(rec.pid, signal.SIGKILL)
        rec.wait(10)
    with pytest.warns(BagTruncatedWarning):
        reader = BagReader(bag)
    assert reader.truncated and reader.message_counts()['/agent_1/wrench'] > 10
    for argv in (['verify', str(bag)], ['report', str(bag), '--out', str(tmp_path / 'rep'), '--json'],
                 ['replay', str(bag), '--rate', '100', '--topics', '/agent_1/pose']):
        r = geonn_ros(*argv, env=env, timeout=120)
        # verify may find a sample DDS dropped on the way to the recorder (exit 1, see the report
        # on LOCKSTEP_QOS depth); what matters here is that the cut file is read, not refused (2)
        ok = (0, 1) if argv[0] == 'verify' else (0,)
        assert r.returncode in ok, (argv, r.stdout, r.stderr)
        assert 'truncated' in r.stderr and 'Traceback' not in r.stderr, r.stderr
    assert (tmp_path / 'rep' / 'rotation_angles.png').stat().st_size > 1000


def test_recorder_bad_parameters_exit_2(tmp_path):
    r = subprocess.run(node_argv('recorder', {'config': str(CONFIG)}), capture_output=True, text=True,
                       env=ros_env(), timeout=60)
    assert r.returncode == 2 and 'output' in r.stderr and 'Traceback' not in r.stderr, r.stderr
    r = subprocess.run(node_argv('recorder', {'config': str(CONFIG), 'output': str(tmp_path / 'x.mcap'),
                                              'run_info': 'nope'}), capture_output=True, text=True,
                       env=ros_env(), timeout=60)
    assert r.returncode == 2 and 'run_info' in r.stderr and 'Traceback' not in r.stderr, r.stderr
