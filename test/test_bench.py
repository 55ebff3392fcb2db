"""The benchmark runs, writes the documented JSON rows and the figure."""

import json

from startracker_align.benchmarks import accuracy as bench


def test_bench_subset_writes_rows_and_figure(tmp_path):
    out = tmp_path / "b"
    rc = bench.main(["--scenarios", "paper", "--estimators", "guaranteed", "gls", "naive",
                     "--seeds", "1", "--exposures", "12", "--out", str(out)])
    assert rc == 0
    rows = json.loads((out / "bench.json").read_text())
    keys = {"scenario", "pairing", "estimator", "seed", "final_error_arcsec",
            "exposures_to_2arcsec", "containment_fraction", "largest_semi_axis_arcsec",
            "crlb_arcsec", "floor_arcsec"}
    assert rows and all(keys <= set(r) for r in rows)
    g = [r for r in rows if r["estimator"] == "guaranteed" and r["pairing"] == "all"][0]
    assert g["containment_fraction"] == 1.0
    assert [r for r in rows if r["estimator"] == "gls"][0]["containment_fraction"] is None
    assert 0.5 < g["floor_arcsec"] < 2.0  # the paper's biases: about 1″
    assert (out / "convergence.png").stat().st_size > 10_000


def test_noise_model_benchmark_shows_polar_angles_fit_the_paper_trackers() -> None:
    """The paper's trackers err in two polar angles: assuming ``polar_angles`` weights the pairs
    right (smaller error without biases, consistent covariance) where ``isotropic`` does not."""
    from startracker_align.benchmarks import noise_models

    rows = {(r['scenario'], r['estimator'], r['assumed']): r
            for r in noise_models.run(seeds=1, n=60)}
    polar = rows[('paper_nobias', 'gls', 'polar_angles')]
    iso = rows[('paper_nobias', 'gls', 'isotropic')]
    assert polar['error_mean_arcsec'] < 0.5 * iso['error_mean_arcsec']
    assert 0.2 < polar['nees_mean'] < 15.0
    assert '| paper_nobias | gls | polar_angles |' in noise_models.table(list(rows.values()))


_TINY = ["--scenarios", "paper", "--estimators", "naive", "--seeds", "1", "--exposures", "4"]


def _fake_targets(rows):
    """A benchmark's targets replaced by fixed verdicts (the real ones need full runs)."""
    return lambda summary: list(rows)


def test_check_exits_nonzero_when_a_target_fails(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bench, "targets", _fake_targets(
        [("a target that fails", False), ("a target met", True), ("not in this run", None)]))
    monkeypatch.setattr(bench, "scalar_update_cost_us", lambda: {})
    assert bench.main([*_TINY, "--out", str(tmp_path / "plain")]) == 0  # report only
    capsys.readouterr()
    assert bench.main([*_TINY, "--out", str(tmp_path / "check"), "--check"]) == 1
    out, err = capsys.readouterr()
    assert "FAIL  a target that fails" in out
    assert "bench --check: 1 target(s) FAIL: a target that fails" in err


def test_check_exits_zero_when_no_target_fails(tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "targets", _fake_targets(
        [("a target met", True), ("not in this run", None)]))  # n/a is not a failure
    monkeypatch.setattr(bench, "scalar_update_cost_us", lambda: {})
    assert bench.main([*_TINY, "--out", str(tmp_path), "--check"]) == 0


def test_bag_throughput_failed_targets():
    from startracker_align.benchmarks import throughput

    target = throughput.TARGET_EXPOSURES_PER_S
    results = {
        "process": [
            {"pairing": "all", "estimator": "hybrid", "decoder": "builtin",
             "exposures_per_s": target / 10},
            {"pairing": "all", "estimator": "gls", "decoder": "builtin",
             "exposures_per_s": target * 2},
            {"pairing": "paper", "estimator": "hybrid", "decoder": "builtin",
             "exposures_per_s": target / 10},  # no target under pairing paper
        ],
        "decoders_identical": True,
        "stages": [{"pairing": "all", "estimator": "hybrid", "engine_matches_process": False}],
    }
    assert throughput.failed_targets(results) == [
        f"process all/hybrid/builtin 2-min target ({target / 10:.0f} exposures/s < "
        f"{target:.0f})",
        "staged engine pass (all/hybrid) ends at the end-to-end estimate",
    ]
