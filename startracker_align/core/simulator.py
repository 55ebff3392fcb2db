"""Star-tracker scenario simulator: a deterministic function of ``(seed, tracker, k)``.

One *tracker* is described by a flat dictionary of parameters. The same keys are the ROS
parameters of the ``star_tracker_sim`` node (``config/st1.yaml``: ``/**: {ros__parameters: …}``)
and the entries of the multi-tracker scenario files
``startracker_align/core/data/scenarios/<name>.yaml`` (top-level scenario keys, then
``trackers:``, a list of per-tracker dictionaries; a scenario-level key may be given per tracker
too and the tracker's value wins).

Tracker parameters: the fields of :class:`TrackerSpec` are the table (default, unit, range,
meaning of every key; rendered in ``docs/parameters.md``). Every key is optional except
``tracker_name``; keys marked "only" are read by one mode and ignored otherwise; an
out-of-range or mistyped value, an unknown key (with the nearest known one suggested) or a
missing ``tracker_name`` raises ``ValueError`` naming the key.

Scenario-wide keys (one spacecraft, one clock): ``rate_hz``, ``seed``, ``profile``,
``profile_initial_xyzw``, ``profile_axis_body``, ``profile_rate_deg_s``, ``orbit_period_s``
and ``sun_direction_icrf`` must agree between the trackers of one :class:`Scenario`, so that
exposures of different trackers with the same ``k`` share the stamp and the spacecraft attitude.

Frames. ``v_icrf = R(q_body_in_icrf(t)) R(q_tracker_in_body_actual(t)) v_tracker``, with
``q_tracker_in_body_actual(t) = Exp(φ(t)) ∘ mounting_xyzw`` and the misalignment, constant unless
the time-variation keys are set,

    φ(t) = true_misalignment_rotvec_arcsec + a ⊙ sin(2π t / T) + r t      (arcsec, body frame)

(``t = stamp_ns / 1e9``; ``φ(0)`` is the constant part).
:meth:`Scenario.true_misalignment_rotvec_rad` and :meth:`Scenario.true_relative_attitude_xyzw`
take ``t_s`` and give the truth θ_true(t). The spacecraft attitude is a
deterministic function of the stamp, ``t = stamp_ns / 1e9``:
inertial ``q(t) = q0``; slew and orbit ``q(t) = q0 ∘ Exp(ω t a)`` (rotation about the body-fixed
axis ``a`` at rate ω = ``profile_rate_deg_s``, or 2π / ``orbit_period_s`` for orbit).

The paper's tracker model (``source: paper``; Efimenko 2013, section "РЕЗУЛЬТАТЫ ЧИСЛЕННОГО
МОДЕЛИРОВАНИЯ"), per star ``i`` of one exposure:

* ``α = a1 + (b1 − a1) ξ1``, ``a1 = π``, ``b1 = −π`` (azimuth uniform in [−π, π]);
* ``β = a2 + (b2 − a2) ξ2`` with ``a2 = +fov``, ``b2 = −fov``, ``fov = fov_half_angle_deg``.
  The paper prints ``a2 = π/(180·17)`` (0.059°), which cannot be meant for a tracker whose
  stars are tens of degrees apart from those of the other: we read it as a typo for a 17° full
  field, i.e. β uniform in [−8.5°, 8.5°] (a negative β is the same direction as α + π, |β|);
* true direction ``r_p = (cos α sin β, sin α sin β, cos β)`` in the tracker frame and catalogue
  vector ``r_I = R(Q_IP) r_p`` with the TRUE tracker attitude ``Q_IP``;
* measured ``r̃_p`` from ``α̃ = α + δα0 + k f1``, ``β̃ = β + δβ0 + k f2`` (``k`` =
  ``noise_sigma_arcsec``, ``f ~ N(0, 1)``);
* reported attitude ``Q̂_IP = Q_IP ∘ E``, ``e = e0 + ke ⊙ f_e`` per exposure. The paper writes
  ``E = (1, e/2)``, the first-order form; we use the exact unit quaternion
  ``E = rotvec_to_quat(e)`` (they differ by O(|e|²) ≈ 1e-8 rad here).
* ``star_id = 0`` and ``magnitude = NaN``: the paper's stars are not catalogue stars.

``source: catalog``: real BSC5 stars with ``V <= magnitude_limit`` inside the circular field
around the true boresight, brightest first, at most ``stars_per_frame``; ``star_id`` = HR,
``magnitude`` = V. Noise models (all map the true tracker-frame vector to the measured one):

* ``polar_angles``: the paper's α/β errors applied to the star's polar angles (for catalog stars
  their own ``α = atan2(y, x)``, ``β = atan2(hypot(x, y), z)``);
* ``isotropic``: a Gaussian tangent-plane error, σ per axis, no bias, applied along the geodesic
  (the angular error equals the tangent error's length exactly);
* ``bounded_uniform``: a tangent-plane error uniform in the disk of radius
  ``0.999 × noise_bound_arcsec``, applied along the geodesic, so the angle between measured and
  true vector never exceeds the bound.

Misidentification: with probability ``misid_rate_per_exposure`` one star of the exposure
(uniform) gets a wrong catalogue vector — catalog: a random other catalogue star brighter than
the limit within twice the field half-angle of the boresight, not already in the exposure (its
HR and V replace the star's); paper: the vector of a random direction drawn in the field.
The measured vector is left as it is. :meth:`TrackerSimulator.truth` tells which star.

Determinism: every exposure draws from its own generator
``numpy.random.default_rng([seed, zlib.crc32(tracker_name), k])`` in a fixed order (attitude
error, star geometry, measurement noise, misidentification), so an exposure depends on
``(parameters, k)`` only, not on what was simulated before, and changing
``misid_rate_per_exposure`` changes nothing but the misidentifications.
"""

from __future__ import annotations

import functools
import math
import os
import re
import zlib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import yaml
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from startracker_align.core import rotations as rot
from startracker_align.core.catalog import load_catalog
from startracker_align.core.names import validate_tracker_name
from startracker_align.core.parameters import (ParameterSpec, VectorRule, check_known,
                                               is_ros_parameter, parameter, specs_of)
from startracker_align.core.types import FloatArray, StarFrame, TrackerExposure

