"""The MuJoCo testbed: a simulated insertion bench that runs a scenario and reports ground truth.

``Testbed(scenario)`` builds the scene of :mod:`needlesim.scene` and steps it. Axes, signs, depth and
units follow :mod:`needlesim.conventions`; the public API speaks mm, N, degrees and seconds.

Physics realised each step (all lateral springs are joint springs of the vertices' x and y slide
joints, whose stiffness ``m.jnt_stiffness`` and anchor ``m.qpos_spring`` are rewritten before every
step; under the ``discrete`` integrator joint stiffness enters the effective inertia, so the
springs are implicit and stable however stiff):

* Tissue, the spring bed of :mod:`needlesim.conventions` ("Tissue physics"; eq. 6.3): a force ``K``
  per unit length per unit lateral displacement ties the needle inside the tissue to the cut path,
  in both lateral axes, distributed along the rod (:meth:`Testbed._tissue_springs`). The path is
  recorded every :data:`PATH_RESOLUTION_MM` of new depth, by the scenario's ``tissue.path_rule``:
  ``"tip_relaxation"`` (default) relaxes it toward the cutting point (the tip, offset along the
  bevel's material director by ``tissue.cutting_offset_mm``) over ``tissue.path_relaxation_mm``
  (:meth:`Testbed._path_point`), ``"tip_heading"`` extends it along the tip's heading (the last
  edge's direction), ``"tip_position"`` (the thesis's rule) records the tip's position; beyond the last recorded point
  the newest springs are anchored on that rule's newest segment. Any number of layers, each from
  its ``start_mm``. This implements the rule of the conventions in code of its own (the energy
  model and the tests' finite-element beams implement the same rule independently).
* Bevel tip force ``F_t``: a force at the tip vertex, normal to the last edge, along the bevel
  direction, which is the last edge's DER material director ``d1 = u cos(theta) + (t x u) sin(theta)``
  (``t, u``: the edge's parallel-transported reference frame in ``mjData.plastic``, ``theta``: its
  twist angle), which is ``+y`` at the start. It follows the tip's actual orientation when the
  needle is rotated; it acts while the tip is in the tissue (depth > 0) and builds up over the
  first ``needle.bevel_length_mm`` of depth cut after the pre-insertion (conventions).
* Fixed template (20 mm, Section 2.2): stiff springs (:data:`TEMPLATE_STIFFNESS_N_M`) anchored on
  the axis hold the vertices inside it, laterally and against pivoting, while the needle slides
  axially. A DER held up to vertex ``j`` is clamped at ``z_j - h/2`` (:mod:`needlesim.scene`), so a
  plain in/out rule would move the clamp by up to a segment as vertices pass the face; the first
  vertex beyond the held ones gets a softer spring that keeps the effective clamp on the face
  (:meth:`Testbed._template_stiffness`), continuous in time as the vertices slide.
* Base clamp (insertion stage's chuck): the first two vertices are held on the axis by
  :data:`CLAMP_STIFFNESS_N_M` springs; their reactions are the base force/torque sensor.
* Insertion stage: the first vertex's body is the carriage; a position servo (a joint spring with a
  moving set-point, see :mod:`needlesim.scene`) on its z slide moves it at the scenario speed until
  the tip reaches the commanded depth. Rotation: the same kind of servo on the first edge's twist
  angle, turned at :attr:`Testbed.rotation_speed_deg_s`; the torsion carries it to the tip.
* Actuated guide (template setup): a two-axis lateral stage between template and tissue at
  ``z = c2``, position-controlled (ideal servo with a speed limit, travel limit
  :data:`~needlesim.scene.GUIDE_MAX_DISPLACEMENT_MM` and force limit
  :data:`~needlesim.scene.GUIDE_MAX_FORCE_N`; a mocap body shows it). It touches the needle through
  a contact spring :data:`~needlesim.scene.GUIDE_CONTACT_N_M` on the needle point at ``z = c2``,
  shared by the two vertices around it with their interpolation weights (joint springs, implicit;
  each anchored at the guide plus its offset from that point, so the pair carries the point force
  and no moment). Its force sensor reads the contact force, the force the guide applies to the
  needle. The stage and its controller (modes ``"force"``, ``"displacement"``, ``"off"``) are
  :class:`needlesim.guide.GuideStage`, shared with the energy-model bench.

The implicit springs act at the end-of-step positions, so the spring geometry (tributaries, path
depths, template zone) is evaluated at the vertices' z predicted one step ahead; anchors at the
start-of-step depth would lag the sliding needle and act as a numerical drag ``K h v`` (an O(h)
bias of the tip path that this removes). Inertia and damping do not bias the quasi-static answer:
the insertion (5 mm/s) is slow against the needle's lowest mode (about 37 Hz in air), the rod's
Rayleigh damping is 0.01 s, and inserting at 1 mm/s instead of 5 moved the tip by 0.013 mm; the
convergence tests (time step, segment count, mass scaling) bound what remains, see
tests/test_testbed.py. Gravity is off (the Chapter 6 model has none). A diverging step raises
:class:`SimulationDivergedError` naming the step and time. What counts as diverging does not rest on
one MuJoCo release's handling of bad numbers (4.0 reset the state on a NaN force and warned
``mjWARN_BADQACC``; 4.2's discrete Newton solver steps on with a finite state and no warning): after
every step the state (``qpos``, ``qvel``, ``qacc``) and the generalised forces that entered it
(``qfrc_smooth``: passive, applied, actuator and bias forces) must be finite, no "bad state" warning
(:data:`DIVERGENCE_WARNINGS`) may have been counted since the reset, and no vertex may stray beyond
:data:`DIVERGENCE_LIMIT_MM` off the axis.

Sensor chain: :class:`needlesim.sensor_chain.SensorChain` (written once for every engine; the base
F/T sensor on the clamp resultants, the guide sensor, the ultrasound probe and tracker; seeded by
:meth:`Testbed.reset`, same seed, same numbers and images), sampled once per physics step with the
testbed as its :class:`~needlesim.sensor_chain.BenchSource`; the ultrasound stage is the scene's mocap
body ``probe``. In the template setup the F/T sensor sits on the insertion stage's chuck, ``c``
behind the midpoint of the two held vertices. The guide PID is fed by the guide sensor by default
(``guide_feedback="measured"``: the previous step's reading, as on the bench, through
:attr:`Testbed.guide_force_feedback`): part of the sensor noise then passes into the true guide
force (0.004 to 0.009 N std for the default 0.02 N on the Chapter 6 bench, as a scalar PI on the
needle's stiffness at the guide predicts; tests/test_testbed.py). ``guide_feedback="true"`` feeds
it the true contact force instead, for physics gates that want force control exact.

Rendering: :meth:`Testbed.render` draws the ``"side"`` or ``"probe"`` camera with
:class:`mujoco.Renderer` (needs an OpenGL backend: ``MUJOCO_GL=egl``, or ``osmesa``).

Speed: the per-step Python works on views of MuJoCo's arrays (the scene's joints are laid out at a
fixed stride, so the vertex coordinates, stiffnesses and spring anchors are strided slices), in
preallocated buffers, with the guide, template and sensors on Python floats; see
benchmarks/bench_testbed.py for the figures.

Hooks for other layers: :meth:`Testbed.polyline_m` (vertex positions), :attr:`Testbed.sensors` (true
resultants, before noise), :attr:`Testbed.measurements` (the sensor readings), :attr:`Testbed.loads`,
:attr:`Testbed.rng` (seeded by :meth:`Testbed.reset`, free for the caller),
:attr:`Testbed.guide_force_feedback` (what the guide PID sees), :attr:`Testbed.on_frame` (called
with every new ultrasound frame) and :attr:`Testbed.on_step` (called after every physics step).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import mujoco
import numpy as np

from needlesim import validation
from needlesim.bench import Bench
from needlesim.conventions import MM
from needlesim.guide import DEFAULT_GUIDE_GAINS
from needlesim.scenario import Scenario, checked_setting
from needlesim.scene import (
    GUIDE_CONTACT_N_M,
    INSERTION_SERVO_KP_N_M,
    ROTATION_SERVO_KP_NM_RAD,
    Scene,
    build_scene,
)
from needlesim.sensor_chain import SensorChain
from needlesim.ultrasound import needle_cross_section_m

TEMPLATE_STIFFNESS_N_M = 1e7
"""Lateral stiffness holding each needle vertex inside the template (1 N moves it 0.1 um). The cost of
MuJoCo's step grows with the stiffness contrast: 1e8 costs 20 % more per ``mj_step`` and moved the
Chapter 6 tip at 140 mm by 0.008 mm; 1e6 would move it by 0.055 mm."""

CLAMP_STIFFNESS_N_M = 1e7
"""Lateral stiffness holding each of the two clamped vertices (as the template's)."""

PATH_RESOLUTION_MM = 0.05
"""New depth between two recorded points of the tip path."""

DIVERGENCE_LIMIT_MM = 50.0
"""A lateral vertex displacement beyond this is treated as divergence."""

DIVERGENCE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                       mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADCTRL)
"""MuJoCo's warnings of a bad state or input (it may reset the state after them): any of them counted
during a step is a divergence."""

