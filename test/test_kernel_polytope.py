"""The compiled kernel of the feasible set (core/csrc/_polytope_c.c) against its numpy reference
(core/polytope.py under ``kernels.reference_only()``), in one process.

Equality here is bit for bit, not within a tolerance: the kernel forms every floating-point
result by the reference's operations in the reference's order (OpenBLAS's rounding of the 3-term
dot products, of the 3 × 3 ``solve`` and ``det``; see the C file's header), and the estimators'
warm start follows vertex rows by the intersection's provenance (``FeasiblePolytope.source``,
checked here to name rows of the same bytes) or matches rows by their bytes
(``estimators._match_weights``). The discrete outcomes (the set returned unchanged,
``EmptySetError``, the facet and vertex counts and orders, the provenance, the Qhull and cap
paths) must then be the same too, and are checked as such.
"""

import contextlib
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from startracker_align.benchmarks.common import assumed_noise
from startracker_align.core import kernels
from startracker_align.core import polytope as poly_mod
from startracker_align.core.estimators import ExposureContext, FeasibleSetFilter, _measurements
from startracker_align.core.polytope import EmptySetError, FeasiblePolytope
from startracker_align.core.rotations import ARCSEC_PER_RAD
from startracker_align.core.simulator import load_scenario

AS = 1.0 / ARCSEC_PER_RAD
_C = kernels.get("polytope_c")
needs_kernel = pytest.mark.skipif(_C is None, reason="polytope_c not built")


def _outcome(poly, rows, offsets, max_facets=poly_mod.MAX_FACETS):
    """``("same" | "new" | "empty", result)`` of ``poly.intersect``."""
    try:
        out = poly.intersect(rows, offsets, max_facets)
    except EmptySetError:
        return "empty", None
    return ("same" if out is poly else "new"), out


def _assert_identical(ref, com):
    """Same facets and vertices, row by row, byte for byte; the same vertex provenance."""
    for name in ("normals", "offsets", "vertices"):
        r, c = getattr(ref, name), getattr(com, name)
        assert r.shape == c.shape, name
        assert r.tobytes() == c.tobytes(), name
    assert (ref.source is None) == (com.source is None)
    if ref.source is not None:
        assert ref.source[0].tobytes() == com.source[0].tobytes()
        assert np.array_equal(ref.source[1], com.source[1])


def _assert_source_true(parent, out):
    """``out.source`` says of each vertex of ``out`` the row of ``parent`` it is: those rows
    hold the same bytes, and a vertex marked new (−1) is no row of ``parent``."""
    assert out.source is not None and out.source[0] is parent.vertices
    rows = out.source[1]
    assert rows.shape == (len(out.vertices),)
    old = rows >= 0
    assert out.vertices[old].tobytes() == parent.vertices[rows[old]].tobytes()
    parent_keys = {r.tobytes() for r in parent.vertices}
    assert not any(r.tobytes() in parent_keys for r in out.vertices[~old])
    assert len(np.unique(rows[old])) == np.count_nonzero(old)


def _both(poly, rows, offsets, max_facets=poly_mod.MAX_FACETS):
    """Reference and compiled outcome of one intersect; asserts they are identical."""
    with kernels.reference_only():
        kind_r, ref = _outcome(poly, rows, offsets, max_facets)
    kind_c, com = _outcome(poly, rows, offsets, max_facets)
    assert kind_c == kind_r
    if kind_r == "new":
        _assert_identical(ref, com)
        if ref.source is not None:
            _assert_source_true(poly, ref)
    return kind_r, ref


def test_compiled_kernel_is_active():
    assert kernels.get("polytope_c") is not None
    assert kernels.status()["polytope_c"] == "compiled"


@needs_kernel
def test_kernel_constants_equal_the_reference_constants():
    assert _C.INCIDENCE_RTOL == poly_mod.INCIDENCE_RTOL
    assert _C.POSITION_RTOL == poly_mod.POSITION_RTOL
    assert _C.DETERMINANT_MIN == poly_mod.DETERMINANT_MIN
    assert _C.DEDUPE_GRID_MIN == 64          # the literal of polytope._dedupe


# -- the arithmetic primitives -------------------------------------------------------------------
@needs_kernel
@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(-8.0, 2.0))
def test_solve3_and_det3_equal_numpy_bit_for_bit(seed, log_scale):
    rng = np.random.default_rng(seed)
    mats = rng.normal(size=(500, 3, 3))
    mats /= np.linalg.norm(mats, axis=2, keepdims=True)          # unit rows, as in _clip
    mats[::5, 1] = mats[::5, 0] + 1e-9 * rng.normal(size=(100, 3))  # near-parallel pairs
    rhs = rng.normal(size=(500, 3)) * 10.0 ** log_scale
    x, det = np.empty((500, 3)), np.empty(500)
    _C.solve3(mats, rhs, x, det)
    assert det.tobytes() == np.linalg.det(mats).tobytes()
    assert x.tobytes() == np.linalg.solve(mats, rhs[:, :, None])[:, :, 0].tobytes()


