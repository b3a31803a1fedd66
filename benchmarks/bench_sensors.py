"""Benchmark of needlesim.sensors (thesis Sections 2.1, 2.2): median per-sample costs.

Compares the streaming filter's per-sample path (pure-Python biquad recursion) with calling
scipy.signal.sosfilt once per sample, and with the block path on a 28000-sample block; and the
sensors' per-sample paths, the F/T sensor's also with a true load that stays exactly zero (the
template's chuck, whose filter stays at rest: the noise only, filtered in blocks; about 1 us against
about 4 us with a load, on the development host).

Run: python benchmarks/bench_sensors.py
"""

import time

import numpy as np
from scipy import signal

from needlesim.sensors import ForceTorqueSensor, GuideForceSensor, StreamingButterworth

BLOCK = 28_000  # samples: e.g. 28 s of insertion at 1 kHz
CALLS = 1_000  # per-sample calls per timed batch
REPEATS = 31


def median_seconds_per_sample(run_batch, samples_per_batch, repeats=REPEATS):
    """Median over ``repeats`` batches of (batch wall time / samples in the batch)."""
    run_batch()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run_batch()
        times.append((time.perf_counter() - start) / samples_per_batch)
    return float(np.median(times))


def main():
    rng = np.random.default_rng(0)
    scalars = rng.standard_normal(CALLS).tolist()
    rows4 = list(rng.standard_normal((CALLS, 4)))
    lists4 = [row.tolist() for row in rows4]
    block1 = rng.standard_normal(BLOCK)
    block4 = rng.standard_normal((BLOCK, 4))
    forces = list(rng.normal(0.0, 0.5, (CALLS, 2)))
    moments = list(rng.normal(0.0, 0.02, (CALLS, 2)))

    f1, f4 = StreamingButterworth(), StreamingButterworth(channels=4)
    sos = f1.sos
    zi1 = np.zeros((sos.shape[0], 2))
    zi4 = np.zeros((sos.shape[0], 2, 4))

    def sosfilt_per_sample_1():
        nonlocal zi1
        for v in scalars:
            y, zi1 = signal.sosfilt(sos, [v], zi=zi1)

    def sosfilt_per_sample_4():
        nonlocal zi4
        for row in rows4:
            y, zi4 = signal.sosfilt(sos, row[None, :], axis=0, zi=zi4)

    ft = ForceTorqueSensor(seed=1)
    ft_block = ForceTorqueSensor(seed=1)
    ft_unloaded = ForceTorqueSensor(seed=1)  # the template's chuck: its filter stays at rest
    force_lists, moment_lists = [F.tolist() for F in forces], [M.tolist() for M in moments]
    guide = GuideForceSensor(seed=2)
    guide_filtered = GuideForceSensor(filter="thesis", seed=2)
    block_F, block_M = rng.normal(0.0, 0.5, (BLOCK, 2)), rng.normal(0.0, 0.02, (BLOCK, 2))

    cases = [
        ("update, 1 channel (float in, float out)",
         lambda: [f1.update(v) for v in scalars], CALLS),
        ("sosfilt per sample with zi, 1 channel",
         sosfilt_per_sample_1, CALLS),
        ("process, 1 channel, 28000-sample block",
         lambda: f1.process(block1), BLOCK),
        ("update, 4 channels (ndarray row in)",
         lambda: [f4.update(r) for r in rows4], CALLS),
        ("update, 4 channels (list in)",
         lambda: [f4.update(r) for r in lists4], CALLS),
        ("sosfilt per sample with zi, 4 channels",
         sosfilt_per_sample_4, CALLS),
        ("process, 4 channels, 28000-sample block",
         lambda: f4.process(block4), BLOCK),
        ("ForceTorqueSensor.measure, per sample (noise + filter)",
         lambda: [ft.measure(F, M) for F, M in zip(forces, moments)], CALLS),
        ("ForceTorqueSensor.measure_sample, per sample (floats)",
         lambda: [ft.measure_sample(*F, *M) for F, M in zip(force_lists, moment_lists)], CALLS),
        ("ForceTorqueSensor.measure_sample, zero load (noise only)",
         lambda: [ft_unloaded.measure_sample(0.0, 0.0, 0.0, 0.0) for _ in range(CALLS)], CALLS),
        ("ForceTorqueSensor.measure, 28000-sample block",
         lambda: ft_block.measure(block_F, block_M), BLOCK),
        ("GuideForceSensor.measure, per sample, no filter",
         lambda: [guide.measure(F) for F in forces], CALLS),
        ("GuideForceSensor.measure, per sample, 30 Hz filter",
         lambda: [guide_filtered.measure(F) for F in forces], CALLS),
    ]
    base = None
    for name, run_batch, samples in cases:
        median = median_seconds_per_sample(run_batch, samples)
        base = base or median
        print(f"{name:58s} median {median * 1e6:8.3f} us/sample  ({median / base:7.3f} x first)")


if __name__ == "__main__":
    main()
