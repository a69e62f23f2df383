"""Issue 17 items 7-8 on recordings: `verify` holds a recording to the run it says was planned (its
recorded duration, dt and agent ids: every step, one wrench per agent, no duplicate), no repr
leaks in messages, `report` refuses an unknown controller and counts bad-input steps, `replay`
exits 130 when interrupted, a control character in a path stays on one line.

Recordings are made in process (support.write_recording: the simulator's leader and plant, the
agent node's step, the recorder's topics and metadata), then cut, holed or duplicated with the
project's own writer. `verify` and `report` run in this process through the CLI's ``main``
(support.in_process: the same exit status and output as the process; test_cli checks the two
agree), `replay` (a ROS context) as a subprocess, as a user runs it.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest
from support import copy_recording, geonn_ros, header_stamp, write_recording

from geonn_ros.bag import BagReader, BagWriter
from geonn_ros.ros.launcher import ros_env

CLI = [sys.executable, '-m', 'geonn_ros.cli']
DURATION = 0.3                                         # 300 steps of 1 ms, agents 1, 2, 3


def cli(*argv, timeout=120):
    """`geonn-ros <argv>` (support.geonn_ros: verify and report in this process, replay as a process)."""
    return geonn_ros(*argv, timeout=timeout, env=ros_env())


def error_line(r, command, status=2):
    """The one line a refusal prints; asserts the battery's shape (status, one line, no traceback)."""
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == status, (r.returncode, r.stdout, r.stderr)
    assert len(lines) == 1 and 'Traceback' not in r.stderr + r.stdout, r.stderr
    assert lines[0].startswith(f'geonn-ros {command}'), lines
    return lines[0]


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    out = tmp_path_factory.mktemp('recs')
    full = out / 'full.mcap'
    write_recording(full, DURATION, 'pd')
    b = {'full': full}
    data = full.read_bytes()
    b['cut'] = out / 'cut.mcap'                         # ~95 % of the file gone (a killed recorder, a bad copy):
    wrench = [m.data for m in BagReader(full).messages('/agent_3/wrench')][10]      # cut after step 10
    at = data.find(wrench)
    assert at > 0
    b['cut'].write_bytes(data[:at + len(wrench) + 1])
    assert b['cut'].stat().st_size < 0.1 * len(data)
    b['short'] = out / 'short.mcap'                     # a clean file that stops at 0.2 s of 0.3 s
    copy_recording(full, b['short'], keep=lambda m: m.log_time_ns < 200_000_000)
    b['hole'] = out / 'hole.mcap'                       # steps 100-119 gone, every topic
    copy_recording(full, b['hole'], keep=lambda m: not 100_000_000 <= m.log_time_ns < 120_000_000)
    b['dup_one'] = out / 'dup_one.mcap'                 # one wrench written twice
    copy_recording(full, b['dup_one'], repeat=lambda m: 2 if m.topic == '/agent_2/wrench'
                   and header_stamp(m) == 150_000_000 else 1)
    b['dup_all'] = out / 'dup_all.mcap'                 # every message twice
    copy_recording(full, b['dup_all'], repeat=lambda m: 2)
    b['dup_pose'] = out / 'dup_pose.mcap'               # an input twice (the agent would reject the second)
    copy_recording(full, b['dup_pose'], repeat=lambda m: 2 if m.topic == '/agent_1/pose'
                   and header_stamp(m) == 50_000_000 else 1)

    def edit_pose(m):
        from geometry_msgs.msg import PoseStamped
        from rclpy.serialization import deserialize_message, serialize_message
        if m.topic == '/agent_1/pose' and header_stamp(m) == 150_000_000:
            msg = deserialize_message(m.data, PoseStamped)
            msg.pose.position.x = float('nan')
            return serialize_message(msg)
        return None
    b['nan_pose'] = out / 'nan_pose.mcap'
    copy_recording(full, b['nan_pose'], edit=edit_pose)

    def edit_wrench(m):
        from geometry_msgs.msg import WrenchStamped
        from rclpy.serialization import deserialize_message, serialize_message
        if m.topic == '/agent_2/wrench' and header_stamp(m) == 150_000_000:
            msg = deserialize_message(m.data, WrenchStamped)
            msg.wrench.force.y += 1e-6
            return serialize_message(msg)
        return None
    b['altered'] = out / 'altered.mcap'
    copy_recording(full, b['altered'], edit=edit_wrench)
    reader = BagReader(full)
    for name, meta in (('bogus', {'controller': 'bogus'}), ('params_list', {'parameters': '[1, 2, 3]'}),
                       ('params_int', {'parameters': '5'}),
                       ('ids_differ', {'agent_ids': '[1, 2]'}),
                       ('plan_differs', {'run_info': json.dumps({'agent_ids': [1, 2, 3],
                                                                 'overrides': {'duration': 30.0}})})):
        b[name] = out / f'{name}.mcap'
        with BagWriter(b[name], {**reader.metadata(), **meta}) as w:
            for topic, type_name in reader.topics().items():
                w.add_topic(topic, type_name)
            for m in reader.messages():
                w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
    return b


# ------------------------------------------------------------------------------------- verify: complete

def test_verify_ok_says_the_plan_was_met(bags):
    r = cli('verify', bags['full'])
    assert r.returncode == 0 and r.stderr == '', r.stdout + r.stderr
    assert 'OK: 900 wrenches' in r.stdout and 'all 300 steps planned (0.3 s at dt 0.001 s) for agents [1, 2, 3]' \
        in r.stdout, r.stdout


