"""The steering environments (needlesim.envs): Gymnasium API, reward, determinism, sensors, errors.

References: Gymnasium's own env checker; the energy model's vectorised replay
(``simulate_insertion``, a separate code path from the stepping model the env runs) for the
unsteered trajectory and the area term; closed-form statistics of the noise model.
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

from needlesim import load_scenario
from needlesim.envs import ENV_IDS, MAX_EPISODE_STEPS, NeedleSteeringEnv, Randomization
from needlesim.envs.needle_steering import (
    CAMERAS,
    GUIDE_FORCE_LIMIT_N,
    OBSERVATIONS,
    REWARD_TERMS,
    TIP_RANGE_MM,
)
from needlesim.models.energy import insertion_depths, simulate_insertion
from needlesim.results import shape_metrics

TIP = OBSERVATIONS.index("tip_mm")
AGE = OBSERVATIONS.index("tip_age_s")
DEPTH = OBSERVATIONS.index("depth_mm")
PHYSICAL = {"action_units": "physical", "observation_units": "physical"}
"""Today's physical units (N and 0..1 actions, mm, s, N, N m observations) for tests that read them."""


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


def has_opengl() -> bool:
    """Whether MuJoCo can render here (tests/test_testbed.py's rule: MUJOCO_GL selects a backend)."""
    return bool(os.environ.get("MUJOCO_GL"))


def check_without_warnings(env, skip_render_check=False):
    """Gymnasium's checker with every warning an error (the env seeded first: the checker's own
    first ``reset()`` has no seed)."""
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with unseeded_noise_allowed():   # the checker resets envs it makes itself without a seed
            check_env(env, skip_render_check=skip_render_check)


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_check_env_passes_for_every_variant(env_id, tmp_path):
    env = gymnasium.make(env_id, engine="model", rerun_path=tmp_path / "check.rrd")
    check_without_warnings(env.unwrapped)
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


def test_unsteered_episode_follows_the_vectorised_model_and_ends_exactly_at_the_final_depth():
    # 0.07 s at 5 mm/s: 0.35 mm steps, 135 / 0.35 is not an integer, so the last step is shorter.
    # The guide holds 0 N with its PID against the needle bending under it: a residual force of
    # up to 0.2 N (as on the sim), so the tip follows the zero-force model within 0.2 mm.
    env = NeedleSteeringEnv("ch6/scenario1", engine="model", control_period_s=0.07, sensor_noise=False,
                            **PHYSICAL)
    scenario = load_scenario("ch6/scenario1")
    obs, info = env.reset(seed=0)
    depths = insertion_depths(140.0, 0.35, 5.0)
    assert depths.size == math.ceil(135.0 / 0.35)
    tips, forces, steps, deflection, done = [], [], 0, 0.0, False
    while not done:
        assert steps < depths.size
        obs, _reward, done, _, info = env.step(np.zeros(2, np.float32))
        tips.append(info["tip_mm"])
        forces.append(info["lateral_force_N"])
        deflection += info["reward_deflection"]
        steps += 1
    assert steps == depths.size and obs[DEPTH] == 140.0
    reference = simulate_insertion(depths, 0.0, scenario.tissue.tip_force_N, tissue_mm=36.0,
                                   guide_mm=27.0, layers=16.24, EI_Nm2=scenario.needle.EI_Nm2,
                                   pre_insertion_mm=5.0, path_rule=scenario.tissue.path_rule,
                                   path_relaxation_mm=(scenario.tissue.path_relaxation_mm
                                                       if scenario.tissue.path_rule == "tip_relaxation" else None),
                                   bevel_length_mm=scenario.needle.bevel_length_mm, shape_spacing_mm=1.0)
    assert np.max(np.abs(forces)) < 0.2
    np.testing.assert_allclose(tips, reference.tip_mm, atol=0.2)
    increments = np.diff(np.concatenate(([5.0], depths)))
    assert deflection == pytest.approx(-np.sum(np.abs(tips) * increments), rel=1e-9)
    area = shape_metrics(reference.shape_z_mm, reference.shape_u_mm, entry_mm=36.0)["area_mm2"]
    assert info["reward_area"] == pytest.approx(-area, rel=0.02)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, np.float32))


