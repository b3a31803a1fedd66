"""Scenario files: one TOML file per thesis experiment, its schema, defaults and validation.

A scenario is loaded with :func:`load_scenario` from a path or a bundled name (``ch6/scenario3``,
see :func:`bundled_scenarios`), with optional overrides of dotted keys (the CLI's ``--set``). The
schema is the set of dataclasses below: every field is one key, its metadata holds the unit and a
one-line description, and its default is the thesis's standard value. The schema table of docs/schema.md is
generated from these classes (:func:`schema_rows`), so the two cannot drift apart.

Keys are in the thesis's units with the unit in the name (conventions in
:mod:`needlesim.conventions`). Every problem with a file is reported as one :class:`ScenarioError`
(a ``ValueError``) whose message names the key and what was expected.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import numbers
import re
import tomllib
import typing
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from needlesim.agreement import AgreementError, check_agreement
from needlesim.bundled import DEFAULT_EXPERIMENT, bundled_folder, bundled_scenarios
from needlesim.conventions import MM
from needlesim.steering import MAX_ROTATION_SPEED_DEG_S, spin_rate_deg_s


class ScenarioError(ValueError):
    """A scenario file or override is invalid; the message names the key."""


MAX_LIST_ITEMS = 1000
"""Most items of any list key (``steering.lateral``, ``steering.rotations_mm``, layers, ...): each
costs the run work at every step."""

MAX_OBSTACLES = 100
"""Most ``[[obstacles]]``: the needle's clearance to each is computed along its whole length."""

MAX_FILE_BYTES = 1_000_000
"""Largest scenario or sweep file read (the bundled ones are a few kB)."""


def _key(unit: str, doc: str, **checks) -> dict:
    """Field metadata: the unit shown in docs and errors, a description, and value checks.

    ``checks`` may hold ``minimum`` and ``maximum`` (inclusive), ``positive=True``, ``choices``,
    ``allow_inf=True`` or, for a list, ``max_items`` (default :data:`MAX_LIST_ITEMS`). A ``maximum`` (with a minimum) bounds a discretisation key, and so the cost
    of a run; the schema table shows the range.
    """
    return {"unit": unit, "doc": doc, **checks}


@dataclass(frozen=True)
class Needle:
    """The needle; defaults are the thesis's 18G brachytherapy needle (Sections 3.2.2, 8.4.3)."""

    length_mm: float = field(default=200.0, metadata=_key("mm", "needle length", minimum=10.0, maximum=1000.0))
    youngs_modulus_GPa: float = field(default=200.0, metadata=_key("GPa", "Young's modulus (steel)", positive=True))
    outer_diameter_mm: float = field(default=1.27, metadata=_key("mm", "outer diameter (18G)", minimum=0.05,
                                                                 maximum=20.0))
    inner_diameter_mm: float = field(default=1.0, metadata=_key("mm", "inner diameter (hollow needle)", minimum=0.0,
                                                                maximum=20.0))
    bevel_length_mm: float = field(
        default=3.5, metadata=_key("mm", "axial length of the bevel, D / tan(20 deg) (Sec. 6.3); the bevel force builds up over it "
                                         "(conventions; 0: full force from entry, the thesis's assumption)", minimum=0.0))

    @property
    def area_moment_m4(self) -> float:
        """Second moment of area of the hollow section, pi (D^4 - d^4) / 64, in m^4."""
        return math.pi * ((self.outer_diameter_mm * MM) ** 4 - (self.inner_diameter_mm * MM) ** 4) / 64.0

    @property
    def EI_Nm2(self) -> float:
        """Flexural rigidity E I in N m^2 (0.01572 for the defaults)."""
        return self.youngs_modulus_GPa * 1e9 * self.area_moment_m4


@dataclass(frozen=True)
class Setup:
    """Which bench of thesis Chapter 2 is reproduced and its geometry (conventions: z from the clamp)."""

    kind: str = field(
        default="template",
        metadata=_key("", '"template" (Sec. 2.2, Ch. 5-8) or "base_clamped" (Sec. 2.1, Ch. 3-4)',
                      choices=("template", "base_clamped")),
    )
    template_to_tissue_mm: float = field(default=36.0, metadata=_key("mm", "c: fixed template to tissue surface", positive=True))
    guide_to_tissue_mm: float = field(default=9.0, metadata=_key("mm", "c1: actuated guide to tissue surface", positive=True))
    free_length_mm: float = field(default=190.0, metadata=_key("mm", "base_clamped: clamp tip to needle tip (Sec. 3.3.3)", positive=True))
    sensor_offset_mm: float = field(default=52.75, metadata=_key("mm", "base_clamped: sensor centre to clamp tip (Sec. 3.2.1)", minimum=0.0))

    @property
    def guide_mm(self) -> float:
        """c2: fixed template to actuated guide, c - c1."""
        return self.template_to_tissue_mm - self.guide_to_tissue_mm


@dataclass(frozen=True)
class Layer:
    """One tissue layer, from ``start_mm`` (depth below the surface) to the next layer's start."""

    start_mm: float = field(default=0.0, metadata=_key("mm", "depth at which the layer starts", minimum=0.0))
    stiffness_kPa: float = field(default=16.24, metadata=_key("kPa", "spring-bed stiffness K (eq. 6.3)", minimum=0.0))


