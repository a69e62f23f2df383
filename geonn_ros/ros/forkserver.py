"""A fork server: node processes forked from one warm interpreter instead of exec'd fresh (Linux).

A node exec'd fresh spends about 2 CPU-s before it can step (``bench/bench_startup.py``): the
interpreter, the imports (rclpy, numpy, numba) and numba's first kernel calls. A graph of seven
processes pays that seven times, at once, on a machine that may have two cores. The fork server
pays it once: one process, started by a supervisor (:class:`~geonn_ros.ros.launcher.ProcessGroup`)
at its first node, imports every node module and loads the nodes' kernels from numba's cache; then,
per node, it forks, and the fork becomes the node: a session of its own (pid = process group), the
supervisor's environment and working directory for it, its argv, its output files, default signal
dispositions, and the module's ``main()``; its argv and environment are also written over the ones
``/proc/<pid>/cmdline`` and ``/proc/<pid>/environ`` show, so ``ps`` and a look at a node's
``ROS_DOMAIN_ID`` see the node, not the server. rclpy is imported in the server but never
initialized, so no DDS participant crosses a fork; the threads that do exist in the server are
the BLAS pools and the tracing library's listeners, which their libraries re-create or do without
after a fork (checked: every graph test runs its nodes this way).

The node is the server's child, not the supervisor's: the server reaps it and sends its exit status
back, and :class:`ForkedProcess` gives the supervisor the Popen calls it uses (``pid``, ``poll``,
``wait``, ``returncode``, ``send_signal``). Lifetimes chain as before: the server exits when the
supervisor closes or loses its end of the socket (and gets SIGTERM when a supervisor's main thread
started it: ``PR_SET_PDEATHSIG``), each node gets its group's death signal when the server dies. A
node whose server died before reporting its exit gets status :data:`LOST`.

What is forked: ``[sys.executable, '-m', <module>, ...]`` for a module of :data:`FORKABLE` (the
nodes of ``graph_spec.NODE_MODULES`` and ``geonn_ros.cli``) whose output is not a pipe; anything
else, and everything when ``GEONN_ROS_FORK_SERVER=0``, is exec'd as before. A node gets the whole
environment of its start; one server serves every start whose environment agrees in what imports
read (:data:`IMPORT_TIME_ENV`: ``NUMBA_CACHE_DIR``, ``GEONN_ROS_BACKEND``, ``PYTHONPATH``, ...), and a
start that differs there gets a server of its own (at most :data:`MAX_SERVERS` kept, idle ones closed).

Protocol: a SOCK_SEQPACKET socket pair, one JSON object per message, file descriptors alongside.
  supervisor -> server  {"modules": [...]} once (what to load); then per node
                        {"id": n, "module": m, "args": [...], "env": {...}, "cwd": d, "title": [...],
                         "death_signal": s or null}  + fds [stdin, stdout, stderr]
  server -> supervisor  {"ready": pid} once; {"id": n, "pid": p} once the fork is the node, or
                        {"id": n, "error": text}; {"exit": p, "id": n, "status": s} per node
                        (Popen's sign convention)
"""
from __future__ import annotations

import atexit
import ctypes
import importlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time

from ..exiting import exit_now
from ..graph_spec import NODE_MODULES

__all__ = ['FORKABLE', 'LOST', 'ENV_SWITCH', 'ForkFailed', 'ForkServer', 'ForkedProcess', 'enabled',
           'forkable_module', 'server_for']

