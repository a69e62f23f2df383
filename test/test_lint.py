"""Lint is a test (as ament packages run flake8): ruff with the repository's ruff.toml."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_clean():
    ruff = shutil.which('ruff') or str(Path(sys.executable).parent / 'ruff')
    if not Path(ruff).exists():
        pytest.skip('ruff not installed')
    r = subprocess.run([ruff, 'check', '--output-format', 'concise', 'geonn_ros', 'msg_adapters', 'test', 'bench',
                        'setup.py'], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
