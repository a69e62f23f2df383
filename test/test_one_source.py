"""One source for each fact: topic names, row layouts, exit codes, parameter ranges and keys."""
import ast
import functools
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
    assert len(set(topics.agent_topics(1)) | set(topics.agent_topics(2))) == 12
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
    names, codes = [], []
    for rel, tree in _package_trees():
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

    from support import in_process

    from geonn_ros.summary import AGENT_SUMMARY_KEYS, SUMMARY_KEYS
    config = Path(__file__).resolve().parents[1] / 'config' / 'paper.yaml'
    r = in_process(['sim', '--config', str(config), '--duration', '0.05', '--json', '--quiet'])
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(SUMMARY_KEYS) <= set(out), set(SUMMARY_KEYS) - set(out)
    for agent in out['agents']:
        assert set(AGENT_SUMMARY_KEYS) <= set(agent), set(AGENT_SUMMARY_KEYS) - set(agent)



def _with_parents(tree):
    for node in ast.walk(tree):
        for child in ast.iter_child_nodes(node):
            child.parent = node
    return tree


@functools.cache
def _package_trees() -> tuple:
    """(relative path, AST with ``parent`` links) of every module of geonn_ros and msg_adapters, parsed
    once for every check of this module (they only read the trees)."""
    root = Path(__file__).resolve().parents[1]
    rels = [path.relative_to(root).as_posix() for pkg in ('geonn_ros', 'msg_adapters')
            for path in sorted((root / pkg).rglob('*.py'))]
    return tuple((rel, _with_parents(ast.parse((root / rel).read_text(), rel))) for rel in rels)


def _number(node, value) -> bool:
    return (isinstance(node, ast.Constant) and not isinstance(node.value, bool)
            and isinstance(node.value, (int, float)) and node.value == value)


def ns_per_s_outside_units(trees) -> list[str]:
    """1e9 / 1_000_000_000 anywhere but units.py, except as a bound in a (lo, hi) range tuple."""
    return [f'{rel}:{n.lineno}' for rel, tree in trees if rel != 'geonn_ros/units.py' for n in ast.walk(tree)
            if _number(n, 1_000_000_000) and not isinstance(n.parent, ast.Tuple)]


def option_names_outside_scenario(trees, names) -> list[str]:
    return [f'{rel}:{line} {text!r}' for rel, tree in trees if rel != 'geonn_ros/scenario.py'
            for line, text in _literals(tree) if text in names]


LEVELS = ('OK', 'WARN', 'ERROR', 'STALE')


def levels_outside_topics(trees) -> list[str]:
    """A level bound outside topics.py, or spelled as a number: an event tuple's first item, a
    ``level`` default, a ``level`` compared with a number."""
    found = []
    for rel, tree in trees:
        for n in ast.walk(tree):
            if isinstance(n, ast.Name) and n.id in LEVELS and isinstance(n.ctx, ast.Store) \
                    and rel != 'geonn_ros/topics.py':
                found.append(f'{rel}:{n.lineno} binds {n.id}')
            elif isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == 'append' \
                    and isinstance(n.func.value, ast.Attribute) and n.func.value.attr == 'events' and n.args \
                    and isinstance(n.args[0], ast.Tuple) and isinstance(n.args[0].elts[0], ast.Constant):
                found.append(f'{rel}:{n.lineno} an event with level {n.args[0].elts[0].value!r}')
            elif isinstance(n, ast.arguments):
                named = n.posonlyargs + n.args
                for arg, default in zip(named[len(named) - len(n.defaults):], n.defaults):
                    if 'level' in arg.arg and isinstance(default, ast.Constant) and default.value is not None:
                        found.append(f'{rel}:{default.lineno} default {arg.arg}={default.value!r}')
            elif isinstance(n, ast.Compare) and isinstance(n.left, ast.Name) and 'level' in n.left.id \
                    and any(isinstance(c, ast.Constant) and isinstance(c.value, int) for c in n.comparators):
                found.append(f'{rel}:{n.lineno} {n.left.id} compared with a number')
    return found


