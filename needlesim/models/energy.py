"""Energy-based deflection model of a laterally actuated, axially rotated needle (thesis Ch. 6, 7).

Setup (template setup of :mod:`needlesim.conventions`): the needle is clamped at the fixed template
(``z = 0``); the actuated guide pushes it with the lateral point force ``F_l`` at ``z = c2``; the
tissue surface is at ``z = c``; at insertion depth ``d`` the modelled beam has length ``l = c + d``.
The tissue is a bed of linear springs of stiffness ``K`` [Pa] (one value per layer, each layer
starting at a depth below the surface) that ties the inserted needle to the cut path ``u_t(s)``,
recorded in fixed tissue coordinates (depth ``s`` below the surface). The bevel's cutting force
(signed: ``bevel_sign * |F_t|``) acts at the tip with the magnitude
``F_t(d) = F_t min(1, max(0, d - d_pre) / b)`` (``b = bevel_length_mm``; 0, the default and the
thesis's assumption, gives the full force from entry; ``d_pre = pre_insertion_mm``, the straight,
unloaded pre-insertion, after which the run's own cut builds the force up). The tissue physics,
both cut-path rules included, is that of :mod:`needlesim.conventions` ("Tissue physics"):

* ``path_rule="tip_position"`` (this module's default, thesis Chapter 6, eq. 6.3): ``u_t`` is the
  tip's path, the newest springs are tied to the line from the previous tip to the new tip;
* ``path_rule="tip_heading"`` (the scenarios' default): the tissue is cut along the tip's heading,
  ``du_t/ds = theta``; over a step from ``s_prev`` to ``d`` the heading turns from ``theta_prev``
  (the tip slope of the last configuration) to ``theta = u'(l)`` (the tip slope of the
  configuration being solved), and the path is integrated by the trapezoidal rule: the newest
  springs are tied to the chord ``u_t(s_prev) + (s - s_prev) (theta_prev + theta) / 2`` and the new
  path point is ``u_t(d) = u_t(s_prev) + (d - s_prev) (theta_prev + theta) / 2``; the tip may sit
  off the path;
* ``path_rule="tip_relaxation"`` (the scenarios' default, with ``path_relaxation_mm`` ``l_r`` and
  ``cutting_offset_mm`` ``delta``): the path relaxes toward the cutting point,
  ``dp/ds = theta + (u(l) + cut - p) / l_r`` (``cut = delta x bevel sign x bevel ramp``), with
  ``f = theta + (u(l) + cut) / l_r`` linear over the step and the equation integrated exactly
  (:func:`relaxation_weights`): ``u_t(d) = e^{-a} u_t(s_prev) + w_prev f_prev + w_new f``.

The engines pass the scenario's ``tissue.path_rule`` and ``needle.bevel_length_mm`` where the
model stands in for the bench; controllers, estimators and the lockstep models keep the thesis's
``tip_position`` with the full bevel force (the defaults here).

Potential, eq. (6.1) to (6.7), for any number of layers::

    Pi(u) = EI/2 int_0^l u''^2 dz + sum_layers K/2 int_layer (u - u_t)^2 dz - F_l u(c2) - F_t(d) u(l)

Rayleigh-Ritz, eq. (6.8) to (6.15): ``u(z) = sum_i g_i q_i(z)`` with the clamped-free beam modes
(6.9) on ``[0, l]`` normalised to ``q_i(l) = 1``. Setting ``dPi/dg = 0`` gives (6.14)::

    Phi g = F_l q(c2) + F_t(d) 1 + Omega,
    Phi_ij = EI int q_i'' q_j'' + sum K int q_i q_j,   Omega_j = sum K int u_t q_j.

Tip force identification, (6.16) to (6.18), and the inverse model, (7.3) to (7.5), border (6.14)
with the measured or desired tip deflection ``1^T g = u_tip`` and make one load unknown::

    [ Phi  -b ] [ g      ]   [ rhs   ]        b = f 1 (unknown F_t), rhs = F_l q(c2) + Omega
    [ 1^T   0 ] [ F_load ] = [ u_tip ],       b = q(c2) (unknown F_l), rhs = F_t f 1 + Omega

(``f = min(1, max(0, d - d_pre) / b)``: the identified ``F_t`` is the full force). One routine,
:func:`bordered_solve`, serves both; ``Phi`` and ``Omega`` there carry the newest segment of the
rule in use (below), so identification and the inverse model are consistent with :meth:`step`.

Implementation notes and deviations from the printed thesis:

* Modes. (6.9)/(6.10) are the standard clamped-free modes (``gamma_i`` is the reciprocal of the
  usual ``sigma_i = (cosh b + cos b) / (sinh b + sin b)``; ``kappa_i`` is the value at ``z = l``),
  but the printed ``beta_1 = 1.857`` is a typo: the first root of ``cos(b) cosh(b) = -1`` is
  1.8751. The roots are computed numerically (``cos b + 1/cosh b = 0``, one root in each
  ``[(i-1) pi, i pi]``). The modes are evaluated as
  ``phi(x) = A e^{-b(1-x)} + B e^{-b x} - cos(b x) + sigma sin(b x)`` with
  ``A = (1 - sigma) e^{b} / 2`` and ``B = (1 + sigma) / 2`` written without ``e^{b}``, which avoids
  the overflow and the ``sinh - cosh`` cancellation of the printed form for large ``b``. The
  modes are orthogonal in ``int q_i'' q_j''``, so the strain part of ``Phi`` is the diagonal
  ``EI b_i^4 / (l^3 phi_i(1)^2)`` (``int_0^1 phi_i^2 = 1``, ``phi_i(1) = +-2``).
* Thesis (6.13) writes ``gamma_j`` for the guide term, a name (6.10) already uses; it is
  ``F_l q_j(c2)`` as in (7.3).
* Quasi-static insertion (not spelled out in the thesis): the depth advances in steps; each step
  solves (6.14) at the new depth and appends a new point to the cut path, which is piecewise
  linear between its points. The path starts at the tissue surface with ``u_t = 0`` and may first
  be pre-inserted straight (``u_t = 0``, no load) to ``d_pre``; the bevel force then builds up
  over the first ``b`` of the run, ``F_t min(1, (d - d_pre) / b)``.
* Newest segment: the springs between the previous path point ``u_prev`` (at ``s_prev``) and the
  new depth are tied to ``(1 - t) u_prev + t u_new`` (``t`` the linear ramp from 0 to 1 along the
  segment), where the new point is affine in the mode weights,
  ``u_new = alpha u_prev + o + e^T g``: ``tip_position``: ``alpha = 0``, ``o = 0``, ``e = 1`` (the
  tip, ``u(l) = 1^T g``); ``tip_heading``: ``alpha = 1``, ``o = (d - s_prev) theta_prev / 2``,
  ``e = (d - s_prev) q'(1) / (2 l)`` (``u'(l) = sum g_i q_i'(1) / l``; the trapezoidal rule above,
  ``theta_prev = 0`` after a straight pre-insertion); ``tip_relaxation``: ``alpha = e^{-a}``,
  ``o = w_prev f_prev + w_new cut / l_r`` (the cut a fourth load column), ``e = w_new (q'(1) / l +
  1 / l_r)``; in the whole-insertion replay ``f_k`` follows from the path as ``theta_k`` does
  under ``tip_heading``: ``f_k = (u_k - alpha u_{k-1} - w_prev f_{k-1}) / w_new``. The system stays linear and implicit: the
  unknown part of ``Omega`` moves to the left,
  ``(Phi - w e^T) g = F_l q(c2) + F_t(d) 1 + Omega_known + (alpha u_prev + o) w`` with
  ``w_j = int K t q_j`` over the segment. The spring force acts on the needle only (the path is
  the tissue's anchor, it is not varied with ``g``), so the matrix is not symmetric. Under
  ``tip_position`` the springs at the tip are unstretched; under ``tip_heading`` they hold the tip
  where it leaves the chord of its heading. Under ``tip_position`` the stepping is first order in
  the step (halving 1 mm steps moves the final tip of an unsteered 140 mm insertion by 0.007 mm);
  under ``tip_heading`` the trapezoidal path makes it second order without loads that jump (the
  Table 6.1 scenario 1 tip at 140 mm moves by 3e-4 mm from 1 to 0.5 mm steps; the backward-Euler
  path ``u_t(d) = u_t(s_prev) + (d - s_prev) theta``, used before, moved it by 0.07 mm and was
  0.15 mm from its converged value at 1 mm). Each jump of a load (guide force switched on or off, an instant
  rotation) adds an O(step) error because the path ramps over the step in which the tip jumps
  (Table 6.1 scenario 3: 0.1 mm, halving with the step; tests/test_energy.py). On the
  base-clamped bench ``tip_position`` does not converge in the step (conventions; 1 -> 0.5 mm
  steps change a 120 mm insertion from the surface by 50 %), ``tip_heading`` does (0.2 %).
* Sub-steps (``max_step_mm``): the step is a discretisation of the cut, not of the loads, so a
  model may cap it: a step longer than ``max_step_mm`` is taken as equal sub-steps of at most that
  length with the step's loads held (a path point per sub-step; the bevel ramp evaluated at each
  sub-step's depth). The model engine's bench sets it (``model.max_step_mm`` of the scenario) so
  that its physics converges whatever step an experiment samples at; the thesis's models keep one
  step per call (None). The responses that do not commit (:meth:`InsertionModel.predict`,
  :meth:`~InsertionModel.guide_response`, the inverse model) stay exact over sub-steps because the
  state after them is affine in the held loads: they superpose three sub-stepped copies.
* Integrals: Gauss-Legendre (2 points, exact for cubics) on every piece of the path cut by the
  layer boundaries, where the integrand is smooth; a piece is further split so that none is longer
  than ``l / b_n`` at the depth where it enters the model (1 mm steps in the thesis geometries,
  with the default modes, are not split).
* Checks (tests/test_energy.py): against the independent finite-element beam of tests/fe_beam.py
  the Table 6.1 scenario 1, 3, 5 and 6 trajectories agree within 0.015 mm under ``tip_position``
  (8 modes) and 0.037 mm under ``tip_heading`` (10 modes, the tip slope converging more slowly in
  the modes: :data:`DEFAULT_N_MODES_HEADING`), base-clamped insertions within 0.008 and 0.034 mm
  (20 and 24 modes); the Section 6.5 sensitivity
  study is reproduced with c2 = c - c1 = 27 mm: F_l = -3.5 N from 10 mm reduces the final tip by
  90.6 % (thesis ~90 %), -1.5 N from 10 mm by 38.8 % (~40 %), and from 60 mm by -1.4 to -3.2 %
  (thesis: almost no reduction; here the tip even moves slightly further out).
* Speed: a whole insertion's systems are assembled in one vectorised pass
  (:class:`InsertionResponse`). The new path point is affine in the loads and in the earlier
  path, so with ``p_k = Phi_k^{-T} e_k`` the path point at step ``k`` is
  ``u_k = (p_k . q(c2) F_l + p_k . 1 f_k F_t + alpha u_{k-1} + o_k + sum_{m<k} h_km u_m) / (1 - h_kk)``
  with ``h_km = p_k^T W_k[:, m]`` (``W_k`` the path-to-Omega map, ``f_k`` the bevel ramp, ``o_k``
  the trapezoidal offset ``(s_k - s_{k-1}) theta_{k-1} / 2`` under ``tip_heading``, whose heading
  follows from the path, ``theta_k = 2 (u_k - u_{k-1}) / (s_k - s_{k-1}) - theta_{k-1}``): the
  coefficients do not depend on the loads, and replaying an insertion with new loads is a scalar
  recurrence. Under ``tip_position`` the tip is ``u_k``; under ``tip_heading`` it is a second
  affine function of the loads and the path up to ``u_k``, with ``r_k = Phi_k^{-T} 1`` in place of
  ``p_k`` (one more right-hand side per step and one more dot product per step in the replay).

Units: SI inside; the public API speaks mm, N, kPa and N m^2 (see :mod:`needlesim.conventions`).
"""

