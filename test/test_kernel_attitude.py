"""The compiled fused attitude (core/csrc/_attitude_c.c) against its numpy reference.

Three implementations of one computation live in ``core/attitude.py``:

* :func:`fuse_exposure_reference` — the readable form: :func:`fuse_attitude` (validation
  included) repeated per rejected star; the specification;
* ``_solve_exposure`` numpy path (:class:`_PreparedTrackers` and the vectorised screen) — what
  :func:`fuse_exposure` runs without the kernel; bit-identical in the covariance to the
  readable form (its own test in ``test_attitude.py``), the reference of the kernel;
* ``_solve_exposure`` compiled path — the kernel ``attitude_c``, what the engine runs.

Tolerance, and why it is scaled. The kernel does the arithmetic in its own order, inverts its
3×3 matrices by its own Gauss–Jordan elimination (LAPACK's LU in numpy) and starts the
Gauss–Newton iteration from Davenport's q-method (numpy: SVD). Each route is backward stable,
so each result is within ``c · eps · κ`` of the exact one, ``κ`` the condition of the matrices
inverted: the normal matrix ``Λ = Σ_t K_t M_t`` (≈ 1/θ² for a tracker whose stars span θ, up to
~1e5 for a few close stars) and each tracker's ``I + M_t C_t`` (≈ ‖M_t C_t‖, up to ~1e6 early in
a run when ``C_t`` is large against the star noise; ``_PreparedTrackers`` documents the same
sensitivity). Two such results differ by up to ``2 c · eps · κ``: the test allows
``1e-12 + 16 · eps · (κ(Λ) + max_t κ(I + M_t C_t))`` relative to the largest entry of the array
(measured: at most ``3.2 · eps · κ`` over 1,400 random exposures), which is 1e-12 for a
well-conditioned exposure. The discrete outcomes — which stars are kept, the Gauss–Newton
iteration count — must be identical.

With ``reject_outliers=False`` the exposures have no misidentified star: with a degree-off star
kept, Gauss–Newton converges slowly (contraction near 1) and stops at ``|φ| < 1e-13`` at a point
that depends on its start beyond the tolerance above; that is the intended input of the screen,
not of the solution alone.
"""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from startracker_align.core import attitude, kernels
from startracker_align.core.attitude import (AlignmentEstimate, TrackerStars, fuse_exposure,
                                             fuse_exposure_reference)
from startracker_align.benchmarks.attitude import engine_config
from startracker_align.core.engine import AlignmentEngine
from startracker_align.core.estimators import NoiseModel
from startracker_align.core.measurement import tangent_factors
from startracker_align.core.rotations import (arcsec_to_rad, quat_multiply, quat_to_matrix,
                                              rotvec_to_quat, unit_vectors_from_polar)
from startracker_align.core.simulator import load_scenario
from startracker_align.core.types import StarFrame, TrackerExposure

EPS = float(np.finfo(np.float64).eps)
SIGMA_RAD = float(arcsec_to_rad(0.5))
KAPPA_FACTOR = 16.0
"""Multiple of ``eps · κ`` allowed between the two backends (module doc)."""


def _field(rng, m, fov_deg=8.5):
    """``(m, 3)`` random directions in a circular field around +z."""
    return unit_vectors_from_polar(rng.uniform(-np.pi, np.pi, m),
                                   np.radians(fov_deg) * np.sqrt(rng.uniform(0, 1, m)))


def _random_exposure(seed, outliers=True):
    """A matched exposure of 1–3 trackers (random sizes 0–14, noise models, σ, q_rel and
    alignment covariances from 0.1″ to 30″), with misidentified stars (``outliers``)."""
    rng = np.random.default_rng(seed)
    a = quat_to_matrix(rotvec_to_quat(rng.normal(size=3)))
    exposures, noise, estimates = {}, {}, {}
    for j in range(int(rng.integers(1, 4))):
        name = f"st{j + 1}"
        model = str(rng.choice(["isotropic", "polar_angles"]))
        sigma = SIGMA_RAD * float(rng.uniform(0.5, 3.0))
        theta = rng.normal(size=3) * arcsec_to_rad(20.0)
        q_rel = (np.array([0.0, 0.0, 0.0, 1.0]) if j == 0 else
                 quat_multiply(rotvec_to_quat(theta), rotvec_to_quat(rng.normal(size=3))))
        m = int(rng.integers(0 if j else 2, 15))
        b = _field(rng, m)
        r = b @ (a @ quat_to_matrix(q_rel)).T
        if m:
            f = tangent_factors(b, sigma, model)
            b = b + np.einsum("mij,mj->mi", f, rng.standard_normal((m, 2)))
            b /= np.linalg.norm(b, axis=1, keepdims=True)
        if outliers:
            for i in np.flatnonzero(rng.uniform(size=m) < 0.15):
                r[i] = _field(rng, 1)[0] @ (a @ quat_to_matrix(q_rel)).T   # misidentified
        exposures[name] = TrackerExposure(name, 100, np.array([0.0, 0.0, 0.0, 1.0]),
                                          StarFrame(b, r))
        noise[name] = NoiseModel(6.0 * sigma, sigma, model)
        g = rng.normal(size=(3, 3)) * arcsec_to_rad(float(rng.uniform(0.1, 30.0)))
        estimates[name] = AlignmentEstimate(q_rel, theta, g @ g.T)
    return exposures, noise, estimates


