"""Figure of ``beyond/pubic-arch`` on the MuJoCo testbed: the planned needle passing the arch.

Run: ``python benchmarks/pubic_arch_figure.py`` (about 20 s on 2 cores); writes
``docs/pubic_arch.png`` and prints the runs' target errors and minimum clearances. Two testbed
runs of the scenario, with its planned steering (``benchmarks/plan_pubic_arch.py``) and without
any steering: left, the template view (the transverse plane, template coordinates of the
conventions) of the final needle, each point of it where it lies at its depth, with the arch's
section at its own depth (the ramus's axis lies in that plane) and its 1 mm margin; right, the
needle's clearance to the arch (``needlesim.obstacles``: needle surface to bone surface minus
the margin) at every physics step against the insertion depth.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from needlesim import load_scenario  # noqa: E402
from needlesim.obstacles import polyline_distance_mm, solid  # noqa: E402
from needlesim.testbed import Testbed  # noqa: E402

OUT = Path(__file__).resolve().parent.parent / "docs" / "pubic_arch.png"


def template_mm(bench: Testbed) -> np.ndarray:
    """The needle's vertices in template coordinates (x, y, depth below the surface) [mm]."""
    p = bench.polyline_m() * 1e3
    p[:, 2] -= bench.scene.geometry.surface_z_m * 1e3
    return p


def run(scenario):
    bench = Testbed(scenario, ultrasound=False)
    bench.reset(seed=0)
    arch = scenario.obstacles[0]
    shape, radius = solid(arch), 0.5 * scenario.needle.outer_diameter_mm
    depth, clearance = [], []

    def hook(b):
        depth.append(b.depth_mm)
        clearance.append(polyline_distance_mm(shape, template_mm(b)) - radius - arch.clearance_mm)

    bench.on_step = hook
    bench.run()
    tip = template_mm(bench)[-1]
    target = np.array([scenario.target.x_mm, scenario.target.y_mm, scenario.target.depth_mm])
    return template_mm(bench), np.array(depth), np.array(clearance), float(np.linalg.norm(tip - target))


def arch_section(arch, widen_mm: float = 0.0) -> np.ndarray:
    """The arch cylinder's section in the transverse plane of its axis (a rectangle, radius
    ``R + widen_mm`` either side of the axis), as a closed outline of (x, y) [mm]."""
    c, a = np.array(arch.center_mm[:2]), np.array(arch.axis[:2], float)
    a /= np.linalg.norm(a)
    n = np.array([-a[1], a[0]]) * (arch.radius_mm + widen_mm)
    h = 0.5 * arch.length_mm * a
    return np.array([c + h + n, c - h + n, c - h - n, c + h - n, c + h + n])


def main() -> None:
    planned = load_scenario("beyond/pubic-arch")
    unsteered = load_scenario("beyond/pubic-arch", {"steering.rotations": [], "steering.lateral": []})
    runs = {"planned steering": run(planned), "no steering": run(unsteered)}
    arch, target = planned.obstacles[0], planned.target
    fig, axes = plt.subplots(1, 2, figsize=(10.5, 4.4), constrained_layout=True)
    colours = {"planned steering": "tab:blue", "no steering": "tab:red"}
    ax = axes[0]
    bone, margin = arch_section(arch), arch_section(arch, arch.clearance_mm)
    ax.fill(bone[:, 0], bone[:, 1], color="0.8", label=f"pubic arch at {arch.center_mm[2]:g} mm depth")
    ax.plot(margin[:, 0], margin[:, 1], color="0.5", ls="--", lw=0.8, label=f"{arch.clearance_mm:g} mm margin")
    for label, (shape, *_rest) in runs.items():
        inside = shape[:, 2] >= 0.0
        ax.plot(shape[inside, 0], shape[inside, 1], color=colours[label], label=f"needle, {label}")
        at_arch = np.interp(arch.center_mm[2], shape[:, 2], shape[:, 0]), np.interp(arch.center_mm[2], shape[:, 2], shape[:, 1])
        ax.plot(*at_arch, "o", color=colours[label], ms=5)
    ax.plot(target.x_mm, target.y_mm, "k*", ms=11, label=f"target at {target.depth_mm:g} mm")
    ax.set_xlim(-4, 12)
    ax.set_ylim(-4, 12)
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm] (template view; dots: the needle at the arch's depth)")
    ax.set_ylabel("y [mm]")
    ax.legend(loc="upper right", fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[1]
    for label, (_, depth, clearance, error) in runs.items():
        ax.plot(depth, clearance, color=colours[label],
                label=f"{label}: min {clearance.min():.2f} mm, target error {error:.2f} mm")
        print(f"{label}: min clearance {clearance.min():.3f} mm, target error {error:.3f} mm")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("insertion depth [mm]")
    ax.set_ylabel("clearance to the arch beyond the 1 mm margin [mm]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle("beyond/pubic-arch on the MuJoCo testbed")
    fig.savefig(OUT, dpi=110)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
