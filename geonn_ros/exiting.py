"""A process's end without the interpreter's teardown, where nothing needs it.

A process of this package holds numpy, numba, llvmlite and scipy; the interpreter's own exit tears
all of that down object by object, about 0.3 CPU-s and 0.4 s per process here. :func:`exit_now` ends
the process with what an exit does that can matter: threads that are not daemons are waited for
(the interpreter's own exit is taken then: it does that), the ``atexit`` handlers run (last
registered first, as at exit), the standard streams are flushed (Python's, then the C library's
stdio buffers: rcutils writes its log lines there with ``RCUTILS_LOGGING_USE_STDOUT``); then
``os._exit``, as multiprocessing ends its forked children.

``os._exit`` also skips the C and C++ libraries' exit handlers, and one library of ours needs them:
Fast DDS removes its shared-memory files in /dev/shm there (a process that ends without them leaves
the files for good), and rmw_fastrtps uses shared memory whenever discovery is LOCALHOST, whatever
``FASTDDS_BUILTIN_TRANSPORTS`` says (measured). Running them by C's ``exit()`` instead, while the
interpreter is still alive, crashed one node in a run of the graph tests (the viz node, SIGSEGV inside
``exit()``; some seven hundred node ends in that run, none in ~600 more tried after).
So a process that may still have a DDS participant takes the interpreter's own exit: the teardown is
skipped only where rclpy was never imported, where the caller knows that no participant was made
(the fork server, which imports rclpy for its nodes and never initializes it), or where the process's
participant is gone: a node process once ``nodes.common.run_nodes`` has destroyed its nodes, shut
down its context and then its executor (the EventsExecutor holds its nodes) and collected the
reference cycles that still held the rcl nodes, and its process, which held Fast DDS shared-memory
files open before, holds none any more (:func:`participants`, :func:`fastdds_files_open`). Fast DDS
removes a participant's shared-memory files when the participant is deleted, so ``os._exit`` after
that leaves none (measured on a forked agent: nothing left in /dev/shm; without the executor's shutdown or the
collection its segment and lock stayed mapped, and were left behind).
"""
from __future__ import annotations

import atexit
import os
import sys
import threading

#: whether this process may have a DDS participant, as :func:`participants` was last told (None: never told)
_participants: bool | None = None


def participants(alive: bool) -> None:
    """What ``nodes.common.run_nodes`` says of its process: True from its start, False once its nodes,
    context and executor are gone and so is every Fast DDS shared-memory file it held (its participant
    deleted)."""
    global _participants
    _participants = alive


def fastdds_files_open(fd_dir: str = '/proc/self/fd') -> bool:
    """Whether this process holds a Fast DDS shared-memory file open (/dev/shm/fastrtps_*: the lock of
    its own segment, its ports' locks; a participant holds them from its creation to its deletion),
    i.e. may still have a participant; True when it cannot tell. (The segments of other participants
    it wrote to stay mapped after its own is deleted, without a descriptor: they are theirs to remove.)"""
    try:
        names = os.listdir(fd_dir)
    except OSError:
        return True
    for name in names:
        try:
            if os.readlink(os.path.join(fd_dir, name)).startswith('/dev/shm/fastrtps_'):
                return True
        except OSError:                                      # closed since the listing (its own, among them)
            continue
    return False


def exit_now(code=0, participant: bool | None = None):
    """End the process with ``code`` (None: 0; an int: its low byte, as an exit status is).
    ``participant``: whether this process may have a DDS participant (None: if rclpy was imported and
    :func:`participants` did not say that they are gone). The interpreter's own exit
    (``sys.exit(code)``) instead for a participant, a code of another kind (a message, as
    ``sys.exit('text')`` takes) or a live non-daemon thread. A stream that cannot be flushed: one
    line on fd 2 and status 120, as the interpreter's exit gives."""
    if participant is None:
        participant = 'rclpy' in sys.modules and _participants is not False
    if participant or (code is not None and not (isinstance(code, int) and -2**31 <= code < 2**31)):
        sys.exit(code)                                       # a message, or an int C's exit cannot take
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        sys.exit(code)
    atexit._run_exitfuncs()                                  # noqa: SLF001 - what Py_FinalizeEx runs first
    status = 0 if code is None else code & 0xFF
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (ValueError, AttributeError):                 # closed, or None: nothing to flush
            pass
        except OSError as exc:                               # a full disk, a closed pipe: as the interpreter's
            try:                                             # exit does, say so and exit 120, never 0 on lost output
                os.write(2, f'Exception ignored on flushing {getattr(stream, "name", "a stream")}: {exc}\n'.encode())
            except OSError:
                pass
            status = 120
    _flush_c_streams()                                       # e.g. rcutils' log lines on C's stdout (buffered)
    os._exit(status)


def _flush_c_streams() -> None:
    """fflush(NULL): what C's exit() would write of the C library's stdio buffers."""
    try:
        import ctypes
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):                        # no C library to ask: nothing buffered there
        pass
