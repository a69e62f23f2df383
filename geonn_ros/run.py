"""`geonn-ros run`: the node suite as separate processes (leader, plant, one agent per id).

Runs ``--duration`` of sim time in lockstep on /clock (or ``--realtime``), then stops every
process with SIGINT (SIGTERM, SIGKILL on deadlines) and, with ``--json``, prints the metrics in
the `geonn-ros sim` schema, computed by the same code inside each agent. In order:

1. Validate every input before any node starts: ``--timeout``, the node parameters (declared by
   the run's own hidden node exactly as the nodes declare them: one table of ranges), ``--record``
   (writable, not an existing file unless ``--overwrite``), ``--log-dir``.
2. The domain: DDS stays on this host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST). Without a
   ROS_DOMAIN_ID from the caller, a free domain is leased with ``domain_coordinator`` (as the ROS 2
   test tools do) and held for the whole run; the caller's ROS_DOMAIN_ID is leased too (refused if
   another run holds it). Either way the domain must have no node that is not this run's: checked
   before the first node starts and again, by name, once the graph is up and before the plant takes
   step 0 (a domain with foreign nodes is refused; an automatic one is skipped for the next).
   With ``--realtime``, the budget (unless ``--no-budget``): measured in this process whether the machine
   can hold the run's rates now (:mod:`geonn_ros.budget`); refused (exit 2) if it cannot, a warning if tight.
3. Bring up. Every node is a managed (lifecycle) node started with ``autostart:=false``; once all
   are discovered, the run's own node (``ros.graph_watch``) drives them over their
   ``/<node>/change_state`` services: configure all; with ``--record``, activate the recorder once
   its ``/recorder/status`` shows every publisher matched; activate leader and agents; the plant
   last. No file coordinates the nodes (in real time the plant publishes t = 0 on
   ``/plant/epoch``); a node that dies or stops making progress while starting fails the run at
   once, named (``bringup.StartupWatch``).
4. Run. SIGTERM (and SIGHUP) stop the run like SIGINT: the nodes in order, the recorder last, so the
   recording is finalized; exit status 130. Every node gets SIGTERM from the kernel if this process
   dies, even by SIGKILL (launcher), so no node outlives its run. Progress (sim time, real-time
   factor) goes to stderr.
5. Judge. A lockstep run with any zero (timed-out) wrench, bad-input step, rejected wrench, lost
   agent or duplicate publisher on the graph's topics is *degraded*: its metrics are not those of
   `geonn-ros sim`. It says so on stderr with the counts, keeps its logs and exits with 3.

Exit statuses: 0 clean, 1 failed (a node failed, the loop diverged, ``--timeout``), 2 bad input
or a shared domain (nothing run), 3 degraded, 130 interrupted. Logs are deleted after a clean run
unless ``--log-dir`` is given; whenever a message names a log directory, it is kept.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from . import topics as topic_names
from .bringup import STALL_S, RunWatch, StartupFailed, StartupWatch
from .errors import EXIT_BAD_INPUT, EXIT_DEGRADED, EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_OK, one_line
from .realtime import TIMING_NOT_DEGRADATION, starved
from .ros.launcher import LEASE_ENV, DomainBusy, DomainLease, ProcessGroup, ros_env
from .signals import STOP_SIGNALS
from .signals import received as held_signal
from .summary import METRIC_KEYS

NODE_MODULES = {'leader': 'geonn_ros.nodes.leader', 'agent': 'geonn_ros.nodes.agent',
                'plant': 'geonn_ros.nodes.plant', 'recorder': 'geonn_ros.nodes.recorder', 'viz': 'geonn_ros.nodes.viz',
                'live': 'geonn_ros.nodes.live', 'agents': 'geonn_ros.nodes.container'}


DISCOVERY_WINDOW_S = 1.0          # [s] listen this long for other nodes before the first node starts
AUTO_DOMAIN_TRIES = 5             # automatic domains with foreign nodes skipped before giving up
PUBLISHER_CHECK_S = 1.0           # [s] period of the duplicate-publisher check while stepping
#: [s] after the last step, how long each node has from SIGINT to its exit before SIGTERM: its flush
#: (up to nodes.common.FLUSH_TIMEOUT, 5 s), summary and DDS teardown. At 30 agents and load 20-44 the
#: nodes needed more than 5 s (they had written their summaries, then were killed: exit -15)
END_STOP_GRACE_S = 20.0


class RunRefused(Exception):
    """Bad input, or a domain that is not this run's own: one line, exit 2; nothing was run."""


class RunFailed(Exception):
    """The run could not finish (``--timeout``, a node lost at start-up): one line, exit 1.
    A log directory named in the message is kept."""


class RunInterrupted(KeyboardInterrupt):
    """SIGINT / SIGTERM / SIGHUP: every node was stopped (the recorder last)."""

    def __init__(self, recorder_rc: int | None):
        super().__init__('interrupted')
        self.recorder_rc = recorder_rc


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
    argv = [sys.executable, '-m', NODE_MODULES[kind], '--ros-args']
    if remap_name:
        argv += ['-r', f'__node:={remap_name}']
    return argv + param_args(params)


def yaml_string(text: str) -> str:
    """A ``-p name:=value`` value that ROS's YAML parser reads back as the string ``text``."""
    return "'" + text.replace("'", "''") + "'"


def start_recorder(group, record: str, common: dict, run_info: dict, viz: bool = True) -> None:
    """Start the recorder as a managed node that waits to be configured (autostart false)."""
    group.start('recorder', node_argv('recorder', {**common, 'output': str(Path(record).resolve()),
                                                   'viz_topics': bool(viz),
                                                   'controller': run_info['controller'],
                                                   'realtime': bool(run_info['realtime']),
                                                   'run_info': yaml_string(json.dumps(run_info)),
                                                   'autostart': False}))


def start_agents(group, common, controller, realtime, ids, tmp: Path, control_period: float | None = None,
                 autostart: bool = True, per_process: int = 1) -> dict[str, str]:
    """Start the agents: ``per_process`` 1, each its own process (``agent``); K > 1, K agents per
    process (``agents``, nodes/container.py: one context, one executor, each agent a node of its
    own). Node name -> the name of the process that hosts it (StartupWatch's log for it)."""
    hosted = {}
    extra = {}
    if realtime:                                           # the scenario's dt is the real-time control period
        extra = {'control_period': float(control_period), 'epoch_from_plant': True}
    for chunk in agent_processes(ids, per_process):
        params = {**common, 'controller': controller, 'realtime': realtime, 'autostart': autostart, **extra}
        if per_process <= 1:
            i = chunk[0]
            name = topic_names.agent_node(i)
            group.start(name, node_argv('agent', {**params, 'id': i, 'metrics_out': str(tmp / f'agent_{i}.json')},
                                        remap_name=name))
        else:
            name = container_name(chunk)
            group.start(name, container_argv(chunk, tmp, params))
        hosted.update({topic_names.agent_node(i): name for i in chunk})
    return hosted