#: the modules a node is forked as (``python -m <module>``): the graph's nodes and the CLI
FORKABLE = (*NODE_MODULES.values(), 'geonn_ros.cli')
#: ``GEONN_ROS_FORK_SERVER=0`` in the supervisor's environment: every node exec'd fresh
ENV_SWITCH = 'GEONN_ROS_FORK_SERVER'
#: variables a forked node gets from its own request, whatever the server's were at its start
PER_NODE_ENV = ('ROS_DOMAIN_ID', 'GEONN_ROS_DOMAIN_LEASE')
#: prefixes of the variables the interpreter, numba, BLAS, rcl or the package read at import time:
#: groups whose environments differ in one of these get servers of their own (any other variable,
#: e.g. a test runner's, is only the node's)
IMPORT_TIME_ENV = ('PYTHON', 'NUMBA_', 'GEONN_ROS_', 'LD_', 'OPENBLAS_', 'OMP_', 'MKL_', 'AMENT_', 'LTTNG_',
                   'RMW_', 'RCUTILS_', 'VIRTUAL_ENV', 'PATH', 'HOME', 'LANG', 'LC_')
#: servers kept per process: when another one starts, idle ones beyond this are closed first
MAX_SERVERS = 2
#: the exit status of a node whose server died before reporting it (the node got its death signal)
LOST = 255
#: the server's command line and environment have room for this many bytes of a node's (so that
#: ``ps`` and ``/proc/<pid>/environ`` show the node's); ROOM_ENV holds the environment's room
TITLE_ROOM = 16384
ROOM_ENV = 'GEONN_ROS_FORK_SERVER_ROOM'
READY_TIMEOUT_S = 180.0            # the server's imports and kernel loads (compiles, on a cold cache)
SPAWN_TIMEOUT_S = 30.0
MODULE = 'geonn_ros.ros.forkserver'
_SERVER_CWD = '/'                  # the server's: it holds no caller's directory open
#: not `-m geonn_ros.ros.forkserver`: the package imports this module first (runpy would warn, run it twice)
_SERVER_MAIN = f'import sys; from {MODULE} import main; sys.exit(main())'
_MAX_MSG = 1 << 20


class ForkFailed(RuntimeError):
    """The server could not start or could not fork a node (the caller execs it instead)."""


def enabled(environ=None) -> bool:
    environ = os.environ if environ is None else environ
    return sys.platform.startswith('linux') and environ.get(ENV_SWITCH, '1').strip() != '0'


def forkable_module(argv) -> str | None:
    """The module ``argv`` runs if the server can fork it: ``[sys.executable, '-m', m, ...]``."""
    if len(argv) < 3 or str(argv[1]) != '-m' or str(argv[2]) not in FORKABLE:
        return None
    try:
        same = os.path.samefile(str(argv[0]), sys.executable)
    except OSError:
        return None
    return str(argv[2]) if same else None


# ---------------------------------------------------------------------------------- children

_PR_SET_PDEATHSIG = 1
try:
    _LIBC = ctypes.CDLL(None, use_errno=True)            # loaded here: nothing is loaded after fork
    _PRCTL = _LIBC.prctl
except (OSError, AttributeError):                         # not Linux: no parent-death signal
    _LIBC = _PRCTL = None


def _die_with_parent(parent_pid: int, death_signal: int | None) -> None:
    """In a fresh fork: ``death_signal`` from the kernel when the parent dies (``PR_SET_PDEATHSIG``)."""
    if death_signal is not None and _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, int(death_signal), 0, 0, 0)
        if os.getppid() != parent_pid:                    # the parent died before prctl: follow it now
            os.kill(os.getpid(), int(death_signal))


def child_setup(parent_pid: int, death_signal: int | None):
    """``preexec_fn`` of an exec'd child: default dispositions, empty mask, and die with the
    parent (runs after fork, before exec)."""
    def setup():
        signal.pthread_sigmask(signal.SIG_SETMASK, [])
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT):
            signal.signal(sig, signal.SIG_DFL)
        _die_with_parent(parent_pid, death_signal)
    return setup


# ---------------------------------------------------------------------------------- the supervisor's side

class ForkedProcess:
    """A node forked by the server: the part of ``subprocess.Popen`` a ProcessGroup uses."""

    stdin = stdout = stderr = None

    def __init__(self, server: ForkServer, rid: int, pid: int, args: list[str]):
        self._server, self._rid, self.pid, self.args, self.returncode = server, rid, pid, args, None

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self._server.status(self._rid, self.pid)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(self.args, timeout)
            self._server.pump(0.02)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def __repr__(self) -> str:
        return f'<ForkedProcess pid={self.pid} returncode={self.returncode}>'


