"""The 3D steering env (needlesim.envs.needle_steering_3d): the planar envs' checks (Gymnasium's and
stable-baselines3's checkers without warnings, the registered time limit, normalized actions,
bounded observations, the reward terms in ``info``, rendering), the target and obstacle
bookkeeping, and the physics read through the spaces on both engines.

References: the checkers; closed-form geometry (segment-to-point distances) for the obstacle
clearance; the conventions' bevel direction ``(-sin phi, cos phi)``; the other engine.
"""

from __future__ import annotations

import math
import os
import warnings

import gymnasium
import numpy as np
import pytest
from conftest import unseeded_noise_allowed
from gymnasium.utils.env_checker import check_env

from needlesim.envs import ENV_3D_ID, MAX_EPISODE_STEPS, NeedleSteering3DEnv
from needlesim.envs.needle_steering_3d import (
    OBSERVATIONS,
    REWARD_TERMS,
    TIP_X_RANGE_MM,
)

ROW = {name: i for i, name in enumerate(OBSERVATIONS)}
PHYSICAL = {"action_units": "physical", "observation_units": "physical"}
SIM = {"engine": "sim", "bench_options": {"n_segments": 20}}
"""The sim engine, coarse (as tests/test_envs.py's sim_env)."""


def has_opengl() -> bool:
    """Whether MuJoCo can render here (tests/test_testbed.py's rule: MUJOCO_GL selects a backend)."""
    return bool(os.environ.get("MUJOCO_GL"))


def check_without_warnings(env, **kwargs):
    env.reset(seed=0)   # the checker's own first reset() has no seed
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with unseeded_noise_allowed():   # the checker resets envs it makes itself without a seed
            check_env(env, **kwargs)


@pytest.mark.parametrize("engine", ["model", "sim"])
def test_gymnasium_checker_passes_without_warnings(engine, tmp_path):
    options = SIM if engine == "sim" else {"engine": "model"}
    env = gymnasium.make(ENV_3D_ID, rerun_path=tmp_path / "check.rrd",
                         obstacles=[{"name": "vessel", "kind": "box", "center_mm": [0.0, 5.0, 60.0],
                                     "half_size_mm": [2.0, 2.0, 2.0]}], **options)
    # the sim's rgb_array mode renders a MuJoCo camera: checked where an OpenGL backend is selected
    check_without_warnings(env.unwrapped, skip_render_check=engine == "sim" and not has_opengl())
    assert env.spec.max_episode_steps == MAX_EPISODE_STEPS
    space = env.unwrapped.action_space
    assert space.shape == (3,) and np.all(space.low == -1.0) and np.all(space.high == 1.0)
    observation = env.unwrapped.observation_space
    assert observation.shape == (len(OBSERVATIONS),) and np.all(np.isfinite(observation.low)) \
        and np.all(np.isfinite(observation.high)) and np.all(np.abs(observation.high) <= 1.0)


@pytest.mark.parametrize("engine", ["model", "sim"])
def test_stable_baselines3_checker_passes_without_warnings(engine):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker",
                                      reason="stable-baselines3 is not installed")
    env = NeedleSteering3DEnv(**(SIM if engine == "sim" else {"engine": "model"}))
    env.reset(seed=0)   # the checker's own first reset() has no seed
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with unseeded_noise_allowed():   # the checker resets envs it makes itself without a seed
            sb3_checker.check_env(env)


def rollout(env, seed, action, options=None):
    """One episode with ``action(step)``: the observations, rewards and infos (reset's first)."""
    obs, info = env.reset(seed=seed, options=options)
    observations, rewards, infos, done, k = [obs], [], [info], False, 0
    while not done:
        obs, reward, done, truncated, info = env.step(action(k))
        assert not truncated
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
        k += 1
    return np.array(observations), np.array(rewards), infos


