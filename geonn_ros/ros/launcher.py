"""Process supervisor for ``geonn-ros run`` and graph tests (no rclpy import here).

Every child runs in its own session / process group (``start_new_session=True``), so a stop
reaches the child and anything it forked. :meth:`ProcessGroup.stop` escalates per child group:
SIGINT, then SIGTERM, then SIGKILL, each on a deadline, and returns the exit codes. Used as a
context manager a group always stops everything, also when the body raises.

Children start with default signal dispositions and an empty signal mask, whatever the caller's
(``nohup``, ``trap '' INT``), and get SIGTERM from the kernel when the process that started them
dies, even by SIGKILL (``PR_SET_PDEATHSIG``; Linux), so no node outlives its supervisor. The
package's own nodes are forked from a warm fork server (``ros.forkserver``) rather than exec'd,
unless ``GEONN_ROS_FORK_SERVER=0``; the rest of this contract holds for them the same way.

DDS stays on this host: :func:`ros_env` gives ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a
``ROS_DOMAIN_ID``, and every child inherits the group's environment. A domain this project picks
for itself is reserved with ``domain_coordinator`` (the ROS 2 test tools' lock: a TCP port bound
per domain id) for as long as the lease is held; :class:`DomainLease`.
"""
from __future__ import annotations

import atexit
import os
import signal
import subprocess
import sys
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING

from . import forkserver
from .forkserver import child_setup

if TYPE_CHECKING:                         # typing.Self is Python >= 3.11; setup.py allows 3.10
    from typing import Self

__all__ = ['ChildFailed', 'DomainBusy', 'DomainLease', 'ProcessGroup', 'install_sigterm_exit', 'ros_env']

PIPE = 'pipe'                             # stdout/stderr value: a pipe readable from the parent
#: set in a child's environment by a process that holds the lease of the child's ROS_DOMAIN_ID
#: (value: that domain id), so that a ``geonn-ros run`` started below it may share the domain.
LEASE_ENV = 'GEONN_ROS_DOMAIN_LEASE'

# ------------------------------------------------------------------ domains


class DomainBusy(RuntimeError):
    """The requested ROS domain is reserved by another process on this host."""

    def __init__(self, domain_id: int, port: int):
        super().__init__(f'ROS_DOMAIN_ID={domain_id} is in use by another run on this host (its domain_coordinator '
                         f'lock, TCP port {port}, is taken)')
        self.domain_id, self.port = domain_id, port


_HELD: dict[int, int] = {}                # domain id -> number of leases of this process on it


class DomainLease:
    """A ROS domain id reserved on this host while the lease is held (``domain_coordinator``).

    ``DomainLease()`` takes the first free domain (1..100, as launch_testing does);
    ``DomainLease(d)`` takes domain ``d`` or raises :class:`DomainBusy`. A domain this process
    already holds, or one an ancestor holds for it (``GEONN_ROS_DOMAIN_LEASE`` = ``d`` in the
    environment), is shared, not refused. ``skip`` excludes ids from the automatic choice.
    Release with :meth:`release` or a ``with`` block; the kernel releases it when the process dies.
    """

    def __init__(self, domain_id: int | None = None, skip=(), environ: dict | None = None):
        import domain_coordinator
        from domain_coordinator import impl
        self._cm = None
        self.inherited = False
        environ = os.environ if environ is None else environ
        if domain_id is not None:
            domain_id = int(domain_id)
            if not 0 <= domain_id <= 232:
                raise ValueError(f'ROS_DOMAIN_ID must be in 0..232, got {domain_id}')
            if domain_id in _HELD or environ.get(LEASE_ENV, '').strip() == str(domain_id):
                self.inherited = domain_id not in _HELD
                self.domain_id = domain_id
                _HELD[domain_id] = _HELD.get(domain_id, 0) + 1
                return
            selector = _only(domain_id)
        else:
            selector = _skipping(set(skip) | set(_HELD))
        cm = domain_coordinator.domain_id(selector=selector)
        try:
            self.domain_id = cm.__enter__()               # binds impl.PORT_BASE + id; tries 100 ids
        except RuntimeError:
            if domain_id is not None:
                raise DomainBusy(domain_id, impl.PORT_BASE + domain_id) from None
            raise RuntimeError('no free ROS domain id on this host (domain_coordinator: all 100 taken)') from None
        self._cm = cm
        _HELD[self.domain_id] = _HELD.get(self.domain_id, 0) + 1

    @property
    def env(self) -> dict[str, str]:
        """What a child's environment needs: the domain id and the lease marker."""
        return {'ROS_DOMAIN_ID': str(self.domain_id), LEASE_ENV: str(self.domain_id)}

    def release(self) -> None:
        if self.domain_id not in _HELD:
            return
        _HELD[self.domain_id] -= 1
        if _HELD[self.domain_id] == 0:
            del _HELD[self.domain_id]
        if self._cm is not None:
            cm, self._cm = self._cm, None
            cm.__exit__(None, None, None)                 # never throw into the generator (it retries)

    def __enter__(self) -> DomainLease:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _only(domain_id: int):
    return lambda: domain_id


