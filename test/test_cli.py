"""startracker-align simulate / process / bench: end to end and every bad-input case.

The tool runs as ``sys.executable -m startracker_align.cli`` (the console script may not be
installed). Bags for the bad-input cases are built in-process once per module.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip('rclpy')

from startracker_align.bags import (  # noqa: E402
    ATTITUDE_MSGTYPE,
    STARS_MSGTYPE,
    BagWriter,
    jazzy_typestore,
    open_bag,
    serialize,
)
from startracker_align.core.config import AlignmentConfig  # noqa: E402
from startracker_align.core.engine import AlignmentEngine  # noqa: E402
from startracker_align.core.rotations import ARCSEC_PER_RAD  # noqa: E402
from startracker_align.core.simulator import load_scenario  # noqa: E402
from msg_adapters import (  # noqa: E402
    numpy_to_quaternion_stamped,
    stars_to_pointcloud2,
)
from startracker_align.feed import EngineFeed, FeedOutput  # noqa: E402
from startracker_align.offline.process import (  # noqa: E402
    ATTITUDE_COLUMNS,
    HISTORY_COLUMNS,
)
from startracker_align.offline.simulate import write_scenario_bag  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
DURATION_S = 2.0  # 20 exposures of the paper scenario (10 Hz)
CONTRACT_KEYS = {
    'reference', 'frames', 'pairs_used', 'relative_attitude_xyzw', 'misalignment_xyzw',
    'misalignment_rotvec_rad', 'ellipsoid_rad2',
}
Q_NOM_ST2 = [0.5446390350150271, 0.0, 0.0, 0.838670567945424]  # design mounting of st2


def params_text(nominal: bool = True, extra: str = '') -> str:
    q = f'    st2.nominal_relative_attitude: {Q_NOM_ST2}\n' if nominal else ''
    return (
        'alignment_node:\n'
        '  ros__parameters:\n'
        '    reference_tracker: st1\n'
        '    trackers: [st2]\n'
        '    st1.measurement_bound_arcsec: 3.0\n'
        '    st2.measurement_bound_arcsec: 3.0\n'
        '    initial_bound_arcmin: 30.0\n'
        '    pairing: all\n' + q + extra
    )


def run_cli(*args: str | Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, '-m', 'startracker_align.cli', *map(str, args)],
        cwd=REPO_ROOT, env=env or dict(os.environ), capture_output=True, text=True, timeout=60,
    )


def assert_bad_input(res: subprocess.CompletedProcess, *fragments: str) -> None:
    """Exit code 2, exactly one line on stderr naming the problem, no traceback."""
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert 'Traceback' not in res.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


@pytest.fixture(scope='module')
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp('cli')
    (d / 'params.yaml').write_text(params_text())
    return d


@pytest.fixture(scope='module')
def paper_bag(work: Path) -> Path:
    bag = work / 'paper_mcap'
    write_scenario_bag(load_scenario('paper'), DURATION_S, bag, 'mcap')
    return bag


# ------------------------------------------------------------------------------------------
# end to end
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_simulate_then_process(tmp_path: Path, work: Path, storage: str) -> None:
    bag = tmp_path / 'bag'
    res = run_cli('simulate', '--params', work / 'params.yaml', '--duration', DURATION_S,
                  '--out', bag, '--storage', storage)
    assert res.returncode == 0, res.stderr
    assert res.stderr == ''  # no progress bar when stderr is not a terminal
    with open_bag(bag) as b:
        assert b.storage == storage
        assert b.topics == {
            '/st1/attitude': ATTITUDE_MSGTYPE, '/st1/stars': STARS_MSGTYPE,
            '/st2/attitude': ATTITUDE_MSGTYPE, '/st2/stars': STARS_MSGTYPE,
        }
        assert set(b.message_counts.values()) == {20}
        # log time = stamp, and the attitude precedes the stars of each exposure
        msgs = list(b.messages())
        assert [m.topic for m in msgs[:4]] == [
            '/st1/attitude', '/st1/stars', '/st2/attitude', '/st2/stars']
        assert [m.log_time_ns for m in msgs[:8]] == [0] * 4 + [100_000_000] * 4
    assert not [p for p in tmp_path.iterdir() if p.name != 'bag']  # no staging left behind

    out, hist, plot = tmp_path / 'out.json', tmp_path / 'hist.csv', tmp_path / 'conv.png'
    res = run_cli('process', bag, '--params', work / 'params.yaml', '--output', out,
                  '--history', hist, '--plot', plot)
    assert res.returncode == 0, res.stderr
    result = json.loads(out.read_text())
    entry = result['trackers']['st2']
    assert CONTRACT_KEYS <= set(entry)
    assert entry['reference'] == 'st1' and entry['frames'] == 20
    assert entry['pairs_used'] == 20 * 5 * 10  # pairing "all": 5 x 10 cross pairs per exposure
    assert np.shape(entry['ellipsoid_rad2']) == (3, 3)
    theta = np.array(entry['misalignment_rotvec_rad'])
    truth = load_scenario('paper').true_misalignment_rotvec_rad('st1', 'st2')
    # the paper scenario: θ = (-60, 30, -90) arcsec; 20 exposures get within a few arcsec
    assert np.linalg.norm(theta - truth) * ARCSEC_PER_RAD < 5.0
    q_err = np.array(entry['misalignment_xyzw'])
    assert abs(np.linalg.norm(q_err) - 1.0) < 1e-12 and q_err[3] > 0

    with hist.open() as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == HISTORY_COLUMNS
    # the contract's columns, in its order (v2); ours follow
    assert tuple(rows[0][:11]) == ('stamp_ns', 'tracker', 'theta_x_rad', 'theta_y_rad',
                                   'theta_z_rad', 'p_xx_rad2', 'p_xy_rad2', 'p_xz_rad2',
                                   'p_yy_rad2', 'p_yz_rad2', 'p_zz_rad2')
    assert len(rows) == 1 + 20
    assert all(r[1] == 'st2' for r in rows[1:])
    stamps = [int(r[0]) for r in rows[1:]]
    assert stamps == sorted(stamps) and stamps[-1] == entry['stamp_ns']
    np.testing.assert_allclose([float(v) for v in rows[-1][2:5]], theta, rtol=0, atol=0)
    p_last = np.array(entry['ellipsoid_rad2'])
    assert [float(v) for v in rows[-1][5:11]] == [p_last[i, j] for i, j in
                                                  ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
    axes = np.array([[float(v) for v in r[11:14]] for r in rows[1:]])
    assert np.all(axes > 0) and axes[-1].max() < axes[0].max()  # the set shrinks
    assert plot.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['bag', 'conv.png', 'hist.csv',
                                                          'out.json']


def test_process_equals_direct_engine_feed(tmp_path: Path, work: Path, paper_bag: Path) -> None:
    """The bag path (CDR, adapters, EngineFeed) gives bit-identical numbers to calling the
    engine with the simulator's arrays in the same order."""
    out = tmp_path / 'out.json'
    res = run_cli('process', paper_bag, '--params', work / 'params.yaml', '--output', out)
    assert res.returncode == 0, res.stderr
    via_bag = json.loads(out.read_text())['trackers']['st2']

    cfg = AlignmentConfig.from_yaml(work / 'params.yaml')
    engine = AlignmentEngine(cfg)
    scn = load_scenario('paper')
    sims = [scn.simulator(n) for n in scn.tracker_names]
    last = None
    for k in range(20):
        for sim in sims:
            e = sim.exposure(k)
            for upd in engine.add_attitude(sim.name, e.stamp_ns, e.attitude_xyzw, e.stamp_ns):
                last = upd
            for upd in engine.add_stars(sim.name, e.stamp_ns, e.stars, e.stamp_ns):
                last = upd
    assert last is not None
    assert via_bag['misalignment_rotvec_rad'] == last.misalignment_rotvec_rad.tolist()
    assert via_bag['ellipsoid_rad2'] == last.ellipsoid_rad2.tolist()
    assert via_bag['relative_attitude_xyzw'] == last.relative_attitude_xyzw.tolist()
    assert via_bag['frames'] == last.frames


