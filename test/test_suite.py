"""The test suite's own rules: markers are set in one place, and nothing waits a fixed time for a condition.

- ``graph`` / ``slow`` / ``unit`` come from conftest.py's sets only (a module by its stem, one test of
  a unit module as ``module::function``); no module marks itself (``pytestmark``, a decorator). A
  module that starts processes or an rclpy context is in GRAPH_MODULES, unless each such test is in
  GRAPH_TESTS.
- ``time.sleep`` only inside a loop: a poll that sleeps briefly between checks of its condition. A
  bare sleep that assumes something happened in the meantime is a race on a loaded machine.
- Under pytest-xdist each worker leases a ROS domain of its own (two graphs in one domain refuse
  each other's nodes); with a caller's ROS_DOMAIN_ID, graph tests on several workers stop with one line.
"""
from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import conftest

TEST = Path(__file__).resolve().parent
SELECTION_MARKERS = {'graph', 'slow', 'unit'}
#: what makes a test a graph test: a DDS participant in this process, node processes, the graph probe
GRAPH_SIGNS = ('rclpy.init(', 'ProcessGroup(', 'graph_support', 'private_node(', 'probe')


def _modules():
    for path in sorted(TEST.glob('test_*.py')):
        tree = ast.parse(path.read_text(), path.name)
        for node in ast.walk(tree):
            for child in ast.iter_child_nodes(node):
                child.parent = node
        yield path, tree


def _tests(tree):
    return {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name.startswith('test_')}


def test_markers_come_from_conftest_only():
    found = []
    for path, tree in _modules():
        for n in ast.walk(tree):
            if isinstance(n, ast.Attribute) and n.attr in SELECTION_MARKERS and isinstance(n.value, ast.Attribute) \
                    and n.value.attr == 'mark':
                found.append(f'{path.name}:{n.lineno} pytest.mark.{n.attr}')
            elif isinstance(n, ast.Name) and n.id == 'pytestmark' and isinstance(n.ctx, ast.Store):
                text = ast.get_source_segment(path.read_text(), n.parent) or ''
                if any(f'mark.{m}' in text for m in SELECTION_MARKERS):
                    found.append(f'{path.name}:{n.lineno} pytestmark')
    assert not found, 'mark in test/conftest.py (GRAPH_*/SLOW_* sets) instead: ' + '; '.join(found)


def test_every_conftest_entry_names_a_test():
    modules = {path.stem: _tests(tree) for path, tree in _modules()}
    bad = []
    for entry in conftest.GRAPH_MODULES | conftest.SLOW_MODULES:
        bad += [entry] if entry not in modules else []
    for entry in conftest.GRAPH_TESTS | conftest.SLOW_TESTS:
        module, _, function = entry.partition('::')
        bad += [entry] if function not in modules.get(module, {}) else []
    assert not bad, f'no such test module or test: {sorted(bad)}'


def test_a_test_that_starts_processes_or_rclpy_is_graph():
    unmarked = []
    for path, tree in _modules():
        if path.stem in conftest.GRAPH_MODULES:
            continue
        lines = path.read_text().splitlines()
        for name, fn in _tests(tree).items():
            body = '\n'.join(lines[fn.lineno - 1:fn.end_lineno])      # its lines (get_source_segment: 10x slower)
            if any(sign in body for sign in GRAPH_SIGNS) and f'{path.stem}::{name}' not in conftest.GRAPH_TESTS:
                unmarked.append(f'{path.stem}::{name}')
    assert not unmarked, f'add to conftest.GRAPH_TESTS (or the module to GRAPH_MODULES): {unmarked}'


def test_no_fixed_sleep_as_synchronization():
    bare = []
    for path, tree in _modules():
        for n in ast.walk(tree):
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == 'sleep' \
                    and isinstance(n.func.value, ast.Name) and n.func.value.id == 'time':
                up = n.parent
                while not isinstance(up, (ast.While, ast.For, ast.FunctionDef, ast.Module)):
                    up = up.parent
                if not isinstance(up, (ast.While, ast.For)):
                    bare.append(f'{path.name}:{n.lineno}')
    assert not bare, 'poll the condition instead of sleeping (a loop that checks it): ' + '; '.join(bare)


_WHERE_MODULE = """
import os
def test_where(worker_id):
    d = os.environ['ROS_DOMAIN_ID']
    open(os.path.join(os.environ['PROBE_OUT'], worker_id), 'w').write(d)
"""


def _xdist_session(tmp_path, name, env, *args):
    """pytest -n 2 on a copy of conftest.py and one module called ``name``: (result, {worker: domain}).
    The session is a fresh one even when this test runs in a worker (no PYTEST_XDIST_* inherited)."""
    tmp_path.mkdir(exist_ok=True)
    shutil.copy(TEST / 'conftest.py', tmp_path / 'conftest.py')
    (tmp_path / f'{name}.py').write_text(_WHERE_MODULE.replace('test_where', 'test_where_a') +
                                         _WHERE_MODULE.replace('test_where', 'test_where_b'))
    out = tmp_path / 'out'
    out.mkdir()
    r = subprocess.run([sys.executable, '-m', 'pytest', '-q', '-n', '2', '-p', 'no:cacheprovider', *args,
                        str(tmp_path)], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                       env={**{k: v for k, v in env.items() if not k.startswith('PYTEST_')}, 'PROBE_OUT': str(out)})
    return r, {p.name: p.read_text() for p in out.iterdir()}


def test_each_xdist_worker_leases_its_own_domain(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ('ROS_DOMAIN_ID', conftest.LEASE_ENV)}
    r, seen = _xdist_session(tmp_path, 'test_where', env)
    assert r.returncode == 0, r.stdout + r.stderr
    if len(seen) == 2:                          # both workers took a test (xdist may give one both)
        assert len(set(seen.values())) == 2, seen


def test_graph_tests_on_workers_in_a_callers_domain_stop_with_one_line(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != conftest.LEASE_ENV}
    r, seen = _xdist_session(tmp_path, 'test_graph', {**env, 'ROS_DOMAIN_ID': '77'})
    assert r.returncode == 4 and not seen, r.stdout + r.stderr                # a usage error, nothing ran
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if 'ROS_DOMAIN_ID=77 would be shared' in ln]
    assert len(lines) == 1 and 'unset it' in lines[0], r.stdout + r.stderr
    r, seen = _xdist_session(tmp_path / 'unit', 'test_where', {**env, 'ROS_DOMAIN_ID': '77'}, '-m', 'not graph')
    assert r.returncode == 0 and set(seen.values()) == {'77'}, r.stdout + r.stderr   # no graph: the caller's domain
