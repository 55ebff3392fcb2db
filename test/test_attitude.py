"""Fused attitude (core/attitude.py): reference values, invariants, consistency, bad input."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from startracker_align.core.attitude import (AlignmentEstimate, TrackerStars,
                                             estimate_covariance_rad2, fuse_attitude,
                                             fuse_exposure, fuse_exposure_reference,
                                             rotvec_error_rad, wahba_svd)
from startracker_align.core import kernels
from startracker_align.core.config import AlignmentConfig
from startracker_align.core.engine import AlignmentEngine
from startracker_align.core.estimators import (COVARIANCE_ELLIPSOID_SCALE, ExposureContext,
                                               NoiseModel, make_estimator, wahba_attitude)
from startracker_align.core.measurement import tangent_covariances, tangent_factors
from startracker_align.core.rotations import (arcsec_to_rad, quat_multiply, quat_to_matrix,
                                              rotvec_to_quat, unit_vectors_from_polar)
from startracker_align.core.simulator import load_scenario
from startracker_align.core.types import StarFrame, TrackerExposure

SIGMA_RAD = float(arcsec_to_rad(0.5))
Q_NOM_66X = np.array([0.5446390350150271, 0.0, 0.0, 0.838670567945424])  # 66° about x


def _field(rng, m, fov_deg=8.5):
    """``(m, 3)`` random directions in a circular field around +z."""
    return unit_vectors_from_polar(rng.uniform(-np.pi, np.pi, m),
                                   np.radians(fov_deg) * np.sqrt(rng.uniform(0, 1, m)))


def _noisy(rng, unit, sigma, model):
    """``unit`` + a tangent error drawn from the model's covariance (first order, renormalised)."""
    f = tangent_factors(unit, sigma, model)
    v = unit + np.einsum("mij,mj->mi", f, rng.standard_normal((len(unit), 2)))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# -- reference values ----------------------------------------------------------------------------

def test_quarter_turn_about_z_by_hand():
    # ref turned 90° about icrf z: x_ref -> y_icrf, y_ref -> -x_icrf; q = (0, 0, sin 45°, cos 45°)
    b = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    r = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    sol = fuse_attitude([TrackerStars("st1", b, r, SIGMA_RAD)])
    np.testing.assert_allclose(sol.q_ref_in_icrf_xyzw, [0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)],
                               rtol=0, atol=1e-15)
    assert sol.stars_used == {"st1": 2} and sol.iterations == 0


def test_two_trackers_with_exact_vectors_recover_the_attitude_exactly():
    q_ref = rotvec_to_quat([0.3, -0.2, 0.5])
    q_rel = quat_multiply(rotvec_to_quat(arcsec_to_rad([-60.0, 30.0, -90.0])), Q_NOM_66X)
    rng = np.random.default_rng(3)
    b1, b2 = _field(rng, 5), _field(rng, 10)
    a = quat_to_matrix(q_ref)
    r1, r2 = b1 @ a.T, b2 @ (a @ quat_to_matrix(q_rel)).T     # r = A R_rel b
    c = np.diag([4.0, 1.0, 9.0]) * arcsec_to_rad(1.0) ** 2
    sol = fuse_attitude([TrackerStars("st1", b1, r1, SIGMA_RAD),
                         TrackerStars("st2", b2, r2, SIGMA_RAD, "polar_angles", q_rel, c)])
    np.testing.assert_allclose(sol.q_ref_in_icrf_xyzw, q_ref, rtol=0, atol=2e-15)
    assert sol.stars_used == {"st1": 5, "st2": 10}
    assert sol.iterations >= 1  # the alignment-aware refinement ran (and found nothing to move)


def test_the_covariance_of_one_isotropic_tracker_is_the_inverse_information_by_hand():
    # stars along x and y, σ per tangent axis: M = (2 I − x xᵀ − y yᵀ)/σ² = diag(1, 1, 2)/σ²,
    # and for isotropic noise with w = 1/σ² the sandwich is M⁻¹ = σ² diag(1, 1, 1/2)
    b = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    sol = fuse_attitude([TrackerStars("st1", b, b, SIGMA_RAD)])
    np.testing.assert_allclose(sol.covariance_rad2, SIGMA_RAD**2 * np.diag([1.0, 1.0, 0.5]),
                               rtol=1e-12, atol=0)
    np.testing.assert_array_equal(sol.covariance_alignment_rad2, np.zeros((3, 3)))


