"""The energy-model bench: the Chapter 6 energy model driven in time like the MuJoCo testbed.

:class:`ModelBench` is the fast engine behind the same bench interface as
:class:`needlesim.testbed.Testbed` (reset, commands, ``step(n)`` of ``timestep_s`` each, the true
state, :attr:`measurements`, :attr:`ultrasound`, the ``on_step`` / ``on_frame`` hooks), and it
feeds the same sensor chain (:class:`needlesim.sensor_chain.SensorChain`, once per time step), so a
reading means the same on both engines. Units: mm, N, N m, s, degrees; world frame and signs of
:mod:`needlesim.conventions` and :mod:`needlesim.scene`. Both benches of the thesis:

* ``setup.kind = "template"`` (Section 2.2, Chapters 5 to 8): the model's clamp is the fixed
  template's tissue-side face, ``z = 0``; the tissue surface at ``z = c``, the tip at ``z = c + d``;
  the actuated guide at ``z = c2``.
* ``setup.kind = "base_clamped"`` (Section 2.1, Chapters 3 and 4): the model's clamp is the base
  clamp on the insertion stage (:meth:`InsertionModel.base_clamped
  <needlesim.models.energy.InsertionModel.base_clamped>`: free length ``L``), which starts at
  ``z = 0`` and moves forward with the stage, ``z = d - d_pre``; the tissue surface is fixed at
  ``z = L - d_pre`` and the tip at ``z = L + d - d_pre``. No guide: the guide commands raise
  ValueError (as the testbed's), the chain has no guide sensor. The base F/T sensor reads the
  chuck's load (below). ``shape_mm``, ``tip_position_mm``'s ``z`` and the model are measured from
  the clamp, ``polyline_m`` and the sensor chain's planes are in world ``z``.

What differs by bench kind is chosen once when the bench is built (the model's geometry, where
the clamp and the surface are, whether there is a guide, whether the chuck is loaded); the
stepping, the interpolation and the sensors are one code path.

Physics (what differs from the testbed, by design):

* The needle is the quasi-static energy model in both lateral axes,
  :class:`needlesim.models.energy_3d.InsertionModel3D` (one planar
  :class:`~needlesim.models.energy.InsertionModel` per axis, the ``x`` axis idle, exactly 0 and not
  stepped, until something pushes it) with the scenario's tissue physics (``tissue.path_rule``,
  ``needle.bevel_length_mm``). It is solved every ``insertion.step_mm`` of depth (at most
  ``model.max_step_mm``, the model engine's resolution) and at the end of every
  :meth:`ModelBench.step` call; the sensor samples in between see the state
  interpolated linearly in time between the two solutions around them (the commands are constant
  within a ``step`` call, so the interval's end is solved before its samples are read).
* Insertion stage and rotation servo are ideal: the depth follows the command at the scenario's
  speed; the base angle ``theta`` follows its command (:meth:`ModelBench.rotate`,
  :meth:`~ModelBench.set_rotation_deg`: any angle) at :attr:`rotation_speed_deg_s` (as the
  testbed's servo command), and the bevel force ``F_t`` acts along the bevel direction of that angle,
  ``F_t (-sin theta, cos theta)`` (:func:`needlesim.conventions.bevel_direction`; no torsion lag:
  on the testbed the tip follows the base within 0.04 degree, tests/test_energy_3d.py), the base
  angle at the end of each solve interval. A turn within one interval thus acts from its start:
  a 90-degree turn at the testbed's 720 deg/s (0.6 mm of insertion) puts the tip up to 0.40 mm and
  the guide force up to 0.8 N from the testbed's while it turns, 0.03 mm and 0.01 N once settled;
  at 90 deg/s the whole run agrees within 0.06 mm (tests/test_model_bench.py).
* ``planar=True``: the thesis's steering-plane model, as this bench was before it ran both axes
  (same numbers, bit for bit): the bevel acts with its in-plane component ``F_t cos(theta)`` only
  (the out-of-plane ``-F_t sin(theta)`` dropped), the model is not fed the guide's ``x`` force, and
  rotations are multiples of 180 degrees. The planar steering envs run the model engine so by
  default (:mod:`needlesim.envs.needle_steering`). What it leaves out: during a half-turn the bevel
  passes through ``x`` and pushes the needle out of the plane (``-x`` for a turn from 0 to 180; the
  3D bench and the testbed do).
* The guide is the testbed's: the same stage and controller (:class:`needlesim.guide.GuideStage`,
  fed by the guide sensor by default) pressing through the same contact spring
  (:data:`~needlesim.scene.GUIDE_CONTACT_N_M`) on the needle, whose deflection at the guide is the
  model's quasi-static response, affine in the guide force (``InsertionModel3D.guide_response``),
  per axis: the contact force is ``F = k (g - a) / (1 + k c)`` for the stage at ``g`` and the
  needle at ``u(c2) = a + c F`` (``g``, ``a``, ``F`` lateral ``(x, y)`` vectors; one compliance
  ``c``, the axes' systems being the same). Within a solve interval the stage and the force evolve
  every time step against the interval's end response; the model is then solved with the
  interval's last force. (``planar=True``: in ``x`` the needle point has the same compliance and no
  offset.) While the insertion holds (no new depth to solve at) the loads may still change (the
  guide pushes, the base turns): each interval then solves the last advancing step again, from the
  state before it to the same depth, with the interval's loads, so the needle answers the loads
  quasi-statically while the tissue cut stays that of one step (its newest segment, at most
  ``model.max_step_mm`` long, follows the new loads; the thesis's Chapter 8 identification, which
  displaces the guide at a held depth, needs the answer). Before the first advance the needle
  stays straight.
* Base F/T sensor, template bench: the model's needle is held rigidly by the template, so the part
  behind it is unloaded and the chuck carries nothing: the true clamp resultants are 0 (the
  testbed's are small, what its compliant template lets through).
* Base F/T sensor, base-clamped bench: the chuck carries every load on the needle, the true clamp
  resultants are the model's base resultants ``F_b``, ``M_b = sum P z`` per axis
  (:meth:`InsertionModel3D.base_resultants
  <needlesim.models.energy_3d.InsertionModel3D.base_resultants>`), interpolated in time between
  the solutions as the shape is. Their signs are the testbed's (``clamp_resultants`` of both
  engines follow the conventions: an unsteered needle bent toward ``+y`` gives ``F_b < 0``,
  ``M_b < 0``, the tissue pushing it back; tests/test_model_bench.py), so no conversion. With no
  guide acting the interval's end is solved before its force samples are taken, so the F/T sensor
  reads the interpolated load at each sample (with the guide acting it is solved after them, with
  their last guide force; the template's chuck load is 0 anyway). The model has no axial force or
  torsion: ``sensors["base_force_N"]``'s ``z`` and ``base_moment_Nm``'s ``z`` are 0 (the testbed's
  carry the stage's axial reaction and the rotation servo's torque).
* Base-clamped bench, what the small-deflection model leaves out: the bent needle's foreshortening.
  The model's tip is at ``z = L`` from the clamp whatever the deflection, so its depth is the
  stage's travel plus the pre-insertion; the testbed's rod is inextensible, its tip's ``z`` falls
  short of ``L`` by about ``int u'^2 / 2`` (1.0 mm at 11 mm of deflection, Section 3.2.2 Tissue 1 at
  60 mm), so for the same depth command its stage travels that much further, and at the same time
  its tip is that much shallower. Nor has it the testbed's large-deflection geometry or its entry
  excursion (the long free needle's dynamic jump as the bevel force builds up,
  :data:`needlesim.scene.NEEDLE_MASS_SCALE`). Measured (tests/test_model_bench.py, noise off, same
  commands, row by row): Section 3.3.3's Tissue 1 to 60 mm within 0.065 mm (tip), 0.006 N (F/T
  force), 0.0004 N m (moment about the sensor); Section 3.2.2's Tissue 1 (11 mm of deflection)
  within 0.47 mm, 0.03 N, 0.003 N m beyond 10 mm of depth (0.38 mm held at 60 mm), up to 4.2 mm
  in the first 5 mm.
* Ultrasound: the needle's cross-section ``(x, y)`` in the imaging plane from the model's shape,
  imaged and tracked by the same chain as on the testbed.

Sensors: the same chain as the testbed's, in both axes: the base F/T sensor's ``x`` and ``y`` rows
(noise around 0 on the template bench), the guide sensor's ``(x, y)`` (template bench), the
tracker's ``(x, y)``.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from needlesim import validation
from needlesim.bench import Bench
from needlesim.blas import one_blas_thread
from needlesim.conventions import MM, bevel_direction
from needlesim.experiments.common import bench_model_3d
from needlesim.guide import DEFAULT_GUIDE_GAINS
from needlesim.models.energy import deflections_mm
from needlesim.models.energy_3d import InsertionModel3D
from needlesim.scenario import Scenario
from needlesim.scene import GUIDE_CONTACT_N_M
from needlesim.scene import geometry as scene_geometry
from needlesim.sensor_chain import SensorChain

class ModelBench(Bench):
    """The energy-model bench for one scenario, template or base-clamped (module docstring), the
    ``"model"`` engine of :mod:`needlesim.bench`.

    ``timestep_s``: the time step of :meth:`step` and of the sensor samples (None: the scenario's
    ``sim.timestep_s``, the testbed's); ``n_modes``: Rayleigh-Ritz modes (None: the energy model's
    default for the path rule); ``rotation_speed_deg_s``: as for the testbed (None: 180 degrees over
    ``steering.rotation_ramp_mm`` of insertion, or 720 deg/s when that ramp is 0); ``guide_gains``
    and ``guide_feedback`` (``"measured"`` or ``"true"``): the guide's PID, as for the testbed;
    ``ultrasound``: False leaves the probe out; ``planar``: True runs the steering-plane model
    (module docstring; default False, both axes); ``seed``: the first :meth:`reset`'s (None: fresh
    entropy). On the base-clamped bench the guide's arguments are unused (no guide).
    """

    engine = "model"

    def __init__(self, scenario: Scenario, *, timestep_s: float | None = None, n_modes: int | None = None,
                 rotation_speed_deg_s: float | None = None,
                 guide_gains: tuple[float, float, float] = DEFAULT_GUIDE_GAINS,
                 guide_feedback: str = "measured", ultrasound: bool = True, planar: bool = False,
                 seed: int | None = None):
        if not isinstance(scenario, Scenario):
            raise ValueError(f"scenario must be a needlesim.scenario.Scenario, got {type(scenario).__name__}")  # noqa: TRY004
        self.scenario = scenario
        self.planar = validation.one_of("planar", planar, {False, True})
        """Whether the bench runs the steering-plane model (module docstring)."""
        self.timestep_s = float(validation.positive(
            "timestep_s", scenario.sim.timestep_s if timestep_s is None else timestep_s))
        self._init_drives(scenario, rotation_speed_deg_s, guide_gains, guide_feedback)
        setup = scenario.setup
        self._pre_mm = scenario.insertion.pre_insertion_mm
        # what differs by bench kind (module docstring): the model's geometry, the fixed tissue
        # surface's world z, whether the clamp travels with the stage, has a guide, carries a load
        base_clamped = setup.kind == "base_clamped"
        if base_clamped:
            self._surface_mm = setup.free_length_mm - self._pre_mm
        else:
            self._surface_mm = setup.template_to_tissue_mm
        self._clamp_travels = self._chuck_loaded = base_clamped
        self.geometry = scene_geometry(scenario)
        """Where things are (:class:`needlesim.scene.SceneGeometry`: the testbed's world frame, the
        same whatever the engine; its needle-discretisation fields are the testbed's default)."""
        self._solve_mm = min(scenario.insertion.step_mm, scenario.model.max_step_mm)
        # one model for every episode: they step through the same depths, whose assembly it reuses
        self._model = bench_model_3d(scenario, n_modes=n_modes, reuse_geometry=True)
        self._chain = SensorChain(scenario.sensors, setup.sensor_offset_mm, self.timestep_s,
                                  has_guide=not base_clamped, ultrasound=bool(ultrasound))
        self.reset(seed)

    # ------------------------------------------------------------------ episode

    def reset(self, seed: int | None = None) -> None:
        """Back to the start: straight needle at the pre-insertion depth, guide in force mode at
        0 N (no guide: off), no rotation; ``seed`` (None: fresh entropy) seeds the sensor chain and
        :attr:`rng`."""
        self.rng = np.random.default_rng(seed)
        pre = self._pre_mm
        self._model.reset(pre)
        self._previous = self._model         # the solution at the start of the current interval
        self._held_from = None               # the model before the last advancing solve (None: none yet)
        self._interval = (0.0, 0.0)          # its start and end time [s]
        self._chuck = (_UNLOADED, _UNLOADED)  # the clamp resultants of both solutions (clamp_resultants)
        self._samples = 0                    # time steps since reset: the clock, time_s = samples dt
        self._depth_mm = pre                 # the stage's depth now (the model's after the next solve)
        self._depth_target_mm = pre
        self._next_solve_mm = pre + self._solve_mm
        self._rotation_target_deg = 0.0
        self._rotation_deg = 0.0
        self._reset_guide_and_steering()
        self._set_guide_line((0.0, 0.0), 0.0)  # the needle at the guide: u(c2) = a + c F
        self._fx = self._fy = 0.0            # the guide's contact force now [N]
        self._chain.reset(seed)
        self._chain.sample(self)

    # ------------------------------------------------------------------ commands

    def set_depth_command(self, depth_mm: float) -> None:
        """Insert (at the scenario speed) until the tip is ``depth_mm`` deep; the bench does not
        retract (a command below the current depth holds it)."""
        self._depth_target_mm = float(validation.finite("depth_mm", depth_mm))

    def set_guide_force(self, force_N) -> None:
        """Force-control the guide: the lateral force [N] it applies to the needle, a scalar (y) or
        (x, y) (``planar``: x = 0), clipped to the guide's force limit (ValueError without a
        guide)."""
        self._require_guide()
        self._guide.set_force(self._lateral("force_N", force_N), (self._fx, self._fy))

    def set_guide_displacement(self, displacement_mm) -> None:
        """Hold the guide at a lateral displacement [mm] from the axis: a scalar (y) or (x, y)
        (``planar``: x = 0; ValueError without a guide)."""
        self._require_guide()
        self._guide.set_displacement(self._lateral("displacement_mm", displacement_mm))

    def set_rotation_deg(self, angle_deg: float) -> None:
        """Turn the needle base to ``angle_deg`` about the needle axis (right-handed about +z,
        conventions; ``planar``: a multiple of 180) at the servo speed."""
        self._rotation_target_deg = self._angle("angle_deg", angle_deg)

    def rotate(self, delta_deg: float = 180.0) -> None:
        """Turn the needle base by ``delta_deg`` more (``planar``: a multiple of 180)."""
        self._rotation_target_deg += self._angle("delta_deg", delta_deg)

    def _angle(self, name: str, value) -> float:
        angle = float(validation.finite(name, value))
        if self.planar and angle % 180.0 != 0.0:
            raise ValueError(f"{name}: the planar model bench turns by multiples of 180 degrees, got {angle}")
        return angle

    def _lateral(self, name: str, value) -> tuple[float, float]:
        """A guide command as ``(x, y)``: a scalar (y) or a pair (``planar``: with x = 0)."""
        if self.planar:
            return 0.0, _planar(name, value)
        array = validation.finite(name, value)
        if array.ndim == 0:
            return 0.0, float(array)
        if array.shape != (2,):
            raise ValueError(f"{name} must be a scalar (y) or (x, y), got shape {array.shape}")
        return float(array[0]), float(array[1])

    @property
    def command_resolution_mm(self) -> float:
        """The solve interval (:attr:`Bench.command_resolution_mm <needlesim.bench.Bench.command_resolution_mm>`):
        the depth [mm] between two solutions of the model within a :meth:`step` call,
        ``insertion.step_mm``, at most ``model.max_step_mm``."""
        return self._solve_mm

    # ------------------------------------------------------------------ stepping

    def step(self, n: int = 1) -> None:
        """Advance ``n`` time steps (each ``timestep_s``) with the current commands: the model is
        solved every ``insertion.step_mm`` (at most ``model.max_step_mm``) of depth and at the end;
        one sensor sample per step."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n must be an integer >= 1, got {n!r}")
        with one_blas_thread():   # the model's small solves: no BLAS thread pool (needlesim.blas)
            self._step(int(n))

    def _step(self, n: int) -> None:
        dt = self.timestep_s
        depth0, angle0, samples0 = self._depth_mm, self._rotation_deg, self._samples
        # the stage and the servo at the n samples (plain floats: a call is a few samples)
        times = [dt * (samples0 + k) for k in range(1, n + 1)]
        target, advance = max(self._depth_target_mm, depth0), self.insertion_speed_mm_s * dt
        depths = [min(depth0 + advance * k, target) for k in range(1, n + 1)]
        depths = [target if target - depth < 1e-9 else depth for depth in depths]  # stops exactly on target
        turn, turn_deg = self.rotation_speed_deg_s * dt, self._rotation_target_deg - angle0
        angles = [angle0 + min(max(turn_deg, -turn * k), turn * k) for k in range(1, n + 1)]
        tip_force = self.scenario.tissue.tip_force_N
        chain = self._chain
        i = 0
        while i < n:
            # the samples up to the next solve: the next grid depth, or the end of this call
            end = n - 1
            if depths[-1] > self._next_solve_mm:
                end = bisect.bisect_left(depths, self._next_solve_mm)
            end_depth = depths[end]
            if self.planar:
                bevel = (0.0, math.cos(math.radians(angles[end])))
            else:
                bevel = bevel_direction(angles[end])
            bevel_force = (tip_force * bevel[0], tip_force * bevel[1])
            advancing = end_depth > self._model.depth_mm
            # held: the last advancing solve again from its start, with the loads of now (module docstring)
            start = self._model if advancing else self._held_from
            if start is not None and self.has_guide:
                self._set_guide_line(*start.guide_response(end_depth, bevel_force, None, bevel))
            start_time = self.time_s if i == 0 else times[i - 1]
            # the interval's end is solved with its last guide force: after its samples while the guide
            # acts, before them (the force being 0 throughout) while it does not, so that the F/T sensor
            # reads the chuck's load interpolated over the interval (module docstring)
            solve_first = not self._guide.active
            if solve_first:
                self._solve(start, advancing, end_depth, bevel_force, bevel, (start_time, times[end]))
            # the guide and the force sensors over the interval, against the needle's response at its end
            forces, readings = [], []
            for k in range(i, end + 1):
                self._samples, self._depth_mm, self._rotation_deg = samples0 + k + 1, depths[k], angles[k]
                self._move_guide()
                forces.append((self._fx, self._fy))
                chain.sample_forces(self)
                readings.append((chain.ft_force, chain.ft_moment, chain.guide_reading))
            if not solve_first:
                self._solve(start, advancing, end_depth, bevel_force, bevel, (start_time, times[end]))
            # the interval's samples again, now that its end is solved: the state at each sample where
            # something reads it (an ultrasound frame, the on_step hook), and at the interval's end
            for k in range(i, end + 1):
                if k < end and self.on_step is None and not chain.frame_due(times[k]):
                    continue
                self._samples, self._depth_mm, self._rotation_deg = samples0 + k + 1, depths[k], angles[k]
                self._fx, self._fy = forces[k - i]
                chain.ft_force, chain.ft_moment, chain.guide_reading = readings[k - i]
                chain.sample_frame(self)
                if self.on_step is not None:
                    self.on_step(self)
            i = end + 1

    def _solve(self, start, advancing: bool, depth_mm: float, bevel_force: tuple[float, float],
               bevel: tuple[float, float], interval: tuple[float, float]) -> None:
        """The solution at the end of a solve interval (``interval``: its start and end time [s]):
        the model stepped from ``start`` to ``depth_mm`` with the guide's force now and
        ``bevel_force`` (x, y) [N] along the bevel's lateral direction ``bevel`` (x, y) (the side of
        the cutting offset). ``advancing`` (a new depth): ``start`` is the model now; held
        (module docstring): ``start`` is the model before the last advancing solve, stepped again
        to the same depth with the loads of now, or None (no advance yet): the state frozen."""
        lateral = (0.0 if self.planar else self._fx, self._fy)
        if advancing:
            self._previous = self._held_from = self._model.copy()
            self._model.step(depth_mm, lateral, bevel_force, None, bevel)
            while self._next_solve_mm <= depth_mm + 1e-9:
                self._next_solve_mm += self._solve_mm
        elif start is not None:
            self._previous, self._model = self._model, start.copy()
            self._model.step(depth_mm, lateral, bevel_force, None, bevel)
        else:
            self._previous = self._model
            self._interval = (interval[0], interval[0])
            self._chuck = (self._chuck[1], self._chuck[1])
            return
        self._interval = interval
        self._chuck = (self._chuck[1], self._chuck_load(self._model))

    def _chuck_load(self, model: InsertionModel3D) -> np.ndarray:
        """The clamp resultants ``(F_bx, F_by, M_bx, M_by)`` [N, N m] of a solution (module
        docstring): the model's base resultants on the base-clamped bench, 0 on the template's."""
        if not self._chuck_loaded:
            return _UNLOADED
        force, moment = model.base_resultants()
        return np.concatenate((force, moment))

    def _set_guide_line(self, offset_mm, compliance_mm_per_N: float) -> None:
        """The needle at the guide for the coming interval, ``u(c2) = a + c F`` per axis (``a``
        (x, y) [mm], ``c`` [mm/N]), kept as the contact force ``F = s (g - a)``: ``s = k / (1 + k c)``
        [N/m] and ``a`` [m] (module docstring)."""
        self._contact_scale = GUIDE_CONTACT_N_M / (1.0 + GUIDE_CONTACT_N_M * compliance_mm_per_N * MM)
        self._contact_offset_m = (float(offset_mm[0]) * MM, float(offset_mm[1]) * MM)

    def _move_guide(self) -> None:
        """One time step of the guide stage (fed by the sensor's last reading or the true force),
        then its contact force on the needle ``F = k (g - a) / (1 + k c)`` (module docstring)."""
        guide = self._guide
        if not guide.active:
            self._fx = self._fy = 0.0
            return
        guide.update(self._guide_feedback_now((self._fx, self._fy)), self.timestep_s)
        offset_x, offset_y = self._contact_offset_m
        self._fx = self._contact_scale * (guide.x_m - offset_x)
        self._fy = self._contact_scale * (guide.y_m - offset_y)

    def _weight(self) -> float:
        """Where the current sample lies in the solved interval (0: its start, 1: its end)."""
        start, end = self._interval
        return 1.0 if end <= start else min(max((self.time_s - start) / (end - start), 0.0), 1.0)

    def _between(self, values):
        """A quantity at the current sample, interpolated in time between the solutions around it
        (:attr:`_previous` and the current model); ``values(models)``: the quantity of each model
        of a sequence (one call for both, so that a per-sample path evaluates them together)."""
        w = self._weight()
        if w >= 1.0 or self._previous is self._model:
            return values((self._model,))[0]
        before, now = values((self._previous, self._model))
        return (1.0 - w) * before + w * now

    # ------------------------------------------------------------------ true state

    @property
    def time_s(self) -> float:
        return self.timestep_s * self._samples

    @property
    def depth_mm(self) -> float:
        """Tip depth below the tissue surface."""
        return self._depth_mm

    @property
    def tip_mm(self) -> float:
        """True tip deflection ``y`` [mm] (interpolated between the solutions around now)."""
        return self._between(lambda models: [model.y.tip_mm for model in models])

    @property
    def rotation_deg(self) -> float:
        """The needle base's roll angle [deg] (``sensors["rotation_deg"]``)."""
        return self._rotation_deg

    @property
    def tip_x_mm(self) -> float:
        """True tip deflection ``x`` [mm], the second lateral axis (interpolated likewise)."""
        return self._lateral_now(lambda model: model.tip_mm)

    @property
    def tip_position_mm(self) -> np.ndarray:
        """True tip (x, y, z) [mm], z from the clamp (the template face, or the base clamp;
        conventions)."""
        return np.array([self._lateral_now(lambda model: model.tip_mm), self.tip_mm, self._beam_length_mm()])

    def _lateral_now(self, value) -> float:
        """The ``x`` quantity ``value(planar x model)`` now, interpolated as :meth:`_between`
        (0 while the model's ``x`` axis is idle before and after)."""
        if self._model.x_idle and self._previous.x_idle:
            return 0.0
        return self._between(lambda models: [value(model.x) for model in models])

    def shape_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """True needle shape ``(z_mm from the clamp, y_mm)`` from the clamp (the template face, or
        the base clamp) to the tip, sampled every 1 mm (and at the tip)."""
        z = self._shape_z()
        return z, self._between(lambda models: [model.y.shape(np.minimum(z, model.length_mm)) for model in models])

    def _clamp_z_mm(self) -> float:
        """World z of the model's clamp: the template face (0), or the base clamp, at 0 at reset
        and moving with the stage."""
        return self._depth_mm - self._pre_mm if self._clamp_travels else 0.0

    def _beam_length_mm(self) -> float:
        """The needle from the clamp to the tip now [mm]: ``c + d`` (template), ``L`` (base clamp)."""
        return self.tip_z_mm() - self._clamp_z_mm()

    def _shape_z(self) -> np.ndarray:
        """Positions from the clamp [mm] every 1 mm to the tip (and at the tip)."""
        length = self._beam_length_mm()
        return np.union1d(np.arange(0.0, length, 1.0), [length])

    def polyline_m(self) -> np.ndarray:
        """The needle's centreline [m], (N, 3) world points (x, y, z) from the clamp to the tip
        every 1 mm (and at the tip), as :meth:`Testbed.polyline_m
        <needlesim.testbed.Testbed.polyline_m>` (whose points also run behind the clamp)."""
        z = self._shape_z()
        y = self._between(lambda models: [model.y.shape(np.minimum(z, model.length_mm)) for model in models])
        if self._model.x_idle and self._previous.x_idle:
            x = np.zeros_like(y)
        else:
            x = self._between(lambda models: [model.x.shape(np.minimum(z, model.length_mm)) for model in models])
        return np.stack((x, y, z + self._clamp_z_mm()), axis=1) * MM

    def tip_path_mm(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The cut path (conventions): depth, x and y [mm] of its points up to the last model step,
        as :meth:`Testbed.tip_path_mm <needlesim.testbed.Testbed.tip_path_mm>`."""
        path = self._model.tip_path
        return (np.asarray(path.depth_mm, dtype=float), np.asarray(path.x_mm, dtype=float),
                np.asarray(path.y_mm, dtype=float))

    @property
    def bevel_direction(self) -> np.ndarray:
        """Unit bevel direction at the tip (x, y, z): the base angle's (no torsion lag)."""
        theta = math.radians(self._rotation_deg)
        return np.array([-math.sin(theta), math.cos(theta), 0.0])

    @property
    def sensors(self) -> dict:
        """True values before noise, as :attr:`Testbed.sensors <needlesim.testbed.Testbed.sensors>`
        names and signs them: ``base_force_N`` (x, y, z): the needle's force on the base clamp
        (:meth:`clamp_resultants`' ``F_b``; z, the axial force, 0: the model has none);
        ``base_moment_Nm`` (x, y, z): its vector moment about the clamp tip, ``(-M_by, M_bx, 0)``
        (z, the torsion, 0); ``base_Mb_Nm`` (x, y): the conventions' clamp moment ``M_b``;
        ``guide_force_N``, ``guide_position_mm`` (x, y; 0 without a guide); ``carriage_mm``
        (stage travel since reset); ``rotation_deg``. All 0 at the base on the template bench."""
        fx, fy, mx, my = self.clamp_resultants()
        return {"base_force_N": np.array([fx, fy, 0.0]),
                "base_moment_Nm": np.array([0.0 - my, mx, 0.0]),  # 0.0 - my: +0.0 where my is 0
                "base_Mb_Nm": np.array([mx, my]),
                "guide_force_N": np.array([self._fx, self._fy]),
                "guide_position_mm": np.array([self._guide.x_m, self._guide.y_m]) / MM,
                "carriage_mm": self._depth_mm - self._pre_mm,
                "rotation_deg": self._rotation_deg}

    # ------------------------------------------------------------------ what the sensor chain reads
    # (the needlesim.sensor_chain.BenchSource protocol)

    def clamp_resultants(self) -> tuple[float, float, float, float]:
        """The chuck's true load ``F_b`` (x, y) [N] and ``M_b`` (x, y) [N m] (conventions, the
        testbed's signs): the model's base resultants on the base-clamped bench, interpolated in
        time between the solutions around now; 0 on the template bench (module docstring)."""
        if not self._chuck_loaded:
            return 0.0, 0.0, 0.0, 0.0
        before, now = self._chuck
        w = self._weight()
        fx, fy, mx, my = now if w >= 1.0 else (1.0 - w) * before + w * now
        return float(fx), float(fy), float(mx), float(my)

    def guide_contact_force(self) -> tuple[float, float] | None:
        """The force (x, y) [N] the guide applies to the needle (None without a guide)."""
        return (self._fx, self._fy) if self.has_guide else None

    def tip_z_mm(self) -> float:
        return self._surface_mm + self._depth_mm

    def surface_z_mm(self) -> float:
        return self._surface_mm

    def cross_section_mm(self, z_mm: float) -> tuple[float, float] | None:
        """The needle's centre (x, y) in the world plane ``z = z_mm`` (None beyond the tip; on the
        axis behind the clamp)."""
        z_mm = z_mm - self._clamp_z_mm()   # from the clamp, the model's z
        length = self._beam_length_mm()
        if not 0.0 <= z_mm <= length:
            return None if z_mm > length else (0.0, 0.0)
        if self._model.x_idle and self._previous.x_idle:
            return 0.0, self._between(lambda models: deflections_mm([model.y for model in models], z_mm))
        x, y = self._between(lambda models: _pairs(deflections_mm(  # both axes in one evaluation of the modes
            [axis for model in models for axis in (model.x, model.y)], z_mm)))
        return float(x), float(y)

    def move_probe(self, z_mm: float) -> None:
        """No scene to show the probe stage in."""


_UNLOADED = np.zeros(4)
_UNLOADED.setflags(write=False)
"""Clamp resultants ``(F_bx, F_by, M_bx, M_by)`` of an unloaded chuck (read-only)."""


def _pairs(values: list[float]) -> list[np.ndarray]:
    """``[x0, y0, x1, y1, ...]`` as ``[array((x0, y0)), array((x1, y1)), ...]``."""
    return [np.array(values[i:i + 2]) for i in range(0, len(values), 2)]


def _planar(name: str, value) -> float:
    """The y component of a scalar (y) or an (x, y) pair whose x is 0; ValueError naming ``name``."""
    array = validation.finite(name, value)
    if array.ndim == 0:
        return float(array)
    if array.shape != (2,):
        raise ValueError(f"{name} must be a scalar or (x, y), got shape {array.shape}")
    if array[0] != 0.0:
        raise ValueError(f"{name}: the model bench is planar, its x component must be 0, got {array.tolist()}")
    return float(array[1])