@dataclass(frozen=True)
class Tissue:
    layers: tuple[Layer, ...] = field(
        default=(Layer(),), metadata=_key("", "list of {start_mm, stiffness_kPa}; the first starts at 0")
    )
    tip_force_N: float = field(default=0.29, metadata=_key("N", "bevel tip force F_t magnitude (Sec. 6.3.1)", minimum=0.0))
    model_tip_force_N: float = field(
        default=0.0, metadata=_key("N", "bevel force the thesis's models assume (lockstep models, planner, MPC); "
                                        "0: tip_force_N. Set where the bench's physics needs another force than the thesis's", minimum=0.0))
    path_rule: str = field(
        default="tip_relaxation",
        metadata=_key("", '"tip_relaxation" (default): the cut path relaxes toward the tip (or the cutting point) over '
                          'path_relaxation_mm; "tip_position": springs tied to the tip\'s path, eq. 6.3 (thesis Ch. 6); '
                          '"tip_heading": cut along the tip\'s heading; see conventions',
                      choices=("tip_relaxation", "tip_position", "tip_heading")))
    path_relaxation_mm: float = field(
        default=3.5, metadata=_key("mm", "tip_relaxation: insertion length over which the cut path relaxes toward the "
                                         "cutting point, dp/dd = theta + (u_tip + delta - p) / l (conventions)",
                                   minimum=0.1, maximum=1000.0))
    cutting_offset_mm: float = field(
        default=0.0, metadata=_key("mm", "tip_relaxation: the cutting point's offset delta from the tip toward the bevel "
                                         "(conventions); 0: the tip itself", minimum=0.0, maximum=20.0))


    @property
    def models_tip_force_N(self) -> float:
        """The bevel force [N] the thesis's models assume: ``model_tip_force_N``, or the bench's
        ``tip_force_N`` when that is 0."""
        return self.model_tip_force_N if self.model_tip_force_N > 0 else self.tip_force_N


@dataclass(frozen=True)
class Insertion:
    depth_mm: float = field(default=140.0, metadata=_key("mm", "final insertion depth", minimum=0.1, maximum=1000.0))
    speed_mm_s: float = field(default=5.0, metadata=_key("mm/s", "insertion speed", minimum=0.5, maximum=100.0))
    step_mm: float = field(default=1.0, metadata=_key(
        "mm", "depth step of the experiments: the lockstep models' samples, control period "
              "step_mm / speed_mm_s, estimation windows", minimum=0.05, maximum=10.0))
    pre_insertion_mm: float = field(
        default=0.0, metadata=_key("mm", "inserted straight (no bevel force) before the run; thesis: 5-15 mm", minimum=0.0)
    )


@dataclass(frozen=True)
class LateralSegment:
    """A constant lateral guide force applied for ``start_mm <= depth < end_mm``."""

    start_mm: float = field(default=0.0, metadata=_key("mm", "depth at which the force starts", minimum=0.0))
    end_mm: float = field(default=math.inf, metadata=_key("mm", "depth at which the force is removed (inf: never)", minimum=0.0, allow_inf=True))
    force_N: float = field(default=0.0, metadata=_key("N", "lateral force (sign per conventions; thesis: -2.5 N)"))
    direction_deg: float = field(default=90.0, metadata=_key(
        "deg", "direction of the force in the (x, y) plane, from +x toward +y (conventions): 90 = +y, the planar "
               "steering axis; 0 = +x", minimum=-360.0, maximum=360.0))


@dataclass(frozen=True)
class RotationEvent:
    """An axial rotation of the needle base by ``angle_deg`` at ``depth_mm`` (needlesim/steering.py)."""

    depth_mm: float = field(metadata=_key("mm", "depth at which the base turns", minimum=0.0))
    angle_deg: float = field(metadata=_key(
        "deg", "relative turn, right-handed about +z (conventions): added to the roll angle so far", minimum=-3600.0,
        maximum=3600.0))


@dataclass(frozen=True)
class Steering:
    rotations_mm: tuple[float, ...] = field(default=(), metadata=_key("mm", "depths of 180-degree axial rotations"))
    rotation_ramp_mm: float = field(default=0.0, metadata=_key("mm", "depth over which the bevel sign ramps after a rotation", minimum=0.0))
    lateral: tuple[LateralSegment, ...] = field(default=(), metadata=_key("", "list of {start_mm, end_mm, force_N, direction_deg}"))
    rotations: tuple[RotationEvent, ...] = field(default=(), metadata=_key(
        "", "list of {depth_mm, angle_deg}: axial rotations by any angle, each a relative turn (rotations_mm is the "
            "180-degree shorthand; both apply)"))
    duty_cycle: float = field(default=0.0, metadata=_key(
        "", "duty-cycled spinning: the fraction of each spin period spent turning the needle one full turn, after a "
            "dwell (0: no spin; 1: continuous spin; needlesim/steering.py)", minimum=0.0, maximum=1.0))
    spin_period_mm: float = field(default=10.0, metadata=_key(
        "mm", "depth of one dwell-and-turn period of the duty cycle, counted from insertion.pre_insertion_mm",
        minimum=1.0, maximum=200.0))


@dataclass(frozen=True)
class Target:
    """A target point in template coordinates (conventions); ``depth_mm = 0``: no target."""

    x_mm: float = field(default=0.0, metadata=_key("mm", "target x (template coordinates, conventions)"))
    y_mm: float = field(default=0.0, metadata=_key("mm", "target y (template coordinates)"))
    depth_mm: float = field(default=0.0, metadata=_key(
        "mm", "target depth below the tissue surface (0: no target); at most insertion.depth_mm", minimum=0.0))

    @property
    def defined(self) -> bool:
        """Whether the scenario has a target (``depth_mm > 0``)."""
        return self.depth_mm > 0


OBSTACLE_NAME = re.compile(r"^[A-Za-z0-9_-]{1,40}$")
"""What an obstacle's name may be: it names a MuJoCo geom and a metric key."""


@dataclass(frozen=True)
class Obstacle:
    """A solid the needle must keep clear of, in template coordinates (conventions): a finite cylinder
    (centre, axis direction, radius, length) or an axis-aligned box (centre, half-sizes). A measurement
    object only: the needle passes through it unhindered and the run reports how close it came
    (needlesim/obstacles.py)."""

    name: str = field(metadata=_key("", "identifier (letters, digits, _ and -), unique; names the metric entry and the scene geom"))
    kind: str = field(metadata=_key("", '"cylinder" or "box"', choices=("cylinder", "box")))
    center_mm: tuple[float, ...] = field(metadata=_key("mm", "centre [x, y, depth] (template coordinates)"))
    axis: tuple[float, ...] = field(default=(), metadata=_key(
        "", "cylinder: axis direction [x, y, z] (any length, not zero); box: leave empty"))
    radius_mm: float = field(default=0.0, metadata=_key("mm", "cylinder: radius (> 0); box: leave 0", minimum=0.0))
    length_mm: float = field(default=0.0, metadata=_key("mm", "cylinder: length along its axis (> 0); box: leave 0", minimum=0.0))
    half_size_mm: tuple[float, ...] = field(default=(), metadata=_key(
        "mm", "box: half-sizes [x, y, depth] (axis-aligned, each > 0); cylinder: leave empty"))
    clearance_mm: float = field(default=0.0, metadata=_key(
        "mm", "safety margin: min_obstacle_clearance_mm is the needle-to-obstacle surface distance minus it", minimum=0.0))