#: ``--hosting``: one process per agent (``node``), K agents per process (``container``), or by team
#: size (``auto``, the default: ``node`` up to AUTO_NODE_MAX agents, ``container`` above)
HOSTINGS = ('auto', 'node', 'container')
#: measured (bench/bench_scale.py, docs/DESIGN.md 7.13): one process per agent is as fast or faster at
#: 3 and 10 agents; at 30 it did not complete here (33 processes: configure stalled, or the nodes
#: outlived run's stop deadline), where two containers ran every cell
AUTO_NODE_MAX = 10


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


def container_name(ids) -> str:
    """The process name (and log file stem) of a container hosting ``ids``: ``agents_<first>-<last>``."""
    return f'agents_{ids[0]}-{ids[-1]}' if len(ids) > 1 else f'agents_{ids[0]}'


def container_argv(ids, metrics_dir: Path, params: dict) -> list[str]:
    return [sys.executable, '-m', NODE_MODULES['agents'], '--ids', ','.join(str(i) for i in ids),
            '--metrics-dir', str(metrics_dir), '--ros-args', *param_args(params)]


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


def wait_recorder_matched(watch, groups, topics: dict[str, int], timeout: float = 60.0) -> None:
    """Wait until the recorder (its ``/recorder/status``) has matched ``topics`` (topic -> publisher count)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if watch.recorder_matched(topics):
            return
        for g in groups:
            rc = g.poll().get('recorder')
            if rc is not None:
                raise RunFailed(f'the recorder exited with status {rc} (logs in {g.log_dir})')
        watch.spin(0.05)
    print(f'geonn-ros run: warning: the recorder did not see every publisher within {timeout:.0f} s; '
          'the first messages may be missing from the recording', file=sys.stderr)


def bring_up(watch, names: list[str], transition: str, logs, progress: 'StartupDeadline | None' = None) -> None:
    """One lifecycle transition of every node in ``names``; RunFailed names those that did not make it.

    With ``progress`` a node is waited for while it is alive and makes progress; one that exits or
    stalls fails the run at once with what it was doing; the run's ``--timeout`` still holds.
    Without, each node has 60 s."""
    check, timeout = None, 60.0
    if progress is not None:
        def check(pending):
            progress.check(pending, transition)
        timeout = max(0.0, progress.deadline - time.monotonic()) + 1.0
    failed = watch.change_state(names, transition, timeout, check)
    if failed:
        raise RunFailed(f'{transition} failed: {", ".join(failed)} (logs in {logs})')


class StartupDeadline:
    """The start-up's two limits: no node dies or stalls (:class:`geonn_ros.bringup.StartupWatch`),
    and ``--timeout`` (``deadline``, monotonic) is not passed; :meth:`check` raises RunFailed."""

    def __init__(self, startup: StartupWatch, deadline: float, timeout: float, logs, tick=None):
        self.startup, self.deadline, self.timeout, self.logs = startup, deadline, timeout, logs
        self.tick = tick                                 # called on every check (the run's progress report)

    def check(self, waiting, what: str) -> None:
        if self.tick is not None:
            self.tick()
        try:
            self.startup.check(waiting, what)
        except StartupFailed as exc:
            raise RunFailed(f'{exc} (logs in {self.logs})') from None
        if time.monotonic() > self.deadline:
            raise RunFailed(f'gave up after --timeout {self.timeout:g} s of wall time waiting for {what}: '
                            f'{self.startup.describe(waiting)}; nodes stopped, logs in {self.logs}')


# ---------------------------------------------------------------------------------- inputs

def check_timeout(timeout: float | None, duration: float, realtime: bool) -> float:
    """``--timeout`` [s wall] (default: generous for the mode); RunRefused if it cannot be right."""
    if timeout is None:
        return 120.0 + duration * (2.0 if realtime else 10.0)
    if math.isnan(timeout) or timeout <= 0:
        raise RunRefused(f'--timeout must be a positive number of wall seconds, got {timeout:g}')
    if realtime and timeout < duration:
        raise RunRefused(f'--timeout {timeout:g} s is shorter than --duration {duration:g} s: a --realtime run '
                         'takes its duration in wall time, plus the start-up')
    return timeout


def check_stall_timeout(value: float | None) -> float:
    """``--stall-timeout`` [s]: how long a starting node, or the stepping graph, may make no
    progress (default STALL_S)."""
    if value is None:
        return STALL_S
    if math.isnan(value) or value <= 0:
        raise RunRefused(f'--stall-timeout must be a positive number of wall seconds, got {value:g}')
    return float(value)


def check_writable_dir(path: Path, what: str) -> None:
    """Create ``path`` (and parents) if needed and write a scratch file in it; RunRefused if not possible."""
    if path.exists() and not path.is_dir():
        raise RunRefused(f'{what}: {path} is not a directory')
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise RunRefused(f'{what}: cannot write in {path}: {exc.strerror or exc}') from None


def check_record(record: str, overwrite: bool) -> Path:
    """The recording's path; RunRefused for a directory, an existing file (unless ``overwrite``), no write access."""
    if not str(record).strip():
        raise RunRefused('--record needs a file name (FILE.mcap)')
    path = Path(record).expanduser().resolve()
    if path.is_dir():
        raise RunRefused(f'--record {record} is a directory; give a file name (FILE.mcap)')
    if path.exists() and not path.is_file():
        raise RunRefused(f'--record {record} is not a regular file (a device, a socket, a pipe?); give a file name')
    if path.exists() and not overwrite:
        raise RunRefused(f'--record {record} exists; pass --overwrite to replace it')
    check_writable_dir(path.parent, f'--record {record}')
    return path


def _requested_domain(domain_id) -> int | None:
    if domain_id is None:
        text = os.environ.get('ROS_DOMAIN_ID', '').strip()
        if not text:
            return None
        try:
            domain_id = int(text)
        except ValueError:
            raise RunRefused(f'ROS_DOMAIN_ID must be an integer in 0..232, got {text!r}') from None
    if not 0 <= int(domain_id) <= 232:
        raise RunRefused(f'ROS_DOMAIN_ID must be in 0..232, got {domain_id}')
    return int(domain_id)


