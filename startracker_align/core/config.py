"""Parameters of the alignment: the contract's names (docs/interfaces.md) plus ours.

The fields of :class:`AlignmentConfig` (global) and :class:`TrackerConfig` (per tracker, as
``<name>.<param>``) ARE the parameter table: each is declared with
:func:`~startracker_align.core.parameters.parameter` (default, description, unit, range,
choices, read-only), and :data:`GLOBAL_PARAMETERS` / :data:`TRACKER_PARAMETERS` are read back
from them. That one table drives the defaults, :meth:`AlignmentConfig.from_params` (the one
check, used by the ``alignment_node`` and the offline tools alike, which read the same ROS 2
parameter YAML ``alignment_node: ros__parameters: ...``), the node's ROS descriptors and
``--help``, and ``docs/parameters.md`` (generated: ``python -m
startracker_align.core.parameter_docs --write``). Parameters marked "node only" in the docs
schedule the node (saves, diagnostics, logs); the offline tools validate and ignore them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .estimators import CRITERIA, ESTIMATORS
from .measurement import NOISE_MODELS, PAIRING_MODES
from .names import validate_tracker_name
from .parameters import (ParameterSpec, VectorRule, check_known, parameter, specs_of)


@dataclass(frozen=True)
class TrackerConfig:
    """Per-tracker parameters ``<name>.<param>`` (fields after ``name``: the table rows)."""

    name: str
    measurement_bound_arcsec: float = parameter(
        3.0, "bound on the error of one measured star vector", unit="arcsec",
        low=0.0, high=3600.0, low_open=True)
    noise_sigma_arcsec: float = parameter(
        float("nan"), "1-sigma of the Gaussian part of one star's error per axis, the weights "
        "of gls/hybrid (NaN = measurement_bound_arcsec / 6)", unit="arcsec",
        low=0.0, high=3600.0, low_open=True, default_note="measurement_bound_arcsec / 6")
    noise_model: str = parameter(
        "isotropic", "isotropic: sigma on both tangent axes; polar_angles: sigma on azimuth and "
        "off-boresight angle (the paper's model)", choices=NOISE_MODELS)
    nominal_relative_attitude: tuple[float, ...] | None = parameter(
        (), "q_nom, orientation of <name> in <ref>, x y z w (empty = from the first exposure's "
        "attitude quaternions; not for the reference tracker)", items=float, length=4,
        vector=VectorRule.UNIT_QUATERNION, read_only=True, default_note="empty")

    def __post_init__(self) -> None:
        # empty: "not given" (q_nom from the first exposure)
        if not self.nominal_relative_attitude:
            object.__setattr__(self, "nominal_relative_attitude", None)
        # NaN: the documented default, one sixth of the bound (a bound of 6 sigma)
        if math.isnan(self.noise_sigma_arcsec):
            object.__setattr__(self, "noise_sigma_arcsec", self.measurement_bound_arcsec / 6.0)


@dataclass(frozen=True)
class AlignmentConfig:
    """All parameters of one alignment (one reference, N aligned trackers).

    ``tracker_configs`` holds the per-tracker parameters; every other field is a table row.
    """

    reference_tracker: str = parameter(
        "st1", "name of the reference tracker <ref> (frame of theta and P)",
        tracker_name=True, read_only=True)
    trackers: tuple[str, ...] = parameter(
        ("st2",), "trackers aligned to the reference, each on its own (distinct, at least one)",
        tracker_name=True, read_only=True)
    tracker_configs: dict[str, TrackerConfig] = field(default_factory=dict)
    initial_bound_arcmin: float = parameter(
        30.0, "radius of the initial ball P0 = r^2 I", unit="arcmin", low=0.0, high=600.0,
        low_open=True)
    pairing: str = parameter(
        "all", "all: every cross pair; paper: l-th with l-th", choices=PAIRING_MODES)
    estimator: str = parameter("hybrid", "estimator published", choices=tuple(ESTIMATORS))
    ellipsoid_criterion: str = parameter(
        "volume", "guaranteed observer: minimal-volume or minimal-trace outer ellipsoid",
        choices=CRITERIA)
    misalignment_rate_bound_arcsec_s: float = parameter(
        0.0, "bound on the drift rate of the misalignment, process model |w| <= rate * dt "
        "(0 = constant)", unit="arcsec/s", low=0.0, high=100.0)
    sync_tolerance_s: float = parameter(
        0.001, "stamps of one exposure match within this", unit="s", low=0.0, high=1.0)
    sync_timeout_s: float = parameter(
        2.0, "unmatched exposures older than the newest stamp minus this are dropped",
        unit="s", low=0.0, high=600.0, low_open=True)
    max_stars_per_frame: int = parameter(
        100, "clouds with more points are refused before decoding", low=1, high=10000)
    stamp_future_tolerance_s: float = parameter(
        1.0, "stamps further ahead of the receive time are dropped", unit="s",
        low=0.0, high=1e6)
    stamp_max_age_s: float = parameter(
        0.0, "stamps older than the receive time minus this are dropped (0 = off, bag "
        "replay)", unit="s", low=0.0, high=1e9)
    state_file: str = parameter(
        "", "estimate persistence file (empty = off)", unit="path", read_only=True)
    publish_rate_limit_hz: float = parameter(
        0.0, "maximum output rate per tracker (0 = every update)", unit="Hz",
        low=0.0, high=1000.0)
    fused_attitude: bool = parameter(
        True, "compute the fused attitude of the reference from the stars of all trackers, "
        "once every pair has taken an exposure (/alignment/attitude, core/attitude.py)")
    # -- node only: the alignment_node's scheduling; the offline tools ignore them ---------
    state_save_period_s: float = parameter(
        1.0, "node only: minimum time between two saves of state_file after updates "
        "(0 = after every update)", unit="s", low=0.0, high=3600.0)
    diagnostics_period_s: float = parameter(
        1.0, "node only: period of /diagnostics", unit="s", low=0.05, high=60.0,
        read_only=True)
    tracker_timeout_s: float = parameter(
        2.0, "node only: a tracker heard before and silent for longer than this is reported "
        "(WARN, /diagnostics), node clock", unit="s", low=0.1, high=3600.0)
    startup_grace_s: float = parameter(
        10.0, "node only: a tracker not heard at all this long after start-up is reported "
        "(WARN, /diagnostics); before, it is only waited for (INFO)", unit="s",
        low=0.0, high=3600.0)
    summary_period_s: float = parameter(
        10.0, "node only: period of the INFO summary line per pair (0 = off)", unit="s",
        low=0.0, high=3600.0, read_only=True)

    @property
    def all_trackers(self) -> tuple[str, ...]:
        """Reference first, then the aligned trackers."""
        return (self.reference_tracker, *self.trackers)

    def tracker(self, name: str) -> TrackerConfig:
        """Per-tracker parameters of ``name``."""
        return self.tracker_configs[name]

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> "AlignmentConfig":
        """Build and validate from a flat dict (``"st2.measurement_bound_arcsec": 3.0`` or nested
        ``{"st2": {"measurement_bound_arcsec": 3.0}}``); missing keys take the table's defaults.

        Raises:
            UnknownParameterError: (a ``ValueError``) names that are neither in the table (nor
                ``<name>.<param>`` of a configured tracker) nor ROS's own; the message names
                each with the nearest known name.
            ValueError: a value out of its type, range or choices, naming the key.
        """
        flat = _flatten(params)
        glob = {s.name: s for s in GLOBAL_PARAMETERS}
        ref = glob["reference_tracker"].check(flat.get("reference_tracker", "st1"),
                                              "reference_tracker")
        trackers = glob["trackers"].check(flat.get("trackers", ["st2"]), "trackers")
        if ref in trackers:
            raise ValueError(
                f"trackers: the reference tracker {ref!r} cannot be aligned to itself")
        if len(set(trackers)) != len(trackers) or not trackers:
            raise ValueError(
                f"trackers: expected distinct names, at least one, got {list(trackers)}")
        check_known(flat, known_parameter_names(ref, trackers))
        kw: dict[str, Any] = {name: spec.check(flat[name], name) for name, spec in glob.items()
                              if name in flat}
        kw["reference_tracker"], kw["trackers"] = ref, trackers
        tcs: dict[str, TrackerConfig] = {}
        for name in (ref, *trackers):
            tkw = {s.name: s.check(flat[f"{name}.{s.name}"], f"{name}.{s.name}")
                   for s in TRACKER_PARAMETERS if f"{name}.{s.name}" in flat}
            if name == ref and tkw.get("nominal_relative_attitude"):
                raise ValueError(
                    f"{name}.nominal_relative_attitude: not for the reference tracker")
            tcs[name] = TrackerConfig(name, **tkw)
        return cls(tracker_configs=tcs, **kw)

    @classmethod
    def from_yaml(cls, path: str | Path, node_name: str = "alignment_node") -> "AlignmentConfig":
        """Read a ROS 2 parameter YAML (the node's section, or ``/**``)."""
        import yaml

        text = Path(path).read_text(encoding="utf-8")
        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ValueError(f"{path}: not valid YAML ({exc.__class__.__name__})") from None
        return cls.from_params(extract_ros_parameters(doc, node_name, str(path)))


#: The global rows of the table (every :class:`AlignmentConfig` field but ``tracker_configs``).
GLOBAL_PARAMETERS: tuple[ParameterSpec, ...] = specs_of(AlignmentConfig)
#: The per-tracker rows, declared as ``<name>.<param>`` for every tracker.
TRACKER_PARAMETERS: tuple[ParameterSpec, ...] = specs_of(TrackerConfig)
#: Rows that schedule the node only (validated by ``from_params``, unused offline).
NODE_ONLY_PARAMETERS: tuple[str, ...] = ("state_save_period_s", "diagnostics_period_s",
                                         "tracker_timeout_s", "startup_grace_s",
                                         "summary_period_s")


def known_parameter_names(reference_tracker: str, trackers: tuple[str, ...]) -> list[str]:
    """Every parameter name of an alignment of ``trackers`` to ``reference_tracker``."""
    names = [s.name for s in GLOBAL_PARAMETERS]
    for t in (reference_tracker, *trackers):
        names += [f"{t}.{s.name}" for s in TRACKER_PARAMETERS
                  if not (t == reference_tracker and s.name == "nominal_relative_attitude")]
    # the reference's q_nom is a known name refused with its own reason by from_params
    names.append(f"{reference_tracker}.nominal_relative_attitude")
    return names


def extract_ros_parameters(doc: Any, node_name: str,
                           where: str = "parameters") -> dict[str, Any]:
    """The ``ros__parameters`` mapping of ``node_name`` (also ``/node_name``, ``/**``) in
    ``doc``."""
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: expected a mapping of node names")
    for key in (node_name, "/" + node_name, "/**"):
        sect = doc.get(key)
        params = sect.get("ros__parameters") if isinstance(sect, dict) else None
        if isinstance(params, dict):
            return params
    raise ValueError(f"{where}: no '{node_name}: ros__parameters:' section")


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


# kept importable from here (the nodes and older code import it from this module)
__all__ = ["AlignmentConfig", "CRITERIA", "GLOBAL_PARAMETERS", "NODE_ONLY_PARAMETERS",
           "NOISE_MODELS", "ParameterSpec", "TRACKER_PARAMETERS", "TrackerConfig",
           "extract_ros_parameters", "known_parameter_names", "validate_tracker_name"]
