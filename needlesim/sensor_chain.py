"""The bench's sensor chain, written once for every engine that simulates the bench.

A bench engine (the MuJoCo testbed :class:`needlesim.testbed.Testbed`, the energy-model bench
:class:`needlesim.model_bench.ModelBench`) knows the true state of the needle; a
:class:`SensorChain` turns it into what the real bench's sensors report, the same way on every
engine, so that a reading means the same thing whichever engine produced it. The engine calls
:meth:`SensorChain.sample` once per sample period (the engine's time step) with itself as the
:class:`BenchSource` (the true quantities the chain reads). Units: mm, N, N m, s; world frame and
signs of :mod:`needlesim.conventions`.

* Base force/torque sensor: :class:`needlesim.sensors.ForceTorqueSensor` on the true clamp
  resultants ``F_b, M_b`` (:meth:`BenchSource.clamp_resultants`; noise ``sensors.force_noise_N`` /
  ``moment_noise_Nm``, offset ``setup.sensor_offset_mm``, a 4th-order Butterworth at
  ``sensors.filter_cutoff_Hz`` sampled at the engine's rate), one sample per period. It reports
  ``F`` and ``M_R = M_b + F_b c`` (conventions). In the template setup it sits on the insertion
  stage's chuck, so it carries only what passes through the template.
* Guide force sensor: :class:`needlesim.sensors.GuideForceSensor` on the true guide contact force
  (noise ``sensors.guide_noise_N``, unfiltered as in the thesis), one sample per period; its reading
  is what a guide force loop fed by the sensor sees (:attr:`SensorChain.guide_reading`).
* Ultrasound (Sections 2.3.2, 5.4.1): a transverse probe on a linear stage along ``z``. At
  ``sensors.ultrasound_rate_Hz`` (frame ``k`` at ``t = k / rate``, frame 0 at reset) the stage moves
  to :func:`needlesim.ultrasound.probe_z_mm` of its mode (follow the tip :data:`PROBE_OFFSET_MM`
  behind it, or scan back along the shaft at a set speed, the tip frozen at the scan's start), the
  needle's cross-section in that plane (:meth:`BenchSource.cross_section_mm`) is imaged by one
  :class:`~needlesim.ultrasound.UltrasoundProbe` (field :data:`ULTRASOUND_FIELD_MM`, pixel
  ``sensors.ultrasound_pixel_mm``, speckle ``sensors.ultrasound_speckle``; the speckle tile is drawn
  once, the reset seed picks its sequence of windows) and tracked by a
  :class:`~needlesim.ultrasound.NeedleTracker` started at the needle's true position at reset (the
  user's initial ROI). Between frames the stage holds. See :class:`UltrasoundFrame`.

Seeding: :meth:`SensorChain.reset` ``(seed)`` spawns three streams from ``SeedSequence(seed)`` (F/T
noise, guide noise, speckle sequence): same seed, same numbers and images on every engine.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from needlesim import validation
from needlesim.scenario import Sensors
from needlesim.sensors import ForceTorqueSensor, GuideForceSensor, StreamingButterworth
from needlesim.ultrasound import PROBE_MODES, NeedleTracker, UltrasoundProbe, probe_plane_z_mm, scan_duration_s

FILTER_ORDER = 4
"""Order of the base F/T sensor's Butterworth low-pass (Section 2.1)."""

PROBE_OFFSET_MM = 1.0
"""How far behind the tip the imaging plane follows it (the plane "just behind the tip")."""

ULTRASOUND_FIELD_MM = (8.0, 32.0)
"""Field of view of the transverse image, (x: along the beam, y: across), centred on the insertion
axis; wide in y for the steering plane's deflections (the thesis's 0.064 mm pixels give 125 x 500)."""


