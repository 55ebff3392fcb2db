"""End-to-end demonstration: two simulated trackers and the alignment node, three processes.

Usage::

    python -m startracker_align.demo [--duration 30] [--out demo_out] [--rate-hz 10]
    make demo

What it does:

1. picks a free random ``ROS_DOMAIN_ID`` (101..232, no other participant seen on it) and
   limits discovery to this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``);
2. starts ``star_tracker_sim`` twice (``config/st1.yaml``, ``config/st2.yaml``: the paper
   scenario) and ``alignment_node`` (``config/alignment.yaml``, state file in the output
   directory) as separate processes -- the console scripts of this Python environment when
   installed (what ``ros2 run`` runs), else ``python -m startracker_align.nodes.<name>``;
   their logs go to ``<out>/logs/``;
3. a monitor node in this process subscribes to ``/alignment/<name>/misalignment`` and
   ``/alignment/<name>/ellipsoid`` and prints one line per second and aligned tracker:
   ``t=..s frame=.. |θ̂−θ_true|=..″ largest semi-axis=..″ contained=..`` (θ_true from the
   simulators' parameter files; "contained": θ_true inside the published ellipsoid on every
   message so far); it also subscribes to ``/alignment/attitude`` (the fused attitude of the
   reference) and, per fused exposure, compares with the simulators' truth of that stamp (an
   exposure is a pure function of the parameter files and its index ``stamp / period``): the
   attitude error of (a) the reference tracker's own attitude quaternion, (d) the stars of
   all trackers fused with the nominal q_nom (uncalibrated, computed here), (e) the node's
   fused attitude with its live estimate; one ``attitude ...`` line per second;
4. ``--duration`` seconds after the first estimate (so every run shows the same span of
   convergence, whatever the start-up time; at most ``--startup-timeout`` seconds are waited
   for that first estimate) sends SIGINT to the children and checks their exit codes;
5. writes ``<out>/convergence.png`` (error norm and ellipsoid semi-axes vs time, log scale, like
   the paper's figure, one panel per aligned tracker, and a last panel with the attitude errors
   (a), (d), (e) vs time) and ``<out>/summary.json``.

Exit status 0 when every child exited with 0 and every aligned tracker produced estimates.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
import json
import os
from pathlib import Path
import random
import signal
import subprocess
import sys
import time
from typing import IO, Any

import numpy as np

from startracker_align.core.attitude import TrackerStars, fuse_attitude, rotvec_error_rad
from startracker_align.core.config import AlignmentConfig
from startracker_align.core.rotations import ARCSEC_PER_RAD, quat_to_rotvec
from startracker_align.core.simulator import (Scenario, TrackerSimulator,
                                              scenario_from_tracker_params,
                                              tracker_params_from_ros_yaml)
from startracker_align.core.types import FloatArray

PACKAGE = 'startracker_align'
#: Domain ids the demo chooses from (Fast DDS port arithmetic allows ids up to 232).
DEMO_DOMAIN_IDS = range(101, 233)
#: How long to listen for other participants on a candidate domain, s.
DOMAIN_PROBE_S = 0.5
#: Grace time for a child to exit after SIGINT, s.
STOP_TIMEOUT_S = 15.0


# -- files and processes ---------------------------------------------------------------------

def config_path(name: str) -> Path:
    """``config/<name>`` of the source tree this module runs from, else of the installed
    package's share directory (``share/startracker_align/config``).

    Raises:
        FileNotFoundError: in neither place.
    """
    source = Path(__file__).resolve().parents[1] / 'config' / name
    if source.is_file():
        return source
    try:
        from ament_index_python.packages import (PackageNotFoundError,
                                                 get_package_share_directory)
        share = Path(get_package_share_directory(PACKAGE)) / 'config' / name
    except (ImportError, PackageNotFoundError, ValueError):
        share = None
    if share is not None and share.is_file():
        return share
    raise FileNotFoundError(f'config file {name!r} found neither in {source.parent} nor in the '
                            f'share directory of {PACKAGE}')


def node_command(executable: str) -> list[str]:
    """The command that runs ``executable`` (``star_tracker_sim``, ``alignment_node``,
    ``bag_record``, ``bag_replay``).

    The console script installed next to this interpreter (the same code ``ros2 run`` runs)
    when there is one, else ``<python> -m startracker_align.nodes.<executable>``.
    """
    script = Path(sys.executable).parent / executable
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, '-m', f'{PACKAGE}.nodes.{executable}']


def child_environment(domain_id: int, base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment of a node process: the domain, local discovery, and this package importable
    (the source tree first on ``PYTHONPATH``) for ``python -m``."""
    env = dict(os.environ if base is None else base)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    root = str(Path(__file__).resolve().parents[1])
    parts = [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p and p != root]
    env['PYTHONPATH'] = os.pathsep.join([root, *parts])
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


