"""Benchmark of needlesim.recording: what a Rerun recording costs in time and file size.

1. Model engine (``needlesim run SCENARIO --record``): median wall time of the run and of
   ``record_run`` (file sink, plots, replay of the ground truth for the per-step 3D shapes), their
   ratio, and the file size.
2. Simulation-like stream (what the MuJoCo testbed will send): a 140 mm insertion at 5 mm/s
   (28 s simulated) sampled at 1 kHz; every sample logs 9 plot values and calls ``log_frame``
   (101-point needle, 2 model shapes; written at 20 Hz); ultrasound 128 x 128 images at 20 Hz.
   Budget: at most 25 % of the simulation's own time. The testbed's cost is not known yet; the
   figure printed is against the ~1.5 s per 140 mm run that bench_ultrasound.py assumes.
   Budget for size: under 50 MB.

Run: python benchmarks/bench_recording.py
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from timing import median_seconds

import needlesim
from needlesim.recording import NeedleRecorder, record_run
from needlesim.ultrasound import UltrasoundProbe

SIM_RATE_HZ = 1000.0
SPEED_MM_S = 5.0
DEPTH_MM = 140.0
ASSUMED_SIM_S = 1.5
"""Wall time of one simulated 140 mm insertion assumed by bench_ultrasound.py (testbed not built yet)."""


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


def stream_inputs():
    """Synthetic needle shapes and ultrasound images, made before the timed loop."""
    z = np.linspace(0.0, 176.0, 101)
    shapes = [np.column_stack([np.zeros_like(z), 1e-3 * k * (z / 176.0) ** 2, z]) for k in range(200)]
    probe = UltrasoundProbe(seed=0)
    return shapes, [probe.image((0.0, 0.01 * k), k) for k in range(20)]


def simulation_stream(path: Path, shapes, images) -> None:
    samples = int(DEPTH_MM / SPEED_MM_S * SIM_RATE_HZ)
    every_us = int(SIM_RATE_HZ / 20.0)
    with NeedleRecorder(path, scene_rate_hz=20.0) as recorder:
        recorder.log_scene(tissue_z_mm=(36.0, 196.0), layer_starts_mm=[0.0, 40.0], template_z_mm=0.0)
        for k in range(samples):
            t = k / SIM_RATE_HZ
            d = SPEED_MM_S * t
            needle = shapes[k % 200]
            tip = needle[-1, 1]
            recorder.log_scalars(t, d, {"tip_mm/truth": tip, "tip_mm/model5": tip + 0.1, "tip_mm/energy": tip - 0.1,
                                        "tip_error_mm/model5": 0.1, "tip_error_mm/energy": -0.1,
                                        "lateral_force_N/commanded": -2.5, "lateral_force_N/measured": -2.49,
                                        "base_force_N/measured": 0.1, "bevel_sign/commanded": 1.0})
            recorder.log_frame(t, d, needle, guide_mm=(0.0, 0.0, 27.0), lateral_force_N=-2.5, bevel_sign=1.0,
                               probe_z_mm=35.0 + d, model_shapes_mm={"model5": needle, "energy": needle})
            if k % every_us == 0:
                recorder.log_ultrasound(t, images[(k // every_us) % 20], (0.0, tip), (0.0, tip), depth_mm=d)


def main() -> None:
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        model_engine(folder)
        path = folder / "stream.rrd"
        samples = int(DEPTH_MM / SPEED_MM_S * SIM_RATE_HZ)
        shapes, images = stream_inputs()
        stream_s = median_seconds(lambda: simulation_stream(path, shapes, images), 3)
        size_mb = os.path.getsize(path) / 1e6
        print(f"simulation-like stream: {samples} samples at {SIM_RATE_HZ:g} Hz ({DEPTH_MM:g} mm at "
              f"{SPEED_MM_S:g} mm/s), 3D at 20 Hz, ultrasound 128x128 at 20 Hz (median of 3)")
        print(f"  recorder time {stream_s:.3f} s = {1e6 * stream_s / samples:.1f} us per sample; "
              f"{100 * stream_s / ASSUMED_SIM_S:.0f} % of an assumed {ASSUMED_SIM_S:g} s simulation (budget 25 %)")
        print(f"  file {size_mb:.1f} MB (budget 50 MB)")


if __name__ == "__main__":
    main()
