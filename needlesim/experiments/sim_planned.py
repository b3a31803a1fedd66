"""``experiment = "planned_steering"`` on the sim engine (thesis Chapter 7): plan with the model, steer the testbed.

Planning (Section 7.1.1) is the model engine's: :func:`~needlesim.models.planning.plan_trajectory`
with the scenario's nominal model. Tracking (Section 7.1.2) steers the *testbed* in real time: at
every model step depth ``d_k`` the controller's model is reset to the measured tip path so far (the
ultrasound's detected y at each step depth, held between frames, straight over the
pre-insertion) and the inverse model
(:meth:`~needlesim.models.energy.InsertionModel.lateral_force_for_tip`, eqs. 7.3-7.5) gives the
guide force that takes the tip to the planned tip at ``d_{k+1}``; the guide (force mode, the
testbed's PID) holds it over that step. The three safety criteria of Section 7.2 remove the force
for the rest of the insertion (``|F_l| > options.max_force_N``, ``|Delta F_l| >
options.max_force_step_N``, ``d > options.release_depth_mm``), and a removal applies at the step
that triggered it, exactly as :func:`~needlesim.models.planning.track_plan` does on a model plant
(whose loop takes an :class:`InsertionModel` plant, so the per-step rule is restated here).

Reduction: the same tissue and noise seed inserted again without any guide force (the free guide,
0 N), ``reduction_pct = 100 (1 - |tip_f| / |tip_f unsteered|)`` on the true final tips. Metrics
under the model engine's keys (``planned_force_N``, ``planned_start_mm``, ``reduction_pct``,
``max_tracking_error_mm`` = max |true tip - planned tip|, ``unsteered_tip_final_mm``,
``force_removed_at_mm``, ``force_removed_because``), plus ``ultrasound_tip_mae_mm``.
"""

from __future__ import annotations

import math

import numpy as np

from needlesim.experiments.common import step_depths
from needlesim.experiments.planned import plan_for
from needlesim.experiments.sim_bench import (aggregate_runs, make_testbed, run_sampled, trial_scenarios,
                                             ultrasound_tip_mm)
from needlesim.models.planning import PlanTracker
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario, ScenarioError


def _one_planned(nominal: Scenario, trial: Scenario, seed: int, plan, testbed_options: dict | None,
                 recorder=None) -> RunResult:
    options = nominal.options
    depth = step_depths(nominal)
    if depth.shape != plan.depth_mm.shape or not np.allclose(depth, plan.depth_mm):
        raise RuntimeError("the plan's step depths differ from the scenario's")
    testbed = make_testbed(trial, seed, testbed_options, recorder)
    tracker = PlanTracker(plan, options.max_force_N, options.max_force_step_N, options.release_depth_mm)
    n = depth.size
    measured, predicted, applied = np.zeros(n), np.full(n, np.nan), np.zeros(n)
    last_tip = {"mm": 0.0}

    def command(k):
        """The force held over the step ending at depth[k] (safety rules of Section 7.2)."""
        applied[k] = tracker.command(k)
        predicted[k] = tracker.predicted_N
        testbed.set_guide_force(applied[k])

    def steer(k, sample):
        last_tip["mm"] = measured[k] = ultrasound_tip_mm(testbed, last_tip["mm"])
        tracker.measure(depth[k], measured[k])
        if k + 1 < n:
            command(k + 1)

    command(0)
    steered = run_sampled(testbed, depth, steer)
    unsteered = run_sampled(make_testbed(trial, seed, testbed_options), depth)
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
        scenario=nominal.source or nominal.name, engine="sim",
        series={"depth_mm": depth, "tip_mm": tips, "planned_tip_mm": plan.tip_mm, "ultrasound_tip_mm": measured,
                "unsteered_tip_mm": unsteered.tip_mm, "lateral_force_N": steered.guide_force_N,
                "lateral_force_command_N": applied, "predicted_force_N": predicted,
                "bevel_sign": steered.bevel_sign, "time_s": steered.time_s},
        final_shape={"z_mm": steered.shape_z_mm, "u_mm": steered.shape_u_mm}, metrics=metrics,
    )


def run_sim_planned_steering(scenario: Scenario, runs: int = 1, seed: int = 0,
                             testbed_options: dict | None = None, recorder=None) -> RunResult:
    """Plan on the model, steer the testbed on its ultrasound (module docstring); ``runs``,
    ``seed``, ``testbed_options`` as in :func:`~needlesim.experiments.sim_insertion.run_sim_insertion`
    (one plan for all runs: the thesis plans once on the identified model)."""
    if scenario.setup.kind != "template":
        raise ScenarioError("setup.kind must be 'template' for the sim-engine planned steering (it needs the guide)")
    if scenario.steering.lateral or scenario.steering.rotations_mm:
        raise ScenarioError("steering.lateral and steering.rotations_mm must be empty: the planner steers")
    plan = plan_for(scenario)
    trials = trial_scenarios(scenario, runs, seed)
    return aggregate_runs([_one_planned(scenario, trial, s, plan, testbed_options, recorder if i == 0 else None)
                           for i, (trial, s) in enumerate(trials)], trials)
