"""The compiled kernels as a set: which there are, whether numba's on-disk cache holds them, and
compiling all of them once, in one process, before any node needs them.

numba compiles a kernel on its first call and (``cache=True``) writes the machine code to
``backend.CACHE_DIR`` (``__pycache__/geonn_ros-kernels-<digest of the kernel sources>``, or
under ``NUMBA_CACHE_DIR``); later processes load it in milliseconds. Five node processes that
each compile the same kernels at once on two cores took minutes (issue: bring-up gave up). So:
``geonn-ros compile`` (run by ``make setup``) calls every entry point a node, ``sim``,
``verify`` or ``report`` calls, with the argument types they call it with, and ``geonn-ros run``
does the same in its own process first when :func:`cold` finds a kernel missing from the cache
(sources changed, another Python, a new install), so node processes only ever load.

Pure core (no ROS import): the message-adapter paths are reached through the group functions
msg_adapters calls (:func:`geonn_ros.groups.so3.quat_from_rot`, ``rot_from_quat_checked``).
"""
from __future__ import annotations

import os
import shutil
import sys
import time
from dataclasses import replace

import numpy as np

from . import backend

#: the modules that define compiled kernels (backend.njit / njit_parallel)
KERNEL_MODULES = ('geonn_ros.fast', 'geonn_ros.robust', 'geonn_ros.adaptive', 'geonn_ros.groups.se3',
                  'geonn_ros.groups.so3')


def dispatchers(parallel: bool | None = None) -> dict[str, object]:
    """'module.name' -> numba dispatcher of every kernel of :data:`KERNEL_MODULES` (empty without
    numba). ``parallel`` True / False: only the prange (thread-parallel) ones / only the serial ones."""
    if not backend.HAVE_NUMBA:
        return {}
    import importlib

    from numba.core.registry import CPUDispatcher
    out = {}
    for name in KERNEL_MODULES:
        mod = importlib.import_module(name)
        for attr, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher) and obj.__module__ == name:
                if parallel is None or bool(obj.targetoptions.get('parallel')) == parallel:
                    out[f'{name}.{attr}'] = obj
    return out


def cold(parallel: bool = False) -> list[str]:
    """The kernels a graph needs (the serial ones; ``parallel`` adds the >= 16-agent drivers)
    that numba's cache does not hold: empty means every node only loads. Empty on the numpy backend."""
    if backend.DEFAULT != 'numba':
        return []
    parallel = parallel and backend.PARALLEL_MIN_AGENTS < (1 << 62)     # GEONN_ROS_PARALLEL=0: never called
    return [n for n, d in dispatchers(None if parallel else False).items() if not backend.cached(d)]


def _warm_paths(parallel: bool):
    """(label, thunk) for every path that calls kernels, with the types its callers use."""
    from .groups.so3 import quat_from_rot, rot_from_quat_checked
    from .lockstep import AgentCore
    from .model import step_rkmk4
    from .scenario import load_scenario, packaged_config
    from .sim import Plant, simulate
    sc = load_scenario(packaged_config('paper.yaml'))
    short = sc.with_overrides(duration=3 * sc.dt)          # three steps: every kernel of a step, once
    robust = short.replace(nn=replace(short.nn, variant='robust'))
    adaptive = short.replace(nn=replace(short.nn, variant='adaptive'))
    realistic = load_scenario(packaged_config('realism.yaml')).with_overrides(duration=3 * sc.dt)
    first = sc.agent_ids[0]

    def messages():                                          # msg_adapters' conversions of one message
        q = quat_from_rot(np.eye(3))
        rot_from_quat_checked(q)

    def plant_node():                                        # the real-time plant's variable substep
        p = Plant(sc)
        step_rkmk4(p.model, 0.0, 1e-3, p.g, p.xi, np.zeros((len(p.ids), 6)), 1)

    paths = [('sim nn (paper)', lambda: simulate(short, 'nn')),
             ('sim nn (robust)', lambda: simulate(robust, 'nn')),
             ('sim nn (adaptive)', lambda: simulate(adaptive, 'nn')),
             ('sim nn (robust, plant realism)', lambda: simulate(realistic, 'nn')),
             ('sim pd', lambda: simulate(short, 'pd')),
             ('sim oracle', lambda: simulate(short, 'oracle')),
             ('agent nn (paper)', lambda: AgentCore.warm_up(short, 'nn', first)),
             ('agent nn (robust)', lambda: AgentCore.warm_up(robust, 'nn', first)),
             ('agent nn (adaptive)', lambda: AgentCore.warm_up(adaptive, 'nn', first)),
             ('agent pd', lambda: AgentCore.warm_up(short, 'pd', first)),
             ('plant', plant_node),
             ('messages', messages)]
    if parallel:
        big = short.generated(backend.PARALLEL_MIN_AGENTS)
        big_robust = robust.generated(backend.PARALLEL_MIN_AGENTS)
        big_adaptive = adaptive.generated(backend.PARALLEL_MIN_AGENTS)
        paths += [('sim nn, 16+ agents (paper)', lambda: simulate(big, 'nn')),
                  ('sim nn, 16+ agents (robust)', lambda: simulate(big_robust, 'nn')),
                  ('sim nn, 16+ agents (adaptive)', lambda: simulate(big_adaptive, 'nn'))]
    return paths


