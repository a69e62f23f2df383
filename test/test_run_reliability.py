"""`geonn-ros run` under faults (launch_testing style: the real CLI, real node processes).

- SIGTERM / SIGKILL of `run` mid-run: no node survives it, the recording is finalized.
- ROS domains: two runs in one domain at once, a foreign node in the domain: refused (exit 2).
- Degraded lockstep (a leader stopped past the wrench timeout, a rogue NaN pose publisher):
  exit 3, the counts on stderr, the logs kept where the message says.
- The one-line contract: every bad input refused in one line (exit 2) before any node starts.

Every `run` here is started without a ROS_DOMAIN_ID (it leases its own) unless the test is about
the domain; the `runs` fixture kills, by PID, whatever a test left running (the run and its nodes).
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
from support import in_process

from geonn_ros.bag import BagReader, BagTruncatedWarning
from geonn_ros.ros.launcher import LEASE_ENV, DomainLease
from geonn_ros.run_cli import _ProgressLine, _StopOnSignals
from geonn_ros.verdict import degradation, describe_degradation

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'paper.yaml'
RUN = ['run', '--config', str(CONFIG)]                   # `geonn-ros run` on the paper scenario
CLI = [sys.executable, '-m', 'geonn_ros.cli', *RUN]
UP_TIMEOUT = 90.0                       # [s] wall: six processes importing on 2 loaded vCPUs
#: [s] wall for every node of a failed run to be gone: `run` gives them its end grace
#: (run.END_STOP_GRACE_S, 20 s) before SIGKILL; ~0.45 CPU-s each to exit, on a loaded CI machine
GONE_S = 30.0
#: [s] a run that fails "at once" (a node killed or stopped mid-run): 5 s to notice a stopped node,
#: then the stop's stages (a stopped leader holds its peers' exit flush); the rest of the 30 s
#: run is 130 s of wall time or more here, so this still tells "at once" from "at the end"
AT_ONCE_S = 45.0


def run_env(domain: int | None = None) -> dict:
    """The test session's environment without its domain (the run leases one) or with ``domain``."""
    env = {k: v for k, v in os.environ.items() if k not in ('ROS_DOMAIN_ID', LEASE_ENV)}
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if domain is not None:
        env['ROS_DOMAIN_ID'] = str(domain)
    return env


def free_domain() -> int:
    """A domain no one holds now (taken and given back: the runs under test lease it themselves)."""
    with DomainLease() as lease:
        return lease.domain_id


