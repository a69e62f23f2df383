"""The one place that decides which backend evaluates the math: compiled (numba) or numpy.

numba is a regular dependency: the compiled kernels (fast.py and the small twins next to their
numpy formulas in groups/) are the product, the numpy code is the reference they are tested
against. ``GEONN_ROS_BACKEND=numpy`` selects the reference for a whole process;
``backend='numpy'`` / ``'numba'`` does so for one call. Every module asks :func:`compiled`.
This module imports nothing of the project (it is the bottom of the layering).
"""
from __future__ import annotations

import hashlib
import os
import sys
import warnings

try:                                   # pragma: no cover - depends on the install
    import numba
    from numba.core.errors import NumbaPerformanceWarning
    warnings.filterwarnings('ignore', category=NumbaPerformanceWarning)   # 3x3 products on views
except ImportError:                    # pragma: no cover
    numba = None

_ROOT = os.path.dirname(os.path.abspath(__file__))
#: the sources of every compiled kernel and of the helpers they call (kernels.KERNEL_MODULES) and of
#: the decorators below. numba keys a kernel's cache on its own file only: a kernel of adaptive.py
#: kept the machine code of fast.py helpers that had changed since it was cached (seen on
#: 2026-12-17; those helpers gave the same numbers). So the cache directory is keyed on them all.
KERNEL_SOURCES = ('backend.py', 'fast.py', 'robust.py', 'adaptive.py', os.path.join('groups', 'se3.py'),
                  os.path.join('groups', 'so3.py'))
#: the cache directories of this package's kernels: CACHE_PREFIX + the sources' digest, under the
#: user's NUMBA_CACHE_DIR or else this package's __pycache__ (kernels.prune_caches removes old ones)
CACHE_PREFIX = 'geonn_ros-kernels-'


def sources_digest() -> str:
    """16 hex digits of the SHA-256 of KERNEL_SOURCES' bytes, in order."""
    h = hashlib.sha256()
    for rel in KERNEL_SOURCES:
        with open(os.path.join(_ROOT, rel), 'rb') as f:
            h.update(f.read())
    return h.hexdigest()[:16]


def cache_root() -> str:
    """Where the kernel cache directories live: NUMBA_CACHE_DIR if the user set one, else __pycache__."""
    return os.environ.get('NUMBA_CACHE_DIR', '').strip() or os.path.join(_ROOT, '__pycache__')


#: this process's kernel cache (numba writes it on the first compile; the kernels are decorated after
#: this module is imported, and numba's locator reads config.CACHE_DIR then). A user NUMBA_CACHE_DIR is
#: kept in the environment, so child processes arrive at the same directory.
CACHE_DIR = os.path.join(cache_root(), CACHE_PREFIX + sources_digest())
if numba is not None:
    numba.config.CACHE_DIR = CACHE_DIR

ENV = 'GEONN_ROS_BACKEND'
BACKENDS = ('auto', 'numpy', 'numba')
HAVE_NUMBA = numba is not None
ENV_VALUE = os.environ.get(ENV, 'auto')   # read once: the choice is made per process
#: the process-wide choice for backend='auto' ('numba' or 'numpy'); tests may monkeypatch it
DEFAULT = 'numpy' if (ENV_VALUE == 'numpy' or not HAVE_NUMBA) else 'numba'


class BackendError(ValueError):
    """An unknown backend name, or 'numba' without numba installed."""


def resolve(backend: str = 'auto') -> str:
    """'auto' -> the process default; checks the name and that numba is there when asked for."""
    if ENV_VALUE not in BACKENDS:
        raise BackendError(f'{ENV}={ENV_VALUE!r} is not one of {", ".join(BACKENDS)}')
    if backend == 'auto':
        return DEFAULT
    if backend not in BACKENDS:
        raise BackendError(f'unknown backend {backend!r} (choose from {", ".join(BACKENDS)})')
    if backend == 'numba' and not HAVE_NUMBA:
        raise BackendError('backend numba asked for but numba is not installed')
    return backend


def compiled(backend: str = 'auto') -> bool:
    """True when this call should use the compiled kernels (called on every step: keep it cheap)."""
    if backend == 'auto' and ENV_VALUE in BACKENDS:
        return DEFAULT == 'numba'
    return resolve(backend) == 'numba'


def njit(f):
    """The decorator of every compiled kernel (serial; a no-op without numba)."""
    return numba.njit(cache=True, fastmath=False, nogil=True)(f) if HAVE_NUMBA else f


def njit_parallel(f):
    """njit with numba.prange spread over threads (a no-op without numba: prange is range)."""
    return numba.njit(cache=True, parallel=True, nogil=True)(f) if HAVE_NUMBA else f


prange = numba.prange if HAVE_NUMBA else range

# Teams this large use the prange drivers (below, the thread hand-off costs more than it saves);
# GEONN_ROS_PARALLEL=0 keeps every kernel on one thread (shared or busy machines).
PARALLEL_MIN_AGENTS = 16 if os.environ.get('GEONN_ROS_PARALLEL', '1') != '0' else 1 << 62

_announced = False


def cached(dispatcher) -> bool:
    """True when numba's on-disk cache holds machine code for this kernel's current source (numba's
    own freshness check: the index is keyed on the source file's stamp); True if numba's internals
    moved (then nothing is announced or compiled ahead)."""
    try:
        return bool(dispatcher._cache._cache_file._load_index())
    except Exception:                  # pragma: no cover - numba internals moved
        return True


def announce_compile(*kernels):
    """Say once on stderr that kernels compile now when numba's on-disk cache holds none of them
    yet (fresh install, or sources changed): that first run spends seconds compiling."""
    global _announced
    if _announced or not HAVE_NUMBA:
        return
    _announced = True
    if not all(cached(k) for k in kernels):
        print('geonn-ros: compiling kernels (first run only) ...', file=sys.stderr, flush=True)