def test_a_non_reference_tracker_alone_is_its_own_solution_plus_its_alignment_covariance():
    rng = np.random.default_rng(5)
    q_ref = rotvec_to_quat([1.0, 2.0, -0.5])
    q_rel = Q_NOM_66X
    b2 = _noisy(rng, _field(rng, 8), SIGMA_RAD, "isotropic")
    r2 = _field(rng, 8) @ (quat_to_matrix(q_ref) @ quat_to_matrix(q_rel)).T
    c = np.array([[4.0, 1.0, 0.0], [1.0, 2.0, 0.5], [0.0, 0.5, 3.0]]) * 1e-11
    only = fuse_attitude([TrackerStars("st2", b2, r2, SIGMA_RAD, "isotropic", q_rel, c)])
    exact = fuse_attitude([TrackerStars("st2", b2, r2, SIGMA_RAD, "isotropic", q_rel)])
    # its Wahba attitude A_2, brought to <ref>: A_ref = A_2 R_relᵀ
    a_ref = wahba_attitude(b2, r2) @ quat_to_matrix(q_rel).T
    np.testing.assert_allclose(quat_to_matrix(only.q_ref_in_icrf_xyzw), a_ref, rtol=0, atol=1e-13)
    np.testing.assert_allclose(only.covariance_alignment_rad2, c, rtol=1e-9, atol=1e-20)
    np.testing.assert_allclose(only.covariance_stars_rad2, exact.covariance_rad2, rtol=1e-9)


# -- what the fusion is for ---------------------------------------------------------------------

def _scenario_exposure(scn, k):
    out = {}
    for name in scn.tracker_names:
        e, t = scn.simulator(name).exposure_and_truth(k)
        out[name] = (e, t)
    return out


def test_fused_with_the_true_alignment_beats_the_reference_alone_about_its_boresight():
    scn = load_scenario("catalog", overrides={"seed": 4})
    q_rel = scn.true_relative_attitude_xyzw("st1", "st2")
    roll_single, roll_fused, cross_single, cross_fused = [], [], [], []
    for k in range(0, 400, 10):
        ex = _scenario_exposure(scn, k)
        (e1, t1), (e2, _) = ex["st1"], ex["st2"]
        s1 = TrackerStars("st1", e1.stars.measured_unit, e1.stars.catalog_unit, SIGMA_RAD)
        s2 = TrackerStars("st2", e2.stars.measured_unit, e2.stars.catalog_unit, SIGMA_RAD,
                          "isotropic", q_rel)
        single = rotvec_error_rad(fuse_attitude([s1]).q_ref_in_icrf_xyzw, t1.attitude_xyzw)
        fused = rotvec_error_rad(fuse_attitude([s1, s2]).q_ref_in_icrf_xyzw, t1.attitude_xyzw)
        roll_single.append(single[2])
        roll_fused.append(fused[2])
        cross_single.append(np.hypot(single[0], single[1]))
        cross_fused.append(np.hypot(fused[0], fused[1]))
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))  # noqa: E731
    assert rms(roll_fused) < 0.3 * rms(roll_single)
    assert rms(cross_fused) < rms(cross_single)


def test_an_uncertain_alignment_is_discounted_so_the_fused_point_stays_near_the_reference():
    rng = np.random.default_rng(11)
    q_ref = rotvec_to_quat([0.1, 0.2, 0.3])
    b1, b2 = _field(rng, 5), _field(rng, 10)
    a = quat_to_matrix(q_ref)
    r1, r2 = b1 @ a.T, b2 @ (a @ quat_to_matrix(Q_NOM_66X)).T
    wrong = quat_multiply(rotvec_to_quat(arcsec_to_rad([30.0, -20.0, 10.0])), Q_NOM_66X)
    ref = TrackerStars("st1", b1, r1, SIGMA_RAD)
    big = np.eye(3) * arcsec_to_rad(60.0) ** 2
    other = TrackerStars("st2", b2, r2, SIGMA_RAD, "isotropic", wrong, big)
    weighted = fuse_attitude([ref, other])
    plain = fuse_attitude([ref, other], weight_alignment=False)
    err_w = np.linalg.norm(rotvec_error_rad(weighted.q_ref_in_icrf_xyzw, q_ref))
    err_p = np.linalg.norm(rotvec_error_rad(plain.q_ref_in_icrf_xyzw, q_ref))
    assert err_w < 0.1 * err_p
    assert err_w < arcsec_to_rad(1.0)


