"""Force/torque-based needle deflection estimation (thesis Chapter 3, Sections 3.2 and 3.3).

The needle is a clamped-free Euler-Bernoulli cantilever of free length ``L`` (eq. 3.5, 3.17),
clamped at ``z = 0``, inserted over its last ``b`` (tissue from ``z = a = L - b`` to the tip), and
loaded by the tissue. Axes, units and signs (``F_b``, ``M_b``, ``u``) follow
:mod:`needlesim.conventions`; everything here is SI inside, the public functions speak mm.

Beam relations (derived here, eq. 3.18 to 3.23 in our signs)
--------------------------------------------------------------
With ``EI u'''' = q``, ``u(0) = u'(0) = 0`` and a free tip (``u''(L) = u'''(L) = 0`` just beyond
a tip load), integrating from the clamp gives for ``0 <= z <= L`` (left limits at the tip)::

    V(z)      = F_b - I_1(z)                    shear: resultant of the loads beyond z
    M(z)      = M_b - F_b z + I_2(z)            bending moment of the loads beyond z, about z
    EI u'(z)  = M_b z   - F_b z^2/2 + I_3(z)
    EI u(z)   = M_b z^2/2 - F_b z^3/6 + I_4(z)

with ``EI u'' = M``, ``EI u''' = -V``, ``F_b = V(0)``, ``M_b = M(0)``, and ``I_k`` the k-fold
integral of the load starting at the clamp. For the singularity term ``f_i(s) = <s-a>^i / b^i``
(eq. 3.13, 3.15)::

    I_k = <z-a>^(i+k) / (b^i (i+1)...(i+k)),
    force b/(i+1),  moment about the clamp b^2/(i+2) + a b/(i+1).

A point load ``P`` at ``p`` has ``I_k = P <z-p>^(k-1) / (k-1)!``; the tip load ``F_t`` (eq. 3.16)
sits at ``p = L`` and so enters only through ``F_b`` and ``M_b``. Expanding ``d_1``, ``d_2`` of eq.
3.19/3.21 (``F_b = d_1 + F_t``, ``M_b = L d_1 - d_2 + F_t L``) turns eq. 3.22/3.23 into the lines
above, so the printed slope and deflection agree with ours.

Real-time estimator (Section 3.3.2, Algorithm 3.1) and the Section 3.2 models
----------------------------------------------------------------------------
Every model describes the tissue load by two unit load shapes ``S_1``, ``S_2`` with unknown
amplitudes ``x_1``, ``x_2``. Equilibrium with the measured ``(F_b, M_b)`` is the 2x2 system of
eq. 3.25, ``C x = [F_b, M_b]`` with ``C = [[F(S_1), F(S_2)], [M(S_1), M(S_2)]]`` (force and moment
about the clamp of each unit shape), solved in closed form (Cramer). The shape is then eq. 3.26,
``EI u = M_b z^2/2 - F_b z^3/6 + x_1 I_4[S_1] + x_2 I_4[S_2]``.

Section 3.2 reduces each distributed shape to a point load ``F(S) x`` at its centroid
``p = M(S) / F(S)``: the equilibrium (``C``) is unchanged, only ``I_4[S]`` becomes
``F(S) <z-p>^3 / 6``, and the tip deflection is the superposition ``sum P_k p_k^2 (3L - p_k) / 6EI``
of eq. 3.6, 3.9 and 3.11. With signed loads the five models are:

=====  ==========================================  ==================  ==========================
model  load shapes                                 point-load reduced  point loads / parameters
=====  ==========================================  ==================  ==========================
1      falling + rising triangle (Fig. 3.2a)       yes                 at a + b/3, a + 2b/3
2      falling triangle + tip load (Fig. 3.2c)     yes                 at a + b/3, L
3      uniform + tip load (Fig. 3.2d, 3.7a)        yes                 at a + b/2, L
4      uniform + tip load (Fig. 3.7b), m = 0       no                  q_0, F_t
5      uniform + rising triangle (Fig. 3.7c), m=1  no                  q_0, q_1
=====  ==========================================  ==================  ==========================

(falling triangle ``1 - <s-a>/b``: maximum at the entry point; rising ``<s-a>/b``: maximum at
the tip). Models 3 and 4 share the load shapes and differ only in the reduction flag.

Load-shape identification (Section 3.3.2, eq. 3.24, Table 3.2): the deflection is linear in
``(q_0..q_m, F_t)``, so fitting it to measured shape points is a linear least-squares problem.

Where this deviates from the printed thesis
-------------------------------------------
* Eq. 3.1, 3.2 and 3.4 write Model 1 with unsigned magnitudes ``F_tr,1``, ``F_tr,2`` of opposite
  direction (``F_R = F_tr,1 - F_tr,2``), but eq. 3.8 then adds their deflections ``u_1 + u_2``
  as if both pointed the same way. We use signed loads throughout, which makes equilibrium and
  superposition consistent (``F_tr,2`` of the thesis is ``-x_2 F(S_2)`` here).
* Eq. 3.14 (singularity bracket) is garbled in the text; we use the standard definition
  ``<x>^n = x^n`` for ``x > 0`` and 0 otherwise (``n >= 0``), ``<x>^-1`` the Dirac delta.
* The thesis follows Gere's signs, ``-V = EI u'''`` and ``-M = EI u''`` (eq. 3.18, 3.20): its
  shear equals ours but its bending moment is the negative of ours, so the second row of ``C`` in
  eq. 3.25, ``[b(-L + b/2), b/2 (-L + b/3)]``, is minus the moment about the clamp. With
  ``M_b`` as defined in :mod:`needlesim.conventions` the row is ``[a b + b^2/2, a b/2 + b^2/3]``.
* Eq. 3.19 omits the ``F_t <z-L>^0`` step, i.e. it holds for ``z < L``; we return left limits at
  the tip, so ``V(L) = F_t`` (not 0) and ``M(L) = 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import lsq_linear

from needlesim import validation
from needlesim.conventions import EI_18G_NM2, MM

CLAMP_OFFSET_MM = 52.75
"""Distance from the force/torque sensor's centre to the tip of the needle clamp (Section 3.2.1)."""

