"""Tests of needlesim.models.lateral (thesis Chapter 5, Section 5.3) against independent references.

References: the textbook cantilever (point load) and propped-cantilever formulas, a separate
multi-segment ``scipy.integrate.solve_bvp`` solution of eq. (5.1) with the tissue load as an
unknown parameter and the closure as an extra boundary condition, quadrature of the closure and
of the equilibrium resultants, and the qualitative finding of thesis Figure 5.2b.
"""

import math

import numpy as np
import pytest
from scipy.integrate import quad, solve_bvp

from needlesim.models.lateral import needle_shape, solve_lateral_load

EI = 0.01572  # N m^2, 18G needle (thesis Section 3.2.2)


def cantilever_point_load_mm(z_mm, force_N, at_mm, EI_Nm2=EI):
    """Textbook cantilever, point load P at a: P z^2 (3a - z) / 6EI for z <= a, P a^2 (3z - a) / 6EI
    beyond; evaluated in mm (EI in N mm^2)."""
    EI_Nmm2 = EI_Nm2 * 1e6
    z = np.asarray(z_mm, dtype=float)
    a = at_mm
    u = np.where(z <= a, force_N * z**2 * (3 * a - z), force_N * a**2 * (3 * z - a))
    return u / (6 * EI_Nmm2)


def bvp_reference(depth_mm, force_N, guide_mm, tissue_mm, stiffness_kPa, EI_Nm2=EI):
    """Solve EI u'''' = F_l delta(z - c2) - q_t H(z - c) numerically, in mm and N.

    Three segments [0, c2], [c2, c], [c, l], each mapped to s in [0, 1]; state (u, u', u'', u''')
    per segment plus J = integral_c^z u on the last one. q_t [N/mm] is an unknown parameter fixed
    by the closure q_t d = K J(l). Returns (z -> u(z) callable, q_t [N/m], u''(0), u'''(0) [1/mm,
    1/mm^2], tip slope).
    """
    EI_Nmm2 = EI_Nm2 * 1e6
    a, c, d = guide_mm, tissue_mm, depth_mm
    lengths = np.array([a, c - a, d])
    compliance = 0.0 if math.isinf(stiffness_kPa) else 1.0 / (stiffness_kPa * 1e-3)  # mm^2/N

    def rhs(s, y, p):
        q = p[0]
        dy = np.zeros_like(y)
        for k in range(3):
            u = y[4 * k:4 * k + 4]
            L = lengths[k]
            dy[4 * k:4 * k + 3] = L * u[1:4]
            dy[4 * k + 3] = L * (-q / EI_Nmm2 if k == 2 else 0.0)
        dy[12] = lengths[2] * y[8]
        return dy

    def bc(ya, yb, p):
        q = p[0]
        res = [ya[0], ya[1]]  # clamp
        res += [ya[4] - yb[0], ya[5] - yb[1], ya[6] - yb[2],
                ya[7] - yb[3] - force_N / EI_Nmm2]  # guide: shear jumps by F_l / EI
        res += [ya[8 + i] - yb[4 + i] for i in range(4)]  # tissue surface: continuity
        res += [ya[12]]  # J(c) = 0
        res += [yb[10], yb[11]]  # free tip
        res += [yb[12] - q * d * compliance]  # closure: J(l) = q_t d / K
        return np.array(res)

    s = np.linspace(0, 1, 21)
    sol = solve_bvp(rhs, bc, s, np.zeros((13, s.size)), p=[0.0], tol=1e-10, bc_tol=1e-12,
                    max_nodes=10000)
    assert sol.success, sol.message
    starts = np.array([0.0, a, c])

    def shape(z_mm):
        z = np.atleast_1d(np.asarray(z_mm, dtype=float))
        k = np.clip(np.searchsorted(starts, z, side="right") - 1, 0, 2)
        out = np.empty_like(z)
        for seg in range(3):
            mask = k == seg
            if mask.any():
                out[mask] = sol.sol((z[mask] - starts[seg]) / lengths[seg])[4 * seg]
        return out

    y0 = sol.sol(0.0)
    tip = sol.sol(1.0)
    return shape, sol.p[0] * 1e3, y0[2], y0[3], tip[9]


CASES = [
    # depth, force, guide (c2), tissue (c), stiffness
    (10.0, -2.5, 41.0, 50.0, 11.0),
    (30.0, -2.5, 41.0, 50.0, 11.0),
    (60.0, 1.7, 27.0, 36.0, 25.0),
    (5.0, 3.0, 10.0, 42.0, 3.0),
    (20.0, -1.0, 41.0, 50.0, 1e5),  # nearly rigid tissue
    (20.0, -1.0, 41.0, 50.0, math.inf),  # rigid limit: mean in-tissue displacement zero
    (140.0, 2.0, 27.0, 36.0, 11.0),
]


