"""Long run of the observer offline: SPD, finiteness, containment and memory over many exposures.

    .venv/bin/python bench/long_run.py [--exposures 1000000] [--estimator guaranteed]
                                       [--pairing paper] [--check-every 1000]

Feeds the paper scenario's exposures (bounded-noise variant by default, so that containment is
a theorem, not a probability) through ``AlignmentEngine`` — the node's and ``process``'s code
path — and every ``--check-every`` exposures checks: P symmetric positive definite (Cholesky),
θ̂ finite, the truth inside the ellipsoid, and the process's resident memory
(``/proc/self/statm``; tracemalloc would slow the run several-fold) against the level after the
first check. Prints a table of the checkpoints and exits non-zero on any failure.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from startracker_align.core.config import AlignmentConfig
from startracker_align.core.ellipsoid import mahalanobis
from startracker_align.core.engine import AlignmentEngine
from startracker_align.core.rotations import ARCSEC_PER_RAD
from startracker_align.core.simulator import load_scenario


def _rss_kib() -> float:
    """Resident set size of this process, KiB (Linux)."""
    with open("/proc/self/statm", encoding="ascii") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1024


def run(n: int, estimator: str, pairing: str, scenario: str, every: int,
        out=sys.stdout) -> bool:
    scn = load_scenario(scenario)
    bound = scn.tracker("st1").noise_bound_arcsec if scn.tracker("st1").noise_model == \
        "bounded_uniform" else 3.0
    q_nom = scn.nominal_relative_attitude_xyzw("st1", "st2")
    params = {"reference_tracker": "st1", "trackers": ["st2"], "estimator": estimator,
              "pairing": pairing, "st2.nominal_relative_attitude": list(q_nom)}
    for t in ("st1", "st2"):
        params[f"{t}.measurement_bound_arcsec"] = float(bound)
        params[f"{t}.noise_sigma_arcsec"] = float(bound) / 2.0
    engine = AlignmentEngine(AlignmentConfig.from_params(params))
    sims = [scn.simulator("st1"), scn.simulator("st2")]
    theta_true = scn.true_misalignment_rotvec_rad("st1", "st2")
    base_mem = None
    ok = True
    t0 = time.perf_counter()
    print("| exposures | error ″ | largest semi-axis ″ | SPD | inside | heap KiB (vs first) "
          "| exposures/s |", file=out)
    print("|---|---|---|---|---|---|---|", file=out)
    last = None
    for k in range(n):
        for sim in sims:
            e = sim.exposure(k)
            for u in engine.add_attitude(sim.name, e.stamp_ns, e.attitude_xyzw) + \
                    engine.add_stars(sim.name, e.stamp_ns, e.stars):
                last = u
        if (k + 1) % every == 0 and last is not None:
            p = last.ellipsoid_rad2
            try:
                np.linalg.cholesky(p)
                spd = bool(np.allclose(p, p.T, rtol=0, atol=1e-12 * np.abs(p).max()))
            except np.linalg.LinAlgError:
                spd = False
            finite = bool(np.all(np.isfinite(last.misalignment_rotvec_rad)))
            inside = mahalanobis(p, last.misalignment_rotvec_rad, theta_true) <= 1.0 + 1e-9
            cur = _rss_kib()
            if base_mem is None:
                base_mem = cur
            err = np.linalg.norm(last.misalignment_rotvec_rad - theta_true) * ARCSEC_PER_RAD
            rate = (k + 1) / (time.perf_counter() - t0)
            if (k + 1) % (every * 10) == 0 or k + 1 == n or k + 1 == every:
                print(f"| {k + 1} | {err:.3f} | {last.semi_axes_arcsec[-1]:.2f} | {spd} "
                      f"| {inside} | {cur:.0f} ({cur - base_mem:+.0f}) "
                      f"| {rate:.0f} |",
                      file=out, flush=True)
            ok &= spd and finite and inside
    cur = _rss_kib()
    growth_kib = cur - (base_mem or cur)
    print(f"\nfinal RSS growth since the first checkpoint: {growth_kib:+.0f} KiB; "
          f"drops: {engine.counter_totals()}", file=out)
    return ok and growth_kib < 1024


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--exposures", type=int, default=1_000_000)
    ap.add_argument("--estimator", default="guaranteed")
    ap.add_argument("--pairing", default="paper", choices=("paper", "all"))
    ap.add_argument("--scenario", default="bounded")
    ap.add_argument("--check-every", type=int, default=1000)
    a = ap.parse_args(argv)
    return 0 if run(a.exposures, a.estimator, a.pairing, a.scenario, a.check_every) else 1


if __name__ == "__main__":
    sys.exit(main())
