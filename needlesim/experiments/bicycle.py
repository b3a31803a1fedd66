"""``experiment = "bicycle"`` (thesis Chapter 4, Algorithm 4.1): fit, predict, rotate, check.

The procedure (:func:`run_bicycle`, either engine: the two insertions are made on the base-clamped
bench, each a fresh bench of the trial's tissue and noise seed driven by
:func:`~needlesim.experiments.bench_run.run_sampled`; the estimator is fed the *measured* base
force and moment ``M_R``, noisy, filtered and averaged over each model step as in
:mod:`~needlesim.experiments.estimation`):

1. An unrotated insertion to ``options.fit_depth_mm`` on the base-clamped bench; the tip trajectory
   is *estimated* from the base sensor (the thesis uses the Section 3.2 estimator, Model 3), not
   taken from the ground truth.
2. The bicycle model is fitted to the (Savitzky-Golay smoothed) estimate and the optimal rotation
   depth for the target is searched on the ``grid_mm`` grid.
3. A second insertion to ``insertion.depth_mm`` with one 180-degree rotation at that depth (the
   scenario with ``steering.rotations_mm`` set to it, so the bench's stage turns there and its
   encoder gives ``series.bevel_sign``); the
   targeting error is the ground-truth tip at the target depth minus the target offset, and the
   bicycle prediction is compared with the ground truth before and after the rotation (Table 4.2).

The fit, the target and the targeting error are taken relative to the tip at the start of the run
(after the pre-insertion), the reference the thesis's measurements use (Chapter 2: the needle is
pre-inserted so that an initial needle location can be observed). The start is the mean over the
first :data:`START_WINDOW_MM` of the run (:func:`start_reference`), of the estimate for the fit and
of the ground truth for the rotated insertion: a single sample would carry the sensor noise and
the filter's start-up transient into every fitted offset. On the base-clamped
bench the long free needle takes most of its first deflection when the bevel force comes on (about
``F_t L^3 / 3 EI``); relative to that start the trajectory is the smooth, curving path the bicycle
model describes. Series and shape stay in absolute deflection; the bicycle prediction is drawn from
the start position.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from needlesim.experiments.bench_run import SampledRun, make_bench, run_sampled, run_trials
from needlesim.experiments.common import step_depths
from needlesim.experiments.estimation import check_base_clamped
from needlesim.models.bicycle import fit_bicycle, optimal_rotation_depth, tip_trajectory
from needlesim.models.quasistatic import clamp_moment, estimate_tip
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario, ScenarioError

START_WINDOW_MM = 3.0
"""Depth after the first step over which the start reference is averaged, on both engines (the
first four samples at the 1 mm step). Longer windows shift the reference by the trajectory's slope
(about 0.04 mm per mm here) times half the window, which moves the model-engine rotation depth of
ch4/sec42-tissue1 by one grid step from 4 mm on; 3 mm leaves it at 70 mm."""


def start_reference(depth_mm: np.ndarray, values: np.ndarray) -> float:
    """Mean of ``values`` over the first :data:`START_WINDOW_MM` of depth (from ``depth_mm[0]``,
    the first step after the pre-insertion, inclusive), the run's start position [mm]."""
    depth = np.asarray(depth_mm, dtype=float)
    return float(np.mean(np.asarray(values, dtype=float)[depth <= depth[0] + START_WINDOW_MM]))


