"""Hosts as network namespaces (geonn_ros/ros/netns.py) and `geonn-ros run --hosts` (docs/DESIGN.md 7.10).

- the helper: hosts reach each other over the bridge and nothing is made in the root namespace;
  every namespace goes when the block ends, also on an exception; leftovers of a dead process
  (and only those) are removed; a child started on a host dies with its SIGKILLed supervisor;
- `run --hosts` (leader + plant on one host, each agent and the recorder on its own): the
  lockstep metrics equal `geonn-ros sim` bit for bit, the recording verifies, and the link
  counters show every topic's samples on the veth links (UDPv4 only, no shared memory);
- agent 1's host: agent_1 subscribes to its own state only, no other agent's state topic has a
  subscriber there; SIGTERM ends the run with 130, no node and no namespace left behind;
- without root: `run --hosts` is one line and exit 2;
- faults across hosts: an agent's link down for 1 s (the plant applies zero, the agent rejoins);
  a rogue host publishing garbage poses for agent 1 (rejected, the others equal `sim`).

Needs root and iproute2; otherwise every test here skips with one line.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from graph_support import IDS, METRICS, ROOT, expected_subscriptions, graph_spec, write_config
from support import in_process

from geonn_ros.ros import netns
from geonn_ros.ros.netns import Hosts
from geonn_ros.run import END_STOP_GRACE_S

_REASON = netns.unavailable()
needs_hosts = pytest.mark.skipif(_REASON is not None, reason=_REASON or '')
CLI = [sys.executable, '-m', 'geonn_ros.cli']


def _ours(pid: int) -> list[str]:
    return [ns for ns in netns.list_namespaces() if ns.startswith(f'{netns.PREFIX}{pid}-')]


def _root_links() -> set[str]:
    out = subprocess.run(['ip', '-o', 'link', 'show'], capture_output=True, text=True, check=True).stdout
    return {line.split(':')[1].strip().split('@')[0] for line in out.splitlines()}


def _root_addresses() -> str:
    return subprocess.run(['ip', '-4', '-o', 'addr', 'show'], capture_output=True, text=True, check=True).stdout


def _udp_echo(hosts: Hosts, src: str, dst: str, timeout: float = 5.0) -> bytes:
    """One UDP datagram from host ``src`` to host ``dst``'s address; what ``dst`` received."""
    rx = hosts[dst].call(socket.socket, socket.AF_INET, socket.SOCK_DGRAM)
    tx = hosts[src].call(socket.socket, socket.AF_INET, socket.SOCK_DGRAM)
    with rx, tx:
        rx.bind((hosts[dst].address, 0))
        rx.settimeout(timeout)
        tx.sendto(b'geonn', rx.getsockname())
        return rx.recv(64)


# ---------------------------------------------------------------------------------------- helper

@needs_hosts
def test_hosts_reach_each_other_and_nothing_is_left():
    links, addrs = _root_links(), _root_addresses()
    with Hosts(['a', 'b', 'c']) as hosts:
        names = hosts.namespaces
        assert len(names) == 4 and all(n.startswith(f'{netns.PREFIX}{os.getpid()}-') for n in names)
        assert set(names) <= set(netns.list_namespaces())
        assert _root_links() == links and _root_addresses() == addrs, 'something was made in the root namespace'
        net = hosts.subnet
        assert net.is_private and not any(net.overlaps(u) for u in netns._used_networks())
        before = hosts['b'].counters()
        assert _udp_echo(hosts, 'a', 'b') == b'geonn'
        assert _udp_echo(hosts, 'c', 'a') == b'geonn'
        after = hosts['b'].counters()
        assert after['eth0']['rx_packets'] > before['eth0']['rx_packets'], 'the datagram did not cross the veth'
        assert after['lo']['rx_packets'] == before['lo']['rx_packets']
        assert set(after) == {'lo', 'eth0'}
        env = hosts.env('a', base={})
        assert env['ROS_STATIC_PEERS'] == f"{hosts['b'].address};{hosts['c'].address}"
        assert env['FASTDDS_BUILTIN_TRANSPORTS'] == 'UDPv4'
        hosts['b'].set_link(False)                    # a cut link: nothing arrives
        with pytest.raises(OSError):
            _udp_echo(hosts, 'a', 'b', timeout=0.5)
        hosts['b'].set_link(True)
        assert _udp_echo(hosts, 'a', 'b') == b'geonn'
    assert not set(names) & set(netns.list_namespaces())
    assert _root_links() == links


