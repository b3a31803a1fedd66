"""Steering in 3D (issue 13): the schema's 3D keys, the steering schedule, both engines executing it,
the bundled ``beyond/`` scenarios, and the planar scenarios left as they were."""

import math

import numpy as np
import pytest

import needlesim
from needlesim.conventions import force_direction
from needlesim.scenario import ScenarioError, load_scenario
from needlesim.steering import (MAX_ROTATION_SPEED_DEG_S, MODEL_ROLL_STEP_DEG, SteeringSchedule, rotation_speed_deg_s,
                                spin_rate_deg_s)
from needlesim.sweep import load_sweep
from needlesim.testbed import Testbed as Bench  # (not "Test..." for pytest)

CYLINDER = {"name": "bone", "kind": "cylinder", "center_mm": [8.0, 0.0, 40.0], "axis": [0.0, 1.0, 0.0],
            "radius_mm": 5.0, "length_mm": 20.0}


# ----------------------------------------------------------------------------------- schema

@pytest.mark.parametrize("overrides, fragment", [
    ({"steering.rotations": [{"depth_mm": 150.0, "angle_deg": 90.0}]},
     "steering.rotations[0].depth_mm must be within [0, insertion.depth_mm=140.0]"),
    ({"steering.rotations": [{"depth_mm": 50.0}]}, "missing key 'steering.rotations[0].angle_deg' (deg)"),
    ({"steering.rotations": [{"depth_mm": 50.0, "angle_deg": 90.0}, {"depth_mm": 40.0, "angle_deg": 90.0}]},
     "steering.rotations must be in strictly increasing depth_mm"),
    ({"steering.rotations": [{"depth_mm": 50.0, "angle_deg": "right"}]}, "steering.rotations[0].angle_deg must be a number"),
    ({"steering.duty_cycle": 1.5}, "steering.duty_cycle must be within [0, 1]"),
    ({"steering.duty_cycle": 0.05}, "steering.duty_cycle = 0.05 asks the rotation servo for 3600 deg/s"),
    ({"steering.spin_period_mm": 0.0}, "steering.spin_period_mm must be within [1, 200] mm"),
    ({"steering.lateral[0].direction_deg": 400.0}, "steering.lateral[0].direction_deg must be within [-360, 360] deg"),
    ({"target": {"x_mm": 1.0, "depth_mm": 150.0}}, "target.depth_mm must be <= insertion.depth_mm=140.0"),
    ({"target": {"z_mm": 1.0}}, "unknown key 'target.z_mm'"),
    ({"obstacles": [{**CYLINDER, "kind": "sphere"}]}, "obstacles[0].kind must be one of 'cylinder', 'box'"),
    ({"obstacles": [{**CYLINDER, "name": "two words"}]}, "obstacles[0].name must be 1 to 40 letters"),
    ({"obstacles": [CYLINDER, CYLINDER]}, "obstacles[1].name 'bone' is already used"),
    ({"obstacles": [{**CYLINDER, "axis": [0.0, 0.0, 0.0]}]}, "obstacles[0].axis must be a non-zero direction"),
    ({"obstacles": [{**CYLINDER, "radius_mm": 0.0}]}, "obstacles[0].radius_mm must be > 0 mm for a cylinder"),
    ({"obstacles": [{**CYLINDER, "center_mm": [8.0, 0.0]}]}, "obstacles[0].center_mm must be [x, y, depth]"),
    ({"obstacles": [{**CYLINDER, "kind": "box", "half_size_mm": [1.0, 1.0, 1.0]}]},
     "obstacles[0].axis does not apply to a box"),
    ({"obstacles": [{"name": "b", "kind": "box", "center_mm": [0.0, 0.0, 9.0], "half_size_mm": [1.0, 0.0, 1.0]}]},
     "obstacles[0].half_size_mm must be [x, y, depth] half-sizes, each > 0 mm"),
    ({"experiment": "control", "steering.lateral": [], "steering.rotations": [{"depth_mm": 5.0, "angle_deg": 90.0}]},
     "steering.rotations applies to experiment = 'insertion' on the template bench"),
])
def test_3d_keys_are_validated_in_one_line_naming_the_key(overrides, fragment):
    with pytest.raises(ScenarioError) as info:
        load_scenario("ch6/scenario3", overrides)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_3d_keys_load_and_mark_the_scenario_3d():
    planar = load_scenario("ch6/scenario3")
    assert not planar.is_3d and planar.steering.lateral[0].direction_deg == 90.0 and not planar.target.defined
    s = load_scenario("ch6/scenario3", {"steering.rotations": [{"depth_mm": 30.0, "angle_deg": 90.0}],
                                        "steering.duty_cycle": 0.5, "steering.lateral[0].direction_deg": 45.0,
                                        "target": {"x_mm": -2.0, "y_mm": 3.0, "depth_mm": 120.0}, "obstacles": [CYLINDER]})
    assert s.three_d_keys == ["steering.lateral[0].direction_deg", "steering.rotations", "steering.duty_cycle",
                              "target", "obstacles"]
    assert s.obstacles[0].axis == (0.0, 1.0, 0.0) and s.target.x_mm == -2.0


