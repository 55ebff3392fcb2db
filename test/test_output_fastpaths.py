"""The alignment node's output fast paths give the rules' outcomes (issue 11, cost).

Each fast path is a screen that accepts only what its rule accepts and leaves everything else
to the rule: ``msg_adapters.ellipsoid.plainly_spd`` (numpy's Cholesky skipped), the node's
``_marker_geometry_plainly_valid`` (the marker geometry of an unsubscribed update skipped),
``_all_finite`` (the outputs' finiteness test) and ``_now_ns`` (the clock without a ``Time``).
Tested here: the screens' claims (exactly, in rational arithmetic where they are about the
matrix), the rule's outcome with and without them on random and edge inputs, and, through a
node's ``_publish_update`` / ``_publish_attitude``, the same bytes published, the same drop
counts and the same log lines either way. No timings.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
import dataclasses
from fractions import Fraction
import math
from typing import Any

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from rclpy.time import Time

from msg_adapters import (AdapterError, feasible_set_cdr, numpy_to_quaternion_stamped,
                          quaternion_stamped_cdr, stars_to_pointcloud2)
from msg_adapters import ellipsoid
from msg_adapters.ellipsoid import PLAIN_SPD_LAMBDA_FRACTION, check_spd_matrix, plainly_spd
from msg_adapters.feasible_set import _feasible_set_writer
from msg_adapters.quaternion_stamped import _quaternion_stamped_writer
from msg_adapters.markers import check_marker_inputs
from startracker_align.core.attitude import FusedAttitude
from startracker_align.core.markers import ESTIMATE_DIAMETER_ARCSEC, ellipsoid_marker_geometry
from startracker_align.core.rotations import rotvec_to_matrix
from startracker_align.core.simulator import TrackerSimulator
from startracker_align.demo import scenario_from_files
import startracker_align.nodes.alignment_node as alignment_node
from startracker_align.nodes.alignment_node import (AlignmentNode, _all_finite,
                                                    _marker_geometry_plainly_valid)

from test_nodes import CONFIG, paper_overrides

NO_TRIANGLES = np.zeros((0, 3, 3))


# -- matrices ---------------------------------------------------------------------------------

def _spd(seed: int, log10_scale: float, log10_cond: float, tilt: float = 1.0) -> np.ndarray:
    """``R diag(λ) Rᵀ``: a random rotation, eigenvalues from ``10**log10_scale`` down to
    ``10**(log10_scale - log10_cond)`` (the middle one random between)."""
    rng = np.random.default_rng(seed)
    r = rotvec_to_matrix(tilt * rng.normal(size=3))
    top = 10.0 ** log10_scale
    lam = np.array([top, top * 10.0 ** (-log10_cond * rng.uniform()),
                    top * 10.0 ** -log10_cond])
    p: np.ndarray = (r * lam) @ r.T
    return p


def _frac_minors(s: list[list[Fraction]]) -> tuple[Fraction, Fraction, Fraction]:
    m1 = s[0][0]
    m2 = s[0][0] * s[1][1] - s[0][1] * s[1][0]
    m3 = (s[0][0] * (s[1][1] * s[2][2] - s[1][2] * s[2][1])
          - s[0][1] * (s[1][0] * s[2][2] - s[1][2] * s[2][0])
          + s[0][2] * (s[1][0] * s[2][1] - s[1][1] * s[2][0]))
    return m1, m2, m3


def _exact_claim_holds(p: np.ndarray) -> bool:
    """In rational arithmetic: ``S`` (the symmetric matrix of ``p``'s lower triangle) minus
    ``PLAIN_SPD_LAMBDA_FRACTION tr S`` times the identity is positive definite (Sylvester), i.e.
    ``S`` is positive definite with ``λ_min(S) > PLAIN_SPD_LAMBDA_FRACTION tr S``."""
    f = [[Fraction(float(p[max(i, j), min(i, j)])) for j in range(3)] for i in range(3)]
    shift = Fraction(PLAIN_SPD_LAMBDA_FRACTION) * (f[0][0] + f[1][1] + f[2][2])
    shifted = [[f[i][j] - (shift if i == j else 0) for j in range(3)] for i in range(3)]
    return all(m > 0 for m in _frac_minors(shifted))


def _rule_outcome(fn: Callable[[], Any]) -> tuple[str, Any]:
    try:
        out = fn()
    except AdapterError as exc:
        return 'refused', str(exc)
    return 'ok', out.tobytes() if isinstance(out, np.ndarray) else out


def _without_screen(fn: Callable[[], Any]) -> tuple[str, Any]:
    with pytest.MonkeyPatch.context() as m:
        m.setattr(ellipsoid, 'plainly_spd', lambda f: False)
        return _rule_outcome(fn)


def _marker_check(theta: np.ndarray, p: np.ndarray) -> tuple[str, Any]:
    """check_marker_inputs of the geometry of (θ, P): what the node ran before."""
    def run() -> Any:
        centre, q, axes = ellipsoid_marker_geometry(theta, p)
        check_marker_inputs(10**9, 'st1', 'st2', centre, q, axes, NO_TRIANGLES,
                            ESTIMATE_DIAMETER_ARCSEC)
        return None
    return _rule_outcome(run)


matrices = st.one_of(
    # SPD at any scale and conditioning, from well inside the screen to beyond Cholesky
    st.builds(_spd, st.integers(0, 2**32 - 1), st.floats(-40.0, 40.0),
              st.floats(0.0, 20.0), st.floats(0.0, 3.0)),
    # symmetric, indefinite or not: a random symmetric matrix at a random scale
    st.builds(lambda seed, e: (lambda a: (a + a.T) * 10.0 ** e)(
        np.random.default_rng(seed).normal(size=(3, 3))),
        st.integers(0, 2**32 - 1), st.floats(-30.0, 30.0)),
)


@settings(max_examples=400, derandomize=True)
@given(matrices, st.integers(0, 2**32 - 1), st.floats(0.0, 1e-9))
def test_plainly_spd_accepts_only_what_the_rule_accepts(
        p: np.ndarray, seed: int, asym: float) -> None:
    """Accepted: the exact claim holds (rational arithmetic), numpy's Cholesky succeeds, and
    check_spd_matrix gives the same matrix or the same error with the screen as without it
    (an upper triangle perturbed up to the symmetry tolerance: the screen reads the lower)."""
    p = p.copy()
    p[0, 1] *= 1.0 + asym * np.random.default_rng(seed).uniform(-1.0, 1.0)
    if plainly_spd(p.ravel().tolist()):
        assert _exact_claim_holds(p)
        np.linalg.cholesky(p)
    assert _rule_outcome(lambda: check_spd_matrix(p)) == \
        _without_screen(lambda: check_spd_matrix(p))


def _at_det_limit(delta: float) -> np.ndarray:
    """``diag(1, 1, δ)``: ``M = 1``, the computed determinant is ``δ`` exactly, the limit
    ``1e-7``."""
    return np.diag([1.0, 1.0, delta])


@pytest.mark.parametrize('p, accepted', [
    (_at_det_limit(1e-7), True),  # det = 1e-7 M³ exactly as computed
    (_at_det_limit(math.nextafter(1e-7, 0.0)), False),
    (_at_det_limit(1e-12), False),  # SPD, Cholesky fine: the rule decides (accepts)
    (_spd(1, -8.0, 17.0), False),  # near-singular: Cholesky may fail
    (_spd(2, -8.0, 16.5), False),
    (np.diag([1e-10, -1e-10, 1e-10]), False),  # not positive definite
    (np.diag([1e-10, 0.0, 1e-10]), False),
    (np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), False),  # singular
    (np.diag([1e-10, math.nan, 1e-10]), False),
    (np.diag([1e-10, math.inf, 1e-10]), False),
    (np.array([[1.0, 0.0, 0.0], [math.nan, 1.0, 0.0], [0.0, 0.0, 1.0]]), False),
    (np.diag([1e-101, 1e-101, 1e-101]), False),  # entries out of the screen's range
    (np.diag([1e101, 1e101, 1e101]), False),
    (np.diag([1e-100, 1e-100, 1e-100]), True),  # at the range's ends
    (np.diag([1e100, 1e100, 1e100]), True),
    (np.array([[1.0, 1e-120, 0.0], [1e-120, 1.0, 0.0], [0.0, 0.0, 1.0]]), False),
    (np.array([[2.0, -1.0, 0.0], [-1.0, 2.0, -1.0], [0.0, -1.0, 2.0]]) * 1e-12, True),
    (_spd(3, -9.0, 2.0), True),  # what the engine publishes: condition 1e2
])
def test_plainly_spd_at_the_edges(p: np.ndarray, accepted: bool) -> None:
    """The screen's verdict at its limits (values at the thresholds, NaN/Inf, non-SPD,
    near-singular, out of range), and the rule's outcome unchanged by it in every case."""
    assert plainly_spd(p.ravel().tolist()) is accepted
    if accepted:
        assert _exact_claim_holds(p)
    assert _rule_outcome(lambda: check_spd_matrix(p)) == \
        _without_screen(lambda: check_spd_matrix(p))


