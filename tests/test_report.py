"""The reproduction report: one Markdown page, published numbers beside ours, figures linked."""

import re

import pytest

from needlesim.report import build_page, render_notes, write_report


def test_page_lists_published_beside_ours_with_difference_role_and_agreement():
    entries = [("ch6/control2", "model", "control", "Section 6.4",
                [{"quantity": "rotations", "published": 4.0, "ours": 5.0, "difference": 1.0, "role": "validation",
                  "low": 4.0, "high": 4.0, "source": "Section 6.4", "agrees": False},
                 {"quantity": "tip_final_mm", "published": 1.0, "ours": 0.2, "difference": -0.8, "role": "validation",
                  "low": -1.0, "high": 1.0, "source": "", "agrees": True},
                 {"quantity": "model_error_mm_at.30", "published": 0.19, "ours": None, "difference": None,
                  "role": "calibration", "low": None, "high": 0.39, "source": "Table 6.2", "agrees": None}],
                "ch6-control2-model.png", "The counts match: {model:rotations:.0f} on the model engine, {sim:rotations} "
                "on the sim.", {"rotations": 5.0})]
    page = build_page(entries)
    assert "| `rotations` | validation | 4 | [4, 4] (Section 6.4) | 5 | 1 | **no** |" in page
    assert "| `tip_final_mm` | validation | 1 | [-1, 1] | 0.2 | -0.8 | yes |" in page
    assert "| `model_error_mm_at.30` | calibration | 0.19 | <= 0.39 (Table 6.2) | - | - | - |" in page
    assert "![ch6/control2 on the model engine](figures/ch6-control2-model.png)" in page
    # the summary counts validation numbers within their interval, not numbers produced
    assert "| [ch6/control2](#ch6control2) | control | Section 6.4 | 3 | 1 | 1 of 2 |" in page
    assert "Validation numbers within their interval: 1 of 2 on the model engine." in page
    # the note's numbers come from the runs shown, '-' for an engine not run
    assert "Where and why we differ: The counts match: 5 on the model engine, - on the sim." in page


def test_notes_quote_the_runs_and_a_stale_one_fails():
    metrics = {"x": {"model": {"tip_mm_at.140": -3.714, "area_mm2": 93.9}, "sim": {"tip_mm_at.140": -3.71}},
               "ch5/scenario1": {"model": {"area_mm2": 153.1}, "sim": {"tip_mm_at.140": -3.7}},
               "ch6/sensitivity": {"model": {"reduction_pct.force_N=-3.5, start_mm=10": 79.04}}}
    assert render_notes("x", "tip {model:tip_mm_at.140:.1f} / {sim:tip_mm_at.140} mm, {model:area_mm2:.0f} mm^2",
                        metrics) == "tip -3.7 / -3.71 mm, 94 mm^2"
    # another scenario's or sweep's run, by name
    assert render_notes("x", "{model@ch5/scenario1:area_mm2:.0f} / {model@ch6/sensitivity:reduction_pct.force_N=-3.5, "
                             "start_mm=10:.1f} / {sim@ch6/sensitivity:reduction_pct.force_N=-3.5, start_mm=10}",
                        metrics) == "153 / 79.0 / -"
    with pytest.raises(ValueError, match=r"^x: notes quote \{model@ch7/steering:reduction_pct\}, but the report "
                                         r"has no run of ch7/steering$"):
        render_notes("x", "{model@ch7/steering:reduction_pct}", metrics)
    with pytest.raises(ValueError, match=r"^ch5/scenario1: notes quote \{sim:area_mm2\}, but its sim run has no "
                                         r"metric 'area_mm2'$"):
        render_notes("ch5/scenario1", "area {sim:area_mm2}", metrics)
    with pytest.raises(ValueError, match=r"^x: notes quote \{model:area_mm2:d\}: "):
        render_notes("x", "{model:area_mm2:d}", metrics)


