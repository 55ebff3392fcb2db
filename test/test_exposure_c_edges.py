"""The rare paths of the hybrid estimator's one compiled call (``_exposure_c.hybrid_step``),
each driven through the estimator and checked to happen: ``intersect``'s empty, reference
(grid dedupe), Euler-failed and capacity statuses, the facet cap, the information kernel and
the GLS update declining, a fit whose containment check the call does not take. After each,
the estimator's state is bit for bit the multi-call path's (``kernels.reference_only(
"exposure_c")``) on the same exposures. Malformed direct calls (shapes, dtypes, contiguity,
read-only, too-small or aliased outputs, non-finite stars or constants, no pair) raise
``ValueError``/``TypeError`` or decline, and the call never writes its inputs. A property test
over degenerate exposures (near-parallel and duplicate stars, tiny and huge noise bounds, tiny
sets) compares the two paths over sequences."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from startracker_align.core import estimators, kernels
from startracker_align.core.estimators import ExposureContext, NoiseModel, make_estimator
from startracker_align.core.polytope import FeasiblePolytope
from startracker_align.core.rotations import ARCSEC_PER_RAD, rotvec_to_matrix
from startracker_align.core.types import StarFrame, TrackerExposure

from hybrid_states import assert_same_state as _assert_same_state, contexts as _contexts

EC, PC, YC = kernels.get("exposure_c"), kernels.get("pairs_c"), kernels.get("polytope_c")
MV = kernels.get("mvee_c")
pytestmark = pytest.mark.skipif(None in (EC, PC, YC, MV),
                                reason="the compiled kernels are not built / not active")

R0 = math.radians(30.0 / 60.0)
AS = 1.0 / ARCSEC_PER_RAD
Q_ID = np.array([0.0, 0.0, 0.0, 1.0])
#: the call's argument positions (hybrid_step's docstring)
A_RIDX, A_OIDX, A_VERTICES, A_CONSTANTS = 6, 7, 10, 16
A_OUT_A, A_OUT_B, A_OUT_V, A_OUT_SRC, A_WEIGHTS, A_OUT_W = 17, 18, 19, 20, 30, 31
OUTPUTS = (17, 18, 19, 20, 21, 22, 25, 26, 27, 28, 29, 31, 32, 33)


# -- the two paths in lockstep -----------------------------------------------------------------


def _outcome(est, ctx):
    """The report of ``est.update(ctx)``, or the exception's type (both paths must agree)."""
    try:
        return dataclasses.asdict(est.update(ctx))
    except Exception as exc:          # noqa: BLE001 -- the paths must raise alike
        return type(exc)


def _lockstep(ctxs, fast, ref):
    for k, ctx in enumerate(ctxs):
        got = _outcome(fast, ctx)
        with kernels.reference_only("exposure_c"):
            want = _outcome(ref, ctx)
        assert got == want, k
        _assert_same_state(fast, ref, k)


def _pair(est_state=None):
    """Two hybrid estimators in the same state (``est_state(est)`` applied to both)."""
    out = []
    for _ in range(2):
        est = make_estimator("hybrid", R0)
        if est_state is not None:
            est_state(est)
        out.append(est)
    return out


