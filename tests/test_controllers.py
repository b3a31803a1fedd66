"""Baseline controllers on the steering env (needlesim.controllers) and the evaluation loop.

References: the open-loop Section 6.4 simulation ``needlesim.models.control.simulate_control`` (the
env's bang-bang + PI must reproduce its rotation count within +-1) and the thesis's published
numbers (Section 6.4: 4 rotations with rotation only, 3 with both inputs; Section 7.2: about 80 %
deflection reduction with the planned lateral force). The MPC bound was set after measuring: on
seeds 0..3 (randomized, noisy) it ends within 0.9 mm with 2 rotations each, against 2 to 5 for
the bang-bang baseline.
"""

from __future__ import annotations

import re

import gymnasium
import numpy as np
import pytest

import needlesim.envs  # noqa: F401
from needlesim import load_scenario
from needlesim.controllers import DEFAULT_ENV, BangBangPI, ModelPredictive, make_controller
from needlesim.envs.needle_steering import DEFAULT_SCENARIO
from needlesim.evaluate import METRICS, evaluate, run_episode
from needlesim.parallel import RAY_MISSING
from needlesim.experiments.common import layers_of
from needlesim.models.control import SCENARIOS, simulate_control
from outside_policy import pythonpath_with, write_policy_module  # see tests/outside_policy.py
from controller_episodes import episode  # see tests/controller_episodes.py
from thesis_physics import THESIS_PHYSICS  # see tests/thesis_physics.py

# The thesis's tissue physics (conventions), which the controllers' internal models assume: the
# tests of published Section 6.4 / 7.2 figures and of the MPC bound (measured with a matched model)
# run the model engine with it. With the default tip_heading physics the planned pulse removes 36 %
# of the deflection and the MPC ends up to 3.4 mm off the line (seeds 0 to 3): model mismatch.



@pytest.mark.parametrize("env_id, scenario, table_row, thesis_rotations", [
    ("needlesim/NeedleSteeringRotation-v0", "ch6/control2", 2, 4),
    ("needlesim/NeedleSteering-v0", "ch6/control4", 4, 3),
])
def test_bang_bang_pi_reproduces_section_6_4(env_id, scenario, table_row, thesis_rotations):
    s = load_scenario(scenario, THESIS_PHYSICS)
    env = gymnasium.make(env_id, engine="model", scenario=s, sensor_noise=False).unwrapped
    final, _, _ = episode(env, BangBangPI())
    reference = simulate_control(
        s.setup.template_to_tissue_mm, s.setup.guide_mm, layers_of(s), s.tissue.tip_force_N,
        depth_mm=s.insertion.depth_mm, speed_mm_s=s.insertion.speed_mm_s,
        pre_insertion_mm=s.insertion.pre_insertion_mm,
        rotation_ramp_s=s.steering.rotation_ramp_mm / s.insertion.speed_mm_s, **SCENARIOS[table_row])
    assert abs(final["rotations"] - reference.rotations) <= 1
    assert abs(final["rotations"] - thesis_rotations) <= 1
    if table_row == 4:
        assert abs(final["tip_final_mm"]) < 1.0 and final["peak_abs_force_N"] < 10.0


def test_controllers_use_observations_only():
    env = gymnasium.make("needlesim/NeedleSteering-v0", engine="model", randomize=True).unwrapped
    for name in ("bangbang", "mpc"):
        _, with_truth, _ = episode(env, make_controller(name), seed=2)
        _, without, _ = episode(env, make_controller(name), seed=2, hide_truth=True)
        assert np.array_equal(with_truth, without)


@pytest.mark.parametrize("name", ["bangbang", "mpc", "planned"])
def test_controllers_act_alike_in_either_units_convention(name):
    # reference: the physical convention (N and 0..1 actions, mm/s/N observations), in which the
    # controllers compute; normalized envs must get the same commands through the published scales
    env_id = DEFAULT_ENV[name]
    runs = {}
    for units in ("physical", "normalized"):
        env = gymnasium.make(env_id, engine="model", randomize=True, action_units=units,
                             observation_units=units).unwrapped
        final, actions, _ = episode(env, make_controller(name), seed=1)
        runs[units] = final, env.action_offset + env.action_scale * actions
    (final_p, physical), (final_n, converted) = runs["physical"], runs["normalized"]
    assert final_n["rotations"] == final_p["rotations"]
    assert final_n["tip_final_mm"] == pytest.approx(final_p["tip_final_mm"], abs=1e-6)
    np.testing.assert_allclose(converted, physical, atol=1e-5)
    assert np.abs(physical[:, 0]).max() > 1.0                # the force row is exercised


