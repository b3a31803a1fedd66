"""The default physics against the published experiments it was not identified on (validation).

Identification (benchmarks/identify_physics.py, written in each scenario file): the bevel force of
each template tissue on its unsteered insertion (Table 6.1 scenarios 1 and 5, as Section 6.3.1
does), the agar benches' stiffness and cutting offset on Table 3.1's unsteered deflections, Section
3.3.3's and Table 4.1's bicycle fits of the unrotated insertions. Everything below is validation: steered insertions, never fitted. Section 6.5's sensitivity study on
the default physics is checked through its own sweep file in tests/test_runner.py.
"""

import pytest

import needlesim

TABLE_6_2 = {  # |e| and sigma / sqrt(n) at 30 / 60 / 90 / 120 / 140 mm (model against experiment, six trials)
    1: [(0.19, 0.10), (0.33, 0.21), (0.51, 0.27), (0.70, 0.37), (0.83, 0.44)],
    2: [(0.87, 0.22), (1.00, 0.21), (0.92, 0.25), (1.26, 0.39), (1.29, 0.39)],
    3: [(0.25, 0.15), (0.55, 0.24), (0.65, 0.30), (0.86, 0.38), (1.22, 0.50)],
    4: [(0.38, 0.20), (0.41, 0.18), (0.89, 0.10), (1.24, 0.12), (1.48, 0.18)],
    5: [(0.11, 0.05), (0.11, 0.05), (0.35, 0.14), (0.29, 0.22), (0.46, 0.21)],
    6: [(0.15, 0.09), (0.36, 0.19), (0.43, 0.23), (1.11, 0.37), (1.98, 0.41)],
}
DEPTHS = ("30", "60", "90", "120", "140")


@pytest.mark.parametrize("scenario", sorted(TABLE_6_2))
def test_thesis_model_is_as_far_from_the_sim_as_from_the_phantom(scenario):
    """Table 6.2 envelope: the lockstep thesis model (its rule, its F_t) differs from the sim bench by
    at most |e| + 2 sigma / sqrt(n) of the thesis's model-against-experiment error at each depth."""
    result = needlesim.run(f"ch6/scenario{scenario}", "sim")
    errors = result.metrics["model_error_mm_at"]
    rows = {row["quantity"]: row for row in result.comparison}
    for depth, (mean, standard_error) in zip(DEPTHS, TABLE_6_2[scenario]):
        assert errors[depth] <= mean + 2 * standard_error, (depth, errors[depth])
        row = rows[f"model_error_mm_at.{depth}"]          # the file's [agreement] states the same envelope
        assert row["high"] == pytest.approx(mean + 2 * standard_error) and row["agrees"] is True
        assert row["role"] == ("calibration" if scenario in (1, 5) else "validation")


def test_chapter_7_plan_removes_most_of_the_deflection_on_the_sim():
    """Section 7.2 measured about 80 % less final tip deflection, tracking within about 2 mm."""
    metrics = needlesim.run("ch7/steering", "sim").metrics
    assert metrics["reduction_pct"] >= 70.0
    assert metrics["max_tracking_error_mm"] <= 3.0


@pytest.mark.parametrize("name", ["ch3/sec333-tissue1", "ch3/sec333-tissue2", "ch3/sec333-tissue3"])
def test_table_3_4_ranking_of_the_estimators_holds(name):
    """Table 3.4: on every Section 3.3.3 tissue Model 5 (tip load and a distributed load) estimates the
    tip best, then Model 4, then Model 3 (model engine; measured 0.43 / 0.93 / 1.77 mm on Tissue 1,
    the thesis 0.40 / 0.68 / 1.90)."""
    mae = needlesim.run(name, "model").metrics["estimate_mae_mm"]
    assert mae["model5"] < mae["model4"] < mae["model3"]


@pytest.mark.parametrize("name, published_mm", [("ch4/sec42-tissue1", 63.0), ("ch4/sec42-tissue2", 55.0)])
def test_chapter_4_rotation_reaches_the_target_on_the_sim(name, published_mm):
    """Section 4.2 on the sim: the bicycle fitted to the bench's own estimated unrotated tip (the stiffness and
    cutting offset were identified so that it matches Table 4.1) rotates within 8 mm of Table 4.1's depth, and
    the rotated insertion (validation, Table 4.2) ends within 2.5 mm of the target (measured 64 / 56 mm and
    2.46 / 1.43 mm; the thesis -1.54 / 0.83 mm: Tissue 1 falls 0.5 mm short of the 2 mm aimed at)."""
    metrics = needlesim.run(name, "sim").metrics
    assert abs(metrics["rotation_depth_mm"] - published_mm) <= 8.0
    assert abs(metrics["targeting_error_mm"]) <= 2.5
    assert metrics["prediction_mae_mm"]["after_rotation"] <= 1.13  # Table 4.2's largest