def test_episode_reward_terms_target_and_determinism():
    """The reward is the sum of the info terms, the target term comes at the last step with the 3D
    distance to the target there, the line term is the distance to the line to the target; the
    target lies in its ranges, fixing it changes nothing else; same seed, same episode."""
    env = NeedleSteering3DEnv(engine="model", randomize=True, **PHYSICAL)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.0, 1.0, (400, 3)) * [2.0, 2.0, 90.0]
    observations, rewards, infos = rollout(env, 3, lambda k: actions[k].astype(np.float32))
    target = infos[0]["target_xy_mm"]
    assert -3.0 <= target[0] <= 3.0 and -10.0 <= target[1] <= 10.0
    assert np.all(observations[:, [ROW["target_x_mm"], ROW["target_y_mm"]]] == target)
    for reward, info in zip(rewards, infos[1:]):
        assert reward == sum(info[name] for name in REWARD_TERMS)
        assert info["reward_obstacle"] == 0.0 and "min_obstacle_clearance_mm" not in info
    assert all(info["reward_target"] == 0.0 for info in infos[1:-1])
    final, last = infos[-1]["final"], infos[-1]
    error = np.hypot(*(last["tip_xy_mm"] - target))
    assert final["target_error_mm"] == pytest.approx(error, abs=1e-3)
    assert final["lateral_error_mm"] == pytest.approx(error)
    assert last["reward_target"] == -10.0 * final["target_error_mm"]
    assert abs(last["tip_depth_mm"] - 140.0) < 1e-3 and observations[-1][ROW["depth_mm"]] == 140.0
    advanced = np.diff(observations[:, ROW["depth_mm"]])
    line = [info["tip_xy_mm"] - target * info["tip_depth_mm"] / 140.0 for info in infos[1:]]
    np.testing.assert_allclose([info["reward_line"] for info in infos[1:]],
                               -0.1 * np.linalg.norm(line, axis=1) * advanced, rtol=1e-12)
    assert final["roll_turned_deg"] == pytest.approx(np.sum(np.abs(actions[:len(rewards), 2])) * 0.1)
    again, again_rewards, again_infos = rollout(env, 3, lambda k: actions[k].astype(np.float32))
    assert np.array_equal(observations, again) and np.array_equal(rewards, again_rewards)
    fixed = env.reset(seed=3, options={"target_xy_mm": (1.0, -2.0)})
    assert np.array_equal(fixed[1]["target_xy_mm"], [1.0, -2.0])
    assert fixed[1]["tissue"] == infos[0]["tissue"]
    assert np.array_equal(fixed[0][:ROW["target_x_mm"]], observations[0][:ROW["target_x_mm"]])


def test_roll_rate_and_guide_force_steer_both_axes():
    """A roll by 90 degrees (180 deg/s for 0.5 s) turns the encoder's bevel rows to
    ``(-sin 90, cos 90) = (-1, 0)`` and the needle toward -x; a guide force toward +x moves the tip
    toward +x; the tracker follows in both axes."""
    env = NeedleSteering3DEnv(engine="model", sensor_noise=False, **PHYSICAL)
    env.reset(seed=0)
    for k in range(60):
        obs, *_, info = env.step(np.array([0.0, 0.0, 180.0 if k < 5 else 0.0], np.float32))
    assert obs[ROW["bevel_x"]] == pytest.approx(-1.0) and obs[ROW["bevel_y"]] == pytest.approx(0.0, abs=1e-12)
    assert info["roll_deg"] == pytest.approx(90.0) and info["bevel_xy"] == pytest.approx([-1.0, 0.0], abs=1e-12)
    assert info["tip_xy_mm"][0] < -0.5
    assert obs[ROW["tip_x_mm"]] == pytest.approx(info["tip_xy_mm"][0], abs=0.1)
    assert obs[ROW["tip_y_mm"]] == pytest.approx(info["tip_xy_mm"][1], abs=0.1)
    env.reset(seed=0)
    push = env.action_from_command((2.0, 0.0), 0.0)
    assert np.array_equal(push, [2.0, 0.0, 0.0]) and np.array_equal(env.action_from_command(-1.0, 90.0), [0, -1, 90])
    for _ in range(40):
        obs, *_, info = env.step(push)
    assert info["tip_xy_mm"][0] > 0.5 and info["lateral_force_N"][0] == pytest.approx(2.0, abs=0.05)
    assert obs[ROW["guide_force_x_N"]] == pytest.approx(2.0, abs=0.05)


