"""bench/bench_scale.py's smoke run: ``--quick`` with one cell (N = 3 at 5 ms, container hosting,
not recorded, 0.3 s of sim time) prints its table and writes its JSON, table and plot; the row's
figures are there and sane. Starts `geonn-ros run` (its own leased domain, DDS on this host)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_bench_scale_quick_one_cell_prints_its_table(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / 'bench' / 'bench_scale.py'), '--quick', '--hosting', 'container',
                        '--out', str(tmp_path)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert '| N | period | hosting |' in r.stdout and '| 3 | 5 ms | container' in r.stdout, r.stdout
    data = json.loads((tmp_path / 'bench_scale.json').read_text())
    (row,) = data['rows']
    assert (row['agents'], row['period_ms'], row['hosting'], row['recorded']) == (3, 5, 'container', False)
    assert row['steps'] == 60 and row['rtf'] > 0 and row['agent_processes'] == 2
    assert set(row['cpu_ms_per_sim_s']) >= {'plant', 'leader', 'agent'}
    assert all(v >= 0 for v in row['cpu_ms_per_sim_s'].values()) and row['cpu_ms_per_sim_s_all'] > 0
    assert row['deliveries_per_sim_s'] > 0 and row['rss_mb_all'] > 0 and row['pss_mb_all'] > 0
    assert data['machine']['commit'] and (tmp_path / 'bench_scale.md').is_file()
    assert (tmp_path / 'bench_scale_rtf.png').stat().st_size > 1000
