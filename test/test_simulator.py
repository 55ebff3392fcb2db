"""Tests of the scenario simulator (core/simulator.py) and its configuration files."""

from __future__ import annotations

import zlib
from importlib import resources
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from startracker_align.core import rotations as rot
from startracker_align.core import simulator as sim_mod
from startracker_align.core.catalog import load_catalog
from startracker_align.core.simulator import (
    Scenario,
    TrackerSimulator,
    TrackerSpec,
    available_scenarios,
    load_scenario,
    scenario_from_tracker_params,
    spacecraft_attitude_xyzw,
    tracker_params_from_ros_yaml,
)

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config"
AS = 1.0 / rot.ARCSEC_PER_RAD  # one arcsecond in rad
SCENARIOS = ("paper", "paper_nobias", "bounded", "catalog", "paper_3trackers", "thermal",
             "thermal_fast")


def _angle_rad(a, b):
    """Angle between unit vectors, rows of ``(m, 3)``, accurate near zero."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def _polar_errors(measured, truth):
    """First-order (δβ, δα) of measured vectors against the true polar angles (rad)."""
    a, b = truth.azimuth_rad, truth.off_axis_rad
    e_beta = np.stack([np.cos(a) * np.cos(b), np.sin(a) * np.cos(b), -np.sin(b)], -1)
    e_alpha_unit = np.stack([-np.sin(a), np.cos(a), np.zeros_like(a)], -1)
    d = measured - truth.true_tracker_unit
    return np.sum(d * e_beta, -1), np.sum(d * e_alpha_unit, -1) / np.sin(b)


def _exposures(sim, ks):
    return [sim.exposure_and_truth(k) for k in ks]


def _assert_exposures_identical(a, b):
    assert a.tracker == b.tracker and a.stamp_ns == b.stamp_ns
    for x, y in ((a.attitude_xyzw, b.attitude_xyzw),
                 (a.stars.measured_unit, b.stars.measured_unit),
                 (a.stars.catalog_unit, b.stars.catalog_unit),
                 (a.stars.star_id, b.stars.star_id)):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()
    assert np.array_equal(a.stars.magnitude, b.stars.magnitude, equal_nan=True)


# ---------------------------------------------------------------------------------------------
# configuration files


@pytest.mark.parametrize("name", SCENARIOS)
def test_shipped_scenarios_load(name):
    scn = load_scenario(name)
    assert scn.name == name and scn.description
    assert scn.rate_hz == 10.0 and scn.period_ns == 100_000_000
    assert scn.tracker_names[:2] == ("st1", "st2")


def test_scenarios_are_shipped_as_package_data_once():
    """One source: the package data the simulator loads (``setup.py`` installs a copy into
    ``share/<pkg>/config/scenarios`` for ROS users; ``test_packaging`` checks it)."""
    pkg = resources.files("startracker_align.core").joinpath("data").joinpath("scenarios")
    shipped = sorted(p.name for p in pkg.iterdir() if p.name.endswith(".yaml"))
    assert shipped == sorted(f"{n}.yaml" for n in SCENARIOS)
    assert not (CONFIG / "scenarios").exists()
    assert set(SCENARIOS) <= set(available_scenarios())


def test_ros_parameter_files_equal_the_paper_scenario():
    params = (tracker_params_from_ros_yaml(CONFIG / "st1.yaml")
              + tracker_params_from_ros_yaml(CONFIG / "st2.yaml"))
    from_ros = scenario_from_tracker_params(params, name="paper")
    paper = load_scenario("paper")
    assert from_ros.tracker_names == paper.tracker_names
    for a, b in zip(from_ros.trackers, paper.trackers):
        assert a == b
    st3 = TrackerSpec.from_params(tracker_params_from_ros_yaml(CONFIG / "st3.yaml")[0])
    assert st3 == load_scenario("paper_3trackers").tracker("st3")
    st3_params = tracker_params_from_ros_yaml(CONFIG / "st3.yaml")
    three = scenario_from_tracker_params(params + st3_params)
    assert three.trackers == load_scenario("paper_3trackers").trackers


def test_paper_scenario_values():
    scn = load_scenario("paper")
    st1, st2 = scn.tracker("st1"), scn.tracker("st2")
    assert (st1.stars_per_frame, st2.stars_per_frame) == (5, 10)
    for t in (st1, st2):
        assert t.source == "paper" and t.noise_model == "polar_angles"
        assert t.noise_sigma_arcsec == 0.5
        assert (t.bias_azimuth_arcsec, t.bias_off_axis_arcsec) == (1.0, 1.0)
        assert t.attitude_error_bias_arcsec == (-5.0, 5.0, -5.0)
        assert t.attitude_error_sigma_arcsec == (45.0, 45.0, 6.0)
        assert t.fov_half_angle_deg == 8.5 and t.profile == "inertial"
    assert st1.true_misalignment_rotvec_arcsec == (0.0, 0.0, 0.0)
    assert st2.true_misalignment_rotvec_arcsec == (-60.0, 30.0, -90.0)
    nob = load_scenario("paper_nobias")
    for t in nob.trackers:
        assert (t.bias_azimuth_arcsec, t.bias_off_axis_arcsec) == (0.0, 0.0)
        assert t.attitude_error_bias_arcsec == (0.0, 0.0, 0.0)
    bnd = load_scenario("bounded")
    assert all(t.noise_model == "bounded_uniform" and t.noise_bound_arcsec == 3.0
               for t in bnd.trackers)
    cat = load_scenario("catalog")
    assert all(t.source == "catalog" and t.magnitude_limit == 6.0 and t.stars_per_frame == 10
               and t.noise_model == "isotropic" and t.profile == "orbit" for t in cat.trackers)


def test_paper_geometry_boresights_66_deg_apart():
    for name in ("paper", "catalog", "paper_3trackers"):
        scn = load_scenario(name)
        z = np.array([0.0, 0.0, 1.0])
        b2 = rot.quat_rotate(scn.nominal_relative_attitude_xyzw("st1", "st2"), z)
        assert np.degrees(_angle_rad(z, b2)) == pytest.approx(66.0, abs=1e-12)
        # rotation about body x: the boresight stays in the st1 y-z plane
        assert abs(b2[0]) < 1e-15
    three = load_scenario("paper_3trackers")
    b3 = rot.quat_rotate(three.nominal_relative_attitude_xyzw("st1", "st3"), [0.0, 0.0, 1.0])
    assert np.degrees(_angle_rad(np.array([0.0, 0.0, 1.0]), b3)) == pytest.approx(66.0, abs=1e-12)
    assert abs(b3[1]) < 1e-15  # about body y


def test_misalignment_sign_convention():
    scn = load_scenario("paper")
    theta = scn.true_misalignment_rotvec_rad("st1", "st2")
    np.testing.assert_allclose(theta, np.array([-60.0, 30.0, -90.0]) * AS, rtol=0, atol=1e-15)
    q_rel = scn.true_relative_attitude_xyzw("st1", "st2")
    q_nom = scn.nominal_relative_attitude_xyzw("st1", "st2")
    np.testing.assert_allclose(rot.quat_to_matrix(q_rel),
                               rot.rotvec_to_matrix(theta) @ rot.quat_to_matrix(q_nom), atol=1e-15)
    # to first order theta = -epsilon of the paper, epsilon = (1, -0.5, 1.5) arcmin
    eps_paper = np.array([1.0, -0.5, 1.5]) * 60.0 * AS
    np.testing.assert_allclose(theta, -eps_paper, atol=1e-15)
    three = load_scenario("paper_3trackers")
    np.testing.assert_allclose(three.true_misalignment_rotvec_rad("st1", "st3"),
                               np.array([40.0, -20.0, 70.0]) * AS, atol=1e-15)
    # the general identity also holds between two misaligned trackers
    th23 = three.true_misalignment_rotvec_rad("st2", "st3")
    np.testing.assert_allclose(
        rot.quat_to_matrix(three.true_relative_attitude_xyzw("st2", "st3")),
        rot.rotvec_to_matrix(th23) @ rot.quat_to_matrix(three.nominal_relative_attitude_xyzw(
            "st2", "st3")), atol=1e-15)
    assert np.linalg.norm(th23) > 10 * AS


def test_simulated_attitudes_realise_the_true_relative_attitude():
    scn = load_scenario("catalog")  # orbit profile: the body turns, the relation must not
    s1, s2 = TrackerSimulator(scn, "st1"), TrackerSimulator(scn, "st2")
    r_rel = rot.quat_to_matrix(scn.true_relative_attitude_xyzw("st1", "st2"))
    for k in (0, 17, 54_000):
        t1, t2 = s1.truth(k), s2.truth(k)
        r1, r2 = rot.quat_to_matrix(t1.attitude_xyzw), rot.quat_to_matrix(t2.attitude_xyzw)
        np.testing.assert_allclose(r1.T @ r2, r_rel, atol=1e-14)


@pytest.mark.parametrize("name", ["thermal", "thermal_fast"])
def test_time_varying_misalignment_is_realised_by_the_simulated_attitudes(name):
    scn = load_scenario(name)
    s1, s2 = TrackerSimulator(scn, "st1"), TrackerSimulator(scn, "st2")
    spec = scn.tracker("st2")
    period = spec.misalignment_period_s
    q_nom = rot.quat_to_matrix(scn.nominal_relative_attitude_xyzw("st1", "st2"))
    for k in (0, 1, int(period * 2.5), int(period * 7.5)):
        t_s = s2.stamp_ns(k) / 1e9
        t1, t2 = s1.truth(k), s2.truth(k)
        r_rel = rot.quat_to_matrix(t1.attitude_xyzw).T @ rot.quat_to_matrix(t2.attitude_xyzw)
        theta = scn.true_misalignment_rotvec_rad("st1", "st2", t_s)
        np.testing.assert_allclose(r_rel, rot.rotvec_to_matrix(theta) @ q_nom, atol=1e-14)
    # st1 sits at the body axes, so θ(t) is φ(t): the constant part plus a ⊙ sin(2π t / T)
    quarter = scn.true_misalignment_rotvec_rad("st1", "st2", period / 4)
    zero = scn.true_misalignment_rotvec_rad("st1", "st2", 0.0)
    np.testing.assert_allclose((quarter - zero) / AS, [4.0, 3.0, 5.0], atol=1e-3)


def test_linear_drift_of_the_misalignment():
    scn = load_scenario("paper", overrides={
        "trackers": {"st2": {"misalignment_drift_arcsec_s": [0.01, -0.02, 0.0]}}})
    d = (scn.true_misalignment_rotvec_rad("st1", "st2", 100.0)
         - scn.true_misalignment_rotvec_rad("st1", "st2", 0.0))
    np.testing.assert_allclose(d / AS, [1.0, -2.0, 0.0], atol=1e-4)
    with pytest.raises(ValueError, match="misalignment_drift_arcsec_s"):
        load_scenario("paper", overrides={"misalignment_drift_arcsec_s": [200.0, 0.0, 0.0]})


def test_every_parameter_is_documented():
    # the TrackerSpec fields are the table; docs/parameters.md is generated from it
    # (test_parameter_docs.py keeps it current)
    specs = {s.name: s for s in sim_mod.TRACKER_SPEC_PARAMETERS}
    assert tuple(specs) == TrackerSpec.param_names()
    for key, spec in specs.items():
        assert spec.description, f"{key} has no description"
        if spec.kind is float:
            assert spec.low is not None and spec.high is not None, key


# ---------------------------------------------------------------------------------------------
# determinism, stamps, frames


@pytest.mark.parametrize("overrides", [
    {},
    {"noise_model": "isotropic", "profile": "orbit"},
    {"noise_model": "bounded_uniform", "misid_rate_per_exposure": 0.5},
    {"source": "catalog", "profile": "slew", "profile_rate_deg_s": 0.5,
     "misid_rate_per_exposure": 0.5},
])
def test_exposure_is_deterministic_and_order_independent(overrides):
    scn = load_scenario("paper", overrides)
    a, b = TrackerSimulator(scn, "st2"), TrackerSimulator(scn, "st2")
    ks = [0, 1, 2, 50, 999]
    first = [a.exposure(k) for k in ks]
    again = [b.exposure(k) for k in reversed(ks)][::-1]
    for x, y in zip(first, again):
        _assert_exposures_identical(x, y)
    _assert_exposures_identical(a.exposure(50), first[3])
    # different k and different trackers draw different numbers
    assert not np.array_equal(first[0].attitude_xyzw, first[1].attitude_xyzw)
    other = TrackerSimulator(scn, "st1").exposure(0)
    assert not np.array_equal(other.attitude_xyzw, first[0].attitude_xyzw)


def test_seeding_follows_the_documented_stream():
    spec = load_scenario("paper").tracker("st2")
    k = 123
    rng = np.random.default_rng([spec.seed, zlib.crc32(b"st2"), k])
    e0 = np.array(spec.attitude_error_bias_arcsec) * AS
    ke = np.array(spec.attitude_error_sigma_arcsec) * AS
    e_ref = e0 + ke * rng.standard_normal(3)
    xi = rng.random((2, 10))
    fov = np.radians(8.5)
    truth = TrackerSimulator(spec).truth(k)
    assert truth.attitude_error_rotvec_rad.tobytes() == e_ref.tobytes()
    np.testing.assert_allclose(truth.azimuth_rad, np.pi - 2 * np.pi * xi[0], atol=1e-15)
    np.testing.assert_allclose(truth.off_axis_rad, fov - 2 * fov * xi[1], atol=1e-15)
    other = load_scenario("paper", {"seed": 2}).simulator("st2").truth(k)
    assert other.attitude_error_rotvec_rad.tobytes() != e_ref.tobytes()


def test_stamps_lie_on_the_common_grid():
    scn = load_scenario("paper")
    sims = [TrackerSimulator(scn, n) for n in scn.tracker_names]
    for k in (0, 1, 7, 864_000):
        stamps = {s.exposure(k).stamp_ns for s in sims}
        assert stamps == {k * 100_000_000} == {s.stamp_ns(k) for s in sims}
    odd = TrackerSimulator(TrackerSpec(tracker_name="st9", rate_hz=3.0))
    assert odd.period_ns == 333_333_333 and odd.stamp_ns(3) == 999_999_999
    with pytest.raises(ValueError, match="integer >= 0"):
        odd.exposure(-1)
    with pytest.raises(ValueError, match="integer >= 0"):
        odd.stamp_ns(1.5)


@pytest.mark.parametrize("profile", ["inertial", "slew", "orbit"])
def test_trackers_share_the_spacecraft_attitude(profile):
    over = {"profile": profile, "profile_rate_deg_s": 1.5, "orbit_period_s": 600.0,
            "profile_axis_body": [1.0, 2.0, 2.0],
            "profile_initial_xyzw": list(rot.rotvec_to_quat([0.3, -1.0, 2.0]))}
    scn = load_scenario("paper_3trackers", over)
    sims = [TrackerSimulator(scn, n) for n in scn.tracker_names]
    for k in (0, 3, 2500):
        bodies = [s.truth(k).body_attitude_xyzw for s in sims]
        for b in bodies[1:]:
            assert b.tobytes() == bodies[0].tobytes()
        ref = spacecraft_attitude_xyzw(scn.tracker("st1"), k * 0.1)
        np.testing.assert_allclose(bodies[0], ref, atol=1e-15)
        np.testing.assert_allclose(scn.spacecraft_attitude_xyzw(k * 0.1), ref, atol=0)
        for s in sims:  # tracker attitude = body ∘ actual mounting
            q = rot.quat_multiply(bodies[0], s.spec.mounting_actual_xyzw)
            assert rot.angle_between_quats_rad(q, s.truth(k).attitude_xyzw) < 1e-15
    q0 = np.asarray(scn.tracker("st1").profile_initial_xyzw)
    turned = rot.angle_between_quats_rad(q0, spacecraft_attitude_xyzw(scn.tracker("st1"), 20.0))
    expected = {"inertial": 0.0, "slew": np.radians(30.0), "orbit": 2 * np.pi * 20.0 / 600.0}
    assert turned == pytest.approx(expected[profile], abs=1e-12)


@pytest.mark.parametrize("scenario", ["paper", "bounded", "catalog", "paper_3trackers"])
def test_true_vectors_match_catalogue_vectors_through_true_attitude(scenario):
    scn = load_scenario(scenario)
    for name in scn.tracker_names:
        s = TrackerSimulator(scn, name)
        for k in (0, 1, 4321):
            exp, truth = s.exposure_and_truth(k)
            r_true = rot.quat_to_matrix(truth.attitude_xyzw)
            np.testing.assert_allclose(truth.true_tracker_unit @ r_true.T,
                                       exp.stars.catalog_unit, atol=1e-12)
            np.testing.assert_allclose(truth.true_catalog_unit, exp.stars.catalog_unit,
                                       atol=0)
            assert truth.misidentified_index == -1 and not truth.blinded


@pytest.mark.parametrize("source", ["paper", "catalog"])
def test_exposure_is_valid_for_the_contract(source):
    scn = load_scenario("paper", {"source": source, "misid_rate_per_exposure": 0.3})
    for name in scn.tracker_names:
        for exp, truth in _exposures(TrackerSimulator(scn, name), range(30)):
            st = exp.stars
            q = exp.attitude_xyzw
            assert exp.tracker == name
            assert q.shape == (4,) and abs(np.linalg.norm(q) - 1.0) < 1e-15 and q[3] >= 0
            for v in (st.measured_unit, st.catalog_unit):
                assert np.all(np.isfinite(v))
                assert np.max(np.abs(np.linalg.norm(v, axis=1) - 1.0)) < 1e-12
            assert st.star_id.dtype == np.uint32 and st.magnitude.dtype == np.float32
            nonzero = st.star_id[st.star_id != 0]
            assert len(set(nonzero.tolist())) == nonzero.size  # a non-zero id at most once
            # the reported attitude is the true one times Exp(e)
            q_ref = rot.quat_multiply(truth.attitude_xyzw,
                                      rot.rotvec_to_quat(truth.attitude_error_rotvec_rad))
            assert rot.angle_between_quats_rad(q_ref, q) < 1e-15


def test_paper_stars_fill_the_field_and_are_not_catalogue_stars():
    scn = load_scenario("paper")
    for name, m in (("st1", 5), ("st2", 10)):
        offs, azs = [], []
        for exp, truth in _exposures(TrackerSimulator(scn, name), range(300)):
            assert exp.stars.count == m
            assert np.all(exp.stars.star_id == 0) and np.all(np.isnan(exp.stars.magnitude))
            offs.append(truth.off_axis_rad)
            azs.append(truth.azimuth_rad)
        off_deg, az = np.degrees(np.concatenate(offs)), np.concatenate(azs)
        # beta uniform in [-8.5, 8.5] deg, alpha uniform in [-pi, pi]
        assert np.all(np.abs(off_deg) <= 8.5) and off_deg.min() < -8.3 and off_deg.max() > 8.3
        assert np.mean(off_deg) == pytest.approx(0.0, abs=0.5)
        assert np.std(off_deg) == pytest.approx(17.0 / np.sqrt(12.0), rel=0.05)
        assert np.all(np.abs(az) <= np.pi) and np.std(az) == pytest.approx(
            2 * np.pi / np.sqrt(12.0), rel=0.05)


# ---------------------------------------------------------------------------------------------
# noise models


def _collect(sim, n):
    meas, truths = [], []
    for exp, truth in _exposures(sim, range(n)):
        meas.append(exp.stars.measured_unit)
        truths.append(truth)
    merged = SimpleNamespace(**{k: np.concatenate([getattr(t, k) for t in truths]) for k in
                                ("true_tracker_unit", "azimuth_rad", "off_axis_rad")})
    return np.concatenate(meas), merged, truths


@pytest.mark.parametrize("source", ["paper", "catalog"])
def test_polar_angle_noise_statistics(source):
    scn = load_scenario("paper", {"source": source})
    meas, truth, _ = _collect(TrackerSimulator(scn, "st2"), 1500)
    d_beta, d_alpha = _polar_errors(meas, truth)
    n = d_beta.size
    assert n >= 10_000
    se = 0.5 / np.sqrt(n)  # standard error of the mean, arcsec
    # delta-beta = delta-beta0 + k f2: mean 1", sigma 0.5"
    assert np.mean(d_beta) / AS == pytest.approx(1.0, abs=5 * se + 1e-4)
    assert np.std(d_beta) / AS == pytest.approx(0.5, rel=0.03)
    far = np.abs(truth.off_axis_rad) > np.radians(1.0)  # 1/sin(beta) amplifies rounding
    assert np.mean(d_alpha[far]) / AS == pytest.approx(1.0, abs=5 * 0.5 / np.sqrt(far.sum()))
    assert np.std(d_alpha[far]) / AS == pytest.approx(0.5, rel=0.03)


def test_isotropic_noise_statistics():
    scn = load_scenario("paper", {"noise_model": "isotropic", "noise_sigma_arcsec": 2.0})
    meas, truth, _ = _collect(TrackerSimulator(scn, "st2"), 1500)
    d_beta, d_alpha = _polar_errors(meas, truth)
    d_alpha_tangent = d_alpha * np.sin(truth.off_axis_rad)
    se = 2.0 / np.sqrt(d_beta.size)
    for comp in (d_beta, d_alpha_tangent):  # no bias, 2" per tangent axis
        assert np.mean(comp) / AS == pytest.approx(0.0, abs=5 * se)
        assert np.std(comp) / AS == pytest.approx(2.0, rel=0.03)
    assert abs(np.corrcoef(d_beta, d_alpha_tangent)[0, 1]) < 0.05
    # the angular error is Rayleigh: mean square = 2 sigma^2
    ang = _angle_rad(meas, truth.true_tracker_unit) / AS
    assert np.mean(ang**2) == pytest.approx(8.0, rel=0.05)


@pytest.mark.parametrize("source", ["paper", "catalog"])
def test_bounded_noise_never_exceeds_its_bound(source):
    scn = load_scenario("bounded", {"source": source})
    meas, truth, _ = _collect(TrackerSimulator(scn, "st2"), 1500)
    ang = _angle_rad(meas, truth.true_tracker_unit) / AS
    chord = np.linalg.norm(meas - truth.true_tracker_unit, axis=1) / AS
    assert ang.max() <= 3.0 * 0.999 + 1e-9 and chord.max() <= ang.max() + 1e-9
    assert ang.max() > 0.99 * 3.0 * 0.999  # the bound is actually approached
    # uniform in the disk: P(r < R/2) = 1/4
    assert np.mean(ang < 0.5 * 3.0 * 0.999) == pytest.approx(0.25, abs=0.02)


def test_attitude_error_statistics():
    scn = load_scenario("paper")
    spec = scn.tracker("st2")
    e = []
    for exp, truth in _exposures(TrackerSimulator(spec), range(3000)):
        q_err = rot.quat_multiply(rot.quat_conjugate(truth.attitude_xyzw), exp.attitude_xyzw)
        e_meas = rot.quat_to_rotvec(q_err)
        np.testing.assert_allclose(e_meas, truth.attitude_error_rotvec_rad, atol=1e-14)
        e.append(e_meas / AS)
    e = np.array(e)
    sig = np.array([45.0, 45.0, 6.0])
    se = sig / np.sqrt(len(e))  # standard error of the mean per axis, arcsec
    assert np.all(np.abs(e.mean(axis=0) - [-5.0, 5.0, -5.0]) < 5 * se)
    np.testing.assert_allclose(e.std(axis=0), sig, rtol=0.05)


def test_zero_noise_measures_the_true_vectors():
    over = {"noise_sigma_arcsec": 0.0, "bias_azimuth_arcsec": 0.0, "bias_off_axis_arcsec": 0.0,
            "attitude_error_bias_arcsec": [0.0, 0.0, 0.0],
            "attitude_error_sigma_arcsec": [0.0, 0.0, 0.0]}
    for model in ("polar_angles", "isotropic"):
        scn = load_scenario("paper", {**over, "noise_model": model})
        exp, truth = TrackerSimulator(scn, "st2").exposure_and_truth(3)
        np.testing.assert_allclose(exp.stars.measured_unit, truth.true_tracker_unit, atol=1e-15)
        assert rot.angle_between_quats_rad(exp.attitude_xyzw, truth.attitude_xyzw) < 1e-15


# ---------------------------------------------------------------------------------------------
# catalog source, misidentification, Sun


def test_catalog_mode_returns_real_stars_inside_the_field():
    cat = load_catalog()
    scn = load_scenario("catalog")
    fov = np.radians(8.5)
    counts = []
    for name in scn.tracker_names:
        s = TrackerSimulator(scn, name)
        for k in (0, 1000, 13_500, 27_000, 40_500):
            exp, truth = s.exposure_and_truth(k)
            st = exp.stars
            counts.append(st.count)
            assert 1 <= st.count <= 10
            boresight = rot.quat_to_matrix(truth.attitude_xyzw)[:, 2]
            want = cat.cone(boresight, fov, 6.0)[:10]  # the 10 brightest in the field
            np.testing.assert_array_equal(st.star_id, cat.hr[want])
            np.testing.assert_array_equal(st.magnitude, cat.vmag[want])
            np.testing.assert_array_equal(st.catalog_unit, cat.unit_icrf[want])
            assert np.all(st.magnitude <= 6.0) and np.all(np.diff(st.magnitude) >= 0)
            assert np.all(_angle_rad(st.catalog_unit, boresight) <= fov)
            assert np.all(truth.off_axis_rad <= fov)
            # measured vectors are within a few sigma of the true ones
            assert np.all(_angle_rad(st.measured_unit, truth.true_tracker_unit) < 5 * AS)
    assert np.mean(counts) > 9


@pytest.mark.parametrize("source", ["paper", "catalog"])
def test_misidentification_rate_and_content(source):
    rate = 0.2
    base = load_scenario("paper", {"source": source})
    scn = load_scenario("paper", {"source": source, "misid_rate_per_exposure": rate})
    s, s0 = TrackerSimulator(scn, "st2"), TrackerSimulator(base, "st2")
    cat = load_catalog()
    n, hits = 1000, 0
    fov = np.radians(8.5)
    for k in range(n):
        exp, truth = s.exposure_and_truth(k)
        clean = s0.exposure(k)
        # the misidentification draws come last: nothing else changes
        assert exp.stars.measured_unit.tobytes() == clean.stars.measured_unit.tobytes()
        assert exp.attitude_xyzw.tobytes() == clean.attitude_xyzw.tobytes()
        j = truth.misidentified_index
        rows = np.arange(exp.stars.count) != j
        np.testing.assert_array_equal(exp.stars.catalog_unit[rows], clean.stars.catalog_unit[rows])
        if j < 0:
            np.testing.assert_array_equal(exp.stars.catalog_unit, clean.stars.catalog_unit)
            continue
        hits += 1
        wrong = exp.stars.catalog_unit[j]
        assert _angle_rad(wrong, truth.true_catalog_unit[j]) > 1e-6
        boresight = rot.quat_to_matrix(truth.attitude_xyzw)[:, 2]
        if source == "paper":
            assert exp.stars.star_id[j] == 0
            assert _angle_rad(wrong, boresight) <= fov + 1e-12
        else:
            hr = int(exp.stars.star_id[j])
            i = cat.index_of_hr(hr)
            assert hr != int(truth.true_star_id[j]) and hr not in truth.true_star_id
            np.testing.assert_array_equal(wrong, cat.unit_icrf[i])
            assert exp.stars.magnitude[j] == cat.vmag[i] and cat.vmag[i] <= 6.0
            assert _angle_rad(wrong, boresight) <= 2 * fov + 1e-12
    se = np.sqrt(rate * (1 - rate) / n)
    assert hits / n == pytest.approx(rate, abs=4 * se)
    always = load_scenario("paper", {"source": source, "misid_rate_per_exposure": 1.0})
    assert all(TrackerSimulator(always, "st1").truth(k).misidentified_index >= 0
               for k in range(20))


@pytest.mark.parametrize("source", ["paper", "catalog"])
def test_sun_exclusion_blinds_the_tracker_looking_at_the_sun(source):
    # body inertial at identity: st1 looks along icrf +z, st2 66 deg away
    scn = load_scenario("paper", {"source": source, "sun_direction_icrf": [0.0, 0.3, 1.0],
                                  "sun_exclusion_deg": 30.0})
    e1, t1 = TrackerSimulator(scn, "st1").exposure_and_truth(4)
    e2, t2 = TrackerSimulator(scn, "st2").exposure_and_truth(4)
    assert t1.blinded and e1.stars.count == 0 and e1.stars.measured_unit.shape == (0, 3)
    assert e1.stamp_ns == 400_000_000 and abs(np.linalg.norm(e1.attitude_xyzw) - 1) < 1e-15
    assert not t2.blinded and e2.stars.count > 0
    # the Sun 40 deg from the boresight is outside a 30 deg exclusion
    off = load_scenario("paper", {"source": source, "sun_exclusion_deg": 30.0,
                                  "sun_direction_icrf": [0.0, np.sin(np.radians(40.0)),
                                                         np.cos(np.radians(40.0))]})
    assert TrackerSimulator(off, "st1").exposure(4).stars.count > 0


# ---------------------------------------------------------------------------------------------
# parameters, scenarios


@pytest.mark.parametrize("key, value", [
    ("rate_hz", 0.0), ("rate_hz", -1.0), ("rate_hz", "10"), ("rate_hz", float("nan")),
    ("start_index", -1), ("seed", -1), ("seed", 1.5), ("seed", True),
    ("source", "hipparcos"),
    ("mounting_xyzw", [0.0, 0.0, 0.0, 2.0]), ("mounting_xyzw", [0.0, 0.0, 1.0]),
    ("mounting_xyzw", "identity"),
    ("true_misalignment_rotvec_arcsec", [1.0, 2.0]),
    ("true_misalignment_rotvec_arcsec", [40000.0, 0.0, 0.0]),
    ("fov_half_angle_deg", 0.0), ("fov_half_angle_deg", 50.0),
    ("stars_per_frame", 0), ("stars_per_frame", 2.5),
    ("magnitude_limit", 11.0), ("noise_model", "gaussian"), ("noise_sigma_arcsec", -0.1),
    ("bias_azimuth_arcsec", float("inf")), ("noise_bound_arcsec", -3.0),
    ("attitude_error_bias_arcsec", [0.0, 0.0, float("nan")]),
    ("attitude_error_sigma_arcsec", [45.0, -45.0, 6.0]),
    ("misid_rate_per_exposure", 1.5), ("profile", "tumble"),
    ("profile_initial_xyzw", [0.0, 0.0, 0.0, 0.0]), ("profile_axis_body", [0.0, 0.0, 0.0]),
    ("profile_rate_deg_s", 45.0), ("orbit_period_s", 0.0),
    ("sun_direction_icrf", [0.0, 0.0, 0.0]), ("sun_exclusion_deg", 180.0),
    ("tracker_name", "1st"), ("tracker_name", ""), ("tracker_name", "st/2"),
])
def test_invalid_parameter_raises_naming_the_key(key, value):
    params = {"tracker_name": "st2", key: value}
    with pytest.raises(ValueError, match=f"`{key}`"):
        TrackerSpec.from_params(params)


def test_unknown_and_missing_keys():
    with pytest.raises(ValueError, match="fov_deg"):
        TrackerSpec.from_params({"tracker_name": "st1", "fov_deg": 8.5})
    with pytest.raises(ValueError, match="`tracker_name`"):
        TrackerSpec.from_params({"rate_hz": 10.0})
    with pytest.raises(ValueError, match="fov_deg"):
        load_scenario("paper", {"fov_deg": 8.0})


def test_spec_round_trip_and_normalisation():
    spec = TrackerSpec.from_params({"tracker_name": "stx", "mounting_xyzw": [0, 0, 0, 1.0000004],
                                    "profile_axis_body": [0, 0, 2], "seed": np.int64(5),
                                    "rate_hz": 4})
    assert spec.mounting_xyzw == (0.0, 0.0, 0.0, 1.0) and spec.profile_axis_body == (0, 0, 1.0)
    assert spec.rate_hz == 4.0 and isinstance(spec.rate_hz, float) and spec.seed == 5
    assert TrackerSpec.from_params(spec.to_params()) == spec
    assert set(TrackerSpec.defaults()) == set(TrackerSpec.param_names()) - {"tracker_name"}


def test_scenario_precedence_and_overrides(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text(
        "name: mine\n"
        "noise_sigma_arcsec: 2.0\n"
        "stars_per_frame: 7\n"
        "trackers:\n"
        "  - {tracker_name: a}\n"
        "  - {tracker_name: b, stars_per_frame: 3}\n"
    )
    scn = load_scenario(str(path))
    assert scn.name == "mine"
    assert scn.tracker("a").stars_per_frame == 7 and scn.tracker("b").stars_per_frame == 3
    assert scn.tracker("a").noise_sigma_arcsec == 2.0
    assert scn.tracker("a").fov_half_angle_deg == 8.5  # default
    ov = load_scenario(path, {"stars_per_frame": 4, "name": "mine2",
                              "trackers": {"b": {"noise_sigma_arcsec": 0.1}}})
    assert ov.name == "mine2"
    assert [t.stars_per_frame for t in ov.trackers] == [4, 4]
    assert ov.tracker("b").noise_sigma_arcsec == 0.1 and ov.tracker("a").noise_sigma_arcsec == 2.0
    with pytest.raises(ValueError, match="unknown tracker"):
        load_scenario(path, {"trackers": {"zz": {"seed": 3}}})
    with pytest.raises(KeyError, match="no tracker 'c'"):
        scn.tracker("c")


def test_scenario_rejects_inconsistent_spacecraft_keys():
    with pytest.raises(ValueError, match="`rate_hz`"):
        scenario_from_tracker_params([{"tracker_name": "a"},
                                      {"tracker_name": "b", "rate_hz": 5.0}])
    with pytest.raises(ValueError, match="`profile`"):
        load_scenario("paper", {"trackers": {"st2": {"profile": "orbit"}}})
    with pytest.raises(ValueError, match="unique"):
        scenario_from_tracker_params([{"tracker_name": "a"}, {"tracker_name": "a"}])
    with pytest.raises(ValueError, match="non-empty"):
        Scenario(name="empty", trackers=())


def test_unknown_scenario_lists_the_available_ones(tmp_path):
    with pytest.raises(ValueError, match="available: .*paper"):
        load_scenario("no_such_scenario")
    with pytest.raises(ValueError, match="does not exist"):
        load_scenario(str(tmp_path / "missing.yaml"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\ntrackers: []\n")
    with pytest.raises(ValueError, match="`trackers` must be a non-empty list"):
        load_scenario(bad)


def test_simulator_constructors_agree():
    scn = load_scenario("paper")
    a = TrackerSimulator(scn, "st2")
    b = TrackerSimulator(scn.tracker("st2"))
    c = scn.simulator("st2")
    for s in (b, c):
        _assert_exposures_identical(a.exposure(11), s.exposure(11))
    with pytest.raises(ValueError, match="name is missing"):
        TrackerSimulator(scn)
    with pytest.raises(ValueError, match="does not match"):
        TrackerSimulator(scn.tracker("st2"), "st1")
