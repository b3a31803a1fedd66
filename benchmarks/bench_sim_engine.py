"""Cost of the sim engine: ``needlesim.run(SCENARIO, engine="sim")`` against the bare testbed.

For each scenario, the median wall time of a full sim-engine run (testbed, sensor chain every
physics step, lockstep models every model step) and of the bare ``Testbed.run()`` of the same
insertion, and their ratio (the overhead of the sampling loop, sensors and models). Default testbed
settings (40 segments, 10 ms). Run as ``python benchmarks/bench_sim_engine.py [repeats]``.
"""

from __future__ import annotations

import sys

from timing import median_seconds

import needlesim
from needlesim import load_scenario
from needlesim.testbed import Testbed

SCENARIOS = ("ch6/scenario1", "ch6/scenario3", "ch3/sec333-tissue1", "ch6/control4", "ch7/steering",
             "ch8/identification-30mm", "ch8/prediction-50mm")
"""The bare run is the scenario's own open-loop insertion (for control and planned steering the
unsteered needle, for Chapter 8 without the hold and scan), so the ratio includes their extra work:
planned steering inserts twice (steered and unsteered), Chapter 8 runs 80 segments."""


def bare_run(name: str) -> None:
    Testbed(load_scenario(name)).run()


def main(repeats: int = 3) -> None:
    print(f"sim engine vs bare Testbed.run(), median of {repeats}")
    for name in SCENARIOS:
        full = median_seconds(lambda: needlesim.run(name, engine="sim"), repeats)
        bare = median_seconds(lambda: bare_run(name), repeats)
        print(f"  {name:22s} sim engine {full:6.2f} s   bare testbed {bare:6.2f} s   ratio {full / bare:4.2f}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 3)
