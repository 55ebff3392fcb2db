"""Benchmark: every estimator x pairing x scenario, against the Cramér–Rao bound and the bias
floor.

``startracker-align bench`` or ``python -m startracker_align.benchmarks``:

    --quick            a subset (2 seeds, 60 exposures, paper + bounded) in well under a minute
    --seeds N          seeds per scenario (default 5)
    --exposures N      exposures per run (default 150)
    --json FILE        the per-run rows (default bench_out/bench.json)
    --out DIR          figures and JSON (default bench_out)
    --attitude         also the fused-attitude table (``benchmarks.attitude``; ``--quick`` applies)

Per (scenario, seed) the exposures are simulated once (``core.simulator``) and fed to every
estimator (``core.estimators``) through the same :class:`ExposureContext` the engine builds.
What each estimator assumes of the noise (bound, σ, model) follows from the scenario's tracker
spec by :func:`assumed_noise` — the multiple used is stated there.

Columns: final error ``|θ̂ − θ_true|`` (arcsec) after the last exposure; exposures after which the
error stays below 5″ / 2″ (null if never); containment fraction (exposures whose ellipsoid held
the truth; null for point estimators); largest semi-axis (arcsec); the CRLB (rms, arcsec) for
the Gaussian part of the noise after the same exposures; the bias floor (arcsec): the error of
``gls``/``all`` on the same exposures simulated without random noise (biases kept).

Tightness (set estimators, after the last exposure): the exact feasible set of the run's strips
is kept by a reference :class:`FeasibleSetFilter` on the same exposures (linearised at its own
vertex centroid); along each principal axis ``u`` of the published ``P`` the ratio
``sqrt(λ_u) / ((max_v u·v − min_v u·v) / 2)`` over the set's vertices (median over axes and seeds,
worst axis), and the volume-equivalent ratio ``(det P / det P_MVEE)^{1/6}`` to the MVEE of the
exact set (volume within 1e-4). The reference filter's time per exposure is the set-update cost.

Drift (``--drift``): the ``thermal`` scenarios over two periods of the misalignment's sinusoid,
with ``misalignment_rate_bound_arcsec_s`` = a valid bound (``2π |a| / T`` plus 5 %) and 0: rms and
max of ``|θ̂ − θ_true(t)|`` over the second period, the fraction of all exposures whose ellipsoid
held θ_true(t), the largest semi-axis over the second period; and as reference the best tracking
filter built on the same pairs: a sliding-window GLS over the last W exposures (W from
:data:`TRACKING_WINDOWS`, the best W reported).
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

from collections import deque

from startracker_align.benchmarks.common import assumed_noise
from startracker_align.benchmarks.common import cell as _fmt
from startracker_align.benchmarks.update_cost import scalar_update_cost_us
from startracker_align.core.ellipsoid import mahalanobis, semi_axes_rad
from startracker_align.core.estimators import (ESTIMATORS, Estimator, ExposureContext,
                                               FeasibleSetFilter, NoiseModel, _gate,
                                               _measurements, _pair_information,
                                               crlb_information, make_estimator, screen_pairs)
from startracker_align.core.measurement import tangent_covariances
from startracker_align.core.mvee import mvee
from startracker_align.core.polytope import FeasiblePolytope
from startracker_align.core.rotations import ARCSEC_PER_RAD, arcsec_to_rad, quat_to_matrix
from startracker_align.core.simulator import Scenario, TrackerSpec, load_scenario

SCENARIOS = ("paper", "paper_nobias", "bounded", "catalog")
PAIRINGS = ("paper", "all")
POINT_ESTIMATORS = tuple(n for n, c in ESTIMATORS.items() if c.kind == "point")
PAIRING_FREE = tuple(n for n, c in ESTIMATORS.items() if not c.uses_pairs)
SET_ESTIMATORS = tuple(n for n, c in ESTIMATORS.items() if c.kind != "point")
DRIFT_SCENARIOS = ("thermal", "thermal_fast")
DRIFT_ESTIMATORS = ("hybrid", "guaranteed", "fogel_huang", "gls")
TRACKING_WINDOWS = (10, 25, 50, 100, 200, 400)
"""Sliding-window lengths (exposures) of the reference tracking filter."""
REF, OTHER = "st1", "st2"
INITIAL_BOUND_ARCMIN = 30.0


@dataclass
class RunData:
    """Simulated exposures of one (scenario, seed), with the exact feasible set of its strips."""

    scenario: Scenario
    contexts: dict[str, list[ExposureContext]]
    theta_true_rad: np.ndarray
    crlb_curve_arcsec: np.ndarray
    floor_arcsec: float
    exact_set: FeasiblePolytope | None = None
    set_update_us: np.ndarray | None = None


def exact_set_run(ctxs: list[ExposureContext], rate_rad_s: float = 0.0
                  ) -> tuple[FeasiblePolytope, np.ndarray]:
    """The reference feasible set after ``ctxs`` and the time of each update (µs): widen,
    linearise at the vertex centroid, screen, intersect (what the estimators do per exposure)."""
    f = FeasibleSetFilter(math.radians(INITIAL_BOUND_ARCMIN / 60.0), rate_rad_s)
    cost = np.empty(len(ctxs))
    for k, c in enumerate(ctxs):
        t0 = time.perf_counter()
        f.predict(c.dt_s)
        f.assimilate(_measurements(c, f.polytope.centroid()))
        cost[k] = (time.perf_counter() - t0) * 1e6
    return f.polytope, cost


def tightness(est: Estimator, exact: FeasiblePolytope) -> dict[str, Any]:
    """Published ellipsoid against the exact set: half-width ratios along P's principal axes
    ``(3,)`` and the volume-equivalent ratio to the exact set's MVEE."""
    lam, axes = np.linalg.eigh(est.shape_rad2)
    proj = exact.vertices @ axes
    ratio = np.sqrt(np.clip(lam, 0.0, None)) / (0.5 * (proj.max(axis=0) - proj.min(axis=0)))
    ref = mvee(exact.vertices, volume_rtol=1e-4)
    vol = (np.linalg.det(est.shape_rad2) / np.linalg.det(ref.shape)) ** (1.0 / 6.0)
    return {"halfwidth_ratios": [float(x) for x in ratio], "volume_ratio_mvee": float(vol)}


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
    exact, cost = exact_set_run(ctxs)
    return RunData(scn, {pairing: ctxs}, theta, _crlb_curve(scn, ctxs), floor, exact, cost)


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
    return {"error_arcsec": err, "inside": inside, "semi_arcsec": semi, "estimator": est,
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
                        "set_update_us_mean": float(np.mean(data.set_update_us)),
                        "set_update_us_median": float(np.median(data.set_update_us)),
                        "set_update_us_steady": float(np.mean(data.set_update_us[10:])),
                    }
                    if est in SET_ESTIMATORS and data.exact_set is not None:
                        row.update(tightness(res["estimator"], data.exact_set))
                    rows.append(row)
                    if scen == scenarios[0] and seed == 0 and pairing == "all":
                        curves[est] = {k: v for k, v in res.items() if k != "estimator"}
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
            "set_update_us_mean": float(np.mean([r["set_update_us_mean"] for r in rs])),
            "set_update_us_steady": float(np.mean([r["set_update_us_steady"] for r in rs])),
        })
        if "halfwidth_ratios" in rs[0]:
            ratios = np.concatenate([r["halfwidth_ratios"] for r in rs])
            out[-1].update(halfwidth_ratio_median=float(np.median(ratios)),
                           halfwidth_ratio_worst=float(np.max(ratios)),
                           volume_ratio_mvee=float(np.max([r["volume_ratio_mvee"]
                                                           for r in rs])))
    return out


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


