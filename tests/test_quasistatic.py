"""Tests of needlesim.models.quasistatic (thesis Chapter 3) against independent references.

References, none produced by the code under test:
* closed-form cantilever deflections from Gere's tables (point load anywhere; uniform and
  linearly varying loads over a full span), combined for loads on the inserted part only by
  superposing the outside part (end shear + end moment) and the inside part (full-span case);
* a separate numerical solution of EI u'''' = q with u(0) = u'(0) = 0, EI u''(L) = 0,
  EI u'''(L) = -F_t by scipy.integrate.solve_bvp (two segments joined at the entry point so the
  load jump sits on a segment boundary), with the load given as a plain Python function;
* base resultants F_b, M_b from scipy.integrate.quad of that load function.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad, solve_bvp

from needlesim.models.quasistatic import (
    SingularityLoad,
    clamp_moment,
    estimate_load,
    estimate_shape,
    estimate_tip,
    identify_load_shape,
)

EI = 0.01572  # N m^2, thesis Section 3.2.2 (E = 200 GPa, I = 7.86e-14 m^4)
L_MM = 190.0  # free length, thesis Section 3.3.3
Z_MM = np.linspace(0.0, L_MM, 39)


# ----------------------------------------------------------------------------- references


def gere_point_load(P, p, z, EI=EI):
    """Cantilever, point load P at distance p from the clamp (Gere Table G-1), SI."""
    z = np.asarray(z, dtype=float)
    inner = P * z**2 * (3 * p - z) / (6 * EI)
    outer = P * p**2 * (3 * z - p) / (6 * EI)
    return np.where(z <= p, inner, outer)


def gere_full_span(kind, q0, length, x, EI=EI):
    """Cantilever of ``length`` with a full-span load of peak q0 (Gere Table G-1), SI.

    uniform: q0 everywhere; falling: q0 at the clamp, 0 at the free end; rising: 0 at the clamp,
    q0 at the free end.
    """
    Lc = length
    if kind == "uniform":
        return q0 * x**2 * (6 * Lc**2 - 4 * Lc * x + x**2) / (24 * EI)
    if kind == "falling":
        return q0 * x**2 * (10 * Lc**3 - 10 * Lc**2 * x + 5 * Lc * x**2 - x**3) / (120 * Lc * EI)
    if kind == "rising":
        return q0 * x**2 * (20 * Lc**3 - 10 * Lc**2 * x + x**3) / (120 * Lc * EI)
    raise AssertionError(kind)


def gere_inserted_load(kind, q0, a, b, z, EI=EI):
    """Load of ``kind`` (peak q0) on [a, a+b] only: the part [0, a] carries the end shear F and
    end moment M_a of the load (Gere: F z^2 (3a - z)/6EI + M_a z^2/2EI), the part [a, a+b] moves
    rigidly with the end of [0, a] and bends as a full-span cantilever of length b."""
    force, arm = {"uniform": (q0 * b, b / 2), "falling": (q0 * b / 2, b / 3),
                  "rising": (q0 * b / 2, 2 * b / 3)}[kind]
    moment_a = force * arm
    z = np.asarray(z, dtype=float)
    zo = np.minimum(z, a)
    outside = force * zo**2 * (3 * a - zo) / (6 * EI) + moment_a * zo**2 / (2 * EI)
    slope_a = force * a**2 / (2 * EI) + moment_a * a / EI
    x = np.maximum(z - a, 0.0)
    return outside + slope_a * x + gere_full_span(kind, q0, b, x, EI)


def solve_clamped_free(inserted_load, a, L, tip_force=0.0, EI=EI):
    """solve_bvp solution of EI u'''' = q on [0, L], clamped at 0, free at L with a tip force.

    ``inserted_load(z)`` (vectorised, N/m) acts on the inserted part [a, L]; q = 0 on [0, a].
    The two parts are mapped onto t in [0, 1] and joined by continuity of u, u', u'', u''', so
    the load jump sits on a boundary. Returns f(z) -> (u, u', EI u'', EI u''') = (u, slope, M, -V).
    """
    b = L - a

    def rhs(t, y):
        dy = np.empty_like(y)
        dy[0:3] = a * y[1:4]
        dy[3] = 0.0
        dy[4:7] = b * y[5:8]
        dy[7] = b * inserted_load(a + b * t) / EI
        return dy

    def bc(ya, yb):
        continuity = [yb[k] - ya[4 + k] for k in range(4)]
        return np.array([ya[0], ya[1], yb[6], yb[7] + tip_force / EI, *continuity])

    t = np.linspace(0.0, 1.0, 21)
    sol = solve_bvp(rhs, bc, t, np.zeros((8, t.size)), tol=1e-10, max_nodes=20000)
    assert sol.success, sol.message

    def evaluate(z):
        z = np.atleast_1d(np.asarray(z, dtype=float))
        y = np.where(z <= a, sol.sol(z / a)[:4], sol.sol((z - a) / b)[4:])
        return y[0], y[1], EI * y[2], EI * y[3]

    return evaluate


def polynomial_load(q, a, b):
    """sum_i q_i ((z-a)/b)^i, the load on the inserted part, as a plain vectorised function."""

    def load(z):
        s = (np.asarray(z, dtype=float) - a) / b
        return sum(qi * s**i for i, qi in enumerate(q)) + 0.0 * s

    return load


def base_resultants(load, a, L, tip_force=0.0):
    """F_b, M_b of a load on [a, L] (plus a tip force at L) by quadrature."""
    F = quad(load, a, L, epsabs=1e-13)[0] + tip_force
    M = quad(lambda z: z * load(z), a, L, epsabs=1e-13)[0] + tip_force * L
    return F, M


# ----------------------------------------------------------------------------- Gere closed forms


@pytest.mark.parametrize("inserted_mm", [40.0, 95.0, 140.0])
def test_point_load_models_exact_for_their_point_loads(inserted_mm):
    b, L = inserted_mm * 1e-3, L_MM * 1e-3
    a = L - b
    positions = {1: (a + b / 3, a + 2 * b / 3), 2: (a + b / 3, L), 3: (a + b / 2, L)}
    for model, (p1, p2) in positions.items():
        for P1, P2 in [(0.3, -0.12), (-0.05, 0.2), (0.4, 0.0)]:
            F_b, M_b = P1 + P2, P1 * p1 + P2 * p2
            z = Z_MM * 1e-3
            expected = gere_point_load(P1, p1, z) + gere_point_load(P2, p2, z)
            shape = estimate_shape(F_b, M_b, inserted_mm, L_MM, Z_MM, model=model)
            np.testing.assert_allclose(shape, expected * 1e3, rtol=1e-10, atol=1e-12)
            tip = P1 * p1**2 * (3 * L - p1) / (6 * EI) + P2 * p2**2 * (3 * L - p2) / (6 * EI)
            tip_mm = estimate_tip(F_b, M_b, inserted_mm, L_MM, model=model)
            assert tip_mm == pytest.approx(tip * 1e3)


@pytest.mark.parametrize("kind", ["uniform", "falling", "rising"])
@pytest.mark.parametrize("inserted_mm", [60.0, 140.0, 190.0])
def test_singularity_load_matches_gere_for_uniform_and_triangular(kind, inserted_mm):
    q0 = 1.7  # N/m
    L, b = L_MM * 1e-3, inserted_mm * 1e-3
    a = L - b
    coefficients = {"uniform": (q0,), "falling": (q0, -q0), "rising": (0.0, q0)}[kind]
    load = SingularityLoad(coefficients, 0.0, b, L)
    z = Z_MM * 1e-3
    expected = gere_inserted_load(kind, q0, a, b, z)
    np.testing.assert_allclose(load.deflection_m(z, EI), expected, rtol=1e-10, atol=1e-15)
    if a == 0.0:  # fully inserted: Gere's full-span tips qL^4/8, qL^4/30, 11 qL^4/120
        factor = {"uniform": 1 / 8, "falling": 1 / 30, "rising": 11 / 120}[kind]
        assert load.deflection_m(L, EI) == pytest.approx(factor * q0 * L**4 / EI, rel=1e-12)


@pytest.mark.parametrize("inserted_mm", [50.0, 140.0])
def test_model_5_tip_and_shape_for_triangular_and_uniform_loads(inserted_mm):
    L, b = L_MM * 1e-3, inserted_mm * 1e-3
    a = L - b
    resultants = {  # force and moment about the clamp of unit-peak loads (centroid arms)
        "uniform": (b, b * (a + b / 2)),
        "rising": (b / 2, b / 2 * (a + 2 * b / 3)),
        "falling": (b / 2, b / 2 * (a + b / 3)),
    }
    for kind, (F_b, M_b) in resultants.items():
        expected = gere_inserted_load(kind, 1.0, a, b, Z_MM * 1e-3) * 1e3
        np.testing.assert_allclose(estimate_shape(F_b, M_b, inserted_mm, L_MM, Z_MM), expected,
                                   rtol=1e-10, atol=1e-12)
        assert estimate_tip(F_b, M_b, inserted_mm, L_MM) == pytest.approx(expected[-1], rel=1e-10)


# ----------------------------------------------------------------------------- solve_bvp


@pytest.mark.parametrize("q", [(2.0,), (-1.0, 3.0), (0.5, -2.0, 4.0), (1.0, 0.0, -3.0, 2.5)])
@pytest.mark.parametrize("tip_force", [0.0, 0.35])
def test_singularity_model_matches_bvp(q, tip_force):
    L, b = 0.19, 0.12
    a = L - b
    reference = solve_clamped_free(polynomial_load(q, a, b), a, L, tip_force)
    load = SingularityLoad(q, tip_force, b, L)
    z = np.linspace(0.0, L, 47)
    u, slope, moment, minus_shear = reference(z)
    scale = np.max(np.abs(u))
    np.testing.assert_allclose(load.deflection_m(z, EI), u, atol=1e-8 * scale)
    np.testing.assert_allclose(load.slope_rad(z, EI), slope, atol=1e-8 * np.max(np.abs(slope)))
    np.testing.assert_allclose(load.bending_moment_Nm(z), moment,
                               atol=1e-8 * np.max(np.abs(moment)))
    np.testing.assert_allclose(load.shear_N(z), -minus_shear,
                               atol=1e-8 * np.max(np.abs(minus_shear)))
    F_b, M_b = base_resultants(polynomial_load(q, a, b), a, L, tip_force)
    assert load.base_force_N == pytest.approx(F_b, rel=1e-10)
    assert load.base_moment_Nm == pytest.approx(M_b, rel=1e-10)
    assert load.shear_N(L) == pytest.approx(tip_force, abs=1e-12)  # left limit at the tip
    assert load.bending_moment_Nm(L) == pytest.approx(0.0, abs=1e-12)
    zq = np.array([a + 0.3 * b, a + 0.8 * b, L])
    np.testing.assert_allclose(load.load_N_per_m(zq), polynomial_load(q, a, b)(zq), rtol=1e-12)
    assert load.load_N_per_m(a - 0.01) == 0.0 and load.load_N_per_m(a) == 0.0


@pytest.mark.parametrize("alpha, beta", [(2.0, 0.0), (1.5, -20.0), (-0.8, 25.0), (0.0, -12.0)])
@pytest.mark.parametrize("inserted_mm", [30.0, 140.0])
def test_model_5_exact_for_linear_loads(alpha, beta, inserted_mm):
    L, b = L_MM * 1e-3, inserted_mm * 1e-3
    a = L - b

    def load(z):  # alpha + beta (z - a) on the inserted part, N/m
        return alpha + beta * (np.asarray(z) - a)

    F_b, M_b = base_resultants(load, a, L)
    reference = solve_clamped_free(load, a, L)(Z_MM * 1e-3)[0] * 1e3
    shape = estimate_shape(F_b, M_b, inserted_mm, L_MM, Z_MM, model=5)
    np.testing.assert_allclose(shape, reference, atol=1e-7 * np.max(np.abs(reference)))
    solved = estimate_load(F_b, M_b, inserted_mm, L_MM, model=5)
    np.testing.assert_allclose(solved.q_N_per_m, [alpha, beta * b], rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize("q0, tip_force", [(1.2, 0.3), (-3.9, 0.33), (0.7, -0.1)])
def test_model_4_exact_for_uniform_plus_tip_load_and_model_3_is_not(q0, tip_force):
    L, b = L_MM * 1e-3, 0.14
    a = L - b
    load = polynomial_load((q0,), a, b)
    F_b, M_b = base_resultants(load, a, L, tip_force)
    reference = solve_clamped_free(load, a, L, tip_force)(Z_MM * 1e-3)[0] * 1e3
    scale = np.max(np.abs(reference))
    model_4 = estimate_shape(F_b, M_b, b * 1e3, L_MM, Z_MM, model=4)
    np.testing.assert_allclose(model_4, reference, atol=1e-7 * scale)
    solved = estimate_load(F_b, M_b, b * 1e3, L_MM, model=4)
    assert solved.q_N_per_m[0] == pytest.approx(q0, rel=1e-8)
    assert solved.tip_force_N == pytest.approx(tip_force, rel=1e-8)
    # Model 3 uses the same equilibrium but the point-load reduction: it must differ.
    model_3 = estimate_shape(F_b, M_b, b * 1e3, L_MM, Z_MM, model=3)
    assert np.max(np.abs(model_3 - reference)) > 1e-3 * scale
    tip_gap = -q0 * b**4 / (24 * EI) + q0 * b * (b / 2) ** 3 / (6 * EI)  # reduced - distributed
    assert model_3[-1] - model_4[-1] == pytest.approx(tip_gap * 1e3, rel=1e-9)


def test_model_5_not_exact_for_a_quadratic_load():
    L, b = L_MM * 1e-3, 0.14
    a = L - b
    load = polynomial_load((0.0, 0.0, 6.0), a, b)
    F_b, M_b = base_resultants(load, a, L)
    reference = solve_clamped_free(load, a, L)(Z_MM * 1e-3)[0] * 1e3
    error = estimate_shape(F_b, M_b, b * 1e3, L_MM, Z_MM, model=5) - reference
    assert np.max(np.abs(error)) > 1e-3 * np.max(np.abs(reference))  # 0.2 of 30 mm


# ----------------------------------------------------------------------------- clamp, vectors, API


def test_clamp_moment_removes_sensor_offset():
    P, p = 0.4, 0.15  # point load 0.4 N at 150 mm from the clamp
    M_R = P * (p + 0.05275)  # moment about the sensor centre, 52.75 mm behind the clamp
    assert clamp_moment(M_R, P) == pytest.approx(P * p, rel=1e-12)
    assert clamp_moment(M_R, P, offset_mm=0.0) == pytest.approx(M_R)
    np.testing.assert_allclose(clamp_moment([M_R, 2 * M_R], [P, 2 * P]), [P * p, 2 * P * p])


@pytest.mark.parametrize("model", [1, 2, 3, 4, 5])
def test_vectorised_equals_scalar(model):
    rng = np.random.default_rng(model)
    F = rng.normal(0.0, 0.2, 7)
    M = rng.normal(0.0, 0.02, 7)
    inserted = rng.uniform(5.0, 190.0, 7)
    tips = estimate_tip(F, M, inserted, L_MM, model=model)
    shapes = estimate_shape(F, M, inserted, L_MM, Z_MM, model=model)
    assert tips.shape == (7,) and shapes.shape == (7, Z_MM.size)
    for k in range(7):
        scalar_tip = estimate_tip(float(F[k]), float(M[k]), float(inserted[k]), L_MM, model=model)
        assert isinstance(scalar_tip, float)
        assert tips[k] == pytest.approx(scalar_tip, rel=1e-12, abs=1e-15)
        np.testing.assert_allclose(
            shapes[k], estimate_shape(F[k], M[k], inserted[k], L_MM, Z_MM, model=model), rtol=1e-12
        )
        assert shapes[k, -1] == pytest.approx(scalar_tip, rel=1e-12, abs=1e-15)
    assert estimate_shape(F[0], M[0], inserted[0], L_MM, 100.0, model=model) == pytest.approx(
        float(estimate_shape(F[0], M[0], inserted[0], L_MM, [100.0], model=model)[0])
    )


@settings(max_examples=40, deadline=None)
@given(
    st.sampled_from([1, 2, 3, 4, 5]),
    st.floats(1.0, 190.0),
    st.floats(-1.0, 1.0), st.floats(-0.1, 0.1), st.floats(-1.0, 1.0), st.floats(-0.1, 0.1),
    st.floats(-3.0, 3.0),
)
def test_linear_in_base_resultants(model, inserted, F1, M1, F2, M2, s):
    combined = estimate_shape(F1 + s * F2, M1 + s * M2, inserted, L_MM, Z_MM, model=model)
    separate = (estimate_shape(F1, M1, inserted, L_MM, Z_MM, model=model)
                + s * estimate_shape(F2, M2, inserted, L_MM, Z_MM, model=model))
    scale = 1.0 + np.max(np.abs(separate))
    np.testing.assert_allclose(combined, separate, atol=1e-9 * scale)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(inserted_mm=0.0), "inserted_mm"),
        (dict(inserted_mm=-5.0), "inserted_mm"),
        (dict(inserted_mm=200.0), "inserted_mm"),
        (dict(free_length_mm=0.0), "free_length_mm"),
        (dict(F_b_N=math.nan), "F_b_N"),
        (dict(M_b_Nm=math.inf), "M_b_Nm"),
        (dict(model=6), "model"),
        (dict(EI_Nm2=0.0), "EI_Nm2"),
        (dict(F_b_N=[0.1, 0.2], M_b_Nm=[0.01, 0.02, 0.03]), "arguments"),
    ],
)
def test_invalid_arguments_raise_naming_them(kwargs, name):
    base = dict(F_b_N=0.1, M_b_Nm=0.012, inserted_mm=100.0, free_length_mm=L_MM)
    with pytest.raises(ValueError, match=f"^{name}"):
        estimate_tip(**{**base, **kwargs})
    with pytest.raises(ValueError, match=f"^{name}"):
        estimate_shape(**{**base, **kwargs}, z_mm=Z_MM)


def test_invalid_positions_and_loads_raise():
    with pytest.raises(ValueError, match="^z_mm"):
        estimate_shape(0.1, 0.01, 100.0, L_MM, [0.0, 191.0])
    with pytest.raises(ValueError, match="^z_mm"):
        estimate_shape(0.1, 0.01, 100.0, L_MM, -1.0)
    with pytest.raises(ValueError, match="^offset_mm"):
        clamp_moment(0.1, 0.1, offset_mm=-1.0)
    with pytest.raises(ValueError, match="^inserted_m"):
        SingularityLoad((1.0,), 0.0, 0.2, 0.19)
    with pytest.raises(ValueError, match="^q_N_per_m"):
        SingularityLoad((1.0, math.nan), 0.0, 0.1, 0.19)
    with pytest.raises(ValueError, match="^z_m"):
        SingularityLoad((1.0,), 0.0, 0.1, 0.19).deflection_m(0.2)


# ----------------------------------------------------------------------------- identification


def test_identification_recovers_synthetic_load_and_residual_decreases():
    L, b = L_MM * 1e-3, 0.14
    a = L - b
    q_true, tip_true = (-0.45, -7.6, 9.0), 0.44  # N/m, N (magnitudes like Figure 3.5b)
    reference = solve_clamped_free(polynomial_load(q_true, a, b), a, L, tip_true)
    z_mm = np.linspace(60.0, 190.0, 9)
    u_mm = reference(z_mm * 1e-3)[0] * 1e3
    fits = identify_load_shape(z_mm, u_mm, b * 1e3, L_MM, max_order=3, with_tip_force=True)
    assert [f.order for f in fits] == [0, 1, 2, 3]
    exact = fits[2]
    np.testing.assert_allclose(exact.q_N_per_m, q_true, rtol=1e-5)
    assert exact.tip_force_N == pytest.approx(tip_true, rel=1e-6)
    assert exact.residual_mm < 1e-7 and exact.mae_mm < 1e-7
    assert fits[3].q_N_per_m[3] == pytest.approx(0.0, abs=1e-3)
    residuals = [f.residual_mm for f in fits]
    assert residuals[0] > residuals[1] > residuals[2] and residuals[3] <= residuals[2] + 1e-9
    assert residuals[1] > 1e-3  # a too-low order cannot fit
    error = fits[0].load.deflection_m(z_mm * 1e-3, EI) * 1e3 - u_mm
    assert fits[0].residual_mm == pytest.approx(np.sqrt(np.sum(error**2)), rel=1e-9)
    assert fits[0].mae_mm == pytest.approx(np.mean(np.abs(error)), rel=1e-9)
    assert fits[0].error_std_mm == pytest.approx(np.std(error, ddof=1), rel=1e-9)


def test_identification_without_tip_force_and_underdetermined_orders():
    L, b = L_MM * 1e-3, 0.14
    a = L - b
    q_true = (-13.6, 21.8)  # N/m, like Figure 3.5a (m = 1, no F_t)
    reference = solve_clamped_free(polynomial_load(q_true, a, b), a, L)
    z_mm = np.array([82.0, 118.0, 154.0, 190.0])  # the thesis's shape points (Section 3.3.2)
    u_mm = reference(z_mm * 1e-3)[0] * 1e3
    fits = identify_load_shape(z_mm, u_mm, 140.0, L_MM, max_order=3, with_tip_force=False)
    np.testing.assert_allclose(fits[1].q_N_per_m, q_true, rtol=1e-6)
    assert fits[1].tip_force_N == 0.0 and not fits[1].with_tip_force
    assert fits[0].residual_mm > 0.1
    with pytest.raises(ValueError, match="^max_order"):
        identify_load_shape(z_mm, u_mm, 140.0, L_MM, max_order=3, with_tip_force=True)
    with pytest.raises(ValueError, match="^max_order"):
        identify_load_shape(z_mm, u_mm, 140.0, L_MM, max_order=-1)
    with pytest.raises(ValueError, match="^u_mm"):
        identify_load_shape(z_mm, u_mm[:3], 140.0, L_MM, max_order=1)
    with pytest.raises(ValueError, match="^z_mm"):
        identify_load_shape([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 140.0, L_MM, max_order=0)
