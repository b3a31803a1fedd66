"""A receding-horizon 3D MPC: the guide force vector and the bevel's roll chosen together.

Beyond the thesis (issue 13). At each control sample, every ``sample_mm`` of depth from the first
observation (default 2 mm; between samples the last command is held), the controller chooses the
guide force ``F = (F_x, F_y)`` (``|F| <= max_force_N``), held until the next sample, and the absolute
roll ``phi`` of the needle base (any angle), minimising the predicted error at the final depth::

    J = |p(phi, F) - t|^2 + w_f |F|^2 + w_r [phi turned] + w_c max(0, c_req - c(phi, F))^2

with ``t`` the target's ``(x, y)`` [mm], ``p`` the predicted final tip, ``w_f = force_weight``
[mm^2/N^2], ``w_r = rotation_weight`` [mm^2 per rotation] (and at most ``max_rotations`` turns), and,
with obstacles, ``c`` the clearance (:mod:`needlesim.obstacles`, the margins subtracted) of the
predicted final shape sampled every 1 mm, ``c_req = clearance_margin_mm``, ``w_c = clearance_weight``
[1]. Only the first move is applied; the choice is re-made at the next sample.

Prediction. The model is the model engine's own, the 3D energy model
(:class:`~needlesim.models.energy_3d.InsertionModel3D`) with the nominal scenario's tissue physics
and bevel force (:func:`~needlesim.experiments.common.model_engine_options`,
``tissue.tip_force_N``), not the thesis's (``tip_position``, ``model_tip_force_N``): this is a
controller beyond the thesis, and the scenario's physics is the best nominal model of the bench it
has (on the MuJoCo testbed it then mismatches by the model engine's own error, the guide force's
16 % of ``beyond/target-3d``). The future is assumed constant: the candidate force and roll held
from now to the final depth (move blocking). The model is linear in its loads and its state, and
its two axes share one system, so two forward runs of copies of the controller's model from its
current state give every candidate exactly: ``b`` (no loads: the free response of the past), and
one with ``F = (1, 0)`` and a unit bevel force at roll 0 (along +y), whose ``x`` minus ``b_x`` is the
guide compliance ``a`` [mm/N] and whose ``y`` minus ``b_y`` is the bevel response ``s`` [mm/N]::

    p(phi, F) = b + beta + F_t s n(phi) + a F,     n(phi) = (-sin phi, cos phi)

(``beta`` the bias below; the final shape likewise, per sampled ``z``). For a candidate roll the
optimal force is then closed-form: ``F = -a r / (a^2 + w_f)`` with ``r = p(phi, 0) - t``, projected
onto the disk ``|F| <= max_force_N`` (exact: the problem is isotropic); only the roll is searched,
over ``n_angles`` absolute angles evenly spaced plus "keep the current roll" (each reached by the
shorter way, within ±180 degrees). The servo's finite speed is ignored in the prediction (a turn
takes 1.25 mm of depth per 180 degrees at 720 deg/s and 5 mm/s) but not in the lockstep model.

Synchronisation. The controller steps its model in lockstep with the commands it gave (the force
held, the servo turning at the scenario's speed over depth, as the model engine does,
:func:`~needlesim.controllers.bang_bang_3d.advance_3d`) to each observed depth, and the bias
``beta`` is the measured minus modelled tip now, added to the predicted final tip (a constant
offset; the shape is not corrected). On the model engine ``beta`` is 0 to rounding; on the testbed
it absorbs the model's mismatch as it shows.

Interface: ``MPC3D(scenario, ...)`` (the nominal scenario: geometry, tissue, physics, obstacles),
:meth:`MPC3D.reset` with the target and the roll now, :meth:`MPC3D.act` with the observation
``[depth_mm, tip_x_mm, tip_y_mm]`` returns ``(roll_deg, (F_x, F_y))``: the absolute roll for
:meth:`~needlesim.testbed.Testbed.set_rotation_deg` and the guide force [N] for
:meth:`~needlesim.testbed.Testbed.set_guide_force`; :attr:`rotations` counts the turns commanded.
:func:`run_mpc_3d` flies it on either engine (the bench's true tip fed back).
"""