def test_planned_trajectory_reduces_the_deflection_as_in_section_7_2():
    env = gymnasium.make("needlesim/NeedleSteeringLateral-v0", engine="model",
                         scenario=load_scenario("ch6/scenario1", {**THESIS_PHYSICS, "tissue.tip_force_N": 0.29}), sensor_noise=False).unwrapped
    steered, actions, _ = episode(env, make_controller("planned"))
    free, _, _ = episode(env, make_controller("none"))
    reduction = 1.0 - abs(steered["tip_final_mm"]) / abs(free["tip_final_mm"])
    assert reduction > 0.7                       # thesis Section 7.2: about 80 %
    force_N = env.action_offset[0] + env.action_scale[0] * actions[:, 0]     # normalized actions
    # a pulse toward -y; the plan tracker's feedback on the ultrasound tip (read 1 mm behind the
    # tip) trims it by a few millinewtons before the pulse starts
    assert force_N.max() < 0.02 and force_N.min() < -1.0 and steered["rotations"] == 0


def test_mpc_reaches_the_threshold_with_no_more_rotations_than_bang_bang():
    env = gymnasium.make("needlesim/NeedleSteering-v0", engine="model", randomize=True,
                         scenario=load_scenario(DEFAULT_SCENARIO, THESIS_PHYSICS)).unwrapped
    mpc_rotations, bang_rotations = 0, 0
    for seed in range(4):
        mpc, _, _ = episode(env, ModelPredictive(), seed)
        bang, _, _ = episode(env, BangBangPI(), seed)
        assert abs(mpc["tip_final_mm"]) < 1.0    # the Section 6.4 threshold tau
        assert mpc["rotations"] <= bang["rotations"]
        assert mpc["peak_abs_force_N"] <= 10.0
        mpc_rotations += mpc["rotations"]
        bang_rotations += bang["rotations"]
    assert mpc_rotations < bang_rotations


def test_mpc_respects_its_rotation_budget():
    env = gymnasium.make("needlesim/NeedleSteeringRotation-v0", engine="model").unwrapped
    final, _, _ = episode(env, ModelPredictive(rotation_budget=1), seed=0)
    assert final["rotations"] <= 1


def test_evaluate_table_is_reproducible_and_checks_its_arguments():
    first = evaluate("bangbang", episodes=2, seed=5, workers=1, verbose=False, env_engine="model")
    again = run_episode("bangbang", 6, "needlesim/NeedleSteering-v0", {"randomize": True, "engine": "model"}, {})
    assert first.rows[1] == again
    assert set(METRICS) <= set(first.mean) and "rotations" in first.table()
    assert first.mean["rotations"] == np.mean([row["rotations"] for row in first.rows])
    for kwargs, name in (({"controller_name": "pid"}, "controller_name"),
                         ({"controller_name": "mpc", "episodes": 0}, "episodes"),
                         ({"controller_name": "mpc", "workers": 0}, "workers"),
                         ({"controller_name": "mpc", "engine": "dask"}, "engine")):
        with pytest.raises(ValueError, match=name):
            evaluate(**kwargs, verbose=False)
    with pytest.raises(ValueError, match="controller"):
        make_controller("pid")
    with pytest.raises(ValueError, match="rotation_budget"):
        ModelPredictive(rotation_budget=-1)


SHORT_SIM = {"scenario": load_scenario("ch6/control4", overrides={"insertion.depth_mm": 30.0}),
             "bench_options": {"n_segments": 20}}
"""A 30 mm insertion on the sim engine at 20 segments (about 0.1 s per episode)."""


def test_baselines_run_on_the_sim_engine_from_its_observations():
    env = gymnasium.make("needlesim/NeedleSteering-v0", engine="sim", sensor_noise=False,
                         **SHORT_SIM).unwrapped
    free, _, _ = episode(env, make_controller("none"))
    steered, actions, _ = episode(env, BangBangPI())
    # the PI pushes toward -y against the bevel's +y drift, and the tip ends closer to the line
    assert np.all(actions[5:, 0] <= 0.0) and abs(steered["tip_final_mm"]) < abs(free["tip_final_mm"])


def test_evaluate_on_ray_gives_the_local_rows():
    ray = pytest.importorskip("ray", reason='ray is an optional extra (pip install ".[ray]"; CI installs it)')
    local = evaluate("bangbang", episodes=2, seed=3, workers=1, verbose=False, env_engine="sim",
                     **SHORT_SIM)
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        remote = evaluate("bangbang", episodes=2, seed=3, executor="ray", verbose=False,
                          env_engine="sim", **SHORT_SIM)
        assert ray.is_initialized()                  # a caller's instance is left running
    finally:
        ray.shutdown()
    assert remote.rows == local.rows and remote.seeds == (3, 4)


