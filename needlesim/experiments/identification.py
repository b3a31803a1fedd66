"""``experiment = "identification"`` and ``"prediction"`` (thesis Chapter 8), on either engine.

Identification (Section 8.2) on the template bench (the MuJoCo testbed or the energy-model bench,
:mod:`~needlesim.experiments.bench_run`):

1. Insert straight to ``d_K`` at the scenario speed, the guide free (force mode, 0 N set-point;
   it follows the needle as the thesis's guide does before it acts).
2. Hold the needle; the guide switches to displacement mode and moves by
   ``options.guide_displacement_mm`` along the lateral **x** axis, perpendicular to the bevel plane
   (the bevel force and the tip path lie in y, conventions), while holding its y where the free
   guide stood (its stage encoder), so the needle's x shape before the displacement is zero
   (u_0 = 0 in eq. 8.3, as the thesis requires).
3. After :data:`SETTLE_S` the measured guide force ``F_l`` (x) is averaged over :data:`AVERAGE_S`
   (:attr:`Bench.measurements <needlesim.bench.Bench.measurements>`, noisy); the displacement ``u(c2)`` is the guide stage's
   position (its encoder, the thesis's camera) less the compression of the guide's contact,
   ``F_l / k_c`` (:data:`~needlesim.scene.GUIDE_CONTACT_N_M`, a calibrated property of the
   bench's guide: the thesis's guide is a close-fitting hole, the benches' touches the needle
   through that spring; without the correction ``u(c2)`` is 20 % too large at 4 N).
4. The ultrasound probe scans back along the shaft (:meth:`Bench.scan_back <needlesim.bench.Bench.scan_back>`) at
   ``scan_spacing_mm`` times the frame rate, one frame per ``scan_spacing_mm``; each frame's
   *detected* x (the tracker's, not the true one) at ``c + probe depth`` is a shape sample.
5. K from the energy balance (:func:`~needlesim.models.identification.identify_stiffness`), with
   both shape models: ``metrics.stiffness_kPa_by_shape_model``.

Which shape model: ``metrics.stiffness_kPa`` is ``options.shape_model``'s (the bundled Chapter 8
scenarios choose **"beam"**). Measured at d_K = 20, 30 and 40 mm (ch8/identification-*, K_REF =
16.23 kPa): on the model engine's bench "beam" recovers 16.23, 16.22 and 16.20 kPa (the needle is
the energy model the shape model is consistent with), the thesis's polynomials (eqs. 8.7, 8.8)
19.9, 15.5 and 11.0 kPa (their first-order shape error, see :mod:`needlesim.models.identification`;
the thesis's own Table 8.1 falls likewise, 16.53, 14.0, 13.94 kPa); on the testbed "beam" gives
14.9, 15.2 and 15.1 kPa (-6 to -8 %, within the 10 % check of issue 5 at every depth) and the
polynomials 16.4, 14.1 and 12.1 kPa. On the testbed K_beam hardly depends on the needle's
discretisation any more (ch8/identification-30mm: 15.24, 15.49, 15.18, 15.38 kPa at 20, 40, 80,
160 segments); the Chapter 8 scenarios keep ``sim.n_segments = 80``.

Prediction (Section 8.3), in the same insertion: K identified at ``d_K`` as above; the guide is
freed again, the probe follows the tip, and the insertion goes on from ``d_K``. The tip trajectory
the models use is the ultrasound's: the latest frame's detected y (held between frames; the
plane runs :data:`~needlesim.sensor_chain.PROBE_OFFSET_MM` behind the tip). F_t is identified on it from
``d_K`` to ``d_s`` (:func:`~needlesim.models.energy.identify_tip_force`, eqs. 6.16-6.18) with the
identified K, and the energy model with both, started from the ultrasound path up to ``d_s``,
predicts the tip beyond ``d_s``; the bench's true tip judges it. Metrics
(Table 8.1/8.2): ``stiffness_kPa``, ``tip_mm_at`` (true), ``predicted_tip_mm_at``,
``prediction_mae_mm``, plus ``ultrasound_tip_mae_mm`` (ultrasound against truth).
"""

from __future__ import annotations

import numpy as np

from needlesim.experiments.common import energy_model, step_depths, values_at
from needlesim.experiments.bench_run import (make_bench, run_sampled, run_trials, scan_shape_mm, shape_mm,
                                             ultrasound_tip_mm)
from needlesim.models.energy import identify_tip_force
from needlesim.models.identification import SHAPE_MODELS, identify_stiffness
from needlesim.results import RunResult, shape_metrics
from needlesim.scenario import Scenario, ScenarioError
from needlesim.scene import GUIDE_CONTACT_N_M
from needlesim.conventions import MM

SETTLE_S = 0.5
"""Hold after the guide displacement is commanded (the stage moves at 20 mm/s; the needle settles
within a few of its ~37 Hz periods)."""

AVERAGE_S = 0.5
"""Time over which the measured guide force is averaged (50 readings at 10 ms)."""