def test_the_rule_still_refuses_what_the_screen_leaves_to_it() -> None:
    """Left to the rule, a non-positive-definite matrix is refused with its message."""
    with pytest.raises(AdapterError, match='not positive definite'):
        check_spd_matrix(np.diag([1e-10, -1e-10, 1e-10]))
    with pytest.raises(AdapterError, match='non-finite'):
        check_spd_matrix(np.diag([1e-10, math.nan, 1e-10]))


thetas = st.one_of(
    st.builds(lambda seed, e: np.random.default_rng(seed).normal(size=3) * 10.0 ** e,
              st.integers(0, 2**32 - 1), st.floats(-12.0, 0.5)),
    st.sampled_from([np.array([1e300, 0.0, 0.0]), np.array([0.0, -1e300, 1.0]),
                     np.array([1e301, 0.0, 0.0]), np.array([0.0, math.nan, 0.0]),
                     np.array([math.inf, 0.0, 0.0]), np.zeros(3)]),
)


@settings(max_examples=300, derandomize=True)
@given(thetas, matrices)
def test_marker_geometry_screen_accepts_only_what_the_check_accepts(
        theta: np.ndarray, p: np.ndarray) -> None:
    """Accepted (θ, P): the geometry's check passes (what the node skips computing)."""
    if _marker_geometry_plainly_valid(theta, p):
        assert _marker_check(theta, p) == ('ok', None)