# ----------------------------------------------------------------------------------- the schedule

def _schedule(**steering):
    return SteeringSchedule.of(load_scenario("ch6/scenario1", {f"steering.{k}": v for k, v in steering.items()}))


def test_roll_angle_sums_the_rotations_and_events_passed():
    schedule = _schedule(rotations_mm=[50.0], rotations=[{"depth_mm": 30.0, "angle_deg": 90.0},
                                                         {"depth_mm": 80.0, "angle_deg": -45.0}])
    assert schedule.events == ((30.0, 90.0), (50.0, 180.0), (80.0, -45.0))
    assert [schedule.target_roll_deg(d) for d in (20.0, 30.0, 49.9, 50.0, 90.0)] == [0.0, 90.0, 90.0, 270.0, 225.0]
    assert schedule.rotation_count(60.0) == 2


def test_duty_cycle_dwells_then_turns_once_per_period_from_the_start_of_the_run():
    # ch6/scenario1 starts at the 5 mm pre-insertion; a period of 8 mm: a 6 mm dwell, then 360 degrees over 2 mm
    schedule = _schedule(duty_cycle=0.25, spin_period_mm=8.0, rotations=[{"depth_mm": 20.0, "angle_deg": 90.0}])
    depth = np.array([0.0, 5.0, 11.0, 12.0, 13.0, 19.0, 20.0, 21.0])
    np.testing.assert_allclose(schedule.spin_deg(depth), [0, 0, 0, 180, 360, 360, 540, 720], atol=1e-12)
    assert schedule.target_roll_deg(20.0) == pytest.approx(90.0 + 540.0)   # the turns add to the event's roll
    assert schedule.rotation_count(20.0) == 1 + 2
    assert _schedule(duty_cycle=0.0).spin_deg(50.0) == 0.0
    continuous = _schedule(duty_cycle=1.0, spin_period_mm=10.0)
    assert continuous.spin_deg(12.5) == pytest.approx(270.0)
    assert spin_rate_deg_s(0.25, 8.0, 5.0) == pytest.approx(900.0)       # 360 deg in 2 mm at 5 mm/s
    assert spin_rate_deg_s(0.0, 8.0, 5.0) == 0.0


def test_servo_turns_at_its_rate_and_follows_a_spin():
    # spins of 360 degrees over 5 mm (72 deg/mm) after 5 mm dwells, from 5 mm; the servo turns 144 deg/mm
    # (720 deg/s at 5 mm/s): it follows the spin, takes 0.625 mm for 90 degrees during a dwell (at 27 mm)
    # and 1.25 mm during a spin (at 41 mm: it gains 72 deg/mm on the spinning target)
    schedule = _schedule(rotations=[{"depth_mm": 27.0, "angle_deg": 90.0}, {"depth_mm": 41.0, "angle_deg": 90.0}],
                         duty_cycle=0.5, spin_period_mm=10.0)
    rate = 144.0
    depth = np.array([5.0, 10.0, 12.5, 15.0, 27.0, 27.3125, 27.625, 30.0, 32.5, 41.0, 41.5, 42.25, 45.0])
    np.testing.assert_allclose(schedule.servo_roll_deg(depth, rate),
                               [0, 0, 180, 360, 720, 765, 810, 810, 990, 1242, 1314, 1422, 1620], atol=1e-9)
    np.testing.assert_allclose([schedule.target_roll_deg(d) for d in (41.5, 42.25, 45.0)], [1368, 1422, 1620])
    depth = schedule.model_depths(np.arange(6.0, 41.0, 1.0), rate)
    assert np.isin(np.arange(6.0, 41.0, 1.0), depth).all()
    assert np.max(np.abs(np.diff(schedule.servo_roll_deg(depth, rate)))) <= MODEL_ROLL_STEP_DEG + 1e-9


