"""Gymnasium environments for needle-steering controllers (thesis Chapters 6 and 7).

``import needlesim.envs`` registers (documentation: :mod:`needlesim.envs.needle_steering`)::

    gymnasium.make("needlesim/NeedleSteering-v0")            # lateral force and rotation
    gymnasium.make("needlesim/NeedleSteeringLateral-v0")     # lateral force only
    gymnasium.make("needlesim/NeedleSteeringRotation-v0")    # rotation only

Keyword arguments of :class:`NeedleSteeringEnv` pass through ``gymnasium.make``, e.g.
``scenario="ch6/scenario1"``, ``engine="sim"`` (default) or ``"model"``,
``bench_options={"n_segments": 20}``, ``control_period_s=0.1``, ``randomize=True``,
``action_units="physical"``.

Without importing needlesim first, name the module in the id, Gymnasium's way (Gymnasium 1.x
dropped the ``gymnasium.envs`` entry-point plugins of 0.x, so an installed package cannot
register ids by itself)::

    gymnasium.make("needlesim.envs:needlesim/NeedleSteering-v0")

Time limit: every id's spec has ``max_episode_steps`` = :data:`MAX_EPISODE_STEPS` (1000), so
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
from needlesim.envs.randomization import EpisodeParams, Randomization

ENV_IDS = {
    "needlesim/NeedleSteering-v0": "both",
    "needlesim/NeedleSteeringLateral-v0": "lateral",
    "needlesim/NeedleSteeringRotation-v0": "rotation",
}
"""Registered ids and their ``inputs``."""

MAX_EPISODE_STEPS = 1000
"""The registered specs' ``max_episode_steps`` (module docstring): 3.7 times the default 270."""

for _env_id, _inputs in ENV_IDS.items():
    if _env_id not in gymnasium.registry:
        gymnasium.register(_env_id, entry_point="needlesim.envs.needle_steering:NeedleSteeringEnv",
                           max_episode_steps=MAX_EPISODE_STEPS, kwargs={"inputs": _inputs})

__all__ = ["DEFAULT_ENGINE", "DEFAULT_SCENARIO", "ENGINES", "ENV_IDS", "MAX_EPISODE_STEPS",
           "EpisodeParams", "NeedleSteeringEnv", "Randomization"]
