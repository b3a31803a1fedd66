"""The open-loop steering schedule of a scenario, written once for every engine.

:class:`SteeringSchedule` turns a scenario's ``[steering]`` table into the two inputs of the bench
at any insertion depth ``d`` [mm]: the guide's lateral force vector ``(F_x, F_y)`` [N] and the
commanded roll angle ``phi`` [deg] of the needle base (axes, signs and angles of
:mod:`needlesim.conventions`). Both benches execute it through :class:`SteeringDriver`
(:meth:`needlesim.bench.Bench.apply_steering`, every time step); the quasi-static 3D energy model
(the 3D planner's prediction, :func:`needlesim.experiments.common.schedule_3d`) through
:meth:`SteeringSchedule.guide_force_profile_N` and :meth:`SteeringSchedule.servo_roll_deg` on a
depth grid.

Guide force. Each lateral segment applies ``force_N`` along ``direction_deg`` (the unit vector
:func:`~needlesim.conventions.force_direction`, ``(cos theta, sin theta)``; 90, the default, is the
planar ``+y``) for ``start_mm <= d < end_mm``; overlapping segments add.

Roll angle. The commanded angle is the sum of

* the rotation events passed, ``d >= depth``: each ``steering.rotations_mm`` entry turns the base
  by 180 degrees, each ``steering.rotations`` entry by its ``angle_deg`` (a relative turn,
  right-handed about ``+z``); events at one depth add, in the order ``rotations_mm`` then
  ``rotations``;
* duty-cycled spinning (Minhas et al., IEEE EMBC 2007; Engh et al., Neurosurgery 67(4), 2010):
  the depth from the start of the run (``insertion.pre_insertion_mm``) is cut into periods of
  ``P = spin_period_mm``; each period is a dwell of ``(1 - duty_cycle) P`` followed by one full
  turn (+360 degrees) over ``duty_cycle P`` at the constant rate ``360 / (duty_cycle P)`` deg/mm,
  i.e. :func:`spin_rate_deg_s` at the insertion speed. ``duty_cycle = 0``: no spin; 1: continuous
  spin. A full turn leaves the angle where it was, so the rotation events set the roll of the
  dwells, the direction in which the bevel steers, and the duty cycle how much of the depth it
  steers there (the bevel force averages out over a turn). The angle is not wrapped: it is the
  base's, which the servo turns on and on.

Rotation servo. Each bench turns the base toward the commanded angle at its servo speed
(:func:`rotation_speed_deg_s`): the testbed in time, each physics step
(:meth:`needlesim.bench.Bench.rotate`, both engines), the quasi-static 3D model in depth, at
that speed over the insertion speed (:meth:`SteeringSchedule.servo_roll_deg`, the same rule
written for depth). The
default speed is the testbed's, 180 degrees over ``steering.rotation_ramp_mm`` of insertion, or
720 deg/s when that ramp is 0, raised to the spin rate where that is faster; the scenario loader
refuses a spin faster than :data:`MAX_ROTATION_SPEED_DEG_S`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from needlesim import validation
from needlesim.conventions import force_direction
from needlesim.models.profiles import lateral_force_profile

MAX_ROTATION_SPEED_DEG_S = 1800.0
"""The fastest turn the rotation servo makes [deg/s] (5 turns per second, 300 rpm). On the
testbed's default 10 ms physics step that is 18 degrees per step, 20 samples of the bevel force per
turn; a duty-cycled spin that needs more is refused by the scenario loader (``steering.duty_cycle``).
"""

DEFAULT_ROTATION_SPEED_DEG_S = 720.0
"""The rotation servo's speed without a ``steering.rotation_ramp_mm`` [deg/s] (180 degrees in 0.25 s)."""

MODEL_ROLL_STEP_DEG = 10.0
"""The most the roll angle turns within one step of the quasi-static 3D model's insertion [deg]
(:meth:`SteeringSchedule.model_depths`): a spin is solved at 36 angles per turn."""