def test_verify_fails_on_a_truncated_file(bags):
    """Was "OK: 34 wrenches over 0.011 s"; now: which steps of the plan are missing, and exit 1."""
    r = cli('verify', bags['cut'])
    assert r.returncode == 1, r.stdout + r.stderr
    assert 'agents [1, 2, 3]: no wrench for 289 of the 300 planned steps (steps 11-299)' in r.stdout, r.stdout
    assert 'the recording does not hold the run it planned: 300 steps planned' in r.stdout, r.stdout
    assert 'truncated' in r.stdout and 'truncated' in r.stderr and 'Traceback' not in r.stderr
    assert 'OK' not in r.stdout


def test_verify_fails_on_a_short_recording_unless_partial(bags):
    r = cli('verify', bags['short'])
    assert r.returncode == 1 and 'agents [1, 2, 3]: no wrench for 100 of the 300 planned steps (steps 200-299)' \
        in r.stdout, r.stdout
    assert '--partial checks only the steps it holds' in r.stdout
    r = cli('verify', bags['short'], '--partial')
    assert r.returncode == 0, r.stdout + r.stderr
    assert 'OK (partial): 600 wrenches' in r.stdout and 'the recording ends before step 200' in r.stdout, r.stdout


def test_verify_fails_on_a_hole_even_with_partial(bags):
    for extra in ((), ('--partial',)):
        r = cli('verify', bags['hole'], *extra)
        assert r.returncode == 1, r.stdout + r.stderr
        assert 'agents [1, 2, 3]: no wrench for 20 of the 300 planned steps (steps 100-119)' in r.stdout, r.stdout


@pytest.mark.parametrize('name, says', [
    ('dup_one', '/agent_2/wrench has 2 messages stamped t=0.150000 s (step 150); a step has exactly one per topic'),
    ('dup_pose', '/agent_1/pose has 2 messages stamped t=0.050000 s (step 50)'),
    ('dup_all', 'duplicates at 299 more stamps'),
])
def test_verify_fails_on_duplicated_messages(bags, name, says):
    r = cli('verify', bags[name])
    assert r.returncode == 1 and says in r.stdout, r.stdout + r.stderr
    assert 'OK' not in r.stdout and 'Traceback' not in r.stderr


# ------------------------------------------------------------------------------------- messages: no reprs

def test_mismatch_line_has_plain_numbers(bags):
    r = cli('verify', bags['altered'])
    assert r.returncode == 1 and 'mismatch on /agent_2/wrench at t=0.150000 s' in r.stdout, r.stdout
    assert 'component 4: recorded ' in r.stdout and 'np.float64' not in r.stdout, r.stdout


@pytest.mark.parametrize('command', ['verify', 'report'])
@pytest.mark.parametrize('name, says', [
    ('params_list', 'metadata `parameters` is not a JSON object (got list)'),
    ('params_int', 'metadata `parameters` is not a JSON object (got int)'),
    ('bogus', "metadata `controller` is 'bogus', not one of nn, pd, oracle"),
    ('ids_differ', 'metadata `agent_ids` [1, 2] is not the recorded parameters'),
])
def test_unusable_metadata_one_line(bags, tmp_path, command, name, says):
    """report accepted controller `bogus`; a list of parameters gave "'int' object has no attribute 'partition'"."""
    extra = ['--out', tmp_path / 'rep'] if command == 'report' else []
    line = error_line(cli(command, bags[name], *extra), command)
    assert says in line and 'attribute' not in line and 'np.float64' not in line, line


def test_verify_refuses_a_plan_the_parameters_contradict(bags):
    line = error_line(cli('verify', bags['plan_differs']), 'verify')
    assert 'metadata `run_info` plans duration 30.0, the recorded parameters 0.3' in line, line


# ------------------------------------------------------------------------------------- report: bad input counted

def test_report_counts_and_says_bad_input_steps(bags, tmp_path):
    """A NaN pose changed report's metrics silently; now counted in the JSON and named on stderr."""
    clean = cli('report', bags['full'], '--out', tmp_path / 'a', '--json')
    assert clean.returncode == 0 and 'bad_input_steps' not in json.loads(clean.stdout), clean.stderr
    r = cli('report', bags['nan_pose'], '--out', tmp_path / 'b', '--json')
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)['bad_input_steps'] == {'1': 1}
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and 'steps with bad input (agent 1: 1) are left out of the metrics' in lines[0], r.stderr
    assert 'at t=0.150000 s' in lines[0] and 'not finite' in lines[0] and 'Traceback' not in r.stderr


# ------------------------------------------------------------------------------------- paths on one line

@pytest.mark.parametrize('command', ['verify', 'report', 'replay'])
def test_control_characters_in_a_bag_path_stay_on_one_line(tmp_path, command):
    bag = tmp_path / 'no\nsuch\x1b[2J.mcap'
    extra = ['--out', tmp_path / 'rep'] if command == 'report' else []
    line = error_line(cli(command, bag, *extra), command)
    assert '\x1b' not in line and '\\n' in line, line


# ------------------------------------------------------------------------------------- replay: interrupted

@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_replay_interrupted_exits_130_with_one_line(bags, probe, sig):
    """replay exited 0 when interrupted; now 130 as run, and one line saying how much it published."""
    proc = subprocess.Popen(CLI + ['replay', str(bags['full']), '--loop'], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ros_env(), start_new_session=True)
    try:
        from geometry_msgs.msg import PoseStamped
        poses = probe.collect(PoseStamped, '/agent_1/pose')
        probe.spin_until(lambda: poses, 60, 'a pose from replay')          # it is publishing
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert proc.returncode == 130, (proc.returncode, err)
    assert len(lines) == 1 and 'Traceback' not in err, err
    assert lines[0].startswith(f'geonn-ros replay: interrupted by {sig.name}: published '), lines
