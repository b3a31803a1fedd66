"""Tests of needlesim.models.bicycle (thesis Chapter 4) against independent references.

References: a time integration of eq. 4.1 with scipy.integrate.solve_ivp (phi flipped, and the
heading optionally reset, by terminal events at the rotation depths), small-angle closed forms of
the optimal rotation depth, and the published numbers of Table 4.1 / Section 4.2.
"""

import itertools

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from needlesim.models.bicycle import (
    DEFAULT_PHI_RAD,
    fit_bicycle,
    optimal_rotation_depth,
    tip_trajectory,
)

SPEED_MM_S = 5.0  # Section 4.2: insertion speed; any constant v gives the same path


def reference_offsets(depth_mm, l_mm, phi_rad, theta0_rad, rotations_mm=(), reset_heading=True):
    """Integrate eq. 4.1 in time; return y [mm] at the requested depths (root of z(t) = depth)."""
    depth_mm = np.asarray(depth_mm, dtype=float)
    state = np.array([0.0, 0.0, theta0_rad])
    phi = phi_rad
    t0 = 0.0
    pieces = []  # (z_start, z_end, t_start, t_end, dense solution)
    z_start = 0.0  # nominal: the event's z lands within rounding of z_end, on either side of it
    for z_end in [*rotations_mm, depth_mm.max() + 1.0]:
        if z_end == state[0]:  # rotation at the entry: nothing to integrate
            pieces.append((z_end, z_end, t0, t0, None))
            state[2] = 0.0 if reset_heading else state[2]
            phi = -phi
            continue
        def rhs(t, s, phi=phi):
            z, y, theta = s
            return [SPEED_MM_S * np.cos(theta), SPEED_MM_S * np.sin(theta), SPEED_MM_S * np.tan(phi) / l_mm]

        def reach(t, s, z_end=z_end):
            return s[0] - z_end

        reach.terminal = True
        sol = solve_ivp(rhs, (t0, t0 + 10 * z_end / SPEED_MM_S + 10), state, events=reach,
                        dense_output=True, rtol=1e-11, atol=1e-12, method="DOP853")
        assert sol.status == 1, "reference integration did not reach the next depth"
        t_event = sol.t_events[0][0]
        pieces.append((z_start, z_end, t0, t_event, sol.sol))
        z_start = z_end
        state = sol.y_events[0][0].copy()
        if reset_heading:
            state[2] = 0.0
        phi = -phi
        t0 = t_event
    out = np.empty_like(depth_mm)
    for i, d in enumerate(depth_mm.ravel()):
        z_a, z_b, t_a, t_b, dense = next(p for p in pieces if p[0] <= d < p[1])
        if d == z_a:
            t = t_a
        else:
            t = brentq(lambda t: dense(t)[0] - d, t_a, t_b, xtol=1e-13, rtol=1e-14)
        out.flat[i] = dense(t)[1]
    return out


# ----------------------------------------------------------------------------------------------
# trajectory vs time integration of eq. 4.1
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("reset_heading", [True, False])
@pytest.mark.parametrize(
    "l_mm, phi_rad, theta0_rad, rotations_mm",
    [
        (33.33, 0.03, 0.04, ()),  # Table 4.1, Tissue 1, unrotated
        (27.36, 0.03, 0.09, (53.0,)),  # Table 4.1, Tissue 2, one rotation
        (20.0, 0.30, 0.20, (25.0, 55.0, 80.0, 110.0)),  # large angles: small-angle forms fail here
        (40.0, -0.20, -0.30, (0.0, 30.0, 31.0, 90.0)),  # negative bend, rotation at entry
        (50.0, 0.0, 0.10, (40.0,)),  # straight line
    ],
)
def test_trajectory_matches_time_integration(l_mm, phi_rad, theta0_rad, rotations_mm, reset_heading):
    depth = np.linspace(0.0, 140.0, 57)
    if phi_rad == 0.30 and not reset_heading:
        depth = np.linspace(0.0, 60.0, 25)  # without the reset the heading reaches 90 deg near 62 mm
        rotations_mm = (25.0, 55.0)
    expected = reference_offsets(depth, l_mm, phi_rad, theta0_rad, rotations_mm, reset_heading)
    got = tip_trajectory(depth, l_mm, phi_rad, theta0_rad, rotations_mm, reset_heading)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-7)


def test_trajectory_shape_and_scalar():
    depth = np.array([[10.0, 20.0], [30.0, 5.0]])
    got = tip_trajectory(depth, 30.0, 0.05, 0.02, (12.0,))
    assert got.shape == (2, 2)
    scalar = tip_trajectory(30.0, 30.0, 0.05, 0.02, (12.0,))
    assert isinstance(scalar, float) and scalar == got[1, 0]
    assert tip_trajectory(0.0, 30.0, 0.05, 0.02) == 0.0


