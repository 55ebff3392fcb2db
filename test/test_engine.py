"""Engine: stamp synchronisation, drops counted by reason, persistence, determinism."""

import json

import numpy as np
import pytest

from startracker_align.core.config import AlignmentConfig
from startracker_align.core.engine import (AlignmentEngine, StateError, load_state_file,
                                           save_state_file)
from startracker_align.core.rotations import ARCSEC_PER_RAD
from startracker_align.core.simulator import load_scenario
from startracker_align.core.types import StarFrame


def _cfg(**over):
    scn = load_scenario("paper")
    q_nom = scn.nominal_relative_attitude_xyzw("st1", "st2")
    base = {"reference_tracker": "st1", "trackers": ["st2"],
            "st1": {"measurement_bound_arcsec": 3.0, "noise_sigma_arcsec": 0.5,
                    "noise_model": "polar_angles"},
            "st2": {"measurement_bound_arcsec": 3.0, "noise_sigma_arcsec": 0.5,
                    "noise_model": "polar_angles", "nominal_relative_attitude": list(q_nom)}}
    base.update(over)
    return AlignmentConfig.from_params(base), scn


def _feed(engine, scn, ks, order=("a1", "s1", "a2", "s2")):
    sims = {"st1": scn.simulator("st1"), "st2": scn.simulator("st2")}
    out = []
    for k in ks:
        e = {t: sims[t].exposure(k) for t in sims}
        for tag in order:
            t = "st" + tag[1]
            if tag[0] == "a":
                out += engine.add_attitude(t, e[t].stamp_ns, e[t].attitude_xyzw)
            else:
                out += engine.add_stars(t, e[t].stamp_ns, e[t].stars)
    return out


def test_matched_exposures_update_once_each_in_any_message_order():
    cfg, scn = _cfg()
    a, b = AlignmentEngine(cfg), AlignmentEngine(cfg)
    ua = _feed(a, scn, range(20))
    ub = _feed(b, scn, range(20), order=("s2", "a1", "a2", "s1"))
    assert len(ua) == len(ub) == 20
    np.testing.assert_array_equal(ua[-1].misalignment_rotvec_rad, ub[-1].misalignment_rotvec_rad)
    assert [u.stamp_ns for u in ua] == [scn.simulator("st2").stamp_ns(k) for k in range(20)]
    theta = scn.true_misalignment_rotvec_rad("st1", "st2")
    assert np.linalg.norm(ua[-1].misalignment_rotvec_rad - theta) * ARCSEC_PER_RAD < 3.0


def test_outputs_follow_the_contract_relations():
    cfg, scn = _cfg()
    u = _feed(AlignmentEngine(cfg), scn, range(5))[-1]
    from startracker_align.core.rotations import quat_multiply, quat_to_rotvec, rotvec_to_quat
    np.testing.assert_allclose(u.misalignment_xyzw, rotvec_to_quat(u.misalignment_rotvec_rad),
                               atol=1e-15)
    q_nom = np.asarray(cfg.tracker("st2").nominal_relative_attitude)
    rel = quat_multiply(u.misalignment_xyzw, q_nom)
    assert abs(abs(rel @ u.relative_attitude_xyzw) - 1) < 1e-12
    np.testing.assert_allclose(quat_to_rotvec(u.misalignment_xyzw), u.misalignment_rotvec_rad,
                               atol=1e-15)
    np.testing.assert_allclose(u.ellipsoid_rad2, u.ellipsoid_rad2.T)
    assert u.reference == "st1" and u.tracker == "st2" and u.guaranteed


