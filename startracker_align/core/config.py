"""Parameters of the alignment: the contract's names (docs/interfaces.md) plus ours.

One table, :data:`GLOBAL_PARAMETERS` and :data:`TRACKER_PARAMETERS`, is the single source for the
ROS node's parameter declarations (descriptions, ranges) and for the offline tools, which read the
same ROS 2 parameter YAML (``alignment_node: ros__parameters: ...``).

Parameters (unit, default, range or values):

- ``reference_tracker`` (–, ``st1``): the reference tracker's name.
- ``trackers`` (–, ``[st2]``): names aligned to the reference, each on its own.
- ``<name>.measurement_bound_arcsec`` (arcsec, 3.0, (0, 3600]): bound on one star's
  direction error.
- ``<name>.noise_sigma_arcsec`` (arcsec, bound / 6, (0, 3600]): 1-σ of the Gaussian part
  (the weights of gls/hybrid).
- ``<name>.noise_model`` (–, ``isotropic``): ``isotropic`` or ``polar_angles`` (the paper's
  α/β errors).
- ``<name>.nominal_relative_attitude`` (x y z w, absent): unit quaternion q_nom; absent or
  empty: from the first exposure's attitudes.
- ``initial_bound_arcmin`` (arcmin, 30.0, (0, 600]): P0 = r² I.
- ``pairing`` (–, ``all``): ``all`` or ``paper``.
- ``estimator`` (–, ``hybrid``): one of ``estimators.ESTIMATORS``.
- ``ellipsoid_criterion`` (–, ``volume``): ``volume`` or ``trace`` (guaranteed observer).
- ``misalignment_rate_bound_arcsec_s`` (arcsec/s, 0.0, [0, 100]): process model
  ``|w| <= rate·Δt``; 0 = constant misalignment.
- ``sync_tolerance_s`` (s, 0.001, [0, 1]): stamps of one exposure match within this.
- ``sync_timeout_s`` (s, 2.0, (0, 600]): an exposure still unmatched this long (in stamp
  time) is dropped.
- ``max_stars_per_frame`` (–, 100, [1, 10000]): larger clouds are refused before decoding.
- ``stamp_future_tolerance_s`` (s, 1.0, [0, 1e6]): stamps further ahead of the receive time
  are dropped.
- ``stamp_max_age_s`` (s, 0.0, [0, 1e9]): stamps older than receive time − this are
  dropped; 0 = off (bag replay).
- ``state_file`` (path, ``""``): where the estimate persists; empty = no persistence.
- ``publish_rate_limit_hz`` (Hz, 0.0, [0, 1000]): 0 = publish every update.

Declared by the ``alignment_node`` only (not read by the offline tools):

- ``state_save_period_s`` (s, 1.0, [0, 3600]): minimum time between two saves of
  ``state_file`` after updates; 0 = after every update.
- ``diagnostics_period_s`` (s, 1.0, [0.05, 60]): period of ``/diagnostics``; read-only.
- ``tracker_timeout_s`` (s, 2.0, [0.1, 3600]): a tracker silent for longer is reported
  (WARN) in ``/diagnostics``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .estimators import CRITERIA, ESTIMATORS
from .measurement import PAIRING_MODES

NOISE_MODELS = ("isotropic", "polar_angles")
NODE_ONLY_PARAMETERS = ("state_save_period_s", "diagnostics_period_s", "tracker_timeout_s",
                        "use_sim_time")
"""Parameters of the node's own scheduling: accepted in a parameter file and ignored here."""
NODE_ONLY_PREFIXES = ("qos_overrides.",)


@dataclass(frozen=True)
class ParameterSpec:
    """A parameter's name, type, default, description and numeric range."""

    name: str
    kind: type
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None


