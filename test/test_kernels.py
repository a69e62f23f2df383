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