def test_drops_are_counted_by_reason_and_leave_the_estimate():
    cfg, scn = _cfg()
    eng = AlignmentEngine(cfg)
    last = _feed(eng, scn, range(5))[-1]
    e = scn.simulator("st2").exposure(3)
    assert eng.add_attitude("st2", e.stamp_ns, e.attitude_xyzw) == []       # old stamp
    assert eng.add_attitude("st9", 10**12, np.array([0, 0, 0, 1.0])) == []  # unknown tracker
    assert eng.add_attitude("st1", 10**12, np.array([0, 0, 0, 2.0])) == []  # not unit
    bad = StarFrame(np.array([[np.nan, 0, 1.0]]), np.array([[0, 0, 1.0]]))
    assert eng.add_stars("st1", 10**12, bad) == []
    dup = StarFrame(np.array([[0, 0, 1.0], [0, 1.0, 0]]), np.array([[0, 0, 1.0], [0, 1.0, 0]]),
                    star_id=np.array([7, 7], np.uint32))
    assert eng.add_stars("st1", 10**12, dup) == []
    many = StarFrame(np.tile([[0, 0, 1.0]], (cfg.max_stars_per_frame + 1, 1)),
                     np.tile([[0, 0, 1.0]], (cfg.max_stars_per_frame + 1, 1)))
    assert eng.add_stars("st1", 10**12, many) == []
    c = eng.counters
    assert c["st2"]["stamp_out_of_order"] == 1 and c["st9"]["unknown_tracker"] == 1
    assert c["st1"]["bad_attitude"] == 1 and c["st1"]["non_finite_value"] == 1
    assert c["st1"]["duplicate_star_id"] == 1 and c["st1"]["too_many_stars"] == 1
    np.testing.assert_array_equal(eng.outputs()[0].misalignment_rotvec_rad,
                                  last.misalignment_rotvec_rad)


def test_future_and_old_stamps_against_receive_time():
    cfg, scn = _cfg(stamp_max_age_s=10.0)
    eng = AlignmentEngine(cfg)
    e = scn.simulator("st1").exposure(100)
    assert eng.add_attitude("st1", e.stamp_ns, e.attitude_xyzw,
                            receive_ns=e.stamp_ns - 5 * 10**9) == []
    assert eng.add_attitude("st1", e.stamp_ns, e.attitude_xyzw,
                            receive_ns=e.stamp_ns + 60 * 10**9) == []
    assert eng.counters["st1"]["stamp_in_future"] == 1
    assert eng.counters["st1"]["stamp_too_old"] == 1


def test_unmatched_exposures_are_dropped_after_timeout_and_counted():
    cfg, scn = _cfg(sync_timeout_s=0.5)
    eng = AlignmentEngine(cfg)
    s1, s2 = scn.simulator("st1"), scn.simulator("st2")
    for k in range(10):
        e1 = s1.exposure(k)
        eng.add_attitude("st1", e1.stamp_ns, e1.attitude_xyzw)
        eng.add_stars("st1", e1.stamp_ns, e1.stars)
        if k % 2 == 0:  # st2 loses every other exposure's stars
            e2 = s2.exposure(k)
            eng.add_attitude("st2", e2.stamp_ns, e2.attitude_xyzw)
            eng.add_stars("st2", e2.stamp_ns, e2.stars)
    assert eng.pairs["st2"].frames == 5
    assert eng.counters["st1"]["unmatched_exposure"] >= 3


def test_state_round_trip_and_mismatch_refused(tmp_path):
    cfg, scn = _cfg()
    eng = AlignmentEngine(cfg)
    last = _feed(eng, scn, range(8))[-1]
    path = tmp_path / "state.json"
    save_state_file(path, eng.state_dict())
    fresh = AlignmentEngine(cfg)
    fresh.load_state_dict(load_state_file(path))
    np.testing.assert_array_equal(fresh.outputs()[0].misalignment_rotvec_rad,
                                  last.misalignment_rotvec_rad)
    assert fresh.pairs["st2"].frames == 8
    # continuing from the loaded state equals continuing the original
    a = _feed(eng, scn, range(8, 12))[-1]
    b = _feed(fresh, scn, range(8, 12))[-1]
    np.testing.assert_array_equal(a.misalignment_rotvec_rad, b.misalignment_rotvec_rad)
    other_cfg, _ = _cfg(pairing="paper")
    with pytest.raises(StateError, match="other"):
        AlignmentEngine(other_cfg).load_state_dict(load_state_file(path))
    path.write_text(path.read_text()[:40])
    with pytest.raises(StateError, match="corrupt"):
        load_state_file(path)
    d = eng.state_dict()
    d["version"] = 99
    with pytest.raises(StateError, match="version"):
        AlignmentEngine(cfg).load_state_dict(json.loads(json.dumps(d)))


