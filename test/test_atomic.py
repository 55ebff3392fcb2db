"""The one atomic-write helper: complete under its name, or not there at all."""

from __future__ import annotations

from pathlib import Path

import pytest

from startracker_align.core.atomic import atomic_path, write_text_atomic


def test_write_replaces_the_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / 'state.json'
    target.write_text('old', encoding='utf-8')
    write_text_atomic(target, 'new')
    assert target.read_text(encoding='utf-8') == 'new'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['state.json']


def test_failure_while_writing_keeps_the_old_file_and_removes_the_temporary(
        tmp_path: Path) -> None:
    target = tmp_path / 'out.csv'
    target.write_text('complete old content', encoding='utf-8')
    with pytest.raises(RuntimeError, match='interrupted'):
        with atomic_path(target) as tmp:
            tmp.write_text('half', encoding='utf-8')
            raise RuntimeError('interrupted')
    assert target.read_text(encoding='utf-8') == 'complete old content'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out.csv']


def test_temporary_is_a_sibling_so_the_rename_is_atomic(tmp_path: Path) -> None:
    target = tmp_path / 'x.json'
    with atomic_path(target) as tmp:
        assert tmp.parent == target.parent and tmp != target
        tmp.write_text('{}', encoding='utf-8')
    assert target.read_text(encoding='utf-8') == '{}'