@pytest.mark.parametrize("depth, force, guide, tissue, stiffness", CASES)
def test_matches_independent_bvp_solution(depth, force, guide, tissue, stiffness):
    shape_ref, q_ref, curvature0, shear0, slope_ref = bvp_reference(depth, force, guide, tissue,
                                                                    stiffness)
    z = np.linspace(0.0, tissue + depth, 301)
    solution = solve_lateral_load(depth, force, guide, tissue, stiffness)
    u = solution.shape(z)
    u_ref = shape_ref(z)
    scale = np.max(np.abs(u_ref))
    assert np.max(np.abs(u - u_ref)) <= 1e-10 * scale
    assert np.allclose(needle_shape(z, depth, force, guide, tissue, stiffness), u, rtol=0, atol=0)
    assert solution.q_t_N_per_m == pytest.approx(q_ref, rel=1e-10)
    assert solution.tip_deflection_mm == pytest.approx(u_ref[-1], rel=1e-10, abs=1e-10 * scale)
    assert solution.tip_slope_rad == pytest.approx(slope_ref, rel=1e-10, abs=1e-13)
    # Clamp reactions on the needle: F_R = EI u'''(0), M_R = -EI u''(0) (SI: 1/mm -> 1/m etc.)
    assert solution.F_R_N == pytest.approx(EI * shear0 * 1e6, rel=1e-10)
    assert solution.M_R_Nm == pytest.approx(-EI * curvature0 * 1e3, rel=1e-10)


@pytest.mark.parametrize("depth, guide, tissue", [(10.0, 41.0, 50.0), (75.0, 27.0, 36.0)])
def test_bare_cantilever_without_tissue_stiffness(depth, guide, tissue):
    force = -2.5
    z = np.linspace(0.0, tissue + depth, 57)
    solution = solve_lateral_load(depth, force, guide, tissue, stiffness_kPa=0.0)
    assert np.allclose(solution.shape(z), cantilever_point_load_mm(z, force, guide),
                       rtol=1e-12, atol=1e-14)
    assert solution.q_t_N_per_m == 0.0
    EI_Nmm2 = EI * 1e6
    assert solution.tip_slope_rad == pytest.approx(force * guide**2 / (2 * EI_Nmm2), rel=1e-12)
    assert solution.F_R_N == pytest.approx(-force, rel=1e-12)
    assert solution.M_R_Nm == pytest.approx(-force * guide * 1e-3, rel=1e-12)


@pytest.mark.parametrize("depth, force, guide, tissue, stiffness", CASES)
def test_reactions_balance_the_applied_loads(depth, force, guide, tissue, stiffness):
    s = solve_lateral_load(depth, force, guide, tissue, stiffness)
    c, l, a = tissue * 1e-3, (tissue + depth) * 1e-3, guide * 1e-3
    tissue_force = quad(lambda z: -s.q_t_N_per_m, c, l)[0]
    tissue_moment = quad(lambda z: -s.q_t_N_per_m * z, c, l)[0]
    assert s.F_R_N + force + tissue_force == pytest.approx(0.0, abs=1e-12 * abs(force))
    assert s.M_R_Nm + force * a + tissue_moment == pytest.approx(0.0, abs=1e-12 * abs(force))


@pytest.mark.parametrize("depth, force, guide, tissue, stiffness", CASES)
def test_tissue_load_is_stiffness_times_mean_in_tissue_displacement(depth, force, guide, tissue,
                                                                    stiffness):
    s = solve_lateral_load(depth, force, guide, tissue, stiffness)
    mean_u_mm = quad(lambda z: float(s.shape(z)), tissue, tissue + depth,
                     epsabs=1e-14 * depth * abs(s.tip_deflection_mm), epsrel=1e-12)[0] / depth
    if math.isinf(stiffness):
        assert abs(mean_u_mm) <= 1e-12 * abs(s.tip_deflection_mm) + 1e-15
    else:
        assert s.q_t_N_per_m == pytest.approx(stiffness * 1e3 * mean_u_mm * 1e-3, rel=1e-9)


def test_rigid_tissue_at_vanishing_depth_is_a_propped_cantilever():
    # As d -> 0 with K = inf the tissue acts as a prop at z = c: reaction P a^2 (3c - a) / (2 c^3).
    force, guide, tissue = 1.3, 41.0, 50.0
    s = solve_lateral_load(1e-5, force, guide, tissue, math.inf)
    prop = force * guide**2 * (3 * tissue - guide) / (2 * tissue**3)
    assert s.q_t_N_per_m * 1e-5 * 1e-3 == pytest.approx(prop, rel=1e-5)


