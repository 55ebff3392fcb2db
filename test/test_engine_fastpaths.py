"""The engine's per-exposure fast paths (issue 11) give the verdicts and the bits of the plain
numpy forms they replace; the checks the feed skips are proven by its adapters."""

import math

import numpy as np
from hypothesis import given, settings, strategies as st

from msg_adapters.batch import NORM_MARGIN, pointcloud2_batch
from msg_adapters.star_cloud import STAR_UNIT_TOLERANCE, stars_to_pointcloud2
from startracker_align import feed
from startracker_align.core import ellipsoid
from startracker_align.core.ellipsoid import (SYMMETRY_RTOL, is_spd, semi_axes_rad,
                                              semi_axes_rad_many, symmetrize)
from startracker_align.core.engine import PairUpdate, _star_problem, fill_semi_axes
from startracker_align.core.reasons import DropReason
from startracker_align.core.rotations import ARCSEC_PER_RAD, validate_unit_quat
from startracker_align.core.types import UNIT_VECTOR_TOLERANCE, StarFrame


# -- the plain numpy forms (the code before issue 11), the references ------------------------
def _is_spd_reference(p):
    a = np.asarray(p, dtype=np.float64)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        return False
    scale = float(np.max(np.abs(a)))
    if scale == 0.0 or np.max(np.abs(a - a.T)) > SYMMETRY_RTOL * scale:
        return False
    try:
        np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        return False
    return True


def _semi_axes_reference(p):
    lam = np.linalg.eigvalsh(symmetrize(np.asarray(p, dtype=np.float64)))
    return np.sqrt(np.clip(lam, 0.0, None))


def _unit_quat_ok_reference(q, tol=1e-6):
    a = np.asarray(q, dtype=np.float64)
    return bool(np.all(np.isfinite(a))) and not abs(float(np.linalg.norm(a)) - 1.0) > tol


def _star_problem_reference(stars, max_stars):
    if stars.count > max_stars:
        return DropReason.TOO_MANY_STARS
    if stars.count == 0:
        return None
    v = np.concatenate([stars.measured_unit, stars.catalog_unit])
    if not np.isfinite(v).all():
        return DropReason.NON_FINITE_VALUE
    if np.abs(np.einsum("ij,ij->i", v, v) - 1.0).max() > 2 * UNIT_VECTOR_TOLERANCE:
        return DropReason.NON_UNIT_VECTOR
    ids = stars.star_id[stars.star_id != 0].tolist()
    if len(set(ids)) != len(ids):
        return DropReason.DUPLICATE_STAR_ID
    return None