def _skipping(skip: set[int]):
    """domain_coordinator's order (1, 2, ..., 100), without ``skip``."""
    order = [d for d in range(1, 101) if d not in skip] or [1]
    state = {'i': 0}

    def selector():
        d = order[state['i'] % len(order)]
        state['i'] += 1
        return d
    return selector


_PROCESS_LEASE: list[DomainLease] = []     # the domain ros_env() chose for this process, held until exit


#: Fast DDS's default XML profile for every process started through :func:`ros_env`: a reliable
#: writer heartbeats every 100 ms, not every 3 s (Fast DDS's default), so a node's exit flush and the
#: repair of a sample lost under load take 0.1 s, not up to 3 s (a 0.2 s run's plant waited 2.3 s
#: for its last acknowledgements). The variable Jazzy's Fast DDS 2.x reads; FASTDDS_... is 3.x's.
FASTDDS_PROFILE = Path(__file__).resolve().parent.parent / 'data' / 'fastdds_writers.xml'
PROFILE_KEYS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def ros_env(domain_id: int | None = None, base: dict | None = None) -> dict[str, str]:
    """A copy of ``base`` (default ``os.environ``) that keeps DDS discovery on this host.

    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``; ``ROS_DOMAIN_ID`` is ``domain_id`` if given,
    else the caller's ``ROS_DOMAIN_ID`` if set, else a free domain leased for the rest of this
    process (:class:`DomainLease`, one per process). Removes ``ROS_STATIC_PEERS`` (static peers
    are contacted whatever the range) and the deprecated ``ROS_LOCALHOST_ONLY``. Unless the caller
    names a Fast DDS profile file, the package's (:data:`FASTDDS_PROFILE`: writers' heartbeat 100 ms).
    """
    env = dict(os.environ if base is None else base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if not any(env.get(k, '').strip() for k in PROFILE_KEYS):
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(FASTDDS_PROFILE)
    env.pop('ROS_STATIC_PEERS', None)
    env.pop('ROS_LOCALHOST_ONLY', None)
    if domain_id is None:
        current = env.get('ROS_DOMAIN_ID', '').strip()
        if current:
            domain_id = int(current)
        else:
            if not _PROCESS_LEASE:
                _PROCESS_LEASE.append(DomainLease())
            env.update(_PROCESS_LEASE[0].env)
            domain_id = _PROCESS_LEASE[0].domain_id
    domain_id = int(domain_id)
    if not 0 <= domain_id <= 232:
        raise ValueError(f'ROS_DOMAIN_ID must be in 0..232, got {domain_id}')
    env['ROS_DOMAIN_ID'] = str(domain_id)
    return env


# ------------------------------------------------------------------ children

class ChildFailed(RuntimeError):
    """A child process exited with a non-zero status while the group was waiting."""

    def __init__(self, name: str, returncode: int):
        super().__init__(f'process {name!r} exited with status {returncode}')
        self.name, self.returncode = name, returncode


@dataclass
class Child:
    """One started command: its name, argv, Popen and the files its output goes to."""

    name: str
    argv: list[str]
    popen: subprocess.Popen
    stdout_path: Path | None = None
    stderr_path: Path | None = None
    _files: list[IO] = field(default_factory=list, repr=False)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def group_alive(self) -> bool:
        """True while any process of the child's process group exists (pgid = child pid)."""
        if self.popen.poll() is None:
            return True
        try:
            os.killpg(self.popen.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:          # pgid reused by someone else's process: not ours
            return False
        return True

    def signal_group(self, sig: int) -> None:
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def close_files(self) -> None:
        for f in self._files:
            f.close()
        self._files.clear()


_LIVE_GROUPS: weakref.WeakSet[ProcessGroup] = weakref.WeakSet()


@atexit.register
def _stop_leftover_groups() -> None:
    for group in list(_LIVE_GROUPS):
        group.stop(sigint_timeout=2.0, sigterm_timeout=1.0)


class ProcessGroup:
    """Start commands, each in its own process group; stop them all with escalating signals.

    >>> with ProcessGroup(env=ros_env(57), log_dir='out/logs') as group:   # doctest: +SKIP
    ...     group.start('plant', ['plant', '--ros-args', '-p', 'dt:=0.001'])
    ...     group.wait_for('plant', timeout=60)
    ... # leaving the block: SIGINT, SIGTERM, SIGKILL to whatever is still running

    ``env`` (default :func:`ros_env`) and ``cwd`` apply to every child unless ``start`` overrides
    them. With ``log_dir``, output goes to ``<log_dir>/<name>.out`` and ``.err`` by default.
    ``death_signal`` (default SIGTERM; None: none) is what each child gets when this process dies;
    it is tied to the thread that starts the child, so start children from a long-lived thread.
    ``fork_server`` (default: on, on Linux, unless ``GEONN_ROS_FORK_SERVER=0``): a node of this
    package (``python -m geonn_ros.nodes.<kind>``) is forked from a warm server process
    (``ros.forkserver``: ~0.1 CPU-s to start, not ~2) instead of exec'd; ``start`` then returns a
    :class:`~geonn_ros.ros.forkserver.ForkedProcess`, which answers as a Popen does.
    """

    def __init__(self, env: dict | None = None, log_dir: str | os.PathLike | None = None,
                 cwd: str | os.PathLike | None = None, death_signal: int | None = signal.SIGTERM,
                 fork_server: bool | None = None):
        self.env = ros_env() if env is None else dict(env)
        self.fork_server = forkserver.enabled() if fork_server is None else bool(fork_server)
        self.log_dir = None if log_dir is None else Path(log_dir)
        self.cwd = cwd
        self.death_signal = death_signal
        self.children: dict[str, Child] = {}
        self.returncodes: dict[str, int] = {}
        _LIVE_GROUPS.add(self)

    # ------------------------------------------------------------ start
    def _open(self, target, name: str, suffix: str, files: list):
        if target is None and self.log_dir is not None:
            target = self.log_dir / f'{name}.{suffix}'
        if target is None:
            return None, None                              # inherit the parent's stream
        if target == PIPE:
            return subprocess.PIPE, None
        if target is subprocess.DEVNULL or target is subprocess.STDOUT:
            return target, None
        path = Path(target)
        path.parent.mkdir(parents=True, exist_ok=True)
        f = open(path, 'wb')                                # noqa: SIM115 (closed in stop)
        files.append(f)
        return f, path

    def start(self, name: str, argv: list[str], *, env: dict | None = None, stdout=None, stderr=None,
              cwd: str | os.PathLike | None = None) -> subprocess.Popen:
        """Start ``argv`` as child ``name`` in a new session; returns its Popen.

        ``stdout``/``stderr``: None (log file under ``log_dir``, else inherited), ``'pipe'``,
        a path, ``subprocess.DEVNULL`` or (stderr only) ``subprocess.STDOUT``.
        """
        if name in self.children:
            raise ValueError(f'a child named {name!r} already exists')
        if not argv:
            raise ValueError('empty argv')
        files: list[IO] = []
        out, out_path = self._open(stdout, name, 'out', files)
        err, err_path = self._open(stderr, name, 'err', files)
        env = self.env if env is None else env
        cwd = self.cwd if cwd is None else cwd
        try:
            popen = self._fork(argv, env, cwd, out, err)
            if popen is None:
                popen = subprocess.Popen([str(a) for a in argv], env=env, cwd=cwd, stdin=subprocess.DEVNULL,
                                         stdout=out, stderr=err, start_new_session=True,
                                         preexec_fn=child_setup(os.getpid(), self.death_signal))
        except BaseException:
            for f in files:
                f.close()
            raise
        self.children[name] = Child(name, list(argv), popen, out_path, err_path, files)
        return popen

    def _fork(self, argv, env, cwd, out, err):
        """``argv`` forked by this process's fork server (``ros.forkserver``) when it is a node
        the server runs and its output is not a pipe; None: exec it."""
        if not self.fork_server or subprocess.PIPE in (out, err):
            return None
        module = forkserver.forkable_module(argv)
        if module is None:
            return None
        server = forkserver.server_for(env)
        if server is None:
            return None
        opened = []

        def fd(target, default: int) -> int:
            if target is None:
                return default
            if target is subprocess.DEVNULL:
                opened.append(os.open(os.devnull, os.O_RDWR))
                return opened[-1]
            return target.fileno()
        try:
            stdin = fd(subprocess.DEVNULL, 0)
            out_fd = fd(out, 1)
            err_fd = out_fd if err is subprocess.STDOUT else fd(err, 2)
            return server.spawn(module, [str(a) for a in argv[3:]], env, os.path.abspath(os.fspath(cwd or os.getcwd())),
                                (stdin, out_fd, err_fd), self.death_signal, title=[str(a) for a in argv])
        except forkserver.ForkFailed as exc:
            print(f'geonn-ros: {exc}; starting {module} as a fresh process', file=sys.stderr, flush=True)
            return None
        finally:
            for f in opened:
                os.close(f)

    # ------------------------------------------------------------ query / wait
    def __getitem__(self, name: str) -> subprocess.Popen:
        return self.children[name].popen

    def poll(self) -> dict[str, int | None]:
        """name -> exit status, None while running."""
        return {name: c.popen.poll() for name, c in self.children.items()}

    def running(self) -> list[str]:
        """Names of children whose process group still has a live member."""
        return [name for name, c in self.children.items() if c.group_alive()]

    def wait_for(self, names: str | list[str] | None = None, timeout: float | None = None,
                 fail_fast: bool = False, poll_s: float = 0.02) -> dict[str, int]:
        """Wait until the named children (default: all) have exited; name -> exit status.

        Raises TimeoutError after ``timeout`` [s]. With ``fail_fast``, a non-zero exit of any
        child of the group (named or not) raises :class:`ChildFailed` at once. Does not stop
        anything: leave that to :meth:`stop` or the ``with`` block.
        """
        if names is None:
            names = list(self.children)
        elif isinstance(names, str):
            names = [names]
        unknown = [n for n in names if n not in self.children]
        if unknown:
            raise KeyError(f'no such child: {unknown}')
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if fail_fast:
                for name, c in self.children.items():
                    rc = c.popen.poll()
                    if rc not in (None, 0):
                        raise ChildFailed(name, rc)
            codes = {n: self.children[n].popen.poll() for n in names}
            if all(rc is not None for rc in codes.values()):
                return codes
            if deadline is not None and time.monotonic() >= deadline:
                waiting = [n for n, rc in codes.items() if rc is None]
                raise TimeoutError(f'still running after {timeout} s: {waiting}')
            time.sleep(poll_s)

    def wait_until(self, predicate, timeout: float, poll_s: float = 0.02, what: str = 'condition') -> None:
        """Poll ``predicate()`` until true; TimeoutError after ``timeout`` [s]."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() >= deadline:
                raise TimeoutError(f'{what} not reached within {timeout} s')
            time.sleep(poll_s)

    # ------------------------------------------------------------ stop
    def stop(self, sigint_timeout: float = 5.0, sigterm_timeout: float = 3.0,
             sigkill_timeout: float = 2.0) -> dict[str, int]:
        """Stop every child's process group: SIGINT, SIGTERM after ``sigint_timeout`` [s],
        SIGKILL after a further ``sigterm_timeout`` [s]. Returns name -> exit status of each
        direct child (negative: killed by that signal, as in Popen). Idempotent.

        All groups get each signal together, so the deadlines do not add up per child. SIGINT
        and SIGTERM come with a SIGCONT: a stopped child (SIGSTOP, a debugger) acts on them
        instead of holding its peers' exit flush (they wait for its acknowledgements) until SIGKILL.
        """
        stages = [(signal.SIGINT, sigint_timeout), (signal.SIGTERM, sigterm_timeout),
                  (signal.SIGKILL, sigkill_timeout)]
        for sig, timeout in stages:
            alive = [c for c in self.children.values() if c.group_alive()]
            if not alive:
                break
            for c in alive:
                c.signal_group(sig)
                if sig != signal.SIGKILL:
                    c.signal_group(signal.SIGCONT)     # a stopped child cannot act on SIGINT / SIGTERM
            deadline = time.monotonic() + timeout
            while alive and time.monotonic() < deadline:
                time.sleep(0.01)
                alive = [c for c in alive if c.group_alive()]
        for name, c in self.children.items():
            try:
                self.returncodes[name] = c.popen.wait(timeout=sigkill_timeout)
            except subprocess.TimeoutExpired:      # unkillable (e.g. stuck in the kernel)
                self.returncodes[name] = c.popen.returncode
            c.close_files()                        # pipes stay open for the caller to read
        if any(code is not None and code < 0 and code != -signal.SIGINT for code in self.returncodes.values()):
            remove_dead_fastdds_segments(min_age_s=2.0)    # a killed node's shared memory stays otherwise
        return dict(self.returncodes)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.stop()


SHM_DIR = '/dev/shm'


def remove_dead_fastdds_segments(min_age_s: float = 10.0, shm_dir: str = SHM_DIR) -> int:
    """Remove the shared-memory segments of Fast DDS participants that are gone; how many.

    A participant creates ``fastrtps_<id>`` (0.5 MB of RAM here) and holds a lock on
    ``fastrtps_<id>_el`` while it lives; Fast DDS removes both in its exit handlers, so a process that
    was killed (SIGKILL, a crash) leaves them for good (the next participant does not reclaim them).
    A segment is dead when its lock can be taken (every live participant's is held: checked on the
    processes of a running graph). ``ProcessGroup.stop`` calls it when a child ended by a signal
    other than SIGINT; the test session at its end. Ports
    (``fastrtps_port<n>``) are shared by every participant on them and left alone, as is anything
    younger than ``min_age_s`` (a participant between creating the file and locking it), and anything
    not a regular file of this user's (/dev/shm is everyone's: a FIFO would block the open). Never
    raises: a file it cannot check or remove stays."""
    import fcntl
    import stat
    removed = 0
    try:
        names = os.listdir(shm_dir)
    except OSError:
        return 0
    now = time.time()
    flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
    for name in names:
        if not (name.startswith('fastrtps_') and name.endswith('_el')) or name.startswith('fastrtps_port'):
            continue
        lock = os.path.join(shm_dir, name)
        try:
            fd = os.open(lock, flags)
        except OSError:
            continue
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode) or st.st_uid != os.geteuid() or now - st.st_mtime < min_age_s:
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:                        # held: its participant lives
                continue
            segment = lock[:-len('_el')]
            try:
                seg = os.lstat(segment)
            except FileNotFoundError:
                seg = None                         # the segment already gone: its lock goes alone
            if seg is not None:
                if not stat.S_ISREG(seg.st_mode) or seg.st_uid != os.geteuid():
                    continue                       # not a segment of this user's: both stay
                os.unlink(segment)
            os.unlink(lock)
            removed += 1
        except OSError:                            # gone meanwhile, or not ours to remove: it stays
            pass
        finally:
            os.close(fd)
    return removed


def install_sigterm_exit(exit_code: int = 128 + signal.SIGTERM) -> None:
    """Make SIGTERM raise SystemExit in the main thread so ``with ProcessGroup()`` still cleans up."""
    def _handler(signum, frame):
        raise SystemExit(exit_code)
    signal.signal(signal.SIGTERM, _handler)
