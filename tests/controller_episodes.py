"""One episode of a controller on a steering env, shared by the controller tests."""

from __future__ import annotations

import numpy as np

GROUND_TRUTH_KEYS = ("tissue", "tip_mm", "bevel_sign", "lateral_force_N")
"""Reset ``info`` keys a controller must not need (the episode's ground truth)."""


def episode(env, controller, seed=0, options=None, hide_truth=False):
    """Run one episode; the final metrics, the actions and the true tips [mm] (reset, each step).
    ``hide_truth``: the controller's reset ``info`` without :data:`GROUND_TRUTH_KEYS`."""
    observation, info = env.reset(seed=seed, options=options)
    tips = [info["tip_mm"]]
    if hide_truth:
        info = {k: v for k, v in info.items() if k not in GROUND_TRUTH_KEYS}
    controller.reset(observation, info)
    actions, done = [], False
    while not done:
        action = controller.act(observation)
        actions.append(action)
        observation, _, done, _, step_info = env.step(action)
        tips.append(step_info["tip_mm"])
    return step_info["final"], np.array(actions), np.array(tips)
