"""The energy-model bench (needlesim.model_bench): the energy model stepped in time like the testbed,
read through the shared sensor chain (needlesim.sensor_chain).

References: the energy model run directly at the same depths (the bench adds time, interpolation and
the sensors, not physics); the MuJoCo testbed driven with the same commands (the same sensor chain
on another engine: readings must agree to the engines' physics differences).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlesim import load_scenario
from needlesim.experiments.common import bench_model_3d, layers_of, model_engine_options
from needlesim.models.energy import InsertionModel
from needlesim.model_bench import ModelBench
from needlesim.scene import GUIDE_CONTACT_N_M
from needlesim.testbed import Testbed as SimBench

NOISE_OFF = {"sensors.force_noise_N": 0.0, "sensors.moment_noise_Nm": 0.0, "sensors.guide_noise_N": 0.0,
             "sensors.ultrasound_speckle": False}


def test_insertion_is_the_energy_model_fed_the_applied_guide_force():
    scenario = load_scenario("ch6/scenario2", NOISE_OFF)
    bench = ModelBench(scenario, ultrasound=False, seed=0)
    bench.reset(seed=0)
    bench.set_guide_force(-1.0)
    bench.set_depth_command(60.0)
    reference = bench_model_3d(scenario)     # the model engine's needle, reset to the pre-insertion
    assert bench.command_resolution_mm == min(scenario.insertion.step_mm, scenario.model.max_step_mm)
    per_solve = int(round(bench.command_resolution_mm / (scenario.insertion.speed_mm_s * bench.timestep_s)))
    while bench.depth_mm < 60.0 - 1e-9:
        bench.step(per_solve)
        applied = bench.sensors["guide_force_N"]
        tip = reference.step(bench.depth_mm, applied, scenario.tissue.tip_force_N, 0.0)
        assert (bench.tip_x_mm, bench.tip_mm) == pytest.approx(tuple(tip), abs=1e-9)
    assert bench.depth_mm == pytest.approx(60.0, abs=1e-9)
    assert bench.sensors["guide_force_N"][1] == pytest.approx(-1.0, abs=5e-3)  # the PID follows
    assert bench.time_s == pytest.approx((60.0 - scenario.insertion.pre_insertion_mm) / scenario.insertion.speed_mm_s)


def inserted(scenario, depth_mm: float, steps: int) -> ModelBench:
    """A noise-free model bench (no probe) commanded to ``depth_mm`` and run ``steps`` steps."""
    bench = ModelBench(scenario, ultrasound=False, seed=0)
    bench.reset(seed=0)
    bench.set_depth_command(depth_mm)
    bench.step(steps)
    return bench


def test_samples_between_solutions_interpolate_in_time():
    scenario = load_scenario("ch6/scenario1", NOISE_OFF)
    bench = inserted(scenario, 40.0, 400)
    seen = []
    bench.on_step = lambda b: seen.append((b.time_s, b.tip_mm))
    before = bench.tip_mm
    per_solve = int(round(bench.command_resolution_mm / (scenario.insertion.speed_mm_s * bench.timestep_s)))
    bench.step(per_solve)
    after = bench.tip_mm
    times, tips = np.array(seen).T
    np.testing.assert_allclose(tips, before + (after - before) * np.arange(1, per_solve + 1) / per_solve,
                               rtol=0, atol=1e-12)
    assert np.allclose(np.diff(times), bench.timestep_s)


def test_rotation_turns_the_bevel_at_the_servo_speed_and_flips_its_force():
    scenario = load_scenario("ch6/scenario1", NOISE_OFF)
    bench = inserted(scenario, 140.0, 500)
    bench.rotate(180.0)
    bench.step(100)
    expected = min(180.0, bench.rotation_speed_deg_s * 100 * bench.timestep_s)
    assert bench.sensors["rotation_deg"] == pytest.approx(expected)
    assert bench.bevel_direction[1] == pytest.approx(math.cos(math.radians(expected)))
    unrotated = inserted(scenario, 140.0, 1500)
    bench.step(900)
    assert bench.sensors["rotation_deg"] == pytest.approx(180.0)
    assert bench.tip_mm < unrotated.tip_mm - 1.0  # the flipped bevel bends the needle back
    with pytest.raises(ValueError, match="^delta_deg: the planar"):
        ModelBench(scenario, ultrasound=False, planar=True, seed=0).rotate(90.0)


def test_ultrasound_tracks_the_model_needle():
    scenario = load_scenario("ch6/scenario2", NOISE_OFF)
    bench = ModelBench(scenario, seed=0)
    frames = []
    bench.on_frame = frames.append
    bench.reset(seed=3)
    bench.set_guide_force(-2.0)
    bench.set_depth_command(100.0)
    bench.step(1900)
    assert len(frames) == 1900 * bench.timestep_s * scenario.sensors.ultrasound_rate_Hz + 1
    errors = [abs(f.detected_xy_mm[1] - f.true_xy_mm[1]) for f in frames if f.detected_xy_mm is not None]
    assert len(errors) == len(frames) and max(errors) < 0.1
    last = frames[-1]
    assert last.probe_z_mm == pytest.approx(bench.tip_z_mm() - 1.0, abs=0.05)
    assert last.image.shape == bench._chain.ultrasound_geometry.shape_px


def test_chuck_carries_no_load_and_the_guide_settles_on_its_setpoint():
    scenario = load_scenario("ch6/scenario2")
    bench = ModelBench(scenario, ultrasound=False, seed=0)
    bench.reset(seed=1)
    bench.set_guide_force(1.5)
    bench.set_depth_command(50.0)
    errors = []
    bench.on_step = lambda b: errors.append(b.measurements["guide_force_N"][1] - b.sensors["guide_force_N"][1])
    bench.step(300)
    assert bench.sensors["guide_force_N"][1] == pytest.approx(1.5, abs=0.02)  # the PID, fed by the noisy sensor
    assert not np.any(bench.sensors["base_force_N"])
    np.testing.assert_allclose(np.std(errors), scenario.sensors.guide_noise_N, rtol=0.25)
    bench.set_guide_force(50.0)
    assert bench.guide_setpoint_N[1] == pytest.approx(10.0)  # the guide's force limit
    bench.release_guide()
    bench.step(1)
    assert bench.guide_contact_force() == (0.0, 0.0) and bench.guide_mode == "off"


def test_guide_displacement_pushes_like_the_testbeds():
    """Displacement control through the contact spring on both engines: the steady contact force for
    the same held displacement (the needles' stiffness at the guide) agrees within 5 %."""
    scenario = load_scenario("ch6/scenario1", NOISE_OFF)
    forces = {}
    for name, bench in (("model", ModelBench(scenario, ultrasound=False, seed=0)), ("sim", SimBench(scenario, ultrasound=False, seed=0))):
        bench.reset(seed=0)
        bench.set_depth_command(30.0)
        bench.step(300)
        bench.set_guide_displacement(-1.0)
        bench.step(200)
        forces[name] = bench.sensors["guide_force_N"][1]
        assert bench.sensors["guide_position_mm"][1] == pytest.approx(-1.0, abs=1e-9)
    assert forces["model"] < -0.5
    assert forces["model"] == pytest.approx(forces["sim"], rel=0.05)


def test_the_held_needle_answers_the_guide_and_returns_when_it_is_released():
    """While the insertion holds, the model bench solves its last step again with the loads of now
    (module docstring): a guide displacement along x at a held depth (the Chapter 8 identification)
    bends the needle there, with the testbed's contact force within 5 %, and released the needle
    goes back to the straight x it had (the x axis idle again)."""
    scenario = load_scenario("ch6/scenario1", NOISE_OFF)
    forces = {}
    for name, bench in (("model", ModelBench(scenario, ultrasound=False, seed=0)), ("sim", SimBench(scenario, ultrasound=False, seed=0))):
        bench.reset(seed=0)
        bench.set_depth_command(30.0)
        bench.step(600)                                     # 25 mm at 5 mm/s and 10 ms: there, and held
        assert bench.depth_mm == pytest.approx(30.0, abs=1e-4)   # the testbed's stage settles within 0.1 um
        bench.set_guide_displacement((-1.0, float(bench.sensors["guide_position_mm"][1])))
        bench.step(100)
        forces[name] = bench.sensors["guide_force_N"][0]
        assert bench.depth_mm == pytest.approx(30.0, abs=1e-4)   # the testbed's stage settles within 0.1 um
        if name == "model":
            guide_z = scenario.setup.guide_mm
            x_at_guide = bench.cross_section_mm(guide_z)[0]
            # the contact spring: F = k (g - u(c2)), the stage at -1 mm
            assert forces[name] == pytest.approx(GUIDE_CONTACT_N_M * (-1.0 - x_at_guide) * 1e-3, rel=1e-6)
            assert bench.tip_x_mm < -0.05
            bench.release_guide()
            bench.step(10)
            assert bench.tip_x_mm == 0.0 and bench.cross_section_mm(guide_z)[0] == 0.0
    assert forces["model"] < -1.0
    assert forces["model"] == pytest.approx(forces["sim"], rel=0.05)


def test_same_seed_same_readings():
    """Same seed, same readings: on two benches, and on one bench reset again (its model then
    reuses the first run's assembly)."""
    scenario = load_scenario("ch6/scenario3")
    runs, first = [], ModelBench(scenario, seed=0)
    for bench in (first, ModelBench(scenario, seed=0), first):
        bench.reset(seed=7)
        bench.set_depth_command(30.0)
        log = []
        bench.on_step = lambda b, log=log: log.append(
            (*b.measurements["base_force_N"], *b.measurements["guide_force_N"],
             np.nan if b.ultrasound.detected_xy_mm is None else b.ultrasound.detected_xy_mm[1]))
        bench.step(200)
        runs.append(np.array(log))
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])


