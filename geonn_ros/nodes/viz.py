"""Visualization node: the formation as markers a viewer draws without setup (Foxglove, RViz, Lichtblick).

Subscribes to ``/plant/agent_<i>/truth`` (the true pose and actuator efficiency), ``/leader/pose``
and ``/agent_<i>/wrench``, and publishes at ``rate`` Hz of sim time (default 25: every 40th step
of a 1 ms loop, whatever the speed of the run):

- ``/viz/markers`` (visualization_msgs/MarkerArray, ``world`` frame): each body, its slot
  (translucent), the leader, trails, the line from a body to its slot, force and torque arrows, a
  label; a body under an actuator fault turns red (:mod:`msg_adapters.viz`);
- ``/viz/agent_<i>/errors`` (Float64MultiArray, :data:`geonn_ros.topics.VIZ_ERRORS_LAYOUT`): |p~|,
  rotation error, |u|, |force|, |torque|, the smallest efficiency and a fault flag, on the true state.

Read-only for the run: nothing subscribes to what it publishes but the recorder and viewers; its
publishers are reliable, volatile, KEEP_LAST (a slow reader never blocks it), and the plant does not
wait for it (no barrier). Its subscriptions are raw: it reads a stamp and decodes a message only when
its stamp is due (:class:`geonn_ros.viz.FrameBuilder`). ``geonn-ros run`` starts it unless
``--no-viz``; it is a managed node like the others (docs/DESIGN.md section 7.11).
"""
from __future__ import annotations

import math

import numpy as np
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray

import msg_adapters as ma
from msg_adapters import cdr
from msg_adapters.viz import frame_to_marker_array

from .. import topics
from ..bag import cdr_leading_stamp_ns
from ..exiting import exit_now
from ..units import NS_PER_S_FLOAT
from ..viz import TRAIL_LENGTH_S, TRAIL_PERIOD_S, VIZ_RATE_HZ, FrameBuilder, truth_pose, truth_stamp_ns
from .common import (
    LOCKSTEP_QOS,
    ManagedNode,
    PlantEpoch,
    Throttle,
    declare,
    declare_scenario,
    default_config_path,
    run_node,
)

#: what the viz node publishes: reliable (the recorder keeps every frame), volatile, a short queue
VIZ_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)