def test_heading_past_90_degrees_raises():
    # kappa = tan(0.5)/10 mm: sin(theta) reaches 1 at z = 1/kappa = 18.3 mm
    with pytest.raises(ValueError, match="^depth_mm.*90 degrees"):
        tip_trajectory([5.0, 19.0], 10.0, 0.5, 0.0)
    with pytest.raises(ValueError, match="^rotations_mm.*90 degrees"):
        tip_trajectory([5.0], 10.0, 0.5, 0.0, rotations_mm=(20.0,))
    assert np.isfinite(tip_trajectory(18.0, 10.0, 0.5, 0.0))


# ----------------------------------------------------------------------------------------------
# optimal rotation depth
# ----------------------------------------------------------------------------------------------
TARGET_DEPTH_MM = 160.0  # Section 4.2: final depth of the rotated insertions
# Table 4.1 means (l [mm], phi [rad], theta0 [rad]) and the published d_r0 [mm]: Table 4.1 gives
# 63 and 55, the text of Section 4.2 gives 63 and 53. The parameters are published to only 1-2
# significant digits (phi = 0.03, theta0 = 0.04/0.09), so the published depths can only be
# reproduced up to that rounding.
TABLE_4_1 = {
    "tissue 1": dict(l_mm=33.33, phi_rad=0.03, theta0_rad=0.04, d_table=63.0, d_text=63.0),
    "tissue 2": dict(l_mm=27.36, phi_rad=0.03, theta0_rad=0.09, d_table=55.0, d_text=53.0),
}


@pytest.mark.parametrize("tissue", TABLE_4_1)
def test_table_4_1_rotation_depth(tissue):
    p = TABLE_4_1[tissue]
    params = (p["l_mm"], p["phi_rad"], p["theta0_rad"])
    # the thesis's 2 mm grid from 0 cannot give the odd published depths; the result must lie
    # within one grid step of the depth quoted in the text (we get 62 and 52 mm)
    d_grid = optimal_rotation_depth(*params, TARGET_DEPTH_MM, grid_mm=2.0)
    assert abs(d_grid - p["d_text"]) <= 2.0
    # a 1 mm grid reproduces the text's depths exactly (continuous optimum 62.6 and 52.9 mm)
    assert optimal_rotation_depth(*params, TARGET_DEPTH_MM, grid_mm=1.0) == p["d_text"]
    # the table's value lies inside the spread caused by the rounding of the published parameters
    spread = [
        optimal_rotation_depth(p["l_mm"] + dl, p["phi_rad"] + dphi, p["theta0_rad"] + dtheta,
                               TARGET_DEPTH_MM, grid_mm=1.0)
        for dl, dphi, dtheta in itertools.product((-0.005, 0.005), repeat=3)
    ]
    assert min(spread) <= p["d_table"] <= max(spread)


def small_angle_rotation_depth(kappa, theta0, depth, offset, reset_heading):
    """Small-angle optimum: y(d) = theta0 d + k d^2/2 before the rotation, then curvature -k.

    reset:    theta0 d + k d^2/2 - k (D - d)^2/2 = y_t        ->  d = (k D^2/2 + y_t) / (theta0 + k D)
    no reset: theta0 D - k D^2/2 + 2 k D d - k d^2 = y_t      ->  d = D - sqrt(D^2/2 + (theta0 D - y_t)/k)
    """
    if reset_heading:
        return (kappa * depth**2 / 2 + offset) / (theta0 + kappa * depth)
    return depth - np.sqrt(depth**2 / 2 + (theta0 * depth - offset) / kappa)


@pytest.mark.parametrize("reset_heading", [True, False])
@pytest.mark.parametrize(
    "l_mm, phi_rad, theta0_rad, depth_mm, offset_mm",
    [
        (33.33, 0.03, 0.04, 160.0, 0.0),
        (27.36, 0.03, 0.09, 160.0, 0.0),
        (50.0, 0.01, 0.0, 120.0, 0.0),
        (40.0, 0.02, 0.02, 100.0, 1.5),
        (60.0, 0.015, -0.01, 150.0, -2.0),
    ],
)
def test_rotation_depth_matches_small_angle_closed_form(l_mm, phi_rad, theta0_rad, depth_mm, offset_mm,
                                                        reset_heading):
    kappa = np.tan(phi_rad) / l_mm
    # clipped to the candidate range (Tissue 2 without reset: the unconstrained root is -1 mm)
    expected = max(0.0, small_angle_rotation_depth(kappa, theta0_rad, depth_mm, offset_mm, reset_heading))
    grid = 0.05
    got = optimal_rotation_depth(l_mm, phi_rad, theta0_rad, depth_mm, offset_mm, grid_mm=grid,
                                 reset_heading=reset_heading)
    # grid rounding (grid/2) plus the small-angle error (angles <= 0.25 rad here: < 0.3 mm)
    assert abs(got - expected) <= grid / 2 + 0.3
    assert got == pytest.approx(grid * round(got / grid), abs=1e-9)


