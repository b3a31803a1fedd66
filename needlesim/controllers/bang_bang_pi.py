"""Section 6.4 baseline: bang-bang 180-degree rotation and PI guide force on the ultrasound tip.

Reuses :class:`needlesim.models.control.BangBangRotation` and
:class:`needlesim.models.control.PILateralForce` (laws, thresholds and default gains documented
there); the PI's time step is the env's control period. Each input acts only when the env variant
has it, so on ``NeedleSteeringRotation-v0`` / ``NeedleSteeringLateral-v0`` / ``NeedleSteering-v0``
this is Table 6.3 control scenario 2 / 3 / 4.
"""

from __future__ import annotations

from needlesim.controllers.base import TIP, Controller
from needlesim.models.control import (
    DEFAULT_KI_N_PER_MM_S,
    DEFAULT_KP_N_PER_MM,
    THRESHOLD_MM,
    BangBangRotation,
    PILateralForce,
)


class BangBangPI(Controller):
    """``threshold_mm``: rotation threshold tau [mm]; ``kp_N_per_mm``, ``ki_N_per_mm_s``: PI gains;
    ``saturation_N``: PI output limit (default: the env's ``max_force_N``)."""

    def __init__(self, threshold_mm: float = THRESHOLD_MM, kp_N_per_mm: float = DEFAULT_KP_N_PER_MM,
                 ki_N_per_mm_s: float = DEFAULT_KI_N_PER_MM_S, saturation_N: float | None = None):
        BangBangRotation(threshold_mm)          # validate now
        PILateralForce(kp_N_per_mm, ki_N_per_mm_s, saturation_N or 1.0)
        self.threshold_mm, self.kp, self.ki, self.saturation_N = (threshold_mm, kp_N_per_mm,
                                                                  ki_N_per_mm_s, saturation_N)

    def _reset(self, observation, info):
        self.rotation = BangBangRotation(self.threshold_mm)
        self.lateral = PILateralForce(self.kp, self.ki, self.saturation_N or self.max_force_N)

    def _command(self, observation):
        tip = observation[TIP]
        rotate = False
        if "rotation" in self.inputs:
            before = self.rotation.rotations
            self.rotation.update(tip)
            rotate = self.rotation.rotations > before
        force = self.lateral.update(tip, self.period_s) if "lateral" in self.inputs else 0.0
        return force, rotate
