"""Scenario runner on the model engine: result layout, files, and the thesis figures it reproduces."""

import json

import numpy as np
import pytest

import needlesim
from needlesim.experiments import EXPERIMENTS
from needlesim.runner import write_run
from needlesim.scenario import ScenarioError, bundled_scenarios, load_scenario
from needlesim.sweep import is_sweep_file, load_sweep, run_sweep
from thesis_physics import THESIS_PHYSICS  # see tests/thesis_physics.py

# The thesis's tissue physics (conventions): the model engine reproduces the thesis's published
# numbers with it; the scenarios' default (``tip_heading``, bevel ramp) is other physics.

RUNNABLE = [n for n in bundled_scenarios()
            if not is_sweep_file(n) and load_scenario(n).experiment in EXPERIMENTS]


@pytest.mark.parametrize("name", RUNNABLE)
def test_every_runnable_scenario_gives_a_complete_result(name):
    result = needlesim.run(name, engine="model")
    lengths = {len(result.series[k]) for k in ("depth_mm", "tip_mm", "lateral_force_N", "bevel_sign")}
    assert len(lengths) == 1
    assert len(result.final_shape["z_mm"]) == len(result.final_shape["u_mm"]) > 1
    for key in ("tip_final_mm", "max_abs_shape_mm", "area_mm2"):
        assert np.isfinite(result.metrics[key])
    assert result.comparison or name.startswith("beyond/"), "each thesis scenario lists published numbers"


MODEL_ENGINE_BENCHES = ("ch6/scenario1", "ch6/scenario2", "ch6/scenario3", "ch6/scenario5",
                        "ch3/sec322-tissue1-20mm_s")
"""Every bench kind (template without and with guide force, with a rotation, with two layers;
base-clamped), as in the sim engine's gate (tests/test_testbed_physics.py)."""


@pytest.mark.parametrize("name", MODEL_ENGINE_BENCHES)
def test_the_model_engine_converges_in_its_step(name):
    """Half of ``model.max_step_mm`` moves the tip at the thesis depths by at most 0.05 mm on the
    template benches and 1 % on the base-clamped bench (the ground-truth issue's targets;
    measured 0.013 mm at most, scenario 2; the convergence tables of docs/testbed.md)."""
    scenario = load_scenario(name)
    depths = [d for d in (30.0, 60.0, 90.0, 120.0, 140.0) if d <= scenario.insertion.depth_mm]

    def tips(max_step_mm):
        result = needlesim.run(load_scenario(name, {"model.max_step_mm": max_step_mm}), engine="model")
        return np.interp(depths, result.series["depth_mm"], result.series["tip_mm"])

    default, refined = tips(scenario.model.max_step_mm), tips(scenario.model.max_step_mm / 2)
    limit = 0.05 if scenario.setup.kind == "template" else 0.01 * np.abs(default)
    assert np.all(np.abs(refined - default) <= limit)


