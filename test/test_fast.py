"""The compiled kernels (fast.py) give the numpy reference's numbers."""
import math

import numpy as np
import pytest

from geonn_ros import backend, fast, robust
from geonn_ros.controller import NNController, model_based_control
from geonn_ros.groups import SE3, so3
from geonn_ros.metrics import Formation, error_norms
from geonn_ros.model import step_rkmk4
from geonn_ros.scenario import load_scenario
from geonn_ros.sim import make_controller

pytestmark = pytest.mark.skipif(not backend.HAVE_NUMBA, reason='numba not installed')


@pytest.fixture(scope='module')
def sc():
    return load_scenario('config/paper.yaml')


def close(x, y, tol):
    """Agreement relative to the array's own scale (entries near zero would defeat rtol)."""
    return np.abs(x - y).max() <= tol * max(np.abs(x).max(), 1.0)


def near_identity_inputs(rng, B):
    g = SE3.exp(rng.normal(scale=0.3, size=(B, 6)))
    gd = SE3.exp(rng.normal(scale=0.3, size=(B, 6)))
    return g, rng.normal(scale=0.3, size=(B, 6)), gd, rng.normal(scale=0.3, size=(B, 6)), \
        rng.normal(scale=0.3, size=(B, 6))


@pytest.mark.parametrize('order', ['learn_first', 'act_first'])
def test_nn_step_kernel_matches_numpy(sc, order):
    from dataclasses import replace
    nn = replace(sc.nn, update_order=order)
    V0 = np.stack([sc.initial_V(i) for i in sc.agent_ids])
    a = NNController(SE3, sc.error_function(), sc.gains, nn, sc.dt, V0, backend='numpy')
    b = NNController(SE3, sc.error_function(), sc.gains, nn, sc.dt, V0, backend='numba')
    rng = np.random.default_rng(4)
    for k in range(40):
        args = near_identity_inputs(rng, 3)
        ua, ub = a.step(0.0, *args), b.step(0.0, *args)
        assert close(ua, ub, 1e-10)
        for key in ('W_norm', 'V_norm', 'psi', 'xi_dev_norm'):
            assert close(a.monitor()[key], b.monitor()[key], 1e-10)
    for x, y in ((a.W, b.W), (a.V, b.V), (a.grad_W_g, b.grad_W_g), (a.g_star, b.g_star), (a.xi_star, b.xi_star)):
        assert close(x, y, 1e-10)
    assert np.abs(a.W).max() > 1.0


def test_plant_kernel_matches_numpy(sc):
    m = sc.agent_model()
    rng = np.random.default_rng(5)
    for t in (0.3, 4.0, 4.0005, 15.0, 22.5):
        g, xi, u = SE3.exp(rng.normal(size=(3, 6))), rng.normal(size=(3, 6)), 10 * rng.normal(size=(3, 6))
        ga, xa = step_rkmk4(m, t, 1e-3, g, xi, u, 2, backend='numpy')
        gb, xb = step_rkmk4(m, t, 1e-3, g, xi, u, 2)
        assert np.allclose(ga, gb, rtol=0, atol=1e-13) and np.allclose(xa, xb, rtol=1e-13, atol=1e-13)


def test_model_control_kernel_matches_numpy(sc):
    m = sc.agent_model()
    rng = np.random.default_rng(6)
    for t in (1.0, 16.0):
        args = near_identity_inputs(rng, 3)
        ua, aa = model_based_control(m, SE3, sc.error_function(), sc.gains, t, *args, backend='numpy',
                                     with_accel=True)
        ub, ab = model_based_control(m, SE3, sc.error_function(), sc.gains, t, *args, with_accel=True)
        assert np.allclose(ua, ub, rtol=1e-12, atol=1e-12) and np.allclose(aa, ab, rtol=1e-12, atol=1e-12)


def test_wire_roundtrip_is_bit_identical(monkeypatch):
    g = SE3.exp(np.random.default_rng(7).normal(scale=2.0, size=(5000, 6)))
    g[:10, :3, :3] = np.eye(3)                       # exact identity and other ties of Shepperd's branches
    g[10, :3, :3] = np.diag([1.0, -1.0, -1.0])
    fast_out = so3.wire_roundtrip_pose(g)
    monkeypatch.setattr(backend, 'DEFAULT', 'numpy')
    assert np.array_equal(fast_out, so3.wire_roundtrip_pose(g))


