"""Test hosts on one machine: Linux network namespaces joined by veth links to a bridge (no rclpy here).

:class:`Hosts` makes N "hosts", each a network namespace with ``lo`` up and one interface ``eth0``
(a veth pair whose other end is a port of a bridge). The bridge lives in a namespace of its own:
nothing is created in the machine's root namespace and nothing is attached to a real interface,
so the hosts reach each other and nothing else. Their addresses come from a private /24
(10.213.x.0/24) that overlaps no address or route of the root namespace (checked at start).

Every namespace is named ``geonn-hosts-<pid>-<k>-<name>`` (``<pid>`` of the process that made it);
leaving the ``with`` block removes every namespace it made (with them go their veth ends, the
bridge and its ports), also when the body raises. A namespace left by a process that died
(SIGKILL) is removed by the next :class:`Hosts` of any process: only names with our prefix whose
pid is no longer alive.

A process runs on a host by prefixing its argv with ``ip netns exec <ns>`` (:meth:`Host.argv`):
``ip`` enters the namespace and execs the command, so the pid, the process group and the
parent-death signal set by :class:`geonn_ros.ros.launcher.ProcessGroup` are the command's own.
:meth:`Hosts.env` is the DDS environment of a node on a host (docs/DESIGN.md section 7.10):
``ROS_STATIC_PEERS`` = every other host's address, ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (the
namespace's only subnet is the bridge's) and ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``, so Fast DDS
uses no shared memory (``/dev/shm`` is shared by all namespaces) and every sample crosses a veth.

Needs root (CAP_NET_ADMIN + CAP_SYS_ADMIN) and iproute2's ``ip``; :func:`unavailable` says in one
line why not.
"""
from __future__ import annotations

import atexit
import contextlib
import ctypes
import ipaddress
import json
import os
import re
import shutil
import subprocess
import threading
import weakref
from dataclasses import dataclass

from .launcher import ProcessGroup

__all__ = ['DDS_KEYS', 'Host', 'HostProcessGroup', 'Hosts', 'HostsError', 'free_subnet', 'live_namespace',
           'remove_leftovers', 'set_namespace_link',
           'RunHosts', 'run_host_of', 'run_host_names', 'temporary_environ', 'unavailable']

PREFIX = 'geonn-hosts-'
_NAME_RE = re.compile(rf'^{re.escape(PREFIX)}(\d+)-')
HOST_IFNAME = 'eth0'                   # the host's only interface besides lo (a veth end)
BRIDGE_IFNAME = 'br0'
SUBNET_BASE = ipaddress.ip_network('10.213.0.0/16')   # private; one /24 of it per Hosts
MULTICAST = '224.0.0.0/4'              # routed out of eth0: Fast DDS's SPDP multicast stays on the bridge
_counter = [0]
_CLONE_NEWNET = 0x40000000
#: the variables :meth:`Hosts.env` sets or removes
DDS_KEYS = ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_STATIC_PEERS', 'ROS_LOCALHOST_ONLY', 'FASTDDS_BUILTIN_TRANSPORTS',
            'FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE', 'RMW_FASTRTPS_USE_QOS_FROM_XML')


class HostsError(RuntimeError):
    """Hosts cannot be made here (no root, no ``ip``, no free subnet) or an ``ip`` command failed."""


def _ip(*args: str, check: bool = True, timeout: float = 10.0) -> subprocess.CompletedProcess:
    cmd = ['ip', *args]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except FileNotFoundError:
        raise HostsError('`ip` (iproute2) is not installed') from None
    except subprocess.TimeoutExpired:
        raise HostsError(f'`{" ".join(cmd)}` did not finish within {timeout:g} s') from None
    if check and res.returncode != 0:
        raise HostsError(f'`{" ".join(cmd)}` failed: {(res.stderr or res.stdout).strip()}')
    return res


def unavailable() -> str | None:
    """Why hosts cannot be made on this machine (one line), or None if they can."""
    if not shutil.which('ip'):
        return 'network-namespace hosts need iproute2 (`ip`), which is not installed'
    if os.geteuid() != 0:
        return 'network-namespace hosts need root (ip netns add: CAP_SYS_ADMIN and CAP_NET_ADMIN)'
    probe = f'{PREFIX}{os.getpid()}-probe'
    try:
        res = _ip('netns', 'add', probe, check=False)
        if res.returncode != 0:
            return f'cannot create a network namespace here: {(res.stderr or res.stdout).strip()}'
    except HostsError as exc:
        return str(exc)
    finally:
        _ip('netns', 'delete', probe, check=False)
    return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def list_namespaces() -> list[str]:
    """Names of every named network namespace (``ip netns list``)."""
    res = _ip('netns', 'list', check=False)
    return [line.split()[0] for line in res.stdout.splitlines() if line.strip()]