CONTRACT_ATTITUDE_COLUMNS = [  # docs/interfaces.md, `--attitude OUT.csv`
    'stamp_ns', 'q_x', 'q_y', 'q_z', 'q_w',
    'c_xx_rad2', 'c_xy_rad2', 'c_xz_rad2', 'c_yy_rad2', 'c_yz_rad2', 'c_zz_rad2',
]


def test_process_attitude_csv_round_trip(tmp_path: Path, work: Path, paper_bag: Path) -> None:
    """``process --attitude``: the contract's header, one row per exposure, the values of the
    engine's fused attitudes for the simulator's arrays bit for bit (floats by repr)."""
    out, att = tmp_path / 'out.json', tmp_path / 'attitude.csv'
    res = run_cli('process', paper_bag, '--params', work / 'params.yaml', '--output', out,
                  '--attitude', att)
    assert res.returncode == 0, res.stderr
    with att.open(newline='') as f:
        rows = list(csv.reader(f))
    assert rows[0] == CONTRACT_ATTITUDE_COLUMNS
    assert list(ATTITUDE_COLUMNS) == CONTRACT_ATTITUDE_COLUMNS
    assert len(rows) == 1 + 20  # one per exposure of the 2 s bag

    engine = AlignmentEngine(AlignmentConfig.from_yaml(work / 'params.yaml'))
    scn = load_scenario('paper')
    sims = [scn.simulator(n) for n in scn.tracker_names]
    fused = []
    for k in range(20):
        for sim in sims:
            e = sim.exposure(k)
            engine.add_attitude(sim.name, e.stamp_ns, e.attitude_xyzw, e.stamp_ns)
            engine.add_stars(sim.name, e.stamp_ns, e.stars, e.stamp_ns)
            fused += engine.take_fused_attitudes()
    assert len(fused) == 20
    for k, (row, f) in enumerate(zip(rows[1:], fused, strict=True)):
        assert int(row[0]) == f.stamp_ns == sims[0].exposure(k).stamp_ns  # st1's exposure k
        assert [float(v) for v in row[1:5]] == f.q_ref_in_icrf_xyzw.tolist()
        c = f.covariance_rad2
        assert [float(v) for v in row[5:]] == [c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2],
                                               c[2, 2]]
        assert row[5:] == [repr(float(v)) for v in c[np.triu_indices(3)]]


