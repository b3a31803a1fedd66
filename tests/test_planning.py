"""Tests for needlesim.models.planning (thesis Chapter 7).

References: analytic minima for the pattern search; an independent brute-force grid of
simulate_insertion runs for the planner; the thesis's published plan (Section 7.2: K = 12.16 kPa,
F_t = 0.25 N, c = 36 mm, F_lc = -2.98 N, d_l1 = 10.5 mm, d_l2 = 100 mm, ~80 % reduction) for
tracking; step-by-step plant runs written here for the safety rules.
"""

import numpy as np
import pytest

from needlesim.models.energy import InsertionModel, simulate_insertion
from needlesim.models.planning import (PlanTracker, evaluate_plan, pattern_search, plan_trajectory,
                                       pulse_profile, track_plan)

THESIS = dict(tissue_mm=36.0, guide_mm=27.0, layers=12.16, tip_force_N=0.25)  # Section 7.2


def test_pattern_search_quadratic():
    result = pattern_search(lambda x: (x[0] - 1.3) ** 2 + 3 * (x[1] + 0.7) ** 2, [0.0, 0.0], 1.0,
                            [(-5, 5), (-5, 5)], tol=1e-7)
    assert result.converged
    np.testing.assert_allclose(result.x, [1.3, -0.7], atol=1e-6)
    assert result.f == pytest.approx(0.0, abs=1e-11)


def test_pattern_search_bounded_minimum_on_the_bound():
    # unconstrained minimum (3, -2) outside the box; the box minimum is (1, -2) analytically
    result = pattern_search(lambda x: (x[0] - 3) ** 2 + (x[1] + 2) ** 2, [0.0, 0.0], 0.5,
                            [(-1, 1), (-4, 4)], tol=1e-8)
    np.testing.assert_allclose(result.x, [1.0, -2.0], atol=1e-7)
    assert result.f == pytest.approx(4.0, abs=1e-12)


def test_pattern_search_stops_at_max_evals():
    result = pattern_search(lambda x: float(x @ x), [3.0], 1.0, [(-10, 10)], tol=1e-12, max_evals=5)
    assert not result.converged and result.evaluations == 5


def _residual(force, start, depths, pre):
    run = simulate_insertion(depths, pulse_profile(start, 100.0, force), 0.25, tissue_mm=36.0,
                             guide_mm=27.0, layers=12.16, pre_insertion_mm=pre)
    inside = run.shape_z_mm >= 36.0 - 1e-9
    return float(np.sum(run.shape_u_mm[inside] ** 2))


@pytest.mark.parametrize("bounds", [(-10.0, 0.0), (-4.0, 0.0)])
def test_plan_is_a_local_minimum_of_a_brute_force_grid(bounds):
    plan = plan_trajectory(**THESIS, step_mm=2.0, pre_insertion_mm=5.0, force_bounds_N=bounds)
    depths = plan.depth_mm
    best = _residual(plan.lateral_force_N, plan.start_depth_mm, depths, 5.0)
    assert plan.residual_mm2 == pytest.approx(best, rel=1e-9)
    k = int(np.searchsorted(depths, plan.first_force_depth_mm))
    for start in depths[max(k - 2, 0):k + 3] - 0.5:       # neighbouring depth bins
        for force in plan.lateral_force_N + np.array([-0.2, -0.05, 0.0, 0.05, 0.2]):
            if bounds[0] <= force <= bounds[1]:
                assert _residual(force, start, depths, 5.0) >= best - 1e-9
    assert plan.residual_mm2 < 0.05 * plan.unsteered_residual_mm2


def test_tracking_with_a_perfect_model_reproduces_the_plan():
    plan = evaluate_plan(**THESIS, lateral_force_N=-2.98, start_depth_mm=10.5, step_mm=2.0,
                         pre_insertion_mm=5.0)
    result = track_plan(plan)
    assert result.max_tracking_error_mm < 1e-6
    released = plan.depth_mm > 100.0
    np.testing.assert_allclose(result.force_N[~released], plan.force_N[~released], atol=1e-7)
    assert result.removal_reason == "release_depth" and result.removed_at_mm == 101.0  # first step depth > d_l2 (steps 7, 9, ...)
    assert np.all(result.force_N[released] == 0.0)


