"""The graph's topic names and the layouts of its Float64MultiArray rows (one place for them).

Agent ``i`` (>= 1) is the node ``agent_<i>``; every name is absolute, so a node's namespace or
name remap does not move the topics the other nodes expect.
"""
from __future__ import annotations

#: the levels of a diagnostic_msgs/DiagnosticStatus, as the nodes' decisions report them
OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = {'OK': OK, 'WARN': WARN, 'ERROR': ERROR, 'STALE': STALE}

CLOCK = '/clock'                     # rosgraph_msgs/Clock, published by the plant (lockstep)
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
DIAGNOSTICS = '/diagnostics'         # diagnostic_msgs/DiagnosticArray, every agent
LEADER_POSE = '/leader/pose'         # geometry_msgs/PoseStamped
LEADER_TWIST = '/leader/twist'       # geometry_msgs/TwistStamped
LEADER_ACCEL = '/leader/accel'       # geometry_msgs/AccelStamped (body acceleration dxi0)
LEADER_TOPICS = (LEADER_POSE, LEADER_TWIST, LEADER_ACCEL)
#: diagnostic_msgs/DiagnosticArray, transient local, depth 1: the recorder's matched publishers per
#: topic (one key per topic), republished when a count changes; what an orchestrator waits on
RECORDER_STATUS = '/recorder/status'
RECORDER_STATUS_NAME = 'geonn_ros/recorder/matched_publishers'   # the DiagnosticStatus name in it
#: rosgraph_msgs/Clock, transient local, depth 1: real time only, the scenario's t = 0 [system
#: clock], published once by the plant when the run starts; leader and agents follow it
PLANT_EPOCH = '/plant/epoch'
#: std_msgs/String, reliable, transient local: one JSON object per fault event as it takes effect at a
#: step boundary (geonn_ros/faults.py: the event's fields, its ``source`` and the ``step``/``applied_t``)
PLANT_EVENTS = '/plant/events'
PLANT_EVENTS_TYPE = 'std_msgs/msg/String'
#: the plant's writable parameters (rcl_interfaces SetParameters, ``ros2 param set /plant fault ...``):
#: an actuator fault, a disturbance change (geonn_ros/faults.py)
PLANT_FAULT_PARAM = 'fault'
PLANT_DISTURBANCE_PARAM = 'disturbance'
#: an agent's writable parameter: a change of its controller's gains (``ros2 param set /agent_2 gains ...``)
AGENT_GAINS_PARAM = 'gains'
#: lifecycle_msgs/TransitionEvent: every managed node publishes ``/<node>/transition_event``
TRANSITION_EVENT_SUFFIX = '/transition_event'


def change_state_service(node: str) -> str:
    """lifecycle_msgs/srv/ChangeState of a managed node (``/<node>/change_state``)."""
    return f'/{node.lstrip("/")}/change_state'


def get_state_service(node: str) -> str:
    """lifecycle_msgs/srv/GetState of a managed node (``/<node>/get_state``)."""
    return f'/{node.lstrip("/")}/get_state'

#: the fields of an agent's own topics, as `agent(i, kind)` names them
AGENT_KINDS = ('pose', 'twist', 'wrench', 'monitor', 'events')


#: the virtual leader's node name; the plant's step-0 gate looks for its /clock reader by it
LEADER_NODE = 'leader'


def agent_node(i: int) -> str:
    """The node name of agent ``i``: ``agent_<i>`` (its topics are ``/agent_<i>/...``)."""
    return f'agent_{int(i)}'


def agent(i: int, kind: str) -> str:
    """``/agent_<i>/<kind>`` for kind in :data:`AGENT_KINDS`."""
    if kind not in AGENT_KINDS:
        raise ValueError(f'unknown agent topic kind {kind!r} (one of {", ".join(AGENT_KINDS)})')
    return f'/agent_{int(i)}/{kind}'


def agent_pose(i: int) -> str:
    """geometry_msgs/PoseStamped: the agent's measured pose (published by the plant)."""
    return agent(i, 'pose')


def agent_twist(i: int) -> str:
    """geometry_msgs/TwistStamped: the agent's measured body twist (published by the plant)."""
    return agent(i, 'twist')


def agent_wrench(i: int) -> str:
    """geometry_msgs/WrenchStamped: the agent's control u (published by the agent)."""
    return agent(i, 'wrench')


