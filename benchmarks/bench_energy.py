"""Benchmark of needlesim.models.energy (thesis Chapter 6 deflection model): median wall times.

Run: python benchmarks/bench_energy.py

Target (task brief): a full 140 mm insertion at 1 mm steps in under 20 ms, cold (assembling every
step's system). Also timed: a replay with new loads on a held InsertionResponse (what sweeps and
planners use, and what simulate_insertion does on a cache hit), one InsertionModel.step late in
an insertion, predict / lateral_force_for_tip there, and identify_tip_force on 140 samples.
Every case runs under each cut-path rule (conventions), each with its default modes (8, 10 and 10)
and the 3.5 mm bevel ramp under tip_heading and tip_relaxation (3.5 mm relaxation length); the
last table gives each rule's time over tip_position's.
"""


import numpy as np

from needlesim.models.energy import (PATH_RULES, InsertionModel, InsertionResponse, identify_tip_force,
                                     insertion_depths, simulate_insertion)
from needlesim.models.profiles import bevel_sign, lateral_force_profile
from timing import median_seconds

GEOMETRY = dict(tissue_mm=36.0, guide_mm=27.0, layers=16.24)  # Table 6.1, scenarios 1-4
PHYSICS = {"tip_position": dict(path_rule="tip_position"),
           "tip_heading": dict(path_rule="tip_heading", bevel_length_mm=3.5),
           "tip_relaxation": dict(path_rule="tip_relaxation", path_relaxation_mm=3.5, bevel_length_mm=3.5)}
TARGET_S = 20e-3


def timings(rule: str) -> dict[str, float]:
    """Median wall time [s] of every case under ``rule``."""
    SETUP = dict(GEOMETRY, **PHYSICS[rule])
    depth = insertion_depths(140.0)
    lateral = lateral_force_profile(depth, [(20.0, 100.0, -2.5)])
    tip_force = 0.29 * bevel_sign(depth, [100.0])
    response = InsertionResponse(depth, **SETUP)
    tips = simulate_insertion(depth, 0.0, 0.29, **SETUP).tip_mm
    batch = np.stack([lateral_force_profile(depth, [(d, None, -3.5)]) for d in range(10, 70, 10)])

    late = InsertionModel(**SETUP)
    for d, f, t in zip(depth[:-1], lateral[:-1], tip_force[:-1]):
        late.step(d, f, t)

    def one_step():
        late.copy().step(140.0, 0.0, -0.29)

    cases = {
        "140 mm insertion, 1 mm steps, cold (InsertionResponse + simulate)": (
            lambda: InsertionResponse(depth, **SETUP).simulate(lateral, tip_force), 50),
        "140 mm insertion, replay on a held InsertionResponse": (
            lambda: response.simulate(lateral, tip_force), 300),
        "6 insertions at once (batched loads), held InsertionResponse": (
            lambda: response.simulate(batch, 0.29), 300),
        "InsertionModel.step at 139 -> 140 mm (with copy)": (one_step, 500),
        "InsertionModel.predict, 3 candidate forces, at 140 mm": (
            lambda: late.predict(140.0, np.array([-1.0, 0.0, 1.0]), -0.29), 500),
        "InsertionModel.lateral_force_for_tip at 140 mm": (
            lambda: late.lateral_force_for_tip(140.0, 0.0, -0.29), 500),
        "identify_tip_force, 140 samples": (
            lambda: identify_tip_force(depth, tips, **SETUP), 50),
    }
    stepped = InsertionModel(**SETUP)

    def whole_by_steps():
        stepped.reset()
        for d, f, t in zip(depth, lateral, tip_force):
            stepped.step(d, f, t)

    cases["140 mm insertion through InsertionModel.step (140 calls)"] = (whole_by_steps, 20)

    results = {}
    print(f"path_rule = {rule}")
    for name, (call, repeats) in cases.items():
        call()  # warm-up
        results[name] = median_seconds(call, repeats)
        print(f"  {name:68s} median {results[name] * 1e3:8.3f} ms")
    cold = results["140 mm insertion, 1 mm steps, cold (InsertionResponse + simulate)"]
    per_step = results["140 mm insertion through InsertionModel.step (140 calls)"] / depth.size
    print(f"  target: cold 140 mm insertion < {TARGET_S * 1e3:.0f} ms -> "
          f"{cold * 1e3:.2f} ms ({'met' if cold < TARGET_S else 'MISSED'}, {TARGET_S / cold:.1f} x margin)")
    print(f"  mean InsertionModel.step over a 140 mm insertion: {per_step * 1e6:.0f} us; "
          f"replay / cold = {results['140 mm insertion, replay on a held InsertionResponse'] / cold:.3f}\n")
    return results


def main():
    results = {rule: timings(rule) for rule in PATH_RULES}
    others = [rule for rule in PATH_RULES if rule != "tip_position"]
    print(" / ".join(others) + " over tip_position")
    for name, position in results["tip_position"].items():
        print(f"  {name:68s} " + " ".join(f"{results[rule][name] / position:6.2f}" for rule in others))


if __name__ == "__main__":
    main()
