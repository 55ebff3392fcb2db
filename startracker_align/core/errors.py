"""One-line rendering of an exception, for every error message the tools print."""

from __future__ import annotations


def one_line(exc: BaseException) -> str:
    """``str(exc)`` on one line (white space folded), or the exception's type name if empty."""
    text = ' '.join(str(exc).split())
    return text or type(exc).__name__
