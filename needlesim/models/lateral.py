"""Chapter 5 (Section 5.3, Figure 5.2): template-clamped needle pushed sideways by the guide.

Model
-----
Setup of thesis Section 2.2, axes, signs and depth as in :mod:`needlesim.conventions`
(``setup.kind = "template"``): the fixed template clamps the needle at ``z = 0``; the actuated guide
applies a lateral point load ``F_l`` at ``z = c2``; the tissue surface is at ``z = c = c1 + c2``
(``c1``: guide to tissue); the tip is at ``z = l = c + d`` (``d``: insertion depth). The tissue
acts on the inserted part ``(c, l]`` with a uniform load ``-q_t`` (``q_t > 0`` pushes toward
``-y``). The Euler-Bernoulli beam equation is thesis eq. (5.1),

    EI u''''(z) = F_l <z - c2>^-1 - q_t <z - c>^0,

with the clamp ``u(0) = u'(0) = 0`` and the free tip ``u''(l) = u'''(l) = 0``. Integrating four
times (Macaulay brackets ``<x>^n``, zero for ``x <= 0``) gives, for ``0 <= z <= l``,

    EI u(z) = F_l [3 c2 z^2 - z^3 + <z - c2>^3] / 6
              - q_t [6 d (c + l) z^2 - 4 d z^3 + <z - c>^4] / 24,                       (A)

i.e. the superposition of the textbook cantilever under a point load at ``c2`` and under a uniform
load over ``(c, l]``.

What is wrong in the printed thesis
-----------------------------------
* Eqs. (5.5) to (5.7) are the global equilibrium of the needle written three times: (5.5) the
  force balance, (5.6) the moment balance about the clamp, (5.7) the moment balance about the
  tissue surface ``z = c``. Written with consistent signs, (5.7) = (5.6) - c x (5.5), so the 3x3
  system (5.8) for ``(F_R, M_R, q_t)`` is singular: statics cannot determine ``q_t``. The printed
  (5.8) only looks solvable because the signs of the loads and reactions are not used
  consistently across (5.5) to (5.7) (no single sign convention for ``F_R``, ``M_R`` makes all
  three hold with the same ``F_l`` and ``q_t``) and because row 2 is dimensionally
  inconsistent: dividing (5.6) by ``c2`` turns ``q_t (c^2 - l^2) / 2`` (N m) into
  ``q_t (c^2 - l^2) / (2 c2)`` (N), but the print keeps the undivided term, so the row mixes N and
  N m.
* The intermediate integrals carry slips as well, which is why this module uses (A), derived
  directly from (5.1): in (5.2) the ``F_l`` and ``q_t`` terms have the same sign although they
  enter (5.1) with opposite signs, (5.3) and (5.4) inherit this, and in (5.4) the coefficients
  ``-c2 z^2 / 2`` and ``6 (l - c) z^3`` should read ``-12 c2 z^2`` and ``4 (l - c) z^3`` (inside
  the ``1/(24 EI)``). With these two coefficients fixed and the sign of its ``F_l`` term flipped,
  (5.4) equals (A). (5.6) also loses the factor ``1/c2`` and a sign on its ``q_t`` term when it
  is solved for ``F_l``.

Closure for the tissue load (deviation from the thesis)
-------------------------------------------------------
The thesis describes ``q_t`` as "the reaction load enacted by tissue onto the needle caused by
the displacement" and takes it uniform; it gives no relation that fixes its size. We close the
model with the lowest-order (uniform) version of a displacement-proportional, elastic-bed tissue
reaction (the tissue model of Chapters 6 to 8): the uniform load equals the average spring force
of a bed of stiffness ``K`` (N/m^2 = Pa) over the inserted part,

    q_t = K * mean(u over (c, l]) = (K / d) * integral_c^l u dz.                           (B)

``u`` in (A) is linear in ``F_l`` and ``q_t``, so (B) is one linear equation for ``q_t``. With the
mean values over ``(c, l]`` of the two bracketed unit shapes of (A) (point load, uniform load)

    p = c2^2 [3 (c + l) - 2 c2] / 12,      r = d [(c + l)^3 + d^3 / 5] / 24,

(B) reads ``q_t d = K d (F_l p - q_t r) / EI``, hence

    q_t = F_l p / (EI / K + r).                                                             (C)

``K = 0`` gives the bare cantilever (``q_t = 0``); ``K -> inf`` (rigid tissue) gives
``q_t = F_l p / r``, for which the mean in-tissue displacement is zero (the needle still moves
inside the tissue; only a point-wise bed would pin it). The default ``K = 11 kPa`` is the
stiffness of the Chapter 5 phantom (thesis Section 5.4.1). With it, ``c = 50 mm``, ``c1 = 9 mm``
and ``F_l = -2.5 N`` the tip slope is -0.091, -0.055, -0.028 rad at ``d = 10, 20, 30 mm``: the
heading change shrinks with depth, the finding of thesis Figure 5.2b. For much stiffer tissue
(100 kPa: +0.007 rad at 20 mm) the tip slope changes sign, the tissue acting as a fulcrum.

Clamp reactions
---------------
``F_R`` and ``M_R`` are the force and moment the template exerts ON the needle at ``z = 0``,
with the moment counted positive in the sense of the moment about the clamp of a ``+y`` force at
``z > 0`` (``M = P z``, as in :mod:`needlesim.conventions`). Force and moment equilibrium:

    F_R + F_l - q_t d = 0,          M_R + F_l c2 - q_t d (c + d / 2) = 0,

so ``F_R = EI u'''(0)`` and ``M_R = -EI u''(0)``. They are the negatives of the base-sensor
resultants ``F_b, M_b`` of :mod:`needlesim.conventions` for the loads ``F_l`` and ``-q_t``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from needlesim import validation
from needlesim.conventions import EI_18G_NM2, KPA, MM

PHANTOM_STIFFNESS_KPA = 11.0
"""Stiffness of the Chapter 5 Plastisol phantom, 11 kPa (thesis Section 5.4.1)."""


def _macaulay(x: np.ndarray, power: int) -> np.ndarray:
    """``<x>^power`` for ``power >= 0``: ``x**power`` where ``x > 0``, else 0."""
    return np.where(x > 0, np.maximum(x, 0.0) ** power, 0.0)


def _unit_shapes(z, guide, tissue, depth):
    """Deflection and slope of (A) per unit ``F_l / EI`` and per unit ``q_t / EI`` (SI)."""
    tip = tissue + depth
    point = (3 * guide * z**2 - z**3 + _macaulay(z - guide, 3)) / 6
    point_slope = (6 * guide * z - 3 * z**2 + 3 * _macaulay(z - guide, 2)) / 6
    patch = (6 * depth * (tissue + tip) * z**2 - 4 * depth * z**3 + _macaulay(z - tissue, 4)) / 24
    patch_slope = (12 * depth * (tissue + tip) * z - 12 * depth * z**2
                   + 4 * _macaulay(z - tissue, 3)) / 24
    return point, point_slope, patch, patch_slope


def _stiffness_Pa(stiffness_kPa) -> np.ndarray:
    """Tissue stiffness in Pa; ValueError unless every entry is >= 0 (``math.inf`` allowed)."""
    try:
        stiffness = np.asarray(stiffness_kPa, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"stiffness_kPa must be a real number or array of numbers, "
                         f"got {stiffness_kPa!r}") from None
    if not np.all(stiffness >= 0):  # also rejects NaN
        raise ValueError(f"stiffness_kPa must be >= 0 (math.inf for rigid tissue), "
                         f"got {stiffness.ravel()[:3].tolist()}")
    return stiffness * KPA


def _scalar_or_array(value: np.ndarray):
    return float(value) if np.ndim(value) == 0 else value


@dataclass(frozen=True)
class LateralLoadSolution:
    """Solution of the Section 5.3 model for one set (or a broadcast array) of parameters.

    The input fields echo the arguments of :func:`solve_lateral_load`. ``q_t_N_per_m`` is the
    uniform tissue reaction of the module docstring (signed; the load on the needle is
    ``-q_t_N_per_m`` over the inserted part). ``F_R_N`` and ``M_R_Nm`` are the clamp reactions on
    the needle (sign convention in the module docstring). ``tip_deflection_mm`` and
    ``tip_slope_rad`` are ``u(l)`` and ``u'(l)``. Fields are floats for scalar inputs and arrays
    of the broadcast parameter shape otherwise.
    """

    depth_mm: float | np.ndarray
    force_N: float | np.ndarray
    guide_mm: float | np.ndarray
    tissue_mm: float | np.ndarray
    stiffness_kPa: float | np.ndarray
    EI_Nm2: float | np.ndarray
    q_t_N_per_m: float | np.ndarray
    F_R_N: float | np.ndarray
    M_R_Nm: float | np.ndarray
    tip_deflection_mm: float | np.ndarray
    tip_slope_rad: float | np.ndarray

    def shape(self, z_mm) -> np.ndarray:
        """Needle deflection ``u`` [mm] at positions ``z_mm`` [mm] from the template.

        ``0 <= z_mm <= tissue_mm + depth_mm``; ``z_mm`` broadcasts against the parameter shape
        (for array parameters of shape ``S`` pass e.g. ``z_mm[:, None]`` to get ``(n,) + S``).
        """
        z_mm = validation.nonnegative("z_mm", z_mm)
        validation.same_shape(z_mm=z_mm, depth_mm=self.depth_mm)
        validation.at_most("z_mm", z_mm, np.asarray(self.tissue_mm) + self.depth_mm,
                           "tissue_mm + depth_mm")
        point, _, patch, _ = _unit_shapes(z_mm * MM, np.asarray(self.guide_mm) * MM,
                                          np.asarray(self.tissue_mm) * MM,
                                          np.asarray(self.depth_mm) * MM)
        return (self.force_N * point - self.q_t_N_per_m * patch) / self.EI_Nm2 / MM


def solve_lateral_load(depth_mm, force_N, guide_mm, tissue_mm,
                       stiffness_kPa=PHANTOM_STIFFNESS_KPA,
                       EI_Nm2=EI_18G_NM2) -> LateralLoadSolution:
    """Solve the Section 5.3 model: tissue reaction, clamp reactions, tip deflection and slope.

    Args:
        depth_mm: insertion depth ``d`` [mm], > 0.
        force_N: lateral guide force ``F_l`` [N], signed as in :mod:`needlesim.conventions`.
        guide_mm: template to actuated guide ``c2`` [mm], ``0 < guide_mm < tissue_mm``.
        tissue_mm: template to tissue surface ``c = c1 + c2`` [mm].
        stiffness_kPa: tissue stiffness ``K`` of the closure (B) [kPa], >= 0; ``math.inf`` is the
            rigid-tissue limit. Default: the Chapter 5 phantom, 11 kPa.
        EI_Nm2: flexural rigidity [N m^2], > 0. Default: the 18G needle.

    All arguments broadcast against each other (e.g. an array of depths).

    Returns:
        :class:`LateralLoadSolution`; its ``shape(z_mm)`` gives the deflection.

    Raises:
        ValueError naming the offending argument.
    """
    depth_mm = validation.positive("depth_mm", depth_mm)
    force = validation.finite("force_N", force_N)
    guide_mm = validation.positive("guide_mm", guide_mm)
    tissue_mm = validation.positive("tissue_mm", tissue_mm)
    if not np.all(guide_mm < tissue_mm):
        raise ValueError(f"guide_mm must be < tissue_mm, got guide_mm={guide_mm!r}, "
                         f"tissue_mm={tissue_mm!r}")
    stiffness = _stiffness_Pa(stiffness_kPa)
    rigidity = validation.positive("EI_Nm2", EI_Nm2)
    validation.same_shape(depth_mm=depth_mm, force_N=force, guide_mm=guide_mm,
                          tissue_mm=tissue_mm, stiffness_kPa=stiffness, EI_Nm2=rigidity)
    depth, guide, tissue = depth_mm * MM, guide_mm * MM, tissue_mm * MM

    tip = tissue + depth
    point_mean = guide**2 * (3 * (tissue + tip) - 2 * guide) / 12  # p of (C)
    patch_mean = depth * ((tissue + tip) ** 3 + depth**3 / 5) / 24  # r of (C)
    with np.errstate(divide="ignore"):
        bed_term = rigidity / stiffness  # EI / K: inf for K = 0, 0 for K = inf
    q_t = force * point_mean / (bed_term + patch_mean)

    point, point_slope, patch, patch_slope = _unit_shapes(tip, guide, tissue, depth)
    tissue_force = q_t * depth
    return LateralLoadSolution(
        depth_mm=_scalar_or_array(depth_mm),
        force_N=_scalar_or_array(force),
        guide_mm=_scalar_or_array(guide_mm),
        tissue_mm=_scalar_or_array(tissue_mm),
        stiffness_kPa=_scalar_or_array(np.asarray(stiffness_kPa, dtype=float)),
        EI_Nm2=_scalar_or_array(rigidity),
        q_t_N_per_m=_scalar_or_array(q_t),
        F_R_N=_scalar_or_array(tissue_force - force),
        M_R_Nm=_scalar_or_array(tissue_force * (tissue + depth / 2) - force * guide),
        tip_deflection_mm=_scalar_or_array((force * point - q_t * patch) / rigidity / MM),
        tip_slope_rad=_scalar_or_array((force * point_slope - q_t * patch_slope) / rigidity),
    )


def needle_shape(z_mm, depth_mm, force_N, guide_mm, tissue_mm,
                 stiffness_kPa=PHANTOM_STIFFNESS_KPA, EI_Nm2=EI_18G_NM2) -> np.ndarray:
    """Needle deflection ``u`` [mm] of the Section 5.3 model at ``z_mm`` [mm] from the template.

    ``0 <= z_mm <= tissue_mm + depth_mm``; the other arguments as in :func:`solve_lateral_load`.
    Thin wrapper: ``solve_lateral_load(...).shape(z_mm)``.
    """
    return solve_lateral_load(depth_mm, force_N, guide_mm, tissue_mm, stiffness_kPa,
                              EI_Nm2).shape(z_mm)