_REAL_SCALAR_TYPES = (float, int, np.floating, np.integer)


def _macaulay(x):
    """``<x>^1``: ``x`` where positive, else 0 (plain float math for floats)."""
    if isinstance(x, float):
        return x if x > 0.0 else 0.0
    return np.maximum(x, 0.0)


def _rising_factorial(i: int, k: int) -> int:
    """``(i+1)(i+2)...(i+k)``: the divisor of the k-fold integral of ``<s-a>^i``."""
    return math.prod(range(i + 1, i + k + 1))


def _deflection_EI(F_b, M_b, z, particular):
    """``EI u(z)`` of the clamped-free beam from its base resultants and ``I_4(z)``."""
    return M_b * z * z / 2.0 - F_b * z * z * z / 6.0 + particular


@dataclass(frozen=True)
class _LoadShape:
    """A load in the singularity basis, geometry-free: ``sum c_i <s-a>^i/b^i + tip <s-L>^-1``."""

    poly: tuple[float, ...]
    tip: float = 0.0

    def resultants(self, a, b, L):
        """Force and moment about the clamp (``F_b``, ``M_b`` contributions), SI."""
        force = self.tip
        moment = self.tip * L
        for i, c in enumerate(self.poly):
            if c:
                force = force + c * b / (i + 1)
                moment = moment + c * (b * b / (i + 2) + a * b / (i + 1))
        return force, moment

    def integral(self, k: int, z, a, b):
        """``I_k(z)``, the k-fold integral (k >= 1) of the load from the clamp (left limit at L)."""
        reach = _macaulay(z - a)
        total = 0.0
        for i, c in enumerate(self.poly):
            if c:
                total = total + c * reach ** (i + k) / (b**i * _rising_factorial(i, k))
        return total


_UNIFORM = _LoadShape((1.0,))
_RISING_TRIANGLE = _LoadShape((0.0, 1.0))
_FALLING_TRIANGLE = _LoadShape((1.0, -1.0))
_TIP_LOAD = _LoadShape((), 1.0)


@dataclass(frozen=True)
class _Model:
    """Two unit load shapes; ``reduced``: replace each by a point load at its centroid (3.2)."""

    shapes: tuple[_LoadShape, _LoadShape]
    reduced: bool

    def amplitudes(self, F_b, M_b, a, b, L):
        """Solve eq. 3.25 (our signs) by Cramer: amplitudes and the columns of ``C``."""
        (F1, M1), (F2, M2) = (shape.resultants(a, b, L) for shape in self.shapes)
        det = F1 * M2 - F2 * M1
        x1 = (F_b * M2 - F2 * M_b) / det
        x2 = (F1 * M_b - M1 * F_b) / det
        return (x1, x2), ((F1, M1), (F2, M2))

    def deflection_EI(self, F_b, M_b, a, b, L, z):
        """``EI u(z)`` estimated from the base resultants (eq. 3.26, or 3.6/3.9/3.11 if reduced)."""
        amplitudes, columns = self.amplitudes(F_b, M_b, a, b, L)
        particular = 0.0
        for x, shape, (force, moment) in zip(amplitudes, self.shapes, columns):
            if self.reduced:
                particular = particular + x * force * _macaulay(z - moment / force) ** 3 / 6.0
            else:
                particular = particular + x * shape.integral(4, z, a, b)
        return _deflection_EI(F_b, M_b, z, particular)


