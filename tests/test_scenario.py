"""Scenario loader: defaults, every bundled file, overrides, and one-line errors for bad input."""

import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlesim.scenario import (
    ScenarioError,
    bundled_scenarios,
    load_scenario,
    parse_overrides,
    scenario_from_dict,
    schema_rows,
)
from needlesim.sweep import is_sweep_file, load_sweep


def test_defaults_are_the_thesis_needle_and_bench():
    s = scenario_from_dict({})
    # E I = 200 GPa x 7.86e-14 m^4 (thesis Section 3.2.2)
    assert s.needle.EI_Nm2 == pytest.approx(200e9 * 7.86e-14, rel=1e-3)
    assert s.setup.guide_mm == pytest.approx(36.0 - 9.0)
    assert s.insertion.speed_mm_s == 5.0 and s.insertion.step_mm == 1.0
    assert s.steering.lateral == () and s.steering.rotations_mm == ()


def test_bundled_names_follow_the_pattern():
    names = set(bundled_scenarios())
    expected = {f"ch5/scenario{i}" for i in (1, 2, 3)} | {f"ch6/scenario{i}" for i in range(1, 7)}
    expected |= {f"ch6/control{i}" for i in range(1, 5)} | {"ch6/sensitivity", "ch7/steering"}
    expected |= {f"ch8/identification-{d}mm" for d in (20, 30, 40)} | {f"ch8/prediction-{d}mm" for d in (50, 70)}
    assert expected <= names
    assert any(n.startswith("ch3/") for n in names) and any(n.startswith("ch4/") for n in names)


@pytest.mark.parametrize("name", sorted(bundled_scenarios()))
def test_every_bundled_file_loads_and_names_its_thesis_source(name):
    """The ``beyond/`` scenarios go beyond the thesis (issue 13): they name their literature and
    list published numbers only where it has some."""
    item = load_sweep(name) if is_sweep_file(name) else load_scenario(name)
    assert item.reference, f"{name} must name the thesis table or figure it reproduces"
    assert item.published or name.startswith("beyond/"), f"{name} must list the published numbers"


def test_overrides_including_indexed_list_entries():
    s = load_scenario("ch6/scenario2", parse_overrides(["tissue.tip_force_N=0.3", "steering.lateral[0].force_N=-3.5"]))
    assert s.tissue.tip_force_N == 0.3
    assert s.steering.lateral[0].force_N == -3.5 and s.steering.lateral[0].start_mm == 20.0
    cleared = load_scenario("ch6/scenario2", parse_overrides(["steering.lateral=[]"]))
    assert cleared.steering.lateral == ()
    api = load_scenario("ch6/scenario1", {"steering.lateral": [{"start_mm": 10.0, "end_mm": 140.0, "force_N": -3.5}]})
    assert api.steering.lateral[0].end_mm == 140.0


@pytest.mark.parametrize(
    "data, fragment",
    [
        ({"tissue": {"stifness_kPa": 1.0}}, "unknown key 'tissue.stifness_kPa'"),
        ({"insertion": {"dept_mm": 1.0}}, "did you mean 'insertion.depth_mm'"),
        ({"insertion": {"depth_mm": "deep"}}, "insertion.depth_mm must be a number (mm)"),
        ({"tissue": {"layers": [{"start_mm": 0.0, "stiffness_kPa": -2.0}]}}, "tissue.layers[0].stiffness_kPa must be >= 0"),
        ({"setup": {"guide_to_tissue_mm": 40.0}}, "setup.guide_to_tissue_mm must be < setup.template_to_tissue_mm"),
        ({"insertion": {"depth_mm": 190.0}}, "insertion.depth_mm must be <="),
        ({"experiment": "identification"}, "missing key 'options.stiffness_depth_mm'"),
        ({"experiment": "flying"}, "experiment must be one of"),
        ({"options": {"models": [3]}}, "unknown key 'options.models'"),
        ({"experiment": "estimation", "options": {"models": [7]}}, "options.models[0] must be one of"),
        ({"steering": {"lateral": [{"start_mm": 50.0, "end_mm": 20.0}]}}, "steering.lateral[0].end_mm must be >"),
        ({"tissue": {"layers": [{"start_mm": 5.0}]}}, "tissue.layers[0].start_mm must be 0"),
        ({"insertion": {"speed_mm_s": math.nan}}, "insertion.speed_mm_s must be a finite number"),
        ({"tissue": {"path_rule": "tip_heading", "cutting_offset_mm": 1.0}},
         "tissue.cutting_offset_mm must be 0 mm unless tissue.path_rule = 'tip_relaxation'"),
        ({"tissue": {"cutting_offset_mm": 25.0}}, "tissue.cutting_offset_mm must be within [0, 20] mm"),
        ({"tissue": {"path_relaxation_mm": 0.0}}, "tissue.path_relaxation_mm must be within [0.1, 1000] mm"),
    ],
)
def test_bad_values_name_the_key(data, fragment):
    with pytest.raises(ScenarioError) as error:
        scenario_from_dict(data)
    assert fragment in str(error.value)
    assert "\n" not in str(error.value)


