"""Hostile input, faults and load (issue 11): never lose a user's file, never hang, never traceback.

Most cases call the CLI in-process (``needlesim.cli.main``) on the model engine, so they cost
milliseconds; the few that need a real process (signals, a concurrent run) start one.
"""

import contextlib
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import needlesim
from needlesim.cli import main
from needlesim.results import MARKER, OutputError, claim_out_dir
from needlesim.scenario import ScenarioError

QUICK = ["--engine", "model", "--set", "insertion.depth_mm=20", "--set", "steering.rotations_mm=[]"]
SIM_QUICK = ["--engine", "sim", "--set", "insertion.depth_mm=12", "--set", "steering.rotations_mm=[]"]


def cli(capsys, *args):
    """Run the CLI in-process; (exit status, stdout, stderr)."""
    code = main(list(args))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def one_line_error(code, err, fragment):
    assert code == 2, err
    assert "Traceback" not in err
    assert err.count("\n") == 1 and err.startswith("needlesim: error: "), err
    assert fragment in err, err


# ------------------------------------------------------------------------------ data safety

@pytest.mark.parametrize("out, fragment", [
    ("bdir", "is not a needlesim result directory"),
    ("..", "the current directory or one above it"),
    (".", "the current directory or one above it"),
    ("/", "the current directory or one above it"),
    ("afile", "is an existing file"),
    ("afile/sub", "is a file, not a directory"),
])
def test_out_never_deletes_what_it_did_not_write(out, fragment, tmp_path, monkeypatch, capsys):
    work = tmp_path / "work"
    (work / "bdir").mkdir(parents=True)
    (work / "bdir" / "thesis.tex").write_text("years of work")
    (work / "afile").write_text("mine")
    monkeypatch.chdir(work)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    code, _, err = cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", out)
    one_line_error(code, err, fragment)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    assert (work / "bdir" / "thesis.tex").read_text() == "years of work"