class Run:
    """One `geonn-ros run` subprocess; stdout/stderr to files; its nodes found through /proc."""

    def __init__(self, tmp: Path, name: str, args, env: dict):
        self.out, self.err = tmp / f'{name}.out', tmp / f'{name}.err'
        with open(self.out, 'wb') as out, open(self.err, 'wb') as err:
            self.popen = subprocess.Popen(CLI + [str(a) for a in args], stdout=out, stderr=err, env=env,
                                          stdin=subprocess.DEVNULL, cwd=ROOT)
        self.seen: set[int] = set()

    @property
    def pid(self) -> int:
        return self.popen.pid

    def children(self) -> dict[int, str]:
        """pid -> command line of each live descendant of the run (its nodes are children of its
        fork server, ``ros.forkserver``, or its own when exec'd)."""
        kids = {}
        todo = [self.pid]
        while todo:
            parent = todo.pop()
            try:
                tasks = os.listdir(f'/proc/{parent}/task')
            except OSError:
                continue
            for t in tasks:
                try:
                    pids = open(f'/proc/{parent}/task/{t}/children').read().split()
                except OSError:
                    continue
                for p in map(int, pids):
                    try:
                        kids[p] = open(f'/proc/{p}/cmdline', 'rb').read().rstrip(b'\0').replace(b'\0', b' ').decode()
                    except OSError:
                        continue
                    todo.append(p)
        self.seen |= set(kids)
        return kids

    def wait_nodes(self, n: int, timeout: float = UP_TIMEOUT) -> dict[int, str]:
        deadline = time.monotonic() + timeout
        while True:
            kids = {p: c for p, c in self.children().items() if 'geonn_ros.nodes.' in c}
            if len(kids) >= n:
                return kids
            assert self.popen.poll() is None, f'run exited with {self.popen.returncode}: {self.stderr()}'
            assert time.monotonic() < deadline, f'only {len(kids)} of {n} nodes after {timeout} s'
            time.sleep(0.05)

    def logs(self, timeout: float = UP_TIMEOUT) -> Path:
        """The run's log directory, from the plant's command line (summary_out:=<logs>/plant.json)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for cmd in self.children().values():
                if 'geonn_ros.nodes.plant' in cmd:
                    arg = next(a for a in cmd.split() if a.startswith('summary_out:='))
                    return Path(arg.split(':=', 1)[1]).parent
            assert self.popen.poll() is None, self.stderr()
            time.sleep(0.05)
        raise AssertionError('no plant started')

    def wait_stepping(self, timeout: float = UP_TIMEOUT) -> Path:
        """Until the plant logged 'graph up' (it takes step 0 right after); returns the log directory."""
        logs = self.logs()
        deadline = time.monotonic() + timeout
        while 'graph up' not in _read(logs / 'plant.err'):
            assert self.popen.poll() is None, self.stderr()
            assert time.monotonic() < deadline, f'the plant did not start stepping: {_read(logs / "plant.err")}'
            time.sleep(0.05)
        return logs

    def domain(self) -> int:
        kid = next(iter(self.wait_nodes(1)))
        env = open(f'/proc/{kid}/environ', 'rb').read().split(b'\0')
        return int(next(e for e in env if e.startswith(b'ROS_DOMAIN_ID=')).split(b'=', 1)[1])

    def wait(self, timeout: float = 300.0) -> int:
        return self.popen.wait(timeout=timeout)

    def stderr(self) -> str:
        return _read(self.err)

    def stdout(self) -> str:
        return _read(self.out)

    def kill_all(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait(10)
        for p in self.seen:
            signal_if_alive(p, signal.SIGKILL)


def _read(path: Path) -> str:
    try:
        return path.read_text(errors='replace')
    except OSError:
        return ''


def signal_if_alive(pid: int, sig: int) -> None:
    """``sig`` to ``pid`` if it is still there (cleanup: `run` may have killed it meanwhile, and a
    ProcessLookupError in a ``finally`` would hide the test's own failure)."""
    if alive(pid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)


def alive(pid: int) -> bool:
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except OSError:
        return False


def error_lines(text: str) -> list[str]:
    """stderr without the progress lines."""
    return [ln for ln in text.splitlines() if ln.strip() and not ln.startswith('run: ')]


@pytest.fixture
def runs(tmp_path):
    started: list[Run] = []

    def start(args, env=None, name=None):
        env = {**(env or run_env()), 'TMPDIR': str(tmp_path)}     # the logs a run keeps land in tmp_path
        r = Run(tmp_path, name or f'run{len(started)}', args, env)
        started.append(r)
        return r
    yield start
    for r in started:
        r.kill_all()


# ----------------------------------------------------------------------------------------------
# 9.1: SIGTERM stops the run in order; SIGKILL leaves no node; the recording reads

@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGKILL], ids=['SIGTERM', 'SIGKILL'])
def test_stopping_run_leaves_no_node_and_a_finalized_recording(sig, runs, tmp_path):
    bag = tmp_path / 'stopped.mcap'
    bag.write_bytes(b'an older file')                          # replaced: --overwrite
    run = runs(['--duration', 60, '--record', bag, '--overwrite', '--json'])
    kids = run.wait_nodes(6)                                   # recorder, leader, 3 agents, plant
    run.wait_stepping()
    deadline = time.monotonic() + UP_TIMEOUT
    while not bag.exists() or bag.stat().st_size < 200_000:    # some steps recorded (flushed each 1 s)
        assert time.monotonic() < deadline and run.popen.poll() is None, run.stderr()
        time.sleep(0.1)
    run.children()
    os.kill(run.pid, sig)
    rc = run.wait(60)
    deadline = time.monotonic() + GONE_S
    while any(alive(p) for p in run.seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = {p: kids.get(p, '?') for p in run.seen if alive(p)}
    assert not left, f'nodes outlived `run` ({sig.name}): {left}'
    if sig == signal.SIGTERM:
        assert rc == 130, run.stderr()
        lines = error_lines(run.stderr())
        assert lines == [f'geonn-ros run: interrupted by SIGTERM: every node stopped; the recording {bag} '
                         'was finalized'], run.stderr()
    else:
        assert rc == -signal.SIGKILL
    with warnings.catch_warnings():
        warnings.simplefilter('error', BagTruncatedWarning)    # finalized: summary and footer written
        reader = BagReader(bag)
    counts = reader.message_counts()
    assert counts['/clock'] > 10 and counts['/agent_1/wrench'] > 10, counts          # the steps so far


# ----------------------------------------------------------------------------------------------
# 9.2: one domain, one run

def test_two_runs_in_one_domain_at_once_one_is_refused(runs):
    domain = free_domain()
    env = run_env(domain)
    a = runs(['--duration', 0.3, '--json', '--quiet'], env, 'a')
    b = runs(['--duration', 0.3, '--json', '--quiet'], env, 'b')
    codes = {'a': a.wait(), 'b': b.wait()}
    assert sorted(codes.values()) == [0, 2], (codes, a.stderr(), b.stderr())
    ok, refused = (a, b) if codes['a'] == 0 else (b, a)
    lines = error_lines(refused.stderr())
    assert len(lines) == 1 and f'ROS_DOMAIN_ID={domain}' in lines[0], refused.stderr()
    assert 'Traceback' not in refused.stderr() and refused.stdout() == ''
    out = json.loads(ok.stdout())
    assert out['steps'] == 300 and 'degraded' not in out, ok.stderr()
    assert all(x['missed_steps'] == 0 and x['bad_input_steps'] == 0 for x in out['agents'])
    assert error_lines(ok.stderr()) == [], ok.stderr()


class Intruder:
    """A plain rclpy node in ``domain`` that is not part of any run (its own context)."""

    def __init__(self, domain: int, name: str = 'intruder'):
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions
        self.rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context, enable_rosout=False,
                                      start_parameter_services=False)

    def close(self):
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