def test_every_bundled_note_renders_from_its_own_run():
    """Each placeholder of every bundled scenario's notes names a metric its run produces (the model
    engine's runs here; both engines run one procedure and produce the same metrics), and no brace
    in a note is anything but a placeholder (a mistyped one would be printed as it stands)."""
    import needlesim
    from needlesim.results import flatten
    from needlesim.scenario import bundled_scenarios, load_scenario
    from needlesim.sweep import is_sweep_file

    placeholder = re.compile(r"\{(model|sim):[^{}:]+(:[^{}]*)?\}")
    quoting = 0
    for name in bundled_scenarios():
        if is_sweep_file(name):
            continue
        notes = load_scenario(name).notes
        assert "{" not in placeholder.sub("", notes) and "}" not in placeholder.sub("", notes), name
        if not placeholder.search(notes):
            continue
        quoting += 1
        metrics = flatten(needlesim.run(name, engine="model").metrics)
        rendered = render_notes(name, notes, {name: {"model": metrics, "sim": metrics}})
        assert "{" not in rendered, name
    assert quoting >= 15


def test_report_runs_scenarios_and_sweeps_on_both_engines_into_one_page(tmp_path):
    sweep = tmp_path / "small.toml"   # two points of the duty-cycle sweep, 85 mm deep
    sweep.write_text('''name = "small"
base = "ch6/scenario1"
metric = "cut_path_curvature_per_mm"
[set]
"insertion.depth_mm" = 85.0
"steering.spin_period_mm" = 10.0
[grid]
"steering.duty_cycle" = [0.0, 0.5]
[baseline]
"steering.duty_cycle" = 0.0
[published.reduction_pct]
"duty_cycle=0.5" = 50.0
[agreement.reduction_pct]
"duty_cycle=0.5" = { role = "validation", low = 0.0, high = 100.0, source = "any reduction" }
''')
    out = write_report(tmp_path / "report", workers=2, progress=False, scenarios=["ch6/control4", str(sweep)])
    page = (out / "README.md").read_text()
    assert "## ch6/control4" in page and f"## {sweep}" in page
    assert (out / "figures" / "ch6-control4-model.png").is_file()
    assert (out / "figures" / "ch6-control4-sim.png").is_file()  # control has a sim runner
    assert "validation agreeing (sim)" in page and "| sim engine | difference | agrees |" in page
    row = next(line for line in page.splitlines() if line.startswith("| `reduction_pct.duty_cycle=0.5`"))
    assert row.count("yes") == 2, row   # the sweep ran on both engines


def test_report_can_record_each_run_beside_its_figure(tmp_path):
    from rerun.chunk import RrdReader

    out = write_report(tmp_path / "report", workers=1, progress=False, scenarios=["ch6/scenario1"],
                       engines=("model",), record=True)
    recording = out / "recordings" / "ch6-scenario1-model.rrd"
    assert recording.is_file() and RrdReader(recording).recordings()
    assert "recordings/ch6-scenario1-model.rrd" in (out / "README.md").read_text()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_the_readme_quotes_the_reports_highlights_as_the_report_last_wrote_them():
    """The highlights tables of the README and docs/reproduction.md are the committed report's
    (needlesim.report.HIGHLIGHTS, every number a placeholder of the runs): regenerate report/ and
    copy its table when either changes."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]

    def table(text):
        start = text.index("| thesis figure | published | needlesim: model engine; sim engine |")
        return text[start:text.index("\n\n", start)]

    generated = table((root / "report" / "README.md").read_text())
    for page in ("README.md", "docs/reproduction.md"):
        assert table((root / page).read_text()) == generated, page


def test_the_highlights_quote_runs_the_report_has():
    from needlesim.report import HIGHLIGHTS, highlights_table

    assert highlights_table({}) is None
    assert HIGHLIGHTS.count("{") >= 30


def test_report_on_ray_writes_the_local_page(tmp_path):
    """``needlesim report --executor ray``: the runs go to Ray workers (from the repository root they
    import the source tree) and come back as the local ones, figures and notes included."""
    ray = pytest.importorskip("ray", reason='ray is an optional extra (pip install ".[ray]"; CI installs it)')
    local = write_report(tmp_path / "local", workers=1, progress=False, scenarios=["ch5/scenario3"], engines=("model",))
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        remote = write_report(tmp_path / "remote", progress=False, scenarios=["ch5/scenario3"], engines=("model",),
                              executor="ray")
    finally:
        ray.shutdown()
    page = (remote / "README.md").read_text()
    assert page == (local / "README.md").read_text() and "area 94 mm^2 on the model engine" in page
    assert (remote / "figures" / "ch5-scenario3-model.png").is_file()
