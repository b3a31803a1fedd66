"""The Section 9.1 controllers: the adaptive MPC (on-line K and F_t) and on-line Chapter 4 steering.

References: the episode's true tissue (the identification must find it on a noise-free episode
whose physics the controller's model matches: the thesis's tissue physics, the nominal geometry,
one layer), the offline Chapter 4 procedure on the true unrotated trajectory
(``fit_bicycle`` + ``optimal_rotation_depth``, as :mod:`needlesim.experiments.bicycle` does), the
unsteered insertion and the non-adaptive MPC. Bounds set after measuring (noise-free, the model
bench's tracker on its pixel image): K within 1.5 % and F_t within 0.1 % at the final depth for
K = 30 and 8 kPa (the first identification, at 15 mm, is 56 % and 82 % off in K); the online
rotation depth within one Algorithm 4.1 grid step (2 mm) of the offline fit to the true trajectory
up to that depth, and 2 to 6 mm from the fit to the whole unrotated insertion (the trajectory is
not one arc: its fitted curvature grows with depth), the final tip 0.8 to 1.0 mm against 7.1 to
15.5 mm unsteered; the MPC ends 1.63 mm off on the stiff tissue, the adaptive MPC 0.64 mm.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import needlesim.envs  # noqa: F401
from needlesim import load_scenario
from needlesim.controllers import (
    DEFAULT_ENV,
    AdaptiveModelPredictive,
    ModelPredictive,
    NoSteering,
    OnlineBicycle,
    make_controller,
)
from needlesim.envs.needle_steering import DEFAULT_SCENARIO
from needlesim.evaluate import evaluate
from needlesim.experiments.bicycle import start_reference
from needlesim.models.bicycle import fit_bicycle, optimal_rotation_depth
from controller_episodes import episode  # see tests/controller_episodes.py
from thesis_physics import THESIS_PHYSICS  # see tests/thesis_physics.py

SCENARIO = load_scenario(DEFAULT_SCENARIO, THESIS_PHYSICS)


def make_env(env_id="needlesim/NeedleSteering-v0", **kwargs):
    return gymnasium.make(env_id, engine="model", scenario=SCENARIO, **kwargs).unwrapped


@pytest.mark.parametrize("stiffness_kPa, tip_force_N", [(30.0, 0.45), (8.0, 0.15)])
def test_adaptive_mpc_identifies_the_episodes_stiffness_and_tip_force(stiffness_kPa, tip_force_N):
    env = make_env(sensor_noise=False)
    controller = AdaptiveModelPredictive()
    episode(env, controller, options={"layers": [(0.0, stiffness_kPa)], "tip_force_N": tip_force_N})
    first, last = controller.identifications[0], controller.identifications[-1]
    K_first, K_last = first.layers[0][1], last.layers[0][1]
    assert abs(K_first - stiffness_kPa) > 0.3 * stiffness_kPa       # it starts off (nominal 16.24)
    assert abs(K_last - stiffness_kPa) < 0.03 * stiffness_kPa
    assert controller.layers_estimate == last.layers
    assert abs(last.tip_force_N - tip_force_N) < 0.02 * tip_force_N
    assert abs(controller.tip_force_estimate_N - tip_force_N) < 0.05 * tip_force_N   # on the model
    assert last.rms_mm < 0.1 and last.depth_mm > 130.0              # the tracker's 0.064 mm pixel
    assert len(controller.identifications) == 25                    # every 5 mm from 15 mm


def test_adaptive_mpc_beats_the_mpc_on_a_mismatched_tissue():
    env = make_env(sensor_noise=False)
    options = {"layers": [(0.0, 30.0)], "tip_force_N": 0.45}
    adaptive, _, _ = episode(env, AdaptiveModelPredictive(), options=options)
    fixed, _, _ = episode(env, ModelPredictive(), options=options)
    assert abs(adaptive["tip_final_mm"]) < 0.6 * abs(fixed["tip_final_mm"])
    assert adaptive["area_mm2"] < fixed["area_mm2"] and adaptive["rotations"] <= 2


def offline_rotation_depth(depth_mm, tip_mm, final_depth_mm):
    """Chapter 4 offline [mm]: the bicycle fitted to an unrotated trajectory (from its start, offsets
    from the start position), Algorithm 4.1 for the target on the line at ``final_depth_mm``."""
    start = start_reference(depth_mm, tip_mm)
    fit = fit_bicycle(depth_mm - depth_mm[0], tip_mm - start)
    return depth_mm[0] + optimal_rotation_depth(fit.l_mm, fit.phi_rad, fit.theta0_rad,
                                                final_depth_mm - depth_mm[0], -start)


@pytest.mark.parametrize("options", [{}, {"layers": [(0.0, 30.0)], "tip_force_N": 0.45},
                                     {"layers": [(0.0, 8.0)], "tip_force_N": 0.15}])
def test_online_bicycle_rotates_once_at_the_offline_optimal_depth_of_the_true_fit(options):
    env = make_env("needlesim/NeedleSteeringRotation-v0", sensor_noise=False)
    unsteered, _, tips = episode(env, NoSteering(), options=options)
    _, info = env.reset(seed=0, options=options)
    depth = np.concatenate(([info["pre_insertion_mm"]], info["step_depths_mm"]))
    controller = OnlineBicycle()
    steered, _, _ = episode(env, controller, options=options)
    rotation = controller.rotation_depth_mm
    assert steered["rotations"] == 1 and rotation is not None
    assert controller.predictions[-1][1] <= rotation + 1e-9 and controller.predictions[0][0] >= 40.0
    # the fit of the ultrasound frames so far gives what the true trajectory so far gives ...
    known = depth <= rotation + 1e-9
    assert abs(rotation - offline_rotation_depth(depth[known], tips[known], depth[-1])) <= 2.0
    # ... and what the whole unrotated insertion gives, within what the arc model explains
    assert abs(rotation - offline_rotation_depth(depth, tips, depth[-1])) <= 8.0
    assert abs(steered["tip_final_mm"]) < 0.15 * abs(unsteered["tip_final_mm"])


@pytest.mark.parametrize("name", ["adaptive_mpc", "online_bicycle"])
def test_new_controllers_beat_no_steering_from_observations_only(name):
    env = make_env(DEFAULT_ENV[name], randomize=True)
    controller = make_controller(name)          # one instance: a reset starts afresh
    for seed in (0, 1):
        free, _, _ = episode(env, NoSteering(), seed=seed)
        steered, actions, _ = episode(env, controller, seed=seed)
        assert abs(steered["tip_final_mm"]) < 0.25 * abs(free["tip_final_mm"])
    _, without_truth, _ = episode(env, make_controller(name), seed=1, hide_truth=True)
    assert np.array_equal(actions, without_truth)


def test_evaluate_runs_the_new_controllers_and_their_arguments_are_checked():
    result = evaluate("online_bicycle", episodes=1, seed=3, workers=1, verbose=False,
                      env_engine="model")
    assert result.env_id == "needlesim/NeedleSteeringRotation-v0" and result.rows[0]["rotations"] == 1
    for kwargs, name in (({"stiffness_scales": (0.5, 1.0, 2.0)}, "stiffness_scales"),
                         ({"stiffness_scales": (1.0, 0.5, 2.0)}, "stiffness_scales"),
                         ({"identify_every_mm": 0.0}, "identify_every_mm"),
                         ({"first_identification_mm": -1.0}, "first_identification_mm"),
                         ({"stiffness_prior_weight": -1.0}, "stiffness_prior_weight"),
                         ({"rotation_budget": -1}, "rotation_budget")):
        with pytest.raises(ValueError, match=name):
            AdaptiveModelPredictive(**kwargs)
    for kwargs, name in (({"grid_mm": 0.0}, "grid_mm"), ({"refit_every_mm": -1.0}, "refit_every_mm"),
                         ({"reset_heading": "yes"}, "reset_heading"),
                         ({"target_offset_mm": np.nan}, "target_offset_mm")):
        with pytest.raises(ValueError, match=name):
            OnlineBicycle(**kwargs)
