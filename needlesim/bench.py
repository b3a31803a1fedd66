"""The bench interface: what every engine that simulates the insertion bench offers.

Two engines implement it: the MuJoCo testbed (:class:`needlesim.testbed.Testbed`, ``engine =
"sim"``) and the energy-model bench (:class:`needlesim.model_bench.ModelBench`, ``engine =
"model"``). Code that drives a bench (the envs' backend, experiments) uses only this interface, so it
runs on either engine unchanged. Units: mm, N, N m, s, degrees; world frame and signs of
:mod:`needlesim.conventions`.

Each engine implements, over its own physics:

* episode: ``reset(seed)`` (straight needle at the pre-insertion depth, guide centred in force mode
  at 0 N, no rotation; ``seed`` seeds every noise source), ``step(n)`` (``n`` time steps of
  ``timestep_s``, one sensor sample each), ``time_s``;
* commands: ``set_depth_command(depth_mm)`` (the insertion stage inserts at the scenario speed until
  the tip is that deep), ``set_guide_force(force_N)`` and ``set_guide_displacement(displacement_mm)``
  (a scalar, ``y``, or ``(x, y)``), ``release_guide()``, ``set_rotation_deg(angle_deg)`` and
  ``rotate(delta_deg)`` (the base's roll angle, any angle, at the servo speed
  ``rotation_speed_deg_s``);
* true state: ``depth_mm``, ``tip_mm`` (steering plane ``y``), ``tip_x_mm`` (the other lateral
  axis), ``rotation_deg`` (the base's roll, the stage encoder), ``tip_position_mm`` (``(x, y, z)``,
  ``z`` from the template face), ``shape_mm()`` (``(z_mm, y_mm)`` from the template face),
  ``polyline_m()`` (the centreline's world points ``(x, y, z)`` [m], both lateral axes),
  ``tip_path_mm()`` (the cut path: depth, ``x``, ``y`` [mm] of its points),
  ``bevel_direction`` (unit vector at the tip), ``sensors`` (true values before noise:
  ``guide_force_N``, ``carriage_mm``, ``rotation_deg``, ...);
* what the shared sensor chain reads, the :class:`needlesim.sensor_chain.BenchSource` protocol.

:class:`Bench` holds what is the same on every engine, written once here: the sensor chain
(:class:`needlesim.sensor_chain.SensorChain`: base F/T sensor, guide sensor, ultrasound probe and
tracker) and the guide stage with its force controller (:class:`needlesim.guide.GuideStage`), and
the readings and hooks built on them. A subclass creates ``self._chain`` and ``self._guide`` and
keeps the guide's contact force now in ``self._fx``, ``self._fy`` [N].
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from needlesim import validation
from needlesim.guide import GuideStage
from needlesim.scenario import Scenario
from needlesim.sensor_chain import UltrasoundFrame
from needlesim.steering import SteeringDriver, SteeringSchedule
from needlesim.steering import rotation_speed_deg_s as default_rotation_speed
from needlesim.steering import spin_rate_deg_s

GUIDE_FEEDBACK = ("true", "measured")
"""What the guide's force PID uses: the true contact force or the guide sensor's reading."""


def _guide_reading(bench: "Bench"):
    """The guide sensor's latest reading: the PID's feedback for ``guide_feedback="measured"`` (a
    module-level function, so that a bench, and an env holding one, pickles)."""
    return bench._chain.guide_reading


class Bench:
    """Base class of the bench engines (module docstring)."""

    engine: str
    """``"sim"`` or ``"model"``."""

    on_step: Callable[[Bench], None] | None = None
    """Optional hook, called with the bench at the end of every time step (after the sensors and
    any ultrasound frame of that step)."""

    def _init_drives(self, scenario: Scenario, rotation_speed_deg_s: float | None,
                     guide_gains: tuple[float, float, float], guide_feedback: str) -> None:
        """The insertion and rotation speeds and the guide stage, the same on every engine.

        ``rotation_speed_deg_s``: the rotation servo's command speed (None:
        :func:`needlesim.steering.rotation_speed_deg_s`, 180 degrees over
        ``steering.rotation_ramp_mm`` of insertion, or 720 deg/s when that ramp is 0, at least the
        duty cycle's spin rate; ValueError when it is given slower than that spin);
        ``guide_gains``: the guide's PID; ``guide_feedback``: :data:`GUIDE_FEEDBACK`.
        """
        speed = scenario.insertion.speed_mm_s
        steering = scenario.steering
        if rotation_speed_deg_s is None:
            rotation_speed_deg_s = default_rotation_speed(steering, speed)
        self.rotation_speed_deg_s = float(validation.positive("rotation_speed_deg_s", rotation_speed_deg_s))
        spin = spin_rate_deg_s(steering.duty_cycle, steering.spin_period_mm, speed)
        if self.rotation_speed_deg_s < spin:
            raise ValueError(f"rotation_speed_deg_s must be >= the duty cycle's spin rate {spin:g} deg/s "
                             f"(steering.duty_cycle, steering.spin_period_mm), got {self.rotation_speed_deg_s:g}")
        self.insertion_speed_mm_s = speed
        self._guide = GuideStage(guide_gains)
        validation.one_of("guide_feedback", guide_feedback, GUIDE_FEEDBACK)
        self.guide_force_feedback: Callable[[Bench], np.ndarray] | None = \
            _guide_reading if guide_feedback == "measured" else None
        """Optional hook: returns the (x, y) guide force [N] the PID uses (e.g. a filtered, noisy
        reading); None: the true guide force."""

    def _guide_feedback_now(self, true_force_N: tuple[float, float]) -> tuple[float, float]:
        """What the guide's controller is fed this step: :attr:`guide_force_feedback` in force mode
        (once the sensor has read), the true contact force otherwise."""
        hook = self.guide_force_feedback
        if self._guide.mode == "force" and hook is not None:
            reading = hook(self)
            if reading is not None:
                return float(reading[0]), float(reading[1])
        return true_force_N

    @property
    def measurements(self) -> dict:
        """The latest sensor readings (noisy, as the bench reports them; one sample per step).

        ``base_force_N`` (x, y) and ``base_moment_about_sensor_Nm`` (x, y), i.e. ``F`` and
        ``M_R = M_b + F_b c`` of the base F/T sensor after its Butterworth filter (clamp moments:
        ``M_b = M_R - F c`` with ``c`` = ``base_sensor_offset_mm``, see :mod:`needlesim.sensors`);
        ``guide_force_N`` (x, y): the guide sensor's reading (None without a guide); ``time_s``.
        """
        chain = self._chain
        return {
            "time_s": self.time_s,
            "base_force_N": np.array(chain.ft_force),
            "base_moment_about_sensor_Nm": np.array(chain.ft_moment),
            "base_sensor_offset_mm": chain.sensor_offset_mm,
            "guide_force_N": None if chain.guide_reading is None else np.array(chain.guide_reading),
        }

    @property
    def ultrasound(self) -> UltrasoundFrame | None:
        """The latest ultrasound frame (None when built with ``ultrasound=False``)."""
        return self._chain.frame

    @property
    def ultrasound_geometry(self):
        """The images' :class:`needlesim.ultrasound.ImageGeometry` (None without ultrasound)."""
        return self._chain.ultrasound_geometry

    @property
    def on_frame(self) -> Callable[[UltrasoundFrame], None] | None:
        """Optional hook, called with every new :class:`~needlesim.sensor_chain.UltrasoundFrame`."""
        return self._chain.on_frame

    @on_frame.setter
    def on_frame(self, hook: Callable[[UltrasoundFrame], None] | None) -> None:
        self._chain.on_frame = hook

    @property
    def guide_setpoint_N(self) -> np.ndarray:
        """The guide's force set-point (x, y) [N] (meaningful in ``"force"`` mode)."""
        return np.array(self._guide.setpoint_N, dtype=float)

    @property
    def guide_mode(self) -> str:
        """``"force"``, ``"displacement"`` or ``"off"``."""
        return self._guide.mode

    @property
    def guide_gains(self) -> tuple[float, float, float]:
        """The guide force PID's (kp, ki, kd) (:data:`needlesim.guide.DEFAULT_GUIDE_GAINS`)."""
        return self._guide.gains

    @property
    def command_resolution_mm(self) -> float:
        """The depth [mm] over which the engine resolves a command held constant: the testbed acts
        on every time step's command (the insertion of one step), the model bench solves its model
        every ``insertion.step_mm`` of depth, at most ``model.max_step_mm`` (its solve interval). A driver that changes a
        command continuously (the duty cycle's spin) updates it at least this often."""
        return self.insertion_speed_mm_s * self.timestep_s

    def warnings(self) -> dict[str, int]:
        """Numerical warnings the engine raised since its last reset (name: count; none here, the
        testbed reports MuJoCo's)."""
        return {}

    @property
    def has_guide(self) -> bool:
        """Whether the bench has the actuated guide (the template bench)."""
        return self._chain.has_guide

    def release_guide(self) -> None:
        """Retract the guide from the needle (no contact force; ValueError without a guide)."""
        self._require_guide()
        self._guide.release()
        self._fx = self._fy = 0.0

    def _require_guide(self) -> None:
        if not self.has_guide:
            raise ValueError(f"guide: the {self.scenario.setup.kind} setup has no actuated guide")

    def _reset_guide_and_steering(self) -> None:
        """What every engine's ``reset`` starts its drives from: the guide centred in force mode at
        0 N (retracted on a bench without one) and the steering's memory of what
        :meth:`apply_steering` has commanded cleared."""
        self._guide.reset()
        if not self.has_guide:
            self._guide.release()
        self._steering = SteeringDriver(SteeringSchedule.of(self.scenario), self.has_guide)

    # ------------------------------------------------------------------ the scenario's steering

    def apply_steering(self) -> tuple[float, float] | None:
        """Command the scenario's open-loop steering for the current depth
        (:class:`needlesim.steering.SteeringDriver`): the guide force of the lateral segments, the
        rotation events passed, the duty cycle's spin. The testbed's :meth:`~needlesim.testbed.Testbed.run` and the
        experiments (:func:`needlesim.experiments.bench_run.run_sampled`) call it before every time step; it remembers what it has commanded since
        :meth:`reset`. Returns the guide force (x, y) [N] commanded, or None where the scenario
        commands no guide force (no segments, or no guide)."""
        return self._steering.update(self, self.depth_mm)

    # ------------------------------------------------------------------ ultrasound probe

    @property
    def probe_offset_mm(self) -> float:
        """How far behind the tip the imaging plane follows it [mm]."""
        return self._chain.probe_offset_mm

    @probe_offset_mm.setter
    def probe_offset_mm(self, value: float) -> None:
        self._chain.probe_offset_mm = float(validation.nonnegative("probe_offset_mm", value))

    @property
    def probe_mode(self) -> str:
        """The probe's mode: ``"follow_tip"``, ``"scan_back"`` or ``"scan_forward"``."""
        return self._chain.probe_mode

    def set_probe_mode(self, mode: str, speed_mm_s: float | None = None) -> None:
        """Set the probe stage's mode from now on (:meth:`SensorChain.set_probe_mode
        <needlesim.sensor_chain.SensorChain.set_probe_mode>`): ``"follow_tip"``, or a scan
        starting now, ``"scan_back"`` or ``"scan_forward"``, at ``speed_mm_s`` (None: the current
        speed, ``sensors.probe_speed_mm_s`` after reset); hold the insertion while scanning."""
        self._chain.set_probe_mode(mode, speed_mm_s, self)

    def start_scan_back(self, speed_mm_s: float | None = None) -> None:
        """Scan the probe back from the tip to the entry point at ``speed_mm_s`` (None:
        ``sensors.probe_speed_mm_s``, 15 mm/s by default as in Section 5.4.1), starting now."""
        self.set_probe_mode("scan_back", speed_mm_s)

    def scan_back(self, speed_mm_s: float | None = None) -> list[UltrasoundFrame]:
        """Hold the needle, scan back to the entry point (:meth:`start_scan_back`) and return the
        frames taken on the way (the last one at the entry point)."""
        if not self._chain.has_ultrasound:
            raise ValueError("ultrasound: this bench was built with ultrasound=False")
        self.set_depth_command(self.depth_mm)
        self.start_scan_back(speed_mm_s)
        frames, hook = [], self.on_frame
        self.on_frame = lambda frame: (frames.append(frame), hook is not None and hook(frame))
        try:
            self.step(self._chain.scan_samples(self))
        finally:
            self.on_frame = hook
        return frames
