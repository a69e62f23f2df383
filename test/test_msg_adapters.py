"""msg_adapters: hand-built messages, property round trips, rejection of bad numbers.

No ROS graph and no ``rclpy.init``: messages are plain Python objects.
"""
import math
import subprocess
import sys

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import (
    Accel,
    AccelStamped,
    Pose,
    PoseStamped,
    Quaternion,
    Twist,
    TwistStamped,
    Wrench,
    WrenchStamped,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from rosgraph_msgs.msg import Clock

import msg_adapters as ma
from geonn_ros.groups import SE3
from geonn_ros.groups.so3 import QuaternionError, wire_roundtrip_pose

finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)
vec6 = arrays(np.float64, 6, elements=finite)
# rotation part up to ~2 pi in norm so the whole of SO(3) is covered, including near pi
tangent = arrays(np.float64, 6, elements=st.floats(-7.0, 7.0, allow_nan=False))
bad = st.sampled_from([math.nan, math.inf, -math.inf])
stamps = st.integers(min_value=-2 ** 31 * 10 ** 9, max_value=(2 ** 31 - 1) * 10 ** 9 + 999_999_999)


NO_RCLPY = """
import sys
import msg_adapters, msg_adapters.cdr
import numpy as np
ma = msg_adapters
msg = ma.matrix_to_pose_stamped(np.eye(4), 5, 'map')     # message classes build without a context
assert ma.pose_to_matrix(msg.pose).shape == (4, 4)
assert 'rclpy' not in sys.modules, sorted(m for m in sys.modules if m.startswith('rclpy'))
"""