def test_the_checkers_find_the_old_duplicates():
    """The scans below, on the code they were written against (each line once stood in the package)."""
    def tree(src):
        return [('geonn_ros/m.py', _with_parents(ast.parse(src)))]
    for src in ('NS = 1_000_000_000', 't = stamp / 1e9', 'sec, ns = divmod(t, 1_000_000_000)',
                'def f(tolerance_ns: int = 1_000_000_000): pass'):
        assert ns_per_s_outside_units(tree(src)) == ['geonn_ros/m.py:1'], src
    assert ns_per_s_outside_units(tree("R = {'nn.rho1': (0.0, 1e9)}")) == []          # a range bound
    assert option_names_outside_scenario(tree("CLI_OPTIONS = {'duration': '--duration'}"), ('--duration',)) != []
    assert option_names_outside_scenario(tree("h = 'use --duration S'"), ('--duration',)) == []
    for src in ('OK, WARN, ERROR = 0, 1, 2', "self.events.append((1, None, 'x'))",
                'def _log(self, key, text, level=1): pass', 'ok = level == 0'):
        assert len(levels_outside_topics(tree(src))) >= 1, src
    assert levels_outside_topics(tree("self.events.append((WARN, None, 'x'))")) == []


def test_nanoseconds_per_second_are_written_down_once():
    """units.py is the one place that says 1 s = 1e9 ns: no other module writes the number (as 1e9 or
    1_000_000_000) in arithmetic, a default, a name or a comparison. Only a (lo, hi) range tuple may
    hold 1e9 as a bound (scenario's parameter ranges)."""
    from geonn_ros import scenario, units
    assert units.NS_PER_S == 1_000_000_000 and type(units.NS_PER_S) is int
    assert units.NS_PER_S_FLOAT == 1e9 and type(units.NS_PER_S_FLOAT) is float
    assert scenario.NS_PER_S is units.NS_PER_S
    # why two: beyond 2**53 ns (system-clock stamps) int / int and float(int) / 1e9 can differ in the last bit
    stamp = 1_765_958_400_123_456_789
    assert stamp / units.NS_PER_S_FLOAT == float(stamp) / 1e9
    found = ns_per_s_outside_units(_package_trees())
    assert not found, 'nanoseconds per second outside geonn_ros/units.py (use NS_PER_S / NS_PER_S_FLOAT): ' + \
        '; '.join(found)


def test_cli_option_names_are_written_down_once():
    """scenario.OPTION_NAMES names the options that override scenario keys; the parsers of `sim` and `run`
    take their names from it, and the messages blaming an option use it (no second table)."""
    from geonn_ros import run
    from geonn_ros.cli import build_parser
    from geonn_ros.scenario import OPTION_NAMES
    assert not hasattr(run, 'CLI_OPTIONS')
    found = option_names_outside_scenario(_package_trees(), set(OPTION_NAMES.values()))
    assert not found, 'option names outside scenario.OPTION_NAMES: ' + '; '.join(found)
    sub = next(a for a in build_parser()._actions if a.dest == 'command').choices
    for command, keys in (('sim', OPTION_NAMES), ('run', ('duration', 'seed', 'dt'))):
        options = {s: a.dest for a in sub[command]._actions for s in a.option_strings}
        assert {OPTION_NAMES[k]: k for k in keys}.items() <= options.items(), command


def test_diagnostic_levels_are_written_down_once():
    """topics.OK/WARN/ERROR/STALE are the levels: no other module binds them, and none spells a level
    as a number."""
    assert (topics.OK, topics.WARN, topics.ERROR, topics.STALE) == (0, 1, 2, 3)
    assert topics.LEVEL_NAMES == {name: getattr(topics, name) for name in LEVELS}
    from geonn_ros import lockstep, realtime
    assert (lockstep.OK, lockstep.WARN, lockstep.ERROR) == (realtime.OK, realtime.WARN, topics.ERROR)
    found = levels_outside_topics(_package_trees())
    assert not found, 'diagnostic levels outside geonn_ros/topics.py: ' + '; '.join(found)


def test_diagnostic_levels_are_the_messages_levels():
    pytest.importorskip('diagnostic_msgs')
    from diagnostic_msgs.msg import DiagnosticStatus

    import msg_adapters as ma
    for name in LEVELS:
        assert getattr(DiagnosticStatus, name) == bytes([getattr(topics, name)]), name
        assert ma.monitor_to_diagnostic_status('n', 'h', name, '', {}).level == getattr(DiagnosticStatus, name)
