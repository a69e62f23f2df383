"""Plant realism (geonn_ros/realism.py, docs/DESIGN.md section 5.8): sensor noise, saturation, delays.

The noise is white with the configured std, a pure function of (seed, agent id, step); saturation
clamps exactly; a delay shifts by exactly d steps; with every key absent or zero the closed loop is
the ideal one bit for bit; the graph's pieces (Plant, GroundTruth, AgentCore) give sim's metrics.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from geonn_ros.groups.so3 import log_so3
from geonn_ros.lockstep import AgentCore, GroundTruth
from geonn_ros.realism import NoiseStream, PlantRealism, RealismSpec, noise_draws, noise_key
from geonn_ros.scenario import (
    FLOAT_RANGES,
    INT_RANGES,
    ConfigError,
    load_scenario,
    read_params_file,
    scenario_from_params,
)
from geonn_ros.sim import Plant, simulate, step_time

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / 'config' / 'paper.yaml'
REALISM = ROOT / 'config' / 'realism.yaml'


def scenario(duration=0.05, **keys):
    return scenario_from_params({**read_params_file(PAPER), 'duration': duration, **keys})


def spec(**kw):
    full = {'noise_position': np.zeros(3), 'noise_attitude': np.zeros(3), 'noise_twist': np.zeros(6),
            'u_limit': np.zeros(6)}
    full.update({k: np.asarray(v, dtype=float) if k in full else v for k, v in kw.items()})
    return RealismSpec(**full)


# ------------------------------------------------------------------------------------------ noise

def test_noise_is_a_pure_function_of_seed_id_and_step():
    key = noise_key(0, 1)
    a = noise_draws(key, 17)
    assert np.array_equal(a, noise_draws(key, 17)) and a.shape == (12,)
    assert np.array_equal(NoiseStream(key).draws(17), a)                      # the fast path: same numbers
    assert not np.array_equal(noise_draws(key, 18), a)
    assert not np.array_equal(noise_draws(noise_key(0, 2), 17), a)
    assert not np.array_equal(noise_draws(noise_key(1, 1), 17), a)
    # any order of steps: a fresh stream at step 500 = a stream that went through 0..499 first
    s = spec(noise_twist=[0.1] * 6)
    seq = PlantRealism(s, 0, [1, 2])
    for k in range(500):
        seq.draws(k)
    assert np.array_equal(seq.draws(500), PlantRealism(s, 0, [1, 2]).draws(500))
    assert np.array_equal(PlantRealism(s, 0, [2]).draws(500)[0], seq.draws(500)[1])   # per agent, not per team


def test_noise_statistics_match_the_configured_std():
    sp, sr, sx = np.array([0.005, 0.01, 0.02]), np.array([0.005, 0.002, 0.01]), np.arange(1, 7) * 0.01
    real = PlantRealism(spec(noise_position=sp, noise_attitude=sr, noise_twist=sx), 3, [1, 2])
    rng = np.random.default_rng(5)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    g = np.tile(np.eye(4), (2, 1, 1))
    g[:, :3, :3], g[:, :3, 3] = R, [1.0, -2.0, 3.0]
    xi = np.tile(np.arange(6.0), (2, 1))
    n = 5000
    dp, dr, dx = np.empty((n, 2, 3)), np.empty((n, 2, 3)), np.empty((n, 2, 6))
    for k in range(n):
        g_m, xi_m = real.measure(k, g, xi)
        Rm = g_m[:, :3, :3]
        assert np.allclose(Rm.transpose(0, 2, 1) @ Rm, np.eye(3), atol=1e-12)       # on SE(3)
        assert np.allclose(np.linalg.det(Rm), 1.0, atol=1e-12) and np.array_equal(g_m[:, 3], g[:, 3])
        dp[k] = g_m[:, :3, 3] - g[:, :3, 3]                      # world frame
        dr[k] = log_so3(R.T @ Rm)                                # body frame, on the right
        dx[k] = xi_m - xi
    for d, s in ((dp, sp), (dr, sr), (dx, sx)):
        flat = d.reshape(-1, d.shape[-1])
        assert np.all(np.abs(flat.mean(axis=0)) < 4 * s / np.sqrt(flat.shape[0]))
        assert np.allclose(flat.std(axis=0), s, rtol=0.05)
    cross = np.corrcoef(np.concatenate([dp[:, 0], dr[:, 0], dx[:, 0]], axis=1).T)
    assert np.max(np.abs(cross - np.eye(12))) < 0.06                            # independent axes
    lag = np.corrcoef(dx[1:, 0, 0], dx[:-1, 0, 0])[0, 1]
    assert abs(lag) < 0.06                                                       # white in time


def test_compiled_and_numpy_noise_rotations_agree():
    """exp_rotations' compiled path (exp_se3_into per vector) against its numpy twin exp_so3."""
    from geonn_ros.realism import exp_rotations
    rng = np.random.default_rng(2)
    w = rng.normal(size=(60, 3)) * np.repeat([1e-9, 1e-5, 1e-3, 0.1, 1.0, 3.0], 10)[:, None]   # both branches
    assert np.allclose(exp_rotations(w), exp_rotations(w, backend='numpy'), rtol=0, atol=1e-15)


