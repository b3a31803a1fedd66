"""The reproduction report: one Markdown page, published numbers beside ours, figures linked."""

from needlesim.report import build_page, write_report


def test_page_lists_published_beside_ours_with_difference_role_and_agreement():
    entries = [("ch6/control2", "model", "control", "Section 6.4",
                [{"quantity": "rotations", "published": 4.0, "ours": 5.0, "difference": 1.0, "role": "validation",
                  "low": 4.0, "high": 4.0, "source": "Section 6.4", "agrees": False},
                 {"quantity": "tip_final_mm", "published": 1.0, "ours": 0.2, "difference": -0.8, "role": "validation",
                  "low": -1.0, "high": 1.0, "source": "", "agrees": True},
                 {"quantity": "model_error_mm_at.30", "published": 0.19, "ours": None, "difference": None,
                  "role": "calibration", "low": None, "high": 0.39, "source": "Table 6.2", "agrees": None}],
                "ch6-control2-model.png", "The counts match.")]
    page = build_page(entries)
    assert "| `rotations` | validation | 4 | [4, 4] (Section 6.4) | 5 | 1 | **no** |" in page
    assert "| `tip_final_mm` | validation | 1 | [-1, 1] | 0.2 | -0.8 | yes |" in page
    assert "| `model_error_mm_at.30` | calibration | 0.19 | <= 0.39 (Table 6.2) | - | - | - |" in page
    assert "![ch6/control2 on the model engine](figures/ch6-control2-model.png)" in page
    # the summary counts validation numbers within their interval, not numbers produced
    assert "| [ch6/control2](#ch6control2) | control | Section 6.4 | 3 | 1 | 1 of 2 |" in page
    assert "Validation numbers within their interval: 1 of 2 on the model engine." in page
    assert "Where and why we differ: The counts match." in page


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
