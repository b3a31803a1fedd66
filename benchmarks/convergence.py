"""Convergence tables of both engines on every bench kind (docs/testbed.md, "Convergence").

For each bench kind (template without and with guide force, with a rotation, with two layers;
base-clamped) prints the tip deflection [mm] at the thesis depths for the default resolution and
for each refinement, and the largest change from the default:

* sim engine (MuJoCo testbed): twice the segments, half the time step, half the cut path's
  recording interval (``needlesim.testbed.PATH_RESOLUTION_MM``), half the insertion speed (half
  the depth advanced per physics step);
* model engine (the energy-model bench): half and a quarter of its step (``model.max_step_mm``,
  the longest depth advance it solves at once, its cut-path interval), and half its time step (the
  sensors' and the guide controller's sample period).

The targets of the ground-truth issue: changes of at most 0.05 mm on the template benches and 1 %
on the base-clamped bench. Run as ``python benchmarks/convergence.py [sim] [model]`` (both by default, about 2 minutes on
2 cores); prints Markdown.
"""

from __future__ import annotations

import sys

import numpy as np

import needlesim
import needlesim.testbed as testbed_module
from needlesim import load_scenario
from needlesim.testbed import Testbed

BENCHES = {
    "template, no guide force (ch6/scenario1)": "ch6/scenario1",
    "template, guide force (ch6/scenario2)": "ch6/scenario2",
    "template, guide force + rotation (ch6/scenario3)": "ch6/scenario3",
    "template, two layers (ch6/scenario5)": "ch6/scenario5",
    "base-clamped (ch3/sec322-tissue1-20mm_s)": "ch3/sec322-tissue1-20mm_s",
}
DEPTHS_MM = (30.0, 60.0, 90.0, 120.0, 140.0)


def sim_tips(name: str, overrides: dict | None = None, path_scale: float = 1.0, **knobs) -> np.ndarray:
    scenario = load_scenario(name, overrides or {})
    saved = testbed_module.PATH_RESOLUTION_MM
    testbed_module.PATH_RESOLUTION_MM = saved * path_scale
    try:
        bench = Testbed(scenario, ultrasound=False, **knobs)
        bench.reset(seed=0)
        record = bench.run().arrays()
    finally:
        testbed_module.PATH_RESOLUTION_MM = saved
    depths = [d for d in DEPTHS_MM if d <= record["depth_mm"][-1]]
    return np.interp(depths, record["depth_mm"], record["tip_y_mm"])


def model_tips(name: str, overrides: dict | None = None, **knobs) -> np.ndarray:
    result = needlesim.run(load_scenario(name, overrides or {}), engine="model", bench_options=knobs or None)
    depth, tip = np.asarray(result.series["depth_mm"]), np.asarray(result.series["tip_mm"])
    return np.interp([d for d in DEPTHS_MM if d <= depth[-1]], depth, tip)


def table(title: str, rows: dict[str, np.ndarray], base_clamped: bool) -> str:
    default = rows["default"]
    depths = DEPTHS_MM[:default.size]
    lines = [f"**{title}**", "", "| run | " + " | ".join(f"{d:g} mm" for d in depths) + " | max change |",
             "|---|" + "---|" * (len(depths) + 1)]
    for label, tips in rows.items():
        change = np.max(np.abs(tips - default))
        unit = f"{100 * change / np.max(np.abs(default)):.2f} %" if base_clamped else f"{change:.3f} mm"
        lines.append(f"| {label} | " + " | ".join(f"{t:.3f}" for t in tips) + f" | {'' if label == 'default' else unit} |")
    return "\n".join(lines) + "\n"


def sim_table(title: str, name: str, scenario, base_clamped: bool) -> str:
    sim = {
        "default": sim_tips(name),
        "2x segments": sim_tips(name, n_segments=2 * scenario.sim.n_segments),
        "dt / 2": sim_tips(name, timestep_s=scenario.sim.timestep_s / 2),
        "cut path interval / 2": sim_tips(name, path_scale=0.5),
        "insertion speed / 2": sim_tips(name, {"insertion.speed_mm_s": scenario.insertion.speed_mm_s / 2}),
    }
    return table(f"sim: {title}", sim, base_clamped)


def model_table(title: str, name: str, scenario, base_clamped: bool) -> str:
    step = scenario.model.max_step_mm
    model = {"default": model_tips(name), "model step / 2": model_tips(name, {"model.max_step_mm": step / 2}),
             "model step / 4": model_tips(name, {"model.max_step_mm": step / 4}),
             "dt / 2": model_tips(name, timestep_s=scenario.sim.timestep_s / 2)}
    return table(f"model: {title}", model, base_clamped)


def main(engines: tuple[str, ...] = ("sim", "model")) -> None:
    for title, name in BENCHES.items():
        scenario = load_scenario(name)
        base_clamped = scenario.setup.kind == "base_clamped"
        if "sim" in engines:
            print(sim_table(title, name, scenario, base_clamped))
        if "model" in engines:
            print(model_table(title, name, scenario, base_clamped), flush=True)


if __name__ == "__main__":
    main(tuple(sys.argv[1:]) or ("sim", "model"))