def test_measure_twice_in_one_step_gives_the_same_state():
    real = PlantRealism(spec(noise_twist=[0.1] * 6, output_delay_steps=2), 0, [1])
    g, xi = np.eye(4)[None], np.zeros((1, 6))
    a = real.measure(0, g, xi)
    b = real.measure(0, g + 1.0, xi + 1.0)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


# ------------------------------------------------------------------------------------ saturation

def test_saturation_clamps_exactly_and_only_the_limited_axes():
    real = PlantRealism(spec(u_limit=[1.0, 0.0, 2.0, 0.0, 5.0, 0.5]), 0, [1, 2])
    u = np.array([[3.0, -1e6, -2.5, 7.0, 4.0, -0.7], [-0.3, 1.234, 2.0, -7.0, -9.0, 0.49]])
    got = real.apply(u)
    assert np.array_equal(got, [[1.0, -1e6, -2.0, 7.0, 4.0, -0.5], [-0.3, 1.234, 2.0, -7.0, -5.0, 0.49]])
    assert not np.shares_memory(got, u) and u[0, 0] == 3.0


def test_saturated_sim_never_applies_more_than_the_limit():
    lim = [2.0, 2.0, 2.0, 5.0, 5.0, 5.0]
    h = simulate(scenario(0.1, **{'plant.u_limit': lim}), 'nn', history_every=1).history
    assert np.max(np.abs(h['u'])) > 5.0                                          # the law asks for more
    assert np.array_equal(h['u_applied'], np.clip(h['u'], -np.array(lim), np.array(lim)))


# ----------------------------------------------------------------------------------------- delay

def test_input_delay_shifts_the_applied_wrenches_by_exactly_d_steps():
    sc0, sc3 = scenario(), scenario(**{'plant.input_delay_steps': 3})
    p0, p3 = Plant(sc0), Plant(sc3)
    rng = np.random.default_rng(1)
    applied0, applied3 = [], []
    for k in range(20):                                                          # open loop: same commands
        u = rng.normal(size=(3, 6))
        p0.advance(step_time(k, sc0.dt_ns), sc0.dt, u)
        p3.advance(step_time(k, sc3.dt_ns), sc3.dt, u)
        applied0.append(p0.u_applied.copy())
        applied3.append(p3.u_applied.copy())
    applied0, applied3 = np.array(applied0), np.array(applied3)
    assert np.array_equal(applied3[3:], applied0[:-3]) and np.array_equal(applied3[:3], np.zeros((3, 3, 6)))
    # closed loop: what the plant integrates at step k is what the controllers commanded at k - d
    h = simulate(scenario(**{'plant.input_delay_steps': 2}), 'nn', history_every=1).history
    assert np.array_equal(h['u_applied'][2:], h['u'][:-2]) and not np.any(h['u_applied'][:2])


