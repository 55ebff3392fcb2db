"""No compiled kernel entry takes an output that shares memory with another of its arguments.

Every entry of the compiled kernels that writes caller-provided arrays checks, once its buffers
are taken and their shapes checked and before any work, that no output shares a byte with any
other buffer argument (``kernel_common.h``: ``sta_outputs_disjoint``); else ``ValueError``
``"<entry>: <output> overlaps <other> (outputs must be arrays of their own)"``. Without it an
output that is a view of, say, an index array would let the kernel rewrite indices after
checking them and then read out of bounds.

For every entry changed: an output that is a view of an input's memory (the right dtype and
size; the input enlarged when it is smaller) and an output that is a view of another output
raise, naming the two, and write no input; the same call with fresh arrays works and gives the
same results as a second fresh call (bit for bit). Inputs sharing memory with each other stay
allowed (nothing writes them), and so do empty outputs (no byte to share).
"""

from __future__ import annotations

import functools
import math
import re
from typing import Any, Callable

import numpy as np
import pytest

from startracker_align.benchmarks.common import assumed_noise
from startracker_align.core import kernels, mvee
from startracker_align.core.estimators import ExposureContext, make_estimator
from startracker_align.core.polytope import FeasiblePolytope
from startracker_align.core.rotations import quat_normalize, unit_vectors_from_polar
from startracker_align.core.simulator import load_scenario

PC, YC, MV, EC = (kernels.get(name) for name in ("pairs_c", "polytope_c", "mvee_c",
                                                 "exposure_c"))
pytestmark = pytest.mark.skipif(None in (PC, YC, MV, EC),
                                reason="the compiled kernels are not built / not active")

MESSAGE = re.compile(r"^(\w+): (\S+) overlaps (\S+) \(outputs must be arrays of their own\)$")
SEED = 20261216


# -- valid arguments of each entry, by name, in the call's order --------------------------------
def _pair_inputs() -> dict[str, Any]:
    """An exposure of 5 + 4 stars in a 10° field, every pair (n = 20), a small theta."""
    rng = np.random.default_rng(SEED)
    fov = math.radians(10.0)

    def stars(m: int) -> np.ndarray:
        return unit_vectors_from_polar(rng.uniform(-np.pi, np.pi, m), rng.uniform(0.0, fov, m))

    def noisy(u: np.ndarray) -> np.ndarray:
        v = u + rng.normal(size=u.shape) * 1e-5
        return np.ascontiguousarray(v / np.linalg.norm(v, axis=1, keepdims=True))

    ref_cat, other_cat = stars(5), stars(4)
    i, j = np.meshgrid(np.arange(5), np.arange(4), indexing="ij")
    return {"ref_meas": noisy(ref_cat), "ref_cat": ref_cat, "other_meas": noisy(other_cat),
            "other_cat": other_cat, "q_nom": quat_normalize(rng.normal(size=4)),
            "theta": rng.normal(size=3) * 1e-4, "i": i.reshape(-1).astype(np.int64),
            "j": j.reshape(-1).astype(np.int64)}


def _build_args() -> dict[str, Any]:
    p = _pair_inputs()
    n = p["i"].shape[0]
    return {**p, "d_rad": 2e-5, "innovation": np.empty(n), "h": np.empty((n, 3)),
            "noise_bound": np.empty(n), "cos_cat": np.empty(n), "r_meas": np.empty((n, 3)),
            "s_hat": np.empty((n, 3)), "linear": np.empty(n)}


def _build_args_order() -> list[str]:
    return ["ref_meas", "ref_cat", "other_meas", "other_cat", "q_nom", "theta", "d_rad", "i",
            "j", "innovation", "h", "noise_bound", "cos_cat", "r_meas", "s_hat", "linear"]


def _ordered(args: dict[str, Any], order: list[str]) -> dict[str, Any]:
    return {k: args[k] for k in order}


def _built() -> dict[str, Any]:
    """The build outputs of :func:`_build_args` (the inputs of the later pair kernels)."""
    args = _build_args()
    PC.build(*(args[k] for k in _build_args_order()))
    return args