from __future__ import annotations

import bisect
import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.linalg import lapack
from scipy.optimize import brentq

from needlesim import validation
from needlesim.conventions import EI_18G_NM2, KPA, MM

DEFAULT_N_MODES = 8
"""Default number of modes: the final tip of the Table 6.1 test insertions moves by less than
0.05 mm when two modes are added (convergence study in tests/test_energy.py)."""

DEFAULT_N_MODES_BASE_CLAMPED = 20
"""Default for the base-clamped bench, where up to 140 of the 190 mm lie in tissue: the final tip
of a 140 mm insertion into 10 to 60 kPa moves by less than 0.01 mm when two modes are added, and
stays within 0.05 mm of a finite-element beam (tests/test_energy.py); 8 modes are 0.17 mm short."""

DEFAULT_N_MODES_HEADING = 10
DEFAULT_N_MODES_BASE_CLAMPED_HEADING = 24
"""Defaults under ``"tip_heading"`` (template, base-clamped bench). That rule couples the newest
springs to the tip slope, whose modal series converges more slowly (error ~ n^-2) than the tip
deflection's: against the finite-element beam of tests/fe_beam.py the Table 6.1 scenario 1, 3, 5
and 6 trajectories agree within 0.037 mm with 10 modes (0.058 mm with 8), and base-clamped
insertions into 10 to 60 kPa within 0.034 mm with 24 modes (0.048 mm with 20)."""

MAX_N_MODES = 100
"""Largest accepted number of modes."""

PATH_RULES = ("tip_position", "tip_heading", "tip_relaxation")
"""The cut-path rules of :mod:`needlesim.conventions` ("Tissue physics"); this module defaults to
the thesis's ``"tip_position"``."""


def relaxation_weights(advance_m: float, relaxation_m: float) -> tuple[float, float, float]:
    """``(alpha, w_prev, w_new)`` of one step of the ``"tip_relaxation"`` rule (conventions): the
    exact solution of ``dp/ds = f - p / l`` (``l = relaxation_m``) over the advance ``advance_m``
    with ``f`` linear in ``s`` from ``f_prev`` to ``f_new`` is ``p_new = alpha p_prev + w_prev f_prev
    + w_new f_new``, ``alpha = exp(-a)``, ``a = advance / l``, ``w_new = advance int_0^1 t
    e^{-a (1 - t)} dt`` and ``w_prev = l (1 - e^{-a}) - w_new``. As ``l`` grows this is the
    trapezoidal rule of ``"tip_heading"`` (``alpha -> 1``, ``w -> advance / 2``); as ``l -> 0``
    the path point becomes ``l f_new``, the tip position."""
    a = advance_m / relaxation_m
    alpha = math.exp(-a)
    ramp = (a - 1.0 + alpha) / (a * a) if a > 1e-4 else 0.5 - a / 6.0 + a * a / 24.0  # no cancellation
    w_new = advance_m * ramp
    return alpha, -relaxation_m * math.expm1(-a) - w_new, w_new


def default_n_modes(path_rule: str = "tip_position", base_clamped: bool = False) -> int:
    """The default number of modes for a path rule and bench (the ``DEFAULT_N_MODES*`` constants;
    ``"tip_relaxation"``, which couples the newest springs to the tip slope too, takes those of
    ``"tip_heading"``); the models use it wherever ``n_modes`` is None."""
    heading = validation.one_of("path_rule", path_rule, PATH_RULES) != "tip_position"
    if base_clamped:
        return DEFAULT_N_MODES_BASE_CLAMPED_HEADING if heading else DEFAULT_N_MODES_BASE_CLAMPED
    return DEFAULT_N_MODES_HEADING if heading else DEFAULT_N_MODES

_GAUSS_T, _GAUSS_W = np.polynomial.legendre.leggauss(2)
_GAUSS_T = 0.5 * (_GAUSS_T + 1.0)  # nodes on [0, 1]
_GAUSS_W = 0.5 * _GAUSS_W
_GAUSS_T_FLOATS, _GAUSS_W_FLOATS = _GAUSS_T.tolist(), _GAUSS_W.tolist()
_MAX_ROWS = 1 << 18  # Gauss points assembled at once (bounds memory for long insertions)
_GEOMETRY_ROWS = 1 << 17
"""Gauss points, summed over the kept steps, of the assembled systems an :class:`InsertionModel`
with ``reuse_geometry`` keeps (about 14 MB at 8 modes; a 140 mm insertion in 0.5 mm steps has
about 80 000)."""


# --------------------------------------------------------------------------------------- modes


class _Modes(NamedTuple):
    """The clamped-free modes (6.9), normalised ``q_i(1) = 1``, in the form :func:`_mode_values`
    evaluates: ``q(x) = grow E + shrink / E + amplitude cos(b x - phase)`` with
    ``E = exp(-b (1 - x))`` (one exponential, at most 1, for both hyperbolic parts)."""

    beta: np.ndarray       # roots of cos(b) cosh(b) = -1
    grow: np.ndarray       # coefficient of exp(-b (1 - x)), divided by phi(1)
    shrink: np.ndarray     # coefficient of exp(-b x) times exp(-b) (that of 1 / E), divided by phi(1)
    amplitude: np.ndarray  # R = hypot(C, S) of the trig part C cos(b x) + S sin(b x) = R cos(b x - phase)
    phase: np.ndarray      # atan2(S, C), with C = -1 / phi(1) and S = sigma / phi(1)
    strain: np.ndarray     # int_0^1 q''(x)^2 dx = b^4 / phi(1)^2
    slope: np.ndarray      # q'(1): the tip slope of each mode, times l


def _validated_n_modes(n_modes) -> int:
    if isinstance(n_modes, bool) or not isinstance(n_modes, (int, np.integer)):
        raise ValueError(f"n_modes must be an integer, got {n_modes!r}")
    if not 1 <= n_modes <= MAX_N_MODES:
        raise ValueError(f"n_modes must be in [1, {MAX_N_MODES}], got {n_modes}")
    return int(n_modes)


@functools.lru_cache(maxsize=None)
def _modes(n_modes: int) -> _Modes:
    beta = np.array([brentq(lambda b: math.cos(b) + 1.0 / math.cosh(b), (i - 1) * math.pi,
                            i * math.pi, xtol=1e-15, rtol=4 * np.finfo(float).eps)
                     for i in range(1, n_modes + 1)])
    e = np.exp(-beta)
    denominator = 1.0 - e * e + 2.0 * e * np.sin(beta)    # 2 e^{-b} (sinh b + sin b)
    sigma = (1.0 + e * e + 2.0 * e * np.cos(beta)) / denominator
    grow = (np.sin(beta) - np.cos(beta) - e) / denominator  # (1 - sigma) e^{b} / 2
    decay = 0.5 * (1.0 + sigma)
    tip = grow + decay * e - np.cos(beta) + sigma * np.sin(beta)
    cos, sin = -1.0 / tip, sigma / tip
    modes = _Modes(beta, grow / tip, decay * e / tip, np.hypot(cos, sin), np.arctan2(sin, cos),
                   beta**4 / tip**2, np.zeros_like(beta))
    modes = modes._replace(slope=_mode_values(np.array(1.0), modes, 1))
    for array in modes:
        array.setflags(write=False)
    return modes


def _mode_values(x: np.ndarray, modes: _Modes, derivative: int = 0) -> np.ndarray:
    """``d^k q_i / dx^k`` at the points ``x`` (any shape, in [0, 1]); shape ``x.shape + (n,)``.

    From the form of :class:`_Modes`: ``d^k/dx^k`` multiplies ``E`` by ``b^k``, ``1 / E`` by
    ``(-b)^k`` and shifts the cosine's phase by ``k pi / 2`` (three transcendental functions per
    point and mode)."""
    beta = modes.beta
    bx = np.multiply.outer(np.asarray(x, dtype=float), beta)
    grow = np.exp(bx - beta)
    value = np.divide(modes.shrink if derivative % 2 == 0 else -modes.shrink, grow)
    grow *= modes.grow
    value += grow
    bx -= modes.phase - derivative * (0.5 * math.pi)
    wave = np.cos(bx, out=bx)
    wave *= modes.amplitude
    value += wave
    return value * beta**derivative if derivative else value


def cantilever_eigenvalues(n_modes: int) -> np.ndarray:
    """The first ``n_modes`` roots ``beta_i`` of ``cos(b) cosh(b) = -1`` (clamped-free beam)."""
    return _modes(_validated_n_modes(n_modes)).beta.copy()


def cantilever_modes(x, n_modes: int, derivative: int = 0) -> np.ndarray:
    """Mode shapes (6.9) in the dimensionless coordinate ``x = z / l``, normalised ``q_i(1) = 1``.

    Returns ``d^k q_i / dx^k`` (``k = derivative``, 0 to 3) with shape ``x.shape + (n_modes,)``;
    for the physical derivative divide by ``l^k``. ``x`` must lie in [0, 1].
    """
    modes = _modes(_validated_n_modes(n_modes))
    validation.one_of("derivative", derivative, {0, 1, 2, 3})
    x = validation.nonnegative("x", x)
    validation.at_most("x", x, 1.0, "1")
    return _mode_values(x, modes, derivative)


def strain_integrals(n_modes: int) -> np.ndarray:
    """``int_0^1 q_i''(x) q_j''(x) dx`` as the model uses it: the diagonal ``b_i^4 / phi_i(1)^2``
    (the modes are orthogonal); the strain part of ``Phi`` is ``EI / l^3`` times this."""
    return np.diag(_modes(_validated_n_modes(n_modes)).strain)


# ---------------------------------------------------------------------------------- geometry