@needs_kernel
@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(4, 300), st.floats(-7.0, -2.0))
def test_queries_equal_the_reference_bit_for_bit(seed, n, log_size):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3)) * 10.0 ** log_size + rng.normal(size=3) * 1e-4
    poly = FeasiblePolytope(np.eye(3), np.zeros(3), v)
    rows = rng.normal(size=(int(rng.integers(1, 120)), 3))
    point = rng.normal(size=3) * 1e-4
    with kernels.reference_only():
        ref = (poly.centroid(), poly.radius_about(point), poly.support_range(rows),
               poly_mod._tolerance(v))
    assert poly.centroid().tobytes() == ref[0].tobytes()
    assert poly.radius_about(point) == ref[1]
    lo, hi = poly.support_range(rows)
    assert lo.tobytes() == ref[2][0].tobytes() and hi.tobytes() == ref[2][1].tobytes()
    assert _C.tolerance(v) == ref[3]


# -- intersect on random polytopes and strips ----------------------------------------------------
def _strips(rng, theta, n_pairs, width):
    """``|y − h θ| <= δ`` of random pairs around ``theta`` as ``(2n, 3)`` rows and offsets."""
    h = rng.normal(size=(n_pairs, 3)) * rng.uniform(0.2, 3.0, size=(n_pairs, 1))
    delta = width * rng.uniform(0.3, 1.0, size=n_pairs)
    y = h @ theta + delta * rng.uniform(-0.95, 0.95, size=n_pairs) * np.linalg.norm(h, axis=1)
    d = delta * np.linalg.norm(h, axis=1)
    return np.vstack([h, -h]), np.concatenate([y + d, d - y])


def _special_cut(rng, poly, kind):
    """A half-space that takes one of the rare paths of ``_clip``."""
    v, a = poly.vertices, poly.normals
    if kind == "through_vertex":            # the plane holds a vertex: on-plane vertices
        n = rng.normal(size=3)
        return n[None, :], np.array([float(v[rng.integers(len(v))] @ n)])
    if kind == "near_parallel":             # |det| < DETERMINANT_MIN: interpolated vertices
        j = int(rng.integers(len(a)))
        n = a[j] + 1e-11 * rng.normal(size=3)
        depth = float(np.ptp(v @ a[j]))
        return n[None, :], np.array([poly.offsets[j] - 0.3 * depth])
    if kind == "graze":                     # a vertex just outside: nearly coincident new
        n = rng.normal(size=3)              # vertices, merged by _dedupe; often a failed
        n /= np.linalg.norm(n)              # Euler check and Qhull after the kernel
        tol = poly_mod._tolerance(v)
        return n[None, :], np.array([float(v[rng.integers(len(v))] @ n) - 1.2 * tol])
    if kind == "zero_row":                  # a zero row is dropped before anything else
        n = rng.normal(size=(2, 3))
        n[0] = 0.0
        return n, np.array([1.0, float(np.max(v @ n[1])) - 1e-9])
    # "empty": a half-space beyond the whole set
    n = rng.normal(size=3)
    return n[None, :], np.array([float(np.min(v @ n)) - 1e-6])


@needs_kernel
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.floats(-5.0, -3.0), st.floats(-3.0, -0.3),
       st.integers(1, 60), st.sampled_from([poly_mod.MAX_FACETS, 40, 24]))
def test_intersect_random_sequences_identical(seed, log_radius, log_width, n_pairs,
                                              max_facets):
    rng = np.random.default_rng(seed)
    radius = 10.0 ** log_radius
    center = rng.normal(size=3) * 1e-4
    theta = center + rng.normal(size=3) * 0.3 * radius
    poly = FeasiblePolytope.ball(center, radius)
    # strips, with a rare-path cut every third step and an emptying half-space last
    plan = ["strips", "strips", "through_vertex", "strips", "strips", "graze", "strips",
            "strips", "near_parallel", "strips", "zero_row", "empty"]
    kinds = []
    for kind in plan:
        if kind == "strips":
            rows, offsets = _strips(rng, theta, n_pairs, 10.0 ** log_width * radius)
        else:
            rows, offsets = _special_cut(rng, poly, kind)
        outcome, out = _both(poly, rows, offsets, max_facets)
        kinds.append(outcome)
        if outcome == "new":
            poly = out
    assert kinds[-1] == "empty"


