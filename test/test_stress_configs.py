"""config/stress/*.yaml: every file loads, and differs from config/paper.yaml exactly in what it claims.

Also the scenario loader's `extends` key (deep merge of mappings, lists and scalars replaced).
No simulation here: the figures are bench/bench_robust.py's.
"""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geonn_ros.scenario import ConfigError, load_scenario, read_params_file

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / 'config' / 'paper.yaml'
STRESS = ROOT / 'config' / 'stress'
AGENTS = (1, 2, 3)


def _per_agent(**kw):
    return {f'agent_{i}.{k}': v for i in AGENTS for k, v in kw.items()}


def _dt(dt):
    return {'dt': dt, 'plant_substeps': math.ceil(round(dt / 0.001, 9))}


NOISE = {'plant.noise.position': 0.005, 'plant.noise.attitude': 0.005, 'plant.noise.twist': 0.02}
SAT15 = {'plant.u_limit': [3.54, 8.46, 7.41, 45.8, 71.6, 105.6]}     # 1.5x the oracle's measured peak (sat10: 1x)
REALISM_PREFIXES = ('plant.noise.', 'plant.u_limit', 'plant.input_delay_steps', 'plant.output_delay_steps')

# file -> the flat parameters it sets, with their values; every other parameter must equal paper.yaml's
CLAIMS = {
    'light.yaml': {'plant.inertia_base': [0.12, 0.13, 0.11, 0.14], 'plant.inertia_random': 0.05,
                   'plant.inertia_osc': 0.02},
    'tiny.yaml': {'plant.inertia_base': [0.02, 0.021, 0.019, 0.022], 'plant.inertia_random': 0.004,
                  'plant.inertia_osc': 0.002},
    'heavy20.yaml': {'plant.inertia_base': [18.0, 19.0, 17.0, 20.0], 'plant.inertia_random': 2.0,
                     'plant.inertia_osc': 2.0, 'plant.com_shift': [0.15, 0.0, 0.0]},
    'heavy.yaml': {'plant.inertia_base': [2.1, 2.4, 1.8, 2.4], 'plant.inertia_random': 3.0,
                   'plant.inertia_osc': 1.5, 'plant.com_shift': [0.15, 0.0, 0.0]},
    'slots_yaw.yaml': _per_agent(offset_rotvec=[0.0, 0.0, 0.6]),
    'slots_roll.yaml': _per_agent(offset_rotvec=[0.3, 0.0, 0.0]),
    'faults_wide.yaml': _per_agent(fault_axes=[0, 2, 3, 4, 5], fault_start=4.0, fault_base=0.5, fault_amp=0.0),
    'faults_deep.yaml': _per_agent(fault_axes=[0, 4], fault_start=2.0, fault_base=0.2, fault_amp=0.3),
    'disturbance_strong.yaml': {'plant.disturbance_amplitude': [-1.5, -1.5, -1.5, -3.0, -3.0, -3.0],
                                'plant.disturbance_period': 10.0},
    'dt_0p25ms.yaml': _dt(0.00025),
    'dt_0p5ms.yaml': _dt(0.0005),
    'dt_1ms.yaml': _dt(0.001),                                    # = paper.yaml, named for the sweep
    'dt_2ms.yaml': _dt(0.002),
    'dt_5ms.yaml': _dt(0.005),
    # plant realism (docs/DESIGN.md section 5.8): keys paper.yaml does not set (absent: the ideal plant)
    'noise.yaml': NOISE,
    'sat15.yaml': SAT15,
    'sat10.yaml': {'plant.u_limit': [2.36, 5.64, 4.94, 30.55, 47.74, 70.37]},
    'delay1.yaml': {'plant.input_delay_steps': 1},
    'delay2.yaml': {'plant.input_delay_steps': 2},
    'combo.yaml': {**_per_agent(fault_axes=[0, 2, 3, 4, 5], fault_start=4.0, fault_base=0.5, fault_amp=0.0),
                   **NOISE, **SAT15, 'plant.input_delay_steps': 1},
}


def _differs(a, b):
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        return not (isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b)
                    and all(not _differs(x, y) for x, y in zip(a, b)))
    return a != b


def test_every_stress_file_is_claimed():
    assert sorted(p.name for p in STRESS.glob('*.yaml')) == sorted(CLAIMS)


