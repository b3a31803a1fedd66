"""Tests of needlesim.models.identification (thesis Chapter 8, eqs. 8.1 to 8.9).

Reference: a finite-element Euler-Bernoulli beam written here (Hermite cubic elements, element
matrices by 4-point Gauss quadrature), clamped at the template z = 0, on an elastic bed of
stiffness K over (c, l], its guide node at c2 moved by a prescribed displacement; the reaction at
that node is the guide force F_l. The FE model itself is checked against the closed-form
cantilever (K = 0) and for mesh convergence.

Geometry of thesis Section 8.4.3 / 6.4: c = 36 mm, c1 = 9 mm (c2 = 27 mm), u(c2) = -1.2 mm,
d_K = 20, 30, 40 mm, K = 16.23 kPa (tissue 1) and 12.61 kPa (tissue 2), shape sampled every 1 mm.
Measured recovery of K (identified / true - 1) with exact samples:

    d_K [mm]        20              30               40
    "thesis"   +2.2 % / +3.2 %  -10.3 % / -7.9 %  -38.6 % / -31.7 %   (K = 16.23 / 12.6 kPa)
    "beam"     -0.00 % / -0.00 %  -0.01 % / -0.01 %  -0.01 % / -0.02 %

With 0.05 mm quantisation (random grid offset, 100 seeded draws) "beam" stays within 0.25 %
(mean -0.02 to -0.05 %); "thesis" scatters by 7 to 23 % (1 sd) around its bias. What limits the
"thesis" model: its cubic outside tissue misses the guide displacement (u_hat(c2) = -1.18 to
-1.23 mm) and the quadratic's slope at the entry is off (by 27 % at 40 mm), while the bending
energy outside tissue is 2/3 of the work, so errors in it are amplified about three-fold in K.
"""

import numpy as np
import pytest
from scipy.integrate import quad

from needlesim.conventions import EI_18G_NM2, KPA, MM
from needlesim.models.identification import (
    identify_stiffness,
    identify_stiffness_detailed,
    indentation_modulus,
)

EI = EI_18G_NM2
TISSUE_MM, GUIDE_MM = 36.0, 27.0  # c = 36 mm, c1 = 9 mm (thesis Section 6.4 / Figure 8.1)
DISPLACEMENT_MM = -1.2  # thesis Section 8.4.3
K_TISSUE_1_KPA, K_TISSUE_2_KPA = 16.23, 12.61  # thesis Section 8.4.2 (indentation)

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(4)


def _hermite(s, length):
    """Hermite cubic shape functions and their second derivatives on an element, s in [0, 1]."""
    n = np.array([1 - 3 * s**2 + 2 * s**3, length * (s - 2 * s**2 + s**3),
                  3 * s**2 - 2 * s**3, length * (s**3 - s**2)])
    n2 = np.array([-6 + 12 * s, length * (-4 + 6 * s), 6 - 12 * s, length * (6 * s - 2)])
    return n, n2 / length**2