@pytest.mark.parametrize('theta, p, accepted', [
    (np.array([1e-5, -2e-5, 3e-6]), _spd(4, -9.0, 2.0), True),
    (np.array([1e300, 0.0, 0.0]), _spd(4, -9.0, 2.0), True),  # centre 2.06e305: finite
    (np.array([1e301, 0.0, 0.0]), _spd(4, -9.0, 2.0), False),  # centre overflows: refused
    (np.array([math.nan, 0.0, 0.0]), _spd(4, -9.0, 2.0), False),
    (np.array([1e-5, 0.0, 0.0]), _spd(5, -8.0, 17.0), False),  # eigh may give λ <= 0
    (np.array([1e-5, 0.0, 0.0]), np.diag([1e-10, 1e-10, 1e-30]), False),
    (np.array([1e-5, 0.0, 0.0]), np.diag([1e-10, -1e-10, 1e-10]), False),
])
def test_marker_geometry_screen_at_the_edges(theta: np.ndarray, p: np.ndarray,
                                             accepted: bool) -> None:
    assert _marker_geometry_plainly_valid(theta, p) is accepted
    if accepted:
        assert _marker_check(theta, p) == ('ok', None)


def test_a_p_the_spd_check_accepts_can_fail_the_geometry_check() -> None:
    """Why the marker screen asks more than check_spd_matrix: a near-singular P (condition
    1e17) passes the Cholesky test while eigh finds a negative eigenvalue (a zero axis)."""
    p = _spd(1, -8.0, 17.0)
    check_spd_matrix(p)
    assert _marker_check(np.zeros(3), p)[0] == 'refused'
    assert not _marker_geometry_plainly_valid(np.zeros(3), p)