def _refusal_for(exc, overrides: dict) -> RunRefused:
    """A parameter the nodes would reject, named by the option it came from."""
    from .scenario import OPTION_NAMES
    msg = str(exc)
    detail = msg.split(': ', 1)[1] if msg.startswith('_geonn_run_') else msg
    for key, value in overrides.items():
        if f'`{key}`' in msg:
            name = OPTION_NAMES.get(key, f'parameter `{key}`')
            shown = f'{value:g}' if isinstance(value, float) else value
            rng = re.search(r'\(allowed range (\[[^]]*\])\)', msg)
            if rng:
                return RunRefused(f'{name} {shown} is outside the range the nodes accept, {rng.group(1)} '
                                  f'(parameter `{key}`)')
            return RunRefused(f'{name} {shown} is not accepted by the nodes: {detail}')
    return RunRefused(detail)


def open_domain(domain_id: int | None, common: dict, overrides: dict, tried: list[int] | None = None,
                hosts=None):
    """(lease, watch): a domain held for the run, with no node in it; the node parameters validated.

    ``domain_id`` None: a free domain (domain_coordinator); one with foreign nodes is skipped.
    Otherwise that domain, refused (RunRefused) if another run holds it or it has foreign nodes.
    ``tried``: automatic domains already skipped (appended to). ``hosts`` (``--hosts``): the watch
    runs on the ground host (geonn_ros/ros/netns.py).
    """
    from .ros.graph_watch import GraphWatch
    from .scenario import ConfigError
    tried = [] if tried is None else tried
    validated = False
    while len(tried) < (AUTO_DOMAIN_TRIES if domain_id is None else 1):
        try:
            lease = DomainLease(domain_id, skip=tried)
        except DomainBusy as exc:
            raise RunRefused(f'{exc}; choose another ROS_DOMAIN_ID, or unset it for a free one') from None
        except RuntimeError as exc:
            raise RunRefused(str(exc)) from None
        watch = None
        try:
            ros_args = ['--ros-args', *param_args(common)]
            if hosts is None:
                watch = GraphWatch(lease.domain_id, ros_args)
            else:
                watch = hosts.watch(GraphWatch, lease.domain_id, ros_args)
            if not validated:
                try:
                    watch.validate_scenario(common['config'])
                except ConfigError as exc:
                    raise _refusal_for(exc, overrides) from None
                validated = True
            watch.spin(DISCOVERY_WINDOW_S)
            foreign = watch.foreign_nodes(Counter())
        except BaseException:
            if watch is not None:
                watch.close()
            lease.release()
            raise
        if not foreign:
            if tried:
                print(f'geonn-ros run: note: ROS domains {tried} have nodes of others; running in domain '
                      f'{lease.domain_id}', file=sys.stderr)
            return lease, watch
        watch.close()
        lease.release()
        tried.append(lease.domain_id)
        if domain_id is not None:
            raise RunRefused(f'ROS_DOMAIN_ID={domain_id} has nodes that are not this run\'s ({_names(foreign)}); '
                             'refusing to share the domain: stop them, choose another ROS_DOMAIN_ID, or unset it')
    raise RunRefused(f'no free ROS domain: domains {tried} all have nodes of others')


def _names(nodes: list[str], n: int = 5) -> str:
    return ', '.join(nodes[:n]) + (f' and {len(nodes) - n} more' if len(nodes) > n else '')


# ---------------------------------------------------------------------------------- verdict

def degradation(plant: dict, agents: list[dict], duplicate_publishers: dict, realtime: bool) -> dict:
    """What made the run degraded (empty: clean): kind -> {agent id / topic / node: count or True}.

    Read from the plant's summary (``missed_steps``: zero wrenches after a timeout, lockstep
    only; ``rejected_wrenches``), each agent's (``bad_input_steps``), the run's own publisher
    check, and any ``degraded`` object the plant or an agent writes (its keys taken as they are:
    a dict of counts, a list of names, a number or a flag of that node). In real time a late
    wrench (overtaken by a newer one) or a missed deadline is timing, not a fault.
    """
    out: dict[str, dict] = {}

    def add(kind, name, n):
        if realtime and kind in TIMING_NOT_DEGRADATION:
            return
        if n is True or (isinstance(n, (int, float)) and not isinstance(n, bool) and n > 0):
            entry = out.setdefault(kind, {})
            old = entry.get(str(name))
            if old is None or old is True:
                entry[str(name)] = n
            elif n is not True:
                entry[str(name)] = max(old, n)                 # a count wins over a flag
    if not realtime:                                       # real time holds the last wrench: not a zero
        for i, n in (plant.get('missed_steps') or {}).items():
            add('zero_wrench_steps', i, n)
    for i, n in (plant.get('rejected_wrenches') or {}).items():
        add('rejected_wrenches', i, n)
    for a in agents:
        add('bad_input_steps', a.get('id'), a.get('bad_input_steps') or 0)
    for topic, n in duplicate_publishers.items():
        add('duplicate_publishers', topic, n)
    for source, obj in [('plant', plant.get('degraded'))] + [(a.get('id'), a.get('degraded')) for a in agents]:
        for kind, v in (obj or {}).items() if isinstance(obj, dict) else ():
            if isinstance(v, dict):                         # the plant's: by agent; an agent's: by reason
                for name, n in v.items():
                    add(kind, name if source == 'plant' else f'{source} {name}', n)
            elif isinstance(v, (list, tuple)):
                for name in v:
                    add(kind, name, True)
            else:
                add(kind, source, v)
    return out


def recording_losses(record_path, published: dict) -> dict:
    """Topic -> messages its publishers published that the recording does not hold (empty: none
    lost, or nothing to compare). A recorder that falls more than its queue (QoS depth) behind the
    graph loses the oldest samples: real time cannot wait for it, so the loss is counted, never silent."""
    if record_path is None or not published:
        return {}
    from .bag import BagError, BagReader
    try:
        reader = BagReader(str(record_path))
        try:
            held = reader.message_counts()
        finally:
            reader.close()
    except (BagError, OSError, ValueError):
        return {}                                    # unreadable: the recorder's own failure says why
    return {t: n - held.get(t, 0) for t, n in published.items() if n > held.get(t, 0)}


def starvation(plant: dict, leader: dict | None, agents: list[dict], period_s: float) -> dict:
    """Real time: the nodes the rest of the machine starved (``realtime.starved``: a run-queue wait
    longer than a control period at once, or > 5 % of the run) -> their ``cpu_wait_max_ms`` and
    ``cpu_wait_s``. Measured by each node on its own ticks (``realtime.CpuWait``); empty when
    nothing starved or the kernel does not say."""
    wall = plant.get('wall_s')
    nodes = [('plant', (plant.get('timing') or {})), ('leader', leader or {})]
    nodes += [(f"agent_{a.get('id')}", a) for a in agents]
    return {name: {k: t.get(k) for k in ('cpu_wait_max_ms', 'cpu_wait_s')}
            for name, t in nodes if starved(t, period_s, wall)}