_TINY = 1e-300  # stands in for a zero stiffness when dividing out the spring anchors

_GAUSS_T = 0.5 + np.array([-0.5, 0.5]) / math.sqrt(3.0)  # 2-point Gauss-Legendre nodes on [0, 1]


class SimulationDivergedError(RuntimeError):
    """The simulation produced non-finite or runaway values; the message names the step and time."""


@dataclass
class RunRecord:
    """What :meth:`Testbed.run` recorded, one entry per physics step (mm, N, N m, s, degrees).

    ``base_force_N``, ``base_moment_about_sensor_Nm``, ``measured_guide_force_N``: the sensor
    readings' y components (steering plane; the guide's is NaN without a guide);
    ``probe_z_mm``/``tracked_y_mm``: the latest ultrasound frame's plane (world z) and tracked needle
    y (NaN when lost or without ultrasound).
    """

    time_s: list = field(default_factory=list)
    depth_mm: list = field(default_factory=list)
    tip_x_mm: list = field(default_factory=list)
    tip_y_mm: list = field(default_factory=list)
    guide_force_N: list = field(default_factory=list)   # y component (steering plane)
    guide_setpoint_N: list = field(default_factory=list)
    rotation_deg: list = field(default_factory=list)
    base_force_N: list = field(default_factory=list)
    base_moment_about_sensor_Nm: list = field(default_factory=list)
    measured_guide_force_N: list = field(default_factory=list)
    probe_z_mm: list = field(default_factory=list)
    tracked_y_mm: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """The record as numpy arrays."""
        return {key: np.asarray(value, dtype=float) for key, value in self.__dict__.items()}


def _strided(name: str, indices) -> slice:
    """``indices`` (an arithmetic progression) as a slice, so that indexing gives a view."""
    idx = np.asarray(indices, dtype=int)
    step = int(idx[1] - idx[0]) if idx.size > 1 else 1
    if step <= 0 or np.any(np.diff(idx) != step):
        raise RuntimeError(f"scene layout: {name} must be equally spaced, got {idx}")
    return slice(int(idx[0]), int(idx[-1]) + 1, step)