def test_marker_geometry_screen_refuses_non_float64() -> None:
    """Only float64 arrays of the shapes (the proof's inputs)."""
    p = _spd(4, -9.0, 2.0)
    theta = np.array([1e-5, 0.0, 0.0])
    assert _marker_geometry_plainly_valid(theta, p)
    assert not _marker_geometry_plainly_valid(theta.astype(np.float32), p)
    assert not _marker_geometry_plainly_valid(theta, p[:2])


# -- finiteness -------------------------------------------------------------------------------

specials = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1e160, 0.0])


@settings(max_examples=400, derandomize=True)
@given(st.lists(st.tuples(st.sampled_from([(4,), (3,), (3, 3), (0, 3), (70, 3), (5, 3), (17,)]),
                          st.integers(0, 2**32 - 1), st.integers(0, 3), specials,
                          st.booleans()), min_size=1, max_size=5))
def test_all_finite_is_the_numpy_verdict(arrays: list[tuple[Any, ...]]) -> None:
    """On float64 arrays of the outputs' shapes (and others), with NaN, ±Inf and huge finite
    values (whose squares overflow) put in, transposed (non-contiguous) or not."""
    made = []
    for shape, seed, n_special, value, transpose in arrays:
        rng = np.random.default_rng(seed)
        a = rng.normal(size=shape) * 1e-5
        if a.size:
            a.ravel()[rng.integers(0, a.size, size=n_special)] = value
        made.append(a.T if transpose else a)
    expected = all(np.isfinite(a).all() for a in made)
    assert _all_finite(tuple(made)) == expected


def test_all_finite_leaves_other_types_to_numpy() -> None:
    assert _all_finite((np.array([1.0, 2.0], dtype=np.float32), [0.0, 1.0]))
    assert not _all_finite((np.array([1.0, np.inf], dtype=np.float32),))
    assert not _all_finite(([0.0, math.nan],))
    assert _all_finite(())


# -- the node ---------------------------------------------------------------------------------

@pytest.fixture
def node(ros_domain_id: int) -> Iterator[AlignmentNode]:
    """An alignment node (paper scenario) that has made a few updates, callbacks called
    directly (as bench/node_shell.py does)."""
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    n = AlignmentNode(context=ctx, parameter_overrides=paper_overrides())
    try:
        names = ('st1', 'st2')
        scenario = scenario_from_files([CONFIG / f'{t}.yaml' for t in names])
        sims = {t: TrackerSimulator(scenario, t) for t in names}
        subs = {s.topic_name: s for s in n.subscriptions}
        for k in range(3):
            for t in names:
                e = sims[t].exposure(k)
                subs[f'/{t}/attitude'].callback(serialize_message(
                    numpy_to_quaternion_stamped(e.stamp_ns, e.attitude_xyzw, 'icrf')))
                subs[f'/{t}/stars'].callback(serialize_message(
                    stars_to_pointcloud2(e.stamp_ns, t, e.stars)))
        assert n._pairs['st2'].last_update is not None
        yield n
    finally:
        n.destroy_node()
        rclpy.try_shutdown(context=ctx)


class _Log:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def error(self, msg: str, **_: Any) -> None:
        self.lines.append(('error', msg))

    def warning(self, msg: str, **_: Any) -> None:
        self.lines.append(('warning', msg))

    def info(self, msg: str, **_: Any) -> None:
        self.lines.append(('info', msg))


