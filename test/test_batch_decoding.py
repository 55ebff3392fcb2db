"""Batch decoding of ``process`` (``msg_adapters.batch``, :meth:`EngineFeed.many`) against the
live path (:class:`EngineFeed` with the per-message adapters, as ``alignment_node`` uses it):
the same malformed messages fed to both give the same outcome per message (refusals with the
same adapter error and drop reason, the same updates) and the same final estimate."""

from __future__ import annotations

import array
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip('rclpy')
# the live adapter's np.linalg.norm of a 1e300 component warns (it then refuses the message)
pytestmark = pytest.mark.filterwarnings('ignore:overflow encountered:RuntimeWarning')

from msg_adapters import (  # noqa: E402
    AdapterError,
    AdapterReason,
    StarArrays,
    numpy_to_quaternion_stamped,
    pointcloud2_to_stars,
    quaternion_stamped_to_numpy,
    stars_to_pointcloud2,
)
from msg_adapters._common import CONTRACT_UNIT_TOLERANCE  # noqa: E402
from msg_adapters.batch import pointcloud2_batch, quaternion_stamped_batch  # noqa: E402
from startracker_align.bags import decode_tracker_message, open_bag  # noqa: E402
from startracker_align.core.config import AlignmentConfig  # noqa: E402
from startracker_align.core.engine import AlignmentEngine  # noqa: E402
from startracker_align.core.simulator import load_scenario  # noqa: E402
from startracker_align.demo import config_path  # noqa: E402
from startracker_align.feed import EngineFeed  # noqa: E402
from startracker_align.offline.process import process_bag  # noqa: E402
from startracker_align.offline.simulate import write_scenario_bag  # noqa: E402

EXPOSURES = 60
TOL = CONTRACT_UNIT_TOLERANCE


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('batch') / 'paper'
    scenario = load_scenario('paper')
    write_scenario_bag(scenario, EXPOSURES * scenario.period_ns / 1e9, path, 'mcap')
    return path


@pytest.fixture(scope='module')
def cfg():
    return AlignmentConfig.from_yaml(config_path('alignment.yaml'))


def _items(bag):
    """``(kind, tracker, msg, log_time_ns)`` of every tracker message, built-in decoder."""
    with open_bag(bag) as reader:
        return [(m.topic.split('/')[2], m.topic.split('/')[1],
                 decode_tracker_message(m.msgtype, m.cdr_bytes), m.log_time_ns)
                for m in reader.messages()]


def _with_stamp(msg, sec=None, nanosec=None, frame_id=None):
    h = msg.header
    stamp = h.stamp._replace(**{k: v for k, v in (('sec', sec), ('nanosec', nanosec))
                                if v is not None})
    return msg._replace(header=h._replace(stamp=stamp, frame_id=h.frame_id
                                          if frame_id is None else frame_id))


def _with_quat(msg, *q):
    return msg._replace(quaternion=msg.quaternion._replace(x=q[0], y=q[1], z=q[2], w=q[3]))


def _points(cloud):
    return np.frombuffer(bytes(cloud.data), dtype=np.dtype({
        'names': ['m', 'c', 'id', 'mag'], 'formats': [('<f8', (3,)), ('<f8', (3,)), '<u4', '<f4'],
        'offsets': [0, 24, 48, 52], 'itemsize': 56})).copy()


def _with_points(cloud, points, **kw):
    data = memoryview(points.tobytes())
    return cloud._replace(data=data, width=len(points), row_step=56 * len(points), **kw)


