"""Engines behind the steering environments: one small interface, the energy model and the MuJoCo testbed.

Interface (what :class:`~needlesim.envs.needle_steering.NeedleSteeringEnv` calls)::

    backend.reset(params: EpisodeParams, seed: int)         # new insertion, pre-inserted
    backend.step(lateral_force_N: float, rotate: bool)      # one control period
    backend.measurement() -> Measurement                    # what the controller may see
    backend.truth() -> Truth                                # ground truth (info only)
    backend.shape() -> (z_mm, u_mm)                         # true needle shape now, z from template
    backend.done                                            # the final depth is reached
    backend.step_depths_mm                                  # (nominal) depth at the end of each step

Model engine
------------

:class:`ModelBackend` (``engine="model"``, about 15x faster than the sim) runs the quasi-static Chapter 6
energy model :class:`needlesim.models.energy.InsertionModel` of the template bench, with the
scenario's tissue physics (``tissue.path_rule``, ``needle.bevel_length_mm``; conventions). A control period
``T`` advances the depth by ``v T`` (``v`` the scenario's speed; the last step ends exactly at the
final depth), in model steps of at most the scenario's ``insertion.step_mm``. The guide force
controller is ideal (the applied force is the command for the whole period). A rotation request
flips the commanded bevel sign at once (motor and encoder); the tip force's sign follows with the
scenario's ``steering.rotation_ramp_mm`` (thesis Section 6.2.1, "within 3 seconds"), as
:func:`needlesim.models.control.simulate_control` does: the rotation is recorded at the depth where
it was requested and the applied sign at a model step is
``profiles.bevel_sign(depth, rotation_depths, ramp)``.

Sensors on the model engine (modelled here, not published in the thesis; ``SensorNoise`` fields):

* Ultrasound tip: frames at ``k / f_us`` s (``f_us`` = 20 Hz) from the start of the insertion; a
  frame measures the true tip deflection at the frame's depth (the tip trajectory is piecewise linear
  between model steps) plus Gaussian noise of 0.03 mm (the tracker's accuracy, Section 2.3.2),
  rounded to the 0.064 mm pixel; the newest frame is held between frames, its age is reported.
  This stands in for the image-and-tracker chain of :mod:`needlesim.ultrasound`, which the sim
  engine runs.
* Base force and moment: on the template bench the model's "base" is the fixed template; the
  reading is the resultant of every load on the needle about the template face,
  ``InsertionModel.base_resultants`` (= minus the template's reaction; signs of
  :mod:`needlesim.conventions`), through a :class:`needlesim.sensors.ForceTorqueSensor` at the
  template (no offset, no filter).
* Guide force: the applied guide force through a :class:`needlesim.sensors.GuideForceSensor`.
* Force noise: the JR3 raw per-sample noise of :mod:`needlesim.sensors` (0.55 N, 0.014 N m at
  1 kHz) averaged over the control period, so the reading's std is ``sigma / sqrt(1 kHz * T)``.
* ``sensor_noise=False`` (:data:`IDEAL_SENSORS`): no noise and no pixel rounding (the 20 Hz frame
  rate stays).

Sim engine
----------

:class:`SimBackend` (``engine="sim"``, the default) runs the MuJoCo testbed :class:`needlesim.testbed.Testbed`
(physics, actuators and sensor chain documented there). The episode's tissue and bench
(:class:`~needlesim.envs.randomization.EpisodeParams`) become the testbed's scenario
(:func:`episode_scenario`: layers, stiffnesses, tip force, template-to-tissue distance ``c`` with
the guide kept ``c1`` from the tissue, and the ``[sensors]`` noise standard deviations times the
episode's ``noise_scale``); ``Testbed.reset(seed)`` seeds all its noise and speckle, so one seed
gives one episode bit for bit.

* A control period is ``round(T / timestep_s)`` physics steps (``T`` must be a whole number of
  them). The insertion stage is commanded to the final depth at reset and runs at the scenario
  speed; the guide gets the step's force command (:meth:`Testbed.set_guide_force`, its PID in force
  mode, clipped at the guide's 10 N limit); a rotation request calls ``Testbed.rotate(180)``, the
  rotation servo turns at ``180 v / rotation_ramp_mm`` deg/s (3 s for the 15 mm ramp at 5 mm/s)
  and the torsion carries it to the tip.
* The episode has the model engine's number of steps (:attr:`step_depths_mm`, the nominal depths);
  the last one runs physics steps until the tip is within :data:`FINAL_TOLERANCE_MM` of the final
  depth, so the episode ends there. The tip's depth trails the nominal ``v t`` (measured: 0.33 mm at
  30 mm with 40 segments, 0.11 mm with 20), so the last step takes up to a few
  tenths of a second longer than ``T``.
* Observations, read at the end of the period: ``depth_mm`` the tip's depth (the stage encoder's
  reading; it differs from the carriage travel only by the needle's axial shortening, < 0.1 mm);
  ``tip_mm`` the ultrasound tracker's needle ``y`` in the newest frame where it found the needle
  (the probe follows the tip :data:`needlesim.sensor_chain.PROBE_OFFSET_MM` behind it), held between
  frames, and ``tip_age_s`` that frame's age; ``base_force_N`` and ``base_moment_Nm``: the base F/T
  sensor on the insertion stage's chuck (Butterworth-filtered ``F`` and the clamp moment
  ``M_b = M_R - F c``, :attr:`Testbed.measurements`). On the template bench the chuck carries only
  what passes through the template, so these are small, unlike the model engine's template
  resultants; ``guide_force_N`` the guide sensor; ``bevel_sign`` the cosine of the rotation
  encoder's angle (``+1`` / ``-1`` at rest, through 0 while turning); ``rotations`` the count.
* Ground truth (``truth()``): the tip's ``y``, the bevel direction's ``y`` component at the tip
  (the applied bevel sign, lagging the encoder by the torsion), the guide's true contact force.
* ``sensor_noise=False``: zero force, moment and guide noise and no speckle (the tracker still
  works on the pixel image); a :class:`SensorNoise` instance is the model engine's and is refused.
* ``testbed_options``: keyword arguments of :class:`~needlesim.testbed.Testbed` (``n_segments``,
  ``timestep_s``, ...). Testbed reuse: an episode whose scenario equals the previous one only resets
  the testbed; any other builds a new one. Building costs 0.09 s at 20 segments and 0.12 s at 40,
  against about 1.5 s for a 140 mm episode at 40 segments (benchmarks/bench_envs.py), so patching a
  built testbed's tissue in place (private state of :mod:`needlesim.testbed`) would save under 10 %
  of a randomized episode and is not done.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from needlesim import validation
from needlesim.conventions import MM
from needlesim.envs.randomization import EpisodeParams
from needlesim.experiments.common import scenario_physics
from needlesim.models.energy import InsertionModel, insertion_depths
from needlesim.models.profiles import bevel_sign
from needlesim.scenario import Layer, Scenario
from needlesim.sensors import (
    DEFAULT_NOISE_FORCE_N,
    DEFAULT_NOISE_MOMENT_NM,
    ForceTorqueSensor,
    GuideForceSensor,
)

ENGINES = ("model", "sim")
DEFAULT_ENGINE = "sim"
"""The default engine: the MuJoCo testbed (:mod:`needlesim.envs.needle_steering` says why)."""

FINAL_TOLERANCE_MM = 1e-3
"""The sim engine's last step ends once the tip is this close to the final depth [mm]."""