_UNIFORM_AND_TIP = (_UNIFORM, _TIP_LOAD)
_MODELS = {
    1: _Model((_FALLING_TRIANGLE, _RISING_TRIANGLE), reduced=True),
    2: _Model((_FALLING_TRIANGLE, _TIP_LOAD), reduced=True),
    3: _Model(_UNIFORM_AND_TIP, reduced=True),
    4: _Model(_UNIFORM_AND_TIP, reduced=False),
    5: _Model((_UNIFORM, _RISING_TRIANGLE), reduced=False),
}


def _output(value):
    """A Python float for 0-d results, the array otherwise."""
    return float(value) if np.ndim(value) == 0 else value


def _scalar(name: str, array: np.ndarray) -> float:
    if array.ndim != 0:
        raise ValueError(f"{name} must be a scalar, got an array of shape {array.shape}")
    return float(array)


def _fast_scalar_inputs(F_b_N, M_b_Nm, inserted_mm, free_length_mm, EI_Nm2, model):
    """SI floats and the model when every input is a valid real scalar, else None (slow path)."""
    values = (F_b_N, M_b_Nm, inserted_mm, free_length_mm, EI_Nm2)
    if type(model) is not int or model not in _MODELS:
        return None
    for v in values:
        if not isinstance(v, _REAL_SCALAR_TYPES):
            return None
    F, M, b, L, EI = (float(v) for v in values)
    if not (math.isfinite(F) and math.isfinite(M) and math.isfinite(L) and math.isfinite(EI)):
        return None
    if not (0.0 < b <= L and EI > 0.0):
        return None
    return F, M, b * MM, L * MM, EI, _MODELS[model]


def _checked_samples(F_b_N, M_b_Nm, inserted_mm, free_length_mm, model, EI_Nm2=EI_18G_NM2):
    """Validated samples as SI arrays (raises ValueError naming the argument)."""
    F = validation.finite("F_b_N", F_b_N)
    M = validation.finite("M_b_Nm", M_b_Nm)
    L = validation.positive("free_length_mm", free_length_mm)
    b = validation.positive("inserted_mm", inserted_mm)
    EI = validation.positive("EI_Nm2", EI_Nm2)
    validation.same_shape(
        F_b_N=F, M_b_Nm=M, inserted_mm=b, free_length_mm=L, EI_Nm2=EI
    )
    validation.at_most("inserted_mm", b, L, "free_length_mm")
    spec = _MODELS[validation.one_of("model", model, _MODELS)]
    return F, M, b * MM, L * MM, EI, spec


def estimate_tip(F_b_N, M_b_Nm, inserted_mm, free_length_mm, model=5, EI_Nm2=EI_18G_NM2):
    """Estimated tip deflection ``u(L)`` in mm from the base force and moment (Algorithm 3.1).

    ``F_b_N`` (N) and ``M_b_Nm`` (N m) are the tissue-load resultants about the clamp (see
    :mod:`needlesim.conventions`; use :func:`clamp_moment` for a sensor-centred moment),
    ``inserted_mm`` the inserted length ``b`` and ``free_length_mm`` the clamp-to-tip length ``L``
    (190 mm in the thesis), ``model`` one of 1 to 5 (module docstring), ``EI_Nm2`` the flexural
    rigidity. Samples may be scalars (a float is returned, fast path) or equal-length arrays (one
    estimate per sample). Raises ValueError naming an invalid argument.
    """
    fast = _fast_scalar_inputs(F_b_N, M_b_Nm, inserted_mm, free_length_mm, EI_Nm2, model)
    if fast is None:
        fast = _checked_samples(F_b_N, M_b_Nm, inserted_mm, free_length_mm, model, EI_Nm2)
    F, M, b, L, EI, spec = fast
    return _output(spec.deflection_EI(F, M, L - b, b, L, L) / EI / MM)