@needs_hosts
def test_hosts_are_removed_when_the_block_raises_and_leftovers_of_dead_processes_go():
    with pytest.raises(RuntimeError, match='boom'), Hosts(['a']) as hosts:
        names = hosts.namespaces
        raise RuntimeError('boom')
    assert not set(names) & set(netns.list_namespaces())
    # a namespace of a dead process (a SIGKILLed run) goes with the next Hosts; a live one's stays
    dead = subprocess.Popen(['true'])
    dead.wait()
    stale, live = f'{netns.PREFIX}{dead.pid}-1-x', f'{netns.PREFIX}{os.getppid()}-1-x'
    subprocess.run(['ip', 'netns', 'add', stale], check=True)
    subprocess.run(['ip', 'netns', 'add', live], check=True)
    try:
        with Hosts(['a']):
            pass
        left = netns.list_namespaces()
        assert stale not in left and live in left
    finally:
        for ns in (stale, live):
            subprocess.run(['ip', 'netns', 'delete', ns], capture_output=True)


@needs_hosts
def test_a_child_on_a_host_dies_with_its_sigkilled_supervisor():
    script = textwrap.dedent('''
        import subprocess, time
        from geonn_ros.ros.netns import Hosts, HostProcessGroup
        hosts = Hosts(['a', 'b'])
        group = HostProcessGroup(hosts, lambda name: name, env={'PATH': '/usr/bin:/bin'})
        for h in ('a', 'b'):
            group.start(h, ['sleep', '300'], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        print(' '.join(str(c.pid) for c in group.children.values()), flush=True)
        time.sleep(300)
    ''')
    sup = subprocess.Popen([sys.executable, '-c', script], stdout=subprocess.PIPE, text=True,
                           env={**os.environ, 'PYTHONPATH': str(ROOT)})
    try:
        pids = [int(p) for p in sup.stdout.readline().split()]
        assert len(pids) == 2
        names = _ours(sup.pid)
        assert len(names) == 3
        for pid, ns in zip(pids, sorted(n for n in names if not n.endswith('bridge'))):
            deadline = time.monotonic() + 10                   # `ip netns exec` enters the namespace, then execs
            while Path(f'/proc/{pid}/cmdline').read_bytes().split(b'\0')[0] != b'sleep':    # sleep: poll for the exec
                assert time.monotonic() < deadline, Path(f'/proc/{pid}/cmdline').read_bytes()
                time.sleep(0.01)
            assert os.stat(f'/proc/{pid}/ns/net').st_ino == os.stat(f'/var/run/netns/{ns}').st_ino
            inside = subprocess.run(['ip', 'netns', 'pids', ns], capture_output=True, text=True).stdout.split()
            assert inside == [str(pid)], (ns, inside, pids)        # ip execs the command: same pid
        sup.kill()
        sup.wait(10)
        deadline = time.monotonic() + 10
        while any(os.path.exists(f'/proc/{p}') for p in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [p for p in pids if os.path.exists(f'/proc/{p}')], 'a child outlived its SIGKILLed supervisor'
        netns.remove_leftovers()
        assert not _ours(sup.pid)
    finally:
        if sup.poll() is None:
            sup.kill()
            sup.wait(10)
        for ns in _ours(sup.pid):
            subprocess.run(['ip', 'netns', 'delete', ns], capture_output=True)


def test_hosts_without_root_is_one_line_and_exit_2(monkeypatch, capsys, tmp_path):
    from geonn_ros import cli
    monkeypatch.setattr(os, 'geteuid', lambda: 1000)        # what netns sees as a user without root
    made = set(netns.list_namespaces()) if shutil.which('ip') else set()
    code = cli.main(['run', '--config', str(ROOT / 'config' / 'paper.yaml'), '--duration', '0.1', '--hosts',
                     '--log-dir', str(tmp_path / 'logs')])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith('geonn-ros run: error: --hosts: network-namespace hosts need '), err
    assert 'root' in err[0] or not shutil.which('ip'), err
    assert not list((tmp_path / 'logs').iterdir()), 'a node was started'
    if made:
        assert set(netns.list_namespaces()) == made


_TALK = textwrap.dedent('''
    import sys, time
    from std_msgs.msg import Float64MultiArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from geonn_ros.ros.graph_watch import private_node
    role, n = sys.argv[1], int(sys.argv[2])
    context, node, executor = private_node(f'shm_{role}')
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    end = time.monotonic() + 30
    if role == 'pub':
        pub = node.create_publisher(Float64MultiArray, '/geonn_shm_probe', qos)
        while pub.get_subscription_count() == 0 and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        for k in range(n):
            pub.publish(Float64MultiArray(data=[float(k)] * 13))
            time.sleep(0.001)
        pub.wait_for_all_acked()
    else:
        got = []
        node.create_subscription(Float64MultiArray, '/geonn_shm_probe', got.append, qos)
        while len(got) < n and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        print(len(got))
''')


@needs_hosts
def test_two_nodes_on_one_host_talk_over_udp_not_shared_memory():
    """Hosts.env keeps Fast DDS off /dev/shm even where it would take it (one host, same host id):
    the samples go through lo. (Across hosts they go through eth0: the run test below.)"""
    n = 300
    with Hosts(['a']) as hosts:
        env = {**hosts.env('a'), 'PYTHONPATH': str(ROOT)}
        before = hosts['a'].counters()['lo']
        sub = subprocess.Popen(hosts['a'].argv([sys.executable, '-c', _TALK, 'sub', str(n)]), env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            pub = subprocess.run(hosts['a'].argv([sys.executable, '-c', _TALK, 'pub', str(n)]), env=env,
                                 capture_output=True, text=True, timeout=60)
            out, err = sub.communicate(timeout=60)
        finally:
            if sub.poll() is None:
                sub.kill()
                sub.wait(10)
        assert pub.returncode == 0 and sub.returncode == 0, pub.stderr + err
        assert int(out) == n
        lo = hosts['a'].counters()['lo']
        assert lo['rx_packets'] - before['rx_packets'] >= n, 'the samples did not go over UDP (shared memory?)'


# ---------------------------------------------------------------------------------------- run --hosts

@needs_hosts
def test_run_across_hosts_equals_sim_and_every_topic_crosses_a_link(tmp_path):
    config = write_config(tmp_path / 'short.yaml', settle_time=0.1, duration=0.3)
    sim = in_process(['sim', '--config', str(config), '--json', '--quiet'])
    assert sim.returncode == 0, sim.stderr
    sim = json.loads(sim.stdout)
    rec = tmp_path / 'hosts.mcap'
    ours_before = {n for n in netns.list_namespaces() if n.startswith(netns.PREFIX)}
    run = subprocess.run([*CLI, 'run', '--config', str(config), '--hosts', '--json', '--quiet', '--record', str(rec),
                          '--timeout', '150'], capture_output=True, text=True, timeout=200, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert {n for n in netns.list_namespaces() if n.startswith(netns.PREFIX)} <= ours_before, 'namespaces left'
    assert out['mode'] == 'lockstep' and out['steps'] == 300
    assert [a['id'] for a in out['agents']] == [a['id'] for a in sim['agents']] == list(IDS)
    for ran, ref in zip(out['agents'], sim['agents']):
        assert ran['missed_steps'] == 0 and ran['bad_input_steps'] == 0 and ran['diverged'] is ref['diverged'] is False
        for key in METRICS:
            assert ref[key] is not None
            assert ran[key] == ref[key], f'agent {ran["id"]} {key}: {ran[key]!r} across hosts, {ref[key]!r} in sim'
    verify = in_process(['verify', str(rec)])
    assert verify.returncode == 0, verify.stdout + verify.stderr
    # Every topic has its publisher and its subscribers on different hosts (the layout), and each
    # host's samples show on its veth: per step an agent host receives its pose and twist and the
    # leader's pose, twist and accel (>= 5 datagrams; agents take no /clock) and sends its wrench; the
    # recorder's host receives every message of every topic. Nothing of that goes over lo.
    h = out['hosts']
    assert set(h) == {'ground', 'recorder', *(f'agent{i}' for i in IDS)}
    assert h['ground']['nodes'] == ['leader', 'plant', 'viz'] and h['recorder']['nodes'] == ['recorder']
    steps = out['steps']
    for i in IDS:
        link, lo = h[f'agent{i}']['eth0'], h[f'agent{i}']['lo']
        assert h[f'agent{i}']['nodes'] == [f'agent_{i}']
        assert link['rx_packets'] >= 5 * steps and link['tx_packets'] >= steps, (i, link)
        assert lo['rx_packets'] < steps / 10, (i, lo)
    rec_link = h['recorder']['eth0']
    # 3 agents x (pose, twist, wrench) + the leader's pose, twist, accel + /clock, every step
    assert rec_link['rx_packets'] >= 3 * 3 * steps + 4 * steps, rec_link
    assert h['ground']['eth0']['tx_packets'] >= (3 * 2 + 3 * 3 + 3) * steps      # to the agents, and to the recorder


_PROBE = textwrap.dedent('''
    import json, sys, time
    from geonn_ros.ros.graph_watch import private_node
    ids = [int(i) for i in sys.argv[1].split(',')]
    context, node, executor = private_node('hosts_probe')
    want = set(json.loads(sys.argv[2]))
    end = time.monotonic() + 20
    subs = set()
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.1)
        try:
            subs = {t for t, _ in node.get_subscriber_names_and_types_by_node('agent_1', '/')}
        except Exception:
            continue
        state = [f'/agent_{j}/{k}' for j in ids for k in ('pose', 'twist')]   # what is asserted below
        names = [e.node_name for t in state for e in node.get_subscriptions_info_by_topic(t)]
        if want <= subs and all(node.count_subscribers(t) for t in state) \
                and '_NODE_NAME_UNKNOWN_' not in names:       # node names come with discovery, later
            break
    others = {}
    for j in ids:
        for t in (f'/agent_{j}/pose', f'/agent_{j}/twist'):
            others[t] = sorted(e.node_name for e in node.get_subscriptions_info_by_topic(t))
    print(json.dumps({'subs': sorted(subs), 'subscribers': others}))
''')


def _env_of_host(ns: str, all_ns: list[str]) -> dict:
    """The DDS environment of a node on namespace ``ns`` of a running `run --hosts` (as netns.Hosts.env)."""
    def addr(n):
        out = subprocess.run(['ip', '-n', n, '-4', '-o', 'addr', 'show', 'dev', 'eth0'], capture_output=True,
                             text=True, check=True).stdout
        return out.split('inet ')[1].split('/')[0]
    peers = ';'.join(addr(n) for n in all_ns if n != ns and not n.endswith('-bridge'))
    return {**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', 'ROS_STATIC_PEERS': peers,
            'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4', 'PYTHONPATH': str(ROOT)}


@needs_hosts
def test_agent_1s_host_sees_only_its_own_state_and_sigterm_leaves_nothing(tmp_path):
    config = write_config(tmp_path / 'long.yaml', duration=1000.0)
    logs = tmp_path / 'logs'
    run = subprocess.Popen([*CLI, 'run', '--config', str(config), '--hosts', '--quiet', '--log-dir', str(logs)],
                           cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        # the probe must come after the run's check for foreign nodes: wait for step 0 (the plant's log)
        deadline = time.monotonic() + 90
        while not (logs / 'plant.err').exists() or 'graph up' not in (logs / 'plant.err').read_text(errors='replace'):
            assert run.poll() is None, run.stderr.read()
            assert time.monotonic() < deadline, 'the run did not start stepping'
            time.sleep(0.1)
        names = _ours(run.pid)
        agent1 = next(n for n in names if n.endswith('-agent1'))
        nodes = {n: subprocess.run(['ip', 'netns', 'pids', n], capture_output=True, text=True).stdout.split()
                 for n in names}
        assert len(nodes[agent1]) == 1 and all(nodes[n] for n in names if not n.endswith('-bridge'))
        probe = subprocess.run(['ip', 'netns', 'exec', agent1, sys.executable, '-c', _PROBE,
                                ','.join(map(str, IDS)), json.dumps(sorted(expected_subscriptions(1)))],
                               capture_output=True, text=True, timeout=60, env=_env_of_host(agent1, names))
        assert probe.returncode == 0, probe.stderr
        seen = json.loads(probe.stdout)
        assert set(seen['subs']) == expected_subscriptions(1), seen
        for topic, subscribers in seen['subscribers'].items():
            owner = topic.split('/')[1]
            assert subscribers == [owner], f'{topic} is read by {subscribers} (agent 1\'s host: only agent_1)'
        run.send_signal(signal.SIGTERM)
        assert run.wait(30) == 130, run.stderr.read()
        err = run.stderr.read()
        assert 'interrupted by SIGTERM: every node stopped' in err and 'Traceback' not in err
        pids = [p for ps in nodes.values() for p in ps]
        assert not [p for p in pids if os.path.exists(f'/proc/{p}')], 'nodes left after SIGTERM'
        assert not _ours(run.pid), 'namespaces left after SIGTERM'
    finally:
        if run.poll() is None:
            run.kill()
            run.wait(10)
        netns.remove_leftovers()



# ---------------------------------------------------------------------------------------- faults across hosts

OUTAGE_S = 1.0                           # [s] wall: agent 2's link down (the plant gives up after 0.5 s)
_OUTAGE = textwrap.dedent('''
    # one `run --hosts --record` (PD agents) whose progress callback takes agent 2's link down for
    # OUTAGE_S (argv[4]) once the run is past sim t = 0.3 s; prints {summary, ev, pid} as one JSON line
    import json, os, sys, threading, time
    from geonn_ros import cli
    from geonn_ros.ros import netns
    from geonn_ros.graph_spec import GraphSpec
    from geonn_ros.run import run_graph
    from geonn_ros.scenario import scenario_from_args
    config, logs, rec = sys.argv[1:4]
    OUTAGE_S = float(sys.argv[4])
    args = cli.build_parser().parse_args(['run', '--config', config])
    args.agents = None
    scenario = scenario_from_args(args)
    ev, timers = {}, []

    def progress(state):
        if state.get('sim_t') is not None and state['sim_t'] >= 0.3 and 'down' not in ev:
            ns = netns.live_namespace('agent2')
            netns.set_namespace_link(ns, False)
            ev.update(down=time.monotonic(), down_wall=time.time(), down_sim=state['sim_t'])

            def up():
                netns.set_namespace_link(ns, True)
                ev.update(up=time.monotonic(), up_wall=time.time())
            timers.append(threading.Timer(OUTAGE_S, up))
            timers[-1].start()
    try:
        spec = GraphSpec(scenario, config, controller='pd', record=rec, log_dir=logs, timeout=150,
                         overrides={'wrench_timeout': 0.5, 'lost_after': 1}, hosts=True)
        summary = run_graph(spec, progress)
    finally:
        for t in timers:
            t.join(5)
        netns.remove_leftovers()
    print(json.dumps({'summary': summary, 'ev': ev, 'pid': os.getpid()}))
''')


@needs_hosts
def test_an_agents_link_down_the_plant_goes_on_with_zero_and_it_rejoins(tmp_path):
    """agent 2's veth down for 1 s wall at sim t >= 0.3 s of a 1.5 s lockstep run (wrench_timeout
    0.5 s, lost_after 1: given up on after 0.5 s; a 0.2 s timeout left agents 1 and 3 too little
    margin on a loaded machine, where one late answer is a missed step). Not longer: after a 2.5 s
    outage, agent 2's rejoin (Fast DDS repairing its backlog over UDP) once held the leader's
    stream to agent 1 for 2 s (1 run in 3, measured), which this test is not about. PD controller: with the
    paper's NN law a 1 s outage (0.4 s of free fall) drove agent 2 to a non-finite state after it
    rejoined (measured; the run then fails with exit 1, a property of that law, not of the
    transport). The run is a process
    of its own: its graph watch must be the first DDS participant of its process (this pytest
    process has made others, with this machine's LOCALHOST settings)."""
    config = write_config(tmp_path / 'outage.yaml', settle_time=0.1, duration=1.5)
    logs, rec = tmp_path / 'logs', tmp_path / 'outage.mcap'
    proc = subprocess.run([sys.executable, '-c', _OUTAGE, str(config), str(logs), str(rec), str(OUTAGE_S)],
                          capture_output=True,
                          text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    summary, ev, child = out['summary'], out['ev'], out['pid']
    assert not _ours(child), 'namespaces left'
    from geonn_ros.recording import open_recording
    from geonn_ros.verdict import describe_degradation
    assert 'down' in ev and 'up' in ev, f'the link was not cut/restored: {ev}'
    outage = ev['up'] - ev['down']
    assert OUTAGE_S - 0.05 <= outage <= OUTAGE_S + 1.5, outage     # the timer and `ip`, on a loaded host
    steps = 1500
    assert summary['steps'] == steps and not summary['failed'] and not summary['diverged_agents'], summary
    missed = {a['id']: a['missed_steps'] for a in summary['agents']}
    assert missed[1] == missed[3] == 0 and missed[2] > 3, missed           # given up on: many zero steps
    assert missed[2] < steps - round(ev['down_sim'] * 1000), missed       # it answered again before the end
    deg = summary['degraded']                                              # exit 3 in `geonn-ros run`
    assert deg['zero_wrench_steps'] == {'2': missed[2]} and deg['lost_agents'] == {'2': True}, deg
    assert set(deg) <= {'zero_wrench_steps', 'late_wrenches', 'lost_agents'}, deg
    assert 'agent' in describe_degradation(deg)
    plant_log = (logs / 'plant.err').read_text()
    assert 'agent_2: 1 wrench timeouts in a row' in plant_log and 'agent_2 answers again' in plant_log, plant_log
    back = float(plant_log.split('agent_2 answers again')[0].rsplit('[INFO] [', 1)[1].split(']')[0])
    assert back > ev['up_wall'], (back, ev)                                # rejoined after the link came back
    for a in summary['agents']:
        assert a['bad_input_steps'] == 0 and a['diverged'] is False
    # The recording: every topic complete; nothing was lost on the wire (reliable history carried
    # agent 2's backlog once the link was up: it answered every stamp, late); what was lost is the
    # plant's (zero applied for its late wrenches), counted in the plant's summary above. (The
    # recorder's receive order is no measure of lateness across hosts: a wrench of an agent that
    # was never late was recorded after a later /clock in 588 of 1500 steps in one run.)
    recording = open_recording(str(rec))
    try:
        counts = recording.counts
    finally:
        recording.close()
    for i in IDS:
        published = json.loads((logs / f'agent_{i}.json').read_text())['published']
        for topic in (f'/agent_{i}/pose', f'/agent_{i}/twist', '/clock'):
            assert counts[topic] == steps, (topic, counts)
        assert counts[f'/agent_{i}/wrench'] == published[f'/agent_{i}/wrench'] == steps, (i, counts, published)
    print(f'\nlink down {outage:.3f} s wall from sim t={ev["down_sim"]:.3f} s; missed {missed}; rejoined '
          f'{back - ev["up_wall"]:.3f} s after link up; '
          f'run {summary["wall_s"]} s')


_ROGUE = textwrap.dedent('''
    # a host of its own in the run's domain: on /clock(t_k), every 10 steps from k = 100 on (or from
    # the first /clock it hears after that, if discovery came late), 20 times, it publishes a garbage
    # pose for agent 1 stamped 20 steps ahead (NaN position for the first 10, then a quaternion of
    # norm 2), so it arrives before the plant's own pose of that step. It touches argv[2] when its
    # publisher and subscription exist: the test starts the graph only then.
    import pathlib, sys, time
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rosgraph_msgs.msg import Clock
    from geonn_ros.nodes.common import LOCKSTEP_QOS
    rclpy.init()
    node = rclpy.create_node('rogue', enable_rosout=False)
    pub = node.create_publisher(PoseStamped, '/agent_1/pose', LOCKSTEP_QOS)
    sent = []
    def on_clock(msg):
        k = (msg.clock.sec * 10**9 + msg.clock.nanosec) // 10**6
        if 100 <= k < 500 and k % 10 == 0 and k not in sent and len(sent) < 20:
            m = PoseStamped()
            m.header.stamp.sec, m.header.stamp.nanosec = divmod((k + 20) * 10**6, 10**9)
            if len(sent) < 10:
                m.pose.position.x = float('nan'); m.pose.orientation.w = 1.0
            else:
                m.pose.orientation.w = 2.0
            pub.publish(m)
            sent.append(k)
    node.create_subscription(Clock, '/clock', on_clock, LOCKSTEP_QOS)
    pathlib.Path(sys.argv[2]).touch()
    end = time.monotonic() + float(sys.argv[1])
    while rclpy.ok() and time.monotonic() < end and len(sent) < 20:
        rclpy.spin_once(node, timeout_sec=0.1)
    pub.wait_for_all_acked(rclpy.duration.Duration(seconds=5))
    print(len(sent))
''')


@needs_hosts
def test_a_host_publishing_garbage_poses_for_agent_1_is_rejected_and_the_others_are_untouched(tmp_path):
    """A rogue host joins the domain and sends NaN / non-unit-quaternion poses on /agent_1/pose:
    agent 1 logs an ERROR and answers those steps with a zero wrench (no NaN reaches the plant),
    flags the second publisher; agents 2 and 3 equal `sim` exactly."""
    config = write_config(tmp_path / 'rogue.yaml', settle_time=0.1, duration=0.6)
    sim = in_process(['sim', '--config', str(config), '--json'])
    assert sim.returncode == 0, sim.stderr
    ref = {a['id']: a for a in json.loads(sim.stdout)['agents']}
    names = [netns.GROUND, *(f'agent{i}' for i in IDS), 'rogue']
    with Hosts(names) as hosts:
        env = dict(os.environ)                                   # the session's leased ROS_DOMAIN_ID
        place = lambda child: 'rogue' if child == 'rogue' else netns.run_host_of(child)    # noqa: E731
        with netns.HostProcessGroup(hosts, place, env=env, log_dir=tmp_path / 'logs') as group:
            ready = tmp_path / 'rogue.ready'
            group.start('rogue', [sys.executable, '-c', _ROGUE, '60', str(ready)], stdout='pipe')
            deadline = time.monotonic() + 60
            while not ready.exists():                                # up before the graph starts
                assert group['rogue'].poll() is None and time.monotonic() < deadline, 'the rogue host did not start'
                time.sleep(0.05)
            for launch in graph_spec(config).launches(tmp_path):     # as `geonn-ros run` starts them
                group.start(launch.name, launch.argv)
            assert group.wait_for('plant', timeout=120.0)['plant'] == 0
            out, _ = group['rogue'].communicate(timeout=75)     # its own bound (60 s), then some
            codes = group.stop(sigint_timeout=END_STOP_GRACE_S)    # the grace `run` gives its nodes
        logs = {n: '\n'.join(p.read_text(errors='replace') for p in (c.stdout_path, c.stderr_path)
                             if p and p.exists()) for n, c in group.children.items()}
    assert int(out.decode().split()[-1]) == 20, logs['rogue']
    assert all(rc == 0 for n, rc in codes.items() if n != 'rogue'), codes
    plant = json.loads((tmp_path / 'plant.json').read_text())
    assert plant['steps'] == 600 and plant['missed_steps'] == {'1': 0, '2': 0, '3': 0}, plant
    assert plant['rejected_wrenches'] == {'1': 0, '2': 0, '3': 0}, plant      # no NaN wrench ever
    a1 = json.loads((tmp_path / 'agent_1.json').read_text())
    # most of the 20 arrive first (a garbage pose that a descheduled rogue host sends after the plant
    # has run 20 steps on comes second and is the duplicate instead: CI once saw 13 of 20 first)
    assert a1['bad_input_steps'] >= 10 and a1['degraded']['duplicate_publishers'] == ['/agent_1/pose'], a1
    assert a1['degraded']['rejected_stamps']['duplicate'] >= 10, a1        # the plant's own pose came second
    assert 'bad input' in logs['agent_1'] and 'Traceback' not in logs['agent_1'], logs['agent_1']
    for i in (2, 3):
        a = json.loads((tmp_path / f'agent_{i}.json').read_text())
        assert a['bad_input_steps'] == 0 and not a['degraded']['duplicate_publishers'], a
        for key in METRICS:
            assert a[key] == ref[i][key], (i, key)
