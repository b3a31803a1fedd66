"""Where the bundled data lives: the scenario files and the MuJoCo scene.

The repository keeps them at its root, ``scenarios/`` and ``sim/`` (the project's layout), and the
wheel ships them inside the package as ``needlesim.scenarios`` and ``needlesim.sim``
(``pyproject.toml``'s ``package-dir``), which an installed or editable needlesim finds through
:mod:`importlib.resources`. A source checkout imported as it is (``python -m pytest`` or a script
run from the repository root, a Ray worker started there) has no such subpackages: there the
folders beside the package are the bundled data.

What kind of file a scenario file is (:func:`file_kind`) is decided here too, from its parsed TOML
alone, so that ``needlesim list`` can say it without importing the schema (NumPy and the rest):
:mod:`needlesim.scenario` takes its ``experiment`` default and :mod:`needlesim.sweep` its test for
a sweep file from this module.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any


DEFAULT_EXPERIMENT = "insertion"
"""The ``experiment`` of a scenario file that names none (the schema's default)."""

SWEEP_TABLE = "grid"
"""The table that makes a file a sweep (one run per grid point) rather than a scenario."""


def file_kind(data: dict) -> str:
    """``"sweep"`` for a sweep file's parsed TOML ``data`` (it has a :data:`SWEEP_TABLE` table),
    otherwise the scenario's ``experiment`` (:data:`DEFAULT_EXPERIMENT` when it names none)."""
    return "sweep" if SWEEP_TABLE in data else data.get("experiment", DEFAULT_EXPERIMENT)


def bundled_folder(name: str):
    """The bundled folder ``name`` (``"scenarios"`` or ``"sim"``): ``needlesim.<name>``'s resources,
    or in a source checkout the repository's ``<name>/`` (module docstring)."""
    try:
        return resources.files(f"needlesim.{name}")
    except ModuleNotFoundError:
        folder = Path(__file__).resolve().parent.parent / name
        if not folder.is_dir():
            raise
        return folder


def bundled_scenarios() -> dict[str, Any]:
    """Bundled scenario names (``ch6/scenario3``) mapped to their resource files, sorted by name
    (folders whose names start with ``_`` or ``.`` are not scenarios)."""
    found = {}

    def walk(folder, prefix):
        for entry in folder.iterdir():
            if entry.is_dir() and not entry.name.startswith(("_", ".")):
                walk(entry, f"{prefix}{entry.name}/")
            elif entry.name.endswith(".toml"):
                found[f"{prefix}{entry.name[:-5]}"] = entry

    walk(bundled_folder("scenarios"), "")
    return dict(sorted(found.items()))
