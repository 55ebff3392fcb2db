"""Helpers shared by the tests of the hybrid's one compiled call (``test_exposure_c*.py``):
the paper scenario's exposure contexts and the estimator's whole state, compared bit for bit.
Not a test module (no ``test_`` prefix): imported by them."""

from __future__ import annotations

from typing import Any

import numpy as np

from startracker_align.benchmarks.common import assumed_noise
from startracker_align.core.estimators import ExposureContext
from startracker_align.core.simulator import load_scenario

#: the exposure period of the contexts, s
DT_S = 0.1


def contexts(n: int, seed: int = 1, overrides: dict[str, Any] | None = None,
             pairing: str = "all") -> list[ExposureContext]:
    """The first ``n`` exposures of the paper scenario (``st1``–``st2``) as estimator
    contexts, ``DT_S`` apart."""
    scn = load_scenario("paper", overrides={"seed": seed, **(overrides or {})})
    s1, s2 = scn.simulator("st1"), scn.simulator("st2")
    noise = (assumed_noise(scn.tracker("st1")), assumed_noise(scn.tracker("st2")))
    q_nom = scn.nominal_relative_attitude_xyzw("st1", "st2")
    return [ExposureContext(s1.exposure(k), s2.exposure(k), q_nom, noise[0], noise[1], pairing,
                            DT_S if k else 0.0) for k in range(n)]


def state(est: Any) -> dict[str, Any]:
    """Every array of the hybrid's state, by name (the polytope's provenance as its rows and
    the parent it names; the GLS covariance empty when its information is singular)."""
    poly, gls = est.feasible.polytope, est.point
    out = {"theta": est.theta_rad, "shape": est.shape_rad2, "normals": poly.normals,
           "offsets": poly.offsets, "vertices": poly.vertices, "fit_vertices": est.fit_vertices,
           "fit_weights": est.fit_weights, "gls_information": gls.information,
           "gls_vector": gls.info_vector, "gls_theta": gls.theta_rad, "gls_shape": gls.shape_rad2}
    try:
        out["gls_covariance"] = gls.covariance_rad2
    except np.linalg.LinAlgError:           # a singular information (a crafted GLS case)
        out["gls_covariance"] = np.array([])
    if poly.source is not None:
        out["source_parent"], out["source_rows"] = poly.source
    return out


def assert_same_state(fast: Any, ref: Any, where: Any) -> None:
    """The two estimators' states equal bit for bit (shapes, dtypes and bytes of every
    array); ``where`` names the exposure in the failure message."""
    a, b = state(fast), state(ref)
    assert a.keys() == b.keys(), where
    for name in a:
        x, y = np.asarray(a[name]), np.asarray(b[name])
        assert x.shape == y.shape and x.dtype == y.dtype, (where, name)
        assert x.tobytes() == y.tobytes(), (where, name)