def test_samples_nothing_reads_are_skipped_with_the_same_numbers():
    """Without an on_step hook the bench restores its state only where an ultrasound frame reads it
    (and at the end of each solve interval): frames and final state as when every sample is read."""
    scenario = load_scenario("ch6/control4")
    runs = []
    for hook in (None, lambda bench: None):
        bench, frames = ModelBench(scenario, seed=0), []
        bench.on_frame = lambda frame, bench=bench, frames=frames: frames.append(
            (frame.time_s, frame.probe_z_mm, frame.true_xy_mm, frame.detected_xy_mm, bench.depth_mm,
             bench.tip_mm, bench.measurements["base_force_N"].tolist(), bench.sensors["guide_force_N"].tolist()))
        bench.on_step = hook
        bench.reset(seed=3)
        bench.set_depth_command(40.0)
        bench.set_guide_force(-1.0)
        for n in (1, 3, 10, 7, 50, 13, 200):
            bench.step(n)
        runs.append((frames, bench.time_s, bench.depth_mm, bench.tip_mm, bench.measurements["base_force_N"].tolist(),
                     bench.measurements["guide_force_N"].tolist(), bench.sensors["guide_force_N"].tolist()))
    assert len(runs[0][0]) > 10
    assert runs[0] == runs[1]


