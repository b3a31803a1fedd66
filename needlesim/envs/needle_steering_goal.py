"""Goal-conditioned steering env: bring the needle tip to a lateral offset at a depth.

``needlesim/NeedleSteeringGoal-v0`` (:class:`NeedleSteeringGoalEnv`) is the steering env of
:mod:`needlesim.envs.needle_steering` (same bench, engines, actions, sensors, units conventions,
randomization, rendering; a subclass, so every keyword argument there works here) with a goal per
episode: a target lateral offset ``y*`` [mm] (steering plane, axes of :mod:`needlesim.conventions`)
and a target depth ``d*`` [mm], drawn uniformly from ``target_offset_range_mm`` and
``target_depth_range_mm`` at every reset (``reset(options={"target_offset_mm": ...,
"target_depth_mm": ...})`` fixes either; the other options keys are the base env's). The episode is
the insertion up to the step that reaches ``d*`` (``terminated``); it has the ``Dict`` observations
and the vectorised ``compute_reward(achieved_goal, desired_goal, info)`` of Gymnasium-Robotics'
goal envs, which hindsight relabelling needs (stable-baselines3's ``HerReplayBuffer`` with
``MultiInputPolicy``).

Goal rows (``achieved_goal``, ``desired_goal``: ``Box`` of 2, float64; ``observation_units`` as in the
base env: normalized by default, ``physical = goal_offset + goal_scale * value`` with ``goal_scale``
and ``goal_offset`` in the reset ``info``, or ``"physical"``: mm; the base env's rows 1 and 0, same
ranges and scales)

===  ===============================================  ==========  ===============  =======  ======  ====
row  goal                                             normalized  physical         scale    offset  unit
===  ===============================================  ==========  ===============  =======  ======  ====
0    lateral tip offset ``y`` (ultrasound tracker)    -1 .. 1     -16 .. 16        16       0       mm
1    insertion depth ``d`` (stage encoder)            0 .. 1      0 .. d_final     d_final  0       mm
===  ===============================================  ==========  ===============  =======  ======  ====

Observation (``Dict``; Gymnasium sorts its keys)

=================  ======================================================  ================================
key                content                                                 space
=================  ======================================================  ================================
``observation``    the base env's observation (its ``observation_mode``:   the base env's ``Box``
                   the sensor vector, or the ultrasound image)
``image``          ``observation_mode="both"`` only: the ultrasound image  ``Box(R, C, 1)``, uint8
                   (then ``observation`` is the sensor vector)
``achieved_goal``  goal rows now: the measured tip offset, the depth       ``Box(2,)``, float64
``desired_goal``   the episode's ``(y*, d*)``                              ``Box(2,)``, float64
=================  ======================================================  ================================

(``"both"`` is flattened into ``observation`` and ``image`` because stable-baselines3's
``MultiInputPolicy`` and ``HerReplayBuffer`` take no nested ``Dict``; ``observation`` is always
there, as Gymnasium-Robotics' ``GoalEnv`` requires.)

Achieved goal: the *measured* tip offset (the tracker's, held between frames, saturated at the
16 mm field edge as the base env's row 1) and the stage encoder's depth, now. Measured, not true,
so the policy side (observations, goals, relabelled goals) never sees ground truth, and a goal it
relabels with is one its sensors can confirm. A function of the state alone (not of the desired
goal), so any later achieved goal is a goal that episode reached: relabelling with it
(hindsight's "future" and "final" strategies) gives a transition in which that goal succeeds, at the
step that reached that depth. The depth is a row of the goal (not a fixed per-episode setting) so
that relabelling also moves the depth: "be at offset y when at depth d" for every (y, d) the
needle passed.

Reaching the goal depth: a step reaches ``d*`` when its depth ``d`` is within half a step's advance
of it, ``|d - d*| <= v T / 2`` (:attr:`~NeedleSteeringGoalEnv.depth_tolerance_mm`, 0.25 mm at the
default 5 mm/s and 0.1 s). The steps' depths lie ``v T`` apart, so one step of an insertion reaches
any ``d*`` between its first and last step depths (two where the last step is shorter than ``v T``
and ``d*`` lies in it, or at an exact tie), and the first that does ends the episode
(``terminated``; the insertion's end, the final depth, ends it too). ``target_depth_range_mm`` must
lie there: ``[d_1, d_final]``, the depths of the first and last steps (5.5 and 140 mm by default).
The rule reads the goals alone, not ``info``: stable-baselines3's ``HerReplayBuffer`` hands
``compute_reward`` empty info dicts unless ``copy_info_dict=True``.

Reward (``reward == reward_goal + reward_rotation + reward_force``, summed in that order, each term
in ``info``; ``compute_reward`` gives the same number from the goals and ``info``, on one
transition or a batch; with both effort weights 0 it does not read ``info``):

* ``reward_goal``, at the step reaching the goal depth only (0 at the others), with the offset error
  ``e = |y - y*|`` [mm] of the achieved goal there: ``reward_type="sparse"`` (default) 0 on a hit
  (``e <= goal_tolerance_mm``) and -1 on a miss; ``"dense"``: ``-e`` [mm];
* ``reward_rotation``, ``reward_force``: the base env's effort terms (``rotation_weight`` per rotation,
  ``force_weight`` [1/(N^2 mm)] times ``F_l^2`` times the depth advanced), 0 by default (the goal term
  alone, as Gymnasium-Robotics' Fetch tasks); they depend on the action only, so relabelling keeps
  them (with a weight above 0, ``HerReplayBuffer`` needs ``copy_info_dict=True`` to pass them).

The base env's line terms (``deflection_weight``, ``area_weight``: the straight line ``y = 0``) do
not apply and are not arguments here.

``info``: the base env's (ground truth there only), less ``reward_deflection`` and ``reward_area``;
plus ``reward_goal`` and ``is_success`` (this step hit the goal) at every step; at reset
``target_offset_mm``, ``target_depth_mm``, ``goal_scale``, ``goal_offset``, ``goal_tolerance_mm``,
``depth_tolerance_mm``, ``reward_type``; at the last step ``final``: the base env's final metrics
of the needle there (true shape, ``tip_final_mm``, rotations, peak force) and ``target_offset_mm``,
``target_depth_mm``, ``offset_error_mm`` (achieved minus target: measured),
``true_offset_error_mm`` (true tip minus target) and ``is_success``.

Same seed, same episode (goal, tissue, noise and images from the seeded ``np_random``). The goal is
drawn after the base env's draws, so seed ``s`` runs the base env's episode ``s`` (tissue, noise)
with a goal, and always drawn, so fixing it in ``options`` changes nothing else.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from gymnasium import spaces

from needlesim import validation
from needlesim.envs.needle_steering import DEFAULT_SCENARIO, OBSERVATIONS, TIP_RANGE_MM, NeedleSteeringEnv
from needlesim.scenario import Scenario

GOAL_ROWS = ("tip_mm", "depth_mm")
"""The goal rows (module docstring), as base observation rows."""

GOAL_OPTIONS = ("target_offset_mm", "target_depth_mm")
"""The ``reset`` options that fix the goal."""

REWARD_TYPES = ("sparse", "dense")

REWARD_TERMS = ("reward_goal", "reward_rotation", "reward_force")
"""The goal env's reward terms, in summation order."""

