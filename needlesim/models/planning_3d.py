"""Open-loop steering planned in 3D: the Chapter 7 planner's idea with roll angles and guide force vectors.

The planar planner (:mod:`needlesim.models.planning`, Section 7.1.1) restricts the guide force to
one pulse ``F_lc`` over ``[d_l1, d_l2)`` and searches its parameters on the energy model for the
final shape that best meets the target line. Here the target is a point ``(x, y, depth)`` of the
scenario's ``[target]``, the needle bends in both lateral axes, and the inputs are those of the
scenario schema's 3D steering (:mod:`needlesim.steering`):

* the bevel's roll: a turn ``phi_0`` before the run (a rotation event at depth 0) and up to
  ``n_rotations`` further events ``(depth_i, angle_i)`` (relative turns, as ``steering.rotations``);
* one guide force pulse of magnitude ``0 <= F <= max_force_N`` along ``direction_deg`` (the
  schema's ``steering.lateral`` with a direction), held for ``start_mm <= d < end_mm`` inside the
  window ``force_window_mm``;
* with ``duty_cycle=True``, the duty cycle of a spin over the whole run (``steering.duty_cycle``
  with the scenario's ``steering.spin_period_mm``): it scales how much the bevel curves the path,
  ``(1 - DC)`` (benchmarks/duty_cycle.py), in the direction the roll events leave it. The servo
  limits the spin (:data:`~needlesim.steering.MAX_ROTATION_SPEED_DEG_S`): a duty cycle below the
  smallest it can turn, ``DC_min = 360 v / (omega_max P)``, is searched as 0 below ``DC_min / 2``
  and as ``DC_min`` above.

The rotation budget is the count of events (the pre-run turn included), ``1 + n_rotations`` at most
(``pre_roll=False``: ``n_rotations``); the spin's turns are not counted in it. The prediction model
(:func:`evaluate_plan_3d`) is the model engine's needle without its bench: the 3D energy model
(:class:`~needlesim.models.energy_3d.InsertionModel3D`) with the scenario's tissue physics
(:func:`~needlesim.experiments.common.model_engine_options`), stepped quasi-statically through the
candidate's schedule (:func:`~needlesim.experiments.common.schedule_3d`: the rotation servo turning
over depth, the guide force ideal, no sensors), the obstacles' clearance measured along the
predicted shape after every step. The benches then differ from the prediction by their guide's
PID and stepping (on ``beyond/pubic-arch``: 0.003 mm predicted, 0.33 mm on the model engine's
bench, 0.35 mm on the testbed).

Cost, minimised::

    J = e_target + w max(0, c_req - c_min)

with ``e_target`` the 3D distance from the final tip to the target [mm] and ``c_min`` the run's
``min_obstacle_clearance_mm`` (the margin each obstacle's ``clearance_mm`` asks for already
subtracted, :mod:`needlesim.obstacles`); ``c_req = clearance_margin_mm`` is extra room kept for the
model's error against the bench (the penalty is exact-zero once the shape keeps it), ``w =
penalty_weight``. Search: :func:`scipy.optimize.differential_evolution` over the bounded parameters
(seeded, deterministic; the planner's parameters are rounded to the precision written in a scenario,
0.1 mm, 0.1 degree, 0.01 N, before each evaluation, so the plan written out predicts exactly what
was optimised), with at most ``max_evaluations`` model runs, then a bounded Nelder-Mead polish of
the best point with what is left of a ``polish_evaluations`` budget. The planar planner profiles its
force out exactly (the model is linear in its loads); here the clearance constraint and the roll
angles make the cost non-convex, so every parameter is searched.

Deviation from the thesis: Chapter 7 plans the force pulse only, for a target line in one plane,
and adjusts it on line; this plans the roll too, against a point and obstacles, open loop.

Reproduce the bundled ``beyond/pubic-arch`` steering: ``python benchmarks/plan_pubic_arch.py``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import differential_evolution, minimize

from needlesim import validation
from needlesim.scenario import LateralSegment, RotationEvent, Scenario, ScenarioError
from needlesim.steering import MAX_ROTATION_SPEED_DEG_S


@dataclass(frozen=True)
class Plan3D:
    """An open-loop 3D steering and what the model predicts for it.

    ``rotations``: ``(depth_mm, angle_deg)`` relative turns in increasing depth (depth 0: before the
    run); ``force_N`` along ``direction_deg`` for ``start_mm <= d < end_mm`` (``force_N = 0``: no guide
    force); ``duty_cycle``: the spin's (``steering.duty_cycle``; 0: none). ``target_error_mm``, ``min_clearance_mm`` (None without obstacles) and ``cost`` are the
    model engine's for this steering; ``evaluations`` the model runs the search took.
    """

    rotations: tuple[tuple[float, float], ...]
    force_N: float
    direction_deg: float
    start_mm: float
    end_mm: float
    duty_cycle: float = 0.0
    target_error_mm: float = math.nan
    min_clearance_mm: float | None = None
    cost: float = math.nan
    evaluations: int = 0

    def steering_overrides(self) -> dict:
        """The plan as scenario overrides (:func:`needlesim.scenario.load_scenario`): the whole
        ``[steering]`` rotation, spin and force schedule (``rotations_mm`` emptied)."""
        lateral = [] if self.force_N <= 0 else [{"start_mm": self.start_mm, "end_mm": self.end_mm,
                                                 "force_N": self.force_N, "direction_deg": self.direction_deg}]
        return {"steering.rotations_mm": [], "steering.duty_cycle": self.duty_cycle,
                "steering.rotations": [{"depth_mm": d, "angle_deg": a} for d, a in self.rotations],
                "steering.lateral": lateral}

    def apply(self, scenario: Scenario) -> Scenario:
        """``scenario`` with this steering (the rest of its ``[steering]``, the servo's ramp, kept)."""
        lateral = () if self.force_N <= 0 else (LateralSegment(self.start_mm, self.end_mm, self.force_N,
                                                               self.direction_deg),)
        steering = dataclasses.replace(scenario.steering, rotations_mm=(), duty_cycle=self.duty_cycle, lateral=lateral,
                                       rotations=tuple(RotationEvent(d, a) for d, a in self.rotations))
        return dataclasses.replace(scenario, steering=steering)


SHAPE_SPACING_MM = 1.0
"""Spacing of the predicted centreline's points measured against the obstacles [mm]."""


def evaluate_plan_3d(scenario: Scenario, plan: Plan3D) -> tuple[float, float | None]:
    """``(target_error_mm, min_obstacle_clearance_mm)`` the planner predicts for ``scenario`` with
    the plan's steering (module docstring; clearance None without obstacles)."""
    from needlesim.experiments.common import bench_model_3d, schedule_3d, step_depths  # they import the models
    from needlesim.obstacles import ClearanceTracker

    steered = plan.apply(scenario)
    depth, roll, fx, fy = schedule_3d(steered, step_depths(steered))
    model = bench_model_3d(steered)
    tracker = ClearanceTracker(steered.obstacles, steered.needle.outer_diameter_mm / 2) if steered.obstacles else None
    tip = model.tip_mm
    for k in range(depth.size):
        tip = model.step(depth[k], (fx[k], fy[k]), steered.tissue.tip_force_N, roll[k])
        if tracker is not None:
            tracker.update(_centreline_mm(model, steered))
    target = steered.target
    error = math.dist((tip[0], tip[1], depth[-1]), (target.x_mm, target.y_mm, target.depth_mm))
    return float(error), None if tracker is None else min(tracker.clearance_mm.values())


def _centreline_mm(model, scenario: Scenario) -> np.ndarray:
    """The model needle's centreline in template coordinates (conventions), base to tip [mm]: its
    sampled shape inside the template's span and beyond, straight behind the template."""
    z, u = model.sampled_shape(SHAPE_SPACING_MM)
    surface = scenario.setup.template_to_tissue_mm
    base = [0.0, 0.0, model.length_mm - scenario.needle.length_mm - surface]
    return np.vstack((base, np.column_stack((u, z - surface))))


class _Decoder:
    """The search vector ``x`` <-> a :class:`Plan3D` (module docstring): ``[phi_0]`` (pre_roll),
    ``(depth_i, angle_i)`` per extra rotation, ``F, direction, start, length``, then ``[DC]``
    (duty_cycle)."""

    def __init__(self, scenario: Scenario, max_force_N: float, pre_roll: bool, n_rotations: int, window,
                 duty_cycle: bool):
        ins = scenario.insertion
        self.pre_roll, self.n_rotations, self.duty_cycle = pre_roll, n_rotations, duty_cycle
        self.final_mm = ins.depth_mm
        # the least duty cycle the servo can spin (a full turn in DC P at v), rounded up to 0.01
        self.min_duty_cycle = math.ceil(100.0 * 360.0 * ins.speed_mm_s
                                        / (MAX_ROTATION_SPEED_DEG_S * scenario.steering.spin_period_mm)) / 100.0
        lo, hi = window
        bounds = [(-180.0, 180.0)] if pre_roll else []
        bounds += [(ins.pre_insertion_mm, ins.depth_mm), (-180.0, 180.0)] * n_rotations
        bounds += [(0.0, max_force_N), (-180.0, 180.0), (lo, hi), (1.0, hi - lo)]
        bounds += [(0.0, 1.0)] if duty_cycle else []
        self.bounds = bounds

    def plan(self, x) -> Plan3D:
        x = [float(v) for v in np.clip(x, [b[0] for b in self.bounds], [b[1] for b in self.bounds])]
        events: dict[float, float] = {}
        i = 0
        if self.pre_roll:
            events[0.0] = round(x[0], 1)
            i = 1
        for _ in range(self.n_rotations):
            depth = round(x[i], 1)
            events[depth] = events.get(depth, 0.0) + round(x[i + 1], 1)
            i += 2
        rotations = tuple((d, a) for d, a in sorted(events.items()) if a != 0.0)
        force, direction = round(x[i], 2), round(x[i + 1], 1)
        start = round(x[i + 2], 1)
        end = round(min(start + x[i + 3], self.bounds[i + 2][1]), 1)
        if force <= 0 or end <= start:
            force, direction, start, end = 0.0, 90.0, 0.0, 0.0
        duty = 0.0
        if self.duty_cycle:
            duty = round(x[i + 4], 2)
            duty = 0.0 if duty < 0.5 * self.min_duty_cycle else max(duty, self.min_duty_cycle)
        return Plan3D(rotations, force, direction, start, end, duty)


def plan_steering_3d(scenario: Scenario, *, max_force_N: float | None = None, pre_roll: bool = True,
                     n_rotations: int = 0, duty_cycle: bool = False,
                     force_window_mm: tuple[float, float] | None = None,
                     clearance_margin_mm: float = 0.25, penalty_weight: float = 20.0,
                     max_evaluations: int = 400, polish_evaluations: int = 0, popsize: int = 8,
                     seed: int = 0) -> Plan3D:
    """Plan the open-loop steering of a 3D insertion scenario (module docstring).

    ``scenario``: an ``insertion`` scenario with a ``[target]`` at its final depth (its own steering
    is replaced); ``max_force_N``: the guide force limit (default the scenario's
    ``planned_steering`` ``F_l,max``, 8 N, Section 7.2); ``pre_roll`` and ``n_rotations``: the
    rotation budget; ``duty_cycle``: plan a spin's duty cycle too; ``force_window_mm``: where the pulse may act (default the run,
    ``[pre_insertion_mm, depth_mm]``); ``clearance_margin_mm``, ``penalty_weight``: the clearance
    penalty; ``max_evaluations``: the differential evolution's budget of model runs (its population
    ``popsize`` times the number of parameters per generation); ``polish_evaluations``: a Nelder-Mead
    polish's; ``seed``: the search's. Returns the best plan found with its model prediction.
    """
    if not scenario.target.defined:
        raise ScenarioError("plan_steering_3d needs a [target]")
    if scenario.target.depth_mm != scenario.insertion.depth_mm:
        raise ScenarioError("plan_steering_3d plans for a target at the final depth: set insertion.depth_mm = "
                            f"target.depth_mm = {scenario.target.depth_mm}")
    if max_force_N is None:
        from needlesim.scenario import PlannedSteeringOptions

        max_force_N = PlannedSteeringOptions().max_force_N
    max_force_N = float(validation.positive("max_force_N", max_force_N))
    n_rotations = int(n_rotations)
    if n_rotations < 0:
        raise ValueError(f"n_rotations must be >= 0, got {n_rotations}")
    ins = scenario.insertion
    window = force_window_mm or (ins.pre_insertion_mm, ins.depth_mm)
    if not ins.pre_insertion_mm <= window[0] < window[1] <= ins.depth_mm:
        raise ValueError(f"force_window_mm must lie within [{ins.pre_insertion_mm}, {ins.depth_mm}], got {window}")
    decoder = _Decoder(scenario, max_force_N, bool(pre_roll), n_rotations, window, bool(duty_cycle))
    cache: dict[tuple, tuple[float, float, float | None]] = {}  # one model run per distinct rounded plan

    def run(x) -> tuple[Plan3D, tuple[float, float, float | None]]:
        plan = decoder.plan(x)
        key = (plan.rotations, plan.force_N, plan.direction_deg, plan.start_mm, plan.end_mm, plan.duty_cycle)
        if key not in cache:
            error, clearance = evaluate_plan_3d(scenario, plan)
            shortfall = 0.0 if clearance is None else max(0.0, clearance_margin_mm - clearance)
            cache[key] = (error + penalty_weight * shortfall, error, clearance)
        return plan, cache[key]

    def cost(x) -> float:
        return run(x)[1][0]

    dim = len(decoder.bounds)
    generations = max(0, int(max_evaluations) // (popsize * dim) - 1)
    result = differential_evolution(cost, decoder.bounds, seed=seed, popsize=popsize, maxiter=generations,
                                    tol=0.0, polish=False)
    best = result.x
    if polish_evaluations > 0:
        local = minimize(cost, best, method="Nelder-Mead", bounds=decoder.bounds,
                         options={"maxfev": int(polish_evaluations), "xatol": 0.05, "fatol": 1e-4})
        if local.fun <= result.fun:
            best = local.x
    plan, (total, error, clearance) = run(best)
    return dataclasses.replace(plan, target_error_mm=error, min_clearance_mm=clearance, cost=total,
                               evaluations=len(cache))