# -- why a call declined: the separate kernels on the call's own inputs --------------------------
def _why(args):
    """What the separate kernels (the multi-call path's) say of the call's inputs, step by
    step in the call's order: the first step that is not the usual one, or ``"taken"``."""
    (ref_m, ref_c, oth_m, oth_c, q_nom, theta, ri, oi, a0, b0, v0, d, s_ref, m_ref, s_oth,
     m_oth, k, out_a, out_b, out_v, out_src, _info, _vec, lam, eta) = args[:25]
    n, max_rows = ri.shape[0], k[2]
    if n == 0 or a0.shape[0] < 1 or not 2 <= v0.shape[0] <= max_rows \
            or a0.shape[0] + 2 * n > max_rows:
        return "range"
    innov, noise, coscat, y = (np.empty(n) for _ in range(4))
    h, rmeas, shat = (np.empty((n, 3)) for _ in range(3))
    PC.build(ref_m, ref_c, oth_m, oth_c, q_nom, theta, d, ri, oi, innov, h, noise, coscat,
             rmeas, shat, y)
    rad = float(YC.radius_about(v0, theta))
    lo, hi, delta = np.empty(n), np.empty(n), np.empty(n)
    bad, rows, offs = np.empty(n, dtype=bool), np.empty((2 * n, 3)), np.empty(2 * n)
    YC.support_range(h, v0, lo, hi)
    PC.strips(h, y, noise, lo, hi, k[0] * rad * rad, k[1], delta, bad, rows, offs)
    if np.count_nonzero(bad):
        return "bad strip"
    oa, ob, ov = np.empty_like(out_a), np.empty_like(out_b), np.empty_like(out_v)
    status, m, _ = YC.intersect(a0, b0, v0, rows, offs, oa, ob, ov, np.empty_like(out_src))
    names = {YC.ST_EMPTY: "empty", YC.ST_REFERENCE: "reference",
             YC.ST_EULER_FAILED: "euler", YC.ST_CAPACITY: "capacity"}
    if status in names:
        return names[status]
    if status == YC.ST_DONE and m > k[3]:
        return "facet cap"
    info, vec = np.empty((3, 3)), np.empty(3)
    if PC.information(ref_m, oth_m, q_nom, theta, s_ref, m_ref, s_oth, m_oth, ri, oi, rmeas,
                      shat, h, y, info, vec) != 0:
        return "information"
    gls = (np.empty((3, 3)), np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((3, 3)))
    if PC.gls_assimilate(lam, eta, info, vec, k[4], *gls) != 0:
        return "gls"
    return "taken"


class Recorder:
    """Every ``hybrid_step`` call: its result and, for a declined one, why (:func:`_why`);
    checks that the call wrote none of its inputs. ``transform(args)`` changes the arguments
    the estimator passes (smaller outputs, say)."""

    def __init__(self):
        self.calls, self.results, self.reasons, self.transform = [], [], [], None

    def __call__(self, *args):
        if self.transform is not None:
            args = self.transform(args)
        inputs = {i: bytes(np.asarray(a).tobytes()) for i, a in enumerate(args)
                  if isinstance(a, np.ndarray) and i not in OUTPUTS}
        result = STEP(*args)
        for i, before in inputs.items():
            assert args[i].tobytes() == before, f"the call wrote its input {i}"
        self.calls.append(args)
        self.results.append(result)
        if result[0] == EC.DECLINED:
            self.reasons.append(_why(args))
        return result


STEP = EC.hybrid_step if EC is not None else None


@pytest.fixture
def rec(monkeypatch):
    recorder = Recorder()
    monkeypatch.setattr(EC, "hybrid_step", recorder)
    return recorder


# -- crafted one-pair exposures and sets ---------------------------------------------------------
def _unit(x):
    x = np.asarray(x, dtype=np.float64)
    return x / np.linalg.norm(x)


def _pair_context(r, s, r_cat, s_cat, bound_rad, sigma_rad=1e-5, model="isotropic"):
    """One star in each tracker (one pair), q_nom the identity."""
    def exposure(name, m, c):
        return TrackerExposure(name, 0, Q_ID.copy(),
                               StarFrame(np.array([m], dtype=np.float64),
                                         np.array([c], dtype=np.float64)))
    noise = NoiseModel(bound_rad, sigma_rad, model)
    return ExposureContext(exposure("st1", r, r_cat), exposure("st2", s, s_cat), Q_ID.copy(),
                           noise, noise, "all", 0.0)


