"""Issue 11, glue round 3: the fused attitude's glue. ``_sym`` halving in place gives
``0.5 * (x + x.T)`` bit for bit, and :meth:`ExposureFusion.fuse` (stars copied into each
tracker's rows) gives the general call's bits, zero-star trackers and reused work arrays
included."""

from dataclasses import fields

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from startracker_align.core import attitude, kernels
from startracker_align.core.attitude import AlignmentEstimate, ExposureFusion, fuse_exposure
from startracker_align.core.estimators import NoiseModel
from startracker_align.core.rotations import (arcsec_to_rad, quat_multiply, quat_to_matrix,
                                              rotvec_to_quat)
from startracker_align.core.types import StarFrame, TrackerExposure


@settings(max_examples=300, derandomize=True, deadline=None)
@given(x=hnp.arrays(np.float64, (3, 3), elements=st.floats()))   # (NaN and inf included)
def test_sym_in_place_equals_the_formula_bit_for_bit(x):
    """``s = x + xᵀ; s *= 0.5`` is ``0.5 * (x + x.T)``: the same two IEEE operations per
    element (the product commutes), so the same bits, NaN, infinities and signed zeros
    included; and a new array (``x`` untouched)."""
    before = x.tobytes()
    with np.errstate(over="ignore", invalid="ignore"):     # (huge entries: inf, both ways)
        got, formula = attitude._sym(x), 0.5 * (x + x.T)
    assert got.tobytes() == formula.tobytes()
    assert got is not x and x.tobytes() == before


def _unit_rows(rng, m):
    v = rng.normal(size=(m, 3))
    return v / np.linalg.norm(v, axis=1)[:, None]


def _noise(rng, names):
    """A noise model per tracker (σ 1–5 arcsec, both models, bound 6 σ)."""
    sigma = [arcsec_to_rad(float(rng.uniform(1.0, 5.0))) for _ in names]
    return {n: NoiseModel(6.0 * s, s, "isotropic" if j % 2 else "polar_angles")
            for j, (n, s) in enumerate(zip(names, sigma))}


def _exposures(rng, names, counts, noise):
    """Trackers ``names`` with ``counts`` stars (noisy, some swapped for another star) and the
    aligned ones' estimates, as :meth:`ExposureFusion.fuse` takes them."""
    a = quat_to_matrix(rotvec_to_quat(rng.normal(size=3)))
    exposures, estimates = [], []
    for j, (name, m) in enumerate(zip(names, counts)):
        sigma = noise[name].sigma_rad
        theta = rng.normal(size=3) * arcsec_to_rad(20.0)
        q_rel = (np.array([0.0, 0.0, 0.0, 1.0]) if j == 0 else
                 quat_multiply(rotvec_to_quat(theta), rotvec_to_quat(rng.normal(size=3))))
        b = _unit_rows(rng, m)
        r = b @ (a @ quat_to_matrix(q_rel)).T
        if m:
            b = b + rng.normal(size=b.shape) * sigma
            b /= np.linalg.norm(b, axis=1)[:, None]
            r[rng.uniform(size=m) < 0.15] = _unit_rows(rng, 1)[0]
        exposures.append(TrackerExposure(name, 100 + j, np.array([0.0, 0.0, 0.0, 1.0]),
                                         StarFrame(b, r)))
        if j:
            g = rng.normal(size=(3, 3)) * arcsec_to_rad(float(rng.uniform(0.1, 30.0)))
            estimates.append(AlignmentEstimate(q_rel, theta, g @ g.T))
    return exposures, estimates


@pytest.mark.parametrize("counts", [(5, 10), (6, 0, 9), (0, 4, 7), (12, 3, 8), (3, 1)])
def test_exposure_fusion_equals_the_general_call_bit_for_bit(counts):
    """:meth:`ExposureFusion.fuse` = ``fuse_exposure(..., validate=False)`` in every field,
    bit for bit, over several exposures with the same star counts (its kept work arrays and
    row slices reused) and with a tracker without stars (the compiled kernel: the fast path
    against the general call's own stacking)."""
    assert kernels.get("attitude_c") is not None
    rng = np.random.default_rng(sum(counts))
    names = [f"st{j + 1}" for j in range(len(counts))]
    noise = _noise(rng, names)
    fusion = ExposureFusion(names[0], names, noise)
    fused = 0
    for _ in range(4):
        exposures, estimates = _exposures(rng, names, counts, noise)
        try:
            general = fuse_exposure(names[0], dict(zip(names, exposures)), noise,
                                    dict(zip(names[1:], estimates)), validate=False)
        except ValueError:
            with pytest.raises(ValueError):
                fusion.fuse(exposures, estimates)
            continue
        got = fusion.fuse(exposures, estimates)
        fused += 1
        for f in fields(got):
            a, b = getattr(got, f.name), getattr(general, f.name)
            assert (a.tobytes() == b.tobytes() if isinstance(a, np.ndarray) else a == b), f.name
    assert fused >= 3 and len(fusion._work) == 1
