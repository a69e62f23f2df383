"""ProcessGroup: children in their own process groups, escalating stop, nothing left running;
children with default signal dispositions that die with their parent; ROS domain leases.

Children are trivial Python processes (no ROS); each test checks afterwards that no process of
any child's group survives. No test depends on the caller's signal dispositions: the stop tests
are also run in a pytest started with SIGINT and SIGTERM ignored (as `nohup make test` does).
"""
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from domain_coordinator.impl import PORT_BASE

from geonn_ros.ros.launcher import (
    FASTDDS_PROFILE,
    LEASE_ENV,
    PROFILE_KEYS,
    ChildFailed,
    DomainLease,
    ProcessGroup,
    ros_env,
)

PY = sys.executable


def _script(body: str) -> list[str]:
    """argv running ``body``; the child prints 'ready' once its handlers are installed."""
    return [PY, '-u', '-c', textwrap.dedent(body)]


SLEEPER = _script("""
    import time
    print('ready', flush=True)
    while True:
        time.sleep(0.05)
""")
IGNORES_SIGINT = _script("""
    import signal, time
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    print('ready', flush=True)
    while True:
        time.sleep(0.05)
""")
IGNORES_SIGINT_SIGTERM = _script("""
    import signal, time
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    print('ready', flush=True)
    while True:
        time.sleep(0.05)
""")
CLEAN_EXIT_ON_SIGINT = _script("""
    import time
    try:
        print('ready', flush=True)
        while True:
            time.sleep(0.05)
    except KeyboardInterrupt:
        raise SystemExit(0)
""")
# forks a grandchild that ignores SIGINT, then the parent exits on SIGINT: the group must die too
FORKS_STUBBORN_GRANDCHILD = _script("""
    import os, signal, sys, time
    pid = os.fork()
    if pid == 0:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        while True:
            time.sleep(0.05)
    try:
        print('ready', pid, flush=True)
        while True:
            time.sleep(0.05)
    except KeyboardInterrupt:
        os._exit(0)
""")


