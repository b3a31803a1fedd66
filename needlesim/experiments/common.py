"""Scenario-to-model plumbing shared by the experiments."""

from __future__ import annotations

import math

import numpy as np

from needlesim.models.energy import InsertionModel, insertion_depths
from needlesim.models.energy_3d import InsertionModel3D
from needlesim.models.profiles import bevel_sign, lateral_force_profile
from needlesim.scenario import Scenario
from needlesim.steering import SteeringSchedule, rotation_speed_deg_s

REPORT_DEPTHS_MM = (30.0, 60.0, 80.0, 90.0, 100.0, 120.0, 140.0)
"""Depths at which tip values are reported (those of Tables 6.2 and 8.2)."""


def layers_of(scenario: Scenario) -> list[tuple[float, float]]:
    """``[(start_mm, stiffness_kPa), ...]`` of the scenario's tissue."""
    return [(layer.start_mm, layer.stiffness_kPa) for layer in scenario.tissue.layers]


def model_engine_options(scenario: Scenario) -> dict:
    """The energy-model keyword arguments of the model engine where it stands in for the bench: the
    scenario's tissue physics (conventions, "Tissue physics": ``path_rule`` from
    ``tissue.path_rule``, under ``"tip_relaxation"`` with ``tissue.path_relaxation_mm`` and
    ``tissue.cutting_offset_mm``, ``bevel_length_mm`` from ``needle.bevel_length_mm``) and its resolution
    (``max_step_mm`` from ``model.max_step_mm``: every experiment's insertion steps are solved in
    sub-steps of at most that, so the physics converges whatever ``insertion.step_mm`` the
    experiment samples at)."""
    tissue = scenario.tissue
    options = {"path_rule": tissue.path_rule, "bevel_length_mm": scenario.needle.bevel_length_mm,
               "max_step_mm": scenario.model.max_step_mm}
    if tissue.path_rule == "tip_relaxation":
        options.update(path_relaxation_mm=tissue.path_relaxation_mm, cutting_offset_mm=tissue.cutting_offset_mm)
    return options


def energy_model(scenario: Scenario, stiffness_scale: float = 1.0) -> InsertionModel:
    """The Chapter 6 model of the scenario's template bench (optionally with scaled stiffness), the
    thesis's model as the lockstep models and predictors use it: ``tip_position`` and the full bevel
    force from entry (conventions; the model engine's needle with the scenario's tissue physics is
    :func:`bench_model_3d`)."""
    layers = [(start, k * stiffness_scale) for start, k in layers_of(scenario)]
    return InsertionModel(scenario.setup.template_to_tissue_mm, scenario.setup.guide_mm, layers,
                          EI_Nm2=scenario.needle.EI_Nm2)


def bench_model_3d(scenario: Scenario, **options) -> InsertionModel3D:
    """The 3D energy model of the scenario's bench (template or base-clamped, conventions "Axes")
    with the model engine's tissue physics (:func:`model_engine_options`; ``options``: other
    :class:`~needlesim.models.energy_3d.InsertionModel3D` keyword arguments, or overrides), reset
    to the pre-insertion: the model engine's needle without its bench, as the model bench steps it
    and the 3D planner and MPC predict with it."""
    setup = scenario.setup
    if setup.kind == "base_clamped":
        geometry = {"tissue_mm": 0.0, "guide_mm": 0.0, "free_length_mm": setup.free_length_mm}
    else:
        geometry = {"tissue_mm": setup.template_to_tissue_mm, "guide_mm": setup.guide_mm}
    model = InsertionModel3D(**geometry, layers=layers_of(scenario), EI_Nm2=scenario.needle.EI_Nm2,
                             **{**model_engine_options(scenario), **options})
    model.reset(scenario.insertion.pre_insertion_mm)
    return model


def roll_rate_deg_per_mm(scenario: Scenario) -> float:
    """The rotation servo's speed per depth inserted [deg/mm]."""
    speed = scenario.insertion.speed_mm_s
    return rotation_speed_deg_s(scenario.steering, speed) / speed


