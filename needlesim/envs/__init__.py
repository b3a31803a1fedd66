"""Gymnasium environments for needle-steering controllers (thesis Chapters 6 and 7).

``import needlesim.envs`` registers (documentation: :mod:`needlesim.envs.needle_steering`)::

    gymnasium.make("needlesim/NeedleSteering-v0")            # lateral force and rotation
    gymnasium.make("needlesim/NeedleSteeringLateral-v0")     # lateral force only
    gymnasium.make("needlesim/NeedleSteeringRotation-v0")    # rotation only
    gymnasium.make("needlesim/NeedleSteeringGoal-v0")        # goal-conditioned (Dict observations,
                                                             # compute_reward, also on the made env:
                                                             # goal_methods; needle_steering_goal)
    gymnasium.make("needlesim/NeedleSteering3D-v0")          # both lateral axes: 2-axis guide force and
                                                             # roll rate, a target (x*, y*) at the final
                                                             # depth, optional obstacles (needle_steering_3d)

Keyword arguments of :class:`NeedleSteeringEnv` pass through ``gymnasium.make``, e.g.
``scenario="ch6/scenario1"``, ``engine="sim"`` (default) or ``"model"``,
``bench_options={"n_segments": 20}``, ``control_period_s=0.1``, ``randomize=True``,
``action_units="physical"``, ``observation_mode="image"`` (the ultrasound image) or ``"both"``.

Without importing needlesim first, name the module in the id, Gymnasium's way (Gymnasium 1.x
dropped the ``gymnasium.envs`` entry-point plugins of 0.x, so an installed package cannot
register ids by itself)::

    gymnasium.make("needlesim.envs:needlesim/NeedleSteering-v0")

Time limit: every id's spec (the goal and 3D ids' too, :data:`GOAL_ENV_ID`, :data:`ENV_3D_ID`) has ``max_episode_steps`` = :data:`MAX_EPISODE_STEPS` (1000), so
``gymnasium.make`` wraps the env in :class:`gymnasium.wrappers.TimeLimit`. An episode is one
insertion and ends by itself (``terminated``) after ``ceil((d_final - d_pre) / (v T))`` steps: 270
for the default scenario (135 mm at 5 mm/s, ``T`` = 0.1 s) and for every bundled template
scenario, so the limit never truncates them. A longer episode (a shorter ``control_period_s``, a
slower or deeper insertion; 1000 steps are 0.027 s per step at the default scenario) needs
``gymnasium.make(id, max_episode_steps=N)``, or ``max_episode_steps=-1`` for no limit.
"""

import gymnasium

from needlesim.envs.backends import DEFAULT_ENGINE, ENGINES
from needlesim.envs.needle_steering import DEFAULT_SCENARIO, NeedleSteeringEnv
from needlesim.envs.needle_steering_3d import NeedleSteering3DEnv
from needlesim.envs.needle_steering_goal import NeedleSteeringGoalEnv
from needlesim.envs.randomization import EpisodeParams, Randomization

ENV_IDS = {
    "needlesim/NeedleSteering-v0": "both",
    "needlesim/NeedleSteeringLateral-v0": "lateral",
    "needlesim/NeedleSteeringRotation-v0": "rotation",
}
"""Registered ids of :class:`NeedleSteeringEnv` and their ``inputs``."""

GOAL_ENV_ID = "needlesim/NeedleSteeringGoal-v0"
"""Registered id of :class:`NeedleSteeringGoalEnv` (both inputs; ``inputs=`` picks others)."""

ENV_3D_ID = "needlesim/NeedleSteering3D-v0"
"""Registered id of :class:`NeedleSteering3DEnv`."""

MAX_EPISODE_STEPS = 1000
"""The registered specs' ``max_episode_steps`` (module docstring): 3.7 times the default 270."""

for _env_id, _inputs in ENV_IDS.items():
    if _env_id not in gymnasium.registry:
        gymnasium.register(_env_id, entry_point="needlesim.envs.needle_steering:NeedleSteeringEnv",
                           max_episode_steps=MAX_EPISODE_STEPS, kwargs={"inputs": _inputs})
if GOAL_ENV_ID not in gymnasium.registry:
    gymnasium.register(GOAL_ENV_ID, entry_point="needlesim.envs.needle_steering_goal:NeedleSteeringGoalEnv",
                       max_episode_steps=MAX_EPISODE_STEPS,
                       additional_wrappers=(gymnasium.envs.registration.WrapperSpec(
                           "GoalMethods", "needlesim.envs.goal_methods:GoalMethods", {}),))
if ENV_3D_ID not in gymnasium.registry:
    gymnasium.register(ENV_3D_ID, entry_point="needlesim.envs.needle_steering_3d:NeedleSteering3DEnv",
                       max_episode_steps=MAX_EPISODE_STEPS)

__all__ = ["DEFAULT_ENGINE", "DEFAULT_SCENARIO", "ENGINES", "ENV_3D_ID", "ENV_IDS", "GOAL_ENV_ID",
           "MAX_EPISODE_STEPS", "EpisodeParams", "NeedleSteering3DEnv", "NeedleSteeringEnv",
           "NeedleSteeringGoalEnv", "Randomization"]
