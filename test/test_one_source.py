"""One source for each fact: topic names, row layouts, exit codes, parameter ranges and keys."""
import ast
import math
import re
from pathlib import Path

import numpy as np
import pytest

from geonn_ros import errors, topics
from geonn_ros.scenario import (
    AGENT_KEYS,
    FLOAT_RANGES,
    INT_RANGES,
    MAX_AGENTS,
    SCENARIO_KEYS,
    ConfigError,
    check_known_keys,
    load_scenario,
    read_params_file,
    scenario_from_params,
)

PAPER = 'config/paper.yaml'


def test_topic_names():
    assert (topics.agent_pose(3), topics.agent_twist(3), topics.agent_wrench(3), topics.agent_monitor(3)) == \
        ('/agent_3/pose', '/agent_3/twist', '/agent_3/wrench', '/agent_3/monitor')
    assert topics.plant_truth(12) == '/plant/agent_12/truth'
    assert topics.LEADER_TOPICS == ('/leader/pose', '/leader/twist', '/leader/accel')
    assert (topics.CLOCK, topics.DIAGNOSTICS) == ('/clock', '/diagnostics')
    assert len(set(topics.agent_topics(1)) | set(topics.agent_topics(2))) == 10
    with pytest.raises(ValueError):
        topics.agent(1, 'truth')


def test_row_layouts():
    assert topics.MONITOR == {'t': slice(0, 1), 'xi_tilde': slice(1, 7), 'xi_star': slice(7, 13),
                              'W_norm': slice(13, 14), 'V_norm': slice(14, 15), 'psi': slice(15, 16),
                              'xi_dev_norm': slice(16, 17), 'r1': slice(17, 18)}
    assert topics.TRUTH == {'t': slice(0, 1), 'disturbance': slice(1, 7), 'efficiency': slice(7, 13),
                            'inertia': slice(13, 19), 'position': slice(19, 22), 'quaternion': slice(22, 26),
                            'twist': slice(26, 32)}
    assert topics.layout_width(topics.MONITOR_LAYOUT) == 18 and topics.layout_width(topics.TRUTH_LAYOUT) == 32


def test_exit_codes_and_plain_numbers():
    assert (errors.EXIT_OK, errors.EXIT_FAILURE, errors.EXIT_BAD_INPUT, errors.EXIT_INTERRUPTED) == (0, 1, 2, 130)
    assert errors.plain(np.float64(0.001)) == '0.001'
    assert errors.plain(np.array([1.0, -2.5])) == '[1.0, -2.5]'
    assert errors.plain(1e300) == '1e+300' and errors.plain(math.inf) == 'inf' and errors.plain(7) == '7'


def test_the_nodes_use_the_scenario_ranges():
    pytest.importorskip('rclpy')
    from geonn_ros.nodes import common
    assert common._FLOAT_RANGES is FLOAT_RANGES and common._INT_RANGES is INT_RANGES
    from geonn_ros import replay, verify
    from geonn_ros.nodes import common as c
    assert verify.EXIT_BAD_INPUT == replay.EXIT_BAD_INPUT == c.EXIT_BAD_INPUT == errors.EXIT_BAD_INPUT


def test_range_table_names_scenario_keys_and_holds_the_paper():
    assert set(FLOAT_RANGES) <= SCENARIO_KEYS and set(INT_RANGES) - {'agents'} <= SCENARIO_KEYS
    params = read_params_file(PAPER)
    for key, (lo, hi) in {**FLOAT_RANGES, **INT_RANGES}.items():
        if key in params:
            assert lo <= params[key] <= hi, key
    assert INT_RANGES['agents'] == (1, MAX_AGENTS)


@pytest.mark.parametrize('key', sorted(FLOAT_RANGES))
def test_each_range_end_is_enforced(key):
    lo, hi = FLOAT_RANGES[key]
    params = read_params_file(PAPER)
    if key not in params:
        params[key] = lo
    for bad in (lo - max(abs(lo), 1e-3), hi * 2):
        p = dict(params, **{key: bad})
        with pytest.raises(ConfigError, match=f'`{key}`'):
            scenario_from_params(p, 'f.yaml')


