"""``experiment = "estimation"`` (thesis Chapter 3): force/torque estimators on the base sensor.

Model engine: the base-clamped bench (:meth:`InsertionModel.base_clamped`, with the scenario's
tissue physics, conventions) is the ground truth;
after every step its base resultants are turned into what the sensor reports (moment about the
sensor centre, ``M_R = M_b + F_b c``), the clamp-offset correction is applied
(:func:`~needlesim.models.quasistatic.clamp_moment`) and each chosen estimator (Models 1-5)
estimates the tip from the two numbers, as Algorithm 3.1 does at sensor rate.
"""

from __future__ import annotations

import numpy as np

from needlesim.experiments.common import layers_of, model_engine_options, step_depths, steering_inputs, values_at
from needlesim.models.energy import InsertionModel
from needlesim.models.quasistatic import clamp_moment, estimate_tip
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario, ScenarioError


def base_clamped_insertion(scenario: Scenario, depth_mm: np.ndarray, bevel: np.ndarray):
    """Ground-truth insertion on the base-clamped bench: (model, tips [mm], F_b [N], M_R [N m])."""
    if scenario.setup.kind != "base_clamped":
        raise ScenarioError(f"setup.kind must be 'base_clamped' for experiment {scenario.experiment!r}")
    if scenario.steering.lateral:
        raise ScenarioError("steering.lateral must be empty on the base-clamped bench (it has no guide)")
    model = InsertionModel.base_clamped(scenario.setup.free_length_mm, layers_of(scenario),
                                        EI_Nm2=scenario.needle.EI_Nm2, **model_engine_options(scenario))
    model.reset(scenario.insertion.pre_insertion_mm)
    offset_m = scenario.setup.sensor_offset_mm * 1e-3
    tips, force, sensor_moment = [], [], []
    for d, sign in zip(depth_mm, bevel):
        tips.append(model.step(d, 0.0, sign * scenario.tissue.tip_force_N))
        F_b, M_b = model.base_resultants()
        force.append(F_b)
        sensor_moment.append(M_b + F_b * offset_m)
    return model, np.array(tips), np.array(force), np.array(sensor_moment)


def run_estimation(scenario: Scenario) -> RunResult:
    depth = step_depths(scenario)
    _, bevel = steering_inputs(scenario, depth)
    model, tips, F_b, M_R = base_clamped_insertion(scenario, depth, bevel)
    M_b = clamp_moment(M_R, F_b, scenario.setup.sensor_offset_mm)
    series = {"depth_mm": depth, "tip_mm": tips, "lateral_force_N": np.zeros_like(depth), "bevel_sign": bevel,
              "base_force_N": F_b, "sensor_moment_Nm": M_R}
    mae, mae_to, error_at = {}, {}, {}
    for number in scenario.options.models:
        estimate = estimate_tip(F_b, M_b, depth, scenario.setup.free_length_mm, model=number,
                                EI_Nm2=scenario.needle.EI_Nm2)
        name = f"model{number}"
        series[f"{name}_estimate_tip_mm"] = estimate
        error = estimate - tips
        mae[name] = float(np.mean(np.abs(error)))
        mae_to[name] = {f"{d:g}": float(np.mean(np.abs(error[depth <= d])))
                        for d in scenario.options.compare_depths_mm if depth[0] <= d <= depth[-1]}
        error_at[name] = values_at(depth, error, scenario.options.compare_depths_mm)
    z, u = model.sampled_shape(1.0)
    entry = scenario.setup.free_length_mm - scenario.insertion.depth_mm
    metrics = shape_metrics(z, u, entry_mm=entry)
    metrics.update({"tip_mm_at": values_at(depth, tips, scenario.options.compare_depths_mm),
                    "estimate_mae_mm": mae, "estimate_mae_mm_to": mae_to, "estimate_error_mm_at": error_at})
    return RunResult(scenario=scenario.source or scenario.name, engine="model", series=series,
                     final_shape={"z_mm": z, "u_mm": u}, metrics=metrics)
