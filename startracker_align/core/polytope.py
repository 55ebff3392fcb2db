"""The exact feasible set of the misalignment θ as a convex polytope ``{θ | A θ <= b}``.

The set-membership data of one pair are half-spaces in θ (rad, ``<ref>`` frame): a strip
``|y − h θ| <= δ`` of one star pair is the two half-spaces ``h θ <= y + δ`` and
``−h θ <= −(y − δ)`` (``y = z̃ + h θ_lin`` in absolute θ, ``δ`` the noise bound plus the
linearisation remainder, see ``measurement.py``). Their intersection with the initial set is the
exact feasible set: every θ consistent with every bound. It is kept recursively as its
non-redundant facets (unit normals ``A`` ``(m, 3)``, offsets ``b`` ``(m,)``) and its vertices
``(N, 3)``:

* **initial set**: the ball ``|θ − c| <= r`` is replaced by its circumscribed polyhedron with the
  26 facet normals ``(i, j, k)/|(i, j, k)|``, ``i, j, k ∈ {−1, 0, 1}`` not all 0, each at
  distance ``r`` from ``c`` (tangent planes, so it contains the ball). Its 48 vertices all lie at
  :data:`BALL_CIRCUMRADIUS_FACTOR` ``× r`` (1.128) from ``c``; its volume is 1.045³ that of the
  ball. The first exposure's strips cut it far inside the ball, so the factor costs nothing after
  that.
* **adding half-spaces** (:meth:`FeasiblePolytope.intersect`): a vectorised prefilter discards
  every half-space satisfied by all current vertices (it cannot cut the set: a linear function is
  maximal over a polytope at a vertex); the rest clip the polytope one by one (the deepest cut
  first): vertices outside are removed, every edge from a kept to a removed vertex (two vertices
  are adjacent iff they share two facets) gives a new vertex, computed as the intersection of the
  new plane with the edge's two facet planes (a 3 × 3 solve, so no rounding accumulates over
  generations of vertices). A half-space that leaves no vertex strictly inside empties the set
  (:class:`EmptySetError`; the polytope is left unchanged, the caller applies its outlier rule).
* **pruning**: a facet with fewer than 3 vertices on it (within :data:`INCIDENCE_RTOL`) is
  redundant and dropped, identical planes are merged. The face counts are checked by Euler's
  formula ``V − E + F = 2``; when it fails (a degeneracy the tolerance classified wrongly), the
  vertices are enumerated again by Qhull (``scipy.spatial.HalfspaceIntersection``, interior point
  the vertex centroid, or the Chebyshev centre by an LP if that is not strictly inside).
* **bounded facet count**: above :data:`MAX_FACETS` facets, the facets with the fewest vertices
  (ties: the oldest) are dropped until :data:`MAX_FACETS` remain and the vertices are enumerated
  again. Dropping a half-space only enlarges the set, so the result is an outer approximation
  that still contains every feasible θ.
* **drift** (:meth:`FeasiblePolytope.widened`): when the truth may move by at most ``d`` (rad)
  since the facets were added, every offset grows by ``d |a| = d`` (unit normals): the half-space
  ``a θ <= b + d`` holds every point within ``d`` of ``{a θ <= b}``, so the widened polytope
  contains the Minkowski sum of the set with the ball of radius ``d`` (an outer bound of it).
  Applied once per exposure with ``d = w Δt``, a facet added at ``t_a`` has been widened by
  ``w (t_now − t_a)`` in total. Facets that stop binding fall to the pruning above (aged out).

Everything is deterministic (no randomness; fixed orders; Qhull and HiGHS are deterministic on
the same input), so the same exposures give bit-identical sets.

**Compiled kernel** (``core/csrc/_polytope_c.c``, ``kernels.get("polytope_c")``): one C call does
an :meth:`FeasiblePolytope.intersect` up to its rare paths (Qhull after a failed Euler check, the
cap, the grid ``_dedupe``), and the fast path of :meth:`FeasiblePolytope.widened` and the
queries. It forms every number with the reference's operations in the reference's order
(numpy's OpenBLAS on x86-64: its fused multiply-adds included), so the sets are bit-identical to
this numpy code, which stays the reference (``test/test_kernel_polytope.py``); sets larger than
:data:`KERNEL_MAX_ROWS` take the reference.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import kernels
from .types import FloatArray

MAX_FACETS: int = 120
"""Facet cap (the paper and bounded scenarios need 9–59, see docs/benchmark.md)."""
INCIDENCE_RTOL: float = 1e-10
"""A vertex is on a facet when its slack is below this × the set's radius (plus rounding of the
absolute position, :data:`POSITION_RTOL`)."""
POSITION_RTOL: float = 1e-13
"""Rounding allowance relative to the vertices' distance from the origin."""
DETERMINANT_MIN: float = 1e-9
"""Below this ``|det|`` of the three unit normals, a new vertex is interpolated on its edge."""
KERNEL_MAX_ROWS: int = 192
"""The compiled kernel reproduces numpy's (OpenBLAS's) rounding of the ``(n, 3) @ (3, N)``
products for 2 to this many vertices (the prefilter, :meth:`FeasiblePolytope.support_range`) and
up to this many facets plus half-spaces (the incidence): measured on x86-64; above it, OpenBLAS
splits the product into blocks whose 4-row edges round the first two terms unfused, so larger
sets take the numpy reference (the paper scenario: at most 52 facets + 100 half-spaces and 100
vertices)."""


