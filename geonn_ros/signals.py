"""Stop signals from the command's first line on: SIGINT, SIGTERM and SIGHUP all mean "stop".

Python's defaults end the process without a word on SIGTERM and SIGHUP, and the first seconds of
`geonn-ros` are imports (numpy, numba, rclpy): a signal then gave exit 129 and no message.
:func:`hold` (called by :mod:`geonn_ros.entry` before anything heavy is imported) makes each of them
raise KeyboardInterrupt once, as SIGINT does, and remembers the first; ``run`` takes over with its own
handler (``run._StopOnSignals``) and asks :func:`received` whether one came before it, so no stop
signal is lost between the two. A signal the caller ignores (``nohup``, ``trap '' HUP``) stays ignored.
"""
from __future__ import annotations

import signal

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_received: list[str] = []


def _handler(signum, frame) -> None:
    first = not _received
    _received.append(signal.Signals(signum).name)
    if first:
        raise KeyboardInterrupt


def hold() -> None:
    """Every stop signal not ignored by the caller raises KeyboardInterrupt (once) and is remembered."""
    for sig in STOP_SIGNALS:
        if signal.getsignal(sig) is not signal.SIG_IGN:
            signal.signal(sig, _handler)


def received() -> str | None:
    """The first stop signal :func:`hold`'s handler took (e.g. ``'SIGHUP'``), or None."""
    return _received[0] if _received else None