def remove_leftovers() -> list[str]:
    """Delete namespaces of ours (``geonn-hosts-<pid>-``) whose process is dead; their names."""
    removed = []
    for ns in list_namespaces():
        m = _NAME_RE.match(ns)
        if m and not _pid_alive(int(m.group(1))):
            if _ip('netns', 'delete', ns, check=False).returncode == 0:
                removed.append(ns)
    return removed


def _used_networks() -> list[ipaddress.IPv4Network]:
    """Every IPv4 network of the root namespace: its addresses and its routes (the default route aside)."""
    nets = []
    for line in _ip('-4', '-o', 'addr', 'show').stdout.splitlines():
        m = re.search(r'\binet (\S+)', line)
        if m:
            nets.append(ipaddress.ip_interface(m.group(1)).network)
    for line in _ip('-4', 'route', 'show', 'table', 'all').stdout.splitlines():
        words = line.split()
        if words and words[0] in ('broadcast', 'local', 'unicast', 'multicast', 'blackhole', 'unreachable',
                                  'prohibit', 'throw'):
            words = words[1:]
        if not words or words[0] == 'default':
            continue
        try:
            nets.append(ipaddress.ip_network(words[0], strict=False))
        except ValueError:
            continue
    return nets


def free_subnet(used: list | None = None) -> ipaddress.IPv4Network:
    """The first /24 of 10.213.0.0/16 that overlaps no address or route of the root namespace."""
    used = _used_networks() if used is None else used
    for net in SUBNET_BASE.subnets(new_prefix=24):
        if not any(net.overlaps(u) for u in used):
            return net
    raise HostsError(f'no free /24 in {SUBNET_BASE}: every one overlaps an address or route of this machine')


@dataclass
class Host:
    """One host: its name, network namespace and address on the bridge."""

    name: str
    netns: str
    address: str
    prefixlen: int

    def argv(self, argv: list[str]) -> list[str]:
        """``argv`` run inside this host's namespace (same pid: ``ip`` execs it)."""
        return ['ip', 'netns', 'exec', self.netns, *[str(a) for a in argv]]

    def counters(self) -> dict[str, dict[str, int]]:
        """Interface -> {rx_packets, rx_bytes, tx_packets, tx_bytes} for ``eth0`` and ``lo`` of this host."""
        out = {}
        for link in json.loads(_ip('-n', self.netns, '-s', '-j', 'link', 'show').stdout or '[]'):
            s = link.get('stats64') or link.get('stats') or {}
            out[link['ifname']] = {'rx_packets': s['rx']['packets'], 'rx_bytes': s['rx']['bytes'],
                                   'tx_packets': s['tx']['packets'], 'tx_bytes': s['tx']['bytes']}
        return out

    def call(self, fn, *args, **kwargs):
        """``fn(*args, **kwargs)`` in a new thread that entered this host's network namespace first
        (setns is per thread: the caller's thread stays where it is); its result, or its exception.

        Sockets and threads that ``fn`` creates (a DDS participant's) live in the host's namespace.
        """
        out: dict = {}

        def target():
            try:
                fd = os.open(f'/var/run/netns/{self.netns}', os.O_RDONLY | os.O_CLOEXEC)
                try:
                    if _libc().setns(fd, _CLONE_NEWNET) != 0:
                        err = ctypes.get_errno()
                        raise HostsError(f'setns into {self.netns} failed: {os.strerror(err)}')
                finally:
                    os.close(fd)
                out['value'] = fn(*args, **kwargs)
            except BaseException as exc:        # noqa: BLE001 - handed to the caller's thread
                out['error'] = exc
        thread = threading.Thread(target=target, name=f'netns-{self.name}', daemon=True)
        thread.start()
        thread.join()
        if 'error' in out:
            raise out['error']
        return out['value']

    def set_link(self, up: bool) -> None:
        """Cut (``up=False``) or restore this host's link to the bridge."""
        set_namespace_link(self.netns, up)


def _libc():
    return ctypes.CDLL(None, use_errno=True)


@contextlib.contextmanager
def temporary_environ(env: dict[str, str], keys=DDS_KEYS):
    """Set ``keys`` of ``os.environ`` as in ``env`` (absent: removed) for the block, then restore them."""
    saved = {k: os.environ.get(k) for k in keys}
    try:
        for k in keys:
            if k in env:
                os.environ[k] = env[k]
            else:
                os.environ.pop(k, None)
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