def _both(inputs, bounds, weight_alignment, reject_outliers):
    """``(numpy, compiled)`` results of ``_solve_exposure`` on the same inputs."""
    with kernels.reference_only():
        ref = attitude._solve_exposure(inputs, bounds, weight_alignment, reject_outliers)
    return ref, attitude._solve_exposure(inputs, bounds, weight_alignment, reject_outliers)


def _condition(inputs, keep, weight_alignment):
    """``κ(Λ) + max_t κ(I + M_t C_t)`` of the solution from the stars ``keep`` (module doc)."""
    prep = attitude._PreparedTrackers.build(inputs)
    aligned = weight_alignment and bool(np.any(prep.c_align != 0.0))
    lam, kappa_k = np.zeros((3, 3)), 1.0
    for j in range(len(inputs)):
        k = keep[prep.start[j]:prep.start[j + 1]]
        b, w = prep.body[j][k], prep.weight[j][k]
        m = float(np.sum(w)) * np.eye(3) - np.einsum("i,ij,ik->jk", w, b, b)
        if aligned:
            i_mc = np.eye(3) + m @ prep.c_align[j]
            kappa_k = max(kappa_k, float(np.linalg.cond(i_mc)))
            m = np.linalg.solve(i_mc, m)
        lam += m
    return float(np.linalg.cond(lam)) + kappa_k


def _refinement_has_work(inputs, keep, weight_alignment):
    """Whether Gauss–Newton moves the Wahba start: some kept star belongs to a tracker with a
    non-zero alignment covariance. If none does, the start is already the optimum, the first
    step is the start's rounding (~eps · κ(Λ) rad, near ``CONVERGED_RAD`` = 1e-13 rad for
    κ ≳ 500) and the iteration count (1 or 2) is decided by rounding — not a generic input."""
    if not weight_alignment:
        return False
    start = np.cumsum([0] + [len(t.measured_unit) for t in inputs])
    return any(np.any(t.alignment_covariance_rad2 != 0.0) and keep[start[j]:start[j + 1]].any()
               for j, t in enumerate(inputs))


def _assert_close(got, ref, rtol):
    """``|got − ref| <= rtol · max|ref|`` elementwise (the scale of the array)."""
    np.testing.assert_allclose(got, ref, rtol=0, atol=rtol * float(np.max(np.abs(ref))))


def _assert_equivalent(inputs, bounds, weight_alignment, reject_outliers):
    """The two backends agree: kept stars and iterations exactly, numbers within the scaled
    tolerance (module doc). Returns the numpy ``(solution, kept stars, rtol)``, or ``None`` if
    both refused."""
    try:
        with kernels.reference_only():
            attitude._solve_exposure(inputs, bounds, weight_alignment, reject_outliers)
    except ValueError as exc:
        with pytest.raises(ValueError) as compiled_exc:
            attitude._solve_exposure(inputs, bounds, weight_alignment, reject_outliers)
        assert str(compiled_exc.value) == str(exc)
        return None
    (ref, keep_ref), (got, keep_got) = _both(inputs, bounds, weight_alignment, reject_outliers)
    np.testing.assert_array_equal(keep_got, keep_ref)
    assert got.stars_used == ref.stars_used
    if _refinement_has_work(inputs, keep_ref, weight_alignment):
        assert got.iterations == ref.iterations
    else:           # the start is the optimum: the count is its rounding against CONVERGED_RAD
        assert abs(got.iterations - ref.iterations) <= 1
    rtol = 1e-12 + KAPPA_FACTOR * EPS * _condition(inputs, keep_ref, weight_alignment)
    _assert_close(got.q_ref_in_icrf_xyzw, ref.q_ref_in_icrf_xyzw, rtol)
    _assert_close(got.covariance_rad2, ref.covariance_rad2, rtol)
    _assert_close(got.covariance_stars_rad2, ref.covariance_stars_rad2, rtol)
    if np.any(ref.covariance_alignment_rad2 != 0.0):
        _assert_close(got.covariance_alignment_rad2, ref.covariance_alignment_rad2, rtol)
    else:
        np.testing.assert_array_equal(got.covariance_alignment_rad2, 0.0)
    assert got.q_ref_in_icrf_xyzw[3] >= 0.0
    return ref, keep_ref, rtol


