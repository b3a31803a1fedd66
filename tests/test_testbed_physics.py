"""Physics gates of the MuJoCo testbed on every bench kind (needlesim.testbed, needlesim.scene).

References, none produced by the code under test:

* the finite-element beam of tests/fe_beam.py (Hermite cubic elements, consistent spring bed,
  both cut-path rules of needlesim.conventions), fed the guide force and the bevel force that the
  simulation actually applied at each depth (so the gate checks the testbed's mechanics, not its
  force controller or its rotation servo), with 0.25 mm depth steps (the reference is first order
  in the step; the testbed records its cut path every 0.05 mm);
* the rod's own rest length (inextensibility) and a one-segment moving average of the tip
  trajectory (no segment-period sawtooth);
* the testbed itself at refined resolution: twice the segments, half the time step, half the cut
  path's recording interval (convergence).

Benches: the template setup without a guide force (Table 6.1 scenario 1), with a guide force
(scenarios 2 and 4), with a rotation (scenario 3, which also switches the force), two layers
(scenarios 5 and 6), and the base-clamped setup (Section 3.2.2 Tissue 1, Section 4.2 Tissue 1).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import needlesim.testbed as testbed_module
from fe_beam import fe_insertion
from needlesim import load_scenario
from needlesim.scenario import bundled_scenarios
from needlesim.sweep import is_sweep_file
from needlesim.testbed import Testbed as Bench

FE_STEP_MM = 0.25
SWITCH_MARGIN_MM = 3.0  # the single steps at a force switch or rotation are left out of the gates


def simulate(name: str, overrides: dict | None = None, **knobs) -> dict:
    """Run a bundled scenario on the testbed with its own steering (guide PID on the true force,
    no ultrasound) and return per-step arrays, the applied bevel force and the rod's worst strain."""
    scenario = load_scenario(name, overrides or {})
    tolerance = knobs.pop("solver_tolerance", None)
    bench = Bench(scenario, ultrasound=False, guide_feedback="true", seed=0, **knobs)
    if tolerance is not None:
        bench.model.opt.tolerance = tolerance
    bench.reset(seed=0)
    rest = float(np.linalg.norm(np.diff(bench.polyline_m(), axis=0), axis=1).sum())
    bevel, strain = [], [0.0]

    sides = []

    def hook(b):
        bevel.append(b.loads["tip_N"][1])
        sides.append(b.bevel_direction[1])
        length = float(np.linalg.norm(np.diff(b.polyline_m(), axis=0), axis=1).sum())
        strain[0] = max(strain[0], abs(length / rest - 1.0))

    bench.on_step = hook
    record = bench.run().arrays()
    record["bevel_y_N"] = np.array(bevel)
    record["bevel_side_y"] = np.array(sides)
    record["strain"] = strain[0]
    record["warnings"] = bench.warnings()
    record["scenario"] = scenario
    record["segment_mm"] = bench.scene.geometry.segment_m * 1e3
    return record


def fe_reference(record: dict) -> tuple[np.ndarray, np.ndarray]:
    """The FE beam's tip [mm] at the depths of ``record``'s run, fed its applied loads."""
    scenario = record["scenario"]
    setup, tissue, needle = scenario.setup, scenario.tissue, scenario.needle
    pre = scenario.insertion.pre_insertion_mm
    depth = np.arange(pre + FE_STEP_MM, record["depth_mm"][-1] + 1e-9, FE_STEP_MM)
    bevel_mm = needle.bevel_length_mm
    ramp = np.minimum(1.0, (depth - pre) / bevel_mm) if bevel_mm > 0 else np.ones_like(depth)  # conventions
    tip_force = np.interp(depth, record["depth_mm"], record["bevel_y_N"]) / ramp
    side = np.interp(depth, record["depth_mm"], record["bevel_side_y"])  # n_y: the cutting offset's share
    beam = dict(EI_Nm2=needle.EI_Nm2, layers=[(layer.start_mm * 1e-3, layer.stiffness_kPa * 1e3) for layer in tissue.layers],
                path_rule=tissue.path_rule, bevel_length_m=bevel_mm * 1e-3, pre_insertion_m=pre * 1e-3)
    if tissue.path_rule == "tip_relaxation":
        beam.update(relaxation_m=tissue.path_relaxation_mm * 1e-3, cutting_offset_m=tissue.cutting_offset_mm * 1e-3)
    if setup.kind == "template":
        guide = np.interp(depth, record["depth_mm"], record["guide_force_N"])
        beam.update(kind="template", tissue_z_m=setup.template_to_tissue_mm * 1e-3, guide_z_m=setup.guide_mm * 1e-3)
    else:
        guide = 0.0
        beam.update(kind="base_clamped", free_length_m=setup.free_length_mm * 1e-3)
    return depth, fe_insertion(depth * 1e-3, guide, tip_force, side, **beam) * 1e3


