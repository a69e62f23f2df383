"""The fork server (geonn_ros/ros/forkserver.py): a forked node is what an exec'd one would be.

One server per module (it costs a node's start-up once); the stand-in node is test/forkprobe.py,
loaded by the server as the package's node modules are. The graph tests run every node of every
graph through the server (ProcessGroup's default), so these tests check what a graph would not
show: the process's identity, environment and signals, the exit statuses, and the lifetimes.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from geonn_ros.graph_spec import node_argv
from geonn_ros.ros import forkserver
from geonn_ros.ros.forkserver import LOST, ForkedProcess, ForkServer, forkable_module
from geonn_ros.ros.launcher import ProcessGroup, ros_env

TEST = Path(__file__).resolve().parent


def _env(**extra):
    env = ros_env()
    env['PYTHONPATH'] = os.pathsep.join([str(TEST), env.get('PYTHONPATH', '')]).rstrip(os.pathsep)
    env.update(extra)
    return env


@pytest.fixture(scope='module')
def server():
    s = ForkServer(_env(FORKPROBE_SERVER='at start'), modules=('forkprobe',))
    yield s
    s.close()


def _spawn(server, tmp_path, args, env=None, death_signal=signal.SIGTERM, name='probe'):
    out = open(tmp_path / f'{name}.out', 'wb')
    err = open(tmp_path / f'{name}.err', 'wb')
    null = os.open(os.devnull, os.O_RDONLY)
    try:
        return server.spawn('forkprobe', args, env if env is not None else _env(), str(tmp_path),
                            (null, out.fileno(), err.fileno()), death_signal)
    finally:
        os.close(null)
        out.close()
        err.close()


def _gone(pid: int, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:
            if open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()[0] == 'Z':
                return True
        except OSError:
            return True
        time.sleep(0.02)
    return False


def _wait_text(path: Path, text: str, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while text not in path.read_text():
        assert time.monotonic() < deadline, f'{text!r} not in {path}: {path.read_text()!r}'
        time.sleep(0.02)


def test_only_a_package_node_run_by_this_interpreter_is_forkable():
    assert forkable_module([sys.executable, '-m', 'geonn_ros.nodes.agent', '--ros-args']) == 'geonn_ros.nodes.agent'
    assert forkable_module([sys.executable, '-m', 'geonn_ros.cli', 'replay']) == 'geonn_ros.cli'
    assert forkable_module([sys.executable, '-m', 'json.tool']) is None            # not a node of ours
    assert forkable_module([sys.executable, '-c', 'pass']) is None
    assert forkable_module(['/bin/sh', '-m', 'geonn_ros.nodes.agent']) is None      # another program
    assert forkable_module(['ip', 'netns', 'exec', 'h1', sys.executable, '-m', 'geonn_ros.nodes.agent']) is None
    assert forkable_module([sys.executable]) is None


def test_a_forked_node_has_its_own_session_env_cwd_argv_signals_and_exit_status(server, tmp_path):
    env = _env(FORKPROBE_MINE='yes', ROS_DOMAIN_ID='77')
    p = _spawn(server, tmp_path, ['report', '3'], env=env)
    assert isinstance(p, ForkedProcess)
    assert p.wait(30) == 3
    seen = json.loads((tmp_path / 'probe.out').read_text())
    assert seen['pid'] == p.pid and seen['pgid'] == p.pid and seen['sid'] == p.pid     # its own session
    assert seen['ppid'] == server.pid
    assert seen['cwd'] == str(tmp_path) and seen['path0'] == str(tmp_path)   # as `python -m` run there
    assert seen['env'] == {'FORKPROBE_MINE': 'yes', 'ROS_DOMAIN_ID': '77'}           # the request's, not the server's
    assert seen['argv'][1:] == ['report', '3'] and seen['argv'][0].endswith('forkprobe.py')
    assert seen['cmdline'] == [sys.executable, '-m', 'forkprobe', 'report', '3']     # what ps shows
    environ = dict(e.split('=', 1) for e in seen['environ'])                         # /proc/<pid>/environ
    assert environ['ROS_DOMAIN_ID'] == '77' and environ['FORKPROBE_MINE'] == 'yes'
    assert 'FORKPROBE_SERVER' not in environ and forkserver.ROOM_ENV not in environ
    assert seen['sigint_is_python_default'] and seen['sigterm'] == int(signal.SIG_DFL)
    assert seen['sigchld'] == int(signal.SIG_DFL) and seen['sigpipe'] == int(signal.SIG_IGN)
    assert seen['mask'] == []
    assert (tmp_path / 'probe.err').read_text() == 'to stderr\n'


def test_exit_by_signal_and_by_exception_are_reported_as_popen_would(server, tmp_path):
    p = _spawn(server, tmp_path, ['sleep'], name='sleeper')
    _wait_text(tmp_path / 'sleeper.out', 'sleeping')
    assert p.poll() is None
    with pytest.raises(subprocess.TimeoutExpired):
        p.wait(0.2)
    p.send_signal(signal.SIGINT)                       # Python's handler: KeyboardInterrupt, then death by SIGINT
    assert p.wait(10) == -signal.SIGINT
    q = _spawn(server, tmp_path, ['sleep'], name='killed')
    _wait_text(tmp_path / 'killed.out', 'sleeping')
    q.kill()
    assert q.wait(10) == -signal.SIGKILL
    r = _spawn(server, tmp_path, ['raise'], name='raiser')
    assert r.wait(10) == 1
    assert 'RuntimeError: forkprobe raised' in (tmp_path / 'raiser.err').read_text()


def test_a_module_the_server_did_not_load_or_a_fork_that_cannot_set_up_is_refused(server, tmp_path):
    with pytest.raises(forkserver.ForkFailed, match='not one this server loaded'):
        server.spawn('json.tool', [], _env(), str(tmp_path), (0, 1, 2), None)
    with pytest.raises(forkserver.ForkFailed, match='could not start forkprobe.*No such file'):
        server.spawn('forkprobe', ['report', '0'], _env(), str(tmp_path / 'missing'), (0, 1, 2), None)
    p = _spawn(server, tmp_path, ['report', '0'], name='after')      # the server goes on
    assert p.wait(30) == 0


def test_nodes_die_with_their_server_and_are_reported_lost(tmp_path):
    s = ForkServer(_env(), modules=('forkprobe',))
    try:
        p = _spawn(s, tmp_path, ['sleep'])
        _wait_text(tmp_path / 'probe.out', 'sleeping')
        os.kill(s.pid, signal.SIGKILL)
        assert _gone(p.pid), 'the node outlived its server'
        deadline = time.monotonic() + 10
        while p.poll() is None:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert p.returncode == LOST
        with pytest.raises(forkserver.ForkFailed):
            _spawn(s, tmp_path, ['sleep'], name='after')
    finally:
        s.close()


OWNER = '''
import os, sys, time
from geonn_ros.graph_spec import node_argv
from geonn_ros.ros.launcher import ProcessGroup
group = ProcessGroup(env=dict(os.environ), log_dir=sys.argv[1], fork_server=True)
p = group.start('agent_1', node_argv('agent', {'id': 1, 'config': sys.argv[2], 'autostart': False}))
print(type(p).__name__, p.pid, flush=True)
while True:
    time.sleep(0.05)
'''


def test_a_group_forks_a_package_node_and_it_dies_with_the_groups_owner(tmp_path):
    """ProcessGroup forks an agent node through the server (a child of the server, not of the
    owner); SIGKILL of the owner takes the server down (its death signal), and the server the node."""
    owner = subprocess.Popen([sys.executable, '-c', OWNER, str(tmp_path), str(TEST.parent / 'config' / 'paper.yaml')],
                             env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
    try:
        line = owner.stdout.readline().split()
        assert line and line[0] == 'ForkedProcess', owner.stderr.read() if owner.poll() is not None else line
        node = int(line[1])
        kids = [int(p) for t in os.listdir(f'/proc/{owner.pid}/task')
                for p in open(f'/proc/{owner.pid}/task/{t}/children').read().split()]
        assert len(kids) == 1                          # the server; the node is the server's child
        server_pid = kids[0]
        assert f'fork server of pid {owner.pid}' in open(f'/proc/{server_pid}/cmdline', 'rb').read().decode()
        assert open(f'/proc/{node}/stat').read().rsplit(')', 1)[1].split()[1] == str(server_pid)
        _wait_text(tmp_path / 'agent_1.err', 'waiting to be configured', timeout=60)
        os.kill(owner.pid, signal.SIGKILL)
        owner.wait(10)
        assert _gone(server_pid), 'the fork server outlived its owner'
        assert _gone(node), 'the node outlived its server'
    finally:
        if owner.poll() is None:
            owner.kill()
            owner.wait(10)


def test_without_the_server_a_group_execs_as_before(tmp_path):
    with ProcessGroup(env=ros_env(), log_dir=tmp_path, fork_server=False) as group:
        p = group.start('help', [sys.executable, '-m', 'geonn_ros.cli', '--help'])
        assert isinstance(p, subprocess.Popen)
        assert group.wait_for('help', timeout=60) == {'help': 0}
    assert 'usage: geonn-ros' in (tmp_path / 'help.out').read_text()


def test_a_group_reports_a_forked_nodes_exit_status_and_output(tmp_path):
    with ProcessGroup(env=ros_env(), log_dir=tmp_path, fork_server=True) as group:
        ok = group.start('help', [sys.executable, '-m', 'geonn_ros.cli', '--help'])
        bad = group.start('bad', [sys.executable, '-m', 'geonn_ros.cli', 'no-such-command'])
        assert isinstance(ok, ForkedProcess) and isinstance(bad, ForkedProcess)
        assert ok.args == [sys.executable, '-m', 'geonn_ros.cli', '--help']        # as Popen's args
        assert group.wait_for(timeout=60) == {'help': 0, 'bad': 2}
    assert 'usage: geonn-ros' in (tmp_path / 'help.out').read_text()
    assert 'no-such-command' in (tmp_path / 'bad.err').read_text()


def _shared_memory_files(pid: int) -> set[str]:
    """The Fast DDS shared-memory files the process holds open and no other process does: its data
    segment's lock (``fastrtps_<id>_el``). Its ports' locks (``fastrtps_port<n>_el``) are held by
    every participant listening on that port, another test's graph among them."""
    out = set()
    for fd in os.listdir(f'/proc/{pid}/fd'):
        try:
            target = os.readlink(f'/proc/{pid}/fd/{fd}')
        except OSError:
            continue
        if target.startswith('/dev/shm/fastrtps_') and not target.startswith('/dev/shm/fastrtps_port'):
            out.add(target)
    return out


