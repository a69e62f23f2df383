"""geonn-ros command line: JSON schema, bad input -> one line on stderr and exit 2."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
from support import geonn_ros, in_process

CMD = [sys.executable, '-m', 'geonn_ros.cli']
ROOT = Path(__file__).resolve().parents[1]
PAPER = (ROOT / 'config' / 'paper.yaml').read_text()
KEYS = {'controller', 'duration', 'dt', 'seed', 'wall_s', 'realtime_factor', 'agents'}
AGENT_KEYS = {'id', 'pos_err_max_settled', 'pos_err_rms_settled', 'rot_err_max_settled',
              'vel_err_rms_settled', 'u_max', 'diverged'}


def run(*args):
    """`geonn-ros <args>` (support.geonn_ros: `sim` in this process, a node command as a process); `run`,
    which this module calls for its refusals only, in this process too (support.in_process: a run that
    would go on to take a domain raises there). test_the_entry_point_process_answers_as_main_does: the
    process and the call agree."""
    return in_process(args) if str(args[0]) == 'run' else geonn_ros(*args)


def run_process(*args, **kw):
    return subprocess.run(CMD + [str(a) for a in args], capture_output=True, text=True, timeout=300, **kw)


def test_a_stop_signal_during_the_imports_is_remembered_and_raises_only_after_them():
    """entry holds stop signals first with ``raising=False``: one that lands in an import is only
    remembered (a KeyboardInterrupt raised inside importlib's machinery printed a traceback: 2 of 96
    signalled starts), and the raising handler installed after the imports still sees it."""
    import os
    import signal
    import time

    from geonn_ros import signals

    quiet = signals.hold(raising=False)
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        while signals.received() is None and time.monotonic() < deadline:
            time.sleep(0.01)                              # poll: the handler runs between bytecodes; raises nothing
        assert signals.received() == 'SIGTERM'
        raising = signals.hold()
        try:
            assert signals.received() == 'SIGTERM'        # what entry checks once its imports are done
            signals.release({}, forget=True)
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), signal.SIGHUP)
                while time.monotonic() < deadline + 5.0:
                    time.sleep(0.01)
            assert signals.received() == 'SIGHUP'
        finally:
            signals.release(raising)
    finally:
        signals.release(quiet)
    assert signal.getsignal(signal.SIGTERM) is not signals.remember and signals.received() is None


@pytest.mark.parametrize('args', [
    ['sim', '--config', 'missing.yaml'],
    ['sim', '--config', 'config/paper.yaml', '--duration', '1e300'],
    ['sim', '--config', 'config/paper.yaml', '--bogus'],
    ['sim', '--config', 'config/paper.yaml', '--duration', '0.02', '--json', '--controller', 'pd'],
])
def test_the_entry_point_process_answers_as_main_does(args):
    """The in-process runner stands for the process: same exit status, stdout and stderr (a run's
    progress line and the JSON's wall-clock keys aside)."""
    a, b = in_process(args), run_process(*args)
    assert a.returncode == b.returncode, (a, b)
    if a.returncode == 0:
        assert [ln for ln in a.stderr.splitlines() if 'elapsed' not in ln] == \
            [ln for ln in b.stderr.splitlines() if 'elapsed' not in ln], (a.stderr, b.stderr)
        ja, jb = json.loads(a.stdout), json.loads(b.stdout)
        for j in (ja, jb):
            j.pop('wall_s'), j.pop('realtime_factor')
        assert ja == jb
    else:
        assert a.stdout == b.stdout and a.stderr == b.stderr, (a, b)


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
    small, large = min(setup(500) for _ in range(3)), min(setup(4000) for _ in range(3))
    # 8x the agents: linear is ~8x, the old linear search per lookup was ~64x
    assert large < 25 * small, (small, large)


@pytest.mark.parametrize('n', [1, 4, 12, 13, 100, 1000])
def test_generated_slots_are_a_compact_lattice(n):
    """Generated slots: n of them, each >= 10 m from the leader and >= 5 m from every other, nearest
    first, on the 5 m lattice, and the team's radius grows as n^(1/3) (a ring's grew as n)."""
    import numpy as np

    from geonn_ros.scenario import lattice_slots
    p = np.array(lattice_slots(n))
    assert p.shape == (n, 3)
    r = np.linalg.norm(p, axis=1)
    assert r.min() >= 10.0 and np.all(np.diff(r) >= 0)
    assert np.array_equal(p, np.round(p / 5.0) * 5.0)
    if n > 1:
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(n) * 1e9
        assert d.min() >= 5.0 - 1e-12
    # every lattice point nearer than the farthest slot is a slot: nothing nearer was skipped
    k = int(r.max() / 5.0) + 1
    g = np.stack(np.meshgrid(*[np.arange(-k, k + 1) * 5.0] * 3, indexing='ij'), -1).reshape(-1, 3)
    gr = np.linalg.norm(g, axis=1)
    assert np.sum((gr >= 10.0) & (gr < r.max() - 1e-9)) == np.sum(r < r.max() - 1e-9)
    assert r.max() <= 10.0 + 5.0 * (3 * n / (4 * np.pi)) ** (1 / 3)


def test_a_large_generated_team_of_the_paper_law_does_not_diverge():
    """300 generated agents, paper law: the team stays compact, so no slot asks for hundreds of m/s^2
    when the leader sets off (with one ring of radius 239 m, two agents diverged within 0.09 s)."""
    from geonn_ros.scenario import load_scenario
    from geonn_ros.sim import simulate
    sc = load_scenario(ROOT / 'config' / 'paper.yaml').with_overrides(duration=0.15).generated(300)
    r = simulate(sc, 'nn')
    assert r.steps == 150 and not any(a['diverged'] for a in r.agents)
    assert max(a['u_max'] for a in r.agents) < 1e4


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


# ------------------------------------------------------------------------------------------------
# issue 17 item 7: hostile scenario files. Each gave a traceback, minutes of parsing, numpy warnings
# or a silently different scenario; now: exit 2, one line naming the problem, nothing run.

def _hostile(kind: str) -> str:
    """The text of a hostile scenario file (paper.yaml with one change, or built from scratch)."""
    head = '/**:\n  ros__parameters:\n'
    if kind == 'deep':                               # 3,000 levels: RecursionError in PyYAML's composer
        return head + '    seed: ' + '[' * 3000 + ']' * 3000 + '\n'
    if kind == 'deep-block':                         # 40 levels of block mappings (below libyaml's own limit)
        return head + ''.join('    ' + '  ' * i + f'k{i}:\n' for i in range(40)) + '    ' + '  ' * 40 + 'x: 1\n'
    if kind == 'huge-file':                          # 2 MiB (a comment): was parsed for minutes, then run
        return PAPER + '#' + 'x' * (2 << 20) + '\n'
    if kind == 'long-list':                          # 300,000 items
        return PAPER.replace('agent_ids: [1, 2, 3]', 'agent_ids: [' + ','.join(['1'] * 300_000) + ']')
    if kind == 'long-int':
        return PAPER.replace('seed: 0 ', 'seed: ' + '1' * 5000 + ' ', 1)
    if kind == 'duplicate-key':                      # PyYAML keeps the last silently
        return PAPER.replace('      rho2: 2.0\n', '      rho2: 2.0\n      rho1: 5.0\n', 1)
    if kind == 'duplicate-dotted':                   # nn: {rho1} and nn.rho1: the same parameter twice
        return PAPER.replace('    agent_ids: [1, 2, 3]\n', '    agent_ids: [1, 2, 3]\n    nn.rho1: 5.0\n', 1)
    if kind == 'duplicate-section':
        return PAPER + '/**:\n  ros__parameters:\n    seed: 3\n'
    if kind == 'node-section':                       # was silently ignored by sim and run
        return PAPER + '/plant:\n  ros__parameters:\n    wrench_timeout: 0.5\n'
    if kind == 'beside-ros-parameters':
        return PAPER.replace('/**:\n  ros__parameters:\n', '/**:\n  remap: 1\n  ros__parameters:\n', 1)
    if kind == 'alias':
        return PAPER.replace('gravity: [0.0, 0.0, -10.0]', 'gravity: &g [0.0, 0.0, -10.0]', 1).replace(
            'com_shift: [0.05, 0.0, 0.0]', 'com_shift: *g', 1)
    raise KeyError(kind)


def _changed(old: str, new: str) -> str:
    assert old in PAPER, old
    return PAPER.replace(old, new, 1)


HOSTILE = [
    # (id, file text, what the one line says)
    ('deep', _hostile('deep'), 'line 3: YAML nested deeper than 32 levels'),
    ('deep-block', _hostile('deep-block'), 'YAML nested deeper than 32 levels'),
    ('huge-file', _hostile('huge-file'), 'bytes, larger than a scenario file may be (1048576 bytes = 1 MiB)'),
    ('long-list', _hostile('long-list'), 'a list of 300000 items (a scenario file allows at most 100000'),
    ('long-int', _hostile('long-int'), 'malformed YAML: a number too long to read'),
    ('duplicate-key', _hostile('duplicate-key'), 'line 25: key `rho1` is given twice (first at line 23)'),
    ('duplicate-dotted', _hostile('duplicate-dotted'), 'parameter `nn.rho1` is given twice'),
    ('duplicate-section', _hostile('duplicate-section'), 'key `/**` is given twice (first at line 4)'),
    ('node-section', _hostile('node-section'), 'section `/plant` is not read: a scenario file is read from its '
                                               '`/**: ros__parameters:` section only'),
    ('beside-ros-parameters', _hostile('beside-ros-parameters'), '`/**` holds `remap` beside `ros__parameters`'),
    ('alias', _hostile('alias'), 'YAML aliases (`*name`) are not supported'),
    # every per-agent key, and the leader's, has a physical range: nothing downstream overflows
    ('initial-rotvec', _changed('initial_rotvec: [0.2, -0.2, 0.2]', 'initial_rotvec: [1e300, 0, 0]'),
     '`agent_2.initial_rotvec[0]` = 1e+300 is out of range (must be in [-6.283185307179586, 6.283185307179586])'),
    ('offset-rotvec', _changed('offset_rotvec: [0.0, 0.0, 0.0]', 'offset_rotvec: [0.0, 0.0, -40.0]'),
     '`agent_1.offset_rotvec[2]` = -40.0 is out of range'),
    ('initial-position', _changed('initial_position: [0.0, 1.0, 4.0]', 'initial_position: [0.0, 1.0, 1e200]'),
     '`agent_1.initial_position[2]` = 1e+200 is out of range (must be in [-1000000.0, 1000000.0])'),
    ('offset-position', _changed('offset_position: [-10.0, 0.0, 0.0]', 'offset_position: [-1e7, 0.0, 0.0]'),
     '`agent_2.offset_position[0]` = -10000000.0 is out of range'),
    ('initial-twist', _changed('initial_twist: [0.0, 1.0, 0.0, 0.0, 0.0, 1.0]',
                               'initial_twist: [0, 1, 0, 0, 0, 1e300]'),
     '`agent_3.initial_twist[5]` = 1e+300 is out of range (must be in [-1000.0, 1000.0])'),
    ('fault-period', _changed('fault_period: 30.0', 'fault_period: 1e-300'),
     '`agent_1.fault_period` = 1e-300 is out of range (must be in [1e-06, 1000000000.0])'),
    ('fault-start', _changed('fault_start: 4.0', 'fault_start: 1e300'),
     '`agent_1.fault_start` = 1e+300 is out of range'),
    ('fault-amp', _changed('fault_amp: 0.4', 'fault_amp: 1e300'), '`agent_1.fault_amp` = 1e+300 is out of range'),
    ('leader-rotvec', _changed('      initial_rotvec: [0.0, 0.0, 0.0]\n      initial_twist: [0.0, 0.0, 0.0, 0.0',
                               '      initial_rotvec: [0.0, 1e300, 0.0]\n      initial_twist: [0.0, 0.0, 0.0, 0.0'),
     '`leader.initial_rotvec[1]` = 1e+300 is out of range'),
    ('leader-ref-omega', _changed('ref_omega: 0.1', 'ref_omega: 1e200'),
     '`leader.ref_omega` = 1e+200 is out of range'),
    ('leader-ref-offset', _changed('ref_offset: [0.0, 1.0, 0.0, 0.0, 0.0, 0.0]',
                                   'ref_offset: [0, 1, 0, 0, 0, 1e300]'),
     '`leader.ref_offset[5]` = 1e+300 is out of range (must be in [-1000000.0, 1000000.0])'),
    ('gravity', _changed('gravity: [0.0, 0.0, -10.0]', 'gravity: [0.0, 0.0, -1e300]'), '`gravity[2]` = -1e+300 is out'),
    ('inertia-base', _changed('inertia_base: [0.7, 0.8, 0.6, 0.8]', 'inertia_base: [0.7, 0.8, 0.6, 1e-300]'),
     '`plant.inertia_base[3]` = 1e-300 is out of range (must be in [1e-06, 1000000000.0])'),
]


@pytest.fixture(scope='module')
def hostile_files(tmp_path_factory):
    out = tmp_path_factory.mktemp('hostile')
    files = {}
    for name, text, _ in HOSTILE:
        files[name] = out / f'{name}.yaml'
        files[name].write_text(text)
    return files


def _one_line_exit_2(r, needle):
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and r.stdout == '', (r.returncode, r.stdout[-500:], r.stderr[-2000:])
    assert len(lines) == 1 and 'Traceback' not in r.stderr, r.stderr[-2000:]
    assert needle in lines[0] and 'np.float64' not in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize('command', ['sim', 'run'])
@pytest.mark.parametrize('name, needle', [(c[0], c[2]) for c in HOSTILE], ids=[c[0] for c in HOSTILE])
def test_hostile_config_one_line_exit_2(hostile_files, command, name, needle):
    """sim and run (run refuses before it leases a domain or starts a node) read the file alike."""
    import time
    t0 = time.monotonic()
    r = run(command, '--config', str(hostile_files[name]), '--duration', '0.01')
    line = _one_line_exit_2(r, needle)
    assert line.startswith('geonn-ros: error: ') and str(hostile_files[name]) in line, line
    assert time.monotonic() - t0 < 60, 'refused in seconds, not minutes'


@pytest.mark.parametrize('command', ['sim', 'run'])
def test_control_characters_in_config_path_stay_on_one_line(tmp_path, command):
    """A newline (or an escape sequence) in --config is echoed as a repr, never as a line break."""
    for name in ('no\nsuch.yaml', 'no\x1b[2Jsuch.yaml'):
        r = run(command, '--config', str(tmp_path / name))
        line = _one_line_exit_2(r, 'config file not found: ')
        assert repr(str(tmp_path / name)) in line and '\x1b' not in r.stderr, line
    bad = tmp_path / 'a\nb.yaml'                        # an existing file with a newline in its name
    bad.write_text(_hostile('node-section'))
    r = run(command, '--config', str(bad))
    assert repr(str(bad)) in _one_line_exit_2(r, 'section `/plant` is not read')


def test_paper_config_has_only_the_scenario_section():
    """The shipped configs load (their node sections are gone: the loader would refuse them)."""
    from geonn_ros.scenario import load_scenario
    for p in sorted((ROOT / 'config').rglob('*.yaml')):
        load_scenario(p)


@pytest.mark.parametrize('args', [['run', '--config', 'config/paper.yaml', '--duration', '0.01'],
                                  ['fault', '--agent', '1', '--axes', '0', '--efficiency', '0.5', '--domain', '0']])
def test_in_process_commands_cannot_reach_a_graph(args):
    """The in-process runner stops a command that passed its checks before it takes a domain or opens DDS."""
    from support import WentPastItsChecks
    with pytest.raises(WentPastItsChecks, match='went past its input checks'):
        in_process(args)
