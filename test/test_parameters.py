"""One source per rule: the parameter tables, the tracker-name rule, the unit-quaternion check."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, strategies as st

from startracker_align.bags import discover_trackers
from startracker_align.core import rotations as rot
from startracker_align.core.config import (GLOBAL_PARAMETERS, TRACKER_PARAMETERS,
                                           AlignmentConfig, TrackerConfig)
from startracker_align.core.engine import AlignmentEngine
from startracker_align.core.names import (TRACKER_NAME_PATTERN, is_tracker_name,
                                          validate_tracker_name)
from startracker_align.core.parameters import (ParameterSpec, UnknownParameterError,
                                               check_known, parameters_text,
                                               unknown_parameters_message)
from startracker_align.core.simulator import (TRACKER_SPEC_PARAMETERS, TrackerSpec,
                                              load_scenario)

ATTITUDE = 'geometry_msgs/msg/QuaternionStamped'
STARS = 'sensor_msgs/msg/PointCloud2'


# -- the table is the dataclass ------------------------------------------------------------

def test_dataclass_defaults_are_the_table_defaults():
    cfg = AlignmentConfig()
    for spec in GLOBAL_PARAMETERS:
        value = getattr(cfg, spec.name)
        assert value == spec.default, spec.name
    tc = TrackerConfig("st2")
    assert math.isnan(next(s for s in TRACKER_PARAMETERS
                           if s.name == "noise_sigma_arcsec").default)
    assert tc.noise_sigma_arcsec == pytest.approx(3.0 / 6.0)  # NaN: bound / 6
    assert tc.nominal_relative_attitude is None  # empty: from the first exposure
    # from_params with nothing given is the dataclass default, trackers filled in
    built = AlignmentConfig.from_params({})
    assert {s.name: getattr(built, s.name) for s in GLOBAL_PARAMETERS} == \
        {s.name: s.default for s in GLOBAL_PARAMETERS}
    spec = TrackerSpec("st1")
    assert spec.to_params() == {"tracker_name": "st1", **TrackerSpec.defaults()}
    assert [s.name for s in TRACKER_SPEC_PARAMETERS] == list(TrackerSpec.param_names())


def test_every_float_row_has_a_unit_or_is_dimensionless_and_a_range():
    dimensionless = {"misid_rate_per_exposure"}
    for spec in GLOBAL_PARAMETERS + TRACKER_PARAMETERS + TRACKER_SPEC_PARAMETERS:
        if spec.kind is float:
            assert spec.low is not None and spec.high is not None, spec.name
            assert spec.unit or spec.name in dimensionless, spec.name
            assert spec.full_description.endswith(f"[{spec.unit}]") or not spec.unit


@pytest.mark.parametrize("spec, value, expected", [
    (ParameterSpec("x_s", float, 1.0, "d", 0.0, 2.0, low_open=True), 2, 2.0),
    (ParameterSpec("n", int, 1, "d", 1, 5), np.int64(3), 3),
    (ParameterSpec("q", list, (0.0, 0.0, 0.0, 1.0), "d", items=float, length=4,
                   vector=None), [0, 0, 0, 1], (0.0, 0.0, 0.0, 1.0)),
])
def test_check_converts_reference_values(spec, value, expected):
    out = spec.check(value)
    assert out == expected and type(out) is type(expected)


@pytest.mark.parametrize("spec, value, message", [
    (ParameterSpec("x_s", float, 1.0, "d", 0.0, 2.0, low_open=True), 0.0,
     "x_s: expected > 0 and <= 2, got 0.0"),
    (ParameterSpec("x_s", float, 1.0, "d", 0.0, 2.0), "1", "x_s: expected a number in [0, 2]"),
    (ParameterSpec("x_s", float, 1.0, "d", 0.0, 2.0), math.inf, "expected a finite number"),
    (ParameterSpec("n", int, 1, "d", 1, 5), True, "n: expected an integer in [1, 5]"),
    (ParameterSpec("m", str, "a", "d", choices=("a", "b")), "c", "m: expected one of"),
])
def test_check_refuses_naming_the_key(spec, value, message):
    with pytest.raises(ValueError) as info:
        spec.check(value)
    assert message in str(info.value)


def test_help_text_shows_units_ranges_and_read_only():
    text = parameters_text(GLOBAL_PARAMETERS)
    line = next(ln for ln in text.splitlines() if ln.split()[0] == "initial_bound_arcmin")
    assert line.split()[1:5] == ["arcmin", "30", "(0,", "600]"]
    line = next(ln for ln in text.splitlines() if ln.split()[0] == "diagnostics_period_s")
    assert "[0.05, 60]" in line and " yes " in line


# -- unknown names ---------------------------------------------------------------------------

def test_unknown_names_are_refused_with_the_nearest_known_one():
    with pytest.raises(UnknownParameterError) as info:
        AlignmentConfig.from_params({"estimatr": "gls", "st2.noise_modle": "isotropic",
                                     "colour": "red"})
    assert str(info.value) == ("unknown parameter(s): colour, estimatr (did you mean "
                               "estimator?), st2.noise_modle (did you mean st2.noise_model?)")
    assert info.value.names == ("colour", "estimatr", "st2.noise_modle")
    # a tracker that is not configured has no parameters
    with pytest.raises(UnknownParameterError, match=r"st3\.noise_model \(did you mean"):
        AlignmentConfig.from_params({"st3.noise_model": "isotropic"})
    with pytest.raises(UnknownParameterError, match=r"rate_h \(did you mean rate_hz\?\)"):
        TrackerSpec.from_params({"tracker_name": "st1", "rate_h": 10.0})


def test_ros_own_parameters_are_allowed_everywhere():
    ros = {"use_sim_time": True, "start_type_description_service": True,
           "qos_overrides./st1/stars.subscription.depth": 10}
    assert AlignmentConfig.from_params(ros) == AlignmentConfig.from_params({})
    assert TrackerSpec.from_params({"tracker_name": "st1", **ros}) == TrackerSpec("st1")
    check_known(ros, [])


def test_unknown_message_without_a_close_name_names_it_alone():
    assert unknown_parameters_message(["zzz"], ["estimator"]) == "unknown parameter(s): zzz"


# -- one tracker-name rule ---------------------------------------------------------------------

@pytest.mark.parametrize("name", ["_st1", "1st", "st-1", "st/1", "st.1", "", "st\u00e91", "st 1"])
def test_bad_tracker_names_are_refused_by_every_user_of_the_rule(name):
    with pytest.raises(ValueError, match="expected a tracker name"):
        AlignmentConfig.from_params({"reference_tracker": name})
    with pytest.raises(ValueError, match="expected a tracker name"):
        AlignmentConfig.from_params({"trackers": [name]})
    with pytest.raises(ValueError, match="`tracker_name`"):
        TrackerSpec(name)
    assert discover_trackers({f"/{name}/attitude": ATTITUDE, f"/{name}/stars": STARS}) == {}


@given(st.text(alphabet="ab1_-./\u00e9 Z", max_size=6))
def test_config_simulator_and_discovery_agree_on_tracker_names(name):
    accepted = is_tracker_name(name)
    try:
        AlignmentConfig.from_params({"reference_tracker": name, "trackers": ["zz9"]})
        by_config = True
    except ValueError:
        by_config = False
    try:
        TrackerSpec(name)
        by_sim = True
    except ValueError:
        by_sim = False
    by_bags = name in discover_trackers({f"/{name}/attitude": ATTITUDE,
                                         f"/{name}/stars": STARS})
    assert accepted == by_config == by_sim == by_bags


def test_validate_tracker_name_states_the_rule():
    assert validate_tracker_name("st2") == "st2"
    with pytest.raises(ValueError, match=r"where: expected a tracker name matching "
                                         + TRACKER_NAME_PATTERN.replace("[", r"\[")
                                         .replace("]", r"\]").replace("*", r"\*")):
        validate_tracker_name("_st1", "where")


# -- one unit-quaternion check, one tolerance -------------------------------------------------

@given(st.floats(-3.0, 3.0))
def test_config_simulator_and_engine_share_the_unit_quaternion_tolerance(log_excess):
    excess = 10.0 ** (log_excess - 6.0)  # 1e-9 .. 1e-3 off unit norm
    assume(abs(excess - rot.UNIT_QUAT_TOLERANCE) > 1e-12)  # not within rounding of the bound
    q = [0.0, 0.0, 0.0, 1.0 + excess]
    unit = excess <= rot.UNIT_QUAT_TOLERANCE
    try:
        AlignmentConfig.from_params({"st2.nominal_relative_attitude": q})
        by_config = True
    except ValueError:
        by_config = False
    try:
        TrackerSpec("st1", mounting_xyzw=tuple(q))
        by_sim = True
    except ValueError:
        by_sim = False
    engine = AlignmentEngine(AlignmentConfig.from_params({}))
    engine.add_attitude("st1", 10**9, np.array(q))
    by_engine = engine.counters["st1"].get("bad_attitude", 0) == 0
    assert by_config == by_sim == by_engine == unit


def test_scenario_files_still_load_through_the_table():
    scn = load_scenario("paper")
    assert scn.tracker("st1").rate_hz == 10.0