def wait_clock_past(domain: int, t_s: float, run, timeout: float = 60.0) -> None:
    """Until ``/clock`` in ``domain`` has passed ``t_s`` [s], heard by a node that only listens (a
    ros2cli daemon's name: passive, so the run does not count it as foreign)."""
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock

    import msg_adapters as ma
    from geonn_ros.nodes.common import LOCKSTEP_QOS
    from geonn_ros.units import NS_PER_S
    probe = Intruder(domain, name='_ros2cli_daemon_0_clock')
    seen = []
    try:
        probe.node.create_subscription(Clock, '/clock', lambda c: seen.append(ma.clock_to_ns(c)), LOCKSTEP_QOS)
        executor = SingleThreadedExecutor(context=probe.context)
        executor.add_node(probe.node)
        deadline = time.monotonic() + timeout
        while not (seen and max(seen) > t_s * NS_PER_S):
            assert run.popen.poll() is None, run.stderr()
            assert time.monotonic() < deadline, f'/clock did not pass {t_s} s within {timeout} s (heard {seen[-3:]})'
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown(timeout_sec=1.0)
    finally:
        probe.close()


def test_a_domain_with_a_foreign_node_is_refused(runs):
    domain = free_domain()
    intruder = Intruder(domain)
    try:
        r = runs(['--duration', 0.2, '--json', '--quiet'], run_env(domain))
        assert r.wait() == 2, r.stderr()
        lines = error_lines(r.stderr())
        # seen before the first node starts (or, on a slow discovery, by name before step 0)
        assert len(lines) == 1 and '/intruder' in lines[0] and f'ROS_DOMAIN_ID={domain}' in lines[0], r.stderr()
        assert 'refusing to share the domain' in lines[0] and r.stdout() == ''
        # a domain chosen automatically is skipped for the next free one instead
        auto = runs(['--duration', 0.2, '--json', '--quiet'], run_env())
        assert auto.wait() == 0, auto.stderr()
        notes = error_lines(auto.stderr())                     # seen at once, or by name before step 0
        assert notes and all(n.startswith('geonn-ros run: note: ') for n in notes), notes
        assert notes[-1].startswith(f'geonn-ros run: note: ROS domains [{domain}] have nodes of others'), notes
        assert json.loads(auto.stdout())['steps'] == 200
    finally:
        intruder.close()


def test_a_node_named_like_a_ros2cli_daemon_that_publishes_is_foreign(runs):
    """Only a daemon that just listens is passive: the name alone does not let a publisher in."""
    from geometry_msgs.msg import PoseStamped
    domain = free_domain()
    evil = Intruder(domain, name='_ros2cli_daemon_evil')
    evil.node.create_publisher(PoseStamped, '/leader/pose', 10)
    try:
        r = runs(['--duration', 0.2, '--json', '--quiet'], run_env(domain))
        assert r.wait() == 2, r.stderr()
        lines = error_lines(r.stderr())
        assert len(lines) == 1 and '_ros2cli_daemon_evil' in lines[0] and 'refusing to share' in lines[0], lines
    finally:
        evil.close()
    daemon = Intruder(domain, name='_ros2cli_daemon_0_1')   # listens only: not foreign
    try:
        r = runs(['--duration', 0.2, '--json', '--quiet'], run_env(domain))
        assert r.wait() == 0, r.stderr()
    finally:
        daemon.close()


