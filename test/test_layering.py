"""The package's import graph: no cycles, and every import points down the layer order.

Every ``import`` / ``from ... import`` in the package counts, at module level and inside functions
(a function-level import hides a cycle from Python at load time, not from the design). Run this
file as a script to print the graph: ``python test/test_layering.py``.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ('geonn_ros', 'msg_adapters')

#: lowest first; a module may import its own layer or a lower one. A module is in the layer of
#: its longest listed prefix (``geonn_ros.bag`` also covers a ``geonn_ros.bag`` package).
LAYERS = (
    ('base', ('geonn_ros', 'geonn_ros.errors', 'geonn_ros.topics', 'geonn_ros.backend', 'geonn_ros.progress',
              'geonn_ros.summary', 'geonn_ros.dds', 'geonn_ros.bringup')),
    ('groups', ('geonn_ros.groups',)),
    ('math', ('geonn_ros.fast', 'geonn_ros.error_functions', 'geonn_ros.model', 'geonn_ros.controller',
              'geonn_ros.robust', 'geonn_ros.adaptive', 'geonn_ros.metrics', 'geonn_ros.realism')),
    ('scenario', ('geonn_ros.scenario', 'geonn_ros.sim')),
    ('lockstep', ('geonn_ros.lockstep', 'geonn_ros.kernels', 'geonn_ros.viz')),   # what the nodes decide, without
    # ROS; the kernel cache; what the viz node draws and the recorder's /tf holds
    ('io', ('msg_adapters', 'geonn_ros.bag', 'geonn_ros.ros', 'geonn_ros.recording')),
    ('nodes', ('geonn_ros.nodes', 'geonn_ros.ros.graph_watch')),   # graph_watch: run's own node
    ('tools', ('geonn_ros.run', 'geonn_ros.verify', 'geonn_ros.report', 'geonn_ros.replay')),
    ('cli', ('geonn_ros.cli',)),
)


def modules(root: Path = ROOT) -> dict[str, tuple[Path, bool]]:
    """Module name -> (file, is a package __init__)."""
    out = {}
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob('*.py')):
            parts = list(p.relative_to(root).with_suffix('').parts)
            is_pkg = parts[-1] == '__init__'
            out['.'.join(parts[:-1] if is_pkg else parts)] = (p, is_pkg)
    return out


def import_graph(root: Path = ROOT) -> dict[str, list[str]]:
    """Module -> the package modules it imports anywhere in its body (sorted)."""
    mods = modules(root)
    graph = {}
    for name, (path, is_pkg) in mods.items():
        deps = set()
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
        graph[name] = sorted(d for d in deps if d in mods and d != name)
    return graph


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
    best = None
    for rank, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + '.')) and (best is None or len(p) > len(best[1])):
                best = (rank, p)
    return None if best is None else best[0]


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


def test_every_module_has_a_layer():
    missing = [m for m in import_graph() if layer_of(m) is None]
    assert not missing, f'add these modules to LAYERS in {Path(__file__).name}: {missing}'


def test_imports_point_down_the_layers():
    up = [f'{m} ({LAYERS[layer_of(m)][0]}) imports {d} ({LAYERS[layer_of(d)][0]})'
          for m, deps in import_graph().items() for d in deps
          if layer_of(m) is not None and layer_of(d) is not None and layer_of(d) > layer_of(m)]
    assert not up, '; '.join(up)


def test_nothing_imports_the_cli():
    users = [m for m, deps in import_graph().items() if 'geonn_ros.cli' in deps]
    assert users == []


def main() -> int:
    g = import_graph()
    for m in sorted(g, key=lambda m: (layer_of(m) if layer_of(m) is not None else -1, m)):
        layer = LAYERS[layer_of(m)][0] if layer_of(m) is not None else '?'
        print(f'[{layer:8}] {m} -> {", ".join(g[m]) or "-"}')
    found = cycles(g)
    print('cycles: ' + ('; '.join(' <-> '.join(c) for c in found) if found else 'none'))
    return 1 if found else 0


if __name__ == '__main__':
    sys.exit(main())
