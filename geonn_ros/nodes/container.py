"""Several agents in one process (ROS 2 composition): one rclpy context, one executor, one
:class:`~geonn_ros.nodes.agent.AgentNode` per id.

``agents --ids 1,2,3 [--metrics-dir DIR] --ros-args -p config:=... -p autostart:=false ...``

Each agent stays a node of its own: its own name (``agent_<i>``), its own parameters, its own
lifecycle services (``/agent_<i>/change_state``) and only its own topics (``/agent_<i>/pose|twist``
in, ``/agent_<i>/wrench|monitor`` and ``/diagnostics`` out, the leader's three topics), exactly as
``agent`` started alone; the process adds no node of its own. The ``--ros-args`` parameters are
every agent's (``config``, ``controller``, ``realtime``, ``autostart``, the scenario overrides);
``id`` and ``metrics_out`` (``DIR/agent_<i>.json``) are each agent's, given to it as
``parameter_overrides``. A global ``-r __node:=...`` would rename every agent: it is refused.

What the process shares is what makes it cheaper than one process per agent: one Python
interpreter, one set of compiled kernels loaded once, one DDS participant (rclpy makes one per
context), one executor thread. ``geonn-ros run --hosting container`` starts the team this way
(docs/DESIGN.md section 7.13).
"""
from __future__ import annotations

import argparse
import os
import sys

from rclpy.parameter import Parameter
from rclpy.utilities import remove_ros_args

from .. import topics
from ..errors import EXIT_BAD_INPUT
from ..exiting import exit_now
from .agent import AgentNode
from .common import run_nodes

PROG = 'agents'


def parse_ids(text: str) -> list[int]:
    """``1,2,3`` -> [1, 2, 3]; ValueError on an empty list, a non-integer or a repeated id."""
    ids = [int(x) for x in text.replace(' ', '').split(',') if x]
    if not ids:
        raise ValueError('no agent id')
    if len(set(ids)) != len(ids):
        raise ValueError(f'an agent id is repeated: {text}')
    if any(i < 0 for i in ids):
        raise ValueError(f'agent ids are >= 0: {text}')
    return ids


def agent_factory(i: int, metrics_dir: str | None):
    """A factory of ``agent_<i>`` for :func:`~geonn_ros.nodes.common.run_nodes`."""
    overrides = [Parameter('id', Parameter.Type.INTEGER, int(i))]
    if metrics_dir:
        path = os.path.join(metrics_dir, f'{topics.agent_node(i)}.json')   # as run names them: agent_<i>.json
        overrides.append(Parameter('metrics_out', Parameter.Type.STRING, path))
    return lambda executor: AgentNode(name=topics.agent_node(i), parameter_overrides=overrides)


def main(args=None):
    argv = list(sys.argv if args is None else args)
    own = remove_ros_args(argv)[1:]
    ap = argparse.ArgumentParser(prog=PROG, description='several agent nodes in one process (one context, one '
                                 'executor); the node parameters after --ros-args are every agent\'s')
    ap.add_argument('--ids', required=True, help='comma-separated agent ids, e.g. 1,2,3')
    ap.add_argument('--metrics-dir', help='each agent writes its metrics JSON to DIR/agent_<i>.json on exit')
    try:
        ns = ap.parse_args(own)
        ids = parse_ids(ns.ids)
    except SystemExit as exc:
        return EXIT_BAD_INPUT if exc.code else 0
    except ValueError as exc:
        print(f'{PROG}: error: --ids: {exc}', file=sys.stderr)
        return EXIT_BAD_INPUT
    if '__node:=' in ' '.join(argv) or '__name:=' in ' '.join(argv):
        print(f'{PROG}: error: a node-name remap would rename every agent of the process; each is named '
              'agent_<id>', file=sys.stderr)
        return EXIT_BAD_INPUT
    return run_nodes([agent_factory(i, ns.metrics_dir) for i in ids], argv, prog=PROG)


if __name__ == '__main__':
    exit_now(main())                  # the teardown skipped once run_nodes deleted the participant