def describe_starvation(starving: dict) -> str:
    worst = max(starving, key=lambda n: starving[n]['cpu_wait_max_ms'] or 0.0)
    w = starving[worst]
    others = [n for n in starving if n != worst]
    return (f"the machine starved the graph of CPU: {worst} waited {w['cpu_wait_max_ms']:.0f} ms at once for a "
            f"core ({w['cpu_wait_s'] or 0:.2f} s in all)" + (f", {_names(others)} too" if others else '')
            + "; that is CPU contention (the machine's other work, or the graph's own nodes on too few cores), "
              'not the control law: try --rt-priority 10, a longer control period (dt) or a quieter machine')


def describe_degradation(degraded: dict) -> str:
    parts = []
    for kind, entries in degraded.items():
        items = ', '.join(name if n is True else f'{name}: {n:g}' for name, n in entries.items())
        parts.append(f'{kind.replace("_", " ")} {{{items}}}')
    return '; '.join(parts)


# ---------------------------------------------------------------------------------- the run

def run_graph(scenario, config_path: str, controller: str = 'nn', realtime: bool = False, record: str | None = None,
              log_dir: str | None = None, timeout: float | None = None, overrides: dict | None = None,
              progress=None, keep_logs: bool = False, overwrite: bool = False, domain_id: int | None = None,
              rt_priority: int = 0, hosts: bool = False, stall_timeout: float | None = None,
              viz: bool = True, budget: bool = True, live: int | None = None,
              agents_per_process: int = 1) -> dict:
    """Validate, take a domain, start the graph, run it to the end, stop it; the summary dict
    (docs/DESIGN.md section 8 + extras). ``hosts``: every node on a host of its own (network
    namespaces, docs/DESIGN.md section 7.10; RunRefused where they cannot be made).

    Raises RunRefused (bad input, a shared domain: nothing run), RunFailed (could not finish) or
    RunInterrupted (SIGINT...). ``progress(state)`` is called about ten times a second with
    ``{'wall_s', 'sim_t' (None before the first step), 'duration', 'realtime_factor'}``.
    ``domain_id`` (default: the caller's ROS_DOMAIN_ID, else a free one). ``viz``: start the viz node
    (markers and error rows for viewers, docs/DESIGN.md section 7.11; read-only for the run).
    ``budget`` (``--realtime`` only; ``--no-budget`` clears it): measure before any node starts whether
    this machine can hold the run's rates (:mod:`geonn_ros.budget`); RunRefused if it cannot, a
    warning if it is tight.
    ``live``: a port; start the live node, the graph on ws://127.0.0.1:PORT (section 7.12).
    ``agents_per_process``: 1, every agent its own process; K > 1, K agents per process
    (``--hosting container``, nodes/container.py; not with ``hosts``).
    """
    overrides = dict(overrides or {})
    t0 = time.monotonic()
    timeout = check_timeout(timeout, scenario.duration, realtime)
    stall_s = check_stall_timeout(stall_timeout)
    if log_dir is not None:
        if not str(log_dir).strip():
            raise RunRefused('--log-dir needs a directory name')
        log_dir = Path(log_dir).expanduser().resolve()
    record_path = check_record(record, overwrite) if record is not None else None
    if log_dir is not None:
        check_writable_dir(log_dir, f'--log-dir {log_dir}')
    if live is not None:
        check_live(live, hosts)
    if agents_per_process < 1:
        raise RunRefused(f'--agents-per-process must be >= 1, got {agents_per_process}')
    if hosts and agents_per_process > 1:
        raise RunRefused('--hosts puts every node on a host of its own: use it with --hosting node')
    common = {'config': str(Path(config_path).resolve()), **overrides}
    if realtime and rt_priority:
        common['sched_priority'] = int(rt_priority)     # every node declares it, the recorder too
    requested = _requested_domain(domain_id)
    tried: list[int] = []
    with _run_hosts(hosts, scenario.agent_ids, record_path is not None) as on_hosts:
        while True:
            lease, watch = open_domain(requested, common, overrides, tried, on_hosts)
            try:
                return _run_in_domain(scenario, common, controller, realtime, record_path, log_dir, timeout,
                                      overrides, progress, keep_logs, lease, watch, t0, on_hosts, stall_s, viz,
                                      budget, live, agents_per_process)
            except _LateForeign as exc:
                if requested is not None or len(tried) + 1 >= AUTO_DOMAIN_TRIES:
                    raise RunRefused(str(exc)) from None
                tried.append(lease.domain_id)              # an automatic domain: start again in another
                print(f'geonn-ros run: note: {exc}; starting again in another domain', file=sys.stderr)


def check_live(port: int, hosts: bool) -> None:
    """``--live PORT``: RunRefused (nothing started) without foxglove-sdk, with --hosts, or on a port in use."""
    from .live import port_problem, sdk_missing
    problem = ('the live node serves on 127.0.0.1 of its own host, which this machine cannot reach'
               if hosts else sdk_missing() or port_problem(port))
    if problem:
        raise RunRefused(f'--live {port}: {problem}')


def _run_hosts(hosts: bool, ids, record: bool):
    """``--hosts``: the run's hosts (removed when the block ends, whatever ends it); else nothing."""
    import contextlib
    if not hosts:
        return contextlib.nullcontext()
    from .ros.netns import HostsError, RunHosts
    try:
        return RunHosts(ids, record)
    except HostsError as exc:
        raise RunRefused(f'--hosts: {exc}') from None


class _LateForeign(Exception):
    """Foreign nodes seen only once the graph was up (the graph was stopped before step 0)."""


def _run_in_domain(scenario, common, controller, realtime, record_path, log_dir, timeout, overrides, progress,
                   keep_logs, lease, watch, t0, hosts=None, stall_s: float = STALL_S, viz: bool = True,
                   budget: bool = True, live: int | None = None, agents_per_process: int = 1) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix='geonn_run_'))
    logs = log_dir or tmp / 'logs'
    keep = bool(keep_logs)
    try:
        summary = _run(scenario, common, controller, realtime, record_path, tmp, logs, timeout, overrides,
                       progress, lease, watch, t0, hosts, stall_s, viz, budget, live, agents_per_process)
        short = summary['steps_planned'] is not None and summary['steps'] != summary['steps_planned']
        keep = keep or bool(summary['failed'] or summary['degraded'] or summary['diverged_agents'] or short)
        summary['logs'] = str(logs) if keep or log_dir else None
        return summary
    except (RunRefused, RunInterrupted, _LateForeign):
        raise                                              # their messages name no log directory
    except BaseException:
        keep = True                                        # a message may name the logs: keep them
        raise
    finally:
        watch.close()
        lease.release()
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)
        elif log_dir is not None:
            shutil.rmtree(tmp, ignore_errors=True)         # the logs (and summaries) are in log_dir