# -- invariants (hypothesis) --------------------------------------------------------------------

_rotvec = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3)


def _random_problem(seed, model):
    rng = np.random.default_rng(seed)
    q_ref = rotvec_to_quat(rng.normal(size=3))
    q_rel = quat_multiply(rotvec_to_quat(rng.normal(size=3) * 1e-3), Q_NOM_66X)
    m1, m2 = int(rng.integers(2, 8)), int(rng.integers(1, 12))
    b1, b2 = _field(rng, m1), _field(rng, m2)
    a = quat_to_matrix(q_ref)
    r1, r2 = b1 @ a.T, b2 @ (a @ quat_to_matrix(q_rel)).T
    b1, b2 = _noisy(rng, b1, SIGMA_RAD, model), _noisy(rng, b2, 2 * SIGMA_RAD, model)
    g = rng.normal(size=(3, 3)) * arcsec_to_rad(2.0)
    return [TrackerStars("st1", b1, r1, SIGMA_RAD, model),
            TrackerStars("st2", b2, r2, 2 * SIGMA_RAD, model, q_rel, g @ g.T)]


@settings(max_examples=40)
@given(seed=st.integers(0, 2**32 - 1), model=st.sampled_from(["isotropic", "polar_angles"]))
def test_the_covariance_is_symmetric_positive_definite(seed, model):
    sol = fuse_attitude(_random_problem(seed, model))
    c = sol.covariance_rad2
    np.testing.assert_array_equal(c, c.T)
    assert np.linalg.eigvalsh(c)[0] > 0.0
    np.linalg.cholesky(c)


@settings(max_examples=40)
@given(seed=st.integers(0, 2**32 - 1), model=st.sampled_from(["isotropic", "polar_angles"]),
       turn=_rotvec)
def test_a_common_rotation_of_the_inertial_frame_rotates_only_the_attitude(seed, model, turn):
    problem = _random_problem(seed, model)
    q_turn = rotvec_to_quat(turn)
    turned = [TrackerStars(t.name, t.measured_unit, t.catalog_unit @ quat_to_matrix(q_turn).T,
                           t.sigma_rad, t.noise_model, t.q_rel_xyzw, t.alignment_covariance_rad2)
              for t in problem]
    a, b = fuse_attitude(problem), fuse_attitude(turned)
    # the covariance is in the <ref> frame: unchanged; the attitude becomes q_turn ∘ q
    np.testing.assert_allclose(quat_to_matrix(b.q_ref_in_icrf_xyzw),
                               quat_to_matrix(quat_multiply(q_turn, a.q_ref_in_icrf_xyzw)),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.covariance_rad2, a.covariance_rad2, rtol=1e-6, atol=0)


@settings(max_examples=40)
@given(seed=st.integers(0, 2**32 - 1))
def test_a_single_tracker_reduces_to_the_wahba_solution(seed):
    t = _random_problem(seed, "isotropic")[0]
    sol = fuse_attitude([t])
    # the same weights w = 2 / tr Σ (= 1/σ²): the same B, the same SVD (up to the quaternion's
    # round trip)
    w = 2.0 / np.trace(tangent_covariances(t.measured_unit, t.sigma_rad, "isotropic"),
                       axis1=1, axis2=2)
    np.testing.assert_allclose(quat_to_matrix(sol.q_ref_in_icrf_xyzw),
                               wahba_attitude(t.measured_unit, t.catalog_unit, w),
                               rtol=0, atol=4e-15)
    # independent reference; equal weights; two close stars amplify rounding (~1e-10)
    ref, _ = Rotation.align_vectors(t.catalog_unit, t.measured_unit)
    np.testing.assert_allclose(quat_to_matrix(sol.q_ref_in_icrf_xyzw), ref.as_matrix(),
                               rtol=0, atol=1e-9)
    assert sol.iterations == 0


