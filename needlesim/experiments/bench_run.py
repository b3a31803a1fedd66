"""Drive a bench (either engine) through a scenario and sample it at the model step: the one
procedure every experiment is written on.

An experiment (:mod:`needlesim.experiments.insertion`, ...) builds the engine's bench
(:func:`make_bench`: the MuJoCo :class:`~needlesim.testbed.Testbed` for ``engine = "sim"``, the
energy-model :class:`~needlesim.model_bench.ModelBench` for ``engine = "model"``; both implement
:mod:`needlesim.bench` and read their sensors through the same chain), inserts at the scenario
speed with the scenario's own steering (:meth:`Bench.apply_steering
<needlesim.bench.Bench.apply_steering>` before every time step: lateral guide-force segments,
rotation events, duty-cycled spin), reads the sensors after every time step, and stops at each
model step depth ``d_k`` (:func:`~needlesim.experiments.common.step_depths`, every
``insertion.step_mm``) to feed the analytic models or a controller in lockstep. The models see only
*measurements*; the ground truth (``bench.tip_mm``, interpolated linearly between the two time
steps around ``d_k``) is kept only to judge them.

The time steps are taken through the bench's :attr:`~needlesim.bench.Bench.on_step` hook, in calls
of :meth:`~needlesim.bench.Bench.step` that end at each ``d_k`` and wherever the steering changes
its commands (:meth:`SteeringSchedule.next_change_mm
<needlesim.steering.SteeringSchedule.next_change_mm>`, at the bench's
:attr:`~needlesim.bench.Bench.command_resolution_mm` while a duty cycle spins): on the testbed a
call of ``n`` steps is ``n`` single steps, so this is the per-step loop; the model bench solves its
model at the end of every call and every ``model.max_step_mm``.

Measurements: :attr:`Bench.measurements <needlesim.bench.Bench.measurements>` (the noisy, filtered
sensor chain, seeded by ``bench.reset(seed)``), read after every time step; the guide force and the
base force and moment are averaged over the readings of each model step.

Repeated runs (``runs > 1``, the thesis's repeated trials): run ``i`` uses the sensor-noise seed
``seed + i`` and a tissue drawn around the scenario's (each layer stiffness and the tip force
times ``1 + 0.1 n``, ``n`` standard normal, :func:`varied_scenario`); the lockstep models keep the
nominal values, as the thesis's models keep the values identified once. :func:`aggregate_runs`
reports the mean of every metric and its standard deviation under ``metrics["std"]``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
from dataclasses import dataclass, field

import numpy as np

from needlesim import validation
from needlesim.conventions import MM
from needlesim.obstacles import ClearanceTracker
from needlesim.results import RunResult
from needlesim.scenario import Scenario
from needlesim.steering import SteeringSchedule

TISSUE_VARIATION = 0.1
"""Relative standard deviation of the layer stiffness and tip force between repeated runs."""


@dataclass
class SampledRun:
    """A bench sampled at the model-step depths (mm, N, N m, s); arrays of one row per sample."""

    depth_mm: np.ndarray
    tip_mm: np.ndarray
    """Ground truth (steering plane y), interpolated at ``depth_mm``."""
    tip_x_mm: np.ndarray
    """Ground truth of the other lateral axis (x), interpolated likewise."""
    time_s: np.ndarray
    guide_force_N: np.ndarray
    """Measured guide force (y), mean of the readings over the step ending at the sample."""
    guide_setpoint_N: np.ndarray
    bevel_sign: np.ndarray
    """Cosine of the rotation stage's angle (its encoder, ``sensors["rotation_deg"]``), mean over the
    step: the bevel direction the base commands, +1 before a rotation and -1 after it."""
    base_force_N: np.ndarray
    """Measured base force (y), mean of the filtered readings over the step ending at the sample."""
    sensor_moment_Nm: np.ndarray
    """Measured base moment about the sensor centre, ``M_R`` (y), mean over the step likewise."""
    shape_z_mm: np.ndarray = field(default_factory=lambda: np.empty(0))
    shape_u_mm: np.ndarray = field(default_factory=lambda: np.empty(0))
    shape_x_mm: np.ndarray = field(default_factory=lambda: np.empty(0))
    """The final shape's second lateral axis (x) at the points of ``shape_z_mm``."""
    physics_steps: int = 0
    """Time steps the bench took (physics steps of the testbed; the results' ``physics_steps``)."""
    peak_abs_force_N: float = 0.0
    """The largest magnitude of the true guide force (x, y) over the time steps."""
    obstacle_clearance_mm: dict = field(default_factory=dict)
    """Per obstacle, the true minimum clearance over the time steps (:mod:`needlesim.obstacles`)."""


