"""Tests of needlesim.models.control (thesis Section 6.4, deflection control simulation).

References: hand calculations of the controller laws; the open-loop energy model
(energy.simulate_insertion) replaying the recorded inputs; a vectorised PI law written here; the
thesis's published outcomes of Section 6.4 / Figure 6.6 (rotation counts 4 and 3, 1 mm threshold,
10 N saturation).
"""

import numpy as np
import pytest

from needlesim.models.control import (SCENARIOS, BangBangRotation, PILateralForce,
                                      simulate_control)
from needlesim.models.energy import insertion_depths, simulate_insertion
from needlesim.models.profiles import bevel_sign

# Section 6.4 case: K = 16.24 kPa, F_t = 0.29 N (identified in Section 6.3.1), c = 36 mm, guide at
# 27 mm (c1 = 9 mm), 140 mm at 5 mm/s.
CASE = dict(tissue_mm=36.0, guide_mm=27.0, layers=16.24, tip_force_N=0.29)
PERIOD_S = 1.0 / 5.0


@pytest.fixture(scope="module")
def scenarios():
    return {number: simulate_control(**CASE, **kwargs) for number, kwargs in SCENARIOS.items()}


# --- bang-bang rotation -----------------------------------------------------------------------


def test_bang_bang_fires_once_per_crossing_on_the_pushed_side():
    controller = BangBangRotation(threshold_mm=1.0)
    tips = [0.0, 0.5, 1.0, 1.2, 1.3, 1.1, 0.2, -0.9, -1.0, -1.05, -1.2, -0.5, 0.8, 1.01]
    # 1.0 is not beyond; 1.2 fires; 1.3 and 1.1 are beyond but the bevel now pushes toward -y;
    # -1.05 fires back; -1.2 no longer; 1.01 fires again.
    expected = [1, 1, 1, -1, -1, -1, -1, -1, -1, 1, 1, 1, 1, -1]
    assert [controller.update(t) for t in tips] == expected
    assert controller.rotations == 3


def test_bang_bang_ignores_deflection_against_the_bevel():
    controller = BangBangRotation(threshold_mm=0.5)
    assert [controller.update(t) for t in (-3.0, -10.0, 0.4)] == [1, 1, 1]
    assert controller.rotations == 0


# --- PI lateral force -------------------------------------------------------------------------


def test_pi_proportional_part_opposes_deflection():
    controller = PILateralForce(kp_N_per_mm=0.7, ki_N_per_mm_s=0.0)
    for tip in (0.0, 1.5, -2.0, 3.0):
        assert controller.update(tip, 0.2) == pytest.approx(-0.7 * tip, abs=1e-15)


def test_pi_integral_part_matches_backward_euler_by_hand():
    controller = PILateralForce(kp_N_per_mm=0.5, ki_N_per_mm_s=2.0)
    # tips 1, 2, -1 mm with periods 0.2, 0.2, 0.1 s: integrals -0.2, -0.6, -0.5 mm s
    assert controller.update(1.0, 0.2) == pytest.approx(-0.5 - 0.4)
    assert controller.update(2.0, 0.2) == pytest.approx(-1.0 - 1.2)
    assert controller.update(-1.0, 0.1) == pytest.approx(0.5 - 1.0)
    assert controller.integral_mm_s == pytest.approx(-0.5)


def test_pi_output_is_clamped_both_ways():
    controller = PILateralForce(kp_N_per_mm=100.0, ki_N_per_mm_s=0.0, saturation_N=10.0)
    assert controller.update(1.0, 0.2) == -10.0
    assert controller.update(-1.0, 0.2) == 10.0
    assert controller.update(0.05, 0.2) == pytest.approx(-5.0)


def test_pi_anti_windup_holds_integral_while_saturated_and_recovers_at_once():
    controller = PILateralForce(kp_N_per_mm=0.0, ki_N_per_mm_s=1.0, saturation_N=1.0)
    outputs = [controller.update(1.0, 1.0) for _ in range(10)]
    assert outputs == [-1.0] * 10
    assert controller.integral_mm_s == -1.0    # integrated once, then held (no windup to -10)
    # error reverses: integral -1 + 1 = 0, so the output leaves saturation immediately
    assert controller.update(-1.0, 1.0) == 0.0


def test_pi_integrates_while_saturated_against_the_error():
    controller = PILateralForce(kp_N_per_mm=1.0, ki_N_per_mm_s=1.0, saturation_N=1.0)
    controller.integral_mm_s = 5.0
    # error -0.5: raw = -0.5 + 4.5 = 4 > 1 but opposite to the error, so the integral unwinds
    assert controller.update(0.5, 1.0) == 1.0
    assert controller.integral_mm_s == pytest.approx(4.5)


# --- closed loop --------------------------------------------------------------------------------


def test_no_control_equals_open_loop_insertion_exactly(scenarios):
    result = scenarios[1]
    depth = insertion_depths(140.0, 1.0)
    reference = simulate_insertion(depth, 0.0, CASE["tip_force_N"], tissue_mm=36.0, guide_mm=27.0,
                                   layers=16.24)
    np.testing.assert_array_equal(result.depth_mm, depth)
    # equal up to round-off (simulate_insertion may assemble the same system in another order)
    np.testing.assert_allclose(result.tip_mm, reference.tip_mm, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.shape_u_mm, reference.shape_u_mm, rtol=0, atol=1e-12)
    assert result.rotations == 0 and result.peak_abs_force_N == 0.0
    assert np.all(result.bevel_sign == 1.0)
    assert result.tip_mm[-1] > 5.0          # unsteered needle deflects toward +y