class BeamOnBed:
    """FE solution (SI) of the clamped needle on an elastic bed, guide node displaced."""

    def __init__(self, guide, tissue, tip, stiffness, displacement, step=1e-3):
        nodes = [0.0]
        for a, b in ((0.0, guide), (guide, tissue), (tissue, tip)):
            count = max(1, int(np.ceil((b - a) / step)))
            nodes += list(np.linspace(a, b, count + 1)[1:])
        self.x = np.array(nodes)
        self.tissue, self.stiffness = tissue, stiffness
        matrix = np.zeros((2 * len(self.x), 2 * len(self.x)))
        for e in range(len(self.x) - 1):
            length = self.x[e + 1] - self.x[e]
            bed = stiffness if self.x[e] >= tissue - 1e-12 else 0.0
            block = np.zeros((4, 4))
            for g, w in zip((_GAUSS_X + 1) / 2, _GAUSS_W / 2):
                n, n2 = _hermite(g, length)
                block += w * length * (EI * np.outer(n2, n2) + bed * np.outer(n, n))
            matrix[2 * e:2 * e + 4, 2 * e:2 * e + 4] += block
        guide_dof = 2 * int(np.argmin(abs(self.x - guide)))
        free = [i for i in range(2, len(matrix)) if i != guide_dof]
        self.dofs = np.zeros(len(matrix))
        self.dofs[guide_dof] = displacement
        self.dofs[free] = np.linalg.solve(matrix[np.ix_(free, free)],
                                          -matrix[free, guide_dof] * displacement)
        self.force = (matrix @ self.dofs)[guide_dof]
        self.displacement = displacement

    def _element(self, z):
        e = np.clip(np.searchsorted(self.x, z) - 1, 0, len(self.x) - 2)
        length = self.x[e + 1] - self.x[e]
        return e, (z - self.x[e]) / length, length

    def shape(self, z):
        e, s, length = self._element(np.asarray(z, dtype=float))
        n, _ = _hermite(s, length)
        return sum(n[k] * self.dofs[2 * e + k] for k in range(4))

    def integrals(self):
        """(integral_0^l u''^2 dz, integral_c^l u^2 dz) by Gauss quadrature per element."""
        curvature = square = 0.0
        for e in range(len(self.x) - 1):
            length = self.x[e + 1] - self.x[e]
            for g, w in zip((_GAUSS_X + 1) / 2, _GAUSS_W / 2):
                n, n2 = _hermite(g, length)
                local = self.dofs[2 * e:2 * e + 4]
                curvature += w * length * (n2 @ local) ** 2
                if self.x[e] >= self.tissue - 1e-12:
                    square += w * length * (n @ local) ** 2
        return curvature, square


def _case(depth_mm, stiffness_kPa):
    tissue, guide = TISSUE_MM * MM, GUIDE_MM * MM
    beam = BeamOnBed(guide, tissue, tissue + depth_mm * MM, stiffness_kPa * KPA,
                     DISPLACEMENT_MM * MM)
    z_mm = np.arange(TISSUE_MM + 1.0, TISSUE_MM + depth_mm + 1e-9, 1.0)  # US every 1 mm
    return beam, z_mm, beam.shape(z_mm * MM) / MM


def _identify(z_mm, u_mm, beam, depth_mm, **kwargs):
    return identify_stiffness_detailed(z_mm, u_mm, beam.force, DISPLACEMENT_MM, GUIDE_MM,
                                       TISSUE_MM, depth_mm, **kwargs)


# --- the reference itself -------------------------------------------------------------------------

def test_fe_reference_is_the_closed_form_cantilever_without_tissue():
    guide, tip = GUIDE_MM * MM, (TISSUE_MM + 30) * MM
    beam = BeamOnBed(guide, TISSUE_MM * MM, tip, 0.0, DISPLACEMENT_MM * MM)
    delta = DISPLACEMENT_MM * MM
    assert beam.force == pytest.approx(3 * EI * delta / guide**3, rel=1e-9)
    # beyond the load the cantilever is straight with the slope 3 delta / (2 c2)
    assert beam.shape(tip) == pytest.approx(delta + 1.5 * delta / guide * (tip - guide), rel=1e-9)


def test_fe_reference_is_mesh_converged():
    # (much finer meshes lose digits to the conditioning of the dense solve, ~h^-4)
    coarse = BeamOnBed(0.027, 0.036, 0.076, 16.23e3, -1.2e-3, step=2e-3)
    fine = BeamOnBed(0.027, 0.036, 0.076, 16.23e3, -1.2e-3, step=1e-3)
    assert coarse.force == pytest.approx(fine.force, rel=1e-7)
    assert coarse.shape(0.076) == pytest.approx(fine.shape(0.076), rel=1e-7)


# --- energy balance: Clapeyron's 1/2 versus the printed eq. (8.5) ---------------------------------

@pytest.mark.parametrize("depth_mm", [20.0, 40.0])
def test_energy_balance_has_clapeyrons_factor_one_half(depth_mm):
    beam, _, _ = _case(depth_mm, K_TISSUE_1_KPA)
    curvature, square = beam.integrals()
    stored_twice = EI * curvature + beam.stiffness * square
    work = beam.force * beam.displacement
    assert stored_twice == pytest.approx(work, rel=1e-6)  # EI int u''^2 + K int u^2 = F u(c2)
    assert stored_twice / (2 * work) == pytest.approx(0.5, rel=1e-6)  # printed (8.5) fails
    # the printed (8.6) returns 2 K + EI int u''^2 / int u^2, several times K
    printed = (2 * work - EI * curvature) / square
    assert printed / beam.stiffness > 3


