"""In-process tests of ``alignment_node`` and ``star_tracker_sim``.

Every test that builds a node does so in its own ``rclpy.context.Context`` on a private
``ROS_DOMAIN_ID`` with ``parameter_overrides=``; messages travel through DDS between nodes of
that context, spun by one executor. Waits are bounded (a failure guard, never a timing
assertion).
"""

from __future__ import annotations

import array
import dataclasses
from collections.abc import Callable, Iterator
from functools import partial
import json
import math
from pathlib import Path
import time

from diagnostic_msgs.msg import KeyValue
from geometry_msgs.msg import QuaternionStamped
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from startracker_align.core.attitude import FusedAttitude
from startracker_align.core.config import GLOBAL_PARAMETERS, TRACKER_PARAMETERS, AlignmentConfig
from startracker_align.core.engine import AlignmentEngine, load_state_file
from startracker_align.core.simulator import (SIMULATOR_NODE_PARAMETERS, TrackerSimulator,
                                              TrackerSpec, load_scenario,
                                              tracker_params_from_ros_yaml)
from startracker_align.core.rotations import ARCSEC_PER_RAD, rotvec_to_matrix
from startracker_align.core.types import StarFrame
from msg_adapters.ellipsoid import check_spd_matrix
from msg_adapters import (AdapterError, attitude_covariance_to_numpy, feasible_set_to_numpy,
                          marker_array_to_numpy, numpy_to_quaternion_stamped,
                          pointcloud2_to_stars, quaternion_stamped_to_numpy,
                          star_cloud_stamp_ns, stars_to_pointcloud2)
from startracker_align.nodes.alignment_node import (NODE_PARAMETERS, OUTPUT_QOS, AlignmentNode,
                                                    rejection_reason)
from startracker_align.feed import EngineFeed
from startracker_align.nodes.star_tracker_sim import TRACKER_QOS, StarTrackerSim

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / 'config'
Q_NOM_ST2 = [0.5446390350150271, 0.0, 0.0, 0.838670567945424]
RELIABLE_10 = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
WAIT_S = 20.0


def paper_overrides(**extra: object) -> list[Parameter]:
    """The parameters of config/alignment.yaml (read from the file) plus ``extra``."""
    import yaml

    doc = yaml.safe_load((CONFIG / 'alignment.yaml').read_text(encoding='utf-8'))
    params = dict(doc['alignment_node']['ros__parameters'])
    params.update(extra)
    return [Parameter(k, value=v) for k, v in params.items()]


@pytest.fixture
def context(ros_domain_id: int) -> Iterator[Context]:
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


