"""The steering environments (needlesim.envs): Gymnasium API, reward, determinism, sensors, errors.

References: Gymnasium's own env checker; the energy model's vectorised replay
(``simulate_insertion``, a separate code path from the stepping model the env runs) for the
unsteered trajectory and the area term; closed-form statistics of the noise model.
"""

from __future__ import annotations

import math
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from needlesim import load_scenario
from needlesim.envs import ENV_IDS, NeedleSteeringEnv, Randomization
from needlesim.envs.needle_steering import OBSERVATIONS, REWARD_TERMS
from needlesim.models.energy import insertion_depths, simulate_insertion
from needlesim.results import shape_metrics

TIP = OBSERVATIONS.index("tip_mm")
AGE = OBSERVATIONS.index("tip_age_s")
DEPTH = OBSERVATIONS.index("depth_mm")


def rollout(env, seed, actions_seed=0, options=None):
    env.action_space.seed(actions_seed)
    obs, info = env.reset(seed=seed, options=options)
    observations, rewards, infos = [obs], [], [info]
    done = False
    while not done:
        obs, reward, done, truncated, info = env.step(env.action_space.sample())
        assert not truncated
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
    return np.array(observations), np.array(rewards), infos


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_check_env_passes_for_every_variant(env_id, tmp_path):
    env = gymnasium.make(env_id, engine="model", rerun_path=tmp_path / "check.rrd")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(infinity|symmetric and normalized).*")
        check_env(env.unwrapped)
    assert env.unwrapped.action_space.shape == (len(env.unwrapped.inputs),)


def test_reward_is_the_sum_of_the_info_terms_and_the_area_comes_at_the_end():
    env = gymnasium.make("needlesim/NeedleSteering-v0", engine="model", randomize=True).unwrapped
    _, rewards, infos = rollout(env, seed=3)
    for reward, info in zip(rewards, infos[1:]):
        terms = [info[name] for name in REWARD_TERMS]
        assert reward == terms[0] + terms[1] + terms[2] + terms[3]
    assert all(info["reward_area"] == 0.0 for info in infos[1:-1])
    assert infos[-1]["reward_area"] == -infos[-1]["final"]["area_mm2"]
    assert sum(info["reward_rotation"] for info in infos[1:]) == -10.0 * infos[-1]["final"]["rotations"]


def test_same_seed_same_episode_bit_for_bit_and_another_seed_differs():
    env = gymnasium.make("needlesim/NeedleSteering-v0", engine="model", randomize=True).unwrapped
    obs_a, rew_a, info_a = rollout(env, seed=7)
    obs_b, rew_b, info_b = rollout(env, seed=7)
    assert np.array_equal(obs_a, obs_b) and np.array_equal(rew_a, rew_b)
    assert info_a[0]["tissue"] == info_b[0]["tissue"]
    obs_c, _, info_c = rollout(env, seed=8)
    assert info_c[0]["tissue"] != info_a[0]["tissue"] and not np.array_equal(obs_a, obs_c)


def test_unsteered_episode_matches_the_vectorised_model_and_ends_exactly_at_the_final_depth():
    # 0.07 s at 5 mm/s: 0.35 mm steps, 135 / 0.35 is not an integer, so the last step is shorter
    env = NeedleSteeringEnv("ch6/scenario1", engine="model", control_period_s=0.07, sensor_noise=False)
    scenario = load_scenario("ch6/scenario1")
    obs, info = env.reset(seed=0)
    depths = insertion_depths(140.0, 0.35, 5.0)
    assert depths.size == math.ceil(135.0 / 0.35)
    tips, steps, deflection, done = [], 0, 0.0, False
    while not done:
        assert steps < depths.size
        obs, _reward, done, _, info = env.step(np.zeros(2, np.float32))
        tips.append(info["tip_mm"])
        deflection += info["reward_deflection"]
        steps += 1
    assert steps == depths.size and obs[DEPTH] == 140.0
    reference = simulate_insertion(depths, 0.0, scenario.tissue.tip_force_N, tissue_mm=36.0,
                                   guide_mm=27.0, layers=16.24, EI_Nm2=scenario.needle.EI_Nm2,
                                   pre_insertion_mm=5.0, path_rule=scenario.tissue.path_rule,
                                   bevel_length_mm=scenario.needle.bevel_length_mm, shape_spacing_mm=1.0)
    np.testing.assert_allclose(tips, reference.tip_mm, atol=1e-9)
    increments = np.diff(np.concatenate(([5.0], depths)))
    assert deflection == pytest.approx(-np.sum(np.abs(reference.tip_mm) * increments), rel=1e-9)
    area = shape_metrics(reference.shape_z_mm, reference.shape_u_mm, entry_mm=36.0)["area_mm2"]
    assert info["reward_area"] == pytest.approx(-area, rel=1e-9)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, np.float32))