def test_formation_and_error_norms_match_numpy(sc, monkeypatch):
    F = Formation(np.stack([a.offset for a in sc.agents]))
    rng = np.random.default_rng(8)
    g0 = SE3.exp(rng.normal(size=6))
    xi0, dxi0 = rng.normal(size=(2, 6))
    fast_d = F.desired(g0, xi0, dxi0)
    g, xi = SE3.exp(rng.normal(size=(3, 6))), rng.normal(size=(3, 6))
    fast_e = error_norms(g, xi, fast_d[0], fast_d[1])
    monkeypatch.setattr(backend, 'DEFAULT', 'numpy')
    for x, y in zip(fast_d, F.desired(g0, xi0, dxi0)):
        assert np.allclose(x, y, rtol=1e-13, atol=1e-13)
    for x, y in zip(fast_e, error_norms(g, xi, fast_d[0], fast_d[1], backend='numpy')):
        assert np.allclose(x, y, rtol=1e-12, atol=1e-13)


def test_closed_loop_short_horizon_matches_numpy(sc, monkeypatch):
    """The closed loop amplifies roundoff (see README): the backends agree to 1e-9 over 0.15 s."""
    from geonn_ros.sim import simulate
    short = sc.with_overrides(duration=0.15)
    a = simulate(short, 'nn', history_every=1)
    monkeypatch.setattr(backend, 'DEFAULT', 'numpy')
    b = simulate(short, 'nn', history_every=1)
    scale = np.abs(b.history['u']).max()
    assert np.abs(a.history['u'] - b.history['u']).max() <= 1e-9 * scale
    assert np.abs(a.history['g'] - b.history['g']).max() <= 1e-9


def test_parallel_kernels_give_the_serial_numbers(sc):
    """Large teams use the prange drivers: the same per-agent code, bit for bit."""
    big = sc.generated(20)
    ids = big.agent_ids
    V0 = np.stack([big.initial_V(i) for i in ids])
    rng = np.random.default_rng(9)
    states = []
    for parallel in (False, True):
        c = NNController(SE3, big.error_function(), big.gains, big.nn, big.dt, V0, backend='numba')
        r = np.random.default_rng(9)
        for _ in range(5):
            args = [np.ascontiguousarray(a) for a in near_identity_inputs(r, len(ids))]
            fast.nn_step_se3(c._state, *args, c._law, c._rates, c._u, c._mon, c._err, parallel=parallel)
        states.append((c.W.copy(), c.V.copy(), c.grad_W_g.copy(), c._u.copy()))
    for x, y in zip(*states):
        assert np.array_equal(x, y)
    m = big.agent_model()
    g, xi, u = SE3.exp(rng.normal(size=(20, 6))), rng.normal(size=(20, 6)), rng.normal(size=(20, 6))
    outs = []
    for parallel in (False, True):
        gg, xx = g.copy(), xi.copy()
        fast.rkmk4_se3(5.0, 1e-3, 1, gg, xx, u, m.params(), parallel=parallel)
        outs.append((gg, xx))
    assert np.array_equal(outs[0][0], outs[1][0]) and np.array_equal(outs[0][1], outs[1][1])


def test_robust_parallel_driver_gives_the_serial_numbers(sc):
    """The robust variant's prange driver (teams of 16+) compiles and gives the serial bits (it
    once failed to compile: a name its prange body used was not in robust's globals)."""
    from dataclasses import replace

    from geonn_ros.sim import simulate
    big = sc.replace(nn=replace(sc.nn, variant='robust')).generated(20).with_overrides(duration=5 * sc.dt)
    outs = []
    for parallel in (False, True):
        ctrl = make_controller('nn', big)
        r = np.random.default_rng(4)
        for _ in range(5):
            args = [np.ascontiguousarray(a) for a in near_identity_inputs(r, len(big.agent_ids))]
            robust.robust_step_se3(ctrl._state, *args, ctrl._law, ctrl._rates, ctrl._u, ctrl._mon, ctrl._err,
                                   parallel=parallel)
        outs.append((ctrl.W.copy(), ctrl._u.copy(), ctrl._mon.copy(), ctrl._err.copy()))
    for x, y in zip(*outs):
        assert np.array_equal(x, y)
    assert simulate(big, 'nn').steps == 5                   # sim --agents 20 with the robust variant


def test_single_quaternion_paths_are_bit_identical(monkeypatch):
    """Messages take the one-matrix / one-quaternion compiled paths; batches take numpy: same bits."""
    g = SE3.exp(np.random.default_rng(10).normal(scale=2.0, size=(2000, 6)))
    Rs = g[:, :3, :3]
    Rs[:3] = np.eye(3)
    Rs[3] = np.diag([1.0, -1.0, -1.0])
    qa = np.stack([so3.quat_from_rot(R) for R in Rs])
    Ra = np.stack([so3.rot_from_quat_checked(q * (1 + 3e-4)) for q in qa])
    with pytest.raises(so3.QuaternionError):
        so3.rot_from_quat_checked(qa[0] * 2)
    with pytest.raises(so3.QuaternionError):
        so3.rot_from_quat_checked(np.array([np.nan, 0, 0, 1.0]))
    monkeypatch.setattr(backend, 'DEFAULT', 'numpy')
    assert np.array_equal(qa, so3.quat_from_rot(Rs))
    assert np.array_equal(Ra, so3.rot_from_quat_checked(qa * (1 + 3e-4)))