_LIVE: weakref.WeakSet[Hosts] = weakref.WeakSet()


@atexit.register
def _remove_live() -> None:
    for hosts in list(_LIVE):
        hosts.close()


class Hosts:
    """N hosts joined by a bridge in a namespace of its own; a context manager that removes them all.

    >>> with Hosts(['ground', 'agent1']) as hosts:              # doctest: +SKIP
    ...     group.start('x', hosts['agent1'].argv(['ping', '-c1', hosts['ground'].address]))
    """

    def __init__(self, names: list[str], subnet: str | None = None):
        names = list(names)
        if not names or len(set(names)) != len(names):
            raise ValueError(f'host names must be unique and not empty, got {names}')
        for n in names:
            if not re.fullmatch(r'[a-z0-9_]{1,24}', n):
                raise ValueError(f'host name {n!r}: 1..24 of [a-z0-9_]')
        if len(names) > 250:
            raise ValueError('at most 250 hosts')
        reason = unavailable()
        if reason:
            raise HostsError(reason)
        remove_leftovers()
        self.subnet = ipaddress.ip_network(subnet) if subnet else free_subnet()
        _counter[0] += 1
        self.tag = f'{PREFIX}{os.getpid()}-{_counter[0]}-'
        self.bridge_ns = self.tag + 'bridge'
        addrs = list(self.subnet.hosts())
        self.hosts = {n: Host(n, self.tag + n, str(addrs[k]), self.subnet.prefixlen) for k, n in enumerate(names)}
        self._made: list[str] = []
        _LIVE.add(self)
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _add_ns(self, ns: str) -> None:
        _ip('netns', 'add', ns)
        self._made.append(ns)
        _ip('-n', ns, 'link', 'set', 'lo', 'up')

    def _build(self) -> None:
        self._add_ns(self.bridge_ns)
        _ip('-n', self.bridge_ns, 'link', 'add', BRIDGE_IFNAME, 'type', 'bridge')
        _ip('-n', self.bridge_ns, 'link', 'set', BRIDGE_IFNAME, 'up')
        for k, host in enumerate(self.hosts.values()):
            self._add_ns(host.netns)
            port = f'p{k}'
            # created in the bridge's namespace, its peer moved straight into the host's: never in the root one
            _ip('-n', self.bridge_ns, 'link', 'add', port, 'type', 'veth', 'peer', 'name', HOST_IFNAME,
                'netns', host.netns)
            _ip('-n', self.bridge_ns, 'link', 'set', port, 'master', BRIDGE_IFNAME)
            _ip('-n', self.bridge_ns, 'link', 'set', port, 'up')
            _ip('-n', host.netns, 'addr', 'add', f'{host.address}/{host.prefixlen}', 'dev', HOST_IFNAME)
            _ip('-n', host.netns, 'link', 'set', HOST_IFNAME, 'up')
            _ip('-n', host.netns, 'route', 'add', MULTICAST, 'dev', HOST_IFNAME)

    # ------------------------------------------------------------ access
    def __getitem__(self, name: str) -> Host:
        return self.hosts[name]

    def __iter__(self):
        return iter(self.hosts.values())

    @property
    def namespaces(self) -> list[str]:
        """Every namespace this object made and has not removed yet."""
        return list(self._made)

    def env(self, host: str, base: dict | None = None) -> dict[str, str]:
        """The environment of a node on ``host``: ``base`` (default os.environ) + DDS across the hosts.

        Static peers: every other host's address (Jazzy's ROS_STATIC_PEERS, ';'-separated);
        discovery range SUBNET (in the namespace that is the bridge's subnet only: nothing else
        is reachable); Fast DDS's built-in transports UDPv4 only (no shared memory between hosts).
        """
        env = dict(os.environ if base is None else base)
        env.pop('ROS_LOCALHOST_ONLY', None)
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
        env['ROS_STATIC_PEERS'] = ';'.join(h.address for h in self if h.name != host)
        env['FASTDDS_BUILTIN_TRANSPORTS'] = 'UDPv4'
        env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)      # an XML profile could bring shared memory back
        env.pop('FASTDDS_DEFAULT_PROFILES_FILE', None)
        env.pop('RMW_FASTRTPS_USE_QOS_FROM_XML', None)
        return env

    def counters(self) -> dict[str, dict[str, dict[str, int]]]:
        """Host name -> :meth:`Host.counters`."""
        return {h.name: h.counters() for h in self}

    # ------------------------------------------------------------ teardown
    def close(self) -> None:
        """Remove every namespace made (hosts first, the bridge last); idempotent. Raises HostsError
        naming any namespace that could not be removed."""
        failed = []
        for ns in reversed(self._made):
            res = _ip('netns', 'delete', ns, check=False)
            if res.returncode != 0 and ns in list_namespaces():
                failed.append(f'{ns} ({res.stderr.strip()})')
        self._made = []
        _LIVE.discard(self)
        if failed:
            raise HostsError(f'could not remove network namespaces: {", ".join(failed)}')

    def __enter__(self) -> Hosts:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class HostProcessGroup(ProcessGroup):
    """A :class:`ProcessGroup` whose children run on hosts: ``placement(child name)`` -> host name.

    Each child's argv gets the ``ip netns exec`` prefix of its host and its environment
    :meth:`Hosts.env` of that host over the group's (or the ``start`` call's) environment; the
    rest (own process group, parent-death signal, SIGINT -> SIGTERM -> SIGKILL) is ProcessGroup's.
    """

    def __init__(self, hosts: Hosts, placement, **kwargs):
        super().__init__(**kwargs)
        self.hosts = hosts
        self.placement = placement
        self.host_of: dict[str, str] = {}

    def start(self, name: str, argv: list[str], *, env: dict | None = None, **kwargs):
        host = self.placement(name)
        self.host_of[name] = host
        return super().start(name, self.hosts[host].argv(argv),
                             env=self.hosts.env(host, base=self.env if env is None else env), **kwargs)