def test_process_attitude_bad_input(tmp_path: Path, work: Path, paper_bag: Path) -> None:
    out = tmp_path / 'out.json'
    res = run_cli('process', paper_bag, '--params', work / 'params.yaml', '--output', out,
                  '--attitude', out)
    assert_bad_input(res, '--output, --history, --attitude and --plot must be different files')
    off = tmp_path / 'off.yaml'
    off.write_text(params_text(extra='    fused_attitude: false\n'))
    res = run_cli('process', paper_bag, '--params', off, '--output', out,
                  '--attitude', tmp_path / 'att.csv')
    assert_bad_input(res, '--attitude needs fused_attitude: true')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['off.yaml']


def _to_rosbags(store, msg):
    """An rclpy message as the rosbags typestore's dataclass (recursive, by field name)."""
    import array

    cls = store.types[type(msg).__module__.split('.')[0] + '/msg/' + type(msg).__name__]
    values = []
    for name in msg.get_fields_and_field_types():
        v = getattr(msg, name)
        if hasattr(v, 'get_fields_and_field_types'):
            v = _to_rosbags(store, v)
        elif isinstance(v, list):
            v = [_to_rosbags(store, x) if hasattr(x, 'get_fields_and_field_types') else x
                 for x in v]
        elif isinstance(v, array.array):
            v = np.frombuffer(v.tobytes(), dtype=np.uint8 if v.typecode == 'B' else v.typecode)
        values.append(v)
    return cls(*values)


@pytest.mark.parametrize('decoder', ['rclpy', 'rosbags'])
def test_bag_serialized_by_rosbags_is_processed_identically(
    tmp_path: Path, work: Path, paper_bag: Path, decoder: str
) -> None:
    store = jazzy_typestore()
    scn = load_scenario('paper')
    sims = [scn.simulator(n) for n in scn.tracker_names]
    bag = tmp_path / 'rosbags_serialized'
    with BagWriter(bag) as w:
        for sim in sims:
            w.add_topic(f'/{sim.name}/attitude', ATTITUDE_MSGTYPE)
            w.add_topic(f'/{sim.name}/stars', STARS_MSGTYPE)
        for k in range(20):
            for sim in sims:
                e = sim.exposure(k)
                att = numpy_to_quaternion_stamped(e.stamp_ns, e.attitude_xyzw, 'icrf')
                cloud = stars_to_pointcloud2(e.stamp_ns, sim.name, e.stars)
                for topic, msg in ((f'/{sim.name}/attitude', att), (f'/{sim.name}/stars', cloud)):
                    data = bytes(store.serialize_cdr(_to_rosbags(store, msg), topic_type(topic)))
                    w.write(topic, data, e.stamp_ns)
    outs = {}
    for label, source in (('rclpy', paper_bag), ('rosbags', bag)):
        out = tmp_path / f'{label}.json'
        res = run_cli('process', source, '--params', work / 'params.yaml', '--output', out,
                      '--decoder', decoder)
        assert res.returncode == 0, res.stderr
        outs[label] = json.loads(out.read_text())['trackers']
    assert outs['rosbags'] == outs['rclpy']