TRACKER_STD_MM = 0.03
"""Ultrasound tip measurement noise std [mm] (the tracker's accuracy, thesis Section 2.3.2)."""

ULTRASOUND_RATE_HZ = 20.0
"""Ultrasound frame rate [Hz]."""


@dataclass(frozen=True)
class SensorNoise:
    """Sensor noise of the model engine (module docstring). ``tip_quantum_mm = 0``: no rounding."""

    tip_std_mm: float = TRACKER_STD_MM
    tip_quantum_mm: float = 0.064
    ultrasound_rate_hz: float = ULTRASOUND_RATE_HZ
    force_std_N: float = DEFAULT_NOISE_FORCE_N
    moment_std_Nm: float = DEFAULT_NOISE_MOMENT_NM
    force_sample_rate_hz: float = 1000.0

    def __post_init__(self):
        for name in ("tip_std_mm", "tip_quantum_mm", "force_std_N", "moment_std_Nm"):
            validation.nonnegative(name, getattr(self, name))
        validation.positive("ultrasound_rate_hz", self.ultrasound_rate_hz)
        validation.positive("force_sample_rate_hz", self.force_sample_rate_hz)


IDEAL_SENSORS = SensorNoise(tip_std_mm=0.0, tip_quantum_mm=0.0, force_std_N=0.0, moment_std_Nm=0.0)
"""No noise, no pixel rounding (``sensor_noise=False``)."""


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


