"""Checks of the finite-element reference tests/fe_beam.py itself (the other tests trust it).

References: the textbook cantilever with point loads, ``P a^2 (3z - a) / 6EI``; the steady state
of a long insertion into a stiff bed, derived here (below); mesh refinement; and the first-order
convergence of the quasi-static stepping in the insertion step (Richardson).
"""

import math

import numpy as np
import pytest

from fe_beam import FEBeam, fe_insertion

EI = 0.01572  # N m^2, 18G needle
K = 16.24e3   # Pa, Table 6.1 single layer
FT = 0.29     # N
TEMPLATE = dict(EI_Nm2=EI, layers=[(0.0, K)], tissue_z_m=0.036, guide_z_m=0.027)
RULES = ("tip_heading", "tip_position")


def cantilever(z, force, at):
    """Deflection [m] of a clamped beam under a point load ``force`` [N] at ``at`` [m]."""
    return np.where(z >= at, force * at**2 * (3 * z - at), force * z**2 * (3 * at - z)) / (6 * EI)


@pytest.mark.parametrize("rule", RULES)
def test_without_tissue_it_is_a_cantilever_with_point_loads(rule):
    beam = FEBeam(EI_Nm2=EI, layers=[(0.0, 0.0)], tissue_z_m=0.036, guide_z_m=0.027, path_rule=rule)
    beam.step(0.05, -1.0, 0.3)
    z = np.linspace(0.0, 0.086, 23)
    reference = cantilever(z, -1.0, 0.027) + cantilever(z, 0.3, 0.086)
    assert np.max(np.abs(beam.shape(z) - reference)) < 1e-9 * np.max(np.abs(reference))
    assert beam.tip_slope == pytest.approx((-1.0 * 0.027**2 / 2 + 0.3 * 0.086**2 / 2) / EI, rel=1e-9)
    free = FEBeam(kind="base_clamped", EI_Nm2=EI, layers=[(0.0, 0.0)], free_length_m=0.19, path_rule=rule)
    assert free.step(0.05, 0.0, 0.02) == pytest.approx(0.02 * 0.19**3 / (3 * EI), rel=1e-7)
    assert free.clamp_reaction() == pytest.approx((0.02, 0.02 * 0.19), rel=1e-6)


def test_bevel_force_builds_up_over_the_bevel_length():
    full = FEBeam(EI_Nm2=EI, layers=[(0.0, 0.0)], tissue_z_m=0.036)
    ramped = FEBeam(EI_Nm2=EI, layers=[(0.0, 0.0)], tissue_z_m=0.036, bevel_length_m=3.5e-3)
    assert ramped.solve(1e-3, 0.0, FT) == pytest.approx(full.solve(1e-3, 0.0, FT) / 3.5, rel=1e-12)
    assert ramped.solve(5e-3, 0.0, FT) == pytest.approx(full.solve(5e-3, 0.0, FT), rel=1e-12)
    # after a pre-insertion the force builds up over the first bevel length the run cuts
    full = FEBeam(EI_Nm2=EI, layers=[(0.0, K)], tissue_z_m=0.036, pre_insertion_m=10e-3)
    ramped = FEBeam(EI_Nm2=EI, layers=[(0.0, K)], tissue_z_m=0.036, pre_insertion_m=10e-3,
                    bevel_length_m=3.5e-3)
    assert ramped.bevel_force(10e-3, FT) == 0.0
    assert ramped.solve(11e-3, 0.0, FT) == pytest.approx(full.solve(11e-3, 0.0, FT) / 3.5, rel=1e-12)
    assert ramped.solve(13.5e-3, 0.0, FT) == pytest.approx(full.solve(13.5e-3, 0.0, FT), rel=1e-12)


@pytest.mark.parametrize("rule", RULES)
def test_fe_reference_is_mesh_converged(rule):
    depth = np.arange(1.0, 60.5, 1.0) * 1e-3
    coarse = fe_insertion(depth, -1.0, FT, **TEMPLATE, path_rule=rule)
    fine = fe_insertion(depth, -1.0, FT, **TEMPLATE, path_rule=rule, element_m=0.25e-3)
    assert np.max(np.abs(coarse - fine)) * 1e3 < 1e-4


def unsteered_finals(rule, bevel_length_m=0.0, steps_mm=(2.0, 1.0, 0.5)):
    """Final tip [mm] of an unsteered 140 mm insertion from the surface for each step."""
    return np.array([fe_insertion(np.arange(step, 140.0 + 1e-9, step) * 1e-3, 0.0, FT, **TEMPLATE,
                                  path_rule=rule, bevel_length_m=bevel_length_m)[-1] * 1e3
                     for step in steps_mm])


