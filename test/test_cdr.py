"""msg_adapters.cdr decodes serialized messages to the same numbers as the object path."""
import math

import numpy as np
import pytest
from geometry_msgs.msg import AccelStamped, PoseStamped, TwistStamped, WrenchStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from rclpy.serialization import serialize_message

import msg_adapters as ma
from geonn_ros.groups import SE3
from msg_adapters import cdr

vec6 = arrays(np.float64, 6, elements=st.floats(-50, 50, allow_nan=False))
frames = st.text(alphabet='abcdefghij_0123456789', min_size=0, max_size=13)
stamps = st.integers(0, 2 ** 31 * 10 ** 9 - 1)


@settings(max_examples=80, deadline=None)
@given(xi=vec6, a=vec6, frame=frames, stamp=stamps)
def test_same_numbers_as_the_object_path(xi, a, frame, stamp):
    g = SE3.exp(xi / 10)
    pose = ma.matrix_to_pose_stamped(g, stamp, frame)
    s, gg = cdr.pose_stamped_cdr(serialize_message(pose))
    assert s == stamp and np.array_equal(gg, ma.pose_to_matrix(pose))
    for build, decode, back in ((ma.xi_to_twist_stamped, cdr.twist_stamped_cdr, ma.twist_to_xi),
                                (ma.dxi_to_accel_stamped, cdr.accel_stamped_cdr, ma.accel_to_dxi),
                                (ma.u_to_wrench_stamped, cdr.wrench_stamped_cdr, ma.wrench_to_u)):
        msg = build(a, stamp, frame)
        s, v = decode(serialize_message(msg))
        assert s == stamp and np.array_equal(v, back(msg)) and np.array_equal(v, a)


def _raw_pose(x=1.0, q=(0.0, 0.0, 0.0, 1.0)):
    m = PoseStamped()
    m.pose.position.x = x
    m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = q
    return serialize_message(m)


def test_rejects_what_the_object_path_rejects():
    with pytest.raises(ma.AdapterError, match='position.x'):
        cdr.pose_stamped_cdr(_raw_pose(x=math.nan))
    with pytest.raises(ma.AdapterError, match='orientation'):
        cdr.pose_stamped_cdr(_raw_pose(q=(0.0, 0.0, 0.0, 2.0)))
    t = TwistStamped()
    t.twist.angular.z = math.inf
    with pytest.raises(ma.AdapterError, match='angular.z'):
        cdr.twist_stamped_cdr(serialize_message(t))
    for bad in (b'', b'\x00\x01\x00\x00', b'garbage-garbage-garbage'):
        with pytest.raises(ma.AdapterError):
            cdr.pose_stamped_cdr(bad)
    with pytest.raises(ma.AdapterError, match='truncated'):
        cdr.pose_stamped_cdr(_raw_pose()[:-8])
    assert cdr.stamp_cdr(serialize_message(AccelStamped())) == 0
    assert cdr.wrench_stamped_cdr(serialize_message(WrenchStamped()))[1].tolist() == [0.0] * 6


def test_encoders_give_the_message_object_path_field_for_field():
    """msg_adapters.cdr's *_to_cdr bytes (what the nodes publish raw) deserialize to exactly the
    messages matrix_to_pose_stamped & co. build, at random poses, vectors, stamps and frames; the
    decoders read them back bit for bit; non-finite values are refused as on the object path."""
    from geometry_msgs.msg import AccelStamped, PoseStamped, TwistStamped, WrenchStamped
    from rclpy.serialization import deserialize_message, serialize_message
    from rosgraph_msgs.msg import Clock

    from geonn_ros.groups import SE3
    rng = np.random.default_rng(11)
    for k in range(200):
        g = SE3.exp(rng.normal(size=6) * 3)
        x = rng.normal(size=6) * 10
        stamp = int(rng.integers(-2 ** 40, 2 ** 50))
        frame = '' if k % 5 == 0 else f'agent_{k}' * (k % 3 + 1)
        for enc, obj, typ in ((cdr.pose_stamped_to_cdr(g, stamp, frame), ma.matrix_to_pose_stamped(g, stamp, frame),
                               PoseStamped),
                              (cdr.twist_stamped_to_cdr(x, stamp, frame), ma.xi_to_twist_stamped(x, stamp, frame),
                               TwistStamped),
                              (cdr.accel_stamped_to_cdr(x, stamp, frame), ma.dxi_to_accel_stamped(x, stamp, frame),
                               AccelStamped),
                              (cdr.wrench_stamped_to_cdr(x, stamp, frame), ma.u_to_wrench_stamped(x, stamp, frame),
                               WrenchStamped)):
            assert deserialize_message(enc, typ) == obj
            assert len(enc) == len(serialize_message(obj))
        s, g2 = cdr.pose_stamped_cdr(cdr.pose_stamped_to_cdr(g, stamp, frame))
        assert s == stamp and np.array_equal(g2, ma.pose_to_matrix(ma.matrix_to_pose_stamped(g, stamp)))
        assert np.array_equal(cdr.wrench_stamped_cdr(cdr.wrench_stamped_to_cdr(x, stamp))[1], x)
        assert deserialize_message(cdr.clock_to_cdr(stamp), Clock) == ma.ns_to_clock(stamp)
        assert cdr.clock_cdr(cdr.clock_to_cdr(stamp)) == stamp
    bad = np.zeros(6)
    bad[2] = np.nan
    with pytest.raises(ma.AdapterError):
        cdr.wrench_stamped_to_cdr(bad, 0)
    g = np.eye(4)
    g[0, 3] = np.inf
    with pytest.raises(ma.AdapterError):
        cdr.pose_stamped_to_cdr(g, 0)
    with pytest.raises(ma.AdapterError):
        cdr.clock_to_cdr(0.5)                                  # a float stamp: refused as on the object path