def test_the_compiled_attitude_kernel_is_active_in_this_install():
    assert kernels.get("attitude_c") is not None
    assert kernels.status()["attitude_c"] == "compiled"


@settings(max_examples=300, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), weight_alignment=st.booleans(),
       reject_outliers=st.booleans())
def test_compiled_equals_numpy_on_random_exposures_of_one_to_three_trackers(
        seed, weight_alignment, reject_outliers):
    exposures, noise, estimates = _random_exposure(seed, outliers=reject_outliers)
    inputs, bounds = attitude._exposure_inputs("st1", exposures, noise, estimates)
    _assert_equivalent(inputs, bounds, weight_alignment, reject_outliers)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1))
def test_fuse_exposure_compiled_equals_its_readable_reference(seed):
    """The public entry point with the kernel against the readable specification (which the
    numpy fast path equals bit for bit in the covariance): same star decisions, same numbers
    within the scaled tolerance."""
    exposures, noise, estimates = _random_exposure(seed)
    args = ("st1", exposures, noise, estimates)
    try:
        ref = fuse_exposure_reference(*args)
    except ValueError as exc:
        with pytest.raises(ValueError) as compiled_exc:
            fuse_exposure(*args)
        assert str(compiled_exc.value) == str(exc)
        return
    got = fuse_exposure(*args)
    assert got.stars_used == ref.stars_used and got.stars_rejected == ref.stars_rejected
    inputs, bounds = attitude._exposure_inputs("st1", exposures, noise, estimates)
    checked = _assert_equivalent(inputs, bounds, True, True)
    assert checked is not None
    rtol = checked[2]
    _assert_close(got.q_ref_in_icrf_xyzw, ref.q_ref_in_icrf_xyzw, rtol)
    _assert_close(got.covariance_rad2, ref.covariance_rad2, rtol)


def _engine_inputs(scenario, n, misid_rate):
    """The inputs ``AlignmentEngine`` gives :func:`fuse_exposure` (through its prepared
    :meth:`attitude.ExposureFusion.fuse_arrays`, whose result must be that call's, bit for bit,
    on the :class:`attitude.AlignmentEstimate` s of its ``(q_rel, θ̂, P)``) on the
    first ``n`` exposures of ``scenario`` (the bench's configuration: hybrid, the assumed
    noise), with misidentified stars at ``misid_rate`` per exposure:
    ``[(reference, exposures, noise, estimates), ...]``."""
    scn = load_scenario(scenario, overrides={"misid_rate_per_exposure": misid_rate})
    engine = AlignmentEngine(engine_config(scn))
    sims = {name: scn.simulator(name) for name in scn.tracker_names}
    recorded = []
    prepared_fuse = attitude.ExposureFusion.fuse_arrays

    def record(self, exposures, triples):
        estimates = [attitude.AlignmentEstimate(q, t, attitude._sym(np.asarray(p, np.float64)))
                     for q, t, p in triples]
        args = (self.reference, dict(zip(self.names, exposures)), dict(self.noise),
                dict(zip(self.names[1:], estimates)))
        recorded.append(args)
        out = prepared_fuse(self, exposures, triples)
        general = fuse_exposure(*args, validate=False)
        for f in dataclasses.fields(out):
            a, b = getattr(out, f.name), getattr(general, f.name)
            assert (a.tobytes() == b.tobytes() if isinstance(a, np.ndarray) else a == b), f.name
        return out

    mp = pytest.MonkeyPatch()
    mp.setattr(attitude.ExposureFusion, "fuse_arrays", record)
    try:
        for k in range(n):
            for name, sim in sims.items():
                exp = sim.exposure(k)
                engine.add_attitude(name, exp.stamp_ns, exp.attitude_xyzw)
                engine.add_stars(name, exp.stamp_ns, exp.stars)
    finally:
        mp.undo()
    assert len(recorded) == n
    return recorded


