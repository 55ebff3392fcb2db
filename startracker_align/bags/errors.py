"""The one error of bag I/O."""

from __future__ import annotations


class BagError(Exception):
    """A bag cannot be written or read; ``str(err)`` is one line naming the problem."""

    def __init__(self, message: str) -> None:
        super().__init__(' '.join(str(message).split()))
