"""Shared timing helpers of the benchmark scripts (run them as ``python benchmarks/<name>.py``):
medians of repeated calls, and same-moment A/B comparisons between two worker processes (on a
shared host the absolute figures swing with the load by tens of percent within an hour; a ratio of
cases run in turn does not)."""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
from pathlib import Path


def median_seconds(call, repeats: int) -> float:
    """Median wall time [s] of ``call()`` over ``repeats`` runs (time.perf_counter)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


class Worker:
    """A benchmark worker process: ``command`` (run outside any checkout, so that the working
    directory shadows no package; ``env`` its environment) first prints ``ready WHAT`` (``WHAT``
    names what it imported), then answers each ``go`` line with one timed case, ``amount seconds``
    (``amount``: the work done, e.g. steps or simulated seconds)."""

    def __init__(self, command: list[str], env: dict[str, str] | None = None):
        self.process = subprocess.Popen(command, cwd=Path(__file__).resolve().anchor, env=env, text=True,
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        ready = self.process.stdout.readline().split()
        if ready[:1] != ["ready"]:
            raise SystemExit(f"the worker {' '.join(command)} did not start")
        self.imported = " ".join(ready[1:])

    def case(self) -> float:
        """One timed case: its rate, amount per second."""
        self.process.stdin.write("go\n")
        self.process.stdin.flush()
        amount, seconds = self.process.stdout.readline().split()
        return float(amount) / float(seconds)

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait()


def serve(case) -> None:
    """The worker's side of :class:`Worker`: ``case()`` returns ``(amount, seconds)``; the caller
    printed ``ready ...`` (after a warm-up case) before calling this."""
    for _ in sys.stdin:
        print(*case(), flush=True)


def alternate(this: Worker, other: Worker, pairs: int) -> tuple[list[float], list[float], list[float]]:
    """``pairs`` cases on each worker, in turn, alternating which goes first; the rates of each and
    the ratio of each pair (this one's over the other's: above 1, ``this`` is faster)."""
    rates_this, rates_other, ratios = [], [], []
    for pair in range(pairs):
        if pair % 2 == 0:
            rates_this.append(this.case())
            rates_other.append(other.case())
        else:
            rates_other.append(other.case())
            rates_this.append(this.case())
        ratios.append(rates_this[-1] / rates_other[-1])
    return rates_this, rates_other, ratios
