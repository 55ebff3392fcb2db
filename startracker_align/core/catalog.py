"""The bundled star catalogue: Yale Bright Star Catalogue, 5th Revised Edition (BSC5).

The package ships ``core/data/bsc5_compact.csv`` (derived by ``tools/make_catalog.py`` from
CDS/ADC V/50; the derivation is stated in the file's comment header): 9096 stars with a
position, complete to about V = 6.5, J2000 equatorial positions at epoch J2000.0.

Conventions:

* ``unit_icrf`` is the catalogue unit vector in ``icrf``:
  ``(cos δ cos α, cos δ sin α, sin δ)`` with right ascension ``α`` and declination ``δ``.
  The FK5/J2000 frame of BSC5 is taken as ICRF (they differ by tens of milliarcseconds).
* Positions are those of epoch J2000.0; proper motions are carried as given by V/50 and not
  applied (the alignment compares catalogue vectors with each other, a common epoch suffices).
* ``star_id`` of the contract is the HR number (``hr``); 0 is never an HR number.

Only numpy and scipy are imported; the CSV is read through ``importlib.resources`` so the
loader works from the source tree and from an installed package alike.
"""

from __future__ import annotations

import functools
import io
from dataclasses import dataclass
from importlib import resources
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .types import FloatArray

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

#: Package-relative location of the bundled catalogue.
CATALOG_RESOURCE: tuple[str, str, str] = ("startracker_align.core", "data", "bsc5_compact.csv")

#: Column names of the bundled CSV, in order.
CATALOG_COLUMNS: tuple[str, ...] = (
    "hr",
    "ra_deg",
    "dec_deg",
    "vmag",
    "pm_ra_arcsec_per_yr",
    "pm_dec_arcsec_per_yr",
)


def radec_to_unit(ra_rad: ArrayLike, dec_rad: ArrayLike) -> FloatArray:
    """Unit vectors ``(cos δ cos α, cos δ sin α, sin δ)``; shapes broadcast, ``(..., 3)``."""
    ra = np.asarray(ra_rad, dtype=np.float64)
    dec = np.asarray(dec_rad, dtype=np.float64)
    cd = np.cos(dec)
    return np.stack([cd * np.cos(ra), cd * np.sin(ra), np.sin(dec)], axis=-1)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Catalog:
    """Star catalogue arrays (read-only), one row per star, in HR order.

    Attributes:
        hr: ``(N,)`` uint32 HR numbers (the contract's ``star_id``).
        unit_icrf: ``(N, 3)`` float64 catalogue unit vectors, ``icrf``.
        vmag: ``(N,)`` float32 visual magnitudes V.
        ra_rad: ``(N,)`` float64 right ascension J2000, rad, ``[0, 2π)``.
        dec_rad: ``(N,)`` float64 declination J2000, rad, ``[-π/2, π/2]``.
        pm_ra_arcsec_per_yr: ``(N,)`` float64 proper motion in RA as given by V/50, arcsec/yr.
        pm_dec_arcsec_per_yr: ``(N,)`` float64 proper motion in Dec, arcsec/yr.
    """

    hr: NDArray[np.uint32]
    unit_icrf: FloatArray
    vmag: NDArray[np.float32]
    ra_rad: FloatArray
    dec_rad: FloatArray
    pm_ra_arcsec_per_yr: FloatArray
    pm_dec_arcsec_per_yr: FloatArray

    def __post_init__(self) -> None:
        n = self.hr.shape[0]
        shapes = {
            "hr": (self.hr.shape, (n,)),
            "unit_icrf": (self.unit_icrf.shape, (n, 3)),
            "vmag": (self.vmag.shape, (n,)),
            "ra_rad": (self.ra_rad.shape, (n,)),
            "dec_rad": (self.dec_rad.shape, (n,)),
            "pm_ra_arcsec_per_yr": (self.pm_ra_arcsec_per_yr.shape, (n,)),
            "pm_dec_arcsec_per_yr": (self.pm_dec_arcsec_per_yr.shape, (n,)),
        }
        for name, (got, want) in shapes.items():
            if got != want:
                raise ValueError(f"Expected Catalog.{name} to have shape {want}, got {got}.")

    def __len__(self) -> int:
        return int(self.hr.shape[0])

    @functools.cached_property
    def _tree(self) -> cKDTree:
        # KD-tree on the unit vectors: a cone of half-angle a is the ball of chord radius
        # 2 sin(a/2) around the boresight on the unit sphere.
        from scipy.spatial import cKDTree  # imported where used: scipy.spatial costs ~0.3 s

        return cKDTree(self.unit_icrf)

    @functools.cached_property
    def _brightness_rank(self) -> NDArray[np.int64]:
        # rank[i] = position of star i in the order (vmag, hr): brightest first, ties by HR
        order = np.lexsort((self.hr, self.vmag))
        rank = np.empty(len(self), dtype=np.int64)
        rank[order] = np.arange(len(self))
        return rank

    def index_of_hr(self, hr: int) -> int:
        """Row index of HR number ``hr``; ``KeyError`` if the catalogue has no such star."""
        i = int(np.searchsorted(self.hr, hr))
        if i >= len(self) or int(self.hr[i]) != int(hr):
            raise KeyError(f"HR {hr} is not in the catalogue")
        return i

    def cone(self, boresight_icrf: ArrayLike, half_angle_rad: float,
             magnitude_limit: float) -> NDArray[np.int64]:
        """Indices of the stars with ``V <= magnitude_limit`` within a cone, brightest first.

        A star is inside when the angle between its unit vector and the boresight is at most
        ``half_angle_rad`` (tested as ``u · b >= cos(half_angle_rad)``). Ties in V are ordered
        by HR number.

        Args:
            boresight_icrf: ``(3,)`` cone axis in ``icrf`` (normalised here; must be non-zero).
            half_angle_rad: cone half-angle, rad, in ``(0, π]``.
            magnitude_limit: faintest visual magnitude kept (inclusive), mag.

        Returns:
            ``(n,)`` int64 row indices into this catalogue.
        """
        b = np.asarray(boresight_icrf, dtype=np.float64)
        if b.shape != (3,):
            raise ValueError(f"Expected `boresight_icrf` to have shape (3,), got {b.shape}.")
        norm = float(np.linalg.norm(b))
        if not np.all(np.isfinite(b)) or norm < 1e-12:
            raise ValueError(f"Expected a finite non-zero `boresight_icrf`, got {b.tolist()}.")
        b = b / norm
        a = float(half_angle_rad)
        if not (np.isfinite(a) and 0.0 < a <= np.pi):
            raise ValueError(f"Expected `half_angle_rad` in (0, pi], got {half_angle_rad!r}.")
        lim = np.float32(magnitude_limit)
        if not np.isfinite(lim):
            raise ValueError(f"Expected a finite `magnitude_limit`, got {magnitude_limit!r}.")
        # chord radius with a small margin; the exact test below decides
        chord = min(2.0, 2.0 * np.sin(0.5 * a)) * (1.0 + 1e-9) + 1e-12
        cand = np.asarray(self._tree.query_ball_point(b, chord), dtype=np.int64)
        if cand.size == 0:
            return cand
        # V is compared in float32, the storage type, so a star whose tabulated V equals the
        # limit is kept whatever the decimal-to-binary rounding
        keep = (self.unit_icrf[cand] @ b >= np.cos(a)) & (self.vmag[cand] <= lim)
        cand = cand[keep]
        ordered: NDArray[np.int64] = cand[np.argsort(self._brightness_rank[cand], kind="stable")]
        return ordered