def test_ultrasound_tip_is_the_trackers_and_held_between_frames():
    # the tracker reads the plane 1 mm behind the tip (sensor_chain.PROBE_OFFSET_MM), so the reading
    # trails the tip by the needle's slope there (under 0.2 mm here), plus the tracker's error
    env = NeedleSteeringEnv(engine="model", control_period_s=0.1, **PHYSICAL)
    obs, _ = env.reset(seed=1)
    errors = []
    for _ in range(250):
        obs, _, _, _, info = env.step(np.zeros(2, np.float32))
        errors.append(obs[TIP] - info["tip_mm"])
    assert np.max(np.abs(errors)) < 0.3 and np.std(errors) < 0.1
    fast = NeedleSteeringEnv(engine="model", control_period_s=0.02, **PHYSICAL)
    obs, _ = fast.reset(seed=1)
    tips, ages = [], []
    for _ in range(50):
        obs, *_ = fast.step(np.zeros(2, np.float32))
        tips.append(obs[TIP]), ages.append(obs[AGE])
    assert np.all(np.array(ages) < 0.05 + 1e-12) and max(ages) > 0.01
    changes = np.count_nonzero(np.diff(tips))
    assert changes <= 50 * 0.02 * 20 + 1        # at most one new frame per 0.05 s


@pytest.mark.parametrize("units, requests", [
    ("physical", [0, 1, 1, 0.5, 0.49, 1, 0, 0]),            # a request: >= 0.5
    ("normalized", [-1, 1, 1, 0.01, 0, 1, -1, -1]),         # a request: > 0 (zero: none)
])
def test_rotation_request_is_edge_triggered(units, requests):
    env = NeedleSteeringEnv(engine="model", sensor_noise=False, action_units=units,
                            observation_units="physical")
    env.reset(seed=0)
    rotations = []
    for request in requests:
        obs, _, _, _, info = env.step(np.array([0.0, request], np.float32))
        rotations.append((obs[OBSERVATIONS.index("rotations")], obs[OBSERVATIONS.index("bevel_sign")]))
    assert [r for r, _ in rotations] == [0, 1, 1, 1, 1, 2, 2, 2]
    # the encoder turns at 180 degrees per 15 mm of ramp (ch6/control4), 6 degrees per 0.1 s step,
    # toward 180 after the first request and 360 after the second
    np.testing.assert_allclose([s for _, s in rotations], np.cos(np.radians([0, 6, 12, 18, 24, 30, 36, 42])),
                               atol=1e-9)
    assert info["bevel_sign"] == pytest.approx(math.cos(math.radians(42.0)))


def test_invalid_actions_raise_or_are_clipped_without_touching_the_state():
    env = NeedleSteeringEnv(engine="model", sensor_noise=False, **PHYSICAL)
    twin = NeedleSteeringEnv(engine="model", sensor_noise=False, **PHYSICAL)
    env.reset(seed=0), twin.reset(seed=0)
    for bad, match in (([math.nan, 0.0], "finite"), ([0.0, math.inf], "finite"), ([1.0], "shape"),
                       ("left", "shape")):
        with pytest.raises(ValueError, match=match):
            env.step(bad)
    obs, reward, *_, info = env.step(np.array([25.0, 0.0]))
    twin_obs, twin_reward, *_, twin_info = twin.step(np.array([10.0, 0.0]))
    assert info["action_clipped"] and not twin_info["action_clipped"]
    assert np.array_equal(obs, twin_obs) and reward == twin_reward
    assert info["lateral_force_N"] == twin_info["lateral_force_N"] and env._backend.bench.guide_setpoint_N[1] == 10.0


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
    with pytest.raises(ValueError, match="bench_options"):
        gymnasium.make("needlesim/NeedleSteering-v0", engine="model", bench_options={"n_segments": 20})


