"""Geometry of the RViz / Foxglove markers of one pair (contract v2: 1 m per arcsec of θ).

The ellipsoid ``{θ | (θ − θ̂)ᵀ P⁻¹ (θ − θ̂) <= 1}`` is drawn as a ``SPHERE`` marker whose pose
rotates the unit sphere's axes onto P's principal axes and whose scale is the full axis lengths;
the feasible set as the triangles of its convex hull. Everything in arcsec, which the marker
reads as metres.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial import ConvexHull, QhullError

from .rotations import ARCSEC_PER_RAD, matrix_to_quat
from .types import FloatArray

#: Diameter of the estimate's marker sphere, arcsec (= m).
ESTIMATE_DIAMETER_ARCSEC: float = 0.5


def ellipsoid_marker_geometry(theta_rad: ArrayLike, p_rad2: ArrayLike
                              ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(centre_arcsec (3,), orientation_xyzw (4,), axis_lengths_arcsec (3,))`` of the ellipsoid.

    P = V diag(λ) Vᵀ (ascending λ, V a proper rotation: its last column flipped if det V < 0);
    the marker's orientation is R = V (columns = the principal axes in the ``<ref>`` frame) and
    its scale the full axis lengths 2 √λ.
    """
    theta = np.asarray(theta_rad, dtype=np.float64)
    lam, vec = np.linalg.eigh(np.asarray(p_rad2, dtype=np.float64))
    if np.linalg.det(vec) < 0:
        vec[:, 2] = -vec[:, 2]
    lengths: FloatArray = 2.0 * np.sqrt(np.maximum(lam, 0.0)) * ARCSEC_PER_RAD
    centre: FloatArray = theta * ARCSEC_PER_RAD
    return centre, matrix_to_quat(vec), lengths


def hull_triangles_arcsec(vertices_rad: ArrayLike) -> FloatArray:
    """``(T, 3, 3)`` triangles (arcsec) of the convex hull of the vertices ``(N, 3)`` (rad);
    ``(0, 3, 3)`` when the vertices span no volume (fewer than 4, or flat)."""
    v = np.asarray(vertices_rad, dtype=np.float64).reshape(-1, 3) * ARCSEC_PER_RAD
    if v.shape[0] < 4:
        return np.zeros((0, 3, 3))
    try:
        hull = ConvexHull(v)
    except (QhullError, ValueError):
        return np.zeros((0, 3, 3))
    triangles: FloatArray = v[hull.simplices]
    return triangles
