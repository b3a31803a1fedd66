"""The reproduction report: one Markdown page, published numbers beside ours, figures linked."""

from needlesim.report import build_page, write_report


def test_page_lists_published_beside_ours_with_difference():
    entries = [("ch6/control2", "model", "control", "Section 6.4",
                [{"quantity": "rotations", "published": 4.0, "ours": 5.0, "difference": 1.0},
                 {"quantity": "model_error_mm_at.30", "published": 0.19, "ours": None, "difference": None}],
                "ch6-control2-model.png", "The counts match.")]
    page = build_page(entries)
    assert "| `rotations` | 4 | 5 | 1 |" in page
    assert "| `model_error_mm_at.30` | 0.19 | - | - |" in page
    assert "![ch6/control2 on the model engine](figures/ch6-control2-model.png)" in page
    assert "| [ch6/control2](#ch6control2) | control | Section 6.4 | 2 | 1 |" in page
    assert "Where and why we differ: The counts match." in page


def test_report_runs_scenarios_and_sweeps_into_one_page(tmp_path):
    out = write_report(tmp_path / "report", workers=2, progress=False,
                       scenarios=["ch6/control4", "ch6/sensitivity"])
    page = (out / "README.md").read_text()
    assert "## ch6/control4" in page and "## ch6/sensitivity" in page
    assert "`reduction_pct.force_N=-3.5, start_mm=10`" in page
    assert (out / "figures" / "ch6-control4-model.png").is_file()
    assert (out / "figures" / "ch6-control4-sim.png").is_file()  # control has a sim runner
    assert "reproduced (sim)" in page and "| sim engine | difference |" in page


def test_report_can_record_each_run_beside_its_figure(tmp_path):
    from rerun.chunk import RrdReader

    out = write_report(tmp_path / "report", workers=1, progress=False, scenarios=["ch6/scenario1"],
                       engines=("model",), record=True)
    recording = out / "recordings" / "ch6-scenario1-model.rrd"
    assert recording.is_file() and RrdReader(recording).recordings()
    assert "recordings/ch6-scenario1-model.rrd" in (out / "README.md").read_text()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
