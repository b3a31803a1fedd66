"""Running a scenario: ``needlesim.run(scenario, engine="model")`` and writing its result directory.

Each experiment kind (``scenario.experiment``) has one function in :mod:`needlesim.experiments`
that turns a validated :class:`~needlesim.scenario.Scenario` into a
:class:`~needlesim.results.RunResult`; this module adds the published comparison, and writes
``result.json`` plus the figure.
"""

from __future__ import annotations

from pathlib import Path

from needlesim.results import RunResult, build_comparison, write_result_dir
from needlesim.scenario import Scenario, ScenarioError, load_scenario

ENGINES = ("model", "sim")


def run(scenario: Scenario | str, engine: str = "model", overrides: dict | None = None, *,
        runs: int = 1, seed: int = 0, testbed_options: dict | None = None, recorder=None) -> RunResult:
    """Run one scenario (a :class:`Scenario`, a path, or a bundled name) on an engine.

    ``engine="model"`` runs the thesis's analytic models (fast, deterministic). ``engine="sim"``
    runs the MuJoCo testbed with the models in lockstep, fed by its simulated sensors
    (:mod:`needlesim.experiments.sim_bench`); ``runs`` repeated trials (seeded sensor noise from
    ``seed`` on, tissue drawn around the scenario's) report the mean and standard deviation of the
    metrics; ``testbed_options`` are keyword arguments of :class:`needlesim.testbed.Testbed`
    (``n_segments``, ``timestep_s``, ...); ``recorder``, a :class:`needlesim.recording.NeedleRecorder`,
    logs the (first) simulated run step by step. Experiment kinds without a sim runner raise
    :class:`ScenarioError` naming those that have one.
    """
    from needlesim.experiments import EXPERIMENTS, SIM_EXPERIMENTS

    if engine not in ENGINES:
        raise ScenarioError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ScenarioError(f"runs must be an integer >= 1, got {runs!r}")
    if engine == "model" and (runs != 1 or testbed_options or recorder is not None):
        raise ScenarioError("runs, testbed_options and recorder apply to engine 'sim' (the model engine is "
                            "deterministic; record it from its result with needlesim.recording.record_run)")
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario, overrides)
    elif overrides:
        raise ScenarioError("overrides apply when loading; pass a name or path, or use scenario_from_dict")
    runners = EXPERIMENTS if engine == "model" else SIM_EXPERIMENTS
    if scenario.experiment not in runners:
        raise ScenarioError(
            f"experiment {scenario.experiment!r} has no {engine}-engine runner in this version "
            f"(available: {', '.join(sorted(runners))})"
        )
    if engine == "model":
        result = runners[scenario.experiment](scenario)
    else:
        result = runners[scenario.experiment](scenario, runs=runs, seed=seed, testbed_options=testbed_options,
                                              recorder=recorder)
    result.engine = engine
    result.reference = scenario.reference
    result.settings = scenario.to_dict()
    result.comparison = build_comparison(scenario.published, result.metrics)
    return result


def write_run(result: RunResult, out_dir: str | Path, published: dict | None = None) -> Path:
    """Write ``result.json`` and ``figure.png`` into ``out_dir`` (atomically, see results.py)."""
    from needlesim.figures import save_run_figure

    return write_result_dir(result.to_json(), out_dir,
                            write_files=lambda folder: save_run_figure(result, folder / "figure.png", published))
