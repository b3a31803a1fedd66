"""The MuJoCo testbed: a simulated insertion bench that runs a scenario and reports ground truth.

``Testbed(scenario)`` builds the scene of :mod:`needlesim.scene` and steps it. Axes, signs, depth and
units follow :mod:`needlesim.conventions`; the public API speaks mm, N, degrees and seconds.

Physics realised each step (all lateral springs are joint springs of the vertices' x and y slide
joints, whose stiffness ``m.jnt_stiffness`` and anchor ``m.qpos_spring`` are rewritten before every
step; under the ``discrete`` integrator joint stiffness enters the effective inertia, so the
springs are implicit and stable however stiff):

* Tissue, the spring bed of thesis Chapter 6 (eq. 6.3): a force ``K`` per unit length per unit
  lateral displacement ties the needle inside the tissue to the tip path, the lateral position of
  the tip recorded against depth in fixed tissue coordinates, in both lateral axes. Lumped per
  vertex: vertex ``i`` gets ``k_i = sum_layers K * |T_i & layer & [surface, tip]|`` where ``T_i`` is
  the vertex's tributary interval (between the midpoints to its neighbours), anchored at the path
  at the vertex's depth. The path is recorded every :data:`PATH_RESOLUTION_MM` of new depth; beyond
  the last recorded point it is the straight line to the current tip (the newest-segment rule of
  :mod:`needlesim.models.energy`), so the springs at the tip are unstretched as for tissue just cut.
  Any number of layers, each from its ``start_mm``.
* Bevel tip force ``F_t``: a force at the tip vertex, normal to the last edge, along the bevel
  direction, which is the last edge's DER material director ``d1 = u cos(theta) + (t x u) sin(theta)``
  (``t, u``: the edge's parallel-transported reference frame in ``mjData.plastic``, ``theta``: its
  twist angle), which is ``+y`` at the start. It follows the tip's actual orientation when the
  needle is rotated; it acts while the tip is in the tissue (depth > 0).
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
  needle. Modes: ``"force"`` (a PID in
  velocity form moves the stage to track the force set-point, admittance control),
  ``"displacement"`` (holds a commanded displacement) and ``"off"`` (retracted, no contact).

The implicit springs act at the end-of-step positions, so the spring geometry (tributaries, path
depths, template zone) is evaluated at the vertices' z predicted one step ahead; anchors at the
start-of-step depth would lag the sliding needle and act as a numerical drag ``K h v`` (an O(h)
bias of the tip path that this removes). Inertia and damping do not bias the quasi-static answer:
the insertion (5 mm/s) is slow against the needle's lowest mode (about 37 Hz in air), the rod's
Rayleigh damping is 0.01 s, and inserting at 1 mm/s instead of 5 moved the tip by 0.013 mm; the
convergence tests (time step, segment count, mass scaling) bound what remains, see
tests/test_testbed.py. Gravity is off (the Chapter 6 model has none). A diverging step raises
:class:`SimulationDivergedError` naming the step and time.

Hooks for the ultrasound and sensor layers: :meth:`Testbed.polyline_m` (vertex positions),
:attr:`Testbed.sensors` (true resultants, before noise), :attr:`Testbed.loads`,
:attr:`Testbed.rng` (seeded by :meth:`Testbed.reset`) and :attr:`Testbed.guide_force_feedback`
(lets the PID use a noisy, filtered reading).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from needlesim import validation
from needlesim.conventions import MM
from needlesim.scenario import Scenario
from needlesim.scene import (
    DEFAULT_SEGMENTS,
    DEFAULT_TIMESTEP_S,
    GUIDE_CONTACT_N_M,
    GUIDE_MAX_DISPLACEMENT_MM,
    GUIDE_MAX_FORCE_N,
    GUIDE_MAX_SPEED_MM_S,
    INSERTION_SERVO_KP_N_M,
    ROTATION_SERVO_KP_NM_RAD,
    Scene,
    build_scene,
)

TEMPLATE_STIFFNESS_N_M = 1e8
"""Lateral stiffness holding each needle vertex inside the template (1 N moves it 10 nm; the cost of
MuJoCo's Newton step grows with the stiffness contrast, and 1e10 changed no result by 1 um)."""

CLAMP_STIFFNESS_N_M = 1e8
"""Lateral stiffness holding each of the two clamped vertices (as the template's)."""

PATH_RESOLUTION_MM = 0.05
"""New depth between two recorded points of the tip path."""

DIVERGENCE_LIMIT_MM = 50.0
"""A lateral vertex displacement beyond this is treated as divergence."""

DEFAULT_GUIDE_GAINS = (2e-5, 3e-3, 0.0)
"""Default guide force PID gains (kp [m/N], ki [m/(N s)], kd [m s/N]) acting on the stage position.
The loop sees the needle's lateral stiffness at the guide in series with the contact spring, at most
:data:`~needlesim.scene.GUIDE_CONTACT_N_M`, so these gains are stable for time steps up to about
15 ms; the force settles within about 0.2 s."""

GUIDE_MODES = ("force", "displacement", "off")


class SimulationDivergedError(RuntimeError):
    """The simulation produced non-finite or runaway values; the message names the step and time."""


@dataclass
class RunRecord:
    """What :meth:`Testbed.run` recorded, one entry per physics step (mm, N, s, degrees)."""

    time_s: list = field(default_factory=list)
    depth_mm: list = field(default_factory=list)
    tip_x_mm: list = field(default_factory=list)
    tip_y_mm: list = field(default_factory=list)
    guide_force_N: list = field(default_factory=list)   # y component (steering plane)
    guide_setpoint_N: list = field(default_factory=list)
    rotation_deg: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """The record as numpy arrays."""
        return {key: np.asarray(value, dtype=float) for key, value in self.__dict__.items()}


class Testbed:
    """The simulated bench for one scenario (module docstring).

    ``scenario``: from :func:`needlesim.load_scenario`. ``n_segments``, ``timestep_s``,
    ``mass_scale``: discretisation knobs (see :func:`needlesim.scene.build_scene`).
    ``guide_gains``: the force PID, see :data:`DEFAULT_GUIDE_GAINS`.
    ``rotation_speed_deg_s``: speed of the rotation servo's command; None: 180 degrees over
    ``steering.rotation_ramp_mm`` of insertion, or 720 deg/s when that ramp is 0.
    """

    def __init__(self, scenario: Scenario, *, n_segments: int = DEFAULT_SEGMENTS,
                 timestep_s: float = DEFAULT_TIMESTEP_S, mass_scale: float = 1.0,
                 guide_gains: tuple[float, float, float] = DEFAULT_GUIDE_GAINS,
                 rotation_speed_deg_s: float | None = None):
        self.scenario = scenario
        self.scene: Scene = build_scene(scenario, n_segments, timestep_s, mass_scale)
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        gains = validation.nonnegative("guide_gains", guide_gains)
        if gains.shape != (3,):
            raise ValueError(f"guide_gains must be (kp, ki, kd), got {guide_gains!r}")
        self.guide_gains = tuple(float(g) for g in gains)
        speed = scenario.insertion.speed_mm_s
        if rotation_speed_deg_s is None:
            ramp = scenario.steering.rotation_ramp_mm
            rotation_speed_deg_s = 180.0 * speed / ramp if ramp > 0 else 720.0
        self.rotation_speed_deg_s = float(validation.positive("rotation_speed_deg_s", rotation_speed_deg_s))
        self.insertion_speed_mm_s = speed
        self.guide_force_feedback: Callable[[Testbed], np.ndarray] | None = None
        """Optional hook: returns the (x, y) guide force [N] the PID uses (e.g. a filtered, noisy
        reading); None: the true guide force."""
        self._prepare_indices()
        self.reset()

    # ------------------------------------------------------------------ setup and state

    def _prepare_indices(self) -> None:
        s, m = self.scene, self.model
        g = s.geometry
        self._xq, self._yq, self._zq = (s.vertex_qadr[:, k].copy() for k in range(3))
        self._xj, self._yj = s.vertex_jnt[:, 0].copy(), s.vertex_jnt[:, 1].copy()
        self._zv = m.jnt_dofadr[s.vertex_jnt[:, 2]].copy()
        self._z0 = s.vertex_z0
        self._n = g.n_segments
        self._tip_body = int(s.vertex_body[-1])
        self._clamp_k = np.zeros(self._n + 1)
        self._clamp_k[:2] = CLAMP_STIFFNESS_N_M
        self._layer_lo = g.surface_z_m + g.layer_start_m
        self._layer_hi = np.append(self._layer_lo[1:], np.inf)
        self._layer_K = g.layer_K_Pa
        self._plastic_tip = int(m.flex_plasticadr[0]) + 6 * (self._n - 1)
        self._twist_tip = int(s.twist_qadr[-1])
        self._rot_qadr = int(s.twist_qadr[0])
        self._rot_dof = int(m.jnt_dofadr[s.rotation_jnt])
        self._has_guide = s.guide_mocap >= 0
        self._badqacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
        self._lo = np.empty(self._n + 1)
        self._hi = np.empty(self._n + 1)
        m.jnt_stiffness[s.vertex_jnt[0, 2]] = INSERTION_SERVO_KP_N_M
        m.jnt_stiffness[s.rotation_jnt] = ROTATION_SERVO_KP_NM_RAD

    def reset(self, seed: int | None = None) -> None:
        """Back to the start: straight needle at the pre-insertion depth, guide centred (force mode,
        0 N), no rotation, bevel force on.

        ``seed`` seeds :attr:`rng`, the generator the sensor-noise layer should draw from (the physics
        itself is deterministic).
        """
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.rng = np.random.default_rng(seed)
        self._step_count = 0
        g = self.scene.geometry
        self._path_s, self._path_x, self._path_y = np.zeros(1024), np.zeros(1024), np.zeros(1024)
        pre = self.scenario.insertion.pre_insertion_mm * MM
        self._path_s[1] = pre
        self._path_n = 2 if pre > 0 else 1
        self._depth_target = g.tip_z0_m - g.surface_z_m
        self._stage = 0.0
        self._rotation_target = 0.0
        self._rotation_cmd = 0.0
        self._tip_force_on = True
        self._guide_mode = "force" if self._has_guide else "off"
        self._guide_setpoint = np.zeros(2)
        self._guide_displacement = np.zeros(2)
        self._guide_pos = np.zeros(2)
        self._guide_force = np.zeros(2)
        self._guide_index = 0
        self._guide_weight = (0.0, 0.0)
        self._guide_anchor = np.zeros((2, 2))
        self._pid_e1 = np.zeros(2)
        self._pid_e2 = np.zeros(2)
        self._warnings0 = self._warning_counts()
        mujoco.mj_forward(m, d)
        x, y, z = self._vertices()
        self._update_springs(x, y, z)
        self._measure_guide(x, y)

    def _warning_counts(self) -> np.ndarray:
        return np.array([w.number for w in self.data.warning])

    # ------------------------------------------------------------------ the step

    def _vertices(self):
        q = self.data.qpos
        return q[self._xq], q[self._yq], self._z0 + q[self._zq]

    def _update_springs(self, x, y, z) -> None:
        """Set every vertex's lateral spring (tissue + template + guide contact + clamp) and the tip
        force for the coming step.

        The implicit springs act at the end-of-step positions, so their geometry (tributaries,
        depths, template zone) is that of the vertices' z predicted one step ahead: anchors taken
        at the start-of-step depth would lag the sliding needle by ``v h`` and act as a drag
        ``K h v`` (an O(h) bias of the tip path).
        """
        m, g = self.model, self.scene.geometry
        z = z + m.opt.timestep * self.data.qvel[self._zv]
        lo, hi = self._lo, self._hi
        np.add(z[1:], z[:-1], out=hi[:-1])
        hi[:-1] *= 0.5
        hi[-1] = z[-1]
        lo[1:] = hi[:-1]
        lo[0] = z[0]
        z_tip = z[-1]
        surface = g.surface_z_m
        depth = z_tip - surface
        # tissue: each tributary's overlap with each layer, up to the tip (eq. 6.3, lumped)
        top = np.minimum(hi, z_tip)
        k_tissue = np.zeros(self._n + 1)
        for start, end, K in zip(self._layer_lo, self._layer_hi, self._layer_K):
            k_tissue += K * np.maximum(np.minimum(top, end) - np.maximum(lo, start), 0.0)
        k_total = k_tissue + self._clamp_k
        if g.template_z_m is not None:
            k_total += self._template_stiffness(z)
        # anchors: the tip path at each vertex's depth, the newest segment ending at the current tip
        n = self._path_n
        s_path, x_path, y_path = self._path_s[:n], self._path_x[:n], self._path_y[:n]
        if depth > s_path[-1]:
            s_path, x_path, y_path = np.append(s_path, depth), np.append(x_path, x[-1]), np.append(y_path, y[-1])
        s_vertex = z - surface
        ax = k_tissue * np.interp(s_vertex, s_path, x_path)
        ay = k_tissue * np.interp(s_vertex, s_path, y_path)
        # guide contact: a spring on the needle point at z = c2, shared by the two vertices around it
        # with their interpolation weights; each vertex is anchored at the guide plus its offset from
        # that point, so the pair carries the point force k (g - u(c2)) and no moment
        if self._has_guide and self._guide_mode != "off":
            i = int(np.searchsorted(z, g.guide_z_m)) - 1
            if 0 <= i < self._n:
                w = (g.guide_z_m - z[i]) / (z[i + 1] - z[i])
                weights = (1.0 - w, w)
                px, py = (1.0 - w) * x[i] + w * x[i + 1], (1.0 - w) * y[i] + w * y[i + 1]
                gx, gy = self._guide_pos
                anchors = ((gx + x[i] - px, gy + y[i] - py), (gx + x[i + 1] - px, gy + y[i + 1] - py))
                for j, wj, (anchor_x, anchor_y) in zip((i, i + 1), weights, anchors):
                    k = GUIDE_CONTACT_N_M * wj
                    k_total[j] += k
                    ax[j] += k * anchor_x
                    ay[j] += k * anchor_y
                self._guide_index, self._guide_weight, self._guide_anchor = i, weights, np.array(anchors)
            else:
                self._guide_weight = (0.0, 0.0)
        m.jnt_stiffness[self._xj] = k_total
        m.jnt_stiffness[self._yj] = k_total
        held = k_total > 0
        m.qpos_spring[self._xq] = np.divide(ax, k_total, out=np.zeros_like(ax), where=held)
        m.qpos_spring[self._yq] = np.divide(ay, k_total, out=np.zeros_like(ay), where=held)
        self._k_tissue, self._k_total, self._s_vertex = k_tissue, k_total, s_vertex
        self._path_now = (s_path, x_path, y_path)
        # bevel tip force, normal to the last edge along the tip's material director
        if self._tip_force_on and depth > 0 and g.tip_force_N > 0:
            self._tip_force = g.tip_force_N * self._bevel_direction(x, y, z)
        else:
            self._tip_force = np.zeros(3)
        self.data.xfrc_applied[self._tip_body, :3] = self._tip_force

    def _template_stiffness(self, z) -> np.ndarray:
        """Lateral stiffness of the template on each vertex [N/m] (module docstring).

        Vertices from the back face to half a segment beyond the tissue-side face are held; the
        next vertex, at ``zeta`` in (h/2, 3h/2) from the face, gets ``EI/h^3 (h / (zeta - h/2) - 1)``,
        which puts the rod's effective clamp on the face whatever the phase of the vertex grid:
        with vertex ``j`` held and ``j+1`` on that spring, the turning angle at ``j`` is
        ``M h / (EI + k h^3)``, equal to the continuous beam's ``M (zeta - h/2) / EI`` clamped at
        the face; the spring vanishes at ``zeta = 3h/2`` and is unbounded at ``h/2``.
        """
        g = self.scene.geometry
        back, face = g.template_z_m
        h = g.segment_m
        zeta = z - face
        k = np.zeros_like(z)
        k[(z >= back) & (zeta <= 0.5 * h)] = TEMPLATE_STIFFNESS_N_M
        partial = (zeta > 0.5 * h) & (zeta < 1.5 * h)
        if np.any(partial):
            spring = g.EI_Nm2 / h**3 * (h / (zeta[partial] - 0.5 * h) - 1.0)
            k[partial] = np.minimum(spring, TEMPLATE_STIFFNESS_N_M)
        return k

    def _bevel_direction(self, x, y, z) -> np.ndarray:
        tx, ty, tz = x[-1] - x[-2], y[-1] - y[-2], z[-1] - z[-2]
        norm = math.sqrt(tx * tx + ty * ty + tz * tz)
        tx, ty, tz = tx / norm, ty / norm, tz / norm
        a, b, c, ux, uy, uz = self.data.plastic[self._plastic_tip:self._plastic_tip + 6]
        if ux == uy == uz == 0.0:  # before the first step the frame is the straight rod's
            a, b, c, ux, uy, uz = 0.0, 0.0, 1.0, 0.0, 1.0, 0.0
        theta = self.data.qpos[self._twist_tip]
        cos, sin = math.cos(theta), math.sin(theta)
        # d1 = u cos(theta) + (t x u) sin(theta), then made normal to the current tangent
        dx = ux * cos + (b * uz - c * uy) * sin
        dy = uy * cos + (c * ux - a * uz) * sin
        dz = uz * cos + (a * uy - b * ux) * sin
        along = dx * tx + dy * ty + dz * tz
        dx, dy, dz = dx - along * tx, dy - along * ty, dz - along * tz
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        return np.array([dx / norm, dy / norm, dz / norm])

    def _controls(self) -> None:
        """Advance the stage, rotation and guide commands by one time step (the insertion and
        rotation servos are joint springs with moving set-points, see :mod:`needlesim.scene`)."""
        m = self.model
        dt = m.opt.timestep
        # insertion stage: at the insertion speed until the tip reaches the depth target
        error = 0.5 * (self._depth_target - self.depth_mm * MM)  # half the gap per step: no hunting
        move = self.insertion_speed_mm_s * MM * dt
        self._stage += min(max(error, -move), move)
        m.qpos_spring[self._zq[0]] = self._stage
        # rotation: toward the target angle at the rotation speed
        turn = math.radians(self.rotation_speed_deg_s) * dt
        self._rotation_cmd += min(max(self._rotation_target - self._rotation_cmd, -turn), turn)
        m.qpos_spring[self._rot_qadr] = self._rotation_cmd
        if not self._has_guide or self._guide_mode == "off":
            return
        measured = self._guide_force
        if self._guide_mode == "force":
            if self.guide_force_feedback is not None:
                measured = np.asarray(self.guide_force_feedback(self), dtype=float)
            kp, ki, kd = self.guide_gains
            e = self._guide_setpoint - measured
            delta = kp * (e - self._pid_e1) + ki * e * dt + kd * (e - 2 * self._pid_e1 + self._pid_e2) / dt
            self._pid_e2, self._pid_e1 = self._pid_e1, e
        else:
            delta = self._guide_displacement - self._guide_pos
            # the force limit: the stage stops rather than push harder
            delta = np.where((np.abs(measured) >= GUIDE_MAX_FORCE_N) & (delta * measured > 0), 0.0, delta)
        step = GUIDE_MAX_SPEED_MM_S * MM * dt
        travel = GUIDE_MAX_DISPLACEMENT_MM * MM
        self._guide_pos = np.clip(self._guide_pos + np.clip(delta, -step, step), -travel, travel)
        self.data.mocap_pos[self.scene.guide_mocap, :2] = self._guide_pos

    def _measure_guide(self, x, y) -> None:
        """The guide's contact force on the needle after the step (its force sensor)."""
        if not self._has_guide or self._guide_mode == "off":
            self._guide_force = np.zeros(2)
            return
        i, (w0, w1) = self._guide_index, self._guide_weight
        if w0 == w1 == 0.0:
            self._guide_force = np.zeros(2)
            return
        needle = np.array([w0 * x[i] + w1 * x[i + 1], w0 * y[i] + w1 * y[i + 1]])
        self._guide_force = GUIDE_CONTACT_N_M * (self._guide_pos - needle)

    def _record_path(self, x, y, z) -> None:
        depth = z[-1] - self.scene.geometry.surface_z_m
        n = self._path_n
        if depth >= self._path_s[n - 1] + PATH_RESOLUTION_MM * MM:
            if n == self._path_s.size:
                self._path_s, self._path_x, self._path_y = (np.concatenate((a, np.zeros(a.size)))
                                                            for a in (self._path_s, self._path_x, self._path_y))
            self._path_s[n], self._path_x[n], self._path_y[n] = depth, x[-1], y[-1]
            self._path_n = n + 1

    def _check(self, x, y, z) -> None:
        d = self.data
        worst = max(np.max(np.abs(x)), np.max(np.abs(y)))
        if d.warning[self._badqacc].number > self._warnings0[self._badqacc]:
            reason = "MuJoCo reported bad accelerations and reset the state"
        elif not (math.isfinite(worst) and math.isfinite(z[-1]) and math.isfinite(d.qpos[self._twist_tip])):
            reason = "non-finite positions"
        elif worst > DIVERGENCE_LIMIT_MM * MM:
            reason = f"a needle vertex is {worst / MM:.1f} mm off the axis (limit {DIVERGENCE_LIMIT_MM} mm)"
        else:
            return
        raise SimulationDivergedError(f"simulation diverged at step {self._step_count} (t = {d.time:.4f} s): {reason}")

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps (each ``timestep_s``)."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n must be an integer >= 1, got {n!r}")
        m, d = self.model, self.data
        x, y, z = self._vertices()
        for _ in range(int(n)):
            self._controls()
            self._update_springs(x, y, z)
            mujoco.mj_step(m, d)
            self._step_count += 1
            x, y, z = self._vertices()
            self._check(x, y, z)
            self._record_path(x, y, z)
            self._measure_guide(x, y)

    def run(self, until_depth_mm: float | None = None) -> RunRecord:
        """Insert at the scenario speed with the scenario's own steering (lateral guide force
        segments, 180-degree rotations) until ``until_depth_mm`` (None: the scenario's final
        depth); returns what was recorded at each step."""
        final = self.scenario.insertion.depth_mm if until_depth_mm is None else \
            float(validation.positive("until_depth_mm", until_depth_mm))
        steering = self.scenario.steering
        segments = [(seg.start_mm, seg.end_mm, seg.force_N) for seg in steering.lateral]
        rotations = sorted(steering.rotations_mm)
        done = sum(1 for r in rotations if r <= self.depth_mm)
        self.set_depth_command(final)
        record = RunRecord()
        dt = self.model.opt.timestep
        limit = self._step_count + int(10 * (abs(final - self.depth_mm) + 1) / (self.insertion_speed_mm_s * dt))
        yq = self._yq[-1]
        xq = self._xq[-1]
        q = self.data.qpos
        while self.depth_mm < final - 1e-9:
            depth = self.depth_mm
            if self._has_guide and segments:
                self.set_guide_force(sum(f for lo, hi, f in segments if lo <= depth < hi))
            while done < len(rotations) and depth >= rotations[done]:
                self.rotate(180.0)
                done += 1
            self.step()
            record.time_s.append(self.data.time)
            record.depth_mm.append(self.depth_mm)
            record.tip_x_mm.append(q[xq] / MM)
            record.tip_y_mm.append(q[yq] / MM)
            record.guide_force_N.append(self._guide_force[1])
            record.guide_setpoint_N.append(self._guide_setpoint[1])
            record.rotation_deg.append(math.degrees(q[self._rot_qadr]))
            if self._step_count > limit:
                raise SimulationDivergedError(
                    f"insertion stalled at step {self._step_count} (t = {self.data.time:.4f} s): "
                    f"depth {self.depth_mm:.2f} mm, target {final} mm")
        return record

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
        self._guide_setpoint = np.clip(force, -GUIDE_MAX_FORCE_N, GUIDE_MAX_FORCE_N)
        if self._guide_mode != "force":
            self._pid_e1 = self._pid_e2 = self._guide_setpoint - self._guide_force
        self._guide_mode = "force"

    def set_guide_displacement(self, displacement_mm) -> None:
        """Hold the guide at a lateral displacement [mm] from the axis: scalar (y) or (x, y)."""
        self._require_guide()
        value = validation.finite("displacement_mm", displacement_mm)
        value = np.array([0.0, float(value)]) if value.ndim == 0 else _pair("displacement_mm", value)
        validation.at_most("displacement_mm", np.abs(value), GUIDE_MAX_DISPLACEMENT_MM,
                           f"the guide travel {GUIDE_MAX_DISPLACEMENT_MM} mm in magnitude")
        self._guide_displacement = value * MM
        self._guide_mode = "displacement"

    def release_guide(self) -> None:
        """Retract the guide from the needle (no contact force)."""
        self._require_guide()
        self._guide_mode = "off"
        self._guide_force = np.zeros(2)

    def _require_guide(self) -> None:
        if not self._has_guide:
            raise ValueError("guide: the base_clamped setup has no actuated guide")

    def set_rotation_deg(self, angle_deg: float) -> None:
        """Turn the needle base to ``angle_deg`` about the needle axis (right-handed about +z; 180
        flips the bevel from +y to -y); the servo moves at :attr:`rotation_speed_deg_s`."""
        self._rotation_target = math.radians(float(validation.finite("angle_deg", angle_deg)))

    def rotate(self, delta_deg: float = 180.0) -> None:
        """Turn the needle base by ``delta_deg`` more (the thesis's axial rotations are 180)."""
        self._rotation_target += math.radians(float(validation.finite("delta_deg", delta_deg)))

    @property
    def tip_force_enabled(self) -> bool:
        """Whether the bevel force acts (default True)."""
        return self._tip_force_on

    @tip_force_enabled.setter
    def tip_force_enabled(self, value: bool) -> None:
        self._tip_force_on = bool(value)

    # ------------------------------------------------------------------ ground truth

    @property
    def time_s(self) -> float:
        """Simulated time [s]."""
        return float(self.data.time)

    @property
    def depth_mm(self) -> float:
        """Insertion depth [mm]: tip z minus the tissue surface (conventions)."""
        return float((self._z0[-1] + self.data.qpos[self._zq[-1]] - self.scene.geometry.surface_z_m) / MM)

    def _clamp_z(self, z) -> float:
        return 0.0 if self.scene.geometry.kind == "template" else 0.5 * (z[0] + z[1])

    def polyline_m(self) -> np.ndarray:
        """World positions of the needle's vertices [m], (N+1, 3), base to tip (world frame of
        :mod:`needlesim.scene`; for slice imaging)."""
        x, y, z = self._vertices()
        return np.stack((x, y, z), axis=1)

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
        return float(self.data.qpos[self._yq[-1]] / MM)

    @property
    def tip_heading(self) -> np.ndarray:
        """Unit tangent of the needle's last segment (x, y, z)."""
        p = self.polyline_m()
        t = p[-1] - p[-2]
        return t / np.linalg.norm(t)

    @property
    def bevel_direction(self) -> np.ndarray:
        """Unit vector, normal to the tip, toward which the bevel pushes (+y before any rotation)."""
        return self._bevel_direction(*self._vertices())

    def tip_path_mm(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The path the tip has cut: depth, x and y [mm] of the recorded points."""
        n = self._path_n
        return self._path_s[:n] / MM, self._path_x[:n] / MM, self._path_y[:n] / MM

    @property
    def loads(self) -> dict[str, np.ndarray]:
        """True loads on the needle at the current state [N], from the springs of the last step:
        per vertex lateral (x, y) arrays ``tissue_N``, ``template_N``, ``guide_N`` and ``clamp_N``
        of shape (N+1, 2), and the bevel force ``tip_N`` (x, y, z) on the tip vertex."""
        x, y, _ = self._vertices()
        lateral = np.stack((x, y), axis=1)
        s_path, x_path, y_path = self._path_now
        path = np.stack((np.interp(self._s_vertex, s_path, x_path), np.interp(self._s_vertex, s_path, y_path)), axis=1)
        guide = np.zeros_like(lateral)
        if self._has_guide and self._guide_mode != "off":
            i, (w0, w1) = self._guide_index, self._guide_weight
            guide[i] = GUIDE_CONTACT_N_M * w0 * (self._guide_anchor[0] - lateral[i])
            guide[i + 1] = GUIDE_CONTACT_N_M * w1 * (self._guide_anchor[1] - lateral[i + 1])
        k_guide = np.zeros(self._n + 1)
        if self._has_guide and self._guide_mode != "off":
            k_guide[self._guide_index:self._guide_index + 2] = GUIDE_CONTACT_N_M * np.array(self._guide_weight)
        k_template = self._k_total - self._k_tissue - self._clamp_k - k_guide
        return {
            "tissue_N": -self._k_tissue[:, None] * (lateral - path),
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
        x, y, z = self._vertices()
        reaction = self._clamp_k[:2, None] * np.stack((x[:2], y[:2]), axis=1)  # needle on clamp
        arm = z[:2] - 0.5 * (z[0] + z[1])
        bending = arm @ reaction
        servo = -ROTATION_SERVO_KP_NM_RAD * (d.qpos[self._rot_qadr] - self._rotation_cmd)
        damper = -self.model.dof_damping[self._rot_dof] * d.qvel[self._rot_dof]
        torque = d.qfrc_passive[self._rot_dof] - servo - damper
        return {
            "base_force_N": np.append(reaction.sum(axis=0), d.qfrc_constraint[self.scene.carriage_dof]),
            "base_moment_Nm": np.array([-bending[1], bending[0], torque]),
            "base_Mb_Nm": bending,
            "guide_force_N": self._guide_force.copy(),
            "guide_position_mm": self._guide_pos / MM,
            "carriage_mm": self._stage / MM,
            "rotation_deg": math.degrees(d.qpos[self._rot_qadr]),
        }

    @property
    def guide_mode(self) -> str:
        """``"force"``, ``"displacement"`` or ``"off"``."""
        return self._guide_mode

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised since the last reset, by name (empty when none)."""
        counts = self._warning_counts() - self._warnings0
        return {mujoco.mjtWarning(i).name: int(c) for i, c in enumerate(counts) if c}


def _pair(name: str, value: np.ndarray) -> np.ndarray:
    if value.shape != (2,):
        raise ValueError(f"{name} must be a scalar or (x, y), got shape {value.shape}")
    return value.astype(float)