def topic_type(topic: str) -> str:
    return ATTITUDE_MSGTYPE if topic.endswith('/attitude') else STARS_MSGTYPE


def test_simulate_from_tracker_param_files(tmp_path: Path, work: Path) -> None:
    bag = tmp_path / 'bag'
    res = run_cli('simulate', '--tracker-params', REPO_ROOT / 'config' / 'st1.yaml',
                  REPO_ROOT / 'config' / 'st2.yaml', '--duration', '0.5', '--out', bag,
                  '--params', work / 'params.yaml')
    assert res.returncode == 0, res.stderr
    with open_bag(bag) as b:
        assert sorted(b.topics) == ['/st1/attitude', '/st1/stars', '/st2/attitude', '/st2/stars']
        assert b.message_count == 4 * 5


def test_bench_is_forwarded(capsys: pytest.CaptureFixture[str]) -> None:
    from startracker_align.cli import main

    with pytest.raises(SystemExit) as info:
        main(['bench', '--help'])
    assert info.value.code == 0
    assert 'startracker-align bench' in capsys.readouterr().out


# ------------------------------------------------------------------------------------------
# the shared message -> engine glue
# ------------------------------------------------------------------------------------------


def test_engine_feed_counts_refused_messages_and_leaves_the_estimate(work: Path) -> None:
    cfg = AlignmentConfig.from_yaml(work / 'params.yaml')
    engine = AlignmentEngine(cfg)
    refused: list[tuple[str, str, str]] = []
    feed = EngineFeed(engine, on_refused=lambda t, kind, reason, err: refused.append(
        (t, kind, reason)))
    scn = load_scenario('paper')
    e1, e2 = scn.simulator('st1').exposure(0), scn.simulator('st2').exposure(0)
    good_att = numpy_to_quaternion_stamped(e2.stamp_ns, e2.attitude_xyzw, 'icrf')
    bad_att = numpy_to_quaternion_stamped(e2.stamp_ns, e2.attitude_xyzw, 'icrf')
    bad_att.header.frame_id = 'st2'
    cloud = stars_to_pointcloud2(e2.stamp_ns, 'st2', e2.stars)
    assert feed.attitude('st2', bad_att, e2.stamp_ns) == FeedOutput([], [])
    assert feed.stars('st1', cloud, e2.stamp_ns) == FeedOutput([], [])  # st2 on st1's topic
    assert refused == [('st2', 'attitude', 'wrong_frame_id'), ('st1', 'stars', 'wrong_frame_id')]
    assert engine.counters['st2']['wrong_frame_id'] == 1
    assert engine.counters['st1']['wrong_frame_id'] == 1
    assert engine.outputs() == []
    # the good messages of the same exposure still make an update
    feed.attitude('st1', numpy_to_quaternion_stamped(e1.stamp_ns, e1.attitude_xyzw, 'icrf'))
    feed.stars('st1', stars_to_pointcloud2(e1.stamp_ns, 'st1', e1.stars))
    assert feed.attitude('st2', good_att) == FeedOutput([], [])
    out = feed.stars('st2', cloud)
    (update,) = out.updates
    assert update.tracker == 'st2' and update.frames == 1
    # the exposure's fused attitude comes with the update that completed it, taken once
    (fused,) = out.attitudes
    assert fused.stamp_ns == e1.stamp_ns and fused.reference == 'st1'
    assert engine.take_fused_attitudes() == []


def test_engine_feed_refuses_oversized_clouds_before_decoding(work: Path) -> None:
    cfg = AlignmentConfig.from_yaml(work / 'params.yaml')
    engine = AlignmentEngine(cfg)
    feed = EngineFeed(engine)
    e = load_scenario('paper').simulator('st2').exposure(0)
    cloud = stars_to_pointcloud2(e.stamp_ns, 'st2', e.stars)
    cloud.width = cfg.max_stars_per_frame + 1  # data no longer matches: must not be read
    assert feed.stars('st2', cloud) == FeedOutput([], [])
    assert dict(engine.counters['st2']) == {'too_many_stars': 1}