def schedule_3d(scenario: Scenario, samples_mm: np.ndarray):
    """What the quasi-static 3D model (:func:`bench_model_3d`; the 3D planner's prediction, the
    duty-cycle benchmark) steps a 3D scenario through: ``(depth_mm, roll_deg, fx_N, fy_N)`` on
    the samples refined by the steering schedule (:meth:`SteeringSchedule.model_depths
    <needlesim.steering.SteeringSchedule.model_depths>`: at most a few degrees of the servo's roll
    per step), the servo's roll and the guide force there."""
    schedule = SteeringSchedule.of(scenario)
    rate = roll_rate_deg_per_mm(scenario)
    depth = schedule.model_depths(samples_mm, rate)
    fx, fy = schedule.guide_force_profile_N(depth)
    return depth, schedule.servo_roll_deg(depth, rate), fx, fy


def step_depths(scenario: Scenario) -> np.ndarray:
    """The experiments' sample depths from the pre-insertion to the final depth (every
    ``insertion.step_mm``)."""
    ins = scenario.insertion
    return insertion_depths(ins.depth_mm, ins.step_mm, ins.pre_insertion_mm)


def steering_inputs(scenario: Scenario, depth_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scenario's lateral guide force [N] and bevel sign at each depth."""
    segments = [(seg.start_mm, seg.end_mm, seg.force_N) for seg in scenario.steering.lateral]
    force = lateral_force_profile(depth_mm, segments)
    sign = bevel_sign(depth_mm, scenario.steering.rotations_mm, scenario.steering.rotation_ramp_mm)
    return force, sign


def metrics_3d(scenario: Scenario, depth_mm, tip_x_mm, tip_y_mm, clearance_mm: dict,
               peak_abs_force_N: float) -> dict:
    """The metrics every 3D insertion reports (:attr:`Scenario.three_d_keys
    <needlesim.scenario.Scenario.three_d_keys>`), on both engines, from the tip's ``(x, y)`` [mm] at
    the run's sample depths, the obstacles' minimum clearances [mm] and the peak guide force [N]:

    * ``tip_final_x_mm`` and ``tip_x_mm_at`` (the ``x`` axis; ``tip_final_mm``, ``tip_mm_at`` are ``y``);
    * ``target_error_mm`` (with a ``[target]``): the 3D distance from the tip at the final depth,
      ``(x, y, depth)``, to the target;
    * ``obstacle_clearance_mm`` (per obstacle) and ``min_obstacle_clearance_mm`` (their minimum;
      negative: inside a safety margin or colliding; :mod:`needlesim.obstacles`) with obstacles;
    * ``rotations``: the rotations commanded (events and spins begun,
      :meth:`~needlesim.steering.SteeringSchedule.rotation_count`);
    * ``peak_abs_force_N``: the largest magnitude of the guide force over the run.
    """
    depth = np.asarray(depth_mm, dtype=float)
    metrics = {"tip_final_x_mm": float(tip_x_mm[-1]), "tip_x_mm_at": values_at(depth, tip_x_mm)}
    target = scenario.target
    if target.defined:
        metrics["target_error_mm"] = float(math.dist((tip_x_mm[-1], tip_y_mm[-1], depth[-1]),
                                                     (target.x_mm, target.y_mm, target.depth_mm)))
    if clearance_mm:
        metrics["obstacle_clearance_mm"] = dict(clearance_mm)
        metrics["min_obstacle_clearance_mm"] = min(clearance_mm.values())
    metrics["rotations"] = SteeringSchedule.of(scenario).rotation_count(float(depth[-1]))
    metrics["peak_abs_force_N"] = float(peak_abs_force_N)
    return metrics


def values_at(depth_mm, values, at_mm=REPORT_DEPTHS_MM) -> dict[str, float]:
    """``{"60": value at 60 mm, ...}`` by linear interpolation, for the depths inside the run."""
    depth = np.asarray(depth_mm, dtype=float)
    out = {}
    for d in at_mm:
        if depth[0] <= d <= depth[-1]:
            out[f"{d:g}"] = float(np.interp(d, depth, values))
    return out