@pytest.mark.parametrize("rule, expected", [("tip_heading", 1.97), ("tip_position", 1.81)])
def test_a_load_jump_makes_the_stepping_first_order(rule, expected):
    """With the full bevel force from entry (a jump of the load at d = 0) the changes halve with
    the step (ratio ~2, first order). Measured [mm] for 2, 1, 0.5 mm steps: heading 5.691, 5.715,
    5.727; tip position 11.843, 11.856, 11.864."""
    finals = unsteered_finals(rule)
    ratio = (finals[0] - finals[1]) / (finals[1] - finals[2])
    assert ratio == pytest.approx(expected, abs=0.05)
    extrapolated = 2 * finals[2] - finals[1]  # Richardson, first order
    assert abs(extrapolated - finals[2]) < 0.01 * abs(finals[2])


def test_the_heading_rule_is_second_order_without_load_jumps():
    """With the bevel force built up over 3.5 mm the trapezoidal cut path leaves no first-order
    term: 2, 1, 0.5, 0.25 mm steps give 5.6458, 5.6482, 5.6498, 5.6498 mm (a backward-Euler path
    moves by ~0.03 mm per halving)."""
    finals = unsteered_finals("tip_heading", 3.5e-3, (2.0, 1.0, 0.5, 0.25))
    assert np.max(np.abs(np.diff(finals))) < 0.004
    assert abs(finals[-1] - finals[-2]) < 0.001


@pytest.mark.parametrize("rule, factor", [("tip_heading", 0.5), ("tip_position", 1.0)])
def test_stiff_bed_steady_state_curvature(rule, factor):
    """Deep in a stiff bed the tip turns at a constant rate, d theta / d d = kappa.

    Near the tip the needle is ``u = u_t + w`` with ``u_t`` the cut path (locally an arc of
    curvature kappa, so ``u_t'''' = 0``) and ``w = exp(-lam x) (A cos lam x + B sin lam x)``,
    ``lam = (K / 4EI)^(1/4)``, ``x`` the distance behind the tip: the beam on an elastic bed. At
    the free tip ``u'' = 0`` (``w'' = -kappa``) and ``EI u''' = -F``. The rule adds the third
    condition: under tip_heading the path leaves along the tip's heading (``w' = 0``), which
    gives ``A = B`` and ``kappa = F / (2 EI lam)``; under tip_position it passes through the tip
    (``w = 0``), ``A = 0`` and ``kappa = F / (EI lam)``. Measured between 100 and 140 mm at
    K = 1 MPa (1 / lam = 16 mm): with 1 and 0.5 mm steps, Richardson-extrapolated to 0.1 %.
    """
    stiff = 1e6
    lam = (stiff / (4 * EI)) ** 0.25
    kappa = factor * FT / (EI * lam)
    rates = []
    for step in (1.0, 0.5):
        beam = FEBeam(EI_Nm2=EI, layers=[(0.0, stiff)], tissue_z_m=0.036, guide_z_m=0.027, path_rule=rule)
        slopes = {}
        for d in np.arange(step, 140.0 + 1e-9, step):
            beam.step(d * 1e-3, 0.0, FT)
            slopes[round(d, 6)] = beam.tip_slope
        rates.append((slopes[140.0] - slopes[100.0]) / 0.04)
    assert rates[1] == pytest.approx(kappa, rel=0.02)
    assert 2 * rates[1] - rates[0] == pytest.approx(kappa, rel=1e-3)


def test_heading_rule_cuts_along_the_tip_heading_and_retraction_cuts_nothing():
    beam = FEBeam(**TEMPLATE, path_rule="tip_heading", pre_insertion_m=5e-3)
    beam.step(10e-3, 0.0, FT)
    depths, cut = beam.path
    assert depths.tolist() == [0.0, 5e-3, 10e-3]
    assert cut[-1] == pytest.approx(5e-3 * (0.0 + beam.tip_slope) / 2, rel=1e-12)  # trapezoidal, straight start
    tip = beam.step(8e-3, 0.0, FT)  # shallower: nothing is cut, the springs hold on the old path
    assert len(beam.path[0]) == 3 and math.isfinite(tip)
    position = FEBeam(**TEMPLATE, path_rule="tip_position")
    assert position.step(4e-3, 0.0, FT) == pytest.approx(position.path[1][-1], rel=1e-12)