def test_q_nom_from_first_attitudes_when_absent():
    cfg, scn = _cfg()
    params = {"reference_tracker": "st1", "trackers": ["st2"],
              "st1.noise_model": "polar_angles", "st2.noise_model": "polar_angles",
              "st1.noise_sigma_arcsec": 0.5, "st2.noise_sigma_arcsec": 0.5}
    eng = AlignmentEngine(AlignmentConfig.from_params(params))
    u = _feed(eng, scn, range(40))[-1]
    q_nom = eng.pairs["st2"].q_nom
    from startracker_align.core.rotations import quat_multiply
    truth = scn.true_relative_attitude_xyzw("st1", "st2")
    rel_err = quat_multiply(u.relative_attitude_xyzw, np.array([-1, -1, -1, 1.0]) * truth)
    assert q_nom is not None
    assert 2 * np.linalg.norm(rel_err[:3]) * ARCSEC_PER_RAD < 3.0


def test_three_trackers_each_pair_on_its_own():
    scn = load_scenario("paper_3trackers")
    params = {"reference_tracker": "st1", "trackers": ["st2", "st3"]}
    for t in ("st1", "st2", "st3"):
        params[f"{t}.noise_model"] = "polar_angles"
        params[f"{t}.noise_sigma_arcsec"] = 0.5
    for t in ("st2", "st3"):
        params[f"{t}.nominal_relative_attitude"] = list(
            scn.nominal_relative_attitude_xyzw("st1", t))
    eng = AlignmentEngine(AlignmentConfig.from_params(params))
    sims = {t: scn.simulator(t) for t in ("st1", "st2", "st3")}
    last = {}
    for k in range(30):
        for t in ("st3", "st1", "st2"):
            e = sims[t].exposure(k)
            for u in (eng.add_attitude(t, e.stamp_ns, e.attitude_xyzw)
                      + eng.add_stars(t, e.stamp_ns, e.stars)):
                last[u.tracker] = u
    for t in ("st2", "st3"):
        err = last[t].misalignment_rotvec_rad - scn.true_misalignment_rotvec_rad("st1", t)
        assert np.linalg.norm(err) * ARCSEC_PER_RAD < 3.0
        assert last[t].frames == 30


def test_reference_exposures_used_by_one_pair_are_not_counted_lost_when_another_is_silent():
    scn = load_scenario("paper_3trackers")
    params = {"reference_tracker": "st1", "trackers": ["st2", "st3"], "sync_timeout_s": 0.5}
    for t in ("st2", "st3"):
        params[f"{t}.nominal_relative_attitude"] = list(
            scn.nominal_relative_attitude_xyzw("st1", t))
    eng = AlignmentEngine(AlignmentConfig.from_params(params))
    sims = {t: scn.simulator(t) for t in ("st1", "st2")}  # st3 silent
    for k in range(20):
        for t, sim in sims.items():
            e = sim.exposure(k)
            eng.add_attitude(t, e.stamp_ns, e.attitude_xyzw)
            eng.add_stars(t, e.stamp_ns, e.stars)
    assert eng.pairs["st2"].frames == 20
    assert eng.counters["st1"].get("unmatched_exposure", 0) == 0


@pytest.mark.parametrize("estimator", ["hybrid", "gls", "guaranteed", "naive"])
def test_an_update_that_leaves_a_non_finite_estimate_is_rolled_back_and_counted(estimator):
    cfg, scn = _cfg(estimator=estimator)
    eng, clean = AlignmentEngine(cfg), AlignmentEngine(cfg)
    _feed(eng, scn, range(4))
    _feed(clean, scn, range(4))
    est = eng.pairs["st2"].estimator
    real_update = est.update

    def update_then_break(ctx):         # a real update (state replaced), then a NaN estimate
        report = real_update(ctx)
        est.theta_rad = np.full(3, np.nan)
        return report

    est.update = update_then_break
    assert _feed(eng, scn, [4]) == []
    assert eng.counters["st2"]["numerical_failure"] == 1
    # the failed exposure left nothing behind: the state is the one before it
    assert eng.state_dict() == clean.state_dict()
    # and it continues as if that exposure had never come
    est.update = real_update
    _feed(eng, scn, [5])
    _feed(clean, scn, [5])
    assert eng.state_dict()["pairs"]["st2"]["estimator"] == \
        clean.state_dict()["pairs"]["st2"]["estimator"]
