"""Style gate: flake8 (pyflakes + pycodestyle, 99 columns, config in setup.cfg) over the package
and the tests.

Marked xfail (not strict) while modules by several authors are still landing; make it a hard
gate by removing the marker once the whole tree is clean.
"""

from __future__ import annotations

from pathlib import Path
import subprocess
import sys

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.xfail(strict=False, reason='not every module of the tree is flake8-clean yet')
def test_flake8_clean():
    pytest.importorskip('flake8')
    proc = subprocess.run(
        [sys.executable, '-m', 'flake8', '--max-line-length=99', 'startracker_align', 'test'],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, (
        f'flake8 found {len(proc.stdout.splitlines())} problem(s):\n{proc.stdout}{proc.stderr}')