@pytest.mark.parametrize("kwargs, name", [
    ({"control_period_s": -0.1}, "control_period_s"), ({"inputs": "both_hands"}, "inputs"),
    ({"max_force_N": 0.0}, "max_force_N"), ({"rotation_weight": -1.0}, "rotation_weight"),
    ({"engine": "fem"}, "engine"), ({"render_mode": "human"}, "render_mode"),
    ({"randomization": {"tip_force_N": (0.5, 0.1)}}, "tip_force_N"),
    ({"randomization": {"stiffness": (1, 2)}}, "randomization"), ({"scenario": "ch3/sec333-tissue1"}, "scenario"),
    ({"action_units": "newtons"}, "action_units"), ({"observation_units": "raw"}, "observation_units"),
    ({"width": 0}, "width"), ({"height": 2.5}, "height"), ({"camera_id": 2}, "camera_id"),
    ({"camera_name": "top"}, "camera_name"), ({"camera_name": "probe"}, "camera_name"),   # model: side only
    ({"engine": "sim", "camera_name": "side", "camera_id": 0}, "camera_name, camera_id"),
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


def test_applied_bevel_follows_the_rotation_servo():
    # reference: the servo's command angle stepped here, 6 degrees per 0.1 s toward 180 degrees per
    # request (15 mm ramp at 5 mm/s); the model bench's bevel is at the base angle (no torsion)
    env = NeedleSteeringEnv(engine="model", sensor_noise=False, **PHYSICAL)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    target, angle, signs, expected, done = 0.0, 0.0, [], [], False
    while not done:
        request = float(rng.random() < 0.3)
        _, _, done, _, info = env.step(np.array([0.0, request], np.float32))
        target += 180.0 if info["rotated"] else 0.0
        angle += min(max(target - angle, -6.0), 6.0)
        signs.append(info["bevel_sign"]), expected.append(math.cos(math.radians(angle)))
    assert sum(1 for s in signs if s < 0) > 20
    np.testing.assert_allclose(signs, expected, atol=1e-9)


def test_the_same_actions_on_both_engines_give_the_same_observations():
    """One sensor chain and one guide controller on both engines (needlesim.bench): with the
    noise off, the observation rows agree to the engines' physics, here within the issue's
    tolerances (0.1 mm, 0.05 N, 0.005 N m) over a whole default episode with two force switches
    and a rotation (measured: tip 0.029 mm, guide 0.012 N, base force 0.0005 N)."""
    def action(k):
        force = -1.0 if k < 80 else (0.5 if k < 160 else 0.0)
        return np.array([force, 1.0 if k == 120 else 0.0], np.float32)

    rows = {}
    for engine in ("model", "sim"):
        env = NeedleSteeringEnv(engine=engine, sensor_noise=False, **PHYSICAL)
        obs, _ = env.reset(seed=0)
        observed, done, k = [obs], False, 0
        while not done:
            obs, _, done, _, _ = env.step(action(k))
            observed.append(obs)
            k += 1
        rows[engine] = np.array(observed)
    difference = np.abs(rows["model"] - rows["sim"]).max(axis=0)
    limits = {"depth_mm": 0.1, "tip_mm": 0.1, "tip_age_s": 1e-9, "base_force_N": 0.05, "base_moment_Nm": 0.005,
              "guide_force_N": 0.05, "bevel_sign": 0.01, "rotations": 0.0}
    assert set(limits) == set(OBSERVATIONS)
    for name, limit in limits.items():
        assert difference[OBSERVATIONS.index(name)] <= limit, name


# ------------------------------------------------------------------ engine="sim" (MuJoCo testbed)
# Short insertions keep these fast: 30 mm at 20 segments (about 0.1 s of CPU per episode).
SIM_DEPTH_MM = 30.0
SIM_OPTIONS = {"n_segments": 20}


def sim_scenario(**overrides):
    return load_scenario("ch6/control4", overrides={"insertion.depth_mm": SIM_DEPTH_MM, **overrides})


def sim_env(env_id="needlesim/NeedleSteering-v0", **kwargs):
    kwargs.setdefault("scenario", sim_scenario())
    kwargs.setdefault("bench_options", SIM_OPTIONS)
    return gymnasium.make(env_id, engine="sim", **kwargs).unwrapped


def test_default_engine_is_the_sim():
    assert NeedleSteeringEnv(sim_scenario(), bench_options=SIM_OPTIONS).engine == "sim"


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_sim_check_env_passes_for_every_variant(env_id, tmp_path):
    # the rgb_array mode renders a MuJoCo camera: checked where an OpenGL backend is selected
    env = sim_env(env_id, rerun_path=tmp_path / "check.rrd")
    check_without_warnings(env, skip_render_check=not has_opengl())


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
    env = sim_env(randomize=True, **PHYSICAL)
    obs_a, rew_a, info_a = rollout(env, seed=7)
    rollout(env, seed=8)                                   # another tissue: the testbed is rebuilt
    obs_b, rew_b, info_b = rollout(env, seed=7)
    fresh = sim_env(randomize=True, **PHYSICAL)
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
    nominal = sim_env(**PHYSICAL)
    obs_f, _, info_f = rollout(nominal, seed=1)
    obs_g, _, info_g = rollout(nominal, seed=2)
    assert not np.array_equal(obs_f[:, TIP], obs_g[:, TIP])
    true_f, true_g = (np.array([i["tip_mm"] for i in info]) for info in (info_f, info_g))
    assert np.max(np.abs(true_f - true_g)) < 0.02 < np.max(np.abs(obs_f[:, TIP] - obs_g[:, TIP]))


def test_sim_episode_has_the_nominal_steps_and_ends_at_the_final_depth():
    env = sim_env(sensor_noise=False, **PHYSICAL)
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
    bench = env._backend.bench   # the depth row is the stage encoder, saturated at the range
    assert obs[DEPTH] == min(5.0 + bench.sensors["carriage_mm"], SIM_DEPTH_MM)
    assert SIM_DEPTH_MM - 1e-3 <= bench.depth_mm <= SIM_DEPTH_MM     # the tip itself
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
                                   path_relaxation_mm=(env.scenario.tissue.path_relaxation_mm
                                                       if env.scenario.tissue.path_rule == "tip_relaxation" else None),
                                   bevel_length_mm=env.scenario.needle.bevel_length_mm)
    # 20 segments: the testbed's discretisation (tests/test_testbed.py) leaves about 0.08 mm here
    assert step_info["final"]["tip_final_mm"] == pytest.approx(reference.tip_mm[-1], abs=0.12)
    testbed_scenario = env._backend.bench.scenario
    assert testbed_scenario.setup.template_to_tissue_mm == options["template_to_tissue_mm"]
    assert testbed_scenario.setup.guide_to_tissue_mm == pytest.approx(9.0)


def test_sim_observations_are_the_testbed_sensors():
    # 2.5 mm ramp: the rotation servo turns 180 degrees in 0.5 s (five steps)
    env = sim_env(scenario=sim_scenario(**{"steering.rotation_ramp_mm": 2.5}), sensor_noise=False,
                  **PHYSICAL)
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
    noisy = sim_env(**PHYSICAL)
    obs, _ = noisy.reset(seed=0)
    obs, _, _, _, info = noisy.step(np.array([-2.0, 0.0], np.float32))
    assert obs[OBSERVATIONS.index("guide_force_N")] != info["lateral_force_N"]


def test_sim_invalid_arguments_name_the_argument():
    with pytest.raises(ValueError, match="control_period_s"):
        sim_env(control_period_s=0.105)
    with pytest.raises(ValueError, match="sensor_noise"):
        sim_env(sensor_noise="noisy")
    with pytest.raises(ValueError, match="bench_options"):
        sim_env(bench_options=[("n_segments", 20)])
    with pytest.raises(ValueError, match="n_segments"):
        NeedleSteeringEnv(sim_scenario(), bench_options={"n_segments": 2}).reset(seed=0)


# ------------------------------------------------------------------ units, ranges, registration
def test_normalized_and_physical_units_run_the_same_episode():
    # reference: the physical convention (today's N / 0..1 actions, mm/s/N observations)
    physical = NeedleSteeringEnv(engine="model", randomize=True, **PHYSICAL)
    normalized = NeedleSteeringEnv(engine="model", randomize=True)
    assert np.array_equal(normalized.action_space.low, [-1, -1]) and np.array_equal(normalized.action_space.high, [1, 1])
    assert np.array_equal(physical.action_space.low, [-10, 0]) and np.array_equal(physical.action_space.high, [10, 1])
    assert np.array_equal(normalized.observation_space.low, [0, -1, 0, -1, -1, -1, -1, 0])
    assert np.all(normalized.observation_space.high == 1.0)
    scale = normalized.observation_scale                 # d_final, 16 mm, 1 s, 20 N, 1 N m, 20 N, 1, 135
    np.testing.assert_array_equal(scale, [140.0, 16.0, 1.0, 20.0, 1.0, 20.0, 1.0, 135.0])
    np.testing.assert_allclose(physical.observation_space.high, scale)
    obs_p, info_p = physical.reset(seed=4)
    obs_n, info_n = normalized.reset(seed=4)
    assert info_n["action_units"] == "normalized" and info_p["action_units"] == "physical"
    np.testing.assert_array_equal(info_n["action_scale"], [10.0, 0.5])
    np.testing.assert_array_equal(info_n["action_offset"], [0.0, 0.5])
    rng = np.random.default_rng(0)
    for _ in range(120):
        force, request = rng.uniform(-8.0, 8.0), bool(rng.random() < 0.2)
        obs_p, reward_p, *_, step_p = physical.step(np.array([force, float(request)], np.float32))
        obs_n, reward_n, *_, step_n = normalized.step(np.array([force / 10.0, 1.0 if request else -1.0], np.float32))
        # the guide's PID loop turns the units' round-off into differences of about 1e-7
        np.testing.assert_allclose(info_n["observation_offset"] + info_n["observation_scale"] * obs_n, obs_p,
                                   rtol=1e-5, atol=1e-6)
        assert step_n["rotated"] == step_p["rotated"]
        assert step_n["lateral_force_N"] == pytest.approx(step_p["lateral_force_N"], rel=1e-5, abs=1e-6)
        assert reward_n == pytest.approx(reward_p, rel=1e-5)
    assert physical.action_from_command(-3.0, True).tolist() == [-3.0, 1.0]
    assert normalized.action_from_command(-3.0, True).tolist() == pytest.approx([-0.3, 1.0])
    assert normalized.action_from_command(2.0, False).tolist() == pytest.approx([0.2, -1.0])


def test_readings_saturate_at_the_documented_ranges():
    # a soft tissue pushed toward +y by the full guide force: the tip leaves the 16 mm field of view
    env = NeedleSteeringEnv(engine="model", sensor_noise=False)
    obs, info = env.reset(seed=0, options={"layers": [(0.0, 8.0)]})
    assert not info["observation_clipped"] and np.all(env.observation_space.contains(obs))
    done, seen = False, []
    while not done:
        obs, _, done, _, info = env.step(np.array([1.0, -1.0], np.float32))
        assert env.observation_space.contains(obs)
        seen.append((info["tip_mm"], obs[TIP], obs[AGE], info["observation_clipped"]))
    # beyond the image's half width the tracker loses the needle: the reading holds its last
    # detection near the edge while the frame ages, saturating at the age row's 1 s
    beyond = [(reading, age) for tip, reading, age, _ in seen if tip > TIP_RANGE_MM + 0.5]
    assert beyond and all(reading > 0.9 for reading, _ in beyond) and beyond[-1][1] == 1.0
    inside = [clipped for tip, _, _, clipped in seen if abs(tip) < 10.0]
    assert inside and not any(inside)
    assert obs[DEPTH] == 1.0                                   # the final depth is the depth row's scale


def test_ranges_follow_the_testbed_they_describe():
    from needlesim.scene import GUIDE_MAX_FORCE_N
    from needlesim.sensor_chain import ULTRASOUND_FIELD_MM
    import mujoco
    assert TIP_RANGE_MM == ULTRASOUND_FIELD_MM[1] / 2 and GUIDE_FORCE_LIMIT_N == GUIDE_MAX_FORCE_N
    env = sim_env()
    env.reset(seed=0)
    model = env._backend.bench.model
    assert [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name) for name in CAMERAS] == [0, 1]
    assert NeedleSteeringEnv(engine="model", max_force_N=15.0).observation_scale[5] == 30.0


