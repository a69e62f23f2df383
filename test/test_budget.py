"""Real time before t = 0 (issue 17, item 9): every real-time node warm before t = 0."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_realtime_node_is_warm_before_t0():
    """Plant, leader, agent and viz call every kernel their real-time callbacks use while they start
    (test/warm_check.py: each node in a fresh interpreter, its callbacks called after its warm-up)."""
    r = subprocess.run([sys.executable, str(ROOT / 'test' / 'warm_check.py')], capture_output=True, text=True,
                       cwd=ROOT, env={**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    late = json.loads(r.stdout.strip().splitlines()[-1])
    assert late == {'plant': [], 'leader': [], 'agent': [], 'viz': []}, late