def _upper_plane(poly, ctx, theta):
    """The pair's upper half-space ``a θ <= β`` as ``intersect`` normalises it (unit ``a``),
    its strips from the kernels the call runs, for the set ``poly`` linearised at ``theta``."""
    ri = oi = np.zeros(1, dtype=np.int64)
    innov, noise, coscat, y = (np.empty(1) for _ in range(4))
    h, rmeas, shat = (np.empty((1, 3)) for _ in range(3))
    d = ctx.noise_ref.bound_rad + ctx.noise_other.bound_rad
    PC.build(ctx.ref.stars.measured_unit, ctx.ref.stars.catalog_unit,
             ctx.other.stars.measured_unit, ctx.other.stars.catalog_unit, ctx.q_nom_xyzw, theta,
             d, ri, oi, innov, h, noise, coscat, rmeas, shat, y)
    v = np.ascontiguousarray(poly.vertices)
    rad = float(YC.radius_about(v, theta))
    lo, hi, delta = np.empty(1), np.empty(1), np.empty(1)
    bad, rows, offs = np.empty(1, dtype=bool), np.empty((2, 3)), np.empty(2)
    YC.support_range(h, v, lo, hi)
    PC.strips(h, y, noise, lo, hi, estimators.LINEARIZATION_CONSTANT * rad * rad,
              estimators.obs.CONSISTENCY_RTOL, delta, bad, rows, offs)
    x = rows[0]
    norm = math.sqrt((x[0] * x[0] + x[1] * x[1]) + x[2] * x[2])
    return x / norm, offs[0] / norm


def _tolerance(v):
    c = v.mean(axis=0)
    radius = float(np.sqrt(np.max(np.einsum("ij,ij->i", v - c, v - c))))
    return 1e-10 * radius + 1e-13 * float(np.max(np.abs(v)))


def _placed(make, ctx, vertex, f):
    """``make(t)`` (a set translated by ``t`` along the pair's plane normal) placed so that
    vertex ``vertex`` ("top", "bottom" or an index) lies ``f`` incidence tolerances outside
    the pair's upper plane (``f`` None: the plane through the set's middle); the plane's offset
    depends on the set (the linearisation remainder), hence the fixed-point iteration."""
    theta, t = np.zeros(3), 0.0
    for _ in range(8):
        poly = make(t)
        a, beta = _upper_plane(poly, ctx, theta)
        s = poly.vertices @ a - beta
        if f is None:
            t -= 0.5 * (s.max() + s.min())
            continue
        j = {"top": int(np.argmax(s)), "bottom": int(np.argmin(s))}.get(vertex, vertex)
        t -= s[j] - f * _tolerance(poly.vertices)
    return make(t)


def _ball_maker(ctx, rho):
    a, _ = _upper_plane(FeasiblePolytope.ball(np.zeros(3), rho), ctx, np.zeros(3))
    return lambda t: FeasiblePolytope.ball(t * a, rho)


def _prism_maker(ctx, rho, sides):
    """A prism of ``sides`` sides about the pair's plane normal (its axis): the plane across
    the middle cuts every side edge (``sides`` new vertices, none on the plane)."""
    axis, _ = _upper_plane(FeasiblePolytope.ball(np.zeros(3), rho), ctx, np.zeros(3))
    e1 = _unit(np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0]))
    e2 = np.cross(axis, e1)
    phi = 2.0 * np.pi * np.arange(sides) / sides
    mid = phi + np.pi / sides
    height = 0.25 * rho

    def make(t):
        c = t * axis
        rim = c + rho * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
        v = np.vstack([rim + height * axis, rim - height * axis])
        side = np.cos(mid)[:, None] * e1 + np.sin(mid)[:, None] * e2
        a = np.vstack([side, axis, -axis])
        b = np.concatenate([side @ c + rho * np.cos(np.pi / sides),
                            [axis @ c + height, -(axis @ c) + height]])
        return FeasiblePolytope(np.ascontiguousarray(a), b, np.ascontiguousarray(v))
    return make


def _random_pair_context(rng, bound_rad):
    r = _unit(rng.normal(size=3))
    s = _unit(r + rng.uniform(0.5, 1.5) * _unit(rng.normal(size=3)))
    s_cat = rotvec_to_matrix(1e-5 * _unit(rng.normal(size=3))) @ s
    return _pair_context(r, s, r, s_cat, bound_rad)


def _with_set(poly, warm=True):
    """Both estimators' state: the set ``poly`` (and, ``warm``, fitted with uniform weights:
    the call's usual warm start)."""
    def apply(est):
        est.feasible.polytope = poly
        if warm:
            est.fit_vertices = poly.vertices
            est.fit_weights = np.full(len(poly.vertices), 1.0 / len(poly.vertices))
    return apply


RHO = 1e-4


