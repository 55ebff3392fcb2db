"""``startracker-align process`` output pinned bit for bit on a small bag.

A restructuring must not change what ``process`` computes: the JSON result of a small simulated
bag (paper scenario, 3 s at 10 Hz) is compared, every float by its ``repr``, with a stored result,
``test/data/process_pinned.json``. A change of the estimators that is meant to change the numbers
regenerates the file with ``python test/test_process_pinned.py --regenerate`` and says why in its
commit. History: written by release 0.1.0 (commit 5b30178); the whole redesign (issue 8) kept it
bit for bit; regenerated when the exact feasible set (issue 10) changed the hybrid (its GLS
centre now screened by the set, its ellipsoid shaped by the set's vertices) and the result gained
``feasible_set_vertices_rad`` — ``gls/all`` stayed bit-identical to 0.1.0 throughout; regenerated
once when the compiled kernels (issue 11) became the default path (the pin is that of the
compiled kernels; with ``STARTRACKER_ALIGN_KERNELS=reference`` the numpy references are held to
it within the pair-noise solve's own floor instead, :data:`REFERENCE_RTOL`).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
import sys
from typing import Any

import numpy as np
import pytest

pytest.importorskip('rclpy')

from startracker_align.core import kernels  # noqa: E402
from startracker_align.core.config import AlignmentConfig  # noqa: E402
from startracker_align.core.simulator import load_scenario  # noqa: E402
from startracker_align.offline.process import process_bag, result_json  # noqa: E402
from startracker_align.offline.simulate import write_scenario_bag  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
PINNED = Path(__file__).resolve().parent / 'data' / 'process_pinned.json'
DURATION_S = 3.0
#: Relative agreement of the numpy references with the pin (of the compiled kernels), per array
#: against its largest entry: the εI-regularised solve of the pair-noise Gram matrix under
#: ``all`` pairing (a null space of at least 3: a common rotation of every star leaves every
#: pair's dot product unchanged) is good to ~(u κ)² in either implementation
#: (``test_kernel_pairs.py``); measured between 1e-11 and 1e-9 relative on this bag.
REFERENCE_RTOL = 1e-9
#: (estimator, pairing) cases pinned.
CASES = (('hybrid', 'all'), ('gls', 'all'), ('hybrid', 'paper'))


def compute(workdir: Path) -> dict[str, Any]:
    """The JSON result (without the bag's path) of every case, keyed ``<estimator>/<pairing>``."""
    bag = workdir / 'pinned.bag'
    write_scenario_bag(load_scenario('paper'), DURATION_S, bag)
    base = AlignmentConfig.from_yaml(REPO_ROOT / 'config' / 'alignment.yaml')
    out: dict[str, Any] = {}
    for estimator, pairing in CASES:
        cfg = dataclasses.replace(base, estimator=estimator, pairing=pairing)
        doc = result_json(process_bag(bag, cfg))
        doc.pop('bag')
        out[f'{estimator}/{pairing}'] = doc
    # repr of every float: equality of the JSON text is equality bit for bit
    return json.loads(json.dumps(out, sort_keys=True))


def _assert_close(got: Any, pinned: Any, where: str) -> None:
    if isinstance(pinned, dict):
        assert sorted(got) == sorted(pinned), where
        for key in pinned:
            _assert_close(got[key], pinned[key], f'{where}/{key}')
    elif isinstance(pinned, float) or (isinstance(pinned, list) and pinned and all(
            isinstance(x, (float, list)) for x in pinned)):
        a, b = np.asarray(got, dtype=float), np.asarray(pinned, dtype=float)
        assert a.shape == b.shape, where
        scale = float(np.max(np.abs(b))) if b.size else 0.0
        np.testing.assert_allclose(a, b, rtol=0.0, atol=REFERENCE_RTOL * scale, err_msg=where)
    else:
        assert got == pinned, where


def test_process_json_is_bit_identical_to_the_pinned_result(tmp_path: Path) -> None:
    pinned = json.loads(PINNED.read_text(encoding='utf-8'))
    got = compute(tmp_path)
    assert sorted(got) == sorted(pinned)
    if not kernels.all_compiled():
        _assert_close(got, pinned, 'process')   # the references: within their own floor
        return
    for case in pinned:
        assert (json.dumps(got[case], sort_keys=True)
                == json.dumps(pinned[case], sort_keys=True)), case


if __name__ == '__main__' and '--regenerate' in sys.argv:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        PINNED.write_text(json.dumps(compute(Path(d)), indent=1, sort_keys=True) + '\n',
                          encoding='utf-8')
    print(f'wrote {PINNED}')