def test_the_same_actions_on_both_engines_give_the_same_observations():
    """Noise off, 80 steps (40 mm) with a roll by 60 degrees and a guide force at 45 degrees: the
    true and tracked tips agree within 0.1 mm and the guide sensor within 0.1 N (measured: 0.020 and
    0.020 mm, 0.027 N)."""
    logs = {}
    for engine in ("model", "sim"):
        env = NeedleSteering3DEnv(engine=engine, sensor_noise=False, **PHYSICAL,
                                  **({"bench_options": {"n_segments": 40}} if engine == "sim" else {}))
        env.reset(seed=0, options={"target_xy_mm": (1.0, 1.0)})
        rows = []
        for k in range(80):
            action = [0.0, 0.0, 120.0] if k < 5 else [-1.0, -1.0, 0.0] if k >= 30 else [0.0, 0.0, 0.0]
            obs, *_, info = env.step(np.array(action, np.float32))
            rows.append((*info["tip_xy_mm"], obs[ROW["tip_x_mm"]], obs[ROW["tip_y_mm"]],
                         obs[ROW["guide_force_x_N"]], obs[ROW["guide_force_y_N"]]))
        logs[engine] = np.array(rows)
    difference = np.abs(logs["model"] - logs["sim"])
    assert np.max(difference[:, :4]) < 0.1 and np.max(difference[:, 4:]) < 0.1
    assert logs["sim"][-1, 0] < -0.5   # the 60-degree roll and the force both push toward -x


def test_an_obstacle_on_the_path_is_reported_and_penalised():
    """A vessel (a cylinder along x) on the unsteered needle's path (about (0, 4.5) mm at 80 mm):
    the clearance goes negative there and the obstacle term with it; one off the path stays clear.
    The clearance is that of a scenario run (needlesim.obstacles, tested there against hand cases)."""
    on_path = {"name": "vessel", "kind": "cylinder", "center_mm": [0.0, 4.5, 80.0], "axis": [1.0, 0.0, 0.0],
               "radius_mm": 1.5, "length_mm": 20.0}
    env = NeedleSteering3DEnv(engine="model", obstacles=[on_path], sensor_noise=False)
    _, rewards, infos = rollout(env, 0, lambda k: np.zeros(3, np.float32))
    clearance = np.array([info["min_obstacle_clearance_mm"] for info in infos])
    assert clearance[0] > 10.0 and infos[-1]["final"]["min_obstacle_clearance_mm"] == pytest.approx(clearance.min())
    assert clearance.min() < -1.0 and sum(info["reward_obstacle"] for info in infos[1:]) < -10.0
    assert [(o["name"], o["kind"], list(o["center_mm"])) for o in infos[0]["obstacles"]] == [
        ("vessel", "cylinder", [0.0, 4.5, 80.0])]
    away = NeedleSteering3DEnv(engine="model", sensor_noise=False, obstacles=[
        {"name": "bone", "kind": "box", "center_mm": [0.0, -8.0, 80.0], "half_size_mm": [1.5, 1.5, 1.5]}])
    _, _, infos = rollout(away, 0, lambda k: np.zeros(3, np.float32))
    assert infos[-1]["final"]["min_obstacle_clearance_mm"] > 5.0
    assert all(info["reward_obstacle"] == 0.0 for info in infos[1:])


@pytest.mark.parametrize("obstacles, match", [
    ({"name": "a", "kind": "box"}, "^obstacles must be a list of obstacle tables"),
    ([(0, 0, 1)], r"^obstacles\[0\] must be a table of keys"),
    ([{"kind": "box", "center_mm": [0, 0, 1], "half_size_mm": [1, 1, 1]}], r"^missing key 'obstacles\[0\]\.name'"),
    ([{"name": "a", "kind": "sphere", "center_mm": [0, 0, 1]}], r"^obstacles\[0\]\.kind"),
    ([{"name": "a", "kind": "cylinder", "center_mm": [0, 0, 1], "axis": [1, 0, 0], "length_mm": 5}],
     r"^obstacles\[0\]\.radius_mm must be > 0"),
])
def test_bad_obstacles_name_what_is_wrong(obstacles, match):
    with pytest.raises(ValueError, match=match):
        NeedleSteering3DEnv(engine="model", obstacles=obstacles)