def test_outside_policy_on_ray_is_imported_in_the_workers_by_name(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray", reason='ray is an optional extra (pip install ".[ray]"; CI installs it)')
    module = write_policy_module(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", pythonpath_with(tmp_path))   # the workers'
    local = evaluate("bangbang", episodes=2, seed=3, workers=1, verbose=False, env_engine="model")
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        remote = evaluate(f"{module}:wrapped_bangbang", episodes=2, seed=3, executor="ray", verbose=False,
                          env_engine="model")
    finally:
        ray.shutdown()
    assert remote.rows == local.rows


def test_evaluate_on_ray_without_ray_says_how_to_install_it(monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "ray", None)       # import ray now raises ImportError
    with pytest.raises(RuntimeError, match=re.escape(RAY_MISSING)):
        evaluate("none", episodes=1, executor="ray", verbose=False, env_engine="sim", **SHORT_SIM)


# ------------------------------------------------------------------ outside policies (module:attribute)
@pytest.fixture
def outside(tmp_path, monkeypatch):
    """The module name of tests/outside_policy.py's policies, importable from tmp_path only."""
    monkeypatch.syspath_prepend(str(tmp_path))
    return write_policy_module(tmp_path)


def test_outside_policies_give_the_baselines_rows(outside):
    # reference: the built-in bang-bang baseline on the same seeds, run by its name
    builtin = evaluate("bangbang", episodes=2, seed=5, workers=1, verbose=False, env_engine="model")
    wrapped = evaluate(f"{outside}:wrapped_bangbang", episodes=2, seed=5, workers=2, verbose=False,
                       env_engine="model")
    assert wrapped.rows == builtin.rows and wrapped.env_id == "needlesim/NeedleSteering-v0"
    assert wrapped.table().startswith(f"{outside}:wrapped_bangbang on needlesim/NeedleSteering-v0, 2 episodes")
    # a bare act() object in the normalized convention and a Controller subclass in newtons agree
    bare = evaluate(f"{outside}:make_push", episodes=1, seed=0, workers=1, verbose=False, env_engine="model")
    subclass = evaluate(f"{outside}:ConstantPush", episodes=1, seed=0, workers=1, verbose=False,
                        env_engine="model")
    assert bare.rows == subclass.rows and bare.rows[0]["peak_abs_force_N"] == pytest.approx(2.0)
    # ... and so does the same act() as a plain function
    function = evaluate(f"{outside}:make_push_function", episodes=1, seed=0, workers=1, verbose=False,
                        env_engine="model")
    assert function.rows == bare.rows


def test_outside_policy_runs_on_the_sim_engine(outside):
    wrapped = evaluate(f"{outside}:wrapped_bangbang", episodes=1, seed=3, workers=1, verbose=False,
                       env_engine="sim", **SHORT_SIM)
    assert wrapped.rows == evaluate("bangbang", episodes=1, seed=3, workers=1, verbose=False,
                                    env_engine="sim", **SHORT_SIM).rows


@pytest.mark.parametrize("attribute, message", [
    ("nan_on_fifth_step", r"nan_on_fifth_step on needlesim/NeedleSteering-v0, episode seed 7, step 5: action must be finite"),
    ("three_rows", r"episode seed 7, step 1: action must have shape \(2,\)"),
    ("no_act", r"no_act\(\) returned object, which has no act\(observation\) method"),
    ("NOT_CALLABLE", r"'NOT_CALLABLE' must be a callable returning a policy"),
    ("missing", r"has no attribute 'missing'"),
])
def test_outside_policy_errors_name_what_is_wrong(outside, attribute, message):
    with pytest.raises(ValueError, match=message):
        evaluate(f"{outside}:{attribute}", episodes=1, seed=7, workers=1, verbose=False, env_engine="model")


@pytest.mark.parametrize("name, message", [
    ("no_such_module_here:make", r"cannot import 'no_such_module_here' \(No module named"),
    ("outside_policies:", r"an outside policy is module:attribute"),
    ("a:b:c", r"an outside policy is module:attribute"),
])
def test_outside_policy_names_are_checked_before_any_episode(name, message):
    with pytest.raises(ValueError, match=message):
        evaluate(name, episodes=1, verbose=False, env_engine="model")