SOURCES: tuple[str, ...] = ("paper", "catalog")
NOISE_MODELS: tuple[str, ...] = ("polar_angles", "isotropic", "bounded_uniform")
PROFILES: tuple[str, ...] = ("inertial", "slew", "orbit")

#: Keys that describe the one spacecraft and its clock: equal for all trackers of a Scenario.
SCENARIO_WIDE_KEYS: tuple[str, ...] = (
    "rate_hz",
    "seed",
    "profile",
    "profile_initial_xyzw",
    "profile_axis_body",
    "profile_rate_deg_s",
    "orbit_period_s",
    "sun_direction_icrf",
)

#: Scenario-file keys that are not tracker parameters.
SCENARIO_META_KEYS: tuple[str, ...] = ("name", "description", "trackers")

#: Fraction of ``noise_bound_arcsec`` used as the radius of the bounded_uniform disk.
BOUNDED_MARGIN: float = 0.999

_SCENARIO_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]*$")


# ----------------------------------------------------------------------------------------------
# tracker specification: its fields are the parameter table (core.parameters)


def _where(tracker: str | None) -> str:
    return f" (tracker {tracker})" if tracker else ""


@dataclass(frozen=True)
class TrackerSpec:
    """Validated parameters of one simulated tracker; the fields are the parameter table
    (:data:`TRACKER_SPEC_PARAMETERS`, ``docs/parameters.md``).

    Construction validates every field (``ValueError`` naming the key) and normalises the
    quaternions and directions; vectors are stored as tuples of floats.
    """

    tracker_name: str = parameter(
        kind=str, description="tracker and frame name; topics /<name>/attitude and "
        "/<name>/stars", tracker_name=True, read_only=True)
    rate_hz: float = parameter(
        10.0, "exposure rate; stamps on the grid k * round(1e9 / rate_hz) ns", unit="Hz",
        low=0.0, high=1000.0, low_open=True, read_only=True)
    start_index: int = parameter(
        0, "first exposure index k a node publishes", low=0, high=2**62, read_only=True)
    seed: int = parameter(
        1, "random seed, equal for all trackers of one scenario", low=0, high=2**63 - 1,
        read_only=True)
    source: str = parameter(
        "paper", "paper: the paper's synthetic stars; catalog: real stars of the bundled BSC5",
        choices=SOURCES, read_only=True)
    mounting_xyzw: tuple[float, ...] = parameter(
        (0.0, 0.0, 0.0, 1.0), "DESIGN orientation of the tracker in the body frame, x y z w "
        "(normalised on load)", length=4, vector=VectorRule.UNIT_QUATERNION, normalise=True,
        read_only=True)
    true_misalignment_rotvec_arcsec: tuple[float, ...] = parameter(
        (0.0, 0.0, 0.0), "true mounting error phi, rotation vector in the BODY frame: "
        "R_actual = Exp(phi) R_design", unit="arcsec", length=3, max_norm=36000.0,
        read_only=True)
    misalignment_amplitude_arcsec: tuple[float, ...] = parameter(
        (0.0, 0.0, 0.0), "per-axis amplitude a of a sinusoid added to phi (body frame; the "
        "thermal case): phi(t) = phi0 + a sin(2 pi t / T) + r t", unit="arcsec", low=-3600.0,
        high=3600.0, length=3, read_only=True)
    misalignment_period_s: float = parameter(
        5400.0, "period T of that sinusoid", unit="s", low=1.0, high=1e7, read_only=True)
    misalignment_drift_arcsec_s: tuple[float, ...] = parameter(
        (0.0, 0.0, 0.0), "per-axis linear drift r of phi (body frame)", unit="arcsec/s",
        low=-100.0, high=100.0, length=3, read_only=True)
    fov_half_angle_deg: float = parameter(
        8.5, "half-angle of the circular field of view", unit="deg", low=0.0, high=45.0,
        low_open=True, read_only=True)
    stars_per_frame: int = parameter(
        10, "paper: exactly this many stars per exposure; catalog: at most this many "
        "(brightest first)", low=1, high=1000, read_only=True)
    magnitude_limit: float = parameter(
        6.0, "faintest visual magnitude kept, inclusive (catalog source only)", unit="mag",
        low=-2.0, high=10.0, read_only=True)
    noise_model: str = parameter(
        "polar_angles", "star direction error model (module docstring)", choices=NOISE_MODELS,
        read_only=True)
    noise_sigma_arcsec: float = parameter(
        0.5, "polar_angles: sigma of each of the two angle errors; isotropic: sigma per "
        "tangent axis; unused by bounded_uniform", unit="arcsec", low=0.0, high=3600.0,
        read_only=True)
    bias_azimuth_arcsec: float = parameter(
        1.0, "polar_angles only: constant azimuth error", unit="arcsec", low=-3600.0,
        high=3600.0, read_only=True)
    bias_off_axis_arcsec: float = parameter(
        1.0, "polar_angles only: constant off-boresight-angle error", unit="arcsec",
        low=-3600.0, high=3600.0, read_only=True)
    noise_bound_arcsec: float = parameter(
        3.0, "bounded_uniform only: error uniform in the tangent disk of radius "
        f"{BOUNDED_MARGIN:g} x this", unit="arcsec", low=0.0, high=3600.0, read_only=True)
    attitude_error_bias_arcsec: tuple[float, ...] = parameter(
        (-5.0, 5.0, -5.0), "e0, constant error of the reported attitude, tracker frame",
        unit="arcsec", low=-3600.0, high=3600.0, length=3, read_only=True)
    attitude_error_sigma_arcsec: tuple[float, ...] = parameter(
        (45.0, 45.0, 6.0), "ke, 1-sigma of the reported attitude error per tracker axis",
        unit="arcsec", low=0.0, high=3600.0, length=3, read_only=True)
    misid_rate_per_exposure: float = parameter(
        0.0, "probability that one star of an exposure carries a wrong catalogue vector",
        low=0.0, high=1.0, read_only=True)
    profile: str = parameter(
        "inertial", "spacecraft attitude profile", choices=PROFILES, read_only=True)
    profile_initial_xyzw: tuple[float, ...] = parameter(
        (0.0, 0.0, 0.0, 1.0), "orientation of the body in icrf at t = 0, x y z w (normalised "
        "on load)", length=4, vector=VectorRule.UNIT_QUATERNION, normalise=True,
        read_only=True)
    profile_axis_body: tuple[float, ...] = parameter(
        (0.0, 0.0, 1.0), "body-fixed rotation axis of the slew / orbit profile (normalised "
        "on load)", length=3, vector=VectorRule.DIRECTION, normalise=True, read_only=True)
    profile_rate_deg_s: float = parameter(
        0.0, "slew rate about the profile axis (slew profile only)", unit="deg/s",
        low=-30.0, high=30.0, read_only=True)
    orbit_period_s: float = parameter(
        5400.0, "orbit profile: rate 360 / orbit_period_s deg/s", unit="s", low=60.0,
        high=1e7, read_only=True)
    sun_direction_icrf: tuple[float, ...] = parameter(
        (1.0, 0.0, 0.0), "direction of the Sun in icrf (normalised on load)", length=3,
        vector=VectorRule.DIRECTION, normalise=True, read_only=True)
    sun_exclusion_deg: float = parameter(
        0.0, "a boresight within this angle of the Sun blinds the tracker (0 stars); 0 = off",
        unit="deg", low=0.0, high=180.0, high_open=True, read_only=True)

    def __post_init__(self) -> None:
        name = self.tracker_name
        validate_tracker_name(name, "tracker parameter `tracker_name`")
        where = _where(name)
        for spec in TRACKER_SPEC_PARAMETERS[1:]:
            value = spec.check(getattr(self, spec.name), f"tracker parameter `{spec.name}`{where}")
            object.__setattr__(self, spec.name, value)

    @classmethod
    def param_names(cls) -> tuple[str, ...]:
        """All parameter keys, in table order."""
        return tuple(s.name for s in specs_of(cls))

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        """``{key: default}`` for every key but ``tracker_name`` (vectors as lists)."""
        return {s.name: s.ros_default() for s in specs_of(cls) if not s.required}

    @classmethod
    def from_params(cls, d: Mapping[str, Any]) -> "TrackerSpec":
        """Build from a flat parameter dictionary (ROS ``ros__parameters`` or a scenario entry).

        Missing keys take their defaults; the parameters ROS itself uses (``use_sim_time``,
        ``qos_overrides.*``) are ignored. Raises ``UnknownParameterError`` (a ``ValueError``)
        naming each unknown key with the nearest known one, ``ValueError`` for a missing
        ``tracker_name`` or an invalid value, naming the key.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"expected a mapping of tracker parameters, got {type(d).__name__}")
        check_known((str(k) for k in d), cls.param_names(), what="tracker parameter")
        if "tracker_name" not in d:
            raise ValueError("tracker parameter `tracker_name` is required but missing")
        return cls(**{k: v for k, v in d.items() if not is_ros_parameter(k)})

    def to_params(self) -> dict[str, Any]:
        """The flat parameter dictionary (vectors as lists); ``from_params`` inverts it."""
        return {
            f.name: list(getattr(self, f.name)) if isinstance(getattr(self, f.name), tuple)
            else getattr(self, f.name)
            for f in fields(self)
        }

    @property
    def period_ns(self) -> int:
        """Exposure period on the stamp grid, ns: ``round(1e9 / rate_hz)``."""
        return int(round(1e9 / self.rate_hz))

    @property
    def misalignment_varies(self) -> bool:
        """Whether φ depends on time (a sinusoid or a drift is set)."""
        return bool(any(self.misalignment_amplitude_arcsec)
                    or any(self.misalignment_drift_arcsec_s))

    def misalignment_rotvec_arcsec(self, t_s: float = 0.0) -> FloatArray:
        """``(3,)`` φ(t) = φ0 + a ⊙ sin(2π t / T) + r t (arcsec, body frame)."""
        phi = np.asarray(self.true_misalignment_rotvec_arcsec, dtype=np.float64)
        if not self.misalignment_varies:
            return phi
        t = float(t_s)
        phase = 2.0 * math.pi * t / self.misalignment_period_s
        return (phi + np.asarray(self.misalignment_amplitude_arcsec) * math.sin(phase)
                + np.asarray(self.misalignment_drift_arcsec_s) * t)

    def mounting_actual_at(self, t_s: float) -> FloatArray:
        """``(4,)`` actual orientation of the tracker in the body at ``t_s``:
        ``Exp(φ(t)) ∘ mounting_xyzw``."""
        phi_rad = rot.arcsec_to_rad(self.misalignment_rotvec_arcsec(t_s))
        q = rot.quat_multiply(rot.rotvec_to_quat(phi_rad), np.asarray(self.mounting_xyzw))
        return rot.quat_canonical(q / np.linalg.norm(q))

    @property
    def mounting_actual_xyzw(self) -> FloatArray:
        """``(4,)`` actual orientation of the tracker in the body at t = 0:
        ``Exp(φ(0)) ∘ mounting_xyzw``."""
        return self.mounting_actual_at(0.0)

    @property
    def mounting_design_xyzw(self) -> FloatArray:
        """``(4,)`` design orientation of the tracker in the body (``mounting_xyzw``)."""
        return rot.quat_canonical(np.asarray(self.mounting_xyzw, dtype=np.float64))

    @property
    def profile_rate_rad_s(self) -> float:
        """Body rotation rate of the profile, rad/s (0 for inertial)."""
        if self.profile == "slew":
            return math.radians(self.profile_rate_deg_s)
        if self.profile == "orbit":
            return 2.0 * math.pi / self.orbit_period_s
        return 0.0


#: The simulator's parameter table, read from the :class:`TrackerSpec` fields.
TRACKER_SPEC_PARAMETERS: tuple[ParameterSpec, ...] = specs_of(TrackerSpec)

#: The ``star_tracker_sim`` node's own row (not a TrackerSpec key).
MAX_EXPOSURES = ParameterSpec(
    "max_exposures", int, 0, "node only: stop publishing after this many exposures and idle "
    "until shut down (0 = unlimited)", 0, 2**62, read_only=True)

#: The ``star_tracker_sim`` node's parameter table: the TrackerSpec rows, then its own.
SIMULATOR_NODE_PARAMETERS: tuple[ParameterSpec, ...] = (*TRACKER_SPEC_PARAMETERS, MAX_EXPOSURES)


def spacecraft_attitude_xyzw(spec: "TrackerSpec | Scenario", t_s: float) -> FloatArray:
    """``(4,)`` orientation of the spacecraft body in ``icrf`` at time ``t_s`` (s, stamp time).

    inertial: ``q0``; slew / orbit: ``q0 ∘ Exp(ω t_s a)`` with the body-fixed axis ``a``
    (``profile_axis_body``) and ``ω`` = :attr:`TrackerSpec.profile_rate_rad_s`. Canonical
    (``w >= 0``). A :class:`Scenario` may be passed: its spacecraft keys are common.
    """
    if isinstance(spec, Scenario):
        spec = spec.trackers[0]
    t = float(t_s)
    if not math.isfinite(t):
        raise ValueError(f"Expected a finite `t_s`, got {t_s!r}.")
    q0 = np.asarray(spec.profile_initial_xyzw, dtype=np.float64)
    omega = spec.profile_rate_rad_s
    if omega == 0.0:
        return rot.quat_canonical(q0)
    turn = rot.rotvec_to_quat(np.asarray(spec.profile_axis_body) * (omega * t))
    return rot.quat_canonical(rot.quat_multiply(q0, turn))


# ----------------------------------------------------------------------------------------------
# scenario


@dataclass(frozen=True)
class Scenario:
    """A set of trackers on one spacecraft.

    Attributes:
        name: scenario name (file stem for ``startracker_align/core/data/scenarios/<name>.yaml``).
        trackers: the tracker specifications, in file order; names unique.
        description: free text from the scenario file.
    """

    name: str
    trackers: tuple[TrackerSpec, ...]
    description: str = ""

    def __post_init__(self) -> None:
        trackers = tuple(self.trackers)
        if not trackers or not all(isinstance(t, TrackerSpec) for t in trackers):
            raise ValueError(
                f"scenario {self.name!r}: expected a non-empty sequence of TrackerSpec, "
                f"got {self.trackers!r}"
            )
        names = [t.tracker_name for t in trackers]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"scenario {self.name!r}: tracker names must be unique, got {dup} "
                             "more than once")
        first = trackers[0]
        for t in trackers[1:]:
            for key in SCENARIO_WIDE_KEYS:
                if getattr(t, key) != getattr(first, key):
                    raise ValueError(
                        f"scenario {self.name!r}: tracker parameter `{key}` is scenario-wide "
                        f"(one spacecraft, one clock) but differs: {first.tracker_name} has "
                        f"{getattr(first, key)!r}, {t.tracker_name} has {getattr(t, key)!r}"
                    )
        object.__setattr__(self, "trackers", trackers)

    @property
    def tracker_names(self) -> tuple[str, ...]:
        """Tracker names, in file order."""
        return tuple(t.tracker_name for t in self.trackers)

    @property
    def rate_hz(self) -> float:
        """Common exposure rate, Hz."""
        return self.trackers[0].rate_hz

    @property
    def period_ns(self) -> int:
        """Common exposure period, ns."""
        return self.trackers[0].period_ns

    @property
    def seed(self) -> int:
        """Common random seed."""
        return self.trackers[0].seed

    def tracker(self, name: str) -> TrackerSpec:
        """The specification of tracker ``name``; ``KeyError`` listing the known names."""
        for t in self.trackers:
            if t.tracker_name == name:
                return t
        raise KeyError(f"scenario {self.name!r} has no tracker {name!r}; it has "
                       f"{list(self.tracker_names)}")

    def spacecraft_attitude_xyzw(self, t_s: float) -> FloatArray:
        """``(4,)`` orientation of the body in ``icrf`` at ``t_s`` (see module function)."""
        return spacecraft_attitude_xyzw(self.trackers[0], t_s)

    def true_relative_attitude_xyzw(self, ref: str, name: str, t_s: float = 0.0) -> FloatArray:
        """``(4,)`` true orientation of ``name`` in ``ref`` (actual mountings at ``t_s``),
        canonical."""
        q_ref = self.tracker(ref).mounting_actual_at(t_s)
        q_name = self.tracker(name).mounting_actual_at(t_s)
        return rot.quat_canonical(rot.quat_multiply(rot.quat_conjugate(q_ref), q_name))

    def nominal_relative_attitude_xyzw(self, ref: str, name: str) -> FloatArray:
        """``(4,)`` q_nom: orientation of ``name`` in ``ref`` from the design mountings."""
        q_ref = self.tracker(ref).mounting_design_xyzw
        q_name = self.tracker(name).mounting_design_xyzw
        return rot.quat_canonical(rot.quat_multiply(rot.quat_conjugate(q_ref), q_name))

    def true_misalignment_rotvec_rad(self, ref: str, name: str, t_s: float = 0.0
                                     ) -> FloatArray:
        """``(3,)`` θ_true(t) (rad, ``ref`` frame) with ``R(q_rel_true(t)) = Exp(θ) R(q_nom)``."""
        q_rel = self.true_relative_attitude_xyzw(ref, name, t_s)
        q_nom = self.nominal_relative_attitude_xyzw(ref, name)
        return rot.quat_to_rotvec(rot.quat_multiply(q_rel, rot.quat_conjugate(q_nom)))

    def simulator(self, name: str) -> "TrackerSimulator":
        """A :class:`TrackerSimulator` for tracker ``name``."""
        return TrackerSimulator(self.tracker(name))


def scenario_from_tracker_params(params_list: Sequence[Mapping[str, Any]],
                                 name: str = "custom") -> Scenario:
    """A :class:`Scenario` from flat per-tracker parameter dictionaries (e.g. the
    ``ros__parameters`` of several ``star_tracker_sim`` parameter files)."""
    if isinstance(params_list, Mapping) or not isinstance(params_list, Sequence):
        raise ValueError(
            f"expected a list of tracker parameter dictionaries, got {type(params_list).__name__}"
        )
    return Scenario(name=name, trackers=tuple(TrackerSpec.from_params(p) for p in params_list))


def tracker_params_from_ros_yaml(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The ``ros__parameters`` dictionaries of a ROS 2 parameter file, in file order.

    ``{"/**": {"ros__parameters": {...}}}`` yields one dictionary; a file with several node
    entries yields one per entry. ``ValueError`` if the file has no ``ros__parameters``.
    """
    with open(path, encoding="utf-8") as f:
        doc = yaml.safe_load(f)
    if not isinstance(doc, Mapping):
        raise ValueError(f"{path}: expected a ROS 2 parameter file (a mapping), got {doc!r}")
    out: list[dict[str, Any]] = []

    def walk(node: Any) -> None:
        if isinstance(node, Mapping):
            if "ros__parameters" in node:
                params = node["ros__parameters"]
                if not isinstance(params, Mapping):
                    raise ValueError(f"{path}: `ros__parameters` must be a mapping")
                out.append(dict(params))
            else:
                for v in node.values():
                    walk(v)

    walk(doc)
    if not out:
        raise ValueError(f"{path}: no `ros__parameters` entry found")
    return out


