"""geonn_ros.exiting.exit_now: the process ends as its exit would, without the interpreter's teardown."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

SCRIPT = '''
import atexit, sys, threading, time
from geonn_ros.exiting import exit_now

class Teardown:
    def __del__(self):
        sys.stderr.write('torn down\\n')

kept = Teardown()                                   # a module global: freed only by the teardown
atexit.register(lambda: sys.stderr.write('first registered\\n'))
atexit.register(lambda: sys.stderr.write('last registered\\n'))
threading.Thread(target=time.sleep, args=(60,), daemon=True).start()
if sys.argv[1] == 'worker':                         # a non-daemon thread: waited for, as at exit
    threading.Thread(target=lambda: (time.sleep(0.3), print('worker done'))).start()
print('buffered, not flushed')                      # stdout is a pipe: block-buffered
exit_now(int(sys.argv[2]) if sys.argv[2].lstrip('-').isdigit() else sys.argv[2])
'''


def _run(*args):
    return subprocess.run([sys.executable, '-c', SCRIPT, *args], capture_output=True, text=True, timeout=60)


def test_exit_now_runs_atexit_flushes_and_skips_the_teardown():
    r = _run('plain', '3')
    assert r.returncode == 3
    assert r.stdout == 'buffered, not flushed\n'
    assert r.stderr == 'last registered\nfirst registered\n'      # atexit's order; no "torn down"


def test_exit_now_takes_the_low_byte_of_the_code_as_an_exit_does():
    assert _run('plain', '300').returncode == 300 & 0xFF
    assert _run('plain', '-1').returncode == 255


def test_a_message_or_a_live_worker_thread_takes_the_interpreters_own_exit():
    r = _run('plain', 'stopped: a message')
    assert r.returncode == 1 and r.stderr.startswith('stopped: a message\n'), r.stderr
    assert 'torn down' in r.stderr
    w = _run('worker', '0')
    assert w.returncode == 0 and 'worker done' in w.stdout and 'torn down' in w.stderr


def test_output_lost_at_the_flush_is_exit_120_as_the_interpreter_makes_it():
    """stdout to a pipe whose reader is gone (a full disk likewise): the buffered line cannot be
    flushed; the interpreter's own exit says so and exits 120, so exit_now never reports 0."""
    script = ('import sys\nfrom geonn_ros.exiting import exit_now\nprint("lost")\nsys.stdin.read()\n'
              'exit_now(0)\n')
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONUNBUFFERED'}
    p = subprocess.Popen([sys.executable, '-c', script], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=env)
    p.stdout.close()                                            # the reader goes before the child flushes
    _, err = p.communicate(b'', timeout=60)
    assert p.returncode == 120 and b'Broken pipe' in err, (p.returncode, err)


def test_a_process_that_imported_rclpy_takes_the_teardown_unless_told_it_made_no_participant():
    """rclpy imported: a DDS participant may exist, and Fast DDS's files in /dev/shm are removed only by
    its exit handlers, which os._exit skips; the fork server says it made none."""
    pytest.importorskip('rclpy')
    script = SCRIPT.replace('from geonn_ros.exiting import exit_now',
                            'from geonn_ros.exiting import exit_now\nimport rclpy')
    r = subprocess.run([sys.executable, '-c', script, 'plain', '4'], capture_output=True, text=True, timeout=60)
    assert r.returncode == 4 and 'torn down' in r.stderr, r.stderr
    told = script.replace('exit_now(int(', 'exit_now(participant=False, code=int(')
    r = subprocess.run([sys.executable, '-c', told, 'plain', '4'], capture_output=True, text=True, timeout=60)
    assert r.returncode == 4 and 'torn down' not in r.stderr, r.stderr
    for said, torn in ((True, True), (False, False)):     # what run_nodes tells of its participant at its end
        gone = script.replace('\nimport rclpy', f'\nimport rclpy\nfrom geonn_ros.exiting import participants\n'
                                                 f'participants({said})')
        r = subprocess.run([sys.executable, '-c', gone, 'plain', '4'], capture_output=True, text=True, timeout=60)
        assert r.returncode == 4 and ('torn down' in r.stderr) == torn, (said, r.stderr)


def test_an_open_fast_dds_shared_memory_file_means_a_participant_may_be_left(tmp_path):
    """run_nodes' check of its process (/proc/self/fd): any descriptor on /dev/shm/fastrtps_* (its segment's
    or a port's lock), or a directory it cannot read, keeps the interpreter's exit."""
    from geonn_ros.exiting import fastdds_files_open
    fds = tmp_path / 'fd'
    fds.mkdir()
    (fds / '0').symlink_to('/dev/pts/0')
    (fds / '3').symlink_to('/dev/shm/sem.other')
    (fds / '4').symlink_to('socket:[123]')
    assert not fastdds_files_open(str(fds))
    (fds / '5').symlink_to('/dev/shm/fastrtps_0123456789abcdef_el')
    assert fastdds_files_open(str(fds))
    assert fastdds_files_open(str(tmp_path / 'missing'))
    assert isinstance(fastdds_files_open(), bool)            # this process's own, readable here


def test_only_the_segments_of_gone_participants_are_removed(tmp_path):
    """launcher.remove_dead_fastdds_segments: a segment whose lock nobody holds, older than the grace
    time, goes with its lock; a held lock (a live participant), a port, a young file, a FIFO, a symbolic
    link and other files stay, and nothing blocks."""
    import fcntl
    import time

    from geonn_ros.ros.launcher import remove_dead_fastdds_segments
    names = ['fastrtps_dead', 'fastrtps_live', 'fastrtps_port7000', 'fastrtps_young', 'other']
    for n in names:
        (tmp_path / n).write_bytes(b'x' * 10)
        if n != 'other':
            (tmp_path / f'{n}_el').write_bytes(b'')
    old = time.time() - 60
    for p in tmp_path.iterdir():
        if 'young' not in p.name:
            os.utime(p, (old, old))
    os.mkfifo(tmp_path / 'fastrtps_fifo_el')                     # /dev/shm is everyone's: a FIFO must not block
    os.symlink(tmp_path / 'fastrtps_dead_el', tmp_path / 'fastrtps_link_el')     # nor a link be followed
    os.utime(tmp_path / 'fastrtps_fifo_el', (old, old))
    os.utime(tmp_path / 'fastrtps_link_el', (old, old), follow_symlinks=False)
    names += ['fastrtps_fifo_el', 'fastrtps_link_el']
    held = os.open(tmp_path / 'fastrtps_live_el', os.O_RDONLY)
    try:
        fcntl.flock(held, fcntl.LOCK_SH)                             # as a live participant holds its lock
        assert remove_dead_fastdds_segments(shm_dir=str(tmp_path)) == 1
    finally:
        os.close(held)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        f for n in names[1:] for f in ([n, f'{n}_el'] if not n.endswith('_el') and n != 'other' else [n]))