def _parse_layers(layers) -> tuple[np.ndarray, np.ndarray]:
    """Layer start depths [m] and stiffnesses [Pa] from a stiffness_kPa or (start_mm, kPa) pairs."""
    if np.ndim(layers) == 0:
        stiffness = float(validation.nonnegative("layers", layers))
        return np.zeros(1), np.array([stiffness * KPA])
    try:
        pairs = [tuple(layer) for layer in layers]
    except TypeError:
        raise ValueError(f"layers must be a stiffness_kPa or a sequence of "
                         f"(start_depth_mm, stiffness_kPa), got {layers!r}") from None
    if not pairs or any(len(pair) != 2 for pair in pairs):
        raise ValueError(f"layers must be a non-empty sequence of (start_depth_mm, stiffness_kPa), "
                         f"got {layers!r}")
    starts = validation.nonnegative("layers start_depth_mm", [p[0] for p in pairs])
    stiffness = validation.nonnegative("layers stiffness_kPa", [p[1] for p in pairs])
    if starts[0] != 0.0:
        raise ValueError(f"layers must start at depth 0 (the tissue surface), got {starts[0]}")
    if np.any(np.diff(starts) <= 0):
        raise ValueError(f"layers start_depth_mm must be strictly increasing, got {starts.tolist()}")
    return starts * MM, stiffness * KPA


class _Points(NamedTuple):
    """Gauss points along a tip path, sorted by segment."""

    s: np.ndarray        # depth below the surface [m]
    weight: np.ndarray   # Gauss weight x piece length x layer stiffness [Pa m]
    seg: np.ndarray      # segment: between path nodes seg and seg + 1
    t: np.ndarray        # position along the segment, 0 to 1

    def extended(self, other: _Points) -> _Points:
        """These points followed by ``other``."""
        return _Points(*(np.concatenate(pair) for pair in zip(self, other)))


class _Setup:
    """Geometry, tissue, needle and tissue physics of one model, in SI (immutable)."""

    __slots__ = ("tissue", "guide", "free_length", "layer_start", "layer_k", "EI", "modes", "rule", "tip_off_path",
                 "relaxation", "cutting", "slope_share", "tip_share", "bevel", "bending", "_layers", "_unit_anchor",
                 "_slope_anchor")

    def __init__(self, tissue_mm, guide_mm, layers, EI_Nm2, n_modes, free_length_mm=None,
                 path_rule="tip_position", bevel_length_mm=0.0, path_relaxation_mm=None,
                 cutting_offset_mm=0.0):
        tissue = float(validation.nonnegative("tissue_mm", tissue_mm))
        guide = float(validation.nonnegative("guide_mm", guide_mm))
        validation.at_most("guide_mm", guide, tissue, "tissue_mm")
        self.tissue = tissue * MM
        self.guide = guide * MM
        self.free_length = (None if free_length_mm is None
                            else float(validation.positive("free_length_mm", free_length_mm)) * MM)
        self.layer_start, self.layer_k = _parse_layers(layers)
        self.EI = float(validation.positive("EI_Nm2", EI_Nm2))
        if n_modes is None:
            n_modes = default_n_modes(path_rule, base_clamped=free_length_mm is not None)
        self.modes = _modes(_validated_n_modes(n_modes))
        self.rule = validation.one_of("path_rule", path_rule, PATH_RULES)
        self.tip_off_path = self.rule != "tip_position"  # the newest path point is not the tip: two functionals
        if (self.rule == "tip_relaxation") != (path_relaxation_mm is not None):
            raise ValueError("path_relaxation_mm must be given with path_rule='tip_relaxation' (and only then)")
        self.relaxation = (None if path_relaxation_mm is None
                           else float(validation.positive("path_relaxation_mm", path_relaxation_mm)) * MM)
        self.cutting = float(validation.finite("cutting_offset_mm", cutting_offset_mm)) * MM
        if self.cutting != 0.0 and self.rule != "tip_relaxation":
            raise ValueError("cutting_offset_mm must be 0 unless path_rule='tip_relaxation'")
        # every rule is p_new = alpha p_prev + w_prev f_prev + w_new f_new (path_weights) with the
        # drive f = slope_share theta + tip_share (u(l) + cut) of the configuration (drive)
        if self.rule == "tip_position":
            self.slope_share, self.tip_share = 0.0, 1.0
        elif self.rule == "tip_heading":
            self.slope_share, self.tip_share = 1.0, 0.0
        else:
            self.slope_share, self.tip_share = 1.0, 1.0 / self.relaxation
        self.bevel = float(validation.nonnegative("bevel_length_mm", bevel_length_mm)) * MM
        self.bending = self.EI * self.modes.strain  # EI int q''^2, the strain part of Phi times l^3
        self._layers = (self.layer_start.tolist(), self.layer_k.tolist())  # for segment_points
        self._unit_anchor = np.ones(self.modes.beta.shape)  # anchor's e of one tip-position step (read-only)
        self._unit_anchor.setflags(write=False)
        self._slope_anchor = self.slope_share * self.modes.slope  # the drive's slope part per unit w_new / l

    def bevel_factor(self, depth, pre_insertion=0.0):
        """``min(1, max(0, d - d_pre) / b)`` at depths ``depth`` [m] (> 0) after a pre-insertion
        to ``pre_insertion`` [m] (``d_pre``): the part of the bevel force acting (conventions,
        "Bevel force"; ``b = 0``: 1, the full force)."""
        if isinstance(depth, float):  # one depth (the per-step paths): float arithmetic, the same numbers
            return min(1.0, max(0.0, depth - pre_insertion) / self.bevel) if self.bevel > 0 else 1.0
        depth = np.asarray(depth, dtype=float)
        if not self.bevel > 0:
            return np.ones_like(depth)
        return np.minimum(1.0, np.maximum(0.0, depth - pre_insertion) / self.bevel)

    def path_weights(self, advance):
        """``(alpha, w_prev, w_new)`` of the rule for the advances ``advance`` [m] (a float, or an
        array ``(S,)`` giving arrays): ``(0, 0, 1)`` for the tip position (``f`` is the tip),
        ``(1, advance / 2, advance / 2)`` for the tip heading (the trapezoidal rule, ``f`` the
        slope), :func:`relaxation_weights` for the tip relaxation (module notes)."""
        if np.ndim(advance) == 0:
            advance = float(advance)
            if self.rule == "tip_position":
                return 0.0, 0.0, 1.0
            if self.rule == "tip_heading":
                return 1.0, 0.5 * advance, 0.5 * advance
            return relaxation_weights(advance, self.relaxation)
        advance = np.asarray(advance, dtype=float)
        if self.rule == "tip_position":
            return np.zeros_like(advance), np.zeros_like(advance), np.ones_like(advance)
        if self.rule == "tip_heading":
            return np.ones_like(advance), 0.5 * advance, 0.5 * advance
        return tuple(np.array(w) for w in zip(*(relaxation_weights(a, self.relaxation) for a in advance.tolist())))

    def anchor(self, length, advance):
        """``(alpha, w_prev, w_new, e)`` of the newest path point ``u_new = alpha u_prev + o + e^T g``
        for steps to beam lengths ``length`` [m] that advance the depth by ``advance`` [m] (floats,
        or arrays ``(S,)`` with ``e`` ``(S, n)``): :meth:`path_weights` and ``e = w_new
        (slope_share q'(1) / l + tip_share 1)``, the drive's weights on ``g`` (module notes; the
        offset ``o = w_prev f_prev`` depends on the previous configuration and is added by the
        caller)."""
        alpha, w_prev, w_new = self.path_weights(advance)
        length = np.asarray(length, dtype=float)
        if self.rule == "tip_position":  # e = 1 (kept, read-only, for the one-step path)
            return alpha, w_prev, w_new, (self._unit_anchor if length.ndim == 0
                                          else np.ones(length.shape + self.modes.beta.shape))
        w = np.asarray(w_new, dtype=float)
        e = (w / length)[..., None] * self._slope_anchor
        if self.tip_share:
            e += (w * self.tip_share)[..., None]
        return alpha, w_prev, w_new, e

    def drive(self, g: np.ndarray, length: float, cut: float) -> float:
        """The drive ``f = slope_share theta + tip_share (u(l) + cut)`` [m or rad] of the
        configuration with mode weights ``g`` at the beam length ``length`` [m] and the cutting
        offset ``cut`` [m] (``theta = q'(1) . g / l``, ``u(l) = 1 . g``)."""
        f = self.tip_share * (float(g.sum()) + cut)
        if self.slope_share:
            f += self.slope_share * float(self.modes.slope @ g) / length
        return f

    def entry(self, depth):
        """Clamp-to-tissue-surface distance [m] at insertion depth ``depth`` [m]: ``c`` for the
        template setup; ``L - d`` for the base-clamped setup, whose clamp moves with the needle base."""
        if self.free_length is None:
            return np.full(np.shape(depth), self.tissue)
        return self.free_length - np.asarray(depth, dtype=float)

    def length(self, depth):
        """Modelled beam length [m] at depth ``depth`` [m]: ``c + d`` (template) or ``L``."""
        if isinstance(depth, float):  # one depth (the per-step paths): float arithmetic, the same numbers
            return self.tissue + depth if self.free_length is None else (self.free_length - depth) + depth
        if self.free_length is None:
            return self.tissue + np.asarray(depth, dtype=float)
        return self.entry(depth) + depth

    def segment_points(self, s_prev: float, s_new: float, segment: int) -> _Points:
        """:meth:`points` of the one segment from ``s_prev`` to ``s_new`` [m] (the path segment
        ``segment``), the same numbers: the per-step path of :class:`InsertionModel`, which works on
        floats when the segment is one piece (no layer boundary inside, not split)."""
        starts, stiffness = self._layers
        length = s_new - s_prev
        longest = float(self.length(s_new)) / float(self.modes.beta[-1])
        if math.ceil(length / longest - 1e-9) > 1 or any(s_prev < start < s_new for start in starts[1:]):
            return self.points(np.array([s_prev, s_new]), first_segment=segment)
        k = stiffness[bisect.bisect_right(starts, s_prev + 0.5 * length) - 1]
        s = [s_prev + length * t for t in _GAUSS_T_FLOATS]
        return _Points(np.array(s), np.array([length * (w * k) for w in _GAUSS_W_FLOATS]),
                       np.full(len(s), segment), np.array([(x - s_prev) / length for x in s]))

    def points(self, node_s: np.ndarray, first_segment: int = 0) -> _Points:
        """Gauss points of the path segments between the nodes ``node_s`` (depths [m], strictly
        increasing)."""
        starts = self.layer_start
        # layer boundaries inside the path (the first layer starts at the surface, node_s[0] >= 0)
        inner = starts[(starts > node_s[0]) & (starts < node_s[-1])] if starts.size > 1 else starts[:0]
        if inner.size:
            edges = np.union1d(node_s, inner)
            seg = np.searchsorted(node_s, edges[:-1], side="right") - 1
        else:
            edges, seg = node_s, np.arange(node_s.size - 1)
        lengths = edges[1:] - edges[:-1]
        longest = self.length(node_s[seg + 1]) / self.modes.beta[-1]
        counts = np.maximum(1, np.ceil(lengths / longest - 1e-9).astype(int))
        if counts.max() == 1:
            begin = edges[:-1]
        else:
            seg, lengths = np.repeat(seg, counts), np.repeat(lengths / counts, counts)
            within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
            begin = np.repeat(edges[:-1], counts) + within * lengths
        if starts.size > 1:
            layer_k = self.layer_k[np.searchsorted(starts, begin + 0.5 * lengths, side="right") - 1][:, None]
        else:
            layer_k = self.layer_k[0]
        s = (begin[:, None] + lengths[:, None] * _GAUSS_T).ravel()
        weight = (lengths[:, None] * (_GAUSS_W * layer_k)).ravel()
        seg = np.repeat(seg, _GAUSS_T.size)
        t = (s - node_s[seg]) / (node_s[seg + 1] - node_s[seg])
        return _Points(s, weight, seg + first_segment, t)