def spin_rate_deg_s(duty_cycle: float, spin_period_mm: float, speed_mm_s: float) -> float:
    """The servo rate [deg/s] of a duty-cycled spin: one full turn over ``duty_cycle *
    spin_period_mm`` of insertion at ``speed_mm_s``, ``360 speed / (duty_cycle P)``; 0 without spin."""
    if duty_cycle <= 0:
        return 0.0
    return 360.0 * speed_mm_s / (duty_cycle * spin_period_mm)


def rotation_speed_deg_s(steering, speed_mm_s: float) -> float:
    """The rotation servo's default speed [deg/s] for a scenario's ``steering`` at the insertion
    speed ``speed_mm_s`` (module docstring): 180 degrees over ``rotation_ramp_mm`` of insertion, or
    :data:`DEFAULT_ROTATION_SPEED_DEG_S` without a ramp, at least the spin rate."""
    ramp = steering.rotation_ramp_mm
    speed = 180.0 * speed_mm_s / ramp if ramp > 0 else DEFAULT_ROTATION_SPEED_DEG_S
    return max(speed, spin_rate_deg_s(steering.duty_cycle, steering.spin_period_mm, speed_mm_s))


@dataclass(frozen=True)
class SteeringSchedule:
    """A scenario's open-loop steering as functions of depth (module docstring). Build it with
    :meth:`of`; depths in mm, angles in degrees, forces in N."""

    events: tuple[tuple[float, float], ...]
    """Rotation events ``(depth_mm, angle_deg)`` in order of depth (``rotations_mm`` first at a tie)."""
    segments: tuple[tuple[float, float, float, float, float], ...]
    """Lateral segments ``(start_mm, end_mm, force_N, ux, uy)``, ``(ux, uy)`` the force's direction."""
    duty_cycle: float
    spin_period_mm: float
    start_mm: float
    """Where the run starts, the duty cycle's first period (``insertion.pre_insertion_mm``)."""

    @classmethod
    def of(cls, scenario) -> SteeringSchedule:
        """The schedule of a validated :class:`~needlesim.scenario.Scenario`."""
        steering = scenario.steering
        events = [(float(depth), 180.0) for depth in steering.rotations_mm]
        events += [(event.depth_mm, event.angle_deg) for event in steering.rotations]
        segments = tuple((seg.start_mm, seg.end_mm, seg.force_N, *force_direction(seg.direction_deg))
                         for seg in steering.lateral)
        return cls(events=tuple(sorted(events, key=lambda event: event[0])), segments=segments,
                   duty_cycle=steering.duty_cycle, spin_period_mm=steering.spin_period_mm,
                   start_mm=scenario.insertion.pre_insertion_mm)

    # guide force -------------------------------------------------------------------------------
    def guide_force_N(self, depth_mm: float) -> tuple[float, float]:
        """The guide force ``(F_x, F_y)`` [N] at one depth: the segments with ``start_mm <= d <
        end_mm``, summed in file order."""
        on = [(force, ux, uy) for start, end, force, ux, uy in self.segments if start <= depth_mm < end]
        return sum(force * ux for force, ux, _ in on), sum(force * uy for force, _, uy in on)

    def guide_force_profile_N(self, depth_mm) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`guide_force_N` at every depth of an array: ``(F_x, F_y)`` arrays."""
        return tuple(lateral_force_profile(depth_mm, [(start, end, force * u[axis]) for start, end, force, *u
                                                      in self.segments]) for axis in (0, 1))

    # roll angle --------------------------------------------------------------------------------
    def event_roll_deg(self, depth_mm: float) -> float:
        """The sum of the rotation events at or before ``depth_mm`` [deg]."""
        return sum(angle for depth, angle in self.events if depth <= depth_mm)

    def spin_deg(self, depth_mm):
        """The duty cycle's turning so far at ``depth_mm`` (scalar or array) [deg]: 360 per finished
        spin plus the part of the current one; 0 before the start of the run or without spin."""
        if self.duty_cycle <= 0:
            return np.zeros(np.shape(depth_mm)) if np.ndim(depth_mm) else 0.0
        period = self.spin_period_mm
        run = np.maximum(np.asarray(depth_mm, dtype=float) - self.start_mm, 0.0)
        turns = np.floor(run / period)
        dwell = (1.0 - self.duty_cycle) * period
        part = np.clip((run - turns * period - dwell) / (self.duty_cycle * period), 0.0, 1.0)
        angle = 360.0 * (turns + part)
        return angle if np.ndim(depth_mm) else float(angle)

    def target_roll_deg(self, depth_mm: float) -> float:
        """The commanded roll angle at ``depth_mm`` [deg]: events plus spin (module docstring)."""
        return self.event_roll_deg(depth_mm) + self.spin_deg(depth_mm)

    def rotation_count(self, depth_mm: float) -> int:
        """The rotations commanded up to ``depth_mm``: the events passed plus the spins begun."""
        count = sum(1 for depth, _ in self.events if depth <= depth_mm)
        if self.duty_cycle > 0:
            count += math.ceil(self.spin_deg(depth_mm) / 360.0 - 1e-12)
        return count

    def next_change_mm(self, depth_mm: float, resolution_mm: float) -> float:
        """The next depth beyond ``depth_mm`` where the commands change [mm]: a segment's start or
        end, a rotation event, or, while a duty cycle spins, ``depth_mm + resolution_mm`` (the
        depth over which a bench resolves a held command; :func:`math.inf` when nothing changes)."""
        knots = [d for start, end, *_ in self.segments for d in (start, end)] + [d for d, _ in self.events]
        later = [d for d in knots if d > depth_mm]
        if self.duty_cycle > 0:
            later.append(depth_mm + float(resolution_mm))
        return min(later, default=math.inf)

    def _knots(self, end_mm: float) -> tuple[list[float], list[float], list[float]]:
        """Where the commanded angle changes its course over ``[start_mm, end_mm]``: depths,
        jumps there (event turns) and the slope after them [deg/mm] (0 or the spin's)."""
        depths = {self.start_mm, end_mm} | {d for d, _ in self.events if self.start_mm < d < end_mm}
        slope_at = {}
        if self.duty_cycle > 0:
            period, dwell = self.spin_period_mm, (1.0 - self.duty_cycle) * self.spin_period_mm
            rate = 360.0 / (self.duty_cycle * period)
            for k in range(math.ceil((end_mm - self.start_mm) / period) + 1):
                begin = self.start_mm + k * period
                for depth, slope in ((begin, 0.0 if dwell > 0 else rate), (begin + dwell, rate)):
                    if depth < end_mm:
                        slope_at[depth] = slope
                        depths.add(depth)
        ordered = sorted(depths)
        jumps = [sum(a for d, a in self.events if d == depth or (depth == self.start_mm and d <= depth))
                 for depth in ordered]
        slopes, slope = [], 0.0
        for depth in ordered:
            slope = slope_at.get(depth, slope)
            slopes.append(slope)
        return ordered, jumps, slopes

    def servo_roll_knots(self, rate_deg_per_mm: float, end_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """The base angle a rotation servo delivers from the start of the run to ``end_mm``, turning
        toward the commanded angle at most ``rate_deg_per_mm`` (from 0 at the start): the knots
        ``(depth_mm, angle_deg)`` of that piecewise-linear function, exact (a spin faster than the
        servo falls behind)."""
        rate = float(validation.positive("rate_deg_per_mm", rate_deg_per_mm))
        depths, jumps, slopes = self._knots(float(end_mm))
        out_d, out_a = [depths[0]], [0.0]
        target = servo = 0.0
        for i in range(len(depths) - 1):
            lo, hi, slope = depths[i], depths[i + 1], slopes[i]
            target += jumps[i]
            while lo < hi:  # at most two pieces: toward the target at the servo's rate, then following it
                error = target - servo
                if error == 0.0 and slope <= rate:
                    target += slope * (hi - lo)
                    servo, lo = target, hi
                    break
                direction = 1.0 if error > 0 or (error == 0.0 and slope > 0) else -1.0
                closing = rate - direction * slope  # how fast |error| shrinks
                reach = abs(error) / closing if closing > 0 and error != 0.0 else math.inf
                if reach >= hi - lo:
                    servo += direction * rate * (hi - lo)
                    target += slope * (hi - lo)
                    lo = hi
                else:
                    target += slope * reach
                    servo, lo = target, lo + reach
                    out_d.append(lo)
                    out_a.append(servo)
            out_d.append(hi)
            out_a.append(servo)
        return np.array(out_d), np.array(out_a)

    def servo_roll_deg(self, depth_mm, rate_deg_per_mm: float) -> np.ndarray:
        """The servo's base angle [deg] (:meth:`servo_roll_knots`) at the depths ``depth_mm``
        (within the run)."""
        depth = validation.finite("depth_mm", depth_mm)
        knots = self.servo_roll_knots(rate_deg_per_mm, float(np.max(depth)))
        return np.interp(depth, *knots)

    def model_depths(self, sample_depths_mm, rate_deg_per_mm: float) -> np.ndarray:
        """The quasi-static 3D model's step depths for an insertion through ``sample_depths_mm``
        (increasing, beyond the start of the run): those samples, the servo's knots
        (:meth:`servo_roll_knots`), and more steps where it turns, so that the angle moves at most
        :data:`MODEL_ROLL_STEP_DEG` per step (points within 1 nm of another are left out)."""
        samples = validation.strictly_increasing("sample_depths_mm", sample_depths_mm, min_samples=1)
        knots_d, knots_a = self.servo_roll_knots(rate_deg_per_mm, float(samples[-1]))
        extra = [knots_d]
        for i in range(knots_d.size - 1):
            pieces = math.ceil(abs(knots_a[i + 1] - knots_a[i]) / MODEL_ROLL_STEP_DEG - 1e-9)
            extra.append(np.linspace(knots_d[i], knots_d[i + 1], max(pieces, 1) + 1)[1:-1])
        extra = np.unique(np.concatenate(extra))
        extra = extra[(extra > self.start_mm) & (extra < samples[-1])]
        at = np.searchsorted(samples, extra)
        gap = np.minimum(np.abs(extra - samples[np.maximum(at - 1, 0)]),
                         np.abs(extra - samples[np.minimum(at, samples.size - 1)]))
        extra = extra[gap > 1e-6]
        extra = extra[np.append(True, np.diff(extra) > 1e-6)] if extra.size else extra
        return np.union1d(samples, extra)


class SteeringDriver:
    """Executes a :class:`SteeringSchedule` on a bench as its depth advances: call :meth:`update`
    before every time step. It remembers what it has commanded (events done, spin so far), so an
    insertion may be run in pieces; events at or before the depth of the first update turn at once.
    """

    def __init__(self, schedule: SteeringSchedule, has_guide: bool):
        self.schedule = schedule
        self._has_guide = bool(has_guide)
        self._done = 0
        self._spin = 0.0

    def update(self, bench, depth_mm: float) -> tuple[float, float] | None:
        """Command ``bench`` for ``depth_mm``: the guide force of the segments (when the schedule has
        any and the bench a guide; set when it differs from the guide's set-point or the guide is in
        another mode), each event passed (:meth:`rotate` by its angle), and the spin's progress
        (:meth:`rotate` by the angle turned since the last update). Returns the guide force
        commanded, or None when the schedule does not command the guide."""
        schedule = self.schedule
        commanded = None
        if self._has_guide and schedule.segments:
            commanded = schedule.guide_force_N(depth_mm)
            if commanded != tuple(bench.guide_setpoint_N) or bench.guide_mode != "force":
                bench.set_guide_force(commanded)
        events = schedule.events
        while self._done < len(events) and depth_mm >= events[self._done][0]:
            bench.rotate(events[self._done][1])
            self._done += 1
        if schedule.duty_cycle > 0:
            spin = schedule.spin_deg(depth_mm)
            if spin != self._spin:
                bench.rotate(spin - self._spin)
                self._spin = spin
        return commanded