from __future__ import annotations

import math

import numpy as np

from needlesim import validation
from needlesim.controllers.bang_bang_3d import advance_3d, bench_model_3d, closed_loop_3d, roll_rate_deg_per_mm


class MPC3D:
    """Receding-horizon MPC of the guide force vector and the roll (module docstring).

    ``scenario``: the nominal scenario the model is built from; ``sample_mm``: depth between
    control samples [mm]; ``max_force_N``: the guide force limit [N] (default 8 N, Section 7.2's
    ``F_l,max``); ``n_angles``: the roll grid; ``max_rotations``: the rotation budget;
    ``rotation_weight`` [mm^2 per rotation], ``force_weight`` [mm^2/N^2], ``clearance_margin_mm``
    [mm] and ``clearance_weight`` [1]: the cost's terms.
    """

    def __init__(self, scenario, sample_mm: float = 2.0, max_force_N: float = 8.0, n_angles: int = 16,
                 max_rotations: int = 20, rotation_weight: float = 0.05, force_weight: float = 0.002,
                 clearance_margin_mm: float = 0.25, clearance_weight: float = 100.0):
        for name, value in (("n_angles", n_angles), ("max_rotations", max_rotations)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < (1 if name == "n_angles" else 0):
                raise ValueError(f"{name} must be an integer >= {1 if name == 'n_angles' else 0}, got {value!r}")
        self.scenario = scenario
        self.sample_mm = float(validation.positive("sample_mm", sample_mm))
        self.max_force_N = float(validation.nonnegative("max_force_N", max_force_N))
        self.n_angles = int(n_angles)
        self.max_rotations = int(max_rotations)
        self.rotation_weight = float(validation.nonnegative("rotation_weight", rotation_weight))
        self.force_weight = float(validation.nonnegative("force_weight", force_weight))
        self.clearance_margin_mm = float(validation.finite("clearance_margin_mm", clearance_margin_mm))
        self.clearance_weight = float(validation.nonnegative("clearance_weight", clearance_weight))
        self.tip_force_N = scenario.tissue.tip_force_N
        self.rate_deg_per_mm = roll_rate_deg_per_mm(scenario)
        from needlesim.obstacles import solid

        self._solids = [(solid(o), o.clearance_mm) for o in scenario.obstacles]
        self._radius_mm = scenario.needle.outer_diameter_mm / 2

    def reset(self, target_mm, roll_deg: float = 0.0) -> None:
        """``target_mm``: the target ``(x, y, depth)`` [mm] (template coordinates; its depth the
        final depth); ``roll_deg``: the base's roll now."""
        target = np.asarray(validation.finite("target_mm", target_mm), dtype=float)
        if target.shape != (3,) or not target[2] > 0:
            raise ValueError(f"target_mm must be (x, y, depth) with depth > 0, got {target_mm!r}")
        self.target = target
        self.roll_deg = self._servo_deg = float(validation.finite("roll_deg", roll_deg))
        self.force_N = np.zeros(2)
        self.rotations = 0
        self.bias_mm = np.zeros(2)
        self._model = bench_model_3d(self.scenario)
        self._next_mm = -math.inf

    def act(self, observation) -> tuple[float, tuple[float, float]]:
        """``(roll_deg, (F_x, F_y))`` to command for the observation ``[depth_mm, tip_x_mm,
        tip_y_mm]`` (module docstring)."""
        depth, x, y = (float(v) for v in observation)
        model = self._model
        if depth > model.depth_mm + 1e-9:  # lockstep with what was commanded
            self._servo_deg, _ = advance_3d(model, depth, self._servo_deg, self.roll_deg, self.rate_deg_per_mm,
                                            self.force_N, self.tip_force_N)
        self.bias_mm = np.array([x, y]) - model.tip_mm
        final = self.target[2]
        if depth >= self._next_mm - 1e-9 and depth < final - 1e-9:
            self._next_mm = depth + self.sample_mm
            self._choose(depth, final)
        return self.roll_deg, (float(self.force_N[0]), float(self.force_N[1]))

    def _choose(self, depth: float, final: float) -> None:
        free, unit = self._model.copy(), self._model.copy()
        ahead = np.append(np.arange(depth + self.sample_mm, final - 1e-9, self.sample_mm), final)
        for d in ahead:
            free.step(d, (0.0, 0.0), 0.0, 0.0)
            unit.step(d, (1.0, 0.0), 1.0, 0.0)
        b = free.tip_mm
        a, s = unit.tip_mm - b
        rolls = [self.roll_deg]
        if self.rotations < self.max_rotations:
            for angle in np.arange(self.n_angles) * 360.0 / self.n_angles:
                turn = (angle - self.roll_deg + 180.0) % 360.0 - 180.0
                if abs(turn) > 1e-9:
                    rolls.append(self.roll_deg + turn)
        rolls = np.array(rolls)
        bevel = np.column_stack((-np.sin(np.radians(rolls)), np.cos(np.radians(rolls))))
        bevel_part = self.tip_force_N * s * bevel
        r = b + self.bias_mm + bevel_part - self.target[:2]
        force = -a * r / (a * a + self.force_weight) if a * a + self.force_weight > 0 else np.zeros_like(r)
        size = np.hypot(force[:, 0], force[:, 1])
        over = size > self.max_force_N
        force[over] *= (self.max_force_N / size[over])[:, None]
        cost = np.sum((r + a * force) ** 2, axis=1) + self.force_weight * np.sum(force ** 2, axis=1)
        cost[1:] += self.rotation_weight
        if self._solids and self.clearance_weight > 0:
            cost += self.clearance_weight * np.maximum(0.0, self.clearance_margin_mm - self._clearance(
                free, unit, bevel, force)) ** 2
        j = int(np.argmin(cost))
        if j > 0:
            self.rotations += 1
        self.roll_deg = float(rolls[j])
        self.force_N = force[j].copy()

    def _clearance(self, free, unit, bevel, force) -> np.ndarray:
        """The predicted final shape's clearance [mm] per candidate (module docstring)."""
        z, u0 = free.sampled_shape(1.0)
        u1 = unit.shape(z)
        a, s = u1[:, 0] - u0[:, 0], u1[:, 1] - u0[:, 1]
        u = u0 + a[:, None] * force[:, None, :] + self.tip_force_N * s[:, None] * bevel[:, None, :]
        depth = np.broadcast_to(z - self.scenario.setup.template_to_tissue_mm, u.shape[:2])
        points = np.concatenate((u, depth[..., None]), axis=-1)
        clearance = np.full(force.shape[0], np.inf)
        for shape, margin in self._solids:
            clearance = np.minimum(clearance, shape.sdf(points).min(axis=1) - self._radius_mm - margin)
        return clearance


def run_mpc_3d(scenario, controller: MPC3D | None = None, engine: str = "model") -> dict:
    """The closed-loop insertion of ``scenario`` (its own steering removed; it needs a ``[target]``
    at its final depth) under ``controller`` (default :class:`MPC3D` of the scenario) on ``engine``
    ("model" or "sim"). Returns ``{"target_error_mm", "tip_final_mm": (x, y), "rotations",
    "peak_abs_force_N", "min_obstacle_clearance_mm" (with obstacles)}``."""
    if controller is None:
        from needlesim.controllers.bang_bang_3d import _unsteered

        controller = MPC3D(_unsteered(scenario))
    return closed_loop_3d(scenario, controller, controller.act, engine)