def test_same_commands_on_both_engines_give_the_same_readings():
    """The shared sensor chain on both engines (noise off): what the sensors report differs only by
    the engines' physics (tolerances of the issue: 0.1 mm, 0.05 N, 0.005 N m), here away from the
    guide force's switch (measured: tip 0.032 mm, tracked tip 0.037 mm, guide 0.049 N; through the
    switch 0.14 mm and 0.12 N, the needles' compliance at the guide differing)."""
    scenario = load_scenario("ch6/control4", NOISE_OFF)
    logs = {}
    for name, bench in (("model", ModelBench(scenario, seed=0)), ("sim", SimBench(scenario, seed=0))):
        bench.reset(seed=0)
        bench.set_depth_command(100.0)
        log = []

        def sample(b, log=log):
            reading = b.measurements
            frame = b.ultrasound
            log.append((b.time_s, b.tip_mm, frame.detected_xy_mm[1], reading["guide_force_N"][1],
                        reading["base_force_N"][1], reading["base_moment_about_sensor_Nm"][1],
                        math.cos(math.radians(b.sensors["rotation_deg"]))))

        bench.on_step = sample
        bench.set_guide_force(0.5)
        bench.step(700)
        bench.set_guide_force(-1.0)
        bench.rotate(180.0)
        bench.step(1200)
        logs[name] = np.array(log)
    model, sim = logs["model"], logs["sim"]
    assert model.shape == sim.shape
    np.testing.assert_allclose(model[:, 0], sim[:, 0], atol=1e-9)
    time = model[:, 0]
    settled = (time > 0.5) & ((time < 7.0) | (time > 7.5))
    assert np.max(np.abs(model[settled, 1] - sim[settled, 1])) < 0.1      # true tip [mm]
    assert np.max(np.abs(model[settled, 2] - sim[settled, 2])) < 0.1      # tracked tip [mm]
    assert np.max(np.abs(model[settled, 3] - sim[settled, 3])) < 0.06     # guide sensor [N]
    assert np.max(np.abs(model[:, 1] - sim[:, 1])) < 0.2                  # through the switch too
    assert np.max(np.abs(model[:, 3] - sim[:, 3])) < 0.2
    assert np.max(np.abs(model[:, 4] - sim[:, 4])) < 0.05                 # base force [N]
    assert np.max(np.abs(model[:, 5] - sim[:, 5])) < 0.005                # base moment [N m]
    assert np.max(np.abs(model[:, 6] - sim[:, 6])) < 0.01                 # rotation encoder