def _alive_pgid(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _wait_ready(popen, timeout=10.0) -> str:
    line = popen.stdout.readline().decode()
    assert line.startswith('ready'), line
    return line


def _assert_nothing_left(group: ProcessGroup):
    for c in group.children.values():
        assert c.popen.poll() is not None, c.name
        assert not _alive_pgid(c.pid), f'process group of {c.name} still has members'


# ---------------------------------------------------------------- environment

def test_ros_env_localhost_and_domain(monkeypatch):
    monkeypatch.setenv('ROS_STATIC_PEERS', '192.0.2.1')
    monkeypatch.setenv('ROS_LOCALHOST_ONLY', '0')
    monkeypatch.delenv('ROS_DOMAIN_ID', raising=False)
    env = ros_env()
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    leased = int(env['ROS_DOMAIN_ID'])
    assert 1 <= leased <= 100 and env[LEASE_ENV] == str(leased)      # leased for this process
    assert ros_env()['ROS_DOMAIN_ID'] == str(leased)                 # one lease per process, reused
    assert _claim_in_subprocess(leased, marker=None) == 'busy'       # another process cannot take it
    assert 'ROS_STATIC_PEERS' not in env and 'ROS_LOCALHOST_ONLY' not in env
    assert os.environ['ROS_STATIC_PEERS'] == '192.0.2.1'            # a copy, not os.environ
    monkeypatch.setenv('ROS_DOMAIN_ID', '42')
    assert ros_env()['ROS_DOMAIN_ID'] == '42'                        # the user's choice is kept
    assert ros_env(domain_id=77)['ROS_DOMAIN_ID'] == '77'
    assert ros_env(base={'PATH': '/bin'}, domain_id=12) == {
        'PATH': '/bin', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'ROS_DOMAIN_ID': '12',
        'FASTRTPS_DEFAULT_PROFILES_FILE': str(FASTDDS_PROFILE)}
    with pytest.raises(ValueError):
        ros_env(domain_id=300)


def test_ros_env_names_the_packaged_profile_unless_the_caller_has_one(tmp_path):
    import xml.etree.ElementTree as ET
    assert FASTDDS_PROFILE.is_file()
    ns = {'p': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    writer = ET.parse(FASTDDS_PROFILE).getroot().find('p:data_writer', ns)
    assert writer.get('is_default_profile') == 'true'
    period = writer.find('p:times/p:heartbeatPeriod', ns)
    assert (period.findtext('p:sec', namespaces=ns), period.findtext('p:nanosec', namespaces=ns)) == ('0', '100000000')
    mine = str(tmp_path / 'mine.xml')
    for key in PROFILE_KEYS:                                   # the caller's profile (either variable) wins
        env = ros_env(base={key: mine}, domain_id=3)
        assert env[key] == mine and [k for k in PROFILE_KEYS if k in env] == [key]


def _claim_in_subprocess(domain_id: int, marker: str | None) -> str:
    """Try ``DomainLease(domain_id)`` in a fresh process: 'ok' or 'busy'."""
    env = {k: v for k, v in os.environ.items() if k != LEASE_ENV}
    if marker is not None:
        env[LEASE_ENV] = marker
    code = ('import sys\nfrom geonn_ros.ros.launcher import DomainBusy, DomainLease\n'
            f'try:\n    DomainLease({domain_id}).release(); print("ok")\n'
            'except DomainBusy as exc:\n    print("busy", exc)')
    out = subprocess.run([PY, '-c', code], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()[0]


def test_domain_leases_are_exclusive_and_released():
    # from the top of the range: the other worker's tests lease the lowest free domain, and one took
    # `a`'s the moment it was released (the last check then said busy; seen once in a fresh-clone CI)
    a, b = DomainLease(skip=range(1, 91)), DomainLease(skip=range(1, 91))
    try:
        assert a.domain_id != b.domain_id and {a.domain_id, b.domain_id} <= set(range(1, 101))
        assert _claim_in_subprocess(a.domain_id, marker=None) == 'busy'
        # a process started under the holder (the marker names the domain) shares it
        assert _claim_in_subprocess(a.domain_id, marker=str(a.domain_id)) == 'ok'
        assert _claim_in_subprocess(a.domain_id, marker=str(b.domain_id)) == 'busy'
        with DomainLease(a.domain_id) as again:                      # this process already holds it
            assert again.domain_id == a.domain_id
        assert _claim_in_subprocess(a.domain_id, marker=None) == 'busy'   # still held by `a`
        c = DomainLease(skip=[a.domain_id, b.domain_id])
        assert c.domain_id not in (a.domain_id, b.domain_id)
        c.release()
    finally:
        a.release()
        b.release()
    assert _claim_in_subprocess(a.domain_id, marker=None) == 'ok'    # released
    with pytest.raises(ValueError):
        DomainLease(233)


def test_domain_lease_busy_names_the_port_and_survives_errors_in_its_body():
    with DomainLease() as held:
        code = ('from geonn_ros.ros.launcher import DomainBusy, DomainLease\n'
                f'try:\n    DomainLease({held.domain_id})\nexcept DomainBusy as exc:\n    print(exc)')
        env = {k: v for k, v in os.environ.items() if k != LEASE_ENV}
        msg = subprocess.run([PY, '-c', code], capture_output=True, text=True, env=env, timeout=60).stdout.strip()
        assert msg == (f'ROS_DOMAIN_ID={held.domain_id} is in use by another run on this host (its domain_coordinator '
                       f'lock, TCP port {PORT_BASE + held.domain_id}, is taken)')
    # an OSError inside the lease's block is the caller's, not a reason to retry another domain
    with pytest.raises(FileNotFoundError), DomainLease():
        open('/nonexistent/x')


def test_children_inherit_group_env():
    env = ros_env(domain_id=58)
    with ProcessGroup(env=env) as group:
        code = 'import os; print(os.environ["ROS_DOMAIN_ID"], os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"])'
        group.start('env', [PY, '-c', code], stdout='pipe')
        assert group.wait_for('env', timeout=10) == {'env': 0}
        assert group['env'].stdout.read().decode().split() == ['58', 'LOCALHOST']
    _assert_nothing_left(group)


# ---------------------------------------------------------------- stop escalation

def test_stop_escalates_sigint_sigterm_sigkill():
    group = ProcessGroup(env=ros_env(domain_id=59))
    for name, argv in [('sleeper', SLEEPER), ('clean', CLEAN_EXIT_ON_SIGINT),
                       ('no_int', IGNORES_SIGINT), ('no_int_term', IGNORES_SIGINT_SIGTERM)]:
        group.start(name, argv, stdout='pipe')
    for name in group.children:
        _wait_ready(group[name])
    assert sorted(group.running()) == sorted(group.children)
    t0 = time.monotonic()
    codes = group.stop(sigint_timeout=1.0, sigterm_timeout=1.0)
    dt = time.monotonic() - t0
    assert codes == {'sleeper': -signal.SIGINT,     # unhandled KeyboardInterrupt: dies of SIGINT
                     'clean': 0,
                     'no_int': -signal.SIGTERM,
                     'no_int_term': -signal.SIGKILL}
    assert 1.9 < dt < 4.0                           # deadlines run in parallel, not per child
    _assert_nothing_left(group)
    assert group.stop() == codes                    # idempotent
    assert group.running() == []


def test_stop_is_prompt_when_children_obey():
    with ProcessGroup(env=ros_env(domain_id=60)) as group:
        for i in range(4):
            group.start(f'c{i}', CLEAN_EXIT_ON_SIGINT, stdout='pipe')
        for name in group.children:
            _wait_ready(group[name])
        # exit 0 each: they obeyed SIGINT, nothing was escalated (the stop's speed is a bench matter)
        assert group.stop() == {f'c{i}': 0 for i in range(4)}
    _assert_nothing_left(group)


def test_stop_reaches_grandchildren():
    with ProcessGroup(env=ros_env(domain_id=61)) as group:
        group.start('forker', FORKS_STUBBORN_GRANDCHILD, stdout='pipe')
        grandchild = int(_wait_ready(group['forker']).split()[1])
        codes = group.stop(sigint_timeout=0.5, sigterm_timeout=0.5)
        assert codes == {'forker': 0}
    with pytest.raises(ProcessLookupError):
        os.kill(grandchild, 0)
    _assert_nothing_left(group)


def test_context_manager_stops_on_exception():
    with pytest.raises(RuntimeError, match='boom'), ProcessGroup(env=ros_env(domain_id=62)) as group:
        group.start('a', SLEEPER, stdout='pipe')
        group.start('b', IGNORES_SIGINT_SIGTERM, stdout='pipe')
        _wait_ready(group['a'])
        _wait_ready(group['b'])
        raise RuntimeError('boom')
    _assert_nothing_left(group)
    assert group.returncodes['b'] == -signal.SIGKILL


def test_context_manager_stops_on_keyboard_interrupt():
    with pytest.raises(KeyboardInterrupt), ProcessGroup(env=ros_env(domain_id=63)) as group:
        group.start('a', IGNORES_SIGINT, stdout='pipe')
        _wait_ready(group['a'])
        raise KeyboardInterrupt
    _assert_nothing_left(group)


# ---------------------------------------------------------------- waiting, output, errors

def test_wait_for_exit_codes_and_timeout(tmp_path):
    with ProcessGroup(env=ros_env(domain_id=64), log_dir=tmp_path) as group:
        group.start('ok', [PY, '-c', 'print("hello")'])
        group.start('bad', [PY, '-c', 'import sys; sys.exit(3)'])
        group.start('slow', SLEEPER)
        assert group.wait_for(['ok', 'bad'], timeout=10) == {'ok': 0, 'bad': 3}
        # the SIGINT of the group's stop must find it started (else it dies before its handler)
        deadline = time.monotonic() + 30.0
        while (tmp_path / 'slow.out').read_text() != 'ready\n' and time.monotonic() < deadline:
            time.sleep(0.02)
        with pytest.raises(TimeoutError, match='slow'):
            group.wait_for('slow', timeout=0.2)
        assert group.running() == ['slow']
    assert (tmp_path / 'ok.out').read_text() == 'hello\n'
    assert (tmp_path / 'slow.out').read_text() == 'ready\n'
    assert 'KeyboardInterrupt' in (tmp_path / 'slow.err').read_text()
    _assert_nothing_left(group)


def test_wait_for_fail_fast():
    with ProcessGroup(env=ros_env(domain_id=65)) as group:
        group.start('main', SLEEPER, stdout=subprocess.DEVNULL)
        group.start('crash', [PY, '-c', 'import sys; sys.exit(7)'])
        with pytest.raises(ChildFailed) as info:
            group.wait_for('main', timeout=10, fail_fast=True)
        assert (info.value.name, info.value.returncode) == ('crash', 7)
    _assert_nothing_left(group)


def test_wait_until_and_bad_arguments():
    with ProcessGroup(env=ros_env(domain_id=66)) as group:
        group.start('x', SLEEPER, stdout='pipe')
        with pytest.raises(ValueError, match='already'):
            group.start('x', SLEEPER)
        with pytest.raises(ValueError):
            group.start('y', [])
        with pytest.raises(KeyError):
            group.wait_for('nope', timeout=1)
        group.wait_until(lambda: group['x'].stdout.readline() == b'ready\n', timeout=10, what='ready')
        with pytest.raises(TimeoutError, match='never'):
            group.wait_until(lambda: False, timeout=0.1, what='never')
        with pytest.raises(FileNotFoundError):
            group.start('missing', ['/nonexistent/binary'])
        assert 'missing' not in group.children
    _assert_nothing_left(group)


# ---------------------------------------------------------------- signal dispositions, parent death

REPORTS_DISPOSITIONS = _script("""
    import signal, time
    names = {signal.SIG_DFL: 'default', signal.SIG_IGN: 'ignored', signal.default_int_handler: 'python'}
    print('ready', names.get(signal.getsignal(signal.SIGINT), 'other'),
          names.get(signal.getsignal(signal.SIGTERM), 'other'), sorted(signal.pthread_sigmask(signal.SIG_BLOCK, [])),
          flush=True)
    while True:
        time.sleep(0.05)
""")


def test_children_start_with_default_dispositions_whatever_the_caller():
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)                 # as under `nohup` / `trap '' INT`
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGUSR1])
        with ProcessGroup(env=ros_env(domain_id=67)) as group:
            group.start('child', REPORTS_DISPOSITIONS, stdout='pipe')
            line = _wait_ready(group['child'])
            assert line.split(maxsplit=3)[1:] == ['python', 'default', '[]\n'], line
            assert group.stop(sigint_timeout=2.0) == {'child': -signal.SIGINT}   # SIGINT works on it
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGUSR1])
        for s, h in old.items():
            signal.signal(s, h)
    _assert_nothing_left(group)