@dataclass(frozen=True)
class Sensors:
    """Sensor models of the simulated bench, either engine (Sections 2.1 to 2.3)."""

    force_noise_N: float = field(default=0.02, metadata=_key("N", "base F/T sensor force noise (std per sample)", minimum=0.0))
    moment_noise_Nm: float = field(default=0.0005, metadata=_key("N m", "base F/T sensor moment noise (std per sample)", minimum=0.0))
    filter_cutoff_Hz: float = field(default=30.0, metadata=_key("Hz", "4th-order Butterworth low-pass of the F/T sensor (Sec. 2.1)", minimum=0.1, maximum=10000.0))
    guide_noise_N: float = field(default=0.02, metadata=_key("N", "guide force sensor noise (std per sample)", minimum=0.0))
    ultrasound_rate_Hz: float = field(default=20.0, metadata=_key("Hz", "ultrasound frame rate", minimum=1.0, maximum=100.0))
    ultrasound_pixel_mm: float = field(default=0.064, metadata=_key("mm", "ultrasound pixel size (Sec. 2.3.2)", minimum=0.02, maximum=1.0))
    ultrasound_speckle: bool = field(default=True, metadata=_key("", "speckle in the ultrasound images"))
    probe_mode: str = field(default="follow_tip", metadata=_key(
        "", '"follow_tip" during insertion, or "scan_back" along the shaft at the end (Sec. 5.4.1)',
        choices=("follow_tip", "scan_back")))
    probe_speed_mm_s: float = field(default=15.0, metadata=_key("mm/s", "probe speed when scanning (Sec. 5.4.1)", minimum=0.5, maximum=100.0))


@dataclass(frozen=True)
class Simulation:
    """Numerical settings of the MuJoCo testbed (sim engine). Within the tolerances of
    tests/test_testbed.py the results do not depend on them; runs that need a finer needle say so."""

    n_segments: int = field(default=40, metadata=_key("", "segments of the needle rod", minimum=4, maximum=200))
    timestep_s: float = field(default=0.01, metadata=_key("s", "physics time step", minimum=0.0005, maximum=0.02))


@dataclass(frozen=True)
class ModelEngine:
    """Numerical settings of the model engine (the energy-model bench)."""

    max_step_mm: float = field(default=0.5, metadata=_key(
        "mm", "longest depth advance the model engine solves as one step (its cut-path interval); "
              "longer steps are divided", minimum=0.01, maximum=10.0))


@dataclass(frozen=True)
class NoOptions:
    """Plain insertions take no ``[options]``."""


@dataclass(frozen=True)
class EstimationOptions:
    """``experiment = "estimation"`` (Chapter 3): force/torque estimators on the base sensor."""

    models: tuple[int, ...] = field(default=(3, 4, 5), metadata=_key("", "estimator models to run (1-5)", choices=(1, 2, 3, 4, 5)))
    compare_depths_mm: tuple[float, ...] = field(
        default=(34.5, 69.0, 103.5, 138.0), metadata=_key("mm", "depths at which errors are reported (Table 3.3)", minimum=0.0)
    )


@dataclass(frozen=True)
class BicycleOptions:
    """``experiment = "bicycle"`` (Chapter 4): fit on an unrotated insertion, then one rotation."""

    fit_depth_mm: float = field(default=107.0, metadata=_key("mm", "depth of the unrotated insertion used for the fit (Sec. 4.2)", positive=True))
    target_depth_mm: float = field(default=160.0, metadata=_key("mm", "depth at which the target lies", positive=True))
    target_offset_mm: float = field(default=0.0, metadata=_key("mm", "lateral target offset"))
    grid_mm: float = field(default=2.0, metadata=_key("mm", "rotation-depth search resolution (Alg. 4.1)", minimum=0.1, maximum=50.0))
    smoothing_window_mm: float = field(default=10.0, metadata=_key("mm", "Savitzky-Golay window before the fit", positive=True))
    estimator_model: int = field(default=3, metadata=_key("", "force/torque estimator feeding the fit (Ch. 4 uses Model 3)", choices=(1, 2, 3, 4, 5)))


@dataclass(frozen=True)
class ControlOptions:
    """``experiment = "control"`` (Section 6.4): bang-bang rotation and PI lateral force."""

    use_rotation: bool = field(default=True, metadata=_key("", "bang-bang 180-degree rotations"))
    use_lateral: bool = field(default=True, metadata=_key("", "PI lateral force"))
    threshold_mm: float = field(default=1.0, metadata=_key("mm", "tip deflection that triggers a rotation (tau)", positive=True))
    kp_N_per_mm: float = field(default=0.5, metadata=_key("N/mm", "PI proportional gain", minimum=0.0))
    ki_N_per_mm_s: float = field(default=0.5, metadata=_key("N/(mm s)", "PI integral gain", minimum=0.0))
    saturation_N: float = field(default=10.0, metadata=_key("N", "lateral force limit", positive=True))


@dataclass(frozen=True)
class PlannedSteeringOptions:
    """``experiment = "planned_steering"`` (Chapter 7): plan F_lc and d_l1, then track the plan."""

    line_start_mm: float = field(default=0.0, metadata=_key("mm", "d_s: start of the target line section (eq. 7.2)", minimum=0.0))
    release_depth_mm: float = field(default=100.0, metadata=_key("mm", "d_l2: the force is removed beyond it", positive=True))
    max_force_N: float = field(default=8.0, metadata=_key("N", "F_l,max safety limit (Sec. 7.2)", positive=True))
    max_force_step_N: float = field(default=4.0, metadata=_key("N", "Delta F_l safety limit per sample (Sec. 7.2)", positive=True))
    force_bounds_N: tuple[float, ...] = field(default=(-3.9, 0.0), metadata=_key("N", "search bounds of F_lc (within max_force_step_N, so the plan can be flown)"))
    start_bounds_mm: tuple[float, ...] = field(default=(0.0, 60.0), metadata=_key("mm", "search bounds of d_l1", minimum=0.0))


