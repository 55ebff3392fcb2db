"""The compiled pair kernel (``core/csrc/_pairs_c.c``) against its numpy references.

``build`` is compared with ``measurement.build_pair_measurements`` and ``information`` with
``estimators._pair_information`` on random exposures (hypothesis, derandomised), then the whole
hybrid estimator on the paper scenario, compiled vs reference in one process
(``kernels.reference_only``).
"""

import contextlib

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from startracker_align.benchmarks.common import assumed_noise
from startracker_align.core import estimators as est
from startracker_align.core import kernels
from startracker_align.core import measurement as m
from startracker_align.core.estimators import ExposureContext, NoiseModel
from startracker_align.core.rotations import (ARCSEC_PER_RAD, quat_multiply, quat_normalize,
                                              quat_rotate, quat_to_matrix, rotvec_to_quat,
                                              unit_vectors_from_polar)
from startracker_align.core.simulator import load_scenario
from startracker_align.core.types import StarFrame, TrackerExposure

AS = 1.0 / ARCSEC_PER_RAD
EPS = float(np.finfo(np.float64).eps)
BUILD_ATOL = 1e-14
"""``build``: every output is a unit-scale quantity (unit vectors, cosines, ``h`` with
``|h| <= |J_l|``) or a difference of two of them (``z̃ = r·s − r̃·ŝ``, ``δ_l``), so the two
implementations agree to a few ulp of 1 *absolutely* (observed <= 6e-16 on 4000 random
exposures); a relative test of ``z̃ ≈ 1e-5`` would only measure that cancellation."""
INFO_CONDITION_FACTOR = 10.0
"""``information``: tolerance ``INFO_CONDITION_FACTOR (u κ)²`` (see the test's docstring)."""

_c = kernels.get("pairs_c")
needs_kernel = pytest.mark.skipif(_c is None, reason="pairs_c is not built")


def test_pairs_kernel_is_compiled_in_this_install():
    assert kernels.get("pairs_c") is not None
    assert kernels.status()["pairs_c"] == "compiled"


def _random_context(seed):
    """A random exposure: 1..15 stars a tracker in an 8.5°, 30° or 90° field, a random nominal
    mounting, misalignment and noise models, star errors ~ 2″, either pairing."""
    rng = np.random.default_rng(seed)
    m1, m2 = (int(k) for k in rng.integers(1, 16, size=2))
    fov = np.radians(rng.choice([8.5, 30.0, 90.0]))
    r = unit_vectors_from_polar(rng.uniform(-np.pi, np.pi, m1), rng.uniform(0.0, fov, m1))
    s = unit_vectors_from_polar(rng.uniform(-np.pi, np.pi, m2), rng.uniform(0.0, fov, m2))
    q_nom = quat_normalize(rng.normal(size=4))
    theta = rng.normal(size=3) * 1e-3
    q_att = quat_normalize(rng.normal(size=4))
    q_other = quat_multiply(q_att, quat_multiply(rotvec_to_quat(theta), q_nom))

    def noisy(u):
        v = u + rng.normal(size=u.shape) * 1e-5
        return v / np.linalg.norm(v, axis=1, keepdims=True)
    ref = StarFrame(noisy(r), quat_rotate(q_att, r))
    other = StarFrame(noisy(s), quat_rotate(q_other, s))
    models = m.NOISE_MODELS
    noise_ref = NoiseModel(3 * AS, rng.uniform(0.1, 5.0) * AS, models[rng.integers(2)])
    noise_other = NoiseModel(3 * AS, rng.uniform(0.1, 5.0) * AS, models[rng.integers(2)])
    pairing = m.PAIRING_MODES[rng.integers(2)]
    ctx = ExposureContext(TrackerExposure("st1", 0, q_att, ref),
                          TrackerExposure("st2", 0, q_other, other), q_nom, noise_ref,
                          noise_other, pairing)
    # linearised away from the truth; now and then at exactly 0 or below the series thresholds
    theta_lin = [theta + rng.normal(size=3) * 1e-4, np.zeros(3),
                 rng.normal(size=3) * 1e-7][int(rng.choice(3, p=[0.8, 0.1, 0.1]))]
    return ctx, theta_lin


