"""Speed of the MuJoCo testbed: a full 140 mm insertion at 5 mm/s (28 s simulated), one core.

For 40 and 80 needle segments at the default time step, with every sensor on (base F/T sensor with
its Butterworth filter and guide force sensor every step, 20 Hz ultrasound frames with the tracker),
prints the median over repeats of the wall time and the real-time factor (simulated / wall time),
the ultrasound share (time inside the frame code, probe stage + slice image + tracker, over the
run's wall time), the same run without the ultrasound, and the share of a step spent in
``mujoco.mj_step``. The issue's targets: at least 20x real time with all sensors on, the ultrasound
at most 10 % of it. Run as ``python benchmarks/bench_testbed.py [repeats]``.
"""

from __future__ import annotations

import statistics
import sys
import time

import mujoco

from needlesim import load_scenario
from needlesim.scene import DEFAULT_TIMESTEP_S
from needlesim.testbed import Testbed


def insertion(n_segments: int, ultrasound: bool = True) -> tuple[float, float, int, float]:
    """Wall time, time inside ultrasound frames, steps and simulated time of one ch6/scenario1
    insertion (guide in force mode)."""
    testbed = Testbed(load_scenario("ch6/scenario1"), n_segments=n_segments, ultrasound=ultrasound)
    testbed.reset(seed=0)
    in_frames = [0.0]
    if ultrasound:
        frame = testbed._chain._ultrasound_frame

        def timed(source) -> None:
            start = time.perf_counter()
            frame(source)
            in_frames[0] += time.perf_counter() - start

        testbed._chain._ultrasound_frame = timed
    start = time.perf_counter()
    record = testbed.run()
    return time.perf_counter() - start, in_frames[0], len(record.time_s), testbed.time_s


def mj_step_seconds(n_segments: int, steps: int = 1000) -> float:
    """Median time of one bare ``mj_step`` of the same model mid-insertion."""
    testbed = Testbed(load_scenario("ch6/scenario1"), n_segments=n_segments, ultrasound=False)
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
        runs = [insertion(n) for _ in range(repeats)]
        wall = statistics.median(r[0] for r in runs)
        share = statistics.median(r[1] / r[0] for r in runs)
        steps, simulated = runs[0][2], runs[0][3]
        quiet = statistics.median(insertion(n, ultrasound=False)[0] for _ in range(repeats))
        bare = mj_step_seconds(n)
        print(f"  {n:3d} segments, all sensors: wall {wall:5.2f} s  real-time factor {simulated / wall:5.1f}x  "
              f"ultrasound {100 * share:4.1f} % of the run  |  without ultrasound: {simulated / quiet:5.1f}x  |  "
              f"mj_step {bare * 1e6:4.0f} us = {100 * bare * steps / wall:3.0f} % of the run")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 3)
