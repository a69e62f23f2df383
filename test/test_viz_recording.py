"""A recording made the way `make run` makes one holds what a viewer needs (docs/DESIGN.md section 7.11).

One short run (`geonn-ros run --config config/paper.yaml --duration 0.5 --record ... --json`, as
bench/main_job.py runs it for 30 s), then:
- every topic and message field that config/foxglove_layout.json names is in it, with finite values,
  and every frame the 3D panel names is in its /tf;
- every marker and transform decodes, is finite and lies in the documented frames, at the viz rate;
- rosbags and mcap_ros2 read every message of every topic;
- the viz traffic leaves the run alone: `verify` is exact and the metrics are `sim`'s;
- `--no-viz` leaves the viz node out (and its topics), the recorder still writes /tf.
"""
from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support import in_process

from geonn_ros import topics
from geonn_ros.bag import BagReader
from geonn_ros.ros.launcher import ros_env
from geonn_ros.scenario import load_scenario
from geonn_ros.viz import VIZ_RATE_HZ
from msg_adapters.viz import NAMESPACES

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'paper.yaml'
LAYOUT = ROOT / 'config' / 'foxglove_layout.json'
DURATION = 0.5
CLI = [sys.executable, '-m', 'geonn_ros.cli']
IDS = (1, 2, 3)


@pytest.fixture(scope='module')
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp('viz')
    bag = out / 'paper.mcap'
    r = subprocess.run(CLI + ['run', '--config', str(CONFIG), '--duration', str(DURATION), '--record', str(bag),
                              '--overwrite', '--json', '--quiet', '--log-dir', str(out / 'logs')],
                       capture_output=True, text=True, env=ros_env(), timeout=600)
    assert r.returncode == 0, r.stderr
    return bag, json.loads(r.stdout)


# --- Foxglove message paths: /topic.field[3].sub, [:] slices, {field=="value"} filters ----------
_TOKEN = re.compile(r'\.([A-Za-z_][A-Za-z0-9_]*)|\[(-?\d+|:)\]|\{([A-Za-z_][A-Za-z0-9_]*)==("[^"]*"|-?[\d.]+)\}')


def split_path(path: str) -> tuple[str, list]:
    topic = re.match(r'^/[^.\[{]*', path).group(0)
    rest, tokens = path[len(topic):], []
    while rest:
        m = _TOKEN.match(rest)
        assert m, f'cannot parse {rest!r} of {path!r}'
        tokens.append(m.groups())
        rest = rest[m.end():]
    return topic, tokens


def resolve(msg, tokens) -> list:
    values = [msg]
    for name, index, key, want in tokens:
        out = []
        for v in values:
            if name:
                assert hasattr(v, name), f'no field {name!r} in {type(v).__name__}'
                out.append(getattr(v, name))
            elif index == ':':
                out.extend(list(v))
            elif index is not None:
                out.append(v[int(index)] if -len(v) <= int(index) < len(v) else None)
            else:
                target = want.strip('"') if want.startswith('"') else float(want)
                out.extend([v] if getattr(v, key) == target else [])
        values = [v for v in out if v is not None]
    return values


def number(v) -> float:
    return float(v[0] if isinstance(v, (bytes, bytearray)) else v)


def layout_paths(layout: dict) -> list[str]:
    out = []
    for panel, cfg in layout['configById'].items():
        for p in cfg.get('paths', ()):
            out.append(p['value'])
    return out


def test_layout_names_only_what_the_recording_holds(recording):
    bag, _ = recording
    layout = json.loads(LAYOUT.read_text())
    reader = BagReader(bag)
    counts = reader.message_counts()
    paths = layout_paths(layout)
    assert len(paths) >= 20
    by_topic: dict[str, list] = {}
    for path in paths:
        topic, tokens = split_path(path)
        assert counts.get(topic, 0) > 0, f'{path}: topic {topic} not in the recording'
        by_topic.setdefault(topic, []).append((path, tokens))
    for topic, items in by_topic.items():
        msgs = [d.msg for d in reader.decoded(topic)]
        for path, tokens in items:
            values = [number(v) for m in msgs for v in resolve(m, tokens)]
            assert values, f'{path}: resolves to nothing in {len(msgs)} messages'
            assert all(math.isfinite(v) for v in values), path
    panels = {k.split('!')[0]: cfg for k, cfg in layout['configById'].items()}
    assert {'3D', 'Plot', 'StateTransitions', 'DiagnosticSummary'} <= set(panels)
    for t in panels['3D']['topics']:
        assert counts.get(t, 0) > 0, t
    assert counts.get(panels['DiagnosticSummary']['topicToRender'], 0) > 0
    frames = {tr.child_frame_id for d in reader.decoded(topics.TF) for tr in d.msg.transforms} | {topics.WORLD_FRAME}
    named = {k.split(':', 1)[1] for k in panels['3D']['transforms']} | {panels['3D']['followTf']}
    assert named <= frames, named - frames
    ids = [k for k in layout['configById']]
    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node['first']) + leaves(node['second'])
    assert sorted(leaves(layout['layout'])) == sorted(ids)                 # every panel placed, none twice