# ----------------------------------------------------------------------------------------------
# 9.3: a degraded lockstep run says so, keeps its logs, exits 3

def test_a_stopped_leader_degrades_the_run(runs, tmp_path):
    run = runs(['--duration', 1.5, '--json', '--quiet'])
    kids = run.wait_nodes(5)
    logs = run.wait_stepping()
    leader = next(p for p, c in kids.items() if 'geonn_ros.nodes.leader' in c)
    # Stopped at step 0 the plant would wait first_wrench_timeout (10 s), longer than the run lets a
    # node stay stopped (5 s, a failed run): stop the leader once the graph is past step 0.
    wait_clock_past(run.domain(), 0.005, run)
    os.kill(leader, signal.SIGSTOP)
    try:                                                      # until the plant timed out on a wrench (2 s)
        deadline = time.monotonic() + 60
        while 'no wrench from agents' not in _read(logs / 'plant.err'):
            assert run.popen.poll() is None and time.monotonic() < deadline, run.stderr()
            time.sleep(0.05)
    finally:
        signal_if_alive(leader, signal.SIGCONT)
    assert run.wait() == 3, run.stderr()
    lines = error_lines(run.stderr())
    assert len(lines) == 1 and lines[0].startswith('geonn-ros run: degraded lockstep run'), run.stderr()
    assert f'logs kept in {logs}' in lines[0], lines
    assert logs.is_relative_to(tmp_path)
    assert (logs / 'plant.err').exists() and 'no wrench from agents' in _read(logs / 'plant.err')
    out = json.loads(run.stdout())
    # which agents go silent depends on which of them the stopped leader's last state reached (the
    # leader may stop between its deliveries: one CI run had agent 2 alone): at least one, each named
    zero = out['degraded']['zero_wrench_steps']
    assert zero and all(n >= 1 for n in zero.values()), zero
    assert 'zero wrench steps {' + ', '.join(f'{i}: {n}' for i, n in zero.items()) + '}' in lines[0], (lines, zero)
    assert {str(x['id']): x['missed_steps'] for x in out['agents'] if x['missed_steps']} == zero, out['agents']


def test_a_rogue_nan_pose_publisher_degrades_the_run(runs):
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock

    from geonn_ros.nodes.common import LOCKSTEP_QOS
    run = runs(['--duration', 2.0, '--json', '--quiet'])
    domain = run.domain()
    run.wait_stepping()
    rogue = Intruder(domain, 'rogue')
    try:
        pub = rogue.node.create_publisher(PoseStamped, '/agent_1/pose', LOCKSTEP_QOS)
        msg = PoseStamped()
        msg.pose.position.x = math.nan
        msg.pose.orientation.w = 1.0

        sent = []

        def on_clock(c):                                       # a NaN pose for this step and the next
            if len(sent) >= 20:                                # a few: agent_1 is not zeroed all run
                return
            sent.append(c)
            for dt_ns in (0, 1_000_000):
                ns = c.clock.sec * 1_000_000_000 + c.clock.nanosec + dt_ns
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
                pub.publish(msg)
        rogue.node.create_subscription(Clock, '/clock', on_clock, LOCKSTEP_QOS)
        executor = SingleThreadedExecutor(context=rogue.context)
        executor.add_node(rogue.node)
        # in the graph until the run ends: the run counts publishers once a second, and a watch
        # that discovers the rogue late on a loaded machine must still see it
        end = time.monotonic() + 300.0
        while time.monotonic() < end and run.popen.poll() is None:
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown(timeout_sec=1.0)
    finally:
        rogue.close()
    assert run.wait() == 3, run.stderr()
    lines = error_lines(run.stderr())
    assert len(lines) == 1 and 'degraded lockstep run' in lines[0], run.stderr()
    assert 'duplicate publishers {/agent_1/pose: 2}' in lines[0], lines
    assert Path(lines[0].rsplit('logs kept in ', 1)[1]).is_dir()
    out = json.loads(run.stdout())
    assert out['degraded']['duplicate_publishers'] == {'/agent_1/pose': 2}


