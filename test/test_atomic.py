"""The one atomic-write helper: complete under its name, or not there at all."""

from __future__ import annotations

from pathlib import Path

import pytest

from startracker_align.core.atomic import atomic_path, remove_temporaries, write_text_atomic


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


def test_temporaries_of_a_dead_writer_are_removed_and_nothing_else(tmp_path: Path) -> None:
    target = tmp_path / 'out.json'
    target.write_text('final', encoding='utf-8')
    stale = [tmp_path / '.out.json.abc123.tmp', tmp_path / '.out.json.zz_9.tmp']
    other = [tmp_path / '.other.json.abc.tmp', tmp_path / 'out.json.tmp']
    for p in stale + other:
        p.write_text('x', encoding='utf-8')
    assert remove_temporaries(target) == sorted(stale)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ['out.json'] + [p.name for p in other])