def agent_monitor(i: int) -> str:
    """std_msgs/Float64MultiArray in :data:`MONITOR_LAYOUT` (published by the agent)."""
    return agent(i, 'monitor')


def agent_events(i: int) -> str:
    """std_msgs/String, reliable, transient local (as /plant/events): one JSON object per gains event of
    agent ``i`` as it takes effect at a control step (published by the agent)."""
    return agent(i, 'events')


def plant_truth(i: int) -> str:
    """std_msgs/Float64MultiArray in :data:`TRUTH_LAYOUT` (ground truth, published by the plant)."""
    return f'/plant/agent_{int(i)}/truth'


def agent_topics(i: int) -> tuple:
    """Every topic of agent ``i``: pose, twist, wrench, monitor, events, truth."""
    return agent_pose(i), agent_twist(i), agent_wrench(i), agent_monitor(i), agent_events(i), plant_truth(i)


# --- Float64MultiArray rows: field names in order, ``name[n]`` for an n-vector --------------------
MONITOR_LAYOUT = ('t', 'xi_tilde[6]', 'xi_star[6]', 'W_norm', 'V_norm', 'psi', 'xi_dev_norm', 'r1')
#: the plant's ground truth: its true pose (position [m], quaternion x y z w) and body twist follow
#: the model's time-varying terms (with plant realism /agent_<id>/pose|twist are measured states)
TRUTH_LAYOUT = ('t', 'disturbance[6]', 'efficiency[6]', 'inertia[6]', 'position[3]', 'quaternion[4]', 'twist[6]')


def layout_slices(layout) -> dict:
    """``{'t': slice(0, 1), 'disturbance': slice(1, 7), ...}``: where each field of a row is."""
    out, k = {}, 0
    for field in layout:
        name, _, n = field.partition('[')
        width = int(n.rstrip(']')) if n else 1
        out[name] = slice(k, k + width)
        k += width
    return out


def layout_width(layout) -> int:
    """Number of values in one row of ``layout``."""
    return max(s.stop for s in layout_slices(layout).values())


MONITOR = layout_slices(MONITOR_LAYOUT)   # e.g. row[MONITOR['xi_star']]
TRUTH = layout_slices(TRUTH_LAYOUT)       # e.g. row[TRUTH['disturbance']]


# --- visualization (docs/DESIGN.md section 7.11) ---------------------------------------------------
#: visualization_msgs/MarkerArray, published by the `viz` node at a decimated rate of sim time: every
#: body, its slot, the leader, trails, the wrench as arrows, labels (all in the `world` frame)
VIZ_MARKERS = '/viz/markers'
#: tf2_msgs/TFMessage: written into the recording by the recorder itself, derived from the recorded
#: poses (no tf2_msgs wheel on PyPI, so nothing publishes it on DDS)
TF = '/tf'
TF_TYPE = 'tf2_msgs/msg/TFMessage'
MARKER_ARRAY_TYPE = 'visualization_msgs/msg/MarkerArray'
#: the fixed frame (REP-103: x forward, y left, z up; the scenario's gravity points along -z)
WORLD_FRAME = 'world'
LEADER_FRAME = 'leader/base_link'


def agent_frame(i: int) -> str:
    """The body frame of agent ``i`` (its pose on /agent_<i>/pose, its twist and wrench)."""
    return f'agent_{int(i)}/base_link'


def slot_frame(i: int) -> str:
    """Agent ``i``'s desired pose in the formation, a child of :data:`LEADER_FRAME` (the offset)."""
    return f'agent_{int(i)}/slot'


def viz_errors(i: int) -> str:
    """std_msgs/Float64MultiArray in :data:`VIZ_ERRORS_LAYOUT` (published by the `viz` node)."""
    return f'/viz/agent_{int(i)}/errors'


#: the viz node's per-agent row, on the true state (the plant's truth) at the viz rate:
#: |p~| [m], rotation angle of R~ [rad], |u|, |force| [N], |torque| [N m], the smallest actuator
#: efficiency (1: no fault), and 1.0 while a fault is active (an efficiency below 1)
VIZ_ERRORS_LAYOUT = ('t', 'pos_err', 'rot_err', 'u_norm', 'force_norm', 'torque_norm', 'efficiency_min', 'fault')
VIZ_ERRORS = layout_slices(VIZ_ERRORS_LAYOUT)