def _run(scenario, common, controller, realtime, record_path, tmp, logs, timeout, overrides, progress, lease, watch,
         t0, hosts=None, stall_s: float = STALL_S, viz: bool = True, budget: bool = True,
         live: int | None = None, agents_per_process: int = 1) -> dict:
    ids = scenario.agent_ids
    logs.mkdir(parents=True, exist_ok=True)
    for stale in [logs / 'plant.json', logs / 'leader.json', *(logs / f'agent_{i}.json' for i in ids)]:
        stale.unlink(missing_ok=True)                      # a reused --log-dir: never read an old summary
    env = {**ros_env(lease.domain_id), LEASE_ENV: str(lease.domain_id)}
    env.setdefault('PYTHONUNBUFFERED', '1')
    expected_nodes = Counter(['/leader', '/plant', *('/' + topic_names.agent_node(i) for i in ids)]
                             + (['/recorder'] if record_path else []) + (['/viz'] if viz else [])
                             + (['/live'] if live is not None else []))
    expected_pubs = graph_topics(ids, realtime, viz)
    failed: list[str] = []
    duplicates: dict[str, int] = {}
    state = {'wall_s': 0.0, 'sim_t': None, 'duration': scenario.duration, 'realtime_factor': None}

    def report(now):
        if progress is not None:
            state.update(wall_s=now - t0, sim_t=watch.sim_t, realtime_factor=watch.realtime_factor())
            progress(state)
    def new_group():
        return ProcessGroup(env=env, log_dir=logs) if hosts is None else hosts.process_group(env=env, log_dir=logs)
    compile_s = _compile_kernels(len(ids))               # before any node: nodes only load them
    rt_budget = check_budget(scenario, controller, record_path is not None, viz, bool(common.get('sched_priority'))) \
        if realtime and budget else None
    deadline = t0 + timeout + (compile_s or 0.0)
    rec_group = new_group()                              # stopped after the rest: it drains last
    links_before = hosts.counters() if hosts is not None else None
    extra_hosts: dict = {}
    try:
        with rec_group, new_group() as group:
            plant_params = {**common, 'realtime': realtime, 'summary_out': str(logs / 'plant.json'),
                            'autostart': False}
            if realtime:                                   # the plant publishes t = 0 on /plant/epoch
                plant_params.update(publish_period=float(scenario.dt))
            if record_path is not None:
                start_recorder(rec_group, str(record_path), common,
                               {'controller': controller, 'realtime': realtime, 'agent_ids': list(ids),
                                'overrides': overrides, 'ros_domain_id': lease.domain_id, 'viz': viz}, viz)
            leader_params = {**common, 'summary_out': str(logs / 'leader.json'), 'autostart': False}
            if record_path is not None:                    # the recorder reads every topic too
                plant_params['extra_readers'] = leader_params['extra_readers'] = 1
            if realtime:
                leader_params.update(realtime=True, epoch_from_plant=True, period=float(scenario.dt))
            group.start('leader', node_argv('leader', leader_params))
            hosted = start_agents(group, common, controller, realtime, ids, logs, scenario.dt, autostart=False,
                                  per_process=agents_per_process)
            if viz:                                        # markers for viewers: reads, never waited for
                viz_params = {**common, 'autostart': False, 'realtime': realtime}
                if realtime:
                    viz_params['epoch_from_plant'] = True
                group.start('viz', node_argv('viz', viz_params))
            if live is not None:                           # the graph on ws://127.0.0.1:PORT: reads, never waited for
                group.start('live', node_argv('live', {**common, 'autostart': False, 'realtime': realtime,
                                                       'port': int(live), 'viz_topics': bool(viz)}))
            group.start('plant', node_argv('plant', plant_params))
            # Every node of the run discovered by name, and none that is not ours, before step 0.
            # A node that is alive and still starting is waited for (bringup.StartupWatch); one
            # that died or stalled fails the run at once, naming what it was doing.
            startup = StartupDeadline(StartupWatch((group, rec_group), stall_s, hosted_by=hosted), deadline, timeout,
                                      logs, tick=lambda: report(time.monotonic()))
            while True:
                missing = [n.lstrip('/') for n in watch.missing_nodes(expected_nodes)]
                if not missing:
                    break
                startup.check(missing, 'discovery')
                watch.spin(0.1)
                report(time.monotonic())
            _refuse_foreign(watch, expected_nodes, expected_pubs, lease.domain_id)
            # Bring-up over the lifecycle services, in order: every node configured (in the graph,
            # matched, not acting); the recorder active once it has matched every publisher (a
            # volatile subscription misses what comes before); leader and agents active; the
            # plant, which drives the run, last (it still checks its own matches before step 0).
            names = [n.lstrip('/') for n in expected_nodes]
            bring_up(watch, names, 'configure', logs, startup)
            # configured: the run's own publishers exist now, so one more on a graph topic is not ours
            _refuse_foreign(watch, expected_nodes, expected_pubs, lease.domain_id)
            if record_path is not None:
                wait_recorder_matched(watch, (rec_group, group), graph_topics(ids, realtime, viz))
                bring_up(watch, ['recorder'], 'activate', logs, startup)
            bring_up(watch, [n for n in names if n not in ('plant', 'recorder')], 'activate', logs, startup)
            watch.follow_sim_time(topic_names.plant_truth(ids[0]))
            bring_up(watch, ['plant'], 'activate', logs, startup)
            next_check = 0.0
            stepping = RunWatch((group, rec_group), driver='plant')
            last_step = (time.monotonic(), watch.sim_t)
            while group['plant'].poll() is None:
                now = time.monotonic()
                at = f'at sim time {watch.sim_t:.3f} s' if watch.sim_t is not None else 'before the first step'
                try:
                    stepping.check(at)
                except StartupFailed as exc:
                    raise RunFailed(f'{exc}; nodes stopped, logs in {logs}') from None
                if watch.sim_t != last_step[1]:
                    last_step = (now, watch.sim_t)
                elif now - last_step[0] > stall_s:
                    raise RunFailed(f'the graph made no step for {now - last_step[0]:.0f} s {at} (--stall-timeout '
                                    f'{stall_s:g} s; is a node deactivated?); nodes stopped, logs in {logs}')
                if now > deadline:
                    at = f'sim time {watch.sim_t:.3f} s' if watch.sim_t is not None else 'before the first step'
                    rtf = watch.realtime_factor()
                    need = f'; at {rtf:.2f}x real time the run needs about {scenario.duration / rtf:.0f} s more' \
                        if rtf else ''
                    raise RunFailed(f'gave up after --timeout {timeout:g} s of wall time at {at} of '
                                    f'{scenario.duration:g} s{need}; nodes stopped, logs in {logs}')
                if now >= next_check:
                    for topic, n in watch.excess_publishers(expected_pubs).items():
                        duplicates[topic] = max(duplicates.get(topic, 0), n)
                    next_check = now + PUBLISHER_CHECK_S
                watch.spin(0.1)
                report(time.monotonic())
            report(time.monotonic())
            codes = group.stop(sigint_timeout=END_STOP_GRACE_S)
            codes.update(rec_group.stop(sigint_timeout=END_STOP_GRACE_S))
            if hosts is not None:
                extra_hosts = {'hosts': hosts.summary(links_before, {**group.host_of, **rec_group.host_of})}
    except KeyboardInterrupt:
        raise RunInterrupted(rec_group.returncodes.get('recorder')) from None
    for name, rc in codes.items():
        if rc != 0 and name not in failed:
            failed.append(name)
    from .sim import step_count
    plant = _read_json(logs / 'plant.json')
    agents = []
    truth = {t.get('id'): t for t in plant.get('truth_metrics') or ()}
    for i in ids:
        a = _read_json(logs / f'agent_{i}.json')
        if not a:
            a = {'id': i, 'pos_err_max_settled': None, 'pos_err_rms_settled': None, 'rot_err_max_settled': None,
                 'vel_err_rms_settled': None, 'u_max': None, 'diverged': None, 'missing': True}
        if truth:                                    # plant realism: the headline figures are the true state's,
            t = truth.get(i) or {}                   # the agent's own are on what it measured (as in sim)
            measured = {k: a.get(k) for k in METRIC_KEYS}
            a.update({k: t.get(k) for k in METRIC_KEYS})
            a['measured'] = measured
        a['missed_steps'] = plant.get('missed_steps', {}).get(str(i))
        if i in plant.get('diverged', []):
            a['diverged'] = True                     # the plant stopped the run on a non-finite state
        agents.append(a)
    wall = plant.get('wall_s') or (time.monotonic() - t0)
    # [s] from `run` starting to the first ground-truth sample (step 0), a first run's compile excluded
    startup_s = round(watch.first_seen[0] - t0 - (compile_s or 0.0), 2) if watch.first_seen else None
    extra = {}
    leader_summary = _read_json(logs / 'leader.json')
    published = published_counts(plant, leader_summary, agents)
    lost = recording_losses(record_path, published) if 'recorder' not in failed else {}
    if realtime:
        leader = leader_summary.get('timing')
        extra = {'plant': {k: plant.get(k) for k in ('timing', 'wrenches', 'sim_s')}, 'leader': leader,
                 'published': published, 'starvation': starvation(plant, leader, agents, scenario.dt)}
    extra.update(extra_hosts)
    if rt_budget is not None:
        extra['budget'] = rt_budget.as_dict()
    return {**extra, 'controller': controller, 'duration': scenario.duration, 'dt': scenario.dt, 'seed': scenario.seed,
            'wall_s': round(wall, 4), 'startup_s': startup_s, 'compile_s': round(compile_s, 1) if compile_s else 0.0,
            'realtime_factor': round(plant['realtime_factor'], 3)
            if plant.get('realtime_factor') else None, 'agents': agents,
            'mode': plant.get('mode', 'realtime' if realtime else 'lockstep'),
            'diverged_agents': plant.get('diverged', []),
            'steps': plant.get('steps'), 'steps_planned': None if realtime else step_count(scenario.duration,
                                                                                         scenario.dt_ns),
            'exit_codes': codes, 'failed': failed,
            'degraded': {**degradation(plant, agents, duplicates, realtime),
                         **({'recording_lost': lost} if lost else {})},
            'missed_deadlines': sum(a.get('missed_deadlines') or 0 for a in agents) if realtime else 0,
            'ros_domain_id': lease.domain_id, 'logs': None, **fault_events(plant, agents)}


