"""Stop signals from the command's first line on: SIGINT, SIGTERM and SIGHUP all mean "stop".

Python's defaults end the process without a word on SIGTERM and SIGHUP, and the first seconds of
`geonn-ros` are imports (numpy, numba, rclpy): a signal then gave exit 129 and no message.
:mod:`geonn_ros.entry` calls ``hold(raising=False)`` before anything heavy is imported: each stop
signal is then only remembered, since an exception raised inside importlib's own machinery can
escape as an "Exception ignored" traceback or another exception type; once the imports are done it
calls :func:`hold`, which makes each of them raise KeyboardInterrupt once, as SIGINT does, and
asks :func:`received` whether one came during the imports. ``run`` holds them again for the run
with the same handler (``run_cli._StopOnSignals``) and asks :func:`received` whether one came
before it, so no stop signal is lost between the three. A signal the caller ignores (``nohup``,
``trap '' HUP``) stays ignored.
"""
from __future__ import annotations

import signal

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_received: list[str] = []


def remember(signum, frame) -> None:
    """Every stop signal is remembered; nothing is raised (the imports of :mod:`geonn_ros.entry`)."""
    _received.append(signal.Signals(signum).name)


def handler(signum, frame) -> None:
    """The first stop signal raises KeyboardInterrupt; every one is remembered (repeats raise nothing)."""
    first = not _received
    remember(signum, frame)
    if first:
        raise KeyboardInterrupt


def hold(raising: bool = True) -> dict:
    """Every stop signal not ignored by the caller is remembered and, with ``raising``, raises
    KeyboardInterrupt (once); the handlers it replaced (signal -> handler), for :func:`release`."""
    old = {}
    for sig in STOP_SIGNALS:
        previous = signal.getsignal(sig)
        if previous is not signal.SIG_IGN:
            old[sig] = previous
            signal.signal(sig, handler if raising else remember)
    return old


def release(old: dict, forget: bool = True) -> None:
    """Put back the handlers :func:`hold` replaced (``old``); ``forget``: the signals received so far
    were acted on (a later :func:`received` is None)."""
    for sig, previous in old.items():
        signal.signal(sig, previous)
    if forget:
        _received.clear()


def received() -> str | None:
    """The first stop signal :func:`hold`'s handler took (e.g. ``'SIGHUP'``), or None."""
    return _received[0] if _received else None
