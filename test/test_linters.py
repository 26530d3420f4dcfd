"""flake8 over the whole package, its tests and benches (ament's flake8 in one place)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_flake8() -> None:
    targets = [p for p in ('excavator_control', 'excavator_plant', 'test', 'bench', 'launch',
                           'setup.py') if (ROOT / p).exists()]
    run = subprocess.run([sys.executable, '-m', 'flake8', *targets], cwd=ROOT,
                         capture_output=True, text=True)
    assert run.returncode == 0, f'flake8 found problems:\n{run.stdout}{run.stderr}'