def test_clapeyron_closed_form_cantilever():
    # point load F at c2 of a cantilever: u = F z^2 (3 c2 - z) / (6 EI), u(c2) = F c2^3 / (3 EI)
    c2, force = 0.027, -2.0
    curvature = quad(lambda z: (force * (c2 - z) / EI) ** 2, 0, c2)[0]
    assert EI * curvature == pytest.approx(force * force * c2**3 / (3 * EI), rel=1e-12)


# --- recovery of K against the FE reference -------------------------------------------------------

@pytest.mark.parametrize("stiffness_kPa", [K_TISSUE_1_KPA, K_TISSUE_2_KPA])
@pytest.mark.parametrize("depth_mm", [20.0, 30.0, 40.0])
def test_beam_shape_model_recovers_stiffness(depth_mm, stiffness_kPa):
    beam, z_mm, u_mm = _case(depth_mm, stiffness_kPa)
    result = _identify(z_mm, u_mm, beam, depth_mm, shape_model="beam")
    assert result.stiffness_kPa == pytest.approx(stiffness_kPa, rel=1e-3)  # measured <= 2e-4
    assert result.fitted_guide_displacement_mm == pytest.approx(DISPLACEMENT_MM, rel=1e-12)
    # the fitted shape's bending energy is that of the exact shape (second-order accurate)
    curvature, _ = beam.integrals()
    assert result.strain_energy_J == pytest.approx(EI * curvature / 2, rel=1e-3)
    assert identify_stiffness(z_mm, u_mm, beam.force, DISPLACEMENT_MM, GUIDE_MM, TISSUE_MM,
                              depth_mm, shape_model="beam") == result.stiffness_kPa


# measured "thesis" errors (table in the module docstring) with a margin of about 1 %
THESIS_BOUNDS = {20.0: (0.0, 0.045), 30.0: (-0.115, -0.07), 40.0: (-0.40, -0.30)}


@pytest.mark.parametrize("stiffness_kPa", [K_TISSUE_1_KPA, K_TISSUE_2_KPA])
@pytest.mark.parametrize("depth_mm", [20.0, 30.0, 40.0])
def test_thesis_shape_model_accuracy(depth_mm, stiffness_kPa):
    beam, z_mm, u_mm = _case(depth_mm, stiffness_kPa)
    error = identify_stiffness(z_mm, u_mm, beam.force, DISPLACEMENT_MM, GUIDE_MM, TISSUE_MM,
                               depth_mm) / stiffness_kPa - 1
    low, high = THESIS_BOUNDS[depth_mm]
    assert low < error < high


@pytest.mark.parametrize("depth_mm", [20.0, 30.0, 40.0])
def test_beam_model_with_quantised_samples_and_the_variational_bound(depth_mm):
    # 0.05 mm ultrasound pixel quantisation (thesis Section 8.4.3), random grid offset, seeded
    beam, z_mm, u_mm = _case(depth_mm, K_TISSUE_1_KPA)
    rng = np.random.default_rng(8)
    for _ in range(20):
        quantised = np.round((u_mm + rng.uniform(-0.025, 0.025)) / 0.05) * 0.05
        k = _identify(z_mm, quantised, beam, depth_mm, shape_model="beam").stiffness_kPa
        assert k == pytest.approx(K_TISSUE_1_KPA, rel=0.01)  # measured <= 0.25 %
        # any admissible shape gives K_id = K - E(w) / int v^2 <= K (module docstring)
        assert k <= K_TISSUE_1_KPA * (1 + 1e-6)


# --- the thesis's piecewise polynomial (eqs. 8.7, 8.8) --------------------------------------------

