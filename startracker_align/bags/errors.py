"""The one error of bag I/O, and the one-line rendering of an exception."""

from __future__ import annotations


def one_line(exc: BaseException) -> str:
    """``str(exc)`` on one line (white space folded), or the exception's type name if empty."""
    text = ' '.join(str(exc).split())
    return text or type(exc).__name__


class BagError(Exception):
    """A bag cannot be written or read; ``str(err)`` is one line naming the problem."""

    def __init__(self, message: str) -> None:
        super().__init__(' '.join(str(message).split()))