def test_ultrasound_tip_is_noisy_quantised_and_held_between_frames():
    env = NeedleSteeringEnv(engine="model", control_period_s=0.1)
    obs, _ = env.reset(seed=1)
    errors = []
    for _ in range(250):
        obs, _, _, _, info = env.step(np.zeros(2, np.float32))
        errors.append(obs[TIP] - info["tip_mm"])
        assert obs[TIP] / 0.064 == pytest.approx(round(obs[TIP] / 0.064), abs=1e-9)
    # frames at the step ends (0.1 s is two 20 Hz frames): noise 0.03 mm plus rounding 0.064^2/12
    assert np.std(errors) == pytest.approx(math.sqrt(0.03**2 + 0.064**2 / 12), rel=0.2)
    assert abs(np.mean(errors)) < 0.01
    fast = NeedleSteeringEnv(engine="model", control_period_s=0.02)
    obs, _ = fast.reset(seed=1)
    tips, ages = [], []
    for _ in range(50):
        obs, *_ = fast.step(np.zeros(2, np.float32))
        tips.append(obs[TIP]), ages.append(obs[AGE])
    assert np.all(np.array(ages) < 0.05 + 1e-12) and max(ages) > 0.01
    changes = np.count_nonzero(np.diff(tips))
    assert changes <= 50 * 0.02 * 20 + 1        # at most one new frame per 0.05 s


def test_rotation_request_is_edge_triggered():
    env = NeedleSteeringEnv(engine="model", sensor_noise=False)
    env.reset(seed=0)
    rotations = []
    for request in [0, 1, 1, 1, 0, 1, 0, 0]:
        obs, _, _, _, info = env.step(np.array([0.0, request], np.float32))
        rotations.append((obs[OBSERVATIONS.index("rotations")], obs[OBSERVATIONS.index("bevel_sign")]))
    assert [r for r, _ in rotations] == [0, 1, 1, 1, 1, 2, 2, 2]
    assert [s for _, s in rotations] == [1, -1, -1, -1, -1, 1, 1, 1]
    # the tip force sign follows gradually (15 mm ramp of ch6/control4): still +1 - 2 * 0.5/15 ...
    assert -1.0 < info["bevel_sign"] < 1.0


def test_invalid_actions_raise_or_are_clipped_without_touching_the_state():
    env = NeedleSteeringEnv(engine="model", sensor_noise=False)
    twin = NeedleSteeringEnv(engine="model", sensor_noise=False)
    env.reset(seed=0), twin.reset(seed=0)
    for bad, match in (([math.nan, 0.0], "finite"), ([0.0, math.inf], "finite"), ([1.0], "shape"),
                       ("left", "shape")):
        with pytest.raises(ValueError, match=match):
            env.step(bad)
    obs, reward, *_, info = env.step(np.array([25.0, 0.0]))
    twin_obs, twin_reward, *_, twin_info = twin.step(np.array([10.0, 0.0]))
    assert info["action_clipped"] and not twin_info["action_clipped"]
    assert np.array_equal(obs, twin_obs) and reward == twin_reward and info["lateral_force_N"] == 10.0