# --- backend.py: the one backend decision ------------------------------------------------------

def test_backend_resolves_once_and_checks_names(monkeypatch):
    monkeypatch.setattr(backend, 'DEFAULT', 'numba')
    assert backend.resolve() == 'numba' and backend.compiled() and not backend.compiled('numpy')
    monkeypatch.setattr(backend, 'DEFAULT', 'numpy')
    assert backend.resolve('auto') == 'numpy' and backend.compiled('numba')
    with pytest.raises(backend.BackendError, match='unknown backend'):
        backend.resolve('cuda')
    monkeypatch.setattr(backend, 'ENV_VALUE', 'fortran')
    with pytest.raises(backend.BackendError, match='GEONN_ROS_BACKEND'):
        backend.compiled()
    monkeypatch.setattr(backend, 'ENV_VALUE', 'auto')
    monkeypatch.setattr(backend, 'HAVE_NUMBA', False)
    with pytest.raises(backend.BackendError, match='not installed'):
        backend.resolve('numba')


def test_env_numpy_reaches_every_dispatch(sc):
    """GEONN_ROS_BACKEND=numpy in a fresh process: every module takes the numpy path (no kernel runs)."""
    import subprocess
    import sys
    code = ('import numpy as np\n'
            'from geonn_ros import backend, fast\n'
            'from geonn_ros.sim import make_controller, simulate\n'
            'from geonn_ros.scenario import load_scenario\n'
            'def boom(*a, **k):\n'
            '    raise AssertionError("compiled kernel called")\n'
            'for name in ("nn_step_se3", "rkmk4_se3", "model_control_se3", "formation_desired", "error_norms_into",\n'
            '             "accumulate_metrics"):\n'
            '    setattr(fast, name, boom)\n'
            'from geonn_ros.groups import so3, se3\n'
            'so3.wire_roundtrip_into = so3.quat_from_rot_into = so3.rot_from_quat_checked_into = boom\n'
            'se3.exp_se3_into = boom\n'
            'import geonn_ros.scenario as S\n'
            'S.exp_se3_into = boom\n'
            'sc = load_scenario("config/paper.yaml").with_overrides(duration=0.01)\n'
            'assert backend.DEFAULT == "numpy" and make_controller("nn", sc).backend == "numpy"\n'
            'simulate(sc, "nn"); simulate(sc, "oracle")\n'
            'so3.quat_from_rot(np.eye(3)); so3.rot_from_quat_checked(np.array([0, 0, 0, 1.0]))\n'
            'print("ok")\n')
    import os
    env = dict(os.environ, GEONN_ROS_BACKEND='numpy')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == 'ok', out.stderr[-2000:]


def test_compile_notice_once_and_only_without_cache(monkeypatch, capsys):
    class Kernel:                      # what announce_compile reads from a numba dispatcher
        def __init__(self, index):
            self._cache = type('C', (), {'_cache_file': type('F', (), {'_load_index': lambda self: index})()})()
    monkeypatch.setattr(backend, '_announced', False)
    backend.announce_compile(Kernel({'sig': 1}), Kernel({'sig': 1}))
    assert capsys.readouterr().err == ''
    monkeypatch.setattr(backend, '_announced', False)
    backend.announce_compile(Kernel({'sig': 1}), Kernel({}))
    backend.announce_compile(Kernel({}))
    assert capsys.readouterr().err.count('compiling kernels (first run only)') == 1
    from geonn_ros.sim import simulate
    simulate(load_scenario('config/paper.yaml').with_overrides(duration=0.002), 'nn')   # compiled and cached now
    capsys.readouterr()
    monkeypatch.setattr(backend, '_announced', False)
    fast.announce_compile()            # the real dispatchers have their on-disk cache: no notice
    assert capsys.readouterr().err == ''


def test_layers_point_one_way():
    """groups/ and scenario.py do not import fast; backend.py imports nothing of the project."""
    import ast
    from pathlib import Path
    pkg = Path(fast.__file__).parent

    def imported(path):
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                names.add((node.level, node.module or '', tuple(a.name for a in node.names)))
        return names
    for path in [*sorted((pkg / 'groups').glob('*.py')), pkg / 'scenario.py']:
        for level, module, names in imported(path):
            assert 'fast' not in module.split('.') and 'fast' not in names, path
    assert all(level == 0 for level, _, _ in imported(pkg / 'backend.py'))


