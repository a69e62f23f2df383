"""What the viz node draws and the recorder's /tf holds, without a graph (docs/DESIGN.md section 7.11).

- geonn_ros.viz: decimation by stamp, frames complete in lockstep (and after a dead agent), trails,
  errors on the true state, the transforms of a leader pose and a truth row;
- msg_adapters.viz: markers in the world frame, no NaN ever built; /tf serialized by hand, read back
  by two independent readers (rosbags' Jazzy typestore and mcap_ros2 from the stored schema) and
  by our own BagReader, with the hash rosidl gives tf2_msgs/msg/TFMessage;
- msg_adapters.cdr.float64_multiarray_cdr against rclpy's serializer.
"""
from __future__ import annotations

import io
import math

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from geonn_ros import topics
from geonn_ros.bag import BagReader, BagWriter, message_definition, type_description_hash
from geonn_ros.groups.se3 import exp_se3
from geonn_ros.scenario import load_scenario
from geonn_ros.viz import Decimator, FrameBuilder, TfDeriver, truth_pose, truth_stamp_ns
from msg_adapters import AdapterError
from msg_adapters.cdr import float64_multiarray_cdr
from msg_adapters.viz import NAMESPACES, frame_to_marker_array, tf_message_cdr, transform_parts

SC = load_scenario('config/paper.yaml')
IDS = SC.agent_ids
OFFSETS = [SC.agent(i).offset for i in IDS]
MS = 1_000_000


def pose(x, y=0.0, z=0.0, rot=(0.0, 0.0, 0.0)):
    return exp_se3(np.array([*rot, 0.0, 0.0, 0.0])) @ np.array(
        [[1, 0, 0, x], [0, 1, 0, y], [0, 0, 1, z], [0, 0, 0, 1]], dtype=float)


def test_decimator_takes_the_first_stamp_of_each_window():
    d = Decimator(40 * MS)
    got = [k for k in range(0, 200, 3) if d.due(k * MS)]
    assert got == [0, 42, 81, 120, 162]
    assert not d.due(150 * MS)                         # late or repeated stamps: not due again


def test_truth_stamp_is_the_step_stamp():
    for dt_ns in (1_000_000, 500_000, 2_000_000, 3_000_000, 250_000):
        for k in (0, 1, 7, 12_345, 29_999, 120_000):
            assert truth_stamp_ns((k * dt_ns) / 1e9) == k * dt_ns      # sim.step_time, exactly
    assert truth_stamp_ns(0.5, epoch_ns=10**18) == 10**18 + 500_000_000


def lockstep(builder, steps, truth_every=10, dead=(), leader=lambda k: pose(0.01 * k)):
    """Feed a builder as a 1 ms lockstep graph does: leader one step ahead, truth, then wrenches."""
    frames = builder.leader(0, leader(0))
    for k in range(steps):
        s = k * MS
        frames += builder.leader(s + MS, leader(k + 1))
        if k % truth_every == 0:
            for i in IDS:
                frames += builder.truth(i, s, pose(i, 0.001 * k), np.ones(6) if i != 1 or k < 100 else
                                        np.array([0.4, 1, 1, 1, 0.5, 1]))
        for i in IDS:
            if i not in dead and builder.wants_wrench(s):
                frames += builder.wrench(i, s, np.array([0.0, 0.0, 1.0, 0.0, 0.0, 10.0 + i]))
    return frames


def test_frames_are_complete_and_decimated():
    b = FrameBuilder(IDS, OFFSETS, rate_hz=25.0, trail_period_s=0.04, trail_length_s=1.0)
    frames = lockstep(b, 400)
    assert [f.stamp_ns for f in frames] == [k * 40 * MS for k in range(10)]
    f = frames[5]
    assert set(f.bodies) == set(f.slots) == set(f.wrench) == set(IDS)
    np.testing.assert_array_equal(f.leader, pose(0.01 * 200))           # the leader pose of that stamp
    np.testing.assert_allclose(f.slots[1], pose(0.01 * 200) @ OFFSETS[0])
    np.testing.assert_array_equal(f.wrench[2], [0, 0, 1, 0, 0, 12])
    assert f.trails[1].shape == (6, 3) and f.trails['leader'].shape == (6, 3)
    row = dict(zip(topics.VIZ_ERRORS_LAYOUT, f.row(1)))
    assert row['t'] == 0.2 and row['fault'] == 1.0 and row['efficiency_min'] == 0.4
    assert math.isclose(row['u_norm'], math.hypot(1.0, 11.0)) and math.isclose(row['force_norm'], 11.0)
    g_d = pose(2.0) @ OFFSETS[0]
    assert math.isclose(row['pos_err'], np.linalg.norm(np.linalg.inv(g_d) @ pose(1, 0.2) @ [0, 0, 0, 1] - [0, 0, 0, 1]))
    assert dict(zip(topics.VIZ_ERRORS_LAYOUT, frames[0].row(1)))['fault'] == 0.0


