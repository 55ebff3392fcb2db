"""Benchmark of the fused attitude (issue 12): what the calibration is worth, in arcsec.

``python -m startracker_align.benchmarks.attitude`` (or ``startracker-align bench --attitude``):

    --quick            paper + paper_nobias, 2 seeds, 60 exposures (a few seconds)
    --seeds N          seeds per scenario (default 5)
    --exposures N      exposures per run (default 150)
    --after N          statistics over the exposures after the first N (default 30)
    --estimator NAME   estimator of the live alignment (default hybrid, the node's default)
    --out DIR          attitude.json and attitude.png (default bench_out)

Per (scenario, seed), every exposure is simulated once (``core.simulator``) and fed to an
:class:`~startracker_align.core.engine.AlignmentEngine` as the node feeds it (attitude and stars
of each tracker, stamp order); the engine's own :class:`FusedAttitude` record is row (e). The
other rows take the same exposures through :func:`~startracker_align.core.attitude.fuse_attitude`:

* (a) ``own <name>``: each tracker's attitude quaternion as published (its error in its own
  frame: about *its* boresight and across it);
* (b) ``ref stars``: the reference tracker's own star solution (Wahba);
* (c) ``fused, true q_rel``: all trackers, the true alignment (zero alignment covariance);
* (d) ``fused, q_nom``: all trackers, the nominal alignment (uncalibrated);
* (e) ``fused, live``: all trackers, the live estimate and its covariance (the engine's record);
* (e') ``fused, live, Wahba``: as (e) but the plain Wahba point (alignment in the covariance
  only), to show what the alignment-aware weighting buys.

Errors (b)–(e) are ``e`` with ``R(q̂) = R(q_true) Exp(e)`` in the reference frame: about the
reference boresight ``|e_z|`` and across it ``|(e_x, e_y)|``; rms and max over the exposures after
``--after``, pooled over seeds. NEES ``eᵀ C⁻¹ e`` with the stated covariance, its mean and the
fraction inside the two-sided 95 % χ²₃ band ``[0.216, 9.35]``, on the scenarios without constant
biases (``NO_BIAS``). With constant biases, the floor is (e) on the same exposures simulated
without random star noise (biases kept; the estimator still assumes the noisy scenario's σ).

"Worse than the best single tracker": per exposure, each tracker's own star solution brought to
the reference with the live estimate; the fused (e) is counted when ``|e_fused| − |e_best|``
exceeds three of its own stated σ along its error direction, ``3 sqrt(uᵀ C u)``, ``u = e/|e|``
(all exposures, the first ones included); also reported with the best single solution's own C.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from startracker_align.benchmarks.common import assumed_noise
from startracker_align.benchmarks.common import cell as _f
from startracker_align.core.attitude import (AttitudeSolution, FusedAttitude, TrackerStars,
                                             estimate_covariance_rad2, fuse_attitude,
                                             rotvec_error_rad)
from startracker_align.core.config import AlignmentConfig
from startracker_align.core.engine import AlignmentEngine
from startracker_align.core.rotations import ARCSEC_PER_RAD, rad_to_arcsec
from startracker_align.core.simulator import Scenario, load_scenario
from startracker_align.core.types import FloatArray, TrackerExposure

NO_BIAS_OVERRIDES: dict[str, Any] = {"bias_azimuth_arcsec": 0.0, "bias_off_axis_arcsec": 0.0,
                                     "attitude_error_bias_arcsec": [0.0, 0.0, 0.0]}
#: name -> (scenario file, overrides); the 3-tracker scenario without constant errors is
#: ``paper_3trackers`` with the overrides of ``paper_nobias``
SCENARIOS: dict[str, tuple[str, dict[str, Any]]] = {
    "paper": ("paper", {}),
    "paper_nobias": ("paper_nobias", {}),
    "catalog": ("catalog", {}),
    "paper_3trackers": ("paper_3trackers", {}),
    "paper_3trackers_nobias": ("paper_3trackers", NO_BIAS_OVERRIDES),
}
NO_BIAS = ("paper_nobias", "catalog", "paper_3trackers_nobias")
"""Scenarios without constant star errors (catalog's attitude bias e0 only affects row (a))."""
QUICK_SCENARIOS = ("paper", "paper_nobias")
REF = "st1"
CHI2_3_BAND_95 = (0.2158, 9.348)
"""Two-sided 95 % band of χ² with 3 dof (quantiles 0.025 and 0.975)."""
FUSED_ROWS = ("ref stars", "fused, true q_rel", "fused, q_nom", "fused, live",
              "fused, live, Wahba")


@dataclass
class RunResult:
    """Per-exposure errors of one (scenario, seed): ``errors[row]`` ``(n, 3)`` rad (NaN where no
    solution), ``nees[row]`` ``(n,)``, ``worse_than_best`` ``(n,)`` bool (by the
    fused 3σ), ``worse_than_best_own_sigma`` (by the best single tracker's own stated 3σ)."""

    errors: dict[str, FloatArray]
    nees: dict[str, FloatArray]
    worse_than_best: np.ndarray
    worse_than_best_own_sigma: np.ndarray
    stamps_s: FloatArray


def engine_config(scn: Scenario, estimator: str = "hybrid") -> AlignmentConfig:
    """The alignment configuration the node would run for ``scn``: reference ``st1``, every other
    tracker aligned, noise from :func:`startracker_align.benchmarks.common.assumed_noise`,
    q_nom from the design mountings."""
    par: dict[str, Any] = {"reference_tracker": REF,
                           "trackers": [n for n in scn.tracker_names if n != REF],
                           "estimator": estimator}
    for name in scn.tracker_names:
        nm = assumed_noise(scn.tracker(name))
        par[name] = {"measurement_bound_arcsec": float(rad_to_arcsec(nm.bound_rad)),
                     "noise_sigma_arcsec": float(rad_to_arcsec(nm.sigma_rad)),
                     "noise_model": nm.model}
        if name != REF:
            par[name]["nominal_relative_attitude"] = list(
                scn.nominal_relative_attitude_xyzw(REF, name))
    return AlignmentConfig.from_params(par)


def _stars(exp: TrackerExposure, cfg: AlignmentConfig, q_rel: FloatArray | None = None,
           cov: FloatArray | None = None) -> TrackerStars:
    tc = cfg.tracker(exp.tracker)
    kw: dict[str, Any] = {}
    if q_rel is not None:
        kw["q_rel_xyzw"] = q_rel
    if cov is not None:
        kw["alignment_covariance_rad2"] = cov
    return TrackerStars(exp.tracker, exp.stars.measured_unit, exp.stars.catalog_unit,
                        float(tc.noise_sigma_arcsec / ARCSEC_PER_RAD), tc.noise_model, **kw)


def _solve(trackers: Sequence[TrackerStars], weight: bool = True) -> AttitudeSolution | None:
    try:
        return fuse_attitude([t for t in trackers if len(t.measured_unit)], weight)
    except ValueError:
        return None  # fewer than 2 non-parallel stars in this exposure


def _nees(e: FloatArray, cov: FloatArray) -> float:
    return float(e @ np.linalg.solve(cov, e))


def run_scenario(scn: Scenario, n: int, estimator: str = "hybrid",
                 noise_source: Scenario | None = None) -> RunResult:
    """All rows of one simulated run (module doc); ``noise_source``: the scenario whose noise
    the estimator assumes (default ``scn``)."""
    cfg = engine_config(noise_source or scn, estimator)
    engine = AlignmentEngine(cfg)
    sims = {name: scn.simulator(name) for name in cfg.all_trackers}
    own = [f"own {name}" for name in cfg.all_trackers]
    errors = {row: np.full((n, 3), np.nan) for row in (*own, *FUSED_ROWS)}
    nees = {row: np.full(n, np.nan) for row in FUSED_ROWS}
    worse = np.zeros(n, dtype=bool)
    worse_single = np.zeros(n, dtype=bool)
    true_rel = {t: scn.true_relative_attitude_xyzw(REF, t) for t in cfg.trackers}
    nom_rel = {t: scn.nominal_relative_attitude_xyzw(REF, t) for t in cfg.trackers}
    stamps = np.empty(n)
    for k in range(n):
        exps: dict[str, TrackerExposure] = {}
        q_true = np.zeros(4)
        for name, sim in sims.items():
            exp, truth = sim.exposure_and_truth(k)
            exps[name] = exp
            errors[f"own {name}"][k] = truth.attitude_error_rotvec_rad
            if name == REF:
                q_true = truth.attitude_xyzw
            engine.add_attitude(name, exp.stamp_ns, exp.attitude_xyzw)
            engine.add_stars(name, exp.stamp_ns, exp.stars)
        stamps[k] = exps[REF].stamp_ns * 1e-9
        fused: list[FusedAttitude] = engine.take_fused_attitudes()
        live = {t: (engine.pairs[t].output(0).relative_attitude_xyzw,
                    estimate_covariance_rad2(engine.pairs[t].estimator)) for t in cfg.trackers}
        ref = _stars(exps[REF], cfg)
        sols: dict[str, AttitudeSolution | FusedAttitude | None] = {
            "ref stars": _solve([ref]),
            "fused, true q_rel": _solve([ref] + [_stars(exps[t], cfg, true_rel[t])
                                                 for t in cfg.trackers]),
            "fused, q_nom": _solve([ref] + [_stars(exps[t], cfg, nom_rel[t])
                                            for t in cfg.trackers]),
            "fused, live": fused[-1] if fused else None,
            "fused, live, Wahba": _solve([ref] + [_stars(exps[t], cfg, *live[t])
                                                  for t in cfg.trackers], weight=False),
        }
        for row, sol in sols.items():
            if sol is None:
                continue
            e = rotvec_error_rad(sol.q_ref_in_icrf_xyzw, q_true)
            errors[row][k] = e
            nees[row][k] = _nees(e, sol.covariance_rad2)
        if fused:
            singles = [_solve([_stars(exps[t], cfg, *live[t]) if t != REF else ref])
                       for t in cfg.all_trackers]
            e_f = errors["fused, live"][k]
            c_f = fused[-1].covariance_rad2
            scored = [(float(np.linalg.norm(rotvec_error_rad(s.q_ref_in_icrf_xyzw, q_true))),
                       s.covariance_rad2) for s in singles if s is not None]
            if scored:
                best, c_best = min(scored, key=lambda x: x[0])
                norm_f = float(np.linalg.norm(e_f))
                u = e_f / max(norm_f, 1e-300)
                worse[k] = norm_f - best > 3.0 * math.sqrt(float(u @ c_f @ u))
                worse_single[k] = norm_f - best > 3.0 * math.sqrt(float(u @ c_best @ u))
    return RunResult(errors, nees, worse, worse_single, stamps)


def _rms(x: FloatArray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _max(x: FloatArray) -> float:
    x = x[np.isfinite(x)]
    return float(np.max(np.abs(x))) if x.size else math.nan


def error_stats(e_rad: FloatArray) -> dict[str, float]:
    """rms and max (arcsec) of ``e`` ``(n, 3)``: about the boresight (z), across it, total."""
    e = e_rad * ARCSEC_PER_RAD
    about = e[:, 2]
    across = np.hypot(e[:, 0], e[:, 1])
    total = np.linalg.norm(e, axis=1)
    return {"rms_about": _rms(about), "max_about": _max(about), "rms_across": _rms(across),
            "max_across": _max(across), "rms_total": _rms(total), "max_total": _max(total)}


def run(scenarios: Sequence[str], seeds: int, n: int, after: int, estimator: str = "hybrid",
        progress: bool = True) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Summary rows per (scenario, row) pooled over seeds, and seed 0's curves per scenario."""
    rows: list[dict[str, Any]] = []
    curves: dict[str, Any] = {}
    for name in scenarios:
        base, over = SCENARIOS[name]
        results = []
        floors = []
        for seed in range(seeds):
            scn = load_scenario(base, overrides={**over, "seed": seed})
            results.append(run_scenario(scn, n, estimator))
            if name not in NO_BIAS:
                quiet = load_scenario(base, overrides={**over, "seed": seed,
                                                       "noise_sigma_arcsec": 0.0})
                floors.append(run_scenario(quiet, n, estimator, noise_source=scn))
            if progress:
                print(f"  attitude {name} seed {seed}: done", file=sys.stderr)
        curves[name] = results[0]
        for row in results[0].errors:
            e = np.concatenate([r.errors[row][after:] for r in results])
            out: dict[str, Any] = {"scenario": name, "row": row, "seeds": seeds, "exposures": n,
                                   "after": after, **error_stats(e),
                                   "missing": int(np.count_nonzero(~np.isfinite(e[:, 0])))}
            if row in FUSED_ROWS:
                z = np.concatenate([r.nees[row][after:] for r in results])
                z = z[np.isfinite(z)]
                out["nees_mean"] = float(np.mean(z)) if z.size else math.nan
                out["nees_in_band"] = float(np.mean((z >= CHI2_3_BAND_95[0])
                                                    & (z <= CHI2_3_BAND_95[1]))) if z.size \
                    else math.nan
            if row == "fused, live":
                out["worse_than_best_3sigma"] = int(sum(np.count_nonzero(r.worse_than_best)
                                                        for r in results))
                out["worse_than_best_single_3sigma"] = int(sum(
                    np.count_nonzero(r.worse_than_best_own_sigma) for r in results))
                out["exposures_total"] = n * seeds
                if floors:
                    ef = np.concatenate([r.errors[row][after:] for r in floors])
                    out["floor"] = error_stats(ef)
            rows.append(out)
    return rows, curves


def table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Markdown table of :func:`run`'s rows (arcsec)."""
    head = ("| scenario | attitude | about boresight rms / max ″ | across rms / max ″ "
            "| total rms / max ″ | NEES mean | in 95 % band | missing |")
    lines = [head, "|" + "---|" * 8]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['row']} | {_f(r['rms_about'])} / {_f(r['max_about'])} | "
            f"{_f(r['rms_across'])} / {_f(r['max_across'])} | {_f(r['rms_total'])} / "
            f"{_f(r['max_total'])} | {_f(r.get('nees_mean'))} | "
            f"{_f(r.get('nees_in_band'), '.3f')} | {r['missing']} |")
    return "\n".join(lines)


