"""``experiment = "insertion"`` on the sim engine (thesis Chapters 5, 6): testbed plus energy model.

The testbed inserts with the scenario's steering: the guide in force mode tracks the lateral-force
segments (PID inside the testbed) and the base turns 180 degrees at each rotation depth
(:func:`~needlesim.experiments.sim_bench.run_sampled`). In lockstep, at every model step
(``insertion.step_mm``), the Chapter 6 energy model (:class:`~needlesim.models.energy.InsertionModel`
of the scenario's bench) takes one step with the *measured* guide force (mean reading over the
step) and the bevel sign the base commands, the cosine of the rotation stage's angle (its encoder;
mean over the step), and predicts the tip, ``series.model_tip_mm``; the testbed's tip is the
ground truth ``series.tip_mm``. The model engine's profile (``steering.rotation_ramp_mm``, 0 in the
Table 6.1 scenarios) flips the sign at the rotation depth, whereas the testbed's stage turns at
its finite rotation speed (180 degrees in 1.25 mm of insertion at 5 mm/s for a zero ramp); with
the profile the model runs that far ahead of the needle and its error peaks at 1.7 mm just after
the rotation of scenario 3, with the stage angle it follows the rotation as it happens.

The model uses the scenario's K and F_t. The thesis identifies them from measurements (K by
indentation or Chapter 8, F_t from scenario 1's tip path, Section 6.3.1); that identification on
the testbed's own data is not done here, so this checks the model's physics against the
simulation's with the same parameters, not the identification.

Metrics: those of the model engine (final shape of the testbed, tip at the report depths) plus the
model against the ground truth: ``model_mae_mm``, ``model_max_error_mm`` and ``model_error_mm_at``,
the absolute error at the Table 6.2 depths, the key under which the bundled scenarios publish the
thesis's model-against-experiment errors.

With ``sensors.probe_mode = "scan_back"`` the needle is then held and the probe scans back along
the shaft at ``sensors.probe_speed_mm_s`` (15 mm/s, Section 5.4.1;
:func:`~needlesim.experiments.sim_bench.scan_shape_mm`): ``metrics.ultrasound_shape`` holds the
Table 5.2 final-shape metrics of the *detected* shape (the thesis's measurement),
``metrics.ultrasound_shape_max_error_mm`` its largest deviation from the true shape, and
``extra_series.ultrasound_scan`` the samples; the top-level shape metrics stay the true needle's.
"""

from __future__ import annotations

import numpy as np

from needlesim.experiments.common import energy_model, step_depths, values_at
from needlesim.experiments.sim_bench import (aggregate_runs, make_testbed, run_sampled, scan_shape_mm,
                                             tracking_metrics, trial_scenarios)
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario, ScenarioError

TABLE_6_2_DEPTHS_MM = (30.0, 60.0, 90.0, 120.0, 140.0)
"""Depths of Table 6.2 (model error against the measured tip)."""


def _one_insertion(nominal: Scenario, trial: Scenario, seed: int, testbed_options: dict | None,
                   recorder=None) -> RunResult:
    depth = step_depths(nominal)
    model = energy_model(nominal)
    model.reset(nominal.insertion.pre_insertion_mm)
    predicted = np.zeros_like(depth)
    tip_force = nominal.tissue.tip_force_N

    def lockstep(k, sample):
        predicted[k] = model.step(sample["depth_mm"], sample["guide_force_N"], sample["bevel_sign"] * tip_force)

    testbed = make_testbed(trial, seed, testbed_options, recorder)
    sampled = run_sampled(testbed, depth, lockstep)
    metrics = shape_metrics(sampled.shape_z_mm, sampled.shape_u_mm, entry_mm=nominal.setup.template_to_tissue_mm)
    track = tracking_metrics(depth, predicted, sampled.tip_mm, TABLE_6_2_DEPTHS_MM)
    metrics.update({
        "tip_mm_at": values_at(depth, sampled.tip_mm),
        "rotations": len(nominal.steering.rotations_mm),
        "model_mae_mm": track["mae_mm"],
        "model_max_error_mm": track["max_error_mm"],
        "model_error_mm_at": track["error_mm_at"],
        "physics_steps": sampled.physics_steps,
    })
    extra = {}
    if nominal.sensors.probe_mode == "scan_back":
        entry = nominal.setup.template_to_tissue_mm
        scan_z, scan_u = scan_shape_mm(testbed, entry)
        metrics["ultrasound_shape"] = shape_metrics(scan_z, scan_u, entry_mm=entry)
        metrics["ultrasound_shape_max_error_mm"] = float(
            np.max(np.abs(scan_u - np.interp(scan_z, sampled.shape_z_mm, sampled.shape_u_mm))))
        extra["ultrasound_scan"] = {"z_mm": scan_z, "u_mm": scan_u}
    return RunResult(
        scenario=nominal.source or nominal.name, engine="sim",
        series={"depth_mm": depth, "tip_mm": sampled.tip_mm, "model_tip_mm": predicted,
                "lateral_force_N": sampled.guide_force_N, "lateral_force_command_N": sampled.guide_setpoint_N,
                "bevel_sign": sampled.bevel_sign, "time_s": sampled.time_s},
        final_shape={"z_mm": sampled.shape_z_mm, "u_mm": sampled.shape_u_mm}, metrics=metrics,
        extra_series=extra,
    )


def run_sim_insertion(scenario: Scenario, runs: int = 1, seed: int = 0,
                      testbed_options: dict | None = None, recorder=None) -> RunResult:
    """The insertion on the testbed with the energy model in lockstep (module docstring);
    ``runs`` trials (seeded noise, varied tissue, see :mod:`~needlesim.experiments.sim_bench`),
    ``testbed_options``: keyword arguments of :class:`~needlesim.testbed.Testbed`."""
    if scenario.setup.kind != "template":
        raise ScenarioError("setup.kind must be 'template' for the sim-engine insertion (the Chapter 6 bench)")
    trials = trial_scenarios(scenario, runs, seed)
    return aggregate_runs([_one_insertion(scenario, trial, s, testbed_options, recorder if i == 0 else None)
                           for i, (trial, s) in enumerate(trials)], trials)