@dataclass
class NodeProcess:
    """A node running as a child process, its output going to ``log_path``."""

    label: str
    command: list[str]
    process: subprocess.Popen
    log_path: Path
    _log: IO[bytes] | None = None

    def log_text(self) -> str:
        """Everything the process has written so far."""
        try:
            return self.log_path.read_text(encoding='utf-8', errors='replace')
        except FileNotFoundError:
            return ''


def start_node(label: str, executable: str, ros_args: Sequence[str], env: dict[str, str],
               log_dir: Path, args: Sequence[str] = ()) -> NodeProcess:
    """Start ``executable *args --ros-args *ros_args``; stdout and stderr to a log file."""
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f'{label}.log'
    log = open(log_path, 'wb')  # noqa: SIM115 - closed in stop_nodes
    command = [*node_command(executable), *args, '--ros-args', *ros_args]
    process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT,
                               stdin=subprocess.DEVNULL)
    return NodeProcess(label, command, process, log_path, log)


def stop_nodes(nodes: Sequence[NodeProcess], timeout_s: float = STOP_TIMEOUT_S
               ) -> dict[str, int]:
    """SIGINT every node, wait for all; a node still running after ``timeout_s`` is killed
    (its code is then the negative signal number). Returns ``{label: exit code}``."""
    for n in nodes:
        if n.process.poll() is None:
            n.process.send_signal(signal.SIGINT)
    deadline = time.monotonic() + timeout_s
    codes: dict[str, int] = {}
    for n in nodes:
        try:
            codes[n.label] = n.process.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            n.process.kill()
            codes[n.label] = n.process.wait()
        if n._log is not None:
            n._log.close()
            n._log = None
    return codes


def scenario_from_files(paths: Sequence[Path], rate_hz: float | None = None) -> Scenario:
    """The scenario the simulators run: the ``ros__parameters`` of their parameter files, with
    ``rate_hz`` instead of theirs when given (the demo's ``--rate-hz``)."""
    params = [tracker_params_from_ros_yaml(p)[0] for p in paths]
    if rate_hz:
        params = [{**p, 'rate_hz': float(rate_hz)} for p in params]
    return scenario_from_tracker_params(params)


# -- monitor ---------------------------------------------------------------------------------

@dataclass
class Track:
    """What the monitor saw of one aligned tracker."""

    name: str
    reference: str
    theta_true_rad: np.ndarray
    #: misalignments / ellipsoids waiting for their partner, by publication sequence number
    pending_theta: dict[int, tuple[int, np.ndarray]] = field(default_factory=dict)
    pending_shape: dict[int, np.ndarray] = field(default_factory=dict)
    #: (seconds since start, stamp_ns, error arcsec, semi-axes arcsec (3,), contained)
    samples: list[tuple[float, int, float, np.ndarray, bool]] = field(default_factory=list)
    frames: int = 0

    @property
    def contained_always(self) -> bool:
        """θ_true inside the ellipsoid of every update received (and at least one)."""
        return bool(self.samples) and all(s[4] for s in self.samples)

    def add(self, seq: int, t_s: float, stamp_ns: int | None = None,
            theta_rad: np.ndarray | None = None, shape_rad2: np.ndarray | None = None) -> None:
        """One output of update ``seq``; a sample once both outputs of it are in."""
        if theta_rad is not None:
            self.pending_theta[seq] = (int(stamp_ns), theta_rad)  # type: ignore[arg-type]
        if shape_rad2 is not None:
            self.pending_shape[seq] = shape_rad2
        if seq not in self.pending_theta or seq not in self.pending_shape:
            return
        stamp, theta = self.pending_theta.pop(seq)
        p = self.pending_shape.pop(seq)
        d = self.theta_true_rad - theta
        contained = float(d @ np.linalg.solve(p, d)) <= 1.0
        semi = np.sqrt(np.clip(np.linalg.eigvalsh(p), 0.0, None)) * ARCSEC_PER_RAD
        self.samples.append((t_s, stamp, float(np.linalg.norm(d) * ARCSEC_PER_RAD), semi,
                             contained))