def _crafted(reason, seed=0):
    """(set, exposure) whose call declines for ``reason``, or takes it (``"taken"``); found
    by a seeded search over one-pair exposures and placements (asserted by the callers)."""
    rng = np.random.default_rng(seed)
    for _ in range(300):
        ctx = _random_pair_context(rng, RHO)
        if reason == "reference":
            poly = _placed(_prism_maker(ctx, RHO, 70), ctx, None, None)
        elif reason == "empty":
            poly = _placed(_ball_maker(ctx, RHO), ctx, "bottom", 10.0)
        else:
            make = _ball_maker(ctx, RHO)
            poly = _placed(make, ctx, int(rng.integers(len(make(0.0).vertices))),
                           float(rng.choice([0.5, 1.0, 1.5, 2.0, 3.0, 5.0])))
        probe = Recorder()
        est = make_estimator("hybrid", R0)
        _with_set(poly)(est)
        saved, EC.hybrid_step = EC.hybrid_step, probe
        try:
            _outcome(est, ctx)
        finally:
            EC.hybrid_step = saved
        got = probe.reasons[0] if probe.reasons else "taken"
        if got == reason:
            return poly, ctx
    raise AssertionError(f"no crafted exposure declines for {reason!r}")


# -- the rare statuses, through the estimator ----------------------------------------------------
@pytest.mark.parametrize("reason", ["empty", "reference", "euler", "taken"])
def test_intersect_statuses_through_the_estimator(reason, rec):
    """A set and a pair whose intersection is empty (the set just outside the strip, inside
    the screen's slack), needs the grid dedupe (70 new vertices, none on the plane: a 70-sided
    prism cut across), or fails Euler's check (a plane within a few tolerances of a vertex):
    the call declines for that very reason (the separate kernels on its inputs say so), the
    general steps take the exposure, and the state is the multi-call path's, also over two
    more exposures on the cut set; ``taken``: the call's own path, for contrast."""
    poly, ctx = _crafted(reason)
    fast, ref = _pair(_with_set(poly))
    _lockstep([ctx, ctx, ctx], fast, ref)
    if reason == "taken":
        assert rec.results[0][0] != EC.DECLINED
    else:
        assert rec.results[0][0] == EC.DECLINED and rec.reasons[0] == reason


@pytest.mark.parametrize("everywhere", [True, False])
def test_the_facet_cap_declines(everywhere, rec, monkeypatch):
    """The call's facet cap forced down to 37 (the paper sets reach 46 facets) through its
    constants, and (``everywhere``) ``intersect``'s own: every cut set above it is declined,
    the general steps cap it (or, with MAX_FACETS, keep it), and the state is the multi-call
    path's."""
    k = estimators._EXPOSURE_CONSTANTS.copy()
    k[3] = 37.0
    monkeypatch.setattr(estimators, "_EXPOSURE_CONSTANTS", k)
    if everywhere:
        monkeypatch.setattr(FeasiblePolytope.intersect, "__defaults__", (37,))
    fast, ref = _pair()
    _lockstep(_contexts(40, 7), fast, ref)
    assert "facet cap" in rec.reasons
    assert any(r[0] == EC.CHANGED for r in rec.results)        # small cut sets still taken


def test_too_small_outputs_decline(rec):
    """Outputs with no room for the cut set (the facets' and vertices' arrays cut down to the
    set's own sizes): ``intersect``'s capacity status, declined; out_weights too short for
    the fit: the fit left to ``_combine``. The state is the multi-call path's throughout."""
    def shrink(args):
        args = list(args)
        m, nv = args[8].shape[0], args[A_VERTICES].shape[0]
        args[A_OUT_A], args[A_OUT_B] = args[A_OUT_A][:m], args[A_OUT_B][:m]
        args[A_OUT_V], args[A_OUT_SRC] = args[A_OUT_V][:nv], args[A_OUT_SRC][:nv]
        args[A_OUT_W] = args[A_OUT_W][:2]
        return tuple(args)
    rec.transform = shrink
    fast, ref = _pair()
    _lockstep(_contexts(40, 8), fast, ref)
    assert "capacity" in rec.reasons
    assert {r[3] for r in rec.results} == {0}                  # never fitted in the call
    assert any(r[0] != EC.DECLINED for r in rec.results)