def _reference_solve(ctx, meas):
    """The reference's ``G + εI`` and ``X = G⁻¹ [Fᵀ H, Fᵀ y]`` (numpy, for the tolerances)."""
    rot = quat_to_matrix(quat_multiply(rotvec_to_quat(meas.theta_lin_rad), ctx.q_nom_xyzw))
    l_r = m.tangent_factors(ctx.ref.stars.measured_unit, ctx.noise_ref.sigma_rad,
                            ctx.noise_ref.model)
    l_s = rot @ m.tangent_factors(ctx.other.stars.measured_unit, ctx.noise_other.sigma_rad,
                                  ctx.noise_other.model)
    f = m.pair_noise_factor(meas, l_r, l_s, ctx.ref.stars.count, ctx.other.stars.count)
    g = f.T @ f
    g[np.diag_indices(len(g))] += 1e-12 * float(np.trace(g)) / len(g)
    x = np.linalg.solve(g, f.T @ np.column_stack([meas.h, meas.linear_measurement]))
    return g, x


@needs_kernel
@settings(max_examples=300, derandomize=True, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 20.0))
def test_build_matches_reference_on_random_exposures(seed, bound_arcsec):
    ctx, theta_lin = _random_context(seed)
    args = (ctx.ref.stars, ctx.other.stars, ctx.q_nom_xyzw, theta_lin, bound_arcsec * AS,
            0.5 * bound_arcsec * AS, ctx.pairing)
    fast = m.build_pair_measurements(*args)
    with kernels.reference_only():
        ref = m.build_pair_measurements(*args)
    assert fast.count == ref.count
    np.testing.assert_array_equal(fast.ref_index, ref.ref_index)
    np.testing.assert_array_equal(fast.other_index, ref.other_index)
    np.testing.assert_array_equal(fast.theta_lin_rad, ref.theta_lin_rad)
    np.testing.assert_array_equal(fast.h_error_bound, ref.h_error_bound)
    np.testing.assert_array_equal(fast.r_meas, ref.r_meas)
    for name in ("innovation", "h", "noise_bound", "cos_catalog", "s_hat",
                 "linear_measurement"):
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), rtol=0.0,
                                   atol=BUILD_ATOL, err_msg=name)


