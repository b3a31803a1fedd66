"""Baseline controllers for the needle-steering environments (:mod:`needlesim.envs`).

Each is a small class with ``reset(observation, info)`` and ``act(observation) -> action`` that
works from the env's observations (and the bench facts of the reset ``info``) only:

============  ==============================  ===================================================
name          class                           what
============  ==============================  ===================================================
``none``      :class:`NoSteering`             unsteered insertion
``bangbang``  :class:`BangBangPI`             Section 6.4: bang-bang rotation + PI guide force
``planned``   :class:`PlannedTrajectory`      Chapter 7: planned force pulse + inverse model
``mpc``       :class:`ModelPredictive`        beyond the thesis: MPC on the energy model
============  ==============================  ===================================================
"""

from needlesim.controllers.bang_bang_pi import BangBangPI
from needlesim.controllers.base import Controller, NoSteering
from needlesim.controllers.mpc import ModelPredictive
from needlesim.controllers.planned import PlannedTrajectory

CONTROLLERS = {"none": NoSteering, "bangbang": BangBangPI, "planned": PlannedTrajectory,
               "mpc": ModelPredictive}
"""Controller names (as ``needlesim.evaluate`` takes them) and classes."""

DEFAULT_ENV = {"none": "needlesim/NeedleSteering-v0", "bangbang": "needlesim/NeedleSteering-v0",
               "planned": "needlesim/NeedleSteeringLateral-v0", "mpc": "needlesim/NeedleSteering-v0"}
"""The env variant each controller is evaluated on by default."""


def make_controller(name: str, **kwargs) -> Controller:
    """A controller by name (:data:`CONTROLLERS`), with its keyword arguments."""
    if name not in CONTROLLERS:
        raise ValueError(f"controller must be one of {sorted(CONTROLLERS)}, got {name!r}")
    return CONTROLLERS[name](**kwargs)


__all__ = ["CONTROLLERS", "DEFAULT_ENV", "BangBangPI", "Controller", "ModelPredictive",
           "NoSteering", "PlannedTrajectory", "make_controller"]