def fault_events(plant: dict, agents=()) -> dict:
    """The events that took effect (docs/DESIGN.md section 5.9), from the plant's summary (faults,
    disturbances) and the agents' (gains; taken out of their entries): ``events`` (each with its kind,
    source, step and time, by time) and ``poked``, the number set while the run went on (``ros2 param
    set /plant fault``, ``geonn-ros fault``, an agent's ``gains``). A poked run is not degraded: its
    metrics are those of ``geonn-ros sim --events-from`` its recording, not of its scenario alone."""
    events = list(plant.get('events') or [])
    live = int(plant.get('live_events') or 0)
    for a in agents:
        events += a.pop('events', None) or []
        live += int(a.pop('live_events', None) or 0)
    if not events:
        return {}
    events.sort(key=lambda e: e.get('t', 0.0))
    return {'events': events, **({'poked': live} if live else {})}


def check_budget(scenario, controller: str, record: bool, viz: bool, rt_priority: bool = False):
    """Real time: can this machine, now, hold the graph's rates? Measured in this process before any
    node starts (:func:`geonn_ros.budget.measure`, about a second; ``rt_priority``: the nodes will run
    under SCHED_FIFO); RunRefused if it cannot, one warning line if it is tight. The
    :class:`~geonn_ros.budget.Budget` (its figures go in ``--json``)."""
    from . import budget
    from .ros import delivery
    ids = list(scenario.agent_ids)
    graph = budget.Graph(ids, scenario.dt, record, viz, graph_topics(ids, True, viz))
    result = budget.measure(scenario, controller, graph, lambda: delivery.measure(len(ids), viz), rt_priority)
    if result.verdict == budget.CANNOT:
        raise RunRefused(result.line())
    if result.verdict == budget.TIGHT:
        print(f'geonn-ros run: {result.line()}', file=sys.stderr)
    return result


def _refuse_foreign(watch, expected_nodes, expected_pubs, domain_id) -> None:
    """_LateForeign (stop before step 0, try another domain or refuse) on a node that is not the
    run's or a publisher beyond the run's own on a topic of its graph."""
    foreign = watch.foreign_nodes(expected_nodes)
    excess = watch.excess_publishers(expected_pubs)
    if foreign or excess:
        what = _names(foreign) if foreign else ', '.join(f'{t} ({n} publishers)' for t, n in excess.items())
        raise _LateForeign(f'ROS_DOMAIN_ID={domain_id} has nodes or publishers that are not this '
                           f'run\'s ({what}); stopped before the first step, refusing to share the domain')


