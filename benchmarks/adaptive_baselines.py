"""The Section 9.1 controllers against the baselines under a randomisation wider than the models'.

Run: python benchmarks/adaptive_baselines.py [--model-episodes 10] [--sim-episodes 10] [--workers 2]
[--engines model sim] [--cost-episodes 3]

Protocol: :func:`needlesim.evaluate.evaluate` (seeds 0, 1, ..., randomized tissue, noisy sensors,
default scenario ch6/control4 on the thesis's tissue physics, each controller on its default env
variant; ``bangbang`` also on the rotation-only variant, the one ``online_bicycle`` runs on). The
randomisation is :data:`WIDE`: the stiffness and tip-force ranges twice as wide as the env's
default (10 to 25 kPa and 0.2 to 0.4 N), everything else as the default (1 to 3 layers, template
to tissue 30 to 42 mm, noise scale 0.5 to 2). The controllers' models keep the nominal 16.24 kPa
and 0.29 N of ch6/control4. Printed: one Markdown table per engine (abs final tip, area,
rotations, peak guide force: mean +- std over the episodes), then the cost per control step of
the model-based controllers on the model engine (one process, ``--cost-episodes`` episodes of the
same seeds, the controller's ``act`` timed alone, its reset separately).
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import numpy as np

import needlesim.envs  # noqa: F401  (registers the env ids)
from needlesim.controllers import DEFAULT_ENV, make_controller
from needlesim.evaluate import evaluate

WIDE = {"stiffness_kPa": (5.0, 35.0), "tip_force_N": (0.1, 0.5)}
"""Randomization fields changed from the env's defaults (centred near them, twice as wide)."""

ROTATION_ONLY = "needlesim/NeedleSteeringRotation-v0"

ROWS = (("none", None), ("bangbang", None), ("bangbang", ROTATION_ONLY), ("planned", None),
        ("mpc", None), ("adaptive_mpc", None), ("online_bicycle", None))
"""(controller, env id; None: its default variant)."""

COST_CONTROLLERS = ("mpc", "adaptive_mpc", "online_bicycle", "bangbang")


def table(engine: str, episodes: int, workers: int) -> str:
    lines = [f"**{engine} engine, {episodes} episodes (seeds 0..{episodes - 1}), randomization {WIDE}**",
             "", "| controller | env | abs(final tip) [mm] | area [mm^2] | rotations | peak force [N] |",
             "|---|---|---|---|---|---|"]
    for name, env_id in ROWS:
        env_id = env_id or DEFAULT_ENV[name]
        start = time.perf_counter()
        result = evaluate(name, episodes=episodes, seed=0, env_id=env_id, workers=workers,
                          verbose=False, env_engine=engine, randomization=WIDE)
        cells = [f"{result.mean[m]:.2f} +- {result.std[m]:.2f}" for m in
                 ("abs_tip_final_mm", "area_mm2", "rotations", "peak_abs_force_N")]
        lines.append(f"| `{name}` | {env_id.split('/')[1]} | " + " | ".join(cells) + " |")
        print(f"  {engine} {name} on {env_id}: {time.perf_counter() - start:.1f} s", flush=True)
    return "\n".join(lines)


def step_costs(episodes: int) -> str:
    lines = ["| controller | ms per step (mean) | ms per step (max) | reset [ms] | vs `mpc` |",
             "|---|---|---|---|---|"]
    means = {}
    for name in COST_CONTROLLERS:
        env = gymnasium.make(DEFAULT_ENV[name], engine="model", randomize=True,
                             randomization=WIDE).unwrapped
        steps, resets = [], []
        for seed in range(episodes):
            controller = make_controller(name)        # a fresh one, as evaluate() makes per episode
            observation, info = env.reset(seed=seed)
            start = time.perf_counter()
            controller.reset(observation, info)
            resets.append(time.perf_counter() - start)
            done = False
            while not done:
                start = time.perf_counter()
                action = controller.act(observation)
                steps.append(time.perf_counter() - start)
                observation, _, done, _, _ = env.step(action)
        means[name] = float(np.mean(steps))
        lines.append(f"| `{name}` | {1e3 * means[name]:.2f} | {1e3 * max(steps):.1f} | "
                     f"{1e3 * np.mean(resets):.0f} | {means[name] / means['mpc']:.1f}x |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model-episodes", type=int, default=10)
    parser.add_argument("--sim-episodes", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--engines", nargs="+", default=["model", "sim"], choices=["model", "sim"])
    parser.add_argument("--cost-episodes", type=int, default=3)
    args = parser.parse_args()
    outputs = []
    for engine in args.engines:
        episodes = args.model_episodes if engine == "model" else args.sim_episodes
        outputs.append(table(engine, episodes, args.workers))
    if args.cost_episodes:
        outputs.append(f"**cost per control step, model engine, {args.cost_episodes} episodes, one "
                       "process**\n\n" + step_costs(args.cost_episodes))
    print("\n\n".join(outputs))


if __name__ == "__main__":
    main()