def run_sampled(bench, depth_mm, on_sample=None) -> SampledRun:
    """Insert from the bench's current state through every depth of ``depth_mm`` (increasing, mm)
    with the scenario's steering (module docstring); ``on_sample(k, sample)`` is called at each depth
    with the row ``k`` just filled (a dict of the :class:`SampledRun` fields), so models and
    controllers can step in lockstep (commands given there act from the next time step on).
    """
    depth = validation.strictly_increasing("depth_mm", depth_mm, min_samples=1)
    scenario = bench.scenario
    schedule = SteeringSchedule.of(scenario)
    bench.set_depth_command(float(depth[-1]))
    n = depth.size
    out = {name: np.zeros(n) for name in ("tip_mm", "tip_x_mm", "time_s", "guide_force_N", "guide_setpoint_N",
                                          "bevel_sign", "base_force_N", "sensor_moment_Nm")}
    clearance = ClearanceTracker(scenario.obstacles, scenario.needle.outer_diameter_mm / 2) if scenario.obstacles else None
    surface_mm = bench.surface_z_mm()
    final_tolerance = 1e-6
    run = {"previous": (bench.depth_mm, bench.tip_mm, bench.tip_x_mm), "k": 0, "steps": 0,
           "peak": 0.0, "guide": 0.0, "bevel": 0.0, "count": 0, "base": np.zeros(2), "setpoint": 0.0}

    def steer() -> None:
        commanded = bench.apply_steering()
        if commanded is not None:
            run["setpoint"] = commanded[1]

    def after_step(_bench) -> None:
        """One time step's readings, the samples it completes, then the steering for the next step."""
        run["steps"] += 1
        reading = bench.measurements
        guide_now = 0.0 if reading["guide_force_N"] is None else float(reading["guide_force_N"][1])
        bevel_now = math.cos(math.radians(bench.rotation_deg))
        guide_true = bench.guide_contact_force()
        if guide_true is not None:
            run["peak"] = max(run["peak"], float(np.hypot(*guide_true)))
        if clearance is not None:
            clearance.update(bench.polyline_m() / MM - [0.0, 0.0, surface_mm])
        run["guide"] += guide_now
        run["bevel"] += bevel_now
        run["count"] += 1
        base_now = np.array([reading["base_force_N"][1], reading["base_moment_about_sensor_Nm"][1]])
        run["base"] = run["base"] + base_now
        current = (bench.depth_mm, bench.tip_mm, bench.tip_x_mm)
        previous, k, count = run["previous"], run["k"], run["count"]
        while k < n and current[0] >= depth[k] - (final_tolerance if k == n - 1 else 0.0):
            span = current[0] - previous[0]
            w = 1.0 if span <= 0 else min(max((depth[k] - previous[0]) / span, 0.0), 1.0)
            out["tip_mm"][k] = previous[1] + w * (current[1] - previous[1])
            out["tip_x_mm"][k] = previous[2] + w * (current[2] - previous[2])
            out["time_s"][k] = bench.time_s
            out["guide_force_N"][k] = run["guide"] / count if count else guide_now
            out["bevel_sign"][k] = run["bevel"] / count if count else bevel_now
            out["guide_setpoint_N"][k] = run["setpoint"]
            out["base_force_N"][k], out["sensor_moment_Nm"][k] = run["base"] / count if count else base_now
            run["k"] = k + 1
            if on_sample is not None:
                on_sample(k, {"depth_mm": float(depth[k]), **{key: v[k] for key, v in out.items()}})
            k, count = k + 1, 0
            run.update(guide=0.0, bevel=0.0, count=0, base=np.zeros(2))
        run["previous"] = current
        if k < n:
            steer()

    speed, dt = scenario.insertion.speed_mm_s, bench.timestep_s
    advance = speed * dt
    limit = 10 * (depth[-1] + 1) / advance
    hook = bench.on_step
    bench.on_step = after_step if hook is None else (lambda b: (hook(b), after_step(b)))
    try:
        steer()
        while run["k"] < n:
            now = bench.depth_mm
            stop = min(float(depth[run["k"]]), schedule.next_change_mm(now, bench.command_resolution_mm))
            bench.step(max(1, math.ceil((stop - now) / advance - 1e-9)))
            if run["steps"] > limit:
                raise RuntimeError(f"insertion stalled at {bench.depth_mm:.2f} mm (target {depth[-1]} mm)")
    finally:
        bench.on_step = hook
    z, u, x = shape_mm(bench)
    return SampledRun(depth_mm=depth.copy(), shape_z_mm=z, shape_u_mm=u, shape_x_mm=x,
                      physics_steps=run["steps"],
                      peak_abs_force_N=run["peak"],
                      obstacle_clearance_mm={} if clearance is None else clearance.clearance_mm,
                      **out)