@pytest.mark.parametrize("scenario", ["paper", "paper_3trackers"])
def test_compiled_equals_numpy_on_the_paper_scenarios_as_the_engine_feeds_them(scenario):
    """From the first exposure (alignment unknown: ``C_t`` large, ``I + M_t C_t`` worst
    conditioned) to the converged estimate; misidentified stars at 0.5 per exposure so the
    screen rejects some. Both levels: the solution from the prepared inputs, and
    :func:`fuse_exposure` end to end (the kernel forms ``C_t = J_l P J_lᵀ`` itself)."""
    rejected = 0
    for args in _engine_inputs(scenario, 60, 0.5):
        inputs, bounds = attitude._exposure_inputs(*args)
        checked = _assert_equivalent(inputs, bounds, True, True)
        assert checked is not None
        ref, _, rtol = checked
        rejected += sum(len(t.measured_unit) for t in inputs) - sum(ref.stars_used.values())
        with kernels.reference_only():
            numpy_out = fuse_exposure(*args, validate=False)
        compiled_out = fuse_exposure(*args, validate=False)
        assert compiled_out.stars_rejected == numpy_out.stars_rejected
        assert compiled_out.stars_used == numpy_out.stars_used
        _assert_close(compiled_out.q_ref_in_icrf_xyzw, numpy_out.q_ref_in_icrf_xyzw, rtol)
        _assert_close(compiled_out.covariance_rad2, numpy_out.covariance_rad2, rtol)
    assert rejected >= 10          # the screen was exercised (about 30 misidentified stars)


def test_the_compiled_result_is_deterministic_bit_for_bit():
    exposures, noise, estimates = _random_exposure(7)
    runs = [fuse_exposure("st1", exposures, noise, estimates) for _ in range(3)]
    for r in runs[1:]:
        np.testing.assert_array_equal(r.q_ref_in_icrf_xyzw, runs[0].q_ref_in_icrf_xyzw)
        np.testing.assert_array_equal(r.covariance_rad2, runs[0].covariance_rad2)
        assert r.stars_rejected == runs[0].stars_rejected


def test_the_compiled_path_refuses_too_few_stars_as_the_reference_does():
    rng = np.random.default_rng(3)
    b = _field(rng, 1)
    one = TrackerStars("st1", b, b, SIGMA_RAD)
    with pytest.raises(ValueError, match="at least 2 non-parallel stars in total, got 1"):
        attitude._solve_exposure([one], [1e-5], True, True)


def test_the_screen_can_reject_down_to_too_few_stars_and_says_so_on_both_paths():
    """Two stars, one misidentified: neither fits the other's solution; the screen drops the
    worse and the remaining one star cannot fix an attitude — both backends refuse alike."""
    rng = np.random.default_rng(4)
    b = _field(rng, 2)
    r = b.copy()
    r[0] = _field(rng, 1)[0]
    t = TrackerStars("st1", b, r, SIGMA_RAD)
    msgs = []
    for ctx in (kernels.reference_only(), contextlib.nullcontext()):
        with ctx, pytest.raises(ValueError, match="non-parallel stars") as exc:
            attitude._solve_exposure([t], [6 * SIGMA_RAD], True, True)
        msgs.append(str(exc.value))
    assert msgs[0] == msgs[1]


def test_the_kernel_checks_its_arguments_exactly():
    kc = kernels.get("attitude_c")
    n = 3
    good = dict(measured=np.zeros((n, 3)), catalog=np.zeros((n, 3)),
                start=np.array([0, n], dtype=np.int64), q_rel=np.array([[0.0, 0, 0, 1]]),
                theta=np.zeros((1, 3)), cov=np.zeros((1, 3, 3)), sigma=np.ones(1),
                model=np.zeros(1, dtype=np.int64), bound=np.ones(1),
                keep=np.ones(n, dtype=np.int64), used=np.empty(1, dtype=np.int64))
    outs = (np.empty(4), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)))

    def call(**change):
        a = {**good, **change}
        return kc.fuse(a["measured"], a["catalog"], a["start"], a["q_rel"], a["theta"],
                       a["cov"], a["sigma"], a["model"], a["bound"], True, True,
                       attitude._KERNEL_CONSTANTS, a["keep"], a["used"], *outs)

    for change, match in [({"catalog": np.zeros((n + 1, 3))}, "catalog"),
                          ({"start": np.array([0, n + 1], dtype=np.int64)}, "start"),
                          ({"cov": np.zeros((2, 3, 3))}, "cov"),
                          ({"theta": np.zeros(3)}, "theta"),
                          ({"sigma": np.ones(1, dtype=np.float32)}, "dtype"),
                          ({"model": np.array([2], dtype=np.int64)}, "model"),
                          ({"keep": np.full(n, 2, dtype=np.int64)}, "keep"),
                          ({"used": np.empty(2, dtype=np.int64)}, "used")]:
        with pytest.raises(ValueError, match=match):
            call(**change)
    with pytest.raises(TypeError, match="contiguous"):
        call(measured=np.zeros((3, 6))[:, ::2])
    with pytest.raises(TypeError, match="writable"):
        ro = np.empty(4)
        ro.flags.writeable = False
        kc.fuse(*[good[k] for k in ("measured", "catalog", "start", "q_rel", "theta", "cov",
                                    "sigma", "model", "bound")], True, True,
                attitude._KERNEL_CONSTANTS, good["keep"], good["used"], ro, *outs[1:])
