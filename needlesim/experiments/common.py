"""Scenario-to-model plumbing shared by the experiments."""

from __future__ import annotations

import numpy as np

from needlesim.models.energy import InsertionModel, insertion_depths
from needlesim.models.profiles import bevel_sign, lateral_force_profile
from needlesim.scenario import Scenario

REPORT_DEPTHS_MM = (30.0, 60.0, 80.0, 90.0, 100.0, 120.0, 140.0)
"""Depths at which tip values are reported (those of Tables 6.2 and 8.2)."""


def layers_of(scenario: Scenario) -> list[tuple[float, float]]:
    """``[(start_mm, stiffness_kPa), ...]`` of the scenario's tissue."""
    return [(layer.start_mm, layer.stiffness_kPa) for layer in scenario.tissue.layers]


def model_engine_options(scenario: Scenario) -> dict:
    """The energy-model keyword arguments of the model engine where it stands in for the bench: the
    scenario's tissue physics (conventions, "Tissue physics": ``path_rule`` from
    ``tissue.path_rule``, ``bevel_length_mm`` from ``needle.bevel_length_mm``) and its resolution
    (``max_step_mm`` from ``model.max_step_mm``: every experiment's insertion steps are solved in
    sub-steps of at most that, so the physics converges whatever ``insertion.step_mm`` the
    experiment samples at)."""
    return {"path_rule": scenario.tissue.path_rule, "bevel_length_mm": scenario.needle.bevel_length_mm,
            "max_step_mm": scenario.model.max_step_mm}


def energy_model(scenario: Scenario, stiffness_scale: float = 1.0, *, bench: bool = False) -> InsertionModel:
    """The Chapter 6 model of the scenario's template bench (optionally with scaled stiffness).

    ``bench=True``: the model engine's bench, with the scenario's tissue physics
    (:func:`model_engine_options`). Otherwise the thesis's model as controllers, estimators and the
    lockstep models use it: ``tip_position`` and the full bevel force from entry (conventions).
    """
    layers = [(start, k * stiffness_scale) for start, k in layers_of(scenario)]
    return InsertionModel(scenario.setup.template_to_tissue_mm, scenario.setup.guide_mm, layers,
                          EI_Nm2=scenario.needle.EI_Nm2, **(model_engine_options(scenario) if bench else {}))


def step_depths(scenario: Scenario) -> np.ndarray:
    """The model-engine step depths from the pre-insertion to the final depth."""
    ins = scenario.insertion
    return insertion_depths(ins.depth_mm, ins.step_mm, ins.pre_insertion_mm)


def steering_inputs(scenario: Scenario, depth_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scenario's lateral guide force [N] and bevel sign at each depth."""
    segments = [(seg.start_mm, seg.end_mm, seg.force_N) for seg in scenario.steering.lateral]
    force = lateral_force_profile(depth_mm, segments)
    sign = bevel_sign(depth_mm, scenario.steering.rotations_mm, scenario.steering.rotation_ramp_mm)
    return force, sign


def values_at(depth_mm, values, at_mm=REPORT_DEPTHS_MM) -> dict[str, float]:
    """``{"60": value at 60 mm, ...}`` by linear interpolation, for the depths inside the run."""
    depth = np.asarray(depth_mm, dtype=float)
    out = {}
    for d in at_mm:
        if depth[0] <= d <= depth[-1]:
            out[f"{d:g}"] = float(np.interp(d, depth, values))
    return out
