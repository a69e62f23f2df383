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
