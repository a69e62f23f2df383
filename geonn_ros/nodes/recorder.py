"""Recorder node: every topic of the graph, as serialized CDR, into one rosbag2-compatible MCAP file.

``python -m geonn_ros.nodes.recorder --ros-args -p output:=run.mcap -p config:=config/paper.yaml``

- Topics: subscribes up front to the topics the config implies (``/clock``, ``/leader/*``,
  ``/agent_<id>/pose|twist|wrench|monitor``, ``/plant/agent_<id>/truth``, ``/diagnostics``) and
  polls the graph every ``discovery_period`` [s] for anything else. Raw (``raw=True``): the bytes
  go to the file unchanged. Reliable, volatile, KEEP_LAST ``qos_depth`` (>= 100), so a recorder
  that falls behind for a while loses nothing in lockstep.
- Time: ``log_time`` comes from the recorder's own clock, never from a message: in lockstep the
  latest ``/clock`` value received (sim time, what rosbag2 records with ``--use-sim-time``; 0
  before the first ``/clock``), with ``realtime:=true`` the wall-clock receive time [ns since the
  epoch]. A header stamp is data: one message stamped far in the future (or in the past, or
  invalid) is recorded as it came and does not move the file's timeline. A ``/clock`` value moves
  the log time only forward and by at most :data:`CLOCK_MAX_JUMP_NS` (the first one is taken as
  it comes): a rogue ``/clock`` publisher at +1e6 s (or back at 0) is recorded as data, counted
  (``clock_rejected`` in the closing metadata) and warned about, and the timeline stays the run's.
  ``publish_time`` is the wall-clock receive time [ns since the epoch].
- Metadata (``geonn_ros`` record, written when the file opens): the config YAML text, the
  effective scenario parameters (JSON, after ``-p`` overrides), the recorder's parameters,
  ``controller``, ``realtime`` and ``run_info`` (JSON from the orchestrator). A second record at
  close adds the wall time and message counts.
- Managed node (:class:`geonn_ros.nodes.common.ManagedNode`): *configure* subscribes; *active*
  writes (what arrives while inactive is counted in ``dropped_inactive``, not written; an
  orchestrator activates the recorder before anything publishes). It publishes the number of
  publishers matched per topic on ``/recorder/status`` (DiagnosticArray, transient local),
  republished when a count changes, so that an orchestrator (``geonn-ros run``) can hold back
  the plant's first step until the recorder has matched every publisher: DDS discovery between
  two processes can lag behind the plant's own graph check, and a volatile subscription misses
  whatever is published before it is matched. Lifecycle transition events and its own status
  are not recorded (bring-up chatter, not the run).
- Shutdown (SIGINT/SIGTERM): whatever already sits in the subscriptions' queues is taken and
  written, then the file is finalized (summary, statistics, rosbag2 metadata). After SIGKILL the
  file is readable up to its last flushed chunk (``flush_period`` [s]).
"""
from __future__ import annotations

import json
import signal
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

import msg_adapters as ma
from msg_adapters.viz import TfStream

from .. import topics as topic_names
from ..bag import BagError, BagWriter, Qos, cdr_leading_stamp_ns, message_class, normalize_type_name
from ..errors import EXIT_FAILURE, EXIT_OK
from ..exiting import exit_now
from ..scenario import read_params_file
from ..units import NS_PER_S
from ..viz import VIZ_RATE_HZ
from .common import (
    STATUS_QOS,
    ManagedNode,
    NodeConfigError,
    declare,
    declare_scenario,
    declare_sched_priority,
    default_config_path,
    run_node,
)

CLOCK_TYPE = topic_names.CLOCK_TYPE


def known_topics(agent_ids, viz: bool = True) -> dict[str, str]:
    """The graph's topics (docs/DESIGN.md section 7.1) for these agents: ``{topic: pkg/msg/Type}``;
    with ``viz`` the viz node's too (section 7.11)."""
    topics = {topic_names.CLOCK: CLOCK_TYPE, topic_names.LEADER_POSE: 'geometry_msgs/msg/PoseStamped',
              topic_names.LEADER_TWIST: 'geometry_msgs/msg/TwistStamped',
              topic_names.LEADER_ACCEL: 'geometry_msgs/msg/AccelStamped',
              topic_names.DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
              topic_names.PLANT_EVENTS: topic_names.PLANT_EVENTS_TYPE}      # fault events (section 5.9)
    for i in agent_ids:
        topics.update({topic_names.agent_pose(i): 'geometry_msgs/msg/PoseStamped',
                       topic_names.agent_twist(i): 'geometry_msgs/msg/TwistStamped',
                       topic_names.agent_wrench(i): 'geometry_msgs/msg/WrenchStamped',
                       topic_names.agent_monitor(i): 'std_msgs/msg/Float64MultiArray',
                       topic_names.agent_events(i): topic_names.PLANT_EVENTS_TYPE,     # gains events (5.9)
                       topic_names.plant_truth(i): 'std_msgs/msg/Float64MultiArray'})
        if viz:
            topics[topic_names.viz_errors(i)] = 'std_msgs/msg/Float64MultiArray'
    if viz:
        topics[topic_names.VIZ_MARKERS] = topic_names.MARKER_ARRAY_TYPE
    return topics