# ------------------------------------------------------------------------- linear systems


def bordered_solve(matrix, rhs, load_direction, tip):
    """Solve (6.14) bordered with the tip condition: one load unknown, the tip deflection known.

    Solves ``[[Phi, -b], [1^T, 0]] [g, lam] = [rhs, tip]`` (6.17 with ``b = 1``, 7.4 with
    ``b = q(c2)``); ``Phi`` is ``(..., n, n)``, ``rhs`` and ``load_direction`` ``(..., n)``, ``tip``
    ``(...)``; all broadcast. Returns ``(g, lam)``: the mode weights and the unknown load, in the
    units of the inputs (SI inside this module).
    """
    matrix = np.asarray(matrix, dtype=float)
    n = matrix.shape[-1]
    rhs, direction, tip = np.broadcast_arrays(np.asarray(rhs, float), np.asarray(load_direction, float),
                                              np.asarray(tip, float)[..., None])
    batch = np.broadcast_shapes(matrix.shape[:-2], rhs.shape[:-1])
    bordered = np.zeros(batch + (n + 1, n + 1))
    bordered[..., :n, :n] = matrix
    bordered[..., :n, n] = -direction
    bordered[..., n, :n] = 1.0
    right = np.broadcast_to(np.concatenate((rhs, tip[..., :1]), axis=-1), batch + (n + 1,))
    solution = np.linalg.solve(bordered, right[..., None])[..., 0]
    return solution[..., :n], solution[..., n]


class _Systems(NamedTuple):
    """(6.14) at a batch of steps; step ``j`` has the beam at path node ``node[j]``."""

    node: np.ndarray     # (S,) path node index of each step's tip
    length: np.ndarray   # (S,) l [m]
    phi: np.ndarray      # (S, n, n)
    guide: np.ndarray    # (S, n) q(c2)
    qw: np.ndarray       # (R, n) weighted mode values at the Gauss points, in step blocks
    row: np.ndarray      # (R,) index of each row's Gauss point
    block: np.ndarray    # (S + 1,) first row of each step

    def omega(self, path_at_points: np.ndarray) -> np.ndarray:
        """Omega (S, n) for the path values at the Gauss points."""
        return np.add.reduceat(self.qw * path_at_points[self.row][:, None], self.block[:-1], axis=0)


def _assemble(setup: _Setup, points: _Points, node_s: np.ndarray, node: np.ndarray) -> _Systems:
    """Phi, q(c2) and the Gauss-point mode values for the steps with tips at ``node_s[node]``."""
    counts = np.searchsorted(points.seg, node)  # the points of segments below the tip
    depth = node_s[node]
    entry = setup.entry(depth)
    length = entry + depth
    if node.size == 1:  # one beam: its points are the first counts[0] (they are sorted by segment)
        rows = int(counts[0])
        block, row = np.array([0, rows]), np.arange(rows)
        x = (entry + points.s[:rows]) / length
        weight = points.weight[:rows]
    else:
        block = np.concatenate(([0], np.cumsum(counts)))
        step = np.repeat(np.arange(node.size), counts)
        row = np.arange(block[-1]) - np.repeat(block[:-1], counts)
        x = (entry[step] + points.s[row]) / length[step]
        weight = points.weight[row]
    values = _mode_values(np.concatenate((x, setup.guide / length)), setup.modes)
    q, guide = values[:row.size], values[row.size:]
    qw = q * weight[:, None]
    n = guide.shape[1]
    if node.size == 1:
        phi = (qw.T @ q)[None]
    else:
        padded_q = np.zeros((node.size, counts.max(), n))
        padded_q[step, row] = q
        padded_qw = np.zeros_like(padded_q)
        padded_qw[step, row] = qw
        phi = padded_qw.transpose(0, 2, 1) @ padded_q
    phi.reshape(node.size, n * n)[:, ::n + 1] += setup.bending / length[:, None] ** 3  # the diagonals
    return _Systems(node, length, phi, guide, qw, row, block)


def _assemble_all(setup: _Setup, points: _Points, node_s: np.ndarray,
                  node: np.ndarray) -> Iterator[tuple[slice, _Systems]]:
    """:func:`_assemble` over ``node`` in chunks of at most ``_MAX_ROWS`` Gauss points."""
    counts = np.searchsorted(points.seg, node)
    begin = 0
    while begin < node.size:
        total = np.cumsum(counts[begin:])
        end = begin + max(1, int(np.searchsorted(total, _MAX_ROWS, side="right")))
        yield slice(begin, end), _assemble(setup, points, node_s, node[begin:end])
        begin = end


def _path_at(points: _Points, node_u: np.ndarray) -> np.ndarray:
    """The piecewise-linear path at the Gauss points (``node_u`` may have leading dimensions)."""
    return (1.0 - points.t) * node_u[..., points.seg] + points.t * node_u[..., points.seg + 1]


# ---------------------------------------------------------------------------- stepping model


class TipPath(NamedTuple):
    """A path in fixed tissue coordinates: depths [mm] below the surface and lateral positions [mm]
    (the cut path, or the tip's trajectory; under ``tip_position`` the two are the same)."""

    depth_mm: np.ndarray
    tip_mm: np.ndarray


class _Step(NamedTuple):
    """(6.14) for one new step, before its newest path point ``u_new`` is known."""

    depth: float          # new depth [m]
    phi: np.ndarray       # (n, n)
    guide: np.ndarray     # q(c2)
    omega: np.ndarray     # Omega from the known path (newest segment at (1 - t) u_prev)
    newest: np.ndarray    # w: the full Omega is omega + w * u_new
    alpha: float          # u_new = alpha * u_prev + offset + cut_gain * cut + anchor @ g (the path rule, _Setup.anchor)
    offset: float         # tip_heading: (d - s_prev) theta_prev / 2 [m]; tip_relaxation: w_prev f_prev; tip_position: 0
    cut_gain: float       # tip_relaxation: w_new / l_r, the weight of the cutting offset (cut [m]); else 0
    anchor: np.ndarray
    u_prev: float         # the deepest path point before the step [m]
    bevel: float          # part of the tip force acting, min(1, max(0, d - d_pre) / b)
    points: _Points       # the newest segment's Gauss points
    node_s: np.ndarray    # the path's node depths [m] with the new depth (the state once committed)
    path_points: _Points  # the Gauss points of the whole path with the newest segment
    factors: list         # one cell: the LU factors of _matrix() once forward() made them
    # (the matrix depends on the geometry only, so a kept assembly shares its cell: _Geometry)

    # (6.14) with the newest point eliminated: matrix Phi - w e^T, path part Omega_known + (alpha u_prev + o) w
    def _matrix(self) -> np.ndarray:
        return self.phi - self.newest[:, None] * self.anchor

    def _path(self, cut: float = 0.0) -> np.ndarray:
        return self.omega + (self.alpha * self.u_prev + self.offset + self.cut_gain * cut) * self.newest

    def forward(self) -> np.ndarray:
        """Mode weights per load, ``g = G @ [F_l, F_t, 1, cut]``: columns for F_l, the full signed
        F_t, the path and the cutting offset [m] (a fourth column only under ``tip_relaxation``;
        the matrix's LU factors made once per geometry, LAPACK's getrf and getrs as
        ``np.linalg.solve`` uses them, without its batching layer: a per-step path)."""
        if self.factors[0] is None:
            lu, pivots, info = lapack.dgetrf(self._matrix())
            if info > 0:
                raise np.linalg.LinAlgError("Singular matrix")
            self.factors[0] = (lu, pivots)
        right = np.empty((self.guide.size, 4 if self.cut_gain else 3))
        right[:, 0], right[:, 1] = self.guide, self.bevel
        right[:, 2] = self._path()
        if self.cut_gain:
            right[:, 3] = self.cut_gain * self.newest
        return lapack.dgetrs(*self.factors[0], right)[0]

    def bordered(self, unknown: str, known_force, tip, cut: float = 0.0):
        """Mode weights and the unknown load (``"lateral"`` or ``"tip"``, the full signed F_t) for
        the tip ``tip`` [m] (``cut``: the cutting offset [m])."""
        known = np.asarray(known_force, dtype=float)[..., None]
        tip_force = np.full_like(self.guide, self.bevel)
        if unknown == "lateral":
            direction, rhs = self.guide, known * tip_force
        else:
            direction, rhs = tip_force, known * self.guide
        return bordered_solve(self._matrix(), rhs + self._path(cut), direction, np.asarray(tip, dtype=float))

    def path_point(self, g: np.ndarray, cut: float = 0.0) -> float:
        """The newest path point [m] for the mode weights ``g`` and the cutting offset ``cut`` [m]."""
        return float(self.alpha * self.u_prev + self.offset + self.cut_gain * cut + self.anchor @ g)


