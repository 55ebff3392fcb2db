"""Multi-process integration: ``star_tracker_sim`` x N and ``alignment_node``, one process each.

The nodes run exactly as ``ros2 run`` runs them (the console scripts of this environment when
installed, else ``python -m startracker_align.nodes.<name>``, see
:func:`startracker_align.demo.node_command`), on a private ``ROS_DOMAIN_ID`` with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, with the shipped parameter files
(``config/st*.yaml`` with ``-p rate_hz:=20``, ``config/alignment*.yaml`` with ``-p
state_file:=<tmp>``). The test subscribes to every output, then SIGINTs each process.

Pairing the outputs of one update: the ellipsoid (``Float64MultiArray``) has no header, and the
alignment node publishes an update's three outputs back to back on three publishers that publish
nothing else, so their publication sequence numbers (rmw message info) are equal; the test
groups the three messages by that number and checks that the two stamped ones carry the same
stamp.

Waits are bounded (a failure guard, never a timing assertion).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import QuaternionStamped
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

from startracker_align.core.config import AlignmentConfig
from startracker_align.core.engine import AlignmentEngine, load_state_file
from startracker_align.core.estimators import crlb_information
from startracker_align.core.measurement import tangent_covariances
from startracker_align.core.rotations import (ARCSEC_PER_RAD, arcsec_to_rad, quat_multiply,
                                              quat_to_matrix, quat_to_rotvec)
from startracker_align.core.simulator import (Scenario, TrackerSimulator, TrackerSpec,
                                              load_scenario)
from startracker_align.demo import (NodeProcess, scenario_from_files, start_node,
                                    stop_nodes)
from msg_adapters import (diagnostic_array_to_dicts, ellipsoid_to_numpy,
                          quaternion_stamped_to_numpy)

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / 'config'
RATE_HZ = 20.0
#: Updates per pair to collect before stopping: 5 s of exposures at 20 Hz.
MIN_UPDATES = 100
#: Failure guard for one run (start-up and discovery included).
RUN_DEADLINE_S = 45.0


@dataclass
class PairOutputs:
    """What the test received for one aligned tracker, by publication sequence number."""

    relative: dict[int, QuaternionStamped] = field(default_factory=dict)
    misalignment: dict[int, QuaternionStamped] = field(default_factory=dict)
    ellipsoid: dict[int, Float64MultiArray] = field(default_factory=dict)

    def complete(self) -> list[int]:
        """Sequence numbers for which all three outputs arrived, ascending."""
        return sorted(set(self.relative) & set(self.misalignment) & set(self.ellipsoid))


@dataclass
class RunResult:
    outputs: dict[str, PairOutputs]
    diagnostics: list[list[dict[str, Any]]]
    exit_codes: dict[str, int]
    logs: dict[str, str]
    state_file: Path


def _collector(context: Context, names: list[str], outputs: dict[str, PairOutputs],
               diagnostics: list) -> Node:
    node = Node('integration_test_collector', context=context)
    qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)

    def keep(store: dict, msg: Any, info: dict) -> None:
        store[info['publication_sequence_number']] = msg

    for name in names:
        out = outputs[name]
        node.create_subscription(QuaternionStamped, f'/alignment/{name}/relative_attitude',
                                 partial(keep, out.relative), qos)
        node.create_subscription(QuaternionStamped, f'/alignment/{name}/misalignment',
                                 partial(keep, out.misalignment), qos)
        node.create_subscription(Float64MultiArray, f'/alignment/{name}/ellipsoid',
                                 partial(keep, out.ellipsoid), qos)
    node.create_subscription(DiagnosticArray, '/diagnostics',
                             lambda m: diagnostics.append(diagnostic_array_to_dicts(m)), 50)
    return node


def run_alignment(tmp_path: Path, env: dict[str, str], domain_id: int, trackers: list[str],
                  params_file: Path) -> RunResult:
    """Start the simulators and the alignment node, collect until every pair has
    ``MIN_UPDATES`` complete updates, SIGINT everything."""
    cfg = AlignmentConfig.from_yaml(params_file)
    state_file = tmp_path / 'state' / 'alignment.json'
    outputs = {n: PairOutputs() for n in cfg.trackers}
    diagnostics: list[list[dict[str, Any]]] = []
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    nodes: list[NodeProcess] = []
    codes: dict[str, int] = {}
    try:
        collector = _collector(context, list(cfg.trackers), outputs, diagnostics)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(collector)
        for t in trackers:
            nodes.append(start_node(f'{t}_sim', 'star_tracker_sim',
                                    ['-r', f'__node:={t}_sim', '--params-file',
                                     str(CONFIG / f'{t}.yaml'), '-p', f'rate_hz:={RATE_HZ!r}'],
                                    env, tmp_path / 'logs'))
        nodes.append(start_node('alignment_node', 'alignment_node',
                                ['--params-file', str(params_file), '-p',
                                 f'state_file:={state_file}'], env, tmp_path / 'logs'))
        deadline = time.monotonic() + RUN_DEADLINE_S
        while min(len(o.complete()) for o in outputs.values()) < MIN_UPDATES:
            executor.spin_once(timeout_sec=0.05)
            dead = {n.label: n.process.poll() for n in nodes if n.process.poll() is not None}
            if dead or time.monotonic() > deadline:
                logs = {n.label: n.log_text() for n in nodes}
                got = {k: len(o.complete()) for k, o in outputs.items()}
                raise AssertionError(f'updates received {got}; exited early: {dead}; '
                                     f'logs: {logs}')
        codes = stop_nodes(nodes)
        for _ in range(10):  # the last messages in flight
            executor.spin_once(timeout_sec=0.02)
        executor.shutdown()
        collector.destroy_node()
    finally:
        if not codes and nodes:
            stop_nodes(nodes)
        rclpy.try_shutdown(context=context)
    return RunResult(outputs, diagnostics, codes, {n.label: n.log_text() for n in nodes},
                     state_file)


def bias_floor_arcsec(scenario: Scenario, cfg: AlignmentConfig, name: str,
                      frames: int = 50) -> float:
    """|θ̂ − θ_true| of the node's estimator fed noise-free exposures of the scenario.

    With the random noise switched off only the constant biases of the star measurements
    (δα0 = δβ0 = 1″ in the paper scenario) remain: the error they leave does not average out
    over exposures, it is the floor every estimator of the pair converges to.
    """
    quiet = Scenario(scenario.name, tuple(
        TrackerSpec.from_params(t.to_params() | {'noise_sigma_arcsec': 0.0})
        for t in scenario.trackers))
    engine = AlignmentEngine(cfg)
    sims = {t: TrackerSimulator(quiet, t) for t in (cfg.reference_tracker, name)}
    last = None
    for k in range(1000, 1000 + frames):
        for t, sim in sims.items():
            e = sim.exposure(k)
            engine.add_attitude(t, e.stamp_ns, e.attitude_xyzw)
            for u in engine.add_stars(t, e.stamp_ns, e.stars):
                if u.tracker == name:
                    last = u
    assert last is not None and last.frames == frames
    theta = quiet.true_misalignment_rotvec_rad(cfg.reference_tracker, name)
    return float(np.linalg.norm(last.misalignment_rotvec_rad - theta) * ARCSEC_PER_RAD)


def crlb_sigma_max_arcsec(scenario: Scenario, cfg: AlignmentConfig, name: str,
                          ks: list[int]) -> float:
    """Largest 1-σ of the Cramér–Rao bound on θ after the exposures ``ks`` (arcsec)."""
    ref = cfg.reference_tracker
    sims = {t: TrackerSimulator(scenario, t) for t in (ref, name)}
    r_nom = quat_to_matrix(scenario.nominal_relative_attitude_xyzw(ref, name))
    info = np.zeros((3, 3))
    for k in ks:
        a = sims[ref].exposure(k).stars.measured_unit
        b = sims[name].exposure(k).stars.measured_unit
        ca = tangent_covariances(a, float(arcsec_to_rad(cfg.tracker(ref).noise_sigma_arcsec)),
                                 cfg.tracker(ref).noise_model)
        cb = tangent_covariances(b, float(arcsec_to_rad(cfg.tracker(name).noise_sigma_arcsec)),
                                 cfg.tracker(name).noise_model)
        info += crlb_information(a, ca, b @ r_nom.T, r_nom @ cb @ r_nom.T)
    return float(np.sqrt(np.max(np.linalg.eigvalsh(np.linalg.inv(info)))) * ARCSEC_PER_RAD)


def check_pair(result: RunResult, cfg: AlignmentConfig, scenario: Scenario, name: str
               ) -> dict[str, float]:
    """Every contract property of one pair's outputs; returns the measured figures."""
    ref = cfg.reference_tracker
    period_ns = int(round(1e9 / RATE_HZ))
    theta_true = scenario.true_misalignment_rotvec_rad(ref, name)
    q_nom = np.asarray(cfg.tracker(name).nominal_relative_attitude)
    out = result.outputs[name]
    seqs = out.complete()
    assert len(seqs) >= MIN_UPDATES
    stamps, errors, largest = [], [], []
    for seq in seqs:
        s_rel, q_rel = quaternion_stamped_to_numpy(out.relative[seq], expected_frame_id=ref)
        s_err, q_err = quaternion_stamped_to_numpy(out.misalignment[seq], expected_frame_id=ref)
        assert s_rel == s_err, f'update {seq}: stamps {s_rel} != {s_err}'
        assert s_err % period_ns == 0, f'stamp {s_err} is not on the {RATE_HZ} Hz grid'
        ell = out.ellipsoid[seq]
        dims = [(d.label, d.size, d.stride) for d in ell.layout.dim]
        assert dims == [('rows', 3, 9), ('cols', 3, 3)]
        assert ell.layout.data_offset == 0 and len(ell.data) == 9
        p = ellipsoid_to_numpy(ell)  # symmetric positive definite, finite
        # q_rel = q_err ∘ q_nom (the contract's definition of the misalignment)
        q = quat_multiply(q_err, q_nom)
        assert min(np.linalg.norm(q - q_rel), np.linalg.norm(q + q_rel)) < 1e-12
        theta_hat = quat_to_rotvec(q_err)
        d = theta_true - theta_hat
        m2 = float(d @ np.linalg.solve(p, d))
        assert m2 <= 1.0, f'update {seq} (stamp {s_err}): truth outside the ellipsoid, ' \
                          f'(θ-θ̂)ᵀP⁻¹(θ-θ̂) = {m2}'
        stamps.append(s_err)
        errors.append(float(np.linalg.norm(d) * ARCSEC_PER_RAD))
        largest.append(float(np.sqrt(np.max(np.linalg.eigvalsh(p))) * ARCSEC_PER_RAD))
    assert all(b > a for a, b in zip(stamps, stamps[1:])), 'stamps not increasing'

    floor = bias_floor_arcsec(scenario, cfg, name)
    crlb = crlb_sigma_max_arcsec(scenario, cfg, name, [s // period_ns for s in stamps])
    tolerance = 2.0 * floor + 3.0 * crlb
    assert errors[-1] <= tolerance, (f'{ref}-{name}: final error {errors[-1]:.3f}″ > tolerance '
                                     f'{tolerance:.3f}″ (floor {floor:.3f}″, CRLB σ '
                                     f'{crlb:.4f}″)')

    statuses = [s for array in result.diagnostics for s in array if s['name'] == f'{ref}-{name}']
    assert statuses, f'no diagnostics for {ref}-{name}'
    last = statuses[-1]
    assert last['hardware_id'] == f'{ref}-{name}' and last['level'] in (0, 1)
    assert int(last['values']['frames']) > 0
    assert last['values']['consistent'] in ('true', 'false')
    assert len(last['values']['semi_axes_arcsec'].strip('[]').split(',')) == 3
    return {'final_error_arcsec': errors[-1], 'tolerance_arcsec': tolerance,
            'bias_floor_arcsec': floor, 'crlb_sigma_arcsec': crlb,
            'largest_semi_axis_arcsec': largest[-1], 'updates': len(seqs)}


def check_shutdown(result: RunResult, cfg: AlignmentConfig, scenario: Scenario,
                   tolerances: dict[str, float]) -> None:
    """Exit codes 0 after SIGINT; the state file exists, loads, and holds the estimate."""
    assert result.exit_codes and all(c == 0 for c in result.exit_codes.values()), \
        (result.exit_codes, result.logs)
    assert 'alignment_node ready' in result.logs['alignment_node']
    assert result.state_file.is_file(), result.logs['alignment_node']
    state = load_state_file(result.state_file)
    engine = AlignmentEngine(cfg)
    engine.load_state_dict(state)
    for name, tol in tolerances.items():
        pair = engine.pairs[name]
        assert pair.frames >= len(result.outputs[name].complete())
        theta = scenario.true_misalignment_rotvec_rad(cfg.reference_tracker, name)
        assert np.linalg.norm(pair.estimator.theta_rad - theta) * ARCSEC_PER_RAD <= tol


def test_two_trackers_three_processes(tmp_path: Path, private_ros_env: dict[str, str],
                                      ros_domain_id: int,
                                      record_property: Any) -> None:
    """Paper scenario, st2 aligned to st1, three processes.

    Tolerance on the final |θ̂ − θ_true|, derived from the scenario rather than picked:

    * bias floor b: the paper's tracker model has constant star-measurement biases
      δα0 = δβ0 = 1″ on top of the 0.5″ noise. They do not average out; the error they leave
      is computed here by the same estimator fed noise-free exposures of the same scenario
      (:func:`bias_floor_arcsec`; ≈ 1.09″ for the paper scenario, the "~1.1″ floor").
    * noise: the Cramér–Rao bound on θ summed over the exposures the node actually used
      (their stamps give k), largest 1-σ (:func:`crlb_sigma_max_arcsec`; ≈ 0.02″ after
      100 exposures).
    * tolerance = 2 b + 3 σ_CRLB: the live estimate is the floor plus a noise-driven part
      (the GLS point estimate is not exactly efficient, hence 3 σ), with a factor 2 on b for
      the part of the bias error that depends on the particular star geometries used. The
      initial error is |θ_true| ≈ 113″ (θ̂ starts at 0 inside a 30′ ball), so this is a real
      convergence test.

    Containment is not a tolerance: θ_true must satisfy (θ − θ̂)ᵀ P⁻¹ (θ − θ̂) ≤ 1 for the
    published (θ̂, P) of every update received (the hybrid estimator's set is guaranteed).
    """
    params = CONFIG / 'alignment.yaml'
    cfg = AlignmentConfig.from_yaml(params)
    scenario = scenario_from_files([CONFIG / 'st1.yaml', CONFIG / 'st2.yaml'])
    paper = load_scenario('paper')
    np.testing.assert_array_equal(scenario.true_misalignment_rotvec_rad('st1', 'st2'),
                                  paper.true_misalignment_rotvec_rad('st1', 'st2'))
    np.testing.assert_allclose(cfg.tracker('st2').nominal_relative_attitude,
                               paper.nominal_relative_attitude_xyzw('st1', 'st2'), atol=1e-15)

    result = run_alignment(tmp_path, private_ros_env, ros_domain_id, ['st1', 'st2'], params)
    figures = check_pair(result, cfg, scenario, 'st2')
    record_property('st2', figures)
    print(f'st1-st2: {figures}')
    check_shutdown(result, cfg, scenario, {'st2': figures['tolerance_arcsec']})


def test_three_trackers_both_pairs_converge(tmp_path: Path, private_ros_env: dict[str, str],
                                            ros_domain_id: int,
                                            record_property: Any) -> None:
    """st2 and st3 each aligned to st1 (four processes); same tolerance derivation per pair
    as :func:`test_two_trackers_three_processes`."""
    params = CONFIG / 'alignment_3trackers.yaml'
    cfg = AlignmentConfig.from_yaml(params)
    scenario = scenario_from_files([CONFIG / f'{t}.yaml' for t in ('st1', 'st2', 'st3')])
    for name in ('st2', 'st3'):
        np.testing.assert_allclose(cfg.tracker(name).nominal_relative_attitude,
                                   scenario.nominal_relative_attitude_xyzw('st1', name),
                                   atol=1e-15)
    result = run_alignment(tmp_path, private_ros_env, ros_domain_id, ['st1', 'st2', 'st3'],
                           params)
    tolerances = {}
    for name in ('st2', 'st3'):
        figures = check_pair(result, cfg, scenario, name)
        record_property(name, figures)
        print(f'st1-{name}: {figures}')
        tolerances[name] = figures['tolerance_arcsec']
    check_shutdown(result, cfg, scenario, tolerances)