def test_wahba_svd_returns_a_proper_rotation_for_a_reflection_like_profile():
    b = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    r = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])  # best fit is improper
    a = wahba_svd(b, r, np.ones(3))
    assert np.linalg.det(a) == pytest.approx(1.0, abs=1e-15)


# -- consistency (seeded Monte Carlo) ------------------------------------------------------------

@pytest.mark.parametrize("model", ["isotropic", "polar_angles"])
def test_nees_of_the_fused_attitude_is_chi2_3_on_a_seeded_monte_carlo(model):
    """True stars, model noise, and a q_rel estimate whose error is drawn from its covariance."""
    rng = np.random.default_rng(2024)
    nees = []
    g = np.array([[3.0, 0.5, 0.0], [0.0, 1.0, 0.4], [0.0, 0.0, 2.0]]) * arcsec_to_rad(1.0)
    c = g @ g.T
    for _ in range(600):
        q_ref = rotvec_to_quat(rng.normal(size=3))
        q_rel = Q_NOM_66X
        b1, b2 = _field(rng, 5), _field(rng, 10)
        a = quat_to_matrix(q_ref)
        r1, r2 = b1 @ a.T, b2 @ (a @ quat_to_matrix(q_rel)).T
        q_hat = quat_multiply(rotvec_to_quat(g @ rng.standard_normal(3)), q_rel)
        sol = fuse_attitude([
            TrackerStars("st1", _noisy(rng, b1, SIGMA_RAD, model), r1, SIGMA_RAD, model),
            TrackerStars("st2", _noisy(rng, b2, SIGMA_RAD, model), r2, SIGMA_RAD, model, q_hat,
                         c)])
        e = rotvec_error_rad(sol.q_ref_in_icrf_xyzw, q_ref)
        nees.append(float(e @ np.linalg.solve(sol.covariance_rad2, e)))
    nees = np.array(nees)
    # mean of 600 χ²₃ samples: 3 ± 0.1 (1σ); the 95 % band [0.216, 9.35] holds 95 % ± 0.9 %
    assert 2.7 <= nees.mean() <= 3.3
    assert np.mean((nees >= 0.2158) & (nees <= 9.348)) >= 0.92


# -- the engine's entry point --------------------------------------------------------------------

def _exposure(name, stars):
    return TrackerExposure(name, 100, np.array([0.0, 0.0, 0.0, 1.0]), stars)


def test_fuse_exposure_rejects_a_misidentified_star_and_keeps_the_rest():
    rng = np.random.default_rng(9)
    q_ref = rotvec_to_quat([0.4, 0.0, -0.2])
    a = quat_to_matrix(q_ref)
    b1, b2 = _field(rng, 6), _field(rng, 10)
    r1, r2 = b1 @ a.T, b2 @ (a @ quat_to_matrix(Q_NOM_66X)).T
    r2[3] = _field(rng, 1)[0] @ (a @ quat_to_matrix(Q_NOM_66X)).T   # another star's vector
    noise = NoiseModel(float(arcsec_to_rad(3.0)), SIGMA_RAD, "isotropic")
    est = AlignmentEstimate(Q_NOM_66X, np.zeros(3), np.eye(3) * arcsec_to_rad(1.0) ** 2)
    f = fuse_exposure("st1", {"st1": _exposure("st1", StarFrame(b1, r1)),
                              "st2": _exposure("st2", StarFrame(b2, r2))},
                      {"st1": noise, "st2": noise}, {"st2": est})
    assert f.stars_rejected == {"st1": 0, "st2": 1}
    assert f.stars_used == {"st1": 6, "st2": 9}
    assert f.stamp_ns == 100 and f.reference == "st1"
    assert np.linalg.norm(rotvec_error_rad(f.q_ref_in_icrf_xyzw, q_ref)) < 1e-12


