"""``experiment = "identification"`` and ``"prediction"`` (thesis Chapter 8).

Identification (Section 8.2): the needle is inserted straight to ``d_K``; the actuated guide holds a
lateral displacement perpendicular to the bevel plane (so the shape before it is zero, u_0 = 0); the
needle shape inside tissue is sampled every ``scan_spacing_mm`` (the ultrasound scan), and K follows
from the energy balance (:func:`needlesim.models.identification.identify_stiffness`). On the model
engine the displaced shape comes from the Chapter 6 energy model of the scenario's tissue and tissue
physics (conventions), with the guide force that produces the requested displacement (the model is
linear in the force).

Prediction (Section 8.3): K identified at ``d_K``; the tip force identified (eq. 6.16-6.18) on the
tip trajectory from ``d_K`` to ``d_s``; the energy model with both predicts the tip beyond ``d_s``,
starting from the trajectory measured up to ``d_s``. The "measured" trajectory is the ground truth
insertion with the scenario's true K and F_t and its tissue physics; the identification and the
predictor are the thesis's models (``tip_position``, full bevel force from entry), so with the
default physics their errors include the model's.
"""

from __future__ import annotations

import numpy as np

from needlesim.experiments.common import energy_model, step_depths, values_at
from needlesim.models.energy import identify_tip_force
from needlesim.models.identification import identify_stiffness
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario, ScenarioError

_LAST_STEP_MM = 0.05
"""The displaced shape is solved as a final short step to d_K; its newest-segment springs span this."""


def displaced_shape(scenario: Scenario, depth_mm: float, displacement_mm: float):
    """Guide force [N] and needle (z, u) [mm] when the guide holds ``displacement_mm`` at ``depth_mm``."""
    unit = energy_model(scenario, bench=True)
    unit.reset(depth_mm - _LAST_STEP_MM)
    probe = unit.copy()
    probe.step(depth_mm, 1.0, 0.0)
    per_newton = float(probe.shape(scenario.setup.guide_mm))
    force = displacement_mm / per_newton
    unit.step(depth_mm, force, 0.0)
    return force, unit


def _identify(scenario: Scenario, depth_mm: float) -> tuple[float, float, tuple]:
    options, setup = scenario.options, scenario.setup
    force, model = displaced_shape(scenario, depth_mm, options.guide_displacement_mm)
    count = max(3, int(np.floor(depth_mm / options.scan_spacing_mm)))
    z = setup.template_to_tissue_mm + depth_mm - options.scan_spacing_mm * np.arange(count)[::-1]
    u = model.shape(z)
    stiffness = identify_stiffness(z, u, force, options.guide_displacement_mm, setup.guide_mm,
                                   setup.template_to_tissue_mm, depth_mm, EI_Nm2=scenario.needle.EI_Nm2,
                                   shape_model=options.shape_model)
    return stiffness, force, model.sampled_shape(1.0)


def _true_stiffness(scenario: Scenario) -> float:
    if len(scenario.tissue.layers) != 1:
        raise ScenarioError("tissue.layers must hold one layer for the Chapter 8 identification (Section 8.5)")
    return scenario.tissue.layers[0].stiffness_kPa


def run_identification(scenario: Scenario) -> RunResult:
    true_k = _true_stiffness(scenario)
    depth = scenario.options.stiffness_depth_mm
    if depth > scenario.insertion.depth_mm:
        raise ScenarioError(f"options.stiffness_depth_mm must be <= insertion.depth_mm={scenario.insertion.depth_mm}")
    stiffness, force, (z, u) = _identify(scenario, depth)
    metrics = shape_metrics(z, u, entry_mm=scenario.setup.template_to_tissue_mm)
    metrics.update({
        "stiffness_kPa": stiffness,
        "true_stiffness_kPa": true_k,
        "stiffness_error_pct": 100.0 * (stiffness - true_k) / true_k,
        "guide_force_N": force,
    })
    return RunResult(
        scenario=scenario.source or scenario.name, engine="model",
        series={"depth_mm": [depth], "tip_mm": [float(u[-1])], "lateral_force_N": [force], "bevel_sign": [1.0]},
        final_shape={"z_mm": z, "u_mm": u}, metrics=metrics,
    )


def run_prediction(scenario: Scenario) -> RunResult:
    options = scenario.options
    true_k = _true_stiffness(scenario)
    d_k, d_s = options.stiffness_depth_mm, options.switch_depth_mm
    if not scenario.insertion.pre_insertion_mm < d_k < d_s < scenario.insertion.depth_mm:
        raise ScenarioError(
            "options.switch_depth_mm must be > options.stiffness_depth_mm > insertion.pre_insertion_mm "
            f"and < insertion.depth_mm, got d_K={d_k}, d_s={d_s}"
        )
    stiffness, _, _ = _identify(scenario, d_k)
    # ground truth ("measured") unsteered insertion
    truth = energy_model(scenario, bench=True)
    truth.reset(scenario.insertion.pre_insertion_mm)
    depth = step_depths(scenario)
    tips = np.array([truth.step(d, 0.0, scenario.tissue.tip_force_N) for d in depth])
    z, u = truth.sampled_shape(1.0)
    # tip force from d_K to d_s with the identified K
    measured = depth <= d_s
    identified_layers = [(0.0, stiffness)]
    tip_force = identify_tip_force(depth[measured], tips[measured], scenario.setup.template_to_tissue_mm,
                                   scenario.setup.guide_mm, identified_layers, from_depth_mm=d_k,
                                   to_depth_mm=d_s, EI_Nm2=scenario.needle.EI_Nm2).mean_N
    # prediction beyond d_s from the measured path
    predictor = energy_model(scenario, stiffness_scale=stiffness / true_k)
    path_depth = np.concatenate(([0.0], depth[measured]))
    path_tip = np.concatenate(([0.0], tips[measured]))
    predictor.reset(path_depth_mm=path_depth, path_tip_mm=path_tip)
    predicted = np.full(depth.shape, np.nan)
    predicted[measured] = tips[measured]
    for k in np.flatnonzero(~measured):
        predicted[k] = predictor.step(depth[k], 0.0, tip_force)
    beyond = ~measured
    metrics = shape_metrics(z, u, entry_mm=scenario.setup.template_to_tissue_mm)
    metrics.update({
        "stiffness_kPa": stiffness,
        "true_stiffness_kPa": true_k,
        "tip_force_N": tip_force,
        "true_tip_force_N": scenario.tissue.tip_force_N,
        "tip_mm_at": values_at(depth, tips),
        "predicted_tip_mm_at": values_at(depth, predicted),
        "prediction_mae_mm": float(np.mean(np.abs(predicted[beyond] - tips[beyond]))),
    })
    return RunResult(
        scenario=scenario.source or scenario.name, engine="model",
        series={"depth_mm": depth, "tip_mm": tips, "predicted_tip_mm": predicted,
                "lateral_force_N": np.zeros_like(depth), "bevel_sign": np.ones_like(depth)},
        final_shape={"z_mm": z, "u_mm": u}, metrics=metrics,
    )
