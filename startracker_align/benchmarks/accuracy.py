"""Benchmark: every estimator x pairing x scenario, against the Cramér–Rao bound and the bias
floor.

``startracker-align bench`` or ``python -m startracker_align.benchmarks``:

    --quick            a subset (2 seeds, 60 exposures, paper + bounded) in well under a minute
    --seeds N          seeds per scenario (default 5)
    --exposures N      exposures per run (default 150)
    --json FILE        the per-run rows (default bench_out/bench.json)
    --out DIR          figures and JSON (default bench_out)

Per (scenario, seed) the exposures are simulated once (``core.simulator``) and fed to every
estimator (``core.estimators``) through the same :class:`ExposureContext` the engine builds.
What each estimator assumes of the noise (bound, σ, model) follows from the scenario's tracker
spec by :func:`assumed_noise` — the multiple used is stated there.

Columns: final error ``|θ̂ − θ_true|`` (arcsec) after the last exposure; exposures after which the
error stays below 5″ / 2″ (null if never); containment fraction (exposures whose ellipsoid held
the truth; null for point estimators); largest semi-axis (arcsec); the CRLB (rms, arcsec) for
the Gaussian part of the noise after the same exposures; the bias floor (arcsec): the error of
``gls``/``all`` on the same exposures simulated without random noise (biases kept).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from startracker_align.core.ellipsoid import mahalanobis, semi_axes_rad
from startracker_align.core.estimators import (ESTIMATORS, ExposureContext, NoiseModel,
                                               crlb_information, make_estimator)
from startracker_align.core.measurement import tangent_covariances
from startracker_align.core.rotations import ARCSEC_PER_RAD, arcsec_to_rad, quat_to_matrix
from startracker_align.core.simulator import Scenario, TrackerSpec, load_scenario
from startracker_align.benchmarks.update_cost import scalar_update_cost_us

SCENARIOS = ("paper", "paper_nobias", "bounded", "catalog")
PAIRINGS = ("paper", "all")
POINT_ESTIMATORS = ("gls", "rls", "naive", "wahba")
PAIRING_FREE = ("naive", "wahba")
REF, OTHER = "st1", "st2"
INITIAL_BOUND_ARCMIN = 30.0


def assumed_noise(spec: TrackerSpec) -> NoiseModel:
    """The noise model an estimator is configured with for a simulated tracker.

    * ``polar_angles``: bound = 4σ + max |bias| (the contract's default 3″ for the paper's
      σ = 0.5″ and 1″ biases); σ and model as simulated.
    * ``isotropic``: bound = 5σ (the angular error is Rayleigh: P(> 5σ) = e^{−12.5} ≈ 4e-6 per
      star; 4σ would be exceeded about once per 150 exposures of 20 stars).
    * ``bounded_uniform``: bound = the simulated bound; σ = bound/2 (per-axis std of a uniform
      disk), isotropic.
    """
    s = spec.noise_sigma_arcsec
    if spec.noise_model == "polar_angles":
        bound = 4.0 * s + max(abs(spec.bias_azimuth_arcsec), abs(spec.bias_off_axis_arcsec))
        return NoiseModel(float(arcsec_to_rad(bound)), float(arcsec_to_rad(s)), "polar_angles")
    if spec.noise_model == "isotropic":
        return NoiseModel(float(arcsec_to_rad(5.0 * s)), float(arcsec_to_rad(s)), "isotropic")
    b = spec.noise_bound_arcsec
    return NoiseModel(float(arcsec_to_rad(b)), float(arcsec_to_rad(b / 2.0)), "isotropic")


@dataclass
class RunData:
    """Simulated exposures of one (scenario, seed)."""

    scenario: Scenario
    contexts: dict[str, list[ExposureContext]]
    theta_true_rad: np.ndarray
    crlb_curve_arcsec: np.ndarray
    floor_arcsec: float


def _contexts(scn: Scenario, n: int, pairing: str, noise: tuple[NoiseModel, NoiseModel]
              ) -> list[ExposureContext]:
    s1, s2 = scn.simulator(REF), scn.simulator(OTHER)
    q_nom = scn.nominal_relative_attitude_xyzw(REF, OTHER)
    out = []
    for k in range(n):
        e1, e2 = s1.exposure(k), s2.exposure(k)
        out.append(ExposureContext(e1, e2, q_nom, noise[0], noise[1], pairing,
                                   1.0 / scn.rate_hz if k else 0.0))
    return out


def _crlb_curve(scn: Scenario, ctxs: list[ExposureContext]) -> np.ndarray:
    """rms CRLB (arcsec) after each exposure, for the simulated Gaussian part of the noise."""
    spec1, spec2 = scn.tracker(REF), scn.tracker(OTHER)
    n1, n2 = assumed_noise(spec1), assumed_noise(spec2)
    q_rel = scn.true_relative_attitude_xyzw(REF, OTHER)
    rot = quat_to_matrix(q_rel)
    info = np.zeros((3, 3))
    out = np.empty(len(ctxs))
    for k, c in enumerate(ctxs):
        r = c.ref.stars.measured_unit
        s = c.other.stars.measured_unit
        if len(r) >= 1 and len(s) >= 1:
            cov_r = tangent_covariances(r, n1.sigma_rad, n1.model)
            cov_s = rot @ tangent_covariances(s, n2.sigma_rad, n2.model) @ rot.T
            info = info + crlb_information(r, cov_r, s @ rot.T, cov_s)
        try:
            out[k] = math.sqrt(np.trace(np.linalg.inv(info))) * ARCSEC_PER_RAD
        except np.linalg.LinAlgError:
            out[k] = math.inf
    return out


def simulate_run(name: str, seed: int, n: int, pairing: str) -> RunData:
    """Simulate (scenario, seed), its CRLB curve and its bias floor."""
    scn = load_scenario(name, overrides={"seed": seed})
    noise = (assumed_noise(scn.tracker(REF)), assumed_noise(scn.tracker(OTHER)))
    ctxs = _contexts(scn, n, pairing, noise)
    theta = scn.true_misalignment_rotvec_rad(REF, OTHER)
    floor = bias_floor_arcsec(name, seed, n)
    return RunData(scn, {pairing: ctxs}, theta, _crlb_curve(scn, ctxs), floor)


def bias_floor_arcsec(name: str, seed: int, n: int) -> float:
    """Error of ``gls``/``all`` on the scenario without random noise (biases kept), arcsec."""
    scn = load_scenario(name, overrides={"seed": seed, "noise_sigma_arcsec": 0.0})
    base = load_scenario(name, overrides={"seed": seed})
    noise = (assumed_noise(base.tracker(REF)), assumed_noise(base.tracker(OTHER)))
    if scn.tracker(REF).noise_model == "bounded_uniform":
        return 0.0
    est = make_estimator("gls", math.radians(INITIAL_BOUND_ARCMIN / 60.0))
    for c in _contexts(scn, n, "all", noise):
        est.update(c)
    return float(np.linalg.norm(est.theta_rad - scn.true_misalignment_rotvec_rad(REF, OTHER))
                 * ARCSEC_PER_RAD)


def _stays_below(err: np.ndarray, limit: float) -> int | None:
    above = np.flatnonzero(err >= limit)
    if above.size == 0:
        return 1
    k = int(above[-1]) + 2  # the exposure (1-based) after which it stays below
    return k if k <= len(err) else None


def run_estimator(estimator: str, ctxs: list[ExposureContext], theta_true: np.ndarray
                  ) -> dict[str, Any]:
    """Feed the exposures, record error, containment, semi-axes and time per exposure."""
    est = make_estimator(estimator, math.radians(INITIAL_BOUND_ARCMIN / 60.0))
    err = np.empty(len(ctxs))
    inside = np.empty(len(ctxs), dtype=bool)
    semi = np.empty(len(ctxs))
    pairs = 0
    t0 = time.perf_counter()
    for k, c in enumerate(ctxs):
        rep = est.update(c)
        pairs += rep.pairs_total
        err[k] = np.linalg.norm(est.theta_rad - theta_true) * ARCSEC_PER_RAD
        inside[k] = mahalanobis(est.shape_rad2, est.theta_rad, theta_true) <= 1.0 + 1e-9
        semi[k] = semi_axes_rad(est.shape_rad2)[-1] * ARCSEC_PER_RAD
    dt = time.perf_counter() - t0
    return {"error_arcsec": err, "inside": inside, "semi_arcsec": semi,
            "us_per_exposure": dt / len(ctxs) * 1e6,
            "us_per_pair": dt / max(pairs, 1) * 1e6 if estimator not in PAIRING_FREE else None}


def run(scenarios: tuple[str, ...], seeds: int, n: int, estimators: tuple[str, ...],
        pairings: tuple[str, ...], progress: bool = True) -> tuple[list[dict[str, Any]], dict]:
    """All runs; returns the JSON rows and the curves of (scenario 0, seed 0) for the figure."""
    rows: list[dict[str, Any]] = []
    curves: dict[str, Any] = {}
    for scen in scenarios:
        for seed in range(seeds):
            for pairing in pairings:
                data = simulate_run(scen, seed, n, pairing)
                ctxs = data.contexts[pairing]
                for est in estimators:
                    if est in PAIRING_FREE and pairing != pairings[-1]:
                        continue  # independent of the pairing: run once, under the last one
                    res = run_estimator(est, ctxs, data.theta_true_rad)
                    crlb = float(data.crlb_curve_arcsec[-1])
                    floor = data.floor_arcsec
                    row = {
                        "scenario": scen, "pairing": pairing if est not in PAIRING_FREE else "-",
                        "estimator": est, "seed": seed, "exposures": n,
                        "final_error_arcsec": float(res["error_arcsec"][-1]),
                        "exposures_to_5arcsec": _stays_below(res["error_arcsec"], 5.0),
                        "exposures_to_2arcsec": _stays_below(res["error_arcsec"], 2.0),
                        "containment_fraction": (None if est in POINT_ESTIMATORS
                                                 else float(np.mean(res["inside"]))),
                        "largest_semi_axis_arcsec": float(res["semi_arcsec"][-1]),
                        "crlb_arcsec": crlb, "floor_arcsec": floor,
                        "ratio_to_crlb": float(res["error_arcsec"][-1] / crlb),
                        "ratio_to_floor": (float(res["error_arcsec"][-1] / floor)
                                           if floor > 0.01 else None),
                        "us_per_exposure": res["us_per_exposure"],
                        "us_per_pair": res["us_per_pair"],
                    }
                    rows.append(row)
                    if scen == scenarios[0] and seed == 0 and pairing == "all":
                        curves[est] = res
                        curves["_crlb"] = data.crlb_curve_arcsec
                        curves["_floor"] = floor
                if progress:
                    print(f"  {scen} seed {seed} pairing {pairing}: done", file=sys.stderr)
    return rows, curves


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Aggregate over seeds: mean/max final error, worst exposures-to-2″, worst containment."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["pairing"], r["estimator"]), []).append(r)
    out = []
    for (scen, pairing, est), rs in groups.items():
        def worst(key):
            vals = [r[key] for r in rs]
            return None if any(v is None for v in vals) else max(vals)
        cont = [r["containment_fraction"] for r in rs]
        floors = [r["ratio_to_floor"] for r in rs]
        out.append({
            "scenario": scen, "pairing": pairing, "estimator": est, "seeds": len(rs),
            "final_mean": float(np.mean([r["final_error_arcsec"] for r in rs])),
            "final_max": float(np.max([r["final_error_arcsec"] for r in rs])),
            "to5_worst": worst("exposures_to_5arcsec"), "to2_worst": worst("exposures_to_2arcsec"),
            "containment_min": None if cont[0] is None else float(min(cont)),
            "semi_max": float(np.max([r["largest_semi_axis_arcsec"] for r in rs])),
            "crlb": float(np.mean([r["crlb_arcsec"] for r in rs])),
            "floor": float(np.mean([r["floor_arcsec"] for r in rs])),
            "ratio_crlb_max": float(np.max([r["ratio_to_crlb"] for r in rs])),
            "ratio_floor_max": None if floors[0] is None else float(max(floors)),
            "us_per_exposure": float(np.mean([r["us_per_exposure"] for r in rs])),
        })
    return out


def _fmt(v: Any, spec: str = ".2f") -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def table(summary: list[dict[str, Any]]) -> str:
    """Markdown table of :func:`summarize`."""
    head = ("| scenario | pairing | estimator | final ″ (mean / max) | to 5″ | to 2″ | contained "
            "| largest semi-axis ″ | CRLB ″ | floor ″ | ×CRLB | ×floor | µs/exposure |")
    lines = [head, "|" + "---|" * 13]
    for s in summary:
        lines.append(
            f"| {s['scenario']} | {s['pairing']} | {s['estimator']} | {_fmt(s['final_mean'])} / "
            f"{_fmt(s['final_max'])} | {_fmt(s['to5_worst'])} | {_fmt(s['to2_worst'])} | "
            f"{_fmt(s['containment_min'], '.3f')} | {_fmt(s['semi_max'], '.1f')} | "
            f"{_fmt(s['crlb'], '.3f')} | {_fmt(s['floor'], '.3f')} | "
            f"{_fmt(s['ratio_crlb_max'])} | {_fmt(s['ratio_floor_max'])} | "
            f"{_fmt(s['us_per_exposure'], '.0f')} |")
    return "\n".join(lines)


def targets(summary: list[dict[str, Any]]) -> list[tuple[str, bool | None]]:
    """The issue's acceptance targets, evaluated on the summary (None: not in this run)."""
    by = {(s["scenario"], s["pairing"], s["estimator"]): s for s in summary}
    out: list[tuple[str, bool | None]] = []

    def get(scen, pairing, est):
        return by.get((scen, pairing, est))
    g = get("paper", "all", "guaranteed")
    out.append(("guaranteed/paper/all within 1.3x floor",
                None if g is None else (g["ratio_floor_max"] or math.inf) <= 1.3))
    out.append(("guaranteed/paper/all under 2\" within 30 exposures",
                None if g is None else (g["to2_worst"] is not None and g["to2_worst"] <= 30)))
    for scen in ("paper", "bounded", "paper_nobias"):
        g = get(scen, "all", "guaranteed")
        out.append((f"guaranteed/{scen}/all truth inside at every step",
                    None if g is None else g["containment_min"] == 1.0))
    for scen in SCENARIOS:
        h, gl = get(scen, "all", "hybrid"), get(scen, "all", "gls")
        if h is None or gl is None:
            continue
        out.append((f"hybrid/{scen}/all within 1.2x gls", h["final_max"] <= 1.2 * gl["final_max"]))
        out.append((f"hybrid/{scen}/all truth inside at every step", h["containment_min"] == 1.0))
    gl = get("paper", "all", "gls")
    out.append(("gls/paper/all at the floor within 5 exposures",
                None if gl is None else (gl["ratio_floor_max"] or math.inf) <= 1.3
                and gl["to2_worst"] is not None and gl["to2_worst"] <= 5))
    gl = get("paper_nobias", "all", "gls")
    out.append(("gls/paper_nobias/all within 1.5x CRLB",
                None if gl is None else gl["ratio_crlb_max"] <= 1.5))
    return out


