"""Beyond the thesis: a model-predictive controller choosing guide force and rotations together.

Model: the Chapter 6 energy model with the nominal scenario's tissue and the thesis's tissue
physics (``tip_position``, full bevel force from entry; conventions: the engine may run other
physics, which the model then mismatches), held as one
:class:`needlesim.models.energy.InsertionResponse` over the env's step depths (built once per
geometry). The tip and the final shape are affine in the loads, so a few batched replays give the
whole prediction at every step:

* ``r0``: the past guide forces (what this controller applied), no tip force, none in the future;
* ``r1``: a unit guide force from the next step to the end (nothing in the past);
* ``t_j``: a unit tip force with the bevel signs of rotation schedule ``j`` (the past rotations plus
  the schedule's future ones, ramped as the env does, ``profiles.bevel_sign``).

Prediction for a constant future force ``F`` and schedule ``j``: ``u = r0 + F r1 + F_t t_j`` (tips
and final shape alike). ``F_t`` is identified on-line from the ultrasound frames so far, by least
squares of ``m - r0 = F_t t`` over the measured tips ``m`` with a prior at the nominal tip force
(weight ``prior_weight`` [mm^2/N^2]): this absorbs the episode's unknown tip force and part of a
stiffness mismatch. The cost of a candidate is the env's reward with the MPC's weights::

    J = w_d sum |u_tip| dd + w_a A(u_final) + w_e |u_tip(final)| + w_r (rotations) + w_f F^2 (d_f - d)

over the remaining insertion (shrinking horizon to the final depth), minimised over a grid of
``force_levels`` forces in ``[-F_max, F_max]`` and the schedules: no rotation, a rotation now, or
one ``rotation_offsets_mm`` ahead (future ones are only planned, the choice is re-made every step),
within ``rotation_budget`` rotations per insertion. Only the first move (force now, rotate now or
not) is applied (receding horizon). A rotation is never requested in two consecutive steps (the
env's request is edge-triggered).
"""

from __future__ import annotations

import numpy as np

from needlesim import validation
from needlesim.controllers.base import DEPTH, TIP, TIP_AGE, Controller
from needlesim.experiments.common import layers_of
from needlesim.models.energy import InsertionResponse
from needlesim.models.profiles import bevel_sign