def estimate_shape(F_b_N, M_b_Nm, inserted_mm, free_length_mm, z_mm, model=5, EI_Nm2=EI_18G_NM2):
    """Estimated deflection ``u(z)`` in mm at ``z_mm`` (from the clamp, within ``[0, L]``).

    Arguments as in :func:`estimate_tip`; ``z_mm`` is a scalar or an array of M positions. The
    result has shape ``broadcast(samples) + shape(z_mm)``: ``(N, M)`` for N samples, ``(M,)`` for
    scalar samples, a float when everything is scalar. Models 4 and 5 give eq. 3.26 (with the tip
    load for Model 4); Models 1 to 3 the point-load Green's function of Section 3.2.
    """
    F, M, b, L, EI, spec = _checked_samples(
        F_b_N, M_b_Nm, inserted_mm, free_length_mm, model, EI_Nm2
    )
    z = validation.nonnegative("z_mm", z_mm)
    validation.at_most("z_mm", z, np.min(L) / MM, "free_length_mm")
    expand = (None,) * z.ndim
    F, M, b, L, EI = (x[(...,) + expand] for x in (F, M, b, L, EI))
    return _output(spec.deflection_EI(F, M, L - b, b, L, z * MM) / EI / MM)


def clamp_moment(M_R_Nm, F_b_N, offset_mm=CLAMP_OFFSET_MM):
    """Moment about the clamp, ``M_b = M_R - F_b c`` in N m (Section 3.2.1).

    ``M_R_Nm`` is the moment the sensor reports about its centre, a distance ``offset_mm`` (``c``,
    52.75 mm in the thesis) behind the clamp; ``F_b_N`` the lateral force. Scalars or arrays.
    """
    M_R = validation.finite("M_R_Nm", M_R_Nm)
    F = validation.finite("F_b_N", F_b_N)
    c = validation.nonnegative("offset_mm", offset_mm)
    validation.same_shape(M_R_Nm=M_R, F_b_N=F, offset_mm=c)
    return _output(M_R - F * c * MM)


@dataclass(frozen=True)
class SingularityLoad:
    """The generalized tissue load of Section 3.3.1 on the clamped-free needle, SI units.

    ``q(z) = sum_i q_i <z-a>^i / b^i`` on the inserted part (eq. 3.15) plus the tip point load
    ``F_t`` at ``z = L`` (eq. 3.16), ``a = L - b``; any order ``m = len(q_N_per_m) - 1`` (an empty
    ``q_N_per_m`` is a lone tip load). ``q_N_per_m``: N/m, ``tip_force_N``: N, ``inserted_m``
    (``b``) and ``free_length_m`` (``L``): m. The methods give shear, bending moment, slope and
    deflection along the whole needle (module docstring for the signs), ``z_m`` from the clamp
    in ``[0, L]``, scalar or array; values at ``z = L`` are left limits.
    """

    q_N_per_m: tuple[float, ...]
    tip_force_N: float
    inserted_m: float
    free_length_m: float
    _shape: _LoadShape = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        q = validation.finite("q_N_per_m", self.q_N_per_m)
        if q.ndim != 1:
            raise ValueError(f"q_N_per_m must be a 1-D sequence, got shape {q.shape}")
        tip = _scalar("tip_force_N", validation.finite("tip_force_N", self.tip_force_N))
        L = _scalar("free_length_m", validation.positive("free_length_m", self.free_length_m))
        b = _scalar("inserted_m", validation.positive("inserted_m", self.inserted_m))
        validation.at_most("inserted_m", b, L, "free_length_m")
        poly = tuple(float(v) for v in q)
        for name, value in (("q_N_per_m", poly), ("tip_force_N", tip), ("inserted_m", b),
                            ("free_length_m", L), ("_shape", _LoadShape(poly, tip))):
            object.__setattr__(self, name, value)

    @property
    def order(self) -> int:
        """Polynomial order ``m`` of the distributed load (-1 for a lone tip load)."""
        return len(self.q_N_per_m) - 1

    @property
    def outside_m(self) -> float:
        """Length ``a = L - b`` outside tissue, m."""
        return self.free_length_m - self.inserted_m

    def _resultants(self):
        return self._shape.resultants(self.outside_m, self.inserted_m, self.free_length_m)

    @property
    def base_force_N(self) -> float:
        """``F_b = V(0)``: resultant force of all loads, N."""
        return self._resultants()[0]

    @property
    def base_moment_Nm(self) -> float:
        """``M_b = M(0)``: resultant moment of all loads about the clamp, N m."""
        return self._resultants()[1]

    def _z(self, z_m) -> np.ndarray:
        z = validation.nonnegative("z_m", z_m)
        validation.at_most("z_m", z, self.free_length_m, "free_length_m")
        return z

    def _integral(self, k: int, z: np.ndarray):
        return self._shape.integral(k, z, self.outside_m, self.inserted_m)

    def load_N_per_m(self, z_m):
        """Distributed load ``q(z)`` in N/m (eq. 3.15; 0 outside tissue, tip load excluded)."""
        z = self._z(z_m)
        reach = (z - self.outside_m) / self.inserted_m
        q = sum(c * reach**i for i, c in enumerate(self.q_N_per_m))
        return _output(np.where(reach > 0.0, q, 0.0))

    def shear_N(self, z_m):
        """Shear force ``V(z) = F_b - I_1(z)`` in N (resultant of the loads beyond ``z``)."""
        z = self._z(z_m)
        return _output(np.full_like(z, self.base_force_N) - self._integral(1, z))

    def bending_moment_Nm(self, z_m):
        """Bending moment ``M(z) = EI u''(z) = M_b - F_b z + I_2(z)`` in N m."""
        z = self._z(z_m)
        F_b, M_b = self._resultants()
        return _output(M_b - F_b * z + self._integral(2, z))

    def slope_rad(self, z_m, EI_Nm2=EI_18G_NM2):
        """Slope ``u'(z)`` in rad (eq. 3.22), for flexural rigidity ``EI_Nm2``."""
        z = self._z(z_m)
        EI = _scalar("EI_Nm2", validation.positive("EI_Nm2", EI_Nm2))
        F_b, M_b = self._resultants()
        return _output((M_b * z - F_b * z * z / 2.0 + self._integral(3, z)) / EI)

    def deflection_m(self, z_m, EI_Nm2=EI_18G_NM2):
        """Deflection ``u(z)`` in m (eq. 3.23), for flexural rigidity ``EI_Nm2``."""
        z = self._z(z_m)
        EI = _scalar("EI_Nm2", validation.positive("EI_Nm2", EI_Nm2))
        F_b, M_b = self._resultants()
        return _output(_deflection_EI(F_b, M_b, z, self._integral(4, z)) / EI)