@dataclass
class AttitudeTrack:
    """What the monitor saw of the fused attitude (``/alignment/attitude``), against the truth.

    Per received stamp, the simulators' exposures of that stamp give the truth (the reference
    tracker's true orientation in ``icrf``) and rows (a) and (d); row (e) is the message.
    Errors are ``e`` with ``R(q̂) = R(q_true) Exp(e)``, reference frame, rad.
    """

    cfg: AlignmentConfig
    scenario: Scenario
    #: (seconds since start, stamp_ns, errors (3, 3) rad: one row per :attr:`rows`)
    samples: list[tuple[float, int, FloatArray]] = field(default_factory=list)
    #: stamps not on the simulators' grid (no truth to compare with)
    off_grid: int = 0

    def __post_init__(self) -> None:
        self.sims = {n: TrackerSimulator(self.scenario, n) for n in self.cfg.all_trackers}
        ref = self.cfg.reference_tracker
        self.q_nom = {n: np.asarray(self.cfg.tracker(n).nominal_relative_attitude or
                                    self.scenario.nominal_relative_attitude_xyzw(ref, n),
                                    dtype=np.float64)
                      for n in self.cfg.trackers}

    @property
    def rows(self) -> tuple[str, str, str]:
        """Labels of the three error rows (the issue's (a), (d), (e))."""
        return (f'(a) {self.cfg.reference_tracker} own attitude', '(d) fused, q_nom',
                '(e) fused, live (node)')

    def add(self, t_s: float, stamp_ns: int, q_live_xyzw: FloatArray) -> None:
        """One fused attitude received at ``t_s`` (s since start)."""
        ref = self.cfg.reference_tracker
        k, rem = divmod(int(stamp_ns), self.sims[ref].period_ns)
        if rem != 0 or k < 0:
            self.off_grid += 1
            return
        exps = {n: sim.exposure_and_truth(k) for n, sim in self.sims.items()}
        q_true = exps[ref][1].attitude_xyzw
        errors = np.full((3, 3), np.nan)
        errors[0] = rotvec_error_rad(exps[ref][0].attitude_xyzw, q_true)
        stars = [self._stars(n, exps[n][0].stars, self.q_nom.get(n)) for n in exps]
        try:
            errors[1] = rotvec_error_rad(
                fuse_attitude([t for t in stars if len(t.measured_unit)]).q_ref_in_icrf_xyzw,
                q_true)
        except ValueError:
            pass  # fewer than two non-parallel stars: no uncalibrated solution (a gap)
        errors[2] = rotvec_error_rad(q_live_xyzw, q_true)
        self.samples.append((t_s, int(stamp_ns), errors))

    def _stars(self, name: str, frame: Any, q_rel: FloatArray | None) -> TrackerStars:
        tc = self.cfg.tracker(name)
        extra = {} if q_rel is None else {'q_rel_xyzw': q_rel}
        return TrackerStars(name, frame.measured_unit, frame.catalog_unit,
                            float(tc.noise_sigma_arcsec / ARCSEC_PER_RAD), tc.noise_model,
                            **extra)

    def errors_rad(self) -> dict[str, FloatArray]:
        """Row label -> ``(n, 3)`` errors of every sample (NaN rows: no solution)."""
        e = np.array([s[2] for s in self.samples]).reshape(-1, 3, 3)
        return {label: e[:, i, :] for i, label in enumerate(self.rows)}

    def summary(self) -> dict[str, Any]:
        """``summary.json``'s ``attitude`` entry: counts, rms and final total error, arcsec."""
        out: dict[str, Any] = {'reference': self.cfg.reference_tracker,
                               'fused_received': len(self.samples), 'off_grid': self.off_grid}
        if self.samples:
            total = {k: np.linalg.norm(e, axis=1) * ARCSEC_PER_RAD
                     for k, e in self.errors_rad().items()}
            out['rms_total_arcsec'] = {k: float(np.sqrt(np.nanmean(v**2)))
                                       for k, v in total.items()}
            out['final_total_arcsec'] = {k: float(v[-1]) for k, v in total.items()}
        return out

    def status_line(self) -> str:
        """``attitude t=..s stamp=.. |e| (a)=..″ (d)=..″ (e)=..″`` of the last sample."""
        t_s, _, e = self.samples[-1]
        a, d, live = (float(np.linalg.norm(r)) * ARCSEC_PER_RAD for r in e)
        return (f'attitude of {self.cfg.reference_tracker} at t={t_s:5.1f}s: |e| own={a:7.2f}″ '
                f'fused q_nom={d:7.2f}″ fused live={live:7.2f}″')


