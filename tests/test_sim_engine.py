"""The sim engine: the MuJoCo testbed with the thesis's models in lockstep, fed by its sensors.

References: the testbed (an independent numerical solution of the needle in the spring bed, a
MuJoCo discrete elastic rod) is the ground truth each lockstep model is judged against; the
accuracy targets are the thesis's own: Table 6.2 (the Chapter 6 model within about 0.5 mm of the
measured tip over most of the insertion) and Table 3.4 (Model 5 below 1 mm MAE, Model 5 better
than 4 better than 3).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import needlesim
from needlesim.experiments.bench_run import run_sampled, trial_scenarios, varied_scenario
from needlesim.runner import write_run
from needlesim.scenario import ScenarioError, load_scenario
from thesis_physics import THESIS_PHYSICS  # see tests/thesis_physics.py

# The thesis's own tissue physics (conventions): the tests below that check the lockstep machinery
# against the thesis's accuracy targets run the testbed on it, so that model and testbed share the
# physics and the difference is numerics and sensing. With the default physics (tip_heading) the
# same differences are model errors; the report and the scenarios'
# notes measure those.


THESIS_TIP_FORCE_N = {"ch6/scenario1": 0.29, "ch6/scenario3": 0.29, "ch8/identification-30mm": 0.29,
                      "ch8/prediction-50mm": 0.25, "ch7/steering": 0.25}
"""The thesis's own bevel forces (each scenario file names it; the files' tip_force_N is calibrated for
the default physics)."""


def thesis(name: str) -> dict:
    """Overrides that run ``name`` on the thesis's physics with the thesis's bevel force."""
    return {**THESIS_PHYSICS, "tissue.tip_force_N": THESIS_TIP_FORCE_N[name]} if name in THESIS_TIP_FORCE_N \
        else THESIS_PHYSICS


FINE = {"n_segments": 80}
"""Scenario 3's needle turns 180 degrees; 40 segments leave a segment-periodic ripple of about
0.3 mm in the rotated needle's tip (see the report), 80 segments bound it to about 0.1 mm."""

COARSE = {"n_segments": 20}

THESIS_TISSUE_1 = {**THESIS_PHYSICS, "tissue.tip_force_N": 0.42}
"""Section 3.3.3 Tissue 1 on the thesis's physics, with the tip force chosen there for its ~14 mm."""

THESIS_TISSUE_4 = {**THESIS_PHYSICS, "tissue.tip_force_N": 0.154,
                   "tissue.layers": [{"start_mm": 0.0, "stiffness_kPa": 10.0}]}
"""Section 4.2 Tissue 1 on the thesis's physics, with the stiffness assumed and the tip force chosen there for its
~9.4 mm at 107 mm (the file's stiffness is identified for the default physics)."""


@pytest.mark.parametrize("name", ["ch6/scenario1", "ch6/scenario3"])
def test_energy_model_follows_the_simulated_tip_over_the_whole_insertion(name):
    """Table 6.1 scenarios 1 and 3: the Chapter 6 model, stepped with the measured guide force,
    stays within 0.5 mm of the testbed's tip from the pre-insertion to 140 mm, away from the single
    1 mm step at each switch (scenario 3 at 20 and 100 mm: the model's step jumps the load, the
    testbed's guide and rotation servo take a few tenths of a second)."""
    result = needlesim.run(name, engine="sim", overrides=thesis(name), bench_options=FINE)
    tip = np.asarray(result.series["tip_mm"])
    model = np.asarray(result.series["model_tip_mm"])
    depth = np.asarray(result.series["depth_mm"])
    steady = np.ones(depth.shape, bool)
    for switch in (20.0, 100.0) if name.endswith("3") else ():
        steady &= ~((depth > switch) & (depth <= switch + 1.0 + 1e-9))
    assert np.max(np.abs(tip)) > 2.5  # a real deflection, not a trivially straight needle
    assert np.max(np.abs(model - tip)[steady]) < 0.5
    assert result.metrics["model_max_error_mm"] == pytest.approx(np.max(np.abs(model - tip)))
    assert set(result.metrics["model_error_mm_at"]) == {"30", "60", "90", "120", "140"}
    # the published Table 6.2 errors are compared under the same key
    assert {row["quantity"] for row in result.comparison} >= {"model_error_mm_at.140"}
    # Section 6.3.1: the tip force identified on the run's own ultrasound tip is the simulated one
    assert result.metrics["identified_tip_force_N"] == pytest.approx(0.29, rel=0.05)
    identified = np.asarray(result.series["model_identified_tip_mm"])
    assert np.max(np.abs(identified - tip)[steady]) < 0.5