def _information_args() -> dict[str, Any]:
    b = _built()
    return {"ref_meas": b["ref_meas"], "other_meas": b["other_meas"], "q_nom": b["q_nom"],
            "theta": b["theta"], "sigma_ref": 5e-6, "model_ref": 0, "sigma_other": 5e-6,
            "model_other": 1, "ref_index": b["i"], "other_index": b["j"],
            "r_meas": b["r_meas"], "s_hat": b["s_hat"], "h": b["h"], "y": b["linear"],
            "info": np.empty((3, 3)), "vec": np.empty(3)}


def _ball() -> FeasiblePolytope:
    return FeasiblePolytope.ball(np.array([1e-4, -2e-4, 5e-5]), 1e-3)


def _c(a: Any) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _strips_args() -> dict[str, Any]:
    b = _built()
    n = b["i"].shape[0]
    lo, hi = np.empty(n), np.empty(n)
    YC.support_range(b["h"], _c(_ball().vertices), lo, hi)
    return {"h": b["h"], "y": b["linear"], "noise_bound": b["noise_bound"], "lo": lo,
            "hi": hi, "lin_term": 1e-9, "rtol": 1e-9, "delta": np.empty(n),
            "bad": np.empty(n, dtype=bool), "rows": np.empty((2 * n, 3)),
            "offsets": np.empty(2 * n)}


def _gls_args() -> dict[str, Any]:
    rng = np.random.default_rng(SEED + 1)
    x = rng.normal(size=(3, 3))
    return {"information": x @ x.T + 3.0 * np.eye(3), "info_vector": rng.normal(size=3),
            "info": np.eye(3) * 2.0, "vec": rng.normal(size=3), "scale": 11.34,
            "out_information": np.empty((3, 3)), "out_vector": np.empty(3),
            "out_theta": np.empty(3), "out_covariance": np.empty((3, 3)),
            "out_shape": np.empty((3, 3))}


def _intersect_args() -> dict[str, Any]:
    ball = _ball()
    a0, b0, v0 = _c(ball.normals), _c(ball.offsets), _c(ball.vertices)
    rows = np.array([[1.0, 2.0, 0.5], [-0.3, 1.0, -1.0]])
    beta = rows @ np.array([1e-4, -2e-4, 5e-5]) + 2e-4        # two planes through the set
    cap_f = a0.shape[0] + rows.shape[0]
    cap_v = 2 * cap_f + v0.shape[0] + 16                       # as _intersect_compiled sizes
    return {"normals": a0, "offsets": b0, "vertices": v0, "rows": rows, "beta": beta,
            "out_normals": np.empty((cap_f, 3)), "out_offsets": np.empty(cap_f),
            "out_vertices": np.empty((cap_v, 3)), "out_source": np.empty(cap_v, np.int64)}


def _widened_args() -> dict[str, Any]:
    ball = _ball()
    a0, b0, v0 = _c(ball.normals), _c(ball.offsets), _c(ball.vertices)
    return {"normals": a0, "offsets": b0, "vertices": v0, "distance": 1e-5,
            "out_offsets": np.empty(b0.shape[0]), "out_vertices": np.empty(v0.shape)}


def _support_range_args() -> dict[str, Any]:
    rows = np.random.default_rng(SEED + 2).normal(size=(7, 3))
    return {"rows": rows, "vertices": _c(_ball().vertices), "lo": np.empty(7),
            "hi": np.empty(7)}


def _centroid_args() -> dict[str, Any]:
    return {"vertices": _c(_ball().vertices), "out": np.empty(3)}


def _solve3_args() -> dict[str, Any]:
    rng = np.random.default_rng(SEED + 3)
    return {"mats": rng.normal(size=(4, 3, 3)), "rhs": rng.normal(size=(4, 3)),
            "x": np.empty((4, 3)), "det": np.empty(4)}