def preload_rare_paths() -> None:
    """Import now what the rare paths import on first use: Qhull (``scipy.spatial``, the vertex
    enumeration) and the Chebyshev-centre LP (``scipy.optimize``), ~0.3 s together.

    Offline runs leave them lazy (a bag that never needs them does not pay); a long-running
    process — the alignment node — calls this at start-up, so that no exposure pays the import.
    """
    import scipy.optimize  # noqa: F401
    import scipy.spatial  # noqa: F401


def _ball_normals() -> FloatArray:
    d = np.array([v for v in itertools.product((-1.0, 0.0, 1.0), repeat=3) if any(v)])
    normals: FloatArray = d / np.linalg.norm(d, axis=1, keepdims=True)
    return normals


BALL_NORMALS: FloatArray = _ball_normals()
"""``(26, 3)`` facet normals of the circumscribed polyhedron of a ball."""
BALL_CIRCUMRADIUS_FACTOR: float = 1.1280928107595818
"""Distance of every vertex of that polyhedron from the centre, per unit radius."""


class EmptySetError(ValueError):
    """The half-spaces leave nothing of the set: the data contradict the bounds."""


VertexSource = tuple[FloatArray, NDArray[np.intp]]
"""Provenance of a polytope's vertices: ``(parent, rows)`` with ``parent`` ``(N0, 3)`` the
vertex array of the polytope it was cut from (that very object) and ``rows`` ``(N,)`` for each
vertex the row of ``parent`` it is (carried over, the same bytes), ``−1`` for a new vertex."""