class ForkServer:
    """One server process and the socket to it; :meth:`spawn` forks a node.

    Started with ``env`` (a ProcessGroup's environment); raises :class:`ForkFailed` if it does not
    report ready within ``ready_timeout`` [s] (``wait`` False: at the first :meth:`spawn`). The
    server exits when this process closes its end of the socket (at exit, or when it dies: the kernel
    closes it); started from the main thread it also gets ``death_signal`` when this process dies
    (``PR_SET_PDEATHSIG`` is tied to the starting thread, which another thread's end would trigger).
    Nodes are known by request id, not pid (a pid can come back). Thread-safe: one lock around the socket.
    """

    def __init__(self, env: dict, modules=FORKABLE, ready_timeout: float = READY_TIMEOUT_S,
                 death_signal: int = signal.SIGTERM, wait: bool = True):
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._lock = threading.RLock()
        self._sock = mine
        self._exits: dict[int, int] = {}               # request id -> exit status
        self._replies: dict[int, dict] = {}
        self._next = 0
        self._spawned: set[int] = set()               # request ids of the nodes forked
        self.dead = False
        self.owner = os.getpid()
        if threading.current_thread() is not threading.main_thread():
            death_signal = None
        self.modules = tuple(modules)
        try:
            argv = [sys.executable, '-c', _SERVER_MAIN, str(theirs.fileno()), '.' * TITLE_ROOM]
            self.process = subprocess.Popen(argv, env={**env, ROOM_ENV: '.' * TITLE_ROOM}, cwd=_SERVER_CWD,
                                            pass_fds=[theirs.fileno()],
                                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                            start_new_session=True, preexec_fn=child_setup(os.getpid(), death_signal))
        finally:
            theirs.close()
        self.pid = self.process.pid
        mine.send(json.dumps({'modules': self.modules}).encode())     # what to load (not on its command line)
        self._ready_by = time.monotonic() + ready_timeout
        if wait:
            self.ready()

    def ready(self) -> None:
        """Wait until the server has loaded what it forks (at once when it has); ForkFailed if it
        died or did not get there by its deadline (then it is closed)."""
        with self._lock:
            while 'ready' not in self._replies:
                if self.dead or time.monotonic() > self._ready_by:
                    late = not self.dead
                    self.close(kill=True)
                    raise ForkFailed('the fork server was not ready in time' if late else
                                     'the fork server exited before it was ready')
                self._pump(min(0.5, max(0.0, self._ready_by - time.monotonic())))

    # ------------------------------------------------------------ messages
    def _pump(self, timeout: float) -> None:
        """Read what the server sent, waiting up to ``timeout`` [s] for the first message."""
        if self.dead:
            if timeout > 0:
                time.sleep(timeout)                         # a caller polling a node of a dead server
            return
        wait = timeout
        while True:
            ready, _, _ = select.select([self._sock], [], [], wait)
            if not ready:
                return
            try:
                data = self._sock.recv(_MAX_MSG)
            except OSError:
                data = b''
            if not data:                                    # the server is gone
                self.dead = True
                return
            msg = json.loads(data)
            if 'exit' in msg:
                self._exits[int(msg['id'])] = int(msg['status'])
            elif 'ready' in msg:
                self._replies['ready'] = msg
            else:
                self._replies[int(msg['id'])] = msg
            wait = 0.0

    def pump(self, timeout: float = 0.0) -> None:
        with self._lock:
            self._pump(timeout)

    def live(self) -> int:
        """Nodes forked and not yet reported exited."""
        with self._lock:
            self._pump(0.0)
            return len(self._spawned - set(self._exits))

    def status(self, rid: int, pid: int) -> int | None:
        """The exit status of the node of request ``rid`` (process ``pid``): None while it runs;
        :data:`LOST` if the server died and the node is gone without a status."""
        with self._lock:
            self._pump(0.0)
            if rid in self._exits:
                return self._exits[rid]
            if not self.dead:
                return None
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return LOST
        except PermissionError:                             # the pid was reused by another user
            return LOST
        return None

    def spawn(self, module: str, args: list[str], env: dict, cwd: str, fds: tuple[int, int, int],
              death_signal: int | None, title: list[str] | None = None) -> ForkedProcess:
        """Fork ``python -m module *args`` with stdin/stdout/stderr ``fds``; a :class:`ForkedProcess`."""
        req = {'module': module, 'args': [str(a) for a in args], 'env': dict(env), 'cwd': str(cwd),
               'death_signal': None if death_signal is None else int(death_signal),
               'title': [str(a) for a in (title or [sys.executable, '-m', module, *args])]}
        self.ready()
        with self._lock:
            if self.dead:
                raise ForkFailed('the fork server has exited')
            self._next += 1
            rid = req['id'] = self._next
            try:
                socket.send_fds(self._sock, [json.dumps(req).encode()], list(fds))
            except OSError as exc:
                self.close(kill=True)
                raise ForkFailed(f'the fork server is gone ({exc})') from None
            deadline = time.monotonic() + SPAWN_TIMEOUT_S
            while rid not in self._replies:
                if self.dead or time.monotonic() > deadline:
                    late = not self.dead
                    self.close(kill=True)                   # never a late fork beside the exec'd fallback
                    raise ForkFailed('the fork server did not answer' if late else 'the fork server exited')
                self._pump(0.5)
            reply = self._replies.pop(rid)
            if 'error' in reply:
                raise ForkFailed(reply['error'])
            self._spawned.add(rid)
        return ForkedProcess(self, rid, int(reply['pid']), req['title'])

    def close(self, kill: bool = False) -> None:
        """Close the socket; the server then exits and its nodes get their death signal. ``kill``:
        SIGKILL it too (a server that failed: it must not fork or compile on)."""
        if kill and self.process.poll() is None:
            self.process.kill()
        with self._lock:
            self.dead = True
            try:
                self._sock.close()
            except OSError:
                pass
        try:
            self.process.wait(timeout=5.0)
        except (subprocess.TimeoutExpired, AttributeError):
            pass