def _fit_args() -> dict[str, Any]:
    v = _c(_ball().vertices)
    n = v.shape[0]
    return {"points": v, "center": np.array([1e-4, -2e-4, 5e-5]),
            "weights": np.full(n, 1.0 / n),
            "kappa_target": mvee.DIM * (1.0 + mvee.VOLUME_RTOL) ** (2.0 / mvee.DIM),
            "max_iterations": mvee.MAX_ITERATIONS, "resync_period": mvee.RESYNC_PERIOD,
            "warm_min_condition": mvee.WARM_START_MIN_CONDITION,
            "certified_min_condition": mvee.CERTIFIED_MIN_CONDITION,
            "certified_rtol": mvee.CERTIFIED_RTOL,
            "containment_margin": mvee.CONTAINMENT_MARGIN,
            "containment_margin_max": mvee.CONTAINMENT_MARGIN_MAX,
            "out_weights": np.empty(n), "out_center": np.empty(3),
            "out_shape": np.empty((3, 3))}


def _hybrid_names() -> list[str]:
    """hybrid_step's argument names, from its docstring's signature."""
    signature = EC.hybrid_step.__doc__.split(")")[0].split("(", 1)[1]
    return [name.strip() for name in signature.replace("\n", " ").split(",")]


def _hybrid_args() -> dict[str, Any]:
    """The arguments of the hybrid estimator's own 6th call (paper scenario, a warm start),
    fresh copies."""
    return {k: v.copy() if isinstance(v, np.ndarray) else v for k, v in _hybrid_call().items()}


@functools.lru_cache(maxsize=1)
def _hybrid_call() -> dict[str, Any]:
    scn = load_scenario("paper", overrides={"seed": 11})
    s1, s2 = scn.simulator("st1"), scn.simulator("st2")
    noise = (assumed_noise(scn.tracker("st1")), assumed_noise(scn.tracker("st2")))
    q_nom = scn.nominal_relative_attitude_xyzw("st1", "st2")
    est = make_estimator("hybrid", math.radians(0.5))
    seen: list[tuple[Any, ...]] = []
    step = EC.hybrid_step

    def recorder(*args: Any) -> Any:
        seen.append(tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args))
        return step(*args)

    EC.hybrid_step = recorder
    try:
        for k in range(6):
            est.update(ExposureContext(s1.exposure(k), s2.exposure(k), q_nom, noise[0],
                                       noise[1], "all", 0.1 if k else 0.0))
    finally:
        EC.hybrid_step = step
    names = _hybrid_names()
    assert len(seen[-1]) == len(names) and seen[-1][names.index("weights")] is not None
    return dict(zip(names, seen[-1]))


#: entry -> (the function, its valid arguments by name in the call's order)
ENTRIES: dict[str, tuple[Callable[..., Any], Callable[[], dict[str, Any]]]] = {
    "build": (lambda *a: PC.build(*a), lambda: _ordered(_build_args(), _build_args_order())),
    "information": (lambda *a: PC.information(*a), _information_args),
    "strips": (lambda *a: PC.strips(*a), _strips_args),
    "gls_assimilate": (lambda *a: PC.gls_assimilate(*a), _gls_args),
    "intersect": (lambda *a: YC.intersect(*a), _intersect_args),
    "widened": (lambda *a: YC.widened(*a), _widened_args),
    "support_range": (lambda *a: YC.support_range(*a), _support_range_args),
    "centroid": (lambda *a: YC.centroid(*a), _centroid_args),
    "solve3": (lambda *a: YC.solve3(*a), _solve3_args),
    "fit": (lambda *a: MV.fit(*a), _fit_args),
    "hybrid_step": (lambda *a: EC.hybrid_step(*a), _hybrid_args),
}

#: entry -> the outputs it takes (the names of its docstring)
OUTPUTS = {
    "build": {"innovation", "h", "noise_bound", "cos_cat", "r_meas", "s_hat", "linear"},
    "information": {"info", "vec"}, "strips": {"delta", "bad", "rows", "offsets"},
    "gls_assimilate": {"out_information", "out_vector", "out_theta", "out_covariance",
                       "out_shape"},
    "intersect": {"out_normals", "out_offsets", "out_vertices", "out_source"},
    "widened": {"out_offsets", "out_vertices"}, "support_range": {"lo", "hi"},
    "centroid": {"out"}, "solve3": {"x", "det"},
    "fit": {"out_weights", "out_center", "out_shape"},
    "hybrid_step": {"out_normals", "out_offsets", "out_vertices", "out_source", "info", "vec",
                    "out_information", "out_vector", "out_theta", "out_covariance",
                    "out_gls_shape", "out_weights", "out_center", "out_shape"},
}