def test_guide_force_vector_follows_direction_deg():
    assert force_direction(90.0) == (0.0, 1.0) and force_direction(0.0) == (1.0, 0.0)
    assert force_direction(180.0) == (-1.0, 0.0) and force_direction(-90.0) == (0.0, -1.0)
    schedule = _schedule(lateral=[{"start_mm": 10.0, "end_mm": 50.0, "force_N": -2.5},
                                  {"start_mm": 20.0, "force_N": 2.0, "direction_deg": 45.0}])
    assert schedule.guide_force_N(15.0) == (0.0, -2.5)
    fx, fy = schedule.guide_force_N(30.0)
    assert fx == pytest.approx(math.sqrt(2.0)) and fy == pytest.approx(-2.5 + math.sqrt(2.0))
    profile = schedule.guide_force_profile_N(np.array([5.0, 15.0, 30.0, 60.0]))
    np.testing.assert_allclose(profile, [[0, 0, fx, fx], [0, -2.5, fy, math.sqrt(2.0)]], atol=1e-12)


def test_servo_speed_covers_the_spin_and_refuses_less():
    steering = load_scenario("ch6/scenario1", {"steering.duty_cycle": 0.1}).steering
    assert rotation_speed_deg_s(steering, 5.0) == pytest.approx(MAX_ROTATION_SPEED_DEG_S)   # 360 deg in 1 mm at 5 mm/s
    assert rotation_speed_deg_s(load_scenario("ch6/scenario1").steering, 5.0) == 720.0
    with pytest.raises(ValueError, match="rotation_speed_deg_s must be >= the duty cycle's spin rate 1800"):
        Bench(load_scenario("ch6/scenario1", {"steering.duty_cycle": 0.1}), rotation_speed_deg_s=720.0, seed=0)


# ----------------------------------------------------------------------------------- the testbed

def test_testbed_executes_a_90_degree_rotation_event_and_a_45_degree_guide_force():
    rolled = Bench(load_scenario("ch6/scenario1", {"insertion.depth_mm": 40.0,
                                                   "steering.rotations": [{"depth_mm": 10.0, "angle_deg": 90.0}]}),
                   ultrasound=False, seed=0)
    rolled.run()
    assert rolled.sensors["rotation_deg"] == pytest.approx(90.0)
    np.testing.assert_allclose(rolled.bevel_direction[:2], [-1.0, 0.0], atol=0.01)   # conventions: 90 -> -x
    assert rolled.tip_position_mm[0] < -0.5 and abs(rolled.tip_position_mm[1]) < 1.0
    pushed = Bench(load_scenario("ch6/scenario1", {"insertion.depth_mm": 40.0, "tissue.tip_force_N": 0.0, "steering.lateral": [
        {"start_mm": 5.0, "force_N": 3.0, "direction_deg": 45.0}]}), ultrasound=False, guide_feedback="true", seed=0)
    pushed.run()
    np.testing.assert_allclose(pushed.sensors["guide_force_N"], [3.0 / math.sqrt(2.0)] * 2, atol=0.01)
    x, y, _ = pushed.tip_position_mm
    assert x > 0.3 and x == pytest.approx(y, abs=1e-6)                              # into +x, along the diagonal


def test_testbed_spins_the_duty_cycle_and_a_180_event_equals_the_shorthand():
    spun = Bench(load_scenario("ch6/scenario1", {"insertion.depth_mm": 25.0, "steering.duty_cycle": 0.5}), ultrasound=False, seed=0)
    record = spun.run().arrays()
    assert spun.sensors["rotation_deg"] == pytest.approx(720.0, abs=1.0)                 # two periods from 5 mm
    mid = np.argmin(np.abs(record["depth_mm"] - 12.5))
    assert record["rotation_deg"][mid] == pytest.approx(180.0, abs=10.0)               # halfway through the first spin
    tips = []
    for steering in ({"steering.rotations_mm": [12.0]}, {"steering.rotations": [{"depth_mm": 12.0, "angle_deg": 180.0}]}):
        bench = Bench(load_scenario("ch6/scenario1", {"insertion.depth_mm": 20.0, **steering}), ultrasound=False, seed=0)
        bench.reset(0)
        tips.append(bench.run().arrays()["tip_y_mm"])
    np.testing.assert_array_equal(tips[0], tips[1])