def _bad_attitudes(att):
    """Attitude messages the adapters refuse, and some they accept that the batch leaves to
    them (int components, a norm just inside the tolerance, an rclpy message)."""
    x, y, z, w = att.quaternion
    inside = 1.0 + TOL - 1e-13  # within NORM_MARGIN of the tolerance: accepted, not batched
    rclpy_msg = numpy_to_quaternion_stamped(
        att.header.stamp.sec * 10**9 + att.header.stamp.nanosec, [x, y, z, w], 'icrf')
    return {
        'wrong frame': _with_stamp(att, frame_id='st1'),
        'frame not a string': _with_stamp(att, frame_id=b'icrf'),
        'negative sec': _with_stamp(att, sec=-1),
        'nanosec of 1 s': _with_stamp(att, nanosec=10**9),
        'float sec': _with_stamp(att, sec=1.5),
        'NaN': _with_quat(att, float('nan'), y, z, w),
        'Inf': _with_quat(att, x, float('inf'), z, w),
        'non-unit': _with_quat(att, 1.01 * x, 1.01 * y, 1.01 * z, 1.01 * w),
        'bool component': _with_quat(att, False, False, False, True),
        'string component': _with_quat(att, '0', y, z, w),
        'huge component': _with_quat(att, 1e300, y, z, w),
        'no quaternion': SimpleNamespace(header=att.header),
        'no header': SimpleNamespace(quaternion=att.quaternion),
        'ok: int components': _with_quat(att, 0, 0, 0, 1),
        'ok: norm inside tolerance by less than the margin':
            _with_quat(att, inside * x, inside * y, inside * z, inside * w),
        'ok: rclpy message': rclpy_msg,
    }


