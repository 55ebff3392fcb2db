"""Parameter tables: one row per parameter drives its default, validation, ROS descriptor, docs.

A parameter set is a frozen dataclass whose fields are declared with :func:`parameter`: the
field's default IS the parameter's default, and the :class:`ParameterSpec` in the field's
metadata carries the rest (description, unit, range, choices, vector rules, read-only).
:func:`specs_of` reads the table back from the dataclass, so nothing is typed twice. From the
table:

- validation: :meth:`ParameterSpec.check` (type, range, choices, length, unit quaternion via
  :func:`startracker_align.core.rotations.validate_unit_quat`, tracker names via
  :func:`startracker_align.core.names.validate_tracker_name`);
- unknown names: :func:`check_known` (with "did you mean ...?" from :mod:`difflib`; the names
  ROS itself uses, :data:`ROS_PARAMETERS` and :data:`ROS_PARAMETER_PREFIXES`, are allowed);
- the ROS descriptors (``startracker_align.nodes._ros_params``): description with unit, range,
  read-only;
- ``--help`` of the nodes (:func:`parameters_text`) and ``docs/parameters.md``
  (:func:`parameters_markdown`, written by :mod:`startracker_align.core.parameter_docs`).

Ranges are closed unless ``low_open`` / ``high_open``; for float lists the range holds for each
component.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import KW_ONLY, dataclass
from typing import Any

import numpy as np

from .names import TRACKER_NAME_PATTERN, validate_tracker_name
from .rotations import UNIT_QUAT_TOLERANCE, validate_unit_quat

#: Parameters every rclpy node has (declared by rclpy itself): allowed in any parameter file.
ROS_PARAMETERS: tuple[str, ...] = ("use_sim_time", "start_type_description_service")
#: Prefixes of parameters rclpy declares for an entity (QoS overrides of a topic).
ROS_PARAMETER_PREFIXES: tuple[str, ...] = ("qos_overrides.",)

_SPEC_KEY = "startracker_align.parameter"


class VectorRule(enum.Enum):
    """What a float list must be beyond its length."""

    UNIT_QUATERNION = "unit quaternion x y z w"
    DIRECTION = "non-zero direction"


@dataclass(frozen=True)
class ParameterSpec:
    """One row of a parameter table (see the module docstring)."""

    name: str
    kind: type
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None
    _: KW_ONLY
    #: unit of the value (``arcsec``, ``s``, ``Hz``); empty = dimensionless or a name
    unit: str = ""
    low_open: bool = False
    high_open: bool = False
    #: element type of a list (``float`` or ``str``)
    items: type | None = None
    #: number of elements of a list (an empty list is accepted when the default is empty)
    length: int | None = None
    vector: VectorRule | None = None
    #: a unit quaternion or direction is returned normalised
    normalise: bool = False
    #: bound on the Euclidean norm of a float list
    max_norm: float | None = None
    #: the value (each element of a list) obeys the tracker-name rule
    tracker_name: bool = False
    #: a change needs a restart (declared read-only)
    read_only: bool = False
    #: no default: the parameter must be given
    required: bool = False
    #: what the default means when it is a placeholder (NaN, empty), for the docs
    default_note: str = ""

    # -- derived views ----------------------------------------------------------------------
    @property
    def is_float(self) -> bool:
        """A float or a float list (ROS: dynamically typed, integers accepted)."""
        return self.kind is float or (self.kind is list and self.items is float)

    @property
    def full_description(self) -> str:
        """The description with the unit, as the ROS descriptor carries it."""
        return f"{self.description} [{self.unit}]" if self.unit else self.description

    def ros_default(self) -> Any:
        """The default as a ROS parameter value (lists, not tuples)."""
        return list(self.default) if isinstance(self.default, tuple) else self.default

    def range_text(self) -> str:
        """``(0, 600]``-style interval, ``each in [...]`` for lists; empty without bounds."""
        if self.low is None and self.high is None:
            return ""
        low = "-inf" if self.low is None else _bound(self.low)
        high = "inf" if self.high is None else _bound(self.high)
        text = f"{'(' if self.low_open else '['}{low}, {high}{')' if self.high_open else ']'}"
        return f"each in {text}" if self.kind is list else text

    def constraints_text(self) -> str:
        """Everything the value must satisfy, one phrase, for ``--help`` and the docs."""
        parts = []
        if self.choices is not None:
            parts.append("one of " + ", ".join(self.choices))
        if self.range_text():
            parts.append(self.range_text())
        if self.kind is list and self.length is not None:
            parts.append(f"{self.length} numbers" if self.items is float else
                         f"{self.length} items")
        if self.vector is VectorRule.UNIT_QUATERNION:
            parts.append(f"unit quaternion (|norm - 1| <= {UNIT_QUAT_TOLERANCE:g})")
        elif self.vector is VectorRule.DIRECTION:
            parts.append("non-zero")
        if self.max_norm is not None:
            parts.append(f"norm <= {self.max_norm:g}")
        if self.tracker_name:
            parts.append(f"names {TRACKER_NAME_PATTERN}" if self.kind is list else
                         f"name {TRACKER_NAME_PATTERN}")
        return "; ".join(parts)

    def default_text(self) -> str:
        """The default as the docs show it."""
        if self.required:
            return "required"
        if self.default_note:
            return self.default_note
        d = self.default
        if isinstance(d, tuple):
            return "[" + ", ".join(_fmt(v) for v in d) + "]"
        if isinstance(d, str):
            return d if d else '""'
        return _fmt(d)

    # -- validation -------------------------------------------------------------------------
    def check(self, value: Any, label: str | None = None) -> Any:
        """``value`` validated and converted (float, int, str, bool, tuple for lists).

        Raises:
            ValueError: starting with ``label`` (default: the name), saying what was expected.
        """
        key = self.name if label is None else label
        if self.kind is float:
            return self._check_real(value, key)
        if self.kind is bool:
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"{key}: expected true or false, got {value!r}")
            return bool(value)
        if self.kind is int:
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{key}: expected an integer{self._in()}, got {value!r}")
            return self._check_bounds(int(value), key)
        if self.kind is str:
            return self._check_str(value, key)
        if self.kind is list:
            return self._check_list(value, key)
        raise TypeError(f"{self.name}: no validation for kind {self.kind!r}")  # pragma: no cover

    def _in(self) -> str:
        return f" in {self.range_text()}" if self.range_text() else ""

    def _check_real(self, value: Any, key: str) -> float:
        if not _is_number(value):
            raise ValueError(f"{key}: expected a number{self._in()}, got {value!r}")
        v = float(value)
        if math.isnan(v) and isinstance(self.default, float) and math.isnan(self.default):
            return v  # NaN default: "derived" (default_note), the owner resolves it
        if not math.isfinite(v):
            raise ValueError(f"{key}: expected a finite number{self._in()}, got {value!r}")
        return float(self._check_bounds(v, key))

    def _check_bounds(self, v: float, key: str) -> float:
        below = self.low is not None and (v <= self.low if self.low_open else v < self.low)
        above = self.high is not None and (v >= self.high if self.high_open else v > self.high)
        if below or above:
            want = []
            if self.low is not None:
                want.append(f"{'>' if self.low_open else '>='} {_bound(self.low)}")
            if self.high is not None:
                want.append(f"{'<' if self.high_open else '<='} {_bound(self.high)}")
            raise ValueError(f"{key}: expected {' and '.join(want)}, got {v!r}")
        return v

    def _check_str(self, value: Any, key: str) -> str:
        if not isinstance(value, str):
            raise ValueError(f"{key}: expected a string, got {value!r}")
        if self.choices is not None and value not in self.choices:
            raise ValueError(f"{key}: expected one of {list(self.choices)}, got {value!r}")
        if self.tracker_name:
            validate_tracker_name(value, key)
        return value

    def _check_list(self, value: Any, key: str) -> tuple[Any, ...]:
        n = "" if self.length is None else f"{self.length} "
        what = f"a list of {n}{'numbers' if self.items is float else 'strings'}"
        if isinstance(value, (str, bytes, Mapping)) or np.ndim(value) != 1:
            raise ValueError(f"{key}: expected {what}, got {value!r}")
        items = list(value)
        if not items and not self.default and not self.required:
            return ()
        if self.length is not None and len(items) != self.length:
            raise ValueError(f"{key}: expected {what}, got {value!r}")
        if self.items is str:
            for item in items:
                if not isinstance(item, str):
                    raise ValueError(f"{key}: expected {what}, got {value!r}")
                if self.tracker_name:
                    validate_tracker_name(item, key)
            return tuple(items)
        if not all(_is_number(v) for v in items):
            raise ValueError(f"{key}: expected {what}, got {value!r}")
        a = np.asarray(items, dtype=np.float64)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{key}: expected {what}, all finite, got {a.tolist()}")
        for v in a:
            self._check_bounds(float(v), key)
        norm = float(np.linalg.norm(a))
        if self.max_norm is not None and norm > self.max_norm:
            raise ValueError(f"{key}: expected a norm <= {self.max_norm:g}, got {norm:.6g}")
        if self.vector is VectorRule.UNIT_QUATERNION:
            try:
                validate_unit_quat(a, name=key)
            except ValueError as exc:
                raise ValueError(f"{key}: expected a unit quaternion x y z w: {exc}") from None
        elif self.vector is VectorRule.DIRECTION and norm < 1e-9:
            raise ValueError(f"{key}: expected a non-zero direction, got {a.tolist()}")
        if self.normalise and self.vector is not None:
            a = a / norm
        return tuple(float(v) for v in a)


def _is_number(value: Any) -> bool:
    """An int or float (Python or numpy), not a bool."""
    return (isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, (bool, np.bool_)))


def _bound(v: float) -> str:
    """A range bound: ``%g`` for floats, exact for integers (``2^62``, ``2^63 - 1`` when
    large)."""
    if isinstance(v, int) and abs(v) > 10**6:
        k = v.bit_length()
        if v == 2**(k - 1):
            return f"2^{k - 1}"
        if v == 2**k - 1:
            return f"2^{k} - 1"
        return str(v)
    return f"{v:g}"


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "NaN" if math.isnan(v) else f"{v:g}"
    return str(v)


def _kind_of(default: Any) -> type:
    if isinstance(default, bool):
        return bool
    if isinstance(default, tuple):
        return list
    return type(default)


_REQUIRED = object()


def parameter(default: Any = _REQUIRED, description: str = "", *, kind: type | None = None,
              low: float | None = None, high: float | None = None,
              choices: Sequence[str] | None = None, **options: Any) -> Any:
    """A dataclass field that is a table row: ``default`` is the field's default.

    ``options`` are the keyword fields of :class:`ParameterSpec` (``unit``, ``low_open``,
    ``items``, ``vector``, ...). Without ``default`` the parameter is required (give ``kind``).
    List defaults are tuples (immutable); ``items`` is taken from the first element when not
    given.
    """
    required = default is _REQUIRED
    if required and kind is None:
        raise TypeError("a required parameter needs its kind")
    value = ("" if kind is str else None) if required else default
    k = kind if kind is not None else _kind_of(default)
    if k is list and "items" not in options and value:
        options["items"] = float if _is_number(value[0]) else str
    spec = ParameterSpec("", k, value, description, low, high,
                         None if choices is None else tuple(choices), required=required,
                         **options)
    metadata = {_SPEC_KEY: spec}
    if required:
        return dataclasses.field(metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def specs_of(cls: Any) -> tuple[ParameterSpec, ...]:
    """The table of a dataclass: a :class:`ParameterSpec` per :func:`parameter` field, named
    after the field, in field order (other fields are not parameters)."""
    return tuple(dataclasses.replace(f.metadata[_SPEC_KEY], name=f.name)
                 for f in dataclasses.fields(cls) if _SPEC_KEY in f.metadata)


# -- unknown names --------------------------------------------------------------------------

def is_ros_parameter(name: str) -> bool:
    """A parameter that rclpy itself declares (``use_sim_time``, ``qos_overrides.*``, ...)."""
    return name in ROS_PARAMETERS or name.startswith(ROS_PARAMETER_PREFIXES)


class UnknownParameterError(ValueError):
    """Parameters no table knows: ``names`` (sorted), the message suggests the nearest known."""

    def __init__(self, names: Sequence[str], message: str) -> None:
        super().__init__(message)
        self.names = tuple(names)


def unknown_parameters_message(unknown: Iterable[str], known: Iterable[str],
                               what: str = "parameter") -> str:
    """``unknown parameter(s): estimatr (did you mean estimator?), colour`` (one line)."""
    candidates = sorted(set(known))
    parts = []
    for name in sorted(set(unknown)):
        close = difflib.get_close_matches(name, candidates, n=1)
        parts.append(f"{name} (did you mean {close[0]}?)" if close else name)
    return f"unknown {what}(s): " + ", ".join(parts)


def check_known(names: Iterable[str], known: Iterable[str], what: str = "parameter") -> None:
    """Raise :class:`UnknownParameterError` naming every name of ``names`` that is neither in
    ``known`` nor one of ROS's own (:func:`is_ros_parameter`)."""
    known_set = set(known)
    unknown = sorted({n for n in names if n not in known_set and not is_ros_parameter(n)})
    if unknown:
        raise UnknownParameterError(unknown, unknown_parameters_message(unknown, known_set, what))