@dataclass(frozen=True)
class FeasiblePolytope:
    """A bounded, full-dimensional convex polytope ``{θ | A θ <= b}`` with its vertices.

    Attributes:
        normals: ``(m, 3)`` unit outward normals ``A`` (oldest first).
        offsets: ``(m,)`` offsets ``b`` (rad).
        vertices: ``(N, 3)`` vertices (rad).
        source: where the vertices came from when :meth:`intersect` clipped them out of
            another polytope (:data:`VertexSource`; the ellipsoid fit's warm start follows its
            weights by it), ``None`` after a vertex enumeration or any other construction.
    """

    normals: FloatArray
    offsets: FloatArray
    vertices: FloatArray
    source: VertexSource | None = field(default=None, compare=False, repr=False)

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def ball(cls, center_rad: FloatArray, radius_rad: float) -> "FeasiblePolytope":
        """The 26-facet polyhedron circumscribed about the ball ``|θ − c| <= r``."""
        c = np.asarray(center_rad, dtype=np.float64).reshape(3)
        if not radius_rad > 0.0:
            raise ValueError(f"Expected a radius > 0 rad, got {radius_rad!r}.")
        return cls._from_halfspaces(BALL_NORMALS.copy(), BALL_NORMALS @ c + radius_rad, c)

    @classmethod
    def around_ellipsoid(cls, center_rad: FloatArray, shape_rad2: FloatArray
                         ) -> "FeasiblePolytope":
        """The 26 tangent planes of ``E(c, P)``: ``a θ <= a c + sqrt(a P aᵀ)`` (contains E)."""
        c = np.asarray(center_rad, dtype=np.float64).reshape(3)
        p = np.asarray(shape_rad2, dtype=np.float64)
        support = np.sqrt(np.einsum("ij,jk,ik->i", BALL_NORMALS, p, BALL_NORMALS))
        return cls._from_halfspaces(BALL_NORMALS.copy(), BALL_NORMALS @ c + support, c)

    @classmethod
    def _from_halfspaces(cls, normals: FloatArray, offsets: FloatArray,
                         interior: FloatArray | None) -> "FeasiblePolytope":
        v = _enumerate(normals, offsets, interior)
        return cls(*_prune(normals, offsets, v))

    # -- queries --------------------------------------------------------------------------
    @property
    def facet_count(self) -> int:
        """Number of facets ``m``."""
        return int(self.offsets.shape[0])

    def centroid(self) -> FloatArray:
        """``(3,)`` mean of the vertices (inside the set)."""
        _c = kernels.get("polytope_c")
        if _c is not None:
            out = np.empty(3)
            _c.centroid(_contiguous(self.vertices), out)
            return out
        return np.asarray(self.vertices.mean(axis=0), dtype=np.float64)

    def radius_about(self, point_rad: FloatArray) -> float:
        """``max_θ |θ − point|`` over the set (attained at a vertex), rad."""
        _c = kernels.get("polytope_c")
        if _c is not None:
            return float(_c.radius_about(_contiguous(self.vertices),
                                         _contiguous(point_rad).reshape(3)))
        d = self.vertices - np.asarray(point_rad, dtype=np.float64)
        return float(np.sqrt(np.max(np.einsum("ij,ij->i", d, d))))

    def support_range(self, rows: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(min, max)`` ``(n,)`` of ``h θ`` over the set for each row ``h`` of ``(n, 3)``."""
        _c = kernels.get("polytope_c")
        if _c is not None and 2 <= self.vertices.shape[0] <= KERNEL_MAX_ROWS:
            h = _contiguous(rows).reshape(-1, 3)
            lo, hi = np.empty(h.shape[0]), np.empty(h.shape[0])
            _c.support_range(h, _contiguous(self.vertices), lo, hi)
            return lo, hi
        hv = np.asarray(rows, dtype=np.float64) @ self.vertices.T
        return hv.min(axis=1), hv.max(axis=1)

    def contains(self, point_rad: FloatArray, tol_rad: float = 0.0) -> bool:
        """Whether ``A θ <= b + tol`` holds."""
        x = np.asarray(point_rad, dtype=np.float64)
        return bool(np.all(self.normals @ x <= self.offsets + tol_rad))

    # -- updates ----------------------------------------------------------------------------
    def widened(self, distance_rad: float) -> "FeasiblePolytope":
        """Every offset grown by ``distance`` (outer bound of the set ⊕ ball(distance)).

        Fast path: when every vertex is on exactly three facets, each moves to the solution of
        its three widened planes; if every moved vertex still satisfies every facet, no edge has
        collapsed, the vertex–facet structure is unchanged and these are the new vertices.
        Otherwise (or for a degenerate vertex) Qhull enumerates them again.
        """
        if not distance_rad > 0.0:
            return self
        _c = kernels.get("polytope_c")
        if _c is not None and 2 <= self.vertices.shape[0] and self.facet_count <= KERNEL_MAX_ROWS:
            b, v = np.empty(self.facet_count), np.empty(self.vertices.shape)
            fast = _c.widened(_contiguous(self.normals), _contiguous(self.offsets),
                              _contiguous(self.vertices), float(distance_rad), b, v)
            if fast == 1:
                return FeasiblePolytope(self.normals, b, v)
            if fast == 0:
                v = _enumerate(self.normals, b, self.centroid())
                return FeasiblePolytope(*_prune(self.normals, b, v))
        offsets = self.offsets + distance_rad
        tol = _tolerance(self.vertices)
        inc = _incidence(self.normals, self.offsets, self.vertices, tol)
        if np.all(inc.sum(axis=1) == 3):
            cols = np.nonzero(inc)[1].reshape(-1, 3)                 # 3 facets per vertex
            mat = self.normals[cols]                                 # (N, 3, 3)
            v = np.asarray(np.linalg.solve(mat, offsets[cols][:, :, None])[:, :, 0], np.float64)
            if np.all(v @ self.normals.T - offsets <= tol):
                return FeasiblePolytope(self.normals, offsets, v)
        v = _enumerate(self.normals, offsets, self.centroid())
        return FeasiblePolytope(*_prune(self.normals, offsets, v))

    def intersect(self, normals: FloatArray, offsets: FloatArray,
                  max_facets: int = MAX_FACETS) -> "FeasiblePolytope":
        """The set ∩ ``{θ | a_i θ <= b_i}`` (rows ``(n, 3)``, any norm but non-zero).

        Raises :class:`EmptySetError` when nothing is left (``self`` is unchanged).
        The compiled kernel (``_polytope_c``, when built) does the clipping, pruning and Euler
        check in one call with the reference's arithmetic; the rare Qhull, cap and grid paths
        stay the numpy code below.
        """
        _c = kernels.get("polytope_c")
        if _c is not None and 2 <= self.vertices.shape[0] <= KERNEL_MAX_ROWS:
            return self._intersect_compiled(_c, normals, offsets, max_facets)
        return self._intersect_reference(normals, offsets, max_facets)

    def _intersect_reference(self, normals: FloatArray, offsets: FloatArray,
                             max_facets: int) -> "FeasiblePolytope":
        """:meth:`intersect` in numpy (the reference of the compiled kernel)."""
        a = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        beta = np.asarray(offsets, dtype=np.float64).reshape(-1)
        norm = np.linalg.norm(a, axis=1)
        ok = norm > 0.0
        a, beta = a[ok] / norm[ok, None], beta[ok] / norm[ok]
        depth = (a @ self.vertices.T).max(axis=1) - beta        # > 0: cuts a vertex off
        tol = _tolerance(self.vertices)
        cut = np.flatnonzero(depth > tol)
        if cut.size == 0:
            return self
        order = cut[np.argsort(-depth[cut], kind="stable")]      # deepest first
        big_a, big_b, v = self.normals, self.offsets, self.vertices
        rows = np.arange(len(v))                                 # provenance: row in self
        for i in order.tolist():
            big_a, big_b, v, src = _clip(big_a, big_b, v, a[i], float(beta[i]), tol)
            rows = np.concatenate([rows[src[src >= 0]], src[src < 0]])
        source: VertexSource | None = (self.vertices, rows)
        big_a, big_b, v, inc = _prune_with_incidence(big_a, big_b, v)
        return _finish(big_a, big_b, v, source, _euler_ok(big_a, big_b, v, inc), max_facets)

    def _intersect_compiled(self, _c: Any, normals: FloatArray, offsets: FloatArray,
                            max_facets: int) -> "FeasiblePolytope":
        """:meth:`intersect` by the compiled kernel; its status says which path follows."""
        rows = _contiguous(normals).reshape(-1, 3)
        beta = _contiguous(offsets).reshape(-1)
        if beta.shape[0] != rows.shape[0]:
            raise ValueError(f"intersect: {rows.shape[0]} rows but {beta.shape[0]} offsets")
        a0, b0, v0 = _contiguous(self.normals), _contiguous(self.offsets), \
            _contiguous(self.vertices)
        cap_f = a0.shape[0] + rows.shape[0]
        if cap_f > KERNEL_MAX_ROWS:
            return self._intersect_reference(normals, offsets, max_facets)
        cap_v = 2 * cap_f + v0.shape[0] + 16        # V = 2F − 4 for a simple polytope
        while True:
            out_a, out_b, out_v = np.empty((cap_f, 3)), np.empty(cap_f), np.empty((cap_v, 3))
            out_src = np.empty(cap_v, dtype=np.intp)
            status, m, n = _c.intersect(a0, b0, v0, rows, beta, out_a, out_b, out_v, out_src)
            if status != _c.ST_CAPACITY:
                break
            cap_f, cap_v = max(cap_f, m), max(2 * cap_v, n)
        if status == _c.ST_UNCHANGED:
            return self
        if status == _c.ST_EMPTY:
            raise EmptySetError("a half-space leaves no interior point of the set")
        if status == _c.ST_REFERENCE:
            return self._intersect_reference(normals, offsets, max_facets)
        big_a, big_b, v = out_a[:m], out_b[:m], out_v[:n]
        source: VertexSource | None = (self.vertices, out_src[:n])
        return _finish(big_a, big_b, v, source, status != _c.ST_EULER_FAILED, max_facets)

    # -- persistence ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """JSON-able: facets and vertices (kept, so a reload is bit-identical)."""
        return {"normals": self.normals.tolist(), "offsets": self.offsets.tolist(),
                "vertices": self.vertices.tolist()}

    @classmethod
    def from_state_dict(cls, d: dict[str, Any]) -> "FeasiblePolytope":
        """Inverse of :meth:`state_dict`; ``ValueError`` on anything inconsistent."""
        a = np.asarray(d["normals"], dtype=np.float64)
        b = np.asarray(d["offsets"], dtype=np.float64)
        v = np.asarray(d["vertices"], dtype=np.float64)
        if a.ndim != 2 or a.shape[1:] != (3,) or b.shape != (a.shape[0],) or a.shape[0] < 4:
            raise ValueError("polytope: expected normals (m >= 4, 3) and offsets (m,)")
        if v.ndim != 2 or v.shape[1:] != (3,) or v.shape[0] < 4:
            raise ValueError("polytope: expected vertices (N >= 4, 3)")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(np.isfinite(v))):
            raise ValueError("polytope: non-finite entries")
        if np.max(np.abs(np.linalg.norm(a, axis=1) - 1.0)) > 1e-12:
            raise ValueError("polytope: normals are not unit vectors")
        if np.max(a @ v.T - b[:, None]) > 1e3 * _tolerance(v):
            raise ValueError("polytope: a vertex violates a facet")
        return cls(a, b, v)


# -- geometry kernels -------------------------------------------------------------------------
def _contiguous(x: FloatArray) -> FloatArray:
    """``x`` as a C-contiguous float64 array (no copy when it is one already)."""
    return np.ascontiguousarray(x, dtype=np.float64)


def _finish(a: FloatArray, b: FloatArray, v: FloatArray, source: VertexSource | None,
            euler_ok: bool, max_facets: int) -> FeasiblePolytope:
    """The tail of :meth:`FeasiblePolytope.intersect`, shared by the reference and the kernel:
    when the clipped vertices fail the Euler check, enumerate them again (Qhull) from their
    mean; above ``max_facets``, cap. Either rare path ends the vertex provenance."""
    if not euler_ok:
        v = _enumerate(a, b, v.mean(axis=0))
        a, b, v = _prune(a, b, v)
        source = None
    if b.shape[0] > max_facets:
        a, b, v = _cap(a, b, v, max_facets)
        source = None
    return FeasiblePolytope(a, b, v, source)


def _tolerance(v: FloatArray) -> float:
    """Slack below which a vertex counts as on a plane (rad)."""
    c = v.mean(axis=0)
    radius = float(np.sqrt(np.max(np.einsum("ij,ij->i", v - c, v - c))))
    return INCIDENCE_RTOL * radius + POSITION_RTOL * float(np.max(np.abs(v)))


def _incidence(a: FloatArray, b: FloatArray, v: FloatArray, tol: float) -> NDArray[np.bool_]:
    """``(N, m)``: vertex i on facet j."""
    return np.abs(v @ a.T - b) <= tol


def _clip(a: FloatArray, b: FloatArray, v: FloatArray, n: FloatArray, beta: float, tol: float
          ) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.intp]]:
    """Cut the polytope ``(a, b, v)`` by ``n θ <= beta`` (unit ``n``; ``tol`` the incidence
    tolerance of the set before the exposure's cuts, rad). The last item: for each vertex of
    the result the row of ``v`` it is, ``−1`` for a new one."""
    s = v @ n - beta
    out = s > tol
    if not np.any(out):
        return a, b, v, np.arange(len(v))
    inside = s < -tol
    if not np.any(inside):
        raise EmptySetError("a half-space leaves no interior point of the set")
    inc = _incidence(a, b, v, tol)
    ii, oo = np.flatnonzero(inside), np.flatnonzero(out)
    inc_f = inc.astype(np.float32)
    pi, po = np.nonzero(inc_f[ii] @ inc_f[oo].T >= 2.0)           # the edges that cross
    sh = inc[ii[pi]] & inc[oo[po]]                                # (k, m) their shared facets
    f1 = np.argmax(sh, axis=1)
    sh2 = sh.copy()
    sh2[np.arange(len(f1)), f1] = False
    f2 = np.argmax(sh2, axis=1)
    mat = np.stack([a[f1], a[f2], np.broadcast_to(n, (len(f1), 3))], axis=1)   # (k, 3, 3)
    rhs = np.column_stack([b[f1], b[f2], np.full(len(f1), beta)])
    det = np.linalg.det(mat)
    good = np.abs(det) > DETERMINANT_MIN
    new = np.empty((len(f1), 3))
    if np.any(good):
        new[good] = np.linalg.solve(mat[good], rhs[good][:, :, None])[:, :, 0]
    if not np.all(good):                                          # near-parallel planes
        u, w = v[ii[pi[~good]]], v[oo[po[~good]]]
        su, sw = s[ii[pi[~good]]], s[oo[po[~good]]]
        new[~good] = u + (su / (su - sw))[:, None] * (w - u)
    # a new vertex can only coincide with a vertex on the plane or with another new one
    on = v[~out & ~inside]
    fresh = _dedupe(np.vstack([on, new]), tol, len(on))[len(on):]
    verts = np.vstack([v[~out], fresh])
    src = np.concatenate([np.flatnonzero(~out), np.full(len(fresh), -1, dtype=np.intp)])
    return np.vstack([a, n[None, :]]), np.append(b, beta), verts, src


def _dedupe(v: FloatArray, tol: float, n_fixed: int) -> FloatArray:
    """Drop rows ``>= n_fixed`` within ``tol`` (max-norm) of an earlier row."""
    if len(v) <= max(n_fixed, 1):
        return v
    if len(v) > 64 and n_fixed == 0:
        # many points (Qhull's output): merge those on one cell of a ``tol`` grid
        _, first = np.unique(np.round(v / max(tol, 1e-300)), axis=0, return_index=True)
        return v[np.sort(first)]
    close = np.max(np.abs(v[:, None, :] - v[None, n_fixed:, :]), axis=2) <= tol   # (N, k)
    earlier = np.arange(len(v))[:, None] < (n_fixed + np.arange(len(v) - n_fixed))[None, :]
    dup = np.any(close & earlier, axis=0)
    keep = np.ones(len(v), dtype=bool)
    keep[n_fixed:] = ~dup
    return v[keep]


def _prune(a: FloatArray, b: FloatArray, v: FloatArray
           ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Drop facets with fewer than 3 vertices on them, and repeated planes."""
    a, b, v, _ = _prune_with_incidence(a, b, v)
    return a, b, v


def _prune_with_incidence(a: FloatArray, b: FloatArray, v: FloatArray
                          ) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
    """:func:`_prune`, and the ``(N, m')`` incidence of the kept facets (for
    :func:`_euler_ok`: the same tolerance, since the vertices are unchanged)."""
    tol = _tolerance(v)
    inc = _incidence(a, b, v, tol)
    keep = inc.sum(axis=0) >= 3
    # identical planes have identical vertex sets: keep the first of each (an exact key per
    # column, Σ_i inc_ij (i + 1)², equal keys then compared column by column)
    key = (np.arange(1, len(v) + 1, dtype=np.float64) ** 2) @ inc
    order = np.argsort(key, kind="stable")
    same = np.flatnonzero(key[order][1:] == key[order][:-1])
    for k in same.tolist():
        j0, j1 = sorted((int(order[k]), int(order[k + 1])))
        if np.array_equal(inc[:, j0], inc[:, j1]):
            keep[j1] = False
    # points that are not vertices (a degeneracy) are kept: inside the set, they leave its hull
    # unchanged, and Euler's check sends such a set to Qhull, which returns true vertices only
    return a[keep], b[keep], v, inc[:, keep]


def _euler_ok(a: FloatArray, b: FloatArray, v: FloatArray,
              incidence: NDArray[np.bool_] | None = None) -> bool:
    """``V − E + F = 2`` with edges = vertex pairs sharing two facets.

    For a simple polytope (every vertex on exactly 3 facets, the usual case) ``E = 3V/2`` and
    the test is ``V = 2F − 4``, without forming the edges. ``incidence``: the ``(N, m)``
    vertex–facet incidence when the caller has it (:func:`_prune_with_incidence`).
    """
    if incidence is None:
        incidence = _incidence(a, b, v, _tolerance(v))
    inc = incidence.astype(np.int32)
    degree = inc.sum(axis=1)
    if np.all(degree == 3):
        return bool(len(v) == 2 * len(b) - 4 and np.all(inc.sum(axis=0) >= 3))
    common = inc @ inc.T
    edges = int(np.count_nonzero(np.triu(common >= 2, k=1)))
    return bool(len(v) - edges + len(b) == 2 and np.all(inc.sum(axis=0) >= 3))


def _cap(a: FloatArray, b: FloatArray, v: FloatArray, max_facets: int
         ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Keep ``max_facets`` facets: drop those with the fewest vertices (ties: oldest)."""
    inc = _incidence(a, b, v, _tolerance(v))
    count = inc.sum(axis=0)
    # lexsort: last key primary — fewest vertices first, then lowest index (oldest)
    drop = np.lexsort((np.arange(len(b)), count))[: len(b) - max_facets]
    keep = np.ones(len(b), dtype=bool)
    keep[drop] = False
    a, b = a[keep], b[keep]
    verts = _enumerate(a, b, v.mean(axis=0))
    return _prune(a, b, verts)


def chebyshev_center(a: FloatArray, b: FloatArray) -> tuple[FloatArray, float]:
    """Centre and radius of the largest ball in ``{A θ <= b}`` (LP, HiGHS); radius <= 0 when
    the set has no interior."""
    from scipy.optimize import linprog  # rare path: scipy.optimize costs ~0.1-0.3 s to import

    norm = np.linalg.norm(a, axis=1)
    scale = float(np.max(np.abs(b))) or 1.0
    res = linprog(np.array([0.0, 0.0, 0.0, -1.0]), A_ub=np.column_stack([a, norm]),
                  b_ub=b / scale, bounds=[(None, None)] * 3 + [(None, None)], method="highs")
    if res.status == 2:
        return np.zeros(3), -np.inf
    if res.status != 0:
        raise EmptySetError(f"Chebyshev-centre LP failed: {res.message}")
    x = np.asarray(res.x, dtype=np.float64) * scale
    return x[:3], float(x[3])


def _enumerate(a: FloatArray, b: FloatArray, interior: FloatArray | None) -> FloatArray:
    """Vertices of ``{A θ <= b}`` by Qhull from a strictly interior point."""
    from scipy.spatial import HalfspaceIntersection, QhullError  # here: ~0.3 s to import

    tol_b = 1e-12 * float(np.max(np.abs(b)))
    if interior is None or not np.all(a @ interior - b < -tol_b):
        interior, radius = chebyshev_center(a, b)
        if not radius > 0.0:
            raise EmptySetError("the half-spaces have no interior point")
    try:
        hs = HalfspaceIntersection(np.column_stack([a, -b]), np.asarray(interior))
    except QhullError as exc:
        raise EmptySetError(f"vertex enumeration failed: {exc}") from None
    pts = np.asarray(hs.intersections, dtype=np.float64)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    return _dedupe(pts, _tolerance(pts), 0) if len(pts) else pts


LP_TOLERANCE: float = 1e-10
"""HiGHS primal/dual feasibility tolerance of the reference LPs (on the rescaled problem)."""


def exact_halfwidths(a: FloatArray, b: FloatArray, directions: FloatArray,
                     center_rad: FloatArray, scale_rad: float) -> FloatArray:
    """Reference half-widths ``(max − min)/2`` of ``u θ`` over ``{A θ <= b}`` by LP, ``(k,)``
    for each unit row ``u`` of ``directions`` (the tests' and benchmark's check).

    The LP is posed in ``x = (θ − c) / s`` with unit rows, so that HiGHS's absolute feasibility
    tolerance (:data:`LP_TOLERANCE`) is relative to the set's size ``s`` (rad) about a point
    ``c`` near it (rad).
    """
    a = np.asarray(a, dtype=np.float64)
    norm = np.linalg.norm(a, axis=1)
    a_x = a / norm[:, None]
    b_x = (np.asarray(b, dtype=np.float64) - a @ np.asarray(center_rad)) / norm / scale_rad
    from scipy.optimize import linprog  # tests' and benchmark's check only

    opts = {"primal_feasibility_tolerance": LP_TOLERANCE,
            "dual_feasibility_tolerance": LP_TOLERANCE}
    out = []
    bounds = [(None, None)] * 3
    for u in np.asarray(directions, dtype=np.float64):
        hi = linprog(-u, A_ub=a_x, b_ub=b_x, bounds=bounds, method="highs", options=opts)
        lo = linprog(u, A_ub=a_x, b_ub=b_x, bounds=bounds, method="highs", options=opts)
        if hi.status != 0 or lo.status != 0:
            raise EmptySetError(f"LP failed: {hi.message} / {lo.message}")
        out.append(0.5 * (-hi.fun - lo.fun) * scale_rad)
    return np.asarray(out, dtype=np.float64)