def test_the_information_kernel_declining_declines(rec):
    """σ = 0 on every other exposure (both trackers; polar-angle and isotropic models): the
    pair covariance is zero, the information kernel declines (its Cholesky breaks down), so
    does the call; the general steps' reference information takes it, as the multi-call
    path's does."""
    ctxs = []
    for k, ctx in enumerate(_contexts(30, 9)):
        if k % 2:
            model = "polar_angles" if k % 4 == 1 else "isotropic"
            ctx = dataclasses.replace(
                ctx, noise_ref=NoiseModel(ctx.noise_ref.bound_rad, 0.0, model),
                noise_other=NoiseModel(ctx.noise_other.bound_rad, 0.0, model))
        ctxs.append(ctx)
    fast, ref = _pair()
    _lockstep(ctxs, fast, ref)
    assert "information" in rec.reasons


def test_a_singular_gls_information_declines(rec):
    """No prior information and one pair whose H row is exactly -e_z (stars e_x and e_y,
    θ = 0, q_nom = I): Λ + HᵀC⁺H is exactly singular, the GLS kernel declines and so does
    the call; the general steps raise LinAlgError and fall back, as the multi-call path does,
    and the next exposures agree too."""
    def no_prior(est):
        est.point.information = np.zeros((3, 3))
    ex, ey = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    ctx = _pair_context(ex, ey, ex, _unit([1e-4, 1.0, 0.0]), 2e-5)
    fast, ref = _pair(no_prior)
    _lockstep([ctx] + _contexts(5, 10)[1:], fast, ref)
    assert rec.reasons[0] == "gls"


def test_a_fit_whose_check_fails_is_left_to_combine(rec):
    """A set of scale 1e170 rad with the usual warm start: the call's fit runs, its shape
    overflows, so the containment check cannot factor it; the call leaves the fit to
    ``_combine`` (fitted 0, the GLS kept), which meets it as the multi-call path does."""
    ctx = _pair_context(*(_unit(v) for v in ([1, 0.2, 0.1], [0.3, 1, 0], [1, 0.2, 0.1],
                                             [0.3, 1, 1e-5])), 1e-5)
    unit = FeasiblePolytope.ball(np.zeros(3), 1.0)          # (Qhull cannot build it at 1e170)
    poly = FeasiblePolytope(unit.normals, unit.offsets * 1e170, unit.vertices * 1e170)
    fast, ref = _pair(_with_set(poly))
    _lockstep([ctx], fast, ref)
    status, _, _, fitted, _ = rec.results[0]
    assert status == EC.UNCHANGED and fitted == 0
    # the fit kernel itself takes this fit (status 0) and the check cannot factor its shape
    args, k = rec.calls[0], estimators._EXPOSURE_CONSTANTS
    v, gls_theta = args[A_VERTICES], args[27]
    center, shape = np.empty(3), np.empty((3, 3))
    assert MV.fit(v, gls_theta, args[A_WEIGHTS], k[6], int(k[7]), int(k[8]), *k[9:14],
                  np.empty(len(v)), center, shape)[0] == 0
    assert not np.all(np.isfinite(shape))
    assert MV.max_mahalanobis2(v, center, shape) is None


# -- malformed direct calls ------------------------------------------------------------------
def _valid_args():
    """The arguments of a real call (after a few exposures, so with a warm start)."""
    recorder = Recorder()
    est = make_estimator("hybrid", R0)
    ctxs = _contexts(6, 11)
    saved, EC.hybrid_step = EC.hybrid_step, recorder
    seen = []
    recorder.transform = lambda args: (seen.append(args), args)[1]
    try:
        for ctx in ctxs:
            est.update(ctx)
    finally:
        EC.hybrid_step = saved
    args = [a.copy() if isinstance(a, np.ndarray) else a for a in seen[-1]]
    assert args[A_WEIGHTS] is not None
    return args


def _call(args):
    return EC.hybrid_step(*args)


def test_the_valid_arguments_are_taken():
    args = _valid_args()
    status, m, nv, fitted, _ = _call(args)
    assert status in (EC.CHANGED, EC.UNCHANGED) and fitted == 1
    assert 0 < m <= args[A_OUT_A].shape[0] and 0 < nv <= args[A_OUT_V].shape[0]


