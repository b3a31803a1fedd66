"""Finite-element reference for the tissue physics of needlesim.conventions ("Tissue physics").

An Euler-Bernoulli beam of Hermite cubic elements (deflection ``w`` and slope ``w'`` at each node),
clamped at ``z = 0`` (``w = w' = 0``), written for the tests and sharing no code with needlesim. SI
throughout. Two benches (conventions, "Axes"):

* ``kind="template"``: clamped at the template face; tissue surface at ``z = c`` (``tissue_z_m``);
  optional guide point load ``F_l`` at ``z = c2`` (``guide_z_m``); beam length ``c + d``.
* ``kind="base_clamped"``: clamped at the clamp tip; beam length ``L`` (``free_length_m``); the
  tissue surface sits at ``z = L - d`` and moves with the clamp, tissue coordinates stay fixed:
  ``s = z - (L - d)``.

Tissue: over the inserted part (``0 <= s <= d``) a distributed spring bed, force per length
``q(s) = -K(s) (w(s) - u_t(s))`` with one ``K`` per layer (``layers``: ``(start_depth_m, K_Pa)``,
the first starting at 0). Its element matrices are the consistent ones,
``K int N N^T ds`` and ``K int N u_t ds`` by 4-point Gauss-Legendre (exact: the integrands are
polynomials of degree <= 6 because ``u_t`` is linear on every element). The mesh has a node at
the clamp, the guide, the tissue surface, every layer boundary, every cut-path point and the tip;
between them the elements are equal and at most ``element_m`` long, so no element straddles the
surface, a layer boundary or a kink of the path.

Cut path ``u_t`` (fixed tissue coordinates, conventions): starts at ``u_t(0) = 0``, a pre-insertion
is cut straight, and it is piecewise linear between the recorded points. The springs between the
deepest recorded point ``s_max`` and the tip (only when ``d > s_max``) are anchored on

* ``path_rule="tip_heading"``: the cut follows the tip's heading, ``du_t/ds = theta``, integrated
  over the step by the trapezoidal rule: ``u_t(s) = u_t(s_max) + (s - s_max) (theta_prev +
  theta) / 2``, ``theta = w'(tip)`` of the configuration being solved and ``theta_prev`` that of
  the last committed one (0 on the straight start; the spring load couples to the tip-slope dof:
  one extra column in the stiffness matrix, which stays linear but is no longer symmetric); after
  the step the point ``(d, u_t(s_max) + (d - s_max) (theta_prev + theta) / 2)`` is appended. The
  energy model integrates the same way (a discretisation shared on purpose: each is then second
  order in the step, and they can be compared at equal steps);
* ``path_rule="tip_position"``: ``u_t(s) = u_t(s_max) + (s - s_max)/(d - s_max) (w(tip) -
  u_t(s_max))`` (the thesis's Chapter 6 rule: coupled to the tip-deflection dof); after the step
  the point ``(d, w(tip))`` is appended;
* ``path_rule="tip_relaxation"`` with the length ``l`` (``relaxation_m``): the path obeys
  ``dp/ds = theta + (w(tip) - p) / l`` (conventions), ``f = theta + w(tip) / l`` taken linear over
  the step from the last committed configuration's ``f_prev`` to the solved one's, and the linear
  equation integrated exactly (:func:`relaxation_weights`): ``p_new = alpha p(s_max) + w_prev
  f_prev + w_new f``, ``alpha = exp(-a)``, ``a = (d - s_max) / l``; the newest springs are tied
  to the chord from ``(s_max, p(s_max))`` to ``(d, p_new)`` (coupled to the tip's deflection and
  slope dofs), and ``(d, p_new)`` is appended. ``l -> 0`` gives ``tip_position``, ``l -> inf``
  ``tip_heading``.

Bevel force: ``F_t(d) = F_t min(1, max(0, d - d_pre) / b)`` (``b = bevel_length_m``; 0: full
force; ``d_pre = pre_insertion_m``, the straight unloaded pre-insertion, after which the force
builds up over the first ``b`` of newly cut tissue), zero for ``d <= 0``, a lateral point load at
the tip (linear theory: normal to the needle = lateral).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(4)
_GAUSS_X, _GAUSS_W = 0.5 * (_GAUSS_X + 1.0), 0.5 * _GAUSS_W
_BENDING = np.array([[12, 6, -12, 6], [6, 4, -6, 2], [-12, -6, 12, -6], [6, 2, -6, 4]], float)
_BENDING_POWER = np.array([[0, 1, 0, 1], [1, 2, 1, 2], [0, 1, 0, 1], [1, 2, 1, 2]])
RULES = ("tip_relaxation", "tip_heading", "tip_position")


def relaxation_weights(advance_m, relaxation_m):
    """``(alpha, w_prev, w_new)`` of one step of the relaxation rule (module docstring): the exact
    solution of ``dp/ds = f - p / l`` over ``advance_m`` with ``f`` linear from ``f_prev`` to
    ``f_new`` is ``p_new = alpha p_prev + w_prev f_prev + w_new f_new``."""
    a = advance_m / relaxation_m
    alpha = math.exp(-a)
    ramp = (a - 1.0 + alpha) / a**2 if a > 1e-4 else 0.5 - a / 6.0 + a * a / 24.0  # int_0^1 t e^{-a(1-t)} dt
    w_new = advance_m * ramp
    w_prev = -relaxation_m * math.expm1(-a) - w_new
    return alpha, w_prev, w_new


def hermite(xi, h):
    """Hermite cubic shape functions ``(N_w1, N_theta1, N_w2, N_theta2)`` at ``xi`` in [0, 1] of
    elements of length ``h`` [m] (broadcast); shape ``broadcast(xi, h).shape + (4,)``."""
    xi, h = np.broadcast_arrays(np.asarray(xi, float), np.asarray(h, float))
    return np.stack([1 - 3 * xi**2 + 2 * xi**3, h * (xi - 2 * xi**2 + xi**3),
                     3 * xi**2 - 2 * xi**3, h * (xi**3 - xi**2)], axis=-1)


class FEBeam:
    """Quasi-static needle insertion on the spring bed (module docstring); lengths in m, forces in N."""

    def __init__(self, *, kind="template", EI_Nm2, layers, path_rule="tip_heading", bevel_length_m=0.0,
                 tissue_z_m=None, guide_z_m=None, free_length_m=None, pre_insertion_m=0.0, element_m=1e-3,
                 relaxation_m=None, cutting_offset_m=0.0):
        if kind == "template":
            if tissue_z_m is None or free_length_m is not None:
                raise ValueError("template: give tissue_z_m (and guide_z_m), not free_length_m")
            if guide_z_m is not None and not 0.0 <= guide_z_m <= tissue_z_m:
                raise ValueError("guide_z_m must lie between the template and the tissue surface")
        elif kind == "base_clamped":
            if free_length_m is None or tissue_z_m is not None or guide_z_m is not None:
                raise ValueError("base_clamped: give free_length_m only (no guide, surface at L - d)")
        else:
            raise ValueError(f"kind must be 'template' or 'base_clamped', got {kind!r}")
        if path_rule not in RULES:
            raise ValueError(f"path_rule must be one of {RULES}, got {path_rule!r}")
        if (path_rule == "tip_relaxation") != (relaxation_m is not None):
            raise ValueError("give relaxation_m (> 0) with path_rule='tip_relaxation' and only then")
        if relaxation_m is not None and not relaxation_m > 0:
            raise ValueError(f"relaxation_m must be > 0, got {relaxation_m}")
        self.relaxation = relaxation_m
        self.offset = float(cutting_offset_m)
        if self.offset != 0.0 and path_rule != "tip_relaxation":
            raise ValueError("cutting_offset_m needs path_rule='tip_relaxation'")
        self.kind, self.EI, self.rule = kind, float(EI_Nm2), path_rule
        self.bevel, self.h_max = float(bevel_length_m), float(element_m)
        self.c, self.c2, self.L = tissue_z_m, guide_z_m, free_length_m
        self.starts = np.array([float(start) for start, _ in layers])
        self.K = np.array([float(k) for _, k in layers])
        if self.starts[0] != 0.0 or np.any(np.diff(self.starts) <= 0):
            raise ValueError("layers must start at 0 and be strictly increasing")
        self._path_s, self._path_u = [0.0], [0.0]
        self.pre = max(0.0, float(pre_insertion_m))
        if pre_insertion_m > 0:
            self._path_s.append(float(pre_insertion_m))
            self._path_u.append(0.0)
        self._last = None  # (z nodes, w, w') of the last solved configuration
        self._heading = 0.0  # tip slope of the last committed configuration (tip_heading's theta_prev)
        self._drive = 0.0    # f = theta + w(tip) / l of the last committed configuration (tip_relaxation)

    # geometry -----------------------------------------------------------------------------
    def entry(self, depth):
        """Clamp to tissue surface [m] at depth ``depth``: ``c`` or ``L - d``."""
        return self.c if self.kind == "template" else self.L - depth

    def _mesh(self, depth):
        entry = self.entry(depth)
        if not entry >= 0.0 or not depth > 0.0:
            raise ValueError(f"depth {depth} m outside (0, free length)")
        inner = np.concatenate((self.starts, self._path_s))
        s_breaks = np.unique(np.concatenate(([0.0, depth], inner[(inner > 0) & (inner < depth)])))
        outside = [0.0] + ([self.c2] if self.c2 is not None else []) + [entry]
        breaks = np.unique(np.concatenate((outside, entry + s_breaks[1:])))
        pieces = [np.linspace(a, b, max(1, math.ceil((b - a) / self.h_max - 1e-9)) + 1)
                  for a, b in zip(breaks[:-1], breaks[1:]) if b - a > 1e-12]
        return np.unique(np.concatenate(pieces)), entry

    def bevel_force(self, depth, tip_force):
        """The bevel force acting at depth ``depth``: ``F_t min(1, max(0, d - d_pre) / b)`` (full
        for ``b = 0``), 0 for ``d <= 0``."""
        if depth <= 0:
            return 0.0
        if not self.bevel > 0:
            return tip_force
        return tip_force * min(1.0, max(0.0, depth - self.pre) / self.bevel)

    # assembly -----------------------------------------------------------------------------
    def _cutting_offset(self, depth, bevel_sign):
        """The cutting point's offset from the tip axis [m] at ``depth``: ``delta`` along the bevel
        side, built up with the bevel force (``bevel_force`` per unit force)."""
        return self.offset * bevel_sign * self.bevel_force(depth, 1.0)

    def _system(self, depth, guide_force, tip_force, bevel_sign=1.0):
        """Sparse stiffness (free dofs), load, and the indices of the guide and tip dofs."""
        if guide_force != 0.0 and self.c2 is None:
            raise ValueError("this bench has no guide: guide_force_N must be 0")
        z, entry = self._mesh(depth)
        n_el, ndof = z.size - 1, 2 * z.size
        za, h = z[:-1], np.diff(z)
        dofs = 2 * np.arange(n_el)[:, None] + np.arange(4)
        element = self.EI / h[:, None, None] ** 3 * _BENDING * h[:, None, None] ** _BENDING_POWER
        s_mid = za + 0.5 * h - entry
        inside = s_mid > 0
        k_el = np.where(inside, self.K[np.clip(np.searchsorted(self.starts, s_mid, side="right") - 1, 0, None)], 0.0)
        shape = hermite(_GAUSS_X[None, :], h[:, None])                       # (e, g, 4)
        weight = (k_el * h)[:, None] * _GAUSS_W                               # (e, g)
        element = element + np.einsum("eg,ega,egb->eab", weight, shape, shape)
        s_gauss = za[:, None] + h[:, None] * _GAUSS_X - entry
        s_max, u_max = self._path_s[-1], self._path_u[-1]
        newest = (s_mid > s_max) & inside
        # newest springs: u_t = base + sum of coupling * (tip dof); base and couplings of the rule in use
        if self.rule == "tip_heading":   # u_max + (s - s_max) (theta_prev + w'(tip)) / 2
            couplings = [(0.5 * (s_gauss - s_max), ndof - 1)]
            base = u_max + couplings[0][0] * self._heading
        elif self.rule == "tip_position":  # u_max + t (w(tip) - u_max), t = (s - s_max) / (d - s_max)
            couplings = [((s_gauss - s_max) / (depth - s_max), ndof - 2)]
            base = u_max * (1.0 - couplings[0][0])
        else:                            # u_max + t (p_new - u_max), p_new = alpha u_max + w_prev f_prev + w_new f
            t = (s_gauss - s_max) / (depth - s_max)
            alpha, w_prev, w_new = relaxation_weights(depth - s_max, self.relaxation)
            couplings = [(t * w_new, ndof - 1), (t * w_new / self.relaxation, ndof - 2)]
            known = w_prev * self._drive + w_new * self._cutting_offset(depth, bevel_sign) / self.relaxation
            base = u_max + t * ((alpha - 1.0) * u_max + known)
        anchored = np.where(newest[:, None], base, np.interp(s_gauss, self._path_s, self._path_u))
        load = np.zeros(ndof)
        np.add.at(load, dofs, np.einsum("eg,ega,eg->ea", weight, shape, anchored))
        rows = [np.broadcast_to(dofs[:, :, None], element.shape).ravel()]
        cols = [np.broadcast_to(dofs[:, None, :], element.shape).ravel()]
        vals = [element.ravel()]
        for coupling, tip_dof in couplings:
            column = np.einsum("eg,ega,eg->ea", weight * newest[:, None], shape, coupling)
            rows.append(dofs.ravel())
            cols.append(np.full(dofs.size, tip_dof))
            vals.append(-column.ravel())
        load[ndof - 2] += self.bevel_force(depth, tip_force)
        guide = None
        if self.c2 is not None:
            guide = 2 * int(np.argmin(np.abs(z - self.c2)))
            load[guide] += guide_force
        matrix = scipy.sparse.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                         shape=(ndof, ndof)).tocsc()[2:, 2:]  # clamp: w(0) = w'(0) = 0
        return z, matrix, load[2:], (None if guide is None else guide - 2), ndof - 4

    # solving ------------------------------------------------------------------------------
    def solve(self, depth_m, guide_force_N, tip_force_N, bevel_sign=None) -> float:
        """Tip deflection [m] at ``depth_m`` with the guide force and the signed full tip force
        ``F_t`` [N] (ramped inside), without committing a path point; keeps the configuration.
        ``bevel_sign`` (None: the sign of ``tip_force_N``, +1 for 0): the side of the cutting offset."""
        bevel_sign = self._sign(tip_force_N, bevel_sign)
        z, matrix, load, _, tip = self._system(depth_m, guide_force_N, tip_force_N, bevel_sign)
        free = scipy.sparse.linalg.spsolve(matrix, load)
        w = np.concatenate(([0.0, 0.0], free))
        self._last = (z, w[0::2], w[1::2], depth_m)
        return float(free[tip])

    @staticmethod
    def _sign(tip_force, bevel_sign):
        return (1.0 if tip_force >= 0 else -1.0) if bevel_sign is None else float(bevel_sign)

    def step(self, depth_m, guide_force_N, tip_force_N, bevel_sign=None) -> float:
        """:meth:`solve`, then commit the path point of the rule (module docstring) if the tip went
        beyond the deepest recorded point; returns the tip deflection [m]."""
        bevel_sign = self._sign(tip_force_N, bevel_sign)
        tip = self.solve(depth_m, guide_force_N, tip_force_N, bevel_sign)
        s_max = self._path_s[-1]
        if depth_m > s_max:
            if self.rule == "tip_position":
                cut = tip
            elif self.rule == "tip_relaxation":
                alpha, w_prev, w_new = relaxation_weights(depth_m - s_max, self.relaxation)
                drive = self.tip_slope + (tip + self._cutting_offset(depth_m, bevel_sign)) / self.relaxation
                cut = alpha * self._path_u[-1] + w_prev * self._drive + w_new * drive
                self._drive = drive
            else:
                cut = self._path_u[-1] + 0.5 * (depth_m - s_max) * (self._heading + self.tip_slope)
                self._heading = self.tip_slope
            self._path_s.append(float(depth_m))
            self._path_u.append(float(cut))
        return tip

    def lateral_force_for_tip(self, depth_m, tip_force_N, tip_m) -> float:
        """The guide force [N] that puts the tip at ``tip_m`` at ``depth_m`` (bordered system:
        the guide force unknown, the tip deflection given); nothing is committed or kept."""
        _, matrix, load, guide, tip = self._system(depth_m, 0.0, tip_force_N, self._sign(tip_force_N, None))
        if guide is None:
            raise ValueError("this bench has no guide")
        n = load.size
        border_column = scipy.sparse.coo_matrix(([-1.0], ([guide], [0])), shape=(n, 1))
        border_row = scipy.sparse.coo_matrix(([1.0], ([0], [tip])), shape=(1, n))
        bordered = scipy.sparse.bmat([[matrix, border_column], [border_row, None]]).tocsc()
        return float(scipy.sparse.linalg.spsolve(bordered, np.append(load, tip_m))[n])

    # results ------------------------------------------------------------------------------
    def _solved(self):
        if self._last is None:
            raise RuntimeError("nothing solved yet")
        return self._last

    @property
    def tip_slope(self) -> float:
        """Tip slope ``w'(tip)`` of the last solved configuration."""
        return float(self._solved()[2][-1])

    def shape(self, z_m) -> np.ndarray:
        """Deflection [m] of the last solved configuration at ``z_m`` (from the clamp)."""
        z, w, slope, _ = self._solved()
        z_m = np.asarray(z_m, float)
        e = np.clip(np.searchsorted(z, z_m, side="right") - 1, 0, z.size - 2)
        h = z[e + 1] - z[e]
        n = hermite((z_m - z[e]) / h, h)
        return n[..., 0] * w[e] + n[..., 1] * slope[e] + n[..., 2] * w[e + 1] + n[..., 3] * slope[e + 1]

    def clamp_reaction(self) -> tuple[float, float]:
        """``(F_b, M_b) = (-EI w'''(0), EI w''(0))`` of the last solved configuration, from the first
        element: the resultant force [N] and moment [N m] of the loads about the clamp (conventions)."""
        z, w, slope, _ = self._solved()
        h = z[1] - z[0]
        bending = self.EI * (-6 * w[0] - 4 * slope[0] * h + 6 * w[1] - 2 * slope[1] * h) / h**2
        shear = self.EI * (12 * w[0] + 6 * slope[0] * h - 12 * w[1] + 6 * slope[1] * h) / h**3
        return -shear, bending

    @property
    def path(self) -> tuple[np.ndarray, np.ndarray]:
        """The cut path: depths below the surface [m] and lateral positions [m]."""
        return np.array(self._path_s), np.array(self._path_u)


def fe_insertion(depth_m_array, guide_force_N, tip_force_N, bevel_sign=None, **beam) -> np.ndarray:
    """Step an :class:`FEBeam` (keyword arguments ``beam``) through ``depth_m_array`` with the loads
    and bevel signs (scalars or arrays like the depths; None: the tip force's sign); returns the
    tip deflection [m] per depth."""
    depths = np.asarray(depth_m_array, float)
    fe = FEBeam(**beam)
    guide, tip = np.broadcast_to(guide_force_N, depths.shape), np.broadcast_to(tip_force_N, depths.shape)
    signs = [None] * depths.size if bevel_sign is None else np.broadcast_to(bevel_sign, depths.shape)
    return np.array([fe.step(d, f, t, s) for d, f, t, s in zip(depths, guide, tip, signs)])
