"""``experiment = "insertion"`` (thesis Chapters 5, 6): an open-loop insertion on a bench, the energy model in lockstep.

One procedure on both engines (:mod:`~needlesim.experiments.bench_run`): the bench (the MuJoCo
testbed, or the energy-model bench) inserts with the scenario's steering (:mod:`needlesim.steering`, through
:func:`~needlesim.experiments.bench_run.run_sampled`): the guide in force mode tracks the
lateral-force segments (the bench's PID) and the base turns at each rotation event (180
degrees at each ``rotations_mm`` depth) and spins as the duty cycle says. In lockstep, at every model step
(``insertion.step_mm``), the Chapter 6 energy model (:class:`~needlesim.models.energy.InsertionModel`
of the scenario's bench) takes one step with the *measured* guide force (mean reading over the
step) and the bevel sign the base commands, the cosine of the rotation stage's angle (its encoder;
mean over the step), and predicts the tip, ``series.model_tip_mm``; the bench's tip is the
ground truth ``series.tip_mm``. A bevel-sign profile (``steering.rotation_ramp_mm``, 0 in the
Table 6.1 scenarios) flips the sign at the rotation depth, whereas the bench's stage turns at
its finite rotation speed (180 degrees in 1.25 mm of insertion at 5 mm/s for a zero ramp); with
the profile the model runs that far ahead of the needle and its error peaks at 1.7 mm just after
the rotation of scenario 3, with the stage angle it follows the rotation as it happens.

The lockstep model uses the scenario's K and F_t (for Table 6.1 the values the thesis identified,
16.24 kPa and 0.29 N), so ``model_tip_mm`` checks the model's physics against the bench's with
the same parameters (on the model engine: the thesis's model, ``tissue.model_tip_force_N`` and
``path_rule = "tip_position"``, against the bench's physics, ``tissue.path_rule``). The thesis identifies F_t from a measured tip path (Section 6.3.1, eq.
6.16-6.18); that is done here too, on the run's own ultrasound tip measurement with the measured
guide force and the stage's bevel sign, averaged beyond 30 mm (``identified_tip_force_N``), and the
model with it gives ``model_identified_tip_mm`` (``model_identified_mae_mm``,
``model_identified_error_mm_at``). K is the scenario's (identified on the bench by the Chapter 8
scenarios).

3D scenarios (:attr:`~needlesim.scenario.Scenario.three_d_keys`) add the tip's ``x`` to the series
(``tip_x_mm``, ``tip_y_mm`` = ``tip_mm``), the final shape's ``x_mm``, and the metrics of
:func:`~needlesim.experiments.common.metrics_3d`, from the ground truth: the target error of the
tip at the final depth, the true minimum clearance of the needle's polyline to each obstacle over
every time step, the peak true guide force. The lockstep model stays the planar thesis model
of the steering plane (``y``), fed the ``y`` guide force and the cosine of the stage's angle.

Metrics: the final-shape metrics of Table 5.2 of the bench's needle and the tip at the report depths
(Tables 6.2, 8.2), the cut path's mean curvature in the steering plane
(:func:`cut_path_curvature_per_mm`, what a duty-cycle law scales), plus the lockstep model against the ground truth: ``model_mae_mm``, ``model_max_error_mm`` and ``model_error_mm_at``,
the absolute error at the Table 6.2 depths, the key under which the bundled scenarios publish the
thesis's model-against-experiment errors.

With ``sensors.probe_mode = "scan_back"`` the needle is then held and the probe scans back along
the shaft at ``sensors.probe_speed_mm_s`` (15 mm/s, Section 5.4.1;
:func:`~needlesim.experiments.bench_run.scan_shape_mm`): ``metrics.ultrasound_shape`` holds the
Table 5.2 final-shape metrics of the *detected* shape (the thesis's measurement),
``metrics.ultrasound_shape_max_error_mm`` its largest deviation from the true shape, and
``extra_series.ultrasound_scan`` the samples; the top-level shape metrics stay the true needle's.
"""

from __future__ import annotations

import numpy as np

from needlesim.experiments.common import energy_model, layers_of, metrics_3d, step_depths, values_at
from needlesim.experiments.bench_run import (make_bench, run_sampled, run_trials, scan_shape_mm, tracking_metrics,
                                             ultrasound_tip_mm)
from needlesim.models.energy import identify_tip_force, simulate_insertion
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario, ScenarioError

TABLE_6_2_DEPTHS_MM = (30.0, 60.0, 90.0, 120.0, 140.0)
"""Depths of Table 6.2 (model error against the measured tip)."""


