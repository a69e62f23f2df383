"""bringup.StartupWatch: a starting node that makes progress is waited for; one that exits or
stalls is named with what it was doing (pure: fake process groups, a fake clock, real log files)."""
from __future__ import annotations

import pytest

from geonn_ros.bringup import STARTING, StartupFailed, StartupWatch, describe_status, doing, last_line


class FakeGroup:
    def __init__(self, log_dir, names):
        self.log_dir = log_dir
        self.rc = dict.fromkeys(names)

    def poll(self):
        return dict(self.rc)


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def say(log_dir, name, what):
    with open(log_dir / f'{name}.err', 'a') as f:
        f.write(f'{name}{STARTING}{what}\n')


def test_last_line_and_doing(tmp_path):
    p = tmp_path / 'x.err'
    assert last_line(p) == ''                                   # no file yet
    p.write_text('first\n\nagent_1: starting: loading kernels\n\n')
    assert last_line(p) == 'agent_1: starting: loading kernels'
    assert doing('agent_1', last_line(p)) == 'loading kernels'
    assert doing('agent_1', '') == 'starting Python (nothing logged yet)'
    assert doing('agent_1', 'geonn-ros: compiling kernels (first run only) ...') == \
        "'geonn-ros: compiling kernels (first run only) ...'"
    assert describe_status(1) == 'exited with status 1'
    assert describe_status(-9) == 'was killed by SIGKILL'


def test_progress_is_waited_for_a_stall_fails_with_what_the_node_did(tmp_path):
    clock = Clock()
    g = FakeGroup(tmp_path, ['agent_1', 'agent_2'])
    w = StartupWatch([g], stall_s=60.0, clock=clock)
    say(tmp_path, 'agent_1', 'loading kernels')
    w.check(['agent_1', 'agent_2'], 'configure')
    for _ in range(5):                                          # agent_1 writes every 30 s: progress
        clock.t += 30.0
        say(tmp_path, 'agent_1', 'still loading')
        say(tmp_path, 'agent_2', 'loading kernels')
        w.check(['agent_1', 'agent_2'], 'configure')
    clock.t += 30.0
    say(tmp_path, 'agent_1', 'ready, waiting to be configured')
    w.check(['agent_1', 'agent_2'], 'configure')                # agent_2 quiet for 30 s: fine
    clock.t += 31.0
    with pytest.raises(StartupFailed) as e:
        w.check(['agent_1', 'agent_2'], 'configure')            # agent_2 quiet for 61 s
    assert str(e.value) == ('agent_2: still loading kernels after 61 s without progress (the run waited for '
                            'configure)')


def test_a_node_not_waited_for_never_stalls_and_a_new_wait_restarts_the_clock(tmp_path):
    clock = Clock()
    g = FakeGroup(tmp_path, ['leader', 'plant'])
    w = StartupWatch([g], stall_s=60.0, clock=clock)
    say(tmp_path, 'leader', 'ready, waiting to be configured')
    w.check(['leader', 'plant'], 'discovery')
    for _ in range(10):                                         # the leader is discovered: not waited for
        clock.t += 50.0
        say(tmp_path, 'plant', 'loading kernels')
        w.check(['plant'], 'discovery')
    clock.t += 10.0
    w.check(['leader', 'plant'], 'configure')                   # a new wait: 0 s so far, not 510 s
    clock.t += 59.0
    w.check(['leader'], 'configure')


def test_an_exited_node_fails_at_once_with_its_status_and_last_line(tmp_path):
    g = FakeGroup(tmp_path, ['agent_1', 'plant'])
    w = StartupWatch([g], clock=Clock())
    say(tmp_path, 'plant', 'loading kernels')
    w.check(['plant'], 'discovery')
    g.rc['plant'] = -9
    with pytest.raises(StartupFailed) as e:
        w.check(['agent_1'], 'discovery')                       # any node of the run, waited for or not
    assert str(e.value) == ('plant: was killed by SIGKILL while the run waited for discovery (its last line: '
                            'loading kernels)')
    assert w.describe(['plant', 'agent_1']) == \
        'agent_1 (starting Python (nothing logged yet)), plant (loading kernels)'