def _replaced(i, value):
    args = _valid_args()
    args[i] = value(args[i]) if callable(value) else value
    return args


BAD = {
    # shapes
    "ref_cat rows": (1, lambda a: a[:-1].copy(), ValueError),
    "q_nom length": (4, lambda a: np.zeros(3), ValueError),
    "theta 2-d": (5, lambda a: a.reshape(1, 3).copy(), ValueError),
    "other_index length": (A_OIDX, lambda a: a[:-1].copy(), ValueError),
    "offsets length": (9, lambda a: a[:-1].copy(), ValueError),
    "vertices columns": (A_VERTICES, lambda a: np.zeros((len(a), 2)), ValueError),
    "constants length": (A_CONSTANTS, lambda a: a[:-1].copy(), ValueError),
    "info shape": (21, lambda a: np.zeros((3, 2)), ValueError),
    "weights length": (A_WEIGHTS, lambda a: a[:-1].copy(), ValueError),
    "out_source length": (A_OUT_SRC, lambda a: a[:-1].copy(), ValueError),
    "out_center length": (32, lambda a: np.zeros(4), ValueError),
    # dtypes
    "ref_meas float32": (0, lambda a: a.astype(np.float32), ValueError),
    "ref_index int32": (A_RIDX, lambda a: a.astype(np.int32), ValueError),
    "ref_index float": (A_RIDX, lambda a: a.astype(np.float64), ValueError),
    "out_source float": (A_OUT_SRC, lambda a: a.astype(np.float64), ValueError),
    "out_vertices int": (A_OUT_V, lambda a: a.astype(np.int64), ValueError),
    "ref_meas list": (0, lambda a: a.tolist(), TypeError),
    "d_rad string": (11, "1e-5", TypeError),
    "d_rad array": (11, lambda a: np.zeros(2), TypeError),
    "model 2": (13, 2, ValueError),
    "model float": (15, 1.0, TypeError),
    # contiguity and writability
    "other_meas strided": (2, lambda a: np.repeat(a, 2, axis=0)[::2], TypeError),
    "vertices Fortran": (A_VERTICES, lambda a: np.asfortranarray(a), TypeError),
    "out_normals strided": (A_OUT_A, lambda a: np.empty((len(a), 6))[:, ::2], TypeError),
    "out_theta read-only": (27, lambda a: np.frombuffer(bytes(24)), TypeError),
    "out_weights None": (A_OUT_W, None, TypeError),
    # indices
    "ref_index negative": (A_RIDX, lambda a: np.where(np.arange(len(a)) == 0, -1, a), ValueError),
    "other_index too big": (A_OIDX, lambda a: a + 10**6, ValueError),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_malformed_argument_raises(case):
    i, value, error = BAD[case]
    with pytest.raises(error):
        _call(_replaced(i, value))


def test_the_argument_count_is_checked():
    args = _valid_args()
    with pytest.raises(TypeError):
        EC.hybrid_step(*args[:-1])
    with pytest.raises(TypeError):
        EC.hybrid_step(*args, None)


@pytest.mark.parametrize("position, value", [
    (2, math.nan), (7, math.inf), (7, 0.5), (7, 0.0), (8, -1.0), (12, math.nan), (2, 1e300)])
def test_bad_constants_raise(position, value):
    """Non-finite constants, non-integer or < 1 iteration counts (their conversion would be
    undefined behaviour), a negative row limit: ValueError before any work."""
    args = _valid_args()
    k = args[A_CONSTANTS].copy()
    k[position] = value
    args[A_CONSTANTS] = k
    if math.isfinite(value) and position == 2:
        assert _call(args)[0] in (EC.CHANGED, EC.UNCHANGED)    # a huge row limit is fine
        return
    with pytest.raises(ValueError):
        _call(args)


@pytest.mark.parametrize("out, other", [
    (A_OUT_A, 8),              # out_normals = the set's normals
    (21, 23),                  # info = the GLS information (input)
    (A_OUT_SRC, A_RIDX),       # out_source = the pairs' star indices
    (A_OUT_W, A_WEIGHTS),      # out_weights = the warm start
    (25, 28),                  # two outputs the same array
])
def test_outputs_sharing_memory_raise(out, other):
    """An output that aliases another argument (the same array, or a view of its memory of
    the right dtype and size) is refused: the kernels would rewrite, say, a star index or a
    source row between its check and its use (an out-of-bounds read)."""
    args = _valid_args()
    target = args[other]
    want = args[out]
    flat = target.reshape(-1).view(np.uint8)
    need = want.nbytes
    base = flat if flat.size >= need else np.concatenate([flat, np.zeros(need, np.uint8)])
    if base is flat:
        alias = flat[:need].view(want.dtype).reshape(want.shape)
    else:
        args[other] = base[:flat.size].view(target.dtype).reshape(target.shape)
        alias = base[:need].view(want.dtype).reshape(want.shape)
    args[out] = alias
    before = args[other].tobytes()
    with pytest.raises(ValueError, match="overlaps"):
        _call(args)
    assert args[other].tobytes() == before


def test_zero_pairs_and_tiny_sets_decline():
    """No pair, no facet, fewer than two vertices, more rows than the kernels' range: the call
    declines having written nothing the caller keeps (status 2, counts 0)."""
    base = _valid_args()
    empty = np.zeros(0, dtype=np.int64)
    cases = {"no pair": {A_RIDX: empty, A_OIDX: empty},
             "one vertex": {A_VERTICES: base[A_VERTICES][:1].copy(),
                            A_WEIGHTS: base[A_WEIGHTS][:1].copy()},
             "no facet": {8: np.zeros((0, 3)), 9: np.zeros(0)}}
    for name, change in cases.items():
        args = list(base)
        for i, v in change.items():
            args[i] = v
        assert _call(args) == (EC.DECLINED, 0, 0, 0, 0), name
    k = base[A_CONSTANTS].copy()
    k[2] = 3.0                                       # the kernels' row limit below the set's
    args = list(base)
    args[A_CONSTANTS] = k
    assert _call(args) == (EC.DECLINED, 0, 0, 0, 0)


@pytest.mark.parametrize("what", ["nan star", "inf star", "nan catalog", "nan theta",
                                  "nan d", "inf d", "nan sigma", "nan vertex", "inf weight",
                                  "nan information"])
def test_non_finite_inputs_never_crash(what):
    """Non-finite stars, catalogue, linearisation point, noise, vertices, warm start or GLS
    state: the call declines or returns a status, its outputs within their sizes; when it
    takes the exposure, the numbers are the separate kernels' (checked by the estimator tests
    below), never an out-of-bounds access."""
    args = _valid_args()
    if what in ("nan star", "inf star", "nan catalog"):
        i = {"nan star": 0, "inf star": 2, "nan catalog": 1}[what]
        a = args[i].copy()
        a[0, 1] = math.nan if "nan" in what else math.inf
        args[i] = a
    elif what == "nan theta":
        args[5] = np.full(3, math.nan)
    elif what in ("nan d", "inf d", "nan sigma"):
        args[{"nan d": 11, "inf d": 11, "nan sigma": 12}[what]] = \
            math.inf if what == "inf d" else math.nan
    elif what == "nan vertex":
        v = args[A_VERTICES].copy()
        v[0, 0] = math.nan
        args[A_VERTICES] = v
    elif what == "inf weight":
        w = args[A_WEIGHTS].copy()
        w[0] = math.inf
        args[A_WEIGHTS] = w
    else:
        args[23] = np.full((3, 3), math.nan)
    status, m, nv, fitted, _ = _call(args)
    assert status in (EC.CHANGED, EC.UNCHANGED, EC.DECLINED) and fitted in (0, 1)
    assert 0 <= m <= args[A_OUT_A].shape[0] and 0 <= nv <= args[A_OUT_V].shape[0]


@pytest.mark.filterwarnings("ignore::RuntimeWarning")       # numpy's, on the general steps
@pytest.mark.parametrize("what", ["nan star", "inf star", "nan other catalog"])
def test_non_finite_stars_through_the_estimator(what, rec):
    """A non-finite star in an exposure: the two paths end in the same state (or raise the
    same exception), and the next exposures agree too."""
    ctxs = _contexts(12, 12)
    ctx = ctxs[8]
    if what == "nan other catalog":
        m, c = ctx.other.stars.measured_unit, ctx.other.stars.catalog_unit.copy()
        c[1, 2] = math.nan
    else:
        m, c = ctx.other.stars.measured_unit.copy(), ctx.other.stars.catalog_unit
        m[0, 0] = math.nan if what == "nan star" else math.inf
    other = TrackerExposure(ctx.other.tracker, ctx.other.stamp_ns, ctx.other.attitude_xyzw,
                            StarFrame(m, c))
    ctxs[8] = dataclasses.replace(ctx, other=other)
    fast, ref = _pair()
    _lockstep(ctxs, fast, ref)
    assert len(rec.results) >= 8


# -- degenerate exposures: a property test ----------------------------------------------------
def _degenerate(ctx, kind, scale, keep_ref, keep_other):
    """``ctx`` with P2's star 1 made ``kind`` of its star 0 (``near``: 1e-9 rad from it,
    ``duplicate``: the same star), the noise bounds times ``scale``, the first stars kept."""
    stars = ctx.other.stars
    m, c = stars.measured_unit.copy(), stars.catalog_unit.copy()
    if kind != "none" and len(m) >= 2:
        turn = rotvec_to_matrix(np.array([0.0, 1e-9, 0.0])) if kind == "near" else np.eye(3)
        m[1], c[1] = turn @ m[0], turn @ c[0]
    ref_s = ctx.ref.stars
    ref = TrackerExposure(ctx.ref.tracker, ctx.ref.stamp_ns, ctx.ref.attitude_xyzw,
                          StarFrame(ref_s.measured_unit[:keep_ref].copy(),
                                    ref_s.catalog_unit[:keep_ref].copy()))
    other = TrackerExposure(ctx.other.tracker, ctx.other.stamp_ns, ctx.other.attitude_xyzw,
                            StarFrame(m[:keep_other], c[:keep_other]))
    nr, no = ctx.noise_ref, ctx.noise_other
    return dataclasses.replace(
        ctx, ref=ref, other=other,
        noise_ref=NoiseModel(nr.bound_rad * scale, nr.sigma_rad, nr.model),
        noise_other=NoiseModel(no.bound_rad * scale, no.sigma_rad, no.model))


@settings(max_examples=100, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10**6), warmup=st.integers(0, 12),
       kinds=st.lists(st.sampled_from(["none", "near", "duplicate"]), min_size=1,
                      max_size=4),
       scale=st.sampled_from([1e-6, 1e-3, 1.0, 30.0, 1e3]),
       keep_ref=st.integers(1, 4), keep_other=st.integers(2, 6),
       tiny_set=st.sampled_from([None, 1e-12, 1e-9, 1e-6]))