def test_gave_up_after_timeout_names_kept_logs(runs):
    run = runs(['--duration', 5, '--timeout', 3, '--json', '--quiet'])
    assert run.wait() == 1, run.stderr()
    lines = error_lines(run.stderr())
    assert len(lines) == 1 and lines[0].startswith('geonn-ros run: error: gave up after --timeout 3 s'), lines
    logs = Path(lines[0].rsplit('logs in ', 1)[1])
    assert logs.is_dir() and (logs / 'plant.err').exists(), lines       # named, so kept
    deadline = time.monotonic() + GONE_S
    while any(alive(p) for p in run.seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in run.seen if alive(p)]


# ----------------------------------------------------------------------------------------------
# start-up: a node that dies or hangs before it is configured ends the run at once, named

def _node_pid(run, name: str, timeout: float = UP_TIMEOUT) -> int:
    """The pid of the run's node ``name`` (its -r __node:= remap or module), as soon as it exists."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for pid, cmd in run.children().items():
            if f'__node:={name} ' in cmd + ' ' or (name in ('leader', 'plant') and f'geonn_ros.nodes.{name} ' in cmd):
                return pid
        assert run.popen.poll() is None, run.stderr()
        time.sleep(0.01)
    raise AssertionError(f'no {name} process within {timeout} s')


def test_a_node_killed_during_start_up_fails_the_run_at_once_naming_it(runs):
    run = runs(['--duration', 5, '--json', '--quiet'])
    os.kill(_node_pid(run, 'agent_2'), signal.SIGKILL)         # before it could be configured
    t = time.monotonic()
    assert run.wait(120) == 1, run.stderr()
    lines = error_lines(run.stderr())
    assert len(lines) == 1 and lines[0].startswith('geonn-ros run: error: agent_2: was killed by SIGKILL while '
                                                   'the run waited for '), lines
    assert time.monotonic() - t < 30.0                          # not the --timeout (170 s)
    deadline = time.monotonic() + GONE_S
    while any(alive(p) for p in run.seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in run.seen if alive(p)]


def test_a_node_that_hangs_before_configure_fails_the_run_naming_what_it_did(runs):
    run = runs(['--duration', 5, '--json', '--quiet', '--stall-timeout', 8])
    pid = _node_pid(run, 'agent_1')
    os.kill(pid, signal.SIGSTOP)                                # hangs while it starts
    try:
        assert run.wait(120) == 1, run.stderr()
    finally:
        signal_if_alive(pid, signal.SIGKILL)
    lines = error_lines(run.stderr())
    assert len(lines) == 1 and lines[0].startswith('geonn-ros run: error: agent_1: still '), lines
    assert 'without progress (the run waited for ' in lines[0], lines
    deadline = time.monotonic() + GONE_S
    while any(alive(p) for p in run.seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in run.seen if alive(p)]


# ----------------------------------------------------------------------------------------------
# while stepping: a node that dies or stays stopped, a plant shut down from outside: exit 1 at once

def _wait_gone(run):
    deadline = time.monotonic() + GONE_S
    while any(alive(p) for p in run.seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in run.seen if alive(p)]


def test_an_agent_killed_mid_run_ends_the_run_at_once_naming_it(runs):
    run = runs(['--duration', 30, '--json', '--quiet'])
    run.wait_stepping()
    os.kill(_node_pid(run, 'agent_3'), signal.SIGKILL)
    t = time.monotonic()
    assert run.wait(120) == 1, run.stderr()
    assert time.monotonic() - t < AT_ONCE_S                     # not the rest of the 30 s run
    lines = error_lines(run.stderr())
    assert len(lines) == 1 and lines[0].startswith('geonn-ros run: error: agent_3 was killed by SIGKILL at sim '
                                                   'time '), lines
    _wait_gone(run)


def test_a_node_stopped_mid_run_ends_the_run_within_seconds(runs):
    run = runs(['--duration', 30, '--json', '--quiet'])
    run.wait_stepping()
    pid = _node_pid(run, 'leader')
    os.kill(pid, signal.SIGSTOP)
    t = time.monotonic()
    try:
        assert run.wait(120) == 1, run.stderr()
    finally:
        signal_if_alive(pid, signal.SIGKILL)
    assert time.monotonic() - t < AT_ONCE_S
    lines = error_lines(run.stderr())
    assert len(lines) == 1 and 'leader has been stopped (SIGSTOP or a debugger) for 5 s' in lines[0], lines
    _wait_gone(run)


def test_a_plant_shut_down_from_outside_is_a_failure_not_a_short_clean_run(runs):
    from geonn_ros.ros.graph_watch import GraphWatch
    run = runs(['--duration', 30, '--json', '--quiet'])
    run.wait_stepping()
    with GraphWatch(run.domain(), name='_foreign_orchestrator') as foreign:
        assert foreign.change_state(['plant'], 'shutdown', 30.0) == []
    assert run.wait(120) == 1, run.stderr()
    lines = error_lines(run.stderr())
    assert len(lines) == 1 and lines[0].startswith('geonn-ros run: error: the plant ended after '), lines
    assert ' of 30000 steps' in lines[0], lines
    _wait_gone(run)


# ----------------------------------------------------------------------------------------------
# one line, exit 2, before any node starts

BAD_INPUT = [  # (id, argv with {tmp} {existing} {file} filled in, what the one line must say)
    ('timeout-negative', ['--timeout', '-5'], '--timeout must be a positive number'),
    ('timeout-nan', ['--timeout', 'nan'], '--timeout must be a positive number'),
    ('realtime-timeout-below-duration', ['--realtime', '--duration', '5', '--timeout', '3'], 'shorter than --duration'),
    ('record-a-directory', ['--record', '{tmp}'], 'is a directory'),
    ('record-existing-file', ['--record', '{existing}'], 'exists; pass --overwrite'),
    ('record-unwritable-dir', ['--record', '/proc/geonn_x.mcap'], 'cannot write in /proc'),
    ('record-under-a-file', ['--record', '{file}/x.mcap'], '{file} is not a directory'),
    ('log-dir-a-file', ['--log-dir', '{file}'], 'is not a directory'),
    ('log-dir-unwritable', ['--log-dir', '/proc/geonn_logs'], 'cannot write in /proc'),
    ('duration-above-node-range', ['--duration', '1e9'], '--duration'),
    ('duration-below-node-range', ['--duration', '1e-9'], '--duration'),
    ('seed-above-node-range', ['--seed', '2147483648'], '--seed'),
    ('stall-timeout-zero', ['--stall-timeout', '0'], '--stall-timeout must be a positive number'),
    ('record-empty-name', ['--record', ''], '--record needs a file name'),
    ('record-a-device', ['--record', '/dev/full', '--overwrite'], 'is not a regular file'),
]


@pytest.mark.parametrize('argv, want', [c[1:] for c in BAD_INPUT], ids=[c[0] for c in BAD_INPUT])
def test_bad_input_is_one_line_exit_2_before_any_node(argv, want, tmp_path):
    existing, a_file = tmp_path / 'existing.mcap', tmp_path / 'a_file'
    existing.write_bytes(b'keep me')
    a_file.write_text('x')
    fill = {'tmp': tmp_path, 'existing': existing, 'file': a_file}
    argv = [a.format(**fill) for a in argv]
    # in this process: a run that got as far as taking a domain (where nodes start) raises there
    r = in_process([*RUN, *argv])
    err = r.stderr
    lines = err.splitlines()
    assert r.returncode == 2 and len(lines) == 1, (argv, r.returncode, err)
    assert want.format(**fill) in lines[0] and 'Traceback' not in err and r.stdout == '', (argv, err)
    assert 'geonn_run_' not in lines[0], err                    # names no log directory
    assert existing.read_bytes() == b'keep me'
    assert not Path('/proc/geonn_logs').exists()


# ----------------------------------------------------------------------------------------------
# pure parts: the verdict and the progress line

def test_degradation_reads_todays_fields_and_the_nodes_degraded_objects():
    clean_plant = {'missed_steps': {'1': 0, '2': 0}, 'rejected_wrenches': {'1': 0, '2': 0}}
    clean_agents = [{'id': 1, 'bad_input_steps': 0}, {'id': 2, 'bad_input_steps': 0}]
    assert degradation(clean_plant, clean_agents, {}, realtime=False) == {}
    # Task N's objects with nothing in them are clean too
    assert degradation({**clean_plant, 'degraded': {'zero_wrench_steps': {'1': 0}, 'lost_agents': []}},
                       [{**a, 'degraded': {'bad_input_steps': 0}} for a in clean_agents], {}, False) == {}
    plant = {'missed_steps': {'1': 3, '2': 0}, 'rejected_wrenches': {'1': 0, '2': 2},
             'degraded': {'zero_wrench_steps': {'1': 3}, 'lost_agents': [2], 'duplicate_publishers': ['/clock']}}
    agents = [{'id': 1, 'bad_input_steps': 5, 'degraded': {'rejected_stamps': 4}},
              {'id': 2, 'bad_input_steps': 0, 'degraded': {'rejected_stamps': {'ahead': 2, 'behind': 0}}}]
    d = degradation(plant, agents, {'/agent_1/pose': 2}, realtime=False)
    assert d == {'zero_wrench_steps': {'1': 3}, 'rejected_wrenches': {'2': 2}, 'bad_input_steps': {'1': 5},
                 'duplicate_publishers': {'/agent_1/pose': 2, '/clock': True}, 'lost_agents': {'2': True},
                 'rejected_stamps': {'1': 4, '2 ahead': 2}}
    assert describe_degradation(d) == (
        'zero wrench steps {1: 3}; rejected wrenches {2: 2}; bad input steps {1: 5}; '
        'duplicate publishers {/agent_1/pose: 2, /clock}; lost agents {2}; rejected stamps {1: 4, 2 ahead: 2}')
    # the run's own count of a duplicate publisher wins over a node's flag for the same topic
    assert degradation({'degraded': {'duplicate_publishers': ['/agent_1/pose']}}, clean_agents,
                       {'/agent_1/pose': 2}, False) == {'duplicate_publishers': {'/agent_1/pose': 2}}
    # real time holds the last wrench on a missed deadline: not a zero wrench, not degraded by itself
    assert degradation({'missed_steps': {'1': 40}, 'degraded': {'late_wrenches': {'1': 3}}}, clean_agents, {},
                       realtime=True) == {}
    # today's plant summary as the nodes write it after a clean lockstep run: nothing to report
    plant_today = {'missed_steps': {'1': 0}, 'rejected_wrenches': {'1': 0},
                   'degraded': {'zero_wrench_steps': {'1': 0}, 'rejected_wrenches': {'1': 0},
                                'duplicate_wrenches': {'1': 0}, 'ahead_wrenches': {'1': 0}, 'late_wrenches': {'1': 0},
                                'lost_agents': [], 'duplicate_publishers': []}}
    agent_today = {'id': 1, 'bad_input_steps': 0, 'degraded': {
        'bad_input_steps': 0, 'rejected_stamps': {'ahead': 0, 'behind': 0, 'stale': 0, 'duplicate': 0},
        'dropped_steps': 0, 'resyncs': 0, 'duplicate_publishers': []}}
    assert degradation(plant_today, [agent_today], {}, False) == {}


def test_progress_line_tty_and_log():
    class Tty(io.StringIO):
        def isatty(self):
            return True
    tty, log = Tty(), io.StringIO()
    p_tty, p_log = _ProgressLine(True, tty), _ProgressLine(True, log)
    for wall, sim in [(0.1, None), (0.7, 0.5), (1.3, 1.0), (16.0, 6.0), (31.5, 12.0)]:
        state = {'wall_s': wall, 'sim_t': sim, 'duration': 30.0, 'realtime_factor': 0.4 if sim else None}
        p_tty(state)
        p_log(state)
    p_tty.end()
    shown = tty.getvalue().split('\r')
    assert shown[1].startswith('run: starting the graph (0 s wall)')
    assert shown[-1].rstrip() == 'run: t = 12.00 / 30 s sim, 0.40x real time, 32 s wall'
    assert log.getvalue().splitlines() == ['run: t = 6.00 / 30 s sim, 0.40x real time, 16 s wall',
                                           'run: t = 12.00 / 30 s sim, 0.40x real time, 32 s wall']
    quiet = io.StringIO()
    _ProgressLine(False, quiet)({'wall_s': 99.0, 'sim_t': 1.0, 'duration': 2.0, 'realtime_factor': 0.5})
    assert quiet.getvalue() == ''


def test_a_foreign_node_seen_only_once_the_graph_is_up_moves_an_automatic_run(monkeypatch, capsys):
    """The pre-start window missed the intruder (window 0 here): the name check before step 0 sees it,
    the graph is stopped and started again in the next free domain."""
    import geonn_ros.run as run_mod
    from geonn_ros.graph_spec import GraphSpec
    from geonn_ros.scenario import load_scenario
    monkeypatch.delenv('ROS_DOMAIN_ID', raising=False)
    monkeypatch.delenv(LEASE_ENV, raising=False)
    monkeypatch.setattr(run_mod, 'DISCOVERY_WINDOW_S', 0.0)
    domain = free_domain()
    intruder = Intruder(domain)
    try:
        sc = load_scenario(CONFIG).with_overrides(duration=0.2)
        summary = run_mod.run_graph(GraphSpec(sc, str(CONFIG), overrides={'duration': 0.2}))
    finally:
        intruder.close()
    assert summary['ros_domain_id'] != domain and summary['steps'] == 200, summary
    assert not summary['failed'] and not summary['degraded'] and summary['logs'] is None
    err = capsys.readouterr().err
    assert f'ROS_DOMAIN_ID={domain} has nodes' in err or f'ROS domains [{domain}]' in err, err


def test_a_swallowed_stop_signal_is_raised_again_at_the_next_check():
    """SIGTERM's KeyboardInterrupt can be lost (e.g. inside logging's lock release while run forks):
    the run's waiting loops call recheck(), which raises it again; repeats never go unheard."""
    with _StopOnSignals() as signals:
        signals.recheck()                                     # nothing received: nothing raised
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            deadline = time.monotonic() + 5.0
            while signals.received is None and time.monotonic() < deadline:
                time.sleep(0.01)                              # poll: the handler runs between bytecodes
        except KeyboardInterrupt:
            pass                                              # swallowed, as a library might
        assert signals.received == 'SIGTERM'
        with pytest.raises(KeyboardInterrupt):
            signals.recheck()
    from geonn_ros import signals as held
    assert signal.getsignal(signal.SIGTERM) is not held.handler       # restored on exit
    assert held.received() is None                                    # and acted on: the next run starts clean