def _bad_clouds(cloud, tracker, max_points):
    """Clouds the adapters refuse, and some they accept that the batch leaves to them."""
    pts = _points(cloud)
    fields = cloud.fields
    nan_m, non_unit, inf_mag, nan_mag, dup_id, margin = (pts.copy() for _ in range(6))
    nan_m['m'][1, 0] = np.nan
    non_unit['c'][2] *= 1.001
    inf_mag['mag'][0] = np.inf
    nan_mag['mag'][0] = np.nan  # NaN = unknown magnitude: accepted
    dup_id['id'][:2] = 77  # the same non-zero id twice
    margin['m'][0] *= 1.0 + TOL - 1e-13
    many = np.concatenate([pts] * (max_points // len(pts) + 1))
    many['id'] = np.arange(1, len(many) + 1)
    raw = bytes(cloud.data)
    padded = raw + b'\0' * 8  # one row of width points and 8 bytes of row padding
    stamp_ns = cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec
    rclpy_cloud = stars_to_pointcloud2(stamp_ns, tracker, StarArrays(
        pts['m'].copy(), pts['c'].copy(), pts['id'].copy(), pts['mag'].copy()))
    bad = {
        'wrong frame': _with_stamp(cloud, frame_id='icrf'),
        'negative sec': _with_stamp(cloud, sec=-5),
        'nanosec of 1 s': _with_stamp(cloud, nanosec=10**9),
        'missing field x': cloud._replace(fields=tuple(f for f in fields if f.name != 'x')),
        'cat_x FLOAT32': cloud._replace(fields=tuple(
            f._replace(datatype=7) if f.name == 'cat_x' else f for f in fields)),
        'count 2': cloud._replace(fields=tuple(
            f._replace(count=2) if f.name == 'y' else f for f in fields)),
        'field twice': cloud._replace(fields=fields + fields[:1]),
        'overlapping fields': cloud._replace(fields=tuple(
            f._replace(offset=4) if f.name == 'y' else f for f in fields)),
        'point_step too small': cloud._replace(point_step=40, row_step=40 * cloud.width),
        'row_step short': cloud._replace(row_step=cloud.row_step - 1),
        'data one byte short': cloud._replace(data=cloud.data[:-1]),
        'data a list': cloud._replace(data=list(raw)),
        'big-endian': cloud._replace(is_bigendian=True),
        'is_bigendian an int': cloud._replace(is_bigendian=0),
        'width a float': cloud._replace(width=float(cloud.width)),
        'NaN measured': _with_points(cloud, nan_m),
        'non-unit catalogue vector': _with_points(cloud, non_unit),
        'Inf magnitude': _with_points(cloud, inf_mag),
        'duplicate star id': _with_points(cloud, dup_id),
        'too many points': _with_points(cloud, many),
        'no fields': SimpleNamespace(**{k: getattr(cloud, k) for k in cloud._fields
                                        if k != 'fields'}),
        'ok: NaN magnitude': _with_points(cloud, nan_mag),
        'ok: norm inside tolerance by less than the margin': _with_points(cloud, margin),
        'ok: padded row': cloud._replace(row_step=cloud.row_step + 8,
                                         data=memoryview(padded)),
        'ok: two rows': cloud._replace(height=2, width=cloud.width // 2,
                                       row_step=cloud.row_step // 2),
        'ok: empty cloud': cloud._replace(width=0, row_step=0, data=memoryview(b'')),
        'ok: bytes data': cloud._replace(data=raw),
        'ok: rclpy message (array data)': rclpy_cloud,
    }
    assert cloud.width % 2 == 0  # for 'two rows'
    return bad


def _stream(bag, cfg):
    """The bag's messages with every malformation of both kinds in it: each replaces one valid
    message (its exposure is lost or changed) and is also inserted as an extra message."""
    items = _items(bag)
    first = {(k, t): next(m for kk, tt, m, _ in items if (kk, tt) == (k, t))
             for k in ('attitude', 'stars') for t in ('st1', 'st2')}
    bad = []
    for tracker in ('st1', 'st2'):
        bad += [('attitude', tracker, m) for m in _bad_attitudes(
            first[('attitude', tracker)]).values()]
    bad += [('stars', 'st2', m) for m in _bad_clouds(
        first[('stars', 'st2')], 'st2', cfg.max_stars_per_frame).values()]
    return with_malformations(items, bad)


def with_malformations(items, bad):
    """``items`` (``(kind, tracker, msg, receive_ns)``) with every ``(kind, tracker, msg)`` of
    ``bad`` replacing one message of its kind and tracker in the second half, and inserted once
    more early on."""
    out = list(items)
    for j, (kind, tracker, msg) in enumerate(bad):
        # replace a message of that kind and tracker somewhere in the second half ...
        slots = [i for i, (k, t, _, _) in enumerate(out) if (k, t) == (kind, tracker)]
        i = slots[len(slots) // 2 + j % (len(slots) // 2)]
        out[i] = (kind, tracker, msg, out[i][3])
        # ... and insert it once more early on
        at = 5 + 2 * j
        out.insert(at, (kind, tracker, msg, out[at][3]))
    return out


def _run_live(items, cfg):
    refused = []
    feed = EngineFeed(AlignmentEngine(cfg),
                      on_refused=lambda *a: refused.append(_refusal(*a)))
    outs = [(feed.attitude if k == 'attitude' else feed.stars)(t, m, r) for k, t, m, r in items]
    return feed.engine, outs, refused


def _run_batch(items, cfg, chunk):
    refused = []
    feed = EngineFeed(AlignmentEngine(cfg),
                      on_refused=lambda *a: refused.append(_refusal(*a)))
    outs = []
    for i in range(0, len(items), chunk):
        outs += feed.many(items[i:i + chunk])
    return feed.engine, outs, refused


def _refusal(tracker, kind, reason, error):
    return tracker, kind, reason, error.field, error.problem, error.reason


def _update_key(u):
    return (u.tracker, u.stamp_ns, u.frames, u.pairs_used, u.misalignment_xyzw.tobytes(),
            u.ellipsoid_rad2.tobytes())


@pytest.mark.parametrize('chunk', [1, 7, 512])
def test_batch_and_live_paths_agree_message_by_message_on_malformed_input(bag, cfg, chunk):
    items = _stream(bag, cfg)
    live_engine, live_outs, live_refused = _run_live(items, cfg)
    batch_engine, batch_outs, batch_refused = _run_batch(items, cfg, chunk)
    assert batch_refused == live_refused
    assert len(live_refused) > 40  # the malformations were refused (twice each)
    assert {r[2].value for r in live_refused} >= {
        'wrong_frame_id', 'bad_stamp', 'non_finite_value', 'non_unit_vector',
        'non_unit_quaternion', 'duplicate_star_id', 'too_many_stars', 'bad_attitude',
        'bad_cloud_layout'}
    assert [[_update_key(u) for u in o.updates] for o in batch_outs] == \
        [[_update_key(u) for u in o.updates] for o in live_outs]
    assert [len(o.attitudes) for o in batch_outs] == [len(o.attitudes) for o in live_outs]
    assert {t: dict(c) for t, c in batch_engine.counters.items()} == \
        {t: dict(c) for t, c in live_engine.counters.items()}
    finals = [[u for o in outs for u in o.updates][-1] for outs in (live_outs, batch_outs)]
    assert finals[0].frames >= EXPOSURES // 2
    assert _update_key(finals[0]) == _update_key(finals[1])


def test_batch_refers_every_malformed_message_to_the_per_message_adapter(bag, cfg):
    """Each malformation comes back ``None`` from the batch (the per-message adapter decides);
    the valid messages are read by the batch with the adapter's values."""
    items = _items(bag)
    att = next(m for k, t, m, _ in items if (k, t) == ('attitude', 'st1'))
    cloud = next(m for k, t, m, _ in items if (k, t) == ('stars', 'st2'))
    bad_att = _bad_attitudes(att)
    got = quaternion_stamped_batch([att, *bad_att.values(), att], expected_frame_id='icrf')
    assert got[0] is not None and got[-1] is not None
    for (name, msg), value in zip(bad_att.items(), got[1:-1]):
        if name in ('ok: rclpy message',):
            assert value is not None, name
            continue
        assert value is None, name
        if name.startswith('ok: '):
            quaternion_stamped_to_numpy(msg, expected_frame_id='icrf')
        else:
            with pytest.raises(AdapterError):
                quaternion_stamped_to_numpy(msg, expected_frame_id='icrf')
    stamp_ns, q = got[0]
    ref_stamp, ref_q = quaternion_stamped_to_numpy(att, expected_frame_id='icrf')
    assert stamp_ns == ref_stamp and q.tobytes() == ref_q.tobytes()

    bad_clouds = _bad_clouds(cloud, 'st2', cfg.max_stars_per_frame)
    batched = ('ok: NaN magnitude', 'ok: two rows', 'ok: bytes data',
               'ok: rclpy message (array data)')
    got = pointcloud2_batch([cloud, *bad_clouds.values()], expected_frame_id='st2',
                            max_points=cfg.max_stars_per_frame)
    for (name, msg), value in zip(bad_clouds.items(), got[1:]):
        if name in batched:
            assert value is not None, name
            ref = pointcloud2_to_stars(msg, expected_frame_id='st2',
                                       max_points=cfg.max_stars_per_frame)
            for a, b in zip((value[1].measured_unit, value[1].catalog_unit,
                             value[1].star_id, value[1].magnitude),
                            (ref.measured_unit, ref.catalog_unit, ref.star_id, ref.magnitude)):
                assert a.dtype == b.dtype and a.shape == b.shape and \
                    a.tobytes() == b.tobytes(), name
            continue
        assert value is None, name
        if name.startswith('ok: '):
            pointcloud2_to_stars(msg, expected_frame_id='st2',
                                 max_points=cfg.max_stars_per_frame)
        else:
            with pytest.raises(AdapterError) as err:
                pointcloud2_to_stars(msg, expected_frame_id='st2',
                                     max_points=cfg.max_stars_per_frame)
            assert isinstance(err.value.reason, AdapterReason)
    assert got[0] is not None
    ref = pointcloud2_to_stars(cloud, expected_frame_id='st2')
    assert got[0][1].measured_unit.tobytes() == ref.measured_unit.tobytes()
    assert got[0][1].measured_unit.flags.c_contiguous


def test_process_bag_equals_the_live_path_over_the_whole_bag(bag, cfg):
    """``process`` (batches of 512) ends at the estimate of the live path fed one by one."""
    res = process_bag(bag, cfg)
    _, outs, refused = _run_live(_items(bag), cfg)
    live_final = [u for o in outs for u in o.updates][-1]
    assert not refused
    assert _update_key(res.final['st2']) == _update_key(live_final)
    assert len(res.history) == sum(len(o.updates) for o in outs)


def test_array_typecode_other_than_bytes_is_left_to_the_adapter(bag, cfg):
    items = _items(bag)
    cloud = next(m for k, t, m, _ in items if k == 'stars')
    odd = cloud._replace(data=array.array('b', bytes(cloud.data)))
    (value,) = pointcloud2_batch([odd], expected_frame_id=cloud.header.frame_id)
    assert value is None
