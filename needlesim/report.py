"""``needlesim report``: run every bundled scenario and write one Markdown page with figures.

For every thesis table and figure a bundled scenario or sweep reproduces, the page lists the
published numbers beside ours on both engines, with the difference, each number's role
(calibration or validation) and whether ours lies within its stated interval
(:mod:`needlesim.agreement`), and links each run's figure; the summary counts agreements.
Scenarios run in parallel processes with a progress bar; the page is written atomically (into a
temporary folder renamed into place), so an interrupted report never looks complete.

A scenario's ``notes`` ("where and why we differ") quote its results through placeholders that the
page fills from the runs it shows, so a note cannot go stale: ``{ENGINE:METRIC}`` or
``{ENGINE:METRIC:FORMAT}``, ``ENGINE`` ``model`` or ``sim``, ``METRIC`` a flattened metric key of
that engine's run (``model_error_mm_at.140``), ``FORMAT`` a Python format spec (default ``.3g``);
an engine the report did not run shows ``-``, a metric its run does not produce fails the report
(:func:`render_notes`).
"""

from __future__ import annotations

import re
from pathlib import Path

from needlesim.parallel import map_jobs, progress_bar
from needlesim.results import write_result_dir
from needlesim.scenario import bundled_scenarios, load_scenario
from needlesim.sweep import is_sweep_file, load_sweep, run_sweep

REPORT_ENGINES = ("model", "sim")
"""Engines the report runs: every scenario and every sweep on both."""

_PLACEHOLDER = re.compile(r"\{(model|sim):([^{}:]+)(?::([^{}]*))?\}")


def render_notes(name: str, notes: str, metrics: dict[str, dict]) -> str:
    """``notes`` with each ``{ENGINE:METRIC[:FORMAT]}`` replaced by that engine's value (module
    docstring); ``metrics``: ``{engine: flattened metrics}`` of the engines run. ValueError naming
    the scenario and the placeholder where a run lacks the metric or the format does not apply."""
    def value(match: re.Match) -> str:
        engine, key, spec = match.group(1), match.group(2), match.group(3)
        if engine not in metrics:
            return "-"
        if key not in metrics[engine]:
            raise ValueError(f"{name}: notes quote {match.group(0)}, but its {engine} run has no metric {key!r}")
        try:
            return format(metrics[engine][key], spec or ".3g")
        except (TypeError, ValueError) as error:
            raise ValueError(f"{name}: notes quote {match.group(0)}: {error}") from None

    return _PLACEHOLDER.sub(value, notes)


def _jobs(names: list[str], engines, figure_dir: str, record: bool) -> list[tuple[str, str, str, bool]]:
    """(name, engine, figure folder, record?) for every scenario or sweep and every engine."""
    jobs = [(name, engine, figure_dir, record) for name in names for engine in engines]
    # the slow simulations first, so the pool is not left waiting on one at the end
    return sorted(jobs, key=lambda job: job[1] != "sim")


def _run_scenario(job):
    from needlesim.figures import save_run_figure
    from needlesim.results import flatten
    from needlesim.runner import run

    name, engine, figure_dir, record = job
    if is_sweep_file(name):
        result = run_sweep(load_sweep(name), workers=1, engine=engine)
        return name, engine, "sweep", result.sweep.reference, result.comparison, None, "", {}
    scenario = load_scenario(name)
    stem = f"{name.replace('/', '-')}-{engine}"
    if record:
        from needlesim.recording import run_recorded

        recordings = Path(figure_dir).parent / "recordings"
        recordings.mkdir(exist_ok=True)
        result = run_recorded(scenario, engine, recordings / f"{stem}.rrd")
    else:
        result = run(scenario, engine=engine)
    figure = Path(figure_dir) / f"{stem}.png"
    save_run_figure(result, figure, scenario.published)
    return (name, engine, scenario.experiment, scenario.reference, result.comparison, figure.name, scenario.notes,
            flatten(result.metrics))


def _number(value) -> str:
    return "-" if value is None else f"{value:.3g}"


def _verdict(agrees) -> str:
    return {True: "yes", False: "**no**"}.get(agrees, "-")


def _interval(row: dict) -> str:
    """``[low, high]`` of a comparison row with its source, ``-`` where no interval is stated."""
    low, high = row.get("low"), row.get("high")
    if low is None and high is None:
        return "-"
    text = (f"[{_number(low)}, {_number(high)}]" if low is not None and high is not None
            else f"<= {_number(high)}" if low is None else f">= {_number(low)}")
    return f"{text} ({row['source']})" if row.get("source") else text


