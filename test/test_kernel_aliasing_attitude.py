"""The fused-attitude kernel (``attitude_c``) refuses outputs that share memory with another
argument, as every other compiled entry does (``test_kernel_aliasing.py``).

``fuse``: its ``used`` counts are summed over ``start``'s rows of ``keep``, so either output as a
view of ``start`` would let the kernel rewrite the row bounds after checking them and read
``keep`` out of bounds; every output is checked against every argument (ValueError naming the
two, nothing computed). ``fuse_matched`` copies the stars and estimates before any work, so its
two outputs are checked against its parameters and each other. Fresh arrays still work, with the
same results twice (bit for bit).
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest

from startracker_align.core import attitude, kernels
from startracker_align.core.simulator import load_scenario

KC = kernels.get("attitude_c")
pytestmark = pytest.mark.skipif(KC is None, reason="attitude_c is not built / not active")

MESSAGE = re.compile(r"^(\w+): (\S+) overlaps (\S+) \(outputs must be arrays of their own\)$")


def _exposures() -> list[Any]:
    scn = load_scenario("paper")
    return [scn.simulator(name).exposure(3) for name in scn.tracker_names]


def _fuse_args() -> dict[str, Any]:
    """``fuse``'s arguments by name, in order, for the paper scenario's exposure 3 (two
    trackers, the second with a small misalignment estimate)."""
    exps = _exposures()
    counts = [e.stars.count for e in exps]
    start = np.array([0, counts[0], counts[0] + counts[1]], dtype=np.int64)
    q_rel = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]])
    cov = np.zeros((2, 3, 3))
    cov[1] = np.eye(3) * 1e-10
    sigma, model, bound = attitude._noise_arrays([5e-6, 5e-6], ["isotropic", "isotropic"],
                                                 [2e-5, 2e-5])
    n = int(start[-1])
    return {
        "measured": np.concatenate([e.stars.measured_unit for e in exps]),
        "catalog": np.concatenate([e.stars.catalog_unit for e in exps]),
        "start": start, "q_rel": q_rel, "theta": np.zeros((2, 3)), "cov": cov, "sigma": sigma,
        "model": model, "bound": bound, "weight_alignment": True, "reject_outliers": True,
        "constants": attitude._KERNEL_CONSTANTS.copy(), "keep": np.ones(n, dtype=np.int64),
        "used": np.empty(2, dtype=np.int64), "q_out": np.empty(4),
        "cov_out": np.empty((3, 3)), "cov_stars_out": np.empty((3, 3)),
        "cov_align_out": np.empty((3, 3)),
    }


def _assert_refused(call: Any, entry: str, output: str, other: str) -> None:
    with pytest.raises(ValueError) as info:
        call()
    m = MESSAGE.match(str(info.value))
    assert m is not None, str(info.value)
    assert m.group(1) == entry
    assert {m.group(2), m.group(3)} == {output, other}


@pytest.mark.parametrize("output, other", [
    ("used", "start"), ("keep", "start"), ("q_out", "q_rel"), ("cov_out", "cov"),
    ("cov_stars_out", "cov_out"), ("cov_align_out", "measured")])
def test_fuse_refuses_an_output_sharing_memory(output: str, other: str) -> None:
    args = _fuse_args()
    before = {k: v.copy() for k, v in args.items() if isinstance(v, np.ndarray)
              and k not in ("keep", "used", "q_out", "cov_out", "cov_stars_out",
                            "cov_align_out")}
    shape, dtype = args[output].shape, args[output].dtype
    size = int(np.prod(shape)) * dtype.itemsize
    if args[other].nbytes >= size:      # the output: a view of the other's first bytes
        host = args[other]
        args[output] = host.reshape(-1).view(np.uint8)[:size].view(dtype).reshape(shape)
    else:                               # a smaller other: its first element the output's last
        assert dtype == args[other].dtype, "the test overlaps arrays of one dtype only"
        big = np.empty(args[output].size + args[other].size - 1, dtype=dtype)
        out = big[:args[output].size]
        out[...] = args[output].reshape(-1)
        big[args[output].size - 1:] = args[other].reshape(-1)
        host = args[other] = big[args[output].size - 1:].reshape(args[other].shape)
        args[output] = out.reshape(shape)
        before[other] = host.copy()
    _assert_refused(lambda: KC.fuse(*args.values()), "fuse", output, other)
    for k, v in before.items():        # no input written (the other: its own values)
        np.testing.assert_array_equal(args[k], v)


def test_fuse_with_fresh_arrays_gives_the_same_results_twice() -> None:
    a, b = _fuse_args(), _fuse_args()
    ra, rb = KC.fuse(*a.values()), KC.fuse(*b.values())
    assert ra == rb and ra[0] == 0
    for k in ("keep", "used", "q_out", "cov_out", "cov_stars_out", "cov_align_out"):
        assert a[k].tobytes() == b[k].tobytes(), k


def _matched_call(q_out: np.ndarray, cov_out: np.ndarray, params: np.ndarray | None = None
                  ) -> Any:
    scn = load_scenario("paper")
    names = list(scn.tracker_names)
    noise = {n: _Noise() for n in names}
    fusion = attitude.ExposureFusion(names[0], names, noise)
    prm = fusion._frame_params if params is None else params
    estimates = [(np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), np.eye(3) * 1e-10)]
    return KC.fuse_matched(_exposures(), estimates, prm, fusion.names, q_out, cov_out), prm


class _Noise:
    """A noise model as the engine's (``NoiseLike``)."""

    sigma_rad = 5e-6
    model = "isotropic"
    bound_rad = 2e-5


def test_fuse_matched_refuses_outputs_sharing_memory() -> None:
    (status, _, _), params = _matched_call(np.empty(4), np.empty((3, 3)))
    assert status == 0
    shared = np.empty(9)
    _assert_refused(lambda: _matched_call(shared[:4], shared.reshape(3, 3)), "fuse_matched",
                    "q_out", "cov_out")
    host = params.copy()
    _assert_refused(lambda: _matched_call(host[:4], np.empty((3, 3)), host), "fuse_matched",
                    "q_out", "params")


def test_fuse_matched_with_fresh_arrays_gives_the_same_results_twice() -> None:
    qa, ca, qb, cb = np.empty(4), np.empty((3, 3)), np.empty(4), np.empty((3, 3))
    (ra, _), (rb, _) = _matched_call(qa, ca), _matched_call(qb, cb)
    assert ra == rb and ra[0] == 0
    assert qa.tobytes() == qb.tobytes() and ca.tobytes() == cb.tobytes()
