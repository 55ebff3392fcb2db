"""Issue 11: the engine's fused attitude in one kernel call. :meth:`ExposureFusion.fuse_arrays`
(``attitude_c.fuse_matched``: the star arrays and the estimates as the engine holds them, the
covariance symmetrised in C) gives the bits of the call it replaces — :meth:`ExposureFusion.fuse`
of :class:`AlignmentEstimate` s with :func:`estimate_covariance_rad2`, itself
``fuse_exposure(validate=False)`` — in every field, and raises what it raises; arrays it does not
take as they are go the general way; an engine run gives the fused attitudes of the old call."""

from dataclasses import dataclass, fields

import numpy as np
import pytest
from hypothesis import event, given, settings, strategies as st

from startracker_align.benchmarks.attitude import engine_config
from startracker_align.core import attitude, kernels
from startracker_align.core.attitude import (AlignmentEstimate, ExposureFusion, FusedAttitude,
                                             estimate_covariance_rad2, fuse_exposure)
from startracker_align.core.engine import AlignmentEngine
from startracker_align.core.estimators import NoiseModel
from startracker_align.core.reasons import DropReason
from startracker_align.core.rotations import (arcsec_to_rad, quat_multiply, quat_to_matrix,
                                              rotvec_to_quat)
from startracker_align.core.simulator import load_scenario
from startracker_align.core.types import StarFrame, TrackerExposure


@dataclass
class _Estimator:
    """What :func:`estimate_covariance_rad2` reads of an estimator."""

    estimate_covariance_rad2: np.ndarray


def _unit_rows(rng, m):
    v = rng.normal(size=(m, 3))
    return v / np.linalg.norm(v, axis=1)[:, None]


def _directions(rng, m, geometry):
    """``(m, 3)`` unit star directions: spread over the sphere, in a cluster of ``1e-4`` rad,
    or all within ``1e-7`` rad of one direction (near-parallel: the spread test's edge)."""
    if geometry == "spread":
        return _unit_rows(rng, m)
    width = 1e-4 if geometry == "cluster" else 1e-7
    v = _unit_rows(rng, 1) + rng.normal(size=(m, 3)) * width
    return v / np.linalg.norm(v, axis=1)[:, None]


def _case(seed, counts, outlier_rate, geometry, cov_arcsec, asym):
    """One matched exposure: the noise models, the exposures (reference first) and per aligned
    tracker ``(q_rel, θ̂, P)`` with ``P`` as an estimator gives it (symmetric but for ``asym``
    relative, as an inverse is; zero when ``cov_arcsec`` is 0)."""
    rng = np.random.default_rng(seed)
    names = [f"st{j + 1}" for j in range(len(counts))]
    sigma = [arcsec_to_rad(float(rng.uniform(1.0, 5.0))) for _ in names]
    noise = {n: NoiseModel(6.0 * s, s, "isotropic" if j % 2 else "polar_angles")
             for j, (n, s) in enumerate(zip(names, sigma))}
    a = quat_to_matrix(rotvec_to_quat(rng.normal(size=3)))
    exposures, triples = [], []
    for j, (name, m) in enumerate(zip(names, counts)):
        theta = rng.normal(size=3) * arcsec_to_rad(20.0)
        q_rel = (np.array([0.0, 0.0, 0.0, 1.0]) if j == 0 else
                 quat_multiply(rotvec_to_quat(theta), rotvec_to_quat(rng.normal(size=3))))
        b = _directions(rng, m, geometry)
        r = b @ (a @ quat_to_matrix(q_rel)).T
        if m:
            b = b + rng.normal(size=b.shape) * sigma[j]
            b /= np.linalg.norm(b, axis=1)[:, None]
            r[rng.uniform(size=m) < outlier_rate] = _unit_rows(rng, 1)[0]   # misidentified
        exposures.append(TrackerExposure(name, 1000 + 7 * j, np.array([0.0, 0.0, 0.0, 1.0]),
                                         StarFrame(b, r)))
        if j:
            g = rng.normal(size=(3, 3)) * arcsec_to_rad(cov_arcsec)
            p = g @ g.T
            p[0, 1] *= 1.0 + asym
            triples.append((q_rel, theta, p))
    return names, noise, exposures, triples


def _old_estimates(triples):
    """The engine's former estimates: ``AlignmentEstimate(q, θ, estimate_covariance_rad2)``."""
    return [AlignmentEstimate(q, t, estimate_covariance_rad2(_Estimator(p)))
            for q, t, p in triples]


