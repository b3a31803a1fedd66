"""Sweeps: one base scenario, a grid of dotted-key values, run in parallel processes.

A sweep file is a TOML file with a ``[grid]`` table::

    name = "ch6-sensitivity"
    reference = "Section 6.5, Fig. 6.7b"
    base = "ch6/scenario1"                  # bundled name or path of the base scenario
    metric = "tip_final_mm"                 # the metric summarised per grid point
    [set]                                   # overrides applied to every run
    "steering.lateral" = [{ start_mm = 10.0, end_mm = 140.0, force_N = -1.5 }]
    [grid]                                  # cartesian product of dotted keys
    "steering.lateral[0].force_N" = [-1.5, -2.5, -3.5]
    "steering.lateral[0].start_mm" = [10.0, 20.0]
    [baseline]                              # optional reference run: reduction of |metric| in %
    "steering.lateral" = []
    [published.reduction_pct]               # thesis numbers keyed by the point label
    "force_N=-3.5, start_mm=10" = 90.0

Every point is validated before any process starts, so a bad value fails at once with the key
named; so is every key's type, and the grid's size (at most :data:`MAX_POINTS` points). The metric
is checked on the first point, which runs alone before the others start. The point label joins the last part of each grid key with its value
(``force_N=-3.5, start_mm=10``).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

from needlesim.agreement import AgreementError, check_agreement
from needlesim.bundled import file_kind
from needlesim.parallel import check_executor, map_jobs, progress_bar
from needlesim.results import build_comparison, write_result_dir
from needlesim.scenario import (Scenario, ScenarioError, check_published, check_text, read_scenario_data,
                                scenario_from_dict)

_SWEEP_KEYS = {"name", "description", "reference", "base", "metric", "set", "grid", "baseline", "published", "agreement"}
_SWEEP_TYPES = {"name": (str, "a string"), "description": (str, "a string"), "reference": (str, "a string"),
                "base": (str, "a scenario name or path (a string)"), "metric": (str, "a metric name (a string)"),
                "set": (dict, "a table of dotted keys"), "grid": (dict, "a table of dotted keys"),
                "baseline": (dict, "a table of dotted keys"), "published": (dict, "a table of tables"),
                "agreement": (dict, "a table of tables")}

MAX_POINTS = 1000
"""Most grid points of one sweep (each is a full run)."""


@dataclass(frozen=True)
class Sweep:
    name: str
    reference: str
    metric: str
    keys: tuple[str, ...]
    points: tuple[tuple[tuple, Scenario], ...]
    """(grid values, validated scenario) per point, in grid order."""
    baseline: Scenario | None
    published: dict = field(default_factory=dict)
    agreement: dict = field(default_factory=dict)
    """Role and agreement interval per published number (:mod:`needlesim.agreement`)."""

    def label(self, values: tuple) -> str:
        return ", ".join(f"{key.rsplit('.', 1)[-1]}={_short(v)}" for key, v in zip(self.keys, values))


def _short(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def is_sweep_file(path_or_name) -> bool:
    """True when the file (path or bundled name) is a sweep (has a ``[grid]`` table,
    :func:`needlesim.bundled.file_kind`)."""
    try:
        data, _ = read_scenario_data(path_or_name)
    except ScenarioError:
        return False
    return file_kind(data) == "sweep"


def load_sweep(path_or_name, overrides: dict | None = None) -> Sweep:
    """Load a sweep file and validate every grid point (``overrides`` apply to all of them)."""
    data, source = read_scenario_data(path_or_name)
    unknown = sorted(set(data) - _SWEEP_KEYS)
    if unknown:
        raise ScenarioError(f"unknown key '{unknown[0]}' in sweep {source}; known keys: {', '.join(sorted(_SWEEP_KEYS))}")
    for key in ("base", "grid"):
        if key not in data:
            raise ScenarioError(f"missing key '{key}' in sweep {source}")
    for key, value in data.items():
        kind, expected = _SWEEP_TYPES[key]
        if not isinstance(value, kind):
            raise ScenarioError(f"{key} in sweep {source} must be {expected}, got {type(value).__name__} {value!r:.60}")
        if isinstance(value, str):
            check_text(f"{key} in sweep {source}", value)
    grid = data["grid"]
    if not grid or not all(isinstance(v, list) and v for v in grid.values()):
        raise ScenarioError(f"grid in sweep {source} must map dotted keys to non-empty lists of values")
    size = math.prod(len(v) for v in grid.values())
    if size > MAX_POINTS:
        raise ScenarioError(f"grid in sweep {source} has {size} points; at most {MAX_POINTS}")
    if not all(isinstance(table, dict) for table in data.get("published", {}).values()):
        raise ScenarioError(f"published in sweep {source} must hold tables keyed by point label")
    base, base_source = read_scenario_data(data["base"])
    common = {**data.get("set", {}), **(overrides or {})}
    keys = tuple(grid)
    points = []
    for values in itertools.product(*(grid[k] for k in keys)):
        point_overrides = {**common, **dict(zip(keys, values))}
        points.append((values, scenario_from_dict(base, point_overrides, base_source)))
    check_published(data.get("published", {}))
    try:
        check_agreement(_normalise_labels(data.get("agreement", {})), _normalise_labels(data.get("published", {})))
    except AgreementError as error:
        raise ScenarioError(f"{error} in sweep {source}") from None
    baseline = None
    if "baseline" in data:
        baseline = scenario_from_dict(base, {**common, **data["baseline"]}, base_source)
    return Sweep(
        name=data.get("name", source), reference=data.get("reference", ""), metric=data.get("metric", "tip_final_mm"),
        keys=keys, points=tuple(points), baseline=baseline, published=data.get("published", {}),
        agreement=data.get("agreement", {}),
    )


def _run_one(job):
    from needlesim.runner import run

    scenario, engine = job
    result = run(scenario, engine=engine)
    return {"metrics": result.metrics, "warnings": result.warnings}


@dataclass
class SweepResult:
    sweep: Sweep
    rows: list[dict]
    baseline_metrics: dict | None
    comparison: list[dict]
    warnings: list[str] = field(default_factory=list)
    """The points' run warnings (:attr:`needlesim.results.RunResult.warnings`), each after its point label."""

    def to_json(self) -> dict:
        return {
            "sweep": self.sweep.name, "reference": self.sweep.reference, "metric": self.sweep.metric,
            "keys": list(self.sweep.keys), "rows": self.rows, "baseline_metrics": self.baseline_metrics,
            "comparison": self.comparison, "warnings": self.warnings,
        }