def identify_on_bench(bench, scenario: Scenario) -> dict:
    """Steps 2-5 of the module docstring on a bench held at ``d_K``; afterwards the guide is free
    (force mode, 0 N) and the probe follows the tip again. Returns ``{"stiffness_kPa_by_shape_model",
    "guide_force_N", "guide_displacement_mm", "samples", "z_mm", "u_mm", "shape_z_mm", "shape_x_mm"}``
    (mm, N; ``shape_*``: the true displaced needle, x, for reporting)."""
    options, setup = scenario.options, scenario.setup
    bench.set_depth_command(bench.depth_mm)
    free_y = float(bench.sensors["guide_position_mm"][1])
    bench.set_guide_displacement((options.guide_displacement_mm, free_y))
    dt = bench.timestep_s
    bench.step(max(1, round(SETTLE_S / dt)))
    readings = []
    for _ in range(max(1, round(AVERAGE_S / dt))):
        bench.step()
        readings.append(bench.measurements["guide_force_N"][0])
    force = float(np.mean(readings))
    displacement = float(bench.sensors["guide_position_mm"][0]) - force / GUIDE_CONTACT_N_M / MM
    inserted = bench.depth_mm
    z, u = scan_shape_mm(bench, setup.template_to_tissue_mm,
                         options.scan_spacing_mm * scenario.sensors.ultrasound_rate_Hz, axis=0)
    if z.size < 3:
        raise RuntimeError(f"the ultrasound scan found the needle in {z.size} frames inside tissue (at least 3 needed)")
    stiffness = {model: identify_stiffness(z, u, force, displacement, setup.guide_mm, setup.template_to_tissue_mm,
                                           inserted, EI_Nm2=scenario.needle.EI_Nm2, shape_model=model)
                 for model in SHAPE_MODELS}
    shape_z, _, shape_x = shape_mm(bench)
    bench.set_guide_force(0.0)
    bench.set_probe_mode("follow_tip")
    return {"stiffness_kPa_by_shape_model": stiffness, "guide_force_N": force,
            "guide_displacement_mm": displacement, "samples": int(z.size), "z_mm": z, "u_mm": u,
            "shape_z_mm": shape_z, "shape_x_mm": shape_x}


def _identification_metrics(identified: dict, true_k: float, shape_model: str) -> dict:
    stiffness = identified["stiffness_kPa_by_shape_model"][shape_model]
    return {
        "stiffness_kPa": stiffness,
        "stiffness_shape_model": shape_model,
        "stiffness_kPa_by_shape_model": identified["stiffness_kPa_by_shape_model"],
        "true_stiffness_kPa": true_k,
        "stiffness_error_pct": 100.0 * (stiffness - true_k) / true_k,
        "guide_force_N": identified["guide_force_N"],
        "measured_guide_displacement_mm": identified["guide_displacement_mm"],
        "scan_samples": identified["samples"],
    }


def _one_identification(nominal: Scenario, engine: str, trial: Scenario, seed: int, bench_options: dict | None,
                        recorder=None) -> RunResult:
    d_k = nominal.options.stiffness_depth_mm
    depth = step_depths(nominal)
    depth = np.append(depth[depth < d_k], d_k)
    bench = make_bench(trial, engine, seed, bench_options, recorder)
    sampled = run_sampled(bench, depth)
    identified = identify_on_bench(bench, nominal)
    z, x = identified["shape_z_mm"], identified["shape_x_mm"]
    metrics = shape_metrics(z, x, entry_mm=nominal.setup.template_to_tissue_mm)
    metrics.update(_identification_metrics(identified, _true_stiffness(trial), nominal.options.shape_model))
    return RunResult(
        scenario=nominal.source or nominal.name, engine=engine,
        series={"depth_mm": depth, "tip_mm": sampled.tip_mm, "lateral_force_N": sampled.guide_force_N,
                "bevel_sign": sampled.bevel_sign, "time_s": sampled.time_s},
        final_shape={"z_mm": z, "u_mm": x}, metrics=metrics,
        extra_series={"scan": {"z_mm": identified["z_mm"], "u_mm": identified["u_mm"]}},
    )