def test_scenario_3_guide_force_is_the_measured_one():
    """The guide tracks -2.5 N from 20 to 100 mm (force mode, PID in the testbed) and the series
    holds the measured force; the bevel turns at 100 mm."""
    result = needlesim.run("ch6/scenario3", engine="sim", bench_options=COARSE)
    depth = np.asarray(result.series["depth_mm"])
    force = np.asarray(result.series["lateral_force_N"])
    sign = np.asarray(result.series["bevel_sign"])
    steady = (depth >= 30) & (depth < 100)
    assert np.mean(force[steady]) == pytest.approx(-2.5, abs=0.05)
    assert np.mean(np.abs(force[depth >= 110])) < 0.05 and np.max(np.abs(force[depth >= 110])) < 0.25
    assert np.all(sign[depth < 100] == pytest.approx(1.0)) and np.all(sign[depth >= 103] == pytest.approx(-1.0))


def test_model_5_tracks_the_tip_from_the_noisy_simulated_sensor():
    """Section 3.3.3 setup (Table 3.4): Model 5 on the filtered, noisy base sensor stays below 1 mm
    MAE up to 140 mm, and the models rank 5 < 4 < 3 as in the thesis; without sensor noise the
    estimates are better, so they are fed by the sensor chain, not by the ground truth."""
    result = needlesim.run("ch3/sec333-tissue1", engine="sim", overrides=THESIS_TISSUE_1)
    mae = result.metrics["estimate_mae_mm"]
    assert mae["model5"] < 1.0
    assert mae["model5"] < mae["model4"] < mae["model3"]
    quiet = needlesim.run("ch3/sec333-tissue1", engine="sim",
                          overrides={**THESIS_TISSUE_1, "sensors.force_noise_N": 0.0, "sensors.moment_noise_Nm": 0.0})
    assert quiet.metrics["estimate_mae_mm"]["model5"] < 0.7 * mae["model5"]  # measured 0.60
    estimate = np.asarray(result.series["model5_estimate_tip_mm"])
    assert not np.allclose(estimate, result.series["tip_mm"], atol=1e-3)


def test_repeated_runs_report_mean_and_std_and_write_result_json(tmp_path):
    result = needlesim.run("ch6/scenario1", engine="sim", runs=2, seed=3, bench_options=COARSE)
    assert result.metrics["runs"] == 2
    tissues = result.metrics["trial_tissue"]
    assert [t["seed"] for t in tissues] == [3, 4]
    assert tissues[0]["stiffness_kPa"] != tissues[1]["stiffness_kPa"]
    assert result.metrics["std"]["tip_final_mm"] > 0.0
    assert set(result.metrics["std"]["model_error_mm_at"]) == set(result.metrics["model_error_mm_at"])
    write_run(result, tmp_path / "out", load_scenario("ch6/scenario1").published)
    data = json.loads((tmp_path / "out" / "result.json").read_text())
    assert data["engine"] == "sim"
    series = data["series"]
    assert len(series["model_tip_mm"]) == len(series["tip_mm"]) == len(series["depth_mm"])


def test_tissue_variation_has_the_stated_spread():
    scenario = load_scenario("ch6/scenario1")
    rng = np.random.default_rng(0)
    draws = np.array([varied_scenario(scenario, rng).tissue.tip_force_N for _ in range(400)])
    assert np.std(draws) / scenario.tissue.tip_force_N == pytest.approx(0.1, abs=0.015)
    assert np.mean(draws) / scenario.tissue.tip_force_N == pytest.approx(1.0, abs=0.02)


def test_sim_engine_errors_are_clear():
    sweep_only = dataclasses.replace(load_scenario("ch6/scenario1"), experiment="sensitivity")
    with pytest.raises(ScenarioError, match="has no runner.*available: .*control.*estimation"):
        needlesim.run(sweep_only, engine="sim")
    with pytest.raises(ScenarioError, match="^runs"):
        needlesim.run("ch6/scenario1", engine="sim", runs=0)
    with pytest.raises(ValueError, match="^runs"):
        trial_scenarios(load_scenario("ch6/scenario1"), 0, 0)


def test_invalid_sample_depths_name_the_argument():
    from needlesim.testbed import Testbed

    testbed = Testbed(load_scenario("ch6/scenario1"), seed=0, **COARSE)
    with pytest.raises(ValueError, match="^depth_mm"):
        run_sampled(testbed, [10.0, 9.0])
    with pytest.raises(ValueError, match="^depth_mm"):
        run_sampled(testbed, [np.nan])


