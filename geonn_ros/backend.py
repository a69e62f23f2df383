"""The one place that decides which backend evaluates the math: compiled (numba) or numpy.

numba is a regular dependency: the compiled kernels (fast.py and the small twins next to their
numpy formulas in groups/) are the product, the numpy code is the reference they are tested
against. ``GEONN_ROS_BACKEND=numpy`` selects the reference for a whole process;
``backend='numpy'`` / ``'numba'`` does so for one call. Every module asks :func:`compiled`.
This module imports nothing of the project (it is the bottom of the layering).
"""
from __future__ import annotations

import os
import sys
import warnings

try:                                   # pragma: no cover - depends on the install
    import numba
    from numba.core.errors import NumbaPerformanceWarning
    warnings.filterwarnings('ignore', category=NumbaPerformanceWarning)   # 3x3 products on views
except ImportError:                    # pragma: no cover
    numba = None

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
