"""A process's end without the interpreter's teardown, once nothing needs it.

A process of this package holds numpy, numba, llvmlite, scipy and rclpy; the interpreter's own exit
tears all of that down object by object: about 0.3 CPU-s and 0.4 s per process here (a node
process of the fork server, measured from its last line to its end). A graph is seven such
processes ending at once on a machine of two cores. :func:`exit_now` ends the process with what an
exit does that can matter and nothing more: threads that are not daemons are waited for (the
interpreter's own exit is taken then: it does that), the ``atexit`` handlers run (last registered
first, as at exit), the standard streams are flushed, and the process ends in C's ``exit()``, so the
C and C++ libraries' own exit handlers run: Fast DDS removes its shared-memory port files there
(``os._exit`` would leave them in /dev/shm). Its callers call it only where their work is done: a
node's ``main`` has shut down its executor, destroyed its node and with it its DDS participant, and
closed its files (``nodes.common.run_nodes``); the console command has printed its result
(:mod:`geonn_ros.entry`).
"""
from __future__ import annotations

import atexit
import ctypes
import sys
import threading


def exit_now(code=0):
    """End the process with ``code`` (None: 0; an int: its low byte, as an exit status is). A code
    of another kind (a message, as ``sys.exit('text')`` takes) or a live non-daemon thread: the
    interpreter's own exit, ``sys.exit(code)``."""
    if code is not None and not isinstance(code, int):
        sys.exit(code)
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        sys.exit(code)
    atexit._run_exitfuncs()                                  # noqa: SLF001 - what Py_FinalizeEx runs first
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):        # closed, broken or None: ignored at exit too
            pass
    ctypes.CDLL(None).exit(0 if code is None else code & 0xFF)
