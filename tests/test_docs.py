"""The README and docs/ as a new user reads them: every Python block runs as written in a fresh
interpreter, every `needlesim ...` command line parses, the schema example is the bundled file's,
every relative link resolves.

Blocks that import stable-baselines3 run only where the `rl` extra is installed (CI does not
install it). Each block runs in its own interpreter from an empty working folder, so a block that
forgets an import or relies on the repository as its working folder fails.
"""

from __future__ import annotations

import importlib.util
import itertools
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import needlesim
from needlesim.cli import build_parser
from needlesim.scenario import read_scenario_data, scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)


def blocks(language: str) -> list[tuple[str, str]]:
    """(page:line, code) of every fenced block of ``language`` in the pages."""
    found = []
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        for match in FENCE.finditer(text):
            if match.group(1) == language:
                line = text.count("\n", 0, match.start()) + 1
                found.append((f"{page.relative_to(ROOT)}:{line}", match.group(2)))
    return found


PYTHON_BLOCKS = blocks("python")


def test_the_pages_have_examples():
    assert len(PYTHON_BLOCKS) >= 6 and len(blocks("toml")) == 1


@pytest.mark.parametrize("where, code", PYTHON_BLOCKS, ids=[where for where, _ in PYTHON_BLOCKS])
def test_python_block_runs_as_written(where, code, tmp_path):
    if "stable_baselines3" in code and importlib.util.find_spec("stable_baselines3") is None:
        pytest.skip("stable-baselines3 is not installed (the rl extra)")
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "MPLBACKEND": "Agg"})
    assert done.returncode == 0, f"{where}:\n{done.stderr[-2000:]}"


def command_lines() -> list[tuple[str, str]]:
    """Every ``needlesim`` command of a shell block, a bare block or an indented block."""
    found = []

    def add(where, line):
        for command in re.split(r"&&|;", line.split(" #")[0]):
            words = shlex.split(command)
            while words and "=" in words[0] and not words[0].startswith("-"):   # VAR=value prefixes
                words.pop(0)
            if words and words[0] == "needlesim":
                found.append((where, " ".join(shlex.quote(w) for w in words)))

    for language in ("bash", "sh", ""):
        for where, code in blocks(language):
            for line in code.splitlines():
                add(where, line)
    for page in PAGES:
        for number, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
            if line.startswith("    ") and "needlesim " in line and not line.lstrip().startswith(("|", "`", "-", "*")):
                add(f"{page.relative_to(ROOT)}:{number}", line.strip())
    return found


COMMANDS = command_lines()
EXAMPLE = {"SCENARIO": "ch6/scenario3", "FILE": "ch6/sensitivity", "FILE.rrd": "x.rrd", "N": "2", "DIR": "out",
           "CONTROLLER|MODULE:ATTR": "none", "ENV_ID": "needlesim/NeedleSteering-v0",
           "key=value": "tissue.tip_force_N=0.3"}
"""A value for each placeholder of the command synopsis."""


def example_arguments(words: list[str]) -> list[str]:
    """The synopsis's words with its placeholders filled and each ``[--option VALUE|OTHER]`` given
    with its first alternative."""
    text = re.sub(r"\[(--[\w-]+)(?: ([^\]]+))?\]", lambda m: f"{m.group(1)} {m.group(2) or ''}", " ".join(words))
    out = []
    for word in text.replace("...", "").split():
        word = EXAMPLE.get(word, word)
        out.append(word.split("|")[0] if "|" in word and not word.startswith("-") else word)
    return out


@pytest.mark.parametrize("where, command", COMMANDS, ids=[f"{w} {c}" for w, c in COMMANDS])
def test_documented_command_line_parses(where, command):
    """As written, or for the synopsis with an example value per placeholder (``example_arguments``)."""
    words = shlex.split(command)[1:]
    build_parser().parse_args(example_arguments(words))


def test_schema_example_is_the_bundled_scenario():
    """The README's abridged TOML is a valid scenario, and every key it sets has the bundled file's value."""
    (where, text), = blocks("toml")
    example = tomllib.loads(text)
    published = example.pop("published")
    built = scenario_from_dict(example).to_dict()   # valid as written
    bundled = needlesim.load_scenario("ch6/scenario3").to_dict()

    def keys(table, prefix=()):
        for name, value in table.items():
            yield from keys(value, (*prefix, name)) if isinstance(value, dict) else [(*prefix, name)]

    for key in keys(example):
        ours, theirs = built, bundled
        for part in key:
            ours, theirs = ours[part], theirs[part]
        assert ours == theirs, (where, ".".join(key), ours, theirs)
    raw, _ = read_scenario_data("ch6/scenario3")
    assert published == raw["published"]


def test_relative_links_resolve():
    missing = []
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text(encoding="utf-8")):
            if not re.match(r"[a-z]+://", target) and not (page.parent / target).exists():
                missing.append(f"{page.relative_to(ROOT)} -> {target}")
    assert not missing, missing


def _expand_braces(pattern: str) -> list[str]:
    """Every name a table row's ``{a,b}`` groups stand for (``x{1,2}-{3,4}``: four names)."""
    parts = re.split(r"\{([^{}]*)\}", pattern)
    choices = [[part] if i % 2 == 0 else part.split(",") for i, part in enumerate(parts)]
    return ["".join(combination) for combination in itertools.product(*choices)]


def test_expand_braces():
    assert _expand_braces("a{1,2}-{x,y}") == ["a1-x", "a1-y", "a2-x", "a2-y"]
    assert _expand_braces("ch6/scenario1") == ["ch6/scenario1"]


def test_the_readmes_scenario_table_lists_every_bundled_scenario_as_its_file_says():
    """Each bundled scenario or sweep in exactly one row (a row's ``{a,b}`` groups stand for one
    file each), none extra, with the file's experiment and (thesis scenarios) its reference, so the
    table cannot drift from scenarios/."""
    from needlesim.scenario import bundled_scenarios, load_scenario
    from needlesim.sweep import is_sweep_file, load_sweep

    rows, names = {}, []
    for line in (ROOT / "README.md").read_text().splitlines():
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        if len(cells) == 3 and cells[0].startswith("`") and cells[0].endswith("`") and "/" in cells[0]:
            for name in _expand_braces(cells[0].strip("`")):
                names.append(name)
                rows[name] = (cells[1], cells[2])
    assert sorted(names) == sorted(bundled_scenarios())
    for name, (experiment, reference) in rows.items():
        if is_sweep_file(name):
            assert experiment == "sweep", name
            expected = load_sweep(name).reference
        else:
            scenario = load_scenario(name)
            assert experiment == scenario.experiment, name
            expected = scenario.reference
        if name.startswith("beyond/"):
            assert reference.startswith("beyond the thesis"), name
        else:
            assert reference == expected, name