@pytest.mark.parametrize('name', sorted(CLAIMS))
def test_stress_file_differs_from_paper_exactly_as_claimed(name):
    paper, flat = read_params_file(PAPER), read_params_file(STRESS / name)
    added = set(flat) - set(paper)
    assert not set(paper) - set(flat) and all(k.startswith(REALISM_PREFIXES) for k in added), \
        f'{name} adds or drops parameters: {set(flat) ^ set(paper)}'
    claims = CLAIMS[name]
    changed = sorted(k for k, v in flat.items() if k in added or _differs(v, paper[k]))
    assert set(changed) <= claims.keys(), f'{name} changes parameters it does not claim: {changed}'
    for k, v in claims.items():
        assert not _differs(flat[k], v), f'{name}: {k} = {flat[k]}, claimed {v}'
    assert changed or name == 'dt_1ms.yaml', f'{name} is paper.yaml'
    sc = load_scenario(STRESS / name)                              # and it validates as a Scenario
    assert sc.agent_ids == list(AGENTS)
    assert sc.dt / sc.substeps <= 0.001 + 1e-15                    # plant step kept at <= 1 ms


def test_heavy_bodies_keep_positive_inertia():
    sc = load_scenario(STRESS / 'heavy.yaml')
    paper = load_scenario(PAPER)
    model, model_paper = sc.agent_model(), paper.agent_model()
    # I(t) = 3 I_paper(t) draw for draw (same seeds), and its minimum over t is positive
    np.testing.assert_allclose(model.inertia_diag, 3 * model_paper.inertia_diag, rtol=1e-12)
    assert (model.inertia_diag - model.inertia_osc[:, None]).min() > 0.25
    assert np.allclose(sc.com_shift, [0.15, 0, 0])


def test_rotated_slots_are_rotations_of_the_paper_slots():
    paper = load_scenario(PAPER)
    for name, rv in (('slots_yaw.yaml', [0, 0, 0.6]), ('slots_roll.yaml', [0.3, 0, 0])):
        sc = load_scenario(STRESS / name)
        for a, b in zip(sc.agents, paper.agents):
            np.testing.assert_array_equal(a.offset[:3, 3], b.offset[:3, 3])
            R = a.offset[:3, :3]
            angle = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))
            axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * math.sin(angle))
            np.testing.assert_allclose(angle * axis, rv, atol=1e-12)
            np.testing.assert_array_equal(a.g0, b.g0)


@pytest.mark.parametrize('name', sorted(CLAIMS))
def test_stress_file_is_a_ros_params_file(name):
    """rcl's own parser (rclpy.init parses --params-file) takes it: `extends` is a string parameter
    there, and a node given the file gets its changes as overrides of the declared paper values."""
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(args=['stress', '--ros-args', '--params-file', str(STRESS / name)], context=ctx)
    rclpy.shutdown(context=ctx)


# --- the `extends` key ----------------------------------------------------------------------

def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_extends_deep_merges_mappings_and_replaces_lists(tmp_path):
    _write(tmp_path / 'base.yaml', '/**:\n  ros__parameters:\n    a: {x: 1, y: [1, 2, 3], z: {p: 1, q: 2}}\n'
                                   '    b: 5\n    c: {d: 1}\n    e: 2\n')
    _write(tmp_path / 'sub' / 'mid.yaml', '/**:\n  ros__parameters:\n    extends: ../base.yaml\n'
                                          '    a: {y: [9], z: {q: 7}}\n    c: 3\n')
    top = _write(tmp_path / 'sub' / 'top.yaml', 'extends: mid.yaml\nb: 6\ne: {f: 4}\n')     # plain mapping too
    assert read_params_file(top) == {'a.x': 1, 'a.y': [9], 'a.z.p': 1, 'a.z.q': 7, 'b': 6, 'c': 3, 'e.f': 4}


@pytest.mark.parametrize('text, message', [
    ('extends: nowhere.yaml\n', '`extends` file not found: nowhere.yaml'),
    ('extends: [a.yaml]\n', '`extends` must be the path of a scenario file'),
    ('extends: self.yaml\n', 'makes a cycle'),
])
def test_extends_errors_name_the_file(tmp_path, text, message):
    p = _write(tmp_path / 'self.yaml', '/**:\n  ros__parameters:\n    seed: 0\n    ' + text)
    with pytest.raises(ConfigError) as exc:
        read_params_file(p)
    assert message in str(exc.value) and str(p) in str(exc.value) and '\n' not in str(exc.value)


def test_extends_cycle_through_two_files(tmp_path):
    _write(tmp_path / 'a.yaml', 'extends: b.yaml\nseed: 1\n')
    b = _write(tmp_path / 'b.yaml', '/**:\n  ros__parameters:\n    extends: a.yaml\n')
    with pytest.raises(ConfigError, match='makes a cycle'):
        read_params_file(b)


def test_cli_bad_extends_is_one_line_exit_2(tmp_path):
    p = _write(tmp_path / 'bad.yaml', '/**:\n  ros__parameters:\n    extends: missing.yaml\n')
    r = subprocess.run([sys.executable, '-m', 'geonn_ros.cli', 'sim', '--config', str(p), '--quiet'],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and r.stderr.count('\n') == 1 and 'missing.yaml' in r.stderr, r.stderr