def shape_mm(bench) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bench's needle now from its clamp to the tip: ``(z_mm, y_mm, x_mm)``, ``z`` from the clamp
    (:meth:`shape_mm <needlesim.bench.Bench.shape_mm>`'s points, those behind the clamp left out) and
    both lateral axes there (``x`` from the polyline, whose points are ``shape_mm``'s on both engines)."""
    z, y = bench.shape_mm()
    x = bench.polyline_m()[:, 0] / MM
    keep = z >= -1e-9
    return z[keep], y[keep], x[keep]


def varied_scenario(scenario: Scenario, rng: np.random.Generator,
                    relative_std: float = TISSUE_VARIATION) -> Scenario:
    """The scenario with each layer stiffness and the tip force drawn as ``nominal (1 + std n)``
    (clipped at 5 % of nominal so they stay positive)."""
    def draw(value):
        return value * max(1.0 + relative_std * rng.standard_normal(), 0.05)

    layers = tuple(dataclasses.replace(layer, stiffness_kPa=draw(layer.stiffness_kPa))
                   for layer in scenario.tissue.layers)
    tissue = dataclasses.replace(scenario.tissue, layers=layers, tip_force_N=draw(scenario.tissue.tip_force_N))
    return dataclasses.replace(scenario, tissue=tissue)


def trial_scenarios(scenario: Scenario, runs: int, seed: int) -> list[tuple[Scenario, int]]:
    """``[(scenario of trial i, noise seed of trial i)]``: the nominal scenario for a single run,
    tissue drawn around it (:func:`varied_scenario`) for repeated runs."""
    if isinstance(runs, bool) or not isinstance(runs, (int, np.integer)) or runs < 1:
        raise ValueError(f"runs must be an integer >= 1, got {runs!r}")
    if runs == 1:
        return [(scenario, seed)]
    rng = np.random.default_rng(seed)
    return [(varied_scenario(scenario, rng), seed + i) for i in range(runs)]


ENGINES = ("model", "sim")
"""The engines: ``"model"``, the energy-model bench (:class:`needlesim.model_bench.ModelBench`);
``"sim"``, the MuJoCo testbed (:class:`needlesim.testbed.Testbed`)."""

_WATCHED = threading.local()
"""Per thread, ``lists``: the open :func:`watch_benches` lists, innermost last (a run in another
thread collects its own benches)."""


def _watched() -> list[list]:
    if not hasattr(_WATCHED, "lists"):
        _WATCHED.lists = []
    return _WATCHED.lists


@contextlib.contextmanager
def watch_benches():
    """A list that collects every bench :func:`make_bench` makes inside the block (for their
    :meth:`~needlesim.bench.Bench.warnings` after a run)."""
    benches: list = []
    _watched().append(benches)
    try:
        yield benches
    finally:
        _watched().remove(benches)


def bench_class(engine: str):
    """The bench class of ``engine`` (:data:`ENGINES`)."""
    validation.one_of("engine", engine, ENGINES)
    if engine == "sim":
        from needlesim.testbed import Testbed
        return Testbed
    from needlesim.model_bench import ModelBench
    return ModelBench


def make_bench(scenario: Scenario, engine: str, seed: int, bench_options: dict | None = None, recorder=None):
    """A reset bench of ``engine`` for ``scenario`` (``bench_options``: keyword arguments of its
    class, e.g. ``n_segments``, ``timestep_s`` for the testbed, ``n_modes`` for the model bench);
    ``recorder``, a :class:`~needlesim.recording.NeedleRecorder`, is attached to it (it then logs
    every time step)."""
    if bench_options and "seed" in bench_options:
        raise ValueError("bench_options: 'seed' is the run's own (pass seed= to the run)")
    bench = bench_class(engine)(scenario, seed=seed, **(bench_options or {}))
    watched = _watched()
    if watched:
        watched[-1].append(bench)
    if recorder is not None:
        recorder.attach(bench)
    return bench


def ultrasound_tip_mm(bench, previous_mm: float) -> float:
    """The tip deflection (y, mm) the ultrasound measures now: the latest frame's detected y (held
    between frames), or ``previous_mm`` when the tracker has lost the needle or there is no frame."""
    frame = bench.ultrasound
    return previous_mm if frame is None or frame.detected_xy_mm is None else float(frame.detected_xy_mm[1])


def scan_shape_mm(bench, entry_mm: float, speed_mm_s: float | None = None, axis: int = 1):
    """The needle shape the ultrasound measures (Section 5.4.1): hold the needle, scan the probe
    back from the tip to the entry point (:meth:`Bench.scan_back <needlesim.bench.Bench.scan_back>`, ``speed_mm_s`` None: the
    scenario's ``sensors.probe_speed_mm_s``, 15 mm/s) and return ``(z_mm, u_mm)`` of the frames
    that detected the needle inside tissue, ``z`` = ``entry_mm`` + the plane's depth below the
    surface (from the template or clamp, as ``shape_mm``), ``u`` the detected coordinate
    ``axis`` (1: y, the steering plane; 0: x), increasing in z."""
    frames = bench.scan_back(speed_mm_s)
    inserted = bench.depth_mm
    rows = sorted((entry_mm + f.probe_depth_mm, f.detected_xy_mm[axis]) for f in frames
                  if f.detected_xy_mm is not None and 0.0 < f.probe_depth_mm <= inserted)
    z = np.array([r[0] for r in rows])
    u = np.array([r[1] for r in rows])
    return z, u


def tracking_metrics(depth_mm, predicted_mm, truth_mm, at_mm) -> dict:
    """``{"mae_mm", "max_error_mm", "error_mm_at": {depth: |error|}}`` of a model against the
    ground truth (mm), errors at ``at_mm`` interpolated (depths inside the run only)."""
    from needlesim.experiments.common import values_at

    error = np.abs(np.asarray(predicted_mm, dtype=float) - np.asarray(truth_mm, dtype=float))
    return {"mae_mm": float(np.mean(error)), "max_error_mm": float(np.max(error)),
            "error_mm_at": values_at(depth_mm, error, at_mm)}


def _numeric_tree(values: list):
    """Mean and std of same-shaped metric trees (dicts of numbers); other leaves from the first."""
    first = values[0]
    if isinstance(first, dict):
        keys = [key for key in first if all(isinstance(v, dict) and key in v for v in values)]
        pairs = {key: _numeric_tree([v[key] for v in values]) for key in keys}
        means = {key: mean for key, (mean, _) in pairs.items()}
        stds = {key: std for key, (_, std) in pairs.items() if std is not None}
        return means, stds
    if all(isinstance(v, (int, float, np.floating)) and not isinstance(v, bool) for v in values):
        array = np.asarray(values, dtype=float)
        return float(np.mean(array)), float(np.std(array, ddof=1)) if array.size > 1 else 0.0
    return first, None


def run_trials(one, scenario: Scenario, runs: int, seed: int, recorder=None) -> RunResult:
    """``runs`` trials of an experiment (:func:`trial_scenarios`), aggregated (:func:`aggregate_runs`):
    ``one(trial_scenario, noise_seed, recorder)`` runs one, the ``recorder`` given to the first only."""
    trials = trial_scenarios(scenario, runs, seed)
    return aggregate_runs([one(trial, s, recorder if i == 0 else None) for i, (trial, s) in enumerate(trials)],
                          trials)


def aggregate_runs(results: list[RunResult], trials: list[tuple[Scenario, int]]) -> RunResult:
    """One result for repeated runs: series and shape of the first run, metrics averaged over the
    runs with their (sample) standard deviation under ``metrics["std"]``, like the thesis tables."""
    result = results[0]
    if len(results) == 1:
        return result
    means, stds = _numeric_tree([r.metrics for r in results])
    means["std"] = stds
    means["runs"] = len(results)
    means["trial_tissue"] = [{"stiffness_kPa": [layer.stiffness_kPa for layer in s.tissue.layers],
                              "tip_force_N": s.tissue.tip_force_N, "seed": seed} for s, seed in trials]
    result.metrics = means
    return result
