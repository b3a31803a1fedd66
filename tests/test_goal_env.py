"""The goal-conditioned steering env (needlesim/NeedleSteeringGoal-v0): spaces, the reaching rule,
compute_reward on batches, hindsight relabelling, goals, determinism, errors.

References: Gymnasium's checker; the base env's own episode (the same seed and actions give the
tip the goal env must judge); the module docstring's rule, written out here per transition.
"""

from __future__ import annotations

import math
import warnings

import gymnasium
import numpy as np
import pytest
from conftest import unseeded_noise_allowed
from test_envs import SIM_OPTIONS, check_without_warnings, sim_scenario  # see tests/test_envs.py

from needlesim.envs import GOAL_ENV_ID, MAX_EPISODE_STEPS, NeedleSteeringEnv, NeedleSteeringGoalEnv
from needlesim.envs.needle_steering import OBSERVATIONS, TIP_RANGE_MM
from needlesim.envs.needle_steering_goal import REWARD_TERMS

TIP, DEPTH = OBSERVATIONS.index("tip_mm"), OBSERVATIONS.index("depth_mm")
EFFORT = {"rotation_weight": 0.5, "force_weight": 1e-3}
"""Effort weights above 0, so that compute_reward reads the info terms."""


def goal_env(**kwargs):
    kwargs.setdefault("engine", "model")
    return gymnasium.make(GOAL_ENV_ID, **kwargs).unwrapped


def rollout(env, seed, options=None, policy=None):
    """One episode of ``policy(obs)`` (default: the action space's samples); transitions of
    (observation, action, reward, next observation, info), the reset info."""
    env.action_space.seed(seed)
    obs, reset_info = env.reset(seed=seed, options=options)
    transitions, done = [], False
    while not done:
        action = env.action_space.sample() if policy is None else policy(obs)
        next_obs, reward, done, truncated, info = env.step(action)
        assert not truncated
        transitions.append((obs, action, reward, next_obs, info))
        obs = next_obs
    return transitions, reset_info


def physical(env, goal):
    return env.goal_offset + env.goal_scale * np.asarray(goal)


# ------------------------------------------------------------------ checker, spaces, registration
@pytest.mark.parametrize("kwargs", [
    {}, {"observation_units": "physical"}, {"observation_mode": "image"},
    {"observation_mode": "both", "reward_type": "dense", **EFFORT}, {"inputs": "lateral"},
])
def test_check_env_passes_on_the_model_engine(kwargs):
    check_without_warnings(goal_env(**kwargs))


@pytest.mark.parametrize("mode", ["vector", "both"])
def test_check_env_passes_on_the_sim_engine(mode):
    check_without_warnings(goal_env(engine="sim", scenario=sim_scenario(), bench_options=SIM_OPTIONS,
                                    observation_mode=mode), skip_render_check=True)


def test_spaces_goal_rows_and_registration():
    env = goal_env()
    space = env.observation_space
    assert set(space.spaces) == {"observation", "achieved_goal", "desired_goal"}
    assert space["observation"] == NeedleSteeringEnv(engine="model").observation_space
    np.testing.assert_array_equal(env.goal_scale, [TIP_RANGE_MM, 140.0])
    np.testing.assert_array_equal(space["achieved_goal"].low, [-1.0, 0.0])
    np.testing.assert_array_equal(space["desired_goal"].high, [1.0, 1.0])
    both = goal_env(observation_mode="both")
    assert set(both.observation_space.spaces) == {"observation", "image", "achieved_goal", "desired_goal"}
    assert both.observation_space["observation"].shape == (len(OBSERVATIONS),)
    assert both.observation_space["image"].dtype == np.uint8
    assert gymnasium.spec(GOAL_ENV_ID).max_episode_steps == MAX_EPISODE_STEPS
    assert isinstance(gymnasium.make(f"needlesim.envs:{GOAL_ENV_ID}", engine="model").unwrapped,
                      NeedleSteeringGoalEnv)
    assert env.target_depth_range_mm == (70.0, 140.0) and env.depth_tolerance_mm == 0.25


