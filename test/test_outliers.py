"""Misidentified stars at the hardening issue's rate (1 per 20 exposures): the estimate and the
containment stay as in the clean run, within a stated factor; the offending stars are counted."""

import math

import numpy as np
import pytest

from startracker_align.benchmarks.common import assumed_noise
from startracker_align.core.ellipsoid import mahalanobis
from startracker_align.core.estimators import ExposureContext, make_estimator
from startracker_align.core.rotations import ARCSEC_PER_RAD
from startracker_align.core.simulator import load_scenario

N = 150
#: stated factor: the final error with outliers is within this factor of the clean run's
#: (plus 0.2″ absolute, the run-to-run spread at the floor)
FACTOR = 1.2


def _run(estimator, misid_rate, seed):
    scn = load_scenario("paper", overrides={"seed": seed,
                                            "misid_rate_per_exposure": misid_rate})
    s1, s2 = scn.simulator("st1"), scn.simulator("st2")
    noise = (assumed_noise(scn.tracker("st1")), assumed_noise(scn.tracker("st2")))
    q_nom = scn.nominal_relative_attitude_xyzw("st1", "st2")
    theta = scn.true_misalignment_rotvec_rad("st1", "st2")
    est = make_estimator(estimator, math.radians(0.5))
    inside, rejected, misid = True, 0, 0
    for k in range(N):
        misid += sum(s.truth(k).misidentified_index >= 0 for s in (s1, s2))
        ctx = ExposureContext(s1.exposure(k), s2.exposure(k), q_nom, noise[0], noise[1], "all")
        rep = est.update(ctx)
        rejected += rep.stars_rejected
        inside &= mahalanobis(est.shape_rad2, est.theta_rad, theta) <= 1.0 + 1e-9
    err = float(np.linalg.norm(est.theta_rad - theta) * ARCSEC_PER_RAD)
    return err, inside, rejected, misid


@pytest.mark.parametrize("estimator", ["hybrid", "guaranteed"])
def test_one_misidentified_star_per_20_exposures(estimator):
    # 1 per 20 exposures over the two trackers: 0.025 per tracker exposure
    clean_err, clean_inside, _, _ = _run(estimator, 0.0, 7)
    err, inside, rejected, misid = _run(estimator, 0.025, 7)
    assert misid >= 4
    assert clean_inside and inside
    # each wrong match caught (one may hide inside an early, still wide set)
    assert rejected >= misid - 1
    assert err <= FACTOR * clean_err + 0.2