def _run(node: AlignmentNode, monkeypatch: pytest.MonkeyPatch, call: Callable[[], bool],
         fast: bool, subscribed: bool) -> tuple[Any, ...]:
    """Outcome of ``call()`` on ``node``: return value, bytes published per output, the drop
    counts it added, its log lines; fast paths on or off (the rules alone)."""
    log = _Log()
    published: list[tuple[int, bytes]] = []
    before = {t: dict(c) for t, c in node.engine.counters.items()}
    status = node._pairs['st2']
    saved = (status.last_published_stamp_ns, status.published)
    with monkeypatch.context() as m:
        m.setattr(node, 'get_logger', lambda: log)
        pubs = [*node._outputs['st2'], *node._attitude_outputs]
        for i, pub in enumerate(pubs):
            m.setattr(pub, 'publish', lambda msg, i=i: published.append((i, bytes(msg))))
        m.setattr(node._outputs['st2'][4], 'get_subscription_count',
                  lambda: 1 if subscribed else 0)
        if not fast:
            m.setattr(ellipsoid, 'plainly_spd', lambda f: False)
            m.setattr(alignment_node, '_marker_geometry_plainly_valid', lambda t, p: False)
            m.setattr(alignment_node, '_all_finite',
                      lambda arrays: all(np.isfinite(a).all() for a in arrays))
        result = call()
    added = {t: {str(k): v - before.get(t, {}).get(k, 0) for k, v in c.items()
                 if v != before.get(t, {}).get(k, 0)}
             for t, c in node.engine.counters.items()}
    outcome = (result, published, added, log.lines, status.last_published_stamp_ns,
               status.published)
    status.last_published_stamp_ns, status.published = saved
    return outcome


def _variants(u: Any) -> list[Any]:
    rep = dataclasses.replace
    p = u.ellipsoid_rad2
    nan_v = u.feasible_set_vertices_rad.copy()
    nan_v[0, 1] = math.inf
    return [
        u,
        rep(u, ellipsoid_rad2=_spd(5, -8.0, 17.0)),  # near-singular: Cholesky fails
        rep(u, ellipsoid_rad2=_spd(1, -8.0, 17.0)),  # Cholesky passes, the geometry's check not
        rep(u, ellipsoid_rad2=_spd(6, -8.0, 15.5)),
        rep(u, ellipsoid_rad2=np.diag([1e-10, 1e-10, 1e-30])),  # Cholesky ok, eigh λ <= 0?
        rep(u, ellipsoid_rad2=np.diag([1e-10, -1e-10, 1e-10])),  # not SPD
        rep(u, ellipsoid_rad2=p + np.diag([0.0, 0.0, math.nan])),
        rep(u, ellipsoid_rad2=p + np.array([[0, 1e-9, 0], [0, 0, 0], [0, 0, 0]])),  # asym.
        rep(u, misalignment_rotvec_rad=np.array([1e301, 0.0, 0.0])),  # centre overflows
        rep(u, misalignment_rotvec_rad=np.array([math.nan, 0.0, 0.0])),
        rep(u, misalignment_xyzw=u.misalignment_xyzw * 1.1),  # not unit
        rep(u, relative_attitude_xyzw=u.relative_attitude_xyzw * math.nan),
        rep(u, feasible_set_vertices_rad=nan_v),
        rep(u, stamp_ns=-1),  # a stamp the header check refuses
        rep(u, ellipsoid_rad2=np.diag([1e-120, 1e-10, 1e-10])),  # out of the screen's range
    ]


@pytest.mark.parametrize('subscribed', [False, True])
@pytest.mark.parametrize('limited', [False, True])
def test_publish_update_outcome_is_the_rules(node: AlignmentNode,
                                             monkeypatch: pytest.MonkeyPatch,
                                             subscribed: bool, limited: bool) -> None:
    """Every variant (good, non-finite arrays, a P that fails the SPD check, near-singular P,
    a geometry that fails its check, bad stamp), markers subscribed or not, rate-limited or
    not: the same return, bytes, counts and log lines with the fast paths as without."""
    update = node._pairs['st2'].last_update
    assert update is not None
    if limited:
        monkeypatch.setattr(node, 'cfg', dataclasses.replace(node.cfg,
                                                             publish_rate_limit_hz=1e-3))
    outcomes = set()
    for v in _variants(update):
        node._pairs['st2'].last_published_stamp_ns = update.stamp_ns - 1 if limited else None
        fast = _run(node, monkeypatch, lambda: node._publish_update(v), True, subscribed)
        node._pairs['st2'].last_published_stamp_ns = update.stamp_ns - 1 if limited else None
        node._hulls.clear()
        rules = _run(node, monkeypatch, lambda: node._publish_update(v), False, subscribed)
        node._hulls.clear()
        assert fast == rules
        outcomes.add((fast[0], str(fast[2])))
    # the variants cover publication (unless limited), both refusals
    assert {str({'st2': {'non_finite_output': 1}}), str({'st2': {'invalid_output': 1}})} \
        <= {o[1] for o in outcomes}
    assert (not limited) == any(o[0] for o in outcomes)