LINE_TERMS = ("deflection_weight", "area_weight")
"""The base env's weights of the line terms, which the goal env has not."""

_ROWS = [OBSERVATIONS.index(name) for name in GOAL_ROWS]


def _range(name: str, value, low: float, high: float) -> tuple[float, float]:
    """``value`` as a (low, high) pair of finite numbers within ``[low, high]``."""
    pair = validation.finite(name, value)
    if pair.shape != (2,) or not low <= pair[0] <= pair[1] <= high:
        raise ValueError(f"{name} must be (low, high) with {low:g} <= low <= high <= {high:g} mm, got {value!r}")
    return float(pair[0]), float(pair[1])


class NeedleSteeringGoalEnv(NeedleSteeringEnv):
    """Goal-conditioned needle steering (module docstring for goals, spaces, reward and info).

    Keyword arguments: those of :class:`NeedleSteeringEnv` but ``deflection_weight`` and
    ``area_weight``; ``target_offset_range_mm`` (low, high) [mm] within +-16 mm (default -5 .. 5);
    ``target_depth_range_mm`` (low, high) [mm] within the first and last step depths (default None:
    half the final depth to the final depth, 70 .. 140 mm for the default scenario);
    ``goal_tolerance_mm`` (> 0, default 1 mm): a hit's largest offset error; ``reward_type``
    (:data:`REWARD_TYPES`); ``rotation_weight`` [per rotation] and ``force_weight`` [1/(N^2 mm)]
    (>= 0, default 0). The default goals are within reach: on the default scenario the unsteered
    needle drifts to about +7 mm at 100 mm and +11.5 mm at 140 mm, and the 10 N guide moves the tip
    to either edge of the +-16 mm field by 50 to 70 mm.
    """

    def __init__(self, scenario: str | Path | Scenario = DEFAULT_SCENARIO, *,
                 target_offset_range_mm=(-5.0, 5.0), target_depth_range_mm=None,
                 goal_tolerance_mm: float = 1.0, reward_type: str = "sparse",
                 rotation_weight: float = 0.0, force_weight: float = 0.0, **kwargs):
        line = sorted(set(kwargs) & set(LINE_TERMS))
        if line:
            raise ValueError(f"{', '.join(line)}: the goal env has no line terms (its goal term replaces them)")
        super().__init__(scenario, deflection_weight=0.0, area_weight=0.0, rotation_weight=rotation_weight,
                         force_weight=force_weight, **kwargs)
        depths = self._backend.step_depths_mm
        final = float(depths[-1])
        self._goal_limits_mm = {"target_offset_mm": (-TIP_RANGE_MM, TIP_RANGE_MM),
                                "target_depth_mm": (float(depths[0]), final)}
        """Where goals may lie [mm]: the offset within the field's +-16 mm, the depth between the
        first and last step depths."""
        self.target_offset_range_mm = _range("target_offset_range_mm", target_offset_range_mm,
                                             *self._goal_limits_mm["target_offset_mm"])
        self.target_depth_range_mm = _range(
            "target_depth_range_mm", (final / 2.0, final) if target_depth_range_mm is None else target_depth_range_mm,
            *self._goal_limits_mm["target_depth_mm"])
        self.goal_tolerance_mm = float(validation.positive("goal_tolerance_mm", goal_tolerance_mm))
        self.depth_tolerance_mm = 0.5 * self._backend.speed_mm_s * self.control_period_s
        """Half the depth a step advances [mm]: how near the goal depth a step reaches it."""
        self.reward_type = validation.one_of("reward_type", reward_type, REWARD_TYPES)

        self.goal_scale = self.observation_scale[_ROWS].copy()
        self.goal_offset = self.observation_offset[_ROWS].copy()
        goal_space = spaces.Box((self._observation_low[_ROWS] - self.goal_offset) / self.goal_scale,
                                (self._observation_high[_ROWS] - self.goal_offset) / self.goal_scale,
                                dtype=np.float64)
        base = self.observation_space
        entries = {"observation": base["vector"], "image": base["image"]} if self.observation_mode == "both" \
            else {"observation": base}
        self.observation_space = spaces.Dict({**entries, "achieved_goal": goal_space,
                                              "desired_goal": goal_space})
        self._desired_goal = np.zeros(2)
        self._goal_done = False

    # ------------------------------------------------------------------------------- API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        rest = dict(options or {})
        fixed = {name: float(validation.finite(f"options['{name}']", rest.pop(name)))
                 for name in GOAL_OPTIONS if name in rest}
        for name, value in fixed.items():
            low, high = self._goal_limits_mm[name]
            if not low <= value <= high:
                raise ValueError(f"options['{name}'] must lie in [{low:g}, {high:g}] mm, got {value!r}")
        observation, info = super().reset(seed=seed, options=rest or None)
        drawn = {"target_offset_mm": float(self.np_random.uniform(*self.target_offset_range_mm)),
                 "target_depth_mm": float(self.np_random.uniform(*self.target_depth_range_mm))}
        self._target = {**drawn, **fixed}
        self._desired_goal = (np.array([self._target["target_offset_mm"], self._target["target_depth_mm"]])
                              - self.goal_offset) / self.goal_scale
        observation["desired_goal"] = self._desired_goal.copy()   # the base reset's was the last episode's
        self._goal_done = False
        info.update(self._target, goal_scale=self.goal_scale.copy(), goal_offset=self.goal_offset.copy(),
                    goal_tolerance_mm=self.goal_tolerance_mm, depth_tolerance_mm=self.depth_tolerance_mm,
                    reward_type=self.reward_type)
        return observation, info

    def step(self, action):
        if not self._started or self._goal_done:
            raise RuntimeError("the episode is over (the goal depth was reached, or it was never started); "
                               "call reset()")
        observation, _, insertion_over, truncated, info = super().step(action)
        for name in ("reward_deflection", "reward_area"):
            del info[name]
        achieved, desired = observation["achieved_goal"], observation["desired_goal"]
        goal, reached, success = self._goal_term(achieved[np.newaxis], desired[np.newaxis])
        info["reward_goal"], info["is_success"] = float(goal[0]), bool(success[0])
        reward = self.compute_reward(achieved, desired, info)
        terminated = bool(reached[0]) or insertion_over
        if terminated:
            self._goal_done = True
            final = info.get("final") or self.final_metrics()
            error = float(self.goal_offset[0] + self.goal_scale[0] * achieved[0]) - self._target["target_offset_mm"]
            info["final"] = {**final, **self._target, "offset_error_mm": error,
                             "true_offset_error_mm": info["tip_mm"] - self._target["target_offset_mm"],
                             "is_success": info["is_success"]}
            if self.render_mode == "rerun":
                self._recorder.close()
        return observation, reward, terminated, truncated, info

    def compute_reward(self, achieved_goal, desired_goal, info):
        """The reward of the module docstring for goals in ``observation_units``: one transition
        (goals of shape (2,), ``info`` its info dict) gives a float, a batch (goals of shape (n, 2),
        ``info`` a sequence of n info dicts, e.g. the numpy array of dicts of stable-baselines3's
        ``HerReplayBuffer``) an array of n rewards. Reads ``reward_rotation`` and ``reward_force``
        from each info, unless both effort weights are 0 (then those terms are 0 and ``info`` may
        be anything, e.g. ``HerReplayBuffer``'s empty dicts)."""
        achieved = np.asarray(achieved_goal, dtype=np.float64)
        desired = np.asarray(desired_goal, dtype=np.float64)
        if achieved.shape != desired.shape or achieved.ndim not in (1, 2) or achieved.shape[-1] != 2:
            raise ValueError(f"achieved_goal, desired_goal must have the same shape, (2,) or (n, 2), "
                             f"got {achieved.shape} and {desired.shape}")
        single = achieved.ndim == 1
        reward, _, _ = self._goal_term(achieved.reshape(-1, 2), desired.reshape(-1, 2))
        if self.weights["rotation_weight"] > 0.0 or self.weights["force_weight"] > 0.0:
            rotation, force = self._effort_terms(info, reward.size)
            reward = reward + rotation + force
        return float(reward[0]) if single else reward

    # ------------------------------------------------------------------------------- helpers
    @staticmethod
    def _effort_terms(info, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``reward_rotation`` and ``reward_force`` of ``info`` (one dict, or n of them)."""
        infos = [info] if isinstance(info, dict) else list(info)
        if len(infos) != n:
            raise ValueError(f"info must be one info dict per transition ({n}), got {len(infos)}")
        try:
            rotation = np.array([i["reward_rotation"] for i in infos], dtype=np.float64)
            force = np.array([i["reward_force"] for i in infos], dtype=np.float64)
        except (KeyError, TypeError):
            raise ValueError("info: compute_reward needs each transition's info dict (reward_rotation, "
                             "reward_force) when rotation_weight or force_weight is above 0 (stable-baselines3: "
                             "HerReplayBuffer with copy_info_dict=True)") from None
        return rotation, force

    def _goal_term(self, achieved, desired) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``reward_goal``, whether the step reached the goal depth and whether it hit the goal,
        for goals of shape (n, 2) in ``observation_units`` (module docstring)."""
        achieved_mm = self.goal_offset + self.goal_scale * achieved
        desired_mm = self.goal_offset + self.goal_scale * desired
        reached = np.abs(achieved_mm[:, 1] - desired_mm[:, 1]) <= self.depth_tolerance_mm
        error_mm = np.abs(achieved_mm[:, 0] - desired_mm[:, 0])
        success = reached & (error_mm <= self.goal_tolerance_mm)
        goal = np.where(success, 0.0, -1.0) if self.reward_type == "sparse" else -error_mm
        return np.where(reached, goal, 0.0), reached, success

    def _observation(self) -> tuple[dict, bool]:
        """The goal ``Dict`` (module docstring) and whether a vector reading was saturated."""
        observation, clipped = super()._observation()
        entries = {"observation": observation["vector"], "image": observation["image"]} \
            if self.observation_mode == "both" else {"observation": observation}
        entries["achieved_goal"] = self._vector()[0][_ROWS]
        entries["desired_goal"] = self._desired_goal.copy()
        return entries, clipped