def image_shape_px(sensors: Sensors) -> tuple[int, int]:
    """(rows, cols) of the probe's images for a ``[sensors]`` section: :data:`ULTRASOUND_FIELD_MM`
    over ``ultrasound_pixel_mm``, at least 8 pixels a side."""
    pixels = np.maximum(np.round(np.asarray(ULTRASOUND_FIELD_MM) / sensors.ultrasound_pixel_mm), 8)
    return int(pixels[0]), int(pixels[1])


@functools.lru_cache(maxsize=8)
def _probe(shape_px: tuple[int, int], pixel_mm: float, speckle: bool) -> UltrasoundProbe:
    """The chain's probe (speckle seed 0) for an image shape, pixel size and speckle setting, made
    once per process: its speckle tile and needle stamps cost tens of milliseconds, which a bench
    rebuilt every episode (randomized tissue, :mod:`needlesim.envs`) would pay at every reset. A
    probe is immutable (:class:`~needlesim.ultrasound.UltrasoundProbe`), so the chains share it."""
    return UltrasoundProbe(shape_px=shape_px, pixel_mm=pixel_mm, speckle=speckle, seed=0)


class BenchSource(Protocol):
    """The true quantities a bench engine gives its sensor chain (mm, N, N m, s; world frame)."""

    @property
    def time_s(self) -> float:
        """Simulated time since reset."""

    def clamp_resultants(self) -> tuple[float, float, float, float]:
        """True ``F_b`` (x, y) [N] and ``M_b`` (x, y) [N m] at the base clamp (conventions)."""

    def guide_contact_force(self) -> tuple[float, float] | None:
        """True force (x, y) [N] the guide applies to the needle; None on a bench without a guide."""

    def tip_z_mm(self) -> float:
        """World z of the needle tip."""

    def surface_z_mm(self) -> float:
        """World z of the tissue surface (the entry point)."""

    def cross_section_mm(self, z_mm: float) -> tuple[float, float] | None:
        """Centre (x, y) of the needle in the plane ``z = z_mm``; None when the plane misses it."""

    def move_probe(self, z_mm: float) -> None:
        """Put the probe stage's imaging plane at ``z_mm`` (a scene shows it; may do nothing)."""


@dataclass(frozen=True)
class UltrasoundFrame:
    """One transverse ultrasound frame (mm, s; world frame of :mod:`needlesim.scene`).

    ``frame``: frame counter since reset (0 at reset); ``time_s``; ``probe_z_mm``: the imaging plane's
    world z; ``probe_depth_mm``: its depth below the tissue surface; ``mode``: the probe mode;
    ``detected_xy_mm``: the tracker's needle centre (None: lost); ``true_xy_mm``: the needle's true
    centre in the plane (None: the plane misses the needle); :attr:`image`: the frame's image.
    ``render``: makes that image (the tracker reads only its ROI, so the whole image is made on
    first access, not at every frame).
    """

    frame: int
    time_s: float
    probe_z_mm: float
    probe_depth_mm: float
    mode: str
    detected_xy_mm: tuple[float, float] | None
    true_xy_mm: tuple[float, float] | None
    render: Callable[[], np.ndarray] = field(repr=False, compare=False)

    @functools.cached_property
    def image(self) -> np.ndarray:
        """float32 (rows along x, columns along y) in [0, 1] (:mod:`needlesim.ultrasound`)."""
        return self.render()


