"""The steering envs' image observations (observation_mode "image" and "both"): spaces, checker,
the needle in the image, determinism, cost discipline, errors.

References: the sensor chain's own frame (its float image, its tracker's detection mapped to pixels
through the probe geometry) and the vector mode's episode with the same seed.
"""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from conftest import unseeded_noise_allowed
from test_envs import SIM_OPTIONS, check_without_warnings, sim_env  # see tests/test_envs.py

from needlesim import load_scenario
from needlesim.envs import NeedleSteeringEnv
from needlesim.envs.needle_steering import OBSERVATION_MODES, OBSERVATIONS, ultrasound_image_shape

TIP = OBSERVATIONS.index("tip_mm")


def blob_centre_px(image: np.ndarray) -> tuple[float, float]:
    """Median (row, col) of the image's saturated pixels (the needle disc's core)."""
    rows, cols = np.nonzero(image[:, :, 0] >= 250)
    assert rows.size >= 20
    return float(np.median(rows)), float(np.median(cols))


def steer_and_look(env, seed, steps, action):
    """``steps`` steps of ``action``; per step the image observation, the frame, its geometry."""
    obs, _ = env.reset(seed=seed)
    seen = []
    for _ in range(steps):
        obs, *_ = env.step(action)
        image = obs["image"] if isinstance(obs, dict) else obs
        assert env.observation_space.contains(obs)
        bench = env._backend.bench
        seen.append((image, bench.ultrasound, bench.ultrasound_geometry))
    return seen


@pytest.mark.parametrize("mode", ["image", "both"])
def test_check_env_passes_with_images_on_the_model_engine(mode):
    check_without_warnings(gymnasium.make("needlesim/NeedleSteering-v0", engine="model",
                                          observation_mode=mode).unwrapped)


def test_check_env_passes_with_images_on_the_sim_engine():
    check_without_warnings(sim_env(observation_mode="both"), skip_render_check=True)


def test_image_space_is_the_probe_geometry_in_uint8():
    env = NeedleSteeringEnv(engine="model", observation_mode="image")
    obs, _ = env.reset(seed=0)
    geometry = env._backend.bench.ultrasound_geometry
    assert env.observation_space.shape == ultrasound_image_shape(env.scenario) == (*geometry.shape_px, 1)
    assert geometry.shape_px == (125, 500)
    assert env.observation_space.dtype == np.uint8 and obs.dtype == np.uint8
    assert np.all(env.observation_space.low == 0) and np.all(env.observation_space.high == 255)
    frame = env._backend.bench.ultrasound
    np.testing.assert_array_equal(obs[:, :, 0], np.rint(frame.image * 255.0).astype(np.uint8))
    # the shape follows the scenario's pixel size as the sensor chain's probe does
    coarse = load_scenario("ch6/control4", overrides={"sensors.ultrasound_pixel_mm": 0.1})
    env = NeedleSteeringEnv(coarse, engine="model", observation_mode="image")
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape == (80, 320, 1)
    assert env._backend.bench.ultrasound_geometry.shape_px == (80, 320)


@pytest.mark.parametrize("engine", ["model", "sim"])
def test_the_image_shows_the_needle_where_the_tracker_found_it(engine):
    # pushed toward -y, the needle crosses 35 to 50 columns of the image; the median of its saturated
    # core sits on the tracker's detection (which thresholds the same image) within 2 px, 0.13 mm,
    # a fifth of the needle's radius (measured: 1.4 px; the median of whole pixels moves in halves)
    if engine == "sim":
        env = sim_env(observation_mode="image")
        steps = 40
    else:
        env = NeedleSteeringEnv(engine="model", observation_mode="both")
        steps = 60
    seen = steer_and_look(env, seed=3, steps=steps, action=np.array([-0.8, -1.0], np.float32))
    columns = []
    for image, frame, geometry in seen[5:]:
        assert frame.detected_xy_mm is not None
        row, col = geometry.pixel_of(*frame.detected_xy_mm)
        blob_row, blob_col = blob_centre_px(image)
        assert abs(blob_row - row) <= 2.0 and abs(blob_col - col) <= 2.0
        columns.append(blob_col)
    assert columns[0] - columns[-1] > 30                     # it moved across the image, toward -y


def test_images_are_lazy_and_both_keeps_the_vector_episode():
    vector = NeedleSteeringEnv(engine="model", randomize=True)
    both = NeedleSteeringEnv(engine="model", randomize=True, observation_mode="both")
    rng = np.random.default_rng(2)
    obs_v, _ = vector.reset(seed=5)
    obs_b, _ = both.reset(seed=5)
    images = []
    for _ in range(40):
        action = rng.uniform(-1, 1, 2).astype(np.float32)
        obs_v, reward_v, *_ = vector.step(action)
        obs_b, reward_b, *_ = both.step(action)
        assert np.array_equal(obs_v, obs_b["vector"]) and reward_v == reward_b
        # the vector mode never renders the frame's image (UltrasoundFrame.image is a cached property)
        assert "image" not in vars(vector._backend.bench.ultrasound)
        images.append(obs_b["image"])
    assert "image" in vars(both._backend.bench.ultrasound)
    assert not np.array_equal(images[0], images[-1])
    # same seed, same images
    both.reset(seed=5)
    rng = np.random.default_rng(2)
    for image in images:
        obs_b, *_ = both.step(rng.uniform(-1, 1, 2).astype(np.float32))
        assert np.array_equal(obs_b["image"], image)


def test_image_mode_errors_name_the_argument():
    with pytest.raises(ValueError, match="observation_mode"):
        NeedleSteeringEnv(engine="model", observation_mode="pixels")
    with pytest.raises(ValueError, match="observation_mode"):
        NeedleSteeringEnv(engine="model", observation_mode="image", bench_options={"ultrasound": False})
    assert set(OBSERVATION_MODES) == {"vector", "image", "both"}


@pytest.mark.parametrize("mode", ["image", "both"])
def test_stable_baselines3_checker_takes_the_image_spaces(mode):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker",
                                      reason="stable-baselines3 is not installed")
    from stable_baselines3.common.preprocessing import is_image_space
    env = NeedleSteeringEnv(engine="model", observation_mode=mode)
    env.reset(seed=0)   # the checker's own first reset() has no seed
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with unseeded_noise_allowed():   # the checker resets envs it makes itself without a seed
            sb3_checker.check_env(env)
    space = env.observation_space if mode == "image" else env.observation_space["image"]
    assert is_image_space(space, check_channels=True)        # CnnPolicy's image, no options
