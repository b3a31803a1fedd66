"""Duty-cycled spinning on the energy model: the cut path's curvature falls as ``1 - duty cycle``
(Minhas et al., IEEE EMBC 2007), the qualitative law of ``benchmarks/duty_cycle.py`` (which also
runs the MuJoCo testbed and explains the measure).

Bench: ``scenarios/beyond/duty-cycle.toml`` (ch6/scenario1, a dwell then one full turn every 10 mm
from the 5 mm pre-insertion, 135 mm deep, bevel toward +y in every dwell). Measure: ``2 c`` of the
least-squares quadratic ``y = a + b s + c s^2`` of the cut path's in-plane deflection over s = 25
to 125 mm below the surface (10 whole periods). Measured (energy model): 0.781 1/m at DC 0; over
that, 0.706 at DC 0.3, 0.503 at 0.5, 0.299 at 0.7 and -0.004 at 1 (the law: 0.7, 0.5, 0.3, 0);
largest deviation from the law over DC 0, 0.1, ..., 1: 0.010 (at DC 0.1). About 2 s.
"""

from __future__ import annotations

import numpy as np
import pytest

from needlesim.experiments.common import bench_model_3d, schedule_3d, step_depths
from needlesim.scenario import load_scenario

DUTY_CYCLES = (0.0, 0.3, 0.5, 0.7, 1.0)
WINDOW_MM = (25.0, 125.0)


def cut_path_curvature_per_m(duty_cycle: float) -> float:
    """The model engine's 3D insertion at ``duty_cycle`` (its loop, no guide force); the cut path's
    in-plane curvature over :data:`WINDOW_MM` [1/m] (module docstring)."""
    scenario = load_scenario("ch6/scenario1", {"steering.spin_period_mm": 10.0, "insertion.depth_mm": 135.0,
                                               "steering.duty_cycle": duty_cycle})
    depth, roll, fx, fy = schedule_3d(scenario, step_depths(scenario))
    model = bench_model_3d(scenario)
    for d, r, gx, gy in zip(depth, roll, fx, fy):
        model.step(d, (gx, gy), scenario.tissue.tip_force_N, r)
    path = model.tip_path
    inside = (path.depth_mm >= WINDOW_MM[0]) & (path.depth_mm <= WINDOW_MM[1])
    assert np.count_nonzero(inside) > 50
    return 2e3 * np.polyfit(path.depth_mm[inside], path.y_mm[inside], 2)[0]


@pytest.fixture(scope="module")
def curvatures():
    return {dc: cut_path_curvature_per_m(dc) for dc in DUTY_CYCLES}


def test_the_bevel_alone_steers(curvatures):
    """DC 0, no spin: the bevel's natural curvature on this bench, 0.781 1/m (radius 1.3 m)."""
    assert 0.5 < curvatures[0.0] < 1.1


def test_curvature_falls_as_one_minus_the_duty_cycle(curvatures):
    """Half the depth spinning halves the curvature (0.503); monotone decreasing; about zero under
    continuous spin (-0.004); every point within 0.03 of ``1 - DC`` (measured at most 0.006 here)."""
    ratio = {dc: k / curvatures[0.0] for dc, k in curvatures.items()}
    assert 0.45 < ratio[0.5] < 0.55
    values = [ratio[dc] for dc in DUTY_CYCLES]
    assert all(b < a for a, b in zip(values, values[1:])), values
    assert abs(ratio[1.0]) < 0.05
    for dc, value in ratio.items():
        assert abs(value - (1.0 - dc)) < 0.03, (dc, value)