def test_randomization_draws_within_the_documented_ranges_and_options_fix_values():
    env = NeedleSteeringEnv(engine="model", randomize=True)
    r = Randomization()
    counts = set()
    for seed in range(40):
        _, info = env.reset(seed=seed)
        tissue = info["tissue"]
        starts = [s for s, _ in tissue["layers"]]
        counts.add(len(starts))
        assert starts[0] == 0.0 and all(10.0 <= s <= 130.0 for s in starts[1:])
        assert all(r.stiffness_kPa[0] <= k <= r.stiffness_kPa[1] for _, k in tissue["layers"])
        assert r.tip_force_N[0] <= tissue["tip_force_N"] <= r.tip_force_N[1]
        assert r.template_to_tissue_mm[0] <= tissue["template_to_tissue_mm"] <= r.template_to_tissue_mm[1]
        assert tissue["guide_mm"] == pytest.approx(tissue["template_to_tissue_mm"] - 9.0)
        assert r.noise_scale[0] <= tissue["noise_scale"] <= r.noise_scale[1]
    assert counts == {1, 2, 3}
    _, info = env.reset(seed=0, options={"randomize": False})
    assert info["tissue"]["layers"] == [[0.0, 16.24]] and info["tissue"]["tip_force_N"] == 0.29
    _, info = env.reset(seed=0, options={"layers": [(0.0, 12.0), (50.0, 20.0)], "tip_force_N": 0.5})
    assert info["tissue"]["layers"] == [[0.0, 12.0], [50.0, 20.0]] and info["tissue"]["tip_force_N"] == 0.5
    with pytest.raises(ValueError, match="unknown keys"):
        env.reset(seed=0, options={"stiffness": 3})
    with pytest.raises(ValueError, match="layers"):
        env.reset(seed=0, options={"layers": [(5.0, 12.0)]})


def test_stiffer_randomized_tissue_deflects_less():
    # physics sanity of the randomized parameters: the unsteered final tip falls with K
    final = []
    for k in (10.0, 25.0):
        env = NeedleSteeringEnv(engine="model", sensor_noise=False)
        env.reset(seed=0, options={"layers": [(0.0, k)]})
        done = False
        while not done:
            *_, done, _, info = env.step(np.zeros(2, np.float32))
        final.append(info["final"]["tip_final_mm"])
    assert final[0] > final[1] > 0


def test_rendering_and_engine_errors(tmp_path):
    env = NeedleSteeringEnv(engine="model", render_mode="rgb_array")
    env.reset(seed=0)
    image = env.render()
    assert image.dtype == np.uint8 and image.shape == (240, 480, 3)
    recorded = NeedleSteeringEnv(engine="model", render_mode="rerun", rerun_path=tmp_path / "run.rrd")
    recorded.reset(seed=0)
    for _ in range(5):
        recorded.step(np.zeros(2, np.float32))
    assert recorded.render() is None
    recorded.close()
    assert (tmp_path / "run.rrd").stat().st_size > 0
    with pytest.raises(ValueError, match="testbed_options"):
        gymnasium.make("needlesim/NeedleSteering-v0", engine="model", testbed_options={"n_segments": 20})


@pytest.mark.parametrize("kwargs, name", [
    ({"control_period_s": -0.1}, "control_period_s"), ({"inputs": "both_hands"}, "inputs"),
    ({"max_force_N": 0.0}, "max_force_N"), ({"rotation_weight": -1.0}, "rotation_weight"),
    ({"engine": "fem"}, "engine"), ({"render_mode": "human"}, "render_mode"),
    ({"randomization": {"tip_force_N": (0.5, 0.1)}}, "tip_force_N"),
    ({"randomization": {"stiffness": (1, 2)}}, "randomization"), ({"scenario": "ch3/sec333-tissue1"}, "scenario"),
])
def test_invalid_constructor_arguments_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        NeedleSteeringEnv(**{"engine": "model", **kwargs})


def test_vector_env_steps_both_workers_alike():
    envs = gymnasium.make_vec("needlesim/NeedleSteering-v0", num_envs=2, vectorization_mode="sync",
                                engine="model")
    obs, _ = envs.reset(seed=[0, 0])
    assert np.array_equal(obs[0], obs[1])
    obs, reward, *_ = envs.step(np.zeros((2, 2), np.float32))
    assert obs.shape == (2, len(OBSERVATIONS)) and reward[0] == reward[1]
    envs.close()


def test_applied_bevel_sign_follows_the_ramped_profile():
    # reference: profiles.bevel_sign over all rotation depths (the env passes only the ramping ones)
    from needlesim.models.profiles import bevel_sign
    env = NeedleSteeringEnv(engine="model", sensor_noise=False)            # 15 mm ramp
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    depths, signs, rotations = [], [], []
    for _ in range(270):
        before = obs[DEPTH]
        obs, _, done, _, info = env.step(np.array([0.0, float(rng.random() < 0.3)], np.float32))
        if info["rotated"]:
            rotations.append(before)
        depths.append(obs[DEPTH]), signs.append(info["bevel_sign"])
        if done:
            break
    assert len(rotations) > 20
    np.testing.assert_allclose(signs, bevel_sign(np.array(depths), rotations, 15.0), atol=1e-12)