@needs_kernel
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.integers(2, 40), st.floats(-4.0, 0.5))
def test_widened_identical(seed, n_pairs, log_relative_distance):
    """Drift: the fast path (every vertex moved on its three planes) and, for large distances
    that collapse edges, the Qhull path, both identical to the reference."""
    rng = np.random.default_rng(seed)
    radius = 1e-3
    theta = rng.normal(size=3) * 1e-4
    poly = FeasiblePolytope.ball(np.zeros(3), radius)
    poly = poly.intersect(*_strips(rng, theta, n_pairs, 3e-5))
    distance = 10.0 ** log_relative_distance * poly.radius_about(poly.centroid())
    for _ in range(3):
        with kernels.reference_only():
            ref = poly.widened(distance)
        com = poly.widened(distance)
        _assert_identical(ref, com)
        assert com.normals is poly.normals or com.normals.tobytes() == ref.normals.tobytes()
        poly = ref.intersect(*_strips(rng, theta, n_pairs, 3e-5))


def _status(poly, rows, offsets):
    """The kernel's own status for ``poly ∩ {rows θ <= offsets}``."""
    cap_f = poly.facet_count + len(offsets)
    cap_v = 2 * cap_f + len(poly.vertices) + 16
    return _C.intersect(poly.normals, poly.offsets, poly.vertices,
                        np.ascontiguousarray(rows, dtype=np.float64),
                        np.ascontiguousarray(offsets, dtype=np.float64),
                        np.empty((cap_f, 3)), np.empty(cap_f), np.empty((cap_v, 3)))[0]


