"""Plan the open-loop steering of ``beyond/pubic-arch`` with the 3D planner (needlesim.models.planning_3d).

Run: ``PYTHONPATH=. python benchmarks/plan_pubic_arch.py [--sim]``. Prints the plan (as the scenario's
``[steering]`` keys), the planner's prediction, the unsteered runs, and with ``--sim`` the testbed's
result of the plan. The bundled scenario's steering is this script's output (seed 0, default budget).
"""

from __future__ import annotations

import argparse
import json
import time

from needlesim.models.planning_3d import Plan3D, evaluate_plan_3d, plan_steering_3d
from needlesim.runner import run
from needlesim.scenario import load_scenario

PLANNER_OPTIONS = dict(max_force_N=8.0, pre_roll=True, n_rotations=0, clearance_margin_mm=0.25,
                       penalty_weight=20.0, max_evaluations=400, polish_evaluations=60, seed=0)
"""The planner settings of the bundled plan."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sim", action="store_true", help="also run the plan on the testbed")
    parser.add_argument("--max-evaluations", type=int, default=PLANNER_OPTIONS["max_evaluations"])
    args = parser.parse_args()
    scenario = load_scenario("beyond/pubic-arch")
    start = time.perf_counter()
    plan = plan_steering_3d(scenario, **{**PLANNER_OPTIONS, "max_evaluations": args.max_evaluations})
    print(f"planned in {time.perf_counter() - start:.1f} s, {plan.evaluations} model runs")
    print(json.dumps(plan.steering_overrides()))
    print(f"model: target error {plan.target_error_mm:.3f} mm, min clearance {plan.min_clearance_mm:.3f} mm")
    for name, unsteered in (("no steering", Plan3D((), 0.0, 90.0, 0.0, 0.0)),
                            ("plan's roll, no guide force", Plan3D(plan.rotations, 0.0, 90.0, 0.0, 0.0))):
        error, clearance = evaluate_plan_3d(scenario, unsteered)
        print(f"model, {name}: target error {error:.3f} mm, min clearance {clearance:.3f} mm")
    if args.sim:
        metrics = run(plan.apply(scenario), engine="sim").metrics
        print(f"sim: target error {metrics['target_error_mm']:.3f} mm, "
              f"min clearance {metrics['min_obstacle_clearance_mm']:.3f} mm, peak force {metrics['peak_abs_force_N']:.2f} N")


if __name__ == "__main__":
    main()
