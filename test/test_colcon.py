"""The package builds with colcon (ament_python) and its executables run the way `ros2 run` runs them.

Builds a copy of the package sources into a temporary workspace (so the repo gets no build/,
install/, log/ or egg-info), checks the ament resource index and lib/geonn_ros executables,
then finds the prefix through ament_index_python with AMENT_PREFIX_PATH and PYTHONPATH set as
colcon's setup scripts set them, and starts `agent --ros-args -p id:=2`: the node must come up
as agent 2 (its topics are /agent_2/...), with the installed config from share/geonn_ros.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from graph_support import UP_TIMEOUT, Probe, expected_subscriptions
from rclpy.parameter_client import AsyncParameterClient

from geonn_ros.ros.launcher import ProcessGroup, ros_env
from geonn_ros.run import END_STOP_GRACE_S
from geonn_ros.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).parent / 'colcon'
SOURCES = ('geonn_ros', 'msg_adapters', 'resource', 'config', 'setup.py', 'setup.cfg', 'package.xml')
EXECUTABLES = ('agent', 'leader', 'plant', 'recorder', 'viz', 'live', 'agents')
PYVER = f'python{sys.version_info.major}.{sys.version_info.minor}'

pytestmark = pytest.mark.skipif(not COLCON.exists(), reason='colcon is not installed in this environment')


@pytest.fixture(scope='module')
def workspace(tmp_path_factory) -> Path:
    ws = tmp_path_factory.mktemp('colcon_ws')
    src = ws / 'src' / 'geonn_ros'
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info')
    for name in SOURCES:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=ignore)
        else:
            shutil.copy2(p, src / name)
    r = subprocess.run([str(COLCON), 'build', '--base-paths', 'src', '--build-base', str(ws / 'build'),
                        '--install-base', str(ws / 'install'), '--event-handlers', 'console_direct-'],
                       cwd=ws, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f'colcon build failed:\n{r.stdout}\n{r.stderr}'
    return ws


def _installed_env(ws: Path) -> dict:
    """What `source install/setup.sh` sets for this package (hook/ament_prefix_path, hook/pythonpath)."""
    prefix = ws / 'install' / 'geonn_ros'
    env = ros_env()
    env['AMENT_PREFIX_PATH'] = os.pathsep.join([str(prefix), *filter(None, [env.get('AMENT_PREFIX_PATH')])])
    env['PYTHONPATH'] = os.pathsep.join([str(prefix / 'lib' / PYVER / 'site-packages'),
                                         *filter(None, [env.get('PYTHONPATH')])])
    env['PYTHONUNBUFFERED'] = '1'
    env['GEONN_ROS_BACKEND'] = 'numpy'   # the installed copy has no numba cache yet: ~20 s of compiling
    return env


def test_colcon_install_layout(workspace):
    prefix = workspace / 'install' / 'geonn_ros'
    for exe in EXECUTABLES:
        p = prefix / 'lib' / 'geonn_ros' / exe
        assert p.is_file() and os.access(p, os.X_OK), f'missing executable {p}'
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'geonn_ros').is_file()
    assert (prefix / 'share' / 'geonn_ros' / 'package.xml').is_file()
    assert (prefix / 'share' / 'geonn_ros' / 'config' / 'paper.yaml').is_file()
    stress = sorted(p.name for p in (prefix / 'share' / 'geonn_ros' / 'config' / 'stress').glob('*.yaml'))
    assert stress and stress == sorted(p.name for p in (ROOT / 'config' / 'stress').glob('*.yaml'))
    assert load_scenario(prefix / 'share' / 'geonn_ros' / 'config' / 'stress' / 'heavy.yaml').kp > 0  # extends resolves
    site = prefix / 'lib' / PYVER / 'site-packages'
    assert (site / 'geonn_ros' / 'nodes' / 'agent.py').is_file() and (site / 'msg_adapters').is_dir()
    # /tf's definition (no tf2_msgs wheel: shipped) and the Foxglove layout
    assert (site / 'geonn_ros' / 'data' / 'share' / 'tf2_msgs' / 'msg' / 'TFMessage.msg').is_file()
    assert (prefix / 'share' / 'geonn_ros' / 'config' / 'foxglove_layout.json').is_file()


def test_ros2_run_agent_takes_its_parameters(workspace, tmp_path):
    env = _installed_env(workspace)
    # `ros2 run geonn_ros agent`: prefix from the ament index, then <prefix>/lib/geonn_ros/agent
    where = subprocess.run([sys.executable, '-c', 'import geonn_ros, sys\n'
                            'from ament_index_python.packages import get_package_prefix, get_package_share_directory\n'
                            'print(get_package_prefix("geonn_ros")); print(get_package_share_directory("geonn_ros"))\n'
                            'print(geonn_ros.__file__)\n'
                            'from geonn_ros.nodes.common import default_config_path; print(default_config_path())'],
                           env=env, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert where.returncode == 0, where.stderr
    prefix, share, module, config = where.stdout.split()
    install = workspace / 'install' / 'geonn_ros'
    assert Path(prefix) == install and Path(share) == install / 'share' / 'geonn_ros'
    assert Path(module).is_relative_to(install), f'imports the source tree, not the install: {module}'
    assert Path(config) == install / 'share' / 'geonn_ros' / 'config' / 'paper.yaml'
    exe = Path(prefix) / 'lib' / 'geonn_ros' / 'agent'

    with ProcessGroup(env=env, log_dir=tmp_path / 'logs', cwd=tmp_path) as group, Probe('colcon_probe') as probe:
        group.start('agent', [str(exe), '--ros-args', '-p', 'id:=2', '-p', 'monitor_every:=7'])
        subs, pubs = probe.wait_topics('agent', expected_subscriptions(2),
                                       {'/agent_2/wrench', '/agent_2/monitor', '/diagnostics'}, UP_TIMEOUT)
        assert group['agent'].poll() is None
        assert subs == expected_subscriptions(2)
        assert not any(t.startswith('/agent_1/') for t in subs | pubs)
        client = AsyncParameterClient(probe.node, 'agent')
        probe.spin_until(lambda: client.services_are_ready(), 10.0, 'parameter services')
        future = client.get_parameters(['id', 'monitor_every', 'config'])
        probe.spin_until(future.done, 10.0, 'get_parameters')
        values = [v.integer_value or v.string_value for v in future.result().values]
        assert values == [2, 7, config]
        codes = group.stop(sigint_timeout=END_STOP_GRACE_S)    # the grace `run` gives its nodes
    assert codes == {'agent': 0}, (group.children['agent'].stderr_path.read_text())

    # and a bad -p reaches the installed node's validation: one line naming it, exit 2
    with ProcessGroup(env=env, log_dir=tmp_path / 'logs_bad', cwd=tmp_path) as group:
        group.start('agent', [str(exe), '--ros-args', '-p', 'id:=1', '-p', 'nn.rho1:=-5.0'])
        assert group.wait_for('agent', timeout=60.0) == {'agent': 2}
    err = group.children['agent'].stderr_path.read_text()
    assert err.count('\n') == 1 and '`nn.rho1`' in err, err
