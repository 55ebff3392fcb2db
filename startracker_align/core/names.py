"""The tracker-name rule, written once: config, simulator, bag discovery and the nodes use it.

A tracker name (``st1``, ``st2``, …) is at once a ROS namespace token (``/<name>/attitude``,
``/alignment/<name>/...``), a parameter prefix (``<name>.noise_model``) and a frame id
(docs/interfaces.md). The rule is the intersection of what those accept: an ASCII letter, then
ASCII letters, digits and underscores (a leading underscore or digit, a slash, a dot or a
non-ASCII letter would break one of them).
"""

from __future__ import annotations

import re
from typing import Any

#: The rule as an unanchored pattern, for embedding in topic patterns (``/(NAME)/stars``).
TRACKER_NAME_PATTERN: str = r"[A-Za-z][A-Za-z0-9_]*"

#: The rule as a compiled whole-string pattern.
TRACKER_NAME_RE: re.Pattern[str] = re.compile(TRACKER_NAME_PATTERN)


def is_tracker_name(name: Any) -> bool:
    """``True`` when ``name`` is a ``str`` that obeys the tracker-name rule."""
    return isinstance(name, str) and TRACKER_NAME_RE.fullmatch(name) is not None


def validate_tracker_name(name: Any, label: str = "tracker name") -> str:
    """``name`` if it obeys the tracker-name rule, else ``ValueError`` starting with ``label``."""
    if not is_tracker_name(name):
        raise ValueError(f"{label}: expected a tracker name matching {TRACKER_NAME_PATTERN} "
                         f"(a ROS namespace and frame id, e.g. st1), got {name!r}")
    return str(name)


__all__ = ["TRACKER_NAME_PATTERN", "TRACKER_NAME_RE", "is_tracker_name", "validate_tracker_name"]
