"""The `geonn-ros` console command: stop signals are held (:mod:`geonn_ros.signals`) before the
heavy imports, then :func:`geonn_ros.cli.main` runs. ``geonn_ros/__init__`` imports nothing, so
the window without a handler is the interpreter's own start-up only."""
from __future__ import annotations

import sys

from . import signals
from .errors import EXIT_INTERRUPTED


def main() -> int:
    signals.hold()
    try:
        from .cli import main as cli_main
        if signals.received():                  # its KeyboardInterrupt was swallowed in an import
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        print(f'geonn-ros: interrupted ({signals.received() or "SIGINT"}) while starting; nothing was run',
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return cli_main()


if __name__ == '__main__':
    sys.exit(main())