class ModelPredictive(Controller):
    """Receding-horizon MPC on the nominal energy model (module docstring).

    ``rotation_budget``: most rotations per insertion; ``force_levels``: size of the force grid;
    ``rotation_offsets_mm``: look-ahead rotation depths [mm]; weights: ``deflection_weight``
    [1/mm^2], ``area_weight`` [1/mm^2], ``final_tip_weight`` [1/mm], ``rotation_weight`` [per
    rotation], ``force_weight`` [1/(N^2 mm)]; ``prior_weight`` [mm^2/N^2] of the nominal tip force.
    """

    def __init__(self, rotation_budget: int = 2, force_levels: int = 41,
                 rotation_offsets_mm=(10.0, 20.0, 40.0), deflection_weight: float = 1.0,
                 area_weight: float = 1.0, final_tip_weight: float = 20.0,
                 rotation_weight: float = 10.0, force_weight: float = 0.01,
                 prior_weight: float = 20.0):
        if isinstance(rotation_budget, bool) or not isinstance(rotation_budget, int) or rotation_budget < 0:
            raise ValueError(f"rotation_budget must be an integer >= 0, got {rotation_budget!r}")
        if isinstance(force_levels, bool) or not isinstance(force_levels, int) or force_levels < 2:
            raise ValueError(f"force_levels must be an integer >= 2, got {force_levels!r}")
        self.rotation_budget = rotation_budget
        self.force_levels = force_levels
        self.rotation_offsets_mm = tuple(float(v) for v in validation.positive(
            "rotation_offsets_mm", rotation_offsets_mm).ravel())
        self.weights = {name: float(validation.nonnegative(name, value)) for name, value in (
            ("deflection_weight", deflection_weight), ("area_weight", area_weight),
            ("final_tip_weight", final_tip_weight), ("rotation_weight", rotation_weight),
            ("force_weight", force_weight))}
        self.prior_weight = float(validation.nonnegative("prior_weight", prior_weight))
        self._responses: dict = {}

    def _reset(self, observation, info):
        scenario = info["scenario"]
        depths = np.asarray(info["step_depths_mm"], dtype=float)
        setup = scenario.setup
        key = (scenario.source or scenario.name, depths.tobytes(), float(info["pre_insertion_mm"]))
        if key not in self._responses:
            self._responses[key] = InsertionResponse(
                depths, tissue_mm=setup.template_to_tissue_mm, guide_mm=setup.guide_mm,
                layers=layers_of(scenario), EI_Nm2=scenario.needle.EI_Nm2,
                pre_insertion_mm=float(info["pre_insertion_mm"]))
        self.response = self._responses[key]
        self.depths = depths
        self.pre_mm = float(info["pre_insertion_mm"])
        self.entry_mm = setup.template_to_tissue_mm
        self.nominal_tip_force_N = scenario.tissue.models_tip_force_N
        self.ramp_mm = float(info["rotation_ramp_mm"])
        self.increments = np.diff(np.concatenate(([self.pre_mm], depths)))
        self.forces = np.zeros(depths.size)
        self.rotation_depths: list[float] = []
        self.frames_depth: list[float] = []
        self.frames_tip: list[float] = []
        self.step = 0
        self.rotated_last = False
        self.tip_force_estimate_N = self.nominal_tip_force_N
        self.grid = np.linspace(-self.max_force_N, self.max_force_N, self.force_levels)
        if "lateral" not in self.inputs:
            self.grid = np.zeros(1)

    def _schedules(self, depth: float) -> list[list[float]]:
        left = self.rotation_budget - len(self.rotation_depths)
        if "rotation" not in self.inputs or left <= 0:
            return [[]]
        final = self.depths[-1]
        schedules = [[]] + ([[depth]] if not self.rotated_last else [])
        schedules += [[depth + o] for o in self.rotation_offsets_mm if depth + o < final]
        return schedules

    def _command(self, observation):
        k, self.step = self.step, self.step + 1
        if k >= self.depths.size:
            return 0.0, False
        depth = float(observation[DEPTH])
        frame_depth = depth - observation[TIP_AGE] * self.speed_mm_s
        if not self.frames_depth or frame_depth > self.frames_depth[-1] + 1e-9:
            self.frames_depth.append(float(frame_depth))
            self.frames_tip.append(float(observation[TIP]))
        schedules = self._schedules(depth)
        S = self.depths.size
        # a ramp of 0 flips from the step after the rotation depth on, as the env does
        ramp = max(self.ramp_mm, 1e-9)
        signs = np.array([bevel_sign(self.depths, self.rotation_depths + s, ramp) for s in schedules])
        future = np.arange(S) >= k
        lateral = np.zeros((2 + len(schedules), S))
        lateral[0, :k] = self.forces[:k]
        lateral[1, future] = 1.0
        tip_force = np.zeros_like(lateral)
        tip_force[2:] = signs
        run = self.response.simulate(lateral, tip_force)
        tips, shapes = run.tip_mm, run.shape_u_mm

        # on-line tip force: least squares over the frames, prior at the nominal value
        depth_axis = np.concatenate(([0.0, self.pre_mm] if self.pre_mm > 0 else [0.0], self.depths))
        pad = depth_axis.size - S
        def at_frames(row):
            return np.interp(self.frames_depth, depth_axis, np.concatenate((np.zeros(pad), row)))
        base, unit = at_frames(tips[0]), at_frames(tips[2])
        measured = np.asarray(self.frames_tip)
        lam = self.prior_weight
        estimate = (unit @ (measured - base) + lam * self.nominal_tip_force_N) / (unit @ unit + lam)
        self.tip_force_estimate_N = float(np.clip(estimate, 0.0, 3.0 * self.nominal_tip_force_N))

        # candidates (schedule j, force F): axes (J, G, ...)
        F = self.grid[None, :, None]
        Ft = self.tip_force_estimate_N
        w = self.weights
        tip_pred = tips[0, future] + F * tips[1, future] + Ft * tips[2:, None, future]
        cost = w["deflection_weight"] * np.abs(tip_pred) @ self.increments[future]
        cost += w["final_tip_weight"] * np.abs(tip_pred[..., -1])
        inside = run.shape_z_mm >= self.entry_mm - 1e-9
        z = run.shape_z_mm[inside]
        a = np.abs(shapes[0, inside] + F * shapes[1, inside] + Ft * shapes[2:, None, inside])
        cost += w["area_weight"] * np.sum(0.5 * (a[..., 1:] + a[..., :-1]) * np.diff(z), axis=-1)
        cost += w["force_weight"] * self.grid[None, :] ** 2 * (self.depths[-1] - depth)
        cost += w["rotation_weight"] * np.array([len(s) for s in schedules])[:, None]
        j, g = np.unravel_index(int(np.argmin(cost)), cost.shape)
        rotate = bool(schedules[j]) and schedules[j][0] == depth
        force = float(self.grid[g])
        if rotate:
            self.rotation_depths.append(depth)
        self.rotated_last = rotate
        self.forces[k] = force
        return force, rotate