# ------------------------------------------------------------------ achieved goal, reaching, reward
def test_achieved_goal_is_the_measured_tip_and_depth_and_the_episode_ends_at_the_goal_depth():
    env = goal_env(randomize=True, **EFFORT)
    transitions, info0 = rollout(env, seed=5)
    target = np.array([info0["target_offset_mm"], info0["target_depth_mm"]])
    assert env.target_offset_range_mm[0] <= target[0] <= env.target_offset_range_mm[1]
    assert env.target_depth_range_mm[0] <= target[1] <= env.target_depth_range_mm[1]
    truth_gap = []
    for obs, _, reward, next_obs, info in transitions:
        vector = next_obs["observation"]
        np.testing.assert_array_equal(next_obs["achieved_goal"], vector[[TIP, DEPTH]])
        np.testing.assert_allclose(physical(env, next_obs["desired_goal"]), target, rtol=1e-12)
        assert reward == info["reward_goal"] + info["reward_rotation"] + info["reward_force"]
        assert set(REWARD_TERMS) <= set(info) and "reward_deflection" not in info and "reward_area" not in info
        truth_gap.append(abs(physical(env, next_obs["achieved_goal"])[0] - info["tip_mm"]))
    assert max(truth_gap) > 1e-3                                     # measured, not the true tip
    depths = np.array([physical(env, t[3]["achieved_goal"])[1] for t in transitions])
    # the last step is the one nearest the goal depth, within half a 0.5 mm step; no earlier one is
    assert abs(depths[-1] - target[1]) <= 0.25 and np.all(np.abs(depths[:-1] - target[1]) > 0.25)
    final = transitions[-1][4]["final"]
    assert final["offset_error_mm"] == pytest.approx(physical(env, transitions[-1][3]["achieved_goal"])[0] - target[0])
    assert final["true_offset_error_mm"] == pytest.approx(transitions[-1][4]["tip_mm"] - target[0])
    assert final["is_success"] == transitions[-1][4]["is_success"] == (abs(final["offset_error_mm"]) <= 1.0)
    assert not any(t[4]["is_success"] for t in transitions[:-1])
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.action_space.sample())


def test_a_goal_on_the_unsteered_path_is_hit_and_one_beside_it_missed():
    # reference: the base env, same seed, same (zero) actions: its measured tip at the goal's step
    base = NeedleSteeringEnv(engine="model", observation_units="physical")
    obs, _ = base.reset(seed=2)
    path = [obs]
    while True:
        obs, *_, done, _, _ = base.step(np.zeros(2, np.float32))
        path.append(obs)
        if done:
            break
    path = np.array(path)
    k = int(np.argmin(np.abs(path[:, DEPTH] - 97.3)))
    on_path = float(path[k, TIP])
    zero = lambda obs: np.zeros(2, np.float32)
    for reward_type in ("sparse", "dense"):
        env = goal_env(observation_units="physical", reward_type=reward_type)
        for offset, hit in ((on_path, True), (on_path - 0.9, True), (on_path + 1.5, False)):
            transitions, _ = rollout(env, seed=2, options={"target_offset_mm": offset, "target_depth_mm": 97.3},
                                     policy=zero)
            *_, next_obs, info = transitions[-1]
            assert len(transitions) == k and next_obs["achieved_goal"][0] == on_path
            assert info["is_success"] == hit == info["final"]["is_success"]
            expected = (0.0 if hit else -1.0) if reward_type == "sparse" else -abs(on_path - offset)
            assert info["reward_goal"] == pytest.approx(expected, abs=1e-12)
            assert all(t[4]["reward_goal"] == 0.0 for t in transitions[:-1])