def test_nn_input_size_from_one_place(sc):
    from geonn_ros.controller import nn_input_size
    from geonn_ros.groups import SO3
    assert nn_input_size(SE3) == fast.NN_INPUT_SIZE_SE3 == sc.initial_V(1).shape[1] == 42
    assert nn_input_size(SO3) == 27
    V0 = np.stack([sc.initial_V(i) for i in sc.agent_ids])
    with pytest.raises(ValueError, match='inputs'):
        NNController(SE3, sc.error_function(), sc.gains, sc.nn, sc.dt, V0[..., :41])


def test_bad_backend_env_is_one_line_exit_2():
    import os
    import subprocess
    import sys
    env = dict(os.environ, GEONN_ROS_BACKEND='fortran')
    out = subprocess.run([sys.executable, '-m', 'geonn_ros.cli', 'sim', '--config', 'config/paper.yaml',
                          '--duration', '0.01', '--quiet'], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 2 and 'Traceback' not in out.stderr
    assert out.stderr.strip().count('\n') == 0 and 'GEONN_ROS_BACKEND' in out.stderr



@pytest.mark.parametrize('variant', ['paper', 'robust', 'adaptive'])
def test_every_nn_law_leaves_the_tracking_errors_the_metrics_would_compute(sc, variant, monkeypatch):
    """``ctrl.errors`` (fast._error_row in the kernels, controller.error_rows in numpy) is what the
    metrics read instead of computing the errors again: on each backend its norms equal, bit for
    bit, the ones the metrics compute themselves (error_norms), its xi~ is tracking_errors' (numpy:
    bit for bit), and the two backends agree to 1e-12."""
    from dataclasses import replace

    from geonn_ros.controller import tracking_errors
    scv = replace(sc, nn=replace(sc.nn, variant=variant))
    ctrls = {}
    for name in ('numba', 'numpy'):
        monkeypatch.setattr(backend, 'DEFAULT', name)          # the backend is chosen at construction
        ctrls[name] = make_controller('nn', scv, scv.agent_ids)
        assert ctrls[name].backend == name and ctrls[name].errors is None
    rng = np.random.default_rng(11)
    for k in range(10):
        args = near_identity_inputs(rng, 3)
        _, xi_tilde = tracking_errors(SE3, *args[:4])
        rows = {}
        for name, ctrl in ctrls.items():
            ctrl.step(k * sc.dt, *args)
            e = ctrl.errors
            assert e.shape == (3, fast.ERR_SIZE)
            for col, want in zip((fast.ERR_POS, fast.ERR_ROT, fast.ERR_VEL), error_norms(*args[:4], backend=name)):
                assert np.array_equal(e[:, col], want), (name, col)
            assert np.array_equal(e[:, fast.ERR_XI:], xi_tilde) if name == 'numpy' else \
                close(e[:, fast.ERR_XI:], xi_tilde, 1e-13)
            rows[name] = e.copy()
        assert close(rows['numba'], rows['numpy'], 1e-12)


def _in_order(pairs):
    """The in-order sum of a*b over pairs in Python floats (IEEE doubles, the kernels' own operations)."""
    acc = 0.0
    for a, b in pairs:
        acc += a * b
    return acc


@pytest.mark.parametrize('shape', [(6, 50, 42), (6, 7, 5), (4, 3, 2)])
def test_side_by_side_sums_keep_each_sums_order(shape):
    """_tanh_layer (four rows at a time) and _sq_norms (three chains in one sweep, or the fallback for
    other shapes) give exactly the bits of one sum at a time in the original order; fro_rows is _fro."""
    n, m, M = shape
    rng = np.random.default_rng(11)
    G, V, W, x = rng.normal(size=(n, n * m)), rng.normal(size=(m, M)), rng.normal(size=(n, m)), rng.normal(size=M)
    sigma = np.empty(m)
    fast._tanh_layer(V, x, sigma)
    assert [float(s) for s in sigma] == [math.tanh(_in_order(zip(V[j], x))) for j in range(m)]   # libm tanh, as numba
    sG, sV, sW = fast._sq_norms(G, V, W)
    assert sG == _in_order((a, a) for a in G.T.ravel())                 # column by column
    assert sV == _in_order((a, a) for a in V.ravel()) and sW == _in_order((a, a) for a in W.ravel())
    Vs = rng.normal(size=(3, m, M))
    assert list(fast.fro_rows(Vs)) == [np.sqrt(_in_order((a, a) for a in v.ravel())) for v in Vs]