def test_a_wrench_that_comes_before_its_frames_truth_rows_is_kept():
    """DDS keeps no order between topics: an agent's wrench for stamp 0 may arrive before the plant's truth
    rows of stamp 0 (it did in test_viz_recording under load: the first frame had no force arrows)."""
    b = FrameBuilder(IDS, OFFSETS)
    u = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 12.0])
    for i in IDS:
        assert b.wants_wrench(0)
        assert b.wrench(i, 0, u) == []                                  # no frame yet: kept for it
    b.leader(0, pose(0.0))
    frames = []
    for i in IDS:
        frames += b.truth(i, 0, pose(float(i)), np.ones(6))
    assert len(frames) == 1 and set(frames[0].wrench) == set(IDS)
    np.testing.assert_array_equal(frames[0].wrench[2], u)


def test_a_dead_agent_delays_a_frame_by_one_period_at_most():
    b = FrameBuilder(IDS, OFFSETS)
    frames = lockstep(b, 200, dead=(3,))
    assert [f.stamp_ns for f in frames] == [0, 40 * MS, 80 * MS, 120 * MS]     # each handed out by the next
    assert 3 not in frames[0].wrench and 3 in frames[0].bodies                  # no wrench ever came: no arrow
    assert [f.stamp_ns for f in b.flush()] == [160 * MS]


def test_markers_are_in_the_world_frame_and_finite():
    b = FrameBuilder(IDS, OFFSETS, trail_period_s=0.04)
    frame = lockstep(b, 400)[-1]
    markers = frame_to_marker_array(frame).markers
    assert {m.header.frame_id for m in markers} == {topics.WORLD_FRAME}
    assert {m.ns for m in markers} == set(NAMESPACES)
    assert len({(m.ns, m.id) for m in markers}) == len(markers)
    for m in markers:
        assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == frame.stamp_ns
        o = m.pose.orientation
        assert math.isclose(o.x ** 2 + o.y ** 2 + o.z ** 2 + o.w ** 2, 1.0)
        values = [m.pose.position.x, m.pose.position.y, m.pose.position.z, m.scale.x, m.scale.y, m.scale.z,
                  *(v for p in m.points for v in (p.x, p.y, p.z))]
        assert all(math.isfinite(v) for v in values), (m.ns, m.id)
    body = {m.id: m for m in markers if m.ns == 'body'}
    assert body[1].color.r > 0.8 and 'fault' in next(m.text for m in markers if m.ns == 'label' and m.id == 1)
    force = next(m for m in markers if m.ns == 'force' and m.id == 2)
    assert math.isclose(force.points[1].z - force.points[0].z, 0.05 * 12.0)     # force_scale 0.05 m/N
    assert len(serialize_message(frame_to_marker_array(frame))) < 20_000


def test_no_nan_reaches_a_marker_or_a_transform():
    b = FrameBuilder(IDS, OFFSETS)
    frame = lockstep(b, 100)[-1]
    frame.wrench[1] = np.array([0, 0, 0, np.nan, 0, 0])
    with pytest.raises(AdapterError):
        frame_to_marker_array(frame)
    bad = np.eye(4)
    bad[0, 3] = np.inf
    with pytest.raises(AdapterError):
        tf_message_cdr([(0, 'world', 'x', bad)])
    with pytest.raises(AdapterError):
        transform_parts(np.diag([2.0, 1.0, 1.0, 1.0]))
    row = np.zeros(topics.layout_width(topics.TRUTH_LAYOUT))
    row[topics.TRUTH['quaternion']] = [0, 0, 0, 1]
    truth_pose(row)
    row[topics.TRUTH['position'].start] = np.nan
    with pytest.raises(ValueError):
        truth_pose(row)


