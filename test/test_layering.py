"""The package's import graph: no cycles, and every import points down the layer order.

Every ``import`` / ``from ... import`` in the package counts, at module level and inside functions
(a function-level import hides a cycle from Python at load time, not from the design). Run this
file as a script to print the graph: ``python test/test_layering.py``.
"""
from __future__ import annotations

import ast
import re
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ('geonn_ros', 'msg_adapters')

#: lowest first; a module may import its own layer or a lower one. Every module of PACKAGES is
#: listed by its full name in exactly one layer (a package by its own name: its ``__init__``), so a
#: new module fails test_every_module_has_exactly_one_layer until it is given its real layer.
LAYERS = (
    # the bottom: imports nothing of the project but other base modules
    ('base', ('geonn_ros', 'geonn_ros.errors', 'geonn_ros.topics', 'geonn_ros.units', 'geonn_ros.backend',
              'geonn_ros.progress', 'geonn_ros.summary', 'geonn_ros.signals', 'geonn_ros.exiting')),
    ('groups', ('geonn_ros.groups', 'geonn_ros.groups.base', 'geonn_ros.groups.so3', 'geonn_ros.groups.se3')),
    ('math', ('geonn_ros.fast', 'geonn_ros.error_functions', 'geonn_ros.model', 'geonn_ros.controller',
              'geonn_ros.robust', 'geonn_ros.adaptive', 'geonn_ros.metrics', 'geonn_ros.realism',
              'geonn_ros.faults')),
    ('scenario', ('geonn_ros.scenario', 'geonn_ros.sim', 'geonn_ros.batch', 'geonn_ros.retune')),
    # what the nodes and run decide, without ROS: lockstep, real time, bring-up; the kernel cache
    ('decisions', ('geonn_ros.lockstep', 'geonn_ros.realtime', 'geonn_ros.bringup', 'geonn_ros.kernels',
                   'geonn_ros.viz',     # viz: what the viz node draws and the recorder's /tf holds
                   'geonn_ros.budget',     # budget: can this machine hold a real-time run's rates
                   'geonn_ros.graph_spec')),   # graph_spec: a graph run, its nodes' parameters and argv
    # messages, recordings and rclpy's argv: the lowest layer that may import ROS (ROS_FREE_BELOW)
    ('io', ('msg_adapters', 'msg_adapters.cdr', 'geonn_ros.bag', 'geonn_ros.bag.common', 'geonn_ros.bag.definitions',
            'geonn_ros.bag.qos', 'geonn_ros.bag.reader', 'geonn_ros.bag.writer', 'geonn_ros.recording',
            'geonn_ros.dds', 'msg_adapters.viz', 'geonn_ros.live')),   # live: the Foxglove server, no ROS
    # processes and hosts (no ROS import: they set the ROS environment of their children). The `ros`
    # package spans two layers: its graph_watch is run's own rclpy node, built on nodes.common.
    ('process', ('geonn_ros.ros', 'geonn_ros.ros.launcher', 'geonn_ros.ros.netns', 'geonn_ros.ros.forkserver')),
    ('nodes', ('geonn_ros.nodes', 'geonn_ros.nodes.common', 'geonn_ros.nodes.leader', 'geonn_ros.nodes.agent',
               'geonn_ros.nodes.plant', 'geonn_ros.nodes.recorder', 'geonn_ros.nodes.viz',
               'geonn_ros.nodes.live', 'geonn_ros.nodes.container',
               'geonn_ros.ros.graph_watch', 'geonn_ros.ros.delivery')),
    ('tools', ('geonn_ros.verdict', 'geonn_ros.run', 'geonn_ros.run_cli',   # run: verdict, the run, its CLI
               'geonn_ros.verify', 'geonn_ros.report', 'geonn_ros.replay', 'geonn_ros.inject',
               'geonn_ros.animation')),
    ('cli', ('geonn_ros.cli', 'geonn_ros.entry')),   # entry: the console command, holds signals first
)
#: the layers below this one import no ROS package, not even inside a function (the math core,
#: the scenario and the nodes' decisions run and are tested without ROS)
ROS_FREE_BELOW = 'io'
#: top-level names of ROS packages (rclpy, message and rosidl packages)
ROS_PACKAGE = re.compile(r'^(rclpy|rcl_\w+|rosidl_\w+|rosbag2_\w+|rosgraph_msgs|builtin_interfaces|\w+_msgs|\w+_srvs)$')


def modules(root: Path = ROOT) -> dict[str, tuple[Path, bool]]:
    """Module name -> (file, is a package __init__)."""
    out = {}
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob('*.py')):
            parts = list(p.relative_to(root).with_suffix('').parts)
            is_pkg = parts[-1] == '__init__'
            out['.'.join(parts[:-1] if is_pkg else parts)] = (p, is_pkg)
    return out