def targets(rows: Sequence[Mapping[str, Any]]) -> list[tuple[str, bool | None, str]]:
    """The issue's targets: (name, pass (None: not run), the numbers)."""
    by = {(r["scenario"], r["row"]): r for r in rows}
    out: list[tuple[str, bool | None, str]] = []
    for scen in sorted({r["scenario"] for r in rows}):
        e, b, c = (by.get((scen, x)) for x in ("fused, live", "ref stars", "fused, true q_rel"))
        if e is None or b is None or c is None:
            continue
        if scen in NO_BIAS:
            out.append((f"{scen}: live total rms <= 0.5x ref stars",
                        e["rms_total"] <= 0.5 * b["rms_total"],
                        f"{e['rms_total']:.3f} vs {b['rms_total']:.3f}"
                        f" ({e['rms_total'] / b['rms_total']:.2f}x)"))
            out.append((f"{scen}: live about-boresight rms <= 0.3x ref stars",
                        e["rms_about"] <= 0.3 * b["rms_about"],
                        f"{e['rms_about']:.3f} vs {b['rms_about']:.3f}"
                        f" ({e['rms_about'] / b['rms_about']:.2f}x)"))
            out.append((f"{scen}: live total rms within 1.2x true-alignment fused",
                        e["rms_total"] <= 1.2 * c["rms_total"],
                        f"{e['rms_total']:.3f} vs {c['rms_total']:.3f}"
                        f" ({e['rms_total'] / c['rms_total']:.2f}x)"))
            out.append((f"{scen}: live NEES mean in [2.4, 3.6]",
                        2.4 <= e["nees_mean"] <= 3.6, f"{e['nees_mean']:.2f}"))
            out.append((f"{scen}: live NEES >= 93 % inside the 95 % band",
                        e["nees_in_band"] >= 0.93, f"{100 * e['nees_in_band']:.1f} %"))
        else:
            fl = e.get("floor")
            if fl is not None:
                out.append((f"{scen}: live total rms vs bias floor (report)", None,
                            f"{e['rms_total']:.3f} vs floor {fl['rms_total']:.3f}"
                            f" ({e['rms_total'] / fl['rms_total']:.2f}x); about boresight "
                            f"{e['rms_about']:.3f} vs {fl['rms_about']:.3f}"))
        out.append((f"{scen}: no exposure worse than the best single tracker by > its 3 sigma",
                    e["worse_than_best_3sigma"] == 0,
                    f"{e['worse_than_best_3sigma']} of {e['exposures_total']} exposures"))
        out.append((f"{scen}: ... by > the best single tracker's own 3 sigma", None,
                    f"{e['worse_than_best_single_3sigma']} of {e['exposures_total']} exposures"))
    return out