#: the paths of :func:`_warm_paths` a node process takes (the fork server loads these before it forks)
NODE_PATHS = ('agent ', 'plant', 'messages')


def warm_nodes() -> None:
    """Call the kernels a node calls (loading them from the cache, compiling them when cold): what
    ``ros.forkserver`` does once so that no forked node makes numba's first call itself."""
    if backend.DEFAULT != 'numba':
        return
    for label, thunk in _warm_paths(False):
        if label.startswith(NODE_PATHS):
            thunk()


def compile_all(parallel: bool = True, progress=None) -> dict[str, float]:
    """Call every kernel entry point once so numba compiles (or loads) and caches it; label ->
    wall seconds. ``progress(label, i, n)`` before each path. Nothing to do on the numpy backend."""
    if backend.DEFAULT != 'numba':
        return {}
    times = {}
    backend._announced = True          # the caller says what happens; no 'first run only' line from the kernels
    paths = _warm_paths(parallel and backend.PARALLEL_MIN_AGENTS < (1 << 62))
    for i, (label, thunk) in enumerate(paths):
        if progress is not None:
            progress(label, i, len(paths))
        t0 = time.perf_counter()
        thunk()
        times[label] = time.perf_counter() - t0
    return times


def ensure_compiled(what: str = 'geonn-ros', parallel: bool = False, stream=None) -> float | None:
    """Compile the cold kernels in this process (one progress line on ``stream``), or do nothing
    when the cache holds them all. Wall seconds spent, or None when nothing was cold."""
    missing = cold(parallel)
    if not missing:
        return None
    stream = stream or sys.stderr
    t0 = time.perf_counter()
    print(f'{what}: compiling {len(missing)} kernels into numba\'s cache (once per install; '
          'nodes then only load them) ...', file=stream, flush=True)
    compile_all(parallel)
    wall = time.perf_counter() - t0
    left = cold(parallel)
    if left:                           # a cache dir that cannot be written: every process compiles
        print(f'{what}: warning: numba could not cache {len(left)} kernels ({left[0]}, ...): every node '
              'process will compile them itself; set NUMBA_CACHE_DIR to a writable directory',
              file=stream, flush=True)
    else:
        print(f'{what}: kernels compiled in {wall:.0f} s', file=stream, flush=True)
    return wall