def _outside_cubic(tissue, value, slope):
    """Cubic A z^2 + B z^3 with u(0) = u'(0) = 0 and the given u(c), u'(c), solved by hand."""
    return (3 * value - tissue * slope) / tissue**2, (tissue * slope - 2 * value) / tissue**3


def test_thesis_pieces_satisfy_boundary_conditions_and_fit():
    beam, z_mm, u_mm = _case(30.0, K_TISSUE_1_KPA)
    result = _identify(z_mm, u_mm, beam, 30.0)
    outside, inside = (np.polynomial.Polynomial(c) for c in result.coefficients_mm)
    assert result.breakpoints_mm == (0.0, TISSUE_MM, TISSUE_MM + 30.0)
    assert len(outside.coef) == 4 and len(inside.coef) == 3
    np.testing.assert_allclose(inside.coef[::-1], np.polyfit(z_mm, u_mm, 2), rtol=1e-8)
    assert abs(outside(0.0)) < 1e-12 and abs(outside.deriv()(0.0)) < 1e-12
    assert outside(TISSUE_MM) == pytest.approx(inside(TISSUE_MM), rel=1e-12)
    assert outside.deriv()(TISSUE_MM) == pytest.approx(inside.deriv()(TISSUE_MM), rel=1e-10)
    a, b = _outside_cubic(TISSUE_MM, inside(TISSUE_MM), inside.deriv()(TISSUE_MM))
    np.testing.assert_allclose(outside.coef[2:], [a, b], rtol=1e-10)
    assert result.residual_sum_squares_mm2 == pytest.approx(
        np.sum((inside(z_mm) - u_mm) ** 2), rel=1e-8)
    assert result.shape_mm(z_mm) == pytest.approx(inside(z_mm), rel=1e-12)
    assert result.shape_mm(10.0) == pytest.approx(outside(10.0), rel=1e-12)


def test_thesis_model_is_exact_when_the_shape_is_its_piecewise_polynomial():
    # inside: a quadratic; outside: the cubic of the four boundary conditions; the force is the
    # one that balances the energy for K = 14 kPa with the cubic's own displacement at c2
    depth, stiffness = 25.0, 14e3
    tissue, tip = TISSUE_MM, TISSUE_MM + depth
    value, slope, half_curvature = -1.7, -0.05, 4e-4  # u(c) [mm], u'(c), u''/2 [1/mm]
    a, b = _outside_cubic(tissue, value, slope)
    delta_mm = a * GUIDE_MM**2 + b * GUIDE_MM**3

    def inside(z):
        return value + slope * (z - tissue) + half_curvature * (z - tissue) ** 2

    # integrals in SI from the mm shapes: u'' [1/m] = u''_mm / MM, dz = MM dz_mm
    curvature = (quad(lambda z: (2 * a + 6 * b * z) ** 2, 0, tissue)[0]
                 + (2 * half_curvature) ** 2 * depth) / MM
    square = quad(lambda z: inside(z) ** 2, tissue, tip)[0] * MM**3
    force = (EI * curvature + stiffness * square) / (delta_mm * MM)
    z_mm = np.linspace(tissue + 0.5, tip, 12)
    result = identify_stiffness_detailed(z_mm, inside(z_mm), force, delta_mm, GUIDE_MM, tissue,
                                         depth)
    assert result.stiffness_kPa == pytest.approx(stiffness / KPA, rel=1e-9)
    assert result.residual_sum_squares_mm2 < 1e-20
    assert result.fitted_guide_displacement_mm == pytest.approx(delta_mm, rel=1e-10)
    assert result.strain_energy_J == pytest.approx(EI * curvature / 2, rel=1e-9)
    assert result.tissue_energy_J == pytest.approx(stiffness * square / 2, rel=1e-9)
    assert result.work_J == pytest.approx(force * delta_mm * MM, rel=1e-12)


# --- indentation (eq. 8.9) ------------------------------------------------------------------------