def switch_depths(scenario) -> list[float]:
    steering = scenario.steering
    edges = [d for seg in steering.lateral for d in (seg.start_mm, seg.end_mm) if math.isfinite(d)]
    return sorted(set(edges) | set(steering.rotations_mm) | {event.depth_mm for event in steering.rotations})


def away_from_switches(depth: np.ndarray, scenario) -> np.ndarray:
    keep = np.ones(depth.shape, bool)
    for switch in switch_depths(scenario):
        keep &= ~((depth >= switch) & (depth <= switch + SWITCH_MARGIN_MM))
    return keep


SMALL_DEFLECTION_MM = 9.0
"""The linear FE beam is a reference while the tip deflection stays below this; beyond it the
testbed's geometrically exact rod and the linear beam differ by more than 0.1 mm on their own
(Table 6.1 scenario 5 on the tip_position rule: 1.0 % at 13.8 mm, 0.01 % with a tenth of the loads,
see test_large_deflection_difference_is_geometric; on the tip_heading rule, relative to the FE
tip: 0.7 % at 6.8 mm, 0.96 % at 9.2 mm, 1.1 % at 10.5 mm, and -0.1 % at every depth with a tenth
of the bevel force: the part that grows with the deflection is geometric)."""


def gate_error_mm(record: dict) -> float:
    """Largest |sim - FE| at every millimetre of depth, away from the switches, while the FE tip
    is within :data:`SMALL_DEFLECTION_MM`."""
    fe_depth, fe_tip = fe_reference(record)
    scenario = record["scenario"]
    depth = np.arange(math.ceil(fe_depth[0]), math.floor(fe_depth[-1]) + 1e-9, 1.0)
    fe = np.interp(depth, fe_depth, fe_tip)
    keep = away_from_switches(depth, scenario) & (np.abs(fe) <= SMALL_DEFLECTION_MM)
    sim = np.interp(depth[keep], record["depth_mm"], record["tip_y_mm"])
    return float(np.max(np.abs(sim - fe[keep])))


TEMPLATE = [f"ch6/scenario{k}" for k in range(1, 7)]
TWO_LAYERS = {"tissue.layers": [{"start_mm": 0.0, "stiffness_kPa": 21.59}, {"start_mm": 50.0, "stiffness_kPa": 13.36}],
               "tissue.tip_force_N": 0.33}


@pytest.mark.parametrize("rule", ["tip_relaxation", "tip_position", "tip_heading"])
@pytest.mark.parametrize("name", TEMPLATE + ["ch6/scenario4+two-layer"])
def test_template_bench_matches_the_fe_beam_fed_the_applied_loads(name, rule):
    base, _, variant = name.partition("+")
    overrides = {"tissue.path_rule": rule}
    if rule == "tip_position":  # the thesis's physics with its identified bevel forces (Table 6.1)
        overrides["tissue.tip_force_N"] = load_scenario(base).tissue.models_tip_force_N
    if variant:
        overrides.update(TWO_LAYERS)
    record = simulate(base, overrides)
    assert gate_error_mm(record) <= 0.1


def test_large_deflection_difference_is_geometric():
    """Beyond small deflections the testbed (a geometrically exact rod) leaves the linear FE beam,
    quadratically in the load: the relative difference falls 100-fold with a tenth of the loads."""
    relative = []
    for tip_force in (0.33, 0.033):
        record = simulate("ch6/scenario5", {"tissue.path_rule": "tip_position", "tissue.tip_force_N": tip_force})
        fe_depth, fe_tip = fe_reference(record)
        sim_tip = np.interp(fe_depth[-1], record["depth_mm"], record["tip_y_mm"])
        relative.append(abs(sim_tip / fe_tip[-1] - 1.0))
    assert 0.003 < relative[0] < 0.03
    assert relative[1] < relative[0] / 30