_SERVERS: dict[tuple, ForkServer] = {}
_UNAVAILABLE: dict[tuple, str] = {}
_SERVERS_LOCK = threading.Lock()


def _key(env: dict) -> tuple:
    """What of ``env`` a server's imports can have read: the rest is set per node."""
    return tuple(sorted((k, v) for k, v in env.items()
                        if k.startswith(IMPORT_TIME_ENV) and k not in PER_NODE_ENV))


def _idle(server: ForkServer) -> bool:
    return server.dead or server.live() == 0


def server_for(env: dict, wait: bool = True) -> ForkServer | None:
    """This process's server for ``env`` (started at the first call), or None if it cannot run
    here (said once on stderr: the nodes are then exec'd, as without it). ``wait`` False: start it
    and return at once (a caller with other set-up to do meanwhile; the first spawn waits)."""
    key = _key(env)
    with _SERVERS_LOCK:
        if key in _UNAVAILABLE:
            return None
        server = _SERVERS.get(key)
        try:
            if server is None or server.dead:
                for other_key, other in list(_SERVERS.items()):
                    if len(_SERVERS) >= MAX_SERVERS and _idle(other):
                        other.close()
                        del _SERVERS[other_key]
                server = _SERVERS[key] = ForkServer(env, wait=False)
            if wait:
                server.ready()
        except (ForkFailed, OSError) as exc:
            _UNAVAILABLE[key] = str(exc)
            _SERVERS.pop(key, None)
            print(f'geonn-ros: {exc}; starting every node as a fresh process', file=sys.stderr, flush=True)
            return None
        return server


