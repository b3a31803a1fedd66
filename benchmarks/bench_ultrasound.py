"""Benchmark of needlesim.ultrasound: median time per frame for slicing, image synthesis, tracking.

Budget: 20 Hz x 28 s = 560 frames may cost at most 10 % of a ~1.5 s simulation, i.e. about
0.25 ms per frame for the whole image + tracking step.

Run: python benchmarks/bench_ultrasound.py
"""

import time

import numpy as np

from needlesim.conventions import MM
from needlesim.ultrasound import NeedleTracker, UltrasoundProbe, needle_cross_section_m

BUDGET_S = 0.1 * 1.5 / 560


def median_seconds(call, repeats):
    times = []
    for k in range(repeats):
        start = time.perf_counter()
        call(k)
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main():
    start = time.perf_counter()
    probe = UltrasoundProbe(seed=0)
    setup_s = time.perf_counter() - start
    z = np.linspace(0.0, 0.15, 101)  # 101-point centreline, 1.5 mm spacing, bent toward +y
    centreline = np.column_stack([0.2 * MM * np.sin(20 * z), 2.0 * MM * (z / 0.15) ** 2, z])
    section = needle_cross_section_m(centreline, 0.1)
    centre_mm = (section[0] / MM, section[1] / MM)
    image = probe.image(centre_mm, 0)
    tracker = NeedleTracker(probe.geometry, centre_mm)

    def full_step(k):
        frame, _ = probe.image_of_needle(centreline, 100.0 + 0.01 * (k % 100), k)
        tracker.update(frame)

    cases = {
        "needle_cross_section_m (101 points)": lambda k: needle_cross_section_m(centreline, 0.1),
        "UltrasoundProbe.image (128x128, needle)": lambda k: probe.image(centre_mm, k),
        "UltrasoundProbe.image (speckle only)": lambda k: probe.image(None, k),
        "NeedleTracker.update (63x63 ROI)": lambda k: tracker.update(image),
        "full step: image_of_needle + update": full_step,
    }
    print(f"probe construction (speckle tile + 64 stamps, once per seed): {setup_s * 1e3:.1f} ms")
    print(f"per-frame budget: {BUDGET_S * 1e6:.0f} us")
    for name, call in cases.items():
        call(0)  # warm-up
        median = median_seconds(call, 5000)
        print(f"{name:45s} median {median * 1e6:7.1f} us  ({median / BUDGET_S:5.1%} of budget)")


if __name__ == "__main__":
    main()
