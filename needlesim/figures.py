"""The PNG figure of a run, laid out like the thesis's: tip trajectory against depth, final shape.

Uses matplotlib's non-interactive Agg backend, so it works headless.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from needlesim.results import RunResult


def _published_points(published: dict, key: str) -> tuple[np.ndarray, np.ndarray]:
    table = published.get(key, {})
    if not isinstance(table, dict) or not table:
        return np.empty(0), np.empty(0)
    depths = np.array([float(k) for k in table])
    values = np.array([float(v) for v in table.values()])
    order = np.argsort(depths)
    return depths[order], values[order]


def save_run_figure(result: RunResult, path: str | Path, published: dict | None = None) -> None:
    """Two panels: every ``*tip_mm`` series against depth (with published ``tip_mm_at`` points), and
    the final shape ``u(z)``. Written to ``path`` as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_tip, ax_shape) = plt.subplots(2, 1, figsize=(7.0, 7.0), constrained_layout=True)
    depth = np.asarray(result.series.get("depth_mm", []), dtype=float)
    for name, values in result.series.items():
        if name.endswith("tip_mm") and len(values) == len(depth):
            label = "tip (ground truth)" if name == "tip_mm" else name.removesuffix("_tip_mm").replace("_", " ")
            ax_tip.plot(depth, np.asarray(values, dtype=float), lw=2 if name == "tip_mm" else 1.2, label=label)
    d_pub, u_pub = _published_points(published or {}, "tip_mm_at")
    if d_pub.size:
        ax_tip.plot(d_pub, u_pub, "ko", ms=5, label="thesis (published)")
    ax_tip.axhline(0.0, color="0.6", lw=0.8)
    ax_tip.set_xlabel("insertion depth d [mm]")
    ax_tip.set_ylabel("tip deflection u_t [mm]")
    ax_tip.set_title(f"{result.scenario} ({result.engine} engine) {result.reference}".strip())
    ax_tip.legend(loc="best", fontsize=8)
    if result.final_shape:
        ax_shape.plot(result.final_shape["z_mm"], result.final_shape["u_mm"], lw=2, label="final shape")
        ax_shape.axhline(0.0, color="0.6", lw=0.8)
        ax_shape.legend(loc="best", fontsize=8)
    ax_shape.set_xlabel("z from the clamp [mm]")
    ax_shape.set_ylabel("deflection u [mm]")
    fig.savefig(path, dpi=110)
    plt.close(fig)
