"""The exit statuses of every `geonn-ros` command and node process (one place for them).

- ``EXIT_OK`` (0): done, and the result is what was asked for.
- ``EXIT_FAILURE`` (1): the command ran but its result is bad: a diverged closed loop, a failed
  node, a wrench that does not match its recording, a recording that does not hold its planned run.
- ``EXIT_BAD_INPUT`` (2): an option, parameter or file that cannot be used; one line on stderr
  names it, nothing was run.
- ``EXIT_DEGRADED`` (3): ``geonn-ros run`` finished, but the run (lockstep or real time) was
  degraded (a zero or rejected wrench, a bad-input step, a lost agent, a duplicate publisher): its metrics are not
  the closed loop's; the counts are on stderr and the logs are kept.
- ``EXIT_INTERRUPTED`` (130): stopped by SIGINT before the end (128 + SIGINT, as shells report it);
  ``run`` and ``replay`` also on SIGTERM and SIGHUP.
"""
from __future__ import annotations

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2
EXIT_DEGRADED = 3
EXIT_INTERRUPTED = 130


class UsageError(Exception):
    """Bad command-line input; the message is printed as one line and the exit status is 2."""


PLAIN_ITEMS = 12          # items of a list shown in a message
PLAIN_CHARS = 200         # characters of a string shown in a message


def plain(x) -> str:
    """A number as a user reads it in a message: ``0.001``, ``1e+300``, ``[1.0, 2.0]``, never
    ``np.float64(0.001)`` (numpy >= 2 puts its type into repr)."""
    if isinstance(x, bool):
        return str(x)
    if hasattr(x, 'tolist'):                              # numpy scalar or array -> Python numbers
        x = x.tolist()
    if isinstance(x, (list, tuple)):
        if len(x) > PLAIN_ITEMS:                          # a message stays a line, not a megabyte
            return '[' + ', '.join(plain(v) for v in x[:PLAIN_ITEMS]) + f', ... ({len(x)} items)]'
        return '[' + ', '.join(plain(v) for v in x) + ']'
    if isinstance(x, str) and len(x) > PLAIN_CHARS:
        return repr(x[:PLAIN_CHARS]) + f'... ({len(x)} characters)'
    if isinstance(x, (float, str)):
        return repr(x)                                    # shortest round-trip form: 0.1, 1e+300, nan; 'text'
    if isinstance(x, dict):
        return '{' + ', '.join(f'{plain(k)}: {plain(v)}' for k, v in list(x.items())[:PLAIN_ITEMS]) + \
            (f', ... ({len(x)} items)}}' if len(x) > PLAIN_ITEMS else '}')
    return one_line(str(x))


def shown(text) -> str:
    """A path or name as a message echoes it: unchanged when printable, else its repr (quoted, with
    ``\\n``, ``\\x1b`` ... escaped), so that a newline in ``--config`` cannot split a one-line error."""
    s = str(text)
    return s if s.isprintable() else repr(s)


def one_line(message: str) -> str:
    """The message with every control character escaped: what an error line prints, always one line."""
    s = str(message)
    return s if s.isprintable() else ''.join(c if c.isprintable() else repr(c)[1:-1] for c in s)