def _parse_catalog_csv(text: str) -> Catalog:
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ValueError("bundled catalogue CSV has no header row")
    header = tuple(c.strip() for c in lines[0].split(","))
    if header != CATALOG_COLUMNS:
        raise ValueError(
            f"bundled catalogue CSV: expected columns {CATALOG_COLUMNS}, got {header}")
    data = np.loadtxt(io.StringIO("\n".join(lines[1:])), delimiter=",", dtype=np.float64, ndmin=2)
    if data.shape[1] != len(CATALOG_COLUMNS):
        raise ValueError(
            f"bundled catalogue CSV: expected {len(CATALOG_COLUMNS)} columns, got {data.shape[1]}"
        )
    hr = data[:, 0].astype(np.uint32)
    if np.any(np.diff(hr.astype(np.int64)) <= 0):
        raise ValueError("bundled catalogue CSV: HR numbers must be strictly increasing")
    ra_rad = np.deg2rad(data[:, 1])
    dec_rad = np.deg2rad(data[:, 2])
    return Catalog(
        hr=_readonly(hr),
        unit_icrf=_readonly(radec_to_unit(ra_rad, dec_rad)),
        vmag=_readonly(data[:, 3].astype(np.float32)),
        ra_rad=_readonly(ra_rad),
        dec_rad=_readonly(dec_rad),
        pm_ra_arcsec_per_yr=_readonly(np.ascontiguousarray(data[:, 4])),
        pm_dec_arcsec_per_yr=_readonly(np.ascontiguousarray(data[:, 5])),
    )


@functools.lru_cache(maxsize=1)
def load_catalog() -> Catalog:
    """The bundled BSC5 catalogue (read once, then cached; arrays are read-only)."""
    package, folder, name = CATALOG_RESOURCE
    text = resources.files(package).joinpath(folder).joinpath(name).read_text(encoding="ascii")
    return _parse_catalog_csv(text)