class Testbed(Bench):
    """The simulated bench for one scenario (module docstring), the ``"sim"`` engine of
    :mod:`needlesim.bench`.

    ``scenario``: from :func:`needlesim.load_scenario`. ``n_segments``, ``timestep_s``,
    ``mass_scale``: discretisation knobs (see :func:`needlesim.scene.build_scene`).
    ``guide_gains``: the force PID, see :data:`needlesim.guide.DEFAULT_GUIDE_GAINS`.
    ``rotation_speed_deg_s``: speed of the rotation servo's command; None: 180 degrees over
    ``steering.rotation_ramp_mm`` of insertion, or 720 deg/s when that ramp is 0, at least the duty
    cycle's spin rate (:func:`needlesim.steering.rotation_speed_deg_s`).
    ``guide_feedback``: ``"measured"`` (default) or ``"true"``, see :data:`needlesim.bench.GUIDE_FEEDBACK`.
    ``ultrasound``: False skips the probe (no frames; saves its ~0.1 s build and ~7 % of a run).
    ``seed``: the first :meth:`reset`'s (None: fresh entropy).
    ValueError when ``sensors.filter_cutoff_Hz`` is not below the physics Nyquist frequency.
    """

    engine = "sim"

    def __init__(self, scenario: Scenario, *, n_segments: int | None = None,
                 timestep_s: float | None = None, mass_scale: float | None = None,
                 guide_gains: tuple[float, float, float] = DEFAULT_GUIDE_GAINS,
                 rotation_speed_deg_s: float | None = None, guide_feedback: str = "measured",
                 ultrasound: bool = True, seed: int | None = None):
        self.scenario = scenario
        # the scenario file's ranges of sim.n_segments and sim.timestep_s hold for these keyword
        # arguments (bench_options) too
        n_segments = scenario.sim.n_segments if n_segments is None else checked_setting(
            "sim.n_segments", n_segments, "n_segments")
        timestep_s = scenario.sim.timestep_s if timestep_s is None else checked_setting(
            "sim.timestep_s", timestep_s, "timestep_s")
        self.scene: Scene = build_scene(scenario, n_segments, timestep_s, mass_scale)
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self._init_drives(scenario, rotation_speed_deg_s, guide_gains, guide_feedback)
        self._chain = SensorChain(scenario.sensors, scenario.setup.sensor_offset_mm, self.model.opt.timestep,
                                  has_guide=self.scene.guide_mocap >= 0, ultrasound=bool(ultrasound))
        self._prepare_indices()
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.reset(seed)

    # ------------------------------------------------------------------ setup and state

    def _prepare_indices(self) -> None:
        s, m, d = self.scene, self.model, self.data
        g = s.geometry
        n = g.n_segments
        self._n = n
        self._dt = float(m.opt.timestep)
        self._xq, self._yq, self._zq = (s.vertex_qadr[:, k].copy() for k in range(3))
        self._z0 = s.vertex_z0
        self._z0_tip = float(s.vertex_z0[-1])
        self._surface = float(g.surface_z_m)
        self._tip_body = int(s.vertex_body[-1])
        self._clamp_k = np.zeros(n + 1)
        self._clamp_k[:2] = CLAMP_STIFFNESS_N_M
        tissue = self.scenario.tissue
        self._rule = tissue.path_rule
        self._relaxation = tissue.path_relaxation_mm * MM
        self._cutting = tissue.cutting_offset_mm * MM
        self._pre_insertion_m = self.scenario.insertion.pre_insertion_mm * MM
        layer_lo = g.surface_z_m + g.layer_start_m
        layer_hi = np.append(layer_lo[1:], np.inf)
        self._layers = [(float(a), float(b), float(K)) for a, b, K in zip(layer_lo, layer_hi, g.layer_K_Pa)]
        self._twist_tip = int(s.twist_qadr[-1])
        self._rot_qadr = int(s.twist_qadr[0])
        self._rot_dof = int(m.jnt_dofadr[s.rotation_jnt])
        self._plastic_tip_adr = int(m.flex_plasticadr[0]) + 6 * (n - 1)
        unbound = set(vars(self))
        self._bind_views()
        self._views = tuple(sorted(set(vars(self)) - unbound))   # what _bind_views sets (__getstate__)
        self._x0q, self._x1q = int(self._xq[0]), int(self._xq[1])
        self._y0q, self._y1q = int(self._yq[0]), int(self._yq[1])
        self._z0q, self._z1q, self._ztq = int(self._zq[0]), int(self._zq[1]), int(self._zq[-1])
        buffers = ("_z_next", "_tmp", "_k_tissue", "_k_total", "_ax", "_ay")
        for name in buffers:
            setattr(self, name, np.zeros(n + 1))
        self._tissue_force = np.zeros(n + 1, dtype=complex)
        self._tissue_u = np.zeros(n + 1, dtype=complex)  # the needle u = x + iy the reaction was taken at
        self._tip_force = np.zeros(3)
        self._polyline = np.zeros((n + 1, 3))
        self._abs = np.zeros((n + 1, 2))
        m.jnt_stiffness[s.vertex_jnt[0, 2]] = INSERTION_SERVO_KP_N_M
        m.jnt_stiffness[s.rotation_jnt] = ROTATION_SERVO_KP_NM_RAD

    def _bind_views(self) -> None:
        """Live views of MuJoCo's arrays (strided slices: the scene's joints have a fixed layout),
        the attributes named in ``_views``. A copy or an unpickled testbed binds them again to its
        own model and data (a copied NumPy view is an array of its own: the copy's steps would write
        beside its MuJoCo state, and the warning records do not pickle)."""
        s, m, d, n = self.scene, self.model, self.data, self._n
        self._bad_state = [(d.warning[int(w)], int(w)) for w in DIVERGENCE_WARNINGS]
        xs, ys, zs = (_strided(f"vertex_qadr[:, {k}]", s.vertex_qadr[:, k]) for k in range(3))
        self._qpos, self._qpos_spring = d.qpos, m.qpos_spring
        self._qvel, self._qacc, self._qfrc_smooth = d.qvel, d.qacc, d.qfrc_smooth  # for _check
        self._qx, self._qy, self._qz = d.qpos[xs], d.qpos[ys], d.qpos[zs]
        if xs.step != 3 or ys.start != xs.start + 1 or zs.start != xs.start + 2:
            raise RuntimeError("scene layout: each vertex's x, y, z joints must be consecutive")
        self._qxy = d.qpos[xs.start:xs.start + 3 * (n + 1)].reshape(n + 1, 3)[:, :2]  # (N+1, 2) view
        self._vz = d.qvel[_strided("z dofs", m.jnt_dofadr[s.vertex_jnt[:, 2]])]
        self._kx = m.jnt_stiffness[_strided("x joints", s.vertex_jnt[:, 0])]
        self._ky = m.jnt_stiffness[_strided("y joints", s.vertex_jnt[:, 1])]
        self._spring_x, self._spring_y = m.qpos_spring[xs], m.qpos_spring[ys]
        self._plastic_tip = d.plastic[self._plastic_tip_adr:self._plastic_tip_adr + 6]
        self._xfrc_tip = d.xfrc_applied[self._tip_body]
        self._guide_mocap_pos = d.mocap_pos[s.guide_mocap] if self.has_guide else None
        self._probe_mocap_pos = d.mocap_pos[s.probe_mocap]

    def __getstate__(self) -> dict:
        """For pickle and copy: everything but the views (bound again by :meth:`__setstate__`) and
        the offscreen renderers (made again on the next render)."""
        state = {key: value for key, value in self.__dict__.items() if key not in self._views}
        state["_renderers"] = {}
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind_views()

    def reset(self, seed: int | None = None) -> None:
        """Back to the start: straight needle at the pre-insertion depth, guide centred (force mode,
        0 N), no rotation, bevel force on, probe following the tip, sensors and filter at rest.

        ``seed`` (None: fresh entropy) seeds the sensor noise, the ultrasound speckle sequence and
        :attr:`rng` (a generator left to the caller); the physics itself is deterministic.
        """
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.rng = np.random.default_rng(seed)
        self._chain.reset(seed)
        self._step_count = 0
        g = self.scene.geometry
        self._path_s, self._path_c = np.zeros(1024), np.zeros(1024, dtype=complex)
        pre = self.scenario.insertion.pre_insertion_mm * MM
        self._path_s[1] = pre
        self._path_n = 2 if pre > 0 else 1
        self._path_f = 0j  # tip_relaxation: f = theta + (cutting point) / l at the last recorded point
        self._depth_target = g.tip_z0_m - g.surface_z_m
        self._stage = 0.0
        self._rotation_target = 0.0
        self._rotation_cmd = 0.0
        self._tip_force_on = True
        self._reset_guide_and_steering()
        self._fx = self._fy = 0.0
        self._guide_index = 0
        self._guide_weight = (0.0, 0.0)
        self._guide_anchor = ((0.0, 0.0), (0.0, 0.0))
        self._warnings0 = self._warning_counts()
        self._mujoco_texts: list[str] = []   # MuJoCo's warning texts since the reset (the first 10)
        self._bad_state0 = sum(int(self._warnings0[i]) for _, i in self._bad_state)
        mujoco.mj_forward(m, d)
        self._update_springs()
        self._measure_guide()
        self._chain.sample(self)

    def _warning_counts(self) -> np.ndarray:
        return np.array([w.number for w in self.data.warning])

    # ------------------------------------------------------------------ the step

    def _vertices(self):
        return self._qx.copy(), self._qy.copy(), self._z0 + self._qz

    def _update_springs(self) -> None:
        """Set every vertex's lateral spring (tissue + template + guide contact + clamp) and the tip
        force for the coming step.

        The implicit springs act at the end-of-step positions, so their geometry (tributaries,
        depths, template zone) is that of the vertices' z predicted one step ahead: anchors taken
        at the start-of-step depth would lag the sliding needle by ``v h`` and act as a drag
        ``K h v`` (an O(h) bias of the tip path).
        """
        g = self.scene.geometry
        x, y, z = self._qx, self._qy, self._z_next
        np.multiply(self._vz, self._dt, out=z)
        z += self._qz
        z += self._z0
        surface = self._surface
        depth = float(z[-1]) - surface
        k_tissue, k_total, ax, ay = self._k_tissue, self._k_total, self._ax, self._ay
        self._tissue_springs(x, y, z, depth)
        np.copyto(k_total, k_tissue)
        k_total[:2] += CLAMP_STIFFNESS_N_M
        if g.template_z_m is not None:
            self._add_template_stiffness(z, k_total)
        np.multiply(k_tissue, x, out=ax)  # k a = k u + F: the tissue's share of the anchors
        ax += self._tissue_force.real
        np.multiply(k_tissue, y, out=ay)
        ay += self._tissue_force.imag
        # guide contact: a spring on the needle point at z = c2, shared by the two vertices around it
        # with their interpolation weights; each vertex is anchored at the guide plus its offset from
        # that point, so the pair carries the point force k (g - u(c2)) and no moment
        guide = self._guide
        if guide.active:
            gz = g.guide_z_m
            i = int(np.searchsorted(z, gz)) - 1
            if 0 <= i < self._n:
                zi, zj = float(z[i]), float(z[i + 1])
                w = (gz - zi) / (zj - zi)
                w0 = 1.0 - w
                xi, xj, yi, yj = float(x[i]), float(x[i + 1]), float(y[i]), float(y[i + 1])
                px, py = w0 * xi + w * xj, w0 * yi + w * yj
                a0 = (guide.x_m + xi - px, guide.y_m + yi - py)
                a1 = (guide.x_m + xj - px, guide.y_m + yj - py)
                k0, k1 = GUIDE_CONTACT_N_M * w0, GUIDE_CONTACT_N_M * w
                k_total[i] += k0
                k_total[i + 1] += k1
                ax[i] += k0 * a0[0]
                ay[i] += k0 * a0[1]
                ax[i + 1] += k1 * a1[0]
                ay[i + 1] += k1 * a1[1]
                self._guide_index, self._guide_weight, self._guide_anchor = i, (w0, w), (a0, a1)
            else:
                self._guide_weight = (0.0, 0.0)
        self._kx[:] = k_total
        self._ky[:] = k_total
        tmp = self._tmp
        np.maximum(k_total, _TINY, out=tmp)
        np.divide(ax, tmp, out=self._spring_x)
        np.divide(ay, tmp, out=self._spring_y)
        # bevel tip force, normal to the last edge along the tip's material director, building up
        # over the bevel length (conventions)
        force = self._tip_force
        if self._tip_force_on and depth > 0 and g.tip_force_N > 0:
            dx, dy, dz = self._bevel_xyz(x, y, z)
            F = g.tip_force_N * self._bevel_ramp(depth)
            force[0], force[1], force[2] = F * dx, F * dy, F * dz
        else:
            force[:] = 0.0
        self._xfrc_tip[:3] = force

    def _tissue_springs(self, x, y, z, depth: float) -> None:
        """The spring bed's reaction, distributed along the rod (conventions, eq. 6.3), as one
        implicit spring per vertex: the stiffness ``k_i`` and the reaction ``F_i`` (``x + iy``) at
        the current state, so that the spring's anchor is ``a_i = u_i + F_i / k_i``.

        The needle's lateral position is the rod's linear interpolation ``u_h`` between vertices,
        and the reaction on vertex ``i`` is ``F_i = int K N_i (u_t - u_h) dz`` over the inserted part
        (``N_i`` the hat function of vertex ``i``; the partial edges at the surface and at layer
        boundaries integrated exactly, 2-point Gauss per piece). The spring's stiffness is the
        row sum ``k_i = int K N_i dz`` (what the implicit step treats implicitly) and its anchor
        ``a_i = u_i + F_i / k_i``, so at the current state the springs exert exactly the distributed
        reaction; the coupling between neighbours (``int K N_i N_j``, ``j != i``, about ``K h / 6``
        against the rod's ``EI / h^3``) thus lags by one step, which does not change an equilibrium.
        Everything varies continuously as vertices cross the surface and the tip advances.
        The cut path ``u_t`` (``tissue.path_rule``) ends at the tip's depth with the newest segment
        of the rule: the extension along the tip's heading, or the straight line to the tip.
        """
        k, force = self._k_tissue, self._tissue_force
        k.fill(0.0)
        force.fill(0.0)
        u = x + 1j * y
        self._tissue_u = u
        used = n = self._path_n
        s_buf, c_buf = self._path_s, self._path_c
        s_last = float(s_buf[n - 1])
        if depth > s_last:  # the newest segment, in the free slot after the recorded points
            s_buf[n] = depth
            c_buf[n] = self._path_point(x, y, z, depth)[0]
            used = n + 1
        if depth <= 0:
            return
        z_tip = float(z[-1])
        path_s, path_c = s_buf[:used], c_buf[:used]
        for start, end, K in self._layers:
            if start >= z_tip or K == 0:
                continue
            # the edges overlapping [start, min(end, tip)]: one index range (z increases to the tip)
            first = max(int(z.searchsorted(start, side="right")) - 1, 0)
            last = min(int(z.searchsorted(min(end, z_tip), side="left")), self._n)
            if last <= first:
                continue
            za, zb = z[first:last], z[first + 1:last + 1]
            ua, ub = u[first:last], u[first + 1:last + 1]
            p = np.maximum(za, start)
            length = np.minimum(zb, end)
            length -= p
            np.maximum(length, 0.0, out=length)
            zg = np.multiply.outer(length, _GAUSS_T)                 # (edges, 2) Gauss points
            zg += p[:, None]
            nb = zg - za[:, None]                                    # hat function of the upper vertex
            nb /= (zb - za)[:, None]
            zg -= self._surface
            gap = np.interp(zg, path_s, path_c)
            gap -= ua[:, None]
            gap -= nb * (ub - ua)[:, None]
            wb = nb * ((0.5 * K) * length)[:, None]                 # weight x hat, per Gauss point
            kb = wb.sum(axis=1)
            fb = (wb * gap).sum(axis=1)
            k[first:last] += K * length - kb                         # the two weights sum to K length
            k[first + 1:last + 1] += kb
            force[first:last] += gap.sum(axis=1) * ((0.5 * K) * length) - fb
            force[first + 1:last + 1] += fb

    def _add_template_stiffness(self, z, k) -> None:
        """Add the template's lateral stiffness on each vertex [N/m] to ``k`` (module docstring).

        Vertices from the back face to half a segment beyond the tissue-side face are held; the
        next vertex, at ``zeta`` in (h/2, 3h/2) from the face, gets ``EI/h^3 (h / (zeta - h/2) - 1)``,
        which puts the rod's effective clamp on the face whatever the phase of the vertex grid:
        with vertex ``j`` held and ``j+1`` on that spring, the turning angle at ``j`` is
        ``M h / (EI + k h^3)``, equal to the continuous beam's ``M (zeta - h/2) / EI`` clamped at
        the face; the spring vanishes at ``zeta = 3h/2`` and is unbounded at ``h/2``. The vertices'
        z increase base to tip, so the held ones are one index range.
        """
        g = self.scene.geometry
        back, face = g.template_z_m
        h = g.segment_m
        first = int(np.searchsorted(z, back))                      # first z >= back
        beyond = int(np.searchsorted(z, face + 0.5 * h, side="right"))  # first zeta > h/2
        if beyond > first:
            k[first:beyond] += TEMPLATE_STIFFNESS_N_M
        j = beyond
        while j <= self._n:
            zeta = float(z[j]) - face
            if zeta >= 1.5 * h:
                break
            k[j] += min(g.EI_Nm2 / h**3 * (h / (zeta - 0.5 * h) - 1.0), TEMPLATE_STIFFNESS_N_M)
            j += 1

    def _bevel_xyz(self, x, y, z) -> tuple[float, float, float]:
        tx, ty, tz = float(x[-1] - x[-2]), float(y[-1] - y[-2]), float(z[-1] - z[-2])
        norm = math.sqrt(tx * tx + ty * ty + tz * tz)
        tx, ty, tz = tx / norm, ty / norm, tz / norm
        a, b, c, ux, uy, uz = self._plastic_tip.tolist()
        if ux == uy == uz == 0.0:  # before the first step the frame is the straight rod's
            a, b, c, ux, uy, uz = 0.0, 0.0, 1.0, 0.0, 1.0, 0.0
        theta = float(self._qpos[self._twist_tip])
        cos, sin = math.cos(theta), math.sin(theta)
        # d1 = u cos(theta) + (t x u) sin(theta), then made normal to the current tangent
        dx = ux * cos + (b * uz - c * uy) * sin
        dy = uy * cos + (c * ux - a * uz) * sin
        dz = uz * cos + (a * uy - b * ux) * sin
        along = dx * tx + dy * ty + dz * tz
        dx, dy, dz = dx - along * tx, dy - along * ty, dz - along * tz
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        return dx / norm, dy / norm, dz / norm

    def _controls(self) -> None:
        """Advance the stage, rotation and guide commands by one time step (the insertion and
        rotation servos are joint springs with moving set-points, see :mod:`needlesim.scene`)."""
        dt = self._dt
        q = self._qpos
        # insertion stage: at the insertion speed until the tip reaches the depth target
        depth = self._z0_tip + q[self._ztq] - self._surface
        error = 0.5 * (self._depth_target - depth)  # half the gap per step: no hunting
        move = self.insertion_speed_mm_s * MM * dt
        self._stage += min(max(error, -move), move)
        self._qpos_spring[self._z0q] = self._stage
        # rotation: toward the target angle at the rotation speed
        turn = math.radians(self.rotation_speed_deg_s) * dt
        self._rotation_cmd += min(max(self._rotation_target - self._rotation_cmd, -turn), turn)
        self._qpos_spring[self._rot_qadr] = self._rotation_cmd
        guide = self._guide
        if not guide.active:
            return
        guide.update(self._guide_feedback_now((self._fx, self._fy)), dt)
        self._guide_mocap_pos[0] = guide.x_m
        self._guide_mocap_pos[1] = guide.y_m

    def _measure_guide(self) -> None:
        """The guide's contact force on the needle after the step (its true value)."""
        i, (w0, w1) = self._guide_index, self._guide_weight
        guide = self._guide
        if not guide.active or w0 == w1 == 0.0:
            self._fx = self._fy = 0.0
            return
        x, y = self._qx, self._qy
        self._fx = GUIDE_CONTACT_N_M * (guide.x_m - float(w0 * x[i] + w1 * x[i + 1]))
        self._fy = GUIDE_CONTACT_N_M * (guide.y_m - float(w0 * y[i] + w1 * y[i + 1]))

    # ------------------------------------------------------------------ what the sensor chain reads
    # (the needlesim.sensor_chain.BenchSource protocol)

    def guide_contact_force(self) -> tuple[float, float] | None:
        """True force (x, y) [N] the guide applies to the needle (None without a guide)."""
        return (self._fx, self._fy) if self.has_guide else None

    def tip_z_mm(self) -> float:
        """World z of the tip [mm]."""
        return (self._z0_tip + self._qpos[self._ztq]) / MM

    def surface_z_mm(self) -> float:
        """World z of the tissue surface [mm]."""
        return self._surface / MM

    def cross_section_mm(self, z_mm: float) -> tuple[float, float] | None:
        """Centre (x, y) [mm] of the needle (its vertex polyline) in the plane ``z = z_mm``."""
        polyline = self._polyline
        polyline[:, 0], polyline[:, 1] = self._qx, self._qy
        np.add(self._z0, self._qz, out=polyline[:, 2])
        section = needle_cross_section_m(polyline, z_mm * MM)
        return None if section is None else (section[0] / MM, section[1] / MM)

    def move_probe(self, z_mm: float) -> None:
        """Put the probe body (the ultrasound stage) at the imaging plane ``z_mm``."""
        self._probe_mocap_pos[2] = z_mm * MM

    def clamp_resultants(self) -> tuple[float, float, float, float]:
        """True ``F_b`` (x, y) [N] and ``M_b`` (x, y) [N m] of the two clamp springs (see :attr:`sensors`)."""
        q = self._qpos
        x0, x1, y0, y1 = q[self._x0q], q[self._x1q], q[self._y0q], q[self._y1q]
        half = 0.5 * CLAMP_STIFFNESS_N_M * ((self._z0[1] + q[self._z1q]) - (self._z0[0] + q[self._z0q]))
        return (float(CLAMP_STIFFNESS_N_M * (x0 + x1)), float(CLAMP_STIFFNESS_N_M * (y0 + y1)),
                float(half * (x1 - x0)), float(half * (y1 - y0)))

    def _path_point(self, x, y, z, depth: float) -> tuple[complex, complex]:
        """The cut path's point (``x + iy``) at ``depth`` beyond the deepest recorded one, by the
        rule in use, for the rod state ``x, y, z``; and, under ``"tip_relaxation"``, that state's
        ``f = theta + c / l`` (else 0).

        ``"tip_heading"``: extended along the tip's heading; ``"tip_position"``: the tip itself;
        ``"tip_relaxation"``: ``dp/ds = theta + (c - p) / l`` (conventions), with ``c`` the cutting
        point (the tip, moved by ``cutting_offset_mm`` along the bevel's lateral direction, built up
        with the bevel force) and ``f = theta + c / l`` taken linear over the advance, integrated
        exactly: ``p = e^{-a} p_last + w_prev f_last + w_new f``, ``a = advance / l``. The energy
        model integrates the same way (a discretisation shared on purpose, so the two converge
        alike); this is this module's own code."""
        n = self._path_n
        advance = depth - float(self._path_s[n - 1])
        last = complex(self._path_c[n - 1])
        if self._rule == "tip_position":
            return complex(x[-1], y[-1]), 0j
        heading = _heading(x, y, z)
        if self._rule == "tip_heading":
            return last + advance * heading, 0j
        tip = complex(x[-1], y[-1])
        if self._cutting and self._tip_force_on:
            dx, dy, _ = self._bevel_xyz(x, y, z)
            tip += self._cutting * self._bevel_ramp(depth) * complex(dx, dy)
        f = heading + tip / self._relaxation
        a = advance / self._relaxation
        decay = math.exp(-a)
        w_new = advance * ((a - 1.0 + decay) / (a * a) if a > 1e-4 else 0.5 - a / 6.0 + a * a / 24.0)
        w_last = -self._relaxation * math.expm1(-a) - w_new
        return decay * last + w_last * self._path_f + w_new * f, f

    def _bevel_ramp(self, depth: float) -> float:
        """The part of the bevel's effect acting at ``depth``: ``min(1, max(0, d - d_pre) / b)``
        (conventions; 1 for ``b = 0``), 0 outside the tissue."""
        if depth <= 0:
            return 0.0
        bevel = self.scene.geometry.bevel_length_m
        return min(1.0, max(depth - self._pre_insertion_m, 0.0) / bevel) if bevel > 0 else 1.0

    def _record_path(self) -> None:
        depth = self._z0_tip + self._qpos[self._ztq] - self._surface
        n = self._path_n
        if depth >= self._path_s[n - 1] + PATH_RESOLUTION_MM * MM:
            if n + 1 == self._path_s.size:  # keep a free slot for the newest segment's end
                self._path_s = np.concatenate((self._path_s, np.zeros(n + 1)))
                self._path_c = np.concatenate((self._path_c, np.zeros(n + 1, dtype=complex)))
            point, self._path_f = self._path_point(self._qx, self._qy, self._z0 + self._qz, depth)
            self._path_s[n], self._path_c[n] = depth, point
            self._path_n = n + 1

    def _check(self) -> None:
        """Raise :class:`SimulationDivergedError` if the last step diverged (module docstring)."""
        lateral = self._abs
        np.abs(self._qxy, out=lateral)
        worst = float(lateral.max())
        # a sum is finite only if every term is (inf - inf is NaN): one pass per array
        finite = math.isfinite(worst + float(self._qpos.sum()) + float(self._qvel.sum()) + float(self._qacc.sum())
                               + float(self._qfrc_smooth.sum()))
        bad = sum(warning.number for warning, _ in self._bad_state) - self._bad_state0
        if bad:
            names = [mujoco.mjtWarning(i).name for w, i in self._bad_state if w.number > self._warnings0[i]]
            said = f": {self._mujoco_texts[-1]}" if self._mujoco_texts else ""
            reason = f"MuJoCo reported a bad state ({', '.join(names)}{said})"
        elif not finite:
            reason = "non-finite positions, velocities, accelerations or forces"
        elif worst > DIVERGENCE_LIMIT_MM * MM:
            reason = f"a needle vertex is {worst / MM:.1f} mm off the axis (limit {DIVERGENCE_LIMIT_MM} mm)"
        else:
            return
        raise SimulationDivergedError(
            f"simulation diverged at step {self._step_count} (t = {self.data.time:.4f} s): {reason}")

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps (each ``timestep_s``): controls, springs, ``mj_step``, then
        one sample of each force sensor, when due an ultrasound frame, and :attr:`on_step`."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n must be an integer >= 1, got {n!r}")
        m, d = self.model, self.data
        chain = self._chain
        previous = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(self._mujoco_warning)   # no MUJOCO_LOG.TXT, no stray stderr lines
        try:
            for _ in range(int(n)):
                self._controls()
                self._update_springs()
                mujoco.mj_step(m, d)
                self._step_count += 1
                self._check()
                self._record_path()
                self._measure_guide()
                chain.sample(self)
                if self.on_step is not None:
                    self.on_step(self)
        finally:
            mujoco.set_mju_user_warning(previous)

    def _mujoco_warning(self, text: str) -> None:
        """MuJoCo's warning text during a step: kept for the divergence message (the counts are
        in ``mjData.warning``, :attr:`warnings`) instead of MuJoCo's default of a MUJOCO_LOG.TXT in
        the working folder and a line on stderr."""
        if len(self._mujoco_texts) < 10:
            self._mujoco_texts.append(" ".join(text.split()))

    def run(self, until_depth_mm: float | None = None) -> RunRecord:
        """Insert at the scenario speed with the scenario's own steering (:meth:`apply_steering`
        before every step: lateral guide force segments, rotation events, duty-cycled spin) until
        ``until_depth_mm`` (None: the scenario's final depth); returns what was recorded at each
        step. With ``sensors.probe_mode = "scan_back"`` and the scenario's final depth, the probe
        then scans back to the entry point at ``sensors.probe_speed_mm_s`` (Section 5.4.1) with the
        needle held, and those steps are recorded too."""
        final = self.scenario.insertion.depth_mm if until_depth_mm is None else \
            float(validation.positive("until_depth_mm", until_depth_mm))
        self.set_depth_command(final)
        record = RunRecord()
        dt = self._dt
        limit = self._step_count + int(10 * (abs(final - self.depth_mm) + 1) / (self.insertion_speed_mm_s * dt))
        while self.depth_mm < final - 1e-9:
            self.apply_steering()
            self.step()
            self._append(record)
            if self._step_count > limit:
                raise SimulationDivergedError(
                    f"insertion stalled at step {self._step_count} (t = {self.data.time:.4f} s): "
                    f"depth {self.depth_mm:.2f} mm, target {final} mm")
        if until_depth_mm is None and self.scenario.sensors.probe_mode == "scan_back" and self._chain.has_ultrasound:
            self.start_scan_back()
            for _ in range(self._chain.scan_samples(self)):
                self.step()
                self._append(record)
        return record

    def _append(self, record: RunRecord) -> None:
        q = self._qpos
        record.time_s.append(self.data.time)
        record.depth_mm.append(self.depth_mm)
        record.tip_x_mm.append(q[self._xq[-1]] / MM)
        record.tip_y_mm.append(q[self._yq[-1]] / MM)
        record.guide_force_N.append(self._fy)
        record.guide_setpoint_N.append(self._guide.setpoint_N[1])
        record.rotation_deg.append(math.degrees(q[self._rot_qadr]))
        chain = self._chain
        record.base_force_N.append(chain.ft_force[1])
        record.base_moment_about_sensor_Nm.append(chain.ft_moment[1])
        record.measured_guide_force_N.append(math.nan if chain.guide_reading is None else chain.guide_reading[1])
        frame = chain.frame
        record.probe_z_mm.append(math.nan if frame is None else frame.probe_z_mm)
        record.tracked_y_mm.append(math.nan if frame is None or frame.detected_xy_mm is None
                                   else frame.detected_xy_mm[1])

    # ------------------------------------------------------------------ ultrasound

    # ------------------------------------------------------------------ rendering

    def render(self, camera: str = "side", width: int = 640, height: int = 480) -> np.ndarray:
        """An RGB image (height, width, 3) uint8 of the scene from ``camera`` (``"side"``: the bench;
        ``"probe"``: along the ultrasound beam), the probe stage at the latest frame's plane.

        Needs an OpenGL backend: RuntimeError (with how to enable one) when none is available.
        """
        validation.one_of("camera", camera, ("side", "probe"))
        for name, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        limit = (self.model.vis.global_.offwidth, self.model.vis.global_.offheight)
        if width > limit[0] or height > limit[1]:
            raise ValueError(f"width, height must be at most the offscreen buffer {limit}, got {(width, height)}")
        hint = ("set MUJOCO_GL=egl (GPU or Mesa, Debian packages libegl1 libgl1) or MUJOCO_GL=osmesa "
                "(libosmesa6) before importing mujoco")
        if not os.environ.get("MUJOCO_GL") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise RuntimeError(f"render: no OpenGL backend (MUJOCO_GL unset and no display); {hint}")
        key = (int(width), int(height))
        if key not in self._renderers:
            try:
                self._renderers[key] = mujoco.Renderer(self.model, height=key[1], width=key[0])
            except Exception as error:  # noqa: BLE001 - any backend failure becomes one clear error
                raise RuntimeError(f"render: could not create an OpenGL context ({error}); {hint}") from None
        mujoco.mj_kinematics(self.model, self.data)  # show the mocap stages where they were moved
        renderer = self._renderers[key]
        renderer.update_scene(self.data, camera=camera)
        return renderer.render()

    # ------------------------------------------------------------------ commands

    def set_depth_command(self, depth_mm: float) -> None:
        """Move the insertion stage (at the insertion speed) until the tip reaches ``depth_mm``."""
        self._depth_target = float(validation.finite("depth_mm", depth_mm)) * MM

    def set_guide_force(self, force_N) -> None:
        """Force-control the guide: the lateral force [N] it applies to the needle, a scalar (the
        steering axis y) or (x, y), clipped to the guide's force limit."""
        self._require_guide()
        force = validation.finite("force_N", force_N)
        force = np.array([0.0, float(force)]) if force.ndim == 0 else _pair("force_N", force)
        self._guide.set_force((float(force[0]), float(force[1])), (self._fx, self._fy))

    def set_guide_displacement(self, displacement_mm) -> None:
        """Hold the guide at a lateral displacement [mm] from the axis: scalar (y) or (x, y)."""
        self._require_guide()
        value = validation.finite("displacement_mm", displacement_mm)
        value = np.array([0.0, float(value)]) if value.ndim == 0 else _pair("displacement_mm", value)
        self._guide.set_displacement((float(value[0]), float(value[1])))

    def set_rotation_deg(self, angle_deg: float) -> None:
        """Turn the needle base to ``angle_deg`` about the needle axis (right-handed about +z; 180
        flips the bevel from +y to -y); the servo moves at :attr:`rotation_speed_deg_s`."""
        self._rotation_target = math.radians(float(validation.finite("angle_deg", angle_deg)))

    def rotate(self, delta_deg: float = 180.0) -> None:
        """Turn the needle base by ``delta_deg`` more (the thesis's axial rotations are 180)."""
        self._rotation_target += math.radians(float(validation.finite("delta_deg", delta_deg)))

    @property
    def rotation_command_deg(self) -> float:
        """The rotation servo's set-point now [deg]: it moves toward the target of
        :meth:`set_rotation_deg` at :attr:`rotation_speed_deg_s`; the base angle trails it by the
        servo's damping over its stiffness (1 ms)."""
        return math.degrees(self._rotation_cmd)

    @property
    def tip_force_enabled(self) -> bool:
        """Whether the bevel force acts (default True)."""
        return self._tip_force_on

    @tip_force_enabled.setter
    def tip_force_enabled(self, value: bool) -> None:
        self._tip_force_on = bool(value)

    # ------------------------------------------------------------------ ground truth

    @property
    def rotation_deg(self) -> float:
        """The needle base's roll angle [deg], the rotation stage's encoder (``sensors["rotation_deg"]``)."""
        return math.degrees(self.data.qpos[self._rot_qadr])

    @property
    def geometry(self):
        """Where things are (:class:`needlesim.scene.SceneGeometry`, the scene's world frame)."""
        return self.scene.geometry

    @property
    def timestep_s(self) -> float:
        """The physics time step (one :meth:`step`, one sensor sample) [s]."""
        return self._dt

    @property
    def time_s(self) -> float:
        """Simulated time [s]."""
        return float(self.data.time)

    @property
    def depth_mm(self) -> float:
        """Insertion depth [mm]: tip z minus the tissue surface (conventions)."""
        return float((self._z0_tip + self._qpos[self._ztq] - self._surface) / MM)

    def _clamp_z(self, z) -> float:
        return 0.0 if self.scene.geometry.kind == "template" else 0.5 * (z[0] + z[1])

    def polyline_m(self) -> np.ndarray:
        """World positions of the needle's vertices [m], (N+1, 3), base to tip (world frame of
        :mod:`needlesim.scene`; for slice imaging)."""
        return np.stack(self._vertices(), axis=1)

    def shape_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """The needle's shape: ``z_mm`` from the clamp (template face or base clamp tip; vertices
        behind it have z < 0) and the steering-plane deflection ``u_mm`` (y) of every vertex."""
        _, y, z = self._vertices()
        return (z - self._clamp_z(z)) / MM, y / MM

    @property
    def tip_position_mm(self) -> np.ndarray:
        """Tip (x, y, z) [mm], z from the clamp (conventions)."""
        x, y, z = self._vertices()
        return np.array([x[-1], y[-1], z[-1] - self._clamp_z(z)]) / MM

    @property
    def tip_mm(self) -> float:
        """Lateral tip deflection in the steering plane (y) [mm]."""
        return float(self._qpos[self._yq[-1]] / MM)

    @property
    def tip_x_mm(self) -> float:
        """Lateral tip deflection along the second lateral axis (x) [mm]."""
        return float(self._qpos[self._xq[-1]] / MM)

    @property
    def tip_heading(self) -> np.ndarray:
        """Unit tangent of the needle's last segment (x, y, z)."""
        p = self.polyline_m()
        t = p[-1] - p[-2]
        return t / np.linalg.norm(t)

    @property
    def bevel_direction(self) -> np.ndarray:
        """Unit vector, normal to the tip, toward which the bevel pushes (+y before any rotation)."""
        return np.array(self._bevel_xyz(*self._vertices()))

    def tip_path_mm(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The cut path (conventions): depth, x and y [mm] of the recorded points. Under
        ``tissue.path_rule = "tip_position"`` these are the tip's own positions; under
        ``"tip_heading"`` the path follows the tip's heading and the tip may sit off it (held by the
        springs), so the tip's trajectory is :attr:`tip_mm` against :attr:`depth_mm` instead."""
        n = self._path_n
        c = self._path_c[:n]
        return self._path_s[:n] / MM, c.real / MM, c.imag / MM

    @property
    def loads(self) -> dict[str, np.ndarray]:
        """True loads on the needle at the current state [N], from the springs of the last step:
        per vertex lateral (x, y) arrays ``tissue_N``, ``template_N``, ``guide_N`` and ``clamp_N``
        of shape (N+1, 2), and the bevel force ``tip_N`` (x, y, z) on the tip vertex."""
        x, y, _ = self._vertices()
        lateral = np.stack((x, y), axis=1)
        tissue = self._tissue_force + self._k_tissue * (self._tissue_u - (x + 1j * y))
        guide = np.zeros_like(lateral)
        k_guide = np.zeros(self._n + 1)
        if self._guide.active:
            i, (w0, w1) = self._guide_index, self._guide_weight
            guide[i] = GUIDE_CONTACT_N_M * w0 * (np.array(self._guide_anchor[0]) - lateral[i])
            guide[i + 1] = GUIDE_CONTACT_N_M * w1 * (np.array(self._guide_anchor[1]) - lateral[i + 1])
            k_guide[i:i + 2] = GUIDE_CONTACT_N_M * np.array(self._guide_weight)
        k_template = self._k_total - self._k_tissue - self._clamp_k - k_guide
        return {
            "tissue_N": np.stack((tissue.real, tissue.imag), axis=1),
            "template_N": -k_template[:, None] * lateral,
            "guide_N": guide,
            "clamp_N": -self._clamp_k[:, None] * lateral,
            "tip_N": self._tip_force.copy(),
        }

    @property
    def sensors(self) -> dict:
        """Latest sensor readings, before noise.

        ``base_force_N`` (x, y, z): the needle's force on the base clamp, equal in equilibrium to the
        resultant of the loads on the needle (conventions); ``base_moment_Nm``: its vector moment
        about the clamp tip (right-handed; z is the torque about the needle axis); ``base_Mb_Nm``
        (x, y): the conventions' clamp moment ``M_b = sum P z`` per lateral axis;
        ``guide_force_N`` (x, y): the force the guide applies to the needle;
        ``guide_position_mm`` (x, y); ``carriage_mm``: stage travel; ``rotation_deg``: needle base
        angle.
        """
        d = self.data
        fx, fy, mx, my = self.clamp_resultants()
        servo = -ROTATION_SERVO_KP_NM_RAD * (d.qpos[self._rot_qadr] - self._rotation_cmd)
        damper = -self.model.dof_damping[self._rot_dof] * d.qvel[self._rot_dof]
        torque = d.qfrc_passive[self._rot_dof] - servo - damper
        return {
            "base_force_N": np.array([fx, fy, d.qfrc_constraint[self.scene.carriage_dof]]),
            "base_moment_Nm": np.array([-my, mx, torque]),
            "base_Mb_Nm": np.array([mx, my]),
            "guide_force_N": np.array([self._fx, self._fy]),
            "guide_position_mm": np.array([self._guide.x_m, self._guide.y_m]) / MM,
            "carriage_mm": self._stage / MM,
            "rotation_deg": math.degrees(d.qpos[self._rot_qadr]),
        }

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised since the last reset, by name (empty when none)."""
        counts = self._warning_counts() - self._warnings0
        return {mujoco.mjtWarning(i).name: int(c) for i, c in enumerate(counts) if c}


def _heading(x, y, z) -> complex:
    """The tip's heading, the lateral slope ``(dx/dz, dy/dz)`` of the last edge, as ``x + iy``."""
    tz = float(z[-1] - z[-2])
    return complex(float(x[-1] - x[-2]) / tz, float(y[-1] - y[-2]) / tz)


def _pair(name: str, value: np.ndarray) -> np.ndarray:
    if value.shape != (2,):
        raise ValueError(f"{name} must be a scalar or (x, y), got shape {value.shape}")
    return value.astype(float)