# ---------------------------------------------------------------- Chapter 8 on the sim engine

K_REF_SAMPLE_1_KPA = 16.23
"""Thesis Section 8.4.2: K_REF of tissue sample 1 (indentation), the scenario's stiffness."""


@pytest.mark.parametrize("engine", ["sim", "model"])
def test_stiffness_identified_on_the_bench_within_10_percent(engine):
    """Issue 5 CI check: K identified from the measured guide force, the guide stage and the
    detected ultrasound shape at d_K = 30 mm is within 10 % of the simulation's K with either shape
    model ("beam", the scenario's, and the thesis's polynomials; measured -6 % and -2 % on the
    testbed, -1 % and -6 % on the model bench; the thesis's own Table 8.1 gives 14.0 kPa against
    K_REF 16.23 at this depth). The same procedure on both engines (the model bench answers the
    guide at the held depth, :mod:`needlesim.model_bench`)."""
    result = needlesim.run("ch8/identification-30mm", engine=engine, overrides=thesis("ch8/identification-30mm"))
    metrics = result.metrics
    assert metrics["true_stiffness_kPa"] == K_REF_SAMPLE_1_KPA
    assert metrics["stiffness_kPa"] == pytest.approx(K_REF_SAMPLE_1_KPA, rel=0.10)
    assert metrics["stiffness_kPa"] == metrics["stiffness_kPa_by_shape_model"]["beam"]
    assert metrics["stiffness_kPa_by_shape_model"]["thesis"] == pytest.approx(K_REF_SAMPLE_1_KPA, rel=0.10)
    assert metrics["stiffness_kPa_by_shape_model"]["thesis"] != metrics["stiffness_kPa"]
    assert metrics["scan_samples"] >= 25  # one detected frame per mm of the 30 mm in tissue
    # the guide pushes along -x (perpendicular to the bevel plane): force and displacement agree
    assert metrics["guide_force_N"] < 0 and -1.2 < metrics["measured_guide_displacement_mm"] < -0.8
    # Table 8.1 is compared with ours from the thesis's own shape fit, like for like
    assert {row["quantity"] for row in result.comparison} == {"stiffness_kPa_by_shape_model.thesis"}


@pytest.mark.parametrize("engine", ["sim", "model"])
def test_prediction_on_the_bench_follows_the_true_tip(engine):
    """Table 8.2 setup (d_K = 30 mm, d_s = 50 mm): F_t identified on the ultrasound tip is within
    10 % of the simulation's, and the prediction beyond d_s stays within 0.5 mm (MAE) of the
    bench's true tip, whose deflection grows to several mm (model bench: F_t -3 %, MAE 0.13 mm)."""
    result = needlesim.run("ch8/prediction-50mm", engine=engine, overrides=thesis("ch8/prediction-50mm"),
                           bench_options={"n_segments": 40} if engine == "sim" else None)
    metrics = result.metrics
    assert metrics["tip_force_N"] == pytest.approx(metrics["true_tip_force_N"], rel=0.10)
    assert metrics["tip_mm_at"]["140"] > 5.0
    assert metrics["prediction_mae_mm"] < 0.5
    assert abs(metrics["predicted_tip_mm_at"]["140"] - metrics["tip_mm_at"]["140"]) < 1.0
    ultrasound = np.asarray(result.series["ultrasound_tip_mm"])
    assert not np.allclose(ultrasound, result.series["tip_mm"], atol=1e-3)  # a measurement, not the truth
    assert {"predicted_tip_mm_at.140", "tip_mm_at.140"} <= {row["quantity"] for row in result.comparison}


# ---------------------------------------------------------------- Section 6.4 on the sim engine

def test_control_closes_the_loop_on_the_simulated_ultrasound():
    """Table 6.3 control scenario 4 (bang-bang rotation and PI lateral force): on the testbed, fed
    by the detected ultrasound tip, three rotations bring the tip below 1 mm at 140 mm, as the
    thesis reports; the unsteered needle (control scenario 1) ends at more than 10 mm."""
    result = needlesim.run("ch6/control4", engine="sim", overrides=thesis("ch6/control4"))
    metrics = result.metrics
    assert metrics["rotations"] == 3  # Section 6.4: three rotations
    assert abs(metrics["tip_mm_at"]["140"]) < 1.0
    assert metrics["max_abs_tip_mm"] < 1.5
    assert 1.0 < metrics["peak_abs_force_N"] <= 10.0  # the PI acts, within the saturation
    ultrasound = np.asarray(result.series["ultrasound_tip_mm"])
    tip = np.asarray(result.series["tip_mm"])
    assert np.max(np.abs(ultrasound - tip)) < 0.3 and not np.allclose(ultrasound, tip, atol=1e-3)
    sign = np.asarray(result.series["bevel_sign"])
    assert sign[0] == pytest.approx(1.0) and sign[-1] < 0  # odd number of turns (the last still turning)
    unsteered = needlesim.run("ch6/control1", engine="sim", overrides=thesis("ch6/control1"), bench_options=COARSE)
    assert unsteered.metrics["rotations"] == 0 and unsteered.metrics["tip_mm_at"]["140"] > 10.0