# ------------------------------------------------------------------ engine="sim" (MuJoCo testbed)
# Short insertions keep these fast: 30 mm at 20 segments (about 0.1 s of CPU per episode).
SIM_DEPTH_MM = 30.0
SIM_OPTIONS = {"n_segments": 20}


def sim_scenario(**overrides):
    return load_scenario("ch6/control4", overrides={"insertion.depth_mm": SIM_DEPTH_MM, **overrides})


def sim_env(env_id="needlesim/NeedleSteering-v0", **kwargs):
    kwargs.setdefault("scenario", sim_scenario())
    kwargs.setdefault("testbed_options", SIM_OPTIONS)
    return gymnasium.make(env_id, engine="sim", **kwargs).unwrapped


def test_default_engine_is_the_sim():
    assert NeedleSteeringEnv(sim_scenario(), testbed_options=SIM_OPTIONS).engine == "sim"


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_sim_check_env_passes_for_every_variant(env_id):
    env = sim_env(env_id)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(infinity|symmetric and normalized).*")
        check_env(env)


def test_sim_reward_is_the_sum_of_the_info_terms():
    env = sim_env(randomize=True)
    _, rewards, infos = rollout(env, seed=3)
    for reward, info in zip(rewards, infos[1:]):
        terms = [info[name] for name in REWARD_TERMS]
        assert reward == terms[0] + terms[1] + terms[2] + terms[3]
    assert all(info["reward_area"] == 0.0 for info in infos[1:-1])
    assert infos[-1]["reward_area"] == -infos[-1]["final"]["area_mm2"] < 0.0
    assert sum(info["reward_rotation"] for info in infos[1:]) == -10.0 * infos[-1]["final"]["rotations"]


def test_sim_same_seed_same_episode_bit_for_bit_reused_or_rebuilt_testbed():
    env = sim_env(randomize=True)
    obs_a, rew_a, info_a = rollout(env, seed=7)
    rollout(env, seed=8)                                   # another tissue: the testbed is rebuilt
    obs_b, rew_b, info_b = rollout(env, seed=7)
    fresh = sim_env(randomize=True)
    obs_c, rew_c, _ = rollout(fresh, seed=7)
    obs_d, rew_d, _ = rollout(fresh, seed=7)               # same tissue: the testbed is reused
    for obs, rew in ((obs_b, rew_b), (obs_c, rew_c), (obs_d, rew_d)):
        assert np.array_equal(obs_a, obs) and np.array_equal(rew_a, rew)
    assert info_a[0]["tissue"] == info_b[0]["tissue"]
    obs_e, _, info_e = rollout(env, seed=9)
    assert info_e[0]["tissue"] != info_a[0]["tissue"] and not np.array_equal(obs_a, obs_e)
    # noise alone (nominal tissue, same testbed, other seed) changes the readings; the physics only
    # through the guide's force loop, which is fed by its noisy sensor as on the bench (a few
    # thousandths of a newton in the true guide force, see test_testbed)
    nominal = sim_env()
    obs_f, _, info_f = rollout(nominal, seed=1)
    obs_g, _, info_g = rollout(nominal, seed=2)
    assert not np.array_equal(obs_f[:, TIP], obs_g[:, TIP])
    true_f, true_g = (np.array([i["tip_mm"] for i in info]) for info in (info_f, info_g))
    assert np.max(np.abs(true_f - true_g)) < 0.02 < np.max(np.abs(obs_f[:, TIP] - obs_g[:, TIP]))


def test_sim_episode_has_the_nominal_steps_and_ends_at_the_final_depth():
    env = sim_env(sensor_noise=False)
    obs, info = env.reset(seed=0)
    depths = insertion_depths(SIM_DEPTH_MM, 0.5, 5.0)
    assert np.array_equal(info["step_depths_mm"], depths) and obs[DEPTH] == pytest.approx(5.0, abs=1e-6)
    steps, done = 0, False
    while not done:
        obs, _, done, truncated, info = env.step(np.zeros(2, np.float32))
        steps += 1
        assert not truncated and steps <= depths.size
    assert steps == depths.size
    assert SIM_DEPTH_MM - 1e-3 <= obs[DEPTH] <= SIM_DEPTH_MM + 1e-3
    assert env._backend.testbed.depth_mm == obs[DEPTH]
    assert info["time_s"] >= (SIM_DEPTH_MM - 5.0) / 5.0
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, np.float32))


