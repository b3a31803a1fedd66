"""Model-based needle steering with lateral actuation only (thesis Chapter 7).

Two phases, both built on the Chapter 6 energy model :mod:`needlesim.models.energy` (conventions:
:mod:`needlesim.conventions`; ``z`` from the template, tissue surface at ``z = c``) with the thesis's
tissue physics (``tip_position``, full bevel force from entry): it is the controller's internal
model; a plant given to :func:`track_plan` may follow other physics.

1. Trajectory planning (Section 7.1.1). The guide force profile is restricted to one pulse, eq. (7.1)::

       F_l(d) = F_lc [h(d - d_l1) - h(d - d_l2)]

   (applied for ``d_l1 <= d < d_l2``, :func:`needlesim.models.profiles.lateral_force_profile`),
   with ``d_l2`` fixed (the depth beyond which the guide is no longer effective, 100 mm in
   Section 7.2). The cost is the residual (7.2) between the needle shape at the final depth and the
   target line ``tau = 0``::

       R(F_lc, d_l1) = sum_{z in inserted section} (u_f(z; F_lc, d_l1) - tau)^2      [mm^2]

   sampled about ``spacing`` apart over ``c + line_start <= z <= c + d_f`` (``line_start`` is a depth
   below the surface, the thesis's ``d_s``). Each evaluation is one
   :func:`~needlesim.models.energy.simulate_insertion`. ``d_l1`` is found by the bounded compass
   search :func:`pattern_search` (the thesis uses MATLAB pattern search on both parameters); for
   each ``d_l1`` the optimal ``F_lc`` within its bounds is exact, because R is a quadratic in
   ``F_lc`` (the model is linear in its loads), fixed by three runs. Deviation from the thesis: a
   2-D compass search stalls in the curved valley of R (a later ``d_l1`` needs a larger
   ``|F_lc|``; at steps below the insertion step the ``d_l1`` moves only change the bin), and
   stopped at R = 54 to 64 mm^2 (optimum 41 mm^2) in the thesis setup; profiling ``F_lc`` out
   removes the valley.
   The optimal run's tip trajectory is the reference for phase 2.

2. On-line adjustment (Section 7.1.2). At each step the controller's model is set to the
   measured tip path so far and the inverse model (7.3)-(7.5),
   :meth:`~needlesim.models.energy.InsertionModel.lateral_force_for_tip`, gives the guide force that
   takes the tip from there to the planned tip at the next depth. The force is removed (reference
   zero for the rest of the insertion) as soon as ``|F_l| > F_l,max`` (8 N), the change from the
   previous sample ``|Delta F_l| > 4 N``, or ``d > d_l2``.

Deviations / interpretations:

* The thesis prints no sampling of (7.2); here the residual is the sum over the shape samples of
  :meth:`~needlesim.models.energy.InsertionModel.sampled_shape` (spacing ``residual_spacing_mm``)
  that lie in the section, so R has units mm^2 and scales with the sample count.
* The insertion is quasi-static in depth steps, and the profile is sampled at the step depths, so R
  is piecewise constant in ``d_l1`` (every ``d_l1`` in ``(d_{k-1}, d_k]`` gives the same force
  sequence) while it is a smooth quadratic in ``F_lc`` (the model is linear in its loads). The
  reported ``d_l1`` is the point the search stopped at; ``first_force_depth_mm`` is the first step
  depth at which the force acts.
* The controller's "measured state" is the measured tip path (piecewise linear between the
  measured tips, straight over any pre-insertion), as the thesis's controller only knows the
  ultrasound tip measurements. A safety removal also applies at the step that triggered it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from needlesim import validation
from needlesim.conventions import EI_18G_NM2
from needlesim.models.energy import (DEFAULT_N_MODES, InsertionModel, insertion_depths,
                                     simulate_insertion)
from needlesim.models.profiles import lateral_force_profile

# ------------------------------------------------------------------------------ pattern search


@dataclass(frozen=True)
class PatternSearchResult:
    """Outcome of :func:`pattern_search`: the best point ``x``, its value ``f``, the number of
    function evaluations, and whether every step fell below ``tol`` (False: ``max_evals`` hit)."""

    x: np.ndarray
    f: float
    evaluations: int
    converged: bool


def _bounds_arrays(bounds, n: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        pairs = np.asarray(bounds, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"bounds must be a sequence of (lower, upper) pairs, got {bounds!r}") from None
    if pairs.shape != (n, 2):
        raise ValueError(f"bounds must hold one (lower, upper) pair per coordinate ({n}), "
                         f"got shape {pairs.shape}")
    lower, upper = pairs[:, 0], pairs[:, 1]
    if np.any(np.isnan(pairs)) or not np.all(lower <= upper):
        raise ValueError(f"bounds must satisfy lower <= upper, got {pairs.tolist()}")
    return lower, upper


def pattern_search(fun: Callable[[np.ndarray], float], x0, step, bounds, tol=1e-6,
                   max_evals: int = 2000) -> PatternSearchResult:
    """Minimise ``fun`` over a box with a compass (coordinate pattern) search.

    Each iteration polls ``x +- step_i e_i`` for every coordinate (clipped to ``bounds``), moves to
    the best poll point if it strictly improves ``f``, and otherwise halves every step; it stops
    when every ``step_i <= tol_i`` or after ``max_evals`` evaluations.

    Why this and not scipy: the thesis (Section 7.1.1) uses MATLAB's derivative-free pattern
    search, and the planning cost is not differentiable in the start depth ``d_l1`` (it is piecewise
    constant between the discrete insertion steps), so gradient methods see zero or undefined
    gradients there; scipy has no pattern search.

    ``x0``: start point (inside ``bounds``); ``step``: initial step per coordinate (scalar or array,
    > 0); ``bounds``: ``(lower, upper)`` per coordinate (``+-inf`` allowed); ``tol``: final step
    per coordinate (scalar or array, > 0). Units are those of ``x``.
    """
    x = np.atleast_1d(validation.finite("x0", x0)).astype(float)
    if x.ndim != 1:
        raise ValueError(f"x0 must be a 1-d point, got shape {x.shape}")
    n = x.size
    steps = np.broadcast_to(validation.positive("step", step), (n,)).astype(float)
    tols = np.broadcast_to(validation.positive("tol", tol), (n,)).astype(float)
    if isinstance(max_evals, bool) or not isinstance(max_evals, (int, np.integer)) or max_evals < 1:
        raise ValueError(f"max_evals must be a positive integer, got {max_evals!r}")
    lower, upper = _bounds_arrays(bounds, n)
    if np.any(x < lower) or np.any(x > upper):
        raise ValueError(f"x0 must lie within bounds, got {x.tolist()}")

    directions = np.concatenate((np.eye(n), -np.eye(n)))
    best = float(fun(x.copy()))
    evaluations = 1
    while np.any(steps > tols):
        candidate, candidate_f = None, best
        for direction in directions:
            if evaluations >= max_evals:
                return PatternSearchResult(x, best, evaluations, False)
            trial = np.clip(x + direction * steps, lower, upper)
            if np.array_equal(trial, x):
                continue
            value = float(fun(trial.copy()))
            evaluations += 1
            if value < candidate_f:
                candidate, candidate_f = trial, value
        if candidate is None:
            steps = steps / 2.0
        else:
            x, best = candidate, candidate_f
    return PatternSearchResult(x, best, evaluations, True)


# ------------------------------------------------------------------------------------ planning


@dataclass(frozen=True)
class Plan:
    """An optimal pulse (7.1) and its predicted insertion.

    ``lateral_force_N`` (F_lc) acts for ``start_depth_mm`` (d_l1) ``<= d <`` ``release_depth_mm``
    (d_l2); ``first_force_depth_mm`` is the first step depth where it acts (NaN if none).
    ``residual_mm2``: R (7.2) at the optimum; ``unsteered_residual_mm2``: R with no force.
    ``depth_mm``, ``tip_mm``, ``force_N``: the planned step depths, tip trajectory and force
    sequence; ``shape_z_mm``, ``shape_u_mm``: the planned final shape (z from the template).
    The remaining fields record the planner's model so that :func:`track_plan` can rebuild it.
    """

    lateral_force_N: float
    start_depth_mm: float
    release_depth_mm: float
    first_force_depth_mm: float
    residual_mm2: float
    unsteered_residual_mm2: float
    evaluations: int
    depth_mm: np.ndarray
    tip_mm: np.ndarray
    force_N: np.ndarray
    shape_z_mm: np.ndarray
    shape_u_mm: np.ndarray
    tissue_mm: float
    guide_mm: float
    layers: object
    tip_force_N: float
    pre_insertion_mm: float
    EI_Nm2: float
    n_modes: int

    def model(self) -> InsertionModel:
        """A fresh planner model (reset to the pre-insertion depth)."""
        model = InsertionModel(self.tissue_mm, self.guide_mm, self.layers, self.EI_Nm2, self.n_modes)
        model.reset(self.pre_insertion_mm)
        return model


def pulse_profile(start_depth_mm: float, release_depth_mm: float,
                  lateral_force_N: float) -> Callable[[np.ndarray], np.ndarray]:
    """Force profile (7.1) as a callable of depth [mm] -> force [N], for ``simulate_insertion``."""
    segments = [(start_depth_mm, release_depth_mm, lateral_force_N)]
    return lambda depth_mm: lateral_force_profile(depth_mm, segments)


def _section_mask(z_mm: np.ndarray, tissue_mm: float, line_start_mm: float) -> np.ndarray:
    # shape samples in the target section, from c + line_start to the tip (1e-9: sampling round-off)
    return z_mm >= tissue_mm + line_start_mm - 1e-9


class _Planner:
    """The planning problem: fixed model, depths and target section; runs and scores pulses."""

    def __init__(self, tissue_mm, guide_mm, layers, tip_force_N, depth_mm, step_mm,
                 pre_insertion_mm, release_depth_mm, line_start_mm, residual_spacing_mm, EI_Nm2,
                 n_modes):
        self.tissue = float(validation.positive("tissue_mm", tissue_mm))
        self.tip_force = float(validation.finite("tip_force_N", tip_force_N))
        final = float(validation.positive("depth_mm", depth_mm))
        self.release = float(validation.positive("release_depth_mm", release_depth_mm))
        self.line_start = float(validation.nonnegative("line_start_mm", line_start_mm))
        validation.at_most("line_start_mm", self.line_start, final, "depth_mm")
        spacing = float(validation.positive("residual_spacing_mm", residual_spacing_mm))
        self.depths = insertion_depths(final, step_mm, pre_insertion_mm)
        self.model = dict(tissue_mm=self.tissue, guide_mm=float(guide_mm), layers=layers,
                          EI_Nm2=float(EI_Nm2), n_modes=n_modes,
                          pre_insertion_mm=float(pre_insertion_mm))
        self.spacing = spacing

    def run(self, force: float, start: float):
        return simulate_insertion(self.depths, pulse_profile(start, self.release, force),
                                  self.tip_force, shape_spacing_mm=self.spacing, **self.model)

    def residual(self, result) -> float:
        inside = _section_mask(result.shape_z_mm, self.tissue, self.line_start)
        return float(np.sum(result.shape_u_mm[inside] ** 2))

    def plan(self, force: float, start: float, evaluations: int) -> Plan:
        best = self.run(force, start)
        acting = self.depths[best.lateral_force_N != 0]
        return Plan(force, start, self.release, float(acting[0]) if acting.size else math.nan,
                    self.residual(best), self.residual(self.run(0.0, start)), evaluations,
                    best.depth_mm, best.tip_mm, best.lateral_force_N, best.shape_z_mm,
                    best.shape_u_mm, tip_force_N=self.tip_force, **self.model)


def evaluate_plan(tissue_mm: float, guide_mm: float, layers, tip_force_N: float,
                  lateral_force_N: float, start_depth_mm: float, depth_mm: float = 140.0,
                  step_mm: float = 1.0, pre_insertion_mm: float = 0.0,
                  release_depth_mm: float = 100.0, line_start_mm: float = 0.0, *,
                  residual_spacing_mm: float = 1.0, EI_Nm2: float = EI_18G_NM2,
                  n_modes: int = DEFAULT_N_MODES) -> Plan:
    """The :class:`Plan` of a given pulse (7.1) ``F_lc = lateral_force_N`` from ``d_l1 =
    start_depth_mm`` (e.g. the thesis's published one), without searching; arguments as in
    :func:`plan_trajectory`."""
    planner = _Planner(tissue_mm, guide_mm, layers, tip_force_N, depth_mm, step_mm,
                       pre_insertion_mm, release_depth_mm, line_start_mm, residual_spacing_mm,
                       EI_Nm2, n_modes)
    force = float(validation.finite("lateral_force_N", lateral_force_N))
    start = float(validation.nonnegative("start_depth_mm", start_depth_mm))
    return planner.plan(force, start, 0)


def plan_trajectory(tissue_mm: float, guide_mm: float, layers, tip_force_N: float,
                    depth_mm: float = 140.0, step_mm: float = 1.0, pre_insertion_mm: float = 0.0,
                    release_depth_mm: float = 100.0, line_start_mm: float = 0.0,
                    force_bounds_N: Sequence[float] = (-10.0, 0.0),
                    start_bounds_mm: Sequence[float] = (0.0, 60.0), *,
                    initial_start_mm: float | None = None, start_tol_mm: float = 0.05,
                    residual_spacing_mm: float = 1.0, max_evals: int = 1000,
                    EI_Nm2: float = EI_18G_NM2, n_modes: int = DEFAULT_N_MODES) -> Plan:
    """Plan the pulse (7.1) that minimises the residual (7.2) to the line ``tau = 0`` (Section 7.1.1).

    Model: ``tissue_mm`` (c), ``guide_mm`` (c2), ``layers``, ``EI_Nm2``, ``n_modes`` as in
    :class:`~needlesim.models.energy.InsertionModel`; signed tip force ``tip_force_N``. Insertion:
    steps of ``step_mm`` from ``pre_insertion_mm`` to ``depth_mm``; the force acts up to
    ``release_depth_mm`` (d_l2). Target section: depths ``line_start_mm`` to ``depth_mm`` below the
    surface, sampled ``residual_spacing_mm`` apart. Search: ``d_l1`` in ``start_bounds_mm`` by
    :func:`pattern_search` from ``initial_start_mm`` (default mid-bounds; initial step a quarter of
    the width, final step ``start_tol_mm``); for each ``d_l1`` the best ``F_lc`` in
    ``force_bounds_N`` is exact (R is quadratic in ``F_lc``: three runs fix it). ``evaluations``
    counts the insertions simulated.
    """
    planner = _Planner(tissue_mm, guide_mm, layers, tip_force_N, depth_mm, step_mm,
                       pre_insertion_mm, release_depth_mm, line_start_mm, residual_spacing_mm,
                       EI_Nm2, n_modes)
    force_lo, force_hi = _pair("force_bounds_N", force_bounds_N)
    start_lo, start_hi = _pair("start_bounds_mm", start_bounds_mm)
    validation.nonnegative("start_bounds_mm", start_lo)
    validation.at_most("start_bounds_mm", start_hi, planner.release, "release_depth_mm")
    forces = np.array([force_lo, 0.5 * (force_lo + force_hi), force_hi])

    def best_force(start: float) -> tuple[float, float]:
        # R is an exact quadratic in F_lc (the model is linear in its loads): fit it through three
        # forces and take its minimum within the bounds
        values = [planner.residual(planner.run(f, start)) for f in forces]
        if force_hi == force_lo:
            return force_lo, values[0]
        quadratic = np.polynomial.Polynomial.fit(forces, values, 2).convert()
        curvature = quadratic.coef[2] if quadratic.coef.size > 2 else 0.0
        vertex = -quadratic.coef[1] / (2 * curvature) if curvature > 0 else force_lo
        candidates = np.array([force_lo, force_hi, min(max(vertex, force_lo), force_hi)])
        force = float(candidates[np.argmin(quadratic(candidates))])
        return force, float(quadratic(force))

    x0 = 0.5 * (start_lo + start_hi) if initial_start_mm is None else initial_start_mm
    search = pattern_search(lambda x: best_force(float(x[0]))[1], [x0],
                            step=max(start_hi - start_lo, 1e-9) / 4, bounds=[(start_lo, start_hi)],
                            tol=validation.positive("start_tol_mm", start_tol_mm),
                            max_evals=max_evals)
    start = float(search.x[0])
    return planner.plan(best_force(start)[0], start, 3 * (search.evaluations + 1))


def _pair(name: str, value) -> tuple[float, float]:
    pair = np.asarray(validation.finite(name, value), dtype=float)
    if pair.shape != (2,) or not pair[0] <= pair[1]:
        raise ValueError(f"{name} must be a (lower, upper) pair with lower <= upper, got {value!r}")
    return float(pair[0]), float(pair[1])


# ------------------------------------------------------------------------------------ tracking


REMOVAL_REASONS = ("max_force", "max_force_change", "release_depth")
"""Why :func:`track_plan` removed the force: ``|F_l| > F_l,max``, ``|Delta F_l| > limit``, ``d > d_l2``."""


@dataclass(frozen=True)
class TrackingResult:
    """A steered insertion (Section 7.1.2).

    Per step: ``depth_mm``, plant tip ``tip_mm``, the tip the controller saw ``measured_tip_mm``,
    ``planned_tip_mm``, the inverse model's force ``predicted_force_N`` (NaN after removal) and the
    applied ``force_N``. ``removed_at_mm`` / ``removal_reason`` (one of :data:`REMOVAL_REASONS`):
    first step depth at which a safety criterion fired (NaN / None if none). ``shape_z_mm``,
    ``shape_u_mm``: the plant's final shape. Metrics: ``max_tracking_error_mm`` = max |tip - planned
    tip|, ``final_tip_mm``, ``unsteered_final_tip_mm`` (plant, no force) and ``reduction_percent`` =
    100 (1 - |final tip| / |unsteered final tip|).
    """

    depth_mm: np.ndarray
    tip_mm: np.ndarray
    measured_tip_mm: np.ndarray
    planned_tip_mm: np.ndarray
    predicted_force_N: np.ndarray
    force_N: np.ndarray
    removed_at_mm: float
    removal_reason: str | None
    shape_z_mm: np.ndarray
    shape_u_mm: np.ndarray
    max_tracking_error_mm: float
    final_tip_mm: float
    unsteered_final_tip_mm: float
    reduction_percent: float


class PlanTracker:
    """The on-line adjustment of Section 7.1.2 for any plant, one step at a time.

    :meth:`measure` appends a measured tip to the controller's path; :meth:`command` gives the guide
    force to hold over the step that ends at ``plan.depth_mm[k]``: the inverse model (7.4, 7.5) on
    the plan's model, reset to the measured path, for the planned tip there. The three safety
    criteria remove the force for the rest of the insertion: ``|F_l| > max_force_N`` (F_l,max,
    8 N in Section 7.2), ``|Delta F_l| > max_force_change_N`` (4 N) or ``depth > release_depth_mm``
    (d_l2, default the plan's); ``removed_at_mm`` and ``removal_reason`` (one of
    :data:`REMOVAL_REASONS`) then say when and why.
    """

    def __init__(self, plan: Plan, max_force_N: float = 8.0, max_force_change_N: float = 4.0,
                 release_depth_mm: float | None = None):
        if not isinstance(plan, Plan):
            raise ValueError(f"plan must be a Plan from plan_trajectory, got {type(plan).__name__}")
        self.plan = plan
        self.max_force_N = float(validation.positive("max_force_N", max_force_N))
        self.max_force_change_N = float(validation.positive("max_force_change_N", max_force_change_N))
        self.release_depth_mm = plan.release_depth_mm if release_depth_mm is None else float(
            validation.positive("release_depth_mm", release_depth_mm))
        self._model = plan.model()
        path = self._model.tip_path
        self._path_depth, self._path_tip = list(path.depth_mm), list(path.tip_mm)
        self._previous_N = 0.0
        self.removed_at_mm, self.removal_reason = math.nan, None
        self.predicted_N = math.nan
        """The inverse model's force at the last :meth:`command` (NaN once the force is removed)."""

    def measure(self, depth_mm: float, tip_mm: float) -> None:
        """Record the tip measured at ``depth_mm`` (deeper than the last recorded point)."""
        if depth_mm > self._path_depth[-1] + 1e-9:
            self._path_depth.append(float(depth_mm))
            self._path_tip.append(float(tip_mm))

    def command(self, k: int) -> float:
        """Guide force [N] for the step ending at ``plan.depth_mm[k]`` (0 once removed)."""
        self.predicted_N = math.nan
        if self.removal_reason is not None:
            return 0.0
        depth = float(self.plan.depth_mm[k])
        # a measurement taken at or beyond this step's depth (a bench running slightly ahead of the
        # plan's depths) cannot be part of the path the step starts from
        count = int(np.searchsorted(self._path_depth, depth - 1e-6))
        self._model.reset(path_depth_mm=self._path_depth[:count], path_tip_mm=self._path_tip[:count])
        force = float(self._model.lateral_force_for_tip(depth, self.plan.tip_mm[k], self.plan.tip_force_N))
        self.predicted_N = force
        if abs(force) > self.max_force_N:
            self.removal_reason = "max_force"
        elif abs(force - self._previous_N) > self.max_force_change_N:
            self.removal_reason = "max_force_change"
        elif depth > self.release_depth_mm:
            self.removal_reason = "release_depth"
        if self.removal_reason is not None:
            self.removed_at_mm = depth
            return 0.0
        self._previous_N = force
        return force


def track_plan(plan: Plan, plant: InsertionModel | None = None, plant_tip_force_N: float | None = None,
               *, max_force_N: float = 8.0, max_force_change_N: float = 4.0,
               release_depth_mm: float | None = None, noise_mm: float = 0.0,
               seed: int | None = None) -> TrackingResult:
    """Steer a plant along the plan with the on-line adjustment of Section 7.1.2.

    ``plan``: from :func:`plan_trajectory`; the controller uses the plan's model and tip force.
    ``plant``: the simulated needle-tissue system, an :class:`InsertionModel` (default: the plan's
    model; it is copied and reset to the plan's pre-insertion, the argument is not modified) driven
    with the signed tip force ``plant_tip_force_N`` (default: the plan's). ``noise_mm``: standard
    deviation of Gaussian noise (generator seeded with ``seed``) added to the tip the controller
    measures. Safety limits: ``max_force_N`` (F_l,max, 8 N in Section 7.2), ``max_force_change_N``
    (Delta F_l, 4 N) and ``release_depth_mm`` (d_l2, default the plan's).
    """
    tracker = PlanTracker(plan, max_force_N, max_force_change_N, release_depth_mm)
    if plant is not None and not isinstance(plant, InsertionModel):
        raise ValueError(f"plant must be an InsertionModel, got {type(plant).__name__}")
    plant_tip_force = plan.tip_force_N if plant_tip_force_N is None else float(
        validation.finite("plant_tip_force_N", plant_tip_force_N))
    noise = float(validation.nonnegative("noise_mm", noise_mm))
    rng = np.random.default_rng(seed)

    plant = plan.model() if plant is None else plant.copy()
    plant.reset(plan.pre_insertion_mm)
    unsteered = plant.copy()
    depths = plan.depth_mm
    n = depths.size
    tips, measured = np.empty(n), np.empty(n)
    predicted, applied = np.full(n, np.nan), np.zeros(n)
    for k, depth in enumerate(depths):
        applied[k] = tracker.command(k)
        predicted[k] = tracker.predicted_N
        tips[k] = plant.step(depth, applied[k], plant_tip_force)
        measured[k] = tips[k] + (rng.normal(0.0, noise) if noise > 0 else 0.0)
        tracker.measure(depth, measured[k])
        unsteered.step(depth, 0.0, plant_tip_force)

    z, u = plant.sampled_shape()
    free = unsteered.tip_mm
    reduction = 100.0 * (1.0 - abs(tips[-1]) / abs(free)) if free != 0 else math.nan
    return TrackingResult(depths.copy(), tips, measured, plan.tip_mm.copy(), predicted, applied,
                          tracker.removed_at_mm, tracker.removal_reason, z, u,
                          float(np.max(np.abs(tips - plan.tip_mm))),
                          float(tips[-1]), float(free), float(reduction))