def test_compute_reward_on_a_batch_equals_the_per_sample_reward_and_the_step_reward():
    rng = np.random.default_rng(0)
    for reward_type in ("sparse", "dense"):
        env = goal_env(randomize=True, reward_type=reward_type, **EFFORT)
        transitions, _ = rollout(env, seed=11)
        achieved = np.array([t[3]["achieved_goal"] for t in transitions])
        desired = np.array([t[3]["desired_goal"] for t in transitions])
        infos = np.array([t[4] for t in transitions])           # as HerReplayBuffer hands them over
        rewards = np.array([t[2] for t in transitions])
        np.testing.assert_array_equal(env.compute_reward(achieved, desired, infos), rewards)
        # relabelled with goals the episode achieved later (hindsight's "future" strategy)
        later = achieved[np.minimum(np.arange(len(achieved)) + rng.integers(0, 4, len(achieved)), len(achieved) - 1)]
        batch = env.compute_reward(achieved, later, infos)
        assert batch.shape == (len(achieved),)
        singles = [env.compute_reward(a, g, i) for a, g, i in zip(achieved, later, infos)]
        assert all(isinstance(r, float) for r in singles)
        np.testing.assert_array_equal(batch, singles)
        # the rule written out: reached within half a step of the goal depth, hit within 1 mm
        a_mm, g_mm = physical(env, achieved), physical(env, later)
        reached = np.abs(a_mm[:, 1] - g_mm[:, 1]) <= 0.25
        error = np.abs(a_mm[:, 0] - g_mm[:, 0])
        goal = np.where(error <= 1.0, 0.0, -1.0) if reward_type == "sparse" else -error
        effort = np.array([i["reward_rotation"] + i["reward_force"] for i in infos])
        np.testing.assert_allclose(batch, np.where(reached, goal, 0.0) + effort, rtol=1e-12, atol=1e-12)
        assert np.count_nonzero(reached) > len(achieved) / 5 and np.count_nonzero(~reached) > 0


def test_relabelling_with_the_achieved_goal_gives_the_success_reward():
    env = goal_env(randomize=True, **EFFORT)
    transitions, _ = rollout(env, seed=4)
    achieved = np.array([t[3]["achieved_goal"] for t in transitions])
    infos = [t[4] for t in transitions]
    rotation, force = (np.array([i[name] for i in infos]) for name in ("reward_rotation", "reward_force"))
    assert np.any(rotation < 0.0) and np.all(force < 0.0)
    np.testing.assert_array_equal(env.compute_reward(achieved, achieved, infos), 0.0 + rotation + force)  # hits
    beside = achieved + np.array([1.5 / TIP_RANGE_MM, 0.0])                                           # 1.5 mm off
    np.testing.assert_array_equal(env.compute_reward(achieved, beside, infos), -1.0 + rotation + force)
    ahead = achieved + np.array([0.0, 0.5 / 140.0])                                                   # a step on
    np.testing.assert_array_equal(env.compute_reward(achieved, ahead, infos), 0.0 + rotation + force)
    assert not np.array_equal(env.compute_reward(achieved, beside, infos), env.compute_reward(achieved, ahead, infos))
    # "final" strategy: the last achieved goal, hit at the last step; the others do not reach its depth
    dense = goal_env(randomize=True, reward_type="dense")
    final = np.repeat(achieved[-1:], len(achieved), axis=0) + np.array([0.3 / TIP_RANGE_MM, 0.0])
    relabelled = dense.compute_reward(achieved, final, infos)
    assert relabelled[-1] == pytest.approx(-0.3) and np.all(relabelled[:-1] == 0.0)


def test_without_effort_weights_compute_reward_needs_no_info_as_her_hands_it_over():
    # stable-baselines3's HerReplayBuffer passes empty info dicts unless copy_info_dict=True
    env = goal_env(randomize=True)
    transitions, _ = rollout(env, seed=6)
    achieved = np.array([t[3]["achieved_goal"] for t in transitions])
    desired = np.array([t[3]["desired_goal"] for t in transitions])
    empty = np.array([{} for _ in transitions])
    np.testing.assert_array_equal(env.compute_reward(achieved, desired, empty), [t[2] for t in transitions])
    with pytest.raises(ValueError, match="copy_info_dict"):
        goal_env(**EFFORT).compute_reward(achieved, desired, empty)
    with pytest.raises(ValueError, match="one info dict per transition"):
        goal_env(**EFFORT).compute_reward(achieved, desired, [transitions[0][4]])
    with pytest.raises(ValueError, match="achieved_goal, desired_goal"):
        env.compute_reward(achieved, desired[:, :1], empty)


