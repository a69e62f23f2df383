"""geonn-ros command line: JSON schema, bad input -> one line on stderr and exit 2."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

CMD = [sys.executable, '-m', 'geonn_ros.cli']
ROOT = Path(__file__).resolve().parents[1]
PAPER = (ROOT / 'config' / 'paper.yaml').read_text()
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
    # issue 9, the one-line contract: each of these gave a traceback or ran on
    (['sim', '--config', 'config/paper.yaml', '--duration', '1e300'], 'option --duration = 1e+300 is out of range'),
    (['sim', '--config', 'config/paper.yaml', '--duration', '1e9'], 'option --duration = 1000000000.0 is out of range'),
    (['sim', '--config', 'config/paper.yaml', '--duration', '1e-9'], 'option --duration = 1e-09 is out of range'),
    (['sim', '--config', 'config/paper.yaml', '--dt', '1e-6', '--duration', '1000'], 'above the limit of 1e+08'),
    (['sim', '--config', 'config/paper.yaml', '--dt', '0.1', '--duration', '0.01'], 'shorter than one control period'),
    (['sim', '--config', 'config/paper.yaml', '--seed', '2147483648'], 'option --seed = 2147483648 is out of range'),
    (['sim', '--config', 'config/paper.yaml', '--agents', '100001'], 'option --agents = 100001 is out of range'),
    (['agent', '--bogus'], 'geonn-ros agent: error: unrecognized arguments: --bogus'),
    (['plant', '--ros-args', '-p', 'truth_every:=5', '--', 'extra'], 'unrecognized arguments: extra'),
    (['leader', '--ros-args', '-x'], 'unknown ROS arguments after --ros-args: -x'),
])
def test_bad_input_one_line_exit_2(args, needle):
    r = run(*args)
    assert r.returncode == 2, r.stderr
    assert r.stdout == ''
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and 'Traceback' not in r.stderr, r.stderr


@pytest.mark.parametrize('option,value', [('--duration', '1e9'), ('--seed', '-1'), ('--dt', '5'), ('--agents', '0')])
def test_option_values_are_blamed_on_the_option(option, value):
    r = run('sim', '--config', 'config/paper.yaml', option, value)
    assert r.returncode == 2 and f'option {option}' in r.stderr and 'paper.yaml' not in r.stderr, r.stderr


@pytest.mark.parametrize('old,new,needle', [
    # a typo in a key: named, with the closest valid key, instead of running on the default
    ('rho1: 800.0', 'rho_1: 800.0', 'unknown parameter `nn.rho_1` (did you mean `nn.rho1`?)'),
    ('kp: 1.0', 'kpp: 1.0', 'unknown parameter `gains.kpp` (did you mean `gains.kp`?)'),
    ('fault_axes: [0, 4]                     #', 'fault_axis: [0, 4]                     #',
     'unknown parameter `agent_1.fault_axis` (did you mean `agent_1.fault_axes`?)'),
    ('agent_ids: [1, 2, 3]', 'agent_id: [1, 2, 3]', 'unknown parameter `agent_id` (did you mean `agent_ids`?)'),
    # an inertia that turns negative over time: I >= 0.6 (the smallest inertia_base) and 5.0 sin(...)
    ('inertia_osc: 0.5', 'inertia_osc: 5.0', '`plant.inertia_osc` = 5.0 must be below the smallest'),
    ('inertia_osc: 0.5', 'inertia_osc: 0.6', '`plant.inertia_osc` = 0.6 must be below the smallest'),
    # plain numbers in messages, not np.float64(...) reprs
    ('K_diag: [5.0, 5.0, 5.0]', 'K_diag: [5.0, -5.0, 5.0]', '`gains.K_diag` must be positive, got [5.0, -5.0, 5.0]'),
    ('duration: 30.0 ', 'duration: 1.0e9 ', '`duration` = 1000000000.0 is out of range'),
])
def test_scenario_file_contract(tmp_path, old, new, needle):
    assert old in PAPER
    p = tmp_path / 'bad.yaml'
    p.write_text(PAPER.replace(old, new, 1))
    r = run('sim', '--config', str(p), '--duration', '0.01')
    assert r.returncode == 2 and r.stdout == '', r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr and 'np.float64' not in r.stderr, r.stderr


def test_config_that_is_not_utf8(tmp_path):
    p = tmp_path / 'latin1.yaml'
    p.write_bytes(PAPER.replace('# The paper', '# Th\xe9 paper', 1).encode('latin-1'))
    r = run('sim', '--config', str(p))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert 'not UTF-8 text (byte 0xe9 at offset' in r.stderr and 'Traceback' not in r.stderr


def test_diverged_sim_exits_1_with_a_line(tmp_path):
    """As `geonn-ros run` does: a diverged closed loop is a failed run (here: every agent starts
    meters away from its slot, past a 0.5 m divergence threshold)."""
    p = tmp_path / 'diverge.yaml'
    p.write_text(PAPER.replace('diverge_pos_err: 1000.0', 'diverge_pos_err: 0.5', 1))
    r = run('sim', '--config', str(p), '--duration', '0.05', '--json')
    assert r.returncode == 1, r.stderr
    out = json.loads(r.stdout)
    assert [a['diverged'] for a in out['agents']] == [True, True, True]
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('geonn-ros sim: the closed loop diverged (agents [1, 2, 3])')


def test_large_team_setup_is_linear():
    """--agents N: the setup (agents, true model, controller) looks agents up by id in O(1)."""
    import time

    from geonn_ros.scenario import load_scenario
    from geonn_ros.sim import Plant
    base = load_scenario(ROOT / 'config' / 'paper.yaml')

    def setup(n):
        sc = base.generated(n)
        t0 = time.perf_counter()
        Plant(sc)
        return time.perf_counter() - t0
    setup(200)                                            # warm up
    small, large = min(setup(1000) for _ in range(3)), min(setup(8000) for _ in range(3))
    # 8x the agents: linear is ~8x, the old linear search per lookup was ~64x
    assert large < 25 * small, (small, large)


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


@pytest.mark.graph                                        # each starts a node (rclpy, DDS)
@pytest.mark.parametrize('node,args,needle', [
    ('agent', ['-p', 'id:=9'], '`id` = 9'),
    ('plant', ['-p', 'nn.rho1:=-1.0'], 'nn.rho1'),
    ('leader', ['-p', 'dt:=5.0'], '`dt`'),
])
def test_node_subcommands_reject_bad_parameters(node, args, needle):
    """geonn-ros leader|agent|plant hand --ros-args to rclpy; bad parameters: one line, exit 2."""
    r = run(node, '--ros-args', *args)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
