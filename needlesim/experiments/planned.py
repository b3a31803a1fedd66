"""``experiment = "planned_steering"`` (thesis Chapter 7): plan with the model, steer the bench.

Planning (Section 7.1.1): :func:`~needlesim.models.planning.plan_trajectory` minimises eq. 7.2 over
the pulse force F_lc and start depth d_l1 with the scenario's nominal model (the thesis's model:
``tissue.model_tip_force_N``, ``tip_position``). Tracking (Section 7.1.2) steers the bench (either
engine, :mod:`~needlesim.experiments.bench_run`) in real time: at
every model step depth ``d_k`` the controller's model is reset to the measured tip path so far (the
ultrasound's detected y at each step depth, held between frames, straight over the
pre-insertion) and the inverse model
(:meth:`~needlesim.models.energy.InsertionModel.lateral_force_for_tip`, eqs. 7.3-7.5) gives the
guide force that takes the tip to the planned tip at ``d_{k+1}``; the guide (force mode, the
bench's PID) holds it over that step. The three safety criteria of Section 7.2 remove the force
for the rest of the insertion (``|F_l| > options.max_force_N``, ``|Delta F_l| >
options.max_force_step_N``, ``d > options.release_depth_mm``), and a removal applies at the step
that triggered it, exactly as :func:`~needlesim.models.planning.track_plan` does on a model plant
(whose loop takes an :class:`InsertionModel` plant, so the per-step rule is restated here).

Reduction: the same tissue and noise seed inserted again without any guide force (the free guide,
0 N), ``reduction_pct = 100 (1 - |tip_f| / |tip_f unsteered|)`` on the true final tips. Metrics
(``planned_force_N``, ``planned_start_mm``, ``reduction_pct``,
``max_tracking_error_mm`` = max |true tip - planned tip|, ``unsteered_tip_final_mm``,
``force_removed_at_mm``, ``force_removed_because``), plus ``ultrasound_tip_mae_mm``.
"""

from __future__ import annotations

import math

import numpy as np

from needlesim.experiments.bench_run import make_bench, run_sampled, run_trials, ultrasound_tip_mm
from needlesim.experiments.common import layers_of, step_depths
from needlesim.models.planning import PlanTracker, plan_trajectory
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario, ScenarioError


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


def _one_planned(nominal: Scenario, engine: str, trial: Scenario, seed: int, plan, bench_options: dict | None,
                 recorder=None) -> RunResult:
    options = nominal.options
    depth = step_depths(nominal)
    if depth.shape != plan.depth_mm.shape or not np.allclose(depth, plan.depth_mm):
        raise RuntimeError("the plan's step depths differ from the scenario's")
    bench = make_bench(trial, engine, seed, bench_options, recorder)
    tracker = PlanTracker(plan, options.max_force_N, options.max_force_step_N, options.release_depth_mm)
    n = depth.size
    measured, predicted, applied = np.zeros(n), np.full(n, np.nan), np.zeros(n)
    last_tip = {"mm": 0.0}

    def command(k):
        """The force held over the step ending at depth[k] (safety rules of Section 7.2)."""
        applied[k] = tracker.command(k)
        predicted[k] = tracker.predicted_N
        bench.set_guide_force(applied[k])

    def steer(k, sample):
        last_tip["mm"] = measured[k] = ultrasound_tip_mm(bench, last_tip["mm"])
        tracker.measure(depth[k], measured[k])
        if k + 1 < n:
            command(k + 1)

    command(0)
    steered = run_sampled(bench, depth, steer)
    unsteered = run_sampled(make_bench(trial, engine, seed, bench_options), depth)
    free = float(unsteered.tip_mm[-1])
    tips = steered.tip_mm
    metrics = shape_metrics(steered.shape_z_mm, steered.shape_u_mm, entry_mm=nominal.setup.template_to_tissue_mm)
    metrics.update({
        "planned_force_N": plan.lateral_force_N,
        "planned_start_mm": plan.start_depth_mm,
        "reduction_pct": 100.0 * (1.0 - abs(tips[-1]) / abs(free)) if free != 0 else math.nan,
        "max_tracking_error_mm": float(np.max(np.abs(tips - plan.tip_mm))),
        "unsteered_tip_final_mm": free,
        "force_removed_at_mm": tracker.removed_at_mm,
        "force_removed_because": tracker.removal_reason or "",
        "ultrasound_tip_mae_mm": float(np.mean(np.abs(measured - tips))),
        "physics_steps": steered.physics_steps + unsteered.physics_steps,
    })
    return RunResult(
        scenario=nominal.source or nominal.name, engine=engine,
        series={"depth_mm": depth, "tip_mm": tips, "planned_tip_mm": plan.tip_mm, "ultrasound_tip_mm": measured,
                "unsteered_tip_mm": unsteered.tip_mm, "lateral_force_N": steered.guide_force_N,
                "lateral_force_command_N": applied, "predicted_force_N": predicted,
                "bevel_sign": steered.bevel_sign, "time_s": steered.time_s},
        final_shape={"z_mm": steered.shape_z_mm, "u_mm": steered.shape_u_mm}, metrics=metrics,
    )


def run_planned_steering(scenario: Scenario, engine: str = "model", runs: int = 1, seed: int = 0,
                         bench_options: dict | None = None, recorder=None) -> RunResult:
    """Plan on the model, steer the bench on its ultrasound (module docstring); ``engine``, ``runs``,
    ``seed``, ``bench_options`` as in :func:`~needlesim.experiments.insertion.run_insertion` (one
    plan for all runs: the thesis plans once on the identified model)."""
    if scenario.setup.kind != "template":
        raise ScenarioError("setup.kind must be 'template' for the planned steering (it needs the guide)")
    if scenario.steering.lateral or scenario.steering.rotations_mm:
        raise ScenarioError("steering.lateral and steering.rotations_mm must be empty: the planner steers")
    plan = plan_for(scenario)
    return run_trials(lambda trial, s, rec: _one_planned(scenario, engine, trial, s, plan, bench_options, rec),
                      scenario, runs, seed, recorder)
