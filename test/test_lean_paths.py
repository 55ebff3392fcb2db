"""The lean offline paths give what the general ones give.

* :meth:`BagReader.raw_messages` (what ``process`` reads) yields exactly
  :meth:`BagReader.messages`' messages as ``(topic, cdr_bytes, log_time_ns)``: the same
  messages in the same order, with the same errors (mcap and sqlite3, bag directories, bare
  storage files, split bags, topic filters);
* :meth:`StarFrame.proven` equals the checked constructor on the arrays every reader that
  feeds it returns (its precondition holds for them: base-class arrays of StarFrame's dtypes
  and shapes), compiled wire reader, Python wire reader and the batch adapter alike;
  ``msg_adapters.wire.stars_batch_cdr_as`` reads what ``stars_batch_cdr`` reads, into the
  caller's record;
* :meth:`EngineFeed.many_cdr_into` appends what :meth:`EngineFeed.many_cdr` returns, message
  by message, on a stream full of malformed messages.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

pytest.importorskip('rclpy')
pytest.importorskip('rosbags')

from rclpy.serialization import deserialize_message  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from msg_adapters import wire  # noqa: E402
from msg_adapters.batch import pointcloud2_batch  # noqa: E402
from msg_adapters.wire import stars_batch_cdr, stars_from_cdr  # noqa: E402
from startracker_align.bags import BagError, open_bag, serialize  # noqa: E402
from startracker_align.core import kernels  # noqa: E402
from startracker_align.core.engine import AlignmentEngine  # noqa: E402
from startracker_align.core.types import StarFrame  # noqa: E402
from startracker_align.feed import EngineFeed  # noqa: E402

import test_batch_decoding  # noqa: E402
import test_wire  # noqa: E402
from test_bags import (  # noqa: E402
    SUFFIX,
    _scribble,
    _small_bag,
    _truncate,
    scenario_messages,
    write_bag,
)
from test_batch_decoding import _refusal, _update_key  # noqa: E402

bag = test_batch_decoding.bag
cfg = test_batch_decoding.cfg

TOPIC_SETS = [None, ['/st2/stars'], ['/st1/attitude', '/st2/stars', '/diagnostics'], []]


def _general(reader, topics):
    return [(m.topic, m.cdr_bytes, m.log_time_ns) for m in reader.messages(topics)]


def _lean(reader, topics):
    got = list(reader.raw_messages(topics))
    assert all(type(raw) is bytes and type(t) is int for _, raw, t in got)
    return got


def _scrambled_bag(path: Path, storage: str, **kw) -> list[tuple[str, bytes, int]]:
    """Scenario messages written in a scrambled order (equal log times across topics: the
    order among them is the storage's)."""
    items = scenario_messages(8)
    rng = np.random.default_rng(3)
    return write_bag(path, storage, [items[i] for i in rng.permutation(len(items))], **kw)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_raw_messages_are_the_messages_of_a_one_file_bag(tmp_path: Path, storage: str) -> None:
    written = _scrambled_bag(tmp_path / 'bag', storage)
    for path in (tmp_path / 'bag', tmp_path / 'bag' / f'bag_0{SUFFIX[storage]}'):
        with open_bag(path) as reader:
            for topics in TOPIC_SETS:
                assert _lean(reader, topics) == _general(reader, topics), (path, topics)
            assert sorted(_lean(reader, None)) == sorted(written)
            assert {t for t, _, _ in _lean(reader, ['/st2/stars'])} == {'/st2/stars'}


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_raw_messages_are_the_messages_of_a_split_bag(tmp_path: Path, storage: str) -> None:
    items = scenario_messages(8)
    limit = 3 * max(len(serialize(m)) for _, _, m, _ in items)
    written = _scrambled_bag(tmp_path / 'split', storage, split_size_bytes=limit)
    with open_bag(tmp_path / 'split') as reader:
        assert len(reader.files) > 2
        for topics in TOPIC_SETS:
            assert _lean(reader, topics) == _general(reader, topics), topics
        assert sorted(_lean(reader, None)) == sorted(written)


def _error(read):
    with pytest.raises(BagError) as info:
        read()
    return str(info.value)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_raw_messages_fail_as_messages_do(tmp_path: Path, storage: str) -> None:
    bag_path = _small_bag(tmp_path / 'bag', storage)
    with open_bag(bag_path) as reader:
        assert (_error(lambda: list(reader.raw_messages(['/nope'])))
                == _error(lambda: list(reader.messages(['/nope']))))
    assert (_error(lambda: list(reader.raw_messages()))
            == _error(lambda: list(reader.messages())) == f'bag {str(bag_path)!r} is closed')
    # metadata promising more messages than the storage holds
    short = _small_bag(tmp_path / 'short', storage, n=50)
    meta = short / 'metadata.yaml'
    meta.write_text(meta.read_text().replace('message_count: 50', 'message_count: 80'))
    with open_bag(short) as reader:
        lean = _error(lambda: list(reader.raw_messages()))
        assert lean == _error(lambda: list(reader.messages()))
        assert 'read 50 of 80' in lean
    for damage in (_truncate, _scribble):  # refused at open: neither reader runs
        damaged = _small_bag(tmp_path / damage.__name__, storage)
        damage(damaged, storage)
        with pytest.raises(BagError, match='cannot read bag'):
            open_bag(damaged)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_raw_messages_of_damaged_storage_are_the_messages_or_their_error(
        tmp_path: Path, storage: str) -> None:
    """16 bytes overwritten at 5 %, 10 %, ... 95 % of the storage file: wherever the bag
    still opens, both readers give the same messages or the same one-line error."""
    read_errors = 0
    for percent in range(5, 100, 5):
        path = _small_bag(tmp_path / f'bag{percent}', storage, n=400)
        f = path / f'{path.name}_0{SUFFIX[storage]}'
        data = bytearray(f.read_bytes())
        at = len(data) * percent // 100
        data[at:at + 16] = b'\xab' * 16
        f.write_bytes(bytes(data))
        try:
            reader = open_bag(path)
        except BagError:
            continue
        with reader:
            try:
                general = _general(reader, None)
            except BagError as exc:
                read_errors += 1
                assert _error(lambda: list(reader.raw_messages())) == str(exc)
                assert '\n' not in str(exc)
            else:
                assert _lean(reader, None) == general
    if storage == 'mcap':  # a chunk whose records no longer parse, found on reading
        assert read_errors >= 1


# -- StarFrame.proven -------------------------------------------------------------------------
def _assert_proven_equals_checked(arrays) -> None:
    """The precondition of StarFrame.proven holds for ``arrays`` (a StarArrays), and the frame
    equals the checked constructor's, holding the very same arrays."""
    m, c, i, g = arrays.measured_unit, arrays.catalog_unit, arrays.star_id, arrays.magnitude
    n = m.shape[0]
    assert n >= 1
    for a, dtype, shape in ((m, np.float64, (n, 3)), (c, np.float64, (n, 3)),
                            (i, np.uint32, (n,)), (g, np.float32, (n,))):
        assert type(a) is np.ndarray and a.dtype == dtype and a.shape == shape
    fast, checked = StarFrame.proven(m, c, i, g), StarFrame(m, c, i, g)
    assert type(fast) is StarFrame and fast == checked and fast.count == checked.count == n
    for name in ('measured_unit', 'catalog_unit', 'star_id', 'magnitude'):
        assert getattr(fast, name) is getattr(checked, name) is getattr(arrays, name)


def test_the_compiled_wire_reader_is_active() -> None:
    assert kernels.get('wire_c') is not None


@settings(max_examples=150, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.lists(test_wire.cloud_messages(), min_size=1, max_size=4))
def test_proven_frames_of_every_reader_equal_the_checked_ones(cases) -> None:
    """Contract layout or not (compiled reader, or the Python reader it declines to), the
    Python reader alone, and the batch adapter on the deserialized messages."""
    frame = cases[0][0]
    raws = [raw for f, raw in cases if f == frame]
    for reference in (False, True):
        with kernels.reference_only('wire_c') if reference else _nothing():
            read = [stars_from_cdr(raw, frame, test_wire.MAX_POINTS) for raw in raws]
            read += stars_batch_cdr(raws, frame, test_wire.MAX_POINTS)
        assert all(v is not None for v in read)
        for _, arrays in read:
            _assert_proven_equals_checked(arrays)
    msgs = [deserialize_message(raw, PointCloud2) for raw in raws]
    for value in pointcloud2_batch(msgs, frame, test_wire.MAX_POINTS):
        assert value is not None
        _assert_proven_equals_checked(value[1])


def _same_arrays(a, b) -> bool:
    return all(x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y, equal_nan=True)
               for x, y in ((a.measured_unit, b.measured_unit), (a.catalog_unit, b.catalog_unit),
                            (a.star_id, b.star_id), (a.magnitude, b.magnitude)))