def test_the_scenario_obstacles_are_the_default():
    env = NeedleSteering3DEnv(scenario="beyond/pubic-arch", engine="model", sensor_noise=False)
    assert env.obstacle_names == ("pubic_arch",)
    _, _, infos = rollout(env, 0, lambda k: np.zeros(3, np.float32))
    assert math.isfinite(infos[-1]["final"]["min_obstacle_clearance_mm"])


@pytest.mark.parametrize("kwargs, match", [
    ({"inputs": "lateral"}, "^inputs: not arguments of the 3D env"),
    ({"deflection_weight": 1.0}, "^deflection_weight: not arguments"),
    ({"target_x_range_mm": (-5.0, 5.0)}, "^target_x_range_mm must be"),
    ({"target_y_range_mm": (3.0, 1.0)}, "^target_y_range_mm must be"),
    ({"max_roll_rate_deg_s": 0.0}, "^max_roll_rate_deg_s"),
    ({"line_weight": -1.0}, "^line_weight"),
    ({"bench_options": {"planar": True}}, "^bench_options: the 3D env runs the model bench in both axes"),
    ({"bench_options": {"rotation_speed_deg_s": 90.0}}, r"^bench_options\['rotation_speed_deg_s'\] must be >="),
    ({"engine": "fem"}, "^engine"),
])
def test_bad_arguments_name_what_is_wrong(kwargs, match):
    with pytest.raises(ValueError, match=match):
        NeedleSteering3DEnv(**{"engine": "model", **kwargs})


def test_bad_actions_and_options_name_what_is_wrong():
    env = NeedleSteering3DEnv(engine="model")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"^action must have shape \(3,\) \(guide_force_x_N, guide_force_y_N"):
        env.step(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match="^action must be finite"):
        env.step(np.array([0.0, np.nan, 0.0], np.float32))
    *_, info = env.step(np.array([2.0, 0.0, 0.0], np.float32))
    assert info["action_clipped"]
    with pytest.raises(ValueError, match=r"^options\['target_xy_mm'\] must be \(x, y\)"):
        env.reset(seed=0, options={"target_xy_mm": (TIP_X_RANGE_MM + 1.0, 0.0)})
    with pytest.raises(ValueError, match="^options has unknown keys"):
        env.reset(seed=0, options={"target": 1.0})


def test_model_engine_draws_both_side_views():
    env = NeedleSteering3DEnv(engine="model", render_mode="rgb_array", width=300, height=120,
                              obstacles=[{"name": "vessel", "kind": "box", "center_mm": [1.0, 2.0, 50.0],
                                          "half_size_mm": [1.0, 1.0, 1.0]}])
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.array([0.0, 0.0, 1.0], np.float32))
    image = env.render()
    assert image.shape == (120, 300, 3) and image.dtype == np.uint8
    for colour in ((40, 60, 220), (230, 140, 20), (30, 170, 30)):   # target, obstacle, measured tip
        assert np.all(image[:60] == colour, axis=-1).any() and np.all(image[60:] == colour, axis=-1).any()


def test_sim_renders_the_testbed():
    if not has_opengl():
        pytest.skip("no OpenGL backend selected (set MUJOCO_GL=egl)")
    env = NeedleSteering3DEnv(render_mode="rgb_array", width=160, height=96, **SIM)
    env.reset(seed=0)
    env.step(np.zeros(3, np.float32))
    try:
        image = env.render()
    except RuntimeError as error:
        pytest.skip(f"OpenGL unavailable: {error}")
    assert image.shape == (96, 160, 3) and image.dtype == np.uint8 and image.std() > 1.0