def estimate_load(F_b_N, M_b_Nm, inserted_mm, free_length_mm, model=5):
    """The model's tissue load solved from one sample of base resultants (eq. 3.25), SI.

    Scalar arguments as in :func:`estimate_tip`. Returns the distributed load and tip load as a
    :class:`SingularityLoad` (e.g. ``q_0, q_1`` for Model 5, ``q_0, F_t`` for Model 4); for
    Models 1 to 3 it is the distributed load whose point-load reduction the model deflects with.
    """
    F, M, b, L, _, spec = _checked_samples(F_b_N, M_b_Nm, inserted_mm, free_length_mm, model)
    F, M, b, L = (_scalar(n, v) for n, v in (("F_b_N", F), ("M_b_Nm", M), ("inserted_mm", b),
                                             ("free_length_mm", L)))
    amplitudes, _ = spec.amplitudes(F, M, L - b, b, L)
    order = max(len(shape.poly) for shape in spec.shapes)
    poly = [0.0] * order
    tip = 0.0
    for x, shape in zip(amplitudes, spec.shapes):
        tip += x * shape.tip
        for i, c in enumerate(shape.poly):
            poly[i] += x * c
    return SingularityLoad(tuple(poly), tip, b, L)


@dataclass(frozen=True)
class LoadShapeFit:
    """Result of :func:`identify_load_shape` for one polynomial order ``m`` (Table 3.2)."""

    order: int
    """Polynomial order ``m`` of the distributed load."""
    load: SingularityLoad
    """The fitted load (``q_0..q_m`` in N/m, ``F_t`` in N; ``F_t = 0`` when not fitted)."""
    with_tip_force: bool
    """Whether ``F_t`` was a free parameter."""
    residual_mm: float
    """``R`` of eq. 3.24: the 2-norm of the fit errors at the shape points, mm."""
    mae_mm: float
    """Mean absolute error at the shape points, mm."""
    error_std_mm: float
    """Standard deviation of the errors (sample std, ddof = 1, as MATLAB's ``std``), mm."""

    @property
    def q_N_per_m(self) -> tuple[float, ...]:
        return self.load.q_N_per_m

    @property
    def tip_force_N(self) -> float:
        return self.load.tip_force_N


