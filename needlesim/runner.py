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


def run(scenario: Scenario | str, engine: str = "model", overrides: dict | None = None) -> RunResult:
    """Run one scenario (a :class:`Scenario`, a path, or a bundled name) on an engine.

    ``engine="model"`` runs the thesis's analytic models (fast, deterministic). ``engine="sim"``,
    the MuJoCo testbed, is not available yet and raises :class:`ScenarioError` saying so.
    """
    from needlesim.experiments import EXPERIMENTS

    if engine not in ENGINES:
        raise ScenarioError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if engine == "sim":
        raise ScenarioError(
            "engine 'sim' (the MuJoCo testbed) is not available in this version; use --engine model"
        )
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario, overrides)
    elif overrides:
        raise ScenarioError("overrides apply when loading; pass a name or path, or use scenario_from_dict")
    if scenario.experiment not in EXPERIMENTS:
        raise ScenarioError(
            f"experiment {scenario.experiment!r} has no model-engine runner in this version "
            f"(available: {', '.join(sorted(EXPERIMENTS))})"
        )
    result = EXPERIMENTS[scenario.experiment](scenario)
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
