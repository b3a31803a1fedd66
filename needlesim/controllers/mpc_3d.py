"""A receding-horizon 3D MPC: the guide force vector and the bevel's roll chosen together.

Beyond the thesis (issue 13). At each control sample, every ``sample_mm`` of depth from the first
observation (default 2 mm; between samples the last command is held), the controller chooses the
guide force ``F = (F_x, F_y)`` (``|F| <= max_force_N``), held until the next sample, and the absolute
roll ``phi`` of the needle base (any angle), minimising the predicted error at the final depth::

    J = |p(phi, F) - t|^2 + w_f |F|^2 + w_r [phi turned] + w_c max(0, c_req - c(phi, F))^2

with ``t`` the target's ``(x, y)`` [mm], ``p`` the predicted final tip, ``w_f = force_weight``
[mm^2/N^2], ``w_r = rotation_weight`` [mm^2 per rotation] (and at most ``max_rotations`` turns), and,
with obstacles, ``c`` the minimum clearance (:mod:`needlesim.obstacles`, the margins subtracted) of
every predicted shape on the way, not only the final one (Clearance below), ``c_req =
clearance_margin_mm``, ``w_c = clearance_weight`` [1]. Only the first move is applied; the choice is
re-made at the next sample.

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

(``beta`` the bias below; every predicted shape likewise, per sampled ``z`` and per future sample,
the copies' shapes read as they are stepped). Without obstacles, for a candidate roll the optimal
force is then closed-form: ``F = -a r / (a^2 + w_f)`` with ``r = p(phi, 0) - t``, projected onto the
disk ``|F| <= max_force_N`` (exact: the problem is isotropic); only the roll is searched, over
``n_angles`` absolute angles evenly spaced plus "keep the current roll" (each reached by the shorter
way, within ±180 degrees).

Clearance (with obstacles and ``w_c > 0`` only; without, none of this runs). While the copies are
stepped through the remaining samples, once the tip has reached the obstacles' depth window (their
depth extent widened by their margins, the needle's radius, ``max(c_req, 0)`` and 2 mm), the shapes'
responses ``u0(z)``, ``a(z)``, ``s(z)`` at the depths of that window the needle has reached, every
0.5 mm, are kept at every predicted sample (the tip passing the obstacle and the shaft beside it
after), so the clearance of the transient is predicted for every candidate exactly as the tip is
(affine in ``F`` per roll, the obstacles' signed distance of the points then taken). The
closed-form force then no longer minimises ``J``: per roll it is completed by a line search, the
closed-form force moved by 0.25 to 8 N (9 steps) along the direction that most increases its
predicted clearance (the signed distance's gradient at its worst point times the guide compliance
there), each projected onto the force disk, and ``J`` is minimised over all (roll, force) pairs.
On ``beyond/pubic-arch`` without the line search (roll only) the target error is 0.14 mm with 3
rotations and 8 N (model run directly); with it, on the model engine's bench, 0.025 mm, 1 rotation, 5.54 N. The servo's finite speed is ignored in the prediction (a turn
takes 1.25 mm of depth per 180 degrees at 720 deg/s and 5 mm/s) but not in the lockstep model.

Synchronisation. The controller steps its model in lockstep with the commands it gave (the force
held, the servo turning at the scenario's speed over depth,
:func:`~needlesim.controllers.bang_bang_3d.advance_3d`) to each observed depth, and the bias
``beta`` is the measured minus modelled tip now, added to the predicted final tip (a constant
offset; the shape is not corrected). On the model engine ``beta`` is what the bench's guide PID and time stepping
add (below 0.1 mm on ``beyond/target-3d``); on the testbed it also absorbs the model's mismatch as
it shows.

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
from needlesim.controllers.bang_bang_3d import advance_3d, closed_loop_3d
from needlesim.experiments.common import bench_model_3d, roll_rate_deg_per_mm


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
        pad = self._radius_mm + max(self.clearance_margin_mm, 0.0) + 2.0
        spans = [_depth_span(shape, margin + pad) for shape, margin in self._solids]
        self._window_mm = (min(lo for lo, _ in spans), max(hi for _, hi in spans)) if spans else None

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
        watch = self._solids and self.clearance_weight > 0
        transient = []   # (u0, a, s, depth) of the predicted shapes near the obstacles
        for d in ahead:
            free.step(d, (0.0, 0.0), 0.0, 0.0)
            unit.step(d, (1.0, 0.0), 1.0, 0.0)
            if watch:
                self._watch(free, unit, d, transient)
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
        force = self._project(force)
        roll_of = np.arange(rolls.size)
        if watch and transient:
            force, roll_of = self._line_search(transient, bevel, force)
        cost = np.sum((r[roll_of] + a * force) ** 2, axis=1) + self.force_weight * np.sum(force ** 2, axis=1)
        cost[roll_of > 0] += self.rotation_weight
        if watch and transient:
            cost += self.clearance_weight * np.maximum(0.0, self.clearance_margin_mm - self._clearance(
                transient, bevel[roll_of], force)) ** 2
        j = int(np.argmin(cost))
        if roll_of[j] > 0:
            self.rotations += 1
        self.roll_deg = float(rolls[roll_of[j]])
        self.force_N = force[j].copy()

    def _project(self, force: np.ndarray) -> np.ndarray:
        """``force`` (rows ``(F_x, F_y)``) projected onto the disk ``|F| <= max_force_N``."""
        size = np.hypot(force[:, 0], force[:, 1])
        over = size > self.max_force_N
        force[over] *= (self.max_force_N / size[over])[:, None]
        return force

    def _watch(self, free, unit, d: float, transient: list) -> None:
        """Keep the predicted shapes' responses ``(u0, a, s)`` at the depths near an obstacle once the
        tip at ``d`` [mm] has reached the first obstacle's window (module docstring)."""
        surface = self.scenario.setup.template_to_tissue_mm
        lo, hi = self._window_mm
        if d < lo:
            return
        depth = np.arange(lo, min(hi, d) + 1e-9, _SPACING_MM)
        if depth.size == 0 or depth[-1] < min(hi, d) - 1e-9:
            depth = np.append(depth, min(hi, d))
        u0, u1 = free.shape(depth + surface), unit.shape(depth + surface)
        transient.append((u0, u1[:, 0] - u0[:, 0], u1[:, 1] - u0[:, 1], depth))

    def _clearance(self, transient, bevel, force) -> np.ndarray:
        """The minimum clearance [mm] per candidate ``(bevel direction, force)`` over the predicted
        shapes near the obstacles (module docstring)."""
        clearance = np.full(force.shape[0], np.inf)
        for u0, a, s, depth in transient:
            u = u0 + a[:, None] * force[:, None, :] + self.tip_force_N * s[:, None] * bevel[:, None, :]
            points = np.concatenate((u, np.broadcast_to(depth, u.shape[:2])[..., None]), axis=-1)
            for shape, margin in self._solids:
                clearance = np.minimum(clearance, shape.sdf(points).min(axis=1) - self._radius_mm - margin)
        return clearance

    def _line_search(self, transient, bevel, force):
        """The force candidates: per roll, the closed-form force and that force moved along the
        direction that most increases its predicted clearance (the sdf's gradient at the worst
        point, through the guide compliance there), by each of :data:`_STEPS_N`, projected onto
        the force disk. Returns ``(forces, roll index of each)``."""
        n = force.shape[0]
        direction = np.zeros((n, 2))
        worst = np.full(n, np.inf)
        for u0, a, s, depth in transient:
            u = u0 + a[:, None] * force[:, None, :] + self.tip_force_N * s[:, None] * bevel[:, None, :]
            points = np.concatenate((u, np.broadcast_to(depth, u.shape[:2])[..., None]), axis=-1)
            for shape, margin in self._solids:
                dist = shape.sdf(points) - margin
                k = np.argmin(dist, axis=1)
                value = dist[np.arange(n), k]
                better = value < worst
                if not better.any():
                    continue
                worst[better] = value[better]
                p = points[np.arange(n), k]
                h = 1e-4
                grad = np.column_stack([(shape.sdf(p + h * e) - shape.sdf(p - h * e)) / (2 * h)
                                        for e in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))])
                direction[better] = (a[k][:, None] * grad)[better]
        size = np.hypot(direction[:, 0], direction[:, 1])
        size[size == 0] = 1.0
        direction /= size[:, None]
        steps = np.concatenate(([0.0], _STEPS_N))
        forces = (force[:, None, :] + steps[None, :, None] * direction[:, None, :]).reshape(-1, 2)
        return self._project(forces), np.repeat(np.arange(n), steps.size)


