"""The one atomic-write helper: a file appears complete under its name, or not at all.

Used for the state file (core), the offline outputs and the bag metadata (shell). The content is
written to a temporary sibling (same directory, so the rename is atomic on POSIX), flushed to
disk (``fsync``), then renamed over the final name; on any exception the temporary file is
removed and the final name is untouched.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
import glob
import os
from pathlib import Path
import tempfile


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path to write; on normal exit it is fsynced and renamed to ``path``.

    Args:
        path: the final file name; its directory must exist.

    Raises:
        OSError: the temporary file cannot be created, synced or renamed (it is removed).
    """
    final = Path(path)
    fd, name = tempfile.mkstemp(prefix=f'.{final.name}.', suffix='.tmp', dir=final.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, 'rb') as f:
            os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def remove_temporaries(path: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporary siblings :func:`atomic_path` left for ``path`` when its writer died
    (killed before it could clean up); return what was removed. Only for a writer known dead:
    a live writer's temporary would go too."""
    final = Path(path)
    removed = sorted(final.parent.glob(f'.{glob.escape(final.name)}.*.tmp'))
    for tmp in removed:
        tmp.unlink(missing_ok=True)
    return removed


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding='utf-8')
