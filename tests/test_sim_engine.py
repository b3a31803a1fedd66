"""The sim engine: the MuJoCo testbed with the thesis's models in lockstep, fed by its sensors.

References: the testbed (an independent numerical solution of the needle in the spring bed, a
MuJoCo discrete elastic rod) is the ground truth each lockstep model is judged against; the
accuracy targets are the thesis's own: Table 6.2 (the Chapter 6 model within about 0.5 mm of the
measured tip over most of the insertion) and Table 3.4 (Model 5 below 1 mm MAE, Model 5 better
than 4 better than 3).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import needlesim
from needlesim.experiments.sim_bench import run_sampled, trial_scenarios, varied_scenario
from needlesim.runner import write_run
from needlesim.scenario import ScenarioError, load_scenario

FINE = {"n_segments": 80}
"""Scenario 3's needle turns 180 degrees; 40 segments leave a segment-periodic ripple of about
0.3 mm in the rotated needle's tip (see the report), 80 segments bound it to about 0.1 mm."""

COARSE = {"n_segments": 20}


@pytest.mark.parametrize("name", ["ch6/scenario1", "ch6/scenario3"])
def test_energy_model_follows_the_simulated_tip_over_the_whole_insertion(name):
    """Table 6.1 scenarios 1 and 3: the Chapter 6 model, stepped with the measured guide force,
    stays within 0.5 mm of the testbed's tip from the pre-insertion to 140 mm."""
    result = needlesim.run(name, engine="sim", testbed_options=FINE)
    tip = np.asarray(result.series["tip_mm"])
    model = np.asarray(result.series["model_tip_mm"])
    assert np.max(np.abs(tip)) > 2.5  # a real deflection, not a trivially straight needle
    assert np.max(np.abs(model - tip)) < 0.5
    assert result.metrics["model_max_error_mm"] == pytest.approx(np.max(np.abs(model - tip)))
    assert set(result.metrics["model_error_mm_at"]) == {"30", "60", "90", "120", "140"}
    # the published Table 6.2 errors are compared under the same key
    assert {row["quantity"] for row in result.comparison} >= {"model_error_mm_at.140"}


def test_scenario_3_guide_force_is_the_measured_one():
    """The guide tracks -2.5 N from 20 to 100 mm (force mode, PID in the testbed) and the series
    holds the measured force; the bevel turns at 100 mm."""
    result = needlesim.run("ch6/scenario3", engine="sim", testbed_options=COARSE)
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
    result = needlesim.run("ch3/sec333-tissue1", engine="sim")
    mae = result.metrics["estimate_mae_mm"]
    assert mae["model5"] < 1.0
    assert mae["model5"] < mae["model4"] < mae["model3"]
    quiet = needlesim.run("ch3/sec333-tissue1", engine="sim",
                          overrides={"sensors.force_noise_N": 0.0, "sensors.moment_noise_Nm": 0.0})
    assert quiet.metrics["estimate_mae_mm"]["model5"] < 0.6 * mae["model5"]
    estimate = np.asarray(result.series["model5_estimate_tip_mm"])
    assert not np.allclose(estimate, result.series["tip_mm"], atol=1e-3)


def test_repeated_runs_report_mean_and_std_and_write_result_json(tmp_path):
    result = needlesim.run("ch6/scenario1", engine="sim", runs=2, seed=3, testbed_options=COARSE)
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
    with pytest.raises(ScenarioError, match="no sim-engine runner.*available: estimation, insertion"):
        needlesim.run("ch6/control1", engine="sim")
    with pytest.raises(ScenarioError, match="^runs"):
        needlesim.run("ch6/scenario1", engine="sim", runs=0)
    with pytest.raises(ScenarioError, match="engine 'sim'"):
        needlesim.run("ch6/scenario1", engine="model", runs=2)
    with pytest.raises(ValueError, match="^runs"):
        trial_scenarios(load_scenario("ch6/scenario1"), 0, 0)


def test_invalid_sample_depths_name_the_argument():
    from needlesim.testbed import Testbed

    testbed = Testbed(load_scenario("ch6/scenario1"), **COARSE)
    with pytest.raises(ValueError, match="^depth_mm"):
        run_sampled(testbed, [10.0, 9.0])
    with pytest.raises(ValueError, match="^depth_mm"):
        run_sampled(testbed, [np.nan])