def _one_prediction(nominal: Scenario, engine: str, trial: Scenario, seed: int, bench_options: dict | None,
                    recorder=None) -> RunResult:
    options, setup = nominal.options, nominal.setup
    d_k, d_s = options.stiffness_depth_mm, options.switch_depth_mm
    depth = step_depths(nominal)
    ultrasound = np.zeros_like(depth)
    bench = make_bench(trial, engine, seed, bench_options, recorder)
    last = [0.0]

    def track(k, sample):
        last[0] = ultrasound[k] = ultrasound_tip_mm(bench, last[0])

    before = depth <= d_k
    first = run_sampled(bench, depth[before], track)
    identified = identify_on_bench(bench, nominal)
    offset = int(np.count_nonzero(before))
    second = run_sampled(bench, depth[~before], lambda k, sample: track(k + offset, sample))
    tips = np.concatenate((first.tip_mm, second.tip_mm))
    stiffness = identified["stiffness_kPa_by_shape_model"][nominal.options.shape_model]
    measured = depth <= d_s
    tip_force = identify_tip_force(depth[measured], ultrasound[measured], setup.template_to_tissue_mm, setup.guide_mm,
                                   [(0.0, stiffness)], from_depth_mm=d_k, to_depth_mm=d_s,
                                   EI_Nm2=nominal.needle.EI_Nm2).mean_N
    predictor = energy_model(nominal, stiffness_scale=stiffness / _true_stiffness(nominal))
    predictor.reset(path_depth_mm=np.concatenate(([0.0], depth[measured])),
                    path_tip_mm=np.concatenate(([0.0], ultrasound[measured])))
    predicted = np.full(depth.shape, np.nan)
    predicted[measured] = ultrasound[measured]
    for k in np.flatnonzero(~measured):
        predicted[k] = predictor.step(depth[k], 0.0, tip_force)
    beyond = ~measured
    metrics = shape_metrics(second.shape_z_mm, second.shape_u_mm, entry_mm=setup.template_to_tissue_mm)
    metrics.update(_identification_metrics(identified, _true_stiffness(trial), nominal.options.shape_model))
    metrics.update({
        "tip_force_N": tip_force,
        "true_tip_force_N": trial.tissue.tip_force_N,
        "tip_mm_at": values_at(depth, tips),
        "predicted_tip_mm_at": values_at(depth, predicted),
        "prediction_mae_mm": float(np.mean(np.abs(predicted[beyond] - tips[beyond]))),
        "ultrasound_tip_mae_mm": float(np.mean(np.abs(ultrasound - tips))),
        "physics_steps": first.physics_steps + second.physics_steps,
    })
    return RunResult(
        scenario=nominal.source or nominal.name, engine=engine,
        series={"depth_mm": depth, "tip_mm": tips, "ultrasound_tip_mm": ultrasound, "predicted_tip_mm": predicted,
                "lateral_force_N": np.concatenate((first.guide_force_N, second.guide_force_N)),
                "bevel_sign": np.concatenate((first.bevel_sign, second.bevel_sign)),
                "time_s": np.concatenate((first.time_s, second.time_s))},
        final_shape={"z_mm": second.shape_z_mm, "u_mm": second.shape_u_mm}, metrics=metrics,
    )


def _true_stiffness(scenario: Scenario) -> float:
    if len(scenario.tissue.layers) != 1:
        raise ScenarioError("tissue.layers must hold one layer for the Chapter 8 identification (Section 8.5)")
    return scenario.tissue.layers[0].stiffness_kPa


def _check(scenario: Scenario) -> None:
    if scenario.setup.kind != "template":
        raise ScenarioError("setup.kind must be 'template' for the Chapter 8 runs (they need the actuated guide)")
    if scenario.steering.lateral or scenario.steering.rotations_mm:
        raise ScenarioError("steering must be empty for the Chapter 8 runs (the insertion is straight)")
    _true_stiffness(scenario)


def run_identification(scenario: Scenario, engine: str = "model", runs: int = 1, seed: int = 0,
                       bench_options: dict | None = None, recorder=None) -> RunResult:
    """K identified on the bench at ``d_K`` (module docstring); ``engine``, ``runs``, ``seed``,
    ``bench_options`` as in :func:`~needlesim.experiments.insertion.run_insertion`."""
    _check(scenario)
    if scenario.options.stiffness_depth_mm > scenario.insertion.depth_mm:
        raise ScenarioError(f"options.stiffness_depth_mm must be <= insertion.depth_mm={scenario.insertion.depth_mm}")
    return run_trials(lambda trial, s, rec: _one_identification(scenario, engine, trial, s, bench_options, rec),
                      scenario, runs, seed, recorder)


def run_prediction(scenario: Scenario, engine: str = "model", runs: int = 1, seed: int = 0,
                   bench_options: dict | None = None, recorder=None) -> RunResult:
    """K at ``d_K``, F_t from ``d_K`` to ``d_s`` on the ultrasound tip, the tip predicted beyond
    ``d_s`` and judged against the bench (module docstring); arguments as :func:`run_identification`."""
    _check(scenario)
    d_k, d_s = scenario.options.stiffness_depth_mm, scenario.options.switch_depth_mm
    if not scenario.insertion.pre_insertion_mm < d_k < d_s < scenario.insertion.depth_mm:
        raise ScenarioError(
            "options.switch_depth_mm must be > options.stiffness_depth_mm > insertion.pre_insertion_mm "
            f"and < insertion.depth_mm, got d_K={d_k}, d_s={d_s}")
    return run_trials(lambda trial, s, rec: _one_prediction(scenario, engine, trial, s, bench_options, rec),
                      scenario, runs, seed, recorder)
