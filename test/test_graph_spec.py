"""geonn_ros.graph_spec: a graph run as one object, and the one place its nodes' parameters and
argv are made (run, bench_ros, bench_scale and test/graph_support all start what it returns).
No ROS, no processes: the argv are compared as lists."""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest

from geonn_ros.graph_spec import GraphSpec, graph_topics
from geonn_ros.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'paper.yaml'


def params(argv: list[str]) -> dict[str, str]:
    """name -> value of every ``-p name:=value`` in an argv."""
    return dict(argv[i + 1].split(':=', 1) for i, a in enumerate(argv) if a == '-p')


def spec(**changes) -> GraphSpec:
    """A spec of config/paper.yaml, its scenario with ``overrides`` applied (as run's options do)."""
    overrides = changes.get('overrides', {})
    sc = load_scenario(CONFIG).with_overrides(**{k: v for k, v in overrides.items() if k != 'agents'})
    if 'agents' in overrides:
        sc = sc.generated(overrides['agents'])
    return GraphSpec(sc, str(CONFIG), **changes)


def test_a_run_starts_the_recorder_first_and_the_plant_last_each_node_with_run_s_parameters(tmp_path):
    s = spec(record=tmp_path / 'r.mcap', live=8770)
    launches = s.launches(tmp_path, domain_id=77)
    assert [x.name for x in launches] == ['recorder', 'leader', 'agent_1', 'agent_2', 'agent_3', 'viz', 'live', 'plant']
    assert [x.name for x in launches if x.recorder_group] == ['recorder']
    assert sorted(s.node_names()) == sorted(x.name for x in launches)
    by = {x.name: params(x.argv) for x in launches}
    assert all(p['config'] == str(CONFIG) and p['autostart'] == 'false' for p in by.values())
    assert by['plant']['summary_out'] == str(tmp_path / 'plant.json') and by['plant']['extra_readers'] == '1'
    assert by['leader']['extra_readers'] == '1' and by['agent_2']['id'] == '2'
    assert by['agent_2']['metrics_out'] == str(tmp_path / 'agent_2.json')
    assert '"ros_domain_id": 77' in by['recorder']['run_info'] and by['recorder']['viz_topics'] == 'true'
    assert by['live']['port'] == '8770'
    assert launches[2].argv[:5] == [sys.executable, '-m', 'geonn_ros.nodes.agent', '--ros-args', '-r']
    assert s.hosted_by(launches) == {f'agent_{i}': f'agent_{i}' for i in (1, 2, 3)}
    assert s.topics() == graph_topics([1, 2, 3], False, True)


def test_real_time_gives_every_node_the_control_period_and_the_plant_s_epoch(tmp_path):
    s = spec(realtime=True, rt_priority=5, viz=False)
    by = {x.name: params(x.argv) for x in s.launches(tmp_path)}
    assert set(by) == {'leader', 'agent_1', 'agent_2', 'agent_3', 'plant'}
    dt = str(float(s.scenario.dt))
    assert by['plant']['publish_period'] == by['leader']['period'] == by['agent_1']['control_period'] == dt
    assert by['leader']['epoch_from_plant'] == by['agent_3']['epoch_from_plant'] == 'true'
    assert all(p['sched_priority'] == '5' and p['realtime'] == 'true' for p in by.values())
    assert 'sched_priority' not in spec(rt_priority=5).common()          # lockstep: the normal scheduler


def test_containers_host_consecutive_agents_and_extra_parameters_come_last(tmp_path):
    s = spec(overrides={'agents': 5}, agents_per_process=2, autostart=True, viz=False,
             params={'agent': {'controller': 'pd'}, 'plant': {'wrench_timeout': 0.5}})
    launches = s.launches(tmp_path)
    assert [x.name for x in launches] == ['leader', 'agents_1-2', 'agents_3-4', 'agents_5', 'plant']
    assert s.hosted_by(launches) == {'agent_1': 'agents_1-2', 'agent_2': 'agents_1-2', 'agent_3': 'agents_3-4',
                                     'agent_4': 'agents_3-4', 'agent_5': 'agents_5'}
    container = launches[1].argv
    assert container[container.index('--ids') + 1] == '1,2'
    assert container[container.index('--metrics-dir') + 1] == str(tmp_path)
    assert params(container)['controller'] == 'pd' and params(container)['agents'] == '5'
    plant = params(launches[-1].argv)
    assert plant['wrench_timeout'] == '0.5' and plant['autostart'] == 'true'


def _plain(value):
    return str(value) if isinstance(value, Path) else value


def test_the_command_line_of_a_spec_is_read_back_as_the_same_spec(tmp_path):
    """bench_scale runs `geonn-ros run` with spec.cli_argv(): run's parser and spec_from_args give
    the spec back (every field but the scenario object, which both build from the same options)."""
    from geonn_ros.cli import build_parser
    from geonn_ros.run_cli import spec_from_args
    from geonn_ros.scenario import scenario_from_args
    cases = [spec(), spec(overrides={'agents': 12, 'duration': 0.5}, agents_per_process=3, record=tmp_path / 'a.mcap',
                      overwrite=True, log_dir=tmp_path / 'logs', timeout=30.0),
             spec(realtime=True, rt_priority=10, budget=False, viz=False, live=8771, stall_timeout=5.0,
                  overrides={'dt': 0.005, 'seed': 3}, controller='pd'), spec(hosts=True)]
    for want in cases:
        args = build_parser().parse_args(['run', *want.cli_argv()])
        got = spec_from_args(args, scenario_from_args(args))
        fields = [f.name for f in dataclasses.fields(GraphSpec) if f.name != 'scenario']
        assert {f: _plain(getattr(got, f)) for f in fields} == {f: _plain(getattr(want, f)) for f in fields}
        assert got.scenario.agent_ids == want.scenario.agent_ids and got.scenario.dt == want.scenario.dt
    with pytest.raises(ValueError, match='no `geonn-ros run` option'):
        spec(params={'plant': {'wrench_timeout': 0.5}}).cli_argv()


def test_no_other_place_assembles_a_graph_s_node_parameters():
    """run, the benches and the test support start a graph from GraphSpec.launches; they build no
    node argv of their own (a single node started alone, in a test, may)."""
    paths = [ROOT / p for p in ('geonn_ros/run.py', 'geonn_ros/run_cli.py', 'bench/bench_ros.py',
                                'bench/bench_scale.py')]
    paths += sorted((ROOT / 'test').glob('*support.py'))             # the tests' support modules
    assert len(paths) == 6
    for path in paths:
        text = path.read_text()
        assert 'node_argv(' not in text and 'param_args(params' not in text, path