def test_every_key_of_the_paper_is_known_and_a_typo_is_not():
    params = read_params_file(PAPER)
    check_known_keys(params, PAPER)
    assert {k.split('.', 1)[1] for k in params if k.startswith('agent_1.')} == AGENT_KEYS
    with pytest.raises(ConfigError, match=r'unknown parameter `plant\.inertia_bse` \(did you mean '
                                          r'`plant\.inertia_base`\?\)'):
        check_known_keys({**params, 'plant.inertia_bse': [1, 1, 1, 1]}, 'f.yaml')
    with pytest.raises(ConfigError, match='unknown parameter `zzz`$'):  # nothing close: no suggestion
        check_known_keys({**params, 'zzz': 1}, 'f.yaml')
    check_known_keys({**params, 'extends': 'base.yaml'}, 'f.yaml')     # the base-file key (scenario loader)


def test_agent_lookup_is_by_id():
    sc = load_scenario(PAPER).generated(50)
    assert [sc.agent(i).id for i in (50, 1, 17)] == [50, 1, 17]
    with pytest.raises(ConfigError, match='agent id 51'):
        sc.agent(51)


def _literals(tree):
    """(line, text) of every string constant that is not a docstring, f-string parts included."""
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docstrings.add(id(first.value))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            yield node.lineno, node.value


GRAPH_NAME = re.compile(r'^/(agent_|leader/|plant/|clock$|diagnostics$)')


def test_topic_names_and_exit_codes_are_written_down_once():
    """No module but topics.py spells a graph topic name; no module but errors.py binds an EXIT_*
    name to a number (the others import them: recording, verify, report, replay, the nodes)."""
    root = Path(__file__).resolve().parents[1]
    names, codes = [], []
    for pkg in ('geonn_ros', 'msg_adapters'):
        for path in sorted((root / pkg).rglob('*.py')):
            rel = path.relative_to(root).as_posix()
            tree = ast.parse(path.read_text(), rel)
            if rel != 'geonn_ros/topics.py':
                names += [f'{rel}:{line} {text!r}' for line, text in _literals(tree) if GRAPH_NAME.match(text)]
            if rel != 'geonn_ros/errors.py':
                for node in ast.walk(tree):
                    if isinstance(node, ast.Assign) and isinstance(node.value, (ast.Constant, ast.Tuple)):
                        targets = [t for tgt in node.targets
                                   for t in (tgt.elts if isinstance(tgt, ast.Tuple) else [tgt])]
                        codes += [f'{rel}:{node.lineno} {t.id}' for t in targets
                                  if isinstance(t, ast.Name) and t.id.startswith('EXIT_')]
    assert not names, 'topic names outside geonn_ros/topics.py: ' + '; '.join(names)
    assert not codes, 'exit codes outside geonn_ros/errors.py: ' + '; '.join(codes)


def test_recording_and_lockstep_take_the_shared_definitions():
    from geonn_ros import lockstep, recording
    assert (recording.EXIT_OK, recording.EXIT_FAILURE, recording.EXIT_BAD_INPUT) == \
        (errors.EXIT_OK, errors.EXIT_FAILURE, errors.EXIT_BAD_INPUT)
    assert recording.LEADER_TOPICS is topics.LEADER_TOPICS and recording.CLOCK_TOPIC is topics.CLOCK
    assert lockstep.MONITOR_LAYOUT is topics.MONITOR_LAYOUT
    vectors = ('t', 'xi_tilde[6]', 'xi_star[6]')
    assert lockstep.MONITOR_KEYS == tuple(f for f in topics.MONITOR_LAYOUT if f not in vectors)


def test_sim_json_has_the_documented_keys():
    """`geonn-ros sim --json` prints at least the documented schema (summary.SUMMARY_KEYS, AGENT_SUMMARY_KEYS)."""
    import json
    import subprocess
    import sys

    from geonn_ros.summary import AGENT_SUMMARY_KEYS, SUMMARY_KEYS
    config = Path(__file__).resolve().parents[1] / 'config' / 'paper.yaml'
    r = subprocess.run([sys.executable, '-m', 'geonn_ros.cli', 'sim', '--config', str(config),
                        '--duration', '0.05', '--json', '--quiet'], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(SUMMARY_KEYS) <= set(out), set(SUMMARY_KEYS) - set(out)
    for agent in out['agents']:
        assert set(AGENT_SUMMARY_KEYS) <= set(agent), set(AGENT_SUMMARY_KEYS) - set(agent)
