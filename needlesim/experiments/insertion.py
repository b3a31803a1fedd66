"""``experiment = "insertion"``: an open-loop insertion with the scenario's own steering (Ch. 5, 6).

Model engine: the Chapter 6 energy model steps over depth with the scenario's lateral-force
segments and rotations (:func:`needlesim.models.energy.simulate_insertion`), with the scenario's
tissue physics (``tissue.path_rule``, ``needle.bevel_length_mm``; conventions). Metrics: the
final-shape metrics of Table 5.2 and the tip at the depths of Tables 6.2/8.2.
"""

from __future__ import annotations

from needlesim.experiments.common import layers_of, model_engine_options, step_depths, steering_inputs, values_at
from needlesim.models.energy import simulate_insertion
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario


def run_insertion(scenario: Scenario) -> RunResult:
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