def build_page(entries: list[tuple], record: bool = False) -> str:
    """The Markdown page from ``(name, engine, kind, reference, comparison, figure, notes, metrics)``
    entries (``metrics`` flattened; the notes' placeholders are filled from them, :func:`render_notes`)."""
    by_name: dict[str, dict] = {}
    for name, engine, kind, reference, comparison, figure, notes, metrics in entries:
        item = by_name.setdefault(name, {"kind": kind, "reference": reference, "notes": notes, "engines": {},
                                         "metrics": {}})
        item["engines"][engine] = (comparison, figure)
        item["metrics"][engine] = metrics
    engines = [e for e in REPORT_ENGINES if any(e in item["engines"] for item in by_name.values())]
    lines = [
        "# needlesim reproduction report",
        "",
        "Every bundled scenario and sweep, run on " + " and ".join(f"the {e} engine" for e in engines) + ":",
        "each experiment is one procedure on the bench interface, the engine's bench (the",
        "energy-model bench or the MuJoCo testbed) read through the same simulated sensors with the thesis's",
        "methods in lockstep. For each, the numbers the thesis publishes (the scenario's `[published]` table)",
        "beside ours and the difference (ours - thesis). Errors the thesis gives between its model and its",
        "experiment (Table 6.2) are matched by the lockstep model against the bench. Both engines simulate the",
        "scenario's tissue physics (default: the cut path relaxing toward the cutting point, needlesim.conventions,",
        "its parameters identified on the unsteered insertions by benchmarks/identify_physics.py);",
        "the thesis's models in lockstep keep the thesis's own assumptions, so their errors are model errors,",
        "as the thesis's against its experiments are. Section 6.5's sensitivity study, a simulation of the",
        "thesis's model, runs on the default physics and differs by that physics; Section 6.4's control",
        "study runs on the thesis's physics, as the thesis ran it; each section's notes say where and why.",
        "`-`: not produced by that engine.",
        "",
        "Each published number is tagged (the scenario's `[agreement]` table, needlesim.agreement): *calibration*",
        "where a parameter of the scenario was identified on it, *validation* where nothing was fitted to it; and",
        "where the thesis gives an uncertainty (Table 6.2's standard errors) or the file states a tolerance, the",
        "interval ours must fall in, and whether it does. The summary counts agreements, not numbers produced.",
        "",
    ]
    totals = {engine: [0, 0] for engine in engines}
    for item in by_name.values():
        for engine in engines:
            rows = item["engines"].get(engine, ([], None))[0]
            judged = [row for row in rows if row.get("role") == "validation" and row.get("agrees") is not None]
            totals[engine][0] += sum(row["agrees"] for row in judged)
            totals[engine][1] += len(judged)
    lines.append("Validation numbers within their interval: " + "; ".join(
        f"{done} of {judged} on the {engine} engine" for engine, (done, judged) in totals.items()) + ".")
    lines += [
        "",
        "| scenario | experiment | thesis reference | published numbers | calibration | "
        + " | ".join(f"validation agreeing ({e})" for e in engines) + " |",
        "|---|---|---|---|---|" + "---|" * len(engines),
    ]
    for name, item in sorted(by_name.items()):
        rows = next(iter(item["engines"].values()))[0]
        calibration = sum(row.get("role") == "calibration" for row in rows)
        cells = []
        for engine in engines:
            if engine not in item["engines"]:
                cells.append("-")
                continue
            judged = [row for row in item["engines"][engine][0]
                      if row.get("role") == "validation" and row.get("agrees") is not None]
            cells.append(f"{sum(row['agrees'] for row in judged)} of {len(judged)}" if judged else "not judged")
        lines.append(f"| [{name}](#{name.replace('/', '')}) | {item['kind']} | "
                     f"{item['reference']} | {len(rows)} | {calibration} | " + " | ".join(cells) + " |")
    for name, item in sorted(by_name.items()):
        lines += ["", f"## {name}", "", f"{item['reference']} ({item['kind']})", ""]
        header = "| quantity | role | thesis | agrees within | " + " | ".join(
            f"{e} engine | difference | agrees" for e in engines) + " |"
        lines += [header, "|---|---|---|---|" + "---|---|---|" * len(engines)]
        rows = {}
        for engine in engines:
            for row in item["engines"].get(engine, ([], None))[0]:
                rows.setdefault(row["quantity"], {"published": row["published"], "first": row})[engine] = row
        for quantity, values in rows.items():
            first = values["first"]
            cells = []
            for engine in engines:
                row = values.get(engine, {})
                cells += [_number(row.get("ours")), _number(row.get("difference")), _verdict(row.get("agrees"))]
            lines.append(f"| `{quantity}` | {first.get('role', 'validation')} | {_number(values['published'])} | "
                         f"{_interval(first)} | " + " | ".join(cells) + " |")
        if item["notes"]:
            lines += ["", f"Where and why we differ: {render_notes(name, item['notes'], item['metrics'])}"]
        for engine in engines:
            figure = item["engines"].get(engine, (None, None))[1]
            if figure:
                lines += ["", f"![{name} on the {engine} engine](figures/{figure})"]
                if record:
                    rrd = figure.removesuffix(".png") + ".rrd"
                    lines += ["", f"Recording: [recordings/{rrd}](recordings/{rrd}) (`needlesim view recordings/{rrd}`)"]
    return "\n".join(lines) + "\n"


def write_report(out_dir: str | Path = "report", workers: int | None = None, progress: bool = True,
                 scenarios: list[str] | None = None, engines=REPORT_ENGINES, record: bool = False,
                 executor: str = "local") -> Path:
    """Run the bundled scenarios (all, or the names in ``scenarios``) on :data:`REPORT_ENGINES` and
    write ``out_dir/README.md``, ``out_dir/report.json`` and ``out_dir/figures/``; with ``record``
    also a Rerun recording of every run in ``out_dir/recordings/`` (linked from the page; sim
    recordings are about 30 MB each); ``executor``: local processes or Ray (:mod:`needlesim.parallel`)."""
    out = Path(out_dir)
    names = list(bundled_scenarios()) if scenarios is None else list(scenarios)

    def figures_and_page(folder: Path) -> None:
        figure_dir = folder / "figures"
        figure_dir.mkdir()
        jobs = _jobs(names, engines, str(figure_dir), record)
        entries = map_jobs(_run_scenario, jobs, executor=executor, workers=workers,
                           on_done=progress_bar if progress else None)
        (folder / "README.md").write_text(build_page(entries, record), encoding="utf-8")

    summary = {"scenarios": names, "engines": list(engines)}
    written = write_result_dir(summary, out, json_name="report.json", write_files=figures_and_page)
    print(f"wrote {written / 'README.md'}")
    return written