class Harness:
    """The node under test plus a helper node (publishers, clients), one executor."""

    def __init__(self, context: Context, node: Node) -> None:
        self.context = context
        self.node = node
        self.helper = Node('test_helper', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(node)
        self.executor.add_node(self.helper)
        self._pubs: dict[str, object] = {}

    def close(self) -> None:
        self.executor.shutdown()
        self.helper.destroy_node()
        self.node.destroy_node()

    def spin_until(self, condition: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + WAIT_S
        while not condition():
            if time.monotonic() > deadline:
                raise AssertionError(f'gave up waiting for {what}')
            self.executor.spin_once(timeout_sec=0.05)

    def publisher(self, msg_type: type, topic: str) -> object:
        if topic not in self._pubs:
            pub = self.helper.create_publisher(msg_type, topic, RELIABLE_10)
            self.spin_until(lambda: pub.get_subscription_count() > 0, f'a subscriber on {topic}')
            self._pubs[topic] = pub
        return self._pubs[topic]

    def call(self, service: str) -> Trigger.Response:
        client = self.helper.create_client(Trigger, service)
        self.spin_until(client.service_is_ready, f'service {service}')
        future = client.call_async(Trigger.Request())
        self.spin_until(future.done, f'the answer of {service}')
        self.helper.destroy_client(client)
        return future.result()


@pytest.fixture
def make_harness(context: Context) -> Iterator[Callable[..., Harness]]:
    made: list[Harness] = []

    def make(node_factory: Callable[..., Node], overrides: list[Parameter]) -> Harness:
        h = Harness(context, node_factory(context=context, parameter_overrides=overrides))
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


# -- helpers that need no ROS graph ---------------------------------------------------------

def _cloud(stars: StarFrame, frame: str = 'st2', stamp_ns: int = 10**9) -> PointCloud2:
    return stars_to_pointcloud2(stamp_ns, frame, stars)


def _stars(m: int = 3) -> StarFrame:
    rng = np.random.default_rng(7)
    v = rng.normal(size=(m, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return StarFrame(v, v, np.arange(1, m + 1, dtype=np.uint32), np.zeros(m, np.float32))


def _corrupt(cloud: PointCloud2, point: int, field: str, value: float) -> PointCloud2:
    """Overwrite one float64 field of one point in the cloud's raw bytes."""
    offset = {f.name: f.offset for f in cloud.fields}[field]
    raw = np.frombuffer(bytes(cloud.data), dtype=np.uint8).copy()
    pos = point * cloud.point_step + offset
    raw[pos:pos + 8] = np.frombuffer(np.float64(value).tobytes(), dtype=np.uint8)
    cloud.data = array.array('B', raw.tobytes())
    return cloud


def _adapter_error(fn: Callable[[], object]) -> AdapterError:
    with pytest.raises(AdapterError) as info:
        fn()
    return info.value


def test_rejection_reasons_from_real_adapter_errors() -> None:
    """Each way a message breaks the contract maps to its own short counter reason."""
    good = _cloud(_stars())
    assert pointcloud2_to_stars(good, expected_frame_id='st2').count == 3

    def stars_reason(msg: PointCloud2, **kw: object) -> str:
        kw.setdefault('expected_frame_id', 'st2')
        return rejection_reason(_adapter_error(lambda: pointcloud2_to_stars(msg, **kw)),
                                'stars')

    assert stars_reason(_cloud(_stars(), frame='st3')) == 'wrong_frame_id'
    assert stars_reason(_cloud(_stars(5)), max_points=4) == 'too_many_stars'
    assert stars_reason(_corrupt(_cloud(_stars()), 1, 'y', math.nan)) == 'non_finite_value'
    assert stars_reason(_corrupt(_cloud(_stars()), 2, 'cat_z', 5.0)) == 'non_unit_vector'
    dup = _cloud(_stars())
    ids = np.frombuffer(bytes(dup.data), dtype=np.uint8).copy()
    ids[48:52] = ids[56 + 48:56 + 52]  # point 0 gets point 1's star_id
    dup.data = array.array('B', ids.tobytes())
    assert stars_reason(dup) == 'duplicate_star_id'
    short = _cloud(_stars())
    short.data = array.array('B', bytes(short.data)[:-1])
    assert stars_reason(short) == 'bad_cloud_layout'
    missing = _cloud(_stars())
    missing.fields = [f for f in missing.fields if f.name != 'cat_x']
    assert stars_reason(missing) == 'bad_cloud_layout'

    def attitude_reason(msg: QuaternionStamped) -> str:
        return rejection_reason(
            _adapter_error(lambda: quaternion_stamped_to_numpy(msg, expected_frame_id='icrf')),
            'attitude')

    q = numpy_to_quaternion_stamped(10**9, [0.0, 0.0, 0.0, 1.0], 'icrf')
    assert quaternion_stamped_to_numpy(q, expected_frame_id='icrf')[0] == 10**9
    q.quaternion.w = math.nan
    assert attitude_reason(q) == 'non_finite_value'
    q.quaternion.w = 0.5
    assert attitude_reason(q) == 'non_unit_quaternion'
    assert attitude_reason(numpy_to_quaternion_stamped(1, [0.0, 0.0, 0.0, 1.0], 'st1')) == \
        'wrong_frame_id'


def test_sim_parameters_declared_from_the_simulator_table(
        make_harness: Callable[..., Harness]) -> None:
    assert [s.name for s in SIMULATOR_NODE_PARAMETERS] == [*TrackerSpec.param_names(),
                                                           'max_exposures']
    assert TRACKER_QOS.reliability == ReliabilityPolicy.RELIABLE and TRACKER_QOS.depth == 10
    node = make_harness(StarTrackerSim, _sim_overrides('st1')).node
    for spec in SIMULATOR_NODE_PARAMETERS:
        d = node.describe_parameter(spec.name)
        assert d.description == spec.full_description and d.read_only
        if spec.kind is float:
            assert (d.floating_point_range[0].from_value,
                    d.floating_point_range[0].to_value) == (spec.low, spec.high), spec.name
        if spec.kind is int:
            assert (d.integer_range[0].from_value,
                    d.integer_range[0].to_value) == (spec.low, spec.high), spec.name
    assert node.describe_parameter('rate_hz').description == 'exposure rate; stamps on the ' \
        'grid k * round(1e9 / rate_hz) ns [Hz]'


# -- alignment_node parameters --------------------------------------------------------------

def test_parameters_declared_from_the_core_tables(make_harness: Callable[..., Harness]) -> None:
    node = make_harness(AlignmentNode, paper_overrides()).node
    assert {s.name for s in GLOBAL_PARAMETERS if s.read_only} == {
        'reference_tracker', 'trackers', 'state_file', 'diagnostics_period_s', 'summary_period_s'}
    for spec in GLOBAL_PARAMETERS:
        d = node.describe_parameter(spec.name)
        assert d.description == spec.full_description
        assert d.read_only == spec.read_only
        if spec.kind is float and spec.low is not None:
            assert (d.floating_point_range[0].from_value,
                    d.floating_point_range[0].to_value) == (spec.low, spec.high)
    for name in ('st1', 'st2'):
        for spec in TRACKER_PARAMETERS:
            key = f'{name}.{spec.name}'
            if name == 'st1' and spec.name == 'nominal_relative_attitude':
                assert not node.has_parameter(key)
                continue
            assert node.describe_parameter(key).description == spec.full_description
    assert node.describe_parameter('st2.nominal_relative_attitude').read_only
    for spec in NODE_PARAMETERS:
        assert node.describe_parameter(spec.name).description == spec.full_description
    # the file's values made it into the engine's configuration
    assert node.cfg == AlignmentConfig.from_yaml(CONFIG / 'alignment.yaml')
    # the QoS of the inputs is overridable
    assert node.has_parameter('qos_overrides./st2/stars.subscription.depth')
    assert node.get_parameter('qos_overrides./st2/stars.subscription.depth').value == 50


@pytest.mark.parametrize('name, value, reason', [
    ('pairing', 'every', 'pairing: expected one of'),
    ('estimator', 'kalman', 'estimator: expected one of'),
    ('initial_bound_arcmin', -1.0, 'out of range'),
    ('initial_bound_arcmin', 'wide', 'initial_bound_arcmin: expected a number'),
    ('st2.noise_sigma_arcsec', 0.0, 'st2.noise_sigma_arcsec: expected > 0'),
    ('st1.noise_model', 'gaussian', 'st1.noise_model: expected one of'),
    ('max_stars_per_frame', 0, 'out of range'),
    ('st2.measurement_bound_arcsec', True, 'expected a number'),
    ('state_save_period_s', -1.0, 'out of range'),
    ('state_save_period_s', 'often', 'state_save_period_s: expected a number'),
    ('trackers', ['st3'], 'read-only'),
    ('reference_tracker', 'st2', 'read-only'),
    ('st2.nominal_relative_attitude', [0.0, 0.0, 0.0, 1.0], 'read-only'),
])
def test_invalid_values_refused_at_set_time_with_a_reason(
        make_harness: Callable[..., Harness], name: str, value: object, reason: str) -> None:
    node = make_harness(AlignmentNode, paper_overrides()).node
    before = node.get_parameter(name).value
    cfg_before = node.cfg
    result = node.set_parameters([Parameter(name, value=value)])[0]
    assert not result.successful
    assert reason in result.reason
    assert node.get_parameter(name).value == before
    assert node.cfg is cfg_before


def test_valid_change_accepted_and_applied(make_harness: Callable[..., Harness]) -> None:
    node = make_harness(AlignmentNode, paper_overrides()).node
    engine = node.engine
    # an integer literal is a valid number of arcmin
    assert node.set_parameters([Parameter('initial_bound_arcmin', value=20)])[0].successful
    assert node.cfg.initial_bound_arcmin == 20.0 and isinstance(node.cfg.initial_bound_arcmin,
                                                                float)
    assert node.engine is not engine
    assert node.set_parameters([Parameter('sync_tolerance_s', value=0.002)])[0].successful
    assert node.cfg.sync_tolerance_s == 0.002


@pytest.mark.parametrize('extra, message', [
    ({'trackers': ['st1']}, 'cannot be aligned to itself'),
    ({'pairing': 'every'}, 'pairing: expected one of'),
    ({'st2.nominal_relative_attitude': [0.0, 0.0, 0.0, 2.0]}, 'expected a unit quaternion'),
])
def test_invalid_start_up_parameters_stop_the_node(context: Context, extra: dict,
                                                   message: str) -> None:
    with pytest.raises(ValueError, match=message):
        AlignmentNode(context=context, parameter_overrides=paper_overrides(**extra))


# -- alignment_node data path, services, persistence -----------------------------------------

class Feeder:
    """Publishes exposures of the paper scenario (stamps near the node clock) to the node."""

    def __init__(self, h: Harness) -> None:
        self.h = h
        scn = load_scenario('paper')
        self.sims = {n: TrackerSimulator(scn, n) for n in ('st1', 'st2')}
        self.period_ns = scn.period_ns
        self.k = h.node.get_clock().now().nanoseconds // self.period_ns - 50

    def publish(self, tracker: str, k: int, cloud: PointCloud2 | None = None) -> None:
        exp = self.sims[tracker].exposure(k)
        self.h.publisher(QuaternionStamped, f'/{tracker}/attitude').publish(
            numpy_to_quaternion_stamped(exp.stamp_ns, exp.attitude_xyzw, 'icrf'))
        if cloud is None:
            cloud = stars_to_pointcloud2(exp.stamp_ns, tracker, exp.stars)
        self.h.publisher(PointCloud2, f'/{tracker}/stars').publish(cloud)

    def exposures(self, n: int) -> None:
        """Publish ``n`` complete exposures of both trackers and wait until all are used."""
        pair = self.h.node.engine.pairs['st2']
        target = pair.frames + n
        for _ in range(n):
            self.k += 1
            self.publish('st1', self.k)
            self.publish('st2', self.k)
            # one exposure at a time: best-effort input, no burst to lose
            self.h.spin_until(lambda: self.h.node.engine.pairs['st2'].last_stamp_ns ==
                              self.k * self.period_ns, f'exposure {self.k} to be used')
        assert self.h.node.engine.pairs['st2'].frames == target


def test_bad_cloud_counted_and_estimate_unchanged(make_harness: Callable[..., Harness]) -> None:
    h = make_harness(AlignmentNode, paper_overrides())
    node = h.node
    received: list[QuaternionStamped] = []
    h.helper.create_subscription(QuaternionStamped, '/alignment/st2/misalignment',
                                 received.append, RELIABLE_10)
    feed = Feeder(h)
    feed.exposures(4)
    h.spin_until(lambda: len(received) == 4, 'the four estimates')
    theta = node.engine.pairs['st2'].estimator.theta_rad.copy()
    shape = node.engine.pairs['st2'].estimator.shape_rad2.copy()
    assert node.pair_status('st2').level == bytes([0])  # nothing dropped so far
    counters = lambda: dict(node.engine.counters.get('st2', {}))  # noqa: E731

    # a cloud with a NaN measured vector for the next st2 exposure (its attitude is fine)
    feed.k += 1
    exp = feed.sims['st2'].exposure(feed.k)
    bad = _corrupt(stars_to_pointcloud2(exp.stamp_ns, 'st2', exp.stars), 3, 'x', math.nan)
    feed.publish('st1', feed.k)
    feed.publish('st2', feed.k, cloud=bad)
    h.spin_until(lambda: counters().get('non_finite_value') == 1, 'the bad cloud to be counted')
    # a cloud in the wrong frame and one with too many points
    feed.publish('st2', feed.k, cloud=_cloud(_stars(), frame='st3', stamp_ns=exp.stamp_ns))
    big = _stars(101)
    feed.publish('st2', feed.k, cloud=_cloud(big, stamp_ns=exp.stamp_ns))
    h.spin_until(lambda: counters().get('wrong_frame_id') == 1 and
                 counters().get('too_many_stars') == 1, 'the other bad clouds to be counted')

    pair = node.engine.pairs['st2']
    assert pair.frames == 4
    np.testing.assert_array_equal(pair.estimator.theta_rad, theta)
    np.testing.assert_array_equal(pair.estimator.shape_rad2, shape)
    for _ in range(5):
        h.executor.spin_once(timeout_sec=0.05)
    assert len(received) == 4  # nothing published for the refused exposure

    status = node.pair_status('st2')
    values = {kv.key: kv.value for kv in status.values}
    assert status.level == bytes([1])  # WARN: dropped since the last report
    assert values['drops.non_finite_value'] == '1'
    assert values['drops.wrong_frame_id'] == '1'
    assert values['drops.too_many_stars'] == '1'
    assert values['frames'] == '4'
    # the next exposure completes; the half-received one before it is dropped then
    feed.exposures(1)
    values = {kv.key: kv.value for kv in node.pair_status('st2').values}
    assert values['drops.incomplete_exposure'] == '1'
    assert values['reference_drops.unmatched_exposure'] == '1'
    # nothing new dropped since that report: OK
    feed.exposures(1)
    status = node.pair_status('st2')
    assert status.level == bytes([0]), status.message
    assert status.name == 'st1-st2' and isinstance(status.values[0], KeyValue)


def _keep(store: dict[int, object], msg: object, info: dict) -> None:
    store[info['publication_sequence_number']] = msg


def test_fused_attitude_published_by_the_contract(make_harness: Callable[..., Harness]) -> None:
    """``/alignment/attitude`` (frame icrf, the reference exposure's stamp) and
    ``/alignment/attitude_covariance`` (the ellipsoid's layout), one pair per exposure, paired
    by publication sequence number, equal to an EngineFeed run on the same messages."""
    h = make_harness(AlignmentNode, paper_overrides())
    attitude: dict[int, QuaternionStamped] = {}
    covariance: dict[int, Float64MultiArray] = {}
    h.helper.create_subscription(QuaternionStamped, '/alignment/attitude',
                                 partial(_keep, attitude), RELIABLE_10)
    h.helper.create_subscription(Float64MultiArray, '/alignment/attitude_covariance',
                                 partial(_keep, covariance), RELIABLE_10)
    feed = Feeder(h)
    first = feed.k + 1
    feed.exposures(3)
    h.spin_until(lambda: len(attitude) == len(covariance) == 3, 'three fused attitudes')

    offline = EngineFeed(AlignmentEngine(h.node.cfg))
    expected = []
    for k in range(first, first + 3):
        for t in ('st1', 'st2'):
            exp = feed.sims[t].exposure(k)
            offline.attitude(t, numpy_to_quaternion_stamped(exp.stamp_ns, exp.attitude_xyzw,
                                                            'icrf'))
            expected += offline.stars(t, stars_to_pointcloud2(exp.stamp_ns, t, exp.stars)
                                      ).attitudes
    assert len(expected) == 3
    assert sorted(attitude) == sorted(covariance)
    for seq, fused, k in zip(sorted(attitude), expected, range(first, first + 3), strict=True):
        msg = attitude[seq]
        assert msg.header.frame_id == 'icrf'
        stamp_ns, q = quaternion_stamped_to_numpy(msg, expected_frame_id='icrf')
        assert stamp_ns == fused.stamp_ns == feed.sims['st1'].exposure(k).stamp_ns
        assert q.tolist() == fused.q_ref_in_icrf_xyzw.tolist()
        cov = covariance[seq]
        assert [(d.label, d.size, d.stride) for d in cov.layout.dim] == [
            ('rows', 3, 9), ('cols', 3, 3)]
        assert cov.layout.data_offset == 0
        assert list(cov.data) == fused.covariance_rad2.ravel().tolist()
        assert attitude_covariance_to_numpy(cov).tobytes() == fused.covariance_rad2.tobytes()
    # the same QoS as the other estimates (the graph does not report the depth)
    for topic in ('/alignment/attitude', '/alignment/attitude_covariance'):
        (info,) = h.helper.get_publishers_info_by_topic(topic)
        assert info.qos_profile.reliability == ReliabilityPolicy.RELIABLE
    assert [pub.qos_profile for pub in h.node._attitude_outputs] == [OUTPUT_QOS, OUTPUT_QOS]
    assert OUTPUT_QOS.depth == 10


def test_feasible_set_and_markers_published_with_each_update(
        make_harness: Callable[..., Harness]) -> None:
    """Contract v2: ``/alignment/st2/feasible_set`` (the update's vertices, x y z float64, frame
    st1, the exposure's stamp) and ``/alignment/st2/markers`` (ids 0 ellipsoid, 1 hull,
    2 estimate; namespace st2, frame st1; 1 m per arcsec) with every misalignment update,
    equal to what an EngineFeed run computes from the same messages."""
    h = make_harness(AlignmentNode, paper_overrides())
    clouds: dict[int, PointCloud2] = {}
    markers: dict[int, MarkerArray] = {}
    misalignments: dict[int, QuaternionStamped] = {}
    h.helper.create_subscription(PointCloud2, '/alignment/st2/feasible_set',
                                 partial(_keep, clouds), RELIABLE_10)
    h.helper.create_subscription(MarkerArray, '/alignment/st2/markers',
                                 partial(_keep, markers), RELIABLE_10)
    h.helper.create_subscription(QuaternionStamped, '/alignment/st2/misalignment',
                                 partial(_keep, misalignments), RELIABLE_10)
    feed = Feeder(h)
    first = feed.k + 1
    feed.exposures(2)
    h.spin_until(lambda: len(clouds) == len(markers) == len(misalignments) == 2,
                 'two feasible sets and marker arrays')
    offline = EngineFeed(AlignmentEngine(h.node.cfg))
    updates = []
    for k in range(first, first + 2):
        for t in ('st1', 'st2'):
            exp = feed.sims[t].exposure(k)
            offline.attitude(t, numpy_to_quaternion_stamped(exp.stamp_ns, exp.attitude_xyzw,
                                                            'icrf'))
            updates += offline.stars(t, stars_to_pointcloud2(exp.stamp_ns, t, exp.stars)).updates
    assert sorted(clouds) == sorted(markers) == sorted(misalignments)
    for seq, update in zip(sorted(clouds), updates, strict=True):
        stamp_ns, vertices = feasible_set_to_numpy(clouds[seq], expected_frame_id='st1')
        assert stamp_ns == update.stamp_ns
        assert vertices.shape[0] >= 4
        assert vertices.tobytes() == update.feasible_set_vertices_rad.tobytes()
        drawn = marker_array_to_numpy(markers[seq])
        assert drawn['ns'] == 'st2' and drawn['frame_id'] == 'st1'
        np.testing.assert_array_equal(drawn['center_m'],
                                      update.misalignment_rotvec_rad * ARCSEC_PER_RAD)
        assert drawn['hull_triangles_m'].shape[0] >= 4
        # every vertex (arcsec = m) is a corner of the drawn hull
        corners = drawn['hull_triangles_m'].reshape(-1, 3)
        assert np.isin(np.round(vertices * ARCSEC_PER_RAD, 9), np.round(corners, 9)).all()


def test_markers_built_only_while_subscribed_and_checked_always(
        make_harness: Callable[..., Harness]) -> None:
    """No subscriber on ``/alignment/st2/markers``: no hull is computed (nothing is built) and
    the other four outputs are published; with one, the markers come with every update. Their
    inputs are checked in both cases: geometry the adapters refuse (a zero axis, from a P the
    ellipsoid's SPD check accepts) refuses the whole update, counted ``invalid_output``,
    whoever listens."""
    h = make_harness(AlignmentNode, paper_overrides())
    node = h.node
    misalignments: dict[int, QuaternionStamped] = {}
    h.helper.create_subscription(QuaternionStamped, '/alignment/st2/misalignment',
                                 partial(_keep, misalignments), RELIABLE_10)
    feed = Feeder(h)
    feed.exposures(2)
    h.spin_until(lambda: len(misalignments) == 2, 'two misalignment updates')
    assert node.count_subscribers('/alignment/st2/markers') == 0
    assert node._hulls == {}  # no hull computed, no markers built
    assert node._pairs['st2'].published == 2

    markers: dict[int, MarkerArray] = {}
    h.helper.create_subscription(MarkerArray, '/alignment/st2/markers',
                                 partial(_keep, markers), RELIABLE_10)
    h.spin_until(lambda: node._outputs['st2'][4].get_subscription_count() == 1,
                 'the markers subscriber')
    feed.exposures(2)
    h.spin_until(lambda: len(markers) == 2 and len(misalignments) == 4, 'two marker arrays')
    assert set(node._hulls) == {'st2'}

    # a near-singular P (condition 1e17): the SPD check (Cholesky) accepts it, eigh finds a
    # negative eigenvalue, hence a zero axis the markers' check refuses
    last = node._pairs['st2'].last_update
    assert last is not None
    rng = np.random.default_rng(1)  # test_output_fastpaths._spd(1, -8.0, 17.0)
    rot = rotvec_to_matrix(rng.normal(size=3))
    lam = np.array([1e-8, 1e-8 * 10.0 ** (-17.0 * rng.uniform()), 1e-25])
    update = dataclasses.replace(last, ellipsoid_rad2=(rot * lam) @ rot.T)
    check_spd_matrix(update.ellipsoid_rad2)          # passes the ellipsoid's own check
    assert not node._publish_update(update)  # subscribed
    h.helper.destroy_subscription(next(s for s in h.helper.subscriptions
                                       if s.topic_name == '/alignment/st2/markers'))
    h.spin_until(lambda: node._outputs['st2'][4].get_subscription_count() == 0,
                 'the markers subscriber gone')
    assert not node._publish_update(update)  # not subscribed: refused all the same
    assert node.engine.counters['st2']['invalid_output'] == 2
    assert node._pairs['st2'].published == 4


def test_non_finite_fused_attitude_not_published_and_counted(
        make_harness: Callable[..., Harness]) -> None:
    h = make_harness(AlignmentNode, paper_overrides())
    node = h.node
    received: dict[int, QuaternionStamped] = {}
    h.helper.create_subscription(QuaternionStamped, '/alignment/attitude',
                                 partial(_keep, received), RELIABLE_10)
    h.spin_until(lambda: node.count_subscribers('/alignment/attitude') == 1, 'the subscriber')
    good = FusedAttitude(10**9, 'st1', np.array([0.0, 0.0, 0.0, 1.0]), 1e-10 * np.eye(3),
                         {'st1': 3}, {'st1': 0})
    bad_q = FusedAttitude(10**9, 'st1', np.array([0.0, math.nan, 0.0, 1.0]),
                          1e-10 * np.eye(3), {'st1': 3}, {'st1': 0})
    bad_c = FusedAttitude(10**9, 'st1', np.array([0.0, 0.0, 0.0, 1.0]),
                          np.diag([1e-10, math.inf, 1e-10]), {'st1': 3}, {'st1': 0})
    not_spd = FusedAttitude(10**9, 'st1', np.array([0.0, 0.0, 0.0, 1.0]),
                            np.diag([1e-10, -1e-10, 1e-10]), {'st1': 3}, {'st1': 0})
    assert not node._publish_attitude(bad_q)
    assert not node._publish_attitude(bad_c)
    assert not node._publish_attitude(not_spd)
    assert dict(node.engine.counters['st1']) == {'non_finite_output': 2, 'invalid_output': 1}
    assert node._publish_attitude(good)
    h.spin_until(lambda: len(received) == 1, 'the good one')
    for _ in range(5):
        h.executor.spin_once(timeout_sec=0.05)
    assert len(received) == 1


def test_no_fused_attitude_when_switched_off(make_harness: Callable[..., Harness]) -> None:
    h = make_harness(AlignmentNode, paper_overrides(fused_attitude=False))
    received: list[QuaternionStamped] = []
    misalignment: list[QuaternionStamped] = []
    h.helper.create_subscription(QuaternionStamped, '/alignment/attitude', received.append,
                                 RELIABLE_10)
    h.helper.create_subscription(QuaternionStamped, '/alignment/st2/misalignment',
                                 misalignment.append, RELIABLE_10)
    Feeder(h).exposures(2)
    h.spin_until(lambda: len(misalignment) == 2, 'the two estimates')
    for _ in range(5):
        h.executor.spin_once(timeout_sec=0.05)
    assert received == []


def test_reset_and_save_services(make_harness: Callable[..., Harness], tmp_path: Path) -> None:
    state_file = tmp_path / 'state' / 'align.json'
    h = make_harness(AlignmentNode, paper_overrides(state_file=str(state_file),
                                                    state_save_period_s=3600.0))
    node = h.node
    Feeder(h).exposures(3)
    # saving is due right after the first update, then not again within the hour
    assert state_file.exists()
    assert load_state_file(state_file)['pairs']['st2']['frames'] == 1

    saved = h.call('/alignment_node/save')
    assert saved.success, saved.message
    assert str(state_file) in saved.message
    state = load_state_file(state_file)
    assert state['pairs']['st2']['frames'] == 3
    fresh = AlignmentEngine(node.cfg)
    fresh.load_state_dict(state)
    np.testing.assert_array_equal(fresh.pairs['st2'].estimator.theta_rad,
                                  node.engine.pairs['st2'].estimator.theta_rad)

    reset = h.call('/alignment_node/reset')
    assert reset.success and 'q_nom' in reset.message
    assert node.engine.pairs['st2'].frames == 0
    np.testing.assert_array_equal(node.engine.pairs['st2'].estimator.theta_rad, np.zeros(3))
    assert load_state_file(state_file)['pairs']['st2']['frames'] == 0


def test_parameter_change_carries_or_restarts_the_estimate(
        make_harness: Callable[..., Harness]) -> None:
    h = make_harness(AlignmentNode, paper_overrides())
    node = h.node
    feed = Feeder(h)
    feed.exposures(2)
    theta = node.engine.pairs['st2'].estimator.theta_rad.copy()
    node.engine.reject('st2', 'bad_cloud_layout')
    # sync tolerance: not part of the state's fingerprint, the estimate is carried over
    assert node.set_parameters([Parameter('sync_tolerance_s', value=0.002)])[0].successful
    np.testing.assert_array_equal(node.engine.pairs['st2'].estimator.theta_rad, theta)
    assert node.engine.pairs['st2'].frames == 2
    # another measurement bound: the state no longer fits, every pair restarts from q_nom
    assert node.set_parameters([Parameter('st2.measurement_bound_arcsec', value=4)])[0].successful
    assert node.cfg.tracker('st2').measurement_bound_arcsec == 4.0
    assert node.engine.pairs['st2'].frames == 0
    # the drop counters survive both rebuilds, and estimation goes on
    assert node.engine.counters['st2']['bad_cloud_layout'] == 1
    feed.exposures(1)
    assert node.engine.pairs['st2'].frames == 1


def test_save_service_fails_without_state_file(make_harness: Callable[..., Harness]) -> None:
    h = make_harness(AlignmentNode, paper_overrides())
    response = h.call('/alignment_node/save')
    assert not response.success
    assert 'state_file is empty' in response.message


def test_corrupt_state_file_ignored_and_reported(make_harness: Callable[..., Harness],
                                                 tmp_path: Path) -> None:
    state_file = tmp_path / 'align.json'
    state_file.write_text('{"format": "startracker_align.state", "vers', encoding='utf-8')
    node = make_harness(AlignmentNode, paper_overrides(state_file=str(state_file))).node
    assert node.engine.pairs['st2'].frames == 0
    status = node.pair_status('st2')
    values = {kv.key: kv.value for kv in status.values}
    assert values['state'].startswith('ignored (') and 'corrupt JSON' in values['state']
    assert status.level == bytes([1]) and 'state file' in status.message


def test_state_file_of_another_configuration_ignored(make_harness: Callable[..., Harness],
                                                     tmp_path: Path) -> None:
    other = AlignmentEngine(AlignmentConfig.from_params({'trackers': ['st2'],
                                                         'estimator': 'gls'}))
    state_file = tmp_path / 'align.json'
    state_file.write_text(json.dumps(other.state_dict()), encoding='utf-8')
    node = make_harness(AlignmentNode, paper_overrides(state_file=str(state_file))).node
    values = {kv.key: kv.value for kv in node.pair_status('st2').values}
    assert 'other trackers/estimator' in values['state']


# -- star_tracker_sim -----------------------------------------------------------------------

def _sim_overrides(name: str, **extra: object) -> list[Parameter]:
    params = tracker_params_from_ros_yaml(CONFIG / f'{name}.yaml')[0]
    params.update(extra)
    return [Parameter(k, value=v) for k, v in params.items()]


def test_sim_publishes_exposures_on_the_grid(make_harness: Callable[..., Harness]) -> None:
    h = make_harness(StarTrackerSim, _sim_overrides('st2', rate_hz=50, max_exposures=6))
    sim = h.node
    assert sim.spec == TrackerSpec.from_params(tracker_params_from_ros_yaml(
        CONFIG / 'st2.yaml')[0] | {'rate_hz': 50.0})
    attitudes: list[QuaternionStamped] = []
    clouds: list[PointCloud2] = []
    h.helper.create_subscription(QuaternionStamped, '/st2/attitude', attitudes.append,
                                 RELIABLE_10)
    h.helper.create_subscription(PointCloud2, '/st2/stars', clouds.append, RELIABLE_10)
    h.spin_until(lambda: sim.published >= 6 and len(clouds) >= 6 and len(attitudes) >= 6,
                 'six exposures')
    for _ in range(10):  # max_exposures: nothing after the sixth
        h.executor.spin_once(timeout_sec=0.05)
    assert sim.published == 6 and len(clouds) == len(attitudes) == 6
    reference = TrackerSimulator(sim.spec)
    ks = []
    for att, cloud in zip(attitudes, clouds):
        stamp_ns, q = quaternion_stamped_to_numpy(att, expected_frame_id='icrf')
        assert star_cloud_stamp_ns(cloud, expected_frame_id='st2') == stamp_ns
        assert stamp_ns % reference.period_ns == 0
        k = stamp_ns // reference.period_ns
        ks.append(k)
        expected = reference.exposure(k)
        np.testing.assert_array_equal(q, expected.attitude_xyzw)
        np.testing.assert_array_equal(pointcloud2_to_stars(cloud).measured_unit,
                                      expected.stars.measured_unit)
    assert all(b > a for a, b in zip(ks, ks[1:]))


def test_sim_never_repeats_an_index(make_harness: Callable[..., Harness]) -> None:
    sim = make_harness(StarTrackerSim, _sim_overrides('st1', start_index=5)).node
    period = sim.simulator.period_ns
    assert sim.due_index(0) is None            # clock not started
    assert sim.due_index(4 * period + 1) is None  # below start_index
    k = sim.due_index(7 * period + 3)
    assert k == 7
    sim.publish_exposure(k)
    assert sim.due_index(7 * period + period - 1) is None  # same k again: skipped
    assert sim.due_index(9 * period) == 9                  # k = 8 missed: skipped


def test_sim_refuses_missing_name_and_bad_values(context: Context) -> None:
    with pytest.raises(ValueError, match='tracker_name'):
        StarTrackerSim(context=context, parameter_overrides=[])
    with pytest.raises(ValueError, match='rate_hz'):
        StarTrackerSim(context=context, parameter_overrides=_sim_overrides('st1', rate_hz=-5.0))


def test_sim_stars_field_layout(make_harness: Callable[..., Harness]) -> None:
    """The published cloud follows the contract's layout (docs/interfaces.md)."""
    h = make_harness(StarTrackerSim, _sim_overrides('st1', max_exposures=1))
    clouds: list[PointCloud2] = []
    h.helper.create_subscription(PointCloud2, '/st1/stars', clouds.append, RELIABLE_10)
    h.spin_until(lambda: clouds, 'a cloud')
    c = clouds[0]
    assert (c.header.frame_id, c.height, c.width, c.point_step, c.is_dense,
            c.is_bigendian) == ('st1', 1, 5, 56, True, False)
    assert [(f.name, f.offset, f.datatype) for f in c.fields] == [
        ('x', 0, PointField.FLOAT64), ('y', 8, PointField.FLOAT64),
        ('z', 16, PointField.FLOAT64), ('cat_x', 24, PointField.FLOAT64),
        ('cat_y', 32, PointField.FLOAT64), ('cat_z', 40, PointField.FLOAT64),
        ('star_id', 48, PointField.UINT32), ('magnitude', 52, PointField.FLOAT32)]