_SPACING_MM = 0.5
"""The depth spacing [mm] of the predicted shapes' points near the obstacles."""
_STEPS_N = np.array([0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0])
"""The steps [N] of the force line search along the clearance's ascent direction."""


def _depth_span(shape, pad: float) -> tuple[float, float]:
    """The depths [mm] of the solid ``shape`` (a cylinder or a box), widened by ``pad`` [mm]."""
    if hasattr(shape, "half_size"):
        half = shape.half_size[2]
    else:
        half = shape.half_length * abs(shape.axis[2]) + shape.radius * math.sqrt(max(0.0, 1.0 - shape.axis[2] ** 2))
    return shape.center[2] - half - pad, shape.center[2] + half + pad


def run_mpc_3d(scenario, controller: MPC3D | None = None, engine: str = "model") -> dict:
    """The closed-loop insertion of ``scenario`` (its own steering removed; it needs a ``[target]``
    at its final depth) under ``controller`` (default :class:`MPC3D` of the scenario) on ``engine``
    ("model" or "sim"). Returns ``{"target_error_mm", "tip_final_mm": (x, y), "rotations",
    "peak_abs_force_N", "min_obstacle_clearance_mm" (with obstacles)}``."""
    if controller is None:
        from needlesim.controllers.bang_bang_3d import _unsteered

        controller = MPC3D(_unsteered(scenario))
    return closed_loop_3d(scenario, controller, controller.act, engine)