@dataclass(frozen=True)
class IdentificationOptions:
    """``experiment = "identification"`` / ``"prediction"`` (Chapter 8)."""

    stiffness_depth_mm: float = field(metadata=_key("mm", "d_K: depth at which the guide displaces the needle", positive=True))
    guide_displacement_mm: float = field(default=-1.2, metadata=_key("mm", "guide displacement for the identification (Sec. 8.4.3)"))
    scan_spacing_mm: float = field(default=1.0, metadata=_key("mm", "spacing of the shape samples along the shaft", minimum=0.05, maximum=20.0))
    shape_model: str = field(default="thesis", metadata=_key(
        "", '"thesis" (Sec. 8.2 polynomials) or "beam" (beam-consistent pieces)', choices=("thesis", "beam")))
    switch_depth_mm: float = field(default=0.0, metadata=_key("mm", "d_s: F_t identified from d_K to d_s, predicted beyond (0: no prediction)", minimum=0.0))


OPTIONS = {
    "insertion": NoOptions,
    "estimation": EstimationOptions,
    "bicycle": BicycleOptions,
    "control": ControlOptions,
    "sensitivity": NoOptions,
    "planned_steering": PlannedSteeringOptions,
    "identification": IdentificationOptions,
    "prediction": IdentificationOptions,
}
"""The ``[options]`` table each experiment understands."""


@dataclass(frozen=True)
class Scenario:
    """A complete, validated experiment description."""

    name: str = field(default="", metadata=_key("", "short identifier, e.g. ch6-scenario3"))
    description: str = field(default="", metadata=_key("", "one line on what the experiment shows"))
    reference: str = field(default="", metadata=_key("", "the thesis table/figure it reproduces"))
    notes: str = field(default="", metadata=_key("", "where and why the reproduction differs from the thesis (shown in the report)"))
    experiment: str = field(
        default=DEFAULT_EXPERIMENT,
        metadata=_key("", "what the runner does; see docs/schema.md", choices=(
            "insertion", "estimation", "bicycle", "control", "sensitivity", "planned_steering",
            "identification", "prediction")),
    )
    needle: Needle = field(default_factory=Needle)
    setup: Setup = field(default_factory=Setup)
    tissue: Tissue = field(default_factory=Tissue)
    insertion: Insertion = field(default_factory=Insertion)
    steering: Steering = field(default_factory=Steering)
    target: Target = field(default_factory=Target)
    obstacles: tuple[Obstacle, ...] = field(default=(), metadata=_key(
        "", "[[obstacles]]: solids in template coordinates the needle must keep clear of (insertion, template bench)",
        max_items=MAX_OBSTACLES))
    sensors: Sensors = field(default_factory=Sensors)
    sim: Simulation = field(default_factory=Simulation)
    model: ModelEngine = field(default_factory=ModelEngine)
    options: Any = field(default_factory=NoOptions, metadata=_key("", "experiment-specific settings (see docs/schema.md)"))
    published: dict = field(default_factory=dict, metadata=_key("", "[published]: the thesis's numbers for comparison"))
    agreement: dict = field(default_factory=dict, metadata=_key(
        "", "[agreement]: per published number its role (calibration or validation) and the interval ours agrees within (needlesim.agreement)"))
    source: str = field(default="", metadata=_key("", "where the scenario was loaded from (set by the loader)"))

    @property
    def three_d_keys(self) -> list[str]:
        """The keys that make the scenario 3D (empty: planar): ``steering.rotations``,
        ``steering.duty_cycle`` > 0, a ``steering.lateral[].direction_deg`` other than 90, a
        ``[target]``, ``[[obstacles]]``. The insertion experiment runs a 3D scenario in both lateral
        axes and reports the 3D metrics (:mod:`needlesim.experiments.insertion`)."""
        keys = [f"steering.lateral[{i}].direction_deg" for i, seg in enumerate(self.steering.lateral)
                if seg.direction_deg != 90.0]
        keys += ["steering.rotations"] if self.steering.rotations else []
        keys += ["steering.duty_cycle"] if self.steering.duty_cycle > 0 else []
        keys += ["target"] if self.target.defined else []
        keys += ["obstacles"] if self.obstacles else []
        return keys

    @property
    def is_3d(self) -> bool:
        """Whether any of :attr:`three_d_keys` is used."""
        return bool(self.three_d_keys)

    def to_dict(self) -> dict:
        """Plain dict of every key (tuples as lists), for result files."""
        return _to_plain(dataclasses.asdict(self))


def _to_plain(value):
    if isinstance(value, dict):
        return {k: _to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_plain(v) for v in value]
    return value


@functools.cache
def _type_hints(cls) -> dict:
    """The resolved annotations of a schema class (resolving them compiles each string annotation,
    which cost ``needlesim list`` most of its second when done per field and per scenario)."""
    return typing.get_type_hints(cls)


def _field_type(cls, f: dataclasses.Field):
    return _type_hints(cls)[f.name]


def _range_text(meta: dict) -> str:
    """``"[0.05, 10] mm"`` for a key with a minimum and a maximum, else ``""``."""
    if "maximum" not in meta:
        return ""
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    return f"[{meta['minimum']:g}, {meta['maximum']:g}]{unit}"


def _shown(value) -> str:
    """``repr`` of a value for a message, cut short (a 5000-digit integer stays one readable line)."""
    if isinstance(value, int) and value.bit_length() >= 200:
        return f"an integer of {value.bit_length()} bits"
    try:
        text = repr(value)
    except ValueError:  # holds an integer longer than Python converts to text
        return f"a {type(value).__name__} holding a huge integer"
    return text if len(text) <= 80 else f"{text[:60]}... ({len(text)} characters)"


