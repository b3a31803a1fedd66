"""``experiment = "bicycle"`` (thesis Chapter 4, Algorithm 4.1): fit, predict, rotate, check.

1. An unrotated insertion to ``options.fit_depth_mm`` on the base-clamped bench; the tip trajectory
   is *estimated* from the base sensor (the thesis uses the Section 3.2 estimator, Model 3), not
   taken from the ground truth.
2. The bicycle model is fitted to the (Savitzky-Golay smoothed) estimate and the optimal rotation
   depth for the target is searched on the ``grid_mm`` grid.
3. A second insertion to ``insertion.depth_mm`` with one 180-degree rotation at that depth; the
   targeting error is the ground-truth tip at the target depth minus the target offset, and the
   bicycle prediction is compared with the ground truth before and after the rotation (Table 4.2).

The fit, the target and the targeting error are taken relative to the tip at the start of the run
(after the pre-insertion), the reference the thesis's measurements use (Chapter 2: the needle is pre-inserted so that an initial
needle location can be observed). On the base-clamped model the long free needle takes most of its
first deflection when the bevel force comes on (about ``F_t L^3 / 3 EI``); relative to that start
the trajectory is the smooth, curving path the bicycle model describes. Series and shape stay in
absolute deflection; the bicycle prediction is drawn from the start position.
"""

from __future__ import annotations

import numpy as np

from needlesim.experiments.common import step_depths
from needlesim.experiments.estimation import base_clamped_insertion
from needlesim.models.bicycle import fit_bicycle, optimal_rotation_depth, tip_trajectory
from needlesim.models.profiles import bevel_sign
from needlesim.models.quasistatic import clamp_moment, estimate_tip
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario, ScenarioError


def run_bicycle(scenario: Scenario) -> RunResult:
    options, setup = scenario.options, scenario.setup
    if not options.target_depth_mm <= scenario.insertion.depth_mm:
        raise ScenarioError(f"options.target_depth_mm must be <= insertion.depth_mm={scenario.insertion.depth_mm}")
    depth = step_depths(scenario)
    fit_depth = depth[depth <= options.fit_depth_mm]
    if fit_depth.size < 10:
        raise ScenarioError("options.fit_depth_mm must leave at least 10 steps after the pre-insertion")
    _, fit_tips, F_b, M_R = base_clamped_insertion(scenario, fit_depth, np.ones_like(fit_depth))
    estimated = estimate_tip(F_b, clamp_moment(M_R, F_b, setup.sensor_offset_mm), fit_depth,
                             setup.free_length_mm, model=options.estimator_model, EI_Nm2=scenario.needle.EI_Nm2)
    estimated_start = estimated[0]
    fit = fit_bicycle(fit_depth, estimated - estimated_start, window_mm=options.smoothing_window_mm)
    rotation = optimal_rotation_depth(fit.l_mm, fit.phi_rad, fit.theta0_rad, options.target_depth_mm,
                                      options.target_offset_mm, options.grid_mm)
    bevel = bevel_sign(depth, (rotation,), scenario.steering.rotation_ramp_mm)
    model, tips, _, _ = base_clamped_insertion(scenario, depth, bevel)
    start = tips[0]
    predicted = start + tip_trajectory(depth, fit.l_mm, fit.phi_rad, fit.theta0_rad, rotations_mm=(rotation,))
    before, after = depth < rotation, depth >= rotation
    z, u = model.sampled_shape(1.0)
    metrics = shape_metrics(z, u, entry_mm=setup.free_length_mm - scenario.insertion.depth_mm)
    metrics.update({
        "rotation_depth_mm": rotation,
        "targeting_error_mm": float(np.interp(options.target_depth_mm, depth, tips) - start) - options.target_offset_mm,
        "bicycle": {"l_mm": fit.l_mm, "phi_rad": fit.phi_rad, "theta0_rad": fit.theta0_rad,
                    "kappa_per_mm": fit.kappa_per_mm, "fit_rms_mm": fit.rms_mm},
        "fit_estimate_mae_mm": float(np.mean(np.abs(estimated - fit_tips))),
        "prediction_mae_mm": {"before_rotation": float(np.mean(np.abs(predicted[before] - tips[before])))
                              if before.any() else None,
                              "after_rotation": float(np.mean(np.abs(predicted[after] - tips[after])))},
    })
    return RunResult(
        scenario=scenario.source or scenario.name, engine="model",
        series={"depth_mm": depth, "tip_mm": tips, "bicycle_prediction_tip_mm": predicted,
                "lateral_force_N": np.zeros_like(depth), "bevel_sign": bevel},
        final_shape={"z_mm": z, "u_mm": u}, metrics=metrics,
        extra_series={"fit_run": {"depth_mm": fit_depth, "tip_mm": fit_tips, "estimate_tip_mm": estimated,
                                  "bicycle_fit_tip_mm": estimated_start + fit.fitted_tip_mm}},
    )