def tightness_table(summary: list[dict[str, Any]]) -> str:
    """Markdown table of the set estimators' tightness against the exact set."""
    lines = ["| scenario | pairing | estimator | half-width ÷ exact, median [worst axis] | "
             "volume-equivalent ÷ MVEE of the exact set | set update µs/exposure "
             "(mean; after the first 10) |", "|---|---|---|---|---|---|"]
    for s in summary:
        if "halfwidth_ratio_median" not in s:
            continue
        lines.append(f"| {s['scenario']} | {s['pairing']} | {s['estimator']} | "
                     f"{s['halfwidth_ratio_median']:.3f} [{s['halfwidth_ratio_worst']:.3f}] | "
                     f"{s['volume_ratio_mvee']:.3f} | {s['set_update_us_mean']:.0f}; "
                     f"{s['set_update_us_steady']:.0f} |")
    return "\n".join(lines)


class SlidingWindowGls:
    """Reference tracking filter: GLS over the last ``window`` exposures (the same pairs and
    pair-noise weighting as ``gls``; no prior), screened by the ``gls`` gate."""

    def __init__(self, window: int) -> None:
        self.window = window
        self.terms: deque[tuple[np.ndarray, np.ndarray]] = deque()
        self.theta_rad = np.zeros(3)
        self.cov_rad2 = np.eye(3) * math.radians(INITIAL_BOUND_ARCMIN / 60.0) ** 2

    def update(self, ctx: ExposureContext) -> None:
        meas = _measurements(ctx, self.theta_rad)
        if meas.count == 0:
            return
        keep = screen_pairs(meas, _gate(meas, self.theta_rad, self.cov_rad2, ctx)).keep
        sub = meas.subset(keep)
        if sub.count == 0:
            return
        self.terms.append(_pair_information(ctx, sub))
        if len(self.terms) > self.window:
            self.terms.popleft()
        info = sum(t[0] for t in self.terms) + np.eye(3) * 1e-6 / \
            math.radians(INITIAL_BOUND_ARCMIN / 60.0) ** 2
        vec = sum(t[1] for t in self.terms)
        self.theta_rad = np.linalg.solve(info, vec)
        self.cov_rad2 = np.linalg.inv(info)