def _compile_kernels(n_agents: int) -> float | None:
    """Compile, in this process and before any node starts, the kernels numba's cache does not hold
    (a fresh install, changed sources, another Python): wall seconds, None if all were cached."""
    from . import backend, kernels
    return kernels.ensure_compiled('geonn-ros run', parallel=n_agents >= backend.PARALLEL_MIN_AGENTS)


def published_counts(plant: dict, leader: dict, agents: list[dict]) -> dict:
    """Topic -> messages its publisher published (each node counts its own), to hold against a recording."""
    out = dict(plant.get('published') or {})
    out.update(leader.get('published') or {})
    for a in agents:
        for topic, n in (a.get('published') or {}).items():
            out[topic] = out.get(topic, 0) + n                # /diagnostics: every agent publishes on it
    return out


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


# ---------------------------------------------------------------------------------- CLI

RUN_EPILOG = """\
exit status: 0 clean; 1 failed (a node failed, the closed loop diverged, --timeout);
2 bad input or a shared ROS domain (nothing was run); 3 degraded: a lockstep run that
applied a zero (timed-out) wrench, had a bad-input step or a rejected wrench, lost an agent
or saw a duplicate publisher on its topics (its metrics are not those of `geonn-ros sim`;
the counts on stderr, the logs kept); with --realtime also a wrench timeout (the plant applied
zero after wrench_timeout of silence), while late wrenches and missed deadlines are timing, not
degradation (reported in --json: agents[i].missed_deadlines, plant.timing); 130 interrupted
(SIGINT, SIGTERM, SIGHUP: every node stopped, the recording finalized).
ROS_DOMAIN_ID: unset, a free domain is leased (domain_coordinator); set, it is used if no
other run holds it. Either way a domain with nodes that are not this run's is refused."""