def _waiting_agent(group, tmp_path):
    """(process, its own shared-memory files): agent 1 forked by ``group``, waiting to be configured."""
    p = group.start('agent_1', node_argv('agent', {'id': 1, 'config': str(TEST.parent / 'config' / 'paper.yaml'),
                                                   'autostart': False}))
    assert isinstance(p, ForkedProcess)
    _wait_text(tmp_path / 'agent_1.err', 'waiting to be configured', timeout=60)
    held = _shared_memory_files(p.pid)
    assert held, 'the node holds no Fast DDS shared-memory file: is shared memory off here?'
    return p, held


def test_a_forked_node_that_ends_leaves_no_shared_memory_file(tmp_path):
    """rmw_fastrtps uses shared memory on LOCALHOST; Fast DDS removes a participant's files in /dev/shm
    when the participant is deleted (or by its exit handlers). A forked node ends without the
    interpreter's teardown once run_nodes deleted its participant (geonn_ros.exiting): nothing left."""
    with ProcessGroup(env=ros_env(), log_dir=tmp_path, fork_server=True) as group:
        p, held = _waiting_agent(group, tmp_path)
        p.send_signal(signal.SIGINT)
        assert group.wait_for('agent_1', timeout=30) == {'agent_1': 0}
    assert not [f for f in held | {f[:-len('_el')] for f in held} if os.path.exists(f)]   # segment and lock


def test_a_killed_nodes_shared_memory_is_removed_when_its_group_stops(tmp_path):
    """SIGKILL skips Fast DDS's exit handlers, so the segment stays in /dev/shm; a group whose child
    ended by a signal removes the segments nobody holds a lock on (launcher.remove_dead_fastdds_segments)."""
    with ProcessGroup(env=ros_env(), log_dir=tmp_path, fork_server=True) as group:
        p, held = _waiting_agent(group, tmp_path)
        deadline = time.monotonic() + 30
        while any(time.time() - os.stat(f).st_mtime < 2.5 for f in held):      # past the cleanup's grace time
            assert time.monotonic() < deadline
            time.sleep(0.1)
        p.kill()
        assert group.wait_for('agent_1', timeout=30) == {'agent_1': -signal.SIGKILL}
        assert all(os.path.exists(f) for f in held)             # killed: nothing of Fast DDS removed them
    assert group.returncodes['agent_1'] == -signal.SIGKILL
    assert not [f for f in held | {f[:-len('_el')] for f in held} if os.path.exists(f)]