def prune_caches() -> tuple[int, int]:
    """Remove the kernel caches of other sources: the sibling ``geonn_ros-kernels-*`` directories of
    backend.CACHE_DIR when it is the package's own ``__pycache__`` (a NUMBA_CACHE_DIR may be shared by
    other checkouts: left alone), and the ``*.nbi`` / ``*.nbc`` files numba wrote beside the sources
    before the cache was keyed on them (``__pycache__`` of the package and of ``groups``). (files,
    bytes) removed."""
    files = size = 0

    def gone(path):
        nonlocal files, size
        try:
            size += os.path.getsize(path)
            os.remove(path)
            files += 1
        except OSError:
            pass
    root = os.path.dirname(backend.CACHE_DIR)
    current = os.path.basename(backend.CACHE_DIR)
    own = os.path.abspath(root) == os.path.abspath(os.path.join(backend._ROOT, '__pycache__'))
    for name in (os.listdir(root) if own and os.path.isdir(root) else ()):
        path = os.path.join(root, name)
        if name.startswith(backend.CACHE_PREFIX) and name != current and os.path.isdir(path):
            for base, _dirs, names in os.walk(path):
                for f in names:
                    gone(os.path.join(base, f))
            shutil.rmtree(path, ignore_errors=True)
    for pkg in (backend._ROOT, os.path.join(backend._ROOT, 'groups')):
        cache = os.path.join(pkg, '__pycache__')
        for name in (os.listdir(cache) if os.path.isdir(cache) else ()):
            if name.endswith(('.nbi', '.nbc')):
                gone(os.path.join(cache, name))
    return files, size


# --- `geonn-ros compile` ----------------------------------------------------------------------

def add_arguments(sub):
    p = sub.add_parser('compile', help='compile every kernel into numba\'s cache (make setup runs it)',
                       description='Compile every numba kernel once into numba\'s on-disk cache, so that node '
                                   'processes only load them. `make setup` runs it; `geonn-ros run` does it '
                                   'itself when the cache is cold.')
    p.add_argument('--check', action='store_true', help='compile nothing: list the kernels the cache does not '
                   'hold, exit 1 if there are any')
    p.add_argument('--serial-only', action='store_true', help='skip the thread-parallel drivers (teams of '
                   f'{backend.PARALLEL_MIN_AGENTS}+ agents in sim)')
    p.add_argument('--force', action='store_true', help='call every kernel even when the cache holds them all')
    p.add_argument('--quiet', action='store_true', help='no progress lines')
    p.set_defaults(func=cmd_compile)


def cmd_compile(args):
    from .errors import EXIT_FAILURE, EXIT_OK
    parallel = not args.serial_only
    if backend.DEFAULT != 'numba':
        print(f'geonn-ros compile: nothing to compile (backend {backend.DEFAULT})', file=sys.stderr)
        return EXIT_OK
    if args.check:
        missing = cold(parallel)
        for name in missing:
            print(name)
        return EXIT_FAILURE if missing else EXIT_OK
    pruned, pruned_bytes = prune_caches()
    if pruned and not args.quiet:
        print(f'geonn-ros compile: removed {pruned} cache files of other kernel sources '
              f'({pruned_bytes / 1e6:.0f} MB)', file=sys.stderr)
    before = set(cold(parallel))
    if not before and not args.force:
        if not args.quiet:
            print('geonn-ros compile: every kernel is in numba\'s cache already (--force: load them all anyway)',
                  file=sys.stderr)
        return EXIT_OK
    t0 = time.perf_counter()

    def progress(label, i, n):
        if not args.quiet:
            print(f'geonn-ros compile: [{i + 1}/{n}] {label} ({time.perf_counter() - t0:.0f} s)',
                  file=sys.stderr, flush=True)
    times = compile_all(parallel, progress)
    left = cold(parallel)
    wall = time.perf_counter() - t0
    if not args.quiet:
        slow = ', '.join(f'{k} {v:.1f} s' for k, v in sorted(times.items(), key=lambda kv: -kv[1])[:3])
        print(f'geonn-ros compile: {len(before)} of {len(dispatchers(None if parallel else False))} kernels '
              f'compiled, the rest loaded; {wall:.1f} s (slowest: {slow})', file=sys.stderr)
    if left:
        print(f'geonn-ros compile: error: numba did not cache {", ".join(left)}; is the package directory '
              'writable? (else set NUMBA_CACHE_DIR)', file=sys.stderr)
        return EXIT_FAILURE
    return EXIT_OK