def _outcome(call):
    """``(FusedAttitude, None)`` or ``(None, (exception type, message))`` of ``call()``."""
    try:
        return call(), None
    except (ValueError, np.linalg.LinAlgError) as exc:
        return None, (type(exc), str(exc))


def _assert_same(got, want):
    """Every field of two fused attitudes equal, arrays bit for bit."""
    assert isinstance(got, FusedAttitude)
    for f in fields(want):
        a, b = getattr(got, f.name), getattr(want, f.name)
        assert (a.tobytes() == b.tobytes() if isinstance(b, np.ndarray) else a == b), f.name
        assert type(a) is type(b), f.name


def test_the_compiled_entry_is_active():
    """``attitude_c`` (with ``fuse_matched``) is built in this install."""
    kc = kernels.get("attitude_c")
    assert kc is not None and callable(kc.fuse_matched)


@settings(max_examples=400, derandomize=True, deadline=None)
@given(seed=st.integers(0, 2**32 - 1),
       counts=st.integers(1, 3).flatmap(
           lambda k: st.lists(st.integers(0, 12), min_size=k + 1, max_size=k + 1)),
       outlier_rate=st.sampled_from([0.0, 0.15, 0.4]),
       geometry=st.sampled_from(["spread", "spread", "cluster", "parallel"]),
       cov_arcsec=st.sampled_from([0.0, 1e-3, 0.3, 10.0, 300.0, 1e4]),
       asym=st.sampled_from([0.0, 1e-15, 1e-12]))
def test_fuse_arrays_gives_the_old_calls_bits(seed, counts, outlier_rate, geometry, cov_arcsec,
                                              asym):
    """On random exposures (1–3 aligned trackers, 0–12 stars each, misidentified stars,
    clustered and near-parallel stars, alignment covariances from none to huge, a slightly
    asymmetric ``P``): ``fuse_arrays`` = ``fuse`` of the old estimates =
    ``fuse_exposure(validate=False)``, every field bit for bit (q, covariance, stars used and
    rejected, stamp, reference), or the same exception with the same message. The fusion is
    reused for several exposures (its kept arrays)."""
    names, noise, exposures, triples = _case(seed, counts, outlier_rate, geometry, cov_arcsec,
                                             asym)
    fusion = ExposureFusion(names[0], names, noise)
    for _ in range(2):
        estimates = _old_estimates(triples)
        new, new_err = _outcome(lambda: fusion.fuse_arrays(exposures, triples))
        old, old_err = _outcome(lambda: fusion.fuse(exposures, estimates))
        general, general_err = _outcome(lambda: fuse_exposure(
            names[0], dict(zip(names, exposures)), noise, dict(zip(names[1:], estimates)),
            validate=False))
        assert new_err == old_err == general_err
        event("raised " + old_err[0].__name__ if old_err else
              f"fused, {sum(old.stars_rejected.values()) > 0 and 'some' or 'no'} rejected")
        if old is not None:
            _assert_same(new, old)
            _assert_same(new, general)


def _spread_case(counts=(6, 8, 5), seed=11):
    return _case(seed, counts, 0.15, "spread", 10.0, 1e-15)


def test_too_few_stars_raises_the_old_value_error():
    """Fewer than two stars in total: ``fuse_arrays`` raises ``fuse``'s ``ValueError``
    (message with the stars used per tracker)."""
    names, noise, exposures, triples = _case(3, (1, 0, 0), 0.0, "spread", 10.0, 0.0)
    fusion = ExposureFusion(names[0], names, noise)
    with pytest.raises(ValueError) as new:
        fusion.fuse_arrays(exposures, triples)
    with pytest.raises(ValueError) as old:
        fusion.fuse(exposures, _old_estimates(triples))
    assert str(new.value) == str(old.value) and "non-parallel" in str(new.value)


@pytest.mark.parametrize("bad", [np.inf, np.nan])
def test_a_singular_system_raises_linalg_error_as_the_old_call(bad):
    """A non-finite ``P`` makes ``(I + M_t C_t)`` singular for the kernel: ``LinAlgError``
    from both calls."""
    names, noise, exposures, triples = _spread_case()
    q, t, p = triples[0]
    p = p.copy()
    p[1, 1] = bad
    triples[0] = (q, t, p)
    fusion = ExposureFusion(names[0], names, noise)
    with np.errstate(invalid="ignore"):
        with pytest.raises(np.linalg.LinAlgError):
            fusion.fuse_arrays(exposures, triples)
        with pytest.raises(np.linalg.LinAlgError):
            fusion.fuse(exposures, _old_estimates(triples))


