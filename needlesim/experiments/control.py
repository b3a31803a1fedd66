"""``experiment = "control"`` (thesis Section 6.4): the Figure 6.5 loop on a bench, either engine.

The controllers of :mod:`needlesim.models.control` (:class:`BangBangRotation`,
:class:`PILateralForce`, the scenario's gains and threshold) close the loop on the bench's
*simulated ultrasound* (:mod:`~needlesim.experiments.bench_run`: the MuJoCo testbed or the
energy-model bench, the same sensor chain): the probe follows the tip (:data:`~needlesim.sensor_chain.PROBE_OFFSET_MM`
behind it) and the tracker's detected y of the latest frame, held between frames (20 Hz), is the
measured tip ``u_t``. At every control period ``T = insertion.step_mm / insertion.speed_mm_s``
(at each model step depth of
:func:`~needlesim.experiments.bench_run.run_sampled`) the bang-bang controller may command a
180-degree rotation (the bench's stage turns at its rotation speed, 180 degrees over
``steering.rotation_ramp_mm`` of insertion, the gradual sign change of Section 6.2.1), and the PI
law sets the guide's force set-point (force mode, the bench's PID tracks it), both held until
the next period. As in the thesis's simulation (:func:`~needlesim.models.control.simulate_control`, the
same loop on the model alone) the controllers read the tip measured at the end of a
period to set the next one (one sample of delay) and the bang-bang controller works on the
commanded sign.

Metrics (Table 6.3): ``rotations``, ``rotation_depths_mm``,
``peak_abs_force_N`` (of the commanded force), ``max_abs_tip_mm``, ``tip_mm_at`` and the final-shape
metrics of the true needle; plus ``ultrasound_tip_mae_mm`` (measurement against truth) and
``peak_abs_measured_force_N``. Series: ``ultrasound_tip_mm``, ``lateral_force_N`` (measured),
``lateral_force_command_N``, ``bevel_sign`` (the stage's encoder).
"""

from __future__ import annotations

import numpy as np

from needlesim.experiments.common import step_depths, values_at
from needlesim.experiments.bench_run import make_bench, run_sampled, run_trials, ultrasound_tip_mm
from needlesim.models.control import BangBangRotation, PILateralForce
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario, ScenarioError


def _one_control(nominal: Scenario, engine: str, trial: Scenario, seed: int, bench_options: dict | None,
                 recorder=None) -> RunResult:
    options, ins = nominal.options, nominal.insertion
    depth = step_depths(nominal)
    period_s = ins.step_mm / ins.speed_mm_s
    bench = make_bench(trial, engine, seed, bench_options, recorder)
    rotation = BangBangRotation(options.threshold_mm)
    lateral = PILateralForce(options.kp_N_per_mm, options.ki_N_per_mm_s, options.saturation_N)
    measured = np.zeros_like(depth)
    command = np.zeros_like(depth)
    rotation_depths = []
    state = {"tip": 0.0, "sign": 1}

    def control(k, sample):
        # the tip measured at depth[k] sets the commands held over the next step
        tip = state["tip"] = measured[k] = ultrasound_tip_mm(bench, state["tip"])
        if options.use_rotation:
            sign = rotation.update(tip)
            if sign != state["sign"]:
                bench.rotate(180.0)
                rotation_depths.append(float(sample["depth_mm"]))
                state["sign"] = sign
        if options.use_lateral:
            command[k] = lateral.update(tip, period_s)
            bench.set_guide_force(command[k])

    sampled = run_sampled(bench, depth, control)
    # command[k] is what was set at depth[k] for the next step: shift it to the step it acted on
    applied = np.concatenate(([0.0], command[:-1]))
    metrics = shape_metrics(sampled.shape_z_mm, sampled.shape_u_mm, entry_mm=nominal.setup.template_to_tissue_mm)
    metrics.update({
        "rotations": len(rotation_depths),
        "rotation_depths_mm": rotation_depths,
        "peak_abs_force_N": float(np.max(np.abs(command))),
        "peak_abs_measured_force_N": float(np.max(np.abs(sampled.guide_force_N))),
        "max_abs_tip_mm": float(np.max(np.abs(sampled.tip_mm))),
        "tip_mm_at": values_at(depth, sampled.tip_mm),
        "ultrasound_tip_mae_mm": float(np.mean(np.abs(measured - sampled.tip_mm))),
        "physics_steps": sampled.physics_steps,
    })
    return RunResult(
        scenario=nominal.source or nominal.name, engine=engine,
        series={"depth_mm": depth, "tip_mm": sampled.tip_mm, "ultrasound_tip_mm": measured,
                "lateral_force_N": sampled.guide_force_N, "lateral_force_command_N": applied,
                "bevel_sign": sampled.bevel_sign, "time_s": sampled.time_s},
        final_shape={"z_mm": sampled.shape_z_mm, "u_mm": sampled.shape_u_mm}, metrics=metrics,
    )


def run_control(scenario: Scenario, engine: str = "model", runs: int = 1, seed: int = 0,
                bench_options: dict | None = None, recorder=None) -> RunResult:
    """The Section 6.4 controllers on the bench's ultrasound (module docstring); ``engine``,
    ``runs``, ``seed``, ``bench_options`` as in :func:`~needlesim.experiments.insertion.run_insertion`."""
    if scenario.setup.kind != "template":
        raise ScenarioError("setup.kind must be 'template' for the control experiment (it needs the actuated guide)")
    if scenario.steering.lateral or scenario.steering.rotations_mm:
        raise ScenarioError("steering.lateral and steering.rotations_mm must be empty: the controllers steer")
    return run_trials(lambda trial, s, rec: _one_control(scenario, engine, trial, s, bench_options, rec),
                      scenario, runs, seed, recorder)