@needs_kernel
@settings(max_examples=300, derandomize=True, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_information_matches_reference_within_its_conditioning(seed):
    """``(Hᵀ C⁺ H, Hᵀ C⁺ y)``, compiled (Cholesky) vs reference (LU), on random exposures.

    Why not 1e-12: ``F`` has a 3-dimensional null space for every geometry (a common rotation
    ``ω`` of all stars, ``δr = ω × r̃``, ``δs = ω × ŝ``, leaves every ``r̃·ŝ`` unchanged), so
    ``G = FᵀF`` is singular and ``G + εI`` (``ε = 1e-12 tr G / N``) has condition number
    ``κ ≈ 1e12 λ_max N / tr G`` (5e12–1e13 on the paper scenario). ``Fᵀ [H, y]`` lies in the
    range of ``G`` exactly, but its rounding (``u |F| |H|``) has a component in the null space
    that the solve divides by ``ε``: ``X`` carries a spurious part of relative size ``u κ`` in
    both implementations (different bits in each: a different summation order and
    factorisation), orthogonal to the true part, so it enters ``XᵀX`` squared. Criterion:

        |Δ info| <= 10 (u κ)² max|info|,   |Δ vec| <= 10 (u κ)² |X_h|_F |X_y|

    (``u`` = machine epsilon, ``κ`` from ``eigvalsh`` of the reference's ``G + εI``). Observed
    on 3000 random exposures (seed 3): ratio of the error to ``(u κ)²`` median 4e-3, p99 0.17,
    max 2.8 for ``info`` (one star on one side), max 0.52 for ``vec``; on the 1000 exposures of
    the paper bag at most 6e-4 (relative error of ``info`` 1e-9). The kernel's status must be 0
    (no fallback) on every generic exposure.
    """
    ctx, theta_lin = _random_context(seed)
    with kernels.reference_only():
        meas = est._measurements(ctx, theta_lin)
        info_ref, vec_ref = est._pair_information(ctx, meas)
    fast_info, fast_vec = np.empty((3, 3)), np.empty(3)
    status = _c.information(
        ctx.ref.stars.measured_unit, ctx.other.stars.measured_unit, ctx.q_nom_xyzw,
        meas.theta_lin_rad, ctx.noise_ref.sigma_rad, m.NOISE_MODELS.index(ctx.noise_ref.model),
        ctx.noise_other.sigma_rad, m.NOISE_MODELS.index(ctx.noise_other.model),
        meas.ref_index, meas.other_index, meas.r_meas, meas.s_hat, meas.h,
        meas.linear_measurement, fast_info, fast_vec)
    assert status == 0
    info, vec = est._pair_information(ctx, meas)
    np.testing.assert_array_equal(info, fast_info)        # the call site runs the kernel
    np.testing.assert_array_equal(vec, fast_vec)
    g, x = _reference_solve(ctx, meas)
    lam = np.linalg.eigvalsh(g)
    scale = INFO_CONDITION_FACTOR * (EPS * lam[-1] / lam[0]) ** 2
    np.testing.assert_allclose(info, info_ref, rtol=0.0,
                               atol=scale * float(np.max(np.abs(info_ref))))
    np.testing.assert_allclose(
        vec, vec_ref, rtol=0.0,
        atol=scale * float(np.linalg.norm(x[:, :3]) * np.linalg.norm(x[:, 3])))


@needs_kernel
def test_information_falls_back_to_the_reference_when_cholesky_breaks_down():
    ctx, theta_lin = _random_context(7)
    meas = est._measurements(ctx, theta_lin)
    info, vec = np.empty((3, 3)), np.empty(3)
    status = _c.information(
        ctx.ref.stars.measured_unit, ctx.other.stars.measured_unit, ctx.q_nom_xyzw,
        meas.theta_lin_rad, float("nan"), 0, ctx.noise_other.sigma_rad, 0, meas.ref_index,
        meas.other_index, meas.r_meas, meas.s_hat, meas.h, meas.linear_measurement, info, vec)
    assert status == 1
    bad = ExposureContext(ctx.ref, ctx.other, ctx.q_nom_xyzw,
                          NoiseModel(3 * AS, float("nan"), "isotropic"), ctx.noise_other,
                          ctx.pairing)
    fast = est._pair_information(bad, meas)
    with kernels.reference_only():
        ref = est._pair_information(bad, meas)
    np.testing.assert_array_equal(fast[0], ref[0])        # both NaN, from the same code
    np.testing.assert_array_equal(fast[1], ref[1])


@needs_kernel
def test_information_of_no_pairs_is_the_reference_result():
    ctx, theta_lin = _random_context(5)
    meas = est._measurements(ctx, theta_lin)
    none = meas.subset(np.zeros(meas.count, dtype=bool))
    status = _c.information(
        ctx.ref.stars.measured_unit, ctx.other.stars.measured_unit, ctx.q_nom_xyzw,
        none.theta_lin_rad, 1e-6, 0, 1e-6, 0, none.ref_index, none.other_index, none.r_meas,
        none.s_hat, none.h, none.linear_measurement, np.empty((3, 3)), np.empty(3))
    assert status == 1                                    # the call site runs the reference
    fast = est._pair_information(ctx, none)
    with kernels.reference_only():
        ref = est._pair_information(ctx, none)
    np.testing.assert_array_equal(fast[0], ref[0])
    np.testing.assert_array_equal(fast[1], ref[1])
    np.testing.assert_array_equal(fast[0], np.zeros((3, 3)))


@needs_kernel
def test_kernel_rejects_wrong_shapes_and_star_indices():
    ctx, theta_lin = _random_context(11)
    s1, s2 = ctx.ref.stars, ctx.other.stars
    i, j = m.pair_indices(s1.count, s2.count, "all")
    n = len(i)

    def outs():
        return (np.empty(n), np.empty((n, 3)), np.empty(n), np.empty(n), np.empty((n, 3)),
                np.empty((n, 3)))
    with pytest.raises(ValueError, match="ref_cat"):
        _c.build(s1.measured_unit, s2.catalog_unit[:0], s2.measured_unit, s2.catalog_unit,
                 ctx.q_nom_xyzw, theta_lin, 1e-5, i, j, *outs())
    with pytest.raises(ValueError, match="h: dimension 0"):
        o = list(outs())
        o[1] = np.empty((n + 1, 3))
        _c.build(s1.measured_unit, s1.catalog_unit, s2.measured_unit, s2.catalog_unit,
                 ctx.q_nom_xyzw, theta_lin, 1e-5, i, j, *o)
    with pytest.raises(ValueError, match="not a star index"):
        _c.build(s1.measured_unit, s1.catalog_unit, s2.measured_unit, s2.catalog_unit,
                 ctx.q_nom_xyzw, theta_lin, 1e-5, i, j + s2.count, *outs())
    with pytest.raises(ValueError, match="q_nom"):
        _c.build(s1.measured_unit, s1.catalog_unit, s2.measured_unit, s2.catalog_unit,
                 ctx.q_nom_xyzw[:3], theta_lin, 1e-5, i, j, *outs())
    meas = est._measurements(ctx, theta_lin)
    with pytest.raises(ValueError, match="not a star index"):
        _c.information(s1.measured_unit, s2.measured_unit, ctx.q_nom_xyzw, theta_lin, 1e-6, 0,
                       1e-6, 0, meas.ref_index - s1.count - 1, meas.other_index, meas.r_meas,
                       meas.s_hat, meas.h, meas.linear_measurement, np.empty((3, 3)),
                       np.empty(3))
    with pytest.raises(ValueError, match="model"):
        _c.information(s1.measured_unit, s2.measured_unit, ctx.q_nom_xyzw, theta_lin, 1e-6, 2,
                       1e-6, 0, meas.ref_index, meas.other_index, meas.r_meas, meas.s_hat,
                       meas.h, meas.linear_measurement, np.empty((3, 3)), np.empty(3))
    with pytest.raises(ValueError, match="noise model"):
        bad = ExposureContext(ctx.ref, ctx.other, ctx.q_nom_xyzw,
                              NoiseModel(3 * AS, 1e-6, "gaussian"), ctx.noise_other)
        est._pair_information(bad, meas)


def _paper_contexts(n, pairing):
    scn = load_scenario("paper", overrides={"seed": 5})
    s1, s2 = scn.simulator("st1"), scn.simulator("st2")
    noise = (assumed_noise(scn.tracker("st1")), assumed_noise(scn.tracker("st2")))
    q_nom = scn.nominal_relative_attitude_xyzw("st1", "st2")
    return [ExposureContext(s1.exposure(k), s2.exposure(k), q_nom, noise[0], noise[1], pairing)
            for k in range(n)]


#: pairing -> relative tolerance on (θ̂, published ellipsoid, vertices of the set)
HYBRID_RTOL = {"all": (1e-10, 1e-9, 1e-9), "paper": (1e-10, 1e-9, 1e-9)}


@pytest.mark.parametrize("pairing", sorted(HYBRID_RTOL))
def test_hybrid_on_the_paper_scenario_matches_the_reference_run(pairing):
    """The default estimator over 100 paper exposures, compiled vs reference: the same pairs
    used, rejected and inconsistent and the same inflations at every exposure (exact); θ̂, the
    published ellipsoid and the set's vertices within :data:`HYBRID_RTOL` of their largest entry.

    These are the reference's own rounding floor, not the kernel's error: the reference run
    against itself with the columns of ``F`` reversed (the same information in exact
    arithmetic), 300 exposures, moves θ̂ by 4.9e-10″ (``all``); compiled vs reference, the same
    run: 5.0e-10″. Under ``paper`` pairing both solve with ``C = F Fᵀ`` itself (diagonal: the
    pairs share no star), exact to rounding; before that route they went through the
    rank-5 ``G`` (30 × 30) and differed by 7.8e-7″. Observed here (100 exposures): ``all`` θ̂
    2.2e-12, ellipsoid 7.6e-12, vertices 4.4e-11; ``paper`` θ̂ 8.5e-14, ellipsoid 1.9e-12,
    vertices 9.1e-12.
    """
    ctxs = _paper_contexts(100, pairing)
    runs = []
    for reference in (False, True):
        e = est.make_estimator("hybrid", np.radians(0.5))
        with kernels.reference_only() if reference else contextlib.nullcontext():
            reports = [e.update(c) for c in ctxs]
        runs.append((e, [(r.pairs_used, r.pairs_rejected, r.stars_rejected,
                          r.inconsistent_pairs, r.inflations, r.fallback) for r in reports]))
    (fast, fast_reports), (ref, ref_reports) = runs
    assert fast_reports == ref_reports
    rtol_theta, rtol_shape, rtol_vertices = HYBRID_RTOL[pairing]
    np.testing.assert_allclose(fast.theta_rad, ref.theta_rad, rtol=0.0,
                               atol=rtol_theta * float(np.max(np.abs(ref.theta_rad))))
    np.testing.assert_allclose(fast.shape_rad2, ref.shape_rad2, rtol=0.0,
                               atol=rtol_shape * float(np.max(np.abs(ref.shape_rad2))))
    v_fast, v_ref = fast.feasible_set_vertices_rad, ref.feasible_set_vertices_rad
    assert v_fast.shape == v_ref.shape
    np.testing.assert_allclose(v_fast, v_ref, rtol=0.0,
                               atol=rtol_vertices * float(np.max(np.abs(v_ref))))


@needs_kernel
@settings(max_examples=200, derandomize=True, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(-6.0, -2.0), st.floats(0.0, 3.0))
def test_strips_match_the_reference_bit_for_bit(seed, log_radius, offset_radii):
    """``strips`` (the set filter's consistency test and the half-spaces of every strip) is the
    reference's elementwise arithmetic in its order: δ, the bad flags and the half-spaces equal
    byte for byte, on sets that hold the truth and sets that miss it (some pairs bad)."""
    ctx, theta_lin = _random_context(seed)
    meas = est._measurements(ctx, theta_lin)
    rng = np.random.default_rng(seed)
    radius = 10.0 ** log_radius
    direction = rng.normal(size=3)
    center = theta_lin + offset_radii * radius * direction / np.linalg.norm(direction)
    filt = est.FeasibleSetFilter(1.0)
    filt.polytope = est.FeasiblePolytope.ball(center, radius)
    delta_c, bad_c, strips_c = filt._consistency(meas)
    with kernels.reference_only("pairs_c"):
        delta_r, bad_r, strips_r = filt._consistency(meas)
    assert strips_r is None
    rows_r, offsets_r = est._strip_halfspaces(meas, delta_r, np.ones(meas.count, dtype=bool))
    assert delta_c.tobytes() == delta_r.tobytes()
    assert bad_c.dtype == bool and np.array_equal(bad_c, bad_r)
    assert strips_c[0].tobytes() == rows_r.tobytes()
    assert strips_c[1].tobytes() == offsets_r.tobytes()


@needs_kernel
def test_strips_kernel_checks_its_buffers():
    n = 4
    h, v = np.ones((n, 3)), np.ones(n)
    out = (np.empty(n), np.empty(n, dtype=bool), np.empty((2 * n, 3)), np.empty(2 * n))
    assert _c.strips(h, v, v, v, v, 0.0, 1e-9, *out) == 0
    with pytest.raises(ValueError):
        _c.strips(h, v[:3], v, v, v, 0.0, 1e-9, *out)
    with pytest.raises(ValueError):
        _c.strips(h, v, v, v, v, 0.0, 1e-9, out[0], np.empty(n), out[2], out[3])
    with pytest.raises(ValueError):
        _c.strips(h, v, v, v, v, 0.0, 1e-9, out[0], out[1], np.empty((n, 3)), out[3])


def _gls_reference(lam, eta, info, vec):
    """GlsEstimator.assimilate's numpy after the pair information."""
    new_lam = est.symmetrize(lam + info)
    new_eta = eta + vec
    theta = np.linalg.solve(new_lam, new_eta)
    cov = np.linalg.inv(new_lam)
    return new_lam, new_eta, theta, cov, est.COVARIANCE_ELLIPSOID_SCALE * cov


@needs_kernel
@settings(max_examples=300, derandomize=True, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(-2.0, 14.0), st.floats(-6.0, 0.0))
def test_gls_assimilate_equals_numpy_bit_for_bit(seed, log_scale, log_condition):
    """``gls_assimilate`` reproduces numpy's rounding of ``symmetrize``, ``solve`` and ``inv``
    (OpenBLAS's 3 × 3 dgesv; see the C file), so the hybrid's centre and covariance are the
    reference's to the bit: on SPD information matrices of every scale the GLS meets (1e-2 to
    1e14 rad⁻²), conditioned up to 1e6, and on general (non-symmetric) ones."""
    rng = np.random.default_rng(seed)
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    eig = 10.0 ** (log_scale + rng.uniform(log_condition, 0.0, size=3))
    lam = (q * eig) @ q.T
    info = rng.normal(size=(3, 3)) * 10.0 ** log_scale
    info = info @ info.T if seed % 4 else info       # a quarter non-symmetric: plain matrices
    eta, vec = rng.normal(size=3) * 10.0 ** log_scale, rng.normal(size=3) * 10.0 ** log_scale
    out = [np.empty((3, 3)), np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((3, 3))]
    status = _c.gls_assimilate(lam, eta, info, vec, est.COVARIANCE_ELLIPSOID_SCALE, *out)
    assert status == 0
    for got, ref in zip(out, _gls_reference(lam, eta, info, vec)):
        assert got.tobytes() == ref.tobytes()


@needs_kernel
def test_gls_assimilate_hands_a_singular_information_to_the_reference():
    """A zero pivot: a non-zero status, outputs untouched (the numpy code then raises its
    LinAlgError, as before); wrong shapes: ValueError."""
    out = [np.full((3, 3), 7.0), np.full(3, 7.0), np.full(3, 7.0), np.full((3, 3), 7.0),
           np.full((3, 3), 7.0)]
    singular = np.diag([1.0, 1.0, 0.0])
    assert _c.gls_assimilate(singular, np.zeros(3), np.zeros((3, 3)), np.zeros(3), 1.0,
                             *out) == 3
    assert all(np.all(o == 7.0) for o in out)
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.solve(singular, np.zeros(3))
    with pytest.raises(ValueError):
        _c.gls_assimilate(np.eye(3), np.zeros(2), np.eye(3), np.zeros(3), 1.0, *out)
    with pytest.raises(ValueError):
        _c.gls_assimilate(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), 1.0, np.empty((3, 2)),
                          *out[1:])