def test_publish_attitude_outcome_is_the_rules(node: AlignmentNode,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    good = FusedAttitude(10**9, 'st1', np.array([0.0, 0.0, 0.0, 1.0]), _spd(7, -12.0, 1.0),
                         {'st1': 3}, {'st1': 0})
    for c in (good.covariance_rad2, np.diag([1e-10, math.inf, 1e-10]),
              np.diag([1e-10, -1e-10, 1e-10]), _spd(8, -8.0, 17.0)):
        for q in (good.q_ref_in_icrf_xyzw, np.array([0.0, math.nan, 0.0, 1.0])):
            fused = dataclasses.replace(good, covariance_rad2=c, q_ref_in_icrf_xyzw=q)
            assert _run(node, monkeypatch, lambda: node._publish_attitude(fused), True,
                        False) == \
                _run(node, monkeypatch, lambda: node._publish_attitude(fused), False, False)


def test_unsubscribed_generic_update_skips_the_geometry(node: AlignmentNode,
                                                        monkeypatch: pytest.MonkeyPatch
                                                        ) -> None:
    """The usual case takes the fast path: no geometry computed, no Cholesky run."""
    update = node._pairs['st2'].last_update
    assert update is not None
    calls: list[str] = []
    real_chol = np.linalg.cholesky
    monkeypatch.setattr(np.linalg, 'cholesky', lambda a: (calls.append('chol'), real_chol(a))[1])
    monkeypatch.setattr(alignment_node, 'ellipsoid_marker_geometry',
                        lambda *a: calls.append('geometry'))
    node._pairs['st2'].last_published_stamp_ns = None
    assert node._publish_update(update)
    assert calls == []


def test_now_ns_is_the_clock_now(node: AlignmentNode) -> None:
    """System time: between two ``now()`` readings; ROS time (``use_sim_time``'s override):
    the override exactly, as ``now()`` gives it."""
    clock = node.get_clock()
    t0 = clock.now().nanoseconds
    ns = node._now_ns()
    t1 = clock.now().nanoseconds
    assert t0 <= ns <= t1
    node.set_parameters([Parameter('use_sim_time', value=True)])
    clock.set_ros_time_override(Time(nanoseconds=123_456_789_012, clock_type=clock.clock_type))
    assert clock.ros_time_is_active
    assert node._now_ns() == clock.now().nanoseconds == 123_456_789_012


# -- the CDR twins' cached runs ---------------------------------------------------------------

@settings(max_examples=200, derandomize=True)
@given(st.integers(0, 2**31 * 10**9 - 1), st.text(min_size=1, max_size=12),
       st.integers(0, 2**32 - 1), st.integers(0, 40))
def test_cached_runs_give_the_writers_bytes(stamp_ns: int, frame_id: str, seed: int,
                                            n: int) -> None:
    """quaternion_stamped_cdr and feasible_set_cdr (constant runs cached per frame) are the
    bytes their CdrWriter forms write, padding zeros included, for any frame length (every
    alignment), unicode and NUL included."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    v = rng.normal(size=(n, 3)) * 1e-4
    assert quaternion_stamped_cdr(stamp_ns, q, frame_id) == \
        bytes(_quaternion_stamped_writer(stamp_ns, q, frame_id, 1e-6).buf)
    assert feasible_set_cdr(stamp_ns, frame_id, v) == \
        bytes(_feasible_set_writer(stamp_ns, frame_id, v).buf)
