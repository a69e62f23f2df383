"""bench/bench_robust.py: the acceptance cells on hand-made runs, and one tiny real run end to end."""
from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'bench'))
import bench_robust as bench  # noqa: E402


def _run(case, ctrl, dt, seed, mx, rms, u, diverged=False):
    return {'case': case, 'bench_controller': ctrl, 'dt': dt, 'seed': seed, 'duration': 30.0, 'file': f'{case}.yaml',
            'worst': {'pos_err_max_settled': mx, 'pos_err_rms_settled': rms, 'rot_err_max_settled': 0.01,
                      'u_max': u, 'diverged': diverged}}


def _table(runs, controllers=('paper', 'oracle')):
    out = io.StringIO()
    bench.print_table(runs, list(controllers), out=out)
    return out.getvalue()


def _row(table, case, ctrl, dt_ms):
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip('|').split('|')]
        if cells[:3] == [case, ctrl, dt_ms]:
            return cells
    raise AssertionError(f'no row {case} {ctrl} {dt_ms} in\n{table}')


def test_bounds_say_ok_or_by_how_much_on_the_worst_seed():
    runs = [_run('heavy', 'oracle', 0.001, s, 0.02, 0.002, 100.0) for s in (0, 1)]
    runs += [_run('heavy', 'paper', 0.001, 0, 0.04, 0.005, 250.0),      # all bounds hold
             _run('heavy', 'paper', 0.001, 1, 0.10, 0.03, 450.0)]       # max 2x, RMS 3x, u 1.5x over
    row = _row(_table(runs), 'heavy', 'paper', '1')
    assert row[3:] == ['0.04–0.1', '0.005–0.03', '0.01', '250–450', '0/2', '—', '2x', '3x', '1.5x', '5x, 15x',
                       'max 2x, RMS 3x']
    ok = _row(_table(runs[:3]), 'heavy', 'paper', '1')
    assert ok[-5:-2] == ['ok', 'ok', 'ok'] and ok[-2] == '2x, 2.5x' and ok[-1] == 'ok'   # worst seed over the oracle's


def test_u_bound_uses_the_oracle_of_the_same_case_dt_and_seed():
    runs = [_run('heavy', 'oracle', 0.001, 0, 0.02, 0.002, 100.0), _run('paper', 'oracle', 0.001, 0, 0.02, 0.002, 10.0),
            _run('heavy', 'oracle', 0.002, 0, 0.02, 0.002, 10.0), _run('heavy', 'paper', 0.001, 0, 0.02, 0.002, 299.0)]
    assert _row(_table(runs), 'heavy', 'paper', '1')[-3] == 'ok'
    assert _row(_table(runs[1:]), 'heavy', 'paper', '1')[-3:-1] == ['no oracle', '—, —']


def test_a_diverged_seed_misses_every_bound():
    runs = [_run('paper', 'oracle', 0.005, 0, 0.02, 0.002, 100.0),
            _run('paper', 'paper', 0.005, 0, None, None, 1e6, diverged=True)]
    row = _row(_table(runs), 'paper', 'paper', '5')
    assert row[3] == '—' and row[7] == '1/1' and row[-5:-2] == ['miss (div)'] * 3 and row[-2] == 'div, div'
    assert row[-1] == 'miss (div)'


def test_issue18_cell_takes_2x_the_oracle_where_the_oracle_misses_and_checks_the_limit():
    runs = [_run('heavy20', 'oracle', 0.01, 0, 0.08, 0.004, 100.0),
            _run('heavy20', 'robust', 0.01, 0, 0.15, 0.009, 60.0)]
    assert _row(_table(runs, ('robust', 'oracle')), 'heavy20', 'robust', '10')[-1] == 'ok'     # 0.15 <= 2 x 0.08
    runs[1]['worst']['pos_err_max_settled'] = 0.2
    assert _row(_table(runs, ('robust', 'oracle')), 'heavy20', 'robust', '10')[-1] == 'max 1.25x'
    runs[1]['worst']['pos_err_max_settled'] = 0.04
    runs[1]['u_limit'] = [10.0, 10, 10, 30, 50, 50]                    # saturated: u_max 60 over the largest, 50
    assert _row(_table(runs, ('robust', 'oracle')), 'heavy20', 'robust', '10')[-1] == 'u 1.2x limit'


def test_cross_checks_rms_ratio_and_robust_vs_paper():
    runs = [_run('paper', 'paper', 0.00025, 0, 0.03, 0.030, 100.0),
            _run('paper', 'paper', 0.001, 0, 0.014, 0.010, 100.0),
            _run('paper', 'robust', 0.00025, 0, 0.01, 0.002, 100.0),
            _run('paper', 'robust', 0.001, 0, 0.02, 0.002, 100.0)]
    text = _table(runs, ('paper', 'robust'))
    assert 'paper: paper scenario, worst RMS at 0.25 ms / at 1 ms = 3 (bound 2: missed)' in text
    assert 'robust: paper scenario, worst RMS at 0.25 ms / at 1 ms = 1 (bound 2: ok)' in text
    assert 'worst max: 0.02 vs 0.014 m (robust is worse)' in text
    assert 'worst RMS: 0.002 vs 0.01 m (ok)' in text


def test_tiny_real_run_end_to_end(tmp_path, capsys):
    out = tmp_path / 'runs.json'
    code = bench.main(['--seeds', '0', '--duration', '0.05', '--cases', 'dt_2ms', '--controllers', 'pd', 'oracle',
                       '--json', str(out)])
    assert code == 0
    doc = json.loads(out.read_text())
    assert [(r['bench_controller'], r['dt'], r['substeps'], r['steps']) for r in doc['runs']] == \
        [('oracle', 0.002, 2, 25), ('pd', 0.002, 2, 25)]
    table = capsys.readouterr().out
    # 0.05 s: no settled window
    assert _row(table, 'paper', 'pd', '2')[7:] == ['0/1', '—', 'n/a', 'n/a', 'ok', '—, —', 'n/a']
    # --dt sweeps the control period and keeps the plant at <= 1 ms
    code = bench.main(['--seeds', '0', '--duration', '0.05', '--cases', 'heavy', '--controllers', 'pd',
                       '--dt', '0.005', '--json', str(out)])
    assert code == 0
    (r,) = json.loads(out.read_text())['runs']
    assert (r['case'], r['dt'], r['substeps'], r['steps']) == ('heavy', 0.005, 5, 10)


@pytest.mark.parametrize('argv, message', [
    (['--cases', 'nope'], "unknown case 'nope'"),
    (['--duration', '-1'], '--duration must be a positive number'),
    (['--dt', '0.5'], '--dt 0.5 is out of range'),
    (['--load', '/nonexistent.json'], '/nonexistent.json: not a bench_robust --json file'),
])
def test_bad_input_is_one_line_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        bench.main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and message in err and err.count('\n') == 1, err


def test_robust_rows_run_the_robust_variant():
    """The bench's robust rows are nn with nn.variant robust (over any stress file, which extends the paper law)."""
    sc, why = bench.base_scenario(str(ROOT / 'config' / 'stress' / 'dt_1ms.yaml'), 'robust')
    assert sc is not None, why
    assert sc.nn.variant == 'robust'
    paper, _ = bench.base_scenario(str(ROOT / 'config' / 'stress' / 'dt_1ms.yaml'), 'paper')
    assert paper.nn.variant == 'paper'
