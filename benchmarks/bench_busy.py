"""The model engine on a busy machine: a warm ``needlesim.run("ch6/scenario3", engine="model")``
idle and beside competing busy processes, with the BLAS limit of :mod:`needlesim.blas` and without it.

Run: python benchmarks/bench_busy.py [BUSY_PROCESSES] [REPEATS]   (defaults: 2, 5)

Prints the median wall time of each case and its ratio to the idle one. Without the limit,
OpenBLAS hands each small ``getrs`` of the energy model to its thread pool, whose threads then wait
for a core held by the busy processes; the issue's target is at most 2x the idle time beside two.
"""

from __future__ import annotations

import contextlib
import statistics
import subprocess
import sys
import time

import needlesim
import needlesim.blas
import needlesim.model_bench
import needlesim.runner


def median_run_s(repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        needlesim.run("ch6/scenario3", engine="model")
        times.append(time.perf_counter() - start)
    return statistics.median(times)


@contextlib.contextmanager
def busy(processes: int):
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(processes)]
    try:
        time.sleep(0.5)
        yield
    finally:
        for loop in loops:
            loop.kill()
            loop.wait()


@contextlib.contextmanager
def without_limit():
    """The runner and the bench without the BLAS limit, as before needlesim.blas."""
    saved = needlesim.runner.one_blas_thread, needlesim.model_bench.one_blas_thread
    needlesim.runner.one_blas_thread = needlesim.model_bench.one_blas_thread = contextlib.nullcontext
    try:
        yield
    finally:
        needlesim.runner.one_blas_thread, needlesim.model_bench.one_blas_thread = saved


def main(argv: list[str]) -> None:
    processes = int(argv[0]) if argv else 2
    repeats = int(argv[1]) if len(argv) > 1 else 5
    needlesim.run("ch6/scenario3", engine="model")   # warm: imports, caches
    idle = median_run_s(repeats)
    print(f"idle, BLAS limit:                      {idle * 1e3:8.1f} ms")
    with busy(processes):
        limited = median_run_s(repeats)
        with without_limit():
            unlimited = median_run_s(repeats)
    print(f"{processes} busy processes, BLAS limit:        {limited * 1e3:8.1f} ms  ({limited / idle:.2f}x idle)")
    print(f"{processes} busy processes, no limit (before): {unlimited * 1e3:8.1f} ms  ({unlimited / idle:.2f}x idle)")


if __name__ == "__main__":
    main(sys.argv[1:])