def _random_exposure(seed):
    """A matched exposure of 1–3 trackers (random sizes, models, σ, q_rel, C), some catalogue
    vectors swapped for another star's (outliers), in the shape :func:`fuse_exposure` takes."""
    rng = np.random.default_rng(seed)
    a = quat_to_matrix(rotvec_to_quat(rng.normal(size=3)))
    exposures, noise, estimates = {}, {}, {}
    for j in range(int(rng.integers(1, 4))):
        name = f"st{j + 1}"
        model = str(rng.choice(["isotropic", "polar_angles"]))
        sigma = SIGMA_RAD * float(rng.uniform(0.5, 3.0))
        theta = rng.normal(size=3) * arcsec_to_rad(20.0)
        q_rel = (np.array([0.0, 0.0, 0.0, 1.0]) if j == 0 else
                 quat_multiply(rotvec_to_quat(theta), rotvec_to_quat(rng.normal(size=3))))
        m = int(rng.integers(0 if j else 2, 12))
        b = _field(rng, m)
        r = b @ (a @ quat_to_matrix(q_rel)).T
        b = _noisy(rng, b, sigma, model) if m else b
        for i in np.flatnonzero(rng.uniform(size=m) < 0.15):
            r[i] = _field(rng, 1)[0] @ (a @ quat_to_matrix(q_rel)).T   # misidentified
        exposures[name] = _exposure(name, StarFrame(b, r))
        noise[name] = NoiseModel(6.0 * sigma, sigma, model)
        g = rng.normal(size=(3, 3)) * arcsec_to_rad(float(rng.uniform(0.1, 30.0)))
        estimates[name] = AlignmentEstimate(q_rel, theta, g @ g.T)
    return exposures, noise, estimates


def _assert_close_relative(got, ref, rtol=1e-12):
    """``|got − ref| <= rtol · max|ref|`` elementwise (relative to the array's scale: an
    off-diagonal covariance entry near 0 is held to the scale of the matrix)."""
    got, ref = np.asarray(got), np.asarray(ref)
    np.testing.assert_allclose(got, ref, rtol=0, atol=rtol * float(np.max(np.abs(ref))))


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), weight_alignment=st.booleans(),
       reject_outliers=st.booleans())
def test_fuse_exposure_equals_its_readable_reference_within_1e_12(
        seed, weight_alignment, reject_outliers):
    """The numpy fast path (``kernels.reference_only()``) against the readable form; the
    compiled kernel against both: ``test_kernel_attitude.py`` (tolerance scaled by κ)."""
    with kernels.reference_only():
        _fast_path_equals_the_readable_reference(seed, weight_alignment, reject_outliers)


def _fast_path_equals_the_readable_reference(seed, weight_alignment, reject_outliers):
    exposures, noise, estimates = _random_exposure(seed)
    args = ("st1", exposures, noise, estimates, None, weight_alignment, reject_outliers)
    try:
        ref = fuse_exposure_reference(*args)
    except ValueError as exc:                      # e.g. too few stars: the fast path agrees
        with pytest.raises(ValueError, match="non-parallel stars"):
            fuse_exposure(*args)
        assert "non-parallel stars" in str(exc)
        return
    fast = fuse_exposure(*args)
    trusted = fuse_exposure(*args, validate=False)
    assert fast.stars_used == ref.stars_used and fast.stars_rejected == ref.stars_rejected
    _assert_close_relative(fast.q_ref_in_icrf_xyzw, ref.q_ref_in_icrf_xyzw)
    _assert_close_relative(fast.covariance_rad2, ref.covariance_rad2)
    # skipping the validation changes nothing but the checks
    np.testing.assert_array_equal(trusted.q_ref_in_icrf_xyzw, fast.q_ref_in_icrf_xyzw)
    np.testing.assert_array_equal(trusted.covariance_rad2, fast.covariance_rad2)


def test_fuse_exposure_still_validates_its_input_by_default():
    exposures, noise, estimates = _random_exposure(1)
    bad = AlignmentEstimate(estimates["st1"].relative_attitude_xyzw, np.zeros(3),
                            np.diag([1.0, -1.0, 1.0]) * 1e-10)
    exposures["st2"] = _exposure("st2", StarFrame(_field(np.random.default_rng(0), 4),
                                                  _field(np.random.default_rng(1), 4)))
    noise["st2"] = noise["st1"]
    with pytest.raises(ValueError, match="positive semi-definite"):
        fuse_exposure("st1", exposures, noise, {**estimates, "st2": bad})


