"""Energy-based deflection model of a laterally actuated, axially rotated needle (thesis Ch. 6, 7).

Setup (template setup of :mod:`needlesim.conventions`): the needle is clamped at the fixed template
(``z = 0``); the actuated guide pushes it with the lateral point force ``F_l`` at ``z = c2``; the
tissue surface is at ``z = c``; at insertion depth ``d`` the modelled beam has length ``l = c + d``.
The tissue is a bed of linear springs of stiffness ``K`` [Pa] (one value per layer, each layer
starting at a depth below the surface) that ties the inserted needle to the tip path ``u_t(z)``, the
path the tip has cut, recorded in fixed tissue coordinates. The bevel's cutting force ``F_t``
(signed: ``bevel_sign * |F_t|``) acts at the tip.

Potential, eq. (6.1) to (6.7), for any number of layers::

    Pi(u) = EI/2 int_0^l u''^2 dz + sum_layers K/2 int_layer (u - u_t)^2 dz - F_l u(c2) - F_t u(l)

Rayleigh-Ritz, eq. (6.8) to (6.15): ``u(z) = sum_i g_i q_i(z)`` with the clamped-free beam modes
(6.9) on ``[0, l]`` normalised to ``q_i(l) = 1``. Setting ``dPi/dg = 0`` gives (6.14)::

    Phi g = F_l q(c2) + F_t 1 + Omega,
    Phi_ij = EI int q_i'' q_j'' + sum K int q_i q_j,   Omega_j = sum K int u_t q_j.

Tip force identification, (6.16) to (6.18), and the inverse model, (7.3) to (7.5), border (6.14)
with the measured or desired tip deflection ``1^T g = u_tip`` and make one load unknown::

    [ Phi  -b ] [ g      ]   [ rhs   ]        b = 1 (unknown F_t), rhs = F_l q(c2) + Omega
    [ 1^T   0 ] [ F_load ] = [ u_tip ],       b = q(c2) (unknown F_l), rhs = F_t 1 + Omega

One routine, :func:`bordered_solve`, serves both.

Implementation notes and deviations from the printed thesis:

* Modes. (6.9)/(6.10) are the standard clamped-free modes (``gamma_i`` is the reciprocal of the
  usual ``sigma_i = (cosh b + cos b) / (sinh b + sin b)``, ``kappa_i`` the value at ``z = l``), but the
  printed ``beta_1 = 1.857`` is a typo: the first root of ``cos(b) cosh(b) = -1`` is 1.8751. The
  roots are computed numerically (``cos b + 1/cosh b = 0``, one root in each ``[(i-1) pi, i pi]``).
  The modes are evaluated as ``phi(x) = A e^{-b(1-x)} + B e^{-b x} - cos(b x) + sigma sin(b x)``
  with ``A = (1 - sigma) e^{b} / 2`` and ``B = (1 + sigma) / 2`` rewritten without ``e^{b}``, which
  avoids the overflow and the ``cosh - sigma sinh`` cancellation of the printed form for large
  ``b``. The modes are orthogonal in ``int q_i'' q_j''``, so the strain part of ``Phi`` is the
  diagonal ``EI b_i^4 / (l^3 phi_i(1)^2)`` (``int_0^1 phi_i^2 = 1``, ``phi_i(1) = +-2``).
* Thesis (6.13) writes ``sum phi g - omega - gamma - F_t = 0`` with ``gamma_j`` the guide term, i.e.
  the same system as (6.14); (7.4) is the same bordering with ``q(c2)`` as the load column.
* Quasi-static insertion (not spelled out in the thesis): the depth advances in steps; each step
  solves (6.14) at the new depth and appends the new tip deflection to the tip path, which is
  piecewise linear between the recorded tips. The path starts at the tissue surface with ``u_t = 0``
  and may first be pre-inserted straight (``u_t = 0``, no load).
* Newest segment: the springs between the previous tip and the new tip are tied to the straight
  line from the previous tip to the new, still unknown, tip ``u(l) = 1^T g``. This keeps the
  system linear: the unknown part of ``Omega`` moves to the left, ``(Phi - K w 1^T) g = ...`` with
  ``w_j = int t(z) q_j`` over that segment (``t`` the linear ramp from 0 to 1). The spring force acts
  on the needle only (the path is the tissue anchor), so the tip is not differentiated through the
  path; the resulting matrix is not symmetric. The springs at the tip are thus unstretched, as
  for tissue just cut. Halving the step changes the final tip by a few hundredths of a mm
  (tests/test_energy.py).
* Integrals: Gauss-Legendre (3 points) on every piece of the path cut by the layer boundaries
  (the integrand is smooth there), with pieces further split so that none is longer than
  ``l / b_n`` at the depth the piece enters the model; the path values at the Gauss points are
  stored once the segment is committed, so a step only evaluates the modes.

Units: SI inside; the public API speaks mm, N, kPa and N m^2 (see :mod:`needlesim.conventions`).
"""