def test_tracker_ignores_a_measurement_taken_past_the_next_step():
    """A bench that runs slightly ahead of the plan's depths (the MuJoCo stage) must not break the
    inverse model: a measurement at or beyond the commanded step's depth is not part of its path."""
    plan = evaluate_plan(**THESIS, lateral_force_N=-2.98, start_depth_mm=10.5, step_mm=2.0,
                         pre_insertion_mm=5.0)
    reference, ahead = PlanTracker(plan), PlanTracker(plan)
    for tracker in (reference, ahead):
        for k in range(5):
            tracker.command(k)
            tracker.measure(plan.depth_mm[k], plan.tip_mm[k])
    ahead.measure(plan.depth_mm[5] + 0.001, plan.tip_mm[5])
    assert ahead.command(5) == pytest.approx(reference.command(5), abs=1e-12)


def test_thesis_setup_reduces_deflection_under_model_mismatch():
    plan = evaluate_plan(**THESIS, lateral_force_N=-2.98, start_depth_mm=10.5, step_mm=2.0,
                         pre_insertion_mm=5.0)
    plant = InsertionModel(36.0, 27.0, 10.0)   # softer tissue than planned, stronger bevel force
    result = track_plan(plan, plant, plant_tip_force_N=0.3, noise_mm=0.2, seed=3)
    assert result.reduction_percent > 50.0
    assert result.max_tracking_error_mm < 3.0
    # independent check of the metrics: replay the applied forces on a fresh plant
    replay = simulate_insertion(plan.depth_mm, result.force_N, 0.3, tissue_mm=36.0, guide_mm=27.0,
                                layers=10.0, pre_insertion_mm=5.0)
    np.testing.assert_allclose(result.tip_mm, replay.tip_mm, atol=1e-12)
    free = simulate_insertion(plan.depth_mm, 0.0, 0.3, tissue_mm=36.0, guide_mm=27.0, layers=10.0,
                              pre_insertion_mm=5.0)
    assert result.reduction_percent == pytest.approx(
        100 * (1 - abs(replay.tip_mm[-1]) / abs(free.tip_mm[-1])))


@pytest.mark.parametrize("limits, reason", [
    (dict(max_force_N=2.0), "max_force"),
    (dict(max_force_change_N=0.5), "max_force_change"),
    (dict(release_depth_mm=50.0), "release_depth"),
])
def test_each_safety_criterion_removes_the_force(limits, reason):
    plan = evaluate_plan(**THESIS, lateral_force_N=-2.98, start_depth_mm=10.5, step_mm=2.0,
                         pre_insertion_mm=5.0)
    result = track_plan(plan, **limits)
    assert result.removal_reason == reason
    expected = {"max_force": 11.0, "max_force_change": 11.0, "release_depth": 51.0}[reason]
    assert result.removed_at_mm == expected
    after = plan.depth_mm >= expected
    assert np.all(result.force_N[after] == 0.0) and np.all(np.isnan(result.predicted_force_N[after][1:]))
    np.testing.assert_allclose(result.force_N[~after], plan.force_N[~after], atol=1e-7)


@pytest.mark.parametrize("call, name", [
    (lambda: pattern_search(lambda x: 0.0, [2.0], 1.0, [(-1, 1)]), "x0"),
    (lambda: pattern_search(lambda x: 0.0, [0.0], -1.0, [(-1, 1)]), "step"),
    (lambda: pattern_search(lambda x: 0.0, [0.0], 1.0, [(1, -1)]), "bounds"),
    (lambda: pattern_search(lambda x: 0.0, [0.0], 1.0, [(-1, 1)], max_evals=0), "max_evals"),
    (lambda: plan_trajectory(**THESIS, force_bounds_N=(0.0, -1.0)), "force_bounds_N"),
    (lambda: plan_trajectory(**THESIS, start_bounds_mm=(0.0, 120.0)), "start_bounds_mm"),
    (lambda: plan_trajectory(**THESIS, line_start_mm=200.0), "line_start_mm"),
    (lambda: plan_trajectory(**{**THESIS, "tissue_mm": -1.0}), "tissue_mm"),
    (lambda: track_plan("plan"), "plan"),
    (lambda: track_plan(evaluate_plan(**THESIS, lateral_force_N=-1.0, start_depth_mm=10.0,
                                      depth_mm=20.0), noise_mm=-1.0), "noise_mm"),
])
def test_invalid_arguments(call, name):
    with pytest.raises(ValueError, match=f"^{name}"):
        call()