# -- rendering ------------------------------------------------------------------------------

def _rows(specs: Iterable[ParameterSpec], prefix: str) -> list[tuple[str, ...]]:
    return [(prefix + s.name, s.unit or "-", s.default_text(), s.constraints_text() or "-",
             "yes" if s.read_only else "no", s.description) for s in specs]


def parameters_text(specs: Iterable[ParameterSpec], prefix: str = "") -> str:
    """Aligned plain-text table (``--help``): name, unit, default, constraints, read-only,
    meaning; names get ``prefix`` (``<name>.`` for per-tracker parameters)."""
    header = ("parameter", "unit", "default", "range / values", "read-only", "meaning")
    rows = [header, *_rows(specs, prefix)]
    widths = [max(len(r[i]) for r in rows) for i in range(len(header) - 1)]
    return "\n".join("  " + "  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[-1]
                     for r in rows)


def parameters_markdown(specs: Iterable[ParameterSpec], prefix: str = "") -> str:
    """A Markdown table of ``specs`` (the columns of :func:`parameters_text`)."""
    lines = ["| parameter | unit | default | range / values | read-only | meaning |",
             "|---|---|---|---|---|---|"]
    for r in _rows(specs, prefix):
        cells = [f"`{r[0]}`", *(_md_escape(c) for c in r[1:])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _md_escape(text: str) -> str:
    """Backslash-escape what Markdown would read as a tag, emphasis or a cell border."""
    for ch in "\\|<>*":
        text = text.replace(ch, "\\" + ch)
    return text


__all__ = [
    "ParameterSpec",
    "ROS_PARAMETERS",
    "ROS_PARAMETER_PREFIXES",
    "UnknownParameterError",
    "VectorRule",
    "check_known",
    "is_ros_parameter",
    "parameter",
    "parameters_markdown",
    "parameters_text",
    "specs_of",
    "unknown_parameters_message",
]
