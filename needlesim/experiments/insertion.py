"""``experiment = "insertion"``: an open-loop insertion with the scenario's own steering (Ch. 5, 6).

Model engine: the Chapter 6 energy model steps over depth with the scenario's lateral-force
segments and rotations (:func:`needlesim.models.energy.simulate_insertion`), with the scenario's
tissue physics (``tissue.path_rule``, ``needle.bevel_length_mm``; conventions). Metrics: the
final-shape metrics of Table 5.2 and the tip at the depths of Tables 6.2/8.2.

3D scenarios (:attr:`~needlesim.scenario.Scenario.three_d_keys`: rotations by any angle, duty-cycled
spin, guide forces off the steering plane, a ``[target]``, ``[[obstacles]]``) run the model in both
lateral axes (:class:`~needlesim.models.energy_3d.InsertionModel3D`) with the steering schedule of
:mod:`needlesim.steering`: at each step the guide force ``(F_x, F_y)`` and the roll angle at the
step's depth (the loads of a step are those at its end, as on the planar path), the roll being the
base angle the rotation servo delivers (:meth:`~needlesim.steering.SteeringSchedule.servo_roll_deg`,
the testbed's servo speed in depth, so a rotation turns over depth as it does on the bench, where
the planar path flips the bevel sign at once), on a depth grid refined where the needle turns
(:meth:`~needlesim.steering.SteeringSchedule.model_depths`). The result adds ``series.tip_x_mm``,
``tip_y_mm`` (= ``tip_mm``), ``lateral_force_x_N``, ``roll_deg``, ``final_shape.x_mm`` and the
metrics of :func:`~needlesim.experiments.common.metrics_3d`, the obstacles' clearance taken from the
model's shape after every step (its centreline from the needle's base, straight behind the
template, to the tip). Planar scenarios keep the planar path.
"""

from __future__ import annotations

import numpy as np

from needlesim.conventions import bevel_direction
from needlesim.experiments.common import (bench_model_3d, layers_of, metrics_3d, model_engine_options, schedule_3d,
                                          step_depths, steering_inputs, values_at)
from needlesim.models.energy import simulate_insertion
from needlesim.models.energy_3d import InsertionModel3D
from needlesim.obstacles import ClearanceTracker
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario

SHAPE_SPACING_MM = 1.0
"""Spacing of the model's shape samples [mm]: the final shape, and the centreline measured against
the obstacles after each step."""


def run_insertion(scenario: Scenario) -> RunResult:
    if scenario.is_3d:
        return _run_insertion_3d(scenario)
    depth = step_depths(scenario)
    force, sign = steering_inputs(scenario, depth)
    insertion = simulate_insertion(
        depth, force, sign * scenario.tissue.tip_force_N, tissue_mm=scenario.setup.template_to_tissue_mm,
        guide_mm=scenario.setup.guide_mm, layers=layers_of(scenario), EI_Nm2=scenario.needle.EI_Nm2,
        pre_insertion_mm=scenario.insertion.pre_insertion_mm, **model_engine_options(scenario),
    )
    z, u = insertion.shape_z_mm, insertion.shape_u_mm
    metrics = shape_metrics(z, u, entry_mm=scenario.setup.template_to_tissue_mm)
    metrics["tip_mm_at"] = values_at(depth, insertion.tip_mm)
    metrics["rotations"] = len(scenario.steering.rotations_mm)
    return RunResult(
        scenario=scenario.source or scenario.name,
        engine="model",
        series={"depth_mm": depth, "tip_mm": insertion.tip_mm, "lateral_force_N": force, "bevel_sign": sign},
        final_shape={"z_mm": z, "u_mm": u},
        metrics=metrics,
    )


def _centreline_mm(model: InsertionModel3D, scenario: Scenario) -> np.ndarray:
    """The model needle's centreline in template coordinates (conventions), base to tip [mm]."""
    z, u = model.sampled_shape(SHAPE_SPACING_MM)
    surface = scenario.setup.template_to_tissue_mm
    base = [0.0, 0.0, model.length_mm - scenario.needle.length_mm - surface]  # straight behind the template
    return np.vstack((base, np.column_stack((u, z - surface))))


def _run_insertion_3d(scenario: Scenario) -> RunResult:
    """The 3D insertion on the model engine (module docstring)."""
    setup = scenario.setup
    samples = step_depths(scenario)
    depth, roll, fx, fy = schedule_3d(scenario, samples)
    model = bench_model_3d(scenario)
    obstacles = ClearanceTracker(scenario.obstacles, scenario.needle.outer_diameter_mm / 2) if scenario.obstacles else None
    tips = np.zeros((depth.size, 2))
    for k in range(depth.size):
        tips[k] = model.step(depth[k], (fx[k], fy[k]), scenario.tissue.tip_force_N, roll[k])
        if obstacles is not None:
            obstacles.update(_centreline_mm(model, scenario))
    at = np.searchsorted(depth, samples)
    tip_x, tip_y = tips[at, 0], tips[at, 1]
    z, u = model.sampled_shape(SHAPE_SPACING_MM)
    metrics = shape_metrics(z, u[:, 1], entry_mm=setup.template_to_tissue_mm)
    metrics["tip_mm_at"] = values_at(samples, tip_y)
    metrics.update(metrics_3d(scenario, samples, tip_x, tip_y, {} if obstacles is None else obstacles.clearance_mm,
                              float(np.max(np.hypot(fx, fy), initial=0.0))))
    return RunResult(
        scenario=scenario.source or scenario.name,
        engine="model",
        series={"depth_mm": samples, "tip_mm": tip_y, "tip_x_mm": tip_x, "tip_y_mm": tip_y,
                "lateral_force_N": fy[at], "lateral_force_x_N": fx[at], "roll_deg": roll[at],
                "bevel_sign": np.array([bevel_direction(angle)[1] for angle in roll[at]])},
        final_shape={"z_mm": z, "u_mm": u[:, 1], "x_mm": u[:, 0]},
        metrics=metrics,
    )