def _strided(x):
    """The values of ``x`` ``(m, 3)`` in a non-contiguous view."""
    wide = np.zeros((x.shape[0], 6))
    wide[:, ::2] = x
    return wide[:, ::2]


@pytest.mark.parametrize("change", ["strided stars", "fortran stars", "float32 q_rel",
                                    "transposed P", "list theta"])
def test_arrays_not_taken_as_they_are_go_the_general_way(change, monkeypatch):
    """An array ``fuse_matched`` does not take as it is (not C-contiguous float64 of its shape)
    makes it decline having computed nothing, and ``fuse`` runs on the converted arrays: the
    old call's result, bit for bit."""
    names, noise, exposures, triples = _spread_case()
    if change in ("strided stars", "fortran stars"):
        s = exposures[1].stars
        conv = _strided if change == "strided stars" else np.asfortranarray
        frame = StarFrame(conv(s.measured_unit), s.catalog_unit.copy())
        assert not frame.measured_unit.flags.c_contiguous
        exposures[1] = TrackerExposure(exposures[1].tracker, exposures[1].stamp_ns,
                                       exposures[1].attitude_xyzw, frame)
    else:
        q, t, p = triples[-1]
        triples[-1] = {"float32 q_rel": (q.astype(np.float32), t, p),
                       "transposed P": (q, t, p.T),
                       "list theta": (q, list(t), p)}[change]
    fusion = ExposureFusion(names[0], names, noise)
    declined = []
    fuse = ExposureFusion.fuse

    def spy(self, *args):
        declined.append(True)
        return fuse(self, *args)

    monkeypatch.setattr(ExposureFusion, "fuse", spy)
    got = fusion.fuse_arrays(exposures, triples)
    assert declined == [True]
    _assert_same(got, fuse(fusion, exposures, _old_estimates(triples)))


def test_the_reference_mode_runs_the_numpy_path():
    """With ``attitude_c`` off, ``fuse_arrays`` is ``fuse`` (the numpy path), bit for bit."""
    names, noise, exposures, triples = _spread_case()
    fusion = ExposureFusion(names[0], names, noise)
    with kernels.reference_only("attitude_c"):
        _assert_same(fusion.fuse_arrays(exposures, triples),
                     fusion.fuse(exposures, _old_estimates(triples)))


def test_fused_attitude_made_equals_the_constructor():
    """``attitude._make_fused_attitude`` is ``FusedAttitude(...)`` of the same values: equal,
    the same objects in the fields, frozen."""
    q, c = np.array([0.0, 0.0, 0.6, 0.8]), np.eye(3)
    args = (5, "st1", q, c, {"st1": 3}, {"st1": 0})
    made, built = attitude._make_fused_attitude(*args), FusedAttitude(*args)
    assert all(getattr(made, f.name) is a for f, a in zip(fields(FusedAttitude), args))
    assert repr(made) == repr(built)
    with pytest.raises(AttributeError):
        made.stamp_ns = 6          # type: ignore[misc]


class _OldCallEngine(AlignmentEngine):
    """The engine with main c5053fd's fused-attitude call: an :class:`AlignmentEstimate` per
    aligned tracker with :func:`estimate_covariance_rad2`, then :meth:`ExposureFusion.fuse`."""

    def _fuse_if_complete(self, slot, ref_stamp):
        if (not self.cfg.fused_attitude or slot.matched is None
                or not slot.used_by.issuperset(self.cfg.trackers)):
            return
        matched, slot.matched = slot.matched, None
        ref = self.cfg.reference_tracker
        names = [n for n in self.cfg.trackers
                 if n in matched and self.pairs[n].q_nom is not None]
        estimates, exposures = [], [matched[ref]]
        for n in names:
            p = self.pairs[n]
            theta, _, q_rel = p._relative_attitude()
            estimates.append(AlignmentEstimate(q_rel, theta,
                                               estimate_covariance_rad2(p.estimator)))
            exposures.append(matched[n])
        try:
            self._fused.append(self._fusion(names).fuse(exposures, estimates))
        except (ValueError, np.linalg.LinAlgError):
            self.reject(ref, DropReason.ATTITUDE_NOT_FUSED)


