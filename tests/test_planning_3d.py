"""The 3D planner (needlesim.models.planning_3d) and the 3D bang-bang baseline
(needlesim.controllers.bang_bang_3d)."""

from __future__ import annotations

import numpy as np
import pytest

import needlesim
from needlesim.controllers.bang_bang_3d import BangBang3D, run_bang_bang_3d
from needlesim.conventions import bevel_direction
from needlesim.models.planning_3d import _Decoder, Plan3D, evaluate_plan_3d, plan_steering_3d
from needlesim.scenario import ScenarioError, load_scenario

UNSTEERED = Plan3D((), 0.0, 90.0, 0.0, 0.0)


@pytest.mark.parametrize("engine", ["model", "sim"])
def test_pubic_arch_planned_steering_reaches_the_target_clear_of_the_arch(engine):
    """The bundled (planned) steering: within 0.5 mm of the target, clear of the margin on both
    engines (measured 0.12 / 0.11 mm, clearance 0.74 / 0.75 mm); unsteered the needle passes within
    the planner's 0.25 mm of the margin and misses the target by over 5 mm, and the plan's roll alone
    bends it into the margin."""
    scenario = load_scenario("beyond/pubic-arch")
    m = needlesim.run(scenario, engine=engine).metrics
    assert m["target_error_mm"] < 0.5 and m["min_obstacle_clearance_mm"] > 0.5
    assert m["peak_abs_force_N"] <= 8.0 and m["rotations"] == 1
    roll_only = Plan3D(((0.0, scenario.steering.rotations[0].angle_deg),), 0.0, 90.0, 0.0, 0.0)
    u = needlesim.run(UNSTEERED.apply(scenario), engine=engine).metrics
    assert u["min_obstacle_clearance_mm"] < 0.25 and u["target_error_mm"] > 5.0   # model: 0.07 mm, 6.6 mm
    if engine == "model":
        u = needlesim.run(roll_only.apply(scenario), engine=engine).metrics
        assert u["min_obstacle_clearance_mm"] < 0   # inside the margin: -0.37 mm


def test_planner_small_budget_returns_a_consistent_plan_within_its_bounds():
    scenario = load_scenario("beyond/pubic-arch", {"insertion.step_mm": 5.0, "model.max_step_mm": 2.0})
    plan = plan_steering_3d(scenario, max_force_N=4.0, pre_roll=False, n_rotations=1, max_evaluations=18,
                            popsize=3, force_window_mm=(10.0, 60.0), seed=1)
    assert 0 < plan.evaluations <= 18
    assert len(plan.rotations) <= 1 and 0.0 <= plan.force_N <= 4.0
    if plan.force_N > 0:
        assert 10.0 <= plan.start_mm < plan.end_mm <= 60.0
    error, clearance = evaluate_plan_3d(scenario, plan)
    assert (error, clearance) == (plan.target_error_mm, plan.min_clearance_mm)
    assert plan.cost == pytest.approx(error + 20.0 * max(0.0, 0.25 - clearance))
    # the plan as overrides is the same steering
    coarse = {"insertion.step_mm": 5.0, "model.max_step_mm": 2.0}
    again = load_scenario("beyond/pubic-arch", {**coarse, **plan.steering_overrides()})
    assert again.steering == plan.apply(load_scenario("beyond/pubic-arch", coarse)).steering
    assert evaluate_plan_3d(again, plan) == (error, clearance)


def test_planner_plans_the_duty_cycle_within_the_servo_limit():
    """The spin's duty cycle is a decision variable: 0, or at least the servo's smallest (a full turn
    in DC x 10 mm at 5 mm/s and 1800 deg/s: 0.1); the plan's prediction is its re-run."""
    scenario = load_scenario("beyond/target-3d", {"insertion.step_mm": 5.0, "model.max_step_mm": 2.0})
    decoder = _Decoder(scenario, 4.0, False, 0, (10.0, 60.0), True)
    assert decoder.min_duty_cycle == pytest.approx(0.1)
    base = [1.0, 90.0, 10.0, 20.0]
    assert [decoder.plan(base + [dc]).duty_cycle for dc in (0.02, 0.06, 0.5, 1.0)] == [0.0, 0.1, 0.5, 1.0]
    plan = plan_steering_3d(scenario, max_force_N=4.0, pre_roll=True, duty_cycle=True, max_evaluations=18,
                            popsize=3, force_window_mm=(10.0, 60.0), seed=2)
    assert plan.duty_cycle == 0.0 or 0.1 <= plan.duty_cycle <= 1.0
    coarse = {"insertion.step_mm": 5.0, "model.max_step_mm": 2.0}
    again = load_scenario("beyond/target-3d", {**coarse, **plan.steering_overrides()})
    assert again.steering == plan.apply(load_scenario("beyond/target-3d", coarse)).steering


def test_planner_refuses_a_scenario_without_a_target_at_the_final_depth():
    with pytest.raises(ScenarioError, match="target"):
        plan_steering_3d(load_scenario("beyond/pubic-arch", {"insertion.depth_mm": 100.0}), max_evaluations=1)


def test_bang_bang_3d_turns_the_bevel_toward_the_error_within_its_budget():
    controller = BangBang3D(threshold_mm=1.0, max_rotations=2, min_spacing_mm=5.0)
    controller.reset((10.0, 0.0, 100.0))
    assert controller.act((5.0, 0.0, 0.0)) == 0.0               # |e| = 0.5 mm, under the threshold
    roll = controller.act((50.0, 0.0, 0.0))                     # e = (5, 0): bevel to +x
    np.testing.assert_allclose(bevel_direction(roll), (1.0, 0.0), atol=1e-12)
    assert controller.act((52.0, 0.0, 3.0)) == roll             # within min_spacing_mm
    roll = controller.act((60.0, 6.0, 3.0))                     # e = (0, -3): bevel to -y, the shorter way
    assert roll == pytest.approx(-180.0) and controller.rotations == 2
    assert controller.act((80.0, -5.0, -5.0)) == roll           # budget spent


def test_bang_bang_3d_on_the_model_engine_beats_the_unsteered_insertion():
    scenario = load_scenario("beyond/target-3d")
    result = run_bang_bang_3d(scenario)
    unsteered = evaluate_plan_3d(scenario, UNSTEERED)[0]
    assert result["rotations"] <= 20
    assert result["target_error_mm"] < 2.0 < unsteered
    with pytest.raises(ValueError, match="engine"):
        run_bang_bang_3d(scenario, engine="nope")