def test_indentation_hand_calculation():
    # a = 2.1 mm, nu = 0.5, x = 3.5 mm, F = 0.318 N:
    # K = 0.75 * 0.318 / (2 * 2.1e-3 * 3.5e-3) = 0.2385 / 1.47e-5 = 16224.5 Pa
    assert indentation_modulus(0.318, 3.5) == pytest.approx(16.2245, rel=1e-5)
    assert indentation_modulus(0.318, 3.5, kappa=2.0) == pytest.approx(16.2245 / 2, rel=1e-5)
    # nu = 0: 0.318 / 1.47e-5 = 21632.7 Pa
    assert indentation_modulus(0.318, 3.5, poisson=0.0) == pytest.approx(21.6327, rel=1e-5)


def test_indentation_is_vectorised():
    x_mm = np.linspace(0.5, 3.5, 7)
    force = 2 * 2.1e-3 * x_mm * 1e-3 * 16.23e3 / 0.75  # linear force of a 16.23 kPa body
    np.testing.assert_allclose(indentation_modulus(force, x_mm), 16.23, rtol=1e-12)
    assert indentation_modulus(force[:, None], x_mm[:, None], np.array([2.1, 4.2])).shape == (7, 2)


@pytest.mark.parametrize("kwargs, name", [
    (dict(force_N=-0.1), "force_N"), (dict(indentation_mm=0.0), "indentation_mm"),
    (dict(indenter_radius_mm=-2.1), "indenter_radius_mm"), (dict(poisson=0.6), "poisson"),
    (dict(poisson=np.nan), "poisson"), (dict(kappa=0.0), "kappa"),
    (dict(force_N=[0.1, 0.2], indentation_mm=[1.0, 2.0, 3.0]), "arguments"),
])
def test_indentation_invalid_arguments(kwargs, name):
    arguments = dict(force_N=0.3, indentation_mm=3.5) | kwargs
    with pytest.raises(ValueError, match=f"^{name}"):
        indentation_modulus(**arguments)


# --- invalid arguments of the identification ------------------------------------------------------

_Z = np.arange(37.0, 57.0)
_VALID = dict(z_mm=_Z, u_mm=-1.7 - 0.05 * (_Z - 36.0), force_N=-4.4, guide_displacement_mm=-1.2,
              guide_mm=27.0, tissue_mm=36.0, inserted_mm=20.0)


def test_valid_arguments_give_a_positive_stiffness():
    assert identify_stiffness(**_VALID) > 0


@pytest.mark.parametrize("kwargs, name", [
    (dict(z_mm=_Z[:2], u_mm=_VALID["u_mm"][:2]), "z_mm"),  # fewer than 3 points
    (dict(z_mm=np.full(20, 40.0)), "z_mm"),  # fewer than 3 distinct positions
    (dict(z_mm=_Z - 2.0), "z_mm"),  # samples outside tissue
    (dict(z_mm=_Z + 1.0), "z_mm"),  # samples beyond the tip
    (dict(z_mm=np.stack([_Z, _Z])), "z_mm"),
    (dict(u_mm=_VALID["u_mm"][:5]), "u_mm"),
    (dict(u_mm=np.zeros(20)), "u_mm"),
    (dict(u_mm=np.r_[np.nan, _VALID["u_mm"][1:]]), "u_mm"),
    (dict(force_N=np.inf), "force_N"),
    (dict(force_N=4.4), "force_N"),  # opposite sign to the displacement
    (dict(force_N=-0.01), "force_N"),  # work below the bending energy: K <= 0
    (dict(force_N=[-4.4, -4.4]), "force_N"),
    (dict(guide_displacement_mm=0.0), "guide_displacement_mm"),
    (dict(guide_mm=0.0), "guide_mm"),
    (dict(guide_mm=36.0), "guide_mm"),
    (dict(tissue_mm=-36.0), "tissue_mm"),
    (dict(inserted_mm=0.0), "inserted_mm"),
    (dict(EI_Nm2=0.0), "EI_Nm2"),
    (dict(shape_model="quadratic"), "shape_model"),
])
def test_identification_invalid_arguments(kwargs, name):
    with pytest.raises(ValueError, match=f"^{name}"):
        identify_stiffness_detailed(**(_VALID | kwargs))


def test_shape_outside_the_needle_is_rejected():
    result = identify_stiffness_detailed(**_VALID)
    with pytest.raises(ValueError, match="^z_mm"):
        result.shape_mm(57.0)