@pytest.mark.parametrize("loads", ["cutting offset", "tip force"])
@pytest.mark.parametrize("name", ["ch3/sec322-tissue1-20mm_s", "ch4/sec42-tissue1"])
def test_base_clamped_bench_matches_the_fe_beam_within_one_percent(name, loads):
    """With a tenth of the identified cutting offset (or a tip force instead), so that the tip
    stays within small-deflection theory (at the full offset the 190 mm needle reaches 30 mm, where
    the linear beam is 12 % off the geometrically exact rod)."""
    tissue = load_scenario(name).tissue
    if loads == "cutting offset":
        overrides = {"tissue.cutting_offset_mm": tissue.cutting_offset_mm / 10}
    else:
        overrides = {"tissue.cutting_offset_mm": 0.0, "tissue.tip_force_N": 0.05}
    record = simulate(name, overrides)
    fe_depth, fe_tip = fe_reference(record)
    depth = np.arange(20.0, math.floor(fe_depth[-1]) + 1e-9, 1.0)
    sim = np.interp(depth, record["depth_mm"], record["tip_y_mm"])
    fe = np.interp(depth, fe_depth, fe_tip)
    assert np.max(np.abs(sim - fe)) <= 0.01 * np.max(np.abs(fe))


# --------------------------------------------------------------------------- convergence

BENCHES = {
    "template, no guide force": ("ch6/scenario1", {}),
    "template, guide force": ("ch6/scenario2", {}),
    "template, rotation": ("ch6/scenario3", {}),
    "template, two layers": ("ch6/scenario5", {}),
    "base-clamped": ("ch3/sec322-tissue1-20mm_s", {}),
}
KNOBS = {
    "2x segments": lambda scenario: {"n_segments": 2 * scenario.sim.n_segments},
    "dt / 2": lambda scenario: {"timestep_s": scenario.sim.timestep_s / 2},
}


def thesis_depth_tips(record: dict) -> np.ndarray:
    final = record["scenario"].insertion.depth_mm
    depths = [d for d in (30.0, 60.0, 90.0, 120.0, 140.0) if d <= final]
    return np.interp(depths, record["depth_mm"], record["tip_y_mm"])


@pytest.fixture(scope="module")
def default_runs():
    return {bench: simulate(name, overrides) for bench, (name, overrides) in BENCHES.items()}


def _limit(record: dict, tips: np.ndarray) -> np.ndarray:
    """0.05 mm on the template, 1 % of the tip on the base-clamped bench (the issue's targets)."""
    if record["scenario"].setup.kind == "template":
        return np.full(tips.shape, 0.05)
    return 0.01 * np.abs(tips)


@pytest.mark.parametrize("knob", sorted(KNOBS))
@pytest.mark.parametrize("bench", sorted(BENCHES))
def test_refining_the_discretisation_moves_the_tip_little(default_runs, bench, knob):
    name, overrides = BENCHES[bench]
    default = default_runs[bench]
    refined = simulate(name, overrides, **KNOBS[knob](default["scenario"]))
    base_tips, refined_tips = thesis_depth_tips(default), thesis_depth_tips(refined)
    assert np.all(np.abs(refined_tips - base_tips) <= _limit(default, base_tips))


SOLVER_KNOBS = {
    "real needle mass": {"mass_scale": 1.0},
    "solver tolerance 1e-6": {"solver_tolerance": 1e-6},
}
"""Choices made for speed (needlesim.scene.NEEDLE_MASS_SCALE on the template bench, the tolerance in
sim/testbed.xml): undoing them must change the tip five times less than the discretisation targets
allow (measured: real mass 1.4e-4 mm on the template benches; tolerance 3e-5 mm)."""


@pytest.mark.parametrize("knob", sorted(SOLVER_KNOBS))
@pytest.mark.parametrize("bench", sorted(BENCHES))
def test_the_speed_settings_do_not_move_the_tip(default_runs, bench, knob):
    name, overrides = BENCHES[bench]
    default = default_runs[bench]
    exact = simulate(name, overrides, **SOLVER_KNOBS[knob])
    base_tips = thesis_depth_tips(default)
    assert np.all(np.abs(thesis_depth_tips(exact) - base_tips) <= _limit(default, base_tips) / 5)