@pytest.mark.parametrize("planar, call, match", [
    (True, lambda b: b.set_guide_force((0.5, 1.0)), "^force_N: the model bench is planar"),
    (True, lambda b: b.set_guide_displacement((1.0, 0.0)), "^displacement_mm: the model bench is planar"),
    (True, lambda b: b.set_rotation_deg(45.0), "^angle_deg: the planar"),
    (False, lambda b: b.set_guide_force((0.5, 1.0, 0.0)), "^force_N must be a scalar"),
    (False, lambda b: b.set_rotation_deg(np.nan), "^angle_deg"),
    (False, lambda b: b.step(0), "^n must"),
    (False, lambda b: ModelBench(load_scenario("ch6/scenario1"), planar="yes", seed=0), "^planar"),
])
def test_bad_commands_name_what_is_wrong(planar, call, match):
    bench = ModelBench(load_scenario("ch6/scenario1"), ultrasound=False, planar=planar, seed=0)
    with pytest.raises(ValueError, match=match):
        call(bench)


# ------------------------------------------------------------------------------ base-clamped bench


def base_clamped_insertion(scenario, depth_mm):
    """The base-clamped energy model with the scenario's tissue physics stepped directly through
    ``depth_mm`` (bevel +y): its tips [mm], base force F_b [N] and moment about the sensor M_R [N m]."""
    model = InsertionModel.base_clamped(scenario.setup.free_length_mm, layers_of(scenario),
                                        EI_Nm2=scenario.needle.EI_Nm2, **model_engine_options(scenario))
    model.reset(scenario.insertion.pre_insertion_mm)
    offset_m = scenario.setup.sensor_offset_mm * 1e-3
    tips, force, moment = [], [], []
    for d in depth_mm:
        tips.append(model.step(d, 0.0, scenario.tissue.tip_force_N))
        F_b, M_b = model.base_resultants()
        force.append(F_b)
        moment.append(M_b + F_b * offset_m)
    return np.array(tips), np.array(force), np.array(moment)


