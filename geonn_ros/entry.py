"""The `geonn-ros` console command: stop signals are remembered (:mod:`geonn_ros.signals`) from
before the heavy imports, acted on once they are done, then :func:`geonn_ros.cli.main` runs with
them raising KeyboardInterrupt. ``geonn_ros/__init__`` imports nothing, so the window without a
handler is the interpreter's own start-up only. Its result printed, a command
that never imported rclpy (`sim`, `verify`, `report`) ends without the interpreter's teardown
(:func:`geonn_ros.exiting.exit_now`); one that did takes the interpreter's own exit."""
from __future__ import annotations

import sys

from . import signals
from .errors import EXIT_INTERRUPTED, one_line
from .exiting import exit_now


def main() -> int:
    """Run the command and end the process with its exit status (never returns but by an exception)."""
    # remembered only during the imports: a KeyboardInterrupt raised inside importlib's machinery can
    # escape as the interpreter's traceback ("Exception ignored in ...") or as another exception type
    signals.hold(raising=False)
    from .cli import main as cli_main
    signals.hold()                              # from here a stop signal raises KeyboardInterrupt
    if signals.received():
        print(f'geonn-ros: interrupted ({signals.received()}) while starting; nothing was run', file=sys.stderr)
        exit_now(EXIT_INTERRUPTED)
    try:
        code = cli_main()
    except Exception as exc:                    # noqa: BLE001 - re-raised unless a stop signal came first
        if not signals.received():
            raise
        # the signal's KeyboardInterrupt, raised inside an import, came out as another exception: numpy
        # wraps whatever its extension's import raises in an ImportError (seen: SIGTERM 1 s into `run`)
        first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), '')[:120]
        print(one_line(f'geonn-ros: interrupted ({signals.received()}); on the way out: '
                       f'{type(exc).__name__}{": " + first if first else ""}'), file=sys.stderr)
        code = EXIT_INTERRUPTED
    exit_now(code)


if __name__ == '__main__':
    sys.exit(main())