def test_launcher_tests_pass_when_started_with_sigint_ignored(tmp_path):
    """`(trap '' INT; make test)`: the stop tests in a pytest whose SIGINT and SIGTERM are ignored."""
    def ignore():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    tests = ['test_stop_escalates_sigint_sigterm_sigkill', 'test_stop_is_prompt_when_children_obey',
             'test_stop_reaches_grandchildren', 'test_wait_for_exit_codes_and_timeout']
    out = subprocess.run([PY, '-m', 'pytest', '-q', '-p', 'no:cacheprovider', '--rootdir', str(tmp_path),
                          *(f'{__file__}::{t}' for t in tests)], capture_output=True, text=True, timeout=300,
                         preexec_fn=ignore, cwd=tmp_path)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert f'{len(tests)} passed' in out.stdout


PARENT_OF_SLEEPER = _script("""
    import sys, time
    from geonn_ros.ros.launcher import ProcessGroup, ros_env
    group = ProcessGroup(env=ros_env(domain_id=68))
    group.start('sleeper', [sys.executable, '-c', 'import time\\nwhile True: time.sleep(0.05)'])
    group.start('stubborn', [sys.executable, '-c', 'import signal, time\\n'
                             'signal.signal(signal.SIGINT, signal.SIG_IGN)\\nwhile True: time.sleep(0.05)'])
    print('ready', group['sleeper'].pid, group['stubborn'].pid, flush=True)
    while True:
        time.sleep(0.05)
""")


def _gone(pid: int) -> bool:
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] == 'Z'    # a zombie has exited
    except OSError:
        return True


@pytest.mark.skipif(not sys.platform.startswith('linux'), reason='PR_SET_PDEATHSIG is Linux')
def test_children_die_with_a_sigkilled_parent():
    parent = subprocess.Popen(PARENT_OF_SLEEPER, stdout=subprocess.PIPE, env=os.environ.copy())
    try:
        line = _wait_ready(parent)
        kids = [int(x) for x in line.split()[1:]]
        assert not any(_gone(k) for k in kids)
        parent.kill()
        parent.wait(timeout=10)
        deadline = time.monotonic() + 5.0
        while not all(_gone(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert all(_gone(k) for k in kids), f'children outlived their SIGKILLed parent: {kids}'
    finally:
        for k in kids if 'kids' in dir() else []:
            if not _gone(k):
                os.kill(k, signal.SIGKILL)
        if parent.poll() is None:
            parent.kill()