class VizNode(ManagedNode):
    def __init__(self):
        super().__init__('viz')
        config = declare(self, 'config', default_config_path(), 'scenario YAML (ROS params format)', read_only=True)
        self.realtime = declare(self, 'realtime', False, 'the run steps on wall time (truth stamps are epoch + t)',
                                read_only=True)
        self.rate = declare(self, 'rate', VIZ_RATE_HZ, 'markers and error rows per second of sim time [Hz]',
                            0.1, 1000.0, read_only=True)
        trail_period = declare(self, 'trail_period', TRAIL_PERIOD_S, 'a trail point every this long [s]', 0.001,
                               60.0, read_only=True)
        trail_length = declare(self, 'trail_length', TRAIL_LENGTH_S, 'trails this long [s]', 0.0, 3600.0,
                               read_only=True)
        self.force_scale = declare(self, 'force_scale', 0.05, 'force arrow length per newton [m/N]', 0.0, 100.0)
        self.torque_scale = declare(self, 'torque_scale', 0.2, 'torque arrow length per newton metre [m/(N m)]',
                                    0.0, 100.0)
        self.plant_epoch = PlantEpoch(self, self.realtime, 'truth rows are dropped until it comes')
        sc = declare_scenario(self, config)
        self.ids = list(sc.agent_ids)
        self.builder = FrameBuilder(self.ids, [sc.agent(i).offset for i in self.ids], self.rate, trail_period,
                                    max(trail_length, trail_period), exact=not self.realtime)
        self._throttle = Throttle(5.0)
        self.published = 0
        self.dropped = 0
        self.starting('loading kernels')
        self._warm_up(sc)

    def _warm_up(self, sc) -> None:
        """First calls of the compiled kernels load them (~0.1 s each): take one frame through every
        step the callbacks take (decode, build, markers, error rows) now, on a throwaway builder."""
        builder = FrameBuilder(self.ids, [sc.agent(i).offset for i in self.ids], self.rate, exact=False)
        _, g0 = cdr.pose_stamped_cdr(cdr.pose_stamped_to_cdr(np.eye(4), 0))
        builder.leader(0, g0)
        row = np.zeros(topics.layout_width(topics.TRUTH_LAYOUT))
        row[topics.TRUTH['efficiency']] = 1.0
        row[topics.TRUTH['quaternion']] = (0.0, 0.0, 0.0, 1.0)
        frames = []
        for i in self.ids:
            builder.wrench(i, 0, cdr.wrench_stamped_cdr(cdr.wrench_stamped_to_cdr(np.zeros(6), 0))[1])
            g, e = truth_pose(cdr.float64_multiarray_cdr(serialize_message(Float64MultiArray(data=row.tolist()))))
            frames += builder.truth(i, 0, g, e)
        for frame in frames + builder.flush():
            frame_to_marker_array(frame, self.force_scale, self.torque_scale)
            for i in frame.bodies:
                frame.row(i)

    def configure(self):
        self.pub_markers = self.create_publisher(MarkerArray, topics.VIZ_MARKERS, VIZ_QOS)
        self.pub_errors = {i: self.create_publisher(Float64MultiArray, topics.viz_errors(i), VIZ_QOS) for i in self.ids}
        self.create_subscription(PoseStamped, topics.LEADER_POSE, self._on_leader, LOCKSTEP_QOS, raw=True)
        for i in self.ids:
            self.create_subscription(Float64MultiArray, topics.plant_truth(i), self._truth_cb(i), LOCKSTEP_QOS,
                                     raw=True)
            self.create_subscription(WrenchStamped, topics.agent_wrench(i), self._wrench_cb(i), LOCKSTEP_QOS,
                                     raw=True)
        self.plant_epoch.subscribe()

    # --- inputs: a stamp first, the message only when it is due --------------------------------
    def _bad(self, what: str, exc: Exception) -> None:
        self.dropped += 1
        if self._throttle.due(what):
            self.get_logger().warning(f'dropped {what}: {exc}')

    def _on_leader(self, data) -> None:
        if not self.active:
            return
        stamp = cdr_leading_stamp_ns(data)
        if stamp is None or not self.builder.wants_leader(stamp):
            return
        try:
            _, g0 = cdr.pose_stamped_cdr(data)
        except (ma.AdapterError, ValueError) as exc:
            return self._bad(topics.LEADER_POSE, exc)
        self._publish(self.builder.leader(stamp, g0))

    def _wrench_cb(self, i: int):
        topic = topics.agent_wrench(i)

        def cb(data):
            if not self.active:
                return
            stamp = cdr_leading_stamp_ns(data)
            if stamp is None or not self.builder.wants_wrench(stamp):
                return
            try:
                _, u = cdr.wrench_stamped_cdr(data)
            except (ma.AdapterError, ValueError) as exc:
                return self._bad(topic, exc)
            self._publish(self.builder.wrench(i, stamp, u))
        return cb

    def _truth_cb(self, i: int):
        topic = topics.plant_truth(i)

        def cb(data):
            if not self.active:
                return
            epoch = 0
            if self.realtime:
                epoch = self.plant_epoch.ns
                if epoch is None:
                    return
            try:
                row = cdr.float64_multiarray_cdr(data)
                if row.size == 0:
                    raise ValueError('empty row')
                stamp = truth_stamp_ns(row[0], epoch)
                if not self.builder.wants_truth(stamp):
                    return
                g, e = truth_pose(row)
            except (ma.AdapterError, ValueError, OverflowError) as exc:
                return self._bad(topic, exc)
            self._publish(self.builder.truth(i, stamp, g, e))
        return cb

    # --- output ----------------------------------------------------------------------------
    def _publish(self, frames) -> None:
        for frame in frames:
            try:
                markers = frame_to_marker_array(frame, self.force_scale, self.torque_scale)
                rows = {i: frame.row(i) for i in frame.bodies}
                if not all(math.isfinite(v) for row in rows.values() for v in row):
                    raise ValueError('an error row is not finite')
            except (ma.AdapterError, ValueError) as exc:      # a non-finite value: nothing goes out
                self._bad(f'the frame at t={frame.stamp_ns / NS_PER_S_FLOAT:.3f} s', exc)
                continue
            self.pub_markers.publish(markers)
            for i, row in rows.items():
                self.pub_errors[i].publish(Float64MultiArray(data=row))
            self.published += 1

    def drain_inputs(self) -> int:
        """At exit (before the publishers are flushed): take what is still queued and answer it, then
        hand out the frame still pending, so a recording holds the run's last frames."""
        n = 0
        for sub in list(self.subscriptions):
            try:
                with sub.handle:
                    while n < 100_000:
                        taken = sub.handle.take_message(sub.msg_type, sub.raw)
                        if taken is None:
                            break
                        sub.callback(taken[0])
                        n += 1
            except Exception as exc:                      # noqa: BLE001 - exiting anyway: say so, go on
                self.get_logger().warning(f'could not drain {sub.topic_name}: {exc}')
        self._publish(self.builder.flush())
        return n

    def finish(self):
        self.get_logger().info(f'published {self.published} frames ({self.dropped} inputs dropped)')


def main(args=None):
    return run_node(lambda executor: VizNode(), args, prog='viz')


if __name__ == '__main__':
    exit_now(main())                  # the teardown skipped once run_nodes deleted the participant
