"""What each node of a run is doing while the graph starts, so bring-up waits for progress, not
for a fixed time.

Every node says on stderr (its log under ``run``'s log directory, ``<name>.err``) what it is doing
while it starts: ``agent_1: starting: loading kernels``, ``... ready: waiting to be configured``
(nodes/common.py :meth:`ManagedNode.starting`). :class:`StartupWatch` follows those logs and the
node processes while ``run`` waits for the graph (discovery, then each lifecycle transition):

- a node whose process exited fails the run at once: ``agent_2: exited with status 1 while
  configuring (its last line: ...)``;
- a node that is alive but wrote nothing new for ``stall_s`` while ``run`` still waits for it
  fails the run: ``agent_1: still loading kernels after 60 s (waiting for configure)``;
- a node that is alive and still writing (compiling, loading) is waited for.

Pure: reads files and return codes, no ROS; the clock is injectable for tests.
"""
from __future__ import annotations

import signal
import time
from pathlib import Path

#: [s] a starting node that writes nothing new for this long, while the run waits for it, has stalled
STALL_S = 60.0
#: how a node's start-up lines begin after its name: ``<name>: starting: <what>``
STARTING = ': starting: '
_TAIL_BYTES = 4096


class StartupFailed(Exception):
    """A node died or stalled while the graph was starting (one line naming the node and what it did)."""


def last_line(path: Path) -> str:
    """The last non-empty line of a text file ('' if none, or the file is not there)."""
    try:
        with open(path, 'rb') as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - _TAIL_BYTES))
            tail = f.read().decode('utf-8', 'replace')
    except OSError:
        return ''
    lines = [ln.strip() for ln in tail.splitlines() if ln.strip()]
    return lines[-1] if lines else ''


def describe_status(rc: int) -> str:
    """'exited with status 1', 'was killed by SIGKILL'."""
    if rc < 0:
        try:
            return f'was killed by {signal.Signals(-rc).name}'
        except ValueError:
            return f'was killed by signal {-rc}'
    return f'exited with status {rc}'


def doing(name: str, line: str) -> str:
    """What a log line says the node is doing: the text after ``<name>: starting: `` when the node
    wrote one, else the line quoted, else 'starting Python (nothing logged yet)'."""
    if not line:
        return 'starting Python (nothing logged yet)'
    marker = f'{name}{STARTING}'
    at = line.find(marker)
    if at >= 0:
        return line[at + len(marker):]
    return repr(line[:160])


def process_state(pid: int) -> str | None:
    """The kernel's one-letter state of a process ('R', 'S', 'T' stopped, 'Z' zombie...), None if gone."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0]
    except (OSError, IndexError):
        return None


class RunWatch:
    """While the graph steps: a node that exits before the plant, or stays stopped (SIGSTOP, a
    debugger) for ``stopped_s``, ends the run at once (:meth:`check` raises StartupFailed with the
    line). ``groups``: ProcessGroup-like with ``poll()`` and ``children`` (name -> child with
    ``popen.pid``); ``driver``: the node whose exit ends the run normally (the plant)."""

    def __init__(self, groups, driver: str = 'plant', stopped_s: float = 5.0, clock=time.monotonic):
        self.groups, self.driver, self.stopped_s, self.clock = list(groups), driver, float(stopped_s), clock
        self._stopped_since: dict[str, float] = {}

    def check(self, at: str) -> None:
        """``at``: where the run is ('at sim time 3.2 s'), for the message."""
        now = self.clock()
        for g in self.groups:
            for name, rc in g.poll().items():
                if name == self.driver:
                    continue
                if rc is not None:
                    log = Path(g.log_dir) / f'{name}.err' if getattr(g, 'log_dir', None) is not None else None
                    line = last_line(log) if log is not None else ''
                    raise StartupFailed(f'{name} {describe_status(rc)} {at}, before the run ended'
                                        + (f' (its last line: {line[:200]})' if line else ''))
                state = process_state(g.children[name].popen.pid)
                if state == 'T':
                    since = self._stopped_since.setdefault(name, now)
                    if now - since >= self.stopped_s:
                        raise StartupFailed(f'{name} has been stopped (SIGSTOP or a debugger) for {now - since:.0f} s '
                                            f'{at}; the graph cannot step without it')
                else:
                    self._stopped_since.pop(name, None)


class StartupWatch:
    """Follows the start-up of the nodes of ``groups`` (ProcessGroup-like: ``poll()`` -> name ->
    return code or None, ``log_dir``). Call :meth:`check` while waiting; it raises StartupFailed.
    ``hosted_by``: node name -> the process that hosts it, where that is not the node's own name
    (several agents in one container process: their progress is that process's log)."""

    def __init__(self, groups, stall_s: float = STALL_S, clock=time.monotonic, hosted_by: dict | None = None):
        self.groups = list(groups)
        self.stall_s = float(stall_s)
        self.clock = clock
        self.hosted_by = dict(hosted_by or {})               # node name -> its process's name (a container)
        self._seen: dict[str, tuple[int, float, str]] = {}   # name -> (log size, unchanged since, waited for)

    def _log(self, name: str) -> Path | None:
        process = self.hosted_by.get(name, name)          # a node in a container logs in the container's log
        for g in self.groups:
            if process in g.poll() and g.log_dir is not None:
                return Path(g.log_dir) / f'{process}.err'
        return None

    def _size(self, name: str) -> int:
        path = self._log(name)
        try:
            return path.stat().st_size if path is not None else 0
        except OSError:
            return 0

    def status(self, name: str) -> str:
        """What ``name`` is doing now, from its log."""
        path = self._log(name)
        return doing(name, last_line(path) if path is not None else '')

    def stalled_for(self, name: str, what: str = '') -> float:
        """[s] since ``name``'s log last grew, or since the run began to wait for ``what`` from it
        (0 the first time it is asked about for ``what``)."""
        now = self.clock()
        size = self._size(name)
        old = self._seen.get(name)
        if old is None or old[0] != size or old[2] != what:
            self._seen[name] = (size, now, what)
            return 0.0
        return now - old[1]

    def check(self, waiting, what: str) -> None:
        """Raise StartupFailed if any node exited, or one of ``waiting`` (names) stalled; ``what``
        says what the run waits for ('discovery', 'configure', ...)."""
        for g in self.groups:
            for name, rc in g.poll().items():
                if rc is not None:
                    raise StartupFailed(f'{name}: {describe_status(rc)} while the run waited for {what} '
                                        f'(its last line: {self.status(name)})')
        for name in sorted(waiting):
            idle = self.stalled_for(name, what)
            if idle > self.stall_s:
                raise StartupFailed(f'{name}: still {self.status(name)} after {idle:.0f} s without progress '
                                    f'(the run waited for {what})')

    def describe(self, names) -> str:
        """'agent_1 (loading kernels), agent_2 (...)' for a timeout message."""
        return ', '.join(f'{n} ({self.status(n)})' for n in sorted(names))
