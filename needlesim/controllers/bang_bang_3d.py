"""A 3D bang-bang baseline: roll the bevel toward the tip's error from the entry-to-target line.

The thesis's bang-bang law (Section 6.4, :class:`needlesim.models.control.BangBangRotation`) flips
the bevel (180 degrees) when the tip's error in the steering plane exceeds the threshold ``tau``, so
the bevel always bends the needle back toward the reference. In both lateral axes the bevel can
point anywhere: at each control sample the reference is the straight line from the entry point
(template coordinates ``(0, 0, 0)``, conventions) to the target ``(x_t, y_t, d_t)``, the error is
``e = (x_t, y_t) d / d_t - (x, y)`` at the depth ``d``, and when ``|e| > tau`` and the bevel's
direction ``n(phi) = (-sin phi, cos phi)`` (:func:`~needlesim.conventions.bevel_direction`) is more
than ``angle_tolerance_deg`` away from ``e``, the base is turned to the roll whose bevel points along
``e``, ``phi = atan2(-e_x, e_y)``, by the shorter way (a turn within ±180 degrees). At most
``max_rotations`` turns, each at least ``min_spacing_mm`` of depth after the last. No guide force.

Interface (plain, for a 3D env to wrap later): :meth:`BangBang3D.reset` with the target and the
starting roll, then :meth:`BangBang3D.act` with the observation ``[depth_mm, tip_x_mm, tip_y_mm]``
(physical units) returns the commanded absolute roll [deg] of the needle base
(``set_rotation_deg`` of :mod:`needlesim.bench`); :attr:`rotations` counts the turns commanded.

Closed loop on both engines: :func:`run_bang_bang_3d` drives the engine's bench
(:mod:`needlesim.experiments.bench_run`), the command set at every 1 mm sample of the run. The tip
fed back is the bench's true tip (a 3D tip sensor is not modelled; the ultrasound measures ``y``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from needlesim import validation
from needlesim.conventions import bevel_direction
from needlesim.models.control import THRESHOLD_MM


class BangBang3D:
    """``threshold_mm``: ``tau`` [mm]; ``angle_tolerance_deg``: how far the bevel may point from the
    error before it is turned; ``max_rotations``: the rotation budget; ``min_spacing_mm``: the least
    depth between turns (module docstring)."""

    def __init__(self, threshold_mm: float = THRESHOLD_MM, angle_tolerance_deg: float = 45.0,
                 max_rotations: int = 20, min_spacing_mm: float = 5.0):
        self.threshold_mm = float(validation.positive("threshold_mm", threshold_mm))
        self.angle_tolerance_deg = float(validation.nonnegative("angle_tolerance_deg", angle_tolerance_deg))
        self.max_rotations = int(max_rotations)
        self.min_spacing_mm = float(validation.nonnegative("min_spacing_mm", min_spacing_mm))

    def reset(self, target_mm, roll_deg: float = 0.0) -> None:
        """``target_mm``: the target ``(x, y, depth)`` [mm] (template coordinates); ``roll_deg``: the
        base's roll now."""
        target = np.asarray(validation.finite("target_mm", target_mm), dtype=float)
        if target.shape != (3,) or not target[2] > 0:
            raise ValueError(f"target_mm must be (x, y, depth) with depth > 0, got {target_mm!r}")
        self.target = target
        self.roll_deg = float(roll_deg)
        self.rotations = 0
        self._last_mm = -math.inf

    def act(self, observation) -> float:
        """The roll [deg] to command for the observation ``[depth_mm, tip_x_mm, tip_y_mm]``."""
        depth, x, y = (float(v) for v in observation)
        error = self.target[:2] * depth / self.target[2] - (x, y)
        size = float(np.hypot(*error))
        if (size > self.threshold_mm and self.rotations < self.max_rotations
                and depth - self._last_mm >= self.min_spacing_mm):
            bevel = np.asarray(bevel_direction(self.roll_deg))
            off = math.degrees(math.acos(float(np.clip(bevel @ error / size, -1.0, 1.0))))
            if off > self.angle_tolerance_deg:
                wanted = math.degrees(math.atan2(-error[0], error[1]))
                turn = (wanted - self.roll_deg + 180.0) % 360.0 - 180.0
                self.roll_deg += turn
                self.rotations += 1
                self._last_mm = depth
        return self.roll_deg


def _unsteered(scenario):
    steering = dataclasses.replace(scenario.steering, rotations_mm=(), rotations=(), lateral=(), duty_cycle=0.0)
    return dataclasses.replace(scenario, steering=steering)


