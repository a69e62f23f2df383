"""`geonn-ros run --live PORT`: the running graph on a Foxglove WebSocket server (docs/DESIGN.md section 7.12).

One short lockstep run with `--live PORT --record`, and while it runs a real client of the Foxglove
WebSocket protocol (websocket-client, subprotocol foxglove.sdk.v1) connects to ws://127.0.0.1:PORT:
- the server advertises the layout's topics as `cdr` / `ros2msg` channels with the recorder's schema text;
- the client subscribes to /viz/markers and receives message-data frames whose payloads decode
  (rclpy.serialization) to MarkerArrays with every agent's body, are the very bytes the recording
  holds, and come at >= 10 Hz of sim time; /tf comes too;
- the server listens on 127.0.0.1 only; the run's metrics are still `sim`'s bit for bit.
Also: a port in use, and no foxglove-sdk, are one clear line and exit 2 before any node starts.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from graph_support import write_config
from support import in_process

from geonn_ros import topics
from geonn_ros.bag import BagReader, message_definition
from geonn_ros.live import HOST, SUBPROTOCOL
from geonn_ros.ros.launcher import ros_env

websocket = pytest.importorskip('websocket', reason='websocket-client (the test extra) is not installed')
pytest.importorskip('foxglove', reason='foxglove-sdk (the live extra) is not installed')

CLI = [sys.executable, '-m', 'geonn_ros.cli']
IDS = (1, 2, 3)
DURATION = 1.0
OP_MESSAGE_DATA = 0x01                  # the protocol's binary opcodes
OP_TIME = 0x02
CONNECT_S = 90.0                        # [s] wall: the run's start-up (imports, discovery) on a loaded machine


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


class FoxgloveClient:
    """The client side of the Foxglove WebSocket protocol (foxglove.sdk.v1), enough to subscribe."""

    def __init__(self, port: int, timeout: float):
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.ws = websocket.create_connection(f'ws://{HOST}:{port}', subprotocols=[SUBPROTOCOL], timeout=2)
                break
            except (OSError, websocket.WebSocketException):
                if time.monotonic() > deadline:
                    raise AssertionError(f'no Foxglove server on ws://{HOST}:{port} within {timeout} s') from None
                time.sleep(0.2)
        self.subprotocol = self.ws.getsubprotocol()
        self.server_info = None
        self.channels: dict[str, dict] = {}          # topic -> the advertised channel (kept when unadvertised)
        self.unadvertised: set[int] = set()
        self.subscriptions: dict[int, str] = {}      # subscription id -> topic
        self.messages: dict[str, list] = {}          # topic -> [(log time ns, payload), ...]
        self.times: list[int] = []
        self.closed = False                          # the server closed the connection (the run ended)

    def receive(self, seconds: float = 0.2) -> None:
        """Read what comes within ``seconds`` (wait that long once the server has closed)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if self.closed:
                time.sleep(min(0.05, max(0.0, end - time.monotonic())))
                continue
            self.ws.settimeout(max(0.01, end - time.monotonic()))
            try:
                frame = self.ws.recv()
            except websocket.WebSocketTimeoutException:
                return
            except (websocket.WebSocketConnectionClosedException, OSError):
                frame = ''
            if not frame:                            # a close frame: recv gives ''
                self.closed = True
            elif isinstance(frame, str):
                msg = json.loads(frame)
                if msg['op'] == 'serverInfo':
                    self.server_info = msg
                elif msg['op'] == 'advertise':
                    self.channels.update({c['topic']: c for c in msg['channels']})
                elif msg['op'] == 'unadvertise':                  # the run ending: channels closed
                    self.unadvertised.update(msg['channelIds'])
            elif frame[0] == OP_MESSAGE_DATA:
                _, sub, log_time = struct.unpack_from('<BIQ', frame)
                self.messages.setdefault(self.subscriptions[sub], []).append((log_time, bytes(frame[13:])))
            elif frame[0] == OP_TIME:
                self.times.append(struct.unpack_from('<BQ', frame)[1])

    def subscribe(self, *topics_: str) -> None:
        subs = []
        for topic in topics_:
            sid = len(self.subscriptions) + 1
            self.subscriptions[sid] = topic
            subs.append({'id': sid, 'channelId': self.channels[topic]['id']})
        self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subs}))

    def until(self, predicate, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise AssertionError(f'{what}: not within {timeout} s')
            self.receive()

    def close(self) -> None:
        self.ws.close()


def stop(proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """End a `geonn-ros run` we started (SIGINT: it stops its nodes), SIGKILL on the deadline."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


def listening_addresses(port: int) -> set[str]:
    """Local addresses of the sockets listening on ``port`` (/proc/net/tcp and tcp6)."""
    out = set()
    for table in ('/proc/net/tcp', '/proc/net/tcp6'):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, _, state = line.split()[1:4]
            addr, p = local.split(':')
            if state == '0A' and int(p, 16) == port:           # 0A: LISTEN
                if len(addr) == 8:
                    out.add(socket.inet_ntoa(struct.pack('<I', int(addr, 16))))
                else:
                    out.add(addr)
    return out


def non_loopback_address() -> str | None:
    """This machine's address on its default route (a UDP 'connect' sends nothing), None without one."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(('192.0.2.1', 9))                          # TEST-NET-1: only the route is looked up
            addr = s.getsockname()[0]
        except OSError:
            return None
    return None if addr.startswith('127.') else addr


@pytest.fixture(scope='module')
def live_run(tmp_path_factory):
    """A lockstep `run --live PORT --record` and a client that watched it; (client, run JSON, bag, port, facts)."""
    out = tmp_path_factory.mktemp('live')
    config = write_config(out / 'short.yaml', settle_time=0.5, duration=DURATION)
    port = free_port()
    bag = out / 'live.mcap'
    stdout, stderr = open(out / 'run.out', 'w+'), open(out / 'run.err', 'w+')
    proc = subprocess.Popen(CLI + ['run', '--config', str(config), '--live', str(port), '--record', str(bag),
                                   '--json', '--quiet', '--log-dir', str(out / 'logs')],
                            stdout=stdout, stderr=stderr, env=ros_env(), start_new_session=True)
    client = None
    facts = {}
    try:
        client = FoxgloveClient(port, CONNECT_S)
        facts['listening'] = listening_addresses(port)
        other = non_loopback_address()
        if other is not None:
            with socket.socket() as s:
                s.settimeout(2)
                facts['other_address'] = (other, s.connect_ex((other, port)))
        client.until(lambda: topics.VIZ_MARKERS in client.channels and topics.TF in client.channels,
                     CONNECT_S, 'the server advertising /viz/markers and /tf')
        client.subscribe(topics.VIZ_MARKERS, topics.TF, topics.viz_errors(1))
        client.until(lambda: proc.poll() is not None, 300.0, 'the run ending')
        client.receive(1.0)                                       # what is still in flight
    finally:
        if client is not None:
            client.close()
        stop(proc)
    stderr.seek(0)
    stdout.seek(0)
    err, text = stderr.read(), stdout.read()
    assert proc.returncode == 0, err
    return client, json.loads(text), bag, port, facts, err, config


def test_the_server_advertises_the_layouts_topics_as_ros2_channels(live_run):
    client, _, _, _, _, _, _ = live_run
    assert client.subprotocol == SUBPROTOCOL
    assert client.server_info['name'] == 'geonn_ros' and 'time' in client.server_info['capabilities']
    layout = json.loads((Path(__file__).resolve().parents[1] / 'config' / 'foxglove_layout.json').read_text())
    named = {p['value'].split('.')[0] for c in layout['configById'].values() for p in c.get('paths', [])}
    named |= {topics.VIZ_MARKERS, topics.DIAGNOSTICS, topics.TF, topics.LEADER_POSE}
    named |= {t for i in IDS for t in (topics.agent_pose(i), topics.agent_wrench(i))}
    assert named <= set(client.channels), named - set(client.channels)
    for topic in named:
        c = client.channels[topic]
        assert (c['encoding'], c['schemaEncoding']) == ('cdr', 'ros2msg'), c
        assert c['schema'] == message_definition(c['schemaName'])          # the recorder's schema text
    assert client.channels[topics.VIZ_MARKERS]['schemaName'] == topics.MARKER_ARRAY_TYPE
    assert client.channels[topics.TF]['schemaName'] == topics.TF_TYPE


def _transforms(payload: bytes) -> set:
    """The transforms of one serialized TFMessage: (stamp, parent, child, translation, rotation) tuples."""
    from rosbags.typesys import Stores, get_typestore
    msg = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(payload, 'tf2_msgs/msg/TFMessage')
    return {(t.header.stamp.sec, t.header.stamp.nanosec, t.header.frame_id, t.child_frame_id,
             t.transform.translation.x, t.transform.translation.y, t.transform.translation.z,
             t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z, t.transform.rotation.w)
            for t in msg.transforms}


def test_the_client_receives_the_markers_as_published(live_run):
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import MarkerArray
    client, _, bag, _, _, err, _ = live_run
    got = client.messages.get(topics.VIZ_MARKERS, [])
    assert len(got) >= 5, f'{len(got)} marker frames received; run stderr:\n{err}'
    reader = BagReader(str(bag))
    try:
        recorded = {bytes(m.data) for m in reader.messages([topics.VIZ_MARKERS])}
        recorded_tf = {bytes(m.data) for m in reader.messages([topics.TF])}
    finally:
        reader.close()
    stamps = []
    for _, payload in got:
        assert payload in recorded                                  # the bytes the viz node published
        msg = deserialize_message(payload, MarkerArray)
        assert deserialize_message(serialize_message(msg), MarkerArray) == msg   # (padding bytes may differ)
        bodies = {m.id for m in msg.markers if m.ns == 'body'}
        assert bodies == set(IDS), bodies                           # every agent in every frame
        stamps.append(msg.markers[0].header.stamp.sec + msg.markers[0].header.stamp.nanosec * 1e-9)
    assert stamps == sorted(stamps)
    gaps = [b - a for a, b in zip(stamps, stamps[1:])]
    assert max(gaps) <= 0.1 + 1e-9, gaps                            # >= 10 Hz of sim time, no frame lost
    assert stamps[-1] >= DURATION - 0.1
    # the same transforms as the recording; how they are grouped into messages follows arrival order
    # (the leader's pose and the truth rows are separate topics), which differs between two subscribers
    assert client.messages.get(topics.TF)
    live_tf = set().union(*(_transforms(p) for _, p in client.messages[topics.TF]))
    assert live_tf and live_tf <= set().union(*(_transforms(p) for p in recorded_tf))
    assert len(client.messages.get(topics.viz_errors(1), [])) == len(got)
    log_times = [t for t, _ in got]
    assert log_times == sorted(log_times) and log_times[-1] <= DURATION * 1e9   # sim time, as the recording
    assert client.times and max(client.times) <= DURATION * 1e9 + 1          # the server's time: /clock


def test_the_server_listens_on_loopback_only(live_run):
    _, _, _, port, facts, _, _ = live_run
    assert facts['listening'] == {HOST}, facts
    if 'other_address' in facts:
        addr, rc = facts['other_address']
        assert rc != 0, f'ws://{addr}:{port} accepted a connection'


def test_the_live_run_is_still_sim_bit_for_bit(live_run):
    _, run, _, _, _, err, config = live_run
    sim = in_process(['sim', '--config', str(config), '--json', '--quiet'])
    assert sim.returncode == 0, sim.stderr
    sim = json.loads(sim.stdout)
    assert run['mode'] == 'lockstep' and 'degraded' not in run, run
    keys = ('pos_err_max_settled', 'pos_err_rms_settled', 'rot_err_max_settled', 'vel_err_rms_settled', 'u_max')
    for ran, ref in zip(run['agents'], sim['agents']):
        assert {k: ran[k] for k in keys} == {k: ref[k] for k in keys}          # bit for bit


def test_a_port_in_use_is_one_line_and_exit_2(tmp_path):
    with socket.socket() as held:
        held.bind((HOST, 0))
        held.listen(1)
        port = held.getsockname()[1]
        t0 = time.monotonic()
        r = subprocess.run(CLI + ['run', '--config', str(write_config(tmp_path / 'c.yaml', duration=0.1)),
                                  '--live', str(port), '--quiet'],
                           capture_output=True, text=True, env=ros_env(), timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f'--live {port}: port {port} on {HOST} is in use' in lines[0], r.stderr
    assert time.monotonic() - t0 < 60                                      # refused before any node started


def test_without_the_sdk_the_flag_says_how_to_install_it(monkeypatch):
    from geonn_ros import live, run
    monkeypatch.setitem(sys.modules, 'foxglove', None)                    # import foxglove -> ImportError
    assert 'pip install' in live.sdk_missing()
    with pytest.raises(run.RunRefused, match=r"--live 8765: the live view needs the foxglove-sdk package .*"
                                             r"pip install 'geonn_ros\[live\]'"):
        run.check_live(8765, hosts=False)
    with pytest.raises(live.LiveError, match='foxglove-sdk'):
        live.LiveServer(free_port())
