"""Chapter 7 baseline: a planned lateral-force pulse tracked with the inverse model.

At reset the pulse (7.1) is planned on the nominal scenario's energy model with
:func:`needlesim.models.planning.plan_trajectory` over the env's own step depths (plans are cached
per geometry). Each step then follows Section 7.1.2 as :func:`needlesim.models.planning.track_plan`
does: the controller's model is set to the measured tip path (the ultrasound frames at their
depths, ``depth - age * speed``, straight over the pre-insertion) and the inverse model
:meth:`~needlesim.models.energy.InsertionModel.lateral_force_for_tip` gives the force that takes the
tip to the planned tip at the next step depth; the force is removed for good when
``|F_l| > max_force_N`` (8 N), ``|Delta F_l| > max_force_change_N`` (4 N) or the depth passes the
release depth ``d_l2`` (100 mm). ``track_plan`` runs a whole insertion on a plant of its own, so its
loop body is restated here for a step-by-step env. No rotations (Chapter 7 steers laterally only).
"""

from __future__ import annotations

from needlesim.controllers.base import DEPTH, TIP, TIP_AGE, Controller
from needlesim.experiments.common import layers_of
from needlesim.models.planning import plan_trajectory


class PlannedTrajectory(Controller):
    """Arguments as :func:`~needlesim.models.planning.plan_trajectory` (release depth, target line
    start, search bounds) and the Section 7.2 safety limits ``max_force_N``, ``max_force_change_N``."""

    def __init__(self, release_depth_mm: float = 100.0, line_start_mm: float = 0.0,
                 force_bounds_N=(-3.9, 0.0), start_bounds_mm=(0.0, 60.0), max_force_N: float = 8.0,
                 max_force_change_N: float = 4.0):
        self.release_depth_mm = release_depth_mm
        self.line_start_mm = line_start_mm
        self.force_bounds_N = tuple(force_bounds_N)
        self.start_bounds_mm = tuple(start_bounds_mm)
        self.safety_force_N = max_force_N
        self.max_force_change_N = max_force_change_N
        self._plans: dict = {}

    def _reset(self, observation, info):
        scenario = info["scenario"]
        depths = info["step_depths_mm"]
        key = (scenario.source or scenario.name, depths.tobytes(), float(info["pre_insertion_mm"]))
        if key not in self._plans:
            setup = scenario.setup
            self._plans[key] = plan_trajectory(
                setup.template_to_tissue_mm, setup.guide_mm, layers_of(scenario),
                scenario.tissue.tip_force_N, depth_mm=float(depths[-1]),
                step_mm=self.speed_mm_s * self.period_s, pre_insertion_mm=float(info["pre_insertion_mm"]),
                release_depth_mm=self.release_depth_mm, line_start_mm=self.line_start_mm,
                force_bounds_N=self.force_bounds_N, start_bounds_mm=self.start_bounds_mm,
                EI_Nm2=scenario.needle.EI_Nm2)
        self.plan = self._plans[key]
        self.model = self.plan.model()
        path = self.model.tip_path
        self.path_depth, self.path_tip = list(path.depth_mm), list(path.tip_mm)
        self.step = 0
        self.removed = False
        self.previous_N = 0.0

    def _command(self, observation):
        frame_depth = observation[DEPTH] - observation[TIP_AGE] * self.speed_mm_s
        if frame_depth > self.path_depth[-1] + 1e-9:
            self.path_depth.append(float(frame_depth))
            self.path_tip.append(float(observation[TIP]))
        k, self.step = self.step, self.step + 1
        if self.removed or k >= self.plan.depth_mm.size:
            return 0.0, False
        depth = float(self.plan.depth_mm[k])
        self.model.reset(path_depth_mm=self.path_depth, path_tip_mm=self.path_tip)
        force = float(self.model.lateral_force_for_tip(depth, self.plan.tip_mm[k], self.plan.tip_force_N))
        if (abs(force) > self.safety_force_N or abs(force - self.previous_N) > self.max_force_change_N
                or depth > self.plan.release_depth_mm):
            self.removed = True
            return 0.0, False
        self.previous_N = force
        return force, False
