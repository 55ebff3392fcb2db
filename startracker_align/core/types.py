"""Plain data types shared by the core, the nodes and the offline tools (numpy only)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
"""The one alias of a float64 array in the core (the shell imports it from here)."""

#: Largest accepted ``| ||v|| - 1 |`` of a star unit vector (the contract's 1e-6).
UNIT_VECTOR_TOLERANCE: float = 1e-6


_F64, _U32, _F32 = np.dtype(np.float64), np.dtype(np.uint32), np.dtype(np.float32)

_Record = TypeVar("_Record")


def record_maker(cls: type[_Record]) -> Callable[..., _Record]:
    """``make(*values)``: the instance ``cls(*values)`` of the frozen dataclass ``cls``, every
    field given, in field order, without the generated ``__init__``.

    A frozen dataclass's ``__init__`` sets each field through ``object.__setattr__`` (about
    0.1 µs a field, the most of building a 15-field record); what it leaves is the instance
    dict holding the fields in their order, which ``make`` writes in one ``dict.update``. The
    field names are read from ``dataclasses.fields(cls)`` (no second list of them). Only for
    classes where that is all ``__init__`` does, checked here once: a dataclass, no
    ``__post_init__``, no ``__slots__``, every field an ``__init__`` argument; ``make`` refuses
    any other number of values (``TypeError``, as ``cls`` would: no default is filled in).
    """
    if not dataclasses.is_dataclass(cls) or hasattr(cls, "__post_init__") or \
            "__slots__" in vars(cls) or not all(f.init for f in dataclasses.fields(cls)):
        raise TypeError(f"{cls.__name__}: not a plain dataclass record")
    names = tuple(f.name for f in dataclasses.fields(cls))
    count = len(names)
    new = object.__new__

    def make(*values: Any) -> _Record:
        if len(values) != count:
            raise TypeError(f"{cls.__name__} takes {count} values, got {len(values)}")
        record: _Record = new(cls)
        # (a frozen dataclass refuses setattr; its fields live in the instance dict)
        record.__dict__.update(zip(names, values))
        return record

    make.__doc__ = f"``{cls.__name__}(*values)`` with every field given (:func:`record_maker`)."
    return make


def _is_array(x: object, dtype: np.dtype[Any], ndim: int) -> bool:
    """Whether ``x`` is a base-class ndarray of ``dtype`` with ``ndim`` dimensions: what
    ``np.asarray(x, dtype).reshape(...)`` would return unchanged (a view of it)."""
    return type(x) is np.ndarray and x.dtype == dtype and x.ndim == ndim


@dataclass(frozen=True)
class StarFrame:
    """The identified stars of one exposure of one tracker.

    Attributes:
        measured_unit: ``(m, 3)`` measured unit vectors to the stars, tracker frame.
        catalog_unit: ``(m, 3)`` catalogue unit vectors of the same stars, ``icrf`` frame.
        star_id: ``(m,)`` uint32 catalogue ids (HR number; 0 = unknown).
        magnitude: ``(m,)`` float32 visual magnitudes (NaN = unknown).
    """

    measured_unit: FloatArray
    catalog_unit: FloatArray
    star_id: NDArray[np.uint32] = field(default_factory=lambda: np.zeros(0, np.uint32))
    magnitude: NDArray[np.float32] = field(default_factory=lambda: np.zeros(0, np.float32))

    def __post_init__(self) -> None:
        m, c = self.measured_unit, self.catalog_unit
        if not (_is_array(m, _F64, 2) and m.shape[1] == 3 and _is_array(c, _F64, 2)
                and c.shape[1] == 3):
            # anything but (m, 3) float64 arrays (what the adapters give): converted
            m = np.asarray(m, dtype=np.float64).reshape(-1, 3)
            c = np.asarray(c, dtype=np.float64).reshape(-1, 3)
        if m.shape != c.shape:
            raise ValueError(
                f"measured_unit {m.shape} and catalog_unit {c.shape} must have the same shape"
            )
        n = m.shape[0]
        sid, mag = self.star_id, self.magnitude
        if not _is_array(sid, _U32, 1):
            sid = np.asarray(sid, dtype=np.uint32).reshape(-1)
        if not _is_array(mag, _F32, 1):
            mag = np.asarray(mag, dtype=np.float32).reshape(-1)
        if sid.size == 0:
            sid = np.zeros(n, np.uint32)
        if mag.size == 0:
            mag = np.full(n, np.nan, np.float32)
        if sid.shape != (n,) or mag.shape != (n,):
            raise ValueError(f"star_id {sid.shape} and magnitude {mag.shape} must be ({n},)")
        for name, value in (("measured_unit", m), ("catalog_unit", c), ("star_id", sid),
                            ("magnitude", mag)):
            if value is not getattr(self, name):
                object.__setattr__(self, name, value)

    @classmethod
    def proven(cls, measured_unit: FloatArray, catalog_unit: FloatArray,
               star_id: NDArray[np.uint32], magnitude: NDArray[np.float32]) -> StarFrame:
        """The frame of arrays its caller has proven to be those :meth:`__post_init__` keeps
        unchanged, without checking them again: base-class ``np.ndarray`` s, ``measured_unit``
        and ``catalog_unit`` float64 ``(m, 3)``, ``star_id`` uint32 ``(m,)``, ``magnitude``
        float32 ``(m,)``, ``m >= 1``. The result equals ``StarFrame(...)`` of the same arrays
        (the same array objects in it).

        Only for a reader that made the arrays itself (``startracker_align.feed``: the
        compiled wire reader's ``np.empty`` of those dtypes and shapes, filled in place);
        anything else goes through ``StarFrame(...)``, which checks and converts.
        """
        frame = object.__new__(cls)
        # a frozen dataclass refuses setattr; its fields live in the instance dict (no slots)
        frame.__dict__.update(measured_unit=measured_unit, catalog_unit=catalog_unit,
                              star_id=star_id, magnitude=magnitude)
        return frame

    @property
    def count(self) -> int:
        """Number of stars ``m``."""
        # (an ndarray's shape holds Python ints: no conversion; read several times an exposure)
        m: int = self.measured_unit.shape[0]
        return m


@dataclass(frozen=True)
class TrackerExposure:
    """One exposure of one tracker: what its two topics carry for one ``header.stamp``.

    Attributes:
        tracker: tracker (and frame) name, e.g. ``"st1"``.
        stamp_ns: exposure mid-time, integer nanoseconds (``header.stamp``).
        attitude_xyzw: ``(4,)`` orientation of the tracker in ``icrf`` (paper: Q̂_IP).
        stars: the identified stars.
    """

    tracker: str
    stamp_ns: int
    attitude_xyzw: FloatArray
    stars: StarFrame