from __future__ import annotations

import copy as _copy
import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.optimize import brentq

from needlesim import validation
from needlesim.conventions import EI_18G_NM2, KPA, MM

DEFAULT_N_MODES = 8
"""Default number of modes: the final tip of the Table 6.1 test insertions moves by less than
0.05 mm when two modes are added (convergence study in tests/test_energy.py)."""

MAX_N_MODES = 100
"""Largest accepted number of modes."""

_GAUSS_T, _GAUSS_W = np.polynomial.legendre.leggauss(3)
_GAUSS_T = 0.5 * (_GAUSS_T + 1.0)  # nodes on [0, 1]
_GAUSS_W = 0.5 * _GAUSS_W


# --------------------------------------------------------------------------------------- modes


class _Modes(NamedTuple):
    beta: np.ndarray     # roots of cos(b) cosh(b) = -1
    a: np.ndarray        # coefficient of exp(-b (1 - x))
    b: np.ndarray        # coefficient of exp(-b x)
    sigma: np.ndarray
    scale: np.ndarray    # 1 / phi(1), so that q(1) = 1
    strain: np.ndarray   # int_0^1 q''(x)^2 dx = b^4 / phi(1)^2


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
    a = (np.sin(beta) - np.cos(beta) - e) / denominator    # (1 - sigma) e^{b} / 2
    b = 0.5 * (1.0 + sigma)
    tip = a + b * e - np.cos(beta) + sigma * np.sin(beta)
    modes = _Modes(beta, a, b, sigma, 1.0 / tip, beta**4 / tip**2)
    for array in modes:
        array.setflags(write=False)
    return modes


def _mode_values(x: np.ndarray, modes: _Modes, derivative: int = 0) -> np.ndarray:
    """``d^k q_i / dx^k`` at the points ``x`` (any shape, in [0, 1]); shape ``x.shape + (n,)``."""
    x = np.asarray(x, dtype=float)[..., None]
    beta = modes.beta
    grow = modes.a * np.exp(-beta * (1.0 - x))
    decay = modes.b * np.exp(-beta * x)
    bx = beta * x
    cos, sin = np.cos(bx), np.sin(bx)
    if derivative == 0:
        value = grow + decay - cos + modes.sigma * sin
    elif derivative == 1:
        value = beta * (grow - decay + sin + modes.sigma * cos)
    elif derivative == 2:
        value = beta**2 * (grow + decay + cos - modes.sigma * sin)
    else:
        value = beta**3 * (grow - decay - sin - modes.sigma * cos)
    return value * modes.scale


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