def _check_number(key: str, value, meta: dict) -> float:
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    # a real number of any kind (int, float, NumPy's integers and floats), not a boolean
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ScenarioError(f"{key} must be a number ({meta.get('unit') or 'no unit'}), got {_shown(value)}")
    try:
        number = float(value)
    except OverflowError:
        raise ScenarioError(f"{key} must be a finite number{unit}, got {_shown(value)}") from None
    if math.isnan(number) or (math.isinf(number) and not meta.get("allow_inf")):
        raise ScenarioError(f"{key} must be a finite number{unit}, got {_shown(value)}")
    if meta.get("positive") and not number > 0:
        raise ScenarioError(f"{key} must be > 0{unit}, got {_shown(value)}")
    if "maximum" in meta and not meta["minimum"] <= number <= meta["maximum"]:
        raise ScenarioError(f"{key} must be within {_range_text(meta)}, got {_shown(value)}")
    if "minimum" in meta and number < meta["minimum"]:
        raise ScenarioError(f"{key} must be >= {meta['minimum']}{unit}, got {_shown(value)}")
    return number


def checked_setting(key: str, value, where: str):
    """``value`` for the schema key ``key`` (dotted, e.g. ``"sim.n_segments"``) converted and
    checked as a scenario file's would be (type, range), the ScenarioError naming ``where``
    instead (e.g. ``"bench_options.n_segments"``): for settings that reach a bench by another
    road than the file."""
    cls, *parents, name = (Scenario, *key.split("."))
    for part in parents:
        cls = _field_type(cls, {f.name: f for f in dataclasses.fields(cls)}[part])
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    return _convert(cls, f, value, where)


def _build(cls, data: Any, prefix: str):
    """Instantiate dataclass ``cls`` from a TOML table, checking every key and value."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{prefix.rstrip('.') or 'scenario'} must be a table of keys, got {_shown(data)}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "source"}
    known = sorted(fields)
    values = {}
    for name, value in data.items():
        key = f"{prefix}{name}"
        if name not in fields:
            hint = difflib.get_close_matches(name, known, n=1)
            suggestion = (f"; did you mean '{prefix}{hint[0]}'?" if hint else
                          f"; known keys: {', '.join(prefix + k for k in known)}" if known else
                          f"; this experiment takes no [{prefix.rstrip('.')}] keys")
            raise ScenarioError(f"unknown key {_shown(key)}{suggestion}")
        if cls is Scenario and name == "options":
            continue  # built below, once the experiment (and so the options schema) is known
        values[name] = _convert(cls, fields[name], value, key)
    if cls is Scenario:
        experiment = values.get("experiment", fields["experiment"].default)
        values["options"] = _build(OPTIONS[experiment], data.get("options", {}), "options.")
    for name, f in fields.items():
        if name not in values and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            unit = f" ({f.metadata['unit']})" if f.metadata.get("unit") else ""
            raise ScenarioError(f"missing key '{prefix}{name}'{unit}: {f.metadata.get('doc', 'required')}")
    return cls(**values)


def _convert(cls, f: dataclasses.Field, value, key: str):
    meta = dict(f.metadata)
    kind = _field_type(cls, f)
    origin = typing.get_origin(kind)
    if dataclasses.is_dataclass(kind):
        return _build(kind, value, f"{key}.")
    if kind in (float, int):
        return _convert_item(kind, key, value, meta)
    if kind is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{key} must be true or false, got {_shown(value)}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{key} must be a string, got {_shown(value)}")
        check_text(key, value)
        if "choices" in meta and value not in meta["choices"]:
            raise ScenarioError(f"{key} must be one of {', '.join(repr(c) for c in meta['choices'])}, got {_shown(value)}")
        return value
    if kind is dict:
        if not isinstance(value, dict):
            raise ScenarioError(f"{key} must be a table, got {_shown(value)}")
        if f.name == "published":
            check_published(value, key)
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ScenarioError(f"{key} must be a list, got {_shown(value)}")
        limit = meta.get("max_items", MAX_LIST_ITEMS)
        if len(value) > limit:
            raise ScenarioError(f"{key} must hold at most {limit} items (a bound on a run's cost), got {len(value)}")
        item_type = typing.get_args(kind)[0]
        if dataclasses.is_dataclass(item_type):
            return tuple(_build(item_type, item, f"{key}[{i}].") for i, item in enumerate(value))
        return tuple(_convert_item(item_type, f"{key}[{i}]", item, meta) for i, item in enumerate(value))
    raise AssertionError(f"unsupported schema type for {key}: {kind}")  # pragma: no cover


def check_text(key: str, value: str) -> None:
    """ScenarioError naming ``key`` if ``value`` holds a control character other than a newline or a
    tab: printed on a terminal, an escape sequence would act on it (clear it, move the cursor)."""
    for character in value:
        if character not in "\n\t" and unicodedata.category(character) == "Cc":
            raise ScenarioError(f"{key} must be plain text, got a control character ({character!r}) in it")


def check_published(table: dict, key: str = "published") -> None:
    """ScenarioError naming the key unless every value of a ``[published]`` table (nested tables
    allowed, e.g. ``tip_mm_at = { "60" = 1.2 }``) is a finite number: the thesis's values, compared
    with the run's metrics of the same dotted key after the run."""
    for name, value in table.items():
        where = f"{key}.{name}"
        if isinstance(value, dict):
            check_published(value, where)
        elif isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ScenarioError(f"{where} must be a number (a published value) or a table of them, got {_shown(value)}")
        else:
            try:
                finite = math.isfinite(float(value))
            except OverflowError:
                finite = False
            if not finite:
                raise ScenarioError(f"{where} must be a finite number (a published value), got {_shown(value)}")


def _convert_item(kind, key: str, value, meta: dict):
    number = _check_number(key, value, meta)
    if kind is int:
        if not number.is_integer():
            raise ScenarioError(f"{key} must be an integer, got {_shown(value)}")
        if "choices" in meta and int(number) not in meta["choices"]:
            raise ScenarioError(f"{key} must be one of {', '.join(map(str, meta['choices']))}, got {_shown(value)}")
        return int(number)
    return number