def test_base_clamped_insertion_is_the_energy_model_and_the_sensor_reads_its_base_resultants():
    """The base-clamped bench (Chapters 3 and 4) is the base-clamped energy model run directly at
    the same depths: the tips, and
    the chuck's true load its base resultants ``F_b``, ``M_b`` at every solution; once the sensor's
    Butterworth has settled on a held insertion it reports ``F_b`` and ``M_R = M_b + F_b c``."""
    scenario = load_scenario("ch3/sec322-tissue1-20mm_s", NOISE_OFF)
    bench = ModelBench(scenario, ultrasound=False, seed=0)
    bench.reset(seed=0)
    bench.set_depth_command(60.0)
    per_solve = int(round(bench.command_resolution_mm / (scenario.insertion.speed_mm_s * bench.timestep_s)))
    depths, tips, loads = [], [], []
    while bench.depth_mm < 60.0 - 1e-9:
        bench.step(per_solve)
        depths.append(bench.depth_mm)
        tips.append(bench.tip_mm)
        loads.append(bench.clamp_resultants())
    reference_tips, F_b, M_R = base_clamped_insertion(scenario, np.array(depths))
    np.testing.assert_allclose(tips, reference_tips, rtol=0, atol=1e-9)
    loads = np.array(loads)
    offset_m = scenario.setup.sensor_offset_mm * 1e-3
    np.testing.assert_allclose(loads[:, 1], F_b, rtol=0, atol=1e-12)
    np.testing.assert_allclose(loads[:, 3] + loads[:, 1] * offset_m, M_R, rtol=0, atol=1e-12)
    assert not np.any(loads[:, [0, 2]])                  # the x axis idle
    assert F_b[-1] < -0.15 and M_R[-1] < -0.01           # the tissue pushes the needle back toward -y
    bench.step(400)                                      # held: the Butterworth (30 Hz) settles
    reading = bench.measurements
    assert bench.depth_mm == 60.0 and bench.tip_mm == tips[-1]
    np.testing.assert_allclose(reading["base_force_N"], [0.0, F_b[-1]], rtol=0, atol=1e-9)
    np.testing.assert_allclose(reading["base_moment_about_sensor_Nm"], [0.0, M_R[-1]], rtol=0, atol=1e-10)
    assert reading["base_sensor_offset_mm"] == scenario.setup.sensor_offset_mm
    true = bench.sensors   # the testbed's keys and signs: the vector moment about the clamp is (-M_by, M_bx)
    np.testing.assert_array_equal(true["base_force_N"], [0.0, F_b[-1], 0.0])
    np.testing.assert_allclose(true["base_Mb_Nm"], [0.0, loads[-1, 3]], rtol=0, atol=0)
    np.testing.assert_allclose(true["base_moment_Nm"], [-loads[-1, 3], 0.0, 0.0], rtol=0, atol=0)
    assert true["carriage_mm"] == 60.0 - scenario.insertion.pre_insertion_mm and set(true) == set(SimBench(scenario, ultrasound=False, seed=0).sensors)


def test_base_clamped_world_frame_is_the_testbeds():
    """World z as the base-clamped testbed's (scene): the clamp starts at z = 0 and travels with the
    stage, the tissue surface stays at L - pre-insertion; shape and tip z from the clamp; the
    chuck's load interpolated in time between the solutions, as the shape."""
    scenario = load_scenario("ch3/sec333-tissue1", NOISE_OFF)
    L, pre = scenario.setup.free_length_mm, scenario.insertion.pre_insertion_mm
    bench = inserted(scenario, 50.0, 500)
    carriage = bench.sensors["carriage_mm"]
    assert carriage == pytest.approx(500 * scenario.insertion.speed_mm_s * bench.timestep_s)
    assert bench.surface_z_mm() == L - pre and bench.tip_z_mm() == pytest.approx(L + carriage)
    assert bench.depth_mm == pytest.approx(pre + carriage)
    assert bench.tip_position_mm[2] == pytest.approx(L)
    z, y = bench.shape_mm()
    assert z[0] == 0.0 and z[-1] == pytest.approx(L) and abs(y[0]) < 1e-12 and y[-1] == pytest.approx(bench.tip_mm)
    polyline = bench.polyline_m() / 1e-3
    np.testing.assert_allclose(polyline[:, 2], z + carriage, rtol=0, atol=1e-9)
    np.testing.assert_allclose(polyline[:, 1], y, rtol=0, atol=1e-12)
    world = carriage + 120.0
    assert bench.cross_section_mm(world)[1] == pytest.approx(y[np.searchsorted(z, 120.0)], abs=1e-12)
    assert bench.cross_section_mm(bench.tip_z_mm() + 0.1) is None
    assert bench.cross_section_mm(carriage - 1.0) == (0.0, 0.0)          # behind the clamp: on the axis
    seen = []
    bench.on_step = lambda b: seen.append((b.tip_mm, *b.clamp_resultants()))
    per_solve = int(round(bench.command_resolution_mm / (scenario.insertion.speed_mm_s * bench.timestep_s)))
    before = np.array((bench.tip_mm, *bench.clamp_resultants()))
    bench.set_depth_command(60.0)
    bench.step(per_solve)
    after = np.array(seen[-1])
    weights = np.arange(1, per_solve + 1)[:, None] / per_solve
    np.testing.assert_allclose(seen, before + (after - before) * weights, rtol=0, atol=1e-12)