#: (entry, output, the argument it is made a view of): an input of each kind the entry reads
#: (star indices, vectors, counts' sources) and another output
CASES = [
    ("build", "innovation", "i"), ("build", "h", "ref_meas"), ("build", "s_hat", "q_nom"),
    ("build", "linear", "j"), ("build", "cos_cat", "noise_bound"),
    ("information", "info", "ref_index"), ("information", "vec", "other_index"),
    ("information", "info", "h"), ("information", "vec", "info"),
    ("strips", "delta", "y"), ("strips", "bad", "lo"), ("strips", "rows", "h"),
    ("strips", "offsets", "rows"), ("strips", "bad", "delta"),
    ("gls_assimilate", "out_information", "information"),
    ("gls_assimilate", "out_vector", "info_vector"),
    ("gls_assimilate", "out_shape", "out_covariance"),
    ("intersect", "out_normals", "normals"), ("intersect", "out_vertices", "vertices"),
    ("intersect", "out_source", "beta"), ("intersect", "out_offsets", "out_normals"),
    ("intersect", "out_source", "out_vertices"),
    ("widened", "out_offsets", "offsets"), ("widened", "out_vertices", "vertices"),
    ("widened", "out_vertices", "out_offsets"),
    ("support_range", "lo", "rows"), ("support_range", "hi", "vertices"),
    ("support_range", "hi", "lo"),
    ("centroid", "out", "vertices"),
    ("solve3", "x", "mats"), ("solve3", "det", "rhs"), ("solve3", "det", "x"),
    ("fit", "out_weights", "weights"), ("fit", "out_center", "center"),
    ("fit", "out_shape", "points"), ("fit", "out_center", "out_shape"),
    ("hybrid_step", "out_source", "ref_index"), ("hybrid_step", "info", "information"),
    ("hybrid_step", "out_weights", "weights"), ("hybrid_step", "out_vertices", "vertices"),
    ("hybrid_step", "out_covariance", "out_information"),
]


def _alias(args: dict[str, Any], out: str, other: str) -> None:
    """args[out] := a view of args[other]'s first bytes, out's dtype and shape (args[other]
    first moved into a larger buffer, its values kept, when it is too small)."""
    target, want = args[other], args[out]
    need = want.nbytes
    flat = target.reshape(-1).view(np.uint8)
    if flat.size < need:
        base = np.zeros(need, np.uint8)
        base[:flat.size] = flat
        args[other] = base[:flat.size].view(target.dtype).reshape(target.shape)
        flat = base
    args[out] = flat[:need].view(want.dtype).reshape(want.shape)
    assert np.shares_memory(args[out], args[other])


def _results(entry: str, args: dict[str, Any]) -> tuple[Any, list[bytes]]:
    """The call's value and every array after it (the outputs zeroed first: a kernel writes
    only the rows it reports)."""
    for name in OUTPUTS[entry]:
        args[name][...] = 0
    value = ENTRIES[entry][0](*args.values())
    return value, [a.tobytes() for a in args.values() if isinstance(a, np.ndarray)]


@pytest.mark.parametrize("entry, out, other", CASES)
def test_an_output_sharing_memory_raises_naming_both(entry, out, other):
    fn, make = ENTRIES[entry]
    args = make()
    _alias(args, out, other)
    inputs = {k: v.tobytes() for k, v in args.items()
              if isinstance(v, np.ndarray) and k not in (out, other)}
    before = args[other].tobytes()
    with pytest.raises(ValueError) as raised:
        fn(*args.values())
    match = MESSAGE.match(str(raised.value))
    assert match is not None, str(raised.value)
    assert match.group(1) == entry and {match.group(2), match.group(3)} == {out, other}
    assert match.group(2) == out or match.group(3) == out
    assert args[other].tobytes() == before                    # nothing was done
    assert all(args[k].tobytes() == b for k, b in inputs.items())


@pytest.mark.parametrize("entry", sorted(ENTRIES))
def test_the_same_call_with_fresh_arrays_works(entry):
    """Fresh arrays (the usual call): no error, the same results as a second fresh call."""
    make = ENTRIES[entry][1]
    first, second = _results(entry, make()), _results(entry, make())
    assert first[0] == second[0]
    assert first[1] == second[1]