def test_the_hybrid_estimate_covariance_is_its_gls_covariance_and_others_read_p_as_3_sigma():
    scn = load_scenario("paper_nobias")
    q_nom = scn.nominal_relative_attitude_xyzw("st1", "st2")
    nm = NoiseModel(float(arcsec_to_rad(2.0)), SIGMA_RAD, "polar_angles")
    s1, s2 = scn.simulator("st1"), scn.simulator("st2")
    for name in ("hybrid", "gls", "guaranteed"):
        est = make_estimator(name, math.radians(0.5))
        for k in range(5):
            est.update(ExposureContext(s1.exposure(k), s2.exposure(k), q_nom, nm, nm, "all", 0.1))
        cov = estimate_covariance_rad2(est)
        if name == "hybrid":
            np.testing.assert_allclose(cov, est.point.covariance_rad2, rtol=1e-12)
            p_as_cov = est.shape_rad2 / COVARIANCE_ELLIPSOID_SCALE
            assert not np.allclose(cov, p_as_cov, rtol=0.1, atol=0)
        else:
            np.testing.assert_allclose(cov, est.shape_rad2 / COVARIANCE_ELLIPSOID_SCALE,
                                       rtol=1e-12)


def _engine_and_feed(scn, cfg, ks):
    eng = AlignmentEngine(cfg)
    sims = {n: scn.simulator(n) for n in cfg.all_trackers}
    records, stamps = [], []
    for k in ks:
        for n, s in sims.items():
            e = s.exposure(k)
            eng.add_stars(n, e.stamp_ns, e.stars)
            eng.add_attitude(n, e.stamp_ns, e.attitude_xyzw)
        stamps.append(sims[cfg.reference_tracker].stamp_ns(k))
        records.append(eng.take_fused_attitudes())
    return eng, records, stamps


def _cfg_3trackers(**over):
    scn = load_scenario("paper_3trackers")
    par = {"reference_tracker": "st1", "trackers": ["st2", "st3"]}
    for n in ("st1", "st2", "st3"):
        par[n] = {"measurement_bound_arcsec": 3.0, "noise_sigma_arcsec": 0.5,
                  "noise_model": "polar_angles"}
        if n != "st1":
            q_nom = scn.nominal_relative_attitude_xyzw("st1", n)
            par[n]["nominal_relative_attitude"] = list(q_nom)
    par.update(over)
    return scn, AlignmentConfig.from_params(par)


def test_the_engine_fuses_each_reference_exposure_once_with_its_stamp_as_fuse_exposure_does():
    scn, cfg = _cfg_3trackers()
    eng, records, stamps = _engine_and_feed(scn, cfg, range(12))
    assert [len(r) for r in records] == [1] * 12
    assert [r[0].stamp_ns for r in records] == stamps
    assert records[-1][0].stars_used == {"st1": 5, "st2": 10, "st3": 10}
    # the same numbers from the public pieces, after the same exposures
    ex = {n: scn.simulator(n).exposure(11) for n in cfg.all_trackers}
    noise = {"st1": eng.pairs["st2"].noise_ref, "st2": eng.pairs["st2"].noise_other,
             "st3": eng.pairs["st3"].noise_other}
    est = {}
    for n in ("st2", "st3"):
        o = eng.pairs[n].output(stamps[-1])
        est[n] = AlignmentEstimate(o.relative_attitude_xyzw, o.misalignment_rotvec_rad,
                                   estimate_covariance_rad2(eng.pairs[n].estimator))
    direct = fuse_exposure("st1", ex, noise, est)
    np.testing.assert_array_equal(direct.q_ref_in_icrf_xyzw, records[-1][0].q_ref_in_icrf_xyzw)
    np.testing.assert_array_equal(direct.covariance_rad2, records[-1][0].covariance_rad2)


def test_the_fused_attitude_can_be_switched_off():
    scn, cfg = _cfg_3trackers(fused_attitude=False)
    _, records, _ = _engine_and_feed(scn, cfg, range(3))
    assert records == [[], [], []]


# -- bad input ---------------------------------------------------------------------------------