def test_degenerate_exposures_leave_the_multi_call_state(seed, warmup, kinds, scale, keep_ref,
                                                         keep_other, tiny_set):
    """After ``warmup`` paper exposures (or none), optionally a tiny set (a ball of radius
    ``tiny_set`` rad about the GLS estimate), then exposures with near-parallel or duplicate
    stars, noise bounds scaled from 1e-6 to 1e3 and down to one ref star: the two paths agree
    bit for bit after every exposure (or raise alike)."""
    ctxs = _contexts(warmup + len(kinds), seed % 89 + 1)
    fast, ref = _pair()
    _lockstep(ctxs[:warmup], fast, ref)
    if tiny_set is not None:
        for est in (fast, ref):
            _with_set(FeasiblePolytope.ball(est.point.theta_rad.copy(), tiny_set),
                      warm=False)(est)
    tail = [_degenerate(ctx, kind, scale, keep_ref, keep_other)
            for ctx, kind in zip(ctxs[warmup:], kinds)]
    _lockstep(tail, fast, ref)


def test_the_crafted_paths_are_deterministic():
    """The seeded search gives the same set and exposure twice (the tests above rely on it)."""
    p1, c1 = _crafted("euler")
    p2, c2 = _crafted("euler")
    assert p1.vertices.tobytes() == p2.vertices.tobytes()
    assert c1.other.stars.measured_unit.tobytes() == c2.other.stars.measured_unit.tobytes()