def make_monitor(context: Any, tracks: dict[str, Track], t0: float,
                 attitude: AttitudeTrack | None = None) -> Any:
    """A node (in ``context``) that fills ``tracks`` from the alignment node's outputs.

    The ellipsoid (``Float64MultiArray``) has no header. The alignment node publishes the
    outputs of one update back to back on publishers that publish nothing else, so the
    publication sequence numbers (rmw message info) of an update's misalignment and ellipsoid
    are equal: that pairs each ellipsoid with its misalignment and stamp. ``attitude``, when
    given, gets every ``/alignment/attitude`` message.
    """
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import QuaternionStamped
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    from msg_adapters import (diagnostic_array_to_dicts, ellipsoid_to_numpy,
                              quaternion_stamped_to_numpy)

    node = Node('demo_monitor', context=context)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)

    def on_misalignment(track: Track, msg: QuaternionStamped, info: dict) -> None:
        stamp_ns, q = quaternion_stamped_to_numpy(msg, expected_frame_id=track.reference)
        track.add(info['publication_sequence_number'], time.monotonic() - t0, stamp_ns=stamp_ns,
                  theta_rad=quat_to_rotvec(q))

    def on_ellipsoid(track: Track, msg: Float64MultiArray, info: dict) -> None:
        track.add(info['publication_sequence_number'], time.monotonic() - t0,
                  shape_rad2=ellipsoid_to_numpy(msg))

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for status in diagnostic_array_to_dicts(msg):
            for track in tracks.values():
                if status['name'] == f'{track.reference}-{track.name}':
                    track.frames = int(status['values'].get('frames', track.frames))

    for track in tracks.values():
        node.create_subscription(QuaternionStamped, f'/alignment/{track.name}/misalignment',
                                 partial(on_misalignment, track), qos)
        node.create_subscription(Float64MultiArray, f'/alignment/{track.name}/ellipsoid',
                                 partial(on_ellipsoid, track), qos)
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)
    if attitude is not None:
        def on_attitude(msg: QuaternionStamped) -> None:
            stamp_ns, q = quaternion_stamped_to_numpy(msg, expected_frame_id='icrf')
            attitude.add(time.monotonic() - t0, stamp_ns, q)

        node.create_subscription(QuaternionStamped, '/alignment/attitude', on_attitude, qos)
    return node


# -- the run ---------------------------------------------------------------------------------