# -- generators ------------------------------------------------------------------------
def _matrix(seed, kind):
    """A (3, 3) matrix of one family: SPD of any conditioning down to singular, indefinite,
    slightly or grossly asymmetric, with a NaN/Inf, zero, with ±0 off-diagonal pairs."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    lam = 10.0 ** rng.uniform(-14, -2, 3)
    if kind == "near_singular":
        lam[0] = lam[2] * 10.0 ** rng.uniform(-18, -1)
    elif kind == "indefinite":
        lam[0] = -lam[0] * 10.0 ** rng.uniform(-18, 0)
    p = symmetrize((q * lam) @ q.T)
    if kind == "asymmetric":
        p[0, 1] += p[0, 0] * 10.0 ** rng.uniform(-12, -6)
    elif kind == "non_finite":
        p[rng.integers(3), rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf])
    elif kind == "zero":
        p[:] = 0.0
    elif kind == "signed_zeros":
        p = np.diag(lam)
        p[0, 1], p[1, 0] = 0.0, -0.0
    return p


KINDS = ["spd", "near_singular", "indefinite", "asymmetric", "non_finite", "zero",
         "signed_zeros"]


@settings(max_examples=400, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.sampled_from(KINDS))
def test_is_spd_same_verdict_as_numpy_form(seed, kind):
    p = _matrix(seed, kind)
    assert is_spd(p) == _is_spd_reference(p)


@settings(max_examples=400, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["spd", "near_singular", "indefinite"]))
def test_plain_float_cholesky_claims_success_only_when_lapack_succeeds(seed, kind):
    p = _matrix(seed, kind)
    if ellipsoid._cholesky_certain(p.ravel().tolist()):
        np.linalg.cholesky(p)           # raises LinAlgError if the claim were wrong


def test_plain_float_cholesky_takes_the_usual_p():
    """The fast verdict is the one used for a well-conditioned P (else it saves nothing)."""
    p = np.diag([4e-10, 2e-10, 1e-10]) + 1e-11
    assert ellipsoid._cholesky_certain(p.ravel().tolist())


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.sampled_from(KINDS))
def test_semi_axes_bit_identical_to_numpy_form(seed, kind):
    p = _matrix(seed, kind)
    if kind == "non_finite":
        return                           # eigvalsh refuses it either way
    want = _semi_axes_reference(p)
    got = semi_axes_rad(p)
    assert got.tobytes() == want.tobytes()


def test_semi_axes_many_bit_identical_to_one_by_one():
    ps = [_matrix(s, k) for s in range(60) for k in ("spd", "near_singular", "indefinite",
                                                     "asymmetric", "signed_zeros")]
    many = semi_axes_rad_many(ps)
    assert many.shape == (len(ps), 3)
    for p, row in zip(ps, many):
        assert row.tobytes() == _semi_axes_reference(p).tobytes()
    assert semi_axes_rad_many([]).shape == (0, 3)


def _update(p):
    z = np.zeros(3)
    return PairUpdate("st2", "st1", 0, np.array([0, 0, 0, 1.0]), np.array([0, 0, 0, 1.0]), z,
                      p, 1, 1, 0, 0, True, 0, True)


def test_lazy_semi_axes_equal_the_bulk_fill():
    ps = [_matrix(s, "spd") for s in range(20)]
    lazy = [_update(p) for p in ps]
    bulk = [_update(p) for p in ps]
    _ = bulk[3].semi_axes_arcsec          # one already read: kept, not recomputed
    fill_semi_axes(bulk)
    for p, a, b in zip(ps, lazy, bulk):
        want = (_semi_axes_reference(p) * ARCSEC_PER_RAD).tobytes()
        assert a.semi_axes_arcsec.tobytes() == want
        assert b.semi_axes_arcsec.tobytes() == want


@settings(max_examples=400, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1),
       st.sampled_from([0.0, 1e-7, 1e-6 - 1e-15, 1e-6, 1e-6 + 1e-15, 1e-3, np.nan, np.inf]),
       st.booleans())
def test_validate_unit_quat_same_verdict_as_numpy_norm(seed, excess, strided):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q = q / np.linalg.norm(q) * (1.0 + excess * rng.choice([-1.0, 1.0]))
    if strided:
        q = np.repeat(q, 2)[::2]          # a non-contiguous view
    try:
        validate_unit_quat(q)
        ok = True
    except ValueError:
        ok = False
    assert ok == _unit_quat_ok_reference(q)


def _frame(seed, kind, m=8):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(2 * m, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    ids = rng.choice(np.arange(1, 5000), m, replace=False).astype(np.uint32)
    i = rng.integers(2 * m)
    if kind == "nan":
        v[i, rng.integers(3)] = np.nan
    elif kind == "inf":
        v[i, rng.integers(3)] = -np.inf
    elif kind == "huge":
        v[i] = 1e200
    elif kind == "non_unit":
        v[i] *= 1.0 + rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-7, -5)
    elif kind == "duplicate":
        ids[1] = ids[0]
    elif kind == "zero_ids":
        ids[:3] = 0
    return StarFrame(v[:m], v[m:], ids)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1),
       st.sampled_from(["ok", "nan", "inf", "huge", "non_unit", "duplicate", "zero_ids"]),
       st.sampled_from([4, 8, 64]))
def test_star_problem_same_reason_as_numpy_form(seed, kind, max_stars):
    stars = _frame(seed, kind)
    assert _star_problem(stars, max_stars) == _star_problem_reference(stars, max_stars)


def test_star_frame_keeps_arrays_of_its_types_and_converts_others():
    rng = np.random.default_rng(3)
    m, c = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    ids, mag = np.arange(1, 6, dtype=np.uint32), np.ones(5, np.float32)
    fast = StarFrame(m, c, ids, mag)
    slow = StarFrame(m.tolist(), c.ravel(), ids.astype(np.int64), mag.tolist())
    for name in ("measured_unit", "catalog_unit", "star_id", "magnitude"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    assert StarFrame(m.ravel(), c.ravel()).measured_unit.shape == (5, 3)
    assert np.isnan(StarFrame(m, c).magnitude).all()


def test_feed_skips_only_what_its_adapters_prove():
    assert feed._ADAPTERS_PROVE_QUATERNION
    assert feed._BATCH_PROVES_STARS
    # the bound the proof uses is the batch's acceptance bound
    assert math.isclose(feed._STAR_NORM_BOUND, STAR_UNIT_TOLERANCE - NORM_MARGIN, rel_tol=1e-8)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.floats(-1.0, 1.0))
def test_a_cloud_the_batch_accepts_passes_the_engines_star_checks(seed, frac):
    """Vectors with norm deviations up to the tolerance: whatever the batch adapter accepts,
    the engine's own star check would accept too (so skipping it changes no outcome)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(12, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    v[rng.integers(12)] *= 1.0 + frac * STAR_UNIT_TOLERANCE
    stars = StarFrame(v[:6], v[6:], np.arange(1, 7, dtype=np.uint32))
    msg = stars_to_pointcloud2(0, "st1", stars, unit_tolerance=1.0)
    (read,) = pointcloud2_batch([msg], expected_frame_id="st1")
    if read is not None:
        arrays = read[1]
        checked = StarFrame(arrays.measured_unit, arrays.catalog_unit, arrays.star_id,
                            arrays.magnitude)
        assert _star_problem_reference(checked, 64) is None


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.sampled_from([0.0, 1e-9, 1e-6, 1e-3, 1.0, 3.1]),
       st.booleans())
def test_rotvec_compose_canonical_bit_identical_to_the_composition(seed, angle, negative_w):
    from startracker_align.core.rotations import (quat_canonical, quat_multiply,
                                                  rotvec_compose_canonical, rotvec_to_quat)
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    theta = axis / np.linalg.norm(axis) * angle
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    if negative_w:
        q[3] = -abs(q[3])
    q_err, q_rel = rotvec_compose_canonical(theta, q)
    want_err = quat_canonical(rotvec_to_quat(theta))
    assert q_err.tobytes() == want_err.tobytes()
    assert q_rel.tobytes() == quat_canonical(quat_multiply(want_err, q)).tobytes()