def run_sweep(sweep: Sweep, workers: int | None = None, engine: str = "model", progress: bool = False,
              executor: str = "local") -> SweepResult:
    """Run every point (and the baseline) on ``engine`` ("model" or "sim"), in ``workers`` local
    processes (default: one per core) or as Ray tasks (``executor="ray"``, :mod:`needlesim.parallel`)."""
    check_executor(executor, workers)   # before any point runs
    jobs = [(scenario, engine) for _, scenario in sweep.points]
    if sweep.baseline is not None:
        jobs.append((sweep.baseline, engine))
    first = _run_one(jobs[0])  # alone, so that an unknown metric fails before the other runs start
    if sweep.metric not in first["metrics"]:
        raise ScenarioError(f"metric {sweep.metric!r} is not produced by this experiment; have: "
                            f"{', '.join(first['metrics'])}")
    value = first["metrics"][sweep.metric]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        numbers = [name for name, v in first["metrics"].items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
        raise ScenarioError(f"metric {sweep.metric!r} is not a number (a sweep summarises one number per point); "
                            f"the numbers: {', '.join(numbers)}")
    if progress:
        progress_bar(1, len(jobs))
    report = (lambda done, total: progress_bar(done + 1, total + 1)) if progress else None
    results = [first] + map_jobs(_run_one, jobs[1:], executor=executor, workers=workers, on_done=report)
    baseline = results.pop()["metrics"] if sweep.baseline is not None else None
    warnings = sorted({f"{sweep.label(values)}: {line}" for (values, _), run in zip(sweep.points, results)
                       for line in run["warnings"]})
    rows = []
    for (values, _), run in zip(sweep.points, results):
        metrics = run["metrics"]
        row = {"label": sweep.label(values), **dict(zip(sweep.keys, values)), sweep.metric: metrics[sweep.metric]}
        if baseline is not None and baseline[sweep.metric]:
            row["reduction_pct"] = 100.0 * (1.0 - abs(metrics[sweep.metric]) / abs(baseline[sweep.metric]))
        rows.append(row)
    ours = {key: {row["label"]: row[key] for row in rows if key in row} for key in (sweep.metric, "reduction_pct")}
    comparison = build_comparison(_normalise_labels(sweep.published), ours, _normalise_labels(sweep.agreement))
    return SweepResult(sweep=sweep, rows=rows, baseline_metrics=baseline, comparison=comparison, warnings=warnings)


def _normalise_labels(published: dict) -> dict:
    """Published tables keyed by point label, with numbers in labels normalised like :func:`_short`."""
    def norm(label: str) -> str:
        parts = []
        for item in label.split(","):
            key, _, value = item.strip().partition("=")
            try:
                value = _short(float(value))
            except ValueError:
                pass
            parts.append(f"{key}={value}")
        return ", ".join(parts)

    return {name: {norm(k): v for k, v in table.items()} if isinstance(table, dict) else table
            for name, table in published.items()}


def print_sweep_table(result: SweepResult) -> None:
    sweep = result.sweep
    print(f"{sweep.name}  {sweep.reference}")
    published = {row["quantity"]: row["published"] for row in result.comparison}
    header = f"  {'point':<32} {sweep.metric:>14}"
    has_reduction = any("reduction_pct" in row for row in result.rows)
    if has_reduction:
        header += f" {'reduction %':>12} {'thesis %':>9}"
    print(header)
    for row in result.rows:
        line = f"  {row['label']:<32} {row[sweep.metric]:>14.3f}"
        if has_reduction:
            thesis = published.get(f"reduction_pct.{row['label']}")
            line += f" {row.get('reduction_pct', float('nan')):>12.1f} {'-' if thesis is None else f'{thesis:.0f}':>9}"
        print(line)
    if result.baseline_metrics is not None:
        print(f"  baseline {sweep.metric} = {result.baseline_metrics[sweep.metric]:.3f}")


def write_sweep(result: SweepResult, out_dir, key: str = "out_dir"):
    return write_result_dir(result.to_json(), out_dir, json_name="sweep.json", key=key)