# ----------------------------------------------------------------------------------- both engines

def test_planar_scenarios_are_unchanged():
    """Reference values of the testbed's own run of ch6/scenario3 (its tip at 140 mm, both axes),
    recorded on the tip_relaxation default physics (before it, from commit f5c2bda on, 5.8055 /
    -0.0478 mm on the tip_heading one; bit-identical across the 3D steering change). The testbed's run ends when the tip reaches 140 mm, and its last sub-micron approach
    differs between CPUs by a few steps (the tip by ~4e-5 mm), hence 1e-3 mm there. A planar
    scenario made 3D by a target runs as the planar one on the model engine (the same bench, its
    x axis idle)."""
    testbed = Bench(load_scenario("ch6/scenario3"), ultrasound=False, seed=0)
    testbed.reset(0)
    record = testbed.run().arrays()
    assert record["tip_y_mm"][-1] == pytest.approx(1.5272493334040917, abs=1e-3)
    assert record["tip_x_mm"][-1] == pytest.approx(-0.05385538695157348, abs=1e-3)
    planar = needlesim.run("ch6/scenario2")
    as_3d = needlesim.run(load_scenario("ch6/scenario2", {"target": {"depth_mm": 140.0}}))
    np.testing.assert_allclose(as_3d.series["tip_mm"], planar.series["tip_mm"], rtol=0, atol=1e-9)
    # x: only what the guide's force loop does with its sensor's noise in x (the testbed's does the same)
    assert np.max(np.abs(as_3d.series["tip_x_mm"])) < 0.02


def test_target_3d_both_engines_agree_at_the_final_depth():
    """``beyond/target-3d``: the 3D energy model's bench against the testbed, tip (x, y) at 130 mm
    (measured 0.03 mm apart; target errors 0.04 and 0.06 mm)."""
    model, sim = (needlesim.run("beyond/target-3d", engine=engine) for engine in ("model", "sim"))
    for result in (model, sim):
        m = result.metrics
        assert {"target_error_mm", "rotations", "peak_abs_force_N", "tip_final_x_mm"} <= set(m)
        assert m["rotations"] == 1 and m["target_error_mm"] < 0.5
        assert len(result.series["tip_x_mm"]) == len(result.series["depth_mm"])
    gap = math.dist((model.metrics["tip_final_x_mm"], model.metrics["tip_final_mm"]),
                    (sim.metrics["tip_final_x_mm"], sim.metrics["tip_final_mm"]))
    assert gap < 0.5
    assert 0.5 <= model.metrics["peak_abs_force_N"] < 0.55   # the true force: 0.5 N and the guide PID's overshoot
    assert sim.metrics["peak_abs_force_N"] == pytest.approx(0.5, abs=0.1)


def test_pubic_arch_passes_the_bone_on_the_model_engine_and_collides_unsteered():
    result = needlesim.run("beyond/pubic-arch")
    assert result.metrics["obstacle_clearance_mm"]["pubic_arch"] == result.metrics["min_obstacle_clearance_mm"] > 0.3
    assert result.metrics["target_error_mm"] < 0.5   # 0.12 mm: the plan's 0.003 on its model, and the bench's guide PID
    unsteered = needlesim.run(load_scenario("beyond/pubic-arch", {"steering.lateral": []}))
    assert unsteered.metrics["min_obstacle_clearance_mm"] < -0.3   # the plan's roll alone: -0.37 mm


def test_duty_cycle_sweep_loads_every_point_within_the_servo():
    sweep = load_sweep("beyond/duty-cycle")
    assert [values[0] for values, _ in sweep.points] == pytest.approx(np.linspace(0.0, 1.0, 11))
    assert all(s.steering.spin_period_mm == 10.0 and s.insertion.depth_mm == 135.0 for _, s in sweep.points)
    half = needlesim.run(dict(sweep.points)[(0.5,)])
    assert half.metrics["rotations"] == 13
    assert 0.3 < half.metrics["tip_final_mm"] / needlesim.run(sweep.baseline).metrics["tip_final_mm"] < 0.8