def drive_base_clamped(bench, depth_mm: float, hold: int) -> np.ndarray:
    """Insert a base-clamped bench (noise off) to ``depth_mm`` and hold ``hold`` steps, logged every
    step: time, true tip y [mm], tracked tip y [mm], F/T force y [N], moment about the sensor y
    [N m], the clamp moment ``M_b`` y [N m], depth [mm]."""
    scenario = bench.scenario
    bench.reset(seed=0)
    bench.set_depth_command(depth_mm)
    log = []

    def sample(b):
        reading, frame = b.measurements, b.ultrasound
        assert reading["guide_force_N"] is None
        log.append((b.time_s, b.tip_mm, frame.detected_xy_mm[1], reading["base_force_N"][1],
                    reading["base_moment_about_sensor_Nm"][1], b.sensors["base_Mb_Nm"][1], b.depth_mm))

    bench.on_step = sample
    steps = round((depth_mm - scenario.insertion.pre_insertion_mm) / (scenario.insertion.speed_mm_s * bench.timestep_s))
    bench.step(steps + hold)
    return np.array(log)


def test_base_clamped_same_commands_on_both_engines_give_the_same_readings():
    """Section 3.3.3's Tissue 1 to 60 mm and held 2 s on both engines (noise off), row by row: the
    issue's tolerances (0.1 mm, 0.05 N, 0.005 N m) hold over the whole run. Measured: true tip
    0.065 mm, tracked tip 0.064 mm, F/T force 0.0059 N, moment about the sensor 0.0004 N m, clamp
    moment 0.0001 N m; the testbed's tip is up to 0.14 mm shallower while inserting (its bent,
    inextensible rod foreshortens; the model's tip is at L from the clamp). A larger deflection
    shows both: Section 3.2.2's Tissue 1 (11 mm at 60 mm, 20 mm/s) differs beyond 10 mm by 0.47 mm,
    0.03 N and 0.003 N m (0.38 mm held at 60 mm), its depth by 1.0 mm, and by up to 4.2 mm in the
    first 5 mm (the long free needle's entry excursion, dynamic on the testbed's real-mass rod)."""
    scenario = load_scenario("ch3/sec333-tissue1", NOISE_OFF)
    model = drive_base_clamped(ModelBench(scenario, seed=0), 60.0, 200)
    sim = drive_base_clamped(SimBench(scenario, seed=0), 60.0, 200)
    assert model.shape == sim.shape
    np.testing.assert_allclose(model[:, 0], sim[:, 0], atol=1e-9)
    assert np.max(np.abs(model[:, 1] - sim[:, 1])) < 0.1        # true tip [mm]
    assert np.max(np.abs(model[:, 2] - sim[:, 2])) < 0.1        # tracked tip [mm]
    assert np.max(np.abs(model[:, 3] - sim[:, 3])) < 0.02       # base force [N]
    assert np.max(np.abs(model[:, 4] - sim[:, 4])) < 0.002      # moment about the sensor [N m]
    assert np.max(np.abs(model[:, 5] - sim[:, 5])) < 0.001      # clamp moment M_b [N m]
    assert np.max(np.abs(model[:, 6] - sim[:, 6])) < 0.2        # depth: the testbed's rod foreshortens
    assert model[-1, 3] < -0.06 and model[-1, 4] < -0.006       # the same signs, well away from 0
    assert model[-1, 6] == 60.0 and sim[-1, 6] == pytest.approx(60.0, abs=1e-3)


