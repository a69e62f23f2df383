"""What a graph run is: :class:`GraphSpec`, and the one place each node's parameters and argv are made.

`geonn-ros run`, bench/bench_ros.py, bench/bench_scale.py and test/graph_support.py describe the
graph they want as a :class:`GraphSpec` (the scenario, the config file, the controller, lockstep or
real time, recorder, viz and live nodes, how the agents are hosted, run's limits) and start what
:meth:`GraphSpec.launches` returns: every node's name, argv and group, with the parameters
assembled here and nowhere else. Pure: no ROS, no processes (those are ``ros.launcher``'s).
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any, NamedTuple

from . import topics as topic_names

NODE_MODULES = {'leader': 'geonn_ros.nodes.leader', 'agent': 'geonn_ros.nodes.agent',
                'plant': 'geonn_ros.nodes.plant', 'recorder': 'geonn_ros.nodes.recorder', 'viz': 'geonn_ros.nodes.viz',
                'live': 'geonn_ros.nodes.live', 'agents': 'geonn_ros.nodes.container'}

#: ``--hosting``: one process per agent (``node``), K agents per process (``container``), or by team
#: size (``auto``, the default: ``node`` up to AUTO_NODE_MAX agents, ``container`` above)
HOSTINGS = ('auto', 'node', 'container')
#: measured (bench/bench_scale.py, docs/DESIGN.md 7.13): one process per agent is as fast or faster at
#: 3 and 10 agents; at 30 it did not complete here (33 processes: configure stalled, or the nodes
#: outlived run's stop deadline), where two containers ran every cell
AUTO_NODE_MAX = 10


# ---------------------------------------------------------------------------------- argv

def param_args(params: dict) -> list[str]:
    """``-p name:=value`` for each parameter, as every node of the run gets them."""
    out = []
    for k, v in params.items():
        if isinstance(v, bool):
            v = 'true' if v else 'false'
        elif isinstance(v, (list, tuple)):
            v = '[' + ','.join(str(x) for x in v) + ']'
        out += ['-p', f'{k}:={v}']
    return out


def node_argv(kind: str, params: dict, remap_name: str | None = None) -> list[str]:
    """The argv of one node of ``kind`` (a key of NODE_MODULES) with ``params``: a node started alone
    (a test's or a bench's single node); a graph's nodes come from :meth:`GraphSpec.launches`."""
    argv = [sys.executable, '-m', NODE_MODULES[kind], '--ros-args']
    if remap_name:
        argv += ['-r', f'__node:={remap_name}']
    return argv + param_args(params)


def yaml_string(text: str) -> str:
    """A ``-p name:=value`` value that ROS's YAML parser reads back as the string ``text``."""
    return "'" + text.replace("'", "''") + "'"


def container_name(ids) -> str:
    """The process name (and log file stem) of a container hosting ``ids``: ``agents_<first>-<last>``."""
    return f'agents_{ids[0]}-{ids[-1]}' if len(ids) > 1 else f'agents_{ids[0]}'


def container_argv(ids, metrics_dir: Path, params: dict) -> list[str]:
    return [sys.executable, '-m', NODE_MODULES['agents'], '--ids', ','.join(str(i) for i in ids),
            '--metrics-dir', str(metrics_dir), '--ros-args', *param_args(params)]


# ---------------------------------------------------------------------------------- hosting

def agent_processes(ids, per_process: int) -> list[list[int]]:
    """The agent ids of each agent process, in order: ``per_process`` consecutive ids each."""
    k = max(1, int(per_process))
    ids = list(ids)
    return [ids[j:j + k] for j in range(0, len(ids), k)]


