"""Long runs through the engine: SPD, finite, truth inside, memory flat (short version of
bench/long_run.py, which runs 10⁶ exposures)."""

import importlib.util
import io
from pathlib import Path

import pytest


def _long_run_module():
    path = Path(__file__).resolve().parents[1] / "bench" / "long_run.py"
    spec = importlib.util.spec_from_file_location("long_run", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("estimator, pairing, n", [("guaranteed", "paper", 3000),
                                                   ("hybrid", "all", 600)])
def test_long_run_stays_spd_finite_containing_and_memory_flat(estimator, pairing, n):
    out = io.StringIO()
    ok = _long_run_module().run(n, estimator, pairing, "bounded", 300, out=out)
    text = out.getvalue()
    assert ok, text
    assert "False" not in text