def test_linear_in_the_lateral_force():
    z = np.linspace(0.0, 80.0, 41)
    args = dict(depth_mm=30.0, guide_mm=41.0, tissue_mm=50.0, stiffness_kPa=11.0)
    u1 = needle_shape(z, force_N=1.0, **args)
    assert np.max(np.abs(u1)) > 0.1
    assert np.allclose(needle_shape(z, force_N=-3.5, **args), -3.5 * u1, rtol=1e-12, atol=1e-15)
    assert np.allclose(needle_shape(z, force_N=0.75, **args) + needle_shape(z, force_N=1.5, **args),
                       needle_shape(z, force_N=2.25, **args), rtol=1e-12, atol=1e-15)
    zero = solve_lateral_load(force_N=0.0, **args)
    assert np.all(zero.shape(z) == 0.0)
    assert zero.q_t_N_per_m == 0 and zero.F_R_N == 0 and zero.M_R_Nm == 0
    assert zero.tip_slope_rad == 0 and zero.tip_deflection_mm == 0


def test_tip_heading_change_is_larger_at_shallower_depth():
    # Thesis Figure 5.2b: depths 10, 20, 30 mm; "at shallower depth ... the change in needle tip
    # heading is much higher". Setup of Section 5.5 (template to tissue c = 50 mm) with the
    # guide-to-tissue distance c1 = 9 mm of Section 6.3.1, so c2 = 41 mm; F_l = -2.5 N, phantom
    # K = 11 kPa (Section 5.4.1).
    depths = np.array([10.0, 20.0, 30.0])
    s = solve_lateral_load(depths, -2.5, guide_mm=41.0, tissue_mm=50.0)
    heading_change = np.abs(s.tip_slope_rad)  # the unloaded needle is straight: slope 0
    assert np.all(np.diff(heading_change) < 0)
    assert heading_change[0] > 2 * heading_change[2]
    assert np.all(np.sign(s.tip_slope_rad) == -1)  # the tip turns toward the force
    for i, depth in enumerate(depths):  # the vectorised call agrees with scalar calls
        scalar = solve_lateral_load(depth, -2.5, guide_mm=41.0, tissue_mm=50.0)
        assert scalar.tip_slope_rad == pytest.approx(s.tip_slope_rad[i], rel=1e-14)
    z = np.linspace(0.0, 60.0, 7)
    assert np.allclose(s.shape(z[:, None])[:, 0],
                       needle_shape(z, 10.0, -2.5, 41.0, 50.0), rtol=1e-14, atol=1e-16)


GOOD = dict(depth_mm=20.0, force_N=-2.5, guide_mm=41.0, tissue_mm=50.0, stiffness_kPa=11.0,
            EI_Nm2=EI)


@pytest.mark.parametrize("name, value", [
    ("depth_mm", 0.0), ("depth_mm", -1.0), ("depth_mm", math.nan),
    ("force_N", math.inf), ("force_N", "big"),
    ("guide_mm", 0.0), ("guide_mm", 50.0), ("guide_mm", 60.0),
    ("tissue_mm", -5.0),
    ("stiffness_kPa", -1.0), ("stiffness_kPa", math.nan), ("stiffness_kPa", -math.inf),
    ("stiffness_kPa", "soft"),
    ("EI_Nm2", 0.0), ("EI_Nm2", math.inf),
])
def test_invalid_arguments_are_named(name, value):
    args = dict(GOOD, **{name: value})
    with pytest.raises(ValueError, match=f"^{name}"):
        solve_lateral_load(**args)
    with pytest.raises(ValueError, match=f"^{name}"):
        needle_shape(10.0, **args)


@pytest.mark.parametrize("z", [-0.1, 70.01, math.nan, [0.0, 80.0]])
def test_positions_outside_the_needle_are_rejected(z):
    with pytest.raises(ValueError, match="^z_mm"):
        needle_shape(z, **GOOD)


def test_infinite_stiffness_is_accepted():
    s = solve_lateral_load(**dict(GOOD, stiffness_kPa=math.inf))
    assert math.isfinite(s.q_t_N_per_m) and s.stiffness_kPa == math.inf
    assert needle_shape(70.0, **dict(GOOD, stiffness_kPa=math.inf)) == pytest.approx(
        s.tip_deflection_mm, rel=1e-12)