def _check_consistency(s: Scenario) -> None:
    """Cross-key checks: geometry inside the bench, layers ordered, depths reachable, each
    ``[agreement]`` entry on a published number."""
    try:
        check_agreement(s.agreement, s.published)
    except AgreementError as error:
        raise ScenarioError(str(error)) from None
    setup, needle, insertion = s.setup, s.needle, s.insertion
    if needle.inner_diameter_mm >= needle.outer_diameter_mm:
        raise ScenarioError(
            f"needle.inner_diameter_mm must be < needle.outer_diameter_mm={needle.outer_diameter_mm}, "
            f"got {needle.inner_diameter_mm}"
        )
    if setup.kind == "template":
        if not setup.guide_to_tissue_mm < setup.template_to_tissue_mm:
            raise ScenarioError(
                "setup.guide_to_tissue_mm must be < setup.template_to_tissue_mm="
                f"{setup.template_to_tissue_mm} mm (the guide sits between template and tissue), "
                f"got {setup.guide_to_tissue_mm}"
            )
        reach = needle.length_mm - setup.template_to_tissue_mm
        if insertion.depth_mm > reach:
            raise ScenarioError(
                f"insertion.depth_mm must be <= needle.length_mm - setup.template_to_tissue_mm = {reach} mm, "
                f"got {insertion.depth_mm}"
            )
    else:
        if setup.free_length_mm > needle.length_mm:
            raise ScenarioError(
                f"setup.free_length_mm must be <= needle.length_mm={needle.length_mm} mm, got {setup.free_length_mm}"
            )
        if insertion.depth_mm >= setup.free_length_mm:
            raise ScenarioError(
                f"insertion.depth_mm must be < setup.free_length_mm={setup.free_length_mm} mm, got {insertion.depth_mm}"
            )
    if insertion.pre_insertion_mm >= insertion.depth_mm:
        raise ScenarioError(
            f"insertion.pre_insertion_mm must be < insertion.depth_mm={insertion.depth_mm}, "
            f"got {insertion.pre_insertion_mm}"
        )
    if s.tissue.cutting_offset_mm > 0 and s.tissue.path_rule != "tip_relaxation":
        raise ScenarioError(f"tissue.cutting_offset_mm must be 0 mm unless tissue.path_rule = 'tip_relaxation' "
                            f"(only that rule cuts at an offset point), got {s.tissue.cutting_offset_mm} "
                            f"with {s.tissue.path_rule!r}")
    layers = s.tissue.layers
    if not layers:
        raise ScenarioError("tissue.layers must hold at least one layer")
    if layers[0].start_mm != 0.0:
        raise ScenarioError(f"tissue.layers[0].start_mm must be 0 (the tissue surface), got {layers[0].start_mm}")
    for i in range(1, len(layers)):
        if not layers[i].start_mm > layers[i - 1].start_mm:
            raise ScenarioError(
                f"tissue.layers[{i}].start_mm must be > tissue.layers[{i - 1}].start_mm="
                f"{layers[i - 1].start_mm}, got {layers[i].start_mm}"
            )
    for i, segment in enumerate(s.steering.lateral):
        if not segment.end_mm > segment.start_mm:
            raise ScenarioError(
                f"steering.lateral[{i}].end_mm must be > steering.lateral[{i}].start_mm={segment.start_mm}, "
                f"got {segment.end_mm}"
            )
    for i, depth in enumerate(s.steering.rotations_mm):
        if not 0 <= depth <= insertion.depth_mm:
            raise ScenarioError(
                f"steering.rotations_mm[{i}] must be within [0, insertion.depth_mm={insertion.depth_mm}], got {depth}"
            )
        if i and not depth > s.steering.rotations_mm[i - 1]:
            raise ScenarioError(f"steering.rotations_mm must be strictly increasing (one rotation per depth), "
                                f"got {list(s.steering.rotations_mm)}")
    _check_3d(s)


def _check_3d(s: Scenario) -> None:
    """Cross-key checks of the 3D keys (:attr:`Scenario.three_d_keys`): rotation events, the spin's
    servo rate, the target, the obstacles' geometry, and the experiment that runs them."""
    steering, insertion = s.steering, s.insertion
    used = s.three_d_keys
    if used and (s.experiment != "insertion" or s.setup.kind != "template"):
        raise ScenarioError(f"{used[0]} applies to experiment = 'insertion' on the template bench, got experiment = "
                            f"{s.experiment!r} with setup.kind = {s.setup.kind!r}")
    for i, event in enumerate(steering.rotations):
        if not event.depth_mm <= insertion.depth_mm:
            raise ScenarioError(f"steering.rotations[{i}].depth_mm must be within [0, insertion.depth_mm="
                                f"{insertion.depth_mm}], got {event.depth_mm}")
        if i and not event.depth_mm > steering.rotations[i - 1].depth_mm:
            raise ScenarioError(f"steering.rotations must be in strictly increasing depth_mm (one event per depth), got "
                                f"{[event.depth_mm for event in steering.rotations]}")
    rate = spin_rate_deg_s(steering.duty_cycle, steering.spin_period_mm, insertion.speed_mm_s)
    if rate > MAX_ROTATION_SPEED_DEG_S * (1 + 1e-9):
        raise ScenarioError(
            f"steering.duty_cycle = {steering.duty_cycle:g} asks the rotation servo for {rate:.0f} deg/s (a full turn in "
            f"duty_cycle x steering.spin_period_mm = {steering.duty_cycle * steering.spin_period_mm:g} mm at "
            f"insertion.speed_mm_s = {insertion.speed_mm_s:g}), more than its {MAX_ROTATION_SPEED_DEG_S:g} deg/s: "
            "raise steering.duty_cycle or steering.spin_period_mm, or insert slower")
    ramp = steering.rotation_ramp_mm
    if ramp > 0 and 180.0 * insertion.speed_mm_s > MAX_ROTATION_SPEED_DEG_S * ramp * (1 + 1e-9):
        shortest = 180.0 * insertion.speed_mm_s / MAX_ROTATION_SPEED_DEG_S
        raise ScenarioError(
            f"steering.rotation_ramp_mm must be 0 (the servo's default speed) or at least {shortest:g} mm (a half turn "
            f"at the rotation servo's {MAX_ROTATION_SPEED_DEG_S:g} deg/s at insertion.speed_mm_s = "
            f"{insertion.speed_mm_s:g}), got {_shown(ramp)}")
    if s.target.depth_mm > insertion.depth_mm:
        raise ScenarioError(f"target.depth_mm must be <= insertion.depth_mm={insertion.depth_mm}, got {s.target.depth_mm}")
    names = set()
    for i, obstacle in enumerate(s.obstacles):
        _check_obstacle(f"obstacles[{i}]", obstacle, names)