FRESH_INTERPRETER = """
import sys, gymnasium, numpy as np
assert not any(name.startswith("needlesim") for name in sys.modules)
env = gymnasium.make("needlesim.envs:needlesim/NeedleSteering-v0", engine="model", sensor_noise=False)
print(env.spec.max_episode_steps)
env.reset(seed=0)
steps, done = 0, False
while not done:
    _, _, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
    steps, done = steps + 1, terminated or truncated
print(steps, terminated, truncated)
short = gymnasium.make("needlesim/NeedleSteering-v0", engine="model", max_episode_steps=10)
short.reset(seed=0)
for _ in range(10):
    *_, terminated, truncated, _ = short.step(np.zeros(2, np.float32))
print(terminated, truncated)
"""


def test_ids_are_made_in_a_fresh_interpreter_with_a_time_limit_that_never_cuts_a_default_episode(tmp_path):
    import subprocess
    import sys
    # run outside the checkout: ``python -c`` puts its folder first on sys.path, and the source tree's
    # needlesim/ (without the wheel's needlesim.scenarios) would shadow a regular install
    result = subprocess.run([sys.executable, "-c", FRESH_INTERPRETER], capture_output=True, text=True,
                            timeout=120, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == [str(MAX_EPISODE_STEPS), "270", "True", "False", "False", "True"]
    assert all(gymnasium.spec(env_id).max_episode_steps == MAX_EPISODE_STEPS for env_id in ENV_IDS)


def test_sim_renders_the_testbed_cameras():
    if not has_opengl():
        pytest.skip("no OpenGL backend selected (set MUJOCO_GL=egl)")
    images = {}
    for key, camera in (("side", {}), ("probe", {"camera_name": "probe"}), ("probe_id", {"camera_id": 1})):
        env = sim_env(render_mode="rgb_array", width=160, height=96, **camera)
        env.reset(seed=0)
        for _ in range(10):
            env.step(np.zeros(2, np.float32))
        try:
            images[key] = env.render()
        except RuntimeError as error:
            pytest.skip(f"OpenGL unavailable: {error}")
    for image in images.values():
        assert image.shape == (96, 160, 3) and image.dtype == np.uint8 and image.std() > 1.0
    assert np.array_equal(images["probe"], images["probe_id"]) and not np.array_equal(images["side"], images["probe"])
    with pytest.raises(RuntimeError, match="reset"):
        sim_env(render_mode="rgb_array").render()


def test_model_engine_draws_its_side_view_at_the_asked_size():
    env = NeedleSteeringEnv(engine="model", render_mode="rgb_array", width=300, height=100)
    env.reset(seed=0)
    image = env.render()
    assert image.shape == (100, 300, 3) and image.dtype == np.uint8 and len(np.unique(image.reshape(-1, 3), axis=0)) > 4


@pytest.mark.parametrize("engine", ["model", "sim"])
def test_stable_baselines3_checker_passes_without_warnings(engine):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker",
                                      reason="stable-baselines3 is not installed")
    env = sim_env() if engine == "sim" else gymnasium.make("needlesim/NeedleSteering-v0", engine="model").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with unseeded_noise_allowed():   # the checker resets envs it makes itself without a seed
            sb3_checker.check_env(env)


def test_step_and_render_after_close_ask_for_reset_and_reset_starts_again():
    env = NeedleSteeringEnv(engine="model", render_mode="rgb_array")
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape, np.float32)
    env.step(action)
    env.close()
    with pytest.raises(RuntimeError, match=r"closed\); call reset\(\)"):
        env.step(action)
    with pytest.raises(RuntimeError, match="render: call reset"):
        env.render()
    env.reset(seed=0)
    observation, *_ = env.step(action)
    assert np.all(np.isfinite(observation)) and env.render().ndim == 3
    env.close()
    env.close()                                   # closing twice is harmless