@pytest.mark.parametrize("number", [2, 3, 4])
def test_closed_loop_replays_as_open_loop_with_recorded_inputs(scenarios, number):
    result = scenarios[number]
    ramp_mm = 3.0 * 5.0                     # 3 s (Section 6.2.1) at 5 mm/s
    signs = bevel_sign(result.depth_mm, result.rotation_depths_mm, ramp_mm)
    np.testing.assert_array_equal(result.bevel_sign, signs)
    replay = simulate_insertion(result.depth_mm, result.lateral_force_N,
                                signs * CASE["tip_force_N"], tissue_mm=36.0, guide_mm=27.0,
                                layers=16.24)
    np.testing.assert_allclose(result.tip_mm, replay.tip_mm, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.shape_u_mm, replay.shape_u_mm, rtol=0, atol=1e-12)


def test_controllers_act_on_the_previous_tip(scenarios):
    result = scenarios[4]
    measured = np.concatenate(([0.0], result.tip_mm[:-1]))
    assert result.peak_abs_force_N < 10.0   # unsaturated: the plain PI law applies
    expected = -0.5 * measured - 0.5 * np.cumsum(measured) * PERIOD_S
    np.testing.assert_allclose(result.lateral_force_N, expected, rtol=0, atol=1e-12)
    # each rotation was commanded where the measured tip had passed 1 mm on the pushed side
    index = np.searchsorted(result.depth_mm, result.rotation_depths_mm)
    commanded = (-1.0) ** np.arange(result.rotation_depths_mm.size)
    assert np.all(commanded * result.tip_mm[index] > 1.0)


def test_instant_rotation_gives_pure_signs():
    result = simulate_control(**CASE, depth_mm=60.0, use_lateral=False, rotation_ramp_s=0.0)
    assert result.rotations >= 1
    assert set(np.unique(result.bevel_sign)) <= {-1.0, 1.0}
    # the flip applies from the step after the rotation depth: compare at mid-step depths
    np.testing.assert_array_equal(result.bevel_sign,
                                  bevel_sign(result.depth_mm - 0.5, result.rotation_depths_mm))


@pytest.mark.parametrize("number", [2, 4])
def test_rotation_keeps_tip_within_threshold(scenarios, number):
    # thesis Section 6.4: with rotation the tip "remains within 1 mm"; the one-step measurement
    # delay allows a small overshoot
    assert np.max(np.abs(scenarios[number].tip_mm)) <= 1.0 + 0.1


def test_lateral_only_saturates_and_loses_the_tip(scenarios):
    result = scenarios[3]
    # thesis Figure 6.6: the force grows until the 10 N saturation and the tip cannot be held
    assert result.peak_abs_force_N == 10.0
    assert np.all(np.abs(result.lateral_force_N) <= 10.0)
    assert result.lateral_force_N[-1] == -10.0
    assert np.max(np.abs(result.tip_mm[:40])) < 1.0       # held at first ...
    assert result.tip_mm[-1] > 5.0                        # ... but not at depth
    assert result.tip_mm[-1] < scenarios[1].tip_mm[-1]    # still less than uncontrolled


def test_rotation_counts_match_thesis(scenarios):
    # thesis Section 6.4: 4 rotations with rotation only, 3 with rotation and lateral force;
    # tolerance +-1 because the PI gains are not published and were re-tuned here
    assert abs(scenarios[2].rotations - 4) <= 1
    assert abs(scenarios[4].rotations - 3) <= 1
    assert scenarios[4].rotations < scenarios[2].rotations
    assert scenarios[2].peak_abs_force_N == 0.0


# --- invalid arguments ----------------------------------------------------------------------------


@pytest.mark.parametrize("make, name", [
    (lambda: BangBangRotation(0.0), "threshold_mm"),
    (lambda: BangBangRotation(1.0).update(float("nan")), "tip_mm"),
    (lambda: PILateralForce(-1.0, 0.0), "kp_N_per_mm"),
    (lambda: PILateralForce(1.0, -0.1), "ki_N_per_mm_s"),
    (lambda: PILateralForce(1.0, 1.0, 0.0), "saturation_N"),
    (lambda: PILateralForce(1.0, 1.0).update(1.0, 0.0), "period_s"),
    (lambda: PILateralForce(1.0, 1.0).update(np.inf, 0.2), "tip_mm"),
])
def test_controller_invalid_arguments(make, name):
    with pytest.raises(ValueError, match=f"^{name}"):
        make()


@pytest.mark.parametrize("override, name", [
    (dict(tip_force_N=-0.1), "tip_force_N"),
    (dict(speed_mm_s=0.0), "speed_mm_s"),
    (dict(rotation_ramp_s=-1.0), "rotation_ramp_s"),
    (dict(use_rotation="yes"), "use_rotation"),
    (dict(use_lateral=None), "use_lateral"),
    (dict(depth_mm=-5.0), "final_depth_mm"),
    (dict(step_mm=0.0), "step_mm"),
    (dict(threshold_mm=-1.0), "threshold_mm"),
    (dict(saturation_N=-10.0), "saturation_N"),
    (dict(tissue_mm=-1.0), "tissue_mm"),
])
def test_simulate_control_invalid_arguments(override, name):
    with pytest.raises(ValueError, match=f"^{name}"):
        simulate_control(**{**CASE, "depth_mm": 5.0, **override})
