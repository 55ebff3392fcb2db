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
from dataclasses import dataclass, field
import os
import sys
import time
from typing import TextIO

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


@dataclass(frozen=True)
class Checkpoint:
    """One check of the run (every ``every`` exposures)."""

    exposures: int
    error_arcsec: float
    largest_semi_axis_arcsec: float
    spd: bool
    finite: bool
    inside: bool
    rss_growth_kib: float
    exposures_per_s: float


@dataclass
class LongRunResult:
    """What :func:`run` saw: every checkpoint, memory growth, drops; ``ok`` when all passed."""

    checkpoints: list[Checkpoint] = field(default_factory=list)
    growth_kib: float = 0.0
    drops: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return (bool(self.checkpoints)
                and all(c.spd and c.finite and c.inside for c in self.checkpoints)
                and self.growth_kib < MAX_GROWTH_KIB)


#: Resident memory growth allowed over the whole run, KiB ("memory flat").
MAX_GROWTH_KIB = 1024.0


def run(n: int, estimator: str, pairing: str, scenario: str, every: int,
        out: TextIO = sys.stdout) -> LongRunResult:
    """Feed ``n`` exposures of ``scenario`` through the engine; check every ``every``.

    Prints a table of the checkpoints (every tenth, the first and the last) to ``out``.
    """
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
    result = LongRunResult()
    base_mem = None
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
        if (k + 1) % every != 0 or last is None:
            continue
        p = last.ellipsoid_rad2
        try:
            np.linalg.cholesky(p)
            spd = bool(np.allclose(p, p.T, rtol=0, atol=1e-12 * np.abs(p).max()))
        except np.linalg.LinAlgError:
            spd = False
        cur = _rss_kib()
        if base_mem is None:
            base_mem = cur
        c = Checkpoint(
            exposures=k + 1,
            error_arcsec=float(np.linalg.norm(last.misalignment_rotvec_rad - theta_true)
                               * ARCSEC_PER_RAD),
            largest_semi_axis_arcsec=float(last.semi_axes_arcsec[-1]),
            spd=spd,
            finite=bool(np.all(np.isfinite(last.misalignment_rotvec_rad))),
            inside=bool(mahalanobis(p, last.misalignment_rotvec_rad, theta_true) <= 1.0 + 1e-9),
            rss_growth_kib=cur - base_mem,
            exposures_per_s=(k + 1) / (time.perf_counter() - t0))
        result.checkpoints.append(c)
        if (k + 1) % (every * 10) == 0 or k + 1 == n or k + 1 == every:
            print(f"| {c.exposures} | {c.error_arcsec:.3f} | {c.largest_semi_axis_arcsec:.2f} "
                  f"| {c.spd} | {c.inside} | {cur:.0f} ({c.rss_growth_kib:+.0f}) "
                  f"| {c.exposures_per_s:.0f} |", file=out, flush=True)
    cur = _rss_kib()
    result.growth_kib = cur - (base_mem or cur)
    result.drops = {str(k): v for k, v in engine.counter_totals().items()}
    print(f"\nfinal RSS growth since the first checkpoint: {result.growth_kib:+.0f} KiB; "
          f"drops: {result.drops}", file=out)
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--exposures", type=int, default=1_000_000)
    ap.add_argument("--estimator", default="guaranteed")
    ap.add_argument("--pairing", default="paper", choices=("paper", "all"))
    ap.add_argument("--scenario", default="bounded")
    ap.add_argument("--check-every", type=int, default=1000)
    a = ap.parse_args(argv)
    return 0 if run(a.exposures, a.estimator, a.pairing, a.scenario, a.check_every).ok else 1


if __name__ == "__main__":
    sys.exit(main())