def test_output_delay_shifts_the_measured_state_by_exactly_d_steps():
    sc = scenario(**{'plant.output_delay_steps': 4})
    h = simulate(sc, 'nn', history_every=1).history
    assert np.array_equal(h['g_meas'][4:], h['g'][:-4])                          # through the same wire
    assert np.array_equal(h['g_meas'][:4], np.repeat(h['g'][:1], 4, axis=0))    # the initial state until then
    p = Plant(sc)
    xis = []
    for k in range(10):
        xis.append(p.xi.copy())
        _, xi_m = p.measure(k)
        assert np.array_equal(xi_m, xis[max(k - 4, 0)])
        p.advance(step_time(k, sc.dt_ns), sc.dt, np.ones((3, 6)))


def test_realtime_input_delay_holds_the_wrench_of_d_publish_periods_ago():
    real = PlantRealism(spec(input_delay_steps=1, u_limit=[0, 0, 0, 0, 0, 3.0]), 0, [1])
    P = 5_000_000
    out = {t: real.apply_at(t, np.full((1, 6), t / 1e6), P)[0] for t in range(1_000_000, 20_000_001, 1_000_000)}
    assert not np.any(out[4_000_000])                                            # nothing held 5 ms before
    assert np.array_equal(out[6_000_000], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0])       # the hold's value at 1 ms
    assert np.array_equal(out[20_000_000], [15.0] * 5 + [3.0])                  # at 15 ms, saturated


# -------------------------------------------------------------------------------------- defaults

def test_absent_or_zero_keys_are_the_ideal_plant_bit_for_bit():
    zero = {'plant.noise.position': 0.0, 'plant.noise.attitude': [0.0, 0.0, 0.0], 'plant.noise.twist': 0,
            'plant.u_limit': [0] * 6, 'plant.input_delay_steps': 0, 'plant.output_delay_steps': 0}
    base, zeroed = scenario(0.2), scenario(0.2, **zero)
    assert not base.realism.active and not zeroed.realism.active
    p = Plant(base)
    g, xi = p.measure(0)
    assert g is p.g and xi is p.xi                                               # the true arrays themselves
    u = np.ones((3, 6))
    assert p.realism.apply(u) is u
    a, b = simulate(base, 'nn', history_every=1), simulate(zeroed, 'nn', history_every=1)
    assert set(a.history) == set(b.history) == {'t', 'g', 'g_d', 'xi_tilde', 'u', 'xi_star', 'g0'}
    assert all(np.array_equal(a.history[k], b.history[k]) for k in a.history)
    assert a.agents == b.agents and 'measured' not in a.agents[0]


# ---------------------------------------------------------------------------------- the graph's parts