# ---------------------------------------------------------------- Chapter 7 on the sim engine

def test_planned_steering_on_the_testbed_reduces_the_deflection():
    """Section 7.2: the plan flown on the testbed with the inverse model on the ultrasound tip
    reduces the final deflection against an unsteered run of the same tissue by about the thesis's
    80 % (here > 60 %) and tracks the plan within the thesis's 2 mm; the model plan and its
    safety criteria are used (the force is removed, at the latest beyond d_l2 = 100 mm)."""
    result = needlesim.run("ch7/steering", engine="sim", overrides=thesis("ch7/steering"))
    metrics = result.metrics
    assert metrics["unsteered_tip_final_mm"] > 8.0
    assert metrics["reduction_pct"] > 60.0
    tip = np.asarray(result.series["tip_mm"])
    assert metrics["reduction_pct"] == pytest.approx(100 * (1 - abs(tip[-1]) / metrics["unsteered_tip_final_mm"]))
    assert metrics["max_tracking_error_mm"] < 2.0
    assert metrics["force_removed_because"] in ("max_force", "max_force_change", "release_depth")
    assert metrics["force_removed_at_mm"] <= 101.0
    command = np.asarray(result.series["lateral_force_command_N"])
    depth = np.asarray(result.series["depth_mm"])
    assert np.all(command[depth >= metrics["force_removed_at_mm"]] == 0.0)
    assert np.max(np.abs(np.diff(command[depth < metrics["force_removed_at_mm"]]))) <= 4.0


# ---------------------------------------------------------------- Chapter 5 final shape by ultrasound

def test_scan_back_measures_the_final_shape_with_the_ultrasound():
    """Section 5.4.1: with ``sensors.probe_mode = "scan_back"`` the probe scans the held needle at
    15 mm/s; the detected shape (one frame per 0.75 mm at 20 Hz) follows the true shape within
    0.2 mm and gives the Table 5.2 metrics within 0.2 mm / 10 % of the true needle's."""
    result = needlesim.run("ch5/scenario1", engine="sim", bench_options=COARSE,
                           overrides={"sensors.probe_mode": "scan_back"})
    metrics = result.metrics
    scan = result.extra_series["ultrasound_scan"]
    z = np.asarray(scan["z_mm"])
    assert z.size > 140 / (15.0 / 20.0) * 0.9 and np.all(np.diff(z) > 0)
    assert z[0] == pytest.approx(50.0, abs=1.0) and z[-1] == pytest.approx(50.0 + 140.0 - 1.0, abs=1.0)  # the plane trails the tip by 1 mm
    assert metrics["ultrasound_shape_max_error_mm"] < 0.2
    shape = metrics["ultrasound_shape"]
    assert shape["max_abs_shape_mm"] == pytest.approx(metrics["max_abs_shape_mm"], abs=0.2)
    assert shape["area_mm2"] == pytest.approx(metrics["area_mm2"], rel=0.1)
    plain = needlesim.run("ch5/scenario1", engine="sim", bench_options=COARSE,
                          overrides={"sensors.probe_mode": "follow_tip"})
    assert "ultrasound_shape" not in plain.metrics


# ---------------------------------------------------------------- Chapter 4 on the sim engine

BICYCLE_TESTBED = {"n_segments": 160}
"""In the soft agar (10 kPa) the 190 mm free needle's tip follows each vertex entering the tissue:
a segment-periodic sawtooth of about 2.6 mm peak to peak at 40 segments, 1 mm at 80; 160 segments
leave about 0.1 mm (rms step-to-step), below the Model 3 estimate's noise (about 0.6 mm)."""


