"""The 3D bang-bang baseline (needlesim.controllers.bang_bang_3d) on ``beyond/target-3d``'s target, without
its open-loop steering, on both engines.

Run: ``PYTHONPATH=. python benchmarks/bang_bang_3d.py``. Prints the target error, the final tip and the
rotations for the default controller (the thesis's threshold, 1 mm) and for a 0.5 mm threshold.
"""

from __future__ import annotations

import time

from needlesim.controllers.bang_bang_3d import BangBang3D, run_bang_bang_3d
from needlesim.models.planning_3d import Plan3D, evaluate_plan_3d
from needlesim.scenario import load_scenario


def main() -> None:
    scenario = load_scenario("beyond/target-3d")
    error, _ = evaluate_plan_3d(scenario, Plan3D((), 0.0, 90.0, 0.0, 0.0))
    print(f"unsteered (model): target error {error:.3f} mm")
    for options in ({}, {"threshold_mm": 0.5}):
        for engine in ("model", "sim"):
            start = time.perf_counter()
            result = run_bang_bang_3d(scenario, BangBang3D(**options), engine=engine)
            x, y = result["tip_final_mm"]
            print(f"{options or 'default'} {engine}: target error {result['target_error_mm']:.3f} mm, tip ({x:.2f}, "
                  f"{y:.2f}) mm, {result['rotations']} rotations, {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
