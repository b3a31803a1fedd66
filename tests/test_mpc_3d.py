"""The receding-horizon 3D MPC (needlesim.controllers.mpc_3d), on the model engine."""

from __future__ import annotations

import pytest

from needlesim.controllers.bang_bang_3d import _unsteered, run_bang_bang_3d
from needlesim.controllers.mpc_3d import MPC3D, run_mpc_3d
from needlesim.models.planning_3d import Plan3D, evaluate_plan_3d
from needlesim.scenario import load_scenario


def test_mpc_3d_beats_unsteered_and_bang_bang_on_the_model_engine():
    """``beyond/target-3d``'s target without its steering, a 5 mm control sample (cheap): within
    0.2 mm (measured 0.009 mm; 0.034 mm at the default 2 mm), against 6.01 mm unsteered and 0.67 mm for the
    bang-bang, with few rotations and the force within its limit."""
    scenario = load_scenario("beyond/target-3d")
    controller = MPC3D(_unsteered(scenario), sample_mm=5.0, max_force_N=4.0)
    result = run_mpc_3d(scenario, controller)
    unsteered = evaluate_plan_3d(scenario, Plan3D((), 0.0, 90.0, 0.0, 0.0))[0]
    bang_bang = run_bang_bang_3d(scenario)["target_error_mm"]
    assert result["target_error_mm"] < 0.2 < bang_bang < unsteered
    assert result["rotations"] <= 3
    assert 0.0 < result["peak_abs_force_N"] <= 4.0 + 1e-9
    assert abs(controller.bias_mm).max() < 0.15   # its model is the bench's energy model: the bias is the guide PID and stepping (0.08 mm)


def test_mpc_3d_keeps_clear_of_the_pubic_arch_on_the_model_engine():
    """``beyond/pubic-arch``'s target without its steering, a 5 mm control sample (cheap): the
    obstacle cost sees the transient shapes while the tip passes the bone, so the needle stays
    outside the 1 mm margin all the way (measured +0.58 mm; +0.52 mm at the default 2 mm; on the
    previous tip_heading physics a final-shape-only cost gave -0.32 mm) and still meets the target
    within 0.05 mm (measured 0.008 mm)."""
    scenario = load_scenario("beyond/pubic-arch")
    result = run_mpc_3d(scenario, MPC3D(_unsteered(scenario), sample_mm=5.0))
    assert result["min_obstacle_clearance_mm"] > 0.0
    assert result["target_error_mm"] < 0.05
    assert result["rotations"] <= 3
    assert result["peak_abs_force_N"] <= 8.0 + 1e-9


def test_mpc_3d_rejects_invalid_arguments():
    scenario = load_scenario("beyond/target-3d")
    for options in ({"sample_mm": 0.0}, {"n_angles": 0}, {"max_rotations": -1}, {"force_weight": -1.0},
                    {"max_force_N": -1.0}):
        with pytest.raises(ValueError):
            MPC3D(scenario, **options)
    controller = MPC3D(scenario)
    with pytest.raises(ValueError, match="target_mm"):
        controller.reset((1.0, 2.0))
    with pytest.raises(ValueError, match="engine"):
        run_mpc_3d(scenario, controller, engine="nope")
