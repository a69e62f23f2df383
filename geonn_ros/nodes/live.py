"""Live node: the running graph on a Foxglove WebSocket server, ``ws://localhost:<port>`` (127.0.0.1 only).

``geonn-ros run --live [PORT]`` starts it (default port 8765); alone:
``python -m geonn_ros.nodes.live --ros-args -p port:=8765`` beside a running graph.

- Topics: the recorder's list (:func:`geonn_ros.nodes.recorder.known_topics`: ``/clock``, the
  leader's, each agent's pose, twist, wrench and monitor, the truth rows, ``/diagnostics``, the viz
  node's markers and error rows), each advertised at once and subscribed raw on DDS when a client
  first subscribes to it (``on_demand``, as foxglove_bridge does: a viewer costs the graph only the
  topics its panels show; ``/clock`` always, for the log time): each message goes to the server as the CDR bytes
  it came in, on a channel of message encoding ``cdr`` and schema encoding ``ros2msg`` with the
  schema text the recorder writes (:class:`geonn_ros.live.LiveServer`). ``/tf`` is derived from the
  leader's pose and the truth rows exactly as the recorder derives it (:class:`msg_adapters.viz.TfStream`;
  no tf2_msgs wheel, nothing publishes it on DDS). So ``config/foxglove_layout.json`` shows the run live.
- Time: a message's log time is the recorder's: in lockstep the latest ``/clock`` (sim time), which
  the server also tells its clients (Foxglove's time capability); in real time the receive time.
- Read-only for the run: it publishes nothing on DDS and no node waits for it; its subscriptions
  are the recorder's (reliable, KEEP_LAST 1000: a writer's history, never a wait). ``stream_rate``
  [Hz of the run's time] thins the per-step streams on the WebSocket (the first message of each
  window per topic; 0: every one); the viz topics, ``/tf`` and ``/diagnostics`` are
  never thinned beyond what the viz node and the recorder already do.
- Managed node like the others (docs/DESIGN.md section 7.12): the server listens from the start
  (a port in use fails the node at once: one line, exit 2); *configure* advertises the channels;
  *active* forwards.
"""
from __future__ import annotations

import sys
import time

from msg_adapters.viz import TfStream

from .. import topics
from ..bag import cdr_leading_stamp_ns, message_class
from ..exiting import exit_now
from ..live import DEFAULT_PORT, HOST, LiveError, LiveServer, StreamThrottle
from ..viz import VIZ_RATE_HZ
from .common import (
    LOCKSTEP_QOS,
    STATUS_QOS,
    ManagedNode,
    NodeConfigError,
    declare,
    declare_scenario,
    default_config_path,
    run_node,
)
from .recorder import CLOCK_TYPE, known_topics