@settings(max_examples=150, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.lists(test_wire.cloud_messages(), min_size=1, max_size=4), st.booleans())
def test_stars_batch_cdr_as_reads_the_values_of_stars_batch_cdr(cases, reference) -> None:
    """Into StarFrame.proven (what EngineFeed asks for) or a plain record of the caller's: the
    clouds stars_batch_cdr reads, with its values (compiled reader or not), none other."""
    raws = [raw for _, raw in cases]
    raws.insert(1, raws[0][:-3])  # a truncated one: None for both
    frame = cases[0][0]
    with kernels.reference_only('wire_c') if reference else _nothing():
        general = stars_batch_cdr(raws, frame, test_wire.MAX_POINTS)
        frames = wire.stars_batch_cdr_as(StarFrame.proven, raws, frame, test_wire.MAX_POINTS)
        plain = wire.stars_batch_cdr_as(lambda *arrays: arrays, raws, frame,
                                        test_wire.MAX_POINTS)
    assert general[1] is None and general[0] is not None
    assert len(general) == len(frames) == len(plain) == len(raws)
    for g, f, p in zip(general, frames, plain):
        if g is None:
            assert f is None and p is None
            continue
        assert f is not None and p is not None and f[0] == p[0] == g[0]
        assert type(f[1]) is StarFrame and _same_arrays(f[1], g[1])
        _assert_proven_equals_checked(f[1])
        assert _same_arrays(StarFrame(*p[1]), g[1])