def _open_context(domain_id: int) -> Any:
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    context = Context()
    # no rclpy signal handlers: Ctrl-C is a KeyboardInterrupt here, the children get their own
    rclpy.init(context=context, domain_id=domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    return context


def _foreign_nodes(node: Any, executor: Any, listen_s: float) -> list[str]:
    """Names of other nodes seen on the node's domain within ``listen_s``."""
    end = time.monotonic() + listen_s
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
    return [n for n in node.get_node_names() if n != node.get_name()]


def _status_line(track: Track) -> str:
    t_s, _, err, semi, _ = track.samples[-1]
    return (f't={t_s:5.1f}s {track.name} frame={len(track.samples):4d} '
            f'|θ̂−θ_true|={err:7.3f}″ largest semi-axis={float(np.max(semi)):8.3f}″ '
            f'contained={"yes" if track.contained_always else "NO"}')


def plot_convergence(tracks: dict[str, Track], path: Path, initial_bound_arcsec: float,
                     period_s: float, attitude: AttitudeTrack | None = None) -> None:
    """Error norm and ellipsoid semi-axes vs time, log y, one panel per aligned tracker; with
    ``attitude``, a last panel with its error rows (a), (d), (e) vs time (total ``|e|``).

    The prior (θ̂ = 0, P0 = r² I: error |θ_true|, every semi-axis r) is drawn one exposure
    period before the first estimate, so the first update's drop is visible as in the paper's
    figure.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    panels = len(tracks) + (attitude is not None)
    fig, axes = plt.subplots(panels, 1, figsize=(8.0, 3.6 * panels), squeeze=False)
    if attitude is not None:
        _plot_attitude(axes[-1, 0], attitude)
    for ax, track in zip(axes[:, 0], tracks.values()):
        if track.samples:
            t = np.array([track.samples[0][0] - period_s] + [s[0] for s in track.samples])
            err = np.array([float(np.linalg.norm(track.theta_true_rad)) * ARCSEC_PER_RAD] +
                           [s[2] for s in track.samples])
            semi = np.array([np.full(3, initial_bound_arcsec)] + [s[3] for s in track.samples])
            ax.semilogy(t, np.maximum(err, 1e-6), 'k-', lw=1.6,
                        label='|θ̂ − θ_true| (error norm)')
            for i, style in enumerate((':', '--', '-.')):
                ax.semilogy(t, semi[:, i], 'b' + style, lw=1.0,
                            label=f'ellipsoid semi-axis {i + 1}')
        ax.set_title(f'misalignment of {track.name} to {track.reference}')
        ax.set_xlabel('time since start, s')
        ax.set_ylabel('arcsec')
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(loc='center right', fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_attitude(ax: Any, attitude: AttitudeTrack) -> None:
    """The fused-attitude panel: (a), (d), (e) total error vs time since start, log y."""
    from startracker_align.benchmarks.attitude import plot_attitude_errors

    t_s = np.array([s[0] for s in attitude.samples])
    plot_attitude_errors(ax, t_s, attitude.errors_rad(), 'total',
                         f'attitude of {attitude.cfg.reference_tracker} in icrf: error |e|')
    ax.set_xlabel('time since start, s')
    if not attitude.samples:
        ax.text(0.5, 0.5, 'no fused attitude received', transform=ax.transAxes, ha='center')


def summarize(tracks: dict[str, Track], duration_s: float, extra: dict[str, Any]
              ) -> dict[str, Any]:
    """The ``summary.json`` content (see :func:`main`)."""
    out: dict[str, Any] = {'duration_s': float(duration_s), **extra, 'trackers': {}}
    for name, track in tracks.items():
        entry: dict[str, Any] = {
            'reference': track.reference,
            'exposures': len(track.samples),
            'frames_reported': track.frames,
            'contained': track.contained_always,
            'true_misalignment_arcsec': [float(x) for x in track.theta_true_rad * ARCSEC_PER_RAD],
        }
        if track.samples:
            t_s, _, err, semi, _ = track.samples[-1]
            entry.update(final_error_arcsec=err,
                         largest_semi_axis_arcsec=float(np.max(semi)),
                         semi_axes_arcsec=[float(x) for x in semi],
                         first_estimate_s=track.samples[0][0])
        else:
            entry.update(final_error_arcsec=None, largest_semi_axis_arcsec=None)
        out['trackers'][name] = entry
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='python -m startracker_align.demo',
        description='Two simulated star trackers and the alignment node as three ROS 2 '
                    'processes; prints the convergence, writes convergence.png and '
                    'summary.json.')
    parser.add_argument('--duration', type=float, default=30.0,
                        help='seconds of estimation, counted from the first estimate received '
                             '(default 30)')
    parser.add_argument('--startup-timeout', type=float, default=60.0,
                        help='give up when no estimate arrives within this many seconds of '
                             'starting the nodes (default 60)')
    parser.add_argument('--out', type=Path, default=Path('demo_out'),
                        help='output directory (default demo_out)')
    parser.add_argument('--params', default='alignment.yaml',
                        help='alignment parameter file, a name under config/ or a path '
                             '(default alignment.yaml; alignment_3trackers.yaml aligns st2 '
                             'and st3); the simulators use config/<tracker>.yaml')
    parser.add_argument('--rate-hz', type=float, default=None,
                        help='exposure rate of the simulators, Hz (default: their files, 10)')
    return parser


@dataclass
class _Monitor:
    """The monitor node on the domain the demo runs on, its context and executor."""

    domain_id: int
    context: Any
    node: Any
    executor: Any

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def _join_free_domain(tracks: dict[str, Track], attitude: AttitudeTrack, t0: float
                      ) -> _Monitor | None:
    """The monitor on a random domain of :data:`DEMO_DOMAIN_IDS` where no other node is seen
    (8 tries); ``None`` if every candidate is taken."""
    from rclpy.executors import SingleThreadedExecutor

    candidates = random.Random().sample(list(DEMO_DOMAIN_IDS), 8)
    for domain_id in candidates:
        context = _open_context(domain_id)
        node = make_monitor(context, tracks, t0, attitude)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        monitor = _Monitor(domain_id, context, node, executor)
        if not _foreign_nodes(node, executor, DOMAIN_PROBE_S):
            return monitor
        monitor.close()
    print(f'demo: no free ROS domain among {candidates}', file=sys.stderr)
    return None


def _start_nodes(cfg: AlignmentConfig, sim_files: Sequence[Path], params_path: Path,
                 state_file: Path, rate_hz: float | None, env: dict[str, str], log_dir: Path
                 ) -> list[NodeProcess]:
    """One ``star_tracker_sim`` per tracker, then ``alignment_node``."""
    rate = ['-p', f'rate_hz:={float(rate_hz)!r}'] if rate_hz else []
    nodes = [start_node(f'{t}_sim', 'star_tracker_sim',
                        ['-r', f'__node:={t}_sim', '--params-file', str(f), *rate], env, log_dir)
             for t, f in zip(cfg.all_trackers, sim_files)]
    nodes.append(start_node('alignment_node', 'alignment_node',
                            ['--params-file', str(params_path), '-p',
                             f'state_file:={state_file}'], env, log_dir))
    return nodes


def _watch(monitor: _Monitor, nodes: Sequence[NodeProcess], tracks: dict[str, Track],
           attitude: AttitudeTrack, ns: argparse.Namespace) -> list[str]:
    """Spin the monitor, one status line per second and tracker (and the fused attitude),
    until ``ns.duration`` s after the first estimate, a start-up timeout or a child's early
    exit (returned: the labels of the children that exited)."""
    t_start = time.monotonic()
    t_first: float | None = None  # first estimate received: the --duration clock starts
    next_print = None
    failed: list[str] = []
    try:
        while True:
            monitor.executor.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            failed = [n.label for n in nodes if n.process.poll() is not None]
            if failed:
                print(f'demo: {failed} exited early', file=sys.stderr)
                break
            if t_first is None:
                if any(t.samples for t in tracks.values()):
                    t_first = now
                elif now - t_start > ns.startup_timeout:
                    print(f'demo: no estimate within {ns.startup_timeout:g} s of starting the '
                          'nodes', file=sys.stderr)
                    break
            if t_first is not None and now - t_first >= ns.duration:
                break
            if t_first is not None and (next_print is None or now >= next_print):
                lines = [_status_line(t) for t in tracks.values() if t.samples]
                if attitude.samples:
                    lines.append(attitude.status_line())
                print('\n'.join(lines), flush=True)
                next_print = (now if next_print is None else next_print) + 1.0
    except KeyboardInterrupt:
        print('demo: interrupted, stopping the nodes', file=sys.stderr)
    return failed


def _print_results(summary: dict[str, Any], codes: dict[str, int], out: Path) -> None:
    for name, entry in summary['trackers'].items():
        if entry['final_error_arcsec'] is None:
            print(f'demo: {name}: no estimate received')
            continue
        print(f'demo: {name}: final |θ̂−θ_true| = {entry["final_error_arcsec"]:.3f}″, largest '
              f'semi-axis {entry["largest_semi_axis_arcsec"]:.3f}″, truth contained in every '
              f'ellipsoid: {"yes" if entry["contained"] else "NO"}, '
              f'{entry["exposures"]} exposures')
    att = summary['attitude']
    if att['fused_received']:
        rms = ', '.join(f'{k} {v:.2f}″' for k, v in att['rms_total_arcsec'].items())
        print(f'demo: fused attitude of {att["reference"]}, {att["fused_received"]} exposures, '
              f'rms |e|: {rms}')
    print(f'demo: exit codes {codes}; wrote {out / "convergence.png"} and '
          f'{out / "summary.json"}')


def _write_outputs(out: Path, tracks: dict[str, Track], attitude: AttitudeTrack,
                   duration_s: float, ok: bool, extra: dict[str, Any]) -> None:
    """``convergence.png`` and ``summary.json`` (with ``extra``, ``attitude`` and ``ok``), and
    the closing lines on stdout."""
    cfg, scenario = attitude.cfg, attitude.scenario
    plot_convergence(tracks, out / 'convergence.png', cfg.initial_bound_arcmin * 60.0,
                     scenario.period_ns / 1e9, attitude)
    firsts = [t.samples[0][0] for t in tracks.values() if t.samples]
    summary = summarize(tracks, duration_s, {
        **extra, 'time_to_first_estimate_s': min(firsts) if firsts else None})
    summary['attitude'] = attitude.summary()
    summary['ok'] = ok
    (out / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n', encoding='utf-8')
    _print_results(summary, extra['exit_codes'], out)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the demonstration; see the module docstring. Returns the exit status."""
    ns = build_parser().parse_args(argv)
    if not ns.duration > 0.0:
        build_parser().error(f'--duration: expected a positive number of seconds, got '
                             f'{ns.duration}')
    t_command = time.monotonic()
    params_path = Path(ns.params) if Path(ns.params).is_file() else config_path(ns.params)
    cfg = AlignmentConfig.from_yaml(params_path)
    sim_files = [config_path(f'{t}.yaml') for t in cfg.all_trackers]
    scenario = scenario_from_files(sim_files, ns.rate_hz)
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    state_file = out / 'alignment_state.json'
    state_file.unlink(missing_ok=True)
    tracks = {n: Track(n, cfg.reference_tracker,
                       scenario.true_misalignment_rotvec_rad(cfg.reference_tracker, n))
              for n in cfg.trackers}
    attitude = AttitudeTrack(cfg, scenario)

    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    monitor = _join_free_domain(tracks, attitude, t_command)
    if monitor is None:
        return 1
    sys.stdout.reconfigure(errors='replace')  # type: ignore[attr-defined]
    print(f'demo: ROS_DOMAIN_ID={monitor.domain_id} (LOCALHOST discovery); aligning '
          f'{list(cfg.trackers)} to {cfg.reference_tracker} ({params_path.name}); '
          f'logs in {out / "logs"}')
    nodes = _start_nodes(cfg, sim_files, params_path, state_file, ns.rate_hz,
                         child_environment(monitor.domain_id), out / 'logs')
    t_start = time.monotonic()
    failed = _watch(monitor, nodes, tracks, attitude, ns)
    run_s = time.monotonic() - t_start
    codes = stop_nodes(nodes)
    monitor.close()
    for n in nodes:
        if codes[n.label] != 0:
            tail = '\n'.join(n.log_text().splitlines()[-15:])
            print(f'demo: {n.label} exited with {codes[n.label]}; log tail:\n{tail}',
                  file=sys.stderr)

    ok = not failed and all(c == 0 for c in codes.values()) and all(
        t.samples for t in tracks.values())
    _write_outputs(out, tracks, attitude, ns.duration, ok, {
        'run_s': run_s,
        'ros_domain_id': monitor.domain_id,
        'params_file': str(params_path),
        'rate_hz': scenario.rate_hz,
        'exit_codes': codes,
        'state_file': str(state_file),
    })
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