def _one_insertion(nominal: Scenario, engine: str, trial: Scenario, seed: int, bench_options: dict | None,
                   recorder=None) -> RunResult:
    depth = step_depths(nominal)
    model = energy_model(nominal)
    model.reset(nominal.insertion.pre_insertion_mm)
    predicted, measured = np.zeros_like(depth), np.zeros_like(depth)
    tip_force = nominal.tissue.models_tip_force_N  # the thesis's model keeps its own bevel force

    def lockstep(k, sample):
        predicted[k] = model.step(sample["depth_mm"], sample["guide_force_N"], sample["bevel_sign"] * tip_force)
        measured[k] = ultrasound_tip_mm(bench, measured[k - 1] if k else 0.0)

    bench = make_bench(trial, engine, seed, bench_options, recorder)
    sampled = run_sampled(bench, depth, lockstep)
    metrics = shape_metrics(sampled.shape_z_mm, sampled.shape_u_mm, entry_mm=nominal.setup.template_to_tissue_mm)
    track = tracking_metrics(depth, predicted, sampled.tip_mm, TABLE_6_2_DEPTHS_MM)
    setup = nominal.setup
    identified = identify_tip_force(depth, measured, setup.template_to_tissue_mm, setup.guide_mm, layers_of(nominal),
                                    lateral_force_N=sampled.guide_force_N, bevel_sign=sampled.bevel_sign,
                                    from_depth_mm=min(30.0, float(depth[-1])), EI_Nm2=nominal.needle.EI_Nm2).mean_N
    with_identified = simulate_insertion(
        depth, sampled.guide_force_N, sampled.bevel_sign * identified, tissue_mm=setup.template_to_tissue_mm,
        guide_mm=setup.guide_mm, layers=layers_of(nominal), EI_Nm2=nominal.needle.EI_Nm2,
        pre_insertion_mm=nominal.insertion.pre_insertion_mm).tip_mm
    track_identified = tracking_metrics(depth, with_identified, sampled.tip_mm, TABLE_6_2_DEPTHS_MM)
    metrics.update({
        "tip_mm_at": values_at(depth, sampled.tip_mm),
        "cut_path_curvature_per_mm": cut_path_curvature_per_mm(*bench.tip_path_mm()[::2], float(depth[-1])),
        "rotations": len(nominal.steering.rotations_mm),
        "model_mae_mm": track["mae_mm"],
        "model_max_error_mm": track["max_error_mm"],
        "model_error_mm_at": track["error_mm_at"],
        "identified_tip_force_N": identified,
        "model_identified_mae_mm": track_identified["mae_mm"],
        "model_identified_error_mm_at": track_identified["error_mm_at"],
        "ultrasound_tip_mae_mm": float(np.mean(np.abs(measured - sampled.tip_mm))),
        "physics_steps": sampled.physics_steps,
    })
    series = {"depth_mm": depth, "tip_mm": sampled.tip_mm, "model_tip_mm": predicted,
              "model_identified_tip_mm": with_identified, "ultrasound_tip_mm": measured,
              "lateral_force_N": sampled.guide_force_N, "lateral_force_command_N": sampled.guide_setpoint_N,
              "bevel_sign": sampled.bevel_sign, "time_s": sampled.time_s}
    if nominal.is_3d:
        series.update(tip_x_mm=sampled.tip_x_mm, tip_y_mm=sampled.tip_mm)
        metrics.update(metrics_3d(nominal, depth, sampled.tip_x_mm, sampled.tip_mm, sampled.obstacle_clearance_mm,
                                  sampled.peak_abs_force_N))
    extra = {}
    if nominal.sensors.probe_mode == "scan_back":
        entry = nominal.setup.template_to_tissue_mm
        scan_z, scan_u = scan_shape_mm(bench, entry)
        metrics["ultrasound_shape"] = shape_metrics(scan_z, scan_u, entry_mm=entry)
        metrics["ultrasound_shape_max_error_mm"] = float(
            np.max(np.abs(scan_u - np.interp(scan_z, sampled.shape_z_mm, sampled.shape_u_mm))))
        extra["ultrasound_scan"] = {"z_mm": scan_z, "u_mm": scan_u}
    return RunResult(
        scenario=nominal.source or nominal.name, engine=engine, series=series,
        final_shape={"z_mm": sampled.shape_z_mm, "u_mm": sampled.shape_u_mm,
                     **({"x_mm": sampled.shape_x_mm} if nominal.is_3d else {})}, metrics=metrics,
        extra_series=extra,
    )


CUT_PATH_WINDOW_MM = (25.0, 10.0)
"""Where :func:`cut_path_curvature_per_mm` fits the cut path: from this far below the surface to
this far short of the final depth (past the entry transient; the last millimetres' cut is still
forming), the window of ``benchmarks/duty_cycle.py``."""


def cut_path_curvature_per_mm(depth_mm, lateral_mm, final_depth_mm: float) -> float:
    """Mean curvature of the cut path [1/mm] (conventions, "Tissue coordinates"): ``2 c`` of the
    least-squares parabola ``u = a + b s + c s^2`` through its points ``(s, u)`` within
    :data:`CUT_PATH_WINDOW_MM` (all of them where fewer than three lie there). The bevel steers the
    cut path, not the template-clamped tip's trajectory (which the clamp's moment and the springs
    bend as much), so this is what a duty-cycle law (Minhas et al., 2007: ``1 - DC`` times the
    bevel's curvature) scales."""
    s, u = np.asarray(depth_mm, dtype=float), np.asarray(lateral_mm, dtype=float)
    start, short = CUT_PATH_WINDOW_MM
    keep = (s >= start) & (s <= final_depth_mm - short)
    if np.count_nonzero(keep) < 3:
        keep = np.ones_like(s, dtype=bool)
    if np.count_nonzero(keep) < 3:
        return 0.0
    return float(2.0 * np.polyfit(s[keep], u[keep], 2)[0])


def run_insertion(scenario: Scenario, engine: str = "model", runs: int = 1, seed: int = 0,
                  bench_options: dict | None = None, recorder=None) -> RunResult:
    """The insertion on ``engine``'s bench with the energy model in lockstep (module docstring);
    ``runs`` trials (seeded noise, varied tissue, see :mod:`~needlesim.experiments.bench_run`),
    ``bench_options``: keyword arguments of the engine's bench
    (:func:`~needlesim.experiments.bench_run.make_bench`)."""
    if scenario.setup.kind != "template":
        raise ScenarioError("setup.kind must be 'template' for the insertion experiment (the Chapter 6 bench)")
    return run_trials(lambda trial, s, rec: _one_insertion(scenario, engine, trial, s, bench_options, rec),
                      scenario, runs, seed, recorder)