def plot_attitude_errors(ax: Any, t_s: FloatArray, errors_rad: Mapping[str, FloatArray],
                         component: str = "total", title: str | None = None) -> None:
    """Attitude error over time on a matplotlib ``ax`` (log scale, arcsec).

    Args:
        ax: a matplotlib Axes.
        t_s: ``(n,)`` times (s).
        errors_rad: label -> ``(n, 3)`` rotation-vector errors (rad; NaN rows are gaps), e.g.
            rows (a), (d), (e) of :func:`run_scenario`.
        component: ``total`` (``|e|``), ``about`` (``|e_z|``, about the boresight) or
            ``across`` (``|(e_x, e_y)|``).
        title: axes title (default: the component).
    """
    pick = {"total": lambda e: np.linalg.norm(e, axis=1), "about": lambda e: np.abs(e[:, 2]),
            "across": lambda e: np.hypot(e[:, 0], e[:, 1])}
    if component not in pick:
        raise ValueError(f"Expected component in {sorted(pick)}, got {component!r}.")
    for label, e in errors_rad.items():
        y = pick[component](np.asarray(e, dtype=np.float64)) * ARCSEC_PER_RAD
        ax.semilogy(t_s, np.maximum(y, 1e-4), lw=1.0, label=label)
    ax.set_xlabel("time, s")
    ax.set_ylabel("attitude error, arcsec")
    ax.set_title(title or f"attitude error ({component})")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def plot(result: RunResult, path: Path, title: str) -> None:
    """Figure of (a) the reference's own attitude, (d) uncalibrated and (e) live fused: total and
    about the boresight."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sel = {k: result.errors[k] for k in (f"own {REF}", "fused, q_nom", "fused, live")}
    fig, axes = plt.subplots(2, 1, figsize=(8.5, 7.0), sharex=True)
    plot_attitude_errors(axes[0], result.stamps_s, sel, "total", f"{title}: |e|")
    plot_attitude_errors(axes[1], result.stamps_s, sel, "about", "about the reference boresight")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    description = " ".join(__doc__.split("\n\n")[0].split())
    ap = argparse.ArgumentParser(prog="startracker-align bench --attitude",
                                 description=description)
    ap.add_argument("--quick", action="store_true", help="paper + paper_nobias, 2 seeds, 60")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--exposures", type=int, default=150)
    ap.add_argument("--after", type=int, default=30)
    ap.add_argument("--estimator", default="hybrid")
    ap.add_argument("--scenarios", nargs="+", default=None, choices=sorted(SCENARIOS))
    ap.add_argument("--out", type=Path, default=Path("bench_out"))
    args = ap.parse_args(argv)
    seeds = 2 if args.quick else args.seeds
    n = 60 if args.quick else args.exposures
    if seeds < 1 or n <= args.after or args.after < 0:
        ap.error("--seeds >= 1 and 0 <= --after < --exposures")
    scen = tuple(args.scenarios or (QUICK_SCENARIOS if args.quick else SCENARIOS))
    t0 = time.perf_counter()
    rows, curves = run(scen, seeds, n, args.after, args.estimator)
    print(f"Fused attitude of {REF} (arcsec), exposures {args.after + 1}..{n}, {seeds} seeds, "
          f"estimator {args.estimator}")
    print(table(rows))
    print()
    tg = targets(rows)
    for name, ok, numbers in tg:
        print(f"{'PASS' if ok else ('info' if ok is None else 'FAIL')}  {name}: {numbers}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "attitude.json").write_text(json.dumps(
        {"rows": rows, "targets": [list(t) for t in tg]}, indent=1, allow_nan=True))
    first = scen[0]
    plot(curves[first], args.out / "attitude.png", f"{first} scenario, seed 0")
    print(f"\nattitude benchmark in {time.perf_counter() - t0:.1f} s; wrote "
          f"{args.out / 'attitude.json'}, {args.out / 'attitude.png'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
