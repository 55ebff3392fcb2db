"""The benchmark runs, writes the documented JSON rows and the figure."""

import json

import pytest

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


def _has_baseline_history():
    from startracker_align.benchmarks import throughput

    root = throughput.source_root()
    return throughput._git(root, "cat-file", "-e",
                           f"{throughput.BASELINE_COMMIT}^{{commit}}").returncode == 0


def test_bag_throughput_prints_the_release_baseline_side_by_side(tmp_path, monkeypatch, capsys):
    """``bench --bags`` on a tiny bag: release 0.1.0 (from the git history) and this version
    both process the bag the current ``simulate`` wrote, every exposure, and the table shows
    both rates and their ratio for pairings all and paper (no timing asserted)."""
    from startracker_align.benchmarks import throughput

    monkeypatch.setattr(throughput, "scalar_update_cost_us", lambda: {})
    out_dir = tmp_path / "out"
    assert throughput.main(["--exposures", "10", "--no-pin", "--profile-top", "3",
                            "--out", str(out_dir)]) == 0
    out = capsys.readouterr().out
    base = json.loads((out_dir / "bench_bags.json").read_text())["baseline"]
    if not _has_baseline_history():
        assert not base["available"]
        assert "0.1.0 baseline skipped: " in out
        return
    assert base["available"] and base["bag"] == "current simulate"
    assert [r["pairing"] for r in base["rows"]] == ["all", "paper"]
    for r in base["rows"]:
        assert r["estimator_baseline"] == r["estimator_now"] == "hybrid"
        assert r["frames_baseline"] == r["frames_now"] == {"st2": 10}
        assert r["ratio"] == pytest.approx(r["now_per_s"] / r["baseline_per_s"], rel=1e-12)
        assert f"| {r['pairing']} | hybrid / hybrid | {r['baseline_per_s']:.0f} | " in out
    assert "### `process` 0.1.0 (5b30178) vs now: same bag (current simulate)" in out
    assert "### Where the time of `process` goes (µs per exposure, each stage alone)" in out


def test_bag_throughput_baseline_falls_back_to_the_release_simulate(tmp_path, monkeypatch):
    """When 0.1.0 cannot use the current bag, both versions read a bag of 0.1.0's simulate."""
    from startracker_align.benchmarks import throughput

    if not _has_baseline_history():
        pytest.skip("no git history of release 0.1.0 here")
    monkeypatch.setattr(throughput, "_reads_every_exposure", lambda run, n: False)
    bag = tmp_path / "now_bag"
    throughput.time_simulate(10, "mcap", bag)
    base = throughput.baseline(bag, 10, tmp_path / "work", lambda text: None, repeats=1,
                               pairings=("paper",))
    assert base["available"]
    assert base["bag"].startswith("0.1.0 simulate (")
    assert (tmp_path / "work" / "paper_0.1.0_simulate" / "metadata.yaml").is_file()
    (row,) = base["rows"]
    assert row["frames_baseline"] == row["frames_now"] == {"st2": 10}


def test_bag_throughput_baseline_skipped_without_git_history(tmp_path, monkeypatch):
    """Outside a git checkout the baseline is skipped with one clear line, not an error."""
    from startracker_align.benchmarks import throughput

    monkeypatch.setattr(throughput, "source_root", lambda: tmp_path)
    base = throughput.baseline(tmp_path / "no_bag", 10, tmp_path / "work", lambda text: None)
    assert base == {"available": False,
                    "reason": f"{tmp_path} is not a git checkout (no .git)"}
    assert throughput.baseline_report(base) == [
        f"0.1.0 baseline skipped: {tmp_path} is not a git checkout (no .git)"]
    results = {"process": [], "decoders_identical": True, "stages": [], "baseline": base}
    assert throughput.failed_targets(results) == []
    results["baseline"] = {"available": True, "rows": [
        {"pairing": "all", "estimator_now": "hybrid", "ratio": 12.0},
        {"pairing": "paper", "estimator_now": "hybrid", "ratio": 4.0}]}
    assert throughput.failed_targets(results) == ["process paper/hybrid vs 0.1.0: 4.00× < 10×"]
