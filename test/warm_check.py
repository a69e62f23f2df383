"""Which compiled kernels a real-time node loads after its warm-up: run as a script by
test_budget.py (a fresh interpreter, so numba has loaded nothing yet). Not a test module.

Each node (plant, leader, agent, viz; ``realtime:=true``, config/realtime.yaml or $GEONN_WARM_CONFIG)
is built as ``run`` builds it (its ``__init__`` is where it warms up) and configured; then its real-time callbacks are
called directly, as its timers and subscriptions would call them, for a few ticks: the plant's
integration tick and a wrench of each agent, the leader's tick, the agent's five inputs and its
fallback timer, the viz node's truth rows, leader poses and wrenches. A kernel whose dispatcher
gains a compiled version meanwhile was first called after bring-up, i.e. at t = 0. Each node runs in
a fresh interpreter of its own. Prints one JSON object: node -> the kernels loaded late (empty lists
when every node is warm).

DDS: a domain leased for this process alone, on this host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = Path(os.environ.get('GEONN_WARM_CONFIG', ROOT / 'config' / 'realtime.yaml'))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from geonn_ros.kernels import dispatchers  # noqa: E402
from geonn_ros.ros.launcher import DomainLease  # noqa: E402
from msg_adapters import cdr  # noqa: E402


def loaded() -> dict:
    return {name: len(d.overloads) for name, d in dispatchers().items()}


def late(before: dict) -> list:
    after = loaded()
    return sorted(n for n, k in after.items() if k > before.get(n, 0))


def pause(seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        time.sleep(0.0005)


def build(module, cls, domain_id: int, **params):
    args = ['--ros-args', '-p', f'config:={CONFIG}', '-p', 'realtime:=true', '-p', 'autostart:=false']
    for k, v in params.items():
        args += ['-p', f'{k}:={v}']
    rclpy.init(args=args, domain_id=domain_id)
    import importlib
    node = getattr(importlib.import_module(f'geonn_ros.nodes.{module}'), cls)()
    node.configure()
    node.active = True
    return node


def close(node) -> None:
    node.destroy_node()
    rclpy.try_shutdown()


def plant(d: int) -> list:
    node = build('plant', 'PlantNode', d, publish_period=0.005)
    before = loaded()
    rt = node.driver                                    # the RealtimeDriver (realtime:=true)
    rt.epoch = time.time_ns()
    rt.steady_at_epoch = time.monotonic_ns()
    for _ in range(30):
        for idx in range(len(node.ids)):
            node._wrench_cb(idx)(cdr.wrench_stamped_to_cdr(np.full(6, 0.1), time.time_ns()))
        rt.tick()
        pause(0.001)
    out = late(before)
    close(node)
    return out


def leader(d: int) -> list:
    node = build('leader', 'LeaderNode', d, period=0.005)
    before = loaded()
    node._matched = True                                # no agents here to match
    for _ in range(10):
        node.driver.tick()                              # the RealtimeLeader (realtime:=true)
        pause(0.005)
    out = late(before)
    close(node)
    return out


def agent(d: int) -> list:
    node = build('agent', 'AgentNode', d, id=1, control_period=0.005)
    before = loaded()
    cbs = {sub.topic_name: sub.callback for sub in node.subscriptions}
    a = node.scenario.agent(1)
    for _ in range(12):
        stamp = time.time_ns()
        cbs['/agent_1/pose'](cdr.pose_stamped_to_cdr(a.g0, stamp))
        cbs['/agent_1/twist'](cdr.twist_stamped_to_cdr(a.xi0, stamp))
        cbs['/leader/pose'](cdr.pose_stamped_to_cdr(np.eye(4), stamp))
        cbs['/leader/twist'](cdr.twist_stamped_to_cdr(np.zeros(6), stamp))
        cbs['/leader/accel'](cdr.accel_stamped_to_cdr(np.zeros(6), stamp))
        pause(0.006)
        node._rt_tick()
    assert node.core.steps >= 2, 'the agent took no step'
    out = late(before)
    close(node)
    return out


def viz(d: int) -> list:
    node = build('viz', 'VizNode', d)
    before = loaded()
    epoch = time.time_ns()
    node.plant_epoch.ns = epoch
    cbs = {sub.topic_name: sub.callback for sub in node.subscriptions}
    for k in range(6):
        t = 0.04 * k
        stamp = epoch + int(round(t * 1e9))
        cbs['/leader/pose'](cdr.pose_stamped_to_cdr(np.eye(4), stamp))
        for i in node.ids:
            cbs[f'/agent_{i}/wrench'](cdr.wrench_stamped_to_cdr(np.full(6, 0.1), stamp))
            row = [t, *np.zeros(6), *np.ones(6), *np.ones(6), float(i), 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, *np.zeros(6)]
            cbs[f'/plant/agent_{i}/truth'](serialize_message(Float64MultiArray(data=row)))
    assert node.published >= 2, 'the viz node published no frame'
    out = late(before)
    close(node)
    return out


NODES = {'plant': plant, 'leader': leader, 'agent': agent, 'viz': viz}


def main(argv) -> int:
    """With a node name: that node, in this interpreter. Without: each node in a fresh one of its own."""
    if argv:
        with DomainLease() as lease:
            print(json.dumps(NODES[argv[0]](lease.domain_id)))
        return 0
    import subprocess
    out = {}
    for name in NODES:
        r = subprocess.run([sys.executable, __file__, name], capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            print(r.stderr[-2000:], file=sys.stderr)
            return r.returncode
        out[name] = json.loads(r.stdout.strip().splitlines()[-1])
    print(json.dumps(out))
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
