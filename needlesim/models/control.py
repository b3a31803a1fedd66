"""Closed-loop tip deflection control with the Chapter 6 energy model (thesis Section 6.4).

The plant is the quasi-static insertion of :class:`needlesim.models.energy.InsertionModel` (eq. 6.1
to 6.15), by default with the thesis's tissue physics (``tip_position``, full bevel force from
entry; the experiment runner passes the scenario's); the controllers use no model. Signs, axes and
units follow :mod:`needlesim.conventions`. Two ad-hoc controllers act on
the measured tip deflection ``u_t`` (reference 0), Figure 6.5:

* :class:`BangBangRotation`: a 180-degree axial rotation (bevel sign ``s -> -s``) is commanded
  when the tip has passed the threshold ``tau`` (thesis: 1 mm) on the side the bevel currently
  pushes it to, ``s u_t > tau``. Testing the side, not only ``|u_t| > tau``, keeps it from firing
  again right after a rotation while the tip is still beyond ``tau`` but already moving back.
* :class:`PILateralForce`: the guide force ``F_l`` from a discrete PI law on the error
  ``e = 0 - u_t`` with the control period ``T`` as time step (backward-Euler integral)::

      I_k = I_{k-1} + e_k T,    F_l,k = clip(k_p e_k + k_i I_k, -F_max, F_max)

  Anti-windup by conditional integration: the integral is not updated in a step where the
  unclamped output with the updated integral would exceed ``F_max`` with the same sign as ``e_k``
  (integrating would only drive the output deeper into saturation). Since an unsteered needle
  deflects toward ``+y`` (``u_t > 0``), the error and hence the force are negative, as the thesis's
  ``F_l < 0``.

Loop (:func:`simulate_control`), not spelled out in the thesis: the insertion advances in steps
of ``step_mm`` at ``speed_mm_s``, so the control period is ``T = step_mm / speed_mm_s``. Before
each step the controllers read the tip measured at the end of the previous step (causal, one sample
of delay; 0 at the start) and set the bevel command and guide force held during the step. A rotation
is recorded at the depth where it was commanded (the previous step's depth). Section 6.2.1 requires
the sign change of ``F_t`` after a rotation to be gradual, "e.g. within 3 seconds"; the applied
bevel sign therefore ramps linearly from the old to the new value over ``rotation_ramp_s`` of
insertion (``rotation_ramp_s * speed_mm_s`` of depth), exactly as
``profiles.bevel_sign(depth_mm, rotation_depths_mm, ramp_mm)``; ``rotation_ramp_s = 0`` flips it
at once, from the step after the rotation depth on (the profile's instant flip would already
apply at the rotation depth itself, i.e. to the step that ended there). The bang-bang controller
works on the commanded sign. The ramp matters: in the Section 6.4 case an instant flip needs 8
rotations, the 3 s ramp 4 as the thesis reports (same count with 0.5, 1 and 2 mm steps).

The thesis does not print its PI gains ("empirically determined"). The defaults
``k_p = 0.5 N/mm``, ``k_i = 0.5 N/(mm s)`` were tuned here for the Section 6.4 case (K = 16.24 kPa,
F_t = 0.29 N, c = 36 mm, c2 = 27 mm, 140 mm at 5 mm/s in 1 mm steps); see
:data:`DEFAULT_KP_N_PER_MM`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from needlesim import validation
from needlesim.conventions import EI_18G_NM2
from needlesim.models.energy import InsertionModel, insertion_depths
from needlesim.models.profiles import bevel_sign

THRESHOLD_MM = 1.0
"""Rotation threshold ``tau`` of the bang-bang controller [mm] (thesis Section 6.4)."""

SATURATION_N = 10.0
"""Largest guide force magnitude [N] (thesis Section 6.4, Figure 6.6)."""

ROTATION_RAMP_S = 3.0
"""Duration [s] of the gradual tip force sign change after a rotation (thesis Section 6.2.1)."""

DEFAULT_KP_N_PER_MM = 0.5
"""Default proportional gain [N/mm], tuned for the Section 6.4 case on a grid of k_p 0.1 to 0.5
and k_i 0.1 to 1: with lateral force and rotation the tip stays within 1.02 mm, 3 rotations (as
the thesis), peak force 3.5 N. Higher k_i trades rotations for force (k_i = 1: 2 rotations,
6.6 N); k_p above about 1 N/mm makes the one-step-delayed loop oscillate at shallow depth, where
the tip is most sensitive to F_l (about 0.8 mm/N at 10 mm depth)."""

DEFAULT_KI_N_PER_MM_S = 0.5
"""Default integral gain [N/(mm s)] (tuned with :data:`DEFAULT_KP_N_PER_MM`)."""


class BangBangRotation:
    """Bang-bang 180-degree rotation controller (Section 6.4, Figure 6.5).

    ``threshold_mm``: the tip deflection magnitude ``tau`` [mm] (> 0) beyond which a rotation is
    commanded, on the side the bevel pushes to. State: ``bevel_sign`` (+1 initially, see
    conventions) and ``rotations`` (number commanded so far).
    """

    def __init__(self, threshold_mm: float = THRESHOLD_MM):
        self.threshold_mm = float(validation.positive("threshold_mm", threshold_mm))
        self.bevel_sign = 1
        self.rotations = 0

    def update(self, tip_mm: float) -> int:
        """Read the measured tip deflection [mm]; rotate if ``bevel_sign * tip_mm > threshold_mm``.
        Returns the bevel sign (+1 or -1) to hold until the next update."""
        tip = float(validation.finite("tip_mm", tip_mm))
        if self.bevel_sign * tip > self.threshold_mm:
            self.bevel_sign = -self.bevel_sign
            self.rotations += 1
        return self.bevel_sign


class PILateralForce:
    """PI controller of the guide force with output saturation and anti-windup (Section 6.4).

    ``kp_N_per_mm`` and ``ki_N_per_mm_s``: gains (>= 0) acting on the error ``e = -tip`` [mm];
    ``saturation_N``: the output limit ``F_max`` (> 0). The law and the anti-windup rule are in the
    module docstring. State: ``integral_mm_s`` (the error integral ``I`` [mm s]).
    """

    def __init__(self, kp_N_per_mm: float, ki_N_per_mm_s: float,
                 saturation_N: float = SATURATION_N):
        self.kp = float(validation.nonnegative("kp_N_per_mm", kp_N_per_mm))
        self.ki = float(validation.nonnegative("ki_N_per_mm_s", ki_N_per_mm_s))
        self.saturation_N = float(validation.positive("saturation_N", saturation_N))
        self.integral_mm_s = 0.0

    def update(self, tip_mm: float, period_s: float) -> float:
        """Read the measured tip deflection [mm] after a control period [s] (> 0); return the guide
        force [N] (positive toward +y) to hold until the next update."""
        error = -float(validation.finite("tip_mm", tip_mm))
        period = float(validation.positive("period_s", period_s))
        integral = self.integral_mm_s + error * period
        raw = self.kp * error + self.ki * integral
        if abs(raw) > self.saturation_N and raw * error > 0:
            integral = self.integral_mm_s          # anti-windup: hold the integral
            raw = self.kp * error + self.ki * integral
        self.integral_mm_s = integral
        return float(np.clip(raw, -self.saturation_N, self.saturation_N))


@dataclass(frozen=True)
class ControlResult:
    """A simulated controlled insertion (:func:`simulate_control`).

    Per step: ``depth_mm`` [mm], ``tip_mm`` (tip deflection at the end of the step) [mm],
    ``lateral_force_N`` (guide force held during the step) [N], ``bevel_sign`` (applied during
    the step, between -1 and +1 during a rotation ramp). ``rotations``: number of 180-degree
    rotations; ``rotation_depths_mm``: the depths where they were commanded;
    ``peak_abs_force_N``: the largest ``|F_l|``; ``shape_z_mm``/``shape_u_mm``: the needle shape at
    the final depth (from the template, about 1 mm apart).
    """

    depth_mm: np.ndarray
    tip_mm: np.ndarray
    lateral_force_N: np.ndarray
    bevel_sign: np.ndarray
    rotations: int
    rotation_depths_mm: np.ndarray
    peak_abs_force_N: float
    shape_z_mm: np.ndarray
    shape_u_mm: np.ndarray


def simulate_control(tissue_mm: float, guide_mm: float, layers, tip_force_N: float, *,
                     depth_mm: float = 140.0, step_mm: float = 1.0, speed_mm_s: float = 5.0,
                     pre_insertion_mm: float = 0.0, rotation_ramp_s: float = ROTATION_RAMP_S,
                     use_rotation: bool = True, use_lateral: bool = True,
                     threshold_mm: float = THRESHOLD_MM,
                     kp_N_per_mm: float = DEFAULT_KP_N_PER_MM,
                     ki_N_per_mm_s: float = DEFAULT_KI_N_PER_MM_S,
                     saturation_N: float = SATURATION_N, EI_Nm2: float = EI_18G_NM2,
                     n_modes: int | None = None, path_rule: str = "tip_position",
                     bevel_length_mm: float = 0.0, max_step_mm: float | None = None) -> ControlResult:
    """Simulate the Section 6.4 closed-loop insertion (loop described in the module docstring).

    ``tissue_mm``, ``guide_mm``, ``layers``, ``EI_Nm2``, ``n_modes``, ``path_rule``,
    ``bevel_length_mm``, ``max_step_mm``: the plant, as :class:`~needlesim.models.energy.InsertionModel`. ``tip_force_N``: the tip force magnitude
    ``F_t >= 0`` [N] (signed by the bevel). ``depth_mm``: final depth [mm]; ``step_mm``: depth step
    [mm]; ``speed_mm_s``: insertion speed [mm/s]; ``pre_insertion_mm``: straight pre-insertion [mm];
    ``rotation_ramp_s``: duration [s] of the gradual bevel sign change after a rotation.
    ``use_rotation`` / ``use_lateral`` pick the Table 6.3 scenario (both False: uncontrolled, bevel
    +1 and no guide force). The remaining arguments configure :class:`BangBangRotation` and
    :class:`PILateralForce`.
    """
    tip_force = float(validation.nonnegative("tip_force_N", tip_force_N))
    speed = float(validation.positive("speed_mm_s", speed_mm_s))
    for name, flag in (("use_rotation", use_rotation), ("use_lateral", use_lateral)):
        validation.one_of(name, flag, {False, True})
    ramp_mm = float(validation.nonnegative("rotation_ramp_s", rotation_ramp_s)) * speed
    depths = insertion_depths(depth_mm, step_mm, pre_insertion_mm)
    rotation = BangBangRotation(threshold_mm)
    lateral = PILateralForce(kp_N_per_mm, ki_N_per_mm_s, saturation_N)
    model = InsertionModel(tissue_mm, guide_mm, layers, EI_Nm2, n_modes, path_rule=path_rule,
                           bevel_length_mm=bevel_length_mm, max_step_mm=max_step_mm)
    model.reset(pre_insertion_mm)

    tips = np.empty_like(depths)
    forces = np.zeros_like(depths)
    signs = np.ones_like(depths)
    rotation_depths = []
    measured, previous_depth = model.tip_mm, model.depth_mm
    for k, depth in enumerate(depths):
        if use_rotation:
            before = rotation.rotations
            rotation.update(measured)
            if rotation.rotations > before:
                rotation_depths.append(previous_depth)
            signs[k] = (bevel_sign(depth, rotation_depths, ramp_mm) if ramp_mm > 0
                        else rotation.bevel_sign)
        if use_lateral:
            forces[k] = lateral.update(measured, (depth - previous_depth) / speed)
        measured = model.step(depth, forces[k], signs[k] * tip_force)
        tips[k], previous_depth = measured, depth
    z, u = model.sampled_shape()
    return ControlResult(depths, tips, forces, signs, rotation.rotations,
                         np.array(rotation_depths, dtype=float),
                         float(np.max(np.abs(forces))), z, u)


SCENARIOS = {
    1: dict(use_lateral=False, use_rotation=False),
    2: dict(use_lateral=False, use_rotation=True),
    3: dict(use_lateral=True, use_rotation=False),
    4: dict(use_lateral=True, use_rotation=True),
}
"""The control scenarios of thesis Table 6.3 as :func:`simulate_control` keyword arguments:
1 none, 2 rotation only, 3 lateral force only, 4 both."""
