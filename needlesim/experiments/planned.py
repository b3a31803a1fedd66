"""``experiment = "planned_steering"`` (thesis Chapter 7): plan the lateral-force pulse, then track it.

Planning (Section 7.1.1): :func:`needlesim.models.planning.plan_trajectory` minimises eq. 7.2 over
the pulse force F_lc and start depth d_l1 with the scenario's model. Tracking (Section 7.1.2): on the
model engine the plant is the energy model with the scenario's tissue physics (no noise; with the
default ``tip_heading`` physics it differs from the planner's thesis model, conventions), steered
step by step with the inverse model and the three safety criteria; the sim engine replaces the
plant.
"""

from __future__ import annotations

from needlesim.experiments.common import energy_model, layers_of
from needlesim.models.planning import plan_trajectory, track_plan
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario


def plan_for(scenario: Scenario):
    """The Section 7.1.1 plan on the scenario's nominal model (both engines steer along it)."""
    options, setup, ins = scenario.options, scenario.setup, scenario.insertion
    return plan_trajectory(
        setup.template_to_tissue_mm, setup.guide_mm, layers_of(scenario), scenario.tissue.models_tip_force_N,
        depth_mm=ins.depth_mm, step_mm=ins.step_mm, pre_insertion_mm=ins.pre_insertion_mm,
        release_depth_mm=options.release_depth_mm, line_start_mm=options.line_start_mm,
        force_bounds_N=options.force_bounds_N, start_bounds_mm=options.start_bounds_mm,
        EI_Nm2=scenario.needle.EI_Nm2,
    )


def run_planned_steering(scenario: Scenario) -> RunResult:
    options, setup, ins = scenario.options, scenario.setup, scenario.insertion
    plan = plan_for(scenario)
    plant = energy_model(scenario, bench=True)
    plant.reset(ins.pre_insertion_mm)
    tracked = track_plan(plan, plant, scenario.tissue.tip_force_N, max_force_N=options.max_force_N,
                         max_force_change_N=options.max_force_step_N,
                         release_depth_mm=options.release_depth_mm)
    metrics = shape_metrics(tracked.shape_z_mm, tracked.shape_u_mm, entry_mm=setup.template_to_tissue_mm)
    metrics.update({
        "planned_force_N": plan.lateral_force_N,
        "planned_start_mm": plan.start_depth_mm,
        "reduction_pct": tracked.reduction_percent,
        "max_tracking_error_mm": tracked.max_tracking_error_mm,
        "unsteered_tip_final_mm": tracked.unsteered_final_tip_mm,
        "force_removed_at_mm": tracked.removed_at_mm,
        "force_removed_because": tracked.removal_reason or "",
    })
    return RunResult(
        scenario=scenario.source or scenario.name, engine="model",
        series={"depth_mm": tracked.depth_mm, "tip_mm": tracked.tip_mm, "planned_tip_mm": tracked.planned_tip_mm,
                "lateral_force_N": tracked.force_N, "bevel_sign": [1.0] * len(tracked.depth_mm)},
        final_shape={"z_mm": tracked.shape_z_mm, "u_mm": tracked.shape_u_mm}, metrics=metrics,
    )