@pytest.mark.parametrize("entry", sorted(OUTPUTS))
def test_every_output_of_every_entry_is_checked(entry):
    """Each output the entry takes (OUTPUTS: every one, not only the table's), made a view of
    the entry's first other non-empty array argument, raises naming the two."""
    fn, make = ENTRIES[entry]
    for name in sorted(OUTPUTS[entry]):
        args = make()
        other = next(k for k, v in args.items()
                     if isinstance(v, np.ndarray) and k != name and v.nbytes > 0)
        _alias(args, name, other)
        with pytest.raises(ValueError) as raised:
            fn(*args.values())
        match = MESSAGE.match(str(raised.value))
        assert match is not None and {match.group(2), match.group(3)} == {name, other}


def test_inputs_sharing_memory_and_empty_outputs_are_taken():
    """Only outputs are checked: two inputs the same array are fine (nothing writes them); an
    empty output has no byte to share."""
    args = _build_args()
    args["other_meas"], args["other_cat"] = args["ref_meas"], args["ref_meas"]
    args["j"] = args["i"] % 5
    PC.build(*(args[k] for k in _build_args_order()))
    base = np.zeros(3)
    out = {"rows": base[:0].reshape(0, 3), "vertices": _c(_ball().vertices),
           "lo": base[:0], "hi": base[:0]}
    assert YC.support_range(*out.values()) is None


def test_adjacent_buffers_are_taken_and_one_shared_item_is_not():
    """The ranges' edges: an output starting at an input's end (or another output's) shares
    no byte; one element less and it shares one."""
    v = _c(_ball().vertices)
    n = v.size
    base = np.zeros(n + 4)
    base[:n] = v.reshape(-1)
    vertices = base[:n].reshape(-1, 3)
    YC.centroid(vertices, base[n:n + 3])
    want = np.empty(3)
    YC.centroid(v, want)
    assert base[n:n + 3].tobytes() == want.tobytes()
    with pytest.raises(ValueError, match=r"^centroid: out overlaps vertices \("):
        YC.centroid(vertices, base[n - 1:n + 2])
    rows = np.random.default_rng(SEED + 5).normal(size=(4, 3))
    both = np.empty(8)
    YC.support_range(rows, v, both[:4], both[4:])
    with pytest.raises(ValueError, match=r"^support_range: lo overlaps hi \("):
        YC.support_range(rows, v, both[:4], both[3:7])


# -- msg_adapters._wire_c: its outputs (out, and the arrays of alloc) against the message ------
def _quaternion_raw() -> np.ndarray:
    """A serialized QuaternionStamped as a writable, 8-aligned uint8 array."""
    from msg_adapters.quaternion_stamped import quaternion_stamped_cdr
    raw = quaternion_stamped_cdr(1_000_000_123, [0.1, -0.2, 0.3, math.sqrt(0.86)], "icrf")
    return np.frombuffer(raw, np.uint8).copy()


WIRE_LIMIT = 1e-6


def test_wire_quaternion_out_overlapping_the_message_raises():
    wc = kernels.get("wire_c")
    assert wc is not None
    raw = _quaternion_raw()
    fresh = np.empty(4)
    stamp = wc.quaternion(raw, b"icrf\0", WIRE_LIMIT, fresh)
    assert stamp == 1_000_000_123 and fresh.tobytes() == raw[-32:].tobytes()
    before = raw.tobytes()
    with pytest.raises(ValueError, match=r"^quaternion: out overlaps raw \("):
        wc.quaternion(raw, b"icrf\0", WIRE_LIMIT, raw[-32:].view(np.float64))
    assert raw.tobytes() == before
    raws = [raw.copy(), raw.copy()]
    q_all = np.empty((2, 4))
    homogeneous, stamps = wc.quaternion_batch(raws, b"icrf\0", WIRE_LIMIT, q_all)
    assert stamps == [stamp, stamp] and q_all[1].tobytes() == fresh.tobytes()
    big = np.zeros(raw.size + 64, np.uint8)
    big[:raw.size] = raw
    raws[1] = big[:raw.size]
    with pytest.raises(ValueError, match=r"^quaternion_batch: out overlaps raws\[1\] \("):
        wc.quaternion_batch(raws, b"icrf\0", WIRE_LIMIT, big[:64].view(np.float64)
                            .reshape(2, 4))
    assert raws[1].tobytes() == before
    many = [raw.copy() for _ in range(40)]             # more messages than the stack holds
    q_many = np.empty((40, 4))
    assert wc.quaternion_batch(many, b"icrf\0", WIRE_LIMIT, q_many)[1] == [stamp] * 40
    shared = np.zeros(40 * 32, np.uint8)
    shared[-raw.size:] = raw
    many[37] = shared[-raw.size:]
    with pytest.raises(ValueError, match=r"^quaternion_batch: out overlaps raws\[37\] \("):
        wc.quaternion_batch(many, b"icrf\0", WIRE_LIMIT, shared.view(np.float64)
                            .reshape(40, 4))