def test_rejection_reasons_match_the_node() -> None:
    """The node and `process` share one reason table (offline.rejection_reason), and it maps
    each kind of adapter error to its documented reason."""
    node_mod = pytest.importorskip('startracker_align.nodes.alignment_node')
    from msg_adapters import AdapterError
    from startracker_align.feed import rejection_reason

    assert node_mod.rejection_reason is rejection_reason

    errors = [
        AdapterError('header.frame_id', "expected 'icrf', got 'st2'"),
        AdapterError('header.stamp.nanosec', 'expected an integer in [0, 999999999], got -1'),
        AdapterError('width', 'cloud of 1 x 500 = 500 points exceeds max_points = 100'),
        AdapterError('x', 'expected finite values'),
        AdapterError('quaternion', 'not a unit quaternion'),
        AdapterError('star_id', 'non-zero id(s) [3] appear more than once'),
        AdapterError('fields', 'missing x'),
    ]
    for err in errors:
        for kind in ('attitude', 'stars'):
            assert rejection_reason(err, kind) == node_mod.rejection_reason(err, kind)


# ------------------------------------------------------------------------------------------
# bad input: exit code 2, one line on stderr, nothing written
# ------------------------------------------------------------------------------------------


def _write_bag(path: Path, topics: dict[str, str], build) -> Path:
    """A bag with ``topics`` whose messages come from ``build(topic, k) -> rclpy msg``."""
    with BagWriter(path) as w:
        for topic, msgtype in topics.items():
            w.add_topic(topic, msgtype)
        for k in range(5):
            for topic in topics:
                msg = build(topic, k)
                if msg is not None:
                    w.write(topic, serialize(msg), k * 100_000_000)
    return path


def _paper_message(topic: str, k: int):
    name, kind = topic.strip('/').split('/')
    scn = load_scenario('paper')
    e = scn.simulator('st1' if name not in scn.tracker_names else name).exposure(k)
    if kind == 'attitude':
        return numpy_to_quaternion_stamped(e.stamp_ns, e.attitude_xyzw, 'icrf')
    return stars_to_pointcloud2(e.stamp_ns, name, e.stars)


TRACKER_TOPICS = {
    '/st1/attitude': ATTITUDE_MSGTYPE, '/st1/stars': STARS_MSGTYPE,
    '/st2/attitude': ATTITUDE_MSGTYPE, '/st2/stars': STARS_MSGTYPE,
}


def _bag_missing(d: Path) -> Path:
    return d / 'does_not_exist'


def _bag_not_a_bag(d: Path) -> Path:
    (d / 'plain').mkdir()
    (d / 'plain' / 'notes.txt').write_text('hello')
    return d / 'plain'


def _bag_truncated(d: Path) -> Path:
    bag = _write_bag(d / 'truncated', TRACKER_TOPICS, _paper_message)
    f = bag / 'truncated_0.mcap'
    f.write_bytes(f.read_bytes()[:-200])
    return bag


def _bag_corrupt(d: Path) -> Path:
    bag = _write_bag(d / 'corrupt', TRACKER_TOPICS, _paper_message)
    f = bag / 'corrupt_0.mcap'
    data = bytearray(f.read_bytes())
    data[40:-40] = b'\xab' * (len(data) - 80)
    f.write_bytes(bytes(data))
    return bag


def _bag_empty(d: Path) -> Path:
    return _write_bag(d / 'empty', TRACKER_TOPICS, lambda t, k: None)


def _bag_unknown_storage(d: Path) -> Path:
    bag = _write_bag(d / 'unknown_storage', TRACKER_TOPICS, _paper_message)
    meta = bag / 'metadata.yaml'
    meta.write_text(meta.read_text().replace('identifier: mcap', 'identifier: rosbag_v1'))
    return bag


def _bag_one_tracker(d: Path) -> Path:
    topics = {t: m for t, m in TRACKER_TOPICS.items() if t.startswith('/st1/')}
    return _write_bag(d / 'one_tracker', topics, _paper_message)


def _bag_missing_topics(d: Path) -> Path:
    topics = {
        '/st1/attitude': ATTITUDE_MSGTYPE, '/st1/stars': STARS_MSGTYPE,
        '/st3/attitude': ATTITUDE_MSGTYPE, '/st3/stars': STARS_MSGTYPE,
    }
    return _write_bag(d / 'missing_topics', topics, _paper_message)


def _bag_wrong_type(d: Path) -> Path:
    topics = dict(TRACKER_TOPICS, **{'/st2/stars': ATTITUDE_MSGTYPE})

    def build(topic: str, k: int):
        return _paper_message('/st2/attitude' if topic == '/st2/stars' else topic, k)

    return _write_bag(d / 'wrong_type', topics, build)