@pytest.mark.parametrize("call", [
    lambda b: b.set_guide_force(1.0),
    lambda b: b.set_guide_displacement((0.5, 1.0)),
    lambda b: b.release_guide(),
])
def test_base_clamped_bench_has_no_guide(call):
    bench = ModelBench(load_scenario("ch3/sec322-tissue1-20mm_s"), ultrasound=False, seed=0)
    with pytest.raises(ValueError, match="^guide: the base_clamped setup has no actuated guide"):
        call(bench)
    assert bench.guide_contact_force() is None and bench.guide_mode == "off"
    assert bench.measurements["guide_force_N"] is None


# ------------------------------------------------------------------------------ both lateral axes

GUIDE_45_N = -2.5 / math.sqrt(2.0)  # 2.5 N at 45 degrees between -x and -y


def drive_3d(bench, case: str) -> np.ndarray:
    """Table 6.1 scenario 1 to 80 mm (noise off) with a 3D command, logged every step: time, the
    true tip (x, y) [mm], the guide sensor (x, y) [N], the F/T force (x, y) [N] and moment about the
    sensor (x, y) [N m], the tracked tip (x, y) [mm]. ``"roll 90"``: the base turned to 90 degrees
    at 40 mm (the scenario's servo, 720 deg/s); ``"guide at 45"``: the guide force at 45 degrees
    from 20 to 60 mm."""
    scenario = bench.scenario
    bench.reset(seed=0)
    bench.set_depth_command(80.0)
    log = []

    def sample(b):
        reading, frame = b.measurements, b.ultrasound.detected_xy_mm
        log.append((b.time_s, *b.tip_position_mm[:2], *reading["guide_force_N"], *reading["base_force_N"],
                    *reading["base_moment_about_sensor_Nm"], *frame))

    bench.on_step = sample
    samples = lambda depth: round((depth - scenario.insertion.pre_insertion_mm)
                                  / (scenario.insertion.speed_mm_s * bench.timestep_s))
    if case == "roll 90":
        bench.step(samples(40.0))
        bench.set_rotation_deg(90.0)
        bench.step(samples(80.0) - samples(40.0) + 20)
    else:
        bench.step(samples(20.0))
        bench.set_guide_force((GUIDE_45_N, GUIDE_45_N))
        bench.step(samples(60.0) - samples(20.0))
        bench.set_guide_force(0.0)
        bench.step(samples(80.0) - samples(60.0) + 20)
    return np.array(log)