def agents_per_process(hosting: str, n_agents: int, per_process: int | None = None, cores: int | None = None) -> int:
    """K for ``--hosting`` (``node``, and ``auto`` up to AUTO_NODE_MAX agents: 1). ``container``
    (and ``auto`` above): ``--agents-per-process`` if given, else the team split evenly over this
    machine's cores (one container per core: ceil(N / cores))."""
    if hosting == 'node' or (hosting == 'auto' and n_agents <= AUTO_NODE_MAX):
        return 1
    if per_process:
        return max(1, int(per_process))
    if not cores:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else (os.cpu_count() or 1)
    return max(1, -(-int(n_agents) // max(1, int(cores))))


def graph_topics(ids, realtime: bool = False, viz: bool = False) -> dict[str, int]:
    """Topic -> publishers the recorder must have matched before the plant takes step 0 (no /clock in
    real time; /plant/epoch instead; with ``viz`` the viz node's markers and error rows)."""
    topics = {topic_names.DIAGNOSTICS: len(ids), topic_names.PLANT_EVENTS: 1,
              **{t: 1 for t in topic_names.LEADER_TOPICS}}
    if viz:
        topics[topic_names.VIZ_MARKERS] = 1
        topics.update({topic_names.viz_errors(i): 1 for i in ids})
    if not realtime:
        topics[topic_names.CLOCK] = 1
    else:
        topics[topic_names.PLANT_EPOCH] = 1
    for i in ids:
        topics.update({t: 1 for t in topic_names.agent_topics(i)})
    return topics


# ---------------------------------------------------------------------------------- the spec

class Launch(NamedTuple):
    """One process of a graph: its name (the ProcessGroup's, the log file stem), its argv, whether it
    goes in the recorder's group (stopped after the rest, so it drains last), and the node names
    it hosts (the agents: an agent's own process one, a container several; other nodes none)."""
    name: str
    argv: list
    recorder_group: bool
    hosts: tuple


@dataclasses.dataclass(frozen=True)
class GraphSpec:
    """A graph run: what to start and how run treats it (python-control's result objects, not a chain
    of positional arguments). ``scenario`` is the run's scenario with the command line's changes
    applied; ``overrides`` the same changes as scenario keys, for the nodes (each loads ``config``
    and applies them). ``record`` an MCAP path or None; ``viz``/``live`` the read-only viewers'
    nodes (``live``: a port); ``agents_per_process`` 1 (every agent its own process) or K > 1
    (nodes/container.py); ``hosts`` every node on a host of its own (network namespaces);
    ``rt_priority`` SCHED_FIFO priority of the nodes (real time only); ``autostart`` false: the
    nodes wait to be brought up over their lifecycle services (run), true: they start at once
    (tests and benches that do without run's bring-up); ``params`` extra parameters by node kind
    (``{'plant': {'wrench_timeout': 0.5}}``), applied last. ``timeout``, ``stall_timeout``,
    ``budget``, ``log_dir`` and ``overwrite`` are run's own (``geonn-ros run --help``)."""
    scenario: Any
    config: str
    controller: str = 'nn'
    realtime: bool = False
    overrides: dict = dataclasses.field(default_factory=dict)
    record: str | Path | None = None
    viz: bool = True
    live: int | None = None
    agents_per_process: int = 1
    hosts: bool = False
    rt_priority: int = 0
    autostart: bool = False
    params: dict = dataclasses.field(default_factory=dict)
    timeout: float | None = None
    stall_timeout: float | None = None
    budget: bool = True
    log_dir: str | Path | None = None
    overwrite: bool = False

    def replace(self, **changes) -> GraphSpec:
        return dataclasses.replace(self, **changes)

    @property
    def ids(self) -> list[int]:
        return list(self.scenario.agent_ids)

    def common(self) -> dict:
        """The parameters every node of the graph gets (the recorder and run's own node too)."""
        common = {'config': str(Path(self.config).resolve()), **self.overrides}
        if self.realtime and self.rt_priority:
            common['sched_priority'] = int(self.rt_priority)     # every node declares it, the recorder too
        return common

    def node_names(self) -> list[str]:
        """The graph's node names (without '/'): leader, plant, the agents, then recorder, viz, live."""
        return (['leader', 'plant', *(topic_names.agent_node(i) for i in self.ids)]
                + (['recorder'] if self.record is not None else []) + (['viz'] if self.viz else [])
                + (['live'] if self.live is not None else []))

    def topics(self) -> dict[str, int]:
        """Topic -> publishers of the graph (:func:`graph_topics`)."""
        return graph_topics(self.ids, self.realtime, self.viz)

    def run_info(self, domain_id: int | None = None) -> dict:
        """What the recorder writes down about the run (the recording's metadata ``run_info``)."""
        return {'controller': self.controller, 'realtime': self.realtime, 'agent_ids': self.ids,
                'overrides': self.overrides, 'ros_domain_id': domain_id, 'viz': self.viz}

    def launches(self, logs: Path, domain_id: int | None = None) -> list[Launch]:
        """Every process of the graph, in the order run starts them (recorder, leader, agents, viz,
        live, plant last), each node's parameters assembled here: the summaries (plant.json,
        leader.json, agent_<i>.json) go in ``logs``; ``domain_id`` goes in the recording's run_info."""
        common, rt, dt = self.common(), bool(self.realtime), float(self.scenario.dt)
        logs = Path(logs)
        extra = self.params
        out = []

        def add(name, kind, params, remap=None, hosts=()):
            params = {**params, **(extra.get(kind) or {})}
            out.append(Launch(name, node_argv(kind, params, remap), kind == 'recorder', tuple(hosts)))
        if self.record is not None:
            add('recorder', 'recorder', {**common, 'output': str(Path(self.record).resolve()),
                                         'viz_topics': bool(self.viz), 'controller': self.controller,
                                         'realtime': rt, 'run_info': yaml_string(json.dumps(self.run_info(domain_id))),
                                         'autostart': self.autostart})
        leader = {**common, 'summary_out': str(logs / 'leader.json'), 'autostart': self.autostart}
        if self.record is not None:                       # the recorder reads every topic too
            leader['extra_readers'] = 1
        if rt:
            leader.update(realtime=True, epoch_from_plant=True, period=dt)
        add('leader', 'leader', leader)
        agent = {**common, 'controller': self.controller, 'realtime': rt, 'autostart': self.autostart}
        if rt:                                            # the scenario's dt is the real-time control period
            agent.update(control_period=dt, epoch_from_plant=True)
        for chunk in agent_processes(self.ids, self.agents_per_process):
            nodes = [topic_names.agent_node(i) for i in chunk]
            if self.agents_per_process <= 1:
                add(nodes[0], 'agent', {**agent, 'id': chunk[0], 'metrics_out': str(logs / f'agent_{chunk[0]}.json')},
                    remap=nodes[0], hosts=nodes)
            else:
                name = container_name(chunk)
                params = {**agent, **(extra.get('agent') or {})}
                out.append(Launch(name, container_argv(chunk, logs, params), False, tuple(nodes)))
        if self.viz:                                      # markers for viewers: reads, never waited for
            add('viz', 'viz', {**common, 'autostart': self.autostart, 'realtime': rt,
                               **({'epoch_from_plant': True} if rt else {})})
        if self.live is not None:                         # the graph on ws://127.0.0.1:PORT: reads, never waited for
            add('live', 'live', {**common, 'autostart': self.autostart, 'realtime': rt, 'port': int(self.live),
                                 'viz_topics': bool(self.viz)})
        plant = {**common, 'realtime': rt, 'summary_out': str(logs / 'plant.json'), 'autostart': self.autostart}
        if rt:                                            # the plant publishes t = 0 on /plant/epoch
            plant['publish_period'] = dt
        if self.record is not None:
            plant['extra_readers'] = 1
        add('plant', 'plant', plant)
        return out

    def hosted_by(self, launches: list[Launch]) -> dict[str, str]:
        """Node name -> the name of the process that hosts it (StartupWatch's log for it)."""
        return {node: launch.name for launch in launches for node in launch.hosts}

    def cli_argv(self) -> list[str]:
        """``geonn-ros run`` options that describe this spec (bench/bench_scale.py runs the command):
        ``overrides`` as the options that set them; ``params`` have no option and are refused."""
        from .scenario import OPTION_NAMES
        if self.params:
            raise ValueError(f'node parameters {sorted(self.params)} have no `geonn-ros run` option')
        argv = ['--config', str(self.config), '--controller', self.controller]
        for key, value in self.overrides.items():
            argv += [OPTION_NAMES[key], str(value)]
        if self.realtime:
            argv.append('--realtime')
        if self.record is not None:
            argv += ['--record', str(self.record)] + (['--overwrite'] if self.overwrite else [])
        if not self.viz:
            argv.append('--no-viz')
        if self.live is not None:
            argv += ['--live', str(self.live)]
        if self.hosts:
            argv.append('--hosts')
        elif self.agents_per_process > 1:
            argv += ['--hosting', 'container', '--agents-per-process', str(self.agents_per_process)]
        else:
            argv += ['--hosting', 'node']
        if self.rt_priority:
            argv += ['--rt-priority', str(self.rt_priority)]
        if not self.budget:
            argv.append('--no-budget')
        for opt, value in (('--timeout', self.timeout), ('--stall-timeout', self.stall_timeout),
                           ('--log-dir', self.log_dir)):
            if value is not None:
                argv += [opt, str(value)]
        return argv