def test_out_replaces_only_its_own_result(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", "res")[0] == 0
    marker = json.loads((tmp_path / "res" / MARKER).read_text())
    assert sorted(marker["files"]) == ["figure.png", "result.json"]
    assert cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", "res")[0] == 0   # ours: replaced
    (tmp_path / "res" / "notes.txt").write_text("added by the user")
    code, _, err = cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", "res")
    one_line_error(code, err, "holds 'notes.txt', which needlesim did not write")
    assert (tmp_path / "res" / "notes.txt").read_text() == "added by the user"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res"]    # no staging, lock or trash left


@contextlib.contextmanager
def _held_elsewhere(claim: str, path: Path):
    """``path`` held by ``needlesim.results.<claim>`` in another process during the block (killed at
    its end, leaving its lock behind as a killed run does)."""
    holder = subprocess.Popen(
        [sys.executable, "-c", f"import time; from needlesim.results import {claim}\n"
         f"with {claim}({str(path)!r}):\n    print('held', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        yield
    finally:
        holder.kill()
        holder.wait()


def test_a_second_run_on_the_same_out_is_refused_while_the_first_holds_it(tmp_path, capsys):
    out = tmp_path / "res"
    with _held_elsewhere("claim_out_dir", out):
        code, _, err = cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", str(out))
        one_line_error(code, err, "is being written by another needlesim run")
    # the killed holder's lock is stale now: it is taken over, and removed at the end
    assert cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", str(out))[0] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res"]


def test_claim_is_reentrant_but_exclusive_between_processes(tmp_path):
    with claim_out_dir(tmp_path / "a") as out, claim_out_dir(tmp_path / "a") as again:
        assert out == again
    with pytest.raises(OutputError, match="is an existing file"):
        (tmp_path / "f").write_text("x")
        with claim_out_dir(tmp_path / "f"):
            pass


@pytest.mark.parametrize("record, fragment", [
    ("adir.rrd", "is a directory"),
    ("fifo.rrd", "is not a regular file"),
    ("res/run.rrd", "is inside the result directory"),
    ("theirs.rrd", "exists and is not a needlesim recording"),
    ("run.txt", "must end in .rrd"),
])
def test_record_paths_that_cannot_be_used(record, fragment, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "adir.rrd").mkdir()
    os.mkfifo(tmp_path / "fifo.rrd")                   # opening it to read would block
    (tmp_path / "theirs.rrd").write_bytes(b"someone else's data")
    code, _, err = cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", "res", "--record", record)
    one_line_error(code, err, fragment)
    assert (tmp_path / "theirs.rrd").read_bytes() == b"someone else's data"
    assert not (tmp_path / "res").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_out_in_a_read_only_directory(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        code, _, err = cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", str(locked / "res"))
        one_line_error(code, err, "cannot write in")
    finally:
        locked.chmod(0o755)


STOP_MOMENTS = 20
"""Stop signals sent to recorded runs, half SIGTERM and half SIGINT, half on each engine."""


def _slow_recorded_run(folder: Path, engine: str):
    return subprocess.Popen(
        [sys.executable, "-m", "needlesim", "run", "ch6/scenario3", "--engine", engine, "--out", "res",
         "--record", "run.rrd", "--set", "insertion.speed_mm_s=1"],
        cwd=folder, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(path: Path, size: int, timeout_s: float = 60.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if path.exists() and path.stat().st_size > size:
            return
        time.sleep(0.01)
    raise AssertionError(f"{path} did not grow past {size} bytes")


def _recorded_times_s(path: Path, entity: str) -> np.ndarray:
    """The sorted ``sim_time`` [s] of every row of ``entity`` in the recording at ``path``."""
    from rerun.chunk import RrdReader

    times = [t for chunk in RrdReader(path).stream() if chunk.entity_path.lstrip("/") == entity
             and not chunk.is_static for t in chunk.to_record_batch().column("sim_time").cast("int64").to_pylist()]
    return np.sort(np.array(times, dtype=float)) * 1e-9


def test_stop_signals_at_random_moments_leave_complete_recordings(tmp_path):
    """SIGTERM and SIGINT at STOP_MOMENTS random moments of a recorded run, with a busy loop on each
    core competing: every recording verifies with Rerun's own tool and holds every time step from
    the start to the stop (no gap: a signal never cuts a write, needlesim.interrupts)."""
    rng = random.Random(20261221)
    cases = [(signal.SIGTERM if k % 2 == 0 else signal.SIGINT, ("sim", "model")[(k // 2) % 2], rng.uniform(0.0, 3.0))
             for k in range(STOP_MOMENTS)]
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 2)]
    try:
        for batch in range(0, STOP_MOMENTS, 4):
            running = []
            for k in range(batch, min(batch + 4, STOP_MOMENTS)):
                folder = tmp_path / f"case{k}"
                folder.mkdir()
                running.append((k, folder, _slow_recorded_run(folder, cases[k][1])))
            opened = _opening_times(running)          # the recordings are open: the runs are under way
            due = [(opened[k] + cases[k][2], k, process) for k, _, process in running]
            for moment, k, process in sorted(due, key=lambda item: item[0]):  # each its own delay from its start
                time.sleep(max(0.0, moment - time.monotonic()))
                assert process.poll() is None, f"case {k}: the run ended before its signal ({cases[k][2]:.2f} s in)"
                process.send_signal(cases[k][0])
            for k, folder, process in running:
                signum, engine, delay_s = cases[k]
                where = f"case {k}: {signal.Signals(signum).name} {delay_s:.2f} s into a {engine} run"
                _, err = process.communicate(timeout=120)
                word, status = ("terminated", 143) if signum == signal.SIGTERM else ("interrupted", 130)
                assert process.returncode == status, (where, err)
                assert err.strip() == f"needlesim: {word}; run.rrd holds the run so far", (where, err)
                _check_stopped_recording(folder / "run.rrd", where)
                assert sorted(p.name for p in folder.iterdir()) == ["run.rrd"], where  # no result, staging or lock
    finally:
        for process in busy:
            process.kill()
            process.wait()


def _opening_times(running, timeout_s: float = 60.0) -> dict:
    """When each run's ``run.rrd`` first held data (time.monotonic), all watched at once: waiting for
    them one after the other would count a later run's delay from when the earlier ones opened, so a
    fast run could finish before its signal."""
    opened, end = {}, time.monotonic() + timeout_s
    while len(opened) < len(running):
        for k, folder, _ in running:
            path = folder / "run.rrd"
            if k not in opened and path.exists() and path.stat().st_size > 0:
                opened[k] = time.monotonic()
        if time.monotonic() > end:
            raise AssertionError(f"recordings not opened within {timeout_s} s: {sorted(set(r[0] for r in running) - set(opened))}")
        time.sleep(0.005)
    return opened


def _check_stopped_recording(path: Path, where: str) -> None:
    """``path`` verifies with Rerun's own tool and holds every time step from the start to the stop."""
    verify = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(path)],
                            capture_output=True, text=True)
    assert verify.returncode == 0, (where, verify.stderr)          # footer written: a finalised file
    dt = needlesim.load_scenario("ch6/scenario3").sim.timestep_s
    times = _recorded_times_s(path, "plots/tip_mm/truth")
    np.testing.assert_allclose(times, np.arange(times.size) * dt, rtol=0, atol=1e-6, err_msg=where)  # no gap


def test_a_stop_signal_inside_a_recorder_write_waits_for_its_end(tmp_path, monkeypatch, capsys):
    """SIGTERM raised at 20 random lines of the recorder's code while it writes a recorded run (the
    moments a signal cut a write before needlesim.interrupts: a row buffered in some columns and not
    in others, which Rerun then refuses to send, losing that batch with a RerunWarning): every run
    exits 143 with a complete recording and no warning."""
    import needlesim.recording

    monkeypatch.chdir(tmp_path)
    source = needlesim.recording.__file__

    def recorded_run(name: str, signal_at_line: int) -> tuple[int, int]:
        """The CLI's exit status and how many lines of the recorder ran (SIGTERM at the
        ``signal_at_line``-th, 0: none)."""
        executed = [0]

        def local(frame, event, arg):
            if event == "line":
                executed[0] += 1
                if executed[0] == signal_at_line:
                    os.kill(os.getpid(), signal.SIGTERM)   # handled at the next bytecode: inside this write
            return local

        sys.settrace(lambda frame, event, arg: local if frame.f_code.co_filename == source else None)
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                status = main(["run", "ch6/scenario3", *QUICK, "--out", f"res-{name}", "--record", f"{name}.rrd"])
        finally:
            sys.settrace(None)
        capsys.readouterr()
        # e.g. RerunWarning "send_columns: ... All columns must have the same length": a batch lost
        assert not caught, [str(w.message) for w in caught]
        return status, executed[0]

    status, lines = recorded_run("whole", 0)
    assert status == 0
    rng = random.Random(20261222)
    for k, line in enumerate(sorted(rng.sample(range(lines // 20, lines), 20))):
        status, _ = recorded_run(f"stop{k}", line)
        assert status == 143, f"SIGTERM at recorder line event {line} of {lines}"
        _check_stopped_recording(tmp_path / f"stop{k}.rrd", f"SIGTERM at recorder line event {line} of {lines}")
        assert not (tmp_path / f"res-stop{k}").exists()


def test_the_recorder_flushes_every_simulated_second(tmp_path):
    """What a kill -9 leaves: everything logged up to the last whole simulated second is on disk."""
    import warnings

    import numpy as np
    from rerun.chunk import RrdReader

    from needlesim.recording import FLUSH_PERIOD_S, NeedleRecorder

    recorder = NeedleRecorder(tmp_path / "open.rrd")
    for k in range(300):                                   # 3 s at 100 Hz, far below the row buffer
        recorder.log_scalars(k * 0.01, k * 0.05, {"tip_mm/truth": float(k)})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                    # "no footer": the file is still open
        rows = sum(chunk.num_rows for chunk in RrdReader(tmp_path / "open.rrd").stream()
                   if chunk.entity_path == "/plots/tip_mm/truth")
    recorder.close()
    assert rows >= int((3.0 - FLUSH_PERIOD_S) / 0.01), rows
    assert np.isfinite(rows)


# ------------------------------------------------------------------------------ one line, exit 2

def test_unreadable_and_non_utf8_scenario_files_are_named(tmp_path, capsys):
    latin = tmp_path / "latin.toml"
    latin.write_bytes("name = 'caf\xe9'\n".encode("latin-1"))
    code, _, err = cli(capsys, "run", str(latin), *QUICK, "--out", str(tmp_path / "o"))
    one_line_error(code, err, f"scenario file {str(latin)!r} is not UTF-8 text")
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    one_line_error(*cli(capsys, "run", str(folder), "--out", str(tmp_path / "o"))[::2], "it is a directory")
    if os.geteuid() != 0:
        secret = tmp_path / "secret.toml"
        secret.write_text("name = 'x'\n")
        secret.chmod(0)
        one_line_error(*cli(capsys, "run", str(secret), "--out", str(tmp_path / "o"))[::2], "cannot be read")


@pytest.mark.parametrize("assignment, fragment", [
    ("insertion.depth_mm=1" + "0" * 400, "insertion.depth_mm must be a finite number"),
    ("insertion.depth_mm=" + "1" * 5000, "--set insertion.depth_mm: cannot parse value"),
    ("steering.rotations_mm=" + "[" * 40 + "1" + "]" * 40, "--set steering.rotations_mm"),
    ("sim.n_segments=1" + "0" * 30, "sim.n_segments must be within [4, 200]"),
    ("tissue.tip_force_N=0.3\n[insertion]\ndepth_mm = 3", "--set tissue.tip_force_N: cannot parse value"),
    ("tissue.tip_force_N=0.3\nextra = 1", "--set tissue.tip_force_N: cannot parse value"),
    ("options.models=[3]", "unknown key 'options.models'; this experiment takes no [options] keys"),
    ("steering.rotations_mm=[50, 50]", "steering.rotations_mm must be strictly increasing"),
    ("insertion.step_mm=1e-4", "insertion.step_mm must be within [0.05, 10] mm"),
    ("insertion.speed_mm_s=1e-3", "insertion.speed_mm_s must be within [0.5, 100] mm/s"),
    ("sensors.ultrasound_pixel_mm=1e-6", "sensors.ultrasound_pixel_mm must be within [0.02, 1] mm"),
    ("sim.timestep_s=1e-9", "sim.timestep_s must be within [0.0005, 0.02] s"),
    ("steering.rotation_ramp_mm=1e-320", "steering.rotation_ramp_mm must be 0 (the servo's default speed) or at least 0.5 mm"),
    ("sensors.filter_cutoff_Hz=1e-300", "sensors.filter_cutoff_Hz must be within [0.1, 10000] Hz"),
])
def test_bad_values_get_one_line_naming_the_key(assignment, fragment, tmp_path, capsys):
    code, _, err = cli(capsys, "run", "ch6/scenario3", "--engine", "model", "--set", assignment,
                       "--out", str(tmp_path / "o"))
    one_line_error(code, err, fragment)
    assert not (tmp_path / "o").exists()


def test_rotation_depths_are_validated_the_same_on_both_engines():
    with pytest.raises(ScenarioError, match="strictly increasing"):
        needlesim.load_scenario("ch6/scenario3", {"steering.rotations_mm": [50.0, 50.0]})


def test_deeply_nested_file(tmp_path, capsys):
    deep = tmp_path / "deep.toml"
    deep.write_text("[published]\nx = " + "[" * 5000 + "]" * 5000 + "\n")
    code, _, err = cli(capsys, "run", str(deep), *QUICK, "--out", str(tmp_path / "o"))
    one_line_error(code, err, "nest deeper than")


@pytest.mark.parametrize("text, fragment", [
    ('base = 3\n[grid]\n"tissue.tip_force_N" = [0.2]\n', "base in sweep"),
    ('base = "ch6/scenario1"\nset = 3\n[grid]\n"tissue.tip_force_N" = [0.2]\n', "set in sweep"),
    ('base = "ch6/scenario1"\nbaseline = [1]\n[grid]\n"tissue.tip_force_N" = [0.2]\n', "baseline in sweep"),
    ('base = "ch6/scenario1"\npublished = 3\n[grid]\n"tissue.tip_force_N" = [0.2]\n', "published in sweep"),
    ('base = "ch6/scenario1"\n[published]\nx = 1\n[grid]\n"tissue.tip_force_N" = [0.2]\n', "published in sweep"),
    ('base = "ch6/scenario1"\nmetric = 7\n[grid]\n"tissue.tip_force_N" = [0.2]\n', "metric in sweep"),
    ('base = "ch6/scenario1"\n[grid]\n' + "".join(f'"a{i}" = [1, 2, 3, 4]\n' for i in range(8)), "at most 1000"),
])
def test_sweep_files_of_the_wrong_shape(text, fragment, tmp_path, capsys):
    path = tmp_path / "sweep.toml"
    path.write_text(text)
    code, _, err = cli(capsys, "sweep", str(path), "--engine", "model", "--out", str(tmp_path / "o"))
    one_line_error(code, err, fragment)


def test_an_unknown_sweep_metric_fails_after_one_run(tmp_path, capsys, monkeypatch):
    import needlesim.sweep as sweep

    calls = []
    original = sweep._run_one
    monkeypatch.setattr(sweep, "_run_one", lambda job: calls.append(job) or original(job))
    path = tmp_path / "sweep.toml"
    path.write_text('base = "ch6/scenario1"\nmetric = "tip_finl_mm"\n[set]\n"insertion.depth_mm" = 20.0\n'
                    '[grid]\n"tissue.tip_force_N" = [0.1, 0.2, 0.3]\n')
    code, _, err = cli(capsys, "sweep", str(path), "--engine", "model", "--workers", "1",
                       "--out", str(tmp_path / "o"))
    one_line_error(code.__int__(), err.splitlines()[-1] + "\n", "metric 'tip_finl_mm' is not produced")
    assert len(calls) == 1


def test_env_reset_with_options_that_are_not_a_mapping():
    from needlesim.envs.needle_steering import NeedleSteeringEnv

    env = NeedleSteeringEnv(engine="model")
    for options in ("randomize", [("randomize", True)], 3):
        with pytest.raises(ValueError, match="options must be a mapping"):
            env.reset(seed=0, options=options)


def test_a_diverging_simulation_names_step_time_and_keys(tmp_path, capsys):
    code, _, err = cli(capsys, "run", "ch6/scenario3", *SIM_QUICK, "--set", "tissue.tip_force_N=100",
                       "--set", "insertion.depth_mm=40", "--out", str(tmp_path / "o"))
    one_line_error(code, err, "simulation diverged at step")
    assert "(t = " in err and "most likely at fault: tissue.tip_force_N, sim.timestep_s" in err
    code, _, err = cli(capsys, "run", "ch6/scenario3", *SIM_QUICK, "--set", "needle.outer_diameter_mm=1e-6",
                       "--set", "needle.inner_diameter_mm=0", "--out", str(tmp_path / "o"))
    one_line_error(code, err, "needle.outer_diameter_mm")
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------ warnings

def test_a_model_outside_small_deflection_theory_warns(tmp_path, capsys):
    code, _, err = cli(capsys, "run", "ch6/scenario3", "--engine", "model", "--set", "tissue.tip_force_N=100",
                       "--out", str(tmp_path / "o"))
    assert code == 0
    assert err.startswith("needlesim: warning: outside small-deflection beam theory"), err
    result = json.loads((tmp_path / "o" / "result.json").read_text())
    assert abs(result["metrics"]["tip_final_mm"]) > 200                # further off than the needle is long
    assert len(result["warnings"]) == 2 and "slope" in result["warnings"][0]
    assert result["warnings"][1].startswith("implausible result: the tip reaches")   # beyond the needle's length
    plain = needlesim.run("ch6/scenario3")
    assert plain.warnings == []                                        # the thesis's own case is inside


def test_mujoco_warnings_and_coarse_steps_are_recorded(tmp_path, capsys, monkeypatch):
    from needlesim.testbed import Testbed

    monkeypatch.setattr(Testbed, "warnings", lambda self: {"mjWARN_INERTIA": 2})
    code, _, err = cli(capsys, "run", "ch6/scenario3", *SIM_QUICK, "--set", "insertion.speed_mm_s=10",
                       "--out", str(tmp_path / "o"))
    assert code == 0, err
    warnings = json.loads((tmp_path / "o" / "result.json").read_text())["warnings"]
    assert any("mjWARN_INERTIA" in w and "2 times" in w for w in warnings), warnings
    assert any("more than the tissue path resolution" in w for w in warnings), warnings
    assert err.count("needlesim: warning: ") == len(warnings) == 2


# ------------------------------------------------------------------------------ promises

def test_executor_switch_is_the_same_on_sweep_report_and_evaluate():
    from needlesim.cli import build_parser

    parser = build_parser()
    for argv in (["sweep", "ch6/sensitivity"], ["report"], ["evaluate", "none"]):
        args = parser.parse_args([*argv, "--executor", "ray", "--workers", "2"])
        assert args.executor == "ray" and args.workers == 2
    assert parser.parse_args(["evaluate", "none", "--engine", "model"]).engine == "model"


def test_env_rerun_keeps_every_episode_and_leaves_no_empty_temp_folder(tmp_path, monkeypatch):
    import tempfile

    import numpy as np

    from needlesim.envs.needle_steering import NeedleSteeringEnv

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    NeedleSteeringEnv(engine="model", render_mode="rerun").close()
    assert list(tmp_path.iterdir()) == []                       # never recorded: nothing made
    env = NeedleSteeringEnv(engine="model", render_mode="rerun", rerun_path=tmp_path / "ep.rrd")
    for seed in (0, 1):
        env.reset(seed=seed)
        for _ in range(3):
            env.step(np.zeros(2, np.float32))
    env.close()
    assert env.unwrapped.rerun_paths == [tmp_path / "ep.rrd", tmp_path / "ep-2.rrd"]
    assert all(path.stat().st_size > 0 for path in env.unwrapped.rerun_paths)


def _minor_series(requirement) -> tuple[int, int] | None:
    """``(major, minor)`` when ``requirement`` is bounded to exactly one minor series, ``>=X.Y[.Z],<X.(Y+1)``."""
    from packaging.version import Version

    lower = [Version(s.version) for s in requirement.specifier if s.operator == ">="]
    upper = [Version(s.version) for s in requirement.specifier if s.operator == "<"]
    if len(lower) != 1 or len(upper) != 1:
        return None
    series = lower[0].release[:2]
    return series if upper[0].release[:2] == (series[0], series[1] + 1) else None


def test_license_and_pinned_dependencies():
    """Runtime, test and Ray dependencies are each bounded to the minor series the suite passed on, the
    constraints file lies inside those bounds, and this environment holds exactly its versions
    (docs/dependencies.md: "Moving a pin")."""
    import tomllib
    from importlib.metadata import PackageNotFoundError, version

    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    root = Path(__file__).resolve().parents[1]
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]
    assert (root / "LICENSE").read_text().startswith("MIT License")
    pinned = {}
    for line in (root / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, exact = line.partition("==")
            assert exact and "," not in exact, f"constraints.txt: {line!r} is not name==version"
            pinned[canonicalize_name(name)] = exact.strip()
    extras = project["optional-dependencies"]
    for line in project["dependencies"] + extras["test"] + extras["ray"]:   # CI installs .[test,ray]
        requirement = Requirement(line)
        assert _minor_series(requirement), f"{line} is not bounded to one minor series (>=X.Y,<X.Y+1)"
        exact = pinned.get(canonicalize_name(requirement.name))
        assert exact is not None, f"constraints.txt lacks {requirement.name}"
        assert requirement.specifier.contains(exact), f"constraints.txt's {requirement.name}=={exact} is outside {line}"
    drifted = {}
    for name, exact in pinned.items():
        try:
            installed = version(name)
        except PackageNotFoundError:
            installed = None
        if installed != exact:
            drifted[name] = (exact, installed)
    assert not drifted, (f"this environment is not the tested one, {{name: (constraints.txt, installed)}}: {drifted}; "
                         'install with pip install -c constraints.txt ".[test,ray]"')


def test_sim_readme_says_what_assets_holds():
    root = Path(__file__).resolve().parents[1]
    assets = [p for p in (root / "sim" / "assets").glob("*") if p.name != ".gitkeep"] \
        if (root / "sim" / "assets").exists() else []
    text = (root / "sim" / "README.md").read_text()
    if not assets:
        assert "meshes" not in text and "textures" not in text


def test_readme_entity_paths_exist_in_recordings(tmp_path):
    """Every ``world/...`` entity the README promises appears in some recording the CLI makes."""
    import re
    import warnings

    from rerun.chunk import RrdReader

    from needlesim.recording import run_recorded

    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    promised = set(re.findall(r"`(world/[a-z_]+)(?:/<[a-z]+>|_<i>)?`", readme))
    found = set()
    planar = {"insertion.depth_mm": 30.0, "steering.rotations_mm": []}
    for name, overrides in (("ch6/scenario3", planar), ("ch3/sec333-tissue1", planar),
                            ("beyond/pubic-arch", {"insertion.depth_mm": 40.0, "target.depth_mm": 40.0})):
        scenario = needlesim.load_scenario(name, overrides)
        path = tmp_path / f"{name.replace('/', '-')}.rrd"
        run_recorded(scenario, "model", path)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            found |= {chunk.entity_path.lstrip("/") for chunk in RrdReader(path).stream()}
    missing = [p for p in promised if not any(e == p or e.startswith(p + "/") or e.startswith(p + "_")
                                              for e in found)]
    assert not missing, f"README promises {missing}, recordings hold {sorted(found)}"


def test_sim_envs_made_and_closed_do_not_accumulate_memory():
    import gc

    import numpy as np

    from needlesim.envs.needle_steering import NeedleSteeringEnv

    def resident_mb():
        return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    def one_env():
        env = NeedleSteeringEnv(scenario="ch6/control4", bench_options={"n_segments": 20})
        env.reset(seed=0)
        env.step(np.zeros(2, np.float32))
        env.close()

    one_env()
    gc.collect()
    start = resident_mb()
    for _ in range(15):
        one_env()
    gc.collect()
    assert (resident_mb() - start) / 15 < 0.5       # was 1.4 to 5 MB per env (freed heap kept resident)


def test_the_ill_posed_thesis_rule_on_the_base_clamped_bench_warns():
    """conventions: tip_position leaves a base-clamped needle's tip unrestrained (the result depends
    on the step; tests/test_energy.py shows the non-convergence); the run says so."""
    warned = needlesim.run("ch3/sec333-tissue1", overrides={"tissue.path_rule": "tip_position", "tissue.cutting_offset_mm": 0.0})
    assert any("ill-posed" in w and "insertion.step_mm" in w for w in warned.warnings)
    assert not any("ill-posed" in w for w in needlesim.run("ch3/sec333-tissue1").warnings)
    assert not any("ill-posed" in w for w in needlesim.run("ch6/control4").warnings)  # template: well-posed


def test_the_cli_runs_from_a_thread_other_than_the_main_one(capsys):
    """Signals are the main thread's: elsewhere main() installs no handler instead of raising."""
    import threading

    status = []
    worker = threading.Thread(target=lambda: status.append(main(["list"])))
    worker.start()
    worker.join(60)
    assert status == [0]
    assert "ch6/scenario3" in capsys.readouterr().out


# ------------------------------------------------------------------------------ round two (issue 23)

def test_a_scenario_file_with_a_utf8_byte_order_mark_loads(tmp_path, capsys):
    marked = tmp_path / "marked.toml"
    marked.write_bytes(b"\xef\xbb\xbf" + b'name = "marked"\nexperiment = "insertion"\n')
    assert needlesim.load_scenario(str(marked)).name == "marked"
    code, out, err = cli(capsys, "run", str(marked), *QUICK, "--out", str(tmp_path / "res"))
    assert code == 0, err


def test_numpy_numbers_are_numbers_and_overrides_must_be_a_dict_of_dotted_keys():
    import numpy as np

    scenario = needlesim.load_scenario("ch6/scenario1", {"sim.n_segments": np.int64(20),
                                                         "tissue.tip_force_N": np.float32(0.5)})
    assert scenario.sim.n_segments == 20 and type(scenario.sim.n_segments) is int
    assert scenario.tissue.tip_force_N == 0.5 and type(scenario.tissue.tip_force_N) is float
    for overrides, fragment in ((["tissue.tip_force_N"], "overrides must be a dict of dotted keys"),
                                ({1: 2}, "override key 1 is not a dotted key"),
                                ({"sim.n_segments": np.bool_(True)}, "sim.n_segments must be a number")):
        with pytest.raises(ScenarioError, match=fragment):
            needlesim.load_scenario("ch6/scenario1", overrides)


SWEEP_WITHOUT_BASELINE = '''name = "no-baseline"
base = "ch6/scenario1"
metric = "METRIC"
[set]
"insertion.depth_mm" = 20.0
[grid]
"tissue.tip_force_N" = [0.2, 0.3]
'''


def test_a_sweep_without_baseline_writes_its_table(tmp_path, capsys):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(SWEEP_WITHOUT_BASELINE.replace("METRIC", "tip_final_mm"))
    code, out, err = cli(capsys, "sweep", str(sweep), "--out", str(tmp_path / "res"), "--workers", "1")
    assert code == 0, err
    rows = json.loads((tmp_path / "res" / "sweep.json").read_text())["rows"]
    assert [row["label"] for row in rows] == ["tip_force_N=0.2", "tip_force_N=0.3"]
    assert all("reduction_pct" not in row for row in rows)


def test_a_sweep_refuses_a_table_metric_and_bad_workers_before_running_its_points(tmp_path, monkeypatch, capsys):
    import needlesim.sweep

    ran = []
    run_one = needlesim.sweep._run_one
    monkeypatch.setattr(needlesim.sweep, "_run_one", lambda job: ran.append(job) or run_one(job))
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(SWEEP_WITHOUT_BASELINE.replace("METRIC", "tip_final_mm"))
    for option, fragment in ((["--workers", "0"], "workers must be a positive integer, got 0"),
                             (["--executor", "bogus"], "executor must be one of local, ray, got 'bogus'")):
        one_line_error(*cli(capsys, "sweep", str(sweep), "--out", str(tmp_path / "res"), *option)[::2], fragment)
    assert ran == []
    sweep.write_text(SWEEP_WITHOUT_BASELINE.replace("METRIC", "tip_mm_at"))
    one_line_error(*cli(capsys, "sweep", str(sweep), "--out", str(tmp_path / "res"), "--workers", "1")[::2],
                   "metric 'tip_mm_at' is not a number")
    assert len(ran) == 1                 # the first point alone, as for an unknown metric
    assert not (tmp_path / "res").exists()


def test_a_run_removes_only_siblings_it_made(tmp_path, monkeypatch, capsys):
    """The user's folders named like staging (.res.partial-mine, .res.replaced-x) and a user file
    named like the lock survive; the lock file is refused, not removed."""
    monkeypatch.chdir(tmp_path)
    for folder in (".res.partial-mine", ".res.replaced-x", ".res.needlesim-partial-mine"):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "notes.txt").write_text("mine")
    assert cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", "res")[0] == 0
    assert cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", "res")[0] == 0     # replaced: ours
    assert sorted(p.name for p in tmp_path.iterdir()) == [".res.needlesim-partial-mine", ".res.partial-mine",
                                                         ".res.replaced-x", "res"]
    assert all((tmp_path / f / "notes.txt").read_text() == "mine"
               for f in (".res.partial-mine", ".res.replaced-x", ".res.needlesim-partial-mine"))
    (tmp_path / ".other.needlesim-lock").write_text("my notes")
    code, _, err = cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", "other")
    one_line_error(code, err, "exists and is not a needlesim lock file")
    assert (tmp_path / ".other.needlesim-lock").read_text() == "my notes" and not (tmp_path / "other").exists()


def test_a_marker_whose_files_is_not_a_list_makes_the_directory_foreign(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "res").mkdir()
    (tmp_path / "res" / "n").write_text("mine")            # a file named like a character of the string
    (tmp_path / "res" / MARKER).write_text(json.dumps({"written_by": "needlesim", "files": "n"}))
    code, _, err = cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", "res")
    one_line_error(code, err, "is not a needlesim result directory")
    assert (tmp_path / "res" / "n").read_text() == "mine"


def test_a_refused_run_leaves_no_folders_and_a_long_out_name_works(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, _, err = cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", "a/b/c/res", "--record", "run.txt")
    one_line_error(code, err, "must end in .rrd")          # refused while the run holds a/b/c/res
    assert list(tmp_path.iterdir()) == []                  # a/b/c made for the run, removed again
    long = "r" * 250
    assert cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", long)[0] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [long]


@pytest.mark.parametrize("value, fragment", [
    ("1979-05-27", "published.tip_final_mm must be a number (a published value) or a table of them, got datetime.date"),
    ('"ten"', "published.tip_final_mm must be a number (a published value) or a table of them, got 'ten'"),
    ("[1, 2]", "published.tip_final_mm must be a number (a published value) or a table of them, got [1, 2]"),
    ("1" + "0" * 400, "published.tip_final_mm must be a finite number (a published value)"),
    ("{ model5 = true }", "published.tip_final_mm.model5 must be a number"),
])
def test_published_values_are_numbers_checked_before_the_run(value, fragment, tmp_path, capsys):
    scenario = tmp_path / "published.toml"
    scenario.write_text(f'name = "p"\nexperiment = "insertion"\n[published]\ntip_final_mm = {value}\n')
    one_line_error(*cli(capsys, "run", str(scenario), *QUICK, "--out", str(tmp_path / "res"))[::2], fragment)
    assert not (tmp_path / "res").exists()


def test_a_needle_diameter_beyond_any_needle_is_refused_by_name(tmp_path, capsys):
    one_line_error(*cli(capsys, "run", "ch6/scenario1", *QUICK, "--set", "needle.outer_diameter_mm=1e300",
                        "--out", str(tmp_path / "res"))[::2], "needle.outer_diameter_mm must be within [0.05, 20] mm")


RAISING_POLICIES = '''
def factory_raises():
    raise RuntimeError("my factory broke")


class _ActRaises:
    def act(self, observation):
        raise KeyError("oops")


def act_raises():
    return _ActRaises()


class _ResetRaises(_ActRaises):
    def reset(self, observation, info):
        raise ZeroDivisionError("bad reset")


def reset_raises():
    return _ResetRaises()


class _ActSleeps:
    def act(self, observation):
        import time
        try:
            time.sleep(3600)
        except Exception:   # a policy that swallows everything still cannot hold the evaluation
            pass


def act_sleeps():
    return _ActSleeps()
'''


@pytest.mark.parametrize("controller, args, fragment", [
    ("bangbang", ["--env", "nope/Nope-v0"], "env_id must be a needlesim env, one of needlesim/NeedleSteering-v0"),
    ("bangbang", ["--env", "CartPole-v1"], "env_id must be a needlesim env"),
    ("raising_policies:factory_raises", [], "factory_raises() raised RuntimeError: my factory broke"),
    ("raising_policies:act_raises", [], "episode seed 0, step 1: its act() raised KeyError: 'oops'"),
    ("raising_policies:reset_raises", [], "episode seed 0: its reset() raised ZeroDivisionError: bad reset"),
    ("builtins:exit", [], "exit() raised SystemExit"),
])
def test_evaluate_names_a_bad_env_or_a_failing_outside_policy_in_one_line(controller, args, fragment, tmp_path,
                                                                           monkeypatch, capsys):
    (tmp_path / "raising_policies.py").write_text(RAISING_POLICIES)
    monkeypatch.syspath_prepend(str(tmp_path))
    code, _, err = cli(capsys, "evaluate", controller, *args, "--episodes", "1", "--engine", "model",
                       "--workers", "1")
    one_line_error(code, err, fragment)


def test_a_policy_whose_act_never_returns_fails_its_episode_in_one_line(tmp_path, monkeypatch, capsys):
    import needlesim.evaluate

    (tmp_path / "raising_policies.py").write_text(RAISING_POLICIES)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(needlesim.evaluate, "ACT_TIMEOUT_S", 0.5)
    start = time.monotonic()
    code, _, err = cli(capsys, "evaluate", "raising_policies:act_sleeps", "--episodes", "1", "--engine", "model",
                       "--workers", "1")
    one_line_error(code, err, "episode seed 0, step 1: its act() did not return within 0.5 s")
    assert time.monotonic() - start < 30


def test_a_policy_whose_act_never_returns_fails_its_episode_on_ray_too(tmp_path, monkeypatch):
    """On Ray the episode runs in a worker process (a task's main thread, where the timer works); the
    time limit travels with the job, and the sleeping policy's episode fails in one line."""
    ray = pytest.importorskip("ray", reason='ray is an optional extra (pip install ".[ray]"; CI installs it)')
    from needlesim.evaluate import evaluate

    (tmp_path / "raising_policies.py").write_text(RAISING_POLICIES)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    ray.init(num_cpus=1, include_dashboard=False)
    start = time.monotonic()
    try:
        with pytest.raises(ValueError) as error:
            evaluate("raising_policies:act_sleeps", episodes=1, executor="ray", verbose=False,
                     env_engine="model", act_timeout_s=0.5)
    finally:
        ray.shutdown()
    assert "episode seed 0, step 1: its act() did not return within 0.5 s" in str(error.value)
    assert "\n" not in str(error.value) and time.monotonic() - start < 60


def test_the_bounds_on_a_runs_cost_are_refused_by_name(tmp_path, capsys):
    from needlesim.envs import NeedleSteeringEnv
    from needlesim.evaluate import evaluate
    from needlesim.scenario import MAX_FILE_BYTES, MAX_LIST_ITEMS, MAX_OBSTACLES

    big = tmp_path / "big.toml"
    big.write_text('name = "big"\n' + "#" * MAX_FILE_BYTES + "\n")
    one_line_error(*cli(capsys, "run", str(big), "--out", str(tmp_path / "res"))[::2],
                   f"more than the {MAX_FILE_BYTES} a scenario or sweep file may have")
    for overrides, fragment in (
            ({"steering.rotations_mm": [10.0] * (MAX_LIST_ITEMS + 1)}, "steering.rotations_mm must hold at most 1000 items"),
            ({"obstacles": [{"name": f"o{i}", "kind": "box", "center_mm": [0.0, 30.0, 50.0],
                             "half_size_mm": [1.0, 1.0, 1.0]} for i in range(MAX_OBSTACLES + 1)]},
             "obstacles must hold at most 100 items"),
            ({"needle.length_mm": 1e7}, "needle.length_mm must be within [10, 1000] mm"),
            ({"insertion.depth_mm": 5e6}, "insertion.depth_mm must be within [0.1, 1000] mm"),
            ({"sensors.filter_cutoff_Hz": 1e-300}, "sensors.filter_cutoff_Hz must be within [0.1, 10000] Hz")):
        with pytest.raises(ScenarioError, match=re.escape(fragment)):
            needlesim.load_scenario("ch6/scenario1", overrides)
    with pytest.raises(ValueError, match=r"episodes must be an integer within \[1, 10000\]"):
        evaluate("none", episodes=1_000_000_000, verbose=False)
    with pytest.raises(ValueError, match=r"width must be an integer within \[1, 4096\] px"):
        NeedleSteeringEnv(engine="model", render_mode="rgb_array", width=20000)


def test_escape_codes_in_a_scenarios_text_are_refused_and_a_closed_pipe_ends_quietly(tmp_path, capsys):
    scenario = tmp_path / "escape.toml"
    scenario.write_text('name = "e"\nexperiment = "insertion"\nreference = "\\u001b[2J cleared"\n')
    one_line_error(*cli(capsys, "run", str(scenario), *QUICK, "--out", str(tmp_path / "res"))[::2],
                   "reference must be plain text, got a control character ('\\x1b') in it")
    listing = subprocess.Popen([sys.executable, "-m", "needlesim", "list"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE)
    listing.stdout.close()                               # the reader leaves before the first line
    assert listing.wait(60) == 141 and listing.stderr.read() == b""


def _children(pid: int) -> list[int]:
    return [int(child) for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads the worker processes from /proc")
def test_sigterm_to_the_main_process_ends_a_sweep_and_its_workers_at_once(tmp_path):
    sweep = subprocess.Popen([sys.executable, "-m", "needlesim", "sweep", "ch6/sensitivity", "--engine", "sim",
                              "--out", "res", "--workers", "2"], cwd=tmp_path, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 60
    while len(_children(sweep.pid)) < 2 and time.monotonic() < end:
        time.sleep(0.1)
    workers = _children(sweep.pid)
    assert len(workers) >= 2
    time.sleep(1.0)                                        # the workers are inside their first points
    sweep.send_signal(signal.SIGTERM)                      # the main process only, as `kill PID` does
    start = time.monotonic()
    _, err = sweep.communicate(timeout=30)
    assert time.monotonic() - start < 5.0 and sweep.returncode == 143, err
    assert err.splitlines()[-1] == "needlesim: terminated"  # on its own line, not after the progress bar
    assert not [pid for pid in workers if Path(f"/proc/{pid}").exists()]
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_sighup_closes_the_recording_and_leaves_no_lock(tmp_path):
    process = _slow_recorded_run(tmp_path, "model")
    _wait_for(tmp_path / "run.rrd", 0)
    time.sleep(1.0)
    process.send_signal(signal.SIGHUP)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 129 and err.strip() == "needlesim: hung up; run.rrd holds the run so far", err
    _check_stopped_recording(tmp_path / "run.rrd", "SIGHUP")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]


def test_a_recording_another_run_writes_is_refused_and_a_vanished_one_is_not_reported_written(
        tmp_path, monkeypatch, capsys):
    import needlesim.recording

    monkeypatch.chdir(tmp_path)
    with _held_elsewhere("claim_file", tmp_path / "shared.rrd"):
        code, _, err = cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", "res", "--record", "shared.rrd")
        one_line_error(code, err, "--record shared.rrd is being written by another needlesim run")
    recorded = needlesim.recording.run_recorded

    def removed_meanwhile(scenario, engine, path, runs=1):
        result = recorded(scenario, engine, path, runs=runs)
        Path(path).unlink()                                  # someone deletes the file during the run
        return result

    monkeypatch.setattr(needlesim.recording, "run_recorded", removed_meanwhile)
    code, out, err = cli(capsys, "run", "ch6/scenario3", *QUICK, "--out", "res", "--record", "shared.rrd")
    one_line_error(code, err, "--record shared.rrd was removed while the run wrote it")
    assert "wrote" not in out and sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_recording_that_cannot_be_written_ends_the_run_with_one_line(tmp_path):
    """A file size limit (as ulimit -f; a full disk behaves alike): Rerun's writer stops, and the
    run ends within seconds with one line naming the file, status 2, no lock or result left
    (it waited forever in Rerun's flush, deaf to SIGTERM)."""
    import resource

    def limited():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)       # a write past the limit fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (2_000_000, 2_000_000))

    start = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "needlesim", "run", "ch6/scenario3", "--engine", "model",
                          "--set", "insertion.depth_mm=60", "--set", "steering.rotations_mm=[]", "--out", "res",
                          "--record", "big.rrd"], cwd=tmp_path, preexec_fn=limited, capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 2 and time.monotonic() - start < 30, run.stderr
    ours = [line for line in run.stderr.splitlines() if line.startswith("needlesim:")]
    assert ours == [line for line in ours if "big.rrd" in line and "could not be written" in line] and len(ours) == 1
    assert run.stderr.strip().splitlines() == ours     # Rerun's own ERROR / WARN lines about it silenced
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.rrd"]      # no lock, no result


def test_a_result_that_cannot_be_written_is_named(tmp_path):
    """A write that fails for want of space (here a file size limit) names the result directory it
    was for (an OS write error carries no file name: the line said only "cannot use: ...")."""
    import resource

    def limited():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    run = subprocess.run([sys.executable, "-m", "needlesim", "run", "ch6/scenario3", "--engine", "model",
                          "--set", "insertion.depth_mm=20", "--set", "steering.rotations_mm=[]", "--out", "res"],
                         cwd=tmp_path, preexec_fn=limited, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip() == f"needlesim: error: cannot use {tmp_path / 'res'}: File too large"
    assert sorted(p.name for p in tmp_path.iterdir()) == []      # no staging, no lock, no result


@pytest.mark.parametrize("options, message", [
    ({"n_segments": 2000}, "n_segments must be within [4, 200], got 2000"),
    ({"timestep_s": 1e-9}, "timestep_s must be within [0.0005, 0.02] s, got 1e-09"),
])
def test_bench_options_keep_the_scenario_files_ranges(options, message):
    """bench_options reach the testbed by another road than the file, under the same ranges (a
    2000-segment rod or a nanosecond step would run for hours)."""
    with pytest.raises(needlesim.scenario.ScenarioError) as error:
        needlesim.run("ch6/scenario1", engine="sim", bench_options=options)
    assert str(error.value) == message


@pytest.mark.parametrize("engine", ["model", "sim"])
def test_an_env_pickles_and_copies_into_the_same_episode(engine):
    """pickle and copy.deepcopy of an env mid-episode give an env whose next steps are the
    original's, bit for bit (model engine: the guide's measured-feedback hook was a local lambda,
    which pickle refused; sim engine: MuJoCo's warning records did not pickle, and a copy's NumPy
    views of MuJoCo's arrays were arrays of their own, so its next observation differed by 0.05)."""
    import copy
    import pickle

    import gymnasium

    import needlesim.envs  # noqa: F401

    env = gymnasium.make("needlesim/NeedleSteering-v0", engine=engine).unwrapped
    env.reset(seed=3)
    env.step([0.2, 0.0])
    twins = [pickle.loads(pickle.dumps(env)), copy.deepcopy(env)]
    for action in ([0.3, 0.0], [-0.1, 1.0], [0.0, 0.0]):
        expected = env.step(action)[0]
        for twin in twins:
            np.testing.assert_array_equal(twin.step(action)[0], expected)


@pytest.mark.parametrize("name, overrides, warning", [
    ("ch6/scenario1", {"needle.youngs_modulus_GPa": 1e-300, "insertion.depth_mm": 60.0},
     "implausible result: the tip reaches"),
    ("beyond/target-3d", {"target.y_mm": 1e6, "insertion.depth_mm": 40.0, "target.depth_mm": 40.0,
                          "steering.rotations": []},
     "unreachable target: [target] lies 1e+06 mm off the axis at 40 mm depth"),
    ("ch6/scenario1", {"steering.lateral": [{"start_mm": 20.0, "end_mm": 40.0, "force_N": 1e300}],
                       "insertion.depth_mm": 40.0},
     "saturated command: steering.lateral[0].force_N = 1e+300 N is beyond the guide's 10 N limit"),
])
def test_implausible_results_and_commands_carry_a_warning(name, overrides, warning):
    """A tip beyond the needle's length, a target no needle reaches, a force the guide cannot give:
    the run finishes and says so in its warnings (result.json and stderr)."""
    result = needlesim.run(name, engine="model", overrides=overrides)
    assert any(line.startswith(warning) for line in result.warnings), result.warnings
    plain = {key: value for key, value in overrides.items() if key in ("insertion.depth_mm", "target.depth_mm",
                                                                        "steering.rotations")}
    assert not any(line.startswith(warning.split(":")[0])
                   for line in needlesim.run(name, engine="model", overrides=plain).warnings)


def test_a_stop_signal_inside_an_import_is_delivered_once_the_import_is_done(tmp_path, monkeypatch):
    """A stop raised inside a module's top-level code can be cleared by C code calling back into
    Python (NumPy's lazily imported submodules; a SIGINT 0.1 s into a recorded run was lost that way
    and the run finished with status 0): the handler delivers it again after the import."""
    from needlesim.interrupts import Terminated, handle_stop_signals

    (tmp_path / "swallowing_module.py").write_text(
        "import signal\n"
        "try:\n"
        "    signal.raise_signal(signal.SIGTERM)\n"
        "except BaseException:   # as C code that clears the error would\n"
        "    pass\n"
        "IMPORTED = True\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "swallowing_module", raising=False)
    with pytest.raises(Terminated):
        with handle_stop_signals():
            import swallowing_module
            assert swallowing_module.IMPORTED        # the import itself was not cut
            time.sleep(2.0)                          # the stop comes during this, not after it
            raise AssertionError("the stop signal was lost")
    sys.modules.pop("swallowing_module", None)