@pytest.mark.parametrize("case", ["roll 90", "guide at 45"])
def test_3d_commands_on_both_engines_give_the_same_readings(case):
    """The same 3D commands on both engines (noise off), both lateral axes read through the shared
    sensor chain. Measured, largest over the run (through the turn or the switches) / settled (1 s
    after the start, 0.6 s after the turn and the switches): roll 90: true tip 0.40 / 0.03 mm,
    tracked tip 0.38 mm, guide sensor 0.83 / 0.011 N (the 90-degree turn takes 0.6 mm of insertion
    at the scenario's 720 deg/s, and the model takes it at its 0.5 mm solve interval; at 90 deg/s
    the whole run is within 0.06 mm); guide at 45: 0.15 / 0.03 mm, 0.14 mm, 0.15 / 0.016 N; final
    tips within 0.013 mm; the F/T rows within 2e-4 N and 2e-5 N m (the chuck carries almost
    nothing on either)."""
    scenario = load_scenario("ch6/scenario1", {**NOISE_OFF, "insertion.depth_mm": 80.0})
    model = drive_3d(ModelBench(scenario, seed=0), case)
    sim = drive_3d(SimBench(scenario, seed=0), case)
    assert model.shape == sim.shape
    time = model[:, 0]
    switches = (7.0,) if case == "roll 90" else (3.0, 11.0)
    settled = (time > 1.0) & ~np.any([(time > t) & (time < t + 0.6) for t in switches], axis=0)
    tip = np.hypot(*(model[:, 1:3] - sim[:, 1:3]).T)
    tracked = np.hypot(*(model[:, 9:11] - sim[:, 9:11]).T)
    guide = np.abs(model[:, 3:5] - sim[:, 3:5])
    assert np.max(tip) < 0.5 and np.max(tip[settled]) < 0.1
    assert np.max(tracked) < 0.5
    assert np.max(guide) < 1.0 and np.max(guide[settled]) < 0.05
    assert np.max(np.abs(model[:, 5:7] - sim[:, 5:7])) < 0.05       # base force [N]
    assert np.max(np.abs(model[:, 7:9] - sim[:, 7:9])) < 0.005      # base moment [N m]
    final = model[-1, 1:3]
    np.testing.assert_allclose(final, sim[-1, 1:3], atol=0.05)
    if case == "roll 90":
        assert final[0] < -2.0            # the bevel at 90 degrees pushed the tip toward -x
    else:
        assert final[0] < -0.2 and final[1] < 5.0


def test_planar_bench_is_the_3d_bench_in_the_plane():
    """Commands in the steering plane (y forces, no rotation) with no guide noise: the 3D bench's
    x axis stays idle (exactly 0) and its readings are the planar bench's, bit for bit; a half-turn
    pushes the 3D bench's needle toward -x (the bevel passing 90 degrees), the planar one's not."""
    scenario = load_scenario("ch6/control4", {"sensors.guide_noise_N": 0.0})
    runs = {}
    for planar in (True, False):
        bench = ModelBench(scenario, planar=planar, seed=0)
        bench.reset(seed=2)
        bench.set_depth_command(120.0)
        log = []
        bench.on_step = lambda b, log=log: log.append(
            (b.tip_mm, *b.measurements["base_force_N"], *b.measurements["guide_force_N"],
             *b.ultrasound.detected_xy_mm, *b.tip_position_mm))
        bench.set_guide_force(-1.0)
        bench.step(1200)
        runs[planar] = np.array(log)
        assert bench._model.x_idle
        bench.rotate(180.0)
        bench.step(2000)
        runs[planar, "turned"] = bench.tip_position_mm
    np.testing.assert_array_equal(runs[True], runs[False])
    assert runs[True, "turned"][0] == 0.0 and runs[False, "turned"][0] < -0.5
    assert runs[True, "turned"][1] == runs[False, "turned"][1]   # the axes are independent


def _blas_threads() -> list[int]:
    from needlesim.blas import _controller

    return [info["num_threads"] for info in _controller().info() if info["user_api"] == "blas"]


def test_the_bench_solves_on_one_blas_thread_and_restores_the_users_threads():
    """The energy model's small solves never enter a BLAS thread pool (needlesim.blas): one thread
    inside every step, the process's own count again outside."""
    from needlesim.blas import one_blas_thread

    before = _blas_threads()
    inside = []
    bench = ModelBench(load_scenario("ch6/scenario3"), ultrasound=False, seed=0)
    bench.on_step = lambda b: inside.append(_blas_threads())
    bench.set_depth_command(12.0)
    bench.step(60)
    assert len(inside) == 60 and all(threads and set(threads) == {1} for threads in inside)
    assert _blas_threads() == before
    with one_blas_thread():                 # blocks nest: the outermost restores
        with one_blas_thread():
            assert set(_blas_threads()) == {1}
        assert set(_blas_threads()) == {1}
    assert _blas_threads() == before
