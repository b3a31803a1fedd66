"""Chapter 8: intraoperative identification of the tissue stiffness K by lateral needle actuation.

Model (thesis Section 8.2, eqs. 8.1 to 8.8)
-------------------------------------------
Template setup of :mod:`needlesim.conventions` (``setup.kind = "template"``): the fixed template
clamps the needle at ``z = 0``; the tissue surface is at ``z = c``; the needle is inserted to depth
``d_K``, so its tip is at ``z = l = c + d_K``. The actuated guide at ``z = c2`` (``0 < c2 < c``)
displaces the needle sideways by ``u(c2)`` and the guide's force sensor reads ``F_l`` (same sign
as ``u(c2)``). The tissue is an elastic bed of stiffness ``K`` (N/m^2 = Pa) on ``(c, l]``; the
needle was straight before the displacement (``u_0 = 0`` in eq. 8.3). The energies are

    U_s = EI/2 integral_0^l u''^2 dz                       (8.2, needle strain energy)
    U_d = K/2  integral_c^l u^2 dz                         (8.3, tissue energy)
    V_l = F_l u(c2)                                        (8.4, guide force x displacement)

and the energy balance, with the factor corrected as explained below, gives

    K = (F_l u(c2) - EI integral_0^l u''^2 dz) / integral_c^l u^2 dz.      (8.6, corrected)

``u(c2)`` in the work term is the measured guide displacement (``guide_displacement_mm``), as in
the thesis (Section 8.4.3: the camera-measured guide displacement is inserted into 8.6), not the
value of the fitted shape at ``c2``; the latter is reported as ``fitted_guide_displacement_mm``.

The shape ``u`` comes from a piecewise polynomial ``u_hat`` fitted to the ultrasound samples
inside tissue by linear least squares under linear boundary and continuity conditions. Two shape
models are offered (``shape_model``):

* ``"thesis"`` (eqs. 8.7, 8.8): a quadratic fitted to the samples on ``(c, l]`` and a cubic on
  ``[0, c]`` fixed by ``u(0) = 0``, ``u'(0) = 0`` and continuity of ``u`` and ``u'`` at ``c``.
* ``"beam"`` (not in the thesis): the shape an Euler-Bernoulli needle can actually take. Cubics
  on ``[0, c2]`` and ``[c2, c]`` (an unloaded beam segment is a cubic), passing through the
  measured guide displacement at ``c2`` with ``u'`` and ``u''`` continuous there (the guide
  applies a force, no moment); inside tissue the quartic ``e + b s + a s^4`` (``s = z - l``),
  i.e. the free tip ``u''(l) = u'''(l) = 0``; ``u`` to ``u'''`` continuous at ``c`` (no point
  load at the entry). This leaves one coefficient to be fitted to the samples.

Why the "beam" model is far more accurate (a variational bound)
---------------------------------------------------------------
The true shape ``u`` minimises ``E(v) = EI integral_0^l v''^2 + K integral_c^l v^2`` over the
kinematically admissible shapes ``v`` (``v(0) = v'(0) = 0``, ``v(c2) = u(c2)``) and
``E(u) = F_l u(c2)`` (below). For admissible ``v = u + w`` the weak form of equilibrium gives
``E(v) = F_l u(c2) + E(w)``, so the identified value from exact ``F_l``, ``u(c2)`` and any
admissible ``v`` is

    K_id = K - E(w) / integral_c^l v^2 <= K,

an error of second order in the shape error ``w`` (Rayleigh-Ritz). The "beam" shape is admissible
by construction. The thesis's cubic is not (it does not pass through the measured ``u(c2)``; at
``d_K = 40 mm`` it misses by about 2 %), so its error is of first order and, because the bending
energy is 0.64 to 0.73 of the work (almost all of it outside tissue), amplified about three-fold
in ``K``.
Against a finite-element reference (tests/test_identification.py; ``c = 36 mm``, ``c1 = 9 mm``,
``u(c2) = -1.2 mm``, samples every 1 mm, K = 16.23 and 12.6 kPa) the "thesis" model recovers K
within +2 to +3 % at ``d_K = 20 mm``, -8 to -10 % at 30 mm and -32 to -39 % at 40 mm (the
quadratic's slope at ``c`` is wrong), the "beam" model within 0.05 % at all three depths, and
within 0.3 % with the samples quantised to 0.05 mm (thesis Section 8.4.3). The price: the "beam"
shape has a single free coefficient, so K rests mostly on ``F_l / u(c2)`` and on the model
(a rigid clamp at the template, a Winkler bed, a free tip); the samples refine it only slightly.

What is wrong in the printed thesis
-----------------------------------
(8.1) writes the equilibrium as ``U_s + U_d - V_l = 0`` with ``V_l = F_l u(c2)``, which leads to
(8.5) ``EI int u''^2 + K int u^2 - 2 F_l u(c2) = 0`` and (8.6) with ``2 F_l u(c2)``. For a linear
elastic system loaded quasi-statically the guide force grows in proportion to the displacement,
so the work done on the needle is ``integral_0^{u(c2)} F du = F_l u(c2) / 2`` (Clapeyron's
theorem), and this is what the system stores:

    EI/2 int u''^2 + K/2 int u^2 = F_l u(c2) / 2.

Equivalently, ``V_l = F_l u(c2)`` is the potential of the load, not the stored energy: the total
potential ``Pi(u) = U_s + U_d - F_l u(c2)`` is stationary at equilibrium, and since
``U_s + U_d`` is quadratic in ``u``, the variation ``u -> (1 + eps) u`` gives
``2 (U_s + U_d) - F_l u(c2) = 0``, not ``U_s + U_d - V_l = 0``. Hence (8.5) should read
``EI int u''^2 + K int u^2 - F_l u(c2) = 0`` and (8.6) the corrected form above. The printed (8.6)
returns ``K + F_l u(c2) / int u^2 = 2 K + EI int u''^2 / int u^2``, 3.8 to 4.7 times the true
K for the Section 8.4.3 geometry (the finite-element check in the tests confirms the 1/2 form to
1e-6 and refutes the printed one).

Indentation reference (thesis Section 8.4.2, eq. 8.9)
-----------------------------------------------------
The ground truth of Chapter 8 is a flat cylindrical punch of radius ``a`` pressed ``x`` into a
(semi-infinite) elastic body, ``F = 2 a x K kappa / (1 - nu^2)`` (Hayes et al.), so

    K = (1 - nu^2) F / (2 a x kappa).                                                  (8.9)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import Polynomial

from needlesim import validation
from needlesim.conventions import EI_18G_NM2, KPA, MM

SHAPE_MODELS = ("thesis", "beam")
"""Shape models for :func:`identify_stiffness_detailed` (see the module docstring)."""

INDENTER_RADIUS_MM = 2.1
"""Radius of the Chapter 8 flat cylindrical indenter, a = 2.1 mm (thesis Figure 8.6b)."""


@dataclass(frozen=True)
class _Piece:
    """Polynomial piece ``u(z) = sum_k theta_k ((z - origin) / scale)^k`` on [start, end] (SI)."""

    start: float
    end: float
    origin: float
    degree: int


def _basis_row(piece: _Piece, z: float, derivative: int, scale: float) -> np.ndarray:
    """Coefficient row of ``scale^m d^m u / dz^m`` (``m = derivative``) at ``z`` in ``piece``."""
    xi = (z - piece.origin) / scale
    row = np.zeros(piece.degree + 1)
    for power in range(derivative, piece.degree + 1):
        falling = np.prod(np.arange(power - derivative + 1, power + 1), dtype=float)
        row[power] = falling * xi ** (power - derivative)
    return row


def _shape_model(name: str, guide: float, tissue: float, tip: float, guide_displacement: float):
    """Pieces and linear conditions ``(terms, rhs)`` of a shape model; terms are
    ``(piece index, z, derivative order, sign)``. The last piece is the one inside tissue."""
    if name == "thesis":
        pieces = (_Piece(0.0, tissue, 0.0, 3), _Piece(tissue, tip, tissue, 2))
        conditions = [([(0, 0.0, 0, 1.0)], 0.0), ([(0, 0.0, 1, 1.0)], 0.0)]
        conditions += [([(0, tissue, k, 1.0), (1, tissue, k, -1.0)], 0.0) for k in (0, 1)]
        return pieces, conditions
    pieces = (_Piece(0.0, guide, 0.0, 3), _Piece(guide, tissue, guide, 3),
              _Piece(tissue, tip, tip, 4))
    conditions = [([(0, 0.0, 0, 1.0)], 0.0), ([(0, 0.0, 1, 1.0)], 0.0),
                  ([(0, guide, 0, 1.0)], guide_displacement),
                  ([(1, guide, 0, 1.0)], guide_displacement)]
    conditions += [([(0, guide, k, 1.0), (1, guide, k, -1.0)], 0.0) for k in (1, 2)]
    conditions += [([(1, tissue, k, 1.0), (2, tissue, k, -1.0)], 0.0) for k in (0, 1, 2, 3)]
    conditions += [([(2, tip, k, 1.0)], 0.0) for k in (2, 3)]
    return pieces, conditions


def _constrained_fit(pieces, conditions, z, u, scale):
    """Coefficients (one array per piece) minimising the residual of the last piece at ``z``
    subject to the linear conditions (least squares on the null space of the conditions)."""
    offsets = np.cumsum([0] + [p.degree + 1 for p in pieces])
    n = offsets[-1]
    C = np.zeros((len(conditions), n))
    r = np.zeros(len(conditions))
    for i, (terms, rhs) in enumerate(conditions):
        for index, z_at, derivative, sign in terms:
            C[i, offsets[index]:offsets[index + 1]] += sign * _basis_row(
                pieces[index], z_at, derivative, scale)
        r[i] = rhs
    inside = len(pieces) - 1
    A = np.zeros((len(z), n))
    A[:, offsets[inside]:] = np.array([_basis_row(pieces[inside], zk, 0, scale) for zk in z])
    particular = np.linalg.lstsq(C, r, rcond=None)[0]
    _, singular, vt = np.linalg.svd(C)
    null = vt[np.sum(singular > 1e-12 * singular[0]):].T
    free = np.linalg.lstsq(A @ null, u - A @ particular, rcond=None)[0]
    theta = particular + null @ free
    return [theta[offsets[i]:offsets[i + 1]] for i in range(len(pieces))], A @ theta - u


def _integrals(piece: _Piece, theta: np.ndarray, scale: float) -> tuple[float, float]:
    """``integral u''^2 dz`` [1/m] and ``integral u^2 dz`` [m^3] over the piece (SI)."""
    p = Polynomial(theta)
    lo, hi = (piece.start - piece.origin) / scale, (piece.end - piece.origin) / scale
    curvature = (p.deriv(2) ** 2).integ()
    square = (p**2).integ()
    return (curvature(hi) - curvature(lo)) / scale**3, (square(hi) - square(lo)) * scale


@dataclass(frozen=True)
class StiffnessIdentification:
    """Result of :func:`identify_stiffness_detailed`.

    * ``stiffness_kPa``: identified K [kPa] (corrected eq. 8.6).
    * ``shape_model``: the shape model used (one of :data:`SHAPE_MODELS`).
    * ``breakpoints_mm``: piece boundaries ``(0, c, l)`` ("thesis") or ``(0, c2, c, l)`` ("beam")
      [mm from the template].
    * ``coefficients_mm``: one array per piece, ascending powers of ``z_mm``:
      ``u_mm = sum_k coefficients_mm[i][k] * z_mm**k`` on piece ``i`` (the thesis's
      ``a = [a3 a2 a1 a0]`` of eq. 8.8 is ``coefficients_mm[0][::-1]`` in mm units).
    * ``strain_energy_J``: ``U_s`` (8.2) of the fitted shape; ``tissue_energy_J``: ``U_d`` (8.3)
      with the identified K; ``work_J``: ``V_l = F_l u(c2)`` (8.4) with the measured ``u(c2)``.
      By construction ``U_s + U_d = V_l / 2`` (module docstring).
    * ``residual_sum_squares_mm2``: sum of squared fit residuals inside tissue [mm^2].
    * ``fitted_guide_displacement_mm``: the fitted shape at ``c2`` [mm] (equals the measured
      displacement for "beam").
    """

    stiffness_kPa: float
    shape_model: str
    breakpoints_mm: tuple[float, ...]
    coefficients_mm: tuple[np.ndarray, ...]
    strain_energy_J: float
    tissue_energy_J: float
    work_J: float
    residual_sum_squares_mm2: float
    fitted_guide_displacement_mm: float

    def shape_mm(self, z_mm) -> np.ndarray | float:
        """Fitted deflection ``u_hat`` [mm] at ``z_mm`` [mm from the template], 0 <= z_mm <= l."""
        z_mm = validation.nonnegative("z_mm", z_mm)
        validation.at_most("z_mm", z_mm, self.breakpoints_mm[-1], "tissue_mm + inserted_mm")
        index = np.clip(np.searchsorted(self.breakpoints_mm, z_mm, side="left") - 1,
                        0, len(self.coefficients_mm) - 1)
        values = np.choose(index, [np.polynomial.polynomial.polyval(z_mm, coef)
                                   for coef in self.coefficients_mm])
        return float(values) if values.ndim == 0 else values


def _scalar(name: str, value, check=validation.finite) -> float:
    array = check(name, value)
    if array.ndim != 0:
        raise ValueError(f"{name} must be a scalar, got an array of shape {array.shape}")
    return float(array)


def identify_stiffness_detailed(z_mm, u_mm, force_N, guide_displacement_mm, guide_mm, tissue_mm,
                                inserted_mm, EI_Nm2=EI_18G_NM2, *,
                                shape_model="thesis") -> StiffnessIdentification:
    """Identify the tissue stiffness K from a lateral guide displacement (thesis Section 8.2).

    Args:
        z_mm: positions of the needle-shape samples inside tissue [mm from the template], 1-D,
            each in ``(tissue_mm, tissue_mm + inserted_mm]``, at least 3 distinct values.
        u_mm: measured lateral deflection at ``z_mm`` [mm], same shape, not all zero.
        force_N: lateral guide force ``F_l`` [N], nonzero, same sign as the displacement.
        guide_displacement_mm: measured guide displacement ``u(c2)`` [mm], nonzero.
        guide_mm: template to actuated guide ``c2`` [mm], ``0 < guide_mm < tissue_mm``.
        tissue_mm: template to tissue surface ``c`` [mm], > 0.
        inserted_mm: insertion depth ``d_K`` [mm], > 0.
        EI_Nm2: flexural rigidity [N m^2], > 0 (default: the 18G needle).
        shape_model: "thesis" (eqs. 8.7, 8.8) or "beam" (admissible beam shape, far more
            accurate; see the module docstring for both and their accuracy).

    Returns:
        :class:`StiffnessIdentification`.

    Raises:
        ValueError naming the offending argument; naming ``force_N`` also when the work
        ``F_l u(c2)`` does not exceed the needle's bending energy term (K would be <= 0).
    """
    shape_model = validation.one_of("shape_model", shape_model, SHAPE_MODELS)
    z_mm, u_mm = validation.curve("z_mm", z_mm, "u_mm", u_mm)
    force = _scalar("force_N", force_N)
    displacement_mm = _scalar("guide_displacement_mm", guide_displacement_mm)
    guide_mm = _scalar("guide_mm", guide_mm, validation.positive)
    tissue_mm = _scalar("tissue_mm", tissue_mm, validation.positive)
    inserted_mm = _scalar("inserted_mm", inserted_mm, validation.positive)
    rigidity = _scalar("EI_Nm2", EI_Nm2, validation.positive)
    if displacement_mm == 0:
        raise ValueError("guide_displacement_mm must be nonzero, got 0.0")
    if not force * displacement_mm > 0:
        raise ValueError(f"force_N must be nonzero with the sign of guide_displacement_mm, "
                         f"got force_N={force!r}, guide_displacement_mm={displacement_mm!r}")
    if not guide_mm < tissue_mm:
        raise ValueError(f"guide_mm must be < tissue_mm, got {guide_mm!r} >= {tissue_mm!r}")
    tip_mm = tissue_mm + inserted_mm
    if not np.all((z_mm > tissue_mm) & (z_mm <= tip_mm * (1 + 1e-12))):  # rounding at the tip
        raise ValueError(f"z_mm must lie in (tissue_mm, tissue_mm + inserted_mm] = "
                         f"({tissue_mm!r}, {tip_mm!r}], got values from {float(z_mm.min())!r} "
                         f"to {float(z_mm.max())!r}")
    if np.unique(z_mm).size < 3:
        raise ValueError(f"z_mm must hold at least 3 distinct positions inside tissue, "
                         f"got {np.unique(z_mm).size}")
    if not np.any(u_mm != 0):
        raise ValueError("u_mm must not be all zero (the displacement must deflect the needle "
                         "inside tissue)")

    guide, tissue, tip = guide_mm * MM, tissue_mm * MM, tip_mm * MM
    displacement = displacement_mm * MM
    pieces, conditions = _shape_model(shape_model, guide, tissue, tip, displacement)
    thetas, residual = _constrained_fit(pieces, conditions, z_mm * MM, u_mm * MM, tip)
    curvature = sum(_integrals(p, t, tip)[0] for p, t in zip(pieces, thetas))
    square = _integrals(pieces[-1], thetas[-1], tip)[1]
    if not square > 0:
        raise ValueError("u_mm gives a fitted shape that vanishes inside tissue")
    work = force * displacement
    bending = rigidity * curvature
    if not work > bending:
        raise ValueError(f"force_N is too small for the measured shape: the work "
                         f"F_l u(c2) = {work:.4g} J does not exceed EI int u''^2 = "
                         f"{bending:.4g} J (K would be <= 0)")
    stiffness = (work - bending) / square

    coefficients = tuple(
        Polynomial(theta)(Polynomial([-p.origin / tip, MM / tip])).coef / MM
        for p, theta in zip(pieces, thetas))
    breakpoints = tuple(b / MM for b in [p.start for p in pieces] + [pieces[-1].end])
    guide_piece = pieces[0]
    fitted_guide = Polynomial(thetas[0])((guide - guide_piece.origin) / tip) / MM
    return StiffnessIdentification(
        stiffness_kPa=float(stiffness / KPA),
        shape_model=shape_model,
        breakpoints_mm=breakpoints,
        coefficients_mm=coefficients,
        strain_energy_J=float(bending / 2),
        tissue_energy_J=float(stiffness * square / 2),
        work_J=float(work),
        residual_sum_squares_mm2=float(np.sum((residual / MM) ** 2)),
        fitted_guide_displacement_mm=float(fitted_guide),
    )


def identify_stiffness(z_mm, u_mm, force_N, guide_displacement_mm, guide_mm, tissue_mm,
                       inserted_mm, EI_Nm2=EI_18G_NM2, *, shape_model="thesis") -> float:
    """Identified tissue stiffness K [kPa]; see :func:`identify_stiffness_detailed` (same
    arguments) for the units, the checks and the shape models."""
    return identify_stiffness_detailed(z_mm, u_mm, force_N, guide_displacement_mm, guide_mm,
                                       tissue_mm, inserted_mm, EI_Nm2,
                                       shape_model=shape_model).stiffness_kPa


def indentation_modulus(force_N, indentation_mm, indenter_radius_mm=INDENTER_RADIUS_MM,
                        poisson=0.5, kappa=1.0):
    """Young's modulus from a flat-punch indentation, eq. (8.9): ``(1 - nu^2) F / (2 a x kappa)``.

    Args:
        force_N: indentation force ``F`` [N], >= 0.
        indentation_mm: indentation depth ``x`` [mm], > 0.
        indenter_radius_mm: punch radius ``a`` [mm], > 0 (default 2.1 mm, thesis Figure 8.6b).
        poisson: Poisson's ratio ``nu``, -1 < nu <= 0.5 (default 0.5: incompressible tissue).
        kappa: finite-thickness correction, > 0 (1 for a semi-infinite body).

    All arguments broadcast against each other.

    Returns:
        K [kPa], a float for scalar arguments, else an array of the broadcast shape.

    Raises:
        ValueError naming the offending argument.
    """
    force = validation.nonnegative("force_N", force_N)
    depth = validation.positive("indentation_mm", indentation_mm) * MM
    radius = validation.positive("indenter_radius_mm", indenter_radius_mm) * MM
    nu = validation.finite("poisson", poisson)
    if not np.all((nu > -1) & (nu <= 0.5)):
        raise ValueError(f"poisson must be in (-1, 0.5], got {nu.ravel()[:3].tolist()}")
    kappa = validation.positive("kappa", kappa)
    validation.same_shape(force_N=force, indentation_mm=depth, indenter_radius_mm=radius,
                          poisson=nu, kappa=kappa)
    modulus = (1 - nu**2) * force / (2 * radius * depth * kappa) / KPA
    return float(modulus) if modulus.ndim == 0 else modulus