def test_units_give_the_same_goals_and_rewards():
    normalized = goal_env(randomize=True, **EFFORT)
    physical_env = goal_env(randomize=True, observation_units="physical", **EFFORT)
    actions = np.random.default_rng(1).uniform(-1, 1, (400, 2)).astype(np.float32)
    runs = []
    for env in (normalized, physical_env):
        steps = iter(actions)
        runs.append(rollout(env, seed=9, policy=lambda obs: next(steps)))
    (t_n, i_n), (t_p, i_p) = runs
    assert len(t_n) == len(t_p) and i_n["target_depth_mm"] == i_p["target_depth_mm"]
    np.testing.assert_array_equal(i_p["goal_scale"], [1.0, 1.0])
    for a, b in zip(t_n, t_p):
        np.testing.assert_allclose(physical(normalized, a[3]["achieved_goal"]), b[3]["achieved_goal"], rtol=1e-12)
        np.testing.assert_allclose(physical(normalized, a[3]["desired_goal"]), b[3]["desired_goal"], rtol=1e-12)
        assert a[2] == pytest.approx(b[2], rel=1e-12, abs=1e-12)


# ------------------------------------------------------------------ goals, determinism, errors
def test_goals_are_drawn_in_their_ranges_fixed_by_options_and_leave_the_tissue_alone():
    env = goal_env(randomize=True, target_offset_range_mm=(-2.0, 3.0), target_depth_range_mm=(40.0, 60.0))
    draws = np.array([[info["target_offset_mm"], info["target_depth_mm"]]
                      for info in (env.reset(seed=seed)[1] for seed in range(30))])
    assert np.all((draws[:, 0] >= -2.0) & (draws[:, 0] <= 3.0) & (draws[:, 1] >= 40.0) & (draws[:, 1] <= 60.0))
    assert np.ptp(draws[:, 0]) > 3.0 and np.ptp(draws[:, 1]) > 10.0
    obs, info = env.reset(seed=3)
    fixed_obs, fixed = env.reset(seed=3, options={"target_depth_mm": 120.0, "tip_force_N": 0.4})
    assert fixed["target_depth_mm"] == 120.0 and fixed["target_offset_mm"] == info["target_offset_mm"]
    assert physical(env, fixed_obs["desired_goal"])[1] == pytest.approx(120.0)    # beyond the draw range
    assert fixed["tissue"]["layers"] == info["tissue"]["layers"] and fixed["tissue"]["tip_force_N"] == 0.4
    for options, name in (({"target_depth_mm": 5.0}, "target_depth_mm"), ({"target_offset_mm": 17.0}, "target_offset_mm"),
                          ({"target_offset_mm": math.nan}, "target_offset_mm"), ({"stiffness": 2}, "unknown keys")):
        with pytest.raises(ValueError, match=name):
            env.reset(seed=0, options=options)


def test_same_seed_same_episode_images_included_and_another_seed_differs():
    env = goal_env(randomize=True, observation_mode="both", target_depth_range_mm=(20.0, 40.0))
    runs = [rollout(env, seed=seed)[0] for seed in (7, 7, 8)]
    assert len(runs[0]) == len(runs[1])
    for a, b in zip(runs[0], runs[1]):
        assert a[2] == b[2] and np.array_equal(a[1], b[1])
        for key in a[3]:
            assert np.array_equal(a[3][key], b[3][key]), key
    assert not np.array_equal(runs[0][0][3]["desired_goal"], runs[2][0][3]["desired_goal"])