def run_bang_bang_3d(scenario, controller: BangBang3D | None = None, engine: str = "model") -> dict:
    """The closed-loop insertion of ``scenario`` (its own steering removed; it needs a ``[target]``
    at its final depth) under ``controller`` (default :class:`BangBang3D`) on ``engine`` ("model" or
    "sim"). Returns ``{"target_error_mm", "tip_final_mm": (x, y), "rotations",
    "min_obstacle_clearance_mm" (with obstacles)}``."""
    controller = controller or BangBang3D()
    out = closed_loop_3d(scenario, controller, lambda observation: (controller.act(observation), None), engine)
    del out["peak_abs_force_N"]
    return out


def closed_loop_3d(scenario, controller, policy, engine: str) -> dict:
    """The closed loop shared by the 3D controllers: ``scenario`` without its own steering (it needs a
    ``[target]``), ``controller.reset(target)`` (its roll now 0), then ``policy(observation)`` at every
    step depth of the scenario (the observation ``(depth_mm, tip_x_mm, tip_y_mm)`` of the bench's true
    tip) returning ``(roll_deg, force)``: the absolute roll to command and the guide force ``(F_x, F_y)``
    [N] held to the next sample, or None to leave the guide alone (no guide force: the bang-bang).
    Returns ``{"target_error_mm", "tip_final_mm", "rotations" (``controller.rotations``),
    "peak_abs_force_N", "min_obstacle_clearance_mm" (with obstacles)}``."""
    from needlesim.experiments.common import metrics_3d, step_depths

    scenario = _unsteered(scenario)
    target = scenario.target
    if not target.defined:
        raise ValueError("the 3D closed loop needs a scenario with a [target]")
    controller.reset((target.x_mm, target.y_mm, target.depth_mm))
    depth = step_depths(scenario)
    tip_x, tip_y, clearance, peak = _bench_loop(scenario, policy, depth, engine)
    metrics = metrics_3d(scenario, depth, tip_x, tip_y, clearance, peak)
    out = {"target_error_mm": metrics["target_error_mm"], "tip_final_mm": (float(tip_x[-1]), float(tip_y[-1])),
           "rotations": controller.rotations, "peak_abs_force_N": peak}
    if "min_obstacle_clearance_mm" in metrics:
        out["min_obstacle_clearance_mm"] = metrics["min_obstacle_clearance_mm"]
    return out


def advance_3d(model, to_mm: float, roll_deg: float, command_deg: float, rate_deg_per_mm: float,
               force_N, tip_force_N: float, on_step=None) -> tuple[float, np.ndarray]:
    """Step ``model`` (an :class:`~needlesim.models.energy_3d.InsertionModel3D`) from its depth to
    ``to_mm`` with the guide force ``force_N`` held and the servo turning from ``roll_deg`` toward
    ``command_deg`` at ``rate_deg_per_mm``, in sub-steps of at most
    :data:`~needlesim.steering.MODEL_ROLL_STEP_DEG` while it turns; ``on_step(model)`` after every
    step. Returns ``(roll_deg, tip (x, y) [mm])`` at ``to_mm``."""
    from needlesim.steering import MODEL_ROLL_STEP_DEG

    at, roll, tip = model.depth_mm, roll_deg, model.tip_mm
    while at < to_mm - 1e-12:
        turn = command_deg - roll
        if abs(turn) > 1e-12:  # turning: sub-steps of at most MODEL_ROLL_STEP_DEG
            step = min(to_mm - at, MODEL_ROLL_STEP_DEG / rate_deg_per_mm, abs(turn) / rate_deg_per_mm)
            roll += math.copysign(min(abs(turn), rate_deg_per_mm * step), turn)
        else:
            step = to_mm - at
        at = to_mm if to_mm - (at + step) < 1e-9 else at + step
        tip = model.step(at, force_N, tip_force_N, roll)
        if on_step is not None:
            on_step(model)
    return roll, tip


def _bench_loop(scenario, policy, depth, engine: str):
    """The engine's bench (:func:`~needlesim.experiments.bench_run.make_bench`, noise seed 0): the
    scenario's insertion sampled at each step depth, the commands set there (the peak guide force is
    the bench's true one)."""
    from needlesim.experiments.bench_run import make_bench, run_sampled

    bench = make_bench(scenario, engine, 0)

    def command(observation):
        roll, force = policy(observation)
        bench.set_rotation_deg(roll)
        if force is not None:
            bench.set_guide_force((float(force[0]), float(force[1])))

    def on_sample(k, sample):
        command((sample["depth_mm"], sample["tip_x_mm"], sample["tip_mm"]))

    command((scenario.insertion.pre_insertion_mm, 0.0, 0.0))
    sampled = run_sampled(bench, depth, on_sample)
    return sampled.tip_x_mm, sampled.tip_mm, sampled.obstacle_clearance_mm, sampled.peak_abs_force_N
