"""Style gate: flake8 (pyflakes + pycodestyle, 99 columns, config in setup.cfg) over both packages,
the tests, the benchmark scripts, the tools and the launch file."""

from __future__ import annotations

from pathlib import Path
import subprocess
import sys

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent


def test_flake8_clean():
    pytest.importorskip('flake8')
    proc = subprocess.run(
        [sys.executable, '-m', 'flake8', '--max-line-length=99', 'startracker_align',
         'msg_adapters', 'test', 'bench', 'tools', 'launch', 'setup.py'],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, (
        f'flake8 found {len(proc.stdout.splitlines())} problem(s):\n{proc.stdout}{proc.stderr}')
