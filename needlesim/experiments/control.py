"""``experiment = "control"`` (thesis Section 6.4): bang-bang rotation and PI lateral force in the loop.

Model engine: :func:`needlesim.models.control.simulate_control` on the scenario's energy model
(the plant, with the scenario's tissue physics; conventions); the
bevel sign ramps over ``steering.rotation_ramp_mm`` after each rotation (Section 6.2.1: "within
3 seconds", 15 mm at 5 mm/s).
"""

from __future__ import annotations

import numpy as np

from needlesim.experiments.common import layers_of, model_engine_options, values_at
from needlesim.models.control import simulate_control
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario


def run_control(scenario: Scenario) -> RunResult:
    options, setup, ins = scenario.options, scenario.setup, scenario.insertion
    result = simulate_control(
        setup.template_to_tissue_mm, setup.guide_mm, layers_of(scenario), scenario.tissue.tip_force_N,
        depth_mm=ins.depth_mm, step_mm=ins.step_mm, speed_mm_s=ins.speed_mm_s,
        pre_insertion_mm=ins.pre_insertion_mm, rotation_ramp_s=scenario.steering.rotation_ramp_mm / ins.speed_mm_s,
        use_rotation=options.use_rotation, use_lateral=options.use_lateral, threshold_mm=options.threshold_mm,
        kp_N_per_mm=options.kp_N_per_mm, ki_N_per_mm_s=options.ki_N_per_mm_s, saturation_N=options.saturation_N,
        EI_Nm2=scenario.needle.EI_Nm2, **model_engine_options(scenario),
    )
    metrics = shape_metrics(result.shape_z_mm, result.shape_u_mm, entry_mm=setup.template_to_tissue_mm)
    metrics.update({
        "rotations": result.rotations,
        "rotation_depths_mm": list(result.rotation_depths_mm),
        "peak_abs_force_N": result.peak_abs_force_N,
        "max_abs_tip_mm": float(np.max(np.abs(result.tip_mm))),
        "tip_mm_at": values_at(result.depth_mm, result.tip_mm),
    })
    return RunResult(
        scenario=scenario.source or scenario.name, engine="model",
        series={"depth_mm": result.depth_mm, "tip_mm": result.tip_mm,
                "lateral_force_N": result.lateral_force_N, "bevel_sign": result.bevel_sign},
        final_shape={"z_mm": result.shape_z_mm, "u_mm": result.shape_u_mm}, metrics=metrics,
    )
