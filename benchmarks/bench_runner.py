"""End-to-end timings of the model engine: one scenario run, and the Section 6.5 sweep.

Prints medians over repeats. The model engine is the energy-model bench stepped in time with the
full sensor chain (100 Hz F/T and guide sensors with the guide PID, 20 Hz ultrasound image and
tracker) and the lockstep models, the same procedure as the testbed's (issue 12), so a run costs
what 28 s of bench time cost there. Targets: a 140 mm insertion (28 s of bench time) at least 50x
faster than real time, under 0.56 s (measured 0.33 s, 85x); the Section 6.5 sweep (21 points +
baseline) end to end under 5 s on 2 cores (measured 4.1 s from the CLI, 2.9 s in-process). (The thesis's models run directly, without bench or sensors, as a library:
``benchmarks/bench_energy.py``, 7.7 ms for the same insertion.)
"""

from __future__ import annotations

import subprocess
import sys

import needlesim
from needlesim.sweep import load_sweep, run_sweep
from timing import median_seconds



def main() -> None:
    scenario = needlesim.load_scenario("ch6/scenario3")
    run_s = median_seconds(lambda: needlesim.run(scenario), 21)
    print(f"needlesim.run(ch6/scenario3), 140 mm (28 s)         median {run_s * 1e3:8.2f} ms   (target < 560 ms)")
    sweep = load_sweep("ch6/sensitivity")
    serial_s = median_seconds(lambda: run_sweep(sweep, workers=1), 5)
    parallel_s = median_seconds(lambda: run_sweep(sweep, workers=2), 5)
    print(f"ch6/sensitivity sweep in-process, 1 worker            median {serial_s:8.3f} s")
    print(f"ch6/sensitivity sweep in-process, 2 workers           median {parallel_s:8.3f} s   "
          f"(ratio to 1 worker {parallel_s / serial_s:.2f})")
    command = [sys.executable, "-m", "needlesim", "sweep", "ch6/sensitivity", "--engine", "model",
               "--out", "/tmp/needlesim-bench-sweep"]
    cli_s = median_seconds(lambda: subprocess.run(command, check=True, capture_output=True), 3)
    print(f"`needlesim sweep ch6/sensitivity` end to end (CLI)    median {cli_s:8.3f} s   (target < 5 s)")


if __name__ == "__main__":
    main()
