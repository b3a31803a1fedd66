"""Same-moment comparison of the testbed's speed under two MuJoCo releases (or any two interpreters).

Run: python benchmarks/ab_mujoco.py OTHER_PYTHON [run|step] [PAIRS]

``OTHER_PYTHON`` is another environment's interpreter with this project's dependencies but another
``mujoco`` (for example ``python -m venv /tmp/v401 && /tmp/v401/bin/pip install -c constraints.txt
--no-deps -e . mujoco==4.0.1 ...``). Two worker processes, this interpreter and ``OTHER_PYTHON``,
both importing ``needlesim`` from this checkout, run the same case in turn, alternating which goes
first; each pair gives one ratio (this one's rate over the other's: above 1, this interpreter's
MuJoCo is faster).

Cases (each worker warmed by one case first): ``run`` (default) a full ch6/scenario3 insertion on
the testbed with every sensor (F/T and guide sensors every step, 20 Hz ultrasound with tracking;
rate: simulated over wall time, the real-time factor); ``step`` 2000 bare ``mujoco.mj_step`` of the
same scene mid-insertion (rate: steps per second). ``PAIRS``: cases per side (default 5 for
``run``, 20 for ``step``).
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

from timing import Worker, alternate, serve

CASES = ("run", "step")
CHECKOUT = Path(__file__).resolve().parent.parent


def worker(case: str) -> None:
    """Answer each ``go`` with one timed case: ``amount seconds``."""
    import mujoco
    import numpy as np

    from needlesim import load_scenario
    from needlesim.testbed import Testbed

    scenario = load_scenario("ch6/scenario3")

    def insertion():
        testbed = Testbed(scenario, seed=0)
        start = time.perf_counter()
        testbed.run()
        return testbed.time_s, time.perf_counter() - start

    held = Testbed(scenario, seed=0, ultrasound=False)
    held.set_depth_command(70.0)
    held.step(2000)

    def steps(n: int = 2000):
        model, data = held.model, held.data
        saved = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(model, data, saved, mujoco.mjtState.mjSTATE_INTEGRATION)
        start = time.perf_counter()
        for _ in range(n):
            mujoco.mj_step(model, data)
        elapsed = time.perf_counter() - start
        mujoco.mj_setState(model, data, saved, mujoco.mjtState.mjSTATE_INTEGRATION)
        return n, elapsed

    timed = insertion if case == "run" else steps
    timed()
    print(f"ready mujoco {mujoco.__version__}", flush=True)
    serve(timed)


def main(argv: list[str]) -> None:
    if len(argv) == 2 and argv[0] == "--worker":
        worker(argv[1])
        return
    if not 1 <= len(argv) <= 3 or (len(argv) > 1 and argv[1] not in CASES):
        raise SystemExit(f"usage: python benchmarks/ab_mujoco.py OTHER_PYTHON [{'|'.join(CASES)}] [PAIRS]")
    other, case = argv[0], argv[1] if len(argv) > 1 else "run"
    pairs = int(argv[2]) if len(argv) > 2 else (5 if case == "run" else 20)
    if pairs < 1:
        raise SystemExit(f"PAIRS must be >= 1, got {pairs}")
    environment = dict(os.environ, PYTHONPATH=str(CHECKOUT))
    sides = {name: Worker([python, str(Path(__file__).resolve()), "--worker", case], env=environment)
             for name, python in (("this", sys.executable), ("other", other))}
    rates_this, rates_other, ratios = alternate(sides["this"], sides["other"], pairs)
    for side in sides.values():
        side.close()
    unit = "x real time" if case == "run" else "steps/s"
    for name, rates in (("this", rates_this), ("other", rates_other)):
        print(f"{name} ({sides[name].imported}, {case}): median {statistics.median(rates):.1f} {unit}, "
              f"best {max(rates):.1f}")
    print(f"speed ratio this / other: median {statistics.median(ratios):.3f} over {pairs} pairs")


if __name__ == "__main__":
    main(sys.argv[1:])
