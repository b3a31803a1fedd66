"""Running independent jobs in parallel: local processes by default, or Ray tasks on a cluster.

:func:`map_jobs` is what ``needlesim sweep``, ``needlesim evaluate`` and ``needlesim report`` use:
``function(job)`` for every job, results in job order. ``"local"`` runs a
:class:`concurrent.futures.ProcessPoolExecutor` (one process per core by default; one worker runs
in this process; an error or a stop signal ends the worker processes at once, with any process a
job started: each worker leads its own process group, which a stop kills whole, so that nothing
outlives the run to write into its output, as the library-probing subprocess ``import mujoco`` starts
through glfw did); ``"ray"`` submits one ``ray.remote`` task per job and lets Ray schedule them (an
optional extra, ``pip install ".[ray]"`` in the clone; ``ray_address`` None starts a local instance, or
joins the cluster of the ``RAY_ADDRESS`` environment variable; an instance the caller already
started is used and left running). No scheduling of our own.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence

EXECUTORS = ("local", "ray")
"""Where jobs run."""

RAY_MISSING = "executor 'ray' needs the ray extra (`pip install \".[ray]\"` in a needlesim clone)"


class ExtraMissing(RuntimeError):
    """An optional extra a job runner needs is not installed; the message says how to install it."""


_BAR = {"open": False}  # whether a progress bar line is on stderr without its newline yet


def progress_bar(done: int, total: int) -> None:
    """An ``on_done`` for :func:`map_jobs`: a one-line progress bar on stderr."""
    width = 30
    filled = int(width * done / total)
    sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total}")
    _BAR["open"] = done < total
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def end_progress_line() -> None:
    """End an unfinished progress bar's line, so that a message printed next starts a line of its own."""
    if _BAR["open"]:
        sys.stderr.write("\n")
        sys.stderr.flush()
        _BAR["open"] = False


def check_executor(executor: str, workers: int | None) -> None:
    """ValueError naming ``executor`` or ``workers`` unless :func:`map_jobs` can take them (callers
    check before any job runs)."""
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")


def map_jobs(function: Callable, jobs: Sequence, *, executor: str = "local", workers: int | None = None,
             on_done: Callable[[int, int], None] | None = None, ray_address: str | None = None) -> list:
    """``[function(job) for job in jobs]``, in parallel on ``executor``; ``on_done(done, total)`` is
    called as jobs finish (for progress bars). ``function`` and the jobs must be picklable."""
    jobs = list(jobs)
    check_executor(executor, workers)
    if executor == "ray":
        return _map_on_ray(function, jobs, on_done, ray_address)
    workers = min(workers or os.cpu_count() or 1, max(len(jobs), 1))
    results = []
    if workers == 1:
        for job in jobs:
            results.append(function(job))
            if on_done:
                on_done(len(results), len(jobs))
        return results
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(max_workers=workers, initializer=getattr(os, "setpgrp", None))
    try:
        for result in pool.map(function, jobs, chunksize=1):
            results.append(result)
            if on_done:
                on_done(len(results), len(jobs))
    except BaseException:   # an error or a stop signal: the running jobs' results are not wanted
        _stop_workers(pool)
        raise
    pool.shutdown()
    return results


def _stop_workers(pool) -> None:
    """Cancel what has not started and end the worker processes now (not after their running jobs:
    a stopped sweep ends within a second, not when its points finish), each with its process group:
    the processes its job started (a worker is its group's leader, :func:`map_jobs`)."""
    # the pool's own processes: Python 3.14's kill_workers() would spare the groups' other members
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        _kill_group(process)   # SIGKILL: a worker would run our stop handler and report back first
    for process in processes:
        process.join(5)


def _kill_group(process) -> None:
    """SIGKILL the process group ``process`` leads, or ``process`` alone where it has not made its
    group yet (killed before its initializer ran) or the platform has no groups."""
    import signal

    try:
        os.killpg(process.pid, signal.SIGKILL)
    except (AttributeError, ProcessLookupError, PermissionError):
        process.kill()


def _map_on_ray(function, jobs, on_done, address):
    try:
        import ray
    except ImportError:
        raise ExtraMissing(RAY_MISSING) from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=address)
    try:
        task = ray.remote(function)
        futures = [task.remote(job) for job in jobs]
        pending, done = list(futures), 0
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            done += len(ready)
            if on_done:
                on_done(done, len(futures))
        try:
            return ray.get(futures)
        except ray.exceptions.RayTaskError as error:
            # a job's own error, as a local worker raises it (Ray's wrapper carries the worker's
            # traceback and host in its text: a one-line message became a dozen lines)
            cause = getattr(error, "cause", None)
            if isinstance(cause, Exception):
                raise cause from None
            raise
    finally:
        if started:
            ray.shutdown()