def _scenario_dirs() -> list[Any]:
    """Where scenario names are looked up: package data, then the source tree, then the
    ament share directories on ``AMENT_PREFIX_PATH`` (an installed ROS package)."""
    dirs: list[Any] = [resources.files("startracker_align.core").joinpath("data")
                       .joinpath("scenarios")]
    dirs.append(Path(__file__).resolve().parents[2] / "config" / "scenarios")
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            dirs.append(Path(prefix) / "share" / "startracker_align" / "config" / "scenarios")
    return dirs


def available_scenarios() -> list[str]:
    """Names of the scenarios that :func:`load_scenario` finds by name."""
    names: set[str] = set()
    for d in _scenario_dirs():
        try:
            for entry in d.iterdir():
                if entry.name.endswith(".yaml"):
                    names.add(entry.name[: -len(".yaml")])
        except (FileNotFoundError, NotADirectoryError, OSError):
            continue
    return sorted(names)


def _read_scenario_text(name_or_path: str) -> tuple[str, str]:
    """``(text, default_name)`` of the scenario file."""
    p = Path(name_or_path)
    looks_like_path = (p.suffix in (".yaml", ".yml") or os.sep in name_or_path
                       or "/" in name_or_path)
    if looks_like_path:
        if not p.is_file():
            raise ValueError(f"scenario file {name_or_path!r} does not exist")
        return p.read_text(encoding="utf-8"), p.stem
    if not _SCENARIO_NAME_RE.match(name_or_path):
        raise ValueError(f"expected a scenario name or a .yaml path, got {name_or_path!r}")
    for d in _scenario_dirs():
        entry = d.joinpath(f"{name_or_path}.yaml")
        try:
            if entry.is_file():
                return entry.read_text(encoding="utf-8"), name_or_path
        except OSError:
            continue
    raise ValueError(
        f"no scenario named {name_or_path!r}; available: {available_scenarios()}"
    )