def test_tf_deriver_frames_and_rate():
    d = TfDeriver(IDS, OFFSETS, rate_hz=25.0)
    out = [d.leader(k * MS, pose(0.01 * k)) for k in range(100)]
    assert [len(o) for o in out if o] == [1 + len(IDS)] * 3                    # stamps 0, 40, 80 ms
    first = next(o for o in out if o)
    assert [(p, c) for _, p, c, _ in first] == [('world', 'leader/base_link')] + [
        ('leader/base_link', f'agent_{i}/slot') for i in IDS]
    np.testing.assert_array_equal(first[1][3], OFFSETS[0])
    got = [d.agent(2, k * 10 * MS, pose(1.0)) for k in range(10)]
    assert [o[0][0] for o in got if o] == [0, 40 * MS, 80 * MS] and got[0][0][2] == 'agent_2/base_link'
    assert d.agent(99, 0, pose(0)) == []


@pytest.fixture(scope='module')
def tf_bag():
    """A bag holding /tf written as the recorder writes it."""
    d = TfDeriver(IDS, OFFSETS)
    sent = []
    buf = io.BytesIO()
    with BagWriter(buf, {'x': 'y'}) as bag:
        bag.add_topic(topics.TF, topics.TF_TYPE, metadata={'derived_by': 'test'})
        for k in range(0, 200, 10):
            for tr in (d.leader(k * MS, pose(0.1 * k, rot=(0.1, 0.2, 0.3))), d.agent(1, k * MS, pose(1, 2, 3))):
                if tr:
                    bag.write(topics.TF, tf_message_cdr(tr), k * MS)
                    sent.append(tr)
    return buf.getvalue(), sent


def _expected(tr):
    return [(s, p, c, *transform_parts(g)[0], *transform_parts(g)[1]) for s, p, c, g in tr]


def _fields(m):
    return [(t.header.stamp.sec * 10**9 + t.header.stamp.nanosec, t.header.frame_id, t.child_frame_id,
             t.transform.translation.x, t.transform.translation.y, t.transform.translation.z,
             t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z, t.transform.rotation.w)
            for t in m.transforms]


def test_tf_definition_and_hash_are_jazzys():
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    assert type_description_hash(topics.TF_TYPE) == ts.hash_rihs01(topics.TF_TYPE)
    text = message_definition(topics.TF_TYPE)
    assert text.startswith('geometry_msgs/TransformStamped[] transforms\n')
    assert 'MSG: geometry_msgs/TransformStamped' in text and 'MSG: builtin_interfaces/Time' in text


def test_tf_read_by_rosbags(tf_bag, tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    data, sent = tf_bag
    path = tmp_path / 'tf.mcap'
    path.write_bytes(data)
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        got = [_fields(reader.deserialize(raw, conn.msgtype)) for conn, _, raw in reader.messages()]
    assert got == [_expected(tr) for tr in sent]


def test_tf_read_by_mcap_ros2_from_the_stored_schema(tf_bag):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    data, sent = tf_bag
    reader = make_reader(io.BytesIO(data), decoder_factories=[DecoderFactory()])
    got = [_fields(m) for _, ch, _, m in reader.iter_decoded_messages()]
    assert got == [_expected(tr) for tr in sent]
    channel = next(iter(reader.get_summary().channels.values()))
    assert channel.metadata['derived_by'] == 'test' and channel.metadata['topic_type_hash'].startswith('RIHS01_')
    ours = BagReader(io.BytesIO(data))
    assert [_fields(d.msg) for d in ours.decoded(topics.TF)] == got             # no tf2_msgs here: mcap_ros2


def test_float64_multiarray_cdr_matches_rclpy():
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    for dims in ([], [MultiArrayDimension(label='ab', size=3, stride=3)],
                 [MultiArrayDimension(label='a', size=3, stride=3), MultiArrayDimension(label='bcdefgh', size=1)]):
        for n in (0, 1, 5, 32):
            m = Float64MultiArray(data=[1.5 * k for k in range(n)])
            m.layout.dim = dims
            m.layout.data_offset = 7
            np.testing.assert_array_equal(float64_multiarray_cdr(serialize_message(m)), [1.5 * k for k in range(n)])
    with pytest.raises(AdapterError):
        float64_multiarray_cdr(serialize_message(Float64MultiArray(data=[1.0, 2.0]))[:-4])
