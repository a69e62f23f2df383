"""The message figures of the real-time budget (:mod:`geonn_ros.budget`), measured with rclpy in this
process: one delivery, one timer callback, one viz frame, on the executor the nodes spin.

One node in a context of its own, in a ROS domain leased for the measurement alone (DDS on this
host), never the run's: nothing of it is ever seen by the run's graph checks. On its 1 ms steady
timer (as the plant's) it publishes a PoseStamped serialized raw with :mod:`msg_adapters.cdr` to a
raw subscription of its own that decodes it, as the agents take their states. CPU is the process's
(``time.process_time``: every thread, the DDS ones too):

- ``timer_ms``: CPU per tick of the timer alone;
- ``publish_ms``: encode + publish on the timer's thread (``time.thread_time``);
- ``take_ms``: CPU per tick with the publish and the take, minus a timer tick, minus the publish;
- ``viz_frame_ms``: one frame of the viz node's markers (:func:`msg_adapters.viz.frame_to_marker_array`)
  built and published to a raw reader.

A delivery between two processes also wakes the reader's DDS thread; in one process Fast DDS hands
the sample over on the writer's thread. docs/REALTIME.md compares the prediction with a measured run.
"""
from __future__ import annotations

import time

import numpy as np

#: [s] wall time of each phase
TIMER_PHASE_S = 0.15
DELIVERY_PHASE_S = 0.25
VIZ_FRAMES = 10


def measure(n_bodies: int = 3, viz: bool = True) -> dict:
    """{'publish_ms', 'take_ms', 'timer_ms', 'viz_frame_ms'} on this machine, now (~0.6 s)."""
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.clock import Clock, ClockType
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions
    from rclpy.task import Future
    from visualization_msgs.msg import MarkerArray

    from msg_adapters import cdr

    from ..nodes.common import LOCKSTEP_PUB_QOS, LOCKSTEP_QOS
    from .launcher import DomainLease

    cdr.pose_stamped_cdr(cdr.pose_stamped_to_cdr(np.eye(4), 0))      # warm: the first calls load kernels
    lease = DomainLease()                                            # a domain of its own, on this host
    context = node = executor = None
    try:
        context = Context()
        rclpy.init(context=context, domain_id=lease.domain_id, signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node('_geonn_budget', context=context, enable_rosout=False,
                                 start_parameter_services=False)
        executor = node_executor(context)
        executor.add_node(node)
        pub = node.create_publisher(PoseStamped, '/_geonn_budget/pose', LOCKSTEP_PUB_QOS)
        got = [0]
        g = np.eye(4)

        def take(data):
            cdr.pose_stamped_cdr(data)
            got[0] += 1
        node.create_subscription(PoseStamped, '/_geonn_budget/pose', take, LOCKSTEP_QOS, raw=True)
        never = Future()

        def spin_for(seconds):
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                executor.spin_until_future_complete(never, timeout_sec=min(0.05, end - time.monotonic()))
        deadline = time.monotonic() + 2.0
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            spin_for(0.005)
        steady = Clock(clock_type=ClockType.STEADY_TIME)

        # the timer alone
        ticks = [0]

        def idle_tick():
            ticks[0] += 1
        timer = node.create_timer(0.001, idle_tick, clock=steady)
        spin_for(0.02)                                               # first callbacks: not counted
        ticks[0] = 0
        c0 = time.process_time()
        spin_for(TIMER_PHASE_S)
        timer_ms = (time.process_time() - c0) * 1e3 / max(ticks[0], 1)
        node.destroy_timer(timer)

        # the timer publishing, the subscription taking
        sent = [0, 0.0]

        def publish_tick():
            t0 = time.thread_time()
            pub.publish(cdr.pose_stamped_to_cdr(g, time.time_ns()))
            sent[1] += time.thread_time() - t0
            sent[0] += 1
        timer = node.create_timer(0.001, publish_tick, clock=steady)
        spin_for(0.02)
        sent[:] = [0, 0.0]
        got[0] = 0
        c0 = time.process_time()
        spin_for(DELIVERY_PHASE_S)
        spin_for(0.01)                                               # the last takes
        cpu_ms = (time.process_time() - c0) * 1e3
        node.destroy_timer(timer)
        n = max(sent[0], 1)
        publish_ms = sent[1] * 1e3 / n
        take_ms = max(cpu_ms / n - timer_ms - publish_ms, 0.0) * n / max(got[0], 1)

        viz_ms = 0.0
        if viz:
            viz_ms = _viz_frame_ms(node, spin_for, n_bodies, MarkerArray)
        return {'publish_ms': publish_ms, 'take_ms': take_ms, 'timer_ms': timer_ms, 'viz_frame_ms': viz_ms}
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=0.5)
        if node is not None:
            node.destroy_node()
        if context is not None:
            rclpy.try_shutdown(context=context)
        lease.release()


def node_executor(context):
    """The executor the nodes spin (:func:`geonn_ros.nodes.common.make_executor`), in ``context``."""
    import os
    if os.environ.get('GEONN_ROS_EXECUTOR', 'events') == 'single':
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)
    from rclpy.experimental import EventsExecutor
    return EventsExecutor(context=context)


def _viz_frame_ms(node, spin_for, n_bodies: int, MarkerArray) -> float:
    """CPU [ms] of one viz frame: FrameBuilder's frame, its markers, published to a raw reader."""
    from msg_adapters.viz import frame_to_marker_array

    from ..nodes.common import LOCKSTEP_PUB_QOS, LOCKSTEP_QOS
    from ..viz import FrameBuilder
    ids = list(range(1, n_bodies + 1))
    offsets = [np.eye(4) for _ in ids]
    builder = FrameBuilder(ids, offsets, exact=False)
    pub = node.create_publisher(MarkerArray, '/_geonn_budget/markers', LOCKSTEP_PUB_QOS)
    node.create_subscription(MarkerArray, '/_geonn_budget/markers', lambda data: None, LOCKSTEP_QOS, raw=True)
    deadline = time.monotonic() + 1.0
    while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
        spin_for(0.005)
    g = np.eye(4)
    e = np.ones(6)
    period = 40_000_000
    frames = []
    k = 0
    while len(frames) < VIZ_FRAMES + 1 and k < 10 * VIZ_FRAMES:
        stamp = k * period
        builder.leader(stamp, g)
        for i in ids:
            builder.wrench(i, stamp, np.ones(6))
        for i in ids:
            frames += builder.truth(i, stamp, g, e)
        k += 1
    frames += builder.flush()
    pub.publish(frame_to_marker_array(frames[0]))                  # first call: not counted
    spin_for(0.01)
    c0 = time.process_time()
    for frame in frames[1:]:
        pub.publish(frame_to_marker_array(frame))
    spin_for(0.02)
    return (time.process_time() - c0) * 1e3 / max(len(frames) - 1, 1)
