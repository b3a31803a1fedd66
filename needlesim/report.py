"""``needlesim report``: run every bundled scenario and write one Markdown page with figures.

For every thesis table and figure a bundled scenario or sweep reproduces, the page lists the
published numbers beside ours on both engines, with the difference, each number's role
(calibration or validation) and whether ours lies within its stated interval
(:mod:`needlesim.agreement`), and links each run's figure; the summary counts agreements.
Scenarios run in parallel processes with a progress bar; the page is written atomically (into a
temporary folder renamed into place), so an interrupted report never looks complete.

A scenario's ``notes`` ("where and why we differ") and the page's :data:`HIGHLIGHTS` quote results
through placeholders that the page fills from the runs it shows, so neither can go stale:
``{ENGINE:METRIC}``, ``{ENGINE:METRIC:FORMAT}`` or ``{ENGINE@SCENARIO:METRIC:FORMAT}``, ``ENGINE``
``model`` or ``sim``, ``SCENARIO`` another scenario or sweep of the report (default: the note's
own), ``METRIC`` a flattened metric key of that run (``model_error_mm_at.140``; a sweep's: its
comparison quantities, ``reduction_pct.force_N=-3.5, start_mm=10``), ``FORMAT`` a Python format
spec (default ``.3g``); an engine the report did not run shows ``-``, a metric its run does not
produce fails the report (:func:`render_notes`). The README quotes the highlights table as the
report last wrote it (tests/test_report.py checks the two copies agree).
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

_PLACEHOLDER = re.compile(r"\{(model|sim)(?:@([^{}:@]+))?:([^{}:]+)(?::([^{}]*))?\}")

HIGHLIGHTS = """\
| thesis figure | published | needlesim: model engine; sim engine |
|---|---|---|
| Table 6.2: thesis model against the bench, scenario 3 at 30 / 140 mm | 0.25 / 1.22 mm (against the phantom) | {model@ch6/scenario3:model_error_mm_at.30:.2f} / {model@ch6/scenario3:model_error_mm_at.140:.2f} mm; {sim@ch6/scenario3:model_error_mm_at.30:.2f} / {sim@ch6/scenario3:model_error_mm_at.140:.2f} mm |
| Section 7.2: final deflection removed by the planned guide force | about 80 % | {model@ch7/steering:reduction_pct:.1f}; {sim@ch7/steering:reduction_pct:.1f} % |
| Section 7.2: tracking error of that plan | about 2 mm | {model@ch7/steering:max_tracking_error_mm:.2f}; {sim@ch7/steering:max_tracking_error_mm:.2f} mm |
| Fig. 6.7b: tip reduction, -3.5 N held from 10 mm | about 90 % | {model@ch6/sensitivity:reduction_pct.force_N=-3.5, start_mm=10:.1f}; {sim@ch6/sensitivity:reduction_pct.force_N=-3.5, start_mm=10:.1f} % |
| Fig. 6.7b: tip reduction, -1.5 N held from 10 mm | about 40 % | {model@ch6/sensitivity:reduction_pct.force_N=-1.5, start_mm=10:.1f}; {sim@ch6/sensitivity:reduction_pct.force_N=-1.5, start_mm=10:.1f} % |
| Section 6.4: rotations, rotation only / both inputs (the thesis's physics, as the thesis ran it) | 4 / 3 | {model@ch6/control2:rotations:.0f} / {model@ch6/control4:rotations:.0f}; {sim@ch6/control2:rotations:.0f} / {sim@ch6/control4:rotations:.0f} |
| Table 3.1: mean tip at 60 / 120 mm, Tissue 1, 20 mm/s (calibration) | 10.9 / 28.4 mm | {model@ch3/sec322-tissue1-20mm_s:tip_mm_at.60:.1f} / {model@ch3/sec322-tissue1-20mm_s:tip_mm_at.120:.1f}; {sim@ch3/sec322-tissue1-20mm_s:tip_mm_at.60:.1f} / {sim@ch3/sec322-tissue1-20mm_s:tip_mm_at.120:.1f} mm |
| Table 3.4: tip MAE of Models 3 / 4 / 5, Tissue 1 | 1.90 / 0.68 / 0.40 mm | {model@ch3/sec333-tissue1:estimate_mae_mm.model3:.2f} / {model@ch3/sec333-tissue1:estimate_mae_mm.model4:.2f} / {model@ch3/sec333-tissue1:estimate_mae_mm.model5:.2f}; {sim@ch3/sec333-tissue1:estimate_mae_mm.model3:.2f} / {sim@ch3/sec333-tissue1:estimate_mae_mm.model4:.2f} / {sim@ch3/sec333-tissue1:estimate_mae_mm.model5:.2f} mm |
| Table 4.1: rotation depth from the fitted bicycle, tissue 1 / 2 (calibration) | 63 / 55 mm | {model@ch4/sec42-tissue1:rotation_depth_mm:.0f} / {model@ch4/sec42-tissue2:rotation_depth_mm:.0f}; {sim@ch4/sec42-tissue1:rotation_depth_mm:.0f} / {sim@ch4/sec42-tissue2:rotation_depth_mm:.0f} mm |
| Table 4.2: targeting error after that rotation, tissue 1 / 2 | -1.54 / 0.83 mm (absolute mean 1.19) | {model@ch4/sec42-tissue1:targeting_error_mm:.2f} / {model@ch4/sec42-tissue2:targeting_error_mm:.2f}; {sim@ch4/sec42-tissue1:targeting_error_mm:.2f} / {sim@ch4/sec42-tissue2:targeting_error_mm:.2f} mm |
| Table 4.2: bicycle prediction MAE after the rotation, tissue 1 / 2 | at most 1.13 / 1.01 mm | {model@ch4/sec42-tissue1:prediction_mae_mm.after_rotation:.2f} / {model@ch4/sec42-tissue2:prediction_mae_mm.after_rotation:.2f}; {sim@ch4/sec42-tissue1:prediction_mae_mm.after_rotation:.2f} / {sim@ch4/sec42-tissue2:prediction_mae_mm.after_rotation:.2f} mm |
| Table 8.1: K identified at 20 / 30 / 40 mm, the thesis's shape fit | 16.5 / 14.0 / 13.9 kPa | {model@ch8/identification-20mm:stiffness_kPa_by_shape_model.thesis:.1f} / {model@ch8/identification-30mm:stiffness_kPa_by_shape_model.thesis:.1f} / {model@ch8/identification-40mm:stiffness_kPa_by_shape_model.thesis:.1f}; {sim@ch8/identification-20mm:stiffness_kPa_by_shape_model.thesis:.1f} / {sim@ch8/identification-30mm:stiffness_kPa_by_shape_model.thesis:.1f} / {sim@ch8/identification-40mm:stiffness_kPa_by_shape_model.thesis:.1f} kPa |
| Table 8.2: predicted tip at 140 mm, d_s = 50 / 70 mm (measured 10.56) | 9.73 / 10.36 mm | {model@ch8/prediction-50mm:predicted_tip_mm_at.140:.2f} / {model@ch8/prediction-70mm:predicted_tip_mm_at.140:.2f}; {sim@ch8/prediction-50mm:predicted_tip_mm_at.140:.2f} / {sim@ch8/prediction-70mm:predicted_tip_mm_at.140:.2f} mm |
"""
"""The page's highlights (validation unless said), each number a placeholder of the runs
(module docstring); shown when the report ran every scenario they quote."""


def render_notes(name: str, notes: str, metrics: dict[str, dict[str, dict]]) -> str:
    """``notes`` with each placeholder (module docstring) replaced by its run's value; ``metrics``:
    ``{scenario: {engine: flattened metrics}}`` of the runs shown, ``name`` the scenario a
    placeholder without ``@SCENARIO`` means. ValueError naming ``name`` and the placeholder where a
    run lacks the metric, the scenario is not in the report, or the format does not apply."""
    def value(match: re.Match) -> str:
        engine, scenario, key, spec = match.group(1), match.group(2) or name, match.group(3), match.group(4)
        if scenario not in metrics:
            raise ValueError(f"{name}: notes quote {match.group(0)}, but the report has no run of {scenario}")
        runs = metrics[scenario]
        if engine not in runs:
            return "-"
        if key not in runs[engine]:
            raise ValueError(f"{name}: notes quote {match.group(0)}, but its {engine} run has no metric {key!r}")
        try:
            return format(runs[engine][key], spec or ".3g")
        except (TypeError, ValueError) as error:
            raise ValueError(f"{name}: notes quote {match.group(0)}: {error}") from None

    return _PLACEHOLDER.sub(value, notes)


def highlights_table(metrics: dict[str, dict[str, dict]]) -> str | None:
    """:data:`HIGHLIGHTS` filled from ``metrics`` (as :func:`render_notes`'s), None when the report
    lacks a scenario it quotes."""
    quoted = {match.group(2) for match in _PLACEHOLDER.finditer(HIGHLIGHTS)}
    if not quoted <= set(metrics):
        return None
    return render_notes("highlights", HIGHLIGHTS, metrics)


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
        ours = {row["quantity"]: row["ours"] for row in result.comparison if row.get("ours") is not None}
        return name, engine, "sweep", result.sweep.reference, result.comparison, None, "", ours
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
    metrics = {name: item["metrics"] for name, item in by_name.items()}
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
    highlights = highlights_table(metrics)
    if highlights is not None:
        lines += ["", "## Highlights", "", "Validation unless said; every number is the runs' below.", "",
                  highlights.rstrip("\n")]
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
            lines += ["", f"Where and why we differ: {render_notes(name, item['notes'], metrics)}"]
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