@needs_kernel
def test_intersect_rare_paths_are_taken_and_identical():
    """Deterministic cases of each rare path (the kernel's status checked directly), each
    identical to the reference."""
    rng = np.random.default_rng(7)
    poly = FeasiblePolytope.ball(np.zeros(3), 1e-3)
    # a plane through vertices of the 26-facet polyhedron: on-plane vertices
    rows, offsets = np.array([[1.0, 0.0, 0.0]]), np.array([0.0])
    assert _status(poly, rows, offsets) == _C.ST_DONE
    assert _both(poly, rows, offsets)[0] == "new"
    # a cut parallel to a facet up to 1e-11: interpolated new vertices (|det| < 1e-9)
    n = poly.normals[4] + 1e-11 * rng.normal(size=3)
    kind, out = _both(poly, n[None, :], np.array([poly.offsets[4] - 2e-4]))
    assert kind == "new"
    # a half-space θ_z >= max θ_z that only touches the set: no interior point left
    rows, offsets = np.array([[0.0, 0.0, -1.0]]), np.array([-float(np.max(out.vertices[:, 2]))])
    assert _status(out, rows, offsets) == _C.ST_EMPTY
    assert _both(out, rows, offsets)[0] == "empty"
    # a vertex just outside the plane: merged new vertices, a failed Euler check, Qhull
    theta = rng.normal(size=3) * 1e-4
    rows, offsets = _strips(rng, theta, 10, 2e-5)
    kind, small = _both(poly, rows, offsets)
    failed = 0
    for k in range(len(small.vertices)):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        rows = n[None, :]
        offsets = np.array([small.vertices[k] @ n - 1.01 * poly_mod._tolerance(small.vertices)])
        failed += _status(small, rows, offsets) == _C.ST_EULER_FAILED
        _both(small, rows, offsets)
    assert failed > 0
    # 80 crossing edges and no vertex on the plane: the grid _dedupe, left to the reference
    phi = np.arange(80) * 2.0 * math.pi / 80
    side = np.column_stack([np.cos(phi), np.sin(phi), np.zeros(80)])
    rows = np.vstack([side, [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
    kind, cylinder = _both(poly, rows, np.concatenate([np.full(80, 5e-4), [4e-4, 4e-4]]))
    rows, offsets = np.array([[0.01, 0.02, 1.0]]), np.array([1e-4])
    assert _status(cylinder, rows, offsets) == _C.ST_REFERENCE
    assert _both(cylinder, rows, offsets)[0] == "new"
    # the facet cap: 100 tangent planes of a sphere, capped to 24 facets (then Qhull)
    u = rng.normal(size=(100, 3))
    rows, offsets = u / np.linalg.norm(u, axis=1, keepdims=True), np.full(100, 5e-4)
    kind, capped = _both(poly, rows, offsets, max_facets=24)
    assert kind == "new" and capped.facet_count <= 24
    # nothing cuts: the set itself is returned (the estimators test `is`)
    assert _status(capped, rows, offsets + 1.0) == _C.ST_UNCHANGED
    kind, same = _both(capped, rows, offsets + 1.0)
    assert kind == "same" and same is capped


@needs_kernel
def test_kernel_reports_small_outputs_and_bad_shapes():
    poly = FeasiblePolytope.ball(np.zeros(3), 1e-3)
    rows, offsets = np.array([[1.0, 0.2, 0.1]]), np.array([1e-4])
    a0, b0, v0 = poly.normals, poly.offsets, poly.vertices
    status, m, n = _C.intersect(a0, b0, v0, rows, offsets, np.empty((27, 3)), np.empty(27),
                                np.empty((2, 3)))
    assert status == _C.ST_CAPACITY and n > 2 and m == 27
    status, m2, n2 = _C.intersect(a0, b0, v0, rows, offsets, np.empty((27, 3)), np.empty(27),
                                  np.empty((n, 3)))
    assert status == _C.ST_DONE and n2 == n and m2 <= m
    with pytest.raises(ValueError):
        _C.intersect(a0, b0[:-1], v0, rows, offsets, np.empty((27, 3)), np.empty(27),
                     np.empty((n, 3)))
    with pytest.raises(ValueError):
        _C.intersect(a0, b0, v0, rows, offsets[:0], np.empty((27, 3)), np.empty(27),
                     np.empty((n, 3)))
    with pytest.raises(ValueError):
        poly.intersect(rows, np.zeros(2))


# -- the real sequence: the paper scenario's strips ----------------------------------------------
def _paper_contexts(n, seed=1):
    scn = load_scenario("paper", overrides={"seed": seed})
    s1, s2 = scn.simulator("st1"), scn.simulator("st2")
    noise = (assumed_noise(scn.tracker("st1")), assumed_noise(scn.tracker("st2")))
    q_nom = scn.nominal_relative_attitude_xyzw("st1", "st2")
    return [ExposureContext(s1.exposure(k), s2.exposure(k), q_nom, noise[0], noise[1], "all",
                            0.1 if k else 0.0) for k in range(n)]


@needs_kernel
@pytest.mark.parametrize("seed, rate_arcsec_s", [(1, 0.0), (2, 0.0), (3, 0.05)])
def test_paper_scenario_feasible_set_identical_every_exposure(seed, rate_arcsec_s):
    """The hybrid's feasible-set filter over 300 paper exposures (50 pairs each), the
    measurements linearised at the reference set's centroid and fed to both filters; with a
    drift bound, every exposure also widens the set (10 Hz)."""
    radius = math.radians(30.0 / 60.0)
    ref = FeasibleSetFilter(radius, rate_arcsec_s * AS)
    com = FeasibleSetFilter(radius, rate_arcsec_s * AS)
    changed = 0
    for k, ctx in enumerate(_paper_contexts(300, seed)):
        with kernels.reference_only():
            ref.predict(0.1 if k else 0.0)
            meas = _measurements(ctx, ref.polytope.centroid())
            a_ref = ref.assimilate(meas)
        com.predict(0.1 if k else 0.0)
        a_com = com.assimilate(meas)
        _assert_identical(ref.polytope, com.polytope)
        assert a_com.changed == a_ref.changed
        assert np.array_equal(a_com.keep, a_ref.keep)
        assert a_com.report == a_ref.report
        changed += a_ref.changed
    assert changed > 30                     # the set kept shrinking, not just the first cuts


def _provenance_run(seed, n_pairs, use):
    """Four strip cuts of a ball; every result's provenance checked (``_assert_source_true``).
    Returns how many results carried provenance, kept old vertices, made new ones."""
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=3) * 1e-4
    poly = FeasiblePolytope.ball(np.zeros(3), 1e-3)
    assert poly.source is None                          # enumerated, not clipped
    counts = [0, 0, 0]
    for _ in range(4):
        with use():
            out = poly.intersect(*_strips(rng, theta, n_pairs, 3e-5))
        if out is poly:
            continue
        if out.source is not None:
            _assert_source_true(poly, out)
            counts[0] += 1
            counts[1] += bool(np.any(out.source[1] >= 0))
            counts[2] += bool(np.any(out.source[1] < 0))
        poly = out
    return counts


@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.integers(1, 40))
def test_intersect_reports_which_vertices_it_carried_over(seed, n_pairs):
    """Provenance (``FeasiblePolytope.source``), reference and compiled alike: each clipped
    result's rows point at the vertices of the set it was cut from (same bytes), the new
    vertices are marked −1, and the two backends give the same rows (``_both``)."""
    _provenance_run(seed, n_pairs, kernels.reference_only)
    if _C is not None:
        _provenance_run(seed, n_pairs, contextlib.nullcontext)


def test_intersect_provenance_is_reported_on_typical_cuts():
    """On 20 fixed sequences of four 10-pair strip cuts of a ball, the clipped results carry
    provenance (a Qhull or cap path result has none: ``source`` is None), with new vertices,
    and with kept ones after the first cut (which cuts away every vertex of the ball; observed
    80 results, 50 keeping old vertices, 80 with new ones)."""
    totals = np.zeros(3, dtype=int)
    for seed in range(20):
        totals += _provenance_run(seed, 10, contextlib.nullcontext)
    assert totals[0] >= 70 and totals[1] >= 40 and totals[2] >= 70