def _one_bicycle(scenario: Scenario, engine: str, trial: Scenario, seed: int, bench_options: dict | None,
                 recorder=None) -> RunResult:
    """One trial of the Chapter 4 procedure (module docstring); ``recorder`` logs its rotated insertion."""
    options, setup = scenario.options, scenario.setup
    steps = []

    def insert(depth_mm, rotations_mm) -> SampledRun:
        steering = dataclasses.replace(trial.steering, rotations_mm=tuple(rotations_mm))
        bench = make_bench(dataclasses.replace(trial, steering=steering), engine, seed, bench_options,
                           recorder if rotations_mm else None)
        sampled = run_sampled(bench, depth_mm)
        steps.append(sampled.physics_steps)
        return sampled

    depth = step_depths(scenario)
    fit_depth = depth[depth <= options.fit_depth_mm]
    if fit_depth.size < 10:
        raise ScenarioError("options.fit_depth_mm must leave at least 10 steps after the pre-insertion")
    unrotated = insert(fit_depth, ())
    F_b = unrotated.base_force_N
    estimated = estimate_tip(F_b, clamp_moment(unrotated.sensor_moment_Nm, F_b, setup.sensor_offset_mm), fit_depth,
                             setup.free_length_mm, model=options.estimator_model, EI_Nm2=scenario.needle.EI_Nm2)
    estimated_start = start_reference(fit_depth, estimated)
    fit = fit_bicycle(fit_depth, estimated - estimated_start, window_mm=options.smoothing_window_mm)
    rotation = optimal_rotation_depth(fit.l_mm, fit.phi_rad, fit.theta0_rad, options.target_depth_mm,
                                      options.target_offset_mm, options.grid_mm)
    rotated = insert(depth, (rotation,))
    tips = rotated.tip_mm
    start = start_reference(depth, tips)
    predicted = start + tip_trajectory(depth, fit.l_mm, fit.phi_rad, fit.theta0_rad, rotations_mm=(rotation,))
    before, after = depth < rotation, depth >= rotation
    metrics = shape_metrics(rotated.shape_z_mm, rotated.shape_u_mm,
                            entry_mm=setup.free_length_mm - scenario.insertion.depth_mm)
    metrics.update({
        "rotation_depth_mm": rotation,
        "targeting_error_mm": float(np.interp(options.target_depth_mm, depth, tips) - start) - options.target_offset_mm,
        "bicycle": {"l_mm": fit.l_mm, "phi_rad": fit.phi_rad, "theta0_rad": fit.theta0_rad,
                    "kappa_per_mm": fit.kappa_per_mm, "fit_rms_mm": fit.rms_mm},
        "fit_estimate_mae_mm": float(np.mean(np.abs(estimated - unrotated.tip_mm))),
        "physics_steps": sum(steps),
        "prediction_mae_mm": {"before_rotation": float(np.mean(np.abs(predicted[before] - tips[before])))
                              if before.any() else None,
                              "after_rotation": float(np.mean(np.abs(predicted[after] - tips[after])))},
    })
    return RunResult(
        scenario=scenario.source or scenario.name, engine=engine,
        series={"depth_mm": depth, "tip_mm": tips, "bicycle_prediction_tip_mm": predicted,
                "lateral_force_N": np.zeros_like(depth), "bevel_sign": rotated.bevel_sign},
        final_shape={"z_mm": rotated.shape_z_mm, "u_mm": rotated.shape_u_mm}, metrics=metrics,
        extra_series={"fit_run": {"depth_mm": fit_depth, "tip_mm": unrotated.tip_mm, "estimate_tip_mm": estimated,
                                  "smoothed_estimate_tip_mm": estimated_start + fit.fitted_tip_mm,
                                  "bicycle_fit_tip_mm": estimated_start + tip_trajectory(
                                      fit_depth, fit.l_mm, fit.phi_rad, fit.theta0_rad)}},
    )


def run_bicycle(scenario: Scenario, engine: str = "model", runs: int = 1, seed: int = 0,
                bench_options: dict | None = None, recorder=None) -> RunResult:
    """The Chapter 4 procedure on the base-clamped bench (module docstring); ``engine``, ``runs``,
    ``seed``, ``bench_options`` as in :func:`~needlesim.experiments.insertion.run_insertion`;
    ``recorder`` logs the first trial's rotated insertion."""
    check_base_clamped(scenario)
    if not scenario.options.target_depth_mm <= scenario.insertion.depth_mm:
        raise ScenarioError(f"options.target_depth_mm must be <= insertion.depth_mm={scenario.insertion.depth_mm}")
    return run_trials(lambda trial, s, rec: _one_bicycle(scenario, engine, trial, s, bench_options, rec),
                      scenario, runs, seed, recorder)