class SensorChain:
    """The bench's sensors over a :class:`BenchSource` (module docstring).

    ``sensors``: the scenario's ``[sensors]`` section; ``sensor_offset_mm``: the F/T sensor's centre
    to the clamp tip, ``c`` (``setup.sensor_offset_mm``); ``sample_period_s``: the engine's step
    (the F/T filter runs at its inverse; ValueError when ``sensors.filter_cutoff_Hz`` is not below
    that Nyquist frequency); ``has_guide``: the bench has an actuated guide; ``ultrasound``: False
    leaves the probe out (no frames).
    """

    def __init__(self, sensors: Sensors, sensor_offset_mm: float, sample_period_s: float, *,
                 has_guide: bool, ultrasound: bool = True):
        period = float(validation.positive("sample_period_s", sample_period_s))
        nyquist = 0.5 / period
        if not sensors.filter_cutoff_Hz < nyquist:
            raise ValueError(
                f"sensors.filter_cutoff_Hz must be below the physics Nyquist frequency 1 / (2 timestep_s) = "
                f"{nyquist:g} Hz, got {sensors.filter_cutoff_Hz:g} Hz (lower it or shorten timestep_s)")
        self.sample_period_s = period
        self.has_guide = bool(has_guide)
        self.probe_offset_mm = PROBE_OFFSET_MM
        self.on_frame: Callable[[UltrasoundFrame], None] | None = None
        """Optional hook, called with every new :class:`UltrasoundFrame`."""
        self._default_probe_speed = sensors.probe_speed_mm_s
        self.draws_noise = bool(sensors.force_noise_N > 0 or sensors.moment_noise_Nm > 0
                                or (self.has_guide and sensors.guide_noise_N > 0)
                                or (ultrasound and sensors.ultrasound_speckle))
        """Whether the readings carry random noise (F/T or guide noise, ultrasound speckle), i.e.
        whether they depend on the reset's seed."""
        self._ft_sensor = ForceTorqueSensor(
            sensors.force_noise_N, sensors.moment_noise_Nm, sensor_offset_mm,
            StreamingButterworth(FILTER_ORDER, sensors.filter_cutoff_Hz, 1.0 / period, channels=4), seed=0)
        self._guide_sensor = GuideForceSensor(sensors.guide_noise_N, filter=None, seed=0)
        self._frame_period = 1.0 / sensors.ultrasound_rate_Hz
        self._probe = None
        if ultrasound:
            self._probe = _probe(image_shape_px(sensors), float(sensors.ultrasound_pixel_mm),
                                 bool(sensors.ultrasound_speckle))
        self.reset(None)

    # ------------------------------------------------------------------ episode

    def reset(self, seed: int | None) -> None:
        """Sensors and filter at rest, probe following the tip, no frame yet; ``seed`` (None: fresh
        entropy) seeds the F/T noise, the guide noise and the speckle sequence (module docstring)."""
        self.seed = seed
        """The last reset's seed (None: fresh entropy, readings with noise are not reproducible)."""
        ft_seed, guide_seed, speckle_seed = (int(c.generate_state(1, np.uint64)[0] >> np.uint64(1))
                                             for c in np.random.SeedSequence(seed).spawn(3))
        self._ft_sensor.reset(ft_seed)
        self._guide_sensor.reset(guide_seed)
        self._speckle_base = speckle_seed % 4096
        self.ft_force = [0.0, 0.0]
        self.ft_moment = [0.0, 0.0]
        self.guide_reading: list[float] | None = None
        self._probe_mode = "follow_tip"
        self._probe_speed = self._default_probe_speed
        self._scan_start = 0.0
        self._scan_tip_z_mm = 0.0
        self._tracker = None
        self._frame = None
        self._frame_count = 0

    def sample(self, source: BenchSource) -> None:
        """One sample period's readings: :meth:`sample_forces`, then :meth:`sample_frame`."""
        self.sample_forces(source)
        self.sample_frame(source)

    def sample_forces(self, source: BenchSource) -> None:
        """One sample of the F/T and guide sensors (:attr:`ft_force`, :attr:`ft_moment`,
        :attr:`guide_reading`)."""
        fx, fy, mx, my = source.clamp_resultants()
        reading = self._ft_sensor.measure_sample(fx, fy, mx, my)
        self.ft_force, self.ft_moment = reading[:2], reading[2:]
        if self.has_guide:
            gx, gy = source.guide_contact_force()
            self.guide_reading = self._guide_sensor.measure_sample(gx, gy)

    def sample_frame(self, source: BenchSource) -> None:
        """The ultrasound frame, when one is due (:meth:`frame_due`)."""
        if self.frame_due(source.time_s):
            self._ultrasound_frame(source)

    def frame_due(self, time_s: float) -> bool:
        """Whether :meth:`sample_frame` at ``time_s`` [s] takes an ultrasound frame (frame ``k`` at
        ``t >= k / rate``; never without the probe)."""
        return self._probe is not None and time_s >= self._frame_count * self._frame_period - 1e-9

    def _ultrasound_frame(self, source: BenchSource) -> None:
        """Move the probe stage to this frame's plane, image the needle there and track it."""
        t = float(source.time_s)
        surface_mm = source.surface_z_mm()
        scanning = self._probe_mode != "follow_tip"
        z_mm = float(probe_plane_z_mm(t, self._scan_tip_z_mm if scanning else source.tip_z_mm(),
                                      self._probe_mode, surface_mm, self.probe_offset_mm,
                                      self._probe_speed, self._scan_start))
        source.move_probe(z_mm)
        true_xy = source.cross_section_mm(z_mm)
        probe, index = self._probe, self._speckle_base + self._frame_count
        if self._tracker is None:  # at reset: the user's initial ROI on the needle
            self._tracker = NeedleTracker(probe.geometry, (0.0, 0.0) if true_xy is None else true_xy)
        window = self._tracker.roi_window()  # the tracker reads only its ROI: make only those pixels
        detected = self._tracker.update(probe.frame_image(true_xy, index, window), window=window)
        self._frame = UltrasoundFrame(
            frame=self._frame_count, time_s=t, probe_z_mm=z_mm, probe_depth_mm=z_mm - surface_mm,
            mode=self._probe_mode,
            detected_xy_mm=None if detected is None else (float(detected[0]), float(detected[1])),
            true_xy_mm=true_xy, render=functools.partial(probe.image, true_xy, index))
        self._frame_count += 1
        if self.on_frame is not None:
            self.on_frame(self._frame)

    # ------------------------------------------------------------------ ultrasound

    @property
    def has_ultrasound(self) -> bool:
        return self._probe is not None

    @property
    def frame(self) -> UltrasoundFrame | None:
        """The latest ultrasound frame (None without ultrasound)."""
        return self._frame

    @property
    def ultrasound_geometry(self):
        """The images' :class:`needlesim.ultrasound.ImageGeometry` (None without ultrasound)."""
        return None if self._probe is None else self._probe.geometry

    @property
    def probe_mode(self) -> str:
        """The probe's mode: ``"follow_tip"``, ``"scan_back"`` or ``"scan_forward"``."""
        return self._probe_mode

    def set_probe_mode(self, mode: str, speed_mm_s: float | None, source: BenchSource) -> None:
        """Set the probe stage's mode from now on (:func:`needlesim.ultrasound.probe_z_mm`):
        ``"follow_tip"``, or a scan starting now, ``"scan_back"`` (tip to entry point) or
        ``"scan_forward"`` (entry point to tip), at ``speed_mm_s`` (None: the current speed,
        ``sensors.probe_speed_mm_s`` after reset) with the tip's position frozen at the scan's start
        (hold the insertion while scanning)."""
        validation.one_of("mode", mode, PROBE_MODES)
        if speed_mm_s is not None:
            self._probe_speed = float(validation.positive("speed_mm_s", speed_mm_s))
        self._probe_mode = mode
        self._scan_start = source.time_s
        self._scan_tip_z_mm = source.tip_z_mm()

    def scan_samples(self, source: BenchSource) -> int:
        """Sample periods a scan started by :meth:`set_probe_mode` needs to reach its end, plus one
        frame period (so the last frame is taken there)."""
        duration = float(scan_duration_s(self._scan_tip_z_mm, entry_z_mm=source.surface_z_mm(),
                                         offset_mm=self.probe_offset_mm, speed_mm_s=self._probe_speed))
        return math.ceil((duration + self._frame_period) / self.sample_period_s)

    @property
    def sensor_offset_mm(self) -> float:
        """The F/T sensor's centre to the clamp tip, ``c`` [mm]."""
        return self._ft_sensor.offset_mm
