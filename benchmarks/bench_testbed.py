"""Speed of the MuJoCo testbed: a full 140 mm insertion at 5 mm/s (28 s simulated), one core.

Prints, for 40 and 80 needle segments at the default time step, the median over repeats of the
wall time, physics steps per second and the real-time factor (simulated / wall time), and the share
of a step spent inside ``mujoco.mj_step`` (the rest is the per-step Python of the springs, tip force
and controllers). Run as ``python benchmarks/bench_testbed.py [repeats]``.
"""

from __future__ import annotations

import statistics
import sys
import time

import mujoco

from needlesim import load_scenario
from needlesim.scene import DEFAULT_TIMESTEP_S
from needlesim.testbed import Testbed


def insertion_seconds(n_segments: int) -> tuple[float, int, float]:
    """Wall time, steps and simulated time of one ch6/scenario1 insertion (guide in force mode)."""
    testbed = Testbed(load_scenario("ch6/scenario1"), n_segments=n_segments)
    start = time.perf_counter()
    record = testbed.run()
    return time.perf_counter() - start, len(record.time_s), testbed.time_s


def mj_step_seconds(n_segments: int, steps: int = 1000) -> float:
    """Median time of one bare ``mj_step`` of the same model mid-insertion."""
    testbed = Testbed(load_scenario("ch6/scenario1"), n_segments=n_segments)
    testbed.set_depth_command(70.0)
    testbed.step(2000)
    samples = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(steps // 5):
            mujoco.mj_step(testbed.model, testbed.data)
        samples.append((time.perf_counter() - start) / (steps // 5))
    return statistics.median(samples)


def main(repeats: int = 3) -> None:
    print(f"full 140 mm insertion at 5 mm/s, dt = {DEFAULT_TIMESTEP_S * 1e3:g} ms, median of {repeats}")
    for n in (40, 80):
        runs = [insertion_seconds(n) for _ in range(repeats)]
        wall = statistics.median(r[0] for r in runs)
        steps, simulated = runs[0][1], runs[0][2]
        bare = mj_step_seconds(n)
        print(f"  {n:3d} segments: wall {wall:6.2f} s  {steps / wall:7.0f} steps/s  "
              f"real-time factor {simulated / wall:5.1f}x  (mj_step {bare * 1e6:5.0f} us = "
              f"{100 * bare * steps / wall:3.0f} % of the step)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 3)
