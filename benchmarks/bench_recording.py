"""Benchmark of needlesim.recording: what a Rerun recording costs in time and file size.

1. Model engine (``needlesim run SCENARIO --record``): median wall time of the run and of
   ``record_run`` (file sink, plots, replay of the ground truth for the per-step 3D shapes), their
   ratio, and the file size.
2. Sim engine (``needlesim run ch6/scenario3 --engine sim --record``): the MuJoCo testbed with its
   default settings (40 segments, 10 ms steps), a 140 mm insertion (2718 physics steps), bare
   ``needlesim.run(..., engine="sim")`` against the same run with a :class:`NeedleRecorder` attached
   as the CLI makes it (plots every physics step, the 3D scene at ``SIM_SCENE_RATE_HZ`` = 10 Hz of
   simulated time, every 125 x 500 ultrasound frame at 20 Hz) plus :func:`record_result_series`;
   the two are run alternately and their medians compared. Budgets: at most 25 % slower, file
   under 50 MB.

Run: python benchmarks/bench_recording.py [repeats]   (default 5)
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from timing import median_seconds

import needlesim
from needlesim.recording import SIM_SCENE_RATE_HZ, NeedleRecorder, record_result_series, record_run

SIM_SCENARIO = "ch6/scenario3"
TIME_BUDGET = 0.25
SIZE_BUDGET_MB = 50.0


def model_engine(folder: Path) -> None:
    print("model engine: run vs record_run (median of 5)")
    for name in ("ch6/scenario3", "ch6/control1", "ch3/sec333-tissue1"):
        scenario = needlesim.load_scenario(name)
        result = needlesim.run(scenario)
        path = folder / f"{name.replace('/', '-')}.rrd"
        run_s = median_seconds(lambda s=scenario: needlesim.run(s), 5)
        record_s = median_seconds(lambda r=result, s=scenario, p=path: record_run(r, s, p), 5)
        info = record_run(result, scenario, path)
        print(f"  {name:<22} run {1e3 * run_s:7.1f} ms  record {1e3 * record_s:6.1f} ms  "
              f"ratio {record_s / run_s:5.2f}  frames {info['frames']:4d}  file {os.path.getsize(path) / 1e6:5.2f} MB")


def sim_engine(folder: Path, repeats: int) -> None:
    scenario = needlesim.load_scenario(SIM_SCENARIO)
    path = folder / "sim.rrd"

    def bare():
        return needlesim.run(scenario, engine="sim")

    def recorded():
        with NeedleRecorder(path, scene_rate_hz=SIM_SCENE_RATE_HZ) as recorder:
            record_result_series(recorder, needlesim.run(scenario, engine="sim", recorder=recorder))

    recorded()  # imports rerun, warms the caches
    times = {"bare": [], "recorded": []}
    for _ in range(repeats):
        for name, call in (("bare", bare), ("recorded", recorded)):
            start = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - start)
    bare_s, recorded_s = (statistics.median(times[k]) for k in ("bare", "recorded"))
    steps = bare().metrics["physics_steps"]
    overhead = recorded_s / bare_s - 1.0
    size_mb = os.path.getsize(path) / 1e6
    print(f"sim engine {SIM_SCENARIO} ({scenario.insertion.depth_mm:g} mm, {steps} physics steps, default testbed), "
          f"3D at {SIM_SCENE_RATE_HZ:g} Hz, median of {repeats} alternate runs")
    print(f"  bare {bare_s:.3f} s   recorded {recorded_s:.3f} s   overhead {100 * overhead:+.1f} % "
          f"(budget {100 * TIME_BUDGET:.0f} %: {'ok' if overhead <= TIME_BUDGET else 'OVER'})")
    print(f"  file {size_mb:.1f} MB for the {scenario.insertion.depth_mm:g} mm insertion "
          f"(budget {SIZE_BUDGET_MB:g} MB: {'ok' if size_mb < SIZE_BUDGET_MB else 'OVER'})")


def main(repeats: int = 5) -> None:
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        model_engine(folder)
        sim_engine(folder, repeats)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
