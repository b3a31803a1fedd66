"""``experiment = "insertion"``: an open-loop insertion with the scenario's own steering (Ch. 5, 6).

Model engine: the Chapter 6 energy model steps over depth with the scenario's lateral-force
segments and rotations. Metrics: the final-shape metrics of Table 5.2 and the tip at the depths
of Tables 6.2/8.2.
"""

from __future__ import annotations

from needlesim.experiments.common import energy_model, step_depths, steering_inputs, values_at
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario


def run_insertion(scenario: Scenario) -> RunResult:
    model = energy_model(scenario)
    model.reset(scenario.insertion.pre_insertion_mm)
    depth = step_depths(scenario)
    force, sign = steering_inputs(scenario, depth)
    tip_force = sign * scenario.tissue.tip_force_N
    tips = [model.step(d, f, t) for d, f, t in zip(depth, force, tip_force)]
    z, u = model.sampled_shape(1.0)
    metrics = shape_metrics(z, u, entry_mm=scenario.setup.template_to_tissue_mm)
    metrics["tip_mm_at"] = values_at(depth, tips)
    metrics["rotations"] = len(scenario.steering.rotations_mm)
    return RunResult(
        scenario=scenario.source or scenario.name,
        engine="model",
        series={"depth_mm": depth, "tip_mm": tips, "lateral_force_N": force, "bevel_sign": sign},
        final_shape={"z_mm": z, "u_mm": u},
        metrics=metrics,
    )
