"""Engines behind the steering environments: one backend over either bench, one sensor layer.

Interface (what :class:`~needlesim.envs.needle_steering.NeedleSteeringEnv` calls)::

    backend.reset(params: EpisodeParams, seed: int)         # new insertion, pre-inserted
    backend.step(lateral_force_N, rotate, roll_deg=0.0)     # one control period
    backend.measurement() -> Measurement                    # what the controller may see
    backend.truth() -> Truth                                # ground truth (info only)
    backend.shape() -> (z_mm, u_mm)                         # true needle shape now, z from template
    backend.measurement_3d() -> Measurement3D               # both lateral axes (the 3D env)
    backend.truth_3d() -> Truth3D
    backend.centreline_mm() -> (N, 3)                       # true centreline, template coordinates
    backend.done                                            # the final depth is reached
    backend.step_depths_mm                                  # (nominal) depth at the end of each step

:class:`BenchBackend` drives either engine through the same bench interface: the MuJoCo testbed
(``engine="sim"``, the default; :class:`needlesim.testbed.Testbed`) or the energy-model bench
(``engine="model"``; :class:`needlesim.model_bench.ModelBench`, the Chapter 6 energy model in time,
several times faster). Both feed the same sensor chain (:mod:`needlesim.sensor_chain`) and drive
the same guide stage and force controller (:mod:`needlesim.guide`), so an observation row means the
same thing on both engines by construction; what still differs is the physics of the two needles
(:mod:`needlesim.model_bench` lists it; tests/test_model_bench.py measures it).

The episode's tissue and bench (:class:`~needlesim.envs.randomization.EpisodeParams`) become the
bench's scenario (:func:`episode_scenario`: layers, stiffnesses, tip force, template-to-tissue
distance ``c`` with the guide kept ``c1`` from the tissue, and the ``[sensors]`` noise standard
deviations times the episode's ``noise_scale``); ``bench.reset(seed)`` seeds all its noise and
speckle, so one seed gives one episode bit for bit.

* A control period is ``round(T / timestep_s)`` bench steps (``T`` must be a whole number of
  them). The insertion stage is commanded to the final depth at reset and runs at the scenario
  speed; the guide gets the step's force command (its PID in force mode, fed by the guide sensor,
  clipped at the guide's 10 N limit); a rotation request turns the needle base by 180 degrees at
  ``180 v / rotation_ramp_mm`` deg/s (3 s for the 15 mm ramp at 5 mm/s).
* The episode has :attr:`BenchBackend.step_depths_mm` steps (the nominal depths); the last one runs
  bench steps until the tip is within :data:`FINAL_TOLERANCE_MM` of the final depth, so the episode
  ends there (on the sim the tip trails the stage by the bent rod's geometric shortening, up to a few
  tenths of a millimetre, so that step takes a little longer than ``T``).
* Observations, read at the end of the period: ``depth_mm`` the stage encoder (pre-insertion plus
  the carriage's travel); ``tip_mm`` the ultrasound tracker's needle ``y`` in the newest frame where
  it found the needle (the probe follows the tip :data:`needlesim.sensor_chain.PROBE_OFFSET_MM`
  behind it), held between frames, and ``tip_age_s`` that frame's age; ``base_force_N`` and
  ``base_moment_Nm``: the base F/T sensor on the insertion stage's chuck (Butterworth-filtered ``F``
  and the clamp moment ``M_b = M_R - F c``): on the template bench the chuck carries only what
  passes through the template, so these are sensor noise around a few millinewtons on the sim and
  noise around 0 on the model bench, whose template is rigid; ``guide_force_N`` the guide sensor;
  ``bevel_sign`` the cosine of the rotation encoder's angle (``+1`` / ``-1`` at rest, through 0
  while turning); ``rotations`` the count.
* Ground truth (``truth()``): the tip's ``y``, the bevel direction's ``y`` component at the tip
  (on the sim it lags the encoder by the torsion), the guide's true contact force.
* Both lateral axes (``measurement_3d()``, ``truth_3d()``; the 3D env,
  :mod:`needlesim.envs.needle_steering_3d`): the same readings with their ``x`` rows (the tracker's
  ``(x, y)`` in the newest frame where it found the needle, the F/T sensor's force and clamp moment
  per axis, the guide sensor's ``(x, y)``, the rotation encoder's angle), and the true tip
  ``(x, y)``, bevel direction ``(x, y)`` at the tip and guide force ``(x, y)``. The guide force
  command may be ``(x, y)`` and ``roll_deg`` turns the base by that much more at the bench's servo
  speed.
* ``sensor_noise=False``: zero force, moment and guide noise and no speckle (the tracker still works
  on the pixel image).
* ``bench_options``: keyword arguments of the engine's bench class (``n_segments``,
  ``timestep_s``, ... for the testbed; ``timestep_s``, ``n_modes``, ``planar`` for the model bench;
  ``rotation_speed_deg_s`` for both). Bench reuse:
  an episode whose scenario equals the previous one only resets the bench; any other builds a new
  one (a testbed costs 0.09 s at 20 segments and 0.12 s at 40, against about 1.2 s for a 140 mm
  episode at 40 segments, benchmarks/bench_envs.py).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from typing import NamedTuple

import numpy as np

from needlesim import validation
from needlesim.conventions import MM
from needlesim.envs.randomization import EpisodeParams
from needlesim.experiments.bench_run import ENGINES, bench_class
from needlesim.models.energy import insertion_depths
from needlesim.scenario import Layer, Scenario

DEFAULT_ENGINE = "sim"
"""The default engine: the MuJoCo testbed (:mod:`needlesim.envs.needle_steering` says why)."""

FINAL_TOLERANCE_MM = 1e-3
"""The last step of an episode ends once the tip is this close to the final depth [mm]."""


class Measurement(NamedTuple):
    """What a real controller has after a step (units in the names)."""

    depth_mm: float
    tip_mm: float
    tip_age_s: float
    base_force_N: float
    base_moment_Nm: float
    guide_force_N: float
    bevel_sign: float
    rotations: int


class Truth(NamedTuple):
    """Ground truth after a step: true tip, applied (ramped) bevel sign, applied guide force."""

    tip_mm: float
    bevel_sign: float
    lateral_force_N: float
    time_s: float


class Measurement3D(NamedTuple):
    """What a real controller has after a step, both lateral axes (``(x, y)`` pairs; units in the
    names): the stage encoder's depth, the tracker's tip ``(x, y)`` (newest frame where it found the
    needle, held) and that frame's age, the base F/T sensor's force and clamp moment ``M_b`` per
    axis, the guide sensor's ``(x, y)``, the rotation encoder's angle."""

    depth_mm: float
    tip_xy_mm: tuple[float, float]
    tip_age_s: float
    base_force_N: tuple[float, float]
    base_moment_Nm: tuple[float, float]
    guide_force_N: tuple[float, float]
    rotation_deg: float


class Truth3D(NamedTuple):
    """Ground truth after a step, both lateral axes: the true tip ``(x, y)`` [mm] and depth [mm],
    the bevel direction ``(x, y)`` at the tip, the applied guide force ``(x, y)`` [N], the time [s]."""

    tip_xy_mm: tuple[float, float]
    tip_depth_mm: float
    bevel_xy: tuple[float, float]
    lateral_force_N: tuple[float, float]
    time_s: float


def episode_scenario(scenario: Scenario, params: EpisodeParams, sensor_noise: bool) -> Scenario:
    """``scenario`` with the episode's tissue and bench (module docstring, sim engine): layers, tip
    force, template-to-tissue distance ``c`` (guide at ``params.guide_mm``), the ``[sensors]`` noise
    times ``params.noise_scale``, or no noise and no speckle when ``sensor_noise`` is False."""
    layers = tuple(Layer(start_mm=float(start), stiffness_kPa=float(k)) for start, k in params.layers)
    tissue = dataclasses.replace(scenario.tissue, layers=layers, tip_force_N=float(params.tip_force_N))
    c = float(params.template_to_tissue_mm)
    setup = dataclasses.replace(scenario.setup, template_to_tissue_mm=c,
                                guide_to_tissue_mm=c - float(params.guide_mm))
    s = scenario.sensors
    scale = float(params.noise_scale) if sensor_noise else 0.0
    sensors = dataclasses.replace(s, force_noise_N=s.force_noise_N * scale,
                                  moment_noise_Nm=s.moment_noise_Nm * scale,
                                  guide_noise_N=s.guide_noise_N * scale,
                                  ultrasound_speckle=s.ultrasound_speckle and sensor_noise)
    return dataclasses.replace(scenario, tissue=tissue, setup=setup, sensors=sensors)


def _trim_heap() -> None:
    """``malloc_trim(0)`` where the C library has it (glibc): MuJoCo's model and data are freed
    into the C heap, which otherwise keeps them resident (about 3 MB per env made and closed)."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        ctypes.CDLL(name).malloc_trim(0)
    except (OSError, AttributeError, TypeError):
        pass  # not glibc: nothing to do