def _imports(root: Path = ROOT) -> dict[str, tuple[set, set]]:
    """Module -> (the package modules, the top-level names of other packages) it imports anywhere in its body."""
    mods = modules(root)
    out = {}
    for name, (path, is_pkg) in mods.items():
        deps, external = set(), set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = name.split('.') if is_pkg else name.split('.')[:-1]
                    base = base[:len(base) - (node.level - 1)]
                    target = '.'.join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ''
                for a in node.names:                 # `from . import fast` imports the module geonn_ros.fast
                    sub = f'{target}.{a.name}'
                    deps.add(sub if sub in mods else target)
        external = {d.split('.')[0] for d in deps if d.split('.')[0] not in PACKAGES}
        out[name] = ({d for d in deps if d in mods and d != name}, external)
    return out


def import_graph(root: Path = ROOT) -> dict[str, list[str]]:
    """Module -> the package modules it imports anywhere in its body (sorted)."""
    return {name: sorted(deps) for name, (deps, _) in _imports(root).items()}


def cycles(graph: dict[str, list[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def layer_of(module: str):
    """The rank of the one layer that lists ``module`` (None if none does)."""
    ranks = [rank for rank, (_, names) in enumerate(LAYERS) if module in names]
    return ranks[0] if len(ranks) == 1 else None


def layer_problems(root: Path = ROOT) -> list[str]:
    """Modules in no layer or in several, and listed names that are no module."""
    mods = modules(root)
    listed = Counter(n for _, names in LAYERS for n in names)
    return ([f'{m}: in no layer' for m in sorted(mods) if m not in listed]
            + [f'{m}: in {c} layers' for m, c in sorted(listed.items()) if c > 1]
            + [f'{m}: listed, but there is no such module' for m in sorted(listed) if m not in mods])


def test_the_graph_sees_function_level_imports(tmp_path):
    """The checker itself: a cycle hidden in a function body is found."""
    pkg = tmp_path / 'geonn_ros'
    pkg.mkdir()
    (tmp_path / 'msg_adapters').mkdir()
    (pkg / '__init__.py').write_text('')
    (pkg / 'a.py').write_text('from . import b\n')
    (pkg / 'b.py').write_text('def f():\n    from .a import x\n    return x\n')
    g = import_graph(tmp_path)
    assert g['geonn_ros.a'] == ['geonn_ros.b'] and g['geonn_ros.b'] == ['geonn_ros.a']
    assert cycles(g) == [['geonn_ros.a', 'geonn_ros.b']]


def test_no_import_cycles():
    assert cycles(import_graph()) == []


def test_every_module_has_exactly_one_layer():
    problems = layer_problems()
    assert not problems, f'fix LAYERS in {Path(__file__).name}: ' + '; '.join(problems)


def test_a_new_module_fails_until_it_is_listed(tmp_path):
    """The checker itself: no prefix catches an undeclared module, a package's __init__ included."""
    for name in ('geonn_ros/groups/new_group.py', 'geonn_ros/newpkg/__init__.py', 'msg_adapters/extra.py'):
        tree = tmp_path / name.replace('/', '_')
        for m, (path, _) in modules().items():
            dest = tree / path.relative_to(ROOT)
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_text('')
        (tree / name).parent.mkdir(parents=True, exist_ok=True)
        (tree / name).write_text('')
        new = name.removesuffix('.py').removesuffix('/__init__').replace('/', '.')
        assert layer_problems(tree) == [f'{new}: in no layer'], name


def test_no_ros_import_below_the_io_layer():
    """The math core, the scenario and the decisions import no ROS package, even in a function."""
    floor = [n for n, _ in LAYERS].index(ROS_FREE_BELOW)
    bad = [f'{m} ({LAYERS[layer_of(m)][0]}) imports {", ".join(sorted(e for e in ext if ROS_PACKAGE.match(e)))}'
           for m, (_, ext) in _imports().items()
           if layer_of(m) is not None and layer_of(m) < floor and any(ROS_PACKAGE.match(e) for e in ext)]
    assert not bad, '; '.join(bad)
    users = {m for m, (_, ext) in _imports().items() if any(ROS_PACKAGE.match(e) for e in ext)}
    assert {'geonn_ros.dds', 'msg_adapters', 'geonn_ros.nodes.common'} <= users     # the pattern sees them


def test_imports_point_down_the_layers():
    up = [f'{m} ({LAYERS[layer_of(m)][0]}) imports {d} ({LAYERS[layer_of(d)][0]})'
          for m, deps in import_graph().items() for d in deps
          if layer_of(m) is not None and layer_of(d) is not None and layer_of(d) > layer_of(m)]
    assert not up, '; '.join(up)


def test_nothing_imports_the_cli():
    users = [m for m, deps in import_graph().items() if 'geonn_ros.cli' in deps]
    assert users == ['geonn_ros.entry']                 # the console command's thin front


def main() -> int:
    g = import_graph()
    for m in sorted(g, key=lambda m: (layer_of(m) if layer_of(m) is not None else -1, m)):
        layer = LAYERS[layer_of(m)][0] if layer_of(m) is not None else '?'
        print(f'[{layer:9}] {m} -> {", ".join(g[m]) or "-"}')
    found = cycles(g)
    print('cycles: ' + ('; '.join(' <-> '.join(c) for c in found) if found else 'none'))
    return 1 if found else 0


if __name__ == '__main__':
    sys.exit(main())