def identify_load_shape(
    z_mm, u_mm, inserted_mm, free_length_mm, max_order, with_tip_force=True, EI_Nm2=EI_18G_NM2
):
    """Fit the load parameters to a measured needle shape for ``m = 0..max_order`` (Sec. 3.3.2).

    ``z_mm`` (from the clamp, in ``[0, L]``) and ``u_mm`` are the measured shape points (at least
    2; the thesis uses z = 82, 118, 154, 190 mm at b = 140 mm), ``inserted_mm`` and
    ``free_length_mm`` the geometry, ``with_tip_force`` whether ``F_t`` is fitted (the thesis's two
    scenarios) and ``EI_Nm2`` the flexural rigidity. Returns one :class:`LoadShapeFit` per order.

    Eq. 3.23 is linear in ``(q_0..q_m, F_t)``, so minimizing ``R`` of eq. 3.24 is a linear
    least-squares problem with a unique global minimum; it is solved exactly with
    :func:`scipy.optimize.lsq_linear` (columns scaled to unit norm), where the thesis ran MATLAB's
    GlobalSearch with fmincon. An order with more parameters than shape points is underdetermined
    (every such fit interpolates the points with R = 0, and its parameters are arbitrary), so
    ``max_order`` above ``len(z_mm) - 1 - with_tip_force`` raises ValueError, as do points that do
    not determine the parameters (rank-deficient design, e.g. points at the clamp only). (Table
    3.2 lists orders up to 4 with ``F_t`` from four points; with four points an exact fit of order
    2 with ``F_t`` already interpolates them, so the thesis's nonzero errors for m >= 2 cannot be
    least-squares residuals at those points.)
    """
    z, u = validation.curve("z_mm", z_mm, "u_mm", u_mm, min_samples=2, x_check=validation.nonnegative)
    L = _scalar("free_length_mm", validation.positive("free_length_mm", free_length_mm)) * MM
    b = _scalar("inserted_mm", validation.positive("inserted_mm", inserted_mm)) * MM
    validation.at_most("inserted_mm", b, L, "free_length_mm")
    validation.at_most("z_mm", z, L / MM, "free_length_mm")
    EI = _scalar("EI_Nm2", validation.positive("EI_Nm2", EI_Nm2))
    validation.one_of("with_tip_force", with_tip_force, (True, False))
    if isinstance(max_order, bool) or not isinstance(max_order, (int, np.integer)) or max_order < 0:
        raise ValueError(f"max_order must be a non-negative integer, got {max_order!r}")
    n_tip = int(with_tip_force)
    if max_order + 1 + n_tip > z.size:
        raise ValueError(
            f"max_order must be <= {z.size - 1 - n_tip} for {z.size} shape points "
            f"(with_tip_force={with_tip_force}), got {max_order}: the fit would be underdetermined"
        )

    a = L - b
    z_m, u_m = z * MM, u * MM

    def unit_column(shape: _LoadShape) -> np.ndarray:
        F_b, M_b = shape.resultants(a, b, L)
        return _deflection_EI(F_b, M_b, z_m, shape.integral(4, z_m, a, b)) / EI

    term_columns = [unit_column(_LoadShape((0.0,) * i + (1.0,))) for i in range(max_order + 1)]
    tip_column = [unit_column(_TIP_LOAD)] if with_tip_force else []
    fits = []
    for m in range(max_order + 1):
        design = np.column_stack(term_columns[: m + 1] + tip_column)
        scale = np.linalg.norm(design, axis=0)
        if np.any(scale == 0.0) or np.linalg.matrix_rank(design / scale) < design.shape[1]:
            raise ValueError(f"z_mm do not determine the {design.shape[1]} parameters of order {m}")
        params = lsq_linear(design / scale, u_m, lsq_solver="exact").x / scale
        error_mm = (design @ params - u_m) / MM
        tip = float(params[m + 1]) if with_tip_force else 0.0
        fits.append(
            LoadShapeFit(
                order=m,
                load=SingularityLoad(tuple(params[: m + 1]), tip, b, L),
                with_tip_force=bool(with_tip_force),
                residual_mm=float(np.sqrt(np.sum(error_mm**2))),
                mae_mm=float(np.mean(np.abs(error_mm))),
                error_std_mm=float(np.std(error_mm, ddof=1)),
            )
        )
    return fits
