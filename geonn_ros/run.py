"""`geonn-ros run`: the node suite as separate processes (leader, plant, one agent per id).

Runs ``--duration`` of sim time in lockstep on /clock (or ``--realtime``), then stops every
process with SIGINT (SIGTERM, SIGKILL on deadlines) and, with ``--json``, prints the metrics in
the `geonn-ros sim` schema, computed by the same code inside each agent. The run is a
:class:`~geonn_ros.graph_spec.GraphSpec` (what to start, each node's parameters and argv: that
module's, the one place they are made); :func:`run_graph` takes it; its command line is
:mod:`geonn_ros.run_cli`, the degraded-run verdict :mod:`geonn_ros.verdict`. In order:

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
   `geonn-ros sim` (:mod:`geonn_ros.verdict`). It says so on stderr with the counts, keeps its
   logs and exits with 3.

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
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from . import topics as topic_names
from .bringup import STALL_S, RunWatch, StartupFailed, StartupWatch
from .graph_spec import GraphSpec, graph_topics, param_args
from .ros.launcher import LEASE_ENV, DomainBusy, DomainLease, ProcessGroup, ros_env
from .summary import METRIC_KEYS
from .verdict import degradation, fault_events, names, published_counts, recording_losses, starvation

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
            raise RunRefused(f'ROS_DOMAIN_ID={domain_id} has nodes that are not this run\'s ({names(foreign)}); '
                             'refusing to share the domain: stop them, choose another ROS_DOMAIN_ID, or unset it')
    raise RunRefused(f'no free ROS domain: domains {tried} all have nodes of others')


# ---------------------------------------------------------------------------------- the run

def run_graph(spec: GraphSpec, progress=None, keep_logs: bool = False, domain_id: int | None = None) -> dict:
    """Validate ``spec``, take a domain, start the graph, run it to the end, stop it; the summary dict
    (docs/DESIGN.md section 8 + extras).

    Raises RunRefused (bad input, a shared domain: nothing run), RunFailed (could not finish) or
    RunInterrupted (SIGINT...). ``progress(state)`` is called about ten times a second with
    ``{'wall_s', 'sim_t' (None before the first step), 'duration', 'realtime_factor'}``.
    ``domain_id`` (default: the caller's ROS_DOMAIN_ID, else a free one). ``keep_logs``: keep the
    node logs also after a clean run. What the spec's fields mean: :class:`~geonn_ros.graph_spec.GraphSpec`
    (``hosts``: RunRefused where the network namespaces cannot be made; ``budget``, ``--realtime``
    only: RunRefused if this machine cannot hold the run's rates, a warning if it is tight).
    """
    t0 = time.monotonic()
    spec = check_spec(spec)
    requested = _requested_domain(domain_id)
    tried: list[int] = []
    with _run_hosts(spec.hosts, spec.ids, spec.record is not None) as on_hosts:
        if on_hosts is None:
            _prestart_fork_server(spec)
        while True:
            lease, watch = open_domain(requested, spec.common(), spec.overrides, tried, on_hosts)
            try:
                return _run_in_domain(spec, lease, watch, on_hosts, t0, progress, keep_logs)
            except _LateForeign as exc:
                if requested is not None or len(tried) + 1 >= AUTO_DOMAIN_TRIES:
                    raise RunRefused(str(exc)) from None
                tried.append(lease.domain_id)              # an automatic domain: start again in another
                print(f'geonn-ros run: note: {exc}; starting again in another domain', file=sys.stderr)


def check_spec(spec: GraphSpec) -> GraphSpec:
    """``spec`` with its run options checked and made definite (the timeouts' defaults, the recording's
    and the log directory's absolute paths); RunRefused for the first that cannot be right."""
    timeout = check_timeout(spec.timeout, spec.scenario.duration, spec.realtime)
    stall_s = check_stall_timeout(spec.stall_timeout)
    log_dir = spec.log_dir
    if log_dir is not None:
        if not str(log_dir).strip():
            raise RunRefused('--log-dir needs a directory name')
        log_dir = Path(log_dir).expanduser().resolve()
    record_path = check_record(spec.record, spec.overwrite) if spec.record is not None else None
    if log_dir is not None:
        check_writable_dir(log_dir, f'--log-dir {log_dir}')
    if spec.live is not None:
        check_live(spec.live, spec.hosts)
    if spec.agents_per_process < 1:
        raise RunRefused(f'--agents-per-process must be >= 1, got {spec.agents_per_process}')
    if spec.hosts and spec.agents_per_process > 1:
        raise RunRefused('--hosts puts every node on a host of its own: use it with --hosting node')
    return spec.replace(timeout=timeout, stall_timeout=stall_s, log_dir=log_dir, record=record_path,
                        overrides=dict(spec.overrides))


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


def _run_in_domain(spec: GraphSpec, lease, watch, hosts, t0: float, progress, keep_logs: bool) -> dict:
    """:func:`_run` in the leased domain; the logs kept when the run was not clean (or asked for)."""
    tmp = Path(tempfile.mkdtemp(prefix='geonn_run_'))
    logs = spec.log_dir or tmp / 'logs'
    keep = bool(keep_logs)
    try:
        summary = _run(spec, logs, lease, watch, hosts, t0, progress)
        short = summary['steps_planned'] is not None and summary['steps'] != summary['steps_planned']
        keep = keep or bool(summary['failed'] or summary['degraded'] or summary['diverged_agents'] or short)
        summary['logs'] = str(logs) if keep or spec.log_dir else None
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
        elif spec.log_dir is not None:
            shutil.rmtree(tmp, ignore_errors=True)         # the logs (and summaries) are in log_dir


def _run(spec: GraphSpec, logs: Path, lease, watch, hosts, t0: float, progress) -> dict:
    """Start the graph (:meth:`GraphSpec.launches`), bring it up, run it to its end, stop it; the summary."""
    ids = spec.ids
    logs.mkdir(parents=True, exist_ok=True)
    for stale in [logs / 'plant.json', logs / 'leader.json', *(logs / f'agent_{i}.json' for i in ids)]:
        stale.unlink(missing_ok=True)                      # a reused --log-dir: never read an old summary
    env = _child_env(lease.domain_id)
    expected_nodes = Counter('/' + name for name in spec.node_names())
    expected_pubs = spec.topics()
    state = {'wall_s': 0.0, 'sim_t': None, 'duration': spec.scenario.duration, 'realtime_factor': None}

    def report():
        if progress is not None:
            state.update(wall_s=time.monotonic() - t0, sim_t=watch.sim_t, realtime_factor=watch.realtime_factor())
            progress(state)

    def new_group():
        return ProcessGroup(env=env, log_dir=logs) if hosts is None else hosts.process_group(env=env, log_dir=logs)
    compile_s = _compile_kernels(len(ids))               # before any node: nodes only load them
    rt_budget = check_budget(spec) if spec.realtime and spec.budget else None
    deadline = t0 + spec.timeout + (compile_s or 0.0)
    rec_group = new_group()                              # stopped after the rest: it drains last
    links_before = hosts.counters() if hosts is not None else None
    extra_hosts: dict = {}
    try:
        with rec_group, new_group() as group:
            launches = spec.launches(logs, lease.domain_id)
            for launch in launches:
                (rec_group if launch.recorder_group else group).start(launch.name, launch.argv)
            # Every node of the run discovered by name, and none that is not ours, before step 0.
            # A node that is alive and still starting is waited for (bringup.StartupWatch); one
            # that died or stalled fails the run at once, naming what it was doing.
            startup = StartupDeadline(StartupWatch((group, rec_group), spec.stall_timeout,
                                                   hosted_by=spec.hosted_by(launches)),
                                      deadline, spec.timeout, logs, tick=report)
            while True:
                missing = [n.lstrip('/') for n in watch.missing_nodes(expected_nodes)]
                if not missing:
                    break
                startup.check(missing, 'discovery')
                watch.spin(0.1)
                report()
            _refuse_foreign(watch, expected_nodes, expected_pubs, lease.domain_id)
            # configured: the run's own publishers exist now, so one more on a graph topic is not ours
            bring_up_graph(watch, spec, (rec_group, group), logs, startup,
                           configured=lambda: _refuse_foreign(watch, expected_nodes, expected_pubs, lease.domain_id))
            duplicates = _supervise(spec, watch, (group, rec_group), logs, deadline, expected_pubs, report)
            report()
            codes = group.stop(sigint_timeout=END_STOP_GRACE_S)
            codes.update(rec_group.stop(sigint_timeout=END_STOP_GRACE_S))
            if hosts is not None:
                extra_hosts = {'hosts': hosts.summary(links_before, {**group.host_of, **rec_group.host_of})}
    except KeyboardInterrupt:
        raise RunInterrupted(rec_group.returncodes.get('recorder')) from None
    if rt_budget is not None:
        extra_hosts['budget'] = rt_budget.as_dict()
    return _results(spec, logs, codes, duplicates, watch, t0, compile_s, extra_hosts, lease.domain_id)


def bring_up_graph(watch, spec: GraphSpec, groups, logs, startup: StartupDeadline | None = None,
                   configured=None) -> None:
    """Bring the graph's managed nodes up over their lifecycle services, in order: every node
    configured (in the graph, matched, not acting; then ``configured()``, run's check for foreign
    publishers); the recorder active once it has matched every publisher (a volatile subscription
    misses what comes before); leader, agents and viewers active; the plant, which drives the run,
    last (it still checks its own matches before step 0). ``groups``: the recorder's group first."""
    nodes = spec.node_names()
    bring_up(watch, nodes, 'configure', logs, startup)
    if configured is not None:
        configured()
    if spec.record is not None:
        wait_recorder_matched(watch, groups, spec.topics())
        bring_up(watch, ['recorder'], 'activate', logs, startup)
    bring_up(watch, [n for n in nodes if n not in ('plant', 'recorder')], 'activate', logs, startup)
    watch.follow_sim_time(topic_names.plant_truth(spec.ids[0]))
    bring_up(watch, ['plant'], 'activate', logs, startup)


def _supervise(spec: GraphSpec, watch, groups, logs, deadline: float, expected_pubs: dict, report) -> dict:
    """Until the plant exits: every node alive, the graph stepping (``--stall-timeout``), ``--timeout``
    not passed (RunFailed otherwise); the duplicate publishers seen on the graph's topics (topic -> count)."""
    group = groups[0]
    duplicates: dict[str, int] = {}
    next_check = 0.0
    stepping = RunWatch(groups, driver='plant')
    last_step = (time.monotonic(), watch.sim_t)
    stall_s, duration = spec.stall_timeout, spec.scenario.duration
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
            need = f'; at {rtf:.2f}x real time the run needs about {duration / rtf:.0f} s more' if rtf else ''
            raise RunFailed(f'gave up after --timeout {spec.timeout:g} s of wall time at {at} of '
                            f'{duration:g} s{need}; nodes stopped, logs in {logs}')
        if now >= next_check:
            for topic, n in watch.excess_publishers(expected_pubs).items():
                duplicates[topic] = max(duplicates.get(topic, 0), n)
            next_check = now + PUBLISHER_CHECK_S
        watch.spin(0.1)
        report()
    return duplicates


def _results(spec: GraphSpec, logs: Path, codes: dict, duplicates: dict, watch, t0: float, compile_s,
             extra: dict, domain_id: int) -> dict:
    """The run's summary from the nodes' own (plant.json, leader.json, agent_<i>.json in ``logs``),
    their exit codes and the run's duplicate-publisher check; the verdict (:mod:`geonn_ros.verdict`).
    ``extra``: the hosts' links and the budget, as they are."""
    from .sim import step_count
    sc, realtime = spec.scenario, spec.realtime
    failed = [name for name, rc in codes.items() if rc != 0]
    plant = _read_json(logs / 'plant.json')
    agents = []
    truth = {t.get('id'): t for t in plant.get('truth_metrics') or ()}
    for i in spec.ids:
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
    leader_summary = _read_json(logs / 'leader.json')
    published = published_counts(plant, leader_summary, agents)
    lost = recording_losses(spec.record, published) if 'recorder' not in failed else {}
    if realtime:
        leader = leader_summary.get('timing')
        extra = {'plant': {k: plant.get(k) for k in ('timing', 'wrenches', 'sim_s')}, 'leader': leader,
                 'published': published, 'starvation': starvation(plant, leader, agents, sc.dt), **extra}
    return {**extra, 'controller': spec.controller, 'duration': sc.duration, 'dt': sc.dt, 'seed': sc.seed,
            'wall_s': round(wall, 4), 'startup_s': startup_s, 'compile_s': round(compile_s, 1) if compile_s else 0.0,
            'realtime_factor': round(plant['realtime_factor'], 3) if plant.get('realtime_factor') else None,
            'agents': agents, 'mode': plant.get('mode', 'realtime' if realtime else 'lockstep'),
            'hosting': 'node' if spec.agents_per_process <= 1 else 'container',
            'agents_per_process': max(1, spec.agents_per_process),
            'diverged_agents': plant.get('diverged', []),
            'steps': plant.get('steps'), 'steps_planned': None if realtime else step_count(sc.duration, sc.dt_ns),
            'exit_codes': codes, 'failed': failed,
            'degraded': {**degradation(plant, agents, duplicates, realtime),
                         **({'recording_lost': lost} if lost else {})},
            'missed_deadlines': sum(a.get('missed_deadlines') or 0 for a in agents) if realtime else 0,
            'ros_domain_id': domain_id, 'logs': None, **fault_events(plant, agents)}


def check_budget(spec: GraphSpec):
    """Real time: can this machine, now, hold the graph's rates? Measured in this process before any
    node starts (:func:`geonn_ros.budget.measure`, about a second; with ``rt_priority`` the nodes will
    run under SCHED_FIFO); RunRefused if it cannot, one warning line if it is tight. The
    :class:`~geonn_ros.budget.Budget` (its figures go in ``--json``)."""
    from . import budget
    from .ros import delivery
    ids = spec.ids
    graph = budget.Graph(ids, spec.scenario.dt, spec.record is not None, spec.viz, graph_topics(ids, True, spec.viz))
    result = budget.measure(spec.scenario, spec.controller, graph, lambda: delivery.measure(len(ids), spec.viz),
                            bool(spec.common().get('sched_priority')))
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
        what = names(foreign) if foreign else ', '.join(f'{t} ({n} publishers)' for t, n in excess.items())
        raise _LateForeign(f'ROS_DOMAIN_ID={domain_id} has nodes or publishers that are not this '
                           f'run\'s ({what}); stopped before the first step, refusing to share the domain')


def _child_env(domain_id: int | None) -> dict:
    """The environment of the run's nodes: DDS on this host, in the run's domain. ``None``: the fork
    server's, before the domain is known (it opens no DDS; each node it forks gets the nodes' env)."""
    env = ros_env(0 if domain_id is None else domain_id)
    if domain_id is None:
        env.pop('ROS_DOMAIN_ID')
    else:
        env[LEASE_ENV] = str(domain_id)
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


def _prestart_fork_server(spec: GraphSpec) -> None:
    """Start the nodes' fork server (ros.forkserver) now, beside the domain's set-up, rather than at
    the first node: ~1.5 s less to step 0. Not when a kernel is cold: ``_run`` compiles it first, and
    the server would compile it beside it."""
    from . import backend, kernels
    from .ros import forkserver
    if forkserver.enabled() and not kernels.cold(len(spec.ids) >= backend.PARALLEL_MIN_AGENTS):
        forkserver.server_for(_child_env(None), wait=False)


def _compile_kernels(n_agents: int) -> float | None:
    """Compile, in this process and before any node starts, the kernels numba's cache does not hold
    (a fresh install, changed sources, another Python): wall seconds, None if all were cached."""
    from . import backend, kernels
    return kernels.ensure_compiled('geonn-ros run', parallel=n_agents >= backend.PARALLEL_MIN_AGENTS)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