GLOBAL_PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("reference_tracker", str, "st1",
                  "name of the reference tracker <ref> (frame of θ and P)"),
    ParameterSpec("trackers", list, ["st2"], "trackers aligned to the reference, each on its own"),
    ParameterSpec("initial_bound_arcmin", float, 30.0,
                  "radius of the initial ball P0 = r² I, arcmin", 1e-6, 600.0),
    ParameterSpec("pairing", str, "all", "all: every cross pair; paper: l-th with l-th",
                  choices=PAIRING_MODES),
    ParameterSpec("estimator", str, "hybrid", "estimator published", choices=tuple(ESTIMATORS)),
    ParameterSpec("ellipsoid_criterion", str, "volume",
                  "guaranteed observer: minimal-volume or minimal-trace outer ellipsoid",
                  choices=CRITERIA),
    ParameterSpec("misalignment_rate_bound_arcsec_s", float, 0.0,
                  "bound on the drift rate of the misalignment, arcsec/s (0 = constant)",
                  0.0, 100.0),
    ParameterSpec("sync_tolerance_s", float, 0.001,
                  "stamps of one exposure match within this, s", 0.0, 1.0),
    ParameterSpec("sync_timeout_s", float, 2.0,
                  "unmatched exposures older than the newest stamp minus this are dropped, s",
                  1e-6, 600.0),
    ParameterSpec("max_stars_per_frame", int, 100,
                  "clouds with more points are refused before decoding", 1, 10000),
    ParameterSpec("stamp_future_tolerance_s", float, 1.0,
                  "stamps further ahead of the receive time are dropped, s", 0.0, 1e6),
    ParameterSpec("stamp_max_age_s", float, 0.0,
                  "stamps older than the receive time minus this are dropped, s (0 = off)",
                  0.0, 1e9),
    ParameterSpec("state_file", str, "", "estimate persistence file (empty = off)"),
    ParameterSpec("publish_rate_limit_hz", float, 0.0,
                  "maximum output rate per tracker, Hz (0 = every update)", 0.0, 1000.0),
)

TRACKER_PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("measurement_bound_arcsec", float, 3.0,
                  "bound on the error of one measured star vector, arcsec", 1e-6, 3600.0),
    ParameterSpec("noise_sigma_arcsec", float, float("nan"),
                  "1-sigma of the Gaussian part of one star's error per axis, arcsec "
                  "(NaN = measurement_bound_arcsec / 6)", 0.0, 3600.0),
    ParameterSpec("noise_model", str, "isotropic",
                  "isotropic: sigma on both tangent axes; polar_angles: sigma on azimuth and "
                  "off-boresight angle (the paper's model)", choices=NOISE_MODELS),
    ParameterSpec("nominal_relative_attitude", list, [],
                  "q_nom, orientation of <name> in <ref>, x y z w (empty = from the first "
                  "exposure's attitude quaternions)"),
)


@dataclass(frozen=True)
class TrackerConfig:
    """Per-tracker parameters (see the module table)."""

    name: str
    measurement_bound_arcsec: float = 3.0
    noise_sigma_arcsec: float = 0.5
    noise_model: str = "isotropic"
    nominal_relative_attitude: tuple[float, ...] | None = None