def plot(curves: dict[str, Any], path: Path, title: str) -> None:
    """The paper's figure: error norm vs exposure per estimator, with CRLB and floor."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5.5))
    for est, res in curves.items():
        if est.startswith("_"):
            continue
        ax.semilogy(np.arange(1, len(res["error_arcsec"]) + 1), res["error_arcsec"], label=est,
                    lw=1.2)
    crlb = curves["_crlb"]
    ax.semilogy(np.arange(1, len(crlb) + 1), crlb, "k--", lw=1.5, label="CRLB (rms)")
    if curves["_floor"] > 0:
        ax.axhline(curves["_floor"], color="grey", ls=":", lw=1.5, label="bias floor")
    ax.set_xlabel("exposure")
    ax.set_ylabel("|θ̂ − θ_true|  (arcsec)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(ncol=2, fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    # the docstring's summary sentence, wrapped over its first two lines
    description = " ".join(__doc__.split("\n\n")[0].split())
    ap = argparse.ArgumentParser(prog="startracker-align bench", description=description)
    ap.add_argument("--quick", action="store_true", help="a subset, under a minute")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--exposures", type=int, default=150)
    ap.add_argument("--json", type=Path, default=None, help="per-run rows (list of objects)")
    ap.add_argument("--out", type=Path, default=Path("bench_out"))
    ap.add_argument("--scenarios", nargs="+", default=None, choices=SCENARIOS)
    ap.add_argument("--estimators", nargs="+", default=None, choices=ESTIMATORS)
    ap.add_argument("--bags", action="store_true", help="also the bag throughput benchmark")
    ap.add_argument("--check", action="store_true",
                    help="exit 1 when a target row FAILs (n/a rows do not count)")
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.exposures < 2:
        ap.error("--seeds >= 1 and --exposures >= 2")
    scen = tuple(args.scenarios or (("paper", "bounded") if args.quick else SCENARIOS))
    seeds = 2 if args.quick else args.seeds
    n = 60 if args.quick else args.exposures
    ests = tuple(args.estimators or ESTIMATORS)
    t0 = time.perf_counter()
    rows, curves = run(scen, seeds, n, ests, PAIRINGS)
    summary = summarize(rows)
    print(table(summary))
    print()
    failed = []
    for name, ok in targets(summary):
        print(f"{'PASS' if ok else ('n/a ' if ok is None else 'FAIL')}  {name}")
        if ok is False:
            failed.append(name)
    cost = scalar_update_cost_us()
    print()
    print("per-scalar-update cost: " + ", ".join(f"{k} {v:.1f} µs" for k, v in cost.items()))
    args.out.mkdir(parents=True, exist_ok=True)
    json_path = args.json or args.out / "bench.json"
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(rows, indent=1))
    (args.out / "summary.json").write_text(json.dumps(
        {"summary": summary, "targets": targets(summary), "scalar_update_us": cost}, indent=1))
    if curves:
        plot(curves, args.out / "convergence.png",
             f"{scen[0]} scenario, pairing all, seed 0: misalignment error vs exposure")
    if args.bags:
        from . import throughput  # noqa: PLC0415  (optional part, needs rclpy)
        if throughput.main(["--check"] if args.check else []):
            failed.append("bag throughput (listed above)")
    print(f"\n{len(rows)} runs in {time.perf_counter() - t0:.1f} s; wrote {json_path}, "
          f"{args.out / 'convergence.png'}", file=sys.stderr)
    if args.check and failed:
        print(f"bench --check: {len(failed)} target(s) FAIL: " + "; ".join(failed),
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