def test_plant_groundtruth_and_agents_give_sims_metrics():
    """The graph's computation without DDS: the plant publishes Plant.measure (through the wire), agents
    step AgentCore on it, the plant's GroundTruth takes the true state: = simulate, true and measured."""
    from geonn_ros.groups.so3 import wire_roundtrip_pose
    from geonn_ros.sim import Leader
    sc = load_scenario(REALISM).with_overrides(duration=0.1).replace(settle_time=0.02)
    ref = simulate(sc, 'nn').agents
    plant, leader, truth = Plant(sc), Leader(sc), GroundTruth(sc, sc.agent_ids)
    cores = [AgentCore(sc, 'nn', i) for i in sc.agent_ids]
    for k in range(100):
        t = step_time(k, sc.dt_ns)
        dxi0 = leader.control(t)
        lead = {'pose': wire_roundtrip_pose(leader.g[0]), 'twist': leader.xi[0].copy(), 'accel': dxi0[0].copy()}
        g_m, xi_m = plant.measure(k)
        u = np.stack([c.step(k * sc.dt_ns, {'pose': wire_roundtrip_pose(g_m[j]), 'twist': xi_m[j]}, lead).u
                      for j, c in enumerate(cores)])
        truth.step(k, plant.g, plant.xi, u)
        leader.advance(t, sc.dt)
        plant.advance(t, sc.dt, u)
    keys = ('pos_err_max_settled', 'pos_err_rms_settled', 'rot_err_max_settled', 'vel_err_rms_settled', 'u_max')
    for j, (want, got) in enumerate(zip(ref, truth.agents())):
        assert {k: got[k] for k in keys} == {k: want[k] for k in keys}
        mine = cores[j].summary()
        assert {k: mine[k] for k in keys} == {k: want['measured'][k] for k in keys}
        assert want['measured']['pos_err_max_settled'] != want['pos_err_max_settled']
    with pytest.raises(ValueError, match='in order'):
        truth.step(5, plant.g, plant.xi, u)


# ------------------------------------------------------------------------------------ validation

def test_realism_keys_have_ranges_for_the_parameter_descriptors():
    for key in ('plant.noise.position', 'plant.noise.attitude', 'plant.noise.twist', 'plant.u_limit'):
        assert FLOAT_RANGES[key][0] == 0.0
    assert INT_RANGES['plant.input_delay_steps'][0] == INT_RANGES['plant.output_delay_steps'][0] == 0


@pytest.mark.parametrize('key, value, says', [
    ('plant.noise.position', float('nan'), 'must be finite'),
    ('plant.noise.position', -0.1, 'out of range'),
    ('plant.noise.position', [0.1, 0.1], 'list of 3 numbers or one number'),
    ('plant.noise.attitude', [0.0, float('inf'), 0.0], 'must be finite'),
    ('plant.noise.attitude', 4.0, 'out of range'),
    ('plant.noise.twist', [0.1] * 5, 'list of 6 numbers'),
    ('plant.noise.twist', 'x', 'must be a number'),
    ('plant.u_limit', [1.0] * 5, 'list of 6 numbers'),
    ('plant.u_limit', [1.0, 1.0, 1.0, -1.0, 1.0, 1.0], 'out of range'),
    ('plant.u_limit', 3.0, 'list of 6 numbers'),
    ('plant.input_delay_steps', -1, 'out of range'),
    ('plant.input_delay_steps', 1.5, 'must be an integer'),
    ('plant.output_delay_steps', 10 ** 6, 'out of range'),
])
def test_bad_realism_values_are_one_line_naming_the_key(key, value, says):
    with pytest.raises(ConfigError) as e:
        scenario(**{key: value})
    msg = str(e.value)
    assert f'`{key}' in msg and says in msg and '\n' not in msg, msg


def test_sim_exits_2_with_one_line_on_a_bad_realism_key(tmp_path):
    p = tmp_path / 'bad.yaml'
    p.write_text(f'/**:\n  ros__parameters:\n    extends: {REALISM}\n    plant:\n      noise:\n        twist: .nan\n')
    r = subprocess.run([sys.executable, '-m', 'geonn_ros.cli', 'sim', '--config', str(p), '--json'],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stdout == '', r.stdout + r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and '`plant.noise.twist`' in r.stderr, r.stderr


def test_example_config_is_the_paper_with_realism_and_the_robust_law():
    sc = load_scenario(REALISM)
    base = load_scenario(PAPER)
    r = sc.realism
    assert sc.nn.variant == 'robust' and sc.duration == base.duration and sc.dt_ns == base.dt_ns
    assert np.array_equal(r.noise_position, [0.005] * 3) and np.array_equal(r.noise_attitude, [0.005] * 3)
    assert np.array_equal(r.noise_twist, [0.02] * 6) and r.saturated
    assert r.input_delay_steps == r.output_delay_steps == 1
