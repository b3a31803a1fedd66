"""Property-based fuzz of the scenario loader, ``--set`` and the CLI (issue 11).

The property everywhere: whatever the input, the loader either returns a validated scenario or
raises :class:`ScenarioError` (a ``ValueError``) whose message is one line; the CLI either
succeeds or exits 2 with one ``needlesim: error:`` line, never a traceback, and writes nothing
outside the result directory it was given. Small ``max_examples`` keep the suite under a minute.
"""

import math
import string
import tomllib

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from needlesim.cli import main
from needlesim.scenario import ScenarioError, load_scenario, parse_overrides, scenario_from_dict, schema_rows

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
KEYS = [row[0].replace("[]", "[0]") for row in schema_rows()]

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(), st.integers(min_value=10**300, max_value=10**400),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(
    st.sampled_from(["start_mm", "end_mm", "force_N", "stiffness_kPa", "x"]), inner, max_size=3), max_leaves=8)


def _one_line(error: Exception) -> None:
    assert isinstance(error, ScenarioError), repr(error)
    assert "\n" not in str(error) and len(str(error)) < 600, str(error)


@FUZZ
@given(st.dictionaries(st.sampled_from(KEYS), values, max_size=4))
def test_loader_validates_or_names_the_key(overrides):
    try:
        scenario = load_scenario("ch6/scenario3", overrides)
    except ValueError as error:
        _one_line(error)
        return
    for key in ("depth_mm", "speed_mm_s", "step_mm"):
        assert math.isfinite(getattr(scenario.insertion, key))


@FUZZ
@given(st.text(alphabet=string.printable + "\u00e9\u2028", max_size=40))
def test_set_values_parse_whole_or_not_at_all(text):
    try:
        parsed = parse_overrides([f"tissue.tip_force_N={text}"])["tissue.tip_force_N"]
    except ValueError as error:
        _one_line(error)
        return
    try:
        whole = tomllib.loads(f"v = {text.strip()}")
    except (tomllib.TOMLDecodeError, ValueError, RecursionError):
        assert parsed == text.strip()          # a bare word, kept whole
        return
    assert set(whole) == {"v"}, whole          # nothing after the value was dropped
    assert whole["v"] == parsed or parsed != parsed   # (NaN is not equal to itself)


@FUZZ
@given(st.text(max_size=200))
def test_any_toml_text_is_loaded_or_refused_in_one_line(text):
    try:
        data = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, ValueError, RecursionError):
        return  # the file reader reports these itself (tests/test_hostile.py)
    try:
        scenario_from_dict(data)
    except ValueError as error:
        _one_line(error)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(KEYS), st.text(string.printable, max_size=16)), max_size=3),
       st.sampled_from([[], ["--runs", "0"], ["--runs", "x"], ["--engine", "warp"]]))
def test_cli_succeeds_or_exits_2_with_one_line(tmp_path_factory, capsys, assignments, extra):
    folder = tmp_path_factory.mktemp("cli")
    args = ["run", "ch6/scenario1", "--engine", "model", "--out", str(folder / "o"), *extra]
    for key, text in assignments:
        args += ["--set", f"{key}={text}"]
    try:
        code = main(args)
    except SystemExit as exit_:          # argparse: usage line + error, status 2
        code = exit_.code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if code == 0:
        assert (folder / "o" / "result.json").is_file()
    else:
        assert code == 2, err
        assert err.strip().splitlines()[-1].startswith(("needlesim: error:", "usage:", "needlesim run: error:")), err
        assert not (folder / "o").exists()
    assert sorted(p.name for p in folder.iterdir()) in ([], ["o"])