@dataclass(frozen=True)
class AlignmentConfig:
    """All parameters of one alignment (one reference, N aligned trackers)."""

    reference_tracker: str = "st1"
    trackers: tuple[str, ...] = ("st2",)
    tracker_configs: dict[str, TrackerConfig] = field(default_factory=dict)
    initial_bound_arcmin: float = 30.0
    pairing: str = "all"
    estimator: str = "hybrid"
    ellipsoid_criterion: str = "volume"
    misalignment_rate_bound_arcsec_s: float = 0.0
    sync_tolerance_s: float = 0.001
    sync_timeout_s: float = 2.0
    max_stars_per_frame: int = 100
    stamp_future_tolerance_s: float = 1.0
    stamp_max_age_s: float = 0.0
    state_file: str = ""
    publish_rate_limit_hz: float = 0.0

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
        ``{"st2": {"measurement_bound_arcsec": 3.0}}``); raises ``ValueError`` naming the key."""
        flat = _flatten(params)
        known = {p.name for p in GLOBAL_PARAMETERS}
        kw: dict[str, Any] = {}
        for spec in GLOBAL_PARAMETERS:
            if spec.name in flat:
                kw[spec.name] = _check(spec, flat[spec.name], spec.name)
        ref = kw.get("reference_tracker", "st1")
        trackers = tuple(kw.get("trackers", ["st2"]))
        _check_name(ref, "reference_tracker")
        for t in trackers:
            _check_name(t, "trackers")
        if ref in trackers:
            raise ValueError(
                f"trackers: the reference tracker {ref!r} cannot be aligned to itself")
        if len(set(trackers)) != len(trackers) or not trackers:
            raise ValueError(
                f"trackers: expected distinct names, at least one, got {list(trackers)}")
        tcs: dict[str, TrackerConfig] = {}
        for name in (ref, *trackers):
            tkw: dict[str, Any] = {}
            for spec in TRACKER_PARAMETERS:
                key = f"{name}.{spec.name}"
                if key in flat:
                    tkw[spec.name] = _check(spec, flat[key], key)
            bound = float(tkw.get("measurement_bound_arcsec", 3.0))
            sigma = float(tkw.get("noise_sigma_arcsec", float("nan")))
            if math.isnan(sigma):
                sigma = bound / 6.0
            if not sigma > 0.0:
                raise ValueError(f"{name}.noise_sigma_arcsec: expected > 0, got {sigma}")
            q = tkw.get("nominal_relative_attitude") or None
            if q is not None:
                if name == ref:
                    raise ValueError(
                        f"{name}.nominal_relative_attitude: not for the reference tracker")
                q = _check_quat(q, f"{name}.nominal_relative_attitude")
            tcs[name] = TrackerConfig(name, bound, sigma, tkw.get("noise_model", "isotropic"), q)
        unknown = [k for k in flat if k not in known and k.split(".", 1)[0] not in tcs
                   and k not in NODE_ONLY_PARAMETERS and not k.startswith(NODE_ONLY_PREFIXES)]
        if unknown:
            raise ValueError(f"unknown parameter(s): {sorted(unknown)}")
        kw["reference_tracker"] = ref
        kw["trackers"] = trackers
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


def extract_ros_parameters(doc: Any, node_name: str,
                           where: str = "parameters") -> dict[str, Any]:
    """The ``ros__parameters`` mapping of ``node_name`` (also ``/node_name``, ``/**``) in
    ``doc``."""
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: expected a mapping of node names")
    for key in (node_name, "/" + node_name, "/**"):
        sect = doc.get(key)
        if isinstance(sect, dict) and isinstance(sect.get("ros__parameters"), dict):
            return sect["ros__parameters"]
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


def _check_name(name: Any, key: str) -> None:
    if not isinstance(name, str) or not name or not name.replace("_", "").isalnum() \
            or name[0].isdigit():
        raise ValueError(f"{key}: expected a ROS name ([A-Za-z_][A-Za-z0-9_]*), got {name!r}")


def _check_quat(q: Any, key: str) -> tuple[float, ...]:
    a = np.asarray(q, dtype=np.float64)
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{key}: expected 4 finite numbers x y z w, got {q!r}")
    n = float(np.linalg.norm(a))
    if abs(n - 1.0) > 1e-6:
        raise ValueError(f"{key}: expected a unit quaternion, norm is {n:.9g}")
    return tuple(float(x) for x in a)


def _check(spec: ParameterSpec, value: Any, key: str) -> Any:
    if spec.kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{key}: expected a number, got {value!r}")
        v = float(value)
        if math.isnan(v) and math.isnan(spec.default):
            return v
        if not math.isfinite(v):
            raise ValueError(f"{key}: expected a finite number, got {value!r}")
    elif spec.kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{key}: expected an integer, got {value!r}")
        v = int(value)
    elif spec.kind is str:
        if not isinstance(value, str):
            raise ValueError(f"{key}: expected a string, got {value!r}")
        v = value
    elif spec.kind is list:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{key}: expected a list, got {value!r}")
        v = list(value)
    else:  # pragma: no cover
        raise TypeError(spec.kind)
    if spec.low is not None and v < spec.low:
        raise ValueError(f"{key}: expected >= {spec.low}, got {v!r}")
    if spec.high is not None and v > spec.high:
        raise ValueError(f"{key}: expected <= {spec.high}, got {v!r}")
    if spec.choices is not None and v not in spec.choices:
        raise ValueError(f"{key}: expected one of {list(spec.choices)}, got {v!r}")
    return v
