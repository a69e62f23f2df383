"""The live view's server, without ROS: the graph's messages on a Foxglove WebSocket server.

The live node (:mod:`geonn_ros.nodes.live`, ``geonn-ros run --live [PORT]``) hands every message it
receives, as the CDR bytes it came in, to :class:`LiveServer`: one channel per topic, message encoding
``cdr``, schema encoding ``ros2msg`` with the schema text the recorder writes into the MCAP
(:func:`geonn_ros.bag.message_definition`), so Foxglove decodes it exactly as it decodes a
recording and ``config/foxglove_layout.json`` shows it live (docs/DESIGN.md section 7.12).

- The server listens on 127.0.0.1 only (:data:`HOST`; DDS stays on this host too), port
  :data:`DEFAULT_PORT` unless told; it speaks the ``foxglove.sdk.v1`` subprotocol (the
  ``foxglove-sdk`` package, 0.30: the optional extra ``live``).
- A message goes to the clients subscribed to its channel, nowhere else; a slow client loses the
  oldest messages of its queue (the SDK's backlog), never slows the caller.
- ``server_time``: the server tells its clients the run's time (Foxglove's "time" capability), in
  lockstep the sim time of ``/clock``, so the panels' clock is the recording's.
"""
from __future__ import annotations

import errno
import socket
from collections import deque

from .bag.common import MESSAGE_ENCODING, SCHEMA_ENCODING
from .bag.definitions import message_definition, normalize_type_name
from .viz import Decimator, period_ns

#: the only address the server binds (the network rule: nothing beyond this host)
HOST = '127.0.0.1'
#: Foxglove's default WebSocket port (ws://localhost:8765)
DEFAULT_PORT = 8765
#: the WebSocket subprotocol the server speaks (foxglove-sdk 0.30)
SUBPROTOCOL = 'foxglove.sdk.v1'
#: how to get the server's package
INSTALL_HINT = "pip install 'geonn_ros[live]' (the foxglove-sdk package, 0.30)"


class LiveError(RuntimeError):
    """The server cannot be started (no foxglove-sdk, a port in use): one line."""


def sdk_missing() -> str | None:
    """None if foxglove-sdk imports; else one line saying how to install it."""
    try:
        import foxglove  # noqa: F401
        from foxglove.websocket import Capability  # noqa: F401
    except ImportError as exc:
        return f'the live view needs the foxglove-sdk package ({exc}): {INSTALL_HINT}'
    return None


def port_problem(port: int) -> str | None:
    """None if a server could listen on ``HOST:port`` now; else one line saying why not (a port
    another program holds, one out of range). A port just left in TIME_WAIT is free: the SDK's
    listener reuses the address, and so does this check."""
    if not isinstance(port, int) or isinstance(port, bool) or not 1 <= port <= 65535:
        return f'the port must be an integer in 1..65535, got {port!r}'
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((HOST, port))
            s.listen(1)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return (f'port {port} on {HOST} is in use (another `run --live`, a foxglove_bridge?); '
                        'choose another port')
            return f'cannot listen on {HOST}:{port}: {exc.strerror or exc}'
    return None


class LiveServer:
    """A Foxglove WebSocket server on ``HOST:port`` with one ``cdr`` / ``ros2msg`` channel per topic.

    :meth:`add_channel` once per topic, then :meth:`log` each message's bytes as they came;
    ``forwarded`` counts what was handed to the server per topic. :meth:`stop` closes it."""

    def __init__(self, port: int = DEFAULT_PORT, name: str = 'geonn_ros', server_time: bool = False):
        problem = sdk_missing()
        if problem:
            raise LiveError(problem)
        import foxglove
        from foxglove.websocket import Capability
        self._foxglove = foxglove
        self.context = foxglove.Context()
        self.server_time = bool(server_time)
        self.subscribed: dict[str, int] = {}            # topic -> clients subscribed now
        self.requests: deque[str] = deque()             # topics a client subscribed to, in order (the SDK's thread)
        try:
            self.server = foxglove.start_server(name=name, host=HOST, port=int(port), context=self.context,
                                                capabilities=[Capability.Time] if server_time else [],
                                                server_listener=_Listener(self.subscribed, self.requests),
                                                supported_encodings=[MESSAGE_ENCODING])
        except RuntimeError as exc:                     # FoxgloveError: Failed to bind port: ...
            text = str(exc).split(': ', 1)[-1] if 'FoxgloveError' in str(exc) else str(exc)
            raise LiveError(f'cannot serve on {HOST}:{port}: {text}') from None
        self.port = self.server.port
        self.channels: dict = {}
        self.forwarded: dict[str, int] = {}

    def add_channel(self, topic: str, type_name: str) -> None:
        """Advertise ``topic`` (``pkg/msg/Type``) to the clients; again for a known topic: nothing."""
        if topic in self.channels:
            return
        type_name = normalize_type_name(type_name)
        schema = self._foxglove.Schema(name=type_name, encoding=SCHEMA_ENCODING,
                                       data=message_definition(type_name).encode('utf-8'))
        self.channels[topic] = self._foxglove.Channel(topic, schema=schema, message_encoding=MESSAGE_ENCODING,
                                                      context=self.context)
        self.forwarded[topic] = 0

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Hand one message (its CDR bytes, unchanged) to the clients subscribed to ``topic``."""
        self.channels[topic].log(bytes(data), log_time=int(log_time_ns))
        self.forwarded[topic] += 1

    def broadcast_time(self, stamp_ns: int) -> None:
        if self.server_time:
            self.server.broadcast_time(int(stamp_ns))

    def stop(self) -> None:
        for ch in self.channels.values():
            ch.close()
        self.server.stop()


class _Listener:
    """Counts the clients subscribed to each topic and queues the topics asked for (the SDK calls it
    from its own thread; a deque's append is atomic)."""

    def __init__(self, subscribed: dict, requests: deque):
        self.subscribed, self.requests = subscribed, requests

    def on_subscribe(self, client, channel) -> None:
        self.subscribed[channel.topic] = self.subscribed.get(channel.topic, 0) + 1
        self.requests.append(channel.topic)

    def on_unsubscribe(self, client, channel) -> None:
        self.subscribed[channel.topic] = max(0, self.subscribed.get(channel.topic, 0) - 1)


class StreamThrottle:
    """At most one message per topic and ``1 / rate_hz`` of the run's time (the first of each window,
    as the viz node decimates); ``rate_hz`` 0: every message."""

    def __init__(self, rate_hz: float):
        self.period = period_ns(rate_hz) if rate_hz > 0 else 0
        self._windows: dict[str, Decimator] = {}

    def due(self, topic: str, now_ns: int) -> bool:
        if not self.period:
            return True
        d = self._windows.get(topic)
        if d is None:
            d = self._windows[topic] = Decimator(self.period)
        return d.due(now_ns)