def _check_obstacle(key: str, obstacle: Obstacle, names: set) -> None:
    """One obstacle's name (unique, :data:`OBSTACLE_NAME`) and the geometry keys of its kind."""
    if not OBSTACLE_NAME.match(obstacle.name):
        raise ScenarioError(f"{key}.name must be 1 to 40 letters, digits, '_' or '-', got {_shown(obstacle.name)}")
    if obstacle.name in names:
        raise ScenarioError(f"{key}.name {obstacle.name!r} is already used by another obstacle (names must be unique)")
    names.add(obstacle.name)
    if len(obstacle.center_mm) != 3:
        raise ScenarioError(f"{key}.center_mm must be [x, y, depth] (3 numbers, mm), got {list(obstacle.center_mm)}")
    own, other = (("axis", "radius_mm", "length_mm"), ("half_size_mm",))
    if obstacle.kind == "box":
        own, other = other, own
    for name in other:
        if getattr(obstacle, name):
            raise ScenarioError(f"{key}.{name} does not apply to a {obstacle.kind}; leave it out")
    if obstacle.kind == "cylinder":
        if len(obstacle.axis) != 3 or not math.hypot(*obstacle.axis) > 0:
            raise ScenarioError(f"{key}.axis must be a non-zero direction [x, y, z] for a cylinder, got {list(obstacle.axis)}")
        for name in ("radius_mm", "length_mm"):
            if not getattr(obstacle, name) > 0:
                raise ScenarioError(f"{key}.{name} must be > 0 mm for a cylinder, got {getattr(obstacle, name)}")
    elif len(obstacle.half_size_mm) != 3 or not all(h > 0 for h in obstacle.half_size_mm):
        raise ScenarioError(f"{key}.half_size_mm must be [x, y, depth] half-sizes, each > 0 mm, for a box, got "
                            f"{list(obstacle.half_size_mm)}")


def parse_obstacles(items, key: str = "obstacles") -> tuple[Obstacle, ...]:
    """Obstacles given as ``[[obstacles]]`` tables (a sequence of dicts with the keys of
    :class:`Obstacle`), checked as a scenario's are; :class:`ScenarioError` names the bad key."""
    if isinstance(items, (str, bytes, dict)) or not hasattr(items, "__iter__"):
        raise ScenarioError(f"{key} must be a list of obstacle tables ([[obstacles]] keys), got {_shown(items)}")
    obstacles, names = [], set()
    for i, item in enumerate(items):
        obstacle = _build(Obstacle, item, f"{key}[{i}].")
        _check_obstacle(f"{key}[{i}]", obstacle, names)
        obstacles.append(obstacle)
    return tuple(obstacles)


def _bundled_file(name: str):
    """The resource file of the bundled scenario ``name`` (as :func:`bundled_scenarios` names it), or
    None; looked up directly, not by listing the whole tree for every name."""
    *folders, stem = name.split("/")
    if not stem or stem in (".", "..") or any(not part or part.startswith(("_", ".")) for part in folders):
        return None
    resource = bundled_folder("scenarios")
    for part in (*folders, f"{stem}.toml"):
        resource = resource.joinpath(part)
    return resource if resource.is_file() else None


def _parse_override_value(key: str, text: str):
    """Parse the right-hand side of ``--set key=value`` as one TOML value (bare words are strings);
    anything after the value (another line, another key) is refused, not dropped."""
    parsed = {}
    try:
        parsed = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        if text and all(ch.isalnum() or ch in "_-./" for ch in text):
            return text
    except (ValueError, RecursionError):  # integers past Python's digit limit, absurd nesting
        pass
    if set(parsed) == {"v"}:
        return _within_depth(f"--set {key}", parsed["v"])
    raise ScenarioError(f"--set {key}: cannot parse value {_shown(text)} (one TOML value, e.g. 0.3, [], [1.0, 2.0])")


MAX_NESTING = 16
"""Deepest nesting of tables and arrays accepted in a scenario or sweep file (the schema needs 4)."""


def _within_depth(where: str, value):
    """``value`` if its tables and arrays nest at most :data:`MAX_NESTING` deep (checked without
    recursion), else :class:`ScenarioError` naming ``where``."""
    level = [value]
    for _ in range(MAX_NESTING + 1):
        level = [item for v in level if isinstance(v, (dict, list))
                 for item in (v.values() if isinstance(v, dict) else v)]
        if not level:
            return value
    raise ScenarioError(f"{where}: tables and arrays nest deeper than {MAX_NESTING} levels")


def parse_overrides(assignments: list[str]) -> dict[str, Any]:
    """``["tissue.tip_force_N=0.3", ...]`` -> ``{"tissue.tip_force_N": 0.3, ...}``."""
    overrides = {}
    for item in assignments:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ScenarioError(f"--set expects key=value, got {_shown(item)}")
        overrides[key.strip()] = _parse_override_value(key.strip(), text.strip())
    return overrides


_INDEXED = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:\[(?P<index>\d+)\])?$")