#: [ns] the most a /clock value may move the log time forward at once (lockstep steps by dt <= 0.1 s)
CLOCK_MAX_JUMP_NS = NS_PER_S

class _StopRequest:
    """What run_node polls as ``done_future``: set by SIGINT/SIGTERM, never raises in a callback."""

    def __init__(self):
        self.requested = False

    def done(self) -> bool:
        return self.requested


class RecorderNode(ManagedNode):
    def __init__(self):
        super().__init__('recorder')
        self.t_wall0 = time.time()
        # A KeyboardInterrupt raised inside a write could leave a chunk half built: replace rclpy's
        # SIGINT/SIGTERM handling by a flag that ends the spin loop between callbacks.
        self.done_future = _StopRequest()
        self._replaced_handlers = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        self.output = declare(self, 'output', '', 'MCAP file to write (created; parents too)', read_only=True)
        config = declare(self, 'config', default_config_path(), 'scenario YAML (ROS params format)', read_only=True)
        self.controller = declare(self, 'controller', '', 'controller the agents run (nn | pd), for the metadata',
                                  read_only=True)
        self.realtime = realtime = declare(self, 'realtime', False,
                                           'the run steps on wall time: log times are receive times', read_only=True)
        # real time: under --rt-priority the recorder runs under SCHED_FIFO too, or the graph's own
        # real-time nodes starve it: it falls more than a queue behind and loses samples
        declare_sched_priority(self, realtime)
        run_info = declare(self, 'run_info', '{}', 'JSON object from the orchestrator, kept in the metadata',
                           read_only=True)
        self.qos_depth = declare(self, 'qos_depth', 1000, 'KEEP_LAST depth of every subscription', 100, 1000000,
                                 read_only=True)
        self.discovery_period = period = declare(self, 'discovery_period', 0.5,
                                                 'poll the graph for new topics this often [s]', 0.01, 60.0)
        flush_period = declare(self, 'flush_period', 1.0, 'flush the file at least this often [s] (wall)', 0.01, 3600.0)
        compression = declare(self, 'compression', 'none', 'chunk compression: none | lz4 | zstd', read_only=True)
        self.viz_topics = declare(self, 'viz_topics', True, 'subscribe up front to the viz node\'s topics',
                                  read_only=True)
        self.tf_rate = declare(self, 'tf_rate', VIZ_RATE_HZ, 'write /tf (derived from the recorded leader pose '
                               'and truth rows) at this rate of sim time [Hz]; 0: no /tf', 0.0, 1000.0,
                               read_only=True)
        if not self.output:
            raise NodeConfigError('recorder: parameter `output` (the MCAP file to write) is required')
        try:
            info = json.loads(run_info)
            if not isinstance(info, dict):
                raise ValueError('not an object')
        except ValueError as exc:
            raise NodeConfigError(f'recorder: parameter `run_info` must be a JSON object ({exc})') from None
        self.scenario = sc = declare_scenario(self, config)
        flat = {k: self.get_parameter(k).value for k in read_params_file(config)}
        if 'agents' not in flat and self.get_parameter('agents').value:
            flat['agents'] = self.get_parameter('agents').value       # a generated team (`run --agents N`)
        params = {k: (list(v) if isinstance(v, (list, tuple)) or type(v).__name__ == 'array' else v)
                  for k, v in flat.items()}
        try:
            config_text = Path(config).read_text()
        except OSError as exc:
            raise NodeConfigError(f'recorder: cannot read config {config}: {exc.strerror}') from None
        metadata = {
            'config_yaml': config_text, 'config_path': str(Path(config).resolve()),
            'parameters': json.dumps(params), 'controller': self.controller,
            'realtime': 'true' if realtime else 'false', 'run_info': json.dumps(info),
            'agent_ids': json.dumps(list(sc.agent_ids)),
            'time_source': 'receive' if realtime else 'sim',
            'recorder_parameters': json.dumps({'output': self.output, 'qos_depth': self.qos_depth,
                                               'discovery_period': period, 'flush_period': flush_period,
                                               'compression': compression, 'tf_rate': self.tf_rate}),
            'started_utc': datetime.now(timezone.utc).isoformat(timespec='seconds'),
        }
        try:
            self.bag = BagWriter(self.output, metadata, compression=compression, flush_period_s=flush_period)
        except BagError as exc:
            raise NodeConfigError(f'recorder: {exc}') from None
        self.latest_clock = 0
        self.write_error = False
        self.clock_seen = False
        self.clock_rejected = 0
        self.counts: dict[str, int] = {}
        self.subs = {}                                    # topic -> (subscription, type name)
        self.skipped: set[str] = {topic_names.RECORDER_STATUS}
        self.closed = False
        self.dropped_inactive = 0
        self.matched: dict[str, int] = {}
        self.tf = TfStream(sc.agent_ids, [sc.agent(i).offset for i in sc.agent_ids], self.tf_rate, realtime) \
            if self.tf_rate > 0 else None

    def configure(self):
        known = known_topics(self.scenario.agent_ids, self.viz_topics)
        if self.tf is not None:
            self.bag.add_topic(topic_names.TF, topic_names.TF_TYPE, Qos(), metadata={
                'derived_by': 'geonn_ros recorder: written into this file from the recorded /leader/pose and '
                              '/plant/agent_<i>/truth, not received from DDS (docs/DESIGN.md section 7.11)'})
            self.counts[topic_names.TF] = 0
        if self.realtime:
            known[topic_names.PLANT_EPOCH] = CLOCK_TYPE      # the run's t = 0, once
        for topic, type_name in known.items():
            self._subscribe(topic, type_name, Qos())
        self._discover()
        self.create_timer(self.discovery_period, self._discover)
        self.pub_status = self.create_publisher(DiagnosticArray, topic_names.RECORDER_STATUS, STATUS_QOS)
        self.create_timer(0.05, self._publish_status)
        self.get_logger().info(f'recording {len(self.subs)} topics to {self.output}')

    # --- subscriptions -------------------------------------------------------------------
    def _subscribe(self, topic: str, type_name: str, offered, best_effort: bool = False) -> None:
        try:
            type_name = normalize_type_name(type_name)
            cls = message_class(type_name)
            self.bag.add_topic(topic, type_name, offered)
        except (BagError, ImportError, AttributeError, ValueError) as exc:
            self.skipped.add(topic)
            self.get_logger().warning(f'not recording {topic} ({type_name}): {exc}')
            return
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.qos_depth,
                         reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self.counts[topic] = 0
        sub = self.create_subscription(cls, topic, self._callback(topic, topic == topic_names.CLOCK), qos, raw=True)
        self.subs[topic] = (sub, type_name)

    def _publish_status(self) -> None:
        """Publish ``/recorder/status`` when the number of matched publishers of a topic changes."""
        matched = {t: sub.get_publisher_count() for t, (sub, _) in self.subs.items()}
        if matched != self.matched:
            self.matched = matched
            self.pub_status.publish(ma.counts_to_diagnostic_array(
                topic_names.RECORDER_STATUS_NAME, 'recorder', 'matched publishers per topic', matched, time.time_ns()))

    def _discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subs or topic in self.skipped or topic.endswith(topic_names.TRANSITION_EVENT_SUFFIX):
                continue
            if len(types) != 1:
                self.skipped.add(topic)
                self.get_logger().warning(f'not recording {topic}: more than one type {types}')
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue                                  # only subscribers so far: wait for a publisher
            offered = [Qos.from_rclpy(i.qos_profile) for i in infos]
            best_effort = any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos)
            self._subscribe(topic, types[0], offered, best_effort)
            self.get_logger().info(f'discovered {topic} ({types[0]})')

    def _callback(self, topic: str, is_clock: bool):
        """The subscription callback: log time from the recorder's clock (see the module docstring)."""
        write = self.bag.write
        counts = self.counts
        time_ns = time.time_ns
        inner = self._inner_callback(topic, is_clock, write, counts, time_ns)
        derive = self._tf_source(topic)
        if derive is not None:
            plain = inner

            def inner(data):
                plain(data)
                derive(data)

        def cb(data):
            if self.active or self.closed:               # closed: taking what was queued at shutdown
                try:
                    inner(data)
                except OSError as exc:                    # e.g. ENOSPC: one line, stop, exit 1 (run names it)
                    self._write_failed(exc)
            else:
                self.dropped_inactive += 1
        return cb

    # --- /tf, derived from what was recorded (no tf2_msgs wheel: nothing publishes it on DDS) -----
    def _tf_source(self, topic: str):
        """The function that writes /tf derived from a message of ``topic`` (None: the topic gives
        none; msg_adapters.viz.TfStream derives it, the live node's too)."""
        derive = self.tf.handler(topic) if self.tf is not None else None
        if derive is None:
            return None

        def write(data):
            out = derive(data)
            if out is not None:
                self._write_tf(out)
        return write

    def _write_tf(self, data: bytes) -> None:
        now = time.time_ns()
        self.bag.write(topic_names.TF, data, now if self.realtime else self.latest_clock, now)
        self.counts[topic_names.TF] += 1

    def _write_failed(self, exc: OSError) -> None:
        if getattr(self, 'exit_code', EXIT_OK) != EXIT_FAILURE:
            print(f'recorder: error: cannot write {self.output}: {exc.strerror or exc} '
                  f'({sum(self.counts.values())} messages written); stopping', file=sys.stderr, flush=True)
        self.exit_code = EXIT_FAILURE
        self.write_error = True
        self.done_future.requested = True

    def _inner_callback(self, topic, is_clock, write, counts, time_ns):
        if self.realtime:
            def cb(data):
                now = time_ns()
                write(topic, data, now, now)
                counts[topic] += 1
        elif is_clock:
            def cb(data):
                stamp = cdr_leading_stamp_ns(data)
                if stamp is not None and stamp >= 0:
                    if not self.clock_seen or self.latest_clock <= stamp <= self.latest_clock + CLOCK_MAX_JUMP_NS:
                        self.latest_clock, self.clock_seen = stamp, True
                    else:
                        self.clock_rejected += 1
                        if self.clock_rejected == 1 or self.clock_rejected % 1000 == 0:
                            self.get_logger().warning(
                                f'/clock {stamp / NS_PER_S:.6f} s is not within [{self.latest_clock / NS_PER_S:.6f}, '
                                f'+{CLOCK_MAX_JUMP_NS / NS_PER_S:g} s] of the timeline: recorded as data, not taken as '
                                f'the log time ({self.clock_rejected} so far; a second /clock publisher?)')
                write(topic, data, self.latest_clock, time_ns())
                counts[topic] += 1
        else:
            def cb(data):
                write(topic, data, self.latest_clock, time_ns())
                counts[topic] += 1
        return cb

    # --- shutdown ------------------------------------------------------------------------
    def _on_signal(self, signum, frame) -> None:
        self.done_future.requested = True

    def drain(self) -> int:
        """Take and write what is still queued in the subscriptions (works after the context is shut down)."""
        n = 0
        for topic, (sub, _type_name) in self.subs.items():
            cb = sub.callback
            try:
                with sub.handle:
                    while True:
                        taken = sub.handle.take_message(sub.msg_type, True)
                        if taken is None:
                            break
                        cb(taken[0])
                        n += 1
            except Exception as exc:                      # noqa: BLE001 - never lose the file over one topic
                self.get_logger().warning(f'could not drain {topic}: {exc}')
        return n

    def finish(self) -> None:
        if self.closed:
            return
        self.closed = True
        drained = self.drain()
        for sig, handler in self._replaced_handlers.items():      # the signal table held this node (and its
            signal.signal(sig, handler)                            # DDS participant) past run_nodes' end
        try:
            try:
                self.bag.add_metadata({'finished_utc': datetime.now(timezone.utc).isoformat(timespec='seconds'),
                                       'recorder_wall_s': f'{time.time() - self.t_wall0:.3f}',
                                       'message_counts': json.dumps(self.counts),
                                       'dropped_inactive': str(self.dropped_inactive),
                                       'clock_rejected': str(self.clock_rejected),
                                       'tf_dropped': str(self.tf.dropped if self.tf is not None else 0)})
            finally:
                self.bag.close()                           # the summary and the file's close, whatever came before
        except (BagError, OSError) as exc:
            text = exc if isinstance(exc, BagError) else f'cannot finalize {self.output}: {exc.strerror or exc}'
            print(f'recorder: error: {text}', file=sys.stderr)
            self.exit_code = EXIT_FAILURE
            return
        if self.write_error:
            return                                        # said once, in _write_failed
        total = sum(self.counts.values())
        print(f'recorder: wrote {total} messages on {len(self.counts)} topics to {self.output} '
              f'({drained} taken at shutdown)', file=sys.stderr)


def main(args=None):
    return run_node(lambda executor: RecorderNode(), args, prog='recorder')


def cmd_recorder(args):
    """`geonn-ros recorder FILE.mcap [...]` (the arguments: geonn_ros.cli, which needs no rclpy to parse them)."""
    from ..dds import node_environment
    node_environment()                                    # DDS on this host; the graph's own domain id
    config = args.config or default_config_path()
    ros_args = ['recorder', '--ros-args', '-p', f'output:={Path(args.output).resolve()}',
                '-p', f'config:={Path(config).resolve()}', '-p', f'compression:={args.compression}']
    if args.controller:
        ros_args += ['-p', f'controller:={args.controller}']
    return main(ros_args)


if __name__ == '__main__':
    exit_now(main())                  # the teardown skipped once run_nodes deleted the participant