def _bag_wrong_frame(d: Path) -> Path:
    def build(topic: str, k: int):
        msg = _paper_message(topic, k)
        if topic == '/st2/attitude':
            msg.header.frame_id = 'body'  # contract: icrf
        return msg

    return _write_bag(d / 'wrong_frame', TRACKER_TOPICS, build)


BAD_BAGS = {
    'missing': (_bag_missing, ['bag not found']),
    'not_a_bag': (_bag_not_a_bag, ['not a rosbag2 bag', 'no metadata.yaml']),
    'truncated': (_bag_truncated, ['cannot read bag', 'File end magic is invalid']),
    'corrupt': (_bag_corrupt, ['cannot read bag']),
    'empty': (_bag_empty, ['is empty']),
    'unknown_storage': (_bag_unknown_storage, ["unknown storage 'rosbag_v1'"]),
    'one_tracker': (_bag_one_tracker, ['only one star tracker (st1)']),
    'missing_topics': (_bag_missing_topics, ['missing topic /st2/attitude']),
    'wrong_type': (_bag_wrong_type, ['topic /st2/stars has type geometry_msgs/msg/Quaternion'
                                     'Stamped, expected sensor_msgs/msg/PointCloud2']),
    'no_usable_exposure': (_bag_wrong_frame, ['no estimate for st2', 'wrong_frame_id 5']),
}


@pytest.mark.parametrize('case', sorted(BAD_BAGS))
def test_process_bad_input(tmp_path: Path, work: Path, case: str) -> None:
    make, fragments = BAD_BAGS[case]
    bag = make(tmp_path)
    out = tmp_path / 'out' / 'result.json'
    out.parent.mkdir()
    res = run_cli('process', bag, '--params', work / 'params.yaml', '--output', out,
                  '--history', out.with_suffix('.csv'), '--plot', out.with_suffix('.png'),
                  '--attitude', out.with_suffix('.attitude.csv'))
    assert_bad_input(res, 'startracker-align process: error:', *fragments)
    assert list(out.parent.iterdir()) == []  # nothing at (or next to) the output paths


def test_process_bad_params(tmp_path: Path, paper_bag: Path) -> None:
    out = tmp_path / 'out.json'
    res = run_cli('process', paper_bag, '--params', tmp_path / 'nope.yaml', '--output', out)
    assert_bad_input(res, 'parameter file not found')
    bad = tmp_path / 'bad.yaml'
    bad.write_text(params_text(extra='    initial_bound_arcmin_typo: 3.0\n'))
    res = run_cli('process', paper_bag, '--params', bad, '--output', out)
    assert_bad_input(res, 'parameter file', 'initial_bound_arcmin_typo')
    res = run_cli('process', paper_bag, '--params', bad, '--output', tmp_path / 'no' / 'x.json')
    assert res.returncode == 2
    assert not out.exists()


def test_process_rejects_missing_output_dir(tmp_path: Path, work: Path, paper_bag: Path) -> None:
    res = run_cli('process', paper_bag, '--params', work / 'params.yaml',
                  '--output', tmp_path / 'missing_dir' / 'out.json')
    assert_bad_input(res, 'output directory does not exist')


def test_simulate_bad_input(tmp_path: Path, work: Path) -> None:
    (tmp_path / 'exists').mkdir()
    res = run_cli('simulate', '--duration', '1', '--out', tmp_path / 'exists')
    assert_bad_input(res, 'startracker-align simulate: error:', 'exists already')
    res = run_cli('simulate', '--duration', '1', '--out', tmp_path / 'b', '--scenario', 'nope')
    assert_bad_input(res, 'scenario')
    res = run_cli('simulate', '--duration', '-1', '--out', tmp_path / 'b')
    assert_bad_input(res, 'expected a number > 0')
    other = tmp_path / 'other.yaml'
    other.write_text(params_text(nominal=False).replace('st2', 'st7'))
    res = run_cli('simulate', '--duration', '1', '--out', tmp_path / 'b', '--params', other)
    assert_bad_input(res, 'trackers st7', "not in scenario 'paper'")
    res = run_cli('simulate', '--duration', '1', '--out', tmp_path / 'b',
                  '--tracker-params', tmp_path / 'none.yaml')
    assert_bad_input(res, 'tracker parameter file not found')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['exists', 'other.yaml']
