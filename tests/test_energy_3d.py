"""Tests of needlesim.models.energy_3d (steering in 3D) and of the roll-angle convention on the
MuJoCo testbed (needlesim.conventions, "Signs": the bevel pushes along ``(-sin phi, cos phi)``).

References, none produced by the code under test:

* the finite-element beam of tests/fe_beam.py, run once per lateral axis with that axis's load
  components (the bevel direction written out here from the conventions' text): checks how the
  model splits the loads and composes the axes;
* the MuJoCo testbed, a geometrically exact rod with the spring-bed tissue in both lateral axes and
  the bevel force along its material frame, fed to the model with the loads it applied (as
  tests/test_testbed_physics.py feeds the FE beam): checks the small-deflection decoupling itself;
* the planar energy model (degenerate cases: the bevel in the steering plane, loads in y only).

Cases (template bench of Table 6.1 scenario 1, 80 mm deep): a roll of the bevel by 90 degrees at
40 mm without guide force, and a guide force of 2.5 N at 45 degrees (toward -x and -y) from 20 to
60 mm with the bevel unrotated; each under both cut-path rules.
"""

import math

import fe_beam
import numpy as np
import pytest

from needlesim import load_scenario
from needlesim.conventions import bevel_direction
from needlesim.models.energy import InsertionModel, insertion_depths
from needlesim.models.energy_3d import InsertionModel3D
from needlesim import testbed

SCENARIO = "ch6/scenario1"
FINAL_MM = 80.0
ROLL_AT_MM, ROLL_DEG = 40.0, 90.0
GUIDE_FROM_MM, GUIDE_TO_MM = 20.0, 60.0
GUIDE_N = np.full(2, -2.5 / math.sqrt(2.0))  # 2.5 N at 45 degrees between -x and -y
CASES = ("roll 90", "guide at 45")
RULES = ("tip_relaxation", "tip_heading", "tip_position")
MODEL_STEP_MM = 0.25  # model steps when fed the testbed's loads (as tests/test_testbed_physics.py)


def bench_scenario(rule: str):
    """The scenario of every case: the thesis's bevel force under its own rule, tip_position (as in
    tests/test_testbed_physics.py), the identified one under the default tip_relaxation, and under
    tip_heading the one its calibration gave (0.615 N: that rule bends the needle about half as much)."""
    overrides = {"insertion.depth_mm": FINAL_MM, "tissue.path_rule": rule}
    if rule == "tip_position":
        overrides["tissue.tip_force_N"] = load_scenario(SCENARIO).tissue.models_tip_force_N
    elif rule == "tip_heading":
        overrides["tissue.tip_force_N"] = 0.615
    return load_scenario(SCENARIO, overrides)


def relaxation(scenario) -> dict:
    """The relaxation length (and cutting offset) keyword arguments of the energy model, under tip_relaxation."""
    tissue = scenario.tissue
    if tissue.path_rule != "tip_relaxation":
        return {}
    return {"path_relaxation_mm": tissue.path_relaxation_mm, "cutting_offset_mm": tissue.cutting_offset_mm}


def model_of(scenario, planar: type = InsertionModel3D):
    """The energy model (3D or planar) of ``scenario``'s bench, pre-inserted."""
    setup, needle = scenario.setup, scenario.needle
    model = planar(setup.template_to_tissue_mm, setup.guide_mm,
                   [(layer.start_mm, layer.stiffness_kPa) for layer in scenario.tissue.layers],
                   EI_Nm2=needle.EI_Nm2, **relaxation(scenario), path_rule=scenario.tissue.path_rule,
                   bevel_length_mm=needle.bevel_length_mm)
    model.reset(scenario.insertion.pre_insertion_mm)
    return model