# ------------------------------------------------------------------ `geonn-ros run --hosts`

#: the host of the leader, the plant and the run's own graph watch
GROUND = 'ground'


def run_host_names(ids, record: bool) -> list[str]:
    """The hosts of a run: ground (leader + plant), one per agent, the recorder's (with --record)."""
    return [GROUND, *(f'agent{i}' for i in ids)] + (['recorder'] if record else [])


def run_host_of(child: str) -> str:
    """Child name of `geonn-ros run` -> its host: agent_<i> on agent<i>, recorder on recorder, the rest on ground."""
    m = re.fullmatch(r'agent_(\d+)', child)
    if m:
        return f'agent{m.group(1)}'
    return 'recorder' if child == 'recorder' else GROUND


class RunHosts(Hosts):
    """The hosts of one `geonn-ros run --hosts`: :func:`run_host_names`, children placed by :func:`run_host_of`."""

    def __init__(self, ids, record: bool):
        super().__init__(run_host_names(ids, record))

    def watch(self, watch_cls, domain_id: int, ros_args: list[str]):
        """The run's graph watch (``watch_cls(domain_id, ros_args, dds_env=...)``), its participant on
        the ground host; this process's environment is left as it was."""
        env = self.env(GROUND, base={})
        with temporary_environ(env):
            return self[GROUND].call(watch_cls, domain_id, ros_args, dds_env=env)

    def process_group(self, **kwargs) -> HostProcessGroup:
        return HostProcessGroup(self, run_host_of, **kwargs)

    def summary(self, before: dict, host_of: dict[str, str]) -> dict:
        """Host -> {address, nodes (child names), eth0 / lo: packets and bytes since ``before``}."""
        after = self.counters()
        out = {}
        for host in self:
            entry = {'address': host.address, 'nodes': sorted(n for n, h in host_of.items() if h == host.name)}
            for ifname in (HOST_IFNAME, 'lo'):
                a, b = after[host.name].get(ifname, {}), before[host.name].get(ifname, {})
                entry[ifname] = {k: a[k] - b.get(k, 0) for k in a}
            out[host.name] = entry
        return out


def live_namespace(host: str, pid: int | None = None) -> str:
    """The namespace of ``host`` made by process ``pid`` (default: this one), e.g. of a running
    `run --hosts`; HostsError if there is none or more than one (several Hosts of that process)."""
    pid = os.getpid() if pid is None else pid
    found = [ns for ns in list_namespaces() if ns.startswith(f'{PREFIX}{pid}-') and ns.endswith(f'-{host}')]
    if len(found) != 1:
        raise HostsError(f'{len(found)} namespaces of host {host!r} made by pid {pid}, expected one')
    return found[0]


def set_namespace_link(netns: str, up: bool) -> None:
    """Cut (``up=False``) or restore the link to the bridge of the host in namespace ``netns``
    (:meth:`Host.set_link` for a host this process made; this one also for another process's run)."""
    _ip('-n', netns, 'link', 'set', HOST_IFNAME, 'up' if up else 'down')