def drift_rate_bound_arcsec_s(spec: TrackerSpec) -> float:
    """A valid bound on |dθ/dt|: ``2π |a| / T + |r|`` plus 5 % (arcsec/s)."""
    a = float(np.linalg.norm(spec.misalignment_amplitude_arcsec))
    r = float(np.linalg.norm(spec.misalignment_drift_arcsec_s))
    return 1.05 * (2.0 * math.pi * a / spec.misalignment_period_s + r)


def run_drift(name: str, seed: int, rate_hz: float | None = None,
              estimators: tuple[str, ...] = DRIFT_ESTIMATORS,
              windows: tuple[int, ...] = TRACKING_WINDOWS, progress: bool = True
              ) -> list[dict[str, Any]]:
    """Two periods of a thermal scenario: each estimator with the drift bound and with 0,
    and the sliding-window GLS references; one row per (estimator, bound)."""
    overrides: dict[str, Any] = {"seed": seed}
    if rate_hz is not None:
        overrides["rate_hz"] = rate_hz
    scn = load_scenario(name, overrides=overrides)
    spec = scn.tracker(OTHER)
    w_arcsec_s = drift_rate_bound_arcsec_s(spec)
    period = spec.misalignment_period_s
    n = int(round(2.0 * period * scn.rate_hz))
    s1, s2 = scn.simulator(REF), scn.simulator(OTHER)
    noise = (assumed_noise(scn.tracker(REF)), assumed_noise(spec))
    q_nom = scn.nominal_relative_attitude_xyzw(REF, OTHER)
    r0 = math.radians(INITIAL_BOUND_ARCMIN / 60.0)
    runs: dict[tuple[str, float], Any] = {}
    for est in estimators:
        for w in (w_arcsec_s, 0.0):
            runs[(est, w)] = make_estimator(est, r0, float(arcsec_to_rad(w)))
    for win in windows:
        runs[(f"sliding_gls_{win}", 0.0)] = SlidingWindowGls(win)
    err = {key: np.empty(n) for key in runs}
    inside = {key: np.ones(n, dtype=bool) for key in runs}
    semi = {key: np.zeros(n) for key in runs}
    cost = {key: 0.0 for key in runs}
    dt = 1.0 / scn.rate_hz
    for k in range(n):
        e1, e2 = s1.exposure(k), s2.exposure(k)
        ctx = ExposureContext(e1, e2, q_nom, noise[0], noise[1], "all", dt if k else 0.0)
        truth = scn.true_misalignment_rotvec_rad(REF, OTHER, e2.stamp_ns / 1e9)
        for key, est in runs.items():
            t0 = time.perf_counter()
            est.update(ctx)
            cost[key] += time.perf_counter() - t0
            err[key][k] = np.linalg.norm(est.theta_rad - truth) * ARCSEC_PER_RAD
            if isinstance(est, Estimator):
                inside[key][k] = mahalanobis(est.shape_rad2, est.theta_rad, truth) <= 1.0 + 1e-9
                semi[key][k] = semi_axes_rad(est.shape_rad2)[-1] * ARCSEC_PER_RAD
        if progress and k and k % max(n // 10, 1) == 0:
            print(f"  drift {name} seed {seed}: {k}/{n}", file=sys.stderr)
    second = slice(n // 2, n)
    rows = []
    for (est, w), e in err.items():
        is_set = est in ESTIMATORS and ESTIMATORS[est].kind != "point"
        rows.append({
            "scenario": name, "seed": seed, "rate_hz": scn.rate_hz, "exposures": n,
            "estimator": est, "rate_bound_arcsec_s": w,
            "rms_arcsec": float(np.sqrt(np.mean(e[second] ** 2))),
            "max_arcsec": float(np.max(e[second])),
            "containment_fraction": float(np.mean(inside[(est, w)])) if is_set else None,
            "covariance_containment_fraction": (float(np.mean(inside[(est, w)]))
                                                if est == "gls" else None),
            "largest_semi_axis_arcsec": (float(np.max(semi[(est, w)][second]))
                                         if est in ESTIMATORS else None),
            "us_per_exposure": cost[(est, w)] / n * 1e6,
        })
    return rows


def drift_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table of :func:`run_drift` rows (worst over seeds), the best sliding window as
    the reference."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        est = "best sliding-window GLS" if r["estimator"].startswith("sliding_gls_") \
            else r["estimator"]
        groups.setdefault((r["scenario"], est, r["rate_bound_arcsec_s"]), []).append(r)
    lines = ["| scenario | estimator | w ″/s | rms ″ (2nd period) | max ″ | contained | "
             "largest semi-axis ″ | µs/exposure |", "|---|---|---|---|---|---|---|---|"]
    for (scen, est, w), rs in groups.items():
        if est == "best sliding-window GLS":
            by_win: dict[str, list[dict[str, Any]]] = {}
            for r in rs:
                by_win.setdefault(r["estimator"], []).append(r)
            best = min(by_win, key=lambda k: np.mean([r["rms_arcsec"] for r in by_win[k]]))
            rs = by_win[best]
            est = f"best sliding-window GLS (W = {best.rsplit('_', 1)[1]})"
        cont = [r["containment_fraction"] for r in rs if r["containment_fraction"] is not None]
        cov = [r["covariance_containment_fraction"] for r in rs
               if r["covariance_containment_fraction"] is not None]
        semi = [r["largest_semi_axis_arcsec"] for r in rs
                if r["largest_semi_axis_arcsec"] is not None]
        lines.append(
            f"| {scen} | {est} | {w:.4f} | {np.mean([r['rms_arcsec'] for r in rs]):.3f} | "
            f"{np.max([r['max_arcsec'] for r in rs]):.3f} | "
            f"{(f'{min(cont):.4f}' if cont else (f'(3σ: {min(cov):.3f})' if cov else '–'))} | "
            f"{(f'{max(semi):.2f}' if semi else '–')} | "
            f"{np.mean([r['us_per_exposure'] for r in rs]):.0f} |")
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
    for scen in ("paper", "bounded"):
        for est, med, worst, vol in (("guaranteed", 1.2, 1.35, 1.05), ("hybrid", 1.3, 1.5, None)):
            t = get(scen, "all", est)
            if t is None or "halfwidth_ratio_median" not in t:
                continue
            ok = t["halfwidth_ratio_median"] <= med and t["halfwidth_ratio_worst"] <= worst
            out.append((f"{est}/{scen}/all half-width ÷ exact <= {med} median, <= {worst} worst",
                        bool(ok)))
            if vol is not None:
                out.append((f"{est}/{scen}/all volume-equivalent <= {vol} x MVEE",
                            bool(t["volume_ratio_mvee"] <= vol)))
        t = get(scen, "all", "guaranteed")
        if t is not None:
            out.append((f"set update/{scen}/all <= 1 ms per exposure (mean after the first 10)",
                        bool(t["set_update_us_steady"] <= 1000.0)))
    return out


def drift_targets(rows: list[dict[str, Any]]) -> list[tuple[str, bool | None]]:
    """Drift targets: hybrid with the bound ≤ 1.5 × the best tracking filter (rms; the best
    sliding-window GLS or ``gls`` with the bound), and the truth inside every published set
    ellipsoid at every exposure with the bound."""
    out: list[tuple[str, bool | None]] = []
    for scen in sorted({r["scenario"] for r in rows}):
        rs = [r for r in rows if r["scenario"] == scen]
        # the best tracking filter on the same pairs: the best sliding window, or gls with its
        # random walk sized by the bound, whichever is better
        refs = [f"sliding_gls_{w}" for w in TRACKING_WINDOWS]
        cands = [[r["rms_arcsec"] for r in rs if r["estimator"] == name] for name in refs]
        cands.append([r["rms_arcsec"] for r in rs
                      if r["estimator"] == "gls" and r["rate_bound_arcsec_s"] > 0])
        best = min(float(np.mean(c)) for c in cands if c)
        h = [r for r in rs if r["estimator"] == "hybrid" and r["rate_bound_arcsec_s"] > 0]
        out.append((f"drift/{scen}: hybrid rms <= 1.5 x best tracking filter",
                    None if not h else bool(np.mean([r["rms_arcsec"] for r in h]) <= 1.5 * best)))
        for est in ("hybrid", "guaranteed"):
            g = [r for r in rs if r["estimator"] == est and r["rate_bound_arcsec_s"] > 0]
            out.append((f"drift/{scen}: {est} contains the truth at every exposure",
                        None if not g else bool(min(r["containment_fraction"] for r in g) == 1.0)))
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
    ap.add_argument("--estimators", nargs="+", default=None, choices=tuple(ESTIMATORS))
    ap.add_argument("--bags", action="store_true", help="also the bag throughput benchmark")
    ap.add_argument("--attitude", action="store_true",
                    help="also the fused-attitude table (benchmarks.attitude)")
    ap.add_argument("--drift", choices=("auto", "none", "quick", "full"), default="auto",
                    help="drift table: quick = thermal_fast at 1 Hz, 1 seed; full = thermal and "
                         "thermal_fast at 10 Hz; auto = quick with --quick, none with "
                         "--scenarios, else full")
    ap.add_argument("--drift-seeds", type=int, default=2)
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
    print()
    print(tightness_table(summary))
    drift = args.drift
    if drift == "auto":
        drift = "quick" if args.quick else ("none" if args.scenarios else "full")
    drift_rows: list[dict[str, Any]] = []
    if drift == "quick":
        drift_rows = run_drift("thermal_fast", 0, rate_hz=1.0)
    elif drift == "full":
        for scen_d in DRIFT_SCENARIOS:
            for seed in range(args.drift_seeds):
                drift_rows += run_drift(scen_d, seed)
    if drift_rows:
        print()
        print(drift_table(drift_rows))
        print()
        for name, ok in drift_targets(drift_rows):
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
        {"summary": summary, "targets": targets(summary), "scalar_update_us": cost,
         "drift": drift_rows, "drift_targets": drift_targets(drift_rows) if drift_rows else []},
        indent=1))
    if curves:
        plot(curves, args.out / "convergence.png",
             f"{scen[0]} scenario, pairing all, seed 0: misalignment error vs exposure")
    if args.bags:
        from . import throughput  # noqa: PLC0415  (optional part, needs rclpy)
        if throughput.main(["--check"] if args.check else []):
            failed.append("bag throughput (listed above)")
    if args.attitude:
        from . import attitude  # noqa: PLC0415
        print()
        attitude.main((["--quick"] if args.quick else
                       ["--seeds", str(args.seeds), "--exposures", str(args.exposures)])
                      + ["--out", str(args.out)])
    print(f"\n{len(rows)} runs in {time.perf_counter() - t0:.1f} s; wrote {json_path}, "
          f"{args.out / 'convergence.png'}", file=sys.stderr)
    if args.check and failed:
        print(f"bench --check: {len(failed)} target(s) FAIL: " + "; ".join(failed),
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