def test_proven_frames_of_the_compiled_reader_on_the_contract_layout(bag, cfg) -> None:
    """The paper bag's clouds (the contract's layout): every one read by the compiled reader
    (the Python reader is not asked: the kernel alone), its frame the checked one."""
    clouds = [(t, raw) for k, t, raw, _ in test_wire._raw_items(bag) if k == 'stars']
    kernel = kernels.get('wire_c')
    assert kernel is not None and len(clouds) >= 2 * test_batch_decoding.EXPOSURES
    for tracker in ('st1', 'st2'):
        raws = [raw for t, raw in clouds if t == tracker]
        want, bound, limit = wire._kernel_args(tracker, cfg.max_stars_per_frame,
                                               wire.STAR_UNIT_TOLERANCE)
        read = kernel.stars_batch(raws, want, bound, limit, wire._new_stars)
        read += [kernel.stars(raw, want, bound, limit, wire._new_stars) for raw in raws]
        assert len(read) == 2 * len(raws) and all(v is not None for v in read)
        for _, arrays in read:
            _assert_proven_equals_checked(arrays)
        # the feed's path: the frames made at allocation, the values stars_batch_cdr's
        frames = wire.stars_batch_cdr_as(StarFrame.proven, raws, tracker,
                                         cfg.max_stars_per_frame)
        for (stamp, f), (stamp_ref, ref) in zip(frames, read[:len(raws)]):
            assert stamp == stamp_ref and type(f) is StarFrame and _same_arrays(f, ref)
            _assert_proven_equals_checked(f)


class _nothing:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


# -- EngineFeed.many_cdr_into -------------------------------------------------------------------
def test_many_cdr_into_appends_what_many_cdr_returns(bag, cfg) -> None:
    items = test_wire._stream(bag, cfg)

    def run(into: bool, chunk: int):
        refused: list = []
        feed = EngineFeed(AlignmentEngine(cfg), on_refused=lambda *a: refused.append(_refusal(*a)))
        updates: list = []
        attitudes: list = []
        for i in range(0, len(items), chunk):
            part = items[i:i + chunk]
            if into:
                feed.many_cdr_into(part, test_wire._builtin, updates, attitudes)
            else:
                for out in feed.many_cdr(part, test_wire._builtin):
                    updates += out.updates
                    attitudes += out.attitudes
        return (refused, [_update_key(u) for u in updates],
                [(a.stamp_ns, a.q_ref_in_icrf_xyzw.tobytes(), a.covariance_rad2.tobytes())
                 for a in attitudes],
                {t: dict(c) for t, c in feed.engine.counters.items()})

    for chunk in (1, 7, 512):
        reference = run(False, chunk)
        assert len(reference[0]) > 60 and reference[1] and reference[2]
        assert run(True, chunk) == reference, chunk


def test_many_cdr_into_refuses_an_unknown_kind_first(cfg) -> None:
    feed = EngineFeed(AlignmentEngine(cfg))
    items = [('attitude', 'st1', b'', 0), ('pose', 'st1', b'', 1), ('twist', 'st2', b'', 2)]
    with pytest.raises(ValueError, match="item 1: kind 'pose'"):
        feed.many_cdr_into(items, test_wire._builtin, [], [])
    with pytest.raises(ValueError, match="item 1: kind 'pose'"):
        feed.many_cdr(items, test_wire._builtin)