def _forget_servers() -> None:
    """In a fork of the owner (``os.fork``): its copies of the sockets closed, no server of its
    own; the servers stay the parent's (no lock taken: another thread may have held it at the fork)."""
    for server in list(_SERVERS.values()):
        try:
            server._sock.close()
        except OSError:
            pass
    _SERVERS.clear()


if hasattr(os, 'register_at_fork'):
    os.register_at_fork(after_in_child=_forget_servers)


@atexit.register
def _close_servers() -> None:
    """At exit (after launcher's handler has stopped every group: registered before it): close each
    server and reap it, so its nodes' CPU counts in this process's children (``/usr/bin/time``)."""
    for server in list(_SERVERS.values()):
        if server.owner == os.getpid():
            server.close()


# ---------------------------------------------------------------------------------- the server's side

def _proc_areas() -> tuple[int, int, int, int] | None:
    """(arg_start, arg_end, env_start, env_end) of this process: fields 48-51 of stat(5)."""
    try:
        with open('/proc/self/stat', 'rb') as f:
            fields = f.read().rsplit(b')', 1)[1].split()
        return int(fields[45]), int(fields[46]), int(fields[47]), int(fields[48])
    except (OSError, IndexError, ValueError):
        return None


def _overwrite(start: int, end: int, entries: list[bytes]) -> None:
    """Write NUL-terminated ``entries`` over [start, end), whole entries only, the rest NUL."""
    room, data = end - start, b''
    for e in entries:
        if len(data) + len(e) + 1 > room:
            break
        data += e + b'\0'
    ctypes.memmove(start, data + b'\0' * (room - len(data)), room)


def _set_title(argv: list[str], env: dict | None = None) -> None:
    """Write ``argv`` over this process's command line (``/proc/<pid>/cmdline``, what ``ps`` shows)
    and ``env`` over its initial environment (``/proc/<pid>/environ``), as far as their room goes
    (the server is started with room in both). Done once the interpreter holds its own copies (argv
    is copied at start-up; after ``os.environ`` was reset libc's ``environ`` no longer points into
    the area): what still does (glibc's program name, a value a C library cached from ``getenv`` in
    the server) reads the node's bytes from then on; nothing of ours does."""
    areas = _proc_areas()
    if areas is None:
        return
    arg_start, arg_end, env_start, env_end = areas
    _overwrite(arg_start, arg_end, [os.fsencode(a) for a in argv])
    if env is not None and env_end > env_start:
        first = [k for k in PER_NODE_ENV if k in env]       # what a reader looks for, kept if room runs out
        keys = first + [k for k in env if k not in first]
        _overwrite(env_start, env_end, [os.fsencode(f'{k}={env[k]}') for k in keys])


def _warm(modules) -> None:
    """Import the node modules and load (compile, on a cold cache) the kernels every node calls."""
    for name in modules:
        importlib.import_module(name)
    from .. import kernels
    kernels.warm_nodes()


def _send(sock, msg: dict) -> bool:
    try:
        sock.send(json.dumps(msg).encode())
        return True
    except OSError:
        return False


def _become_node(req: dict, fds: list[int], sock, wake: tuple[int, int], server_pid: int, setup_w: int):
    """In the fork: become the requested node; return its ``main``. One byte on ``setup_w`` once it
    is the node (its session, signals, cwd, environment): only then does the server give its pid."""
    signal.set_wakeup_fd(-1)
    for fd in wake:
        os.close(fd)
    sock.close()
    os.setsid()
    _die_with_parent(server_pid, req.get('death_signal'))
    for target, fd in enumerate(fds[:3]):
        os.dup2(fd, target)
    for fd in fds:
        if fd > 2:
            os.close(fd)
    # what a fresh interpreter starts with: Python's SIGINT handler, SIGPIPE ignored, the rest default
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT):
        signal.signal(sig, signal.SIG_DFL)
    signal.signal(signal.SIGPIPE, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_SETMASK, [])
    os.chdir(req['cwd'])
    if sys.path and sys.path[0] == '':                       # the server's `-c` put '' first; `-m` would the cwd
        sys.path[0] = req['cwd']
    os.environ.clear()
    os.environ.update(req['env'])
    _set_title(req['title'], req['env'])
    module = sys.modules[req['module']]
    sys.argv = [getattr(module, '__file__', req['module']), *req['args']]
    os.write(setup_w, b'\0')
    os.close(setup_w)
    return module.main


