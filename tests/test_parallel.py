"""Parallel jobs: local processes and Ray give the same results in job order."""

import dataclasses
import math
import re
import sys

import pytest

from needlesim.parallel import RAY_MISSING, map_jobs
from needlesim.sweep import load_sweep, run_sweep


def test_local_processes_keep_job_order_and_report_progress():
    seen = []
    results = map_jobs(math.sqrt, [9.0, 16.0, 25.0, 36.0], workers=2, on_done=lambda d, n: seen.append((d, n)))
    assert results == [3.0, 4.0, 5.0, 6.0]
    assert seen[-1] == (4, 4) and [d for d, _ in seen] == [1, 2, 3, 4]
    assert map_jobs(math.sqrt, [4.0], workers=1) == [2.0]


def test_bad_executor_and_workers_are_named():
    with pytest.raises(ValueError, match="executor must be one of local, ray"):
        map_jobs(math.sqrt, [1.0], executor="slurm")
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        map_jobs(math.sqrt, [1.0], workers=0)


def test_ray_without_ray_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(RuntimeError, match=re.escape(RAY_MISSING)):
        map_jobs(math.sqrt, [1.0], executor="ray")


def test_sweep_on_a_local_ray_instance_equals_local_processes():
    ray = pytest.importorskip("ray", reason='ray is an optional extra (pip install ".[ray]"; CI installs it)')
    full = load_sweep("ch6/sensitivity")
    sweep = dataclasses.replace(full, points=full.points[::5])   # 5 of its 22 points and the baseline
    local = run_sweep(sweep, workers=2)
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        remote = run_sweep(sweep, executor="ray")
    finally:
        ray.shutdown()
    assert remote.rows == local.rows