def steering(case: str, depth_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The guide force ``(n, 2)`` [N] and the roll angle ``(n,)`` [deg] of ``case`` at the depths."""
    depth = np.asarray(depth_mm, float)
    if case == "roll 90":
        return np.zeros(depth.shape + (2,)), np.where(depth >= ROLL_AT_MM, ROLL_DEG, 0.0)
    on = (depth >= GUIDE_FROM_MM) & (depth < GUIDE_TO_MM)
    return np.where(on[:, None], GUIDE_N, 0.0), np.zeros(depth.shape)


def step_depths(scenario, step_mm: float) -> np.ndarray:
    return insertion_depths(FINAL_MM, step_mm, scenario.insertion.pre_insertion_mm)


# ------------------------------------------------------------------------ against the FE beam


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("case", CASES)
def test_matches_the_fe_beam_run_per_axis(case, rule):
    """1 mm steps, default modes. Measured max |model - FE| (distance in the lateral plane):
    roll 90: 0.008 mm (tip_heading), 0.002 mm (tip_position); guide at 45: 0.012, 0.002 mm."""
    scenario = bench_scenario(rule)
    depth = step_depths(scenario, 1.0)
    guide, roll = steering(case, depth)
    force = scenario.tissue.tip_force_N
    model = model_of(scenario)
    tips = np.array([model.step(d, g, force, r) for d, g, r in zip(depth, guide, roll)])
    phi = np.radians(roll)
    tip_force = force * np.stack((-np.sin(phi), np.cos(phi)), axis=1)  # conventions, "Signs"
    needle = scenario.needle
    layers = [(layer.start_mm * 1e-3, layer.stiffness_kPa * 1e3) for layer in scenario.tissue.layers]
    beam = dict(EI_Nm2=needle.EI_Nm2, layers=layers,
                tissue_z_m=scenario.setup.template_to_tissue_mm * 1e-3, guide_z_m=scenario.setup.guide_mm * 1e-3,
                pre_insertion_m=scenario.insertion.pre_insertion_mm * 1e-3, path_rule=rule,
                bevel_length_m=needle.bevel_length_mm * 1e-3)
    if rule == "tip_relaxation":
        beam["relaxation_m"] = scenario.tissue.path_relaxation_mm * 1e-3
    fe = np.stack([fe_beam.fe_insertion(depth * 1e-3, guide[:, axis], tip_force[:, axis], **beam) * 1e3
                   for axis in range(2)], axis=1)
    assert np.max(np.linalg.norm(tips - fe, axis=1)) <= 0.05
    assert np.min(np.abs(tips[-1])) > 0.2  # the tip left the steering plane


# --------------------------------------------------------------------- against the testbed


def drive_testbed(rule: str, case: str) -> dict:
    """Insert on the testbed (guide PID on the true force, no ultrasound) with the case's guide
    force vector and roll, set each step; per-step arrays of the depth [mm], the tip ``(x, y)``
    [mm], the applied guide force and lateral bevel force ``(x, y)`` [N], the base's roll angle
    and the tip's (the angle of the bevel direction, conventions) [deg]; and the final vertices."""
    scenario = bench_scenario(rule)
    bench = testbed.Testbed(scenario, ultrasound=False, guide_feedback="true", seed=0)
    bench.reset(seed=0)
    bench.set_depth_command(FINAL_MM)
    rows, wanted = [], None
    while bench.depth_mm < FINAL_MM - 1e-9:
        guide, roll = steering(case, [bench.depth_mm])
        if wanted is None or np.any(guide[0] != wanted):
            bench.set_guide_force(guide[0])
            wanted = guide[0]
        bench.set_rotation_deg(float(roll[0]))
        bench.step()
        bevel = bench.bevel_direction
        rows.append((bench.depth_mm, *bench.tip_position_mm[:2], *bench.guide_contact_force(),
                     *bench.loads["tip_N"][:2], bench.sensors["rotation_deg"],
                     math.degrees(math.atan2(-bevel[0], bevel[1]))))
    run = np.array(rows)
    return {"scenario": scenario, "depth_mm": run[:, 0], "tip_mm": run[:, 1:3], "guide_N": run[:, 3:5],
            "bevel_N": run[:, 5:7], "base_roll_deg": run[:, 7], "tip_roll_deg": run[:, 8],
            "polyline_m": bench.polyline_m()}


@pytest.fixture(scope="module")
def testbed_runs():
    """``run(rule, case)``: :func:`drive_testbed`, each run once per module."""
    runs = {}

    def run(rule, case):
        if (rule, case) not in runs:
            runs[rule, case] = drive_testbed(rule, case)
        return runs[rule, case]

    return run


def model_fed(record: dict) -> tuple[np.ndarray, np.ndarray]:
    """The 3D model's tip ``(n, 2)`` [mm] at its step depths, fed the loads the testbed applied: its
    guide force, and its lateral bevel force as a full magnitude (the ramp divided out) and roll."""
    scenario = record["scenario"]
    depth = step_depths(scenario, MODEL_STEP_MM)
    pre, bevel_mm = scenario.insertion.pre_insertion_mm, scenario.needle.bevel_length_mm
    ramp = np.minimum(1.0, (depth - pre) / bevel_mm)  # conventions, "Bevel force"
    at = {key: np.stack([np.interp(depth, record["depth_mm"], record[key][:, axis]) for axis in range(2)], axis=1)
          for key in ("guide_N", "bevel_N")}
    bevel = at["bevel_N"]
    force = np.hypot(bevel[:, 0], bevel[:, 1]) / ramp
    roll = np.degrees(np.arctan2(-bevel[:, 0], bevel[:, 1]))
    model = model_of(scenario)
    return depth, np.array([model.step(d, g, f, r) for d, g, f, r in zip(depth, at["guide_N"], force, roll)])


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("case", CASES)
def test_matches_the_testbed_fed_its_loads(testbed_runs, case, rule):
    """Largest distance between the testbed's tip and the model's at every millimetre, switches
    included. Measured: roll 90: 0.018 mm (tip_heading), 0.047 mm (tip_position); guide at 45:
    0.029, 0.038 mm."""
    record = testbed_runs(rule, case)
    depth, tips = model_fed(record)
    grid = np.arange(math.ceil(depth[0]), FINAL_MM + 1e-9, 1.0)
    sim = np.stack([np.interp(grid, record["depth_mm"], record["tip_mm"][:, a]) for a in range(2)], axis=1)
    model = np.stack([np.interp(grid, depth, tips[:, a]) for a in range(2)], axis=1)
    assert np.max(np.linalg.norm(sim - model, axis=1)) <= 0.5


@pytest.mark.parametrize("rule", RULES)
def test_a_pure_roll_by_90_degrees_moves_the_tip_into_minus_x(testbed_runs, rule):
    """Conventions: at phi = 90 the bevel pushes toward ``(-sin phi, cos phi) = (-1, 0)``. Before
    the roll the tip stays in the steering plane; from the roll to the end it moves 2.7 mm toward
    -x on both engines while its y changes by less than 0.2 mm."""
    record = testbed_runs(rule, "roll 90")
    scenario = record["scenario"]
    depth = step_depths(scenario, 1.0)
    guide, roll = steering("roll 90", depth)
    model = model_of(scenario)
    tips = np.array([model.step(d, g, scenario.tissue.tip_force_N, r) for d, g, r in zip(depth, guide, roll)])
    sim_depth, sim_tips = record["depth_mm"], record["tip_mm"]
    for engine, at, tip in (("model", depth, tips), ("testbed", sim_depth, sim_tips)):
        before = tip[at < ROLL_AT_MM]
        assert np.max(np.abs(before[:, 0])) <= 1e-9, engine
        assert before[-1, 1] > 1.5, engine
        moved = tip[-1] - before[-1]
        assert moved[0] < -2.0 and abs(moved[1]) < abs(moved[0]) / 5, (engine, moved)


def test_testbed_bevel_follows_the_roll_convention_and_the_base_angle():
    """The testbed's bevel direction at the tip (its material frame) after base rotations to
    several angles is ``(-sin phi, cos phi)``, and the tip's angle follows the base's during the
    rotations (720 deg/s). Measured, with the needle 30 mm deep: largest |tip - base| 0.035 degree
    while turning, at most 0.01 degree at rest (the rotation of the frame along the bent needle,
    see the next test). The bevel force a step applies is taken from the frame at the start of
    the step, so while turning it trails the rod by one step's rotation (7.2 degrees at 720 deg/s
    and 10 ms, for the 0.6 mm of insertion a 90-degree roll takes)."""
    bench = testbed.Testbed(load_scenario(SCENARIO, {"insertion.depth_mm": 30.0}), ultrasound=False, seed=0)
    bench.reset(seed=0)
    bench.run()
    bench.set_depth_command(bench.depth_mm)
    lag = []

    def hook(b):
        bevel = b.bevel_direction
        tip = math.degrees(math.atan2(-bevel[0], bevel[1]))
        lag.append(abs((tip - b.sensors["rotation_deg"] + 180.0) % 360.0 - 180.0))

    bench.on_step = hook
    for roll in (90.0, 30.0, 135.0, 270.0, -45.0):
        bench.set_rotation_deg(roll)
        bench.step(60)
        direction = bench.bevel_direction[:2] / np.linalg.norm(bench.bevel_direction[:2])
        assert direction == pytest.approx(bevel_direction(roll), abs=2e-3), roll
    assert max(lag) <= 0.1


def parallel_transported(director: np.ndarray, polyline_m: np.ndarray) -> np.ndarray:
    """``director`` (normal to the first edge) carried along the edges of ``polyline_m`` without
    twist: at each vertex rotated about ``t_i x t_{i+1}`` by the turning angle (Rodrigues)."""
    edges = np.diff(polyline_m, axis=0)
    tangents = edges / np.linalg.norm(edges, axis=1)[:, None]
    d = director - (director @ tangents[0]) * tangents[0]
    d /= np.linalg.norm(d)
    for t0, t1 in zip(tangents[:-1], tangents[1:]):
        axis = np.cross(t0, t1)
        sine = np.linalg.norm(axis)
        if sine > 0.0:
            axis /= sine
            angle = math.atan2(sine, t0 @ t1)
            d = d * math.cos(angle) + np.cross(axis, d) * math.sin(angle) + axis * (axis @ d) * (1.0 - math.cos(angle))
    return d


@pytest.mark.parametrize("rule", RULES)
def test_testbed_tip_roll_is_the_base_roll_carried_without_twist(testbed_runs, rule):
    """At rest the rod carries no twist (no tissue torque): the tip's bevel direction is the base's
    parallel-transported along the needle, which bent in both axes turns it from the base angle by
    a geometric rotation the linear model neglects. Measured after the 90-degree roll at 40 mm
    and 40 mm more: tip 90.069 degrees (tip_heading), 90.052 (tip_position); the transported
    director agrees to 1e-6 degree."""
    record = testbed_runs(rule, "roll 90")
    d = parallel_transported(np.array([*bevel_direction(record["base_roll_deg"][-1]), 0.0]), record["polyline_m"])
    transported = math.degrees(math.atan2(-d[0], d[1]))
    assert record["tip_roll_deg"][-1] == pytest.approx(transported, abs=1e-4)
    assert 0.01 < record["tip_roll_deg"][-1] - ROLL_DEG < 0.1


# ---------------------------------------------------------------------------- degenerate cases


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("roll, sign", [(0.0, 1.0), (180.0, -1.0)])
def test_the_bevel_in_the_steering_plane_is_the_planar_model(rule, roll, sign):
    """With the roll at 0 or 180 degrees and the guide force along y, the 3D model's y is the
    planar model with the bevel sign +1 or -1, exactly, and x stays exactly 0."""
    scenario = bench_scenario(rule)
    depth = step_depths(scenario, 1.0)
    guide, _ = steering("guide at 45", depth)
    force = scenario.tissue.tip_force_N
    model, planar = model_of(scenario), model_of(scenario, InsertionModel)
    for d, fy in zip(depth, guide[:, 1]):
        offset, compliance = model.guide_response(d, force, roll)
        assert offset[0] == 0.0 and (offset[1], compliance) == planar.guide_response(d, sign * force)
        tip = model.step(d, (0.0, fy), force, roll)
        assert tip[0] == 0.0 and tip[1] == planar.step(d, fy, sign * force)
    z = np.linspace(0.0, model.length_mm, 7)
    assert np.array_equal(model.shape(z), np.stack((np.zeros_like(z), planar.shape(z)), axis=1))
    assert np.array_equal(model.tip_path.y_mm, planar.tip_path.tip_mm)
    assert np.array_equal(model.tip_trajectory.y_mm, planar.tip_trajectory.tip_mm)
    assert not np.any(model.tip_path.x_mm) and not np.any(model.tip_trajectory.x_mm)
    force_b, moment_b = model.base_resultants()
    assert (force_b[0], moment_b[0]) == (0.0, 0.0)
    assert (force_b[1], moment_b[1]) == planar.base_resultants()


@pytest.mark.parametrize("rule", RULES)
def test_turning_every_load_about_the_axis_turns_the_tip(rule):
    """The roll and the guide force turned by 90 degrees about +z (right-handed: (x, y) -> (-y, x))
    turn the tip, the path and the shape the same way: the convention and the axes agree."""
    scenario = bench_scenario(rule)
    depth = step_depths(scenario, 2.0)
    guide, _ = steering("guide at 45", depth)
    guide = guide * [1.0, -0.5]
    force = scenario.tissue.tip_force_N
    model, turned = model_of(scenario), model_of(scenario)
    for d, g in zip(depth, guide):
        roll = 30.0 + 0.5 * d
        tip = model.step(d, g, force, roll)
        assert turned.step(d, (-g[1], g[0]), force, roll + 90.0) == pytest.approx((-tip[1], tip[0]), abs=1e-9)
    assert turned.tip_path.x_mm == pytest.approx(-model.tip_path.y_mm, abs=1e-9)
    z, shape = model.sampled_shape(5.0)
    assert turned.sampled_shape(5.0)[1] == pytest.approx(shape[:, ::-1] * [-1.0, 1.0], abs=1e-9)


def test_copy_and_reset_from_a_recorded_path():
    scenario = bench_scenario("tip_heading")
    model = model_of(scenario)
    model.step(10.0, (0.5, -1.0), 0.6, 45.0)
    copy = model.copy()
    model.step(12.0, (0.5, -1.0), 0.6, 45.0)
    assert copy.depth_mm == 10.0 and model.depth_mm == 12.0
    assert copy.step(12.0, (0.5, -1.0), 0.6, 45.0) == pytest.approx(model.tip_mm, abs=0.0)
    path = model.tip_path
    restarted = model_of(scenario)
    restarted.reset(path_depth_mm=path.depth_mm, path_xy_mm=np.stack((path.x_mm, path.y_mm), axis=1))
    axes = [model_of(scenario, InsertionModel) for _ in range(2)]
    for axis, tips in zip(axes, (path.x_mm, path.y_mm)):
        axis.reset(path_depth_mm=path.depth_mm, path_tip_mm=tips)
    tip = restarted.step(13.0, (0.5, -1.0), 0.6, 45.0)
    dx, dy = bevel_direction(45.0)
    assert tip[0] == axes[0].step(13.0, 0.5, 0.6 * dx) and tip[1] == axes[1].step(13.0, -1.0, 0.6 * dy)
    assert restarted.n_modes == model.n_modes and restarted.path_rule == "tip_heading"
    assert restarted.length_mm == pytest.approx(scenario.setup.template_to_tissue_mm + 13.0)


@pytest.mark.parametrize("call, message", [
    (lambda m: m.step(6.0, 1.0, 0.3), "lateral_force_N must be"),
    (lambda m: m.step(6.0, (0.0, 0.0, 0.0), 0.3), "lateral_force_N must be"),
    (lambda m: m.step(6.0, (0.0, 0.0), -0.3), "tip_force_N"),
    (lambda m: m.step(6.0, (0.0, 0.0), 0.3, math.nan), "roll_deg"),
    (lambda m: m.step(5.0, (0.0, 0.0), 0.3), "depth_mm"),
    (lambda m: m.reset(path_depth_mm=[0.0, 1.0], path_xy_mm=[0.0, 1.0]), "path_xy_mm"),
    (lambda m: m.reset(path_depth_mm=[0.0, 1.0]), "given together"),
])
def test_invalid_arguments(call, message):
    model = model_of(bench_scenario("tip_heading"))
    with pytest.raises(ValueError, match=message):
        call(model)
    assert model.depth_mm == 5.0 and model.x.depth_mm == model.y.depth_mm == 5.0


# ------------------------------------------------------------------------------ the idle x axis


@pytest.mark.parametrize("rule", RULES)
def test_idle_x_axis_gives_the_planar_model_bit_for_bit_and_wakes_up_exactly(rule):
    """Loads in the steering plane only: ``x`` stays idle (not stepped, exactly 0) and ``y`` is the
    planar model's, bit for bit. Pushed at 30 mm, the ``x`` axis built then from the zero state
    (``InsertionModel.zeroed``) steps as a planar model stepped with zero loads from the start, bit
    for bit; so do its copies and the guide response."""
    scenario = bench_scenario(rule)
    depth = step_depths(scenario, 1.0)
    force = scenario.tissue.tip_force_N
    model, planar_y, planar_x = model_of(scenario), model_of(scenario, InsertionModel), model_of(scenario, InsertionModel)
    for d in depth:
        pushed = d >= 30.0
        guide = (-0.5, -1.0) if pushed else (0.0, -1.0)
        roll = 30.0 if pushed else 0.0
        if d == 40.0:
            before, x_before = model.copy(), planar_x.tip_mm
            offset, compliance = model.guide_response(d, force, roll)
            offset_x, compliance_x = planar_x.guide_response(d, force * bevel_direction(roll)[0])
            assert offset[0] == offset_x and compliance == compliance_x
        tip = model.step(d, guide, force, roll)
        bx, by = bevel_direction(roll)
        assert tip[1] == planar_y.step(d, guide[1], force * by)
        assert tip[0] == planar_x.step(d, guide[0], force * bx)
        assert model.x_idle == (not pushed)
    assert not before.x_idle and before.tip_mm[0] == x_before != 0.0  # a copy keeps its own x
    np.testing.assert_array_equal(model.shape(np.linspace(0.0, model.length_mm, 7))[:, 0],
                                  planar_x.shape(np.linspace(0.0, model.length_mm, 7)))


def test_zeroed_is_a_model_stepped_without_load():
    scenario = bench_scenario("tip_heading")
    loaded, unloaded = model_of(scenario, InsertionModel), model_of(scenario, InsertionModel)
    for d in step_depths(scenario, 1.0)[:30]:
        loaded.step(d, -1.0, 0.5)
        unloaded.step(d, 0.0, 0.0)
    zero = loaded.zeroed()
    assert zero.depth_mm == loaded.depth_mm and zero.tip_mm == 0.0 and loaded.tip_mm != 0.0
    for a, b in ((zero.tip_path, unloaded.tip_path), (zero.tip_trajectory, unloaded.tip_trajectory)):
        np.testing.assert_array_equal(a.depth_mm, b.depth_mm)
        np.testing.assert_array_equal(a.tip_mm, b.tip_mm)
    assert zero.base_resultants() == (0.0, 0.0)
    d = loaded.depth_mm + 1.0
    assert zero.step(d, 0.3, -0.2) == unloaded.step(d, 0.3, -0.2)
