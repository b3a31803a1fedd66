"""The receding-horizon 3D MPC (needlesim.controllers.mpc_3d) on ``beyond/target-3d``'s and
``beyond/pubic-arch``'s targets without their open-loop steering, on both engines.

Run: ``PYTHONPATH=. python benchmarks/mpc_3d.py``. Prints the target error, the rotations, the peak
guide force and (pubic arch) the minimum obstacle clearance of the default controller.

Measured (shared CPU; the obstacle cost sees the transient shapes, the force line search):

    beyond/target-3d model: target error 0.034 mm, 0 rotations, peak force 2.12 N, 5.1 s
    beyond/target-3d sim: target error 0.032 mm, 0 rotations, peak force 2.09 N, 5.5 s
    beyond/pubic-arch model: target error 0.040 mm, 0 rotations, peak force 2.49 N, min clearance 0.52 mm, 6.4 s
    beyond/pubic-arch sim: target error 0.036 mm, 0 rotations, peak force 2.45 N, min clearance 0.53 mm, 8.7 s
"""

from __future__ import annotations

import time

from needlesim.controllers.mpc_3d import run_mpc_3d
from needlesim.scenario import load_scenario


def main() -> None:
    for name in ("beyond/target-3d", "beyond/pubic-arch"):
        scenario = load_scenario(name)
        for engine in ("model", "sim"):
            start = time.perf_counter()
            result = run_mpc_3d(scenario, engine=engine)
            clearance = result.get("min_obstacle_clearance_mm")
            extra = "" if clearance is None else f", min clearance {clearance:.2f} mm"
            print(f"{name} {engine}: target error {result['target_error_mm']:.3f} mm, {result['rotations']} rotations, "
                  f"peak force {result['peak_abs_force_N']:.2f} N{extra}, {time.perf_counter() - start:.1f} s", flush=True)


if __name__ == "__main__":
    main()