def _cloud_raw() -> np.ndarray:
    pytest.importorskip("rclpy")
    from rclpy.serialization import serialize_message
    from msg_adapters import StarArrays, stars_to_pointcloud2
    rng = np.random.default_rng(SEED + 4)
    v = rng.normal(size=(6, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    c = v[::-1].copy()
    stars = StarArrays(v, c, np.arange(1, 7, dtype=np.uint32), np.full(6, 5.5, np.float32))
    raw = bytes(serialize_message(stars_to_pointcloud2(7_000_000_000, "st1", stars)))
    return np.frombuffer(raw, np.uint8).copy()


@pytest.mark.parametrize("batch", [False, True])
@pytest.mark.parametrize("out, other", [("measured", "raw"), ("magnitude", "raw"),
                                        ("measured", "catalog"), ("star_id", "magnitude")])
def test_wire_stars_arrays_overlapping_raise(batch, out, other):
    """alloc's arrays (the outputs) may share no byte with the message or with each other."""
    from msg_adapters.wire import _new_stars
    wc = kernels.get("wire_c")
    raw = _cloud_raw()
    call = ((lambda alloc: wc.stars_batch([raw], b"st1\0", 100, WIRE_LIMIT, alloc)[0])
            if batch else (lambda alloc: wc.stars(raw, b"st1\0", 100, WIRE_LIMIT, alloc)))
    fresh = call(_new_stars)
    assert fresh is not None and fresh[0] == 7_000_000_000
    order = ("measured", "catalog", "star_id", "magnitude")

    def aliasing(n: int) -> tuple[Any, ...]:
        made = list(_new_stars(n))
        arrays = dict(zip(order, made[1:]))
        target = raw if other == "raw" else arrays[other]
        want = arrays[out]
        arrays[out] = target.reshape(-1).view(np.uint8)[:want.nbytes].view(want.dtype) \
            .reshape(want.shape)
        return (made[0], *(arrays[k] for k in order))

    before = raw.tobytes()
    name = "stars_batch" if batch else "stars"
    with pytest.raises(ValueError) as raised:
        call(aliasing)
    match = MESSAGE.match(str(raised.value))
    assert match is not None and match.group(1) == name
    assert {match.group(2), match.group(3)} == {out, other}
    assert raw.tobytes() == before


def test_wire_stars_message_changed_by_alloc_is_proven_again():
    """alloc is Python code run after the proof: a message it can change (not `bytes`) is
    proven again before the copy -- a star made non-unit there declines (None), while the
    same alloc on an unchanged message is read."""
    from msg_adapters.wire import _new_stars
    wc = kernels.get("wire_c")
    raw = _cloud_raw()
    untouched = wc.stars(raw, b"st1\0", 100, WIRE_LIMIT, lambda n: _new_stars(n))
    assert untouched is not None
    data_at = raw.size - 1 - 6 * 56                   # the points, then is_dense (1 byte)

    def spoiling(n: int) -> tuple[Any, ...]:
        raw[data_at:data_at + 8] = np.frombuffer(np.float64(2.0).tobytes(), np.uint8)
        return _new_stars(n)

    assert wc.stars(raw, b"st1\0", 100, WIRE_LIMIT, spoiling) is None
