"""The ``needlesim`` console command, run as a user would (a subprocess of the installed script)."""

import os
import shutil
import subprocess
import sys

import pytest
from outside_policy import pythonpath_with, write_policy_module  # see tests/outside_policy.py

import needlesim


def needlesim_cmd(*args, cwd=None, env=None):
    exe = shutil.which("needlesim") or None
    command = [exe, *args] if exe else [sys.executable, "-m", "needlesim", *args]
    return subprocess.run(command, capture_output=True, text=True, cwd=cwd, env=env, timeout=300)


def test_version_and_help():
    version = needlesim_cmd("--version")
    assert version.returncode == 0 and needlesim.__version__ in version.stdout
    helptext = needlesim_cmd("--help")
    assert helptext.returncode == 0
    for command in ("demo", "list", "run", "sweep", "view", "evaluate"):
        assert command in helptext.stdout


def test_demo_prints_the_three_chapters():
    result = needlesim_cmd("demo")
    assert result.returncode == 0, result.stderr
    for fragment in ("Chapter 3", "Model 5 estimate", "Chapter 4", "Chapter 5"):
        assert fragment in result.stdout


def test_list_shows_bundled_scenarios_with_references():
    result = needlesim_cmd("list")
    assert result.returncode == 0, result.stderr
    assert "ch6/scenario3" in result.stdout and "Table 6.1" in result.stdout


def test_list_gives_each_file_the_kind_the_schema_loader_gives_it():
    """`needlesim list` reads the TOML without the schema (needlesim.bundled.file_kind): every row's
    kind is what load_sweep / load_scenario make of the file."""
    from needlesim.scenario import bundled_scenarios, load_scenario
    from needlesim.sweep import is_sweep_file

    listed = dict(line.split()[:2] for line in needlesim_cmd("list").stdout.splitlines())
    assert sorted(listed) == sorted(bundled_scenarios())
    for name, kind in listed.items():
        assert kind == ("sweep" if is_sweep_file(name) else load_scenario(name).experiment), name
    assert {"sweep", "insertion", "estimation", "bicycle"} <= set(listed.values())


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["run", "ch6/scenari3"], "did you mean 'ch6/scenario3'"),
        (["run", "ch6/scenario3", "--set", "tissue.layers[0].stiffness_kPa=-1"], "stiffness_kPa must be >= 0"),
        (["run", "ch6/scenario3", "--set", "tissue.tip_forse_N=1"], "unknown key 'tissue.tip_forse_N'"),
        (["run", "ch6/scenario3", "--engine", "warp"], "engine must be one of"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, fragment, tmp_path):
    result = needlesim_cmd(*args, "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert result.returncode == 2
    assert fragment in result.stderr
    assert result.stderr.strip().count("\n") == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()


def test_evaluate_prints_the_baseline_table():
    result = needlesim_cmd("evaluate", "bangbang", "--episodes", "2", "--workers", "1")
    assert result.returncode == 0, result.stderr
    for metric in ("abs_tip_final_mm", "area_mm2", "max_abs_shape_mm", "rotations", "peak_abs_force_N"):
        assert metric in result.stdout
    bad = needlesim_cmd("evaluate", "magic")
    assert bad.returncode == 2 and "controller_name must be one of" in bad.stderr


def test_evaluate_runs_an_outside_policy_by_module_and_attribute(tmp_path):
    module = write_policy_module(tmp_path)
    env = {**os.environ, "PYTHONPATH": pythonpath_with(tmp_path)}
    args = ("--engine", "model", "--episodes", "2", "--seed", "4", "--workers", "2")
    outside = needlesim_cmd("evaluate", f"{module}:wrapped_bangbang", *args, env=env)
    builtin = needlesim_cmd("evaluate", "bangbang", *args)
    assert outside.returncode == 0, outside.stderr
    assert outside.stdout.splitlines()[0] == (f"{module}:wrapped_bangbang on needlesim/NeedleSteering-v0, "
                                              "2 episodes (seeds 4..5)")
    assert outside.stdout.splitlines()[1:] == builtin.stdout.splitlines()[1:]      # the same table
    lateral = needlesim_cmd("evaluate", f"{module}:ConstantPush", "--env", "needlesim/NeedleSteeringLateral-v0",
                            "--engine", "model", "--episodes", "1", "--workers", "1", env=env)
    assert lateral.returncode == 0 and "on needlesim/NeedleSteeringLateral-v0, 1 episodes" in lateral.stdout
    for name, fragment in ((f"{module}:nan_on_fifth_step", "episode seed 4, step 5: action must be finite"),
                           (f"{module}:no_act", "has no act(observation) method and is not a function"),
                           (f"{module}:missing", f"'{module}' has no attribute 'missing'"),
                           ("no_such_module_here:make", "cannot import 'no_such_module_here'"),
                           (f"{module}:", "an outside policy is module:attribute")):
        bad = needlesim_cmd("evaluate", name, *args, env=env)
        assert bad.returncode == 2 and fragment in bad.stderr, bad.stderr
        assert bad.stderr.startswith("needlesim: error: ") and bad.stderr.strip().count("\n") == 0
