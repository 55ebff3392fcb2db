"""Long runs through the engine: SPD, finite, truth inside, memory flat (short version of
bench/long_run.py, which runs 10⁶ exposures)."""

import importlib.util
import io
import sys
from pathlib import Path

import pytest


def _long_run_module():
    path = Path(__file__).resolve().parents[1] / "bench" / "long_run.py"
    spec = importlib.util.spec_from_file_location("long_run", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["long_run"] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("estimator, pairing, n", [("guaranteed", "paper", 3000),
                                                   ("hybrid", "all", 600)])
def test_long_run_stays_spd_finite_containing_and_memory_flat(estimator, pairing, n):
    out = io.StringIO()
    result = _long_run_module().run(n, estimator, pairing, "bounded", 300, out=out)
    text = out.getvalue()
    assert len(result.checkpoints) == n // 300, text
    for c in result.checkpoints:
        assert c.spd and c.finite and c.inside, (c, text)
        # the truth is inside the ellipsoid, so the error is below its largest semi-axis
        assert 0.0 <= c.error_arcsec <= c.largest_semi_axis_arcsec, (c, text)
    # the set shrinks: the last check's largest semi-axis is below the initial 30' = 1800"
    assert result.checkpoints[-1].largest_semi_axis_arcsec < 1800.0, text
    assert result.growth_kib < 1024.0, text
    assert result.drops == {}, text
    assert result.ok
    # and the table printed is the checkpoints' (first and last rows)
    assert f"| {result.checkpoints[0].exposures} |" in text
    assert f"| {result.checkpoints[-1].exposures} |" in text