@needs_kernel
@pytest.mark.parametrize("pairing", ["all", "paper"])
def test_gls_estimator_compiled_update_equals_the_numpy_update(pairing, monkeypatch):
    """The GLS estimator over 150 paper exposures with ``gls_assimilate`` and with it declining
    (the numpy code of ``assimilate``; ``information`` and ``build`` compiled in both runs):
    θ̂, Λ, η, P and the covariance identical at every exposure."""
    ctxs = _paper_contexts(150, pairing)
    runs = []
    for compiled in (True, False):
        if not compiled:
            monkeypatch.setattr(_c, "gls_assimilate", lambda *args: -1)
        g = est.GlsEstimator(np.radians(0.5))
        states = []
        for ctx in ctxs:
            g.update(ctx)
            states.append((g.theta_rad.copy(), g.information.copy(), g.info_vector.copy(),
                           g.shape_rad2.copy(), g.covariance_rad2))
        runs.append(states)
    for a, b in zip(*runs):
        for x, y in zip(a, b):
            assert x.tobytes() == y.tobytes()


@needs_kernel
@settings(max_examples=300, derandomize=True, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_build_fills_the_linear_measurement_as_numpy_forms_it(seed):
    """The compiled ``build`` fills ``linear_measurement`` (``z̃ + h θ_lin``) itself; it is the
    property's own numpy expression on the kernel's ``z̃`` and ``h``, byte for byte (one pair
    included: numpy's product is then a dot, not a gemv), and read-only like it."""
    ctx, theta_lin = _random_context(seed)
    meas = est._measurements(ctx, theta_lin)
    assert "linear_measurement" in vars(meas)
    expected = meas.innovation + meas.h @ meas.theta_lin_rad
    assert meas.linear_measurement.tobytes() == expected.tobytes()
    assert not meas.linear_measurement.flags.writeable
    first = [StarFrame(t.stars.measured_unit[:1], t.stars.catalog_unit[:1])
             for t in (ctx.ref, ctx.other)]
    one = m.build_pair_measurements(first[0], first[1], ctx.q_nom_xyzw, theta_lin,
                                    ctx.noise_ref.bound_rad, ctx.noise_other.bound_rad, "all")
    assert one.count == 1
    assert one.linear_measurement.tobytes() == (one.innovation + one.h @ theta_lin).tobytes()


def _long_double_information(ctx, meas):
    """``(Hᵀ C⁻¹ H, Hᵀ C⁻¹ y)`` in long double (64-bit mantissa on x86-64): Cholesky of
    ``C = F Fᵀ`` and a forward solve, in plain loops (numpy's linalg has no long double)."""
    rot = quat_to_matrix(quat_multiply(rotvec_to_quat(meas.theta_lin_rad), ctx.q_nom_xyzw))
    l_r = m.tangent_factors(ctx.ref.stars.measured_unit, ctx.noise_ref.sigma_rad,
                            ctx.noise_ref.model)
    l_s = rot @ m.tangent_factors(ctx.other.stars.measured_unit, ctx.noise_other.sigma_rad,
                                  ctx.noise_other.model)
    f = m.pair_noise_factor(meas, l_r, l_s, ctx.ref.stars.count, ctx.other.stars.count)
    f = f.astype(np.longdouble)
    a = np.column_stack([meas.h, meas.linear_measurement]).astype(np.longdouble)
    c = f @ f.T
    n = len(c)
    low = np.zeros_like(c)
    for j in range(n):
        with np.errstate(invalid="ignore"):     # a singular C: NaN (callers skip it by cond)
            low[j, j] = np.sqrt(c[j, j] - np.sum(low[j, :j] ** 2))
        for i in range(j + 1, n):
            low[i, j] = (c[i, j] - np.sum(low[i, :j] * low[j, :j])) / low[j, j]
    z = np.zeros_like(a)
    for i in range(n):
        z[i] = (a[i] - low[i, :i] @ z[:i]) / low[i, i]
    zh, zy = z[:, :3], z[:, 3]
    return (zh.T @ zh).astype(float), (zh.T @ zy).astype(float), np.linalg.cond(c.astype(float))


@pytest.mark.skipif(np.finfo(np.longdouble).nmant < 60, reason="no extended long double")
@pytest.mark.parametrize("backend", ["reference", "compiled"])
def test_pair_information_under_paper_pairing_is_exact_to_rounding(backend):
    """Under ``paper`` pairing (``n <= 2(m1+m2)``, ``C`` diagonal) the information is solved
    with ``C`` itself: against a long-double evaluation, within ``100 cond(C) u`` relative on 60
    paper exposures (observed 4e-16; the former ``G + εI`` route erred by up to 2.3e-7)."""
    if backend == "compiled" and _c is None:
        pytest.skip("pairs_c is not built")
    for ctx in _paper_contexts(60, "paper"):
        with (kernels.reference_only("pairs_c") if backend == "reference"
              else contextlib.nullcontext()):
            meas = est._measurements(ctx, np.zeros(3))
            info, vec = est._pair_information(ctx, meas)
        info_ld, vec_ld, cond = _long_double_information(ctx, meas)
        tol = 100.0 * cond * EPS
        assert np.max(np.abs(info - info_ld)) <= tol * np.max(np.abs(info_ld))
        assert np.max(np.abs(vec - vec_ld)) <= tol * np.max(np.abs(vec_ld))


@needs_kernel
def test_direct_route_threshold_is_the_reference_threshold():
    assert _c.PAIR_COVARIANCE_MIN_PIVOT == est.PAIR_COVARIANCE_MIN_PIVOT


@needs_kernel
@settings(max_examples=200, derandomize=True, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_information_routes_agree_between_backends(seed):
    """Compiled and reference take the same route (``C`` itself or ``G + εI``) on random
    exposures: where the reference whitens by ``C``, the kernel agrees with it within
    ``100 cond(C) u`` relative (the ``G`` route's agreement is the test above)."""
    ctx, theta_lin = _random_context(seed)
    meas = est._measurements(ctx, theta_lin)
    if meas.count == 0 or meas.count > 2 * (ctx.ref.stars.count + ctx.other.stars.count):
        return
    _, _, cond = _long_double_information(ctx, meas)
    if not np.isfinite(cond) or cond > 1e8:
        return
    fast = est._pair_information(ctx, meas)
    with kernels.reference_only("pairs_c"):
        ref = est._pair_information(ctx, meas)
    tol = 100.0 * cond * EPS
    for got, want in zip(fast, ref):
        assert np.max(np.abs(got - want)) <= tol * np.max(np.abs(want))
