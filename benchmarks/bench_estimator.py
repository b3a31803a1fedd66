"""Benchmark of the real-time deflection estimator (thesis Algorithm 3.1, Models 4 and 5).

Prints the median single-sample latency of ``estimate_tip`` (Python floats and NumPy scalars)
and the median vectorised throughput for 1e5 and 1e6 samples, next to the required thresholds
(< 50 us per sample, >= 1e6 samples/s). Run: ``python benchmarks/bench_estimator.py``.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from needlesim.models.quasistatic import estimate_shape, estimate_tip

LATENCY_LIMIT_US = 50.0
THROUGHPUT_LIMIT = 1e6
FREE_LENGTH_MM = 190.0


def median_latency_us(model: int, scalar_type, calls: int = 2000, repeats: int = 21) -> float:
    """Median over repeats of the mean time per scalar call, microseconds."""
    F, M, b = scalar_type(0.12), scalar_type(0.014), scalar_type(120.0)
    estimate_tip(F, M, b, FREE_LENGTH_MM, model=model)  # warm-up
    per_call = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            estimate_tip(F, M, b, FREE_LENGTH_MM, model=model)
        per_call.append((time.perf_counter() - start) / calls * 1e6)
    return statistics.median(per_call)


def median_throughput(function, samples: int, repeats: int = 7) -> float:
    """Median samples per second of ``function(F, M, b)`` over repeats."""
    rng = np.random.default_rng(0)
    F = rng.normal(0.1, 0.05, samples)
    M = F * rng.uniform(0.05, 0.19, samples)
    b = rng.uniform(10.0, 190.0, samples)
    function(F, M, b)  # warm-up
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        function(F, M, b)
        rates.append(samples / (time.perf_counter() - start))
    return statistics.median(rates)


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def main() -> None:
    print("estimate_tip single-sample latency (median of 21 x 2000 calls)")
    for model in (5, 4):
        for label, scalar_type in (("float", float), ("np.float64", np.float64)):
            us = median_latency_us(model, scalar_type)
            print(f"  model {model}, {label:10s}: {us:7.2f} us   "
                  f"(limit < {LATENCY_LIMIT_US:.0f} us: {verdict(us < LATENCY_LIMIT_US)})")

    print("estimate_tip vectorised throughput (median of 7 runs)")
    for model in (5, 4):
        for samples in (100_000, 1_000_000):
            rate = median_throughput(
                lambda F, M, b: estimate_tip(F, M, b, FREE_LENGTH_MM, model=model), samples
            )
            print(f"  model {model}, N = {samples:>9,d}: {rate:10.3e} samples/s   "
                  f"(limit >= {THROUGHPUT_LIMIT:.0e}/s: {verdict(rate >= THROUGHPUT_LIMIT)})")

    z_mm = np.linspace(0.0, FREE_LENGTH_MM, 20)
    rate = median_throughput(
        lambda F, M, b: estimate_shape(F, M, b, FREE_LENGTH_MM, z_mm, model=5), 100_000
    )
    print(f"estimate_shape, model 5, N = 100,000 x 20 points: {rate:.3e} shapes/s "
          f"({rate * z_mm.size:.3e} points/s; informative, no threshold)")


if __name__ == "__main__":
    main()