class InsertionModel:
    """Quasi-static insertion with the Chapter 6 model, one depth step at a time.

    ``tissue_mm``: template to tissue surface ``c``; ``guide_mm``: template to actuated guide
    ``c2`` (``0 <= c2 <= c``); ``layers``: a single stiffness_kPa or a sequence of
    ``(start_depth_mm, stiffness_kPa)`` with the first layer starting at depth 0; ``EI_Nm2``: needle
    flexural rigidity; ``n_modes``: number of Rayleigh-Ritz modes (None: :func:`default_n_modes`
    of the rule and bench); ``path_rule``: the cut-path rule
    (:data:`PATH_RULES`, conventions "Tissue physics"; default the thesis's ``"tip_position"``);
    ``bevel_length_mm``: the length of newly cut tissue over which the bevel force builds up,
    from the surface or from the pre-insertion depth of :meth:`reset` (0: full from entry, the
    thesis's assumption). The engines pass the scenario's ``tissue.path_rule`` and
    ``needle.bevel_length_mm``; the controllers' internal models keep the thesis's defaults.
    ``max_step_mm``: the longest depth advance solved as one step (module notes, "Sub-steps"; None:
    one step per call).

    The state is the cut path (in fixed tissue coordinates), the tip's trajectory and the current
    shape. ``step`` commits a new depth; ``predict``, ``lateral_force_for_tip`` and
    ``tip_force_for_tip`` evaluate the next step without committing it, with the rule in use;
    ``copy`` is cheap (the state's arrays are never modified in place, so copies share them).

    ``reuse_geometry``: keep the load-independent part of every step's system (Phi, q(c2) and the
    mode values at the Gauss points, a function of the path's node depths only) across
    :meth:`reset`, and reuse it when a later insertion steps through the same depths (a bench
    running many episodes of one scenario: the same numbers, without the assembly); at most
    :data:`_GEOMETRY_ROWS` Gauss points are kept, the first steps met; copies share them.
    """

    def __init__(self, tissue_mm: float, guide_mm: float, layers, EI_Nm2: float = EI_18G_NM2,
                 n_modes: int | None = None, *, free_length_mm: float | None = None,
                 path_rule: str = "tip_position", bevel_length_mm: float = 0.0,
                 max_step_mm: float | None = None, reuse_geometry: bool = False,
                 path_relaxation_mm: float | None = None, cutting_offset_mm: float = 0.0):
        self._setup = _Setup(tissue_mm, guide_mm, layers, EI_Nm2, n_modes, free_length_mm,
                             path_rule, bevel_length_mm, path_relaxation_mm, cutting_offset_mm)
        self._max_step_mm = _validated_max_step(max_step_mm)
        validation.one_of("reuse_geometry", reuse_geometry, {False, True})
        self._geometry = _Geometry() if reuse_geometry else None
        self.reset()

    @classmethod
    def base_clamped(cls, free_length_mm: float, layers, EI_Nm2: float = EI_18G_NM2,
                     n_modes: int | None = None, *, path_rule: str = "tip_position",
                     bevel_length_mm: float = 0.0, max_step_mm: float | None = None,
                     path_relaxation_mm: float | None = None, cutting_offset_mm: float = 0.0) -> InsertionModel:
        """The base-clamped bench (thesis Section 2.1, Chapters 3 and 4; see conventions).

        The clamp at the needle base moves with the insertion stage: the beam keeps the free length
        ``L`` and the tissue surface sits at ``z = L - d``. There is no guide (pass 0 as the lateral
        force). The physics is otherwise that of the template model: springs tied to the cut path
        in fixed tissue coordinates and the bevel force at the tip. Under ``"tip_position"`` this
        bench is ill-posed (conventions): the tip depends on the insertion step and does not
        converge as it shrinks; ``"tip_heading"`` converges (tests/test_energy.py).
        """
        return cls(0.0, 0.0, layers, EI_Nm2, n_modes, free_length_mm=free_length_mm,
                   path_rule=path_rule, bevel_length_mm=bevel_length_mm, max_step_mm=max_step_mm,
                   path_relaxation_mm=path_relaxation_mm, cutting_offset_mm=cutting_offset_mm)

    # state ---------------------------------------------------------------------------------
    def reset(self, pre_insertion_mm: float = 0.0, *, path_depth_mm=None, path_tip_mm=None) -> None:
        """Start a new insertion.

        Either pre-inserted straight to ``pre_insertion_mm`` (path ``u_t = 0`` there, needle
        straight, no load; the bevel force then builds up over the first ``bevel_length_mm`` of
        the run: ``F_t(d) = F_t min(1, (d - d_pre) / b)``), or from a recorded cut path
        (``path_depth_mm`` strictly increasing from 0, the surface; ``path_tip_mm`` the path
        there: under ``"tip_position"`` the tip deflections, e.g. measured before a prediction). After a path reset the shape is unknown until the next
        ``step``, and the path stands for the tip's trajectory so far (its bevel force as from
        the surface, ``d_pre = 0``).
        """
        if path_depth_mm is None and path_tip_mm is None:
            depth = float(validation.nonnegative("pre_insertion_mm", pre_insertion_mm))
            depths = np.array([0.0, depth]) if depth > 0 else np.zeros(1)
            tips = np.zeros_like(depths)
            self._g = np.zeros(self.n_modes)
            self._pre = depth * MM
        else:
            if path_depth_mm is None or path_tip_mm is None:
                raise ValueError("path_depth_mm and path_tip_mm must be given together")
            if pre_insertion_mm != 0.0:
                raise ValueError("pre_insertion_mm must be 0 when a path is given")
            depths, tips = validation.curve("path_depth_mm", np.atleast_1d(path_depth_mm), "path_tip_mm",
                                            np.atleast_1d(path_tip_mm), increasing=True,
                                            x_check=validation.nonnegative)
            if depths[0] != 0.0:
                raise ValueError(f"path_depth_mm must start at 0 (the tissue surface), got {depths[0]}")
            self._g = None
            self._pre = 0.0
        self._node_s = depths * MM
        self._node_u = tips * MM
        self._tips = self._node_u
        self._loads = None
        self._pending = None
        self._last_drive = None  # the drive f of the last configuration (None: none stepped yet, see _drive_prev)
        if depths.size > 1:
            self._points = self._setup.points(self._node_s)
            self._path = _path_at(self._points, self._node_u)
        else:
            self._points = _Points(np.zeros(0), np.zeros(0), np.zeros(0, int), np.zeros(0))
            self._path = np.zeros(0)

    def copy(self) -> InsertionModel:
        """An independent copy of the model and its state (cheap: arrays are shared, never mutated)."""
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        return new

    def zeroed(self) -> InsertionModel:
        """A copy at the same depths whose cut path, tip trajectory, shape and loads are all 0: the
        state a model stepped through the same depths with no load (and straight from its reset)
        would have, without stepping it (:mod:`needlesim.models.energy_3d`'s idle axis). It shares
        the setup, the sub-step cap and the kept geometry; a pending step is dropped."""
        new = self.copy()
        new._node_u = np.zeros_like(self._node_u)
        new._tips = new._node_u
        new._path = np.zeros_like(self._path)
        new._g = None if self._g is None else np.zeros_like(self._g)
        new._loads = None if self._loads is None else (0.0, 0.0)
        new._last_drive = None if self._last_drive is None else 0.0
        new._pending = None
        return new

    @property
    def depth_mm(self) -> float:
        """Current insertion depth [mm]."""
        return float(self._node_s[-1] / MM)

    @property
    def length_mm(self) -> float:
        """Current modelled beam length ``l = c + d`` [mm]."""
        return float(self._setup.length(self._node_s[-1]) / MM)

    @property
    def tip_mm(self) -> float:
        """Current tip deflection [mm] (the last point of :attr:`tip_trajectory`)."""
        return float(self._tips[-1] / MM)

    @property
    def tip_path(self) -> TipPath:
        """The cut path so far, including its start at the surface and any pre-insertion (the tip's
        trajectory under ``"tip_position"``; under ``"tip_heading"`` the tip may sit off it)."""
        return TipPath(self._node_s / MM, self._node_u / MM)

    @property
    def tip_trajectory(self) -> TipPath:
        """The tip deflection [mm] at every depth of :attr:`tip_path` (the same depths)."""
        return TipPath(self._node_s / MM, self._tips / MM)

    @property
    def path_rule(self) -> str:
        """The cut-path rule in use (:data:`PATH_RULES`)."""
        return self._setup.rule

    @property
    def n_modes(self) -> int:
        """Number of Rayleigh-Ritz modes."""
        return int(self._setup.modes.beta.size)

    # one step ------------------------------------------------------------------------------
    def _next(self, depth_mm) -> _Step:
        """The step to ``depth_mm`` (kept until the state changes: a response asked for first and
        the step then committed assemble it once)."""
        depth = float(validation.finite("depth_mm", depth_mm))
        pending = self._pending
        if pending is not None and pending[0] == depth:
            return pending[1]
        if not depth > self.depth_mm:
            raise ValueError(f"depth_mm must be > the current depth {self.depth_mm}, got {depth}")
        free = self._setup.free_length
        if free is not None and not depth * MM < free:
            raise ValueError(f"depth_mm must be < free_length_mm {free / MM:g}, got {depth}")
        step = self._step_at(depth * MM)
        self._pending = (depth, step, None)
        return step

    def _forward(self, depth_mm) -> tuple[_Step, np.ndarray]:
        """The step to ``depth_mm`` and its mode weights per load (:meth:`_Step.forward`), kept
        with the step."""
        step = self._next(depth_mm)
        depth, _, weights = self._pending
        if weights is None:
            weights = step.forward()
            self._pending = (depth, step, weights)
        return step, weights

    def _step_at(self, s_new: float) -> _Step:
        setup, k = self._setup, self._node_s.size
        node_s = np.concatenate((self._node_s, (s_new,)))
        key = None if self._geometry is None else node_s.tobytes()
        assembled = None if key is None else self._geometry.steps.get(key)
        if assembled is None:
            new = setup.segment_points(float(self._node_s[-1]), s_new, k - 1)
            points = self._points.extended(new)
            assembled = (new, points, _assemble(setup, points, node_s, np.array([k])), [None])
            if key is not None:
                self._geometry.keep(key, assembled)
        new, points, systems, factors = assembled
        u_prev = float(self._node_u[-1])
        path = np.concatenate((self._path, (1.0 - new.t) * u_prev))
        qw = systems.qw
        advance = s_new - node_s[-2]
        alpha, w_prev, w_new, anchor = setup.anchor(float(systems.length[0]), advance)
        offset = w_prev * self._drive_prev()
        cut_gain = w_new * setup.tip_share if setup.cutting else 0.0
        return _Step(s_new, systems.phi[0], systems.guide[0], qw.T @ path,
                     qw[self._path.size:].T @ new.t, alpha, offset, cut_gain, anchor, u_prev,
                     float(setup.bevel_factor(s_new, self._pre)), new, node_s, points, factors)

    def _drive_prev(self) -> float:
        """The drive ``f_prev`` of the last configuration (:meth:`_Setup.drive`, module notes): kept
        by the last step; before any step, that of the tip on the path (0 after a straight reset;
        after a reset from a recorded path, its last point at the slope of its last segment)."""
        if self._last_drive is not None:
            return self._last_drive
        setup, s, u = self._setup, self._node_s, self._node_u
        slope = 0.0 if s.size < 2 else float((u[-1] - u[-2]) / (s[-1] - s[-2]))
        return setup.slope_share * slope + setup.tip_share * float(u[-1])

    def _sign(self, tip_force, bevel_sign) -> float:
        """The side of the cutting offset: ``bevel_sign``, or (None) the sign of the signed tip
        force(s) ``tip_force`` (+ for 0; tip forces of both signs need an explicit ``bevel_sign``
        when there is a cutting offset)."""
        if bevel_sign is not None:
            return float(validation.finite("bevel_sign", bevel_sign))
        if self._setup.cutting == 0.0 or np.all(np.asarray(tip_force) >= 0):
            return 1.0
        if np.all(np.asarray(tip_force) <= 0):
            return -1.0
        raise ValueError("tip_force_N of both signs with a cutting_offset_mm: give bevel_sign")

    def _cut(self, depth_mm: float, sign: float) -> float:
        """The cutting offset [m] at ``depth_mm`` on the side ``sign``: ``delta sign`` times the
        bevel ramp (conventions)."""
        setup = self._setup
        if setup.cutting == 0.0:
            return 0.0
        return setup.cutting * sign * float(setup.bevel_factor(float(depth_mm) * MM, self._pre))

    def _with_cut(self, per_load: np.ndarray, depth_mm, sign: float) -> np.ndarray:
        """``per_load`` (columns F_l, F_t, the path[, the cut] on the last axis) with the cut of
        ``sign`` at ``depth_mm`` folded into the path's column."""
        if per_load.shape[-1] == 3:
            return per_load
        cut = per_load[..., 2:3] + per_load[..., 3:] * self._cut(depth_mm, sign)
        return np.concatenate((per_load[..., :2], cut), axis=-1)

    def _commit(self, step: _Step, g: np.ndarray, cut: float = 0.0) -> float:
        self._pending = None
        tip, point = float(g.sum()), step.path_point(g, cut)
        self._last_drive = self._setup.drive(g, float(self._setup.length(step.depth)), cut)
        new = step.points
        self._path = np.concatenate((self._path, (1.0 - new.t) * step.u_prev + new.t * point))
        self._points = step.path_points
        self._node_s = step.node_s
        self._node_u = np.concatenate((self._node_u, (point,)))
        self._tips = np.concatenate((self._tips, (tip,)))
        self._g = g
        return tip / MM

    def step(self, depth_mm: float, lateral_force_N: float, tip_force_N: float, bevel_sign: float | None = None) -> float:
        """Advance to ``depth_mm`` (> current depth) with the guide force ``F_l`` and the signed full
        tip force ``F_t`` [N] (see conventions; the bevel ramp is applied here), append the new path
        point of the rule in use (one per sub-step, module notes); return the tip [mm].
        ``bevel_sign``: the side of the cutting offset (``cutting_offset_mm``; None: the sign of
        ``tip_force_N``, + for 0; in 3D a component of the bevel direction)."""
        lateral = float(validation.finite("lateral_force_N", lateral_force_N))
        tip_force = float(validation.finite("tip_force_N", tip_force_N))
        loads = np.array([lateral, tip_force, 1.0])
        sign = self._sign(tip_force, bevel_sign)
        for depth in self._sub_depths(depth_mm):
            step, weights = self._forward(depth)
            tip = self._commit(step, self._with_cut(weights, depth, sign) @ loads, self._cut(depth, sign))
        self._loads = (lateral, tip_force * step.bevel)
        return tip

    def _sub_depths(self, depth_mm) -> np.ndarray:
        """The depths [mm] of the sub-steps from the current depth to ``depth_mm`` (its own depth
        only, when the advance is at most ``max_step_mm`` or there is no cap)."""
        depth, current = float(validation.finite("depth_mm", depth_mm)), self.depth_mm
        if (self._max_step_mm is None or not depth > current  # _next names a bad depth
                or math.ceil((depth - current) / self._max_step_mm - 1e-9) <= 1):  # one sub-step
            return np.array([depth])
        return _sub_step_depths(np.array([depth]), current, self._max_step_mm)[0]

    def _superposed(self, depth_mm: float, z_mm: float, bevel_sign: float = 1.0) -> np.ndarray:
        """``[[tip, u(z)] per unit F_l, per unit signed full F_t, unloaded]`` [mm] after the
        sub-stepped advance to ``depth_mm`` (the state is affine in the held loads; the cutting
        offset, on ``bevel_sign``'s side, is in the unloaded part)."""
        responses = []
        for loads in ((1.0, 0.0), (0.0, 1.0), (0.0, 0.0)):
            model = self.copy()
            tip = model.step(depth_mm, *loads, bevel_sign=bevel_sign)
            responses.append((tip, model.deflection_mm(z_mm)))
        unit_lateral, unit_tip, unloaded = np.array(responses)
        return np.array([unit_lateral - unloaded, unit_tip - unloaded, unloaded])

    def _is_sub_stepped(self, depth_mm) -> bool:
        return self._sub_depths(depth_mm).size > 1

    def base_resultants(self) -> tuple[float, float]:
        """``(F_b [N], M_b [N m])``: resultant force and moment about the clamp of every load on the
        needle after the last :meth:`step` (springs, acting tip force, guide force), as the base
        force/torque sensor measures them (sign convention of :mod:`needlesim.conventions`)."""
        if self._loads is None:
            raise RuntimeError("no step has been taken since the last reset")
        setup, depth = self._setup, self._node_s[-1]
        length, entry = float(setup.length(depth)), float(setup.entry(depth))
        z = entry + self._points.s
        u = _mode_values(z / length, setup.modes) @ self._g
        spring = self._points.weight * (self._path - u)  # force on the needle at each Gauss point
        lateral, tip_force = self._loads
        force = float(spring.sum()) + tip_force + lateral
        moment = float(spring @ z) + tip_force * length + lateral * setup.guide
        return force, moment

    def guide_response(self, depth_mm: float, tip_force_N: float,
                       bevel_sign: float | None = None) -> tuple[float, float]:
        """The needle's deflection at the guide (``z = c2``) after the next step to ``depth_mm``,
        affine in the guide force ``F_l``: ``(offset_mm, compliance_mm_per_N)`` with
        ``u(c2) = offset + compliance F_l`` (the signed full tip force ``tip_force_N`` and the
        ``bevel_sign`` of :meth:`step` given; nothing committed). What a guide stage pressing on the
        needle through a contact spring works against (:mod:`needlesim.model_bench`)."""
        tip_force = float(validation.finite("tip_force_N", tip_force_N))
        sign = self._sign(tip_force, bevel_sign)
        if self._is_sub_stepped(depth_mm):
            per_load = self._superposed(depth_mm, self._setup.guide / MM, sign)[:, 1]
            return float(per_load[1] * tip_force + per_load[2]), float(per_load[0])
        step, weights = self._forward(depth_mm)
        per_load = self._with_cut(step.guide @ weights, depth_mm, sign)
        return float(per_load[1] * tip_force + per_load[2]) / MM, float(per_load[0]) / MM

    def predict(self, depth_mm: float, lateral_force_N, tip_force_N, bevel_sign: float | None = None) -> np.ndarray:
        """Tip deflection [mm] the next step to ``depth_mm`` would give, without committing it.

        ``lateral_force_N`` and ``tip_force_N`` broadcast, so one call scores many candidate loads
        (the tip is affine in both); ``bevel_sign`` as for :meth:`step`.
        """
        lateral = validation.finite("lateral_force_N", lateral_force_N)
        tip_force = validation.finite("tip_force_N", tip_force_N)
        validation.same_shape(lateral_force_N=lateral, tip_force_N=tip_force)
        sign = self._sign(tip_force, bevel_sign)
        if self._is_sub_stepped(depth_mm):
            per_load = self._superposed(depth_mm, 0.0, sign)[:, 0]
            return per_load[0] * lateral + per_load[1] * tip_force + per_load[2]
        per_load = self._with_cut(self._forward(depth_mm)[1].sum(axis=0), depth_mm, sign)
        return (per_load[0] * lateral + per_load[1] * tip_force + per_load[2]) / MM

    def lateral_force_for_tip(self, depth_mm: float, desired_tip_mm, tip_force_N,
                              bevel_sign: float | None = None) -> np.ndarray:
        """Inverse model (7.3)-(7.5): the guide force [N] that puts the tip at ``desired_tip_mm``
        when the next step reaches ``depth_mm`` with the signed tip force ``tip_force_N``.

        Nothing is committed; the arguments broadcast. The newest springs follow the rule of
        :meth:`step` (under ``"tip_position"`` the line from the current tip to the desired tip;
        under ``"tip_heading"`` the heading of the solved configuration), so stepping with the
        returned force reproduces the desired tip (``bevel_sign`` as for :meth:`step`).
        """
        sign = self._sign(tip_force_N, bevel_sign)
        return self._load_for_tip("lateral", depth_mm, "desired_tip_mm", desired_tip_mm,
                                  "tip_force_N", tip_force_N, sign)

    def tip_force_for_tip(self, depth_mm: float, tip_mm, lateral_force_N, bevel_sign: float = 1.0) -> np.ndarray:
        """Tip force identification (6.16)-(6.18) for the next step: the signed full tip force [N]
        (before the bevel ramp) that puts the tip at ``tip_mm`` when the step reaches ``depth_mm``
        with the guide force given (and the cutting offset, if any, on the side ``bevel_sign``)."""
        return self._load_for_tip("tip", depth_mm, "tip_mm", tip_mm, "lateral_force_N",
                                  lateral_force_N, float(validation.finite("bevel_sign", bevel_sign)))

    def _load_for_tip(self, unknown, depth_mm, tip_name, tip_mm, known_name, known_force_N, sign):
        tip = validation.finite(tip_name, tip_mm)
        known = validation.finite(known_name, known_force_N)
        validation.same_shape(**{tip_name: tip, known_name: known})
        if self._is_sub_stepped(depth_mm):
            unit_lateral, unit_tip, unloaded = self._superposed(depth_mm, 0.0, sign)[:, 0]
            if unknown == "lateral":
                return (tip - unloaded - unit_tip * known) / unit_lateral
            return (tip - unloaded - unit_lateral * known) / unit_tip
        _, load = self._next(depth_mm).bordered(unknown, known, tip * MM, self._cut(depth_mm, sign))
        return load

    # shape ---------------------------------------------------------------------------------
    def shape(self, z_mm) -> np.ndarray:
        """Needle deflection ``u(z)`` [mm] at positions ``z_mm`` from the template, in [0, l]."""
        if self._g is None:
            raise RuntimeError("the shape is unknown after a reset from a recorded path; call step()")
        z = validation.nonnegative("z_mm", z_mm)
        length = self.length_mm
        validation.at_most("z_mm", z, length * (1 + 1e-12), "the beam length c + d")
        return self._deflection(z, length)

    def deflection_mm(self, z_mm: float) -> float:
        """:meth:`shape` at one position ``z_mm`` [mm] from the template, clipped to ``[0, l]``
        (no array checks: a per-sample path, e.g. an ultrasound plane; :func:`deflections_mm`)."""
        return deflections_mm((self,), z_mm)[0]

    def _deflection(self, z_mm: np.ndarray, length_mm: float) -> np.ndarray:
        """``u(z)`` [mm] at ``z_mm`` for the beam length ``length_mm`` (:attr:`length_mm`)."""
        x = np.minimum(z_mm / length_mm, 1.0)
        return _mode_values(x, self._setup.modes) @ self._g / MM

    def sampled_shape(self, spacing_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """``(z_mm, u_mm)`` sampled from the template to the tip, at most ``spacing_mm`` apart."""
        spacing = float(validation.positive("spacing_mm", spacing_mm))
        z = np.linspace(0.0, self.length_mm, max(2, math.ceil(self.length_mm / spacing) + 1))
        return z, self.shape(z)


class _Geometry:
    """The assembled steps an :class:`InsertionModel` with ``reuse_geometry`` keeps: ``steps`` maps
    the path's node depths with the new one (bytes of the float64 array [m]) to that step's
    ``(newest segment's Gauss points, the path's Gauss points, _Systems, the cell of its system
    matrix's LU factors)`` (:attr:`_Step.factors`)."""

    def __init__(self):
        self.steps: dict[bytes, tuple[_Points, _Points, _Systems, list]] = {}
        self.rows = 0

    def keep(self, key: bytes, assembled: tuple[_Points, _Points, _Systems, list]) -> None:
        """Keep a step's assembly while fewer than :data:`_GEOMETRY_ROWS` Gauss points are kept."""
        rows = assembled[1].s.size
        if self.rows + rows <= _GEOMETRY_ROWS:
            self.steps[key] = assembled
            self.rows += rows


def deflections_mm(models, z_mm: float) -> list[float]:
    """:meth:`InsertionModel.deflection_mm` at ``z_mm`` [mm] of each of ``models`` (a sequence of
    models of one setup, the same modes), with one evaluation of the modes for all of them (a
    per-sample path: e.g. an ultrasound plane between two solutions of the model bench)."""
    x = []
    for model in models:
        if model._g is None:
            raise RuntimeError("the shape is unknown after a reset from a recorded path; call step()")
        length = model.length_mm
        x.append(min(min(max(float(z_mm), 0.0), length) / length, 1.0))  # as _deflection, on floats
    values = _mode_values(np.array(x), models[0]._setup.modes)
    return [float(values[i] @ model._g) / MM for i, model in enumerate(models)]


# -------------------------------------------------------------------------- whole insertions


@dataclass(frozen=True)
class InsertionResult:
    """A simulated insertion: per-step depth [mm], tip deflection [mm], guide force and signed tip
    force [N], and the needle shape at the final depth (``shape_z_mm`` from the template)."""

    depth_mm: np.ndarray
    tip_mm: np.ndarray
    lateral_force_N: np.ndarray
    tip_force_N: np.ndarray
    shape_z_mm: np.ndarray
    shape_u_mm: np.ndarray


def insertion_depths(final_depth_mm: float, step_mm: float = 1.0, start_mm: float = 0.0) -> np.ndarray:
    """The step depths [mm] of an insertion from ``start_mm`` to ``final_depth_mm``: ``start + step``,
    ``start + 2 step``, ..., ending exactly at ``final_depth_mm`` (the last step may be shorter)."""
    final = float(validation.positive("final_depth_mm", final_depth_mm))
    step = float(validation.positive("step_mm", step_mm))
    start = float(validation.nonnegative("start_mm", start_mm))
    if not final > start:
        raise ValueError(f"final_depth_mm must be > start_mm, got {final} and {start}")
    count = math.ceil((final - start) / step - 1e-9)
    return np.minimum(start + step * np.arange(1, count + 1), final)


def _load(name: str, load, depth: np.ndarray, batch: bool = False) -> np.ndarray:
    """A load per depth from a scalar, an array or a callable of the depth array; with ``batch``
    the array may have leading dimensions (one insertion per leading index)."""
    values = validation.finite(name, load(depth) if callable(load) else load)
    try:
        shape = np.broadcast_shapes(values.shape, depth.shape)
    except ValueError:
        shape = ()
    if shape[-1:] != depth.shape or (len(shape) > 1 and not batch):
        raise ValueError(f"{name} must be a scalar or an array like depth_mm {depth.shape}"
                         f"{' (with leading batch dimensions)' if batch else ''}, got {values.shape}")
    return np.array(np.broadcast_to(values, shape), dtype=float)


def _validated_max_step(max_step_mm) -> float | None:
    return None if max_step_mm is None else float(validation.positive("max_step_mm", max_step_mm))


def _sub_step_depths(depth_mm: np.ndarray, start_mm: float, max_step_mm: float | None) -> list[np.ndarray]:
    """Per step depth, the depths [mm] of its equal sub-steps of at most ``max_step_mm`` from the
    previous depth (``start_mm`` before the first), ending exactly at the step depth."""
    edges = np.concatenate(([start_mm], depth_mm))
    out = []
    for begin, end in zip(edges[:-1], edges[1:]):
        count = 1 if max_step_mm is None else max(1, math.ceil((end - begin) / max_step_mm - 1e-9))
        sub = begin + (end - begin) * np.arange(1, count + 1) / count
        sub[-1] = end
        out.append(sub)
    return out


def _step_depths(depth_mm) -> np.ndarray:
    depth = np.array(validation.strictly_increasing("depth_mm", np.atleast_1d(depth_mm), min_samples=1), dtype=float)
    depth.setflags(write=False)
    return depth


class InsertionResponse:
    """The load-independent part of an insertion over fixed step depths, for fast replays.

    Assembles every step's system once (vectorised); :meth:`simulate` then runs the insertion for
    any loads with a scalar recurrence (see the module notes), under either path rule. Arguments as
    for :func:`simulate_insertion`. Sweeps and planners that vary only the loads should hold one.
    """

    def __init__(self, depth_mm, *, tissue_mm: float, guide_mm: float, layers,
                 EI_Nm2: float = EI_18G_NM2, n_modes: int | None = None,
                 pre_insertion_mm: float = 0.0, path_rule: str = "tip_position",
                 bevel_length_mm: float = 0.0, max_step_mm: float | None = None,
                 path_relaxation_mm: float | None = None):
        depth = _step_depths(depth_mm)
        pre = float(validation.nonnegative("pre_insertion_mm", pre_insertion_mm))
        if not depth[0] > pre:
            raise ValueError(f"depth_mm must be > pre_insertion_mm {pre}, got {depth[0]}")
        self._setup = setup = _Setup(tissue_mm, guide_mm, layers, EI_Nm2, n_modes, path_rule=path_rule,
                                     bevel_length_mm=bevel_length_mm, path_relaxation_mm=path_relaxation_mm)
        self.depth_mm = depth
        self.pre_insertion_mm = pre
        # the solved depths: the step depths, each divided into its sub-steps (module notes)
        sub_steps = _sub_step_depths(depth, pre, _validated_max_step(max_step_mm))
        self._sub_step_counts = np.array([sub.size for sub in sub_steps])
        self._step_ends = np.cumsum(self._sub_step_counts) - 1
        solved = np.concatenate(sub_steps)
        start = [0.0, pre] if pre > 0 else [0.0]
        node_s = np.concatenate((start, solved)) * MM
        node = np.arange(len(start), node_s.size)
        points = setup.points(node_s)
        self._node_s, self._node, self._points = node_s, node, points
        self._bevel = setup.bevel_factor(solved * MM, pre * MM)
        # per functional (the newest path point; under tip_heading also the tip): coefficients of
        # F_l and F_t, and per step h_k over the path nodes 0..node[k] (module notes)
        functionals = 2 if setup.tip_off_path else 1
        self._drive = np.empty((functionals, 2, node.size))
        self._history = [[] for _ in range(functionals)]
        self._path_weights = np.empty((3, node.size))  # alpha, w_prev, w_new per solved step
        for part, systems in _assemble_all(setup, points, node_s, node):
            alpha, w_prev, w_new, anchor = setup.anchor(systems.length, node_s[systems.node] - node_s[systems.node - 1])
            self._path_weights[:, part] = alpha, w_prev, w_new
            targets = np.stack((anchor, np.ones_like(anchor))[:functionals], axis=-1)
            solved = np.linalg.solve(systems.phi.transpose(0, 2, 1), targets)
            for f in range(functionals):
                r = solved[..., f]
                self._drive[f, 0, part] = np.einsum("sn,sn->s", r, systems.guide)
                self._drive[f, 1, part] = r.sum(axis=1) * self._bevel[part]
                histories = _histories(systems, points, r)
                if f == 0 and np.any(alpha):
                    for history, a in zip(histories, alpha):
                        history[-2] += a  # u_new = alpha u_prev + ...
                self._history[f].extend(histories)
            last = systems
        self._last = _last_step(last)

    def simulate(self, lateral_force_N, tip_force_N, shape_spacing_mm: float = 1.0) -> InsertionResult:
        """Run the insertion with the guide force and signed full tip force [N] at each step depth
        (the bevel ramp is applied here; the result carries the loads as given).

        The loads are scalars, arrays like ``depth_mm`` or callables of the depth array; arrays
        may carry leading batch dimensions (e.g. ``(B, S)`` for ``B`` insertions at once), which
        the result's ``tip_mm``, force and ``shape_u_mm`` arrays then carry too.
        """
        depth = self.depth_mm
        lateral = _load("lateral_force_N", lateral_force_N, depth, batch=True)
        tip_force = _load("tip_force_N", tip_force_N, depth, batch=True)
        lateral, tip_force = np.broadcast_arrays(lateral, tip_force)
        spacing = float(validation.positive("shape_spacing_mm", shape_spacing_mm))
        node_u = np.zeros(lateral.shape[:-1] + self._node_s.shape)
        first = int(self._node[0])
        held = [np.repeat(load, self._sub_step_counts, axis=-1) for load in (lateral, tip_force)]
        drive = [c[0] * held[0] + c[1] * held[1] for c in self._drive]
        # the drive f_prev (module notes), recovered from the path by the rule's own recurrence,
        # u_k = alpha u_{k-1} + w_prev f_{k-1} + w_new f_k (tip_position: u_k is the tip, no drive)
        f_prev = np.zeros(lateral.shape[:-1])
        tip_on_path = not self._setup.tip_off_path
        alpha, w_prev, w_new = self._path_weights.tolist()
        for j, history in enumerate(self._history[0]):
            k = first + j
            known = drive[0][..., j] + node_u[..., :k] @ history[:k]
            if tip_on_path:
                node_u[..., k] = known / (1.0 - history[k])
                continue
            node_u[..., k] = (known + w_prev[j] * f_prev) / (1.0 - history[k])
            f_prev = (node_u[..., k] - alpha[j] * node_u[..., k - 1] - w_prev[j] * f_prev) / w_new[j]
        if len(self._history) == 1:
            tips = node_u[..., first:]
        else:  # tip_heading, tip_relaxation: the tip from the path up to and including its newest point
            tips = np.stack([drive[1][..., j] + node_u[..., :first + j + 1] @ history
                             for j, history in enumerate(self._history[1])], axis=-1)
        tips = tips[..., self._step_ends]
        last = self._last
        omega = _path_at(self._points, node_u)[..., last.row] @ last.qw
        rhs = lateral[..., -1:] * last.guide[0] + tip_force[..., -1:] * self._bevel[-1] + omega
        g = np.linalg.solve(last.phi[0], rhs[..., None])[..., 0]
        length_mm = last.length[0] / MM
        z = np.linspace(0.0, length_mm, max(2, math.ceil(length_mm / spacing) + 1))
        shape = g @ _mode_values(z / length_mm, self._setup.modes).T / MM
        return InsertionResult(depth, tips / MM, lateral, tip_force, z, shape)


def _histories(systems: _Systems, points: _Points, r: np.ndarray) -> list[np.ndarray]:
    """Per step ``k``, ``h_k = r_k^T W_k`` (``r``: ``(S, n)``; ``W_k`` the map from the path nodes
    ``0..node[k]`` to Omega): one array of ``node[k] + 1`` coefficients per step."""
    step = np.repeat(np.arange(systems.node.size), np.diff(systems.block))
    v = np.einsum("rn,rn->r", systems.qw, r[step])
    seg, t = points.seg[systems.row], points.t[systems.row]
    offset = np.concatenate(([0], np.cumsum(systems.node + 1)))
    index = offset[step] + seg
    flat = (np.bincount(index, v * (1.0 - t), minlength=offset[-1])
            + np.bincount(index + 1, v * t, minlength=offset[-1]))
    return np.split(flat, offset[1:-1])


def _last_step(systems: _Systems) -> _Systems:
    """The last step of ``systems`` as a one-step batch."""
    rows = slice(systems.block[-2], systems.block[-1])
    return _Systems(systems.node[-1:], systems.length[-1:], systems.phi[-1:], systems.guide[-1:],
                    systems.qw[rows], systems.row[rows], np.array([0, rows.stop - rows.start]))


@functools.lru_cache(maxsize=16)
def _cached_response(key) -> InsertionResponse:
    depth, tissue, guide, layers, EI, n_modes, pre, rule, bevel, max_step, relaxation = key
    return InsertionResponse(np.frombuffer(depth), tissue_mm=tissue, guide_mm=guide, layers=layers,
                             EI_Nm2=EI, n_modes=n_modes, pre_insertion_mm=pre, path_rule=rule,
                             bevel_length_mm=bevel, max_step_mm=max_step, path_relaxation_mm=relaxation)


def _hashable_layers(layers):
    if np.ndim(layers) == 0:
        return float(layers)
    return tuple((float(start), float(stiffness)) for start, stiffness in layers)


def simulate_insertion(depth_mm, lateral_force_N, tip_force_N, *, tissue_mm: float, guide_mm: float,
                       layers, EI_Nm2: float = EI_18G_NM2, n_modes: int | None = None,
                       pre_insertion_mm: float = 0.0, path_rule: str = "tip_position",
                       bevel_length_mm: float = 0.0, max_step_mm: float | None = None,
                       shape_spacing_mm: float = 1.0, path_relaxation_mm: float | None = None) -> InsertionResult:
    """Simulate a whole insertion (same model and result as stepping :class:`InsertionModel`).

    ``depth_mm``: the step depths (strictly increasing, all > ``pre_insertion_mm``; see
    :func:`insertion_depths`). ``pre_insertion_mm``: the depth [mm] pre-inserted straight without
    load before the first step; the bevel force builds up from there,
    ``F_t(d) = F_t min(1, (d - d_pre) / b)``. ``lateral_force_N`` and ``tip_force_N`` (signed, full:
    the bevel ramp is applied inside): scalars, arrays like ``depth_mm``, or callables of the
    depth array (e.g. built from :mod:`needlesim.models.profiles`). The other arguments are those of
    :class:`InsertionModel`. The load-independent :class:`InsertionResponse` of the last few
    geometries is cached, so repeated calls that change only the loads are fast.
    """
    depth = _step_depths(depth_mm)
    try:
        key = (depth.tobytes(), float(tissue_mm), float(guide_mm), _hashable_layers(layers),
               float(EI_Nm2), None if n_modes is None else _validated_n_modes(n_modes),
               float(pre_insertion_mm),
               validation.one_of("path_rule", path_rule, PATH_RULES), float(bevel_length_mm),
               _validated_max_step(max_step_mm),
               None if path_relaxation_mm is None else float(path_relaxation_mm))
    except (TypeError, ValueError):  # let the constructor name the bad argument
        key = None
    if key is None:
        response = InsertionResponse(depth, tissue_mm=tissue_mm, guide_mm=guide_mm, layers=layers,
                                     EI_Nm2=EI_Nm2, n_modes=n_modes, pre_insertion_mm=pre_insertion_mm,
                                     path_rule=path_rule, bevel_length_mm=bevel_length_mm,
                                     max_step_mm=max_step_mm, path_relaxation_mm=path_relaxation_mm)
    else:
        response = _cached_response(key)
    return response.simulate(lateral_force_N, tip_force_N, shape_spacing_mm)


# ------------------------------------------------------------------ tip force identification


@dataclass(frozen=True)
class TipForceEstimate:
    """Per-depth tip force estimates (6.18) and their average over a depth window.

    ``tip_force_N``: the tip force magnitude ``F_t`` at each sample (the signed estimate divided by
    the bevel sign; NaN where that sign is 0 and at depth 0). ``mean_N``: the least-squares constant
    ``F_t`` over ``[from_depth_mm, to_depth_mm]``, ``sum(s f) / sum(s^2)`` over the signed estimates
    ``f`` and bevel signs ``s`` there, which is the plain average of Section 6.3.1 when ``|s| = 1``.
    """

    depth_mm: np.ndarray
    tip_force_N: np.ndarray
    mean_N: float
    from_depth_mm: float
    to_depth_mm: float


def identify_tip_force(depth_mm, tip_mm, tissue_mm: float, guide_mm: float, layers,
                       lateral_force_N=None, bevel_sign=None, from_depth_mm: float = 30.0,
                       to_depth_mm: float | None = None, *, EI_Nm2: float = EI_18G_NM2,
                       n_modes: int | None = None, path_rule: str = "tip_position",
                       bevel_length_mm: float = 0.0, pre_insertion_mm: float = 0.0,
                       path_relaxation_mm: float | None = None) -> TipForceEstimate:
    """Identify the tip force from a measured tip trajectory (Sections 6.2.3, 6.3.1; eq. 6.16-6.18).

    At each sample (6.14), bordered with the measured tip, gives the signed full tip force there
    (before the bevel ramp of ``bevel_length_mm``, ``min(1, max(0, d - d_pre) / b)``).
    ``pre_insertion_mm`` (``d_pre``, default 0: the samples run from the surface): the depth [mm]
    pre-inserted straight without load before the samples (all ``depth_mm`` must then exceed it);
    the cut path is 0 up to it and the bevel force builds up from it, as after
    :meth:`InsertionModel.reset`. The cut path up to the sample follows
    ``path_rule``: under the thesis's ``"tip_position"`` it is the measured trajectory (piecewise
    linear; it starts at the surface with 0 when ``depth_mm[0] > 0``, straight to the
    pre-insertion depth if any), and every sample is solved at once; under ``"tip_heading"`` it is
    rebuilt sample by sample from the solved configurations' tip headings (from the surface, at 0,
    or from the straight pre-insertion), as :meth:`InsertionModel.step` cuts it (one bordered
    solve per sample: about 5x the time of the vectorised ``tip_position`` case, 44 ms for 140
    samples; benchmarks/bench_energy.py).
    ``lateral_force_N`` and ``bevel_sign``: None (0 and +1), scalars, or arrays like
    ``depth_mm``. The average uses the samples with ``from_depth_mm <= depth <= to_depth_mm``
    (``to_depth_mm`` None: to the end); Section 6.3.1 averages beyond 30 mm, Chapter 8 from d_K
    to d_s.
    """
    depth, tip = validation.curve("depth_mm", np.atleast_1d(depth_mm), "tip_mm", np.atleast_1d(tip_mm),
                                  increasing=True, x_check=validation.nonnegative)
    lateral = _load("lateral_force_N", 0.0 if lateral_force_N is None else lateral_force_N, depth)
    sign = _load("bevel_sign", 1.0 if bevel_sign is None else bevel_sign, depth)
    lower = float(validation.nonnegative("from_depth_mm", from_depth_mm))
    upper = math.inf if to_depth_mm is None else float(validation.finite("to_depth_mm", to_depth_mm))
    if not upper >= lower:
        raise ValueError(f"to_depth_mm must be >= from_depth_mm, got {upper} and {lower}")
    pre = float(validation.nonnegative("pre_insertion_mm", pre_insertion_mm))
    if pre > 0 and not depth[0] > pre:
        raise ValueError(f"depth_mm must be > pre_insertion_mm {pre}, got {depth[0]}")
    setup = _Setup(tissue_mm, guide_mm, layers, EI_Nm2, n_modes, path_rule=path_rule,
                   bevel_length_mm=bevel_length_mm, path_relaxation_mm=path_relaxation_mm)

    surface = depth[0] > 0
    samples = np.arange(depth.size) if surface else np.arange(1, depth.size)
    signed = np.full(depth.shape, np.nan)
    if setup.tip_off_path:
        model = InsertionModel(tissue_mm, guide_mm, layers, EI_Nm2, n_modes, path_rule=path_rule,
                               bevel_length_mm=bevel_length_mm, path_relaxation_mm=path_relaxation_mm)
        model.reset(pre)
        for i in samples:
            step = model._next(depth[i])
            g, signed[i] = step.bordered("tip", lateral[i], tip[i] * MM)
            model._commit(step, g)
    elif samples.size:
        start = np.array([0.0, pre] if pre > 0 else [0.0] if surface else [])
        node_s = np.concatenate((start, depth)) * MM
        node_u = np.concatenate((np.zeros_like(start), tip)) * MM
        points = setup.points(node_s)
        path = _path_at(points, node_u)
        node = samples + start.size
        bevel = setup.bevel_factor(node_s[node], pre * MM)
        for part, systems in _assemble_all(setup, points, node_s, node):
            rhs = lateral[samples[part], None] * systems.guide + systems.omega(path)
            _, signed[samples[part]] = bordered_solve(systems.phi, rhs, bevel[part, None],
                                                      node_u[node[part]])
    with np.errstate(divide="ignore", invalid="ignore"):
        magnitude = np.where(sign != 0, signed / sign, np.nan)
    window = (depth >= lower) & (depth <= upper) & np.isfinite(signed)
    if not np.any(sign[window] != 0):
        raise ValueError(f"from_depth_mm..to_depth_mm [{lower}, {upper}] contains no samples "
                         f"with a nonzero bevel sign")
    mean = float(np.sum(sign[window] * signed[window]) / np.sum(sign[window] ** 2))
    return TipForceEstimate(depth, magnitude, mean, lower, upper)