class BenchBackend:
    """One control loop over either bench engine (module docstring): the MuJoCo testbed
    (``engine="sim"``, :class:`needlesim.testbed.Testbed`) or the energy-model bench
    (``engine="model"``, :class:`needlesim.model_bench.ModelBench`), both read through the same
    sensor chain (:mod:`needlesim.sensor_chain`), so every observation row means the same on both.
    ``scenario``: template-bench scenario; ``control_period_s``: T, a whole number of the bench's
    ``timestep_s``; ``sensor_noise``: bool; ``bench_options``: keyword arguments of the engine's
    bench class."""

    def __init__(self, engine: str, scenario: Scenario, control_period_s: float, sensor_noise: bool,
                 bench_options: dict | None = None):
        self.engine = validation.one_of("engine", engine, set(ENGINES))
        if scenario.setup.kind != "template":
            raise ValueError(f"scenario must be a template-bench scenario (setup.kind = 'template'), "
                             f"got {scenario.setup.kind!r}")
        validation.one_of("sensor_noise", sensor_noise, {False, True})
        if bench_options is not None and not isinstance(bench_options, dict):
            raise ValueError(f"bench_options must be a dict of keyword arguments of the {engine} engine's "
                             f"bench, got {bench_options!r}")
        self.bench_options = dict(bench_options or {})
        allowed = set(inspect.signature(bench_class(self.engine)).parameters) - {"scenario", "seed"}
        unknown = sorted(set(self.bench_options) - allowed)
        if unknown:
            raise ValueError(f"bench_options: the {self.engine} engine's bench takes {sorted(allowed)}, "
                             f"got {unknown}")
        ins = scenario.insertion
        self.period_s = float(validation.positive("control_period_s", control_period_s))
        timestep = float(validation.positive("bench_options['timestep_s']",
                                             self.bench_options.get("timestep_s", scenario.sim.timestep_s)))
        self.physics_steps = round(self.period_s / timestep)
        if self.physics_steps < 1 or abs(self.physics_steps * timestep - self.period_s) > 1e-9 * self.period_s:
            raise ValueError(f"control_period_s must be a whole number of the bench's timestep_s "
                             f"({timestep:g} s), got {self.period_s:g} s")
        self.scenario = scenario
        self.sensor_noise = sensor_noise
        self.speed_mm_s = ins.speed_mm_s
        self.pre_insertion_mm = ins.pre_insertion_mm
        self.final_depth_mm = ins.depth_mm
        self.ramp_mm = scenario.steering.rotation_ramp_mm
        self.step_depths_mm = insertion_depths(ins.depth_mm, self.speed_mm_s * self.period_s,
                                               ins.pre_insertion_mm)
        self.bench = None
        self._started = False

    # ------------------------------------------------------------------------ episode
    def reset(self, params: EpisodeParams, seed: int) -> None:
        """Start an insertion with ``params`` (the bench pre-inserted straight); ``seed`` seeds
        every noise source of the bench."""
        self.params = params
        scenario = episode_scenario(self.scenario, params, self.sensor_noise)
        if self.bench is None or self.bench.scenario != scenario:
            self.close()
            self.bench = bench_class(self.engine)(scenario, seed=seed, **self.bench_options)
            self.bench.on_frame = self._on_frame
        self._frame_tip, self._frame_time, self._frame_x = 0.0, 0.0, 0.0
        self.bench.reset(seed)
        self.bench.set_depth_command(self.final_depth_mm)
        self._index = 0
        self._rotations = 0
        self._finished = False
        self._started = True
        self._read()

    def close(self) -> None:
        """Free the bench now (not at the next garbage collection: its frame hook refers back to
        this backend) and hand the freed heap back to the operating system (:func:`_trim_heap`)."""
        if self.bench is not None:
            self.bench.on_frame = None
            self.bench = None
            if self.engine == "sim":
                _trim_heap()

    def _on_frame(self, frame) -> None:
        if frame.detected_xy_mm is not None:
            self._frame_tip, self._frame_time = float(frame.detected_xy_mm[1]), float(frame.time_s)
            self._frame_x = float(frame.detected_xy_mm[0])

    @property
    def done(self) -> bool:
        return self._finished

    @property
    def time_s(self) -> float:
        return self.bench.time_s

    def step(self, lateral_force_N, rotate: bool, roll_deg: float = 0.0) -> None:
        """Advance one control period with the guide force command ``lateral_force_N`` [N] (a
        scalar, ``y``, or ``(x, y)``); ``rotate``: start a 180-degree rotation now; ``roll_deg``:
        turn the base by that much more [deg] (at the bench's servo speed)."""
        if not self._started or self.done:
            raise RuntimeError("the insertion is over (or was never started); call reset()")
        bench = self.bench
        if rotate:
            bench.rotate(180.0)
            self._rotations += 1
        if roll_deg:
            bench.rotate(roll_deg)
        if np.ndim(lateral_force_N) == 0:
            bench.set_guide_force(float(lateral_force_N))
        else:
            bench.set_guide_force(lateral_force_N)
        self._index += 1
        goal = self.final_depth_mm - FINAL_TOLERANCE_MM
        if self._index < self.step_depths_mm.size:
            bench.step(self.physics_steps)
        else:
            stall = 10 * self.physics_steps + int(10 * (self.final_depth_mm - bench.depth_mm + 1)
                                                  / (self.speed_mm_s * bench.timestep_s))
            for _ in range(stall):
                bench.step()
                if bench.depth_mm >= goal:
                    break
            else:
                raise RuntimeError(f"insertion stalled at {bench.depth_mm:.3f} mm "
                                   f"(final depth {self.final_depth_mm} mm)")
        self._finished = self._index >= self.step_depths_mm.size
        self._read()

    # ------------------------------------------------------------------------ sensing
    def _read(self) -> None:
        bench = self.bench
        self._measurement_3d = self._truth_3d = None  # made on the first request after the step
        reading = bench.measurements
        force = float(reading["base_force_N"][1])
        moment = float(reading["base_moment_about_sensor_Nm"][1]) - force * reading["base_sensor_offset_mm"] * MM
        guide = 0.0 if reading["guide_force_N"] is None else float(reading["guide_force_N"][1])
        true = bench.sensors
        encoder_mm = self.pre_insertion_mm + float(true["carriage_mm"])
        self._measurement = Measurement(
            encoder_mm, self._frame_tip, max(bench.time_s - self._frame_time, 0.0), force, moment,
            guide, math.cos(math.radians(true["rotation_deg"])), self._rotations)
        self._truth = Truth(bench.tip_mm, float(bench.bevel_direction[1]),
                            float(true["guide_force_N"][1]), bench.time_s)

    def measurement(self) -> Measurement:
        """The sensors' readings after the last step (module docstring)."""
        return self._measurement

    def truth(self) -> Truth:
        return self._truth

    def measurement_3d(self) -> Measurement3D:
        """The sensors' readings after the last step in both lateral axes (module docstring)."""
        if self._measurement_3d is not None:
            return self._measurement_3d
        bench = self.bench
        reading = bench.measurements
        force, about_sensor = reading["base_force_N"], reading["base_moment_about_sensor_Nm"]
        arm = reading["base_sensor_offset_mm"] * MM
        guide = (0.0, 0.0) if reading["guide_force_N"] is None else tuple(float(v) for v in reading["guide_force_N"])
        m = self._measurement
        self._measurement_3d = Measurement3D(
            m.depth_mm, (self._frame_x, self._frame_tip), m.tip_age_s, (float(force[0]), float(force[1])),
            (float(about_sensor[0]) - float(force[0]) * arm, float(about_sensor[1]) - float(force[1]) * arm),
            guide, float(bench.sensors["rotation_deg"]))
        return self._measurement_3d

    def truth_3d(self) -> Truth3D:
        """Ground truth after the last step in both lateral axes (module docstring)."""
        if self._truth_3d is None:
            bench = self.bench
            tip, bevel, (fx, fy) = bench.tip_position_mm, bench.bevel_direction, bench.guide_contact_force()
            self._truth_3d = Truth3D((float(tip[0]), float(tip[1])), float(bench.depth_mm),
                                     (float(bevel[0]), float(bevel[1])), (float(fx), float(fy)), bench.time_s)
        return self._truth_3d

    def centreline_mm(self) -> np.ndarray:
        """The true needle centreline now, (N, 3) points ``(x, y, depth)`` [mm] in the template
        coordinates (``depth`` below the tissue surface, negative outside it), base to tip."""
        points = self.bench.polyline_m() / MM
        points[:, 2] -= self.bench.surface_z_mm()
        return points

    def shape(self, spacing_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """True needle shape ``(z_mm from the template, u_mm)`` from the template face to the tip,
        the bench's shape sampled at most ``spacing_mm`` apart (and at its own points)."""
        z, u = self.bench.shape_mm()
        inside = z > 0.0
        grid = np.arange(0.0, float(z[-1]), float(spacing_mm))
        zs = np.union1d(grid, z[inside])
        return zs, np.interp(zs, z, u)


def make_backend(engine: str, scenario: Scenario, control_period_s: float, sensor_noise: bool = True,
                 bench_options: dict | None = None) -> BenchBackend:
    """The backend for ``engine`` (:data:`ENGINES`); arguments as for :class:`BenchBackend`."""
    return BenchBackend(engine, scenario, control_period_s, sensor_noise, bench_options)
