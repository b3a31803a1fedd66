"""Thesis Section 9.1 future work: Chapter 4 steering with the rotation depth identified on-line.

Chapter 4 fits the kinematic bicycle (eq. 4.1) to the tip trajectory of a first, unrotated
insertion (Section 4.1.2) and rotates the needle once, in a second insertion, at the depth that
Algorithm 4.1 predicts brings the tip to the target (:mod:`needlesim.experiments.bicycle`). Here
there is a single insertion: :class:`OnlineBicycle` re-fits the bicycle while the ultrasound frames
arrive and requests the one 180-degree rotation as soon as the depth reaches the rotation depth
that the current fit predicts. No guide force (Chapter 4 steers by rotation only).

Each refit (every ``refit_every_mm`` of insertion, from ``first_fit_mm`` on) is Chapter 4's
fit-and-search on the record so far:

1. The frames (at their depths ``depth - age * speed``) are resampled to even spacing (their
   median spacing) for the Savitzky-Golay smoothing of Section 4.1.2 (``smoothing_window_mm``).
2. The first frame's depth ``d_0`` is the bicycle's origin and the offsets are taken relative to
   the start position ``y_0``, the mean over the first 3 mm, as Chapter 4 does
   (:func:`needlesim.experiments.bicycle.start_reference`);
   :func:`needlesim.models.bicycle.fit_bicycle` fits the curvature ``kappa`` and the heading
   ``theta_0`` at ``d_0``.
3. Algorithm 4.1 (:func:`~needlesim.models.bicycle.optimal_rotation_depth`, candidates every
   ``grid_mm`` from ``d_0``, ``reset_heading`` as Section 4.1.3) gives the rotation depth
   ``d_r = d_0 + d*`` that brings the tip to ``target_offset_mm`` at the final depth
   (``info["final_depth_mm"]``), i.e. to ``target_offset_mm - y_0`` relative to the origin.
4. If the insertion has reached ``d_r``, the rotation is requested now (once per insertion).

``first_fit_mm`` is 40 mm by default: with sensor noise, a fit to the first 30 mm of a stiff,
weakly loaded tissue (35 kPa, 0.1 N, 3.3 mm unsteered) predicted 13 mm and rotated at once (final
tip -1.1 mm; from 40 mm on, -0.4 mm). A fit that fails (no path with ``|heading| < 90`` degrees,
no candidate reaching the final depth, fewer samples than the smoothing window) leaves the
decision to the next refit. The rotation request is instantaneous in Chapter 4;
the env's bevel sign then turns over ``rotation_ramp_mm`` (not compensated).

Only observations and the reset ``info`` bench facts are used (the base class's contract).
"""

from __future__ import annotations

import numpy as np

from needlesim import validation
from needlesim.controllers.base import DEPTH, TIP, TIP_AGE, Controller
from needlesim.experiments.bicycle import start_reference
from needlesim.models.bicycle import BicycleFit, fit_bicycle, optimal_rotation_depth

MIN_FIT_FRAMES = 10
"""Fewest frames a refit uses."""


class OnlineBicycle(Controller):
    """One rotation at the on-line predicted optimal depth (module docstring).

    ``first_fit_mm`` [mm]: depth of the first refit; ``refit_every_mm`` [mm]: insertion between
    refits; ``smoothing_window_mm`` [mm]: Savitzky-Golay window (Section 4.1.2); ``grid_mm`` [mm]:
    Algorithm 4.1's candidate spacing; ``target_offset_mm`` [mm]: the target's lateral offset at
    the final depth; ``reset_heading``: the bicycle's heading reset at the rotation (Section 4.1.3).

    After each step: ``fit`` (the newest :class:`~needlesim.models.bicycle.BicycleFit`, None before
    the first), ``predictions`` (``[(depth_mm, predicted rotation depth_mm), ...]``, one per
    successful refit) and ``rotation_depth_mm`` (where the rotation was requested, None before).
    """

    def __init__(self, first_fit_mm: float = 40.0, refit_every_mm: float = 0.5,
                 smoothing_window_mm: float = 10.0, grid_mm: float = 2.0,
                 target_offset_mm: float = 0.0, reset_heading: bool = True):
        self.first_fit_mm = float(validation.nonnegative("first_fit_mm", first_fit_mm))
        self.refit_every_mm = float(validation.positive("refit_every_mm", refit_every_mm))
        self.smoothing_window_mm = float(validation.positive("smoothing_window_mm",
                                                             smoothing_window_mm))
        self.grid_mm = float(validation.positive("grid_mm", grid_mm))
        self.target_offset_mm = float(validation.finite("target_offset_mm", target_offset_mm))
        self.reset_heading = validation.one_of("reset_heading", reset_heading, (True, False))

    def _reset(self, observation, info):
        self.final_depth_mm = float(info["final_depth_mm"])
        self.frames_depth: list[float] = []
        self.frames_tip: list[float] = []
        self.fit: BicycleFit | None = None
        self.predictions: list[tuple[float, float]] = []
        self.rotation_depth_mm: float | None = None
        self._next_fit_mm = self.first_fit_mm

    def _record_frame(self, observation) -> None:
        frame_depth = float(observation[DEPTH] - observation[TIP_AGE] * self.speed_mm_s)
        if not self.frames_depth or frame_depth > self.frames_depth[-1] + 1e-9:
            self.frames_depth.append(frame_depth)
            self.frames_tip.append(float(observation[TIP]))

    def _predict_rotation_depth(self, depth: float) -> float | None:
        """``d_r`` [mm] of the module docstring from the frames so far, or None (failed fit)."""
        frames_depth = np.asarray(self.frames_depth)
        if frames_depth.size < MIN_FIT_FRAMES:
            return None
        spacing = float(np.median(np.diff(frames_depth)))
        even = np.arange(frames_depth[0], frames_depth[-1] + 0.5 * spacing, spacing)
        tip = np.interp(even, frames_depth, self.frames_tip)
        origin_mm, start_mm = float(even[0]), start_reference(even, tip)
        try:
            fit = fit_bicycle(even - origin_mm, tip - start_mm, window_mm=self.smoothing_window_mm)
            relative = optimal_rotation_depth(fit.l_mm, fit.phi_rad, fit.theta0_rad,
                                              self.final_depth_mm - origin_mm,
                                              self.target_offset_mm - start_mm, self.grid_mm,
                                              self.reset_heading)
        except ValueError:
            return None
        self.fit = fit
        self.predictions.append((depth, origin_mm + relative))
        return origin_mm + relative

    def _command(self, observation):
        self._record_frame(observation)
        depth = float(observation[DEPTH])
        if ("rotation" not in self.inputs or self.rotation_depth_mm is not None
                or depth < self._next_fit_mm - 1e-9):
            return 0.0, False
        self._next_fit_mm = depth + self.refit_every_mm
        predicted = self._predict_rotation_depth(depth)
        rotate = predicted is not None and depth >= predicted - 1e-9
        if rotate:
            self.rotation_depth_mm = depth
        return 0.0, rotate