class LiveNode(ManagedNode):
    def __init__(self):
        super().__init__('live')
        config = declare(self, 'config', default_config_path(), 'scenario YAML (ROS params format)', read_only=True)
        self.realtime = declare(self, 'realtime', False, 'the run steps on wall time: log times are receive times',
                                read_only=True)
        port = declare(self, 'port', DEFAULT_PORT, f'serve on ws://{HOST}:<port> (Foxglove WebSocket)', 1, 65535,
                       read_only=True)
        self.viz_topics = declare(self, 'viz_topics', True, 'serve the viz node\'s topics too (/viz/markers, '
                                  '/viz/agent_<i>/errors)', read_only=True)
        tf_rate = declare(self, 'tf_rate', VIZ_RATE_HZ, 'serve /tf (derived from the leader pose and truth rows, as '
                          'the recorder writes it) at this rate of sim time [Hz]; 0: no /tf', 0.0, 1000.0,
                          read_only=True)
        self.on_demand = declare(self, 'on_demand', True, 'subscribe to a topic on DDS once a client subscribes to '
                                 'its channel (as foxglove_bridge does; /clock always); false: every topic from the '
                                 'start', read_only=True)
        stream_rate = declare(self, 'stream_rate', 0.0, 'at most this many messages per second of the run\'s time '
                              'on each per-step topic (0: every message)', 0.0, 100000.0, read_only=True)
        sc = declare_scenario(self, config)
        self.ids = list(sc.agent_ids)
        self.tf = TfStream(self.ids, [sc.agent(i).offset for i in self.ids], tf_rate, self.realtime) \
            if tf_rate > 0 else None
        self.throttle = StreamThrottle(stream_rate)
        self.unthrottled = {topics.VIZ_MARKERS, topics.TF, topics.DIAGNOSTICS, topics.PLANT_EPOCH,
                            *(topics.viz_errors(i) for i in self.ids)}
        self.latest_clock = 0
        self.sent_clock = None
        self.starting(f'serving on ws://{HOST}:{port}')
        try:
            self.server = LiveServer(port, name='geonn_ros', server_time=not self.realtime)
        except LiveError as exc:
            raise NodeConfigError(f'live: {exc}') from None

    def configure(self):
        known = known_topics(self.ids, self.viz_topics)
        if self.realtime:
            known[topics.PLANT_EPOCH] = CLOCK_TYPE              # the run's t = 0: truth rows are epoch + t
        self.types = known
        self.subscribed: set[str] = set()
        if self.tf is not None:
            self.server.add_channel(topics.TF, topics.TF_TYPE)
        for topic, type_name in known.items():
            self.server.add_channel(topic, type_name)
        for topic in (known if not self.on_demand else [topics.CLOCK, topics.PLANT_EPOCH]):
            self._subscribe(topic)                             # the log time (lockstep), t = 0 (real time)
        self.create_timer(0.05, self._tick)
        self.get_logger().info(f'serving {len(self.server.channels)} topics on ws://{HOST}:{self.server.port}')

    def _subscribe(self, topic: str) -> None:
        """Subscribe (raw) to one of the graph's topics, once: the recorder's QoS (reliable, KEEP_LAST
        1000), so the live view loses what the recording does not (best effort lost a third of the
        per-step streams on 2 loaded cores); /plant/epoch latched, as it is published."""
        if topic in self.subscribed or topic not in self.types:
            return
        qos = STATUS_QOS if topic == topics.PLANT_EPOCH else LOCKSTEP_QOS
        self.create_subscription(message_class(self.types[topic]), topic, self._callback(topic), qos, raw=True)
        self.subscribed.add(topic)

    def _tick(self) -> None:
        """Every 50 ms, in the executor's thread: subscribe to what clients asked for (``/tf``: its
        sources, the leader's pose and the truth rows); tell the clients the sim time."""
        while self.server.requests:
            topic = self.server.requests.popleft()
            sources = [topics.LEADER_POSE, *(topics.plant_truth(i) for i in self.ids)] if topic == topics.TF \
                else [topic]
            new = [source for source in sources if source not in self.subscribed]
            for source in new:
                self._subscribe(source)
            if new:
                self.get_logger().info(f'a client subscribed to {topic}: reading {", ".join(new)}')
        self._broadcast_time()

    def _callback(self, topic: str):
        log, due = self.server.log, self.throttle.due
        thin = topic not in self.unthrottled
        derive = self.tf.handler(topic) if self.tf is not None else None
        is_clock = topic == topics.CLOCK
        realtime = self.realtime

        def cb(data):
            if not self.active:
                return
            if is_clock:
                stamp = cdr_leading_stamp_ns(data)
                if stamp is not None and stamp > self.latest_clock:
                    self.latest_clock = stamp
            now = time.time_ns() if realtime else self.latest_clock
            if not thin or due(topic, now):
                log(topic, data, now)
            if derive is not None:
                tf = derive(data)
                if tf is not None:
                    log(topics.TF, tf, now)
        return cb

    def _broadcast_time(self) -> None:
        if self.active and not self.realtime and self.latest_clock != self.sent_clock:
            self.server.broadcast_time(self.latest_clock)
            self.sent_clock = self.latest_clock

    def finish(self):
        n = sum(self.server.forwarded.values())
        self.server.stop()
        print(f'live: forwarded {n} messages on {len(self.server.forwarded)} topics to ws://{HOST}:{self.server.port} '
              f'({self.server.forwarded.get(topics.VIZ_MARKERS, 0)} on {topics.VIZ_MARKERS})', file=sys.stderr,
              flush=True)


def main(args=None):
    return run_node(lambda executor: LiveNode(), args, prog='live')


if __name__ == '__main__':
    exit_now(main())                  # the teardown skipped once run_nodes deleted the participant