def load_scenario(name_or_path: str, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Load the package data ``startracker_align/core/data/scenarios/<name>.yaml`` or a YAML
    path.

    File layout: scenario keys ``name``, ``description``, any tracker key (the scenario-level
    value of that key), and ``trackers``: a list of per-tracker dictionaries.

    Precedence, lowest first: TrackerSpec defaults < scenario-level keys < the tracker's own
    keys < ``overrides`` tracker keys (applied to every tracker) < ``overrides["trackers"]
    [<name>]`` (a mapping of per-tracker overrides). ``overrides["name"]`` and
    ``overrides["description"]`` replace the scenario's. Example:
    ``load_scenario("paper", {"seed": 7, "trackers": {"st2": {"misid_rate_per_exposure": 0.1}}})``.
    """
    if not isinstance(name_or_path, (str, os.PathLike)):
        raise ValueError(f"expected a scenario name or path, got {name_or_path!r}")
    text, default_name = _read_scenario_text(os.fspath(name_or_path))
    doc = yaml.safe_load(text)
    if not isinstance(doc, Mapping):
        raise ValueError(
            f"scenario {name_or_path!r}: expected a mapping at top level, got {doc!r}")
    ov = dict(overrides or {})
    tracker_keys = set(TrackerSpec.param_names()) - {"tracker_name"}
    allowed_top = tracker_keys | set(SCENARIO_META_KEYS)
    for label, mapping in (("scenario file", doc), ("overrides", ov)):
        unknown = sorted(str(k) for k in mapping if k not in allowed_top)
        if unknown:
            raise ValueError(
                f"scenario {name_or_path!r}: unknown key(s) {unknown} in the {label}; expected "
                f"{sorted(SCENARIO_META_KEYS)} or tracker keys {sorted(tracker_keys)}"
            )
    entries = doc.get("trackers")
    if (not isinstance(entries, list) or not entries
            or not all(isinstance(e, Mapping) for e in entries)):
        raise ValueError(
            f"scenario {name_or_path!r}: `trackers` must be a non-empty list of mappings, "
            f"got {entries!r}"
        )
    per_tracker_ov = ov.get("trackers", {}) or {}
    if not isinstance(per_tracker_ov, Mapping):
        raise ValueError(f"overrides[`trackers`] must map tracker names to parameter dicts, "
                         f"got {per_tracker_ov!r}")
    names_in_file = [e.get("tracker_name") for e in entries]
    missing = sorted(str(n) for n in per_tracker_ov if n not in names_in_file)
    if missing:
        raise ValueError(f"overrides[`trackers`] names unknown tracker(s) {missing}; the "
                         f"scenario has {names_in_file}")
    scenario_level = {k: v for k, v in doc.items() if k in tracker_keys}
    global_ov = {k: v for k, v in ov.items() if k in tracker_keys}
    specs = []
    for entry in entries:
        params = {**scenario_level, **dict(entry), **global_ov,
                  **dict(per_tracker_ov.get(entry.get("tracker_name"), {}) or {})}
        specs.append(TrackerSpec.from_params(params))
    name = ov.get("name", doc.get("name", default_name))
    description = ov.get("description", doc.get("description", "")) or ""
    if not isinstance(name, str) or not name:
        raise ValueError(f"scenario `name` must be a non-empty string, got {name!r}")
    if not isinstance(description, str):
        raise ValueError(f"scenario `description` must be a string, got {description!r}")
    return Scenario(name=name, trackers=tuple(specs), description=description.strip())


# ----------------------------------------------------------------------------------------------
# simulation


@dataclass(frozen=True)
class _BrightSky:
    """Catalogue stars with V <= limit, sorted brightest first (ties by HR), with a KD-tree."""

    hr: NDArray[np.uint32]
    unit_icrf: FloatArray
    vmag: NDArray[np.float32]
    tree: cKDTree


@functools.lru_cache(maxsize=8)
def _bright_sky(magnitude_limit: float) -> _BrightSky:
    cat = load_catalog()
    keep = np.flatnonzero(cat.vmag <= np.float32(magnitude_limit))
    order = keep[np.lexsort((cat.hr[keep], cat.vmag[keep]))]
    unit = np.ascontiguousarray(cat.unit_icrf[order])
    return _BrightSky(hr=cat.hr[order], unit_icrf=unit, vmag=cat.vmag[order],
                      tree=cKDTree(unit))


def _cone_sorted(sky: _BrightSky, axis: FloatArray, half_angle_rad: float) -> NDArray[np.int64]:
    """Indices into ``sky`` within the cone, brightest first (``sky`` is brightness-sorted)."""
    chord = min(2.0, 2.0 * math.sin(0.5 * half_angle_rad)) * (1.0 + 1e-9) + 1e-12
    idx = np.asarray(sky.tree.query_ball_point(axis, chord), dtype=np.int64)
    if idx.size == 0:
        return idx
    idx.sort()
    return idx[sky.unit_icrf[idx] @ axis >= math.cos(half_angle_rad)]


def _left_product_matrix(p: FloatArray) -> FloatArray:
    """``(4, 4)`` matrix ``L(p)`` with ``L(p) q = p ∘ q`` for every ``q``.

    The Hamilton product is linear in its right factor, so the columns of ``L(p)`` are the
    products of ``p`` with the basis quaternions, computed by :func:`rotations.quat_multiply`
    itself (no product formula is restated here).
    """
    return rot.quat_multiply(np.asarray(p, dtype=np.float64)[None, :], np.eye(4)).T


def _polar_angles(v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Azimuth ``atan2(y, x)`` and off-axis angle ``atan2(hypot(x, y), z)`` of ``(m, 3)``."""
    return np.arctan2(v[:, 1], v[:, 0]), np.arctan2(np.hypot(v[:, 0], v[:, 1]), v[:, 2])


def _tangent_step(v: FloatArray, d1: FloatArray, d2: FloatArray) -> FloatArray:
    """Move unit vectors ``v`` ``(m, 3)`` along the geodesic by the tangent vector
    ``d = d1 e_β + d2 e_α`` (rad): ``cos|d| v + sin|d| d/|d|``, so the angle moved is ``|d|``.

    ``e_β = (cos α cos β, sin α cos β, -sin β)`` and ``e_α = (-sin α, cos α, 0)`` are the unit
    tangents along increasing off-axis angle and azimuth (at the boresight: x and y).
    """
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    rho = np.hypot(x, y)                       # sin β
    at_pole = rho < 1e-15
    safe = np.where(at_pole, 1.0, rho)
    c = np.where(at_pole, 1.0, x / safe)       # cos α
    s = np.where(at_pole, 0.0, y / safe)       # sin α
    angle = np.hypot(d1, d2)
    k = np.sinc(angle / np.pi)                 # sin|d| / |d|, 1 at 0
    cos_a = np.cos(angle)
    return np.stack([cos_a * x + k * (d1 * c * z - d2 * s),
                     cos_a * y + k * (d1 * s * z + d2 * c),
                     cos_a * z - k * (d1 * rho)], axis=-1)


@dataclass(frozen=True)
class ExposureTruth:
    """Ground truth of one simulated exposure.

    Attributes:
        stamp_ns: the exposure's stamp.
        body_attitude_xyzw: ``(4,)`` body in ``icrf``.
        attitude_xyzw: ``(4,)`` TRUE tracker in ``icrf`` (actual mounting).
        attitude_error_rotvec_rad: ``(3,)`` e with Q̂_IP = Q_IP ∘ Exp(e).
        true_tracker_unit: ``(m, 3)`` noise-free star vectors, tracker frame.
        true_catalog_unit: ``(m, 3)`` their true catalogue vectors (``icrf``, before any
            misidentification).
        true_star_id: ``(m,)`` uint32.
        azimuth_rad, off_axis_rad: ``(m,)`` the true polar angles α, β the noise was applied to
            (paper mode: the drawn, signed β in [-fov, fov]).
        misidentified_index: row of the misidentified star, -1 if none.
        blinded: the Sun in the exclusion cone (no star).
    """

    stamp_ns: int
    body_attitude_xyzw: FloatArray
    attitude_xyzw: FloatArray
    attitude_error_rotvec_rad: FloatArray
    true_tracker_unit: FloatArray
    true_catalog_unit: FloatArray
    true_star_id: NDArray[np.uint32]
    azimuth_rad: FloatArray
    off_axis_rad: FloatArray
    misidentified_index: int
    blinded: bool


@dataclass(frozen=True)
class _TrueStars:
    """The stars in the field before any noise (internal to :class:`TrackerSimulator`)."""

    alpha: Any                          # (m,) true azimuths, rad
    beta: Any                           # (m,) true off-boresight angles, rad
    true_tracker: FloatArray | None     # (m, 3) tracker frame (catalog source), else None
    true_icrf: FloatArray | None        # (m, 3) icrf (catalog source), else None
    star_id: NDArray[np.uint32]
    magnitude: NDArray[np.float32]
    sky_index: NDArray[np.int64]        # rows of the bundled catalogue (catalog source)
    boresight_icrf: FloatArray
    blinded: bool


class TrackerSimulator:
    """Simulated star tracker: exposure ``k`` is a pure function of the spec and ``k``.

    ``TrackerSimulator(spec)`` or ``TrackerSimulator(scenario, "st2")``.
    """

    def __init__(self, spec: TrackerSpec | Scenario, name: str | None = None) -> None:
        if isinstance(spec, Scenario):
            if name is None:
                raise ValueError("TrackerSimulator(scenario, name): the tracker name is missing")
            spec = spec.tracker(name)
        elif not isinstance(spec, TrackerSpec):
            raise ValueError(f"expected a TrackerSpec or a Scenario, got {type(spec).__name__}")
        elif name is not None and name != spec.tracker_name:
            raise ValueError(f"name {name!r} does not match spec.tracker_name "
                             f"{spec.tracker_name!r}")
        self.spec: TrackerSpec = spec
        self.name: str = spec.tracker_name
        self.period_ns: int = spec.period_ns
        self._crc = zlib.crc32(spec.tracker_name.encode("utf-8"))
        self._q_mount = spec.mounting_actual_xyzw
        self._r_mount = rot.quat_to_matrix(self._q_mount)
        self._fov_rad = math.radians(spec.fov_half_angle_deg)
        self._sigma_rad = float(rot.arcsec_to_rad(spec.noise_sigma_arcsec))
        self._bias_alpha_rad = float(rot.arcsec_to_rad(spec.bias_azimuth_arcsec))
        self._bias_beta_rad = float(rot.arcsec_to_rad(spec.bias_off_axis_arcsec))
        self._bound_rad = float(rot.arcsec_to_rad(spec.noise_bound_arcsec)) * BOUNDED_MARGIN
        self._e0_rad = rot.arcsec_to_rad(spec.attitude_error_bias_arcsec)
        self._ke_rad = rot.arcsec_to_rad(spec.attitude_error_sigma_arcsec)
        self._sun = np.asarray(spec.sun_direction_icrf, dtype=np.float64)
        self._cos_sun_excl = (math.cos(math.radians(spec.sun_exclusion_deg))
                              if spec.sun_exclusion_deg > 0.0 else None)
        self._omega = spec.profile_rate_rad_s
        self._q0 = np.asarray(spec.profile_initial_xyzw, dtype=np.float64)
        self._axis = np.asarray(spec.profile_axis_body, dtype=np.float64)
        self._sky = _bright_sky(spec.magnitude_limit) if spec.source == "catalog" else None
        # Constant left factors as 4x4 matrices (see _left_product_matrix): the per-exposure
        # products then cost one small matmul each.
        self._l_q0 = _left_product_matrix(self._q0)
        self._l_mount = _left_product_matrix(self._q_mount)
        self._q_body_static: FloatArray | None = None
        if self._omega == 0.0 and not spec.misalignment_varies:
            q_body = rot.quat_canonical(self._q0)
            q_true = rot.quat_canonical(rot.quat_multiply(q_body, self._q_mount))
            self._q_body_static = q_body
            self._q_true_static = q_true
            self._r_true_static = rot.quat_to_matrix(q_true)
            self._l_true_static = _left_product_matrix(q_true)

    def stamp_ns(self, k: int) -> int:
        """Stamp of exposure ``k``, ns: ``k * period_ns``."""
        return self._check_k(k) * self.period_ns

    @staticmethod
    def _check_k(k: int) -> int:
        if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)) or k < 0:
            raise ValueError(f"Expected an exposure index k: integer >= 0, got {k!r}.")
        return int(k)

    def _attitudes(self, stamp_ns: int, e_rad: FloatArray
                   ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(q_body_in_icrf, q_tracker_in_icrf, R(q_tracker_in_icrf), q_reported)``.

        ``q_body = q0 ∘ Exp(ω t a)``, ``q_true = q_body ∘ q_mount``,
        ``q_reported = q_true ∘ Exp(e)`` (the hot path of every exposure: constant left
        factors are applied as matrices, the independent products share one call).
        """
        if self._q_body_static is not None:
            q_rep = rot.quat_canonical(self._l_true_static @ rot.rotvec_to_quat(e_rad))
            return self._q_body_static, self._q_true_static, self._r_true_static, q_rep
        t_s = stamp_ns / 1e9
        turn, q_e = rot.rotvec_to_quat(np.stack([self._axis * (self._omega * t_s), e_rad]))
        q_body = self._l_q0 @ turn                                   # q0 ∘ Exp(ω t a)
        q_mount, l_mount = self._q_mount, self._l_mount
        if self.spec.misalignment_varies:                            # Exp(φ(t)) ∘ mounting
            q_mount = self.spec.mounting_actual_at(t_s)
            l_mount = _left_product_matrix(q_mount)
        # [q_body ∘ q_mount = q_true, q_body ∘ (q_mount ∘ E) = q_reported]
        q_true, q_rep = rot.quat_multiply(q_body, np.stack([q_mount, l_mount @ q_e]))
        q_body, q_true, q_rep = rot.quat_canonical(np.stack([q_body, q_true, q_rep]))
        return q_body, q_true, rot.quat_to_matrix(q_true), q_rep

    def _paper_angles(self, xi: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The paper's ``α = a1 + (b1 - a1) ξ1``, ``β = a2 + (b2 - a2) ξ2`` from ``ξ`` (2, ...),
        with ``a1 = π``, ``b1 = -π``, ``a2 = +fov``, ``b2 = -fov``."""
        alpha = math.pi + (-math.pi - math.pi) * xi[0]
        beta = self._fov_rad + (-self._fov_rad - self._fov_rad) * xi[1]
        return alpha, beta

    def exposure(self, k: int) -> TrackerExposure:
        """Exposure ``k``: stamp, reported attitude Q̂_IP (``icrf``) and the identified stars."""
        return self.exposure_and_truth(k)[0]

    def truth(self, k: int) -> ExposureTruth:
        """Ground truth of exposure ``k`` (:class:`ExposureTruth`)."""
        return self.exposure_and_truth(k)[1]

    def exposure_and_truth(self, k: int) -> tuple[TrackerExposure, ExposureTruth]:
        """:meth:`exposure` and :meth:`truth` of ``k`` from one simulation.

        The random draws, in this order, all from ``default_rng([seed, crc32(name), k])``: the
        attitude error, the stars (paper source), the measurement noise, the misidentification.
        """
        k = self._check_k(k)
        stamp = k * self.period_ns
        rng = np.random.default_rng([self.spec.seed, self._crc, k])
        # 1. true attitude and the reported one, Q̂_IP = Q_IP ∘ E with e = e0 + ke ⊙ N(0, 1)
        #    (E the exact unit quaternion of e)
        e_rad = self._e0_rad + self._ke_rad * rng.standard_normal(3)
        q_body, q_true, r_true, q_reported = self._attitudes(stamp, e_rad)
        # 2. stars: true polar angles (and vectors, catalog source) and their ids
        sky_stars = self._true_stars(rng, r_true)
        # 3. measurement noise: the true and the measured tracker-frame vectors
        true_p, measured = self._measure(rng, sky_stars)
        true_i = sky_stars.true_icrf if sky_stars.true_icrf is not None else true_p @ r_true.T
        # 4. misidentification: one star gets another star's catalogue vector
        catalog_i, star_id, magnitude, misid = self._misidentify(rng, sky_stars, true_i, r_true)
        stars = StarFrame(measured_unit=measured, catalog_unit=catalog_i, star_id=star_id,
                          magnitude=magnitude)
        exposure = TrackerExposure(tracker=self.name, stamp_ns=stamp, attitude_xyzw=q_reported,
                                   stars=stars)
        truth = ExposureTruth(
            stamp_ns=stamp, body_attitude_xyzw=q_body.copy(), attitude_xyzw=q_true.copy(),
            attitude_error_rotvec_rad=e_rad, true_tracker_unit=true_p, true_catalog_unit=true_i,
            true_star_id=sky_stars.star_id.copy(),
            azimuth_rad=np.asarray(sky_stars.alpha, dtype=np.float64),
            off_axis_rad=np.asarray(sky_stars.beta, dtype=np.float64),
            misidentified_index=misid, blinded=sky_stars.blinded)
        return exposure, truth

    def _true_stars(self, rng: np.random.Generator, r_true: FloatArray) -> _TrueStars:
        """The stars in the field: paper source, ``stars_per_frame`` drawn polar angles; catalog
        source, the brightest catalogue stars in the cone (none while blinded by the Sun)."""
        spec = self.spec
        boresight_icrf = r_true[:, 2]
        blinded = (self._cos_sun_excl is not None
                   and float(boresight_icrf @ self._sun) > self._cos_sun_excl)
        if spec.source == "paper":
            m = 0 if blinded else spec.stars_per_frame
            alpha, beta = self._paper_angles(rng.random((2, m)))
            return _TrueStars(alpha, beta, None, None, np.zeros(m, dtype=np.uint32),
                              np.full(m, np.nan, dtype=np.float32), np.zeros(0, dtype=np.int64),
                              boresight_icrf, bool(blinded))
        sky = self._sky
        assert sky is not None
        sky_idx = np.zeros(0, dtype=np.int64)
        if not blinded:
            sky_idx = _cone_sorted(sky, boresight_icrf, self._fov_rad)[: spec.stars_per_frame]
        true_i = sky.unit_icrf[sky_idx]
        true_p = true_i @ r_true
        alpha, beta = _polar_angles(true_p)
        return _TrueStars(alpha, beta, true_p, true_i, sky.hr[sky_idx].copy(),
                          sky.vmag[sky_idx].copy(), sky_idx, boresight_icrf, bool(blinded))

    def _measure(self, rng: np.random.Generator, t: _TrueStars) -> tuple[FloatArray, FloatArray]:
        """``(true_p, measured)`` ``(m, 3)`` tracker-frame unit vectors by the noise model."""
        spec = self.spec
        m = int(t.star_id.size)
        alpha, beta, true_p = t.alpha, t.beta, t.true_tracker
        if spec.noise_model == "polar_angles":
            f = rng.standard_normal((2, m))
            alpha_meas = alpha + (self._bias_alpha_rad + self._sigma_rad * f[0])
            beta_meas = beta + (self._bias_beta_rad + self._sigma_rad * f[1])
            if true_p is None:  # one call for the true and the measured vectors
                true_p, measured = rot.unit_vectors_from_polar(np.stack([alpha, alpha_meas]),
                                                               np.stack([beta, beta_meas]))
            else:
                measured = rot.unit_vectors_from_polar(alpha_meas, beta_meas)
            return true_p, measured
        if true_p is None:
            true_p = rot.unit_vectors_from_polar(alpha, beta)
        if spec.noise_model == "isotropic":
            g = rng.standard_normal((2, m)) * self._sigma_rad
            return true_p, _tangent_step(true_p, g[0], g[1])
        u = rng.random((2, m))  # bounded_uniform
        radius = self._bound_rad * np.sqrt(u[0])
        phase = 2.0 * math.pi * u[1]
        return true_p, _tangent_step(true_p, radius * np.cos(phase), radius * np.sin(phase))

    def _misidentify(self, rng: np.random.Generator, t: _TrueStars, true_i: FloatArray,
                     r_true: FloatArray
                     ) -> tuple[FloatArray, NDArray[np.uint32], NDArray[np.float32], int]:
        """``(catalog_icrf, star_id, magnitude, index)``: with probability
        ``misid_rate_per_exposure`` one star gets another star's catalogue vector (and id);
        ``index`` is its row, -1 if none."""
        catalog_i = true_i.copy()
        star_id, magnitude = t.star_id.copy(), t.magnitude.copy()
        m = int(star_id.size)
        if not (rng.random() < self.spec.misid_rate_per_exposure and m > 0):
            return catalog_i, star_id, magnitude, -1
        j = int(rng.integers(m))
        if self.spec.source == "paper":
            wrong_alpha, wrong_beta = self._paper_angles(rng.random(2))
            catalog_i[j] = r_true @ rot.unit_vectors_from_polar(wrong_alpha, wrong_beta)
            return catalog_i, star_id, magnitude, j
        sky = self._sky
        assert sky is not None
        cand = _cone_sorted(sky, t.boresight_icrf, min(math.pi, 2.0 * self._fov_rad))
        cand = cand[~np.isin(cand, t.sky_index)]
        if not cand.size:
            return catalog_i, star_id, magnitude, -1
        c = int(cand[rng.integers(cand.size)])
        catalog_i[j] = sky.unit_icrf[c]
        star_id[j] = sky.hr[c]
        magnitude[j] = sky.vmag[c]
        return catalog_i, star_id, magnitude, j
