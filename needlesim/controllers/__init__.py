"""Baseline controllers for the needle-steering environments (:mod:`needlesim.envs`).

Each is a small class with ``reset(observation, info)`` and ``act(observation) -> action`` that
works from the env's observations (and the bench facts of the reset ``info``) only:

==================  ================================  ===============================================
name                class                             what
==================  ================================  ===============================================
``none``            :class:`NoSteering`               unsteered insertion
``bangbang``        :class:`BangBangPI`               Section 6.4: bang-bang rotation + PI guide force
``planned``         :class:`PlannedTrajectory`        Chapter 7: planned force pulse + inverse model
``mpc``             :class:`ModelPredictive`          beyond the thesis: MPC on the energy model
``adaptive_mpc``    :class:`AdaptiveModelPredictive`  Section 9.1: the MPC with K and F_t identified
                                                      on-line from the ultrasound tip
``online_bicycle``  :class:`OnlineBicycle`            Section 9.1: Chapter 4's one rotation at the
                                                      depth of an on-line bicycle fit
==================  ================================  ===============================================
"""

from needlesim.controllers.adaptive_mpc import AdaptiveModelPredictive
from needlesim.controllers.bang_bang_pi import BangBangPI
from needlesim.controllers.base import Controller, NoSteering
from needlesim.controllers.mpc import ModelPredictive
from needlesim.controllers.online_bicycle import OnlineBicycle
from needlesim.controllers.planned import PlannedTrajectory

CONTROLLERS = {"none": NoSteering, "bangbang": BangBangPI, "planned": PlannedTrajectory,
               "mpc": ModelPredictive, "adaptive_mpc": AdaptiveModelPredictive,
               "online_bicycle": OnlineBicycle}
"""Controller names (as ``needlesim.evaluate`` takes them) and classes."""

DEFAULT_ENV = {"none": "needlesim/NeedleSteering-v0", "bangbang": "needlesim/NeedleSteering-v0",
               "planned": "needlesim/NeedleSteeringLateral-v0", "mpc": "needlesim/NeedleSteering-v0",
               "adaptive_mpc": "needlesim/NeedleSteering-v0",
               "online_bicycle": "needlesim/NeedleSteeringRotation-v0"}
"""The env variant each controller is evaluated on by default."""


def make_controller(name: str, **kwargs) -> Controller:
    """A controller by name (:data:`CONTROLLERS`), with its keyword arguments."""
    if name not in CONTROLLERS:
        raise ValueError(f"controller must be one of {sorted(CONTROLLERS)}, got {name!r}")
    return CONTROLLERS[name](**kwargs)


__all__ = ["CONTROLLERS", "DEFAULT_ENV", "AdaptiveModelPredictive", "BangBangPI", "Controller",
           "ModelPredictive", "NoSteering", "OnlineBicycle", "PlannedTrajectory", "make_controller"]
