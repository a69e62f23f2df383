"""The kernel cache: `geonn-ros compile` leaves no kernel out of numba's cache, and `--check` finds
a cold one (in a cache directory of the test's own, so the session's cache is untouched)."""
from __future__ import annotations

import os
import subprocess
import sys

from geonn_ros import backend, kernels

CLI = [sys.executable, '-m', 'geonn_ros.cli', 'compile']


def test_every_kernel_module_is_listed():
    """A module that defines kernels but is not in KERNEL_MODULES would escape compile and the check."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    users = set()
    for base, _, files in os.walk(os.path.join(root, 'geonn_ros')):
        for f in files:
            if f.endswith('.py') and f != 'backend.py':
                text = open(os.path.join(base, f)).read()
                if '@njit' in text or '@backend.njit' in text:
                    rel = os.path.relpath(os.path.join(base, f[:-3]), root).replace(os.sep, '.')
                    users.add(rel)
    assert users == set(kernels.KERNEL_MODULES)
    if backend.HAVE_NUMBA:
        assert len(kernels.dispatchers()) == len(kernels.dispatchers(True)) + len(kernels.dispatchers(False)) > 30


def test_compile_fills_an_empty_cache_and_check_sees_it(tmp_path):
    env = {**os.environ, 'NUMBA_CACHE_DIR': str(tmp_path / 'cache')}
    env.pop('GEONN_ROS_BACKEND', None)
    env.pop('GEONN_ROS_PARALLEL', None)                # the prange drivers are compiled too (checked below)
    before = subprocess.run(CLI + ['--check'], env=env, capture_output=True, text=True, timeout=120)
    assert before.returncode == 1, before.stderr
    assert 'geonn_ros.fast.nn_step_serial' in before.stdout.split(), before.stdout
    done = subprocess.run(CLI + ['--quiet'], env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    assert 'Traceback' not in done.stderr and 'compiling kernels (first run only)' not in done.stderr
    after = subprocess.run(CLI + ['--check'], env=env, capture_output=True, text=True, timeout=120)
    assert (after.returncode, after.stdout) == (0, ''), after.stdout   # every kernel, the prange drivers too
    again = subprocess.run(CLI, env=env, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and 'already' in again.stderr, again.stderr


def test_the_cache_is_keyed_on_every_kernel_source():
    """numba keys a kernel's cache on its own file only; the package keys the cache directory on all
    the kernel sources, so a changed helper in fast.py also recompiles adaptive.py's kernels."""
    mods = {m.split('.', 1)[1].replace('.', os.sep) + '.py' for m in kernels.KERNEL_MODULES}
    assert set(backend.KERNEL_SOURCES) == mods | {'backend.py'}
    assert os.path.basename(backend.CACHE_DIR) == backend.CACHE_PREFIX + backend.sources_digest()
    if backend.HAVE_NUMBA:
        paths = {d._cache._cache_path for d in kernels.dispatchers().values()}
        assert paths and all(p.startswith(backend.CACHE_DIR + os.sep) for p in paths), paths


def test_a_changed_source_gives_another_digest(tmp_path, monkeypatch):
    for rel in backend.KERNEL_SOURCES:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        with open(os.path.join(backend._ROOT, rel), 'rb') as f:
            (tmp_path / rel).write_bytes(f.read())
    monkeypatch.setattr(backend, '_ROOT', str(tmp_path))
    same = backend.sources_digest()
    (tmp_path / 'fast.py').write_bytes((tmp_path / 'fast.py').read_bytes() + b'\n# changed\n')
    assert same == os.path.basename(backend.CACHE_DIR)[len(backend.CACHE_PREFIX):]
    assert backend.sources_digest() != same


def test_prune_removes_the_caches_of_other_sources_only(tmp_path, monkeypatch):
    pkg = tmp_path / 'geonn_ros'
    (pkg / '__pycache__').mkdir(parents=True)
    (pkg / 'groups' / '__pycache__').mkdir(parents=True)
    current = pkg / '__pycache__' / (backend.CACHE_PREFIX + 'a' * 16)
    old = pkg / '__pycache__' / (backend.CACHE_PREFIX + 'b' * 16)
    for d in (current / 'x', old / 'x'):
        d.mkdir(parents=True)
        (d / 'fast.nn-1.py311.nbi').write_bytes(b'1' * 10)
        (d / 'fast.nn-1.py311.1.nbc').write_bytes(b'2' * 90)
    (pkg / '__pycache__' / 'fast.nn-1.py311.nbi').write_bytes(b'3' * 5)      # beside the source: the old scheme
    (pkg / 'groups' / '__pycache__' / 'se3.x-2.py311.nbc').write_bytes(b'4' * 5)
    (pkg / '__pycache__' / 'fast.cpython-311.pyc').write_bytes(b'5')          # not numba's: kept
    monkeypatch.setattr(backend, '_ROOT', str(pkg))
    monkeypatch.setattr(backend, 'CACHE_DIR', str(current))
    assert kernels.prune_caches() == (4, 110)
    assert not old.exists() and (current / 'x' / 'fast.nn-1.py311.nbi').exists()
    assert (pkg / '__pycache__' / 'fast.cpython-311.pyc').exists()
    assert kernels.prune_caches() == (0, 0)


def test_prune_leaves_a_shared_numba_cache_dir_alone(tmp_path, monkeypatch):
    """Under a NUMBA_CACHE_DIR (other checkouts may share it) the caches of other digests stay."""
    shared = tmp_path / 'shared'
    other = shared / (backend.CACHE_PREFIX + 'c' * 16)
    other.mkdir(parents=True)
    (other / 'fast.nn-1.py311.nbi').write_bytes(b'1')
    pkg = tmp_path / 'geonn_ros'
    (pkg / '__pycache__').mkdir(parents=True)
    monkeypatch.setattr(backend, '_ROOT', str(pkg))
    monkeypatch.setattr(backend, 'CACHE_DIR', str(shared / (backend.CACHE_PREFIX + 'a' * 16)))
    assert kernels.prune_caches() == (0, 0) and (other / 'fast.nn-1.py311.nbi').exists()