_B = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("kwargs, match", [
    ({"measured_unit": _B[:2]}, r"one shape \(m, 3\)"),
    ({"measured_unit": np.ones((3, 2))}, r"one shape \(m, 3\)"),
    ({"measured_unit": np.array([[np.nan, 0, 1], [0, 1, 0], [1, 0, 0]])}, "non-finite"),
    ({"catalog_unit": 2 * _B}, "unit to within"),
    ({"sigma_rad": 0.0}, "sigma_rad > 0"),
    ({"sigma_rad": float("inf")}, "sigma_rad > 0"),
    ({"noise_model": "gaussian"}, "noise_model"),
    ({"q_rel_xyzw": np.array([0.0, 0.0, 0.0, 2.0])}, "unit quaternion"),
    ({"alignment_covariance_rad2": np.eye(2)}, r"finite \(3, 3\)"),
    ({"alignment_covariance_rad2": np.array([[1.0, 1e-3, 0], [0, 1, 0], [0, 0, 1]])},
     "not symmetric"),
    ({"alignment_covariance_rad2": -np.eye(3)}, "not positive semi-definite"),
    ({"keep": np.array([1, 1, 0])}, "bool array"),
    ({"keep": np.array([True, False])}, "bool array"),
])
def test_bad_input_is_refused_saying_what_is_wrong(kwargs, match):
    base = {"name": "st1", "measured_unit": _B, "catalog_unit": _B, "sigma_rad": SIGMA_RAD}
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        fuse_attitude([TrackerStars(**base)])


@pytest.mark.parametrize("trackers, match", [
    ([], "at least one tracker"),
    ([TrackerStars("st1", _B[:1], _B[:1], SIGMA_RAD)], "at least 2 non-parallel stars"),
    ([TrackerStars("st1", _B[[0, 0]], _B[[0, 0]], SIGMA_RAD)], "at least 2 non-parallel stars"),
    ([TrackerStars("st1", _B, _B, SIGMA_RAD, keep=np.array([True, False, False]))],
     "at least 2 non-parallel stars"),
    ([TrackerStars("st1", _B, _B, SIGMA_RAD), TrackerStars("st1", _B, _B, SIGMA_RAD)],
     "unique"),
])
def test_too_few_stars_and_duplicate_trackers_are_refused(trackers, match):
    with pytest.raises(ValueError, match=match):
        fuse_attitude(trackers)


def test_fuse_exposure_refuses_a_tracker_without_estimate_or_noise():
    noise = NoiseModel(1e-5, SIGMA_RAD, "isotropic")
    ex = {"st1": _exposure("st1", StarFrame(_B, _B)), "st2": _exposure("st2", StarFrame(_B, _B))}
    with pytest.raises(ValueError, match="no alignment estimate for tracker 'st2'"):
        fuse_exposure("st1", ex, {"st1": noise, "st2": noise}, {})
    with pytest.raises(ValueError, match="no noise model for tracker 'st2'"):
        fuse_exposure("st1", ex, {"st1": noise}, {})
    with pytest.raises(ValueError, match="no exposure of the reference tracker 'st0'"):
        fuse_exposure("st0", ex, {"st1": noise, "st2": noise}, {})


# -- the benchmark ------------------------------------------------------------------------------

def test_bench_attitude_writes_its_table_and_figure_and_the_fusion_pays(tmp_path):
    from startracker_align.benchmarks import attitude as bench_attitude

    rc = bench_attitude.main(["--scenarios", "paper_nobias", "--seeds", "1", "--exposures", "40",
                              "--after", "10", "--out", str(tmp_path)])
    assert rc == 0
    doc = json.loads((tmp_path / "attitude.json").read_text())
    rows = {r["row"]: r for r in doc["rows"]}
    assert set(rows) == {"own st1", "own st2", *bench_attitude.FUSED_ROWS}
    assert rows["fused, live"]["rms_about"] < 0.5 * rows["ref stars"]["rms_about"]
    assert rows["fused, q_nom"]["rms_total"] > 10.0 * rows["fused, live"]["rms_total"]
    assert (tmp_path / "attitude.png").stat().st_size > 10_000


def test_plot_attitude_errors_refuses_an_unknown_component():
    from startracker_align.benchmarks.attitude import plot_attitude_errors

    with pytest.raises(ValueError, match="Expected component in"):
        plot_attitude_errors(None, np.zeros(2), {"x": np.zeros((2, 3))}, component="roll")
