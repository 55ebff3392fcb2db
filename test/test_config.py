"""Alignment parameters: the contract's YAML, defaults, validation messages."""

import pytest

from startracker_align.core.config import AlignmentConfig, GLOBAL_PARAMETERS, TRACKER_PARAMETERS

CONTRACT_YAML = """
alignment_node:
  ros__parameters:
    reference_tracker: st1
    trackers: [st2]
    st1.measurement_bound_arcsec: 3.0
    st2.measurement_bound_arcsec: 3.0
    st2.nominal_relative_attitude: [0.0, 0.0, 0.0, 1.0]
    initial_bound_arcmin: 30.0
    pairing: all
"""


def test_contract_example_parses(tmp_path):
    p = tmp_path / "a.yaml"
    p.write_text(CONTRACT_YAML)
    cfg = AlignmentConfig.from_yaml(p)
    assert cfg.reference_tracker == "st1" and cfg.trackers == ("st2",)
    assert cfg.tracker("st2").nominal_relative_attitude == (0.0, 0.0, 0.0, 1.0)
    assert cfg.tracker("st1").noise_sigma_arcsec == pytest.approx(0.5)  # bound / 6
    assert cfg.estimator == "hybrid" and cfg.pairing == "all"


@pytest.mark.parametrize("params, match", [
    ({"pairing": "some"}, "pairing"),
    ({"initial_bound_arcmin": -1.0}, "initial_bound_arcmin"),
    ({"st2.measurement_bound_arcsec": 0.0}, "st2.measurement_bound_arcsec"),
    ({"st2.nominal_relative_attitude": [0, 0, 0, 2.0]}, "unit quaternion"),
    ({"trackers": ["st1"]}, "aligned to itself"),
    ({"trackers": []}, "at least one"),
    ({"estimator": "kf"}, "estimator"),
    ({"colour": "red"}, "unknown parameter"),
    ({"sync_tolerance_s": "fast"}, "expected a number"),
    ({"max_stars_per_frame": 2.5}, "integer"),
])
def test_invalid_values_are_refused_naming_the_key(params, match):
    with pytest.raises(ValueError, match=match):
        AlignmentConfig.from_params(params)


def test_every_parameter_has_a_description_with_unit_or_choices():
    for spec in GLOBAL_PARAMETERS + TRACKER_PARAMETERS:
        assert spec.description
        if spec.kind is float:
            assert spec.low is not None and spec.high is not None
            assert any(u in spec.name for u in ("_arcsec", "_arcmin", "_s", "_hz")), spec.name


def test_node_only_parameters_are_accepted_and_ignored_by_the_offline_tools():
    cfg = AlignmentConfig.from_params({"state_save_period_s": 5.0, "tracker_timeout_s": 2.0,
                                       "qos_overrides./st1/stars.subscription.depth": 10})
    assert cfg.trackers == ("st2",)
