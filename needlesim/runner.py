"""Running a scenario: ``needlesim.run(scenario, engine="model")`` and writing its result directory.

Each experiment kind (``scenario.experiment``) has one function in :mod:`needlesim.experiments`
that turns a validated :class:`~needlesim.scenario.Scenario` into a
:class:`~needlesim.results.RunResult`; this module adds the published comparison and the
``warnings`` (:func:`run`), and writes ``result.json`` plus the figure.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from needlesim.blas import one_blas_thread
from needlesim.results import RunResult, build_comparison, write_result_dir
from needlesim.scenario import Scenario, ScenarioError, load_scenario

from needlesim.experiments.bench_run import ENGINES  # the engines, defined with their benches

MAX_RUNS = 100
"""Most repeated trials of one run (``--runs``): each is a full simulation."""

SMALL_SLOPE_LIMIT = 0.2
"""Largest needle slope ``|du/dz|`` for which the analytic models (small-deflection Euler-Bernoulli
beams: ``du/dz`` stands for the angle, the needle's axial shortening is neglected) are trusted; at
0.2 rad both approximations are off by about 2 %. A model-engine result beyond it carries a warning."""

DIVERGENCE_SUSPECTS = ("sim.timestep_s", "tissue.tip_force_N", "tissue.layers[].stiffness_kPa",
                       "needle.youngs_modulus_GPa", "needle.outer_diameter_mm", "needle.inner_diameter_mm",
                       "needle.length_mm", "steering.lateral[].force_N", "insertion.speed_mm_s", "sim.n_segments")
"""Scenario keys that make the testbed's step stiff or violent; a diverged run names those furthest
(by factor) from their defaults."""

MUJOCO_WARNINGS = {
    "mjWARN_INERTIA": "inertia matrix too close to singular (needle too thin or too light for its segments)",
    "mjWARN_BADQACC": "bad accelerations: the state was reset",
    "mjWARN_BADQVEL": "bad velocities",
    "mjWARN_BADQPOS": "bad positions",
    "mjWARN_BADCTRL": "bad controls",
    "mjWARN_CONTACTFULL": "contact buffer full",
    "mjWARN_CNSTRFULL": "constraint buffer full",
    "mjWARN_VGEOMFULL": "visual geometry buffer full",
}


class SimulationDiverged(ScenarioError):
    """The testbed's simulation of a scenario diverged; the message names the step, the simulated
    time and the scenario keys most likely at fault."""


def run(scenario: Scenario | str, engine: str = "model", overrides: dict | None = None, *,
        runs: int = 1, seed: int = 0, bench_options: dict | None = None, recorder=None) -> RunResult:
    """Run one scenario (a :class:`Scenario`, a path, or a bundled name) on an engine.

    Every experiment is one procedure on the bench interface (:mod:`needlesim.experiments`): the
    engine's bench inserts with the scenario's steering or controllers, read through the same
    sensor chain, the thesis's models in lockstep (:mod:`needlesim.experiments.bench_run`).
    ``engine="model"``: the energy-model bench (:class:`needlesim.model_bench.ModelBench`: the
    Chapter 6 model stepped in time, fast); ``engine="sim"``: the MuJoCo testbed
    (:class:`needlesim.testbed.Testbed`). ``runs`` repeated trials (seeded sensor noise from
    ``seed`` on, tissue drawn around the scenario's) report the mean and standard deviation of the
    metrics; ``bench_options`` are keyword arguments of the engine's bench (the testbed's
    ``n_segments``, ``timestep_s``, ...; the model bench's ``n_modes``, ...); ``recorder``, a
    :class:`needlesim.recording.NeedleRecorder`, logs the (first) run step by step.
    """
    from needlesim.experiments import EXPERIMENTS

    if engine not in ENGINES:
        raise ScenarioError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if isinstance(runs, bool) or not isinstance(runs, int) or not 1 <= runs <= MAX_RUNS:
        raise ScenarioError(f"runs must be an integer within [1, {MAX_RUNS}], got {runs!r}")
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario, overrides)
    elif overrides:
        raise ScenarioError("overrides apply when loading; pass a name or path, or use scenario_from_dict")
    if scenario.experiment not in EXPERIMENTS:
        raise ScenarioError(f"experiment {scenario.experiment!r} has no runner in this version "
                            f"(available: {', '.join(sorted(EXPERIMENTS))})")
    with one_blas_thread():   # the models' small solves: no BLAS thread pool (needlesim.blas)
        result, bench_warnings = _run_on_bench(EXPERIMENTS[scenario.experiment], scenario, engine, runs, seed,
                                               bench_options, recorder)
    result.warnings = (physics_warnings(scenario) + model_domain_warnings(result) + bench_warnings
                       + plausibility_warnings(scenario, result))
    result.engine = engine
    result.reference = scenario.reference
    result.settings = scenario.to_dict()
    result.comparison = build_comparison(scenario.published, result.metrics, scenario.agreement)
    return result


def _run_on_bench(runner, scenario: Scenario, engine: str, runs: int, seed: int, bench_options: dict | None,
                  recorder):
    """Run an experiment on ``engine``; its result and warnings: every numerical warning any of its
    benches raised (the testbed's MuJoCo warnings), and, on the testbed, a physics step that advances
    the tip more than the tissue path resolution. A divergence becomes :class:`SimulationDiverged`."""
    from needlesim.experiments.bench_run import watch_benches

    diverged = ()  # catches nothing: only the testbed diverges
    if engine == "sim":
        from needlesim.testbed import PATH_RESOLUTION_MM, SimulationDivergedError
        diverged = SimulationDivergedError
    with watch_benches() as benches:
        try:
            result = runner(scenario, engine=engine, runs=runs, seed=seed, bench_options=bench_options,
                            recorder=recorder)
        except diverged as error:
            raise SimulationDiverged(f"{error}; the scenario keys most likely at fault: "
                                     f"{', '.join(divergence_suspects(scenario, bench_options))}") from error
        except ValueError as error:
            if isinstance(error, ScenarioError) or not str(error).startswith("Error:"):
                raise
            # MuJoCo's compiler ("Error: mass and inertia of moving bodies must be larger than mjMINVAL ...")
            raise SimulationDiverged(f"the testbed cannot be built for this scenario (MuJoCo: {' '.join(str(error).split())}); "
                                     "the scenario keys most likely at fault: "
                                     f"{', '.join(divergence_suspects(scenario, bench_options))}") from error
        counts: dict[str, int] = {}
        for bench in benches:
            for name, count in bench.warnings().items():
                counts[name] = counts.get(name, 0) + count
    warnings = [f"MuJoCo warning {name} ({MUJOCO_WARNINGS.get(name, 'see the MuJoCo documentation')}) raised "
                f"{count} times: check {', '.join(divergence_suspects(scenario, bench_options))}"
                for name, count in sorted(counts.items())]
    if engine == "sim":
        timestep_s = (bench_options or {}).get("timestep_s", scenario.sim.timestep_s)
        advance_mm = scenario.insertion.speed_mm_s * timestep_s
        if advance_mm > PATH_RESOLUTION_MM * (1 + 1e-9):
            warnings.append(f"one physics step advances the needle {advance_mm:.3g} mm, more than the tissue path "
                            f"resolution ({PATH_RESOLUTION_MM} mm): lower insertion.speed_mm_s or sim.timestep_s")
    return result, warnings


def divergence_suspects(scenario: Scenario, bench_options: dict | None = None, count: int = 3) -> list[str]:
    """The :data:`DIVERGENCE_SUSPECTS` furthest from their defaults (by factor; at most ``count``,
    only those off by more than 2x), then ``sim.timestep_s`` (a smaller step is always worth a try)."""
    values, defaults = _flat_settings(scenario), _flat_settings(Scenario())
    values.update((f"sim.{k}", v) for k, v in (bench_options or {}).items())
    factors = []
    for key in DIVERGENCE_SUSPECTS:
        value, default = values.get(key), defaults.get(key)
        if isinstance(value, (int, float)) and isinstance(default, (int, float)) and value and default:
            factors.append((abs(math.log(abs(value) / abs(default))), key))
    named = [key for factor, key in sorted(factors, reverse=True)[:count] if factor > math.log(2.0)]
    return named + ([] if "sim.timestep_s" in named else ["sim.timestep_s"])


def _flat_settings(scenario: Scenario) -> dict:
    """Every key of ``scenario`` dotted, list items as ``key[]`` (the largest magnitude among them)."""
    flat = {}

    def walk(table, prefix):
        for key, value in table.items():
            if isinstance(value, dict):
                walk(value, f"{prefix}{key}.")
            elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
                for item in value:
                    for name, number in item.items():
                        dotted = f"{prefix}{key}[].{name}"
                        if isinstance(number, (int, float)) and abs(number) >= abs(flat.get(dotted, 0.0)):
                            flat[dotted] = number
            else:
                flat[f"{prefix}{key}"] = value

    walk(scenario.to_dict(), "")
    return flat


def physics_warnings(scenario: Scenario) -> list[str]:
    """Scenario physics known to be ill-posed (conventions, "Tissue physics"): the thesis's
    ``tip_position`` rule on the base-clamped bench leaves the tip unrestrained, so the result
    depends on the discretisation and does not converge."""
    if scenario.setup.kind == "base_clamped" and scenario.tissue.path_rule == "tip_position":
        return ["tissue.path_rule = 'tip_position' on the base_clamped bench is ill-posed: nothing restrains the tip, "
                "so the result depends on insertion.step_mm and sim.n_segments without converging (conventions); "
                "use the default 'tip_relaxation'"]
    return []


def plausibility_warnings(scenario: Scenario, result: RunResult) -> list[str]:
    """Results or inputs no bench could produce or honour, each named (the run still writes them):
    a tip further off the axis than the needle is long; a ``[target]`` further off the axis than
    its depth (beyond 45 degrees from the entry: no bevel-tip needle turns that far); a guide force
    command beyond the guide's limit (:data:`needlesim.scene.GUIDE_MAX_FORCE_N`: the guide saturates
    there, so the run did not apply it)."""
    from needlesim.scene import GUIDE_MAX_FORCE_N

    warnings = []
    length = scenario.needle.length_mm
    with np.errstate(all="ignore"):
        for key in ("tip_mm", "tip_x_mm"):
            values = np.abs(np.asarray(result.series.get(key, []), dtype=float))
            finite = values[np.isfinite(values)]
            if finite.size and finite.max() > length:
                warnings.append(f"implausible result: the tip reaches {finite.max():.4g} mm off the axis ({key}), more "
                                f"than the needle's length needle.length_mm = {length:g} mm; check the needle and tissue keys")
    target = scenario.target
    if target.defined and math.hypot(target.x_mm, target.y_mm) > target.depth_mm:
        warnings.append(f"unreachable target: [target] lies {math.hypot(target.x_mm, target.y_mm):.4g} mm off the axis at "
                        f"{target.depth_mm:g} mm depth, beyond 45 degrees from the entry")
    for i, segment in enumerate(scenario.steering.lateral):
        if abs(segment.force_N) > GUIDE_MAX_FORCE_N:
            warnings.append(f"saturated command: steering.lateral[{i}].force_N = {segment.force_N:.4g} N is beyond the "
                            f"guide's {GUIDE_MAX_FORCE_N:g} N limit; the guide applied at most {GUIDE_MAX_FORCE_N:g} N")
    return warnings


def model_domain_warnings(result: RunResult) -> list[str]:
    """Why a model-engine result may be outside its models' domain: the final needle slope beyond
    :data:`SMALL_SLOPE_LIMIT`, or non-finite numbers (written as null)."""
    warnings = []
    z = np.asarray(result.final_shape.get("z_mm", []), dtype=float)
    u = np.asarray(result.final_shape.get("u_mm", []), dtype=float)
    if z.size > 1 and z.shape == u.shape:
        with np.errstate(all="ignore"):
            slope = float(np.max(np.abs(np.diff(u) / np.diff(z))))
        if not slope <= SMALL_SLOPE_LIMIT:
            warnings.append(f"outside small-deflection beam theory: the final needle slope |du/dz| reaches {slope:.3g} "
                            f"(max |u| {np.max(np.abs(u)):.3g} mm over {z[-1] - z[0]:.3g} mm); the models are valid "
                            f"for slopes up to {SMALL_SLOPE_LIMIT}")
    bad = [key for key, values in result.series.items()
           if not np.all(np.isfinite(np.asarray(values, dtype=float)))]
    if bad:
        warnings.append(f"non-finite values (written as null) in series {', '.join(sorted(bad))}")
    return warnings


def write_run(result: RunResult, out_dir: str | Path, published: dict | None = None, key: str = "out_dir") -> Path:
    """Write ``result.json`` and ``figure.png`` into ``out_dir`` (atomically, see results.py; ``key``
    names ``out_dir`` in errors)."""
    from needlesim.figures import save_run_figure

    return write_result_dir(result.to_json(), out_dir, key=key,
                            write_files=lambda folder: save_run_figure(result, folder / "figure.png", published))