def test_bicycle_fit_and_rotation_on_the_testbed():
    """Section 4.2 (Tissue 1) on the testbed: the bicycle fitted to the Model 3 estimate from the
    noisy base sensor follows the smoothed estimate and the testbed's true path, both relative to
    the start (mean of the first 3 mm), within 0.5 mm rms (the thesis's fit stays within 1.5 mm of
    the measured tip, Section 4.2); the rotation depth is on the 2 mm grid of Algorithm 4.1; the
    rotated insertion's bevel (the rotation stage's encoder) turns there; the prediction before the
    rotation is within the thesis's Table 4.2 MAE (at most 1.01 mm)."""
    result = needlesim.run("ch4/sec42-tissue1", engine="sim", overrides=THESIS_TISSUE_4, bench_options=BICYCLE_TESTBED)
    metrics = result.metrics
    fit_run = {key: np.asarray(value) for key, value in result.extra_series["fit_run"].items()}
    depth, estimate, truth = fit_run["depth_mm"], fit_run["estimate_tip_mm"], fit_run["tip_mm"]
    first = depth <= depth[0] + 3.0
    assert np.count_nonzero(first) == 4
    b = metrics["bicycle"]
    # eq. 4.1 in closed form (one arc from depth 0 with heading theta0): sin(theta) = sin(theta0) + kappa z
    kappa, theta0 = b["kappa_per_mm"], b["theta0_rad"]
    path = (np.cos(theta0) - np.sqrt(1.0 - (np.sin(theta0) + kappa * depth) ** 2)) / kappa
    np.testing.assert_allclose(fit_run["bicycle_fit_tip_mm"] - np.mean(estimate[first]), path, atol=1e-9)
    assert np.sqrt(np.mean((fit_run["bicycle_fit_tip_mm"] - fit_run["smoothed_estimate_tip_mm"]) ** 2)) < 0.5
    assert np.sqrt(np.mean((path - (truth - np.mean(truth[first]))) ** 2)) < 0.5
    assert np.ptp(path) > 5.0  # a curving path, not a flat one
    assert not np.allclose(estimate, truth, atol=0.05)  # fed by the noisy sensor, not the truth
    rotation = metrics["rotation_depth_mm"]
    assert rotation % 2.0 == 0.0 and 20.0 <= rotation <= 140.0
    sign = np.asarray(result.series["bevel_sign"])
    rotated_depth = np.asarray(result.series["depth_mm"])
    assert np.all(sign[rotated_depth < rotation] == pytest.approx(1.0))
    assert sign[rotated_depth == rotation + 1.0][0] < 0.99
    assert np.all(sign[rotated_depth >= rotation + 10.0] < -0.95)
    assert metrics["prediction_mae_mm"]["before_rotation"] < 1.01
    assert metrics["physics_steps"] > 0


# ---------------------------------------------------------------- one procedure, two engines

ENGINE_AGREEMENT = {
    "ch6/scenario1": {"tip_final_mm": 0.2, "model_mae_mm": 0.05},            # 11.30 / 11.41 mm; 0.26 / 0.24
    "ch3/sec333-tissue1": {"tip_final_mm": 0.4},                             # 13.70 / 13.94 mm
    "ch6/control4": {"rotations": 0, "max_abs_tip_mm": 0.1},                 # 3 / 3; 1.10 / 1.11 mm
    "ch7/steering": {"reduction_pct": 2.0, "unsteered_tip_final_mm": 0.2},   # 19.73 / 19.73 %; 10.34 / 10.42 mm
    "ch8/identification-30mm": {"stiffness_kPa": 1.5},                       # 16.22 / 15.18 kPa
    "ch8/prediction-50mm": {"tip_force_N": 0.01, "prediction_mae_mm": 0.1},  # 0.263 / 0.262 N; 0.91 / 0.94 mm
    "ch4/sec42-tissue1": {"rotation_depth_mm": 4.0},                         # 64 / 64 mm
}
"""Per scenario, each metric's largest model-minus-sim difference (its unit; measured in the comments,
model / sim)."""


@pytest.mark.parametrize("name", sorted(ENGINE_AGREEMENT))
def test_the_model_engine_stands_in_for_the_testbed_on_every_experiment_kind(name):
    """Every experiment kind is one procedure on the bench interface: run on the energy-model bench and
    on the MuJoCo testbed (default settings, the same seed), its headline metrics agree within the
    engines' physics differences (the small-deflection model against the exact rod)."""
    model, sim = (needlesim.run(name, engine=engine).metrics for engine in ("model", "sim"))
    for key, tolerance in ENGINE_AGREEMENT[name].items():
        assert abs(model[key] - sim[key]) <= tolerance, (key, model[key], sim[key])