@pytest.mark.parametrize("kwargs, name", [
    ({"target_offset_range_mm": (-20.0, 0.0)}, "target_offset_range_mm"),
    ({"target_offset_range_mm": (2.0, 1.0)}, "target_offset_range_mm"),
    ({"target_depth_range_mm": (3.0, 50.0)}, "target_depth_range_mm"),      # before the first step
    ({"target_depth_range_mm": (50.0, 150.0)}, "target_depth_range_mm"),    # beyond the final depth
    ({"target_depth_range_mm": 50.0}, "target_depth_range_mm"),
    ({"goal_tolerance_mm": 0.0}, "goal_tolerance_mm"), ({"reward_type": "shaped"}, "reward_type"),
    ({"deflection_weight": 1.0}, "deflection_weight"), ({"area_weight": 1.0}, "area_weight"),
    ({"force_weight": -1.0}, "force_weight"), ({"observation_mode": "pixels"}, "observation_mode"),
])
def test_invalid_arguments_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        NeedleSteeringGoalEnv(engine="model", **kwargs)


# ------------------------------------------------------------------ sim engine, stable-baselines3
def test_sim_episode_ends_at_the_goal_depth_with_the_rewards_of_compute_reward():
    env = goal_env(engine="sim", scenario=sim_scenario(), bench_options=SIM_OPTIONS, **EFFORT)
    transitions, info0 = rollout(env, seed=1, options={"target_depth_mm": 17.2})
    depth = physical(env, transitions[-1][3]["achieved_goal"])[1]
    assert len(transitions) == 24 and depth == pytest.approx(17.0, abs=1e-6)     # 5 mm + 24 x 0.5 mm
    achieved = np.array([t[3]["achieved_goal"] for t in transitions])
    desired = np.array([t[3]["desired_goal"] for t in transitions])
    np.testing.assert_array_equal(env.compute_reward(achieved, desired, [t[4] for t in transitions]),
                                  [t[2] for t in transitions])
    assert "final" in transitions[-1][4] and info0["depth_tolerance_mm"] == 0.25


def test_the_made_env_itself_has_compute_reward():
    """Gymnasium 1.x wrappers do not forward attributes; the goal id's spec adds GoalMethods outermost,
    so what gymnasium.make returns (and a remake from its spec) computes the step's reward, per
    transition and on a batch, as checkers and HER call it on the env they are given."""
    made = gymnasium.make(GOAL_ENV_ID, engine="model", **EFFORT)
    assert isinstance(made.unwrapped, NeedleSteeringGoalEnv) and made is not made.unwrapped
    made.action_space.seed(0)
    obs, _ = made.reset(seed=0)
    rewards, achieved, desired, infos = [], [], [], []
    for _ in range(5):
        obs, reward, _, _, info = made.step(made.action_space.sample())
        assert made.compute_reward(obs["achieved_goal"], obs["desired_goal"], info) == reward
        rewards.append(reward), achieved.append(obs["achieved_goal"]), desired.append(obs["desired_goal"])
        infos.append(info)
    np.testing.assert_array_equal(made.compute_reward(np.array(achieved), np.array(desired), np.array(infos)), rewards)
    remade = gymnasium.make(made.spec)
    assert type(remade) is type(made) and hasattr(remade, "compute_reward")


def test_stable_baselines3_her_learns_a_few_steps_on_it():
    sb3 = pytest.importorskip("stable_baselines3", reason="stable-baselines3 is not installed")
    from stable_baselines3.common.env_checker import check_env as sb3_check_env
    env = gymnasium.make(GOAL_ENV_ID, engine="model", target_depth_range_mm=(8.0, 12.0))
    env.reset(seed=0)   # the checker's own first reset() has no seed
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with unseeded_noise_allowed():   # the checker resets envs it makes itself without a seed
            sb3_check_env(env)           # the made env, wrappers and all (goal_methods)
    model = sb3.SAC("MultiInputPolicy", env, replay_buffer_class=sb3.HerReplayBuffer,
                    replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
                    learning_starts=40, batch_size=32, policy_kwargs={"net_arch": [16, 16]}, seed=0)
    model.learn(80)
    sample = model.replay_buffer.sample(64)
    assert set(np.unique(sample.rewards.numpy())) <= {-1.0, 0.0}