class _Setup:
    """Geometry, tissue and needle of one model, in SI (immutable)."""

    __slots__ = ("tissue", "guide", "layer_start", "layer_k", "EI", "modes")

    def __init__(self, tissue_mm, guide_mm, layers, EI_Nm2, n_modes):
        tissue = float(validation.nonnegative("tissue_mm", tissue_mm))
        guide = float(validation.nonnegative("guide_mm", guide_mm))
        validation.at_most("guide_mm", guide, tissue, "tissue_mm")
        self.tissue = tissue * MM
        self.guide = guide * MM
        self.layer_start, self.layer_k = _parse_layers(layers)
        self.EI = float(validation.positive("EI_Nm2", EI_Nm2))
        self.modes = _modes(_validated_n_modes(n_modes))

    def pieces(self, s_from: float, s_to: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gauss points of the path segment ``[s_from, s_to]`` (depths [m]).

        Returns the points' depths, their weights times the layer stiffness [Pa m], and their
        position ``t`` in [0, 1] along the segment.
        """
        inside = self.layer_start[(self.layer_start > s_from) & (self.layer_start < s_to)]
        edges = np.concatenate(([s_from], inside, [s_to]))
        longest = (self.tissue + s_to) / self.modes.beta[-1]
        counts = np.maximum(1, np.ceil(np.diff(edges) / longest).astype(int))
        if counts.size == 1 and counts[0] == 1:
            starts, lengths = edges[:1], edges[1:] - edges[:1]
        else:
            starts = np.concatenate([np.linspace(a, b, m, endpoint=False)
                                     for a, b, m in zip(edges[:-1], edges[1:], counts)])
            lengths = np.repeat(np.diff(edges) / counts, counts)
        s = (starts[:, None] + lengths[:, None] * _GAUSS_T).ravel()
        layer = np.searchsorted(self.layer_start, starts, side="right") - 1
        weight = (lengths[:, None] * _GAUSS_W * self.layer_k[layer][:, None]).ravel()
        return s, weight, (s - s_from) / (s_to - s_from)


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
    right = np.concatenate((rhs, tip[..., :1]), axis=-1)
    right = np.broadcast_to(right, batch + (n + 1,))
    solution = np.linalg.solve(bordered, right[..., None])[..., 0]
    return solution[..., :n], solution[..., n]


class _StepSystem(NamedTuple):
    """(6.14) at a new depth, before the new tip is known."""

    length: float            # l [m]
    phi: np.ndarray          # Phi (n, n)
    omega: np.ndarray        # Omega from the known path, newest segment at its start value
    newest: np.ndarray       # w: Omega = omega + w * u_tip (newest-segment coupling)
    guide: np.ndarray        # q(c2)
    points: tuple            # the newest segment's Gauss points (s, weight, t)

    def forward(self) -> np.ndarray:
        """Mode weights per unit load: columns for F_l, F_t and the path, ``g = G @ [F_l, F_t, 1]``."""
        matrix = self.phi - self.newest[:, None]
        right = np.stack((self.guide, np.ones_like(self.guide), self.omega), axis=1)
        return np.linalg.solve(matrix, right)

    def bordered(self, unknown: str, known_force, tip):
        """Mode weights and the unknown load (``"lateral"`` or ``"tip"``) giving the tip ``tip`` [m]."""
        known_force = np.asarray(known_force, dtype=float)[..., None]
        tip = np.asarray(tip, dtype=float)
        if unknown == "lateral":
            direction, rhs = self.guide, known_force * 1.0
        else:
            direction, rhs = np.ones_like(self.guide), known_force * self.guide
        rhs = rhs + self.omega + tip[..., None] * self.newest
        return bordered_solve(self.phi, rhs, direction, tip)


def _system(setup: _Setup, s: np.ndarray, weight: np.ndarray, path: np.ndarray, length: float):
    """Phi, Omega and the weighted mode values at the Gauss points for a beam of length ``length``."""
    q = _mode_values((setup.tissue + s) / length, setup.modes)
    qw = q * weight[:, None]
    phi = qw.T @ q
    phi[np.diag_indices_from(phi)] += setup.EI * setup.modes.strain / length**3
    return phi, qw.T @ path, qw


# ---------------------------------------------------------------------------- stepping model


class TipPath(NamedTuple):
    """The recorded tip path: depths [mm] from the tissue surface and tip deflections [mm]."""

    depth_mm: np.ndarray
    tip_mm: np.ndarray


class InsertionModel:
    """Quasi-static insertion with the Chapter 6 model, one depth step at a time.

    ``tissue_mm``: template to tissue surface ``c``; ``guide_mm``: template to actuated guide
    ``c2`` (``0 <= c2 <= c``); ``layers``: a single stiffness_kPa or a sequence of
    ``(start_depth_mm, stiffness_kPa)`` with the first layer starting at depth 0; ``EI_Nm2``: needle
    flexural rigidity; ``n_modes``: number of Rayleigh-Ritz modes.

    The state is the tip path (in fixed tissue coordinates) and the current shape. ``step`` commits
    a new depth; ``predict`` and ``lateral_force_for_tip`` evaluate the next step without committing;
    ``copy`` is cheap (the state's arrays are never modified in place, so copies share them).
    """

    def __init__(self, tissue_mm: float, guide_mm: float, layers, EI_Nm2: float = EI_18G_NM2,
                 n_modes: int = DEFAULT_N_MODES):
        self._setup = _Setup(tissue_mm, guide_mm, layers, EI_Nm2, n_modes)
        self.reset()

    # state ---------------------------------------------------------------------------------
    def reset(self, pre_insertion_mm: float = 0.0, *, path_depth_mm=None, path_tip_mm=None) -> None:
        """Start a new insertion.

        Either pre-inserted straight to ``pre_insertion_mm`` (path ``u_t = 0`` there, needle
        straight), or from a recorded path (``path_depth_mm`` strictly increasing from 0, the
        surface; ``path_tip_mm`` the tip deflections there), e.g. measured before a prediction.
        After a path reset the shape is unknown until the next ``step``.
        """
        if path_depth_mm is None and path_tip_mm is None:
            depth = float(validation.nonnegative("pre_insertion_mm", pre_insertion_mm))
            depths = np.array([0.0, depth]) if depth > 0 else np.zeros(1)
            tips = np.zeros_like(depths)
            self._g = np.zeros(self._setup.modes.beta.size)
        else:
            if path_depth_mm is None or path_tip_mm is None:
                raise ValueError("path_depth_mm and path_tip_mm must be given together")
            if pre_insertion_mm != 0.0:
                raise ValueError("pre_insertion_mm must be 0 when a path is given")
            depths = np.atleast_1d(validation.nonnegative("path_depth_mm", path_depth_mm))
            tips = np.atleast_1d(validation.finite("path_tip_mm", path_tip_mm))
            if depths.ndim != 1 or depths.shape != tips.shape:
                raise ValueError(f"path_depth_mm and path_tip_mm must be 1-d of equal length, "
                                 f"got {depths.shape} and {tips.shape}")
            if depths[0] != 0.0 or np.any(np.diff(depths) <= 0):
                raise ValueError("path_depth_mm must start at 0 and be strictly increasing")
            self._g = None
        self._node_s = depths * MM
        self._node_u = tips * MM
        parts = [self._setup.pieces(a, b) for a, b in zip(self._node_s[:-1], self._node_s[1:])]
        u = self._node_u
        self._pts_s = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0)
        self._pts_w = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0)
        self._pts_u = (np.concatenate([(1 - p[2]) * u[i] + p[2] * u[i + 1]
                                       for i, p in enumerate(parts)]) if parts else np.zeros(0))
        self._length = self._setup.tissue + self._node_s[-1]

    def copy(self) -> InsertionModel:
        """An independent copy of the model and its state (cheap: arrays are shared, never mutated)."""
        return _copy.copy(self)

    @property
    def depth_mm(self) -> float:
        """Current insertion depth [mm]."""
        return float(self._node_s[-1] / MM)

    @property
    def length_mm(self) -> float:
        """Current modelled beam length ``l = c + d`` [mm]."""
        return float(self._length / MM)

    @property
    def tip_mm(self) -> float:
        """Current tip deflection [mm] (the last point of the tip path)."""
        return float(self._node_u[-1] / MM)

    @property
    def tip_path(self) -> TipPath:
        """The tip path so far, including its start at the surface and any pre-insertion."""
        return TipPath(self._node_s / MM, self._node_u / MM)

    @property
    def n_modes(self) -> int:
        return int(self._setup.modes.beta.size)

    # one step ------------------------------------------------------------------------------
    def _next_system(self, depth_mm) -> _StepSystem:
        depth = float(validation.finite("depth_mm", depth_mm))
        if not depth > self.depth_mm:
            raise ValueError(f"depth_mm must be > the current depth {self.depth_mm}, got {depth}")
        return self._system_at(depth * MM)

    def _system_at(self, s_new: float) -> _StepSystem:
        setup = self._setup
        new_s, new_w, new_t = setup.pieces(self._node_s[-1], s_new)
        length = setup.tissue + s_new
        s = np.concatenate((self._pts_s, new_s))
        weight = np.concatenate((self._pts_w, new_w))
        path = np.concatenate((self._pts_u, (1.0 - new_t) * self._node_u[-1]))
        phi, omega, qw = _system(setup, s, weight, path, length)
        newest = qw[self._pts_s.size:].T @ new_t
        guide = _mode_values(setup.guide / length, setup.modes)
        return _StepSystem(length, phi, omega, newest, guide, (new_s, new_w, new_t))

    def _commit(self, system: _StepSystem, g: np.ndarray) -> float:
        tip = float(g.sum())
        new_s, new_w, new_t = system.points
        self._pts_u = np.concatenate((self._pts_u, (1.0 - new_t) * self._node_u[-1] + new_t * tip))
        self._pts_s = np.concatenate((self._pts_s, new_s))
        self._pts_w = np.concatenate((self._pts_w, new_w))
        self._node_s = np.append(self._node_s, system.length - self._setup.tissue)
        self._node_u = np.append(self._node_u, tip)
        self._length = system.length
        self._g = g
        return tip / MM

    def _advance(self, s_new: float, lateral: float, tip_force: float) -> float:
        system = self._system_at(s_new)
        g = system.forward() @ np.array([lateral, tip_force, 1.0])
        return self._commit(system, g)

    def step(self, depth_mm: float, lateral_force_N: float, tip_force_N: float) -> float:
        """Advance to ``depth_mm`` (> current depth) with the guide force ``F_l`` and the signed tip
        force ``F_t`` [N] (see conventions), append the new tip to the path; return the tip [mm]."""
        lateral = float(validation.finite("lateral_force_N", lateral_force_N))
        tip_force = float(validation.finite("tip_force_N", tip_force_N))
        system = self._next_system(depth_mm)
        g = system.forward() @ np.array([lateral, tip_force, 1.0])
        return self._commit(system, g)

    def predict(self, depth_mm: float, lateral_force_N, tip_force_N) -> np.ndarray:
        """Tip deflection [mm] the next step to ``depth_mm`` would give, without committing it.

        ``lateral_force_N`` and ``tip_force_N`` broadcast, so one call scores many candidate loads
        (the tip is affine in both).
        """
        lateral = validation.finite("lateral_force_N", lateral_force_N)
        tip_force = validation.finite("tip_force_N", tip_force_N)
        validation.same_shape(lateral_force_N=lateral, tip_force_N=tip_force)
        per_load = self._next_system(depth_mm).forward().sum(axis=0)
        return (per_load[0] * lateral + per_load[1] * tip_force + per_load[2]) / MM

    def lateral_force_for_tip(self, depth_mm: float, desired_tip_mm, tip_force_N: float) -> np.ndarray:
        """Inverse model (7.3)-(7.5): the guide force [N] that puts the tip at ``desired_tip_mm``
        when the next step reaches ``depth_mm`` with the signed tip force ``tip_force_N``.

        Nothing is committed; ``desired_tip_mm`` may be an array. The newest springs are tied to the
        line from the current tip to the desired tip (the same rule as :meth:`step`), so stepping
        with the returned force reproduces the desired tip.
        """
        return self._load_for_tip("lateral", depth_mm, desired_tip_mm, tip_force_N, "tip_force_N")

    def tip_force_for_tip(self, depth_mm: float, tip_mm, lateral_force_N: float) -> np.ndarray:
        """Tip force identification (6.16)-(6.18) for one step: the signed tip force [N] that puts the
        tip at ``tip_mm`` when the next step reaches ``depth_mm`` with the guide force given."""
        return self._load_for_tip("tip", depth_mm, tip_mm, lateral_force_N, "lateral_force_N")

    def _load_for_tip(self, unknown, depth_mm, tip_mm, known_force_N, known_name):
        known = validation.finite(known_name, known_force_N)
        tip = validation.finite("tip_mm" if unknown == "tip" else "desired_tip_mm", tip_mm)
        validation.same_shape(**{known_name: known, "tip": tip})
        _, load = self._next_system(depth_mm).bordered(unknown, known, tip * MM)
        return load

    # shape ---------------------------------------------------------------------------------
    def shape(self, z_mm) -> np.ndarray:
        """Needle deflection ``u(z)`` [mm] at positions ``z_mm`` from the template, in [0, l]."""
        if self._g is None:
            raise RuntimeError("the shape is unknown after a reset from a recorded path; call step()")
        z = validation.nonnegative("z_mm", z_mm)
        validation.at_most("z_mm", z, self.length_mm * (1 + 1e-12), "the beam length c + d")
        x = np.minimum(z * MM / self._length, 1.0)
        return _mode_values(x, self._setup.modes) @ self._g / MM

    def sampled_shape(self, spacing_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """``(z_mm, u_mm)`` sampled from the template to the tip, about ``spacing_mm`` apart."""
        spacing = float(validation.positive("spacing_mm", spacing_mm))
        z = np.linspace(0.0, self.length_mm, max(2, math.ceil(self.length_mm / spacing) + 1))
        return z, self.shape(z)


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


def _load(name: str, load, depth: np.ndarray) -> np.ndarray:
    values = load(depth) if callable(load) else load
    values = validation.finite(name, values)
    validation.same_shape(**{"depth_mm": depth, name: values})
    return np.broadcast_to(values, depth.shape).astype(float)


def simulate_insertion(depth_mm, lateral_force_N, tip_force_N, *, tissue_mm: float, guide_mm: float,
                       layers, EI_Nm2: float = EI_18G_NM2, n_modes: int = DEFAULT_N_MODES,
                       pre_insertion_mm: float = 0.0, shape_spacing_mm: float = 1.0) -> InsertionResult:
    """Simulate a whole insertion with :class:`InsertionModel`.

    ``depth_mm``: the step depths (strictly increasing, all > ``pre_insertion_mm``; see
    :func:`insertion_depths`). ``lateral_force_N`` and ``tip_force_N`` (signed): scalars, arrays like
    ``depth_mm``, or callables of the depth array (e.g. built from :mod:`needlesim.models.profiles`).
    The other arguments are those of :class:`InsertionModel`.
    """
    depth = np.atleast_1d(validation.finite("depth_mm", depth_mm))
    if depth.ndim != 1 or depth.size == 0 or np.any(np.diff(depth) <= 0):
        raise ValueError("depth_mm must be a non-empty, strictly increasing 1-d sequence")
    lateral = _load("lateral_force_N", lateral_force_N, depth)
    tip_force = _load("tip_force_N", tip_force_N, depth)
    model = InsertionModel(tissue_mm, guide_mm, layers, EI_Nm2, n_modes)
    model.reset(pre_insertion_mm)
    if not depth[0] > model.depth_mm:
        raise ValueError(f"depth_mm must be > pre_insertion_mm {model.depth_mm}, got {depth[0]}")
    tips = np.array([model._advance(s, f_l, f_t)
                     for s, f_l, f_t in zip(depth * MM, lateral, tip_force)])
    z, u = model.sampled_shape(shape_spacing_mm)
    return InsertionResult(depth, tips, lateral, tip_force, z, u)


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
                       n_modes: int = DEFAULT_N_MODES) -> TipForceEstimate:
    """Identify the tip force from a measured tip trajectory (Section 6.2.3 and 6.3.1, eq. 6.16-6.18).

    At each sample the path up to it is the measured trajectory (piecewise linear, starting at the
    surface with 0 when ``depth_mm[0] > 0``); (6.14) bordered with the measured tip gives the signed
    tip force there. ``lateral_force_N`` and ``bevel_sign``: None (0 and +1), scalars, or arrays like
    ``depth_mm``. The average uses the samples with ``from_depth_mm <= depth <= to_depth_mm``
    (``to_depth_mm`` None: to the end); Section 6.3.1 averages beyond 30 mm, Chapter 8 from d_K
    to d_s.
    """
    depth = np.atleast_1d(validation.nonnegative("depth_mm", depth_mm))
    tip = np.atleast_1d(validation.finite("tip_mm", tip_mm))
    if depth.ndim != 1 or depth.shape != tip.shape or depth.size == 0:
        raise ValueError(f"depth_mm and tip_mm must be 1-d of equal, non-zero length, "
                         f"got {depth.shape} and {tip.shape}")
    if np.any(np.diff(depth) <= 0):
        raise ValueError("depth_mm must be strictly increasing")
    lateral = _load("lateral_force_N", 0.0 if lateral_force_N is None else lateral_force_N, depth)
    sign = _load("bevel_sign", 1.0 if bevel_sign is None else bevel_sign, depth)
    lower = float(validation.nonnegative("from_depth_mm", from_depth_mm))
    upper = math.inf if to_depth_mm is None else float(validation.finite("to_depth_mm", to_depth_mm))
    if not upper >= lower:
        raise ValueError(f"to_depth_mm must be >= from_depth_mm, got {upper} and {lower}")
    model = InsertionModel(tissue_mm, guide_mm, layers, EI_Nm2, n_modes)

    first = 1 if depth[0] == 0 else 0
    if first:
        model.reset(path_depth_mm=depth[:1], path_tip_mm=tip[:1])
    signed = np.full(depth.shape, np.nan)
    for k in range(first, depth.size):
        system = model._system_at(depth[k] * MM)
        g, load = system.bordered("tip", lateral[k], tip[k] * MM)
        signed[k] = load
        model._commit(system, g)
    with np.errstate(divide="ignore", invalid="ignore"):
        magnitude = np.where(sign != 0, signed / sign, np.nan)
    window = (depth >= lower) & (depth <= upper) & np.isfinite(signed)
    if not np.any(window & (sign != 0)):
        raise ValueError(f"from_depth_mm..to_depth_mm [{lower}, {upper}] contains no samples "
                         f"with a nonzero bevel sign")
    mean = float(np.sum(sign[window] * signed[window]) / np.sum(sign[window] ** 2))
    return TipForceEstimate(depth, magnitude, mean, lower, upper)
