"""Chapter 7 baseline: a planned lateral-force pulse tracked with the inverse model.

At reset the pulse (7.1) is planned on the nominal scenario's energy model (the thesis's tissue
physics, ``tip_position`` and the full bevel force from entry, whatever the engine runs) with
:func:`needlesim.models.planning.plan_trajectory` over the env's own step depths (plans are cached
per geometry). Each step then follows Section 7.1.2 as :func:`needlesim.models.planning.track_plan`
does: the controller's model is set to the measured tip path (the ultrasound frames at their
depths, ``depth - age * speed``, straight over the pre-insertion) and the inverse model
:meth:`~needlesim.models.energy.InsertionModel.lateral_force_for_tip` gives the force that takes the
tip to the planned tip at the next step depth; the force is removed for good when
``|F_l| > max_force_N`` (8 N), ``|Delta F_l| > max_force_change_N`` (4 N) or the depth passes the
release depth ``d_l2`` (100 mm); :class:`~needlesim.models.planning.PlanTracker` does the work,
as in ``track_plan``. No rotations (Chapter 7 steers laterally only).
"""

from __future__ import annotations

from needlesim.controllers.base import DEPTH, TIP, TIP_AGE, Controller
from needlesim.experiments.common import layers_of
from needlesim.models.planning import PlanTracker, plan_trajectory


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
                scenario.tissue.models_tip_force_N, depth_mm=float(depths[-1]),
                step_mm=self.speed_mm_s * self.period_s, pre_insertion_mm=float(info["pre_insertion_mm"]),
                release_depth_mm=self.release_depth_mm, line_start_mm=self.line_start_mm,
                force_bounds_N=self.force_bounds_N, start_bounds_mm=self.start_bounds_mm,
                EI_Nm2=scenario.needle.EI_Nm2)
        self.plan = self._plans[key]
        self.tracker = PlanTracker(self.plan, self.safety_force_N, self.max_force_change_N)
        self.step = 0

    def _command(self, observation):
        self.tracker.measure(observation[DEPTH] - observation[TIP_AGE] * self.speed_mm_s, observation[TIP])
        k, self.step = self.step, self.step + 1
        if k >= self.plan.depth_mm.size:
            return 0.0, False
        return self.tracker.command(k), False
