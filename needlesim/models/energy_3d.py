"""The energy model of :mod:`needlesim.models.energy` in both lateral axes (steering in 3D).

Setup, tissue physics, path rules, bevel ramp and units are those of the planar model and of
:mod:`needlesim.conventions`; what changes is that the loads and deflections are vectors in the
lateral plane ``(x, y)``: the guide force ``F_l = (F_lx, F_ly)`` at ``z = c2``, the bevel force of
magnitude ``F_t(d) = F_t min(1, max(0, d - d_pre) / b)`` along the bevel direction
``n(phi) = (-sin phi, cos phi)`` of the roll angle ``phi`` (conventions, "Signs":
:func:`~needlesim.conventions.bevel_direction`; ``phi`` is any angle, not a sign: 0 and 180
degrees are the planar bevel signs +1 and -1), and the deflection ``u(z) = (u_x(z), u_y(z))``.

Small-deflection decoupling. The potential (6.1)-(6.7) of the needle in both axes is::

    Pi(u) = EI/2 int_0^l |u''|^2 dz + sum_layers K/2 int_layer |u - u_t|^2 dz
            - F_l . u(c2) - F_t(d) n(phi) . u(l)

* bending: the section is round, so the bending stiffness is the same ``EI`` about every lateral
  axis, and to first order in the slope the curvature vector is ``u''``:
  ``|u''|^2 = u_x''^2 + u_y''^2``;
* tissue: the springs are isotropic (eq. 6.3 with one ``K`` per layer whatever the direction of
  the needle's lateral displacement from the cut path ``u_t = (u_tx, u_ty)``), so
  ``|u - u_t|^2 = (u_x - u_tx)^2 + (u_y - u_ty)^2``;
* loads: linear in ``u``, a dot product, one term per axis.

Hence ``Pi(u) = Pi_x(u_x) + Pi_y(u_y)``, each ``Pi_a`` the planar potential with the guide force
``F_la`` and the signed tip force ``F_t n_a(phi)``; ``dPi/dg = 0`` splits into one system (6.14)
per axis, with the same matrix ``Phi`` (it depends on the geometry and the tissue only). The cut path splits too,
for the energy model's own definition of each rule (:mod:`needlesim.models.energy`, "Newest
segment"): under ``tip_position`` a path point is the tip's position, per axis ``u_a(l)``; under
``tip_heading`` the tissue is cut along the tip's heading, whose lateral slope with respect to the
depth is ``(u_x'(l), u_y'(l))``, and each axis's new point is (trapezoidal rule)
``u_ta(d) = u_ta(s_prev) + (d - s_prev) (u_a'(l)_prev + u_a'(l)) / 2``: exactly the planar rule on
that axis (the
MuJoCo testbed's heading is the same slope vector, ``(dx/dz, dy/dz)`` of the last edge). The model
is therefore two planar models (:class:`~needlesim.models.energy.InsertionModel`), one per axis,
stepped together with the components of the loads. Torsion does not enter ``Pi`` at this order (a straight
round rod does not couple bending and twist), so the roll angle is an input: the tip's angle,
which the needle's torsion carries from the base. On the testbed (tests/test_energy_3d.py) the
tip follows the base within 0.04 degree while turning at 720 deg/s, and at rest its bevel is the
base's carried along the needle without twist. Neglected, as in the planar model, are terms of
second order in the slope: the difference between arc length and ``z``, the bevel force's axial
part, and the geometric rotation of that twist-free frame along a needle bent in both axes (on
the testbed 0.07 degree after a 90-degree roll at 40 mm and 40 mm more of insertion).

Checks (tests/test_energy_3d.py), for a 90-degree roll mid-insertion and a 2.5 N guide force at
45 degrees on the Table 6.1 scenario 1 bench, 80 mm deep, under both path rules: against the
finite-element beam of tests/fe_beam.py run once per axis with the load components, within
0.012 mm (1 mm steps, default modes); against the MuJoCo testbed (a geometrically exact rod in
both axes) fed the loads it applied, within 0.047 mm.

Idle axis. Until something pushes ``x`` (a guide force or a bevel force with a nonzero ``x``
component, or a reset from a cut path off ``x = 0``) the ``x`` axis is exactly zero: its path,
shape and tip are 0 whatever the depth. The model then steps only ``y`` and keeps ``x`` *idle*
(:attr:`InsertionModel3D.x_idle`), and builds the ``x`` model when it is first pushed, as the
planar model's zero state at the current depths (:meth:`InsertionModel.zeroed
<needlesim.models.energy.InsertionModel.zeroed>`: the numbers that stepping it with zero loads
gives). A steering-plane insertion therefore costs what the planar model costs and gives its
numbers bit for bit (tests/test_energy_3d.py).

Cost: the planar model's while ``x`` is idle; twice that once it is pushed (each axis solves its
own step; with ``reuse_geometry`` the two share the kept assembly, the axes' depths being the
same).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from needlesim import validation
from needlesim.conventions import EI_18G_NM2, bevel_direction
from needlesim.models.energy import InsertionModel


class TipPath3D(NamedTuple):
    """A path in fixed tissue coordinates: depths [mm] below the surface and the lateral positions
    ``x_mm``, ``y_mm`` there (the cut path, or the tip's trajectory)."""

    depth_mm: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray


def _pair(name: str, value) -> tuple[float, float]:
    """``value`` as two finite floats ``(x, y)``; ValueError naming ``name`` otherwise (a tuple of
    two finite floats, what the per-step callers pass, is taken as it is)."""
    if type(value) is tuple and len(value) == 2:
        x, y = value
        if type(x) is float and type(y) is float and math.isfinite(x) and math.isfinite(y):
            return value
    pair = validation.finite(name, value)
    if pair.shape != (2,):
        raise ValueError(f"{name} must be (x, y), got shape {pair.shape}")
    return float(pair[0]), float(pair[1])


def _tip_force_components(tip_force_N: float, roll_deg: float) -> tuple[float, float]:
    """The bevel force ``F_t n(phi)`` [N] as ``(x, y)`` signed tip forces of the two planar axes, for
    the magnitude ``tip_force_N >= 0`` and the roll angle ``roll_deg`` (conventions)."""
    magnitude = float(validation.nonnegative("tip_force_N", tip_force_N))
    bx, by = bevel_direction(float(validation.finite("roll_deg", roll_deg)))
    return magnitude * bx, magnitude * by


def _tip_forces(tip_force_N, roll_deg) -> tuple[float, float]:
    """The lateral bevel force ``(x, y)`` [N]: :func:`_tip_force_components` of the magnitude and the
    roll angle, or (``roll_deg`` None) ``tip_force_N`` itself, an ``(x, y)`` pair."""
    if roll_deg is None:
        return _pair("tip_force_N", tip_force_N)
    return _tip_force_components(tip_force_N, roll_deg)


def _bevel_sides(tip_forces: tuple[float, float], roll_deg, bevel_xy) -> tuple[float, float]:
    """The bevel direction ``n(phi)`` ``(x, y)``, the side (and share) of each axis's cutting offset:
    ``bevel_xy`` if given, else from the roll angle, or (``roll_deg`` None) the direction of the
    lateral bevel force (``(0, 1)`` for 0)."""
    if bevel_xy is not None:
        return _pair("bevel_xy", bevel_xy)
    if roll_deg is not None:
        return bevel_direction(float(roll_deg))
    norm = math.hypot(*tip_forces)
    return (tip_forces[0] / norm, tip_forces[1] / norm) if norm > 0 else (0.0, 1.0)


class InsertionModel3D:
    """Quasi-static insertion with the Chapter 6 model in both lateral axes (module docstring).

    Arguments as for :class:`~needlesim.models.energy.InsertionModel` (``tissue_mm`` ``c``,
    ``guide_mm`` ``c2``, ``layers``, ``EI_Nm2``, ``n_modes``, ``free_length_mm`` for the
    base-clamped bench, ``path_rule``, ``bevel_length_mm``, ``max_step_mm``, ``reuse_geometry``:
    the two axes share the kept assembly). The state is one planar model per lateral axis,
    :attr:`x` and :attr:`y`, stepped together by :meth:`step` (``x`` idle until pushed, module
    docstring); ``copy`` is cheap.
    """

    def __init__(self, tissue_mm: float, guide_mm: float, layers, EI_Nm2: float = EI_18G_NM2,
                 n_modes: int | None = None, *, free_length_mm: float | None = None,
                 path_rule: str = "tip_position", bevel_length_mm: float = 0.0,
                 max_step_mm: float | None = None, reuse_geometry: bool = False,
                 path_relaxation_mm: float | None = None, cutting_offset_mm: float = 0.0):
        self._y = InsertionModel(tissue_mm, guide_mm, layers, EI_Nm2, n_modes,
                                 free_length_mm=free_length_mm, path_rule=path_rule,
                                 bevel_length_mm=bevel_length_mm, max_step_mm=max_step_mm,
                                 reuse_geometry=reuse_geometry, path_relaxation_mm=path_relaxation_mm,
                                 cutting_offset_mm=cutting_offset_mm)
        self._cutting = float(cutting_offset_mm) != 0.0
        self._x: InsertionModel | None = None  # None: idle (module docstring)

    # state ---------------------------------------------------------------------------------
    def reset(self, pre_insertion_mm: float = 0.0, *, path_depth_mm=None, path_xy_mm=None) -> None:
        """Start a new insertion, as :meth:`InsertionModel.reset
        <needlesim.models.energy.InsertionModel.reset>`: pre-inserted straight to
        ``pre_insertion_mm``, or from a recorded cut path (``path_depth_mm`` from 0, the surface;
        ``path_xy_mm`` its ``(x, y)`` [mm] there, shape ``(len(path_depth_mm), 2)``). ``x`` is idle
        after a straight reset or a path with ``x`` all 0."""
        if path_xy_mm is None:
            path_x = path_y = None
        else:
            path = validation.finite("path_xy_mm", path_xy_mm)
            if path.ndim != 2 or path.shape[1] != 2:
                raise ValueError(f"path_xy_mm must have shape (n, 2), got {path.shape}")
            path_x, path_y = path[:, 0], path[:, 1]
        self._y.reset(pre_insertion_mm, path_depth_mm=path_depth_mm, path_tip_mm=path_y)
        self._x = None
        if path_x is not None and np.any(path_x != 0.0):
            self._x = self._y.copy()
            self._x.reset(pre_insertion_mm, path_depth_mm=path_depth_mm, path_tip_mm=path_x)

    def copy(self) -> InsertionModel3D:
        """An independent copy of the model and its state (cheap, as the planar copies)."""
        other = object.__new__(type(self))
        other.__dict__.update(self.__dict__)
        other._y = self._y.copy()
        other._x = None if self._x is None else self._x.copy()
        return other

    @property
    def x_idle(self) -> bool:
        """Whether ``x`` is idle: nothing has pushed it since the reset, it is exactly 0 (module
        docstring)."""
        return self._x is None

    @property
    def x(self) -> InsertionModel:
        """The planar model of the ``x`` axis (read it; step it only through :meth:`step`; while
        idle, a zero model at the current depths, made for the reading)."""
        return self._y.zeroed() if self._x is None else self._x

    @property
    def y(self) -> InsertionModel:
        """The planar model of the ``y`` axis, the steering plane (read it; step it only through
        :meth:`step`)."""
        return self._y

    def _pushed_x(self) -> InsertionModel:
        """The ``x`` model, built from the zero state if idle (module docstring)."""
        if self._x is None:
            self._x = self._y.zeroed()
        return self._x

    @property
    def depth_mm(self) -> float:
        """Current insertion depth [mm]."""
        return self._y.depth_mm

    @property
    def length_mm(self) -> float:
        """Current modelled beam length ``l = c + d`` [mm]."""
        return self._y.length_mm

    @property
    def path_rule(self) -> str:
        """The cut-path rule in use (:data:`~needlesim.models.energy.PATH_RULES`)."""
        return self._y.path_rule

    @property
    def n_modes(self) -> int:
        """Number of Rayleigh-Ritz modes per axis."""
        return self._y.n_modes

    @property
    def tip_mm(self) -> np.ndarray:
        """Current tip deflection ``(x, y)`` [mm]."""
        return np.array([0.0 if self._x is None else self._x.tip_mm, self._y.tip_mm])

    @property
    def tip_path(self) -> TipPath3D:
        """The cut path so far in both axes (:attr:`InsertionModel.tip_path
        <needlesim.models.energy.InsertionModel.tip_path>`)."""
        x, y = self.x.tip_path, self._y.tip_path
        return TipPath3D(y.depth_mm, x.tip_mm, y.tip_mm)

    @property
    def tip_trajectory(self) -> TipPath3D:
        """The tip ``(x, y)`` [mm] at every depth of :attr:`tip_path`."""
        x, y = self.x.tip_trajectory, self._y.tip_trajectory
        return TipPath3D(y.depth_mm, x.tip_mm, y.tip_mm)

    # one step ---------------------------------------------------------------------------------
    def step(self, depth_mm: float, lateral_force_N, tip_force_N, roll_deg: float | None = 0.0,
             bevel_xy=None) -> np.ndarray:
        """Advance to ``depth_mm`` (> current depth) with the guide force ``F_l = (F_lx, F_ly)`` [N],
        the full bevel force magnitude ``F_t >= 0`` [N] (the bevel ramp is applied per axis) and the
        roll angle ``phi = roll_deg`` [deg]: each axis steps its planar model with its component of
        the guide force and of ``F_t n(phi)`` (module docstring). ``roll_deg=None``: ``tip_force_N``
        is that lateral bevel force ``(x, y)`` [N] itself, the signed full components. ``bevel_xy``:
        the bevel's lateral direction ``(x, y)``, where each axis's share of the cutting offset
        (``cutting_offset_mm``) points (None: ``n(phi)``, or with ``roll_deg=None`` the bevel
        force's direction). Returns the tip ``(x, y)`` [mm]."""
        fx, fy = _pair("lateral_force_N", lateral_force_N)
        tx, ty = _tip_forces(tip_force_N, roll_deg)
        bx, by = _bevel_sides((tx, ty), roll_deg, bevel_xy)
        if self._x is None and fx == 0.0 and tx == 0.0 and not (self._cutting and bx != 0.0):
            return np.array([0.0, self._y.step(depth_mm, fy, ty, by)])
        # a bad depth stops the x step before it commits, so the axes never part
        return np.array([self._pushed_x().step(depth_mm, fx, tx, bx), self._y.step(depth_mm, fy, ty, by)])

    def guide_response(self, depth_mm: float, tip_force_N,
                       roll_deg: float | None = 0.0, bevel_xy=None) -> tuple[np.ndarray, float]:
        """The needle's deflection at the guide after the next step to ``depth_mm``, affine in the
        guide force: ``(offset_mm, compliance_mm_per_N)`` with ``u(c2) = offset + compliance F_l``
        (``offset`` an ``(x, y)`` array; one compliance, the axes' systems being the same), for the
        bevel force ``tip_force_N`` at ``roll_deg`` (or, ``roll_deg=None``, the lateral bevel force
        ``(x, y)`` [N], and ``bevel_xy``, as for :meth:`step`); nothing committed (as the planar
        :meth:`~needlesim.models.energy.InsertionModel.guide_response`)."""
        tx, ty = _tip_forces(tip_force_N, roll_deg)
        bx, by = _bevel_sides((tx, ty), roll_deg, bevel_xy)
        offset_y, compliance = self._y.guide_response(depth_mm, ty, by)
        if self._x is None and tx == 0.0 and not (self._cutting and bx != 0.0):
            return np.array([0.0, offset_y]), compliance   # the idle axis: no offset
        offset_x, _ = self._pushed_x().guide_response(depth_mm, tx, bx)
        return np.array([offset_x, offset_y]), compliance

    def base_resultants(self) -> tuple[np.ndarray, np.ndarray]:
        """``(F_b, M_b)``: the ``(x, y)`` resultant force [N] and clamp moment ``M_b = sum P z``
        [N m] per axis (conventions) of every load on the needle after the last :meth:`step`."""
        fy, my = self._y.base_resultants()
        fx, mx = (0.0, 0.0) if self._x is None else self._x.base_resultants()
        return np.array([fx, fy]), np.array([mx, my])

    # shape ---------------------------------------------------------------------------------
    def shape(self, z_mm) -> np.ndarray:
        """Needle deflection ``(u_x, u_y)`` [mm] at positions ``z_mm`` from the clamp, in
        ``[0, l]``; shape ``np.shape(z_mm) + (2,)``."""
        u_y = self._y.shape(z_mm)
        u_x = np.zeros_like(u_y) if self._x is None else self._x.shape(z_mm)
        return np.stack((u_x, u_y), axis=-1)

    def sampled_shape(self, spacing_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """``(z_mm, u_mm)`` sampled from the clamp to the tip at most ``spacing_mm`` apart;
        ``u_mm`` has shape ``(len(z_mm), 2)``."""
        z, u_y = self._y.sampled_shape(spacing_mm)
        u_x = np.zeros_like(u_y) if self._x is None else self._x.shape(z)
        return z, np.stack((u_x, u_y), axis=-1)