class ModelBackend:
    """The energy-model engine (module docstring). ``scenario``: template-bench scenario;
    ``control_period_s``: T; ``noise``: :class:`SensorNoise`; ``n_modes``: Rayleigh-Ritz modes (None:
    the energy model's default for the scenario's path rule)."""

    engine = "model"

    def __init__(self, scenario: Scenario, control_period_s: float, noise: SensorNoise,
                 n_modes: int | None = None):
        if scenario.setup.kind != "template":
            raise ValueError(f"scenario must be a template-bench scenario (setup.kind = 'template'), "
                             f"got {scenario.setup.kind!r}")
        ins = scenario.insertion
        self.period_s = float(validation.positive("control_period_s", control_period_s))
        self.speed_mm_s = ins.speed_mm_s
        self.pre_insertion_mm = ins.pre_insertion_mm
        self.ramp_mm = scenario.steering.rotation_ramp_mm
        self.EI_Nm2 = scenario.needle.EI_Nm2
        self.noise = noise
        self.n_modes = n_modes
        self.physics = scenario_physics(scenario)
        self.step_depths_mm = insertion_depths(ins.depth_mm, self.speed_mm_s * self.period_s,
                                               ins.pre_insertion_mm)
        self.substeps = max(1, math.ceil(self.speed_mm_s * self.period_s / ins.step_mm - 1e-9))
        self._model = None

    # ------------------------------------------------------------------------ episode
    def close(self) -> None:
        """Nothing to free: the model's state is plain numpy arrays."""

    def reset(self, params: EpisodeParams, seed: int) -> None:
        """Start an insertion with ``params`` (pre-inserted straight); ``seed`` seeds the noise."""
        self.params = params
        self._model = InsertionModel(params.template_to_tissue_mm, params.guide_mm, params.layers,
                                     self.EI_Nm2, self.n_modes, **self.physics)
        self._model.reset(self.pre_insertion_mm)
        scale = params.noise_scale
        averaged = 1.0 / math.sqrt(max(1.0, self.noise.force_sample_rate_hz * self.period_s))
        tip_seed, guide_seed, base_seed = np.random.SeedSequence(seed).generate_state(3)
        self._tip_rng = np.random.default_rng(int(tip_seed))
        self._tip_std = self.noise.tip_std_mm * scale
        self._guide_sensor = GuideForceSensor(self.noise.force_std_N * scale * averaged, None,
                                              int(guide_seed))
        self._base_sensor = ForceTorqueSensor(self.noise.force_std_N * scale * averaged,
                                              self.noise.moment_std_Nm * scale * averaged,
                                              offset_mm=0.0, filter=None, seed=int(base_seed))
        self._index = 0
        self._commanded_sign = 1
        self._applied_sign = 1.0
        self._rotation_depths: list[float] = []
        self._force = 0.0
        self._frame = -1
        self._base = (0.0, 0.0)
        self._frame_tip = 0.0
        self._take_frame()
        self._read_forces()

    @property
    def done(self) -> bool:
        return self._index >= self.step_depths_mm.size

    @property
    def time_s(self) -> float:
        return (self._model.depth_mm - self.pre_insertion_mm) / self.speed_mm_s

    def step(self, lateral_force_N: float, rotate: bool) -> None:
        """Advance one control period holding ``lateral_force_N`` [N]; ``rotate``: a 180-degree
        rotation now (at the current depth)."""
        if self._model is None or self.done:
            raise RuntimeError("the insertion is over (or was never started); call reset()")
        model = self._model
        start = model.depth_mm
        if rotate:
            self._rotation_depths.append(start)
            self._commanded_sign = -self._commanded_sign
        end = float(self.step_depths_mm[self._index])
        force = float(lateral_force_N)
        tip_force = self.params.tip_force_N
        for depth in np.linspace(start, end, self.substeps + 1)[1:]:
            sign = self._ramped_sign(depth)
            model.step(depth, force, sign * tip_force)
        self._applied_sign = sign
        self._force = force
        self._index += 1
        self._base = model.base_resultants()
        self._take_frame()
        self._read_forces()

    def _ramped_sign(self, depth: float) -> float:
        """``bevel_sign(depth, rotations, ramp)``; rotations whose ramp has ended only flip the
        sign, so only the ramping ones go to ``bevel_sign`` (an even count of settled rotations
        leaves its start value +1, an odd count negates the result)."""
        rotations = self._rotation_depths
        if self.ramp_mm <= 0 or not rotations or rotations[-1] + self.ramp_mm <= depth:
            return float(self._commanded_sign)
        settled = bisect.bisect_right(rotations, depth - self.ramp_mm)
        value = float(bevel_sign(depth, rotations[settled:], self.ramp_mm))
        return -value if settled % 2 else value

    # ------------------------------------------------------------------------ sensing
    def _take_frame(self) -> None:
        rate = self.noise.ultrasound_rate_hz
        frame = math.floor(self.time_s * rate + 1e-9)
        if frame == self._frame:
            return
        self._frame = frame
        depth = min(self.pre_insertion_mm + self.speed_mm_s * frame / rate, self._model.depth_mm)
        path = self._model.tip_trajectory
        tip = float(np.interp(depth, path.depth_mm, path.tip_mm))
        if self._tip_std > 0:
            tip += self._tip_std * float(self._tip_rng.standard_normal())
        quantum = self.noise.tip_quantum_mm
        self._frame_tip = round(tip / quantum) * quantum if quantum > 0 else tip

    def _read_forces(self) -> None:
        self._guide_reading = float(self._guide_sensor.measure((0.0, self._force))[1])
        force, moment = self._base_sensor.measure((0.0, self._base[0]), (0.0, self._base[1]))
        self._base_reading = (float(force[1]), float(moment[1]))

    def measurement(self) -> Measurement:
        """The sensors' readings after the last step (module docstring)."""
        age = self.time_s - self._frame / self.noise.ultrasound_rate_hz
        return Measurement(self._model.depth_mm, self._frame_tip, max(age, 0.0), self._base_reading[0],
                           self._base_reading[1], self._guide_reading, float(self._commanded_sign),
                           len(self._rotation_depths))

    def truth(self) -> Truth:
        return Truth(self._model.tip_mm, self._applied_sign, self._force, self.time_s)

    @property
    def rotation_depths_mm(self) -> tuple[float, ...]:
        """Depths [mm] at which rotations were made this episode."""
        return tuple(self._rotation_depths)

    def shape(self, spacing_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """True needle shape ``(z_mm from the template, u_mm)``, samples at most ``spacing_mm`` apart."""
        return self._model.sampled_shape(spacing_mm)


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


class SimBackend:
    """The MuJoCo testbed engine (module docstring). ``scenario``: template-bench scenario;
    ``control_period_s``: T, a whole number of ``timestep_s``; ``sensor_noise``: bool;
    ``testbed_options``: keyword arguments of :class:`needlesim.testbed.Testbed`."""

    engine = "sim"

    def __init__(self, scenario: Scenario, control_period_s: float, sensor_noise: bool,
                 testbed_options: dict | None = None):
        if scenario.setup.kind != "template":
            raise ValueError(f"scenario must be a template-bench scenario (setup.kind = 'template'), "
                             f"got {scenario.setup.kind!r}")
        if isinstance(sensor_noise, SensorNoise):
            raise ValueError(  # noqa: TRY004 - the house rule: bad arguments raise ValueError
                "sensor_noise: engine='sim' takes its noise from the scenario's [sensors] "
                             "section; pass True or False (a SensorNoise is the model engine's)")
        validation.one_of("sensor_noise", sensor_noise, {False, True})
        if testbed_options is not None and not isinstance(testbed_options, dict):
            raise ValueError(f"testbed_options must be a dict of Testbed keyword arguments, got {testbed_options!r}")
        self.testbed_options = dict(testbed_options or {})
        ins = scenario.insertion
        self.period_s = float(validation.positive("control_period_s", control_period_s))
        timestep = float(validation.positive("testbed_options['timestep_s']",
                                             self.testbed_options.get("timestep_s", scenario.sim.timestep_s)))
        self.physics_steps = round(self.period_s / timestep)
        if self.physics_steps < 1 or abs(self.physics_steps * timestep - self.period_s) > 1e-9 * self.period_s:
            raise ValueError(f"control_period_s must be a whole number of the testbed's timestep_s "
                             f"({timestep:g} s), got {self.period_s:g} s")
        self.scenario = scenario
        self.sensor_noise = sensor_noise
        self.speed_mm_s = ins.speed_mm_s
        self.pre_insertion_mm = ins.pre_insertion_mm
        self.final_depth_mm = ins.depth_mm
        self.ramp_mm = scenario.steering.rotation_ramp_mm
        self.step_depths_mm = insertion_depths(ins.depth_mm, self.speed_mm_s * self.period_s,
                                               ins.pre_insertion_mm)
        self.testbed = None
        self._built_for = None
        self._started = False

    # ------------------------------------------------------------------------ episode
    def reset(self, params: EpisodeParams, seed: int) -> None:
        """Start an insertion with ``params`` (the testbed pre-inserted straight); ``seed`` seeds
        every noise source of the testbed."""
        from needlesim.testbed import Testbed

        self.params = params
        scenario = episode_scenario(self.scenario, params, self.sensor_noise)
        if self.testbed is None or self._built_for != scenario:
            self.testbed = Testbed(scenario, **self.testbed_options)
            self.testbed.on_frame = self._on_frame
            self._built_for = scenario
        self._frame_tip, self._frame_time = 0.0, 0.0
        self.testbed.reset(seed)
        self.testbed.set_depth_command(self.final_depth_mm)
        self._index = 0
        self._rotations = 0
        self._finished = False
        self._started = True
        self._read()

    def close(self) -> None:
        """Free the testbed now (not at the next garbage collection: its frame hook refers back to
        this backend) and hand the freed heap back to the operating system (:func:`_trim_heap`)."""
        if self.testbed is not None:
            self.testbed.on_frame = None
            self.testbed = None
            self._built_for = None
            _trim_heap()

    def _on_frame(self, frame) -> None:
        if frame.detected_xy_mm is not None:
            self._frame_tip, self._frame_time = float(frame.detected_xy_mm[1]), float(frame.time_s)

    @property
    def done(self) -> bool:
        return self._finished

    @property
    def time_s(self) -> float:
        return self.testbed.time_s

    def step(self, lateral_force_N: float, rotate: bool) -> None:
        """Advance one control period with the guide force command ``lateral_force_N`` [N];
        ``rotate``: start a 180-degree rotation now."""
        if not self._started or self.done:
            raise RuntimeError("the insertion is over (or was never started); call reset()")
        testbed = self.testbed
        if rotate:
            testbed.rotate(180.0)
            self._rotations += 1
        testbed.set_guide_force(float(lateral_force_N))
        self._index += 1
        goal = self.final_depth_mm - FINAL_TOLERANCE_MM
        if self._index < self.step_depths_mm.size:
            testbed.step(self.physics_steps)
        else:
            stall = 10 * self.physics_steps + int(10 * (self.final_depth_mm - testbed.depth_mm + 1)
                                                  / (self.speed_mm_s * testbed.model.opt.timestep))
            for _ in range(stall):
                testbed.step()
                if testbed.depth_mm >= goal:
                    break
            else:
                raise RuntimeError(f"insertion stalled at {testbed.depth_mm:.3f} mm "
                                   f"(final depth {self.final_depth_mm} mm)")
        self._finished = self._index >= self.step_depths_mm.size
        self._read()

    # ------------------------------------------------------------------------ sensing
    def _read(self) -> None:
        testbed = self.testbed
        reading = testbed.measurements
        force = float(reading["base_force_N"][1])
        moment = float(reading["base_moment_about_sensor_Nm"][1]) - force * reading["base_sensor_offset_mm"] * MM
        guide = 0.0 if reading["guide_force_N"] is None else float(reading["guide_force_N"][1])
        true = testbed.sensors
        self._measurement = Measurement(
            testbed.depth_mm, self._frame_tip, max(testbed.time_s - self._frame_time, 0.0), force, moment,
            guide, math.cos(math.radians(true["rotation_deg"])), self._rotations)
        self._truth = Truth(testbed.tip_mm, float(testbed.bevel_direction[1]),
                            float(true["guide_force_N"][1]), testbed.time_s)

    def measurement(self) -> Measurement:
        """The sensors' readings after the last step (module docstring)."""
        return self._measurement

    def truth(self) -> Truth:
        return self._truth

    def shape(self, spacing_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """True needle shape ``(z_mm from the template, u_mm)`` from the template face to the tip,
        the vertex polyline sampled at most ``spacing_mm`` apart (and at every vertex)."""
        z, u = self.testbed.shape_mm()
        inside = z > 0.0
        grid = np.arange(0.0, float(z[-1]), float(spacing_mm))
        zs = np.union1d(grid, z[inside])
        return zs, np.interp(zs, z, u)


def make_backend(engine: str, scenario: Scenario, control_period_s: float,
                 sensor_noise: bool | SensorNoise = True, testbed_options: dict | None = None):
    """The backend for ``engine`` (:data:`ENGINES`). ``sensor_noise``: True, False or (model engine
    only) a :class:`SensorNoise`; ``testbed_options``: sim engine only."""
    validation.one_of("engine", engine, set(ENGINES))
    if engine == "sim":
        return SimBackend(scenario, control_period_s, sensor_noise, testbed_options)
    if testbed_options is not None:
        raise ValueError("testbed_options: only engine='sim' takes testbed options")
    if isinstance(sensor_noise, SensorNoise):
        noise = sensor_noise
    else:
        noise = SensorNoise() if validation.one_of("sensor_noise", sensor_noise, {False, True}) else IDEAL_SENSORS
    return ModelBackend(scenario, control_period_s, noise)