@pytest.mark.parametrize("options", [
    {"layers": [(0.0, 10.0)], "template_to_tissue_mm": 30.0, "tip_force_N": 0.4},
    {"layers": [(0.0, 25.0), (15.0, 12.0)], "template_to_tissue_mm": 42.0, "tip_force_N": 0.25},
])
def test_sim_applies_the_episode_tissue_and_bench(options):
    # reference: the Chapter 6 energy model's vectorised replay with the same tissue and bench; the
    # two cases' model tips differ by 0.26 mm, so a testbed that kept the nominal tissue fails one
    env = sim_env(sensor_noise=False)
    _, info = env.reset(seed=0, options=options)
    tissue = info["tissue"]
    done = False
    while not done:
        *_, done, _, step_info = env.step(np.zeros(2, np.float32))
    depths = insertion_depths(SIM_DEPTH_MM, 0.5, 5.0)
    reference = simulate_insertion(depths, 0.0, tissue["tip_force_N"],
                                   tissue_mm=tissue["template_to_tissue_mm"], guide_mm=tissue["guide_mm"],
                                   layers=[tuple(layer) for layer in tissue["layers"]],
                                   EI_Nm2=env.scenario.needle.EI_Nm2, pre_insertion_mm=5.0,
                                   path_rule=env.scenario.tissue.path_rule,
                                   bevel_length_mm=env.scenario.needle.bevel_length_mm)
    # 20 segments: the testbed's discretisation (tests/test_testbed.py) leaves about 0.08 mm here
    assert step_info["final"]["tip_final_mm"] == pytest.approx(reference.tip_mm[-1], abs=0.12)
    testbed_scenario = env._backend.testbed.scenario
    assert testbed_scenario.setup.template_to_tissue_mm == options["template_to_tissue_mm"]
    assert testbed_scenario.setup.guide_to_tissue_mm == pytest.approx(9.0)


def test_sim_observations_are_the_testbed_sensors():
    # 2.5 mm ramp: the rotation servo turns 180 degrees in 0.5 s (five steps)
    env = sim_env(scenario=sim_scenario(**{"steering.rotation_ramp_mm": 2.5}), sensor_noise=False)
    obs, _ = env.reset(seed=0)
    rotations, bevel, truth_bevel = OBSERVATIONS.index("rotations"), OBSERVATIONS.index("bevel_sign"), []
    for k in range(20):
        obs, _, _, _, info = env.step(np.array([-2.0, float(k == 8)], np.float32))
        truth_bevel.append(info["bevel_sign"])
        # no noise: the guide sensor reads the true contact force; the ultrasound frame is held
        assert obs[OBSERVATIONS.index("guide_force_N")] == info["lateral_force_N"]
        assert 0.0 <= obs[AGE] < 0.05 + 1e-9
        assert abs(obs[TIP] - info["tip_mm"]) < 0.15         # tracker plane 1 mm behind the tip
        if k == 7:
            assert obs[bevel] == 1.0 and obs[rotations] == 0
            assert info["lateral_force_N"] == pytest.approx(-2.0, abs=0.1)   # PID settled
        if k == 9:
            assert -1.0 < obs[bevel] < 1.0 and obs[rotations] == 1         # the encoder is turning
    assert obs[bevel] == pytest.approx(-1.0, abs=1e-6) and truth_bevel[-1] < -0.99
    noisy = sim_env()
    obs, _ = noisy.reset(seed=0)
    obs, _, _, _, info = noisy.step(np.array([-2.0, 0.0], np.float32))
    assert obs[OBSERVATIONS.index("guide_force_N")] != info["lateral_force_N"]


def test_sim_invalid_arguments_name_the_argument():
    from needlesim.envs import SensorNoise
    with pytest.raises(ValueError, match="control_period_s"):
        sim_env(control_period_s=0.105)
    with pytest.raises(ValueError, match="sensor_noise"):
        sim_env(sensor_noise=SensorNoise())
    with pytest.raises(ValueError, match="testbed_options"):
        sim_env(testbed_options=[("n_segments", 20)])
    with pytest.raises(ValueError, match="n_segments"):
        NeedleSteeringEnv(sim_scenario(), testbed_options={"n_segments": 2}).reset(seed=0)