@pytest.mark.parametrize('sig', [signal.SIGHUP, signal.SIGTERM])
def test_a_stop_signal_during_the_imports_is_one_line_and_exit_130(sig, tmp_path):
    """The console command holds stop signals before its heavy imports (geonn_ros.signals): SIGHUP or
    SIGTERM in the first second (numpy, numba, rclpy loading) is exit 130 and one line, never
    exit 129 / 143 without a word; later, run's own handler takes it the same way."""
    entry = [sys.executable, '-c', 'import sys; from geonn_ros.entry import main; sys.exit(main())']

    def catches(pid: int) -> bool:                              # the handler is in place (SigCgt)
        status = Path(f'/proc/{pid}/status').read_text()
        mask = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith('SigCgt:')), 16)
        return bool(mask >> (sig - 1) & 1)

    def default_disposition():                                 # a suite under nohup ignores SIGHUP, and the
        signal.signal(sig, signal.SIG_DFL)                      # command keeps an ignored signal ignored

    for delay in (0.0, 0.3, 1.0):
        err = tmp_path / f'{sig.name}-{delay}.err'
        with open(err, 'wb') as f:
            p = subprocess.Popen([*entry, 'run', '--config', str(CONFIG), '--duration', '1', '--quiet'],
                                 stdout=subprocess.DEVNULL, stderr=f, env=run_env(), cwd=ROOT,
                                 start_new_session=True, preexec_fn=default_disposition)
        try:
            deadline = time.monotonic() + 30
            while not catches(p.pid):                           # the interpreter's own start-up: no code of ours yet
                assert p.poll() is None and time.monotonic() < deadline, 'the command never installed its handler'
                time.sleep(0.002)
            time.sleep(delay)                                   # the signal's moment in the imports (not a sync)
            p.send_signal(sig)
            code = p.wait(timeout=120)
        finally:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        text = err.read_text()
        assert code == 130, (delay, code, text)
        lines = error_lines(text)
        assert len(lines) == 1 and 'interrupted' in lines[0] and 'Traceback' not in text, (delay, text)


def test_a_full_disk_under_the_recording_ends_the_run_with_one_line(runs, tmp_path):
    """ENOSPC while recording: the recorder says so in one line and exits 1; run names it at once."""
    full = tmp_path / 'full'
    full.mkdir()
    mounted = subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=1m', 'tmpfs', str(full)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f'cannot mount a small tmpfs here: {mounted.stderr.decode(errors="replace").strip()}')
    try:
        run = runs(['--duration', 30, '--record', full / 'x.mcap', '--json', '--quiet'])
        assert run.wait(180) == 1, run.stderr()
        lines = error_lines(run.stderr())
        assert len(lines) == 1 and lines[0].startswith('geonn-ros run: error: recorder exited with status 1 at sim '
                                                       'time '), lines
        assert 'No space left on device' in lines[0] and 'Traceback' not in run.stderr(), lines
        _wait_gone(run)
    finally:
        subprocess.run(['umount', '-l', str(full)], capture_output=True)