def test_result_directory_holds_json_and_figure(tmp_path):
    scenario = load_scenario("ch6/scenario3")
    result = needlesim.run(scenario)
    out = write_run(result, tmp_path / "run", scenario.published)
    data = json.loads((out / "result.json").read_text())
    assert data["scenario"] == "ch6/scenario3" and data["engine"] == "model"
    assert data["series"]["tip_mm"] == pytest.approx(list(result.series["tip_mm"]))
    assert (out / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "no staging directory left behind"


def test_area_metric_matches_trapezoid_of_final_shape():
    result = needlesim.run("ch6/scenario1")
    z, u = np.array(result.final_shape["z_mm"]), np.array(result.final_shape["u_mm"])
    inside = z >= 36.0
    assert result.metrics["area_mm2"] == pytest.approx(np.trapezoid(np.abs(u[inside]), z[inside]))
    assert result.metrics["tip_final_mm"] == pytest.approx(result.series["tip_mm"][-1], abs=1e-9)




def test_sensitivity_sweep_reproduces_fig_6_7b():
    """Section 6.5: about 90 % reduction for -3.5 N from 10 mm, about 40 % for -1.5 N, none from 60 mm
    on the thesis's physics; on the default physics (tip_relaxation) at least 75 % for -3.5 N from
    10 mm (measured 79.0 %), 25-45 % for -1.5 N (33.9 %), little from 60 mm (-2.2 to -5.1 %)."""
    thesis = {**THESIS_PHYSICS, "tissue.tip_force_N": 0.29}

    def reduction_pct(force_N, start_mm, physics):
        lateral = [{"start_mm": start_mm, "end_mm": 140.0, "force_N": force_N}]
        steered = needlesim.run("ch6/scenario1", "model", {**physics, "steering.lateral": lateral})
        unsteered = needlesim.run("ch6/scenario1", "model", physics)
        return 100.0 * (1.0 - steered.metrics["tip_final_mm"] / unsteered.metrics["tip_final_mm"])

    assert reduction_pct(-3.5, 10.0, thesis) == pytest.approx(90.0, abs=5.0)
    assert reduction_pct(-1.5, 10.0, thesis) == pytest.approx(40.0, abs=5.0)
    default = {row["label"]: row["reduction_pct"] for row in run_sweep(load_sweep("ch6/sensitivity"), workers=1).rows}
    assert default["force_N=-3.5, start_mm=10"] >= 75.0
    assert 25.0 <= default["force_N=-1.5, start_mm=10"] <= 45.0
    for force in (-1.5, -2.5, -3.5):
        assert abs(default[f"force_N={force:g}, start_mm=60"]) < 10.0
        assert abs(reduction_pct(force, 60.0, thesis)) < 5.0


def test_control_scenarios_reproduce_section_6_4_rotation_counts():
    """Section 6.4's counts, under the thesis's physics."""
    assert needlesim.run("ch6/control2", overrides=THESIS_PHYSICS).metrics["rotations"] == 4
    assert needlesim.run("ch6/control4", overrides=THESIS_PHYSICS).metrics["rotations"] == 3
    assert needlesim.run("ch6/control3", overrides=THESIS_PHYSICS).metrics["peak_abs_force_N"] == pytest.approx(10.0)


def test_every_experiment_kind_runs_on_both_engines_and_unknown_engines_are_errors():
    import inspect

    from needlesim.scenario import OPTIONS

    assert set(EXPERIMENTS) == set(OPTIONS) - {"sensitivity"}   # each kind one procedure (a sweep runs them)
    for kind, function in EXPERIMENTS.items():
        assert list(inspect.signature(function).parameters)[:2] == ["scenario", "engine"], kind
    with pytest.raises(ScenarioError, match="engine must be one of"):
        needlesim.run("ch6/scenario1", engine="fast")


def test_chapter_3_estimators_rank_as_in_table_3_4():
    """Section 3.3.3: Model 5 tracks the tip best, Model 3 worst; Model 5 stays below 1 mm MAE
    (the thesis's physics, as Table 3.4's insertions)."""
    mae = needlesim.run("ch3/sec333-tissue1", overrides={**THESIS_PHYSICS, "tissue.tip_force_N": 0.42}).metrics["estimate_mae_mm"]
    assert mae["model5"] < mae["model4"] < mae["model3"]
    assert mae["model5"] < 1.0


def test_chapter_4_bicycle_fit_and_rotation():
    """The fitted bicycle follows the unrotated insertion, and the chosen rotation depth is the
    candidate on the grid that brings the bicycle prediction closest to the target. The bounds
    were measured under the thesis's physics, which the test keeps (with the default tip_heading
    physics the fit's rms is 0.75 mm)."""
    from needlesim.models.bicycle import tip_trajectory

    # the thesis's physics with a 10 kPa bed and the tip force chosen for it (9.4 mm at 107 mm; the scenario's
    # stiffness and cutting offset are identified for the default physics)
    # noise off: the fit is judged, not the base sensor's noise (with it the rms is 0.51 mm)
    result = needlesim.run("ch4/sec42-tissue1", overrides={**THESIS_PHYSICS, "tissue.tip_force_N": 0.154,
                                                           "tissue.layers": [{"start_mm": 0.0, "stiffness_kPa": 10.0}],
                                                           "sensors.force_noise_N": 0.0, "sensors.moment_noise_Nm": 0.0})
    metrics = result.metrics
    assert metrics["bicycle"]["fit_rms_mm"] < 0.2
    assert metrics["prediction_mae_mm"]["before_rotation"] < 0.5
    b = metrics["bicycle"]
    offsets = [abs(tip_trajectory(160.0, b["l_mm"], b["phi_rad"], b["theta0_rad"], rotations_mm=(d,)))
               for d in np.arange(0.0, 161.0, 2.0)]
    assert metrics["rotation_depth_mm"] == pytest.approx(2.0 * int(np.argmin(offsets)))
    bevel = np.asarray(result.series["bevel_sign"])
    depth = np.asarray(result.series["depth_mm"])
    # the stage's encoder, averaged over each 1 mm step: +1 before the rotation, -1 from the first step
    # after the servo's turn (1.25 mm at 720 deg/s)
    assert np.all(bevel[depth < metrics["rotation_depth_mm"]] == 1.0)
    np.testing.assert_allclose(bevel[depth >= metrics["rotation_depth_mm"] + 3.0], -1.0, atol=1e-12)


def test_the_thesis_models_use_their_own_bevel_force():
    """tissue.model_tip_force_N (0: the bench's tip_force_N) is what the planner and the lockstep
    models assume; the bench keeps tissue.tip_force_N."""
    from needlesim.experiments.planned import plan_for

    scenario = load_scenario("ch7/steering")
    assert scenario.tissue.models_tip_force_N == 0.25 != scenario.tissue.tip_force_N
    same_force = load_scenario("ch7/steering", {"tissue.tip_force_N": 0.25, "tissue.model_tip_force_N": 0.0})
    assert same_force.tissue.models_tip_force_N == 0.25
    plan, reference = plan_for(scenario), plan_for(same_force)
    assert plan.tip_force_N == reference.tip_force_N == 0.25
    assert plan.lateral_force_N == reference.lateral_force_N and plan.start_depth_mm == reference.start_depth_mm


def test_repeated_trials_run_on_the_model_engine_too():
    """``runs`` trials (seeded noise, tissue drawn around the scenario's) on the model engine, as on
    the sim: mean metrics, their standard deviation and each trial's tissue."""
    result = needlesim.run("ch6/scenario1", runs=3, seed=4, overrides={"insertion.depth_mm": 40.0})
    metrics = result.metrics
    assert metrics["runs"] == 3 and len(metrics["trial_tissue"]) == 3
    assert [trial["seed"] for trial in metrics["trial_tissue"]] == [4, 5, 6]
    assert metrics["std"]["tip_final_mm"] > 0.0
    single = needlesim.run("ch6/scenario1", seed=4, overrides={"insertion.depth_mm": 40.0})
    assert single.metrics["tip_final_mm"] != metrics["tip_final_mm"]   # the nominal tissue, not a trial's


def test_runs_in_two_threads_collect_their_own_benches():
    """The benches a run watches for MuJoCo warnings are per thread: two runs at once in one
    process never count each other's warnings."""
    import threading

    from needlesim.experiments.bench_run import make_bench, watch_benches

    scenario = load_scenario("ch6/scenario1", {"insertion.depth_mm": 20.0})
    both_open, seen = threading.Barrier(2), {}

    def run(name):
        with watch_benches() as benches:
            both_open.wait()
            make_bench(scenario, "model", seed=0)
            both_open.wait()
            seen[name] = list(benches)

    threads = [threading.Thread(target=run, args=(name,)) for name in "ab"]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert len(seen["a"]) == len(seen["b"]) == 1 and seen["a"][0] is not seen["b"][0]
