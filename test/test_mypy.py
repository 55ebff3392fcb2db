"""Typing gate: mypy over both packages, strict for ``core/`` and ``msg_adapters/`` (the
configuration is ``setup.cfg``'s ``[mypy]`` sections)."""

from __future__ import annotations

import os
from pathlib import Path
import subprocess
import sys

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent


def test_mypy_clean_strict_for_core_and_msg_adapters() -> None:
    pytest.importorskip('mypy')
    proc = subprocess.run(
        # no cache in the work tree: a fresh clone stays clean after `make test`
        [sys.executable, '-m', 'mypy', '--no-incremental', '--cache-dir', os.devnull,
         'startracker_align/core', 'msg_adapters'],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f'mypy found problems:\n{proc.stdout}{proc.stderr}'
    assert 'Success: no issues found' in proc.stdout


def test_strictness_is_configured_where_the_brief_asks() -> None:
    text = (REPO_ROOT / 'setup.cfg').read_text(encoding='utf-8')
    section = text.split('[mypy-startracker_align.core.*,msg_adapters.*]', 1)[1]
    assert section.lstrip().startswith('strict = True')
