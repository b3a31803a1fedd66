"""Run results: the :class:`RunResult` container, shape metrics, and writing a result directory.

``result.json`` layout (keys other scripts rely on):

* ``scenario``, ``engine``, ``reference`` (thesis table/figure), ``scenario_settings`` (every key);
* ``series``: equal-length lists, at least ``depth_mm``, ``tip_mm``, ``lateral_force_N``,
  ``bevel_sign``; experiments add their own (``estimate_tip_mm``, ...);
* ``final_shape``: ``z_mm`` (from the clamp, see :mod:`needlesim.conventions`) and ``u_mm``;
* ``metrics``: ``tip_final_mm``, ``max_abs_shape_mm``, ``area_mm2`` and experiment metrics;
* ``comparison``: rows ``{quantity, published, ours, difference}``, one per number in the
  scenario's ``[published]`` table, matched to ``metrics`` by key (:func:`build_comparison`).

A result directory is written to a temporary sibling and renamed into place only when complete,
so an interrupted or failed run never leaves a directory that looks finished.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class RunResult:
    """What one run produced; ``series``, ``final_shape`` and ``metrics`` match ``result.json``."""

    scenario: str
    engine: str
    reference: str = ""
    series: dict[str, list] = field(default_factory=dict)
    final_shape: dict[str, list] = field(default_factory=dict)
    metrics: dict[str, object] = field(default_factory=dict)
    comparison: list[dict] = field(default_factory=list)
    settings: dict = field(default_factory=dict)
    extra_series: dict[str, dict[str, list]] = field(default_factory=dict)
    """Further named curves that do not share the main depth axis (e.g. the fit-run of Chapter 4)."""

    def to_json(self) -> dict:
        return _plain(
            {
                "scenario": self.scenario,
                "engine": self.engine,
                "reference": self.reference,
                "series": self.series,
                "final_shape": self.final_shape,
                "metrics": self.metrics,
                "comparison": self.comparison,
                "extra_series": self.extra_series,
                "scenario_settings": self.settings,
            }
        )


def _plain(value):
    """JSON-safe copy: numpy to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def flatten(table: dict, prefix: str = "") -> dict[str, object]:
    """``{"tip_mm_at": {"60": 1.0}}`` -> ``{"tip_mm_at.60": 1.0}``."""
    flat = {}
    for key, value in table.items():
        if isinstance(value, dict):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def build_comparison(published: dict, metrics: dict) -> list[dict]:
    """One row per published number: ``{quantity, published, ours, difference}``.

    Published values are matched to metrics by their (flattened, dotted) key; a published number
    the run does not reproduce keeps ``ours = None`` so the report still shows it.
    """
    ours = flatten(metrics)
    rows = []
    for key, value in flatten(published).items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        mine = ours.get(key)
        mine = float(mine) if isinstance(mine, (int, float)) and not isinstance(mine, bool) else None
        rows.append({"quantity": key, "published": float(value), "ours": mine,
                     "difference": None if mine is None else mine - float(value)})
    return rows


def shape_metrics(z_mm, u_mm, entry_mm: float) -> dict[str, float]:
    """Metrics of a final needle shape (Table 5.2 style).

    ``max_abs_shape_mm``: max |u| over the inserted part (z >= entry_mm);
    ``area_mm2``: |A_e|, the area between the shape and the straight line over the inserted part,
    integral of |u| dz (trapezoidal rule on the given samples);
    ``tip_final_mm``: u at the last sample (the tip).
    """
    z = np.asarray(z_mm, dtype=float)
    u = np.asarray(u_mm, dtype=float)
    inside = z >= entry_mm - 1e-9
    zi, ui = z[inside], np.abs(u[inside])
    area = float(np.sum(0.5 * (ui[1:] + ui[:-1]) * np.diff(zi))) if zi.size > 1 else 0.0
    return {
        "tip_final_mm": float(u[-1]),
        "max_abs_shape_mm": float(ui.max()) if ui.size else 0.0,
        "area_mm2": area,
    }


def write_result_dir(payload: dict, out_dir: str | Path, json_name: str = "result.json",
                     write_files=None) -> Path:
    """Write ``payload`` as ``json_name`` into ``out_dir``, atomically; ``write_files``, a callable
    taking the (staging) directory, may add more files (figures, pages).

    Everything is written into a temporary directory beside ``out_dir`` which replaces ``out_dir``
    only once complete; on any error (or Ctrl-C) the temporary directory is removed.
    """
    out = Path(out_dir).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        with open(staging / json_name, "w", encoding="utf-8") as handle:
            json.dump(_plain(payload), handle, indent=1)
        if write_files is not None:
            write_files(staging)
        if out.exists():
            shutil.rmtree(out)
        os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out