def _engine_run(engine_cls, scenario, overrides, exposures, starve=()):
    """The fused attitudes and the reference's drop counters of an engine run; at the
    exposures ``starve`` the reference sees one star and the others none (too few to fuse)."""
    scn = load_scenario(scenario, overrides)
    eng = engine_cls(engine_config(scn))
    sims = {n: scn.simulator(n) for n in scn.tracker_names}
    out = []
    for k in range(exposures):
        for n in scn.tracker_names:
            e = sims[n].exposure(k)
            stars = e.stars
            if k in starve:
                m = 1 if n == scn.tracker_names[0] else 0
                stars = StarFrame(stars.measured_unit[:m], stars.catalog_unit[:m])
            eng.add_attitude(e.tracker, e.stamp_ns, e.attitude_xyzw)
            eng.add_stars(e.tracker, e.stamp_ns, stars)
        out += eng.take_fused_attitudes()
    return out, dict(eng.counters[eng.cfg.reference_tracker])


@pytest.mark.parametrize("scenario, overrides", [
    ("paper", {}),
    ("paper", {"seed": 3, "trackers": {"st2": {"misid_rate_per_exposure": 0.3}}}),
    ("paper_3trackers", {}),
])
def test_an_engine_run_gives_the_old_calls_fused_attitudes(scenario, overrides, monkeypatch):
    """300 exposures (the paper scenario, with misidentified stars, and three trackers), two
    of them starved of stars: the same fused attitudes bit for bit and the same drops
    (``ATTITUDE_NOT_FUSED`` for the starved ones) as with the old call; the compiled entry
    fused them all itself (it declined none: ``fuse`` was not called)."""
    starve = (150, 151)
    old, old_drops = _engine_run(_OldCallEngine, scenario, overrides, 300, starve)
    declined = []
    fuse = ExposureFusion.fuse

    def counting(self, *args):
        declined.append(True)
        return fuse(self, *args)

    monkeypatch.setattr(ExposureFusion, "fuse", counting)
    new, new_drops = _engine_run(AlignmentEngine, scenario, overrides, 300, starve)
    assert declined == []
    assert len(new) == len(old) >= 290
    for got, want in zip(new, old):
        _assert_same(got, want)
    assert new_drops == old_drops
    assert new_drops.get(DropReason.ATTITUDE_NOT_FUSED) == len(starve)


def test_missing_estimates_raise_the_old_calls_error():
    """Fewer estimates than aligned trackers: not the kernel's call; ``fuse``'s error (no
    alignment estimate for the tracker)."""
    names, noise, exposures, triples = _spread_case()
    fusion = ExposureFusion(names[0], names, noise)
    with pytest.raises(ValueError) as new:
        fusion.fuse_arrays(exposures, triples[:1])
    with pytest.raises(ValueError) as old:
        fusion.fuse(exposures, _old_estimates(triples[:1]))
    assert str(new.value) == str(old.value) and "no alignment estimate" in str(new.value)


def test_fuse_matched_refuses_malformed_arguments():
    """The kernel entry checks what its wrapper makes (the estimate tuples, the parameter and
    output arrays, the exposures' attributes) and raises; no result written. Lengths other
    than the names' it declines (status 3: ``fuse`` then raises its errors)."""
    kc = kernels.get("attitude_c")
    names, noise, exposures, triples = _spread_case()
    params = ExposureFusion(names[0], names, noise)._frame_params
    q, c = np.full(4, 7.0), np.full((3, 3), 7.0)
    bad_calls = [
        (ValueError, (exposures, [list(t) for t in triples], params, names, q, c)),  # tuples
        (ValueError, (exposures, triples, params[:-1], names, q, c)),          # (4 + 3 T,)
        (ValueError, (exposures, triples, params, names, q[:3], c)),           # q_out (4,)
        (TypeError, (exposures, triples, params, names, q, c.T)),              # C-contiguous
        (AttributeError, ([e.stars for e in exposures], triples, params, names, q, c)),
        (TypeError, (exposures, triples, params, names, q)),                   # 6 arguments
    ]
    for err, args in bad_calls:
        with pytest.raises(err):
            kc.fuse_matched(*args)
    bad_model = params.copy()
    bad_model[-1] = 2.0                                                        # model code
    with pytest.raises(ValueError, match="model codes"):
        kc.fuse_matched(exposures, triples, bad_model, names, q, c)
    for args in [(exposures[:2], triples, params, names, q, c),
                 (exposures, triples[:1], params, names, q, c)]:
        assert kc.fuse_matched(*args) == (3, None, None)
    assert np.all(q == 7.0) and np.all(c == 7.0)
