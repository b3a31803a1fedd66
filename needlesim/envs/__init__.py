"""Gymnasium environments for needle-steering controllers (thesis Chapters 6 and 7).

``import needlesim.envs`` registers (documentation: :mod:`needlesim.envs.needle_steering`)::

    gymnasium.make("needlesim/NeedleSteering-v0")            # lateral force and rotation
    gymnasium.make("needlesim/NeedleSteeringLateral-v0")     # lateral force only
    gymnasium.make("needlesim/NeedleSteeringRotation-v0")    # rotation only

Keyword arguments of :class:`NeedleSteeringEnv` pass through ``gymnasium.make``, e.g.
``scenario="ch6/scenario1"``, ``engine="sim"`` (default) or ``"model"``,
``testbed_options={"n_segments": 20}``, ``control_period_s=0.1``, ``randomize=True``.
"""

import gymnasium

from needlesim.envs.backends import DEFAULT_ENGINE, ENGINES, SensorNoise
from needlesim.envs.needle_steering import DEFAULT_SCENARIO, NeedleSteeringEnv
from needlesim.envs.randomization import EpisodeParams, Randomization

ENV_IDS = {
    "needlesim/NeedleSteering-v0": "both",
    "needlesim/NeedleSteeringLateral-v0": "lateral",
    "needlesim/NeedleSteeringRotation-v0": "rotation",
}
"""Registered ids and their ``inputs``."""

for _env_id, _inputs in ENV_IDS.items():
    if _env_id not in gymnasium.registry:
        gymnasium.register(_env_id, entry_point="needlesim.envs.needle_steering:NeedleSteeringEnv",
                           kwargs={"inputs": _inputs})

__all__ = ["DEFAULT_ENGINE", "DEFAULT_SCENARIO", "ENGINES", "ENV_IDS", "EpisodeParams",
           "NeedleSteeringEnv", "Randomization", "SensorNoise"]