def test_only_the_template_bench_scales_the_needle_mass():
    """The base-clamped entry is a transient whose size depends on the needle's inertia
    (needlesim.scene.NEEDLE_MASS_SCALE): that bench keeps the real mass."""
    real = {kind: Bench(load_scenario(name), ultrasound=False, mass_scale=1.0, seed=0).scene.geometry.mass_kg
            for kind, name in (("template", "ch6/scenario1"), ("base_clamped", "ch3/sec322-tissue1-20mm_s"))}
    assert Bench(load_scenario("ch3/sec322-tissue1-20mm_s"), ultrasound=False, seed=0).scene.geometry.mass_kg == \
        pytest.approx(real["base_clamped"], rel=1e-12)
    assert Bench(load_scenario("ch6/scenario1"), ultrasound=False, seed=0).scene.geometry.mass_kg == \
        pytest.approx(10.0 * real["template"], rel=1e-12)


@pytest.mark.parametrize("bench", sorted(BENCHES))
def test_halving_the_cut_path_resolution_moves_the_tip_little(default_runs, bench, monkeypatch):
    name, overrides = BENCHES[bench]
    monkeypatch.setattr(testbed_module, "PATH_RESOLUTION_MM", testbed_module.PATH_RESOLUTION_MM / 2)
    refined = simulate(name, overrides)
    base_tips = thesis_depth_tips(default_runs[bench])
    assert np.all(np.abs(thesis_depth_tips(refined) - base_tips) <= _limit(default_runs[bench], base_tips))


# ------------------------------------------------- every bundled scenario: length, sawtooth, warnings

@pytest.fixture(scope="module")
def bundled_runs():
    names = sorted(name for name in bundled_scenarios() if not is_sweep_file(name))
    return {name: simulate(name) for name in names}


def sawtooth_mm(record: dict) -> float:
    """Largest |tip - its one-segment moving average| beyond the first 20 mm of new depth and away
    from switches (where the trajectory has a genuine kink)."""
    depth, tip = record["depth_mm"], record["tip_y_mm"]
    grid = np.arange(depth[0], depth[-1], 0.05)
    if grid.size < 10:
        return 0.0
    tip = np.interp(grid, depth, tip)
    width = max(1, int(round(record["segment_mm"] / 0.05)))
    average = np.convolve(tip, np.ones(width) / width, mode="same")
    scenario = record["scenario"]
    keep = (grid >= scenario.insertion.pre_insertion_mm + 20.0) & (grid <= grid[-1] - record["segment_mm"])
    for switch in switch_depths(scenario):
        keep &= np.abs(grid - switch) > record["segment_mm"] + SWITCH_MARGIN_MM
    return float(np.max(np.abs(tip - average)[keep])) if keep.any() else 0.0


def test_rod_stays_inextensible_in_every_bundled_scenario(bundled_runs):
    strain = {name: record["strain"] for name, record in bundled_runs.items()}
    assert max(strain.values()) <= 5e-4, strain


def test_no_segment_sawtooth_in_any_bundled_scenario(bundled_runs):
    saw = {name: sawtooth_mm(record) for name, record in bundled_runs.items()}
    assert max(saw.values()) <= 0.02, saw


def test_no_mujoco_warning_in_any_bundled_scenario(bundled_runs):
    assert {name: record["warnings"] for name, record in bundled_runs.items() if record["warnings"]} == {}


def test_chapter_3_benches_reach_the_table_3_1_mean_deflections(bundled_runs):
    """The calibrated Section 3.2.2 tissues (scenario [tissue] comments) on the testbed: the
    unsteered tip at 60 and 120 mm within 20 % of the Table 3.1 mean deflections (published; the
    identification fits them within 8 %)."""
    checked = 0
    for name, record in bundled_runs.items():
        published = record["scenario"].published.get("tip_mm_at")
        if not name.startswith("ch3/") or published is None:
            continue
        for depth, value in published.items():
            tip = np.interp(float(depth), record["depth_mm"], record["tip_y_mm"])
            assert tip == pytest.approx(value, rel=0.20), (name, depth, tip, value)
        checked += 1
    assert checked == 4


def test_base_clamped_tip_stays_near_the_axis_over_the_first_20_mm(bundled_runs):
    """A bevel-tip needle entering perpendicularly (Chapter 2) stays within 2 mm of the axis over the
    first 20 mm on every bundled base-clamped scenario (the tip-force physics before threw it 7.5 to
    9.5 mm off). benchmarks/identify_physics.py imposes 1.9 mm on its energy-model fits; this checks
    the testbed, the independent implementation."""
    checked = 0
    for name, record in bundled_runs.items():
        if record["scenario"].setup.kind != "base_clamped":
            continue
        early = record["depth_mm"] <= 20.0
        assert np.abs(record["tip_y_mm"][early]).max() <= 2.0, name
        checked += 1
    assert checked == 9