def test_adapters_need_no_rclpy():
    """In a fresh interpreter (in this one, other test modules have imported rclpy already):
    importing and using the adapters pulls in no rclpy at all."""
    r = subprocess.run([sys.executable, '-c', NO_RCLPY], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


# ---------------------------------------------------------------- hand-built messages

def test_pose_by_hand_90deg_about_z():
    s = math.sqrt(0.5)
    msg = Pose()
    msg.position.x, msg.position.y, msg.position.z = 1.0, -2.0, 3.5
    msg.orientation = Quaternion(x=0.0, y=0.0, z=s, w=s)
    g = ma.pose_to_matrix(msg)
    assert g.dtype == np.float64 and g.shape == (4, 4)
    np.testing.assert_allclose(g[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_array_equal(g[:3, 3], [1.0, -2.0, 3.5])
    np.testing.assert_array_equal(g[3], [0, 0, 0, 1])


def test_pose_stamped_by_hand_and_header():
    msg = PoseStamped()
    msg.header.stamp = Time(sec=3, nanosec=250_000_000)
    msg.pose.orientation = Quaternion(x=1.0, y=0.0, z=0.0, w=0.0)   # 180 deg about x
    g = ma.pose_to_matrix(msg)
    np.testing.assert_allclose(g[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-15)
    assert ma.header_ns(msg) == 3_250_000_000


def test_matrix_to_pose_fills_given_messages():
    g = SE3.exp(np.array([0.1, -0.2, 0.3, 1.0, 2.0, 3.0]))
    plain = Pose()
    assert ma.matrix_to_pose(g, plain) is plain
    stamped = PoseStamped()
    stamped.header.frame_id = 'keep'
    assert ma.matrix_to_pose(g, stamped) is stamped
    assert stamped.header.frame_id == 'keep'
    assert stamped.pose == plain
    assert stamped.pose.orientation.w >= 0
    out = ma.matrix_to_pose_stamped(g, 1_500_000_001, frame_id='map')
    assert out.header.frame_id == 'map'
    assert (out.header.stamp.sec, out.header.stamp.nanosec) == (1, 500_000_001)
    assert ma.matrix_to_pose_stamped(g, 0).header.frame_id == ma.DEFAULT_FRAME_ID


def test_twist_wrench_accel_field_order_by_hand():
    t = Twist()
    t.angular.x, t.angular.y, t.angular.z = 1.0, 2.0, 3.0
    t.linear.x, t.linear.y, t.linear.z = 4.0, 5.0, 6.0
    np.testing.assert_array_equal(ma.twist_to_xi(t), [1, 2, 3, 4, 5, 6])
    ts = TwistStamped(twist=t)
    np.testing.assert_array_equal(ma.twist_to_xi(ts), [1, 2, 3, 4, 5, 6])

    w = ma.u_to_wrench(np.arange(6.0))
    assert isinstance(w, Wrench)
    assert (w.torque.x, w.torque.y, w.torque.z) == (0.0, 1.0, 2.0)
    assert (w.force.x, w.force.y, w.force.z) == (3.0, 4.0, 5.0)

    a = Accel()
    a.angular.z, a.linear.x = -1.0, 9.0
    np.testing.assert_array_equal(ma.accel_to_dxi(AccelStamped(accel=a)), [0, 0, -1, 9, 0, 0])


def test_stamped_builders():
    xi = np.arange(6.0) - 2.5
    ts = ma.xi_to_twist_stamped(xi, 7, frame_id='agent_0')
    assert isinstance(ts, TwistStamped) and ts.header.frame_id == 'agent_0'
    assert ma.header_ns(ts) == 7
    np.testing.assert_array_equal(ma.twist_to_xi(ts), xi)
    ws = ma.u_to_wrench_stamped(xi, 8, frame_id='agent_1')
    assert isinstance(ws, WrenchStamped) and ma.header_ns(ws) == 8
    np.testing.assert_array_equal(ma.wrench_to_u(ws), xi)
    acs = ma.dxi_to_accel_stamped(xi, 9)
    assert isinstance(acs, AccelStamped) and ma.header_ns(acs) == 9
    np.testing.assert_array_equal(ma.accel_to_dxi(acs), xi)
    # reusing a message object fills it in place
    again = ma.u_to_wrench_stamped(-xi, 10, msg=ws)
    assert again is ws and ma.header_ns(ws) == 10
    np.testing.assert_array_equal(ma.wrench_to_u(ws), -xi)


def test_clock_and_stamps_by_hand():
    c = ma.ns_to_clock(12_000_000_345)
    assert isinstance(c, Clock) and (c.clock.sec, c.clock.nanosec) == (12, 345)
    assert ma.clock_to_ns(Clock(clock=Time(sec=2, nanosec=5))) == 2_000_000_005
    neg = ma.ns_to_stamp(-1)
    assert (neg.sec, neg.nanosec) == (-1, 999_999_999)
    assert ma.stamp_to_ns(neg) == -1
    assert ma.stamp_to_ns(ma.ns_to_stamp(np.int64(42))) == 42


def test_stamp_rejections():
    for bad_ns in (1.5, 1.0, math.nan, '3', True):
        with pytest.raises(ma.AdapterError):
            ma.ns_to_stamp(bad_ns)
    with pytest.raises(ma.AdapterError, match='int32'):
        ma.ns_to_stamp(2 ** 31 * 10 ** 9)
    with pytest.raises(ma.AdapterError, match='nanosec'):
        ma.stamp_to_ns(Time(sec=0, nanosec=1_000_000_000))


# ---------------------------------------------------------------- round trips

@settings(max_examples=300, deadline=None)
@given(tangent)
def test_pose_roundtrip_matches_core_wire_roundtrip_bitwise(x):
    g = SE3.exp(x)
    got = ma.pose_to_matrix(ma.matrix_to_pose(g))
    np.testing.assert_array_equal(got, wire_roundtrip_pose(g))
    got_stamped = ma.pose_to_matrix(ma.matrix_to_pose_stamped(g, 0))
    np.testing.assert_array_equal(got_stamped, got)
    np.testing.assert_allclose(got, g, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(tangent)
def test_pose_message_roundtrip(x):
    """message -> matrix -> message reproduces the quaternion up to sign and renormalization."""
    msg = ma.matrix_to_pose(SE3.exp(x))
    back = ma.matrix_to_pose(ma.pose_to_matrix(msg))
    q0 = np.array([msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w])
    q1 = np.array([back.orientation.x, back.orientation.y, back.orientation.z, back.orientation.w])
    assert min(np.abs(q0 - q1).max(), np.abs(q0 + q1).max()) < 1e-12
    assert back.position == msg.position


@settings(max_examples=200, deadline=None)
@given(vec6, stamps)
def test_six_vector_roundtrips_exact(x, ns):
    np.testing.assert_array_equal(ma.twist_to_xi(ma.xi_to_twist(x)), x)
    np.testing.assert_array_equal(ma.twist_to_xi(ma.xi_to_twist_stamped(x, ns)), x)
    np.testing.assert_array_equal(ma.wrench_to_u(ma.u_to_wrench(x)), x)
    np.testing.assert_array_equal(ma.wrench_to_u(ma.u_to_wrench_stamped(x, ns)), x)
    np.testing.assert_array_equal(ma.accel_to_dxi(ma.dxi_to_accel(x)), x)
    assert ma.header_ns(ma.dxi_to_accel_stamped(x, ns)) == ns


@given(stamps)
def test_stamp_roundtrip(ns):
    t = ma.ns_to_stamp(ns)
    assert 0 <= t.nanosec < 10 ** 9
    assert ma.stamp_to_ns(t) == ns
    assert ma.clock_to_ns(ma.ns_to_clock(ns)) == ns


# ---------------------------------------------------------------- rejection

@given(st.integers(0, 2), bad)
def test_pose_rejects_nonfinite_position(i, value):
    msg = Pose()
    setattr(msg.position, 'xyz'[i], value)
    with pytest.raises(ma.AdapterError, match=f'Pose.position.{"xyz"[i]}'):
        ma.pose_to_matrix(msg)
    stamped = PoseStamped(pose=msg)
    with pytest.raises(ma.AdapterError, match=f'PoseStamped.pose.position.{"xyz"[i]}'):
        ma.pose_to_matrix(stamped)


@given(st.integers(0, 3), bad)
def test_pose_rejects_nonfinite_quaternion(i, value):
    msg = PoseStamped()
    setattr(msg.pose.orientation, 'xyzw'[i], value)
    with pytest.raises(ma.AdapterError, match='orientation') as info:
        ma.pose_to_matrix(msg)
    assert isinstance(info.value, QuaternionError)


@pytest.mark.parametrize('q', [(0, 0, 0, 0), (0, 0, 0, 1.01), (0, 0, 0, 0.99), (1, 1, 1, 1), (0, 0.5, 0, 0.5)])
def test_pose_rejects_far_from_unit_quaternion(q):
    msg = Pose(orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
    with pytest.raises(QuaternionError):
        ma.pose_to_matrix(msg)
    with pytest.raises(ma.AdapterError, match='Pose.orientation'):
        ma.pose_to_matrix(msg)


@settings(max_examples=200, deadline=None)
@given(tangent, st.floats(-9e-4, 9e-4))
def test_pose_renormalizes_near_unit_quaternion(x, eps):
    g = SE3.exp(x)
    msg = ma.matrix_to_pose(g)
    o = msg.orientation
    o.x, o.y, o.z, o.w = (o.x * (1 + eps), o.y * (1 + eps), o.z * (1 + eps), o.w * (1 + eps))
    got = ma.pose_to_matrix(msg)
    R = got[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1) < 1e-12
    np.testing.assert_allclose(got, g, atol=1e-11)


@given(st.integers(0, 5), bad)
def test_incoming_six_vectors_reject_nonfinite(i, value):
    fields = [('angular', 'x'), ('angular', 'y'), ('angular', 'z'),
              ('linear', 'x'), ('linear', 'y'), ('linear', 'z')]
    part, comp = fields[i]
    t = TwistStamped()
    setattr(getattr(t.twist, part), comp, value)
    with pytest.raises(ma.AdapterError, match=f'TwistStamped.twist.{part}.{comp}'):
        ma.twist_to_xi(t)
    wfields = [('torque', 'x'), ('torque', 'y'), ('torque', 'z'), ('force', 'x'), ('force', 'y'),
               ('force', 'z')]
    part, comp = wfields[i]
    w = Wrench()
    setattr(getattr(w, part), comp, value)
    with pytest.raises(ma.AdapterError, match=f'Wrench.{part}.{comp}'):
        ma.wrench_to_u(w)
    a = AccelStamped()
    setattr(getattr(a.accel, fields[i][0]), fields[i][1], value)
    with pytest.raises(ma.AdapterError, match='AccelStamped.accel'):
        ma.accel_to_dxi(a)


@given(vec6, st.integers(0, 5), bad)
def test_outgoing_refuses_nonfinite(x, i, value):
    x = x.copy()
    x[i] = value
    for build in (ma.xi_to_twist, ma.u_to_wrench, ma.dxi_to_accel):
        with pytest.raises(ma.AdapterError, match=f'index \\[{i}\\]'):
            build(x)
    msg = WrenchStamped()
    with pytest.raises(ma.AdapterError):
        ma.u_to_wrench_stamped(x, 0, msg=msg)
    assert msg == WrenchStamped()         # nothing half-written
    g = np.eye(4)
    g.flat[[0, 3, 5, 7, 10, 11][i]] = value
    with pytest.raises(ma.AdapterError, match='non-finite'):
        ma.matrix_to_pose(g)
    with pytest.raises(ma.AdapterError):
        ma.matrix_to_pose_stamped(g, 0)


def test_outgoing_rejects_wrong_shapes_and_types():
    with pytest.raises(ma.AdapterError, match='shape'):
        ma.xi_to_twist(np.zeros(5))
    with pytest.raises(ma.AdapterError, match='shape'):
        ma.matrix_to_pose(np.eye(3))
    with pytest.raises(ma.AdapterError):
        ma.u_to_wrench(['a'] * 6)
    with pytest.raises(ma.AdapterError, match='Twist'):
        ma.twist_to_xi(Wrench())
    with pytest.raises(ma.AdapterError, match='Pose'):
        ma.matrix_to_pose(np.eye(4), Twist())


# ---------------------------------------------------------------- diagnostics

def test_diagnostic_status_and_array():
    s = ma.monitor_to_diagnostic_status('agent_0/lyapunov', 'agent_0', 1, 'V rising',
                                        {'V': 0.125, 'dV': np.float64(-1e-3), 'n': 3})
    assert isinstance(s, DiagnosticStatus)
    assert s.level == DiagnosticStatus.WARN
    assert (s.name, s.hardware_id, s.message) == ('agent_0/lyapunov', 'agent_0', 'V rising')
    assert [(kv.key, float(kv.value)) for kv in s.values] == [('V', 0.125), ('dV', -1e-3), ('n', 3.0)]
    assert ma.monitor_to_diagnostic_status('a', 'b', 'error', '', {}).level == DiagnosticStatus.ERROR
    assert ma.monitor_to_diagnostic_status('a', 'b', DiagnosticStatus.STALE, '', {}).level == \
        DiagnosticStatus.STALE
    arr = ma.diagnostic_array([s], 5_000_000_000)
    assert arr.status == [s] and ma.header_ns(arr) == 5_000_000_000


@given(st.floats(allow_nan=False, allow_infinity=False))
def test_diagnostic_values_roundtrip_exact(v):
    s = ma.monitor_to_diagnostic_status('n', 'h', 0, '', {'v': v})
    assert float(s.values[0].value) == v


def test_diagnostic_rejections():
    with pytest.raises(ma.AdapterError, match="'V'"):
        ma.monitor_to_diagnostic_status('n', 'h', 0, '', {'V': math.nan})
    with pytest.raises(ma.AdapterError, match='level'):
        ma.monitor_to_diagnostic_status('n', 'h', 4, '', {})
    with pytest.raises(ma.AdapterError, match='not a number'):
        ma.monitor_to_diagnostic_status('n', 'h', 0, '', {'x': 'abc'})


def test_counts_round_trip_through_a_diagnostic_array():
    counts = {'/agent_1/pose': 1, '/clock': 2, '/leader/accel': 0}
    msg = ma.counts_to_diagnostic_array('geonn_ros/recorder/matched_publishers', 'recorder', 'matched', counts, 5)
    assert ma.diagnostic_array_to_counts(msg, 'geonn_ros/recorder/matched_publishers') == counts
    with pytest.raises(ma.AdapterError, match='no diagnostic status'):
        ma.diagnostic_array_to_counts(msg, 'other')
    msg.status[0].values[0].value = 'x'
    with pytest.raises(ma.AdapterError, match='not an integer'):
        ma.diagnostic_array_to_counts(msg, 'geonn_ros/recorder/matched_publishers')