def _apply_overrides(data: dict, overrides: dict[str, Any]) -> dict:
    """Set dotted keys in ``data``; a part may index a list of tables: ``steering.lateral[0].force_N``."""
    for dotted, value in overrides.items():
        if not isinstance(dotted, str):
            raise ScenarioError(f"override key {_shown(dotted)} is not a dotted key such as tissue.tip_force_N")
        parts = [_INDEXED.match(part) for part in dotted.split(".")]
        if not all(parts):
            raise ScenarioError(f"override key {dotted!r} is not a dotted key such as tissue.tip_force_N")
        table = data
        for depth, match in enumerate(parts):
            name, index, last = match["name"], match["index"], depth == len(parts) - 1
            where = ".".join(m.group(0) for m in parts[: depth + 1])
            if index is None:
                if last:
                    table[name] = value
                else:
                    table = table.setdefault(name, {})
                    if not isinstance(table, dict):
                        raise ScenarioError(f"override key {dotted!r}: '{where}' is not a table")
                continue
            items = table.get(name)
            if not isinstance(items, list) or int(index) >= len(items):
                size = len(items) if isinstance(items, list) else 0
                raise ScenarioError(f"override key {dotted!r}: '{where}' is beyond the {size} entries of '{name}'")
            if last:
                items[int(index)] = value
            else:
                table = items[int(index)]
                if not isinstance(table, dict):
                    raise ScenarioError(f"override key {dotted!r}: '{where}' is not a table")
    return data


def read_scenario_data(path_or_name: str | Path) -> tuple[dict, str]:
    """The raw TOML table of a scenario or sweep file (path or bundled name) and its source label."""
    candidate = Path(path_or_name)
    if candidate.suffix == ".toml" or candidate.exists():
        if not candidate.is_file():
            raise ScenarioError(f"scenario file {str(candidate)!r} does not exist"
                                + (" (it is a directory)" if candidate.is_dir() else ""))
        source = str(candidate)
        try:
            size = candidate.stat().st_size
        except OSError as error:
            raise ScenarioError(f"scenario file {source!r} cannot be read: {error.strerror}") from None
        if size > MAX_FILE_BYTES:
            raise ScenarioError(f"scenario file {source!r} is {size} bytes, more than the {MAX_FILE_BYTES} a "
                                "scenario or sweep file may have")
        try:
            text = candidate.read_text(encoding="utf-8-sig")   # a UTF-8 byte order mark is allowed
        except UnicodeDecodeError as error:
            raise ScenarioError(f"scenario file {source!r} is not UTF-8 text (byte {error.start})") from None
        except OSError as error:
            raise ScenarioError(f"scenario file {source!r} cannot be read: {error.strerror}") from None
    else:
        name = str(path_or_name)
        resource = _bundled_file(name)
        if resource is None:
            bundled = bundled_scenarios()
            hint = difflib.get_close_matches(name, list(bundled), n=1)
            suggestion = f"; did you mean {hint[0]!r}?" if hint else ""
            raise ScenarioError(f"unknown scenario {name!r}{suggestion} (`needlesim list` shows the bundled ones)")
        text, source = resource.read_text(encoding="utf-8"), name
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ScenarioError(f"{source}: not valid TOML: {error}") from None
    except ValueError as error:  # e.g. an integer longer than Python converts
        raise ScenarioError(f"{source}: not a usable TOML file: {error}") from None
    except RecursionError:
        raise ScenarioError(f"{source}: tables and arrays nest deeper than {MAX_NESTING} levels") from None
    return _within_depth(source, data), source


def scenario_from_dict(data: dict, overrides: dict[str, Any] | None = None, source: str = "") -> Scenario:
    """Validate a scenario given as a (TOML-shaped) dict, after applying dotted-key overrides."""
    import copy

    if overrides is not None and not isinstance(overrides, dict):
        raise ScenarioError(f"overrides must be a dict of dotted keys to values, got {_shown(overrides)}")
    data = _apply_overrides(copy.deepcopy(data), overrides or {})
    scenario = _build(Scenario, data, "")
    _check_consistency(scenario)
    return dataclasses.replace(scenario, source=source)


def load_scenario(path_or_name: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """Load and validate a scenario from a TOML path or a bundled name such as ``ch6/scenario3``.

    ``overrides`` maps dotted keys to values, as ``--set`` does:
    ``{"steering.lateral": [{"start_mm": 10.0, "end_mm": 140.0, "force_N": -3.5}]}``.
    Raises :class:`ScenarioError` naming the offending key.
    """
    data, source = read_scenario_data(path_or_name)
    return scenario_from_dict(data, overrides, source)


def schema_rows() -> list[tuple[str, str, str, str]]:
    """(key, default, unit, description) for every key, in file order, for the schema table of docs/schema.md.

    List-of-table keys appear once with their default and then their item keys as ``key[].item``;
    ``[options]`` keys are listed per experiment.
    """
    rows = []

    def default_of(f):
        if f.default is not dataclasses.MISSING:
            return f.default
        if f.default_factory is not dataclasses.MISSING:
            return f.default_factory()
        return "(required)"

    def walk(cls, prefix, note=""):
        for f in dataclasses.fields(cls):
            if f.name in ("source", "options"):
                continue
            kind = _field_type(cls, f)
            if dataclasses.is_dataclass(kind):
                walk(kind, f"{prefix}{f.name}.")
                continue
            default = default_of(f)
            if isinstance(default, tuple):
                default = [_to_plain(dataclasses.asdict(d)) if dataclasses.is_dataclass(d) else d for d in default]
            shown = default if default == "(required)" else repr(default)
            bounds = _range_text(f.metadata)
            rows.append((f"{prefix}{f.name}", shown, f.metadata.get("unit", ""),
                         note + f.metadata.get("doc", "") + (f"; range {bounds}" if bounds else "")))
            item = typing.get_args(kind)[0] if typing.get_origin(kind) is tuple else None
            if item is not None and dataclasses.is_dataclass(item):
                walk(item, f"{prefix}{f.name}[].")

    walk(Scenario, "")
    for experiment, cls in OPTIONS.items():
        if cls is not NoOptions:
            walk(cls, "options.", f"({experiment}) ")
    seen, unique = set(), []
    for row in rows:  # identification and prediction share one options class
        if row[0] not in seen:
            seen.add(row[0])
            unique.append(row)
    return unique