def _set_up(setup_r: int, timeout: float = SPAWN_TIMEOUT_S) -> str | None:
    """In the server: wait for the fork's set-up byte; None when it is the node, else the problem."""
    ready, _, _ = select.select([setup_r], [], [], timeout)
    data = os.read(setup_r, 4096) if ready else b''
    if data == b'\0':
        return None
    return data[1:].decode(errors='replace') or 'the fork exited during its set-up'


def serve(fd: int) -> object | None:
    """The server's loop. Returns None when the supervisor is gone; in a fork, the node's ``main``."""
    sock = socket.socket(fileno=fd)
    server_pid = os.getpid()
    hello = sock.recv(_MAX_MSG)
    if not hello:
        return None
    _warm(json.loads(hello)['modules'])
    _set_title([sys.executable, '-m', MODULE, f'(geonn-ros fork server of pid {os.getppid()})'])
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    os.set_blocking(wake_r, False)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGINT, signal.SIG_IGN)           # the supervisor ends it (EOF, SIGTERM)
    if not _send(sock, {'ready': server_pid}):
        return None
    ids: dict[int, int] = {}                                # node pid -> request id
    while True:
        readable, _, _ = select.select([sock, wake_r], [], [], 1.0)
        if wake_r in readable:
            try:
                os.read(wake_r, 4096)
            except BlockingIOError:
                pass
        while True:                                         # reap every node that exited
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            rid = ids.pop(pid, None)
            if rid is not None:                             # a fork that failed its set-up was refused
                _send(sock, {'exit': pid, 'id': rid, 'status': os.waitstatus_to_exitcode(status)})
        if sock not in readable:
            continue
        try:
            data, fds, _, _ = socket.recv_fds(sock, _MAX_MSG, 3)
        except OSError:
            return None
        if not data:
            return None                                     # the supervisor closed or died
        req = json.loads(data)
        try:
            if req['module'] not in sys.modules:
                raise ForkFailed(f'module {req["module"]} is not one this server loaded')
            for stream in (sys.stdout, sys.stderr):
                stream.flush()
            setup_r, setup_w = os.pipe()
            pid = os.fork()
        except (ForkFailed, OSError) as exc:
            for f in fds:
                os.close(f)
            _send(sock, {'id': req['id'], 'error': str(exc)})
            continue
        if pid == 0:
            try:
                os.close(setup_r)
                return _become_node(req, fds, sock, (wake_r, wake_w), server_pid, setup_w)
            except BaseException as exc:                    # noqa: BLE001 - never back into the server's loop
                try:
                    os.write(setup_w, b'E' + f'could not start {req["module"]}: {exc!r}'.encode())
                finally:
                    os._exit(70)
        os.close(setup_w)
        for f in fds:
            os.close(f)
        problem = _set_up(setup_r)
        os.close(setup_r)
        if problem is None:
            ids[pid] = req['id']
            _send(sock, {'id': req['id'], 'pid': pid})
        else:
            try:
                os.kill(pid, signal.SIGKILL)                # reaped by the loop; its status is nobody's
            except ProcessLookupError:
                pass
            _send(sock, {'id': req['id'], 'error': problem})


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    node_main = serve(int(argv[0]))
    if node_main is None:                                   # the server, once its supervisor is gone: it
        exit_now(0, participant=False)                      # imported rclpy, never initialized it
    # the node: exits as `python -m module` would (its modules' __main__ end by exit_now too), without
    # the interpreter's teardown once run_nodes has deleted its participant (exiting.participants)
    exit_now(node_main())


if __name__ == '__main__':
    sys.exit(main())