def test_rotation_depth_is_grid_argmin():
    # brute force over candidates with the time-integrated reference: the grid search picks the min
    params = (27.36, 0.03, 0.09)
    candidates = np.arange(0.0, 162.0, 8.0)
    miss = [abs(reference_offsets([160.0], *params, (r,))[0] - 1.0) for r in candidates]
    got = optimal_rotation_depth(*params, 160.0, target_offset_mm=1.0, grid_mm=8.0)
    assert got == candidates[int(np.argmin(miss))]


def test_rotation_depth_skips_candidates_that_never_reach_the_target():
    # kappa = tan(0.3)/20 mm: unrotated, the heading reaches 90 deg at ~64 mm < 100 mm
    d = optimal_rotation_depth(20.0, 0.3, 0.0, 100.0, grid_mm=1.0)
    assert 0.0 < d < 64.0
    with pytest.raises(ValueError, match="^target_depth_mm"):
        optimal_rotation_depth(5.0, 0.5, 0.0, 200.0, reset_heading=False)


# ----------------------------------------------------------------------------------------------
# parameter fitting
# ----------------------------------------------------------------------------------------------
TRUE_L_MM, TRUE_PHI, TRUE_THETA0 = 33.33, 0.03, 0.04  # Table 4.1, Tissue 1
# Section 4.2: unrotated insertions to 107 mm; samples start after an 8 mm pre-insertion
FIT_DEPTH_MM = np.arange(8.0, 107.0 + 1e-9, 0.5)
NOISE_MM = 0.4


@pytest.fixture(scope="module")
def truth_mm():
    return reference_offsets(FIT_DEPTH_MM, TRUE_L_MM, TRUE_PHI, TRUE_THETA0)


@pytest.fixture(scope="module")
def noisy_mm(truth_mm):
    return truth_mm + np.random.default_rng(4).normal(0.0, NOISE_MM, truth_mm.shape)


def test_fit_recovers_curvature_and_heading(truth_mm, noisy_mm):
    # Over 200 noise seeds (0.4 mm white noise, 199 samples) the estimates scatter with
    # sigma(kappa)/kappa = 4.6 %, sigma(theta0) = 0.0017 rad and a fitted-path RMS error of at
    # most 0.10 mm; the bounds below are about 3 sigma.
    true_kappa = np.tan(TRUE_PHI) / TRUE_L_MM
    for smooth in (True, False):
        fit = fit_bicycle(FIT_DEPTH_MM, noisy_mm, smooth=smooth)
        assert fit.kappa_per_mm == pytest.approx(true_kappa, rel=0.15)
        assert fit.theta0_rad == pytest.approx(TRUE_THETA0, abs=0.006)
        path = reference_offsets(FIT_DEPTH_MM, fit.l_mm, fit.phi_rad, fit.theta0_rad)
        assert np.sqrt(np.mean((path - truth_mm) ** 2)) < 0.15
        assert fit.rms_mm == pytest.approx(NOISE_MM, rel=0.15)  # residual is the noise
        assert fit.radius_mm == pytest.approx(1.0 / fit.kappa_per_mm)


def test_fit_exact_on_clean_data(truth_mm):
    fit = fit_bicycle(FIT_DEPTH_MM, truth_mm, smooth=False)
    assert fit.kappa_per_mm == pytest.approx(np.tan(TRUE_PHI) / TRUE_L_MM, rel=1e-6)
    assert fit.theta0_rad == pytest.approx(TRUE_THETA0, rel=1e-6)
    assert fit.phi_rad == DEFAULT_PHI_RAD and fit.l_mm == pytest.approx(TRUE_L_MM, rel=1e-6)
    assert fit.rms_mm < 1e-6 and fit.window_samples == 0


def test_fit_large_curvature_clean(truth_mm):
    depth = np.linspace(3.0, 45.0, 85)
    truth = reference_offsets(depth, 20.0, 0.3, 0.2)
    fit = fit_bicycle(depth, truth, smooth=False, l_mm=20.0)
    assert fit.phi_rad == pytest.approx(0.3, rel=1e-6)
    assert fit.theta0_rad == pytest.approx(0.2, rel=1e-6)


