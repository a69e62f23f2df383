"""geonn-ros command line: JSON schema, bad input -> one line on stderr and exit 2."""
import json
import subprocess
import sys

import pytest

CMD = [sys.executable, '-m', 'geonn_ros.cli']
KEYS = {'controller', 'duration', 'dt', 'seed', 'wall_s', 'realtime_factor', 'agents'}
AGENT_KEYS = {'id', 'pos_err_max_settled', 'pos_err_rms_settled', 'rot_err_max_settled',
              'vel_err_rms_settled', 'u_max', 'diverged'}


def run(*args, **kw):
    return subprocess.run(CMD + list(args), capture_output=True, text=True, timeout=300, **kw)


def test_sim_json_schema():
    r = run('sim', '--config', 'config/paper.yaml', '--duration', '0.05', '--json', '--controller', 'pd')
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == KEYS and out['controller'] == 'pd' and out['dt'] == 0.001
    assert [a['id'] for a in out['agents']] == [1, 2, 3]
    assert all(set(a) == AGENT_KEYS for a in out['agents'])


def test_agents_option_generates_a_ring():
    r = run('sim', '--config', 'config/paper.yaml', '--duration', '0.01', '--json', '--agents', '7')
    assert r.returncode == 0, r.stderr
    assert [a['id'] for a in json.loads(r.stdout)['agents']] == list(range(1, 8))


@pytest.mark.parametrize('args,needle', [
    (['sim', '--config', 'missing.yaml'], 'not found'),
    (['sim', '--config', 'config/paper.yaml', '--controller', 'mpc'], 'invalid choice'),
    (['sim', '--config', 'config/paper.yaml', '--bogus'], 'unrecognized'),
    (['sim', '--config', 'config/paper.yaml', '--duration', 'nan'], 'duration'),
    (['sim', '--config', 'config/paper.yaml', '--seed', '-3'], 'seed'),
    (['sim', '--config', 'config/paper.yaml', '--agents', '0'], 'agents'),
    (['sim', '--config', 'config/paper.yaml', '--dt', '0'], 'dt'),
])
def test_bad_input_one_line_exit_2(args, needle):
    r = run(*args)
    assert r.returncode == 2
    assert r.stdout == ''
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and 'Traceback' not in r.stderr


@pytest.mark.parametrize('content,needle', [
    ('/**:\n  ros__parameters:\n    seed: [1\n', 'malformed YAML'),
    ('- 1\n- 2\n', 'mapping'),
    ('/**:\n  ros__parameters:\n    seed: 0\n', 'missing parameter'),
])
def test_bad_config_files(tmp_path, content, needle):
    p = tmp_path / 'bad.yaml'
    p.write_text(content)
    r = run('sim', '--config', str(p))
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_nan_in_config_parameter(tmp_path):
    text = open('config/paper.yaml').read().replace('rho1: 800.0', 'rho1: .nan')
    p = tmp_path / 'nan.yaml'
    p.write_text(text)
    r = run('sim', '--config', str(p))
    assert r.returncode == 2 and 'nn.rho1' in r.stderr and 'finite' in r.stderr


@pytest.mark.parametrize('node,args,needle', [
    ('agent', ['-p', 'id:=9'], '`id` = 9'),
    ('plant', ['-p', 'nn.rho1:=-1.0'], 'nn.rho1'),
    ('leader', ['-p', 'dt:=5.0'], '`dt`'),
])
def test_node_subcommands_reject_bad_parameters(node, args, needle):
    """geonn-ros leader|agent|plant hand --ros-args to rclpy; bad parameters: one line, exit 2."""
    r = run(node, '--ros-args', *args)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
