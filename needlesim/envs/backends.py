"""Engines behind the steering environments: one small interface, the energy model now, MuJoCo later.

Interface (what :class:`~needlesim.envs.needle_steering.NeedleSteeringEnv` calls)::

    backend.reset(params: EpisodeParams, seed: int)         # new insertion, pre-inserted
    backend.step(lateral_force_N: float, rotate: bool)      # one control period
    backend.measurement() -> Measurement                    # what the controller may see
    backend.truth() -> Truth                                # ground truth (info only)
    backend.shape() -> (z_mm, u_mm)                         # true needle shape now, z from template
    backend.done                                            # the final depth is reached
    backend.step_depths_mm                                  # depth at the end of each step

:class:`ModelBackend` (``engine="model"``, the default for now) runs the quasi-static Chapter 6
energy model :class:`needlesim.models.energy.InsertionModel` of the template bench. A control period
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
  frame measures the true tip deflection at the frame's depth (the tip path is piecewise linear
  between model steps) plus Gaussian noise of 0.03 mm (the tracker's accuracy, Section 2.3.2),
  rounded to the 0.064 mm pixel; the newest frame is held between frames, its age is reported.
  This stands in for the image-and-tracker chain of :mod:`needlesim.ultrasound`, which the sim
  engine will run.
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

``engine="sim"`` will run the MuJoCo testbed (:mod:`needlesim.testbed`); :func:`make_backend`
raises until it is wired in.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from needlesim import validation
from needlesim.envs.randomization import EpisodeParams
from needlesim.models.energy import InsertionModel, insertion_depths
from needlesim.models.profiles import bevel_sign
from needlesim.scenario import Scenario
from needlesim.sensors import (
    DEFAULT_NOISE_FORCE_N,
    DEFAULT_NOISE_MOMENT_NM,
    ForceTorqueSensor,
    GuideForceSensor,
)

ENGINES = ("model", "sim")
DEFAULT_ENGINE = "model"
"""The default engine; it will become ``"sim"`` once the MuJoCo testbed backend is added."""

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
    ``control_period_s``: T; ``noise``: :class:`SensorNoise`; ``n_modes``: Rayleigh-Ritz modes."""

    engine = "model"

    def __init__(self, scenario: Scenario, control_period_s: float, noise: SensorNoise,
                 n_modes: int = 8):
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
        self.step_depths_mm = insertion_depths(ins.depth_mm, self.speed_mm_s * self.period_s,
                                               ins.pre_insertion_mm)
        self.substeps = max(1, math.ceil(self.speed_mm_s * self.period_s / ins.step_mm - 1e-9))
        self._model = None

    # ------------------------------------------------------------------------ episode
    def reset(self, params: EpisodeParams, seed: int) -> None:
        """Start an insertion with ``params`` (pre-inserted straight); ``seed`` seeds the noise."""
        self.params = params
        self._model = InsertionModel(params.template_to_tissue_mm, params.guide_mm, params.layers,
                                     self.EI_Nm2, self.n_modes)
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
        path = self._model.tip_path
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


def make_backend(engine: str, scenario: Scenario, control_period_s: float, noise: SensorNoise):
    """The backend for ``engine`` (:data:`ENGINES`)."""
    validation.one_of("engine", engine, set(ENGINES))
    if engine == "sim":
        raise NotImplementedError("engine='sim' needs the MuJoCo testbed (not available yet); "
                                  "use engine='model'")
    return ModelBackend(scenario, control_period_s, noise)