def test_smoothing_reduces_noise(truth_mm, noisy_mm):
    # smoothing removes noise from the signal the fit sees; for white noise it leaves the fitted
    # parameters' scatter unchanged (order-2 Savitzky-Golay keeps the near-quadratic path)
    fit = fit_bicycle(FIT_DEPTH_MM, noisy_mm, window_mm=10.0)
    assert fit.window_samples == 21  # 10 mm / 0.5 mm -> 20 -> nearest odd 21
    raw_error = np.sqrt(np.mean((noisy_mm - truth_mm) ** 2))
    smoothed_error = np.sqrt(np.mean((fit.fitted_tip_mm - truth_mm) ** 2))
    assert smoothed_error < 0.5 * raw_error
    assert fit_bicycle(FIT_DEPTH_MM, noisy_mm, window_samples=21).kappa_per_mm == fit.kappa_per_mm


def test_fit_only_curvature_is_identifiable(truth_mm, noisy_mm):
    a = fit_bicycle(FIT_DEPTH_MM, noisy_mm, phi_rad=0.03)
    b = fit_bicycle(FIT_DEPTH_MM, noisy_mm, phi_rad=0.06)
    c = fit_bicycle(FIT_DEPTH_MM, noisy_mm, l_mm=50.0)
    assert b.kappa_per_mm == pytest.approx(a.kappa_per_mm, rel=1e-9)
    assert c.theta0_rad == pytest.approx(a.theta0_rad, rel=1e-9)
    assert b.rms_mm == pytest.approx(a.rms_mm, rel=1e-9)
    assert b.l_mm == pytest.approx(a.l_mm * np.tan(0.06) / np.tan(0.03), rel=1e-9)
    assert c.l_mm == 50.0 and c.phi_rad == pytest.approx(np.arctan(a.kappa_per_mm * 50.0), rel=1e-9)


def test_fit_negative_bend_keeps_phi_sign():
    depth = np.linspace(5.0, 100.0, 96)
    fit = fit_bicycle(depth, reference_offsets(depth, 30.0, -0.03, 0.01), smooth=False)
    assert fit.phi_rad == -DEFAULT_PHI_RAD and fit.l_mm == pytest.approx(30.0, rel=1e-6)
    assert fit.kappa_per_mm < 0


# ----------------------------------------------------------------------------------------------
# argument validation
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(depth_mm=-1.0), "depth_mm"),
        (dict(depth_mm=np.nan), "depth_mm"),
        (dict(l_mm=0.0), "l_mm"),
        (dict(l_mm=[1.0, 2.0]), "l_mm"),
        (dict(phi_rad=2.0), "phi_rad"),
        (dict(theta0_rad=-1.6), "theta0_rad"),
        (dict(theta0_rad="a"), "theta0_rad"),
        (dict(rotations_mm=(30.0, 20.0)), "rotations_mm"),
        (dict(rotations_mm=(-1.0,)), "rotations_mm"),
        (dict(rotations_mm=[[1.0]]), "rotations_mm"),
        (dict(reset_heading="yes"), "reset_heading"),
    ],
)
def test_tip_trajectory_validation(kwargs, name):
    args = dict(depth_mm=[10.0], l_mm=30.0, phi_rad=0.03, theta0_rad=0.04, rotations_mm=(),
                reset_heading=True)
    args.update(kwargs)
    with pytest.raises(ValueError, match=f"^{name}"):
        tip_trajectory(**args)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(target_depth_mm=0.0), "target_depth_mm"),
        (dict(target_offset_mm=np.inf), "target_offset_mm"),
        (dict(grid_mm=-2.0), "grid_mm"),
        (dict(grid_mm=1e-5), "grid_mm"),
        (dict(l_mm=-3.0), "l_mm"),
        (dict(reset_heading=None), "reset_heading"),
    ],
)
def test_optimal_rotation_depth_validation(kwargs, name):
    args = dict(l_mm=30.0, phi_rad=0.03, theta0_rad=0.04, target_depth_mm=160.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=f"^{name}"):
        optimal_rotation_depth(**args)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(depth_mm=np.arange(2.0)), "depth_mm"),
        (dict(depth_mm=np.arange(10.0)[::-1]), "depth_mm"),
        (dict(tip_mm=np.zeros(9)), "tip_mm"),
        (dict(phi_rad=0.03, l_mm=30.0), "phi_rad and l_mm"),
        (dict(phi_rad=0.0), "phi_rad"),
        (dict(l_mm=0.0), "l_mm"),
        (dict(window_mm=0.0), "window_mm"),
        (dict(window_samples=4), "window_samples"),
        (dict(window_samples=11), "window_samples"),
        (dict(window_samples=3.0), "window_samples"),
        (dict(depth_mm=np.r_[0.0, 1.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0]), "depth_mm"),
        (dict(smooth="no"), "smooth"),
    ],
)
def test_fit_bicycle_validation(kwargs, name):
    args = dict(depth_mm=np.arange(10.0), tip_mm=np.zeros(10))
    args.update(kwargs)
    with pytest.raises(ValueError, match=f"^{name}"):
        fit_bicycle(**args)
