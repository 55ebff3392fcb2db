"""Which noise model to assume for which tracker: the same data, two assumed models.

    python -m startracker_align.benchmarks.noise_models [--seeds 3] [--exposures 150]

The paper's trackers err in two polar angles about the boresight: the off-boresight angle β
with σ, the azimuth α with σ too — but an azimuth error moves a star by only σ·sin β (β <= 8.5°,
so <= 0.15 σ). ``noise_model: polar_angles`` tells the estimators exactly that; ``isotropic``
(the parameter's default) assumes σ on both tangent axes. Both keep the same guaranteed bound,
so the set estimators' guarantee is unaffected; what changes is the weighting of the pairs
(gls, and the hybrid's centre) and the covariance's consistency. This benchmark runs ``gls`` and
``hybrid`` on the simulated paper trackers with either assumption and prints the final error
and the NEES of the GLS covariance (3 = consistent). Isotropic-noise trackers (the ``catalog``
scenario's) are the opposite case: there ``isotropic`` is right.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

import numpy as np

from startracker_align.benchmarks.common import assumed_noise
from startracker_align.core.estimators import ExposureContext, NoiseModel, make_estimator
from startracker_align.core.rotations import ARCSEC_PER_RAD
from startracker_align.core.simulator import load_scenario

SCENARIOS = ("paper", "paper_nobias")
ESTIMATORS = ("gls", "hybrid")
MODELS = ("polar_angles", "isotropic")
INITIAL_BOUND_RAD = math.radians(0.5)


def _assumed(model: str, polar: NoiseModel) -> NoiseModel:
    """The same bound with ``model``; isotropic with the parameter default σ = bound / 6."""
    if model == "polar_angles":
        return polar
    return NoiseModel(polar.bound_rad, polar.bound_rad / 6.0, "isotropic")


def run_case(scenario: str, estimator: str, model: str, seed: int, n: int
             ) -> dict[str, float]:
    """Final error (arcsec) and the GLS covariance's NEES after ``n`` exposures."""
    scn = load_scenario(scenario, overrides={"seed": seed})
    s1, s2 = scn.simulator("st1"), scn.simulator("st2")
    q_nom = scn.nominal_relative_attitude_xyzw("st1", "st2")
    n1 = _assumed(model, assumed_noise(scn.tracker("st1")))
    n2 = _assumed(model, assumed_noise(scn.tracker("st2")))
    est = make_estimator(estimator, INITIAL_BOUND_RAD)
    for k in range(n):
        est.update(ExposureContext(s1.exposure(k), s2.exposure(k), q_nom, n1, n2, "all",
                                   1.0 / scn.rate_hz if k else 0.0))
    err = est.theta_rad - scn.true_misalignment_rotvec_rad("st1", "st2")
    cov = est.estimate_covariance_rad2
    return {"error_arcsec": float(np.linalg.norm(err) * ARCSEC_PER_RAD),
            "nees": float(err @ np.linalg.solve(cov, err))}


def run(seeds: int, n: int) -> list[dict[str, Any]]:
    rows = []
    for scenario in SCENARIOS:
        for estimator in ESTIMATORS:
            for model in MODELS:
                cases = [run_case(scenario, estimator, model, s, n) for s in range(seeds)]
                err = np.array([c["error_arcsec"] for c in cases])
                nees = np.array([c["nees"] for c in cases])
                rows.append({"scenario": scenario, "estimator": estimator, "assumed": model,
                             "error_mean_arcsec": float(err.mean()),
                             "error_max_arcsec": float(err.max()),
                             "nees_mean": float(nees.mean())})
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| scenario | estimator | assumed noise model | final error ″ (mean / max) "
             "| NEES of the covariance (3 = consistent) |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scenario']} | {r['estimator']} | {r['assumed']} "
                     f"| {r['error_mean_arcsec']:.2f} / {r['error_max_arcsec']:.2f} "
                     f"| {r['nees_mean']:.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--exposures", type=int, default=150)
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.exposures < 2:
        ap.error("--seeds >= 1 and --exposures >= 2")
    print(table(run(args.seeds, args.exposures)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