def add_arguments(sub):
    import argparse

    from .live import DEFAULT_PORT
    from .scenario import OPTION_NAMES
    p = sub.add_parser('run', help='the node suite, every node its own process (lockstep on /clock)',
                       epilog=RUN_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--config', required=True, help='scenario YAML (ROS params format)')
    p.add_argument('--controller', default='nn', choices=['nn', 'pd'])
    p.add_argument(OPTION_NAMES['duration'], type=float, help='simulated time [s] (default: the config)')
    p.add_argument(OPTION_NAMES['seed'], type=int, help='seed (default: the config)')
    p.add_argument(OPTION_NAMES['dt'], type=float, help='control period [s] (default: the config)')
    p.add_argument(OPTION_NAMES['agents'], type=int, help='team size: the first N agents of the config, or a '
                   'generated ring of N if N is larger (as `geonn-ros sim --agents N`)')
    p.add_argument('--record', metavar='FILE.mcap', help='record every topic to this MCAP file (not an existing '
                   'file unless --overwrite)')
    p.add_argument('--overwrite', action='store_true', help='let --record replace an existing file')
    p.add_argument('--realtime', action='store_true', help='step on wall-clock time, agents on the latest state')
    p.add_argument('--json', action='store_true', help='print the metrics JSON object on stdout')
    p.add_argument('--log-dir', help='keep node logs (and the nodes\' summaries) here')
    p.add_argument('--timeout', type=float, help='give up after this many wall seconds, start-up included '
                   '(a first run\'s kernel compile is not counted; default: 120 + 10 x duration; 120 + 2 x duration '
                   'with --realtime)')
    p.add_argument('--stall-timeout', type=float, metavar='S', help='fail the run when a starting node makes no '
                   'progress (no new line in its log), or the running graph takes no step, for S wall seconds '
                   f'(default {STALL_S:g})')
    p.add_argument('--quiet', action='store_true', help='no progress on stderr')
    p.add_argument('--no-viz', action='store_true', help='do not start the viz node (no /viz/markers, no '
                   '/viz/agent_<i>/errors; the recorder still derives /tf)')
    p.add_argument('--live', nargs='?', type=int, const=DEFAULT_PORT, metavar='PORT', help='serve the running '
                   f'graph to Foxglove on ws://localhost:PORT (default {DEFAULT_PORT}; 127.0.0.1 only; the layout '
                   'config/foxglove_layout.json; needs the extra [live], foxglove-sdk)')
    p.add_argument('--hosting', choices=HOSTINGS, default='auto', help='how the agents are hosted: node, '
                   'each agent its own process; container, several agent nodes per process, one context and one '
                   'executor each (nodes/container.py; by default one container per core); auto (the default): '
                   f'node up to {AUTO_NODE_MAX} agents, container above (measured: docs/DESIGN.md 7.13)')
    p.add_argument('--agents-per-process', type=int, metavar='K', help='with --hosting container: K agents in '
                   'each process (default: the team split evenly over the cores)')
    p.add_argument('--hosts', action='store_true', help='every node on a host of its own: Linux network namespaces '
                   'joined by a bridge, DDS across them (needs root; docs/DESIGN.md section 7.10)')
    p.add_argument('--rt-priority', type=int, default=0, metavar='N',
                   help='with --realtime: run plant, leader and agents under SCHED_FIFO priority N (1..99; needs '
                   'CAP_SYS_NICE or an rtprio limit; default 0: the normal scheduler)')
    p.add_argument('--no-budget', action='store_true', help='with --realtime: skip the check, before any node '
                   'starts, that this machine can hold the run\'s rates (it refuses a run that cannot, exit 2, and '
                   'warns when it is tight; docs/REALTIME.md)')
    p.set_defaults(func=cmd_run)


class _StopOnSignals:
    """SIGTERM and SIGHUP stop the run as SIGINT does (KeyboardInterrupt, once; repeats are ignored
    while the nodes stop). A signal the caller ignores (nohup, ``trap '' INT``) stays ignored."""

    SIGNALS = STOP_SIGNALS

    def __init__(self):
        self.received = None
        self.old = {}

    def _handler(self, signum, frame):
        if self.received is None:
            self.received = signal.Signals(signum).name
            raise KeyboardInterrupt

    def recheck(self) -> None:
        """Called from the run's waiting loops (about ten times a second): a signal already received
        means its KeyboardInterrupt was swallowed (an asynchronous exception can be, e.g. in
        ``logging``'s lock release while ``run`` forks a node), so raise it again here, where it
        cannot be lost."""
        if self.received is not None:
            raise KeyboardInterrupt

    def __enter__(self):
        for sig in self.SIGNALS:
            old = signal.getsignal(sig)
            if old is not signal.SIG_IGN:
                self.old[sig] = old
                signal.signal(sig, self._handler)
        early = held_signal()                        # one that came during the imports (geonn_ros.signals)
        if early is not None:
            self.received = early
            self.__exit__()
            raise KeyboardInterrupt
        return self

    def __exit__(self, *exc):
        for sig, old in self.old.items():
            signal.signal(sig, old)


class _ProgressLine:
    """``run: t = 12.30 / 30 s sim, 0.41x real time, 31 s wall`` on stderr: rewritten twice a second
    on a terminal, a line every 15 s otherwise."""

    def __init__(self, enabled: bool, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = hasattr(self.stream, 'isatty') and self.stream.isatty()
        self.period = 0.5 if self.tty else 15.0
        self.last = None
        self.shown = False

    def __call__(self, state):
        if not self.enabled:
            return
        now = state['wall_s']
        if self.last is not None and now - self.last < self.period or (not self.tty and now < self.period):
            return
        self.last = now
        if state['sim_t'] is None:
            text = f'run: starting the graph ({now:.0f} s wall)'
        else:
            rtf = state['realtime_factor']
            text = (f'run: t = {state["sim_t"]:.2f} / {state["duration"]:g} s sim, '
                    f'{f"{rtf:.2f}x" if rtf else "-"} real time, {now:.0f} s wall')
        self.stream.write(('\r' + text.ljust(64)) if self.tty else text + '\n')
        self.stream.flush()
        self.shown = True

    def end(self):
        if self.enabled and self.tty and self.shown:
            self.stream.write('\n')
            self.stream.flush()


def cmd_run(args):
    from .scenario import scenario_from_args
    from .summary import format_table
    sc = scenario_from_args(args)
    overrides = {}
    if args.duration is not None:
        overrides['duration'] = float(sc.duration)
    if args.seed is not None:
        overrides['seed'] = int(sc.seed)
    if args.dt is not None:
        overrides['dt'] = sc.dt
    if args.agents is not None:
        overrides['agents'] = len(sc.agent_ids)     # every node builds the same team (Scenario.generated)
    progress = _ProgressLine(enabled=not args.quiet)
    with _StopOnSignals() as signals:
        try:
            if not 0 <= args.rt_priority <= 99:
                raise RunRefused(f'--rt-priority must be in 0..99, got {args.rt_priority}')
            if args.rt_priority and not args.realtime:
                raise RunRefused('--rt-priority needs --realtime')
            if args.agents_per_process is not None and args.hosting != 'container':
                raise RunRefused('--agents-per-process needs --hosting container')
            if args.hosts and args.hosting == 'container':
                raise RunRefused('--hosts puts every node on a host of its own: use it with --hosting node')
            hosting = 'node' if args.hosts else args.hosting           # --hosts: every agent on its own host
            def progress_and_signals(state):
                signals.recheck()
                progress(state)
            summary = run_graph(sc, args.config, args.controller, args.realtime, args.record, args.log_dir,
                                args.timeout, overrides, progress_and_signals, overwrite=args.overwrite,
                                rt_priority=args.rt_priority, hosts=args.hosts,
                                agents_per_process=agents_per_process(hosting, len(sc.agent_ids),
                                                                      args.agents_per_process),
                                stall_timeout=args.stall_timeout, viz=not args.no_viz, budget=not args.no_budget,
                                live=args.live)
        except RunRefused as exc:
            progress.end()
            print(one_line(f'geonn-ros run: error: {exc}'), file=sys.stderr)
            return EXIT_BAD_INPUT
        except RunFailed as exc:
            progress.end()
            print(one_line(f'geonn-ros run: error: {exc}'), file=sys.stderr)
            return EXIT_FAILURE
        except (RunInterrupted, RuntimeError) as exc:
            # the signal handler's KeyboardInterrupt, raised while rclpy was inside a C++ call, can
            # come out of pybind11 as a RuntimeError; the process groups have stopped every node
            if not isinstance(exc, RunInterrupted):
                if signals.received is None:
                    raise
                exc = RunInterrupted(None)
            progress.end()
            rec = ''
            if args.record and exc.recorder_rc is not None:
                rec = (f'; the recording {args.record} was finalized' if exc.recorder_rc == 0 else
                       f'; the recorder exited with status {exc.recorder_rc}')
            print(f'geonn-ros run: interrupted by {signals.received or "SIGINT"}: every node stopped{rec}',
                  file=sys.stderr)
            return EXIT_INTERRUPTED
    progress.end()
    code = EXIT_OK
    if summary['diverged_agents']:
        print(f"geonn-ros run: the closed loop diverged (agents {summary['diverged_agents']}) after "
              f"{summary['steps']} steps; the plant stopped the run (logs in {summary['logs']})", file=sys.stderr)
        code = EXIT_FAILURE
    elif summary['steps_planned'] is not None and summary['steps'] != summary['steps_planned']:
        print(f"geonn-ros run: error: the plant ended after {summary['steps']} of {summary['steps_planned']} steps "
              f"(shut down or stopped from outside the run?); logs in {summary['logs']}", file=sys.stderr)
        code = EXIT_FAILURE
    elif summary['failed']:
        print(f"geonn-ros run: nodes failed: {', '.join(summary['failed'])} (exit codes {summary['exit_codes']}; "
              f"logs in {summary['logs']})", file=sys.stderr)
        code = EXIT_FAILURE
    if summary['degraded']:
        print(f"geonn-ros run: degraded {summary['mode']} run, its metrics are not those of `geonn-ros sim`: "
              f"{describe_degradation(summary['degraded'])}; logs kept in {summary['logs']}", file=sys.stderr)
        code = code or EXIT_DEGRADED
    if summary['missed_deadlines']:
        print(f"geonn-ros run: {summary['missed_deadlines']} missed deadlines (agent control ticks later than "
              "one control period; the plant held the last wrench)", file=sys.stderr)
    if summary.get('starvation') and (code != EXIT_OK or summary['degraded'] or summary['missed_deadlines']):
        print(f"geonn-ros run: {describe_starvation(summary['starvation'])}", file=sys.stderr)
    out = {k: summary[k] for k in ('controller', 'duration', 'dt', 'seed', 'wall_s', 'startup_s', 'compile_s',
                                   'realtime_factor', 'agents', 'mode', 'steps')}
    for k in ('plant', 'leader', 'published', 'starvation', 'budget', 'hosts'):   # --realtime; --hosts: links
        if k in summary:
            out[k] = summary[k]
    if summary['degraded']:
        out['degraded'] = summary['degraded']
    out.update({k: summary[k] for k in ('events', 'poked') if k in summary})     # fault events (section 5.9)
    if summary.get('poked'):
        print(f"geonn-ros run: note: {summary['poked']} event(s) set while the run went on, not in the "
              "scenario: its metrics are those of `geonn-ros sim --events-from` the recording", file=sys.stderr)
    if args.json:
        print(json.dumps(out))
    else:
        print(format_table(out))
    return code
