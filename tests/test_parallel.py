"""Parallel jobs: local processes and Ray give the same results in job order."""

import dataclasses
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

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


def _start_a_child_or_fail(job):
    """A job for the test below: ``("child", folder)`` starts a process that would live a minute and
    waits; ``("fail", folder)`` fails once that process has started."""
    kind, folder = job
    pid_file = Path(folder) / "child.pid"
    if kind == "child":
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        pid_file.write_text(str(child.pid))
        time.sleep(60)
    deadline = time.monotonic() + 60
    while not pid_file.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    raise RuntimeError("this job fails")


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, killed and waiting for its reaper, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states from /proc")
def test_an_error_ends_the_processes_the_running_jobs_started(tmp_path):
    """Nothing a job started outlives the run to write into its output (glfw's library probe, started
    by ``import mujoco`` in a worker, printed a BrokenPipeError traceback after the worker was killed):
    without the workers' process groups the child lives on for its minute."""
    started = time.monotonic()
    with pytest.raises(RuntimeError, match="this job fails"):
        map_jobs(_start_a_child_or_fail, [("fail", tmp_path), ("child", tmp_path)], workers=2)
    child = int((tmp_path / "child.pid").read_text())
    deadline = time.monotonic() + 5
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child), f"the job's child {child} outlived the run"
    assert time.monotonic() - started < 30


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
