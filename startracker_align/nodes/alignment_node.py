"""``alignment_node``: live misalignment estimation between a reference tracker and N others.

Usage::

    ros2 run startracker_align alignment_node --ros-args \\
        --params-file config/alignment.yaml [-p state_file:=/var/lib/st_align/state.json]

A thin shell around :class:`~startracker_align.core.engine.AlignmentEngine`: every message goes
through :class:`startracker_align.feed.EngineFeed` -- the same adapters, checks and drop
reasons as the offline ``startracker-align process`` -- with the node-clock receive time, and
whatever the engine returns is published. No estimation happens here.

Inputs, per tracker ``<name>`` of ``reference_tracker`` and ``trackers``: ``/<name>/attitude``
(``QuaternionStamped``, frame ``icrf``) and ``/<name>/stars`` (``PointCloud2``, frame
``<name>``, at most ``max_stars_per_frame`` points). QoS :data:`INPUT_QOS`: the policies of
``qos_profile_sensor_data`` (best effort, volatile) with depth 50 -- five seconds of exposures
at 10 Hz, so a burst or a short stall of this node loses nothing -- overridable per topic with
the ``qos_overrides./<name>/<topic>.subscription.{reliability,history,depth}`` parameters
(``QoSOverridingOptions.with_default_policies()``). A message the adapters refuse is counted in
the engine's drop counters under a short reason (:func:`rejection_reason`, re-exported from
:mod:`startracker_align.feed`) and logged (WARN, throttled); it leaves the estimate
unchanged. The subscriptions are raw (``raw=True``): a callback gets the serialized bytes, which
the feed reads in one step (``msg_adapters.wire``: the adapter's values when every check
provably passes) or deserializes with rclpy and hands to the per-message adapter (anything the
one-step reader does not prove valid): the same outcome as for the rclpy message, without
building one. Bytes rclpy cannot deserialize as the topic's type (which the middleware would
have discarded silently before a typed callback) are counted as ``undecodable_message``. Any
other exception raised while a message is processed is a bug: the message is counted as
``internal_error``, the traceback logged (ERROR, throttled), and the node carries on.

Silent trackers. The node notes the node-clock arrival of every tracker message. A tracker with
no message for longer than ``tracker_timeout_s`` is reported silent: a WARN line once, and WARN
in the diagnostics of every pair it belongs to (the reference: all pairs) for as long as it
stays silent; the other pairs go on updating. When it is back, the length of the silence is
logged and counted (``silent_gaps``, ``last_silent_gap_s``), and the pair's first update after
it counts as an update gap (``update_gaps``, ``last_update_gap_s``, stamp time) -- the engine
takes the new stamps as they come (exposures that lost their partner meanwhile are dropped and
counted as ``unmatched_exposure``).

Outputs (docs/interfaces.md), per aligned tracker, QoS :data:`OUTPUT_QOS` (RELIABLE, depth 10):
``/alignment/<name>/relative_attitude`` and ``/alignment/<name>/misalignment``
(``QuaternionStamped``, frame ``<ref>``), ``/alignment/<name>/ellipsoid`` (``Float64MultiArray``,
P 3 x 3 row-major, rad²), ``/alignment/<name>/feasible_set`` (``PointCloud2`` of the exact
feasible set's vertices, x y z float64 rad, frame ``<ref>``; empty for a point estimator) and
``/alignment/<name>/markers`` (``MarkerArray``: ellipsoid, hull, estimate at 1 m per arcsec,
``core/markers.py``). The five outputs of one update are published together, back to back, all
but the ellipsoid stamped with the stamp of the exposure used. The ellipsoid has no header:
each of the first four publishers publishes nothing but these updates, so the outputs of one
update carry equal publication sequence numbers (rmw message info), which is how a subscriber
pairs an ellipsoid with its stamp. The markers (the costly one: a hull of some 600 points) are
built and published only while ``/alignment/<name>/markers`` has a subscriber (a viewer or a
recorder; nobody else could receive them): pair them by their stamp, their sequence numbers
count only the updates published while someone listened. An update whose outputs are not
finite (or that the adapters refuse, markers included, listened to or not) is not published at
all and is counted (``non_finite_output`` / ``invalid_output``). The fused attitude of an
exposure (``fused_attitude`` on), same QoS: ``/alignment/attitude`` (``QuaternionStamped``,
frame ``icrf``, orientation of ``<ref>``, stamped with the reference exposure) and
``/alignment/attitude_covariance``
(``Float64MultiArray``, C 3 x 3 row-major, rad², the ellipsoid's layout; paired with its
attitude by publication sequence number, as the ellipsoid), published back to back in the same
callback right after the pair outputs of that exposure, every one (``publish_rate_limit_hz`` is
per aligned tracker and does not apply), exactly the rows of ``process --attitude``; a
non-finite (or refused) one is not published and is counted under the reference tracker.
Every output but the diagnostics is published as its serialized CDR bytes, written straight
from the numpy arrays by the adapters' ``*_cdr`` twins (``quaternion_stamped_cdr``,
``ellipsoid_cdr``, ``feasible_set_cdr``, ``attitude_covariance_cdr``, ``marker_array_cdr``):
the same checks as the rclpy-message builders and the bytes ``serialize_message`` gives for
their messages (zeros in the alignment padding), without an rclpy message object per output
(about 10-30 µs each to build and convert).
``/diagnostics`` (``DiagnosticArray``, every ``diagnostics_period_s``): one status per pair,
named ``<ref>-<name>``, see :meth:`AlignmentNode.pair_status`.

Parameters: the core's table (:data:`~startracker_align.core.config.GLOBAL_PARAMETERS`, and
:data:`~startracker_align.core.config.TRACKER_PARAMETERS` as ``<name>.<param>`` for the reference
and every aligned tracker; units, ranges, read-only: ``alignment_node --help`` or
``docs/parameters.md``), including the node's own scheduling rows (:data:`NODE_PARAMETERS`). At
start-up every override (params file, ``-p``) goes through ``AlignmentConfig.from_params``, the
same check as offline: an unknown name (other than ROS's own, ``use_sim_time``,
``qos_overrides.*``, ...) or an invalid value stops the node with one FATAL line naming it (with
the nearest known name) and exit code 2. The read-only rows need a restart. Every other
parameter may be set at run time: the merged parameter set is validated by
``AlignmentConfig.from_params`` before it is accepted (a refusal carries that reason), and an
accepted change of an estimation parameter rebuilds the engine, carrying the estimate over when
the state still fits the new configuration (``AlignmentEngine.load_state_dict``) and otherwise
restarting from q_nom with a WARN saying why.

Operator feedback (console). At start-up INFO ``waiting for st1, st2``, then INFO when each
tracker is first heard. WARN only when a tracker that was heard is silent for longer than
``tracker_timeout_s``, or a tracker is not heard at all within ``startup_grace_s`` of start-up.
Every ``summary_period_s`` (0 = off) one INFO line per pair: exposures, star pairs used and
rejected, θ̂ in arcsec, the largest semi-axis of the ellipsoid in arcsec and whether the last
update was consistent. Timers and logs belong to the node: nothing is logged after it is
destroyed.

Services (``std_srvs/srv/Trigger``): ``~/reset`` -- every pair back to q_nom and the initial
ball (and the state file rewritten); ``~/save`` -- write the state file now (fails with a message
when ``state_file`` is empty or the write fails).

Persistence (``state_file`` non-empty): the state is loaded at start-up (a missing file means a
first start; a corrupt or mismatched one is ignored with a WARN and reported in the
diagnostics, and estimation starts from q_nom; a loaded one is echoed in the diagnostics as
``state_loaded.*``), saved atomically after updates at most every ``state_save_period_s``, and
saved on shutdown (SIGINT or SIGTERM, any number of them: ``nodes/_main.py``). After a hard
kill (SIGKILL, power loss) the node resumes from the last save: at most
``state_save_period_s`` of updates are lost, never the file itself.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
import math
import os
import sys
import traceback
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import QuaternionStamped
import numpy as np
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.serialization import deserialize_message
from rcl_interfaces.msg import SetParametersResult
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from startracker_align.core import kernels
from startracker_align.core.attitude import FusedAttitude
from startracker_align.core.config import (GLOBAL_PARAMETERS, NODE_ONLY_PARAMETERS,
                                           TRACKER_PARAMETERS, AlignmentConfig)
from startracker_align.core.parameters import ParameterSpec, parameters_text
from startracker_align.core.polytope import preload_rare_paths
from startracker_align.core.engine import (AlignmentEngine, PairUpdate, StateError,
                                           load_state_file, save_state_file)
from startracker_align.core.markers import (ESTIMATE_DIAMETER_ARCSEC, ellipsoid_marker_geometry,
                                            hull_triangles_arcsec)
from startracker_align.core.reasons import DropReason
from startracker_align.core.rotations import ARCSEC_PER_RAD
from msg_adapters import (AdapterError, attitude_covariance_cdr, ellipsoid_cdr,
                          feasible_set_cdr, make_diagnostic_array, numpy_to_diagnostic_status,
                          quaternion_stamped_cdr)
from msg_adapters._common import as_str, check_header
from msg_adapters.ellipsoid import plainly_spd
from msg_adapters.markers import check_marker_inputs, marker_array_cdr
from msg_adapters.diagnostics import OK, WARN
from startracker_align.nodes._main import run_node
from startracker_align.nodes._ros_params import (declare_spec, merged_values, read_parameter,
                                                 take_overrides, wants_help)
from startracker_align.feed import ATTITUDE_FRAME_ID, EngineFeed, FeedOutput, rejection_reason

__all__ = ['ATTITUDE_OUTPUTS', 'AlignmentNode', 'INPUT_QOS', 'NODE_PARAMETERS', 'OUTPUT_QOS',
           'PAIR_OUTPUTS', 'main', 'rejection_reason']

NODE_NAME = 'alignment_node'
READY_MESSAGE = 'alignment_node ready'

#: Subscription QoS of the tracker topics (see the module docstring).
INPUT_QOS = QoSProfile(
    reliability=qos_profile_sensor_data.reliability,
    durability=qos_profile_sensor_data.durability,
    history=HistoryPolicy.KEEP_LAST,
    depth=50,
)

#: Publisher QoS of the estimates: reliable, the last 10 kept for slow readers.
OUTPUT_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
)

#: The outputs of each aligned tracker ``<name>``, published together in this order
#: (``/alignment/<name>/<topic>``; docs/interfaces.md), each with :data:`OUTPUT_QOS`.
PAIR_OUTPUTS: tuple[tuple[str, type], ...] = (
    ('relative_attitude', QuaternionStamped),
    ('misalignment', QuaternionStamped),
    ('ellipsoid', Float64MultiArray),
    ('feasible_set', PointCloud2),
    ('markers', MarkerArray),
)
#: The fused attitude's two outputs (``fused_attitude`` on), published together in this order.
ATTITUDE_OUTPUTS: tuple[tuple[str, type], ...] = (
    ('/alignment/attitude', QuaternionStamped),
    ('/alignment/attitude_covariance', Float64MultiArray),
)

#: The rows of the core's table that schedule this node (the offline tools ignore them).
NODE_PARAMETERS: tuple[ParameterSpec, ...] = tuple(
    s for s in GLOBAL_PARAMETERS if s.name in NODE_ONLY_PARAMETERS)

#: Minimum time between two repeated WARN/ERROR lines of one kind from a callback, s.
LOG_THROTTLE_S = 5.0

#: The hull stand-in of a markers check without building them (``_markers``).
_NO_TRIANGLES = np.zeros((0, 3, 3))
#: :func:`_all_finite` tests arrays of at most this many values value by value, in plain
#: floats (measured: 0.4 µs against 1.2 for ``np.isfinite(a).all()`` at 4 values).
_PLAIN_FINITE_MAX_SIZE = 16
_F64 = np.dtype(np.float64)


def _all_finite(arrays: tuple[Any, ...]) -> bool:
    """``all(np.isfinite(a).all() for a in arrays)``, the same verdict, cheaper (about 2 µs
    against 5 for an update's five arrays).

    A float64 array of up to :data:`_PLAIN_FINITE_MAX_SIZE` values: ``math.isfinite`` of each
    of its ``tolist()`` values (Python floats are the same IEEE doubles): the same test. A
    larger one: ``x · x`` (numpy's dot: any order of summation, fused or not) is a sum of
    non-negative squares, so a NaN value makes it NaN and an infinite one infinite or NaN,
    never finite: a finite ``x · x`` proves every value finite; otherwise (also a finite but
    overflowing array) numpy's test decides. Anything but a float64 ndarray: numpy's test.
    """
    isfinite = math.isfinite
    for a in arrays:
        if type(a) is np.ndarray and a.dtype == _F64:
            if a.size <= _PLAIN_FINITE_MAX_SIZE:
                if not all(map(isfinite, a.ravel().tolist())):
                    return False
                continue
            x = a.ravel()
            if isfinite(x.dot(x)):
                continue
        if not np.isfinite(a).all():
            return False
    return True


#: :func:`_marker_geometry_plainly_valid`'s bound on ``|θ_i|``, rad: ``θ_i ARCSEC_PER_RAD`` is
#: finite below it.
_PLAIN_THETA_MAX_RAD = 1e300


def _marker_geometry_plainly_valid(theta_rad: np.ndarray, p_rad2: np.ndarray) -> bool:
    """True only when the outputs of :func:`core.markers.ellipsoid_marker_geometry` for the
    ``(3,)`` ``theta_rad`` and the ``(3, 3)`` ``p_rad2`` certainly pass what
    :func:`check_marker_inputs` checks of them (centre finite, orientation unit within the
    contract's 1e-6, axis lengths finite and > 0); False = not known (compute and check them).

    Proof. ``|θ_i| <= 1e300`` (a NaN fails it): the centre ``θ ARCSEC_PER_RAD`` (< 2.1e305) is
    finite. :func:`plainly_spd` accepted the lower triangle ``S`` of ``P``, which is what
    ``np.linalg.eigh`` reads (``UPLO='L'``): ``S`` is positive definite with ``λ_min(S) >=
    3.7e-9 tr S`` and entries within [1e-100, 1e100]. LAPACK's symmetric eigensolver
    (``syevd``) is backward stable, its eigenvalues within ``p(n) u ‖S‖₂ <= p(n) u tr S`` of
    the exact ones and its eigenvectors orthonormal to ``p(n) u`` (LAPACK Users' Guide,
    §4.7; ``p(n)`` a modest function of n: a few units for n = 3), and its iteration on a
    3 x 3 (QL/QR with Wilkinson's shift) converges. So the computed ``λ_min >= (3.7e-9 − p(3)
    u) tr S > 0`` unless ``p(3) > 3e7``: the lengths ``2 √λ ARCSEC_PER_RAD`` are finite and
    > 0. ``V`` orthonormal to ``ε = p(3) u`` and its last column flipped when ``det V < 0``
    (``|det V| = 1 ± O(ε)``: never near 0, the sign certain) is a rotation to ``O(ε)``;
    Shepperd's choice in ``matrix_to_quat`` takes the largest of ``4x², 4y², 4z², 4w²`` (sum
    4 for a rotation), so the square root it takes is of a number >= 1 − O(ε): the
    quaternion is finite and of norm about 1 before ``matrix_to_quat`` divides it by its
    norm, after which the norm is 1 within a few u, far inside 1e-6.
    """
    if not (type(theta_rad) is np.ndarray and theta_rad.dtype == np.float64
            and theta_rad.shape == (3,) and type(p_rad2) is np.ndarray
            and p_rad2.dtype == np.float64 and p_rad2.shape == (3, 3)):
        return False
    x, y, z = theta_rad.tolist()
    bound = _PLAIN_THETA_MAX_RAD
    if not (abs(x) <= bound and abs(y) <= bound and abs(z) <= bound):
        return False
    return plainly_spd(p_rad2.ravel().tolist())


class UndecodableMessage(Exception):
    """rclpy cannot deserialize the bytes of a raw subscription as the topic's type."""


def _deserializer(msg_type: Any) -> Callable[[bytes], Any]:
    """``deserialize(raw) -> msg_type`` message for the feed's fallback; any failure of
    rclpy's deserialization (``RMWError`` for truncated or mis-encapsulated bytes) raises
    :class:`UndecodableMessage`."""
    def deserialize(raw: bytes) -> Any:
        try:
            return deserialize_message(bytes(raw), msg_type)
        except Exception as exc:  # noqa: BLE001 - rclpy's errors are RuntimeError subclasses
            raise UndecodableMessage(f'{type(exc).__name__}: {exc}') from None
    return deserialize


#: The fallback deserializer of each tracker topic kind (``EngineFeed.*_cdr``).
_DESERIALIZERS = {'attitude': _deserializer(QuaternionStamped),
                  'stars': _deserializer(PointCloud2)}


def _warm_up_linalg() -> None:
    """Call once, on a 3 x 3 matrix, the numpy LAPACK routines an update uses (solve, eigh,
    eigvalsh, cholesky, det), before the node says it is ready.

    Why: their first call in a process initialises LAPACK (thread pools, dispatch), which
    measured 8-14 ms on the first exposure after start (13-19 ms instead of ~5 ms with three
    trackers) -- longer than the 10 ms period at 100 Hz. Results are discarded; nothing of the
    estimation changes.
    """
    a = np.diag([2.0, 3.0, 4.0])
    np.linalg.solve(a, np.ones(3))
    np.linalg.solve(a, np.ones((3, 2)))
    np.linalg.eigh(a)
    np.linalg.eigvalsh(a)
    np.linalg.cholesky(a)
    np.linalg.det(a)


def help_text() -> str:
    """``alignment_node --help``: usage and the parameter table (units, ranges, read-only)."""
    return '\n'.join([
        'usage: ros2 run startracker_align alignment_node --ros-args '
        '[--params-file FILE] [-p NAME:=VALUE ...]',
        '',
        'Live misalignment estimation of star trackers (docs/interfaces.md). Parameters',
        '(unknown names and invalid values stop the node, exit code 2):',
        '',
        parameters_text(GLOBAL_PARAMETERS),
        '',
        'Per tracker <name> (the reference and every aligned tracker):',
        '',
        parameters_text(TRACKER_PARAMETERS, '<name>.'),
        '',
        "ROS's own parameters (use_sim_time, qos_overrides./<name>/<topic>.subscription.*, "
        '...) are accepted.',
    ])


@dataclass
class _PairStatus:
    """Shell-side bookkeeping of one pair, for publishing and diagnostics."""

    last_update: PairUpdate | None = None
    last_published_stamp_ns: int | None = None
    published: int = 0
    inconsistent_since_report: int = 0
    drops_reported: int = 0
    #: consecutive updates further apart than tracker_timeout_s in stamp time
    update_gaps: int = 0
    last_update_gap_s: float = 0.0
    #: silences (this tracker's + the reference's) and update gaps at the previous report
    gaps_reported: int = 0


@dataclass
class _TrackerLink:
    """Arrival of one tracker's messages (node clock), for the silence and gap reports."""

    messages: int = 0
    last_receive_ns: int | None = None
    #: silences longer than tracker_timeout_s that ended (the tracker came back)
    gaps: int = 0
    last_gap_s: float = 0.0
    longest_gap_s: float = 0.0
    silent_logged: bool = False


@dataclass
class _StateStatus:
    """What happened to the state file (reported in the diagnostics)."""

    summary: str = 'off'
    #: what happened at start-up (``summary`` then); kept for the node's life
    at_start: str = 'off'
    warn_pending: bool = False
    dirty: bool = False
    last_save_ns: int | None = None
    saves: int = 0
    failures: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class _ReportDelta:
    """What happened to one pair since its last diagnostic report."""

    drops: dict[str, int]
    ref_drops: dict[str, int]
    total: int
    new_drops: int
    new_gaps: int
    inconsistent: int


class AlignmentNode(Node):
    """Subscribes to the trackers, feeds the engine, publishes estimates and diagnostics."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, automatically_declare_parameters_from_overrides=True,
                         **kwargs)
        self._float_kind: dict[str, bool] = {}
        # the one check, as offline: unknown names (with the nearest known), types, ranges
        self.cfg = AlignmentConfig.from_params(take_overrides(self))
        self._declare_parameters()
        self.engine = AlignmentEngine(self.cfg)
        self._feed = EngineFeed(self.engine, on_refused=self._on_refused)
        self._pairs = {name: _PairStatus() for name in self.cfg.trackers}
        self._links = {name: _TrackerLink() for name in self.cfg.all_trackers}
        self._start_ns = self._now_ns()
        self._loaded: dict[str, PairUpdate] = {}
        self._state = _StateStatus()
        self._load_state()
        self._state.at_start = self._state.summary

        ref = self.cfg.reference_tracker
        #: per aligned tracker: (vertices bytes, hull triangles) of the last markers built
        self._hulls: dict[str, tuple[bytes, np.ndarray]] = {}
        self._outputs: dict[str, tuple[Any, ...]] = {}
        for name in self.cfg.trackers:
            self._outputs[name] = tuple(
                self.create_publisher(msg_type, f'/alignment/{name}/{topic}', OUTPUT_QOS)
                for topic, msg_type in PAIR_OUTPUTS)
        self._attitude_outputs = tuple(
            self.create_publisher(msg_type, topic, OUTPUT_QOS)
            for topic, msg_type in ATTITUDE_OUTPUTS)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        overrides = QoSOverridingOptions.with_default_policies()
        for name in self.cfg.all_trackers:
            # raw: the callbacks get the serialized bytes (no rclpy message object to build
            # at take and to walk attribute by attribute in the adapters; _on_message)
            self.create_subscription(QuaternionStamped, f'/{name}/attitude',
                                     partial(self._on_attitude, name), INPUT_QOS,
                                     qos_overriding_options=overrides, raw=True)
            self.create_subscription(PointCloud2, f'/{name}/stars', partial(self._on_stars, name),
                                     INPUT_QOS, qos_overriding_options=overrides, raw=True)
        self.create_service(Trigger, '~/reset', self._on_reset)
        self.create_service(Trigger, '~/save', self._on_save)
        self.create_timer(self.cfg.diagnostics_period_s, self._on_diagnostics_timer)
        if self.cfg.summary_period_s > 0.0:
            self.create_timer(self.cfg.summary_period_s, self._on_summary_timer)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.get_logger().info(
            f'aligning {list(self.cfg.trackers)} to {ref} with estimator {self.cfg.estimator}, '
            f'pairing {self.cfg.pairing}; state: {self._state.summary}')
        _warm_up_linalg()
        preload_rare_paths()
        self.get_logger().info('kernels: ' + ', '.join(
            f'{name} {state}' for name, state in kernels.status().items()))
        self.get_logger().info(READY_MESSAGE)
        self.get_logger().info(f'waiting for {", ".join(self.cfg.all_trackers)}')

    # -- parameters ------------------------------------------------------------------------
    def _declare_parameters(self) -> None:
        """Declare the table's rows (per tracker for ``self.cfg``'s trackers), which already
        passed the check; the overrides apply."""
        for spec in GLOBAL_PARAMETERS:
            declare_spec(self, spec.name, spec)
            self._float_kind[spec.name] = spec.is_float
        ref = self.cfg.reference_tracker
        for name in self.cfg.all_trackers:
            for spec in TRACKER_PARAMETERS:
                if name == ref and spec.name == 'nominal_relative_attitude':
                    continue  # q_nom belongs to the aligned tracker, never to the reference
                key = f'{name}.{spec.name}'
                declare_spec(self, key, spec)
                self._float_kind[key] = spec.is_float

    def core_parameters(self) -> dict[str, Any]:
        """The current values of the AlignmentConfig parameters (unset ones left out)."""
        values = {name: read_parameter(self, name, fk) for name, fk in self._float_kind.items()}
        return {k: v for k, v in values.items() if v is not None}

    def _validate_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """On-set callback: refuse a change that makes the merged configuration invalid."""
        try:
            merged, unset = merged_values(self.core_parameters(), params, self._float_kind)
            if unset:
                raise ValueError(f'{unset}: a parameter of {NODE_NAME} cannot be unset')
            AlignmentConfig.from_params(merged)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: list[Parameter]) -> None:
        """Post-set callback: a new configuration; the engine is rebuilt when an estimation
        parameter changed (not for the node's scheduling rows)."""
        if not any(p.name in self._float_kind for p in params):
            return
        cfg = AlignmentConfig.from_params(self.core_parameters())
        if all(p.name in NODE_ONLY_PARAMETERS for p in params if p.name in self._float_kind):
            self.cfg = cfg
            return
        old = self.engine
        engine = AlignmentEngine(cfg)
        changed = ', '.join(p.name for p in params if p.name in self._float_kind)
        try:
            engine.load_state_dict(old.state_dict())
        except StateError as exc:
            self.get_logger().warning(f'parameters changed ({changed}): the estimate no longer '
                                      f'fits ({exc}); every pair restarts from q_nom')
            for status in self._pairs.values():
                status.last_update = None
        else:
            self.get_logger().info(f'parameters changed ({changed}): estimate carried over')
        for tracker, per in old.counters.items():
            engine.counters[tracker].update(per)
        for tracker, info in old.info_counts.items():
            engine.info_counts[tracker].update(info)
        self.cfg, self.engine = cfg, engine
        self._feed.engine = engine
        self._state.dirty = True

    # -- inputs ----------------------------------------------------------------------------
    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _on_refused(self, tracker: str, kind: str, reason: DropReason,
                    error: AdapterError) -> None:
        """``EngineFeed`` callback: the message was counted under ``reason``; log it."""
        self.get_logger().warning(f'/{tracker}/{kind} message dropped ({reason}): {error}',
                                  throttle_duration_sec=LOG_THROTTLE_S)

    def _tracker_timeout_ns(self) -> int:
        return int(self.cfg.tracker_timeout_s * 1e9)

    def _heard(self, tracker: str, receive_ns: int) -> None:
        """Bookkeeping of a message of ``tracker`` (any, also one refused later): a silence
        longer than ``tracker_timeout_s`` that ends here is counted as a gap and logged."""
        link = self._links.get(tracker)
        if link is None:
            return
        if link.last_receive_ns is None:
            waiting = [t for t, lk in self._links.items()
                       if lk.last_receive_ns is None and t != tracker]
            self.get_logger().info(
                f'{tracker} heard' + (f'; waiting for {", ".join(waiting)}' if waiting
                                      else ': all trackers heard'))
        else:
            silence_ns = receive_ns - link.last_receive_ns
            if silence_ns > self._tracker_timeout_ns():
                link.gaps += 1
                link.last_gap_s = silence_ns * 1e-9
                link.longest_gap_s = max(link.longest_gap_s, link.last_gap_s)
                self.get_logger().info(f'{tracker}: messages again after a '
                                       f'{link.last_gap_s:.3f} s silence')
        link.silent_logged = False
        link.last_receive_ns = receive_ns
        link.messages += 1

    def _on_attitude(self, tracker: str, raw: bytes) -> None:
        self._on_message(tracker, 'attitude', self._feed.attitude_cdr, raw)

    def _on_stars(self, tracker: str, raw: bytes) -> None:
        self._on_message(tracker, 'stars', self._feed.stars_cdr, raw)

    def _on_message(self, tracker: str, kind: str, feed: Callable[..., FeedOutput],
                    raw: bytes) -> None:
        """One tracker message (its serialized bytes: the subscriptions are raw): bookkeeping,
        the feed, publishing what it returns.

        The feed reads the bytes in one step (``msg_adapters.wire``) or, when that reader does
        not prove them valid, deserializes them with rclpy and runs the per-message adapter:
        the outcome is the adapter's either way. Bytes rclpy cannot deserialize as the topic's
        type are dropped and counted (``undecodable_message``, WARN, throttled). An exception
        other than these and the adapters' (which the feed counts itself) is a bug in the
        decoding or estimation path: the message is dropped and counted (``internal_error``),
        the traceback logged (ERROR, throttled), and the node goes on with the next message
        rather than dying on it.
        """
        receive_ns = self._now_ns()
        self._heard(tracker, receive_ns)
        try:
            out = feed(tracker, raw, receive_ns, _DESERIALIZERS[kind])
        except UndecodableMessage as exc:
            self.engine.reject(tracker, DropReason.UNDECODABLE_MESSAGE)
            self.get_logger().warning(
                f'/{tracker}/{kind} message dropped (undecodable_message): {exc}',
                throttle_duration_sec=LOG_THROTTLE_S)
            return
        except Exception as exc:  # noqa: BLE001 - one message must never stop the node
            self.engine.reject(tracker, DropReason.INTERNAL_ERROR)
            self.get_logger().error(
                f'/{tracker}/{kind} message dropped (internal_error): '
                f'{type(exc).__name__}: {exc}\n{traceback.format_exc()}',
                throttle_duration_sec=LOG_THROTTLE_S)
            return
        self._handle(out.updates)
        for fused in out.attitudes:
            self._publish_attitude(fused)

    # -- outputs ---------------------------------------------------------------------------
    def _handle(self, updates: list[PairUpdate]) -> None:
        for update in updates:
            status = self._pairs[update.tracker]
            previous = status.last_update
            if previous is not None and \
                    update.stamp_ns - previous.stamp_ns > self._tracker_timeout_ns():
                status.update_gaps += 1
                status.last_update_gap_s = (update.stamp_ns - previous.stamp_ns) * 1e-9
                self.get_logger().warning(
                    f'{update.reference}-{update.tracker}: updates resume at stamp '
                    f'{update.stamp_ns} after a gap of {status.last_update_gap_s:.3f} s '
                    f'(stamp time); frames {update.frames}')
            status.last_update = update
            if not update.consistent:
                status.inconsistent_since_report += 1
            self._publish_update(update)
            self._state.dirty = True
        if updates:
            self._save_if_due(self._now_ns())

    def _publish_update(self, update: PairUpdate) -> bool:
        """Publish the five outputs of ``update`` together (relative attitude, misalignment,
        ellipsoid, feasible set, markers; one stamp); ``False`` if refused or limited.

        The markers are built (hull, then CDR bytes: ``marker_array_cdr``) only while their
        publisher has a subscriber (RViz, Foxglove, a bag recorder -- each is one): a message
        published to no matched reader reaches no one (volatile durability: a reader that
        matches later does not get it either). Their inputs are checked in any case
        (``check_marker_inputs``, the same checks), so whether an update is published or
        refused does not depend on who listens; unsubscribed, the ellipsoid's geometry is
        computed for that only when its check could fail (:func:`_marker_geometry_plainly_valid`
        proves the others pass: about 45 µs an update saved). Cost: the hull alone (qhull) was
        ~0.2 ms an update, the markers as rclpy messages ~1.3 ms.
        """
        name, ref = update.tracker, update.reference
        status = self._pairs[name]
        pubs = self._outputs[name]
        limit_hz = self.cfg.publish_rate_limit_hz
        # a rate-limited update is still checked (and counted if refused), never built
        limited = limit_hz > 0.0 and status.last_published_stamp_ns is not None and \
            update.stamp_ns - status.last_published_stamp_ns < 1e9 / limit_hz
        msgs = self._output_messages(
            name, f'{ref}-{name}: estimate', update.stamp_ns,
            (update.relative_attitude_xyzw, update.misalignment_xyzw,
             update.misalignment_rotvec_rad, update.ellipsoid_rad2,
             update.feasible_set_vertices_rad),
            lambda: (
                quaternion_stamped_cdr(update.stamp_ns, update.relative_attitude_xyzw, ref),
                quaternion_stamped_cdr(update.stamp_ns, update.misalignment_xyzw, ref),
                ellipsoid_cdr(update.ellipsoid_rad2),
                feasible_set_cdr(update.stamp_ns, ref, update.feasible_set_vertices_rad),
                self._markers(update, not limited and pubs[4].get_subscription_count() > 0)))
        if msgs is None or limited:
            return False
        for pub, msg in zip(pubs, msgs):
            if msg is not None:
                pub.publish(msg)
        status.last_published_stamp_ns = update.stamp_ns
        status.published += 1
        return True

    def _markers(self, update: PairUpdate, wanted: bool) -> bytes | None:
        """The serialized ``MarkerArray`` of ``update`` (``None`` when not ``wanted``: only
        checked). The hull of the previous update's vertices is reused when they are the same
        (bit for bit: an exposure whose constraints cut nothing off).

        Raises:
            AdapterError: the adapters refuse the markers' inputs.
        """
        name = update.tracker
        if not wanted:
            # check_marker_inputs's checks that do not depend on the geometry, in its order
            # (make_header: check_header, then a Header that cannot fail), then the geometry
            # only when its check could fail (the proof: _marker_geometry_plainly_valid)
            check_header(update.stamp_ns, update.reference)
            as_str(name, 'ns')
            if _marker_geometry_plainly_valid(update.misalignment_rotvec_rad,
                                              update.ellipsoid_rad2):
                return None
        centre, q, axes = ellipsoid_marker_geometry(update.misalignment_rotvec_rad,
                                                    update.ellipsoid_rad2)
        if not wanted:
            check_marker_inputs(update.stamp_ns, update.reference, name, centre, q, axes,
                                _NO_TRIANGLES, ESTIMATE_DIAMETER_ARCSEC)
            return None
        key = np.ascontiguousarray(update.feasible_set_vertices_rad, dtype=np.float64).tobytes()
        cached = self._hulls.get(name)
        if cached is not None and cached[0] == key:
            triangles = cached[1]
        else:
            triangles = hull_triangles_arcsec(update.feasible_set_vertices_rad)
            self._hulls[name] = (key, triangles)
        return marker_array_cdr(update.stamp_ns, update.reference, name, centre, q, axes,
                                triangles, ESTIMATE_DIAMETER_ARCSEC)

    def _output_messages(self, tracker: str, what: str, stamp_ns: int,
                         arrays: tuple[Any, ...], build: Callable[[], tuple[Any, ...]]
                         ) -> tuple[Any, ...] | None:
        """The messages of one set of outputs, or ``None`` when one of ``arrays`` is not finite
        (``non_finite_output``) or the adapters refuse them (``invalid_output``): counted under
        ``tracker``, logged (ERROR, throttled), nothing of the set published."""
        if not _all_finite(arrays):
            self.engine.reject(tracker, DropReason.NON_FINITE_OUTPUT)
            self.get_logger().error(f'{what} at stamp {stamp_ns} not published: not finite',
                                    throttle_duration_sec=LOG_THROTTLE_S)
            return None
        try:
            return build()
        except AdapterError as exc:
            self.engine.reject(tracker, DropReason.INVALID_OUTPUT)
            self.get_logger().error(f'{what} at stamp {stamp_ns} not published: {exc}',
                                    throttle_duration_sec=LOG_THROTTLE_S)
            return None

    def _publish_attitude(self, fused: FusedAttitude) -> bool:
        """Publish ``/alignment/attitude`` and its covariance back to back; ``False`` (and
        counted under the reference tracker) if not finite or refused by the adapters."""
        ref = fused.reference
        msgs = self._output_messages(
            ref, f'{ref}: fused attitude', fused.stamp_ns,
            (fused.q_ref_in_icrf_xyzw, fused.covariance_rad2),
            lambda: (quaternion_stamped_cdr(fused.stamp_ns, fused.q_ref_in_icrf_xyzw,
                                            ATTITUDE_FRAME_ID),
                     attitude_covariance_cdr(fused.covariance_rad2)))
        if msgs is None:
            return False
        for pub, msg in zip(self._attitude_outputs, msgs):
            pub.publish(msg)
        return True

    # -- diagnostics -----------------------------------------------------------------------
    def _drops(self, tracker: str) -> dict[str, int]:
        per = self.engine.counters.get(tracker, {})
        return {str(k): int(v) for k, v in sorted(per.items()) if v}

    def pair_status(self, name: str) -> DiagnosticStatus:
        """Diagnostic status of pair ``<ref>-<name>``; resets the since-last-report counts.

        Level WARN when, since the previous report, data were dropped (either tracker's
        messages or exposures, stars screened out), an update found the ellipsoid inconsistent
        (and inflated it), a silent tracker came back or the pair's updates resumed after a
        gap; while either tracker is silent (no message for longer than
        ``tracker_timeout_s``); on the first report after a state file was refused. OK
        otherwise.

        Values: ``frames``, totals ``pairs_used``, ``pairs_rejected``, ``stars_rejected``,
        ``inflations``, ``semi_axes_arcsec`` (ascending), ``largest_semi_axis_arcsec``,
        ``misalignment_rotvec_arcsec`` (θ̂), ``consistent`` (of the last update),
        ``guaranteed``, ``last_stamp_ns``, ``published``, ``drops_total``,
        ``drops_since_last_report``, ``drops.<reason>`` (this tracker),
        ``reference_drops.<reason>`` (the reference tracker, shared by all pairs).

        Link health, node clock (``<t>`` = the aligned tracker, ``reference_<t>`` = the
        reference): ``tracker_timeout_s``; ``last_message_age_s`` (s since the tracker's last
        message of either topic, refused ones included; since start-up while none came),
        ``messages_received``, ``silent`` (age > timeout), ``silent_gaps`` (silences longer
        than the timeout that ended), ``last_silent_gap_s``, ``longest_silent_gap_s``, and
        the same with the prefix ``reference_``. Pair, stamp time: ``update_gaps`` (two
        consecutive updates more than ``tracker_timeout_s`` apart), ``last_update_gap_s``.

        State: ``state`` (what happened to the state file last), ``state_at_start`` (what
        happened to it at start-up: ``off``, ``new (...)``, ``loaded from <path>``,
        ``ignored (<why>)``); after a state was loaded at start-up, what was loaded, floats
        in ``repr`` (bit-exact): ``state_loaded.frames``, ``state_loaded.last_stamp_ns``,
        ``state_loaded.misalignment_rotvec_rad`` (θ̂, 3), ``state_loaded.ellipsoid_rad2`` (P
        row-major, 9).
        """
        ref = self.cfg.reference_tracker
        delta = self._since_last_report(name)
        now_ns = self._now_ns()
        ages = {t: self._silence_s(t, now_ns) for t in (ref, name)}
        silent = {t: self._is_silent(t, now_ns) for t in (ref, name)}
        problems = self._problems(name, delta, ages, silent)
        if problems:
            level, message = WARN, '; '.join(problems)
        elif self.engine.pairs[name].frames == 0:
            level, message = OK, 'waiting for matched exposures'
        else:
            level, message = OK, 'ok'
        values = self._estimate_values(name, delta)
        values.update(self._link_values(name, ages, silent))
        values.update(self._state_values(name))
        pair = f'{ref}-{name}'
        return numpy_to_diagnostic_status(pair, level, message, pair, values)

    def _since_last_report(self, name: str) -> _ReportDelta:
        """Drops, gaps and inconsistent updates of pair ``name`` since the last report (and
        resets those counts)."""
        ref = self.cfg.reference_tracker
        status = self._pairs[name]
        drops, ref_drops = self._drops(name), self._drops(ref)
        total = sum(drops.values()) + sum(ref_drops.values())
        new_drops = total - status.drops_reported
        status.drops_reported = total
        inconsistent = status.inconsistent_since_report
        status.inconsistent_since_report = 0
        gaps = self._links[name].gaps + self._links[ref].gaps + status.update_gaps
        new_gaps = gaps - status.gaps_reported
        status.gaps_reported = gaps
        return _ReportDelta(drops, ref_drops, total, new_drops, new_gaps, inconsistent)

    def _problems(self, name: str, delta: _ReportDelta, ages: dict[str, float],
                  silent: dict[str, bool]) -> list[str]:
        """What makes this report a WARN (empty: OK)."""
        ref = self.cfg.reference_tracker
        status, link, ref_link = self._pairs[name], self._links[name], self._links[ref]
        problems = [f'{t} silent: {self._silence_text(t, ages[t])}'
                    for t in (name, ref) if silent[t]]
        if delta.new_drops > 0:
            problems.append(f'{delta.new_drops} dropped since the last report')
        if delta.new_gaps > 0:
            problems.append(
                f'{delta.new_gaps} gap(s) since the last report (last silence {name} '
                f'{link.last_gap_s:.1f} s, {ref} {ref_link.last_gap_s:.1f} s; last update gap '
                f'{status.last_update_gap_s:.1f} s)')
        if delta.inconsistent:
            problems.append(f'ellipsoid inconsistent in {delta.inconsistent} update(s), '
                            'inflated')
        if self._state.warn_pending:
            problems.append(f'state file {self._state.at_start}')
        return problems

    def _estimate_values(self, name: str, delta: _ReportDelta) -> dict[str, object]:
        """The estimate and drop values of the report (see :meth:`pair_status`)."""
        aligner = self.engine.pairs[name]
        status = self._pairs[name]
        current = aligner.output(aligner.last_stamp_ns or 0)
        last = status.last_update
        values: dict[str, object] = {
            'reference': self.cfg.reference_tracker,
            'estimator': self.cfg.estimator,
            'frames': aligner.frames,
            'pairs_used': aligner.total_pairs_used,
            'pairs_rejected': aligner.total_pairs_rejected,
            'stars_rejected': aligner.total_stars_rejected,
            'inflations': aligner.total_inflations,
            'semi_axes_arcsec': [float(x) for x in current.semi_axes_arcsec],
            'largest_semi_axis_arcsec': float(np.max(current.semi_axes_arcsec)),
            'misalignment_rotvec_arcsec': [float(x) for x in
                                           current.misalignment_rotvec_rad * ARCSEC_PER_RAD],
            'consistent': True if last is None else bool(last.consistent),
            'guaranteed': bool(current.guaranteed),
            'last_stamp_ns': int(aligner.last_stamp_ns or 0),
            'published': status.published,
            'drops_total': delta.total,
            'drops_since_last_report': max(delta.new_drops, 0),
        }
        values.update({f'drops.{k}': v for k, v in delta.drops.items()})
        values.update({f'reference_drops.{k}': v for k, v in delta.ref_drops.items()})
        return values

    def _link_values(self, name: str, ages: dict[str, float],
                     silent: dict[str, bool]) -> dict[str, object]:
        """Link health of both trackers and the pair's update gaps (see :meth:`pair_status`)."""
        values: dict[str, object] = {'tracker_timeout_s': self._tracker_timeout_ns() * 1e-9}
        for prefix, t in (('', name), ('reference_', self.cfg.reference_tracker)):
            lk = self._links[t]
            values.update({
                f'{prefix}last_message_age_s': ages[t],
                f'{prefix}messages_received': lk.messages,
                f'{prefix}silent': silent[t],
                f'{prefix}silent_gaps': lk.gaps,
                f'{prefix}last_silent_gap_s': lk.last_gap_s,
                f'{prefix}longest_silent_gap_s': lk.longest_gap_s,
            })
        values['update_gaps'] = self._pairs[name].update_gaps
        values['last_update_gap_s'] = self._pairs[name].last_update_gap_s
        return values

    def _state_values(self, name: str) -> dict[str, object]:
        """The state file's status, and what was loaded at start-up (see :meth:`pair_status`)."""
        values: dict[str, object] = {'state': self._state.summary,
                                     'state_at_start': self._state.at_start}
        loaded = self._loaded.get(name)
        if loaded is not None:
            values['state_loaded.frames'] = loaded.frames
            values['state_loaded.last_stamp_ns'] = loaded.stamp_ns
            values['state_loaded.misalignment_rotvec_rad'] = [
                float(x) for x in loaded.misalignment_rotvec_rad]
            values['state_loaded.ellipsoid_rad2'] = [
                float(x) for x in np.asarray(loaded.ellipsoid_rad2).ravel()]
        return values

    def _silence_s(self, tracker: str, now_ns: int) -> float:
        """Seconds since the last message of ``tracker`` (since start-up if none yet)."""
        link = self._links[tracker]
        since = self._start_ns if link.last_receive_ns is None else link.last_receive_ns
        return max(now_ns - since, 0) * 1e-9

    def _is_silent(self, tracker: str, now_ns: int) -> bool:
        """Heard before: no message for longer than ``tracker_timeout_s``; never heard: not
        heard within ``startup_grace_s`` of start-up (before, it is only waited for)."""
        link = self._links[tracker]
        limit_s = (self.cfg.startup_grace_s if link.last_receive_ns is None
                   else self.cfg.tracker_timeout_s)
        return self._silence_s(tracker, now_ns) > limit_s

    def _silence_text(self, tracker: str, age_s: float) -> str:
        if self._links[tracker].last_receive_ns is None:
            return (f'no message yet, {age_s:.1f} s after start-up (startup_grace_s '
                    f'{self.cfg.startup_grace_s:g})')
        return f'no message for {age_s:.1f} s (> tracker_timeout_s {self.cfg.tracker_timeout_s:g})'

    def _log_silences(self, now_ns: int) -> None:
        """One WARN line when a tracker becomes silent (INFO in :meth:`_heard` when it is
        back)."""
        for tracker, link in self._links.items():
            if self._is_silent(tracker, now_ns) and not link.silent_logged:
                link.silent_logged = True
                ref = self.cfg.reference_tracker
                if tracker == ref:
                    effect = 'no pair can update'
                elif len(self.cfg.trackers) > 1:
                    effect = f'pair {ref}-{tracker} waits, the other pairs go on'
                else:
                    effect = f'pair {ref}-{tracker} waits'
                what = self._silence_text(tracker, self._silence_s(tracker, now_ns))
                self.get_logger().warning(f'{tracker} silent: {what}; {effect}')

    def summary_line(self, name: str) -> str:
        """The periodic INFO line of pair ``<ref>-<name>``: exposures, star pairs used and
        rejected, θ̂ (arcsec), the largest semi-axis (arcsec), consistency of the last update."""
        pair = f'{self.cfg.reference_tracker}-{name}'
        aligner = self.engine.pairs[name]
        if aligner.frames == 0:
            return f'{pair}: 0 exposures, waiting for matched exposures'
        current = aligner.output(aligner.last_stamp_ns or 0)
        theta_arcsec = current.misalignment_rotvec_rad * ARCSEC_PER_RAD
        last = self._pairs[name].last_update
        consistent = True if last is None else bool(last.consistent)
        return (f'{pair}: {aligner.frames} exposures, star pairs used '
                f'{aligner.total_pairs_used} rejected {aligner.total_pairs_rejected}, theta = ['
                + ', '.join(f'{x:.2f}' for x in theta_arcsec) + '] arcsec, largest semi-axis '
                f'{float(np.max(current.semi_axes_arcsec)):.3f} arcsec, '
                + ('consistent' if consistent else 'INCONSISTENT (ellipsoid inflated)'))

    def _on_summary_timer(self) -> None:
        for name in self.cfg.trackers:
            self.get_logger().info(self.summary_line(name))

    def _on_diagnostics_timer(self) -> None:
        now_ns = self._now_ns()
        self._log_silences(now_ns)
        self._save_if_due(now_ns)
        statuses = [self.pair_status(name) for name in self.cfg.trackers]
        self._state.warn_pending = False
        self._diagnostics_pub.publish(make_diagnostic_array(now_ns, statuses))

    # -- persistence -----------------------------------------------------------------------
    def _load_state(self) -> None:
        path = self.cfg.state_file
        if not path:
            self._state.summary = 'off'
            return
        if not os.path.exists(path):
            self._state.summary = f'new ({path} does not exist yet)'
            self.get_logger().info(f'no state file {path} yet: starting from q_nom')
            return
        try:
            self.engine.load_state_dict(load_state_file(path))
        except Exception as exc:  # noqa: BLE001 - a bad file must never stop the node
            why = str(exc) if isinstance(exc, StateError) else f'{type(exc).__name__}: {exc}'
            self._state.summary = f'ignored ({why})'
            self._state.warn_pending = True
            self.get_logger().warning(f'state file {path} ignored, starting from q_nom: {why}')
            return
        self._state.summary = f'loaded from {path}'
        for update in self.engine.outputs():
            self._pairs[update.tracker].last_update = update
            self._loaded[update.tracker] = update
            self.get_logger().info(
                f'state loaded: {update.reference}-{update.tracker} after {update.frames} '
                f'frames, theta = {update.misalignment_rotvec_rad * ARCSEC_PER_RAD} arcsec, '
                f'largest semi-axis {float(np.max(update.semi_axes_arcsec)):.3f} arcsec')

    def save_state(self) -> str:
        """Write the state file now (atomically); returns its path.

        Raises:
            ValueError: ``state_file`` is empty.
            OSError: the file cannot be written.
        """
        path = self.cfg.state_file
        if not path:
            raise ValueError('state_file is empty: persistence is off')
        save_state_file(path, self.engine.state_dict())
        self._state.dirty = False
        self._state.last_save_ns = self._now_ns()
        self._state.saves += 1
        if not self._state.summary.startswith('saved'):
            self._state.summary = f'saved to {path}'
        return path

    def _save_if_due(self, now_ns: int) -> None:
        if not (self.cfg.state_file and self._state.dirty):
            return
        period_ns = self.cfg.state_save_period_s * 1e9
        last = self._state.last_save_ns
        if last is not None and now_ns - last < period_ns:
            return
        try:
            self.save_state()
        except (OSError, ValueError, TypeError) as exc:
            self._state.summary = f'save failed ({exc})'
            self._state.last_save_ns = now_ns  # retry after a period, not on every update
            self.get_logger().error(f'cannot save the state: {exc}',
                                    throttle_duration_sec=LOG_THROTTLE_S)

    def save_state_on_shutdown(self) -> tuple[bool, str]:
        """Save unsaved updates (shutdown path): ``(ok, what happened)``, for ``run_node`` to
        log once the node is destroyed (a teardown line goes to the console, not /rosout)."""
        if not (self.cfg.state_file and self._state.dirty):
            return True, ''
        try:
            path = self.save_state()
        except (OSError, ValueError, TypeError) as exc:
            return False, f'state NOT saved on shutdown: {exc}'
        return True, f'state saved to {path}'

    # -- services --------------------------------------------------------------------------
    def _on_reset(self, request: Trigger.Request, response: Trigger.Response
                  ) -> Trigger.Response:
        self.engine.reset()
        for status in self._pairs.values():
            status.last_update = None
            status.last_published_stamp_ns = None
        pairs = ', '.join(f'{self.cfg.reference_tracker}-{n}' for n in self.cfg.trackers)
        response.success = True
        response.message = (f'reset {pairs}: back to q_nom and the initial ball of '
                            f'{self.cfg.initial_bound_arcmin:g} arcmin')
        if self.cfg.state_file:
            self._state.dirty = True
            try:
                self.save_state()
                response.message += f'; {self.cfg.state_file} rewritten'
            except (OSError, ValueError, TypeError) as exc:
                response.message += f'; state file NOT rewritten: {exc}'
        self.get_logger().info(response.message)
        return response

    def _on_save(self, request: Trigger.Request, response: Trigger.Response
                 ) -> Trigger.Response:
        if not self.cfg.state_file:
            response.success = False
            response.message = 'state_file is empty: nothing to save to (set state_file)'
            return response
        try:
            path = self.save_state()
        except (OSError, ValueError, TypeError) as exc:
            response.success = False
            response.message = f'cannot save the state to {self.cfg.state_file}: {exc}'
            self.get_logger().error(response.message)
            return response
        response.success = True
        frames = {n: p.frames for n, p in self.engine.pairs.items()}
        response.message = f'state saved to {path} (frames per tracker: {frames})'
        return response


def main(args: list[str] | None = None) -> int:
    """Entry point (``_main.run_node``): spin until SIGINT/SIGTERM, save the state (further
    signals ignored), destroy.

    Returns 0 on a normal shutdown, 2 when the parameters are invalid (one FATAL line), 1 when
    the final save failed (reason logged). ``--help``: prints :func:`help_text` and returns 0
    without starting ROS.
    """
    if wants_help(args):
        print(help_text())
        return 0
    return run_node(AlignmentNode, NODE_NAME, args,
                    finish=lambda node: node.save_state_on_shutdown(), events_executor=True)


if __name__ == '__main__':
    sys.exit(main())
