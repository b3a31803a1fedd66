"""``experiment = "estimation"`` (thesis Chapter 3): estimators on the simulated sensor, either engine.

The base-clamped bench (Section 2.1; the MuJoCo testbed or the energy-model bench,
:mod:`~needlesim.experiments.bench_run`) inserts straight at the scenario speed (rotations as the
scenario says; it has no guide). At every model step the *measured* base force and moment about
the sensor centre (noisy, 4th-order Butterworth filtered, see
:mod:`~needlesim.experiments.bench_run`), averaged over the step's readings, go through the clamp-offset correction
(:func:`~needlesim.models.quasistatic.clamp_moment`) into each estimator of ``options.models``
(:func:`~needlesim.models.quasistatic.estimate_tip`), as Algorithm 3.1 does; the estimates,
``series.model<k>_estimate_tip_mm``, are judged against the bench's tip, ``series.tip_mm``.

Metrics (the published Tables 3.1 and 3.4 compare):
``estimate_mae_mm``, ``estimate_mae_mm_to`` (MAE up to each compare depth),
``estimate_error_mm_at`` (signed error at the compare depths), plus ``estimate_max_error_mm``.

The step mean (``insertion.step_mm`` of insertion, 20 readings at 5 mm/s and 10 ms) stands in for
the thesis's 1 kHz sampling: the bench's sensor samples once per time step, so its filtered
noise is larger than the 30 Hz filter leaves at 1 kHz, and on ch3/sec333-tissue1 the latest reading
gives Model 5 an MAE of 1.37 mm against 0.44 mm with the mean. The mean lags by half a step
(about 0.05 mm of tip there), which is inside the reported errors.
"""

from __future__ import annotations

import numpy as np

from needlesim.experiments.common import step_depths, steering_inputs, values_at
from needlesim.experiments.bench_run import make_bench, run_sampled, run_trials
from needlesim.models.quasistatic import clamp_moment, estimate_tip
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario, ScenarioError


def _one_estimation(nominal: Scenario, engine: str, trial: Scenario, seed: int, bench_options: dict | None,
                    recorder=None) -> RunResult:
    setup, options = nominal.setup, nominal.options
    depth = step_depths(nominal)
    _, sign = steering_inputs(nominal, depth)
    sampled = run_sampled(make_bench(trial, engine, seed, bench_options, recorder), depth)
    F_b = sampled.base_force_N
    M_b = clamp_moment(sampled.sensor_moment_Nm, F_b, setup.sensor_offset_mm)
    tips = sampled.tip_mm
    series = {"depth_mm": depth, "tip_mm": tips, "lateral_force_N": np.zeros_like(depth), "bevel_sign": sign,
              "base_force_N": F_b, "sensor_moment_Nm": sampled.sensor_moment_Nm, "time_s": sampled.time_s}
    mae, mae_to, error_at, worst = {}, {}, {}, {}
    for number in options.models:
        estimate = estimate_tip(F_b, M_b, depth, setup.free_length_mm, model=number, EI_Nm2=nominal.needle.EI_Nm2)
        name = f"model{number}"
        series[f"{name}_estimate_tip_mm"] = estimate
        error = estimate - tips
        mae[name] = float(np.mean(np.abs(error)))
        worst[name] = float(np.max(np.abs(error)))
        mae_to[name] = {f"{d:g}": float(np.mean(np.abs(error[depth <= d])))
                        for d in options.compare_depths_mm if depth[0] <= d <= depth[-1]}
        error_at[name] = values_at(depth, error, options.compare_depths_mm)
    metrics = shape_metrics(sampled.shape_z_mm, sampled.shape_u_mm,
                            entry_mm=setup.free_length_mm - nominal.insertion.depth_mm)
    metrics.update({"tip_mm_at": values_at(depth, tips, options.compare_depths_mm),
                    "estimate_mae_mm": mae, "estimate_mae_mm_to": mae_to, "estimate_error_mm_at": error_at,
                    "estimate_max_error_mm": worst, "physics_steps": sampled.physics_steps})
    return RunResult(scenario=nominal.source or nominal.name, engine=engine, series=series,
                     final_shape={"z_mm": sampled.shape_z_mm, "u_mm": sampled.shape_u_mm}, metrics=metrics)


def run_estimation(scenario: Scenario, engine: str = "model", runs: int = 1, seed: int = 0,
                   bench_options: dict | None = None, recorder=None) -> RunResult:
    """The Chapter 3 estimators on the base-clamped bench (module docstring); ``engine``, ``runs``,
    ``seed``, ``bench_options`` as in :func:`~needlesim.experiments.insertion.run_insertion`."""
    check_base_clamped(scenario)
    return run_trials(lambda trial, s, rec: _one_estimation(scenario, engine, trial, s, bench_options, rec),
                      scenario, runs, seed, recorder)


def check_base_clamped(scenario: Scenario) -> None:
    """ScenarioError unless the scenario runs the base-clamped bench without guide forces."""
    if scenario.setup.kind != "base_clamped":
        raise ScenarioError(f"setup.kind must be 'base_clamped' for experiment {scenario.experiment!r}")
    if scenario.steering.lateral:
        raise ScenarioError("steering.lateral must be empty on the base-clamped bench (it has no guide)")