def test_markers_and_transforms_are_finite_and_in_the_documented_frames(recording):
    bag, _ = recording
    reader = BagReader(bag)
    n_expected = math.ceil(DURATION * VIZ_RATE_HZ)          # stamps 0, 40, ... 480 ms
    markers = list(reader.decoded(topics.VIZ_MARKERS))
    assert len(markers) == n_expected
    stamps = []
    for d in markers:
        ms = d.msg.markers
        stamp = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in ms}
        assert len(stamp) == 1
        stamps.append(stamp.pop())
        assert {m.header.frame_id for m in ms} == {topics.WORLD_FRAME}
        assert {m.ns for m in ms} <= set(NAMESPACES) and {'leader', 'body', 'slot', 'force'} <= {m.ns for m in ms}
        assert {m.id for m in ms if m.ns == 'body'} == set(IDS)
        for m in ms:
            vals = [m.pose.position.x, m.pose.position.y, m.pose.position.z, m.pose.orientation.x,
                    m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w, m.scale.x, m.scale.y,
                    m.scale.z, m.color.r, m.color.g, m.color.b, m.color.a,
                    *(c for p in m.points for c in (p.x, p.y, p.z))]
            assert all(math.isfinite(v) for v in vals), (m.ns, m.id)
    assert stamps == [k * 40_000_000 for k in range(n_expected)]
    # the bodies are where the plant's truth says, at the marker's stamp
    truth = {round(d.msg.data[0] * 1e9): d.msg.data for d in reader.decoded(topics.plant_truth(2))}
    body2 = next(m for m in markers[3].msg.markers if m.ns == 'body' and m.id == 2)
    p = truth[stamps[3]][topics.TRUTH['position']]
    assert (body2.pose.position.x, body2.pose.position.y, body2.pose.position.z) == tuple(p)
    # /tf: world -> leader/base_link -> agent_<i>/slot, world -> agent_<i>/base_link; finite, unit quaternions
    tfs = list(reader.decoded(topics.TF))
    edges = {}
    for d in tfs:
        for tr in d.msg.transforms:
            t, q = tr.transform.translation, tr.transform.rotation
            vals = [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
            assert all(math.isfinite(v) for v in vals)
            assert math.isclose(q.x ** 2 + q.y ** 2 + q.z ** 2 + q.w ** 2, 1.0, rel_tol=1e-9)
            s = tr.header.stamp.sec * 10**9 + tr.header.stamp.nanosec
            assert 0 <= s <= DURATION * 1e9
            edges.setdefault((tr.header.frame_id, tr.child_frame_id), []).append(s)
    expected = {(topics.WORLD_FRAME, topics.LEADER_FRAME)}
    expected |= {(topics.LEADER_FRAME, topics.slot_frame(i)) for i in IDS}
    expected |= {(topics.WORLD_FRAME, topics.agent_frame(i)) for i in IDS}
    assert set(edges) == expected
    assert all(s == [k * 40_000_000 for k in range(n_expected)] for s in edges.values())
    sc = load_scenario(CONFIG)
    slot = next(tr for d in tfs for tr in d.msg.transforms if tr.child_frame_id == topics.slot_frame(1))
    t = slot.transform.translation
    np.testing.assert_allclose([t.x, t.y, t.z], sc.agent(1).offset[:3, 3])
    assert 'not received from DDS' in reader.channel_metadata(topics.TF)['derived_by']


def test_rosbags_and_mcap_ros2_read_every_topic(recording):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag, _ = recording
    counts = {t: n for t, n in BagReader(bag).message_counts().items() if n}
    assert {topics.TF, topics.VIZ_MARKERS, *(topics.viz_errors(i) for i in IDS)} <= set(counts)
    got: dict[str, int] = {}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _t, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            got[conn.topic] = got.get(conn.topic, 0) + 1
    assert got == counts
    got = {}
    with open(bag, 'rb') as f:
        for _s, channel, _m, _decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            got[channel.topic] = got.get(channel.topic, 0) + 1
    assert got == counts


def test_viz_leaves_the_run_alone(recording, tmp_path):
    bag, run = recording
    r = in_process(['verify', str(bag)])
    assert r.returncode == 0 and 'max |difference| 0.000e+00' in r.stdout + r.stderr, r.stdout + r.stderr
    r = in_process(['sim', '--config', str(CONFIG), '--duration', str(DURATION), '--json', '--quiet'])
    sim = json.loads(r.stdout)
    for a, b in zip(run['agents'], sim['agents']):
        assert {k: a[k] for k in b} == b                                   # bit for bit


def test_no_viz_runs_without_the_viz_node(tmp_path):
    from geonn_ros.graph_spec import GraphSpec
    from geonn_ros.run import run_graph
    sc = load_scenario(CONFIG).with_overrides(duration=0.2)
    bag = tmp_path / 'noviz.mcap'
    summary = run_graph(GraphSpec(sc, str(CONFIG), 'nn', record=str(bag), overrides={'duration': 0.2}, viz=False))
    assert not summary['failed'] and 'viz' not in summary['exit_codes'], summary
    counts = BagReader(bag).message_counts()
    assert not any(t.startswith('/viz/') for t in counts), counts
    # truth rows at 0, 40, ... 160 ms; the leader's poses one step further, to 200 ms: one more window
    assert counts[topics.TF] == 5 * len(IDS) + 6


def test_replay_of_every_topic_leaves_out_tf_and_says_so(recording):
    bag, _ = recording
    r = subprocess.run(CLI + ['replay', str(bag), '--rate', '100'], capture_output=True, text=True, env=ros_env(),
                       timeout=120)
    assert r.returncode == 0 and 'not publishing /tf' in r.stderr and 'Traceback' not in r.stderr, r.stderr
    r = subprocess.run(CLI + ['replay', str(bag), '--topics', '/tf'], capture_output=True, text=True, env=ros_env(),
                       timeout=120)
    assert r.returncode == 2 and 'no message class for tf2_msgs/msg/TFMessage' in r.stderr, r.stderr
