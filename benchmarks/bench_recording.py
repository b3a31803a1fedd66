"""Benchmark of needlesim.recording: what a Rerun recording costs in time and file size.

On both engines (``needlesim run ch6/scenario3 --engine ENGINE --record``): the engine's bench with
its default settings (the testbed: 40 segments, 10 ms steps; the model bench: 10 ms steps), a
140 mm insertion (about 2700 time steps), bare ``needlesim.run(..., engine=ENGINE)`` against the
same run with a :class:`NeedleRecorder` attached as the CLI makes it (plots every time step, the
3D scene at ``SIM_SCENE_RATE_HZ`` = 10 Hz of simulated time, every 125 x 500 ultrasound frame at
20 Hz) plus :func:`record_result_series`; the two are run alternately and their medians compared.
Budgets on the sim engine: at most 25 % slower, file under 50 MB (the model engine's run is
cheaper, so the recorder's fixed cost weighs more there; its file is as large).

Run: python benchmarks/bench_recording.py [repeats]   (default 5)
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import needlesim
from needlesim.recording import SIM_SCENE_RATE_HZ, NeedleRecorder, record_result_series

SIM_SCENARIO = "ch6/scenario3"
TIME_BUDGET = 0.25
SIZE_BUDGET_MB = 50.0


def recording_cost(engine: str, folder: Path, repeats: int) -> None:
    scenario = needlesim.load_scenario(SIM_SCENARIO)
    path = folder / f"{engine}.rrd"

    def bare():
        return needlesim.run(scenario, engine=engine)

    def recorded():
        with NeedleRecorder(path, scene_rate_hz=SIM_SCENE_RATE_HZ) as recorder:
            record_result_series(recorder, needlesim.run(scenario, engine=engine, recorder=recorder))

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
    print(f"{engine} engine {SIM_SCENARIO} ({scenario.insertion.depth_mm:g} mm, {steps} time steps, default bench), "
          f"3D at {SIM_SCENE_RATE_HZ:g} Hz, median of {repeats} alternate runs")
    budget = f"(budget {100 * TIME_BUDGET:.0f} %: {'ok' if overhead <= TIME_BUDGET else 'OVER'})" if engine == "sim" else ""
    print(f"  bare {bare_s:.3f} s   recorded {recorded_s:.3f} s   overhead {100 * overhead:+.1f} % {budget}")
    print(f"  file {size_mb:.1f} MB for the {scenario.insertion.depth_mm:g} mm insertion "
          f"(budget {SIZE_BUDGET_MB:g} MB: {'ok' if size_mb < SIZE_BUDGET_MB else 'OVER'})")


def main(repeats: int = 5) -> None:
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        for engine in ("model", "sim"):
            recording_cost(engine, folder, repeats)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