def test_unknown_scenario_name_suggests_the_closest():
    with pytest.raises(ScenarioError, match="did you mean 'ch6/scenario3'"):
        load_scenario("ch6/scenari3")


def test_bad_override_syntax():
    with pytest.raises(ScenarioError, match="--set expects key=value"):
        parse_overrides(["tissue.tip_force_N"])
    with pytest.raises(ScenarioError, match="beyond the 0 entries"):
        load_scenario("ch6/scenario1", {"steering.lateral[0].force_N": 1.0})


def test_schema_rows_cover_every_key():
    keys = {row[0] for row in schema_rows()}
    for key in ("needle.length_mm", "setup.template_to_tissue_mm", "tissue.layers[].stiffness_kPa",
                "steering.lateral[].force_N", "options.stiffness_depth_mm", "options.threshold_mm"):
        assert key in keys


_values = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                    st.text(max_size=8), st.lists(st.floats(allow_nan=False), max_size=3))


@settings(max_examples=300, deadline=None)
@given(
    section=st.sampled_from(["needle", "setup", "tissue", "insertion", "steering", "options", "bogus"]),
    key=st.sampled_from(["length_mm", "template_to_tissue_mm", "guide_to_tissue_mm", "layers", "tip_force_N",
                         "depth_mm", "speed_mm_s", "pre_insertion_mm", "rotations_mm", "lateral", "kind", "x"]),
    value=_values,
)
def test_fuzzed_input_either_loads_or_raises_scenario_error(section, key, value):
    """Any single bad key/value gives a ScenarioError (never another exception); good ones load."""
    data = {section: {key: value}} if value is not None else {section: key}
    try:
        s = scenario_from_dict(data)
    except ScenarioError as error:
        assert str(error) and "\n" not in str(error)
    else:
        assert s.insertion.depth_mm > 0


def test_readme_documents_every_schema_key():
    """The schema table (docs/schema.md) has a row per key, as schema_rows() gives it (default, unit, range)."""
    readme = (Path(__file__).resolve().parents[1] / "docs" / "schema.md").read_text(encoding="utf-8").splitlines()
    missing = [row[0] for row in schema_rows() if f"| `{row[0]}` | `{row[1]}` | {row[2]} | {row[3]} |" not in readme]
    assert not missing, f"docs/schema.md lacks or misstates {missing}"


def test_a_source_checkout_finds_its_scenarios_and_scene_beside_the_package(monkeypatch):
    """Imported from the repository as it is (python -m pytest or a Ray worker at its root) there are
    no needlesim.scenarios / needlesim.sim subpackages: the folders beside the package are used."""
    from importlib import resources

    import needlesim.bundled
    from needlesim.scene import scene_path

    installed = sorted(bundled_scenarios())
    real_files = resources.files

    def source_tree(package):
        if package in ("needlesim.scenarios", "needlesim.sim"):
            raise ModuleNotFoundError(f"No module named {package!r}")
        return real_files(package)

    root = Path(__file__).resolve().parents[1]            # the checkout these tests are in
    monkeypatch.setattr(needlesim.bundled.resources, "files", source_tree)
    monkeypatch.setattr(needlesim.bundled, "__file__", str(root / "needlesim" / "bundled.py"))
    assert needlesim.bundled.bundled_folder("scenarios") == root / "scenarios"
    assert scene_path() == root / "sim" / "testbed.xml" and scene_path().is_file()
    assert sorted(bundled_scenarios()) == installed
    assert load_scenario("ch6/scenario3").name == load_scenario(str(root / "scenarios" / "ch6" / "scenario3.toml")).name


def test_needlesim_imported_from_the_checkout_lists_and_loads_its_scenarios():
    """``python -m pytest`` or a Ray worker at the repository root imports the source tree."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    code = ("import needlesim, needlesim.scene as scene; from needlesim.scenario import bundled_scenarios; "
            "print(needlesim.__file__); print(len(bundled_scenarios())); print(scene.scene_path().is_file()); "
            "print(needlesim.load_scenario('ch6/scenario3').name)")
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, PYTHONPATH=str(root)))
    assert out.returncode == 0, out.stderr
    where, count, scene, name = out.stdout.split()
    assert Path(where).resolve() == root / "needlesim" / "__init__.py"
    assert int(count) == len(bundled_scenarios()) and scene == "True" and name == load_scenario("ch6/scenario3").name
