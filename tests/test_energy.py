"""Tests of needlesim.models.energy (thesis Chapter 6, Section 6.2, and Section 7.1.2).

References, none produced by the code under test:

* the independent Euler-Bernoulli finite-element beam of tests/fe_beam.py (Hermite cubic
  elements of at most 1 mm, consistent spring bed over the inserted part tied to the cut path
  with either rule, point loads at the guide and the tip); it is checked in tests/test_fe_beam.py;
* the textbook cantilever with point loads, ``P a^2 (3z - a) / 6EI`` (K = 0, one step);
* the clamped-free modes as printed in thesis (6.9)/(6.10), with the textbook eigenvalues, and
  numerical quadrature of their products;
* the Section 6.5 sensitivity figures published in the thesis text (Fig. 6.7b discussion).
"""

import math

import fe_beam
import numpy as np
import pytest

from needlesim.models import energy
from needlesim.models.energy import (DEFAULT_N_MODES, InsertionModel, InsertionResponse,
                                     bordered_solve, cantilever_eigenvalues, cantilever_modes,
                                     deflections_mm, identify_tip_force, insertion_depths,
                                     simulate_insertion, strain_integrals)
from needlesim.models.profiles import bevel_sign, lateral_force_profile

EI = 0.01572  # N m^2, 18G needle (thesis Section 3.2.2)

# Thesis Section 6.3.1 / Table 6.1: c = 36 mm (scenarios 1-4) or 42 mm (5-6), c1 = 9 mm, so the
# guide sits at c2 = c - c1; K = 16.24 kPa and F_t = 0.29 N (single layer, Fig. 6.2c / 6.3a);
# K1 = 21.59 kPa to 50 mm, K2 = 13.36 kPa beyond, F_t = 0.33 N (two layers, Fig. 6.3b).
SINGLE = dict(tissue_mm=36.0, guide_mm=27.0, layers=16.24)
TWO_LAYER = dict(tissue_mm=42.0, guide_mm=33.0, layers=[(0.0, 21.59), (50.0, 13.36)])
FT_SINGLE, FT_TWO = 0.29, 0.33
DEPTH = insertion_depths(140.0)  # 1 mm steps to 140 mm
RULES = ("tip_position", "tip_heading")  # needlesim.conventions, "Tissue physics"


def scenario_3_loads(depth):
    """Table 6.1 scenario 3: F_l = -2.5 N from 20 mm, removed at 100 mm, rotation at 100 mm."""
    return lateral_force_profile(depth, [(20.0, 100.0, -2.5)]), FT_SINGLE * bevel_sign(depth, [100.0])


# ------------------------------------------------------------------- finite-element reference


def fe_kwargs(tissue_mm, guide_mm, layers, pre_insertion_mm=0.0, path_rule="tip_position",
              bevel_length_mm=0.0, element_mm=1.0, path_relaxation_mm=None):
    """:class:`fe_beam.FEBeam` keyword arguments (SI) of the template setup given as the energy
    model takes it (mm, kPa; the energy module's default rule, the thesis's)."""
    layers = [(0.0, layers)] if np.ndim(layers) == 0 else layers
    relaxation = {} if path_relaxation_mm is None else {"relaxation_m": path_relaxation_mm * 1e-3}
    return dict(EI_Nm2=EI, layers=[(start * 1e-3, k * 1e3) for start, k in layers],
                tissue_z_m=tissue_mm * 1e-3, guide_z_m=guide_mm * 1e-3,
                pre_insertion_m=pre_insertion_mm * 1e-3, path_rule=path_rule,
                bevel_length_m=bevel_length_mm * 1e-3, element_m=element_mm * 1e-3, **relaxation)


def fe_insertion(depth_mm, lateral, tip_force, tissue_mm, guide_mm, layers, **options):
    """The FE reference's tip [mm] at the step depths ``depth_mm`` (arguments as ``fe_kwargs``)."""
    return fe_beam.fe_insertion(np.asarray(depth_mm) * 1e-3, lateral, tip_force,
                                **fe_kwargs(tissue_mm, guide_mm, layers, **options)) * 1e3


def fe_base_clamped(free_mm, stiffness_kPa, tip_force, depths, pre_mm, path_rule="tip_position",
                    bevel_length_mm=0.0, path_relaxation_mm=None, cutting_offset_mm=0.0):
    """The FE reference's tip [mm] on the base-clamped bench (clamp moving with the needle base;
    the cutting offset, if any, on the +y side)."""
    relaxation = ({} if path_relaxation_mm is None else
                  {"relaxation_m": path_relaxation_mm * 1e-3, "cutting_offset_m": cutting_offset_mm * 1e-3})
    return fe_beam.fe_insertion(np.asarray(depths) * 1e-3, 0.0, tip_force, 1.0, kind="base_clamped", EI_Nm2=EI,
                                layers=[(0.0, stiffness_kPa * 1e3)], free_length_m=free_mm * 1e-3,
                                pre_insertion_m=pre_mm * 1e-3, path_rule=path_rule,
                                bevel_length_m=bevel_length_mm * 1e-3, **relaxation) * 1e3


@pytest.fixture(scope="module")
def fe_scenario_1():
    return fe_insertion(DEPTH, 0.0, FT_SINGLE, **SINGLE)


@pytest.fixture(scope="module")
def fe_scenario_3():
    return fe_insertion(DEPTH, *scenario_3_loads(DEPTH), **SINGLE)


# ------------------------------------------------------------------------ against the FE beam


def test_scenario_1_matches_fe(fe_scenario_1):
    result = simulate_insertion(DEPTH, 0.0, FT_SINGLE, **SINGLE)
    assert np.max(np.abs(result.tip_mm - fe_scenario_1)) < 0.1
    assert result.tip_mm[-1] > 5.0  # the bevel alone deflects the needle toward +y by ~12 mm


def test_scenario_3_matches_fe_with_both_apis(fe_scenario_3):
    lateral, tip_force = scenario_3_loads(DEPTH)
    result = simulate_insertion(DEPTH, lateral, tip_force, **SINGLE)
    assert np.max(np.abs(result.tip_mm - fe_scenario_3)) < 0.1
    model = InsertionModel(**SINGLE)
    stepped = [model.step(d, f, t) for d, f, t in zip(DEPTH, lateral, tip_force)]
    assert np.max(np.abs(np.array(stepped) - fe_scenario_3)) < 0.1


def table_6_1(name):
    """Setup and loads along DEPTH of a Table 6.1 scenario (1, 3, 5 or 6)."""
    lateral, tip_force = scenario_3_loads(DEPTH)
    return {1: (SINGLE, 0.0, FT_SINGLE), 3: (SINGLE, lateral, tip_force), 5: (TWO_LAYER, 0.0, FT_TWO),
            6: (TWO_LAYER, lateral, tip_force * FT_TWO / FT_SINGLE)}[name]


@pytest.mark.parametrize("scenario", [1, 3, 5, 6])
@pytest.mark.parametrize("rule, bevel_mm, tolerance_mm", [("tip_position", 0.0, 0.1), ("tip_heading", 3.5, 0.05),
                                                        ("tip_relaxation", 3.5, 0.05)])
def test_table_6_1_scenarios_match_fe_under_every_rule(scenario, rule, bevel_mm, tolerance_mm):
    """Default modes. Measured max |error| [mm], scenarios 1, 3, 5, 6: tip_position 0.012, 0.007,
    0.015, 0.007; tip_heading (10 modes) 0.030, 0.011, 0.037, 0.013; tip_relaxation (3.5 mm, 10 modes)
    0.010, 0.004, 0.013, 0.004."""
    setup, lateral, tip_force = table_6_1(scenario)
    physics = dict(path_rule=rule, bevel_length_mm=bevel_mm)
    if rule == "tip_relaxation":
        physics["path_relaxation_mm"] = 3.5
    fe = fe_insertion(DEPTH, lateral, tip_force, **setup, **physics)
    result = simulate_insertion(DEPTH, lateral, tip_force, **setup, **physics)
    assert np.max(np.abs(result.tip_mm - fe)) < tolerance_mm


@pytest.mark.parametrize("advance", [1e-6, 1e-3, 0.25, 1.0, 3.5, 20.0])
def test_relaxation_weights_solve_the_path_equation_exactly(advance):
    """p_new = alpha p_prev + w_prev f_prev + w_new f_new against scipy's solve_ivp of
    dp/ds = f(s) - p / l with f linear over the advance (l = 3.5), for the energy model's weights and
    the finite-element beam's own (the series branch below a = 1e-4 included); and the limits: the
    trapezoidal rule as l grows, the end value l f_new as l -> 0."""
    from scipy.integrate import solve_ivp

    relaxation, p_prev, f_prev, f_new = 3.5, 0.7, -0.2, 0.9
    exact = solve_ivp(lambda s, p: f_prev + (f_new - f_prev) * s / advance - p / relaxation, (0.0, advance),
                      [p_prev], rtol=1e-12, atol=1e-14).y[0, -1]
    for weights in (energy.relaxation_weights, fe_beam.relaxation_weights):
        alpha, w_prev, w_new = weights(advance, relaxation)
        assert alpha * p_prev + w_prev * f_prev + w_new * f_new == pytest.approx(exact, rel=1e-9, abs=1e-15)
    alpha, w_prev, w_new = energy.relaxation_weights(advance, 1e9)
    assert (alpha, w_prev, w_new) == pytest.approx((1.0, advance / 2, advance / 2), rel=1e-6)
    alpha, w_prev, w_new = energy.relaxation_weights(advance, advance * 1e-6)
    assert alpha == pytest.approx(0.0, abs=1e-12) and w_new == pytest.approx(advance * 1e-6, rel=1e-5)


def test_relaxation_rule_after_a_path_reset_integrates_its_equation_from_the_tip_on_the_path():
    """After a reset from a recorded path the tip stands on the path's last point at its last
    segment's slope (InsertionModel.reset), so the first new path point is the exact solution of
    dp/ds = theta + (u_tip - p) / l over the step (conventions) with f = theta + u_tip / l linear
    from that start to the solved configuration: alpha p_last + w_prev f_last + w_new f_new
    (energy.relaxation_weights, checked against solve_ivp above), with theta and u_tip of the
    solved needle read from its shape."""
    relaxation_mm, slope = 3.5, 0.08
    model = InsertionModel(36.0, 27.0, 16.24, path_rule="tip_relaxation", path_relaxation_mm=relaxation_mm)
    model.reset(path_depth_mm=[0.0, 10.0, 20.0], path_tip_mm=[0.0, 10.0 * slope, 20.0 * slope])
    model.step(21.0, 0.0, 0.3)
    length, h = model.length_mm, 1e-4
    tip, theta = model.shape(length), (model.shape(length) - model.shape(length - h)) / h
    alpha, w_prev, w_new = energy.relaxation_weights(1.0, relaxation_mm)  # lengths in mm throughout
    start = 20.0 * slope
    expected = alpha * start + w_prev * (slope + start / relaxation_mm) + w_new * (theta + tip / relaxation_mm)
    assert model.tip_path.tip_mm[-1] == pytest.approx(expected, abs=1e-5)


def test_heading_rule_stepping_equals_the_replay_and_cuts_along_the_heading():
    lateral, tip_force = scenario_3_loads(DEPTH)
    physics = dict(path_rule="tip_heading", bevel_length_mm=3.5)
    replay = simulate_insertion(DEPTH, lateral, tip_force, **SINGLE, **physics)
    model = InsertionModel(**SINGLE, **physics)

    def tip_slope():
        return (model.shape(model.length_mm) - model.shape(model.length_mm - 1e-3)) / 1e-3

    stepped = [model.step(d, f, t) for d, f, t in zip(DEPTH[:-1], lateral[:-1], tip_force[:-1])]
    previous_slope = tip_slope()
    stepped.append(model.step(DEPTH[-1], lateral[-1], tip_force[-1]))
    assert np.max(np.abs(np.array(stepped) - replay.tip_mm)) < 1e-9
    assert replay.shape_u_mm[-1] == pytest.approx(stepped[-1], abs=1e-9)
    assert model.path_rule == "tip_heading"
    cut, trajectory = model.tip_path, model.tip_trajectory
    assert np.array_equal(cut.depth_mm, trajectory.depth_mm) and trajectory.tip_mm[-1] == model.tip_mm
    assert np.max(np.abs(cut.tip_mm - trajectory.tip_mm)) > 0.01  # the tip sits off the cut path
    # 1 mm along the mean of the last two headings (the trapezoidal cut)
    assert cut.tip_mm[-1] - cut.tip_mm[-2] == pytest.approx((previous_slope + tip_slope()) / 2, rel=1e-3)
    position = InsertionModel(**SINGLE)
    position.step(1.0, 0.0, FT_SINGLE)
    assert position.tip_path.tip_mm[-1] == position.tip_mm


@pytest.mark.parametrize("rule", RULES)
def test_bevel_force_builds_up_over_the_bevel_length(rule):
    full = InsertionModel(**SINGLE, path_rule=rule)
    ramped = InsertionModel(**SINGLE, path_rule=rule, bevel_length_mm=3.5)
    assert ramped.step(1.0, 0.0, FT_SINGLE) == pytest.approx(full.step(1.0, 0.0, FT_SINGLE) / 3.5, rel=1e-12)
    assert ramped.base_resultants()[0] == pytest.approx(full.base_resultants()[0] / 3.5, rel=1e-9)
    # identification and the inverse model return the full force, not the part acting
    tip = ramped.predict(2.0, -0.5, FT_SINGLE)
    assert float(ramped.tip_force_for_tip(2.0, tip, -0.5)) == pytest.approx(FT_SINGLE, rel=1e-9)
    assert float(ramped.lateral_force_for_tip(2.0, tip, FT_SINGLE)) == pytest.approx(-0.5, rel=1e-9)
    depth = insertion_depths(140.0)
    trajectory = simulate_insertion(depth, 0.0, FT_SINGLE, **SINGLE, path_rule=rule, bevel_length_mm=3.5)
    estimate = identify_tip_force(depth, trajectory.tip_mm, **SINGLE, from_depth_mm=1.0, path_rule=rule,
                                  bevel_length_mm=3.5)
    assert np.allclose(estimate.tip_force_N, FT_SINGLE, rtol=1e-9)


@pytest.mark.parametrize("rule", RULES)
def test_bevel_force_builds_up_after_the_pre_insertion(rule):
    """The pre-insertion is cut straight without load: the force builds up over the first bevel
    length of tissue the run cuts, ``F_t min(1, (d - d_pre) / b)`` (conventions, "Bevel force")."""
    full = InsertionModel(**SINGLE, path_rule=rule)
    ramped = InsertionModel(**SINGLE, path_rule=rule, bevel_length_mm=3.5)
    full.reset(10.0)
    ramped.reset(10.0)
    first = full.step(11.0, 0.0, FT_SINGLE)
    assert ramped.step(11.0, 0.0, FT_SINGLE) == pytest.approx(first / 3.5, rel=1e-12)
    assert ramped.base_resultants()[0] == pytest.approx(full.base_resultants()[0] / 3.5, rel=1e-9)
    tip = ramped.predict(12.0, -0.5, FT_SINGLE)
    assert float(ramped.tip_force_for_tip(12.0, tip, -0.5)) == pytest.approx(FT_SINGLE, rel=1e-9)
    assert float(ramped.lateral_force_for_tip(12.0, tip, FT_SINGLE)) == pytest.approx(-0.5, rel=1e-9)
    ramped.reset(path_depth_mm=[0.0, 10.0], path_tip_mm=[0.0, 0.0])  # a recorded path: from the surface
    full.reset(path_depth_mm=[0.0, 10.0], path_tip_mm=[0.0, 0.0])
    assert ramped.step(11.0, 0.0, FT_SINGLE) == pytest.approx(full.step(11.0, 0.0, FT_SINGLE), rel=1e-12)
    # the replay, stepping and identification share the rule
    depth = insertion_depths(140.0, 1.0, start_mm=10.0)
    physics = dict(path_rule=rule, bevel_length_mm=3.5)
    replay = simulate_insertion(depth, 0.0, FT_SINGLE, **SINGLE, **physics, pre_insertion_mm=10.0)
    model = InsertionModel(**SINGLE, **physics)
    model.reset(10.0)
    stepped = [model.step(d, 0.0, FT_SINGLE) for d in depth]
    assert np.max(np.abs(np.array(stepped) - replay.tip_mm)) < 1e-9
    estimate = identify_tip_force(depth, replay.tip_mm, **SINGLE, from_depth_mm=11.0, **physics,
                                  pre_insertion_mm=10.0)
    assert np.allclose(estimate.tip_force_N, FT_SINGLE, rtol=1e-9)
    with pytest.raises(ValueError, match="^depth_mm must be > pre_insertion_mm"):
        identify_tip_force(depth, replay.tip_mm, **SINGLE, **physics, pre_insertion_mm=11.0)


@pytest.mark.parametrize("rule", RULES)
def test_pre_inserted_bevel_ramp_matches_fe(rule):
    """Pre-inserted 10 mm, bevel 3.5 mm, guide force -2 N from 20 to 80 mm. Measured max |error|
    [mm], single / two layers: tip_position 0.012 / 0.015, tip_heading (10 modes) 0.027 / 0.035."""
    depth = insertion_depths(140.0, 1.0, start_mm=10.0)
    lateral = lateral_force_profile(depth, [(20.0, 80.0, -2.0)])
    physics = dict(path_rule=rule, bevel_length_mm=3.5, pre_insertion_mm=10.0)
    for setup, tip_force in ((SINGLE, FT_SINGLE), (TWO_LAYER, FT_TWO)):
        fe = fe_insertion(depth, lateral, tip_force, **setup, **physics)
        result = simulate_insertion(depth, lateral, tip_force, **setup, **physics)
        assert np.max(np.abs(result.tip_mm - fe)) < 0.05


def test_heading_rule_identifies_the_tip_force_of_the_fe_trajectory():
    """Measured: mean 0.2921 N (+0.7 %), every sample within 1.8 % (10 modes)."""
    physics = dict(path_rule="tip_heading", bevel_length_mm=3.5)
    trajectory = fe_insertion(DEPTH, 0.0, FT_SINGLE, **SINGLE, **physics)
    estimate = identify_tip_force(DEPTH, trajectory, **SINGLE, **physics)
    assert estimate.mean_N == pytest.approx(FT_SINGLE, rel=0.01)
    assert np.allclose(estimate.tip_force_N, FT_SINGLE, rtol=0.02)


def test_layer_boundary_inside_coarse_steps_and_pre_insertion_match_fe():
    depth = insertion_depths(140.0, 3.0, start_mm=10.0)  # nodes 13, 16, ..., 49, 52: 50 inside
    lateral = lateral_force_profile(depth, [(20.0, 80.0, -2.0)])
    fe = fe_insertion(depth, lateral, FT_TWO, **TWO_LAYER, pre_insertion_mm=10.0)
    result = simulate_insertion(depth, lateral, FT_TWO, **TWO_LAYER, pre_insertion_mm=10.0)
    assert np.max(np.abs(result.tip_mm - fe)) < 0.1


def test_final_shape_matches_fe_beam_shape(fe_scenario_1):
    # The final shape's tip is the last trajectory point, and a clamp at the template: u(0) = 0.
    result = simulate_insertion(DEPTH, 0.0, FT_SINGLE, **SINGLE)
    assert result.shape_z_mm[-1] == pytest.approx(36.0 + 140.0)
    assert result.shape_u_mm[-1] == pytest.approx(fe_scenario_1[-1], abs=0.1)
    assert result.shape_u_mm[0] == pytest.approx(0.0, abs=1e-12)


# ---------------------------------------------------------------------------- closed form


def test_without_tissue_one_step_is_a_cantilever_with_point_loads():
    model = InsertionModel(36.0, 27.0, 0.0)
    model.step(50.0, -1.0, 0.3)
    z = np.linspace(0.0, 86.0, 12)

    def cantilever(force, at_mm):
        a, zz = at_mm * 1e-3, z * 1e-3
        u = np.where(zz >= a, force * a**2 * (3 * zz - a), force * zz**2 * (3 * a - zz)) / (6 * EI)
        return u * 1e3

    reference = cantilever(-1.0, 27.0) + cantilever(0.3, 86.0)
    assert np.max(np.abs(model.shape(z) - reference)) < 1e-3 * np.max(np.abs(reference))
    assert model.tip_mm == pytest.approx(reference[-1], rel=1e-3)


# ------------------------------------------------------------------------------ convergence


@pytest.mark.parametrize("steered", [False, True])
def test_default_mode_count_is_converged(steered):
    """Adding two modes moves the final tip by <= 0.05 mm. Measured (final tip, mm): unsteered
    n = 4, 6, 8, 10: 11.760, 11.828, 11.844, 11.850; scenario 3: 0.446, 0.395, 0.396, 0.397."""
    loads = scenario_3_loads(DEPTH) if steered else (0.0, FT_SINGLE)
    tips = {n: simulate_insertion(DEPTH, *loads, **SINGLE, n_modes=n).tip_mm[-1]
            for n in (DEFAULT_N_MODES, DEFAULT_N_MODES + 2)}
    assert abs(tips[DEFAULT_N_MODES + 2] - tips[DEFAULT_N_MODES]) <= 0.05


def test_too_few_modes_fail_the_convergence_criterion():
    tips = [simulate_insertion(DEPTH, 0.0, FT_SINGLE, **SINGLE, n_modes=n).tip_mm[-1] for n in (2, 4)]
    assert abs(tips[1] - tips[0]) > 0.05


def test_halving_the_step_changes_the_final_tip_little():
    """First order in the step. Unsteered, 1 -> 0.5 mm moves the final tip by ~0.007 mm; with the
    scenario 3 load jumps (F_l on and off, an instant rotation) by ~0.1 mm of the 11.8 mm that
    steering removes, and the change halves with the step."""
    finals = {}
    for step in (1.0, 0.5, 0.25):
        depth = insertion_depths(140.0, step)
        finals[step] = (simulate_insertion(depth, 0.0, FT_SINGLE, **SINGLE).tip_mm[-1],
                        simulate_insertion(depth, *scenario_3_loads(depth), **SINGLE).tip_mm[-1])
    unsteered = [finals[s][0] for s in (1.0, 0.5, 0.25)]
    steered = [finals[s][1] for s in (1.0, 0.5, 0.25)]
    assert abs(unsteered[1] - unsteered[0]) < 0.02
    assert abs(steered[1] - steered[0]) < 0.15
    assert abs(steered[2] - steered[1]) < 0.7 * abs(steered[1] - steered[0])


@pytest.mark.parametrize("rule", RULES)
def test_sub_steps_are_finer_steps_with_the_loads_held(rule):
    """``max_step_mm`` divides each step into equal sub-steps with the step's loads: the same as
    stepping the finer depths by hand, on the stepping and the vectorised API, under both rules."""
    depth = insertion_depths(140.0, 1.0, 5.0)
    lateral, tip_force = scenario_3_loads(depth)
    options = dict(path_rule=rule, bevel_length_mm=3.5)
    capped = InsertionModel(**SINGLE, **options, max_step_mm=0.3)
    by_hand = InsertionModel(**SINGLE, **options)
    capped.reset(5.0)
    by_hand.reset(5.0)
    tips, reference, previous = [], [], 5.0
    for d, f, t in zip(depth, lateral, tip_force):
        tips.append(capped.step(d, f, t))
        for sub in previous + (d - previous) * np.arange(1, 5) / 4:  # 1 mm / 0.3 mm: 4 sub-steps
            tip = by_hand.step(sub, f, t)
        reference.append(tip)
        previous = d
    assert np.max(np.abs(np.array(tips) - reference)) < 1e-9
    replay = simulate_insertion(depth, lateral, tip_force, **SINGLE, **options, pre_insertion_mm=5.0,
                                max_step_mm=0.3)
    assert np.max(np.abs(replay.tip_mm - tips)) < 1e-9
    assert np.max(np.abs(replay.shape_u_mm - capped.shape(replay.shape_z_mm))) < 1e-9
    assert capped.base_resultants() == pytest.approx(by_hand.base_resultants(), rel=1e-9)


@pytest.mark.parametrize("rule", RULES)
def test_responses_over_sub_steps_agree_with_the_committed_step(rule):
    """predict, guide_response and the inverse model superpose sub-stepped copies; stepping with
    their loads reproduces them."""
    model = InsertionModel(**SINGLE, path_rule=rule, max_step_mm=0.25)
    for d in insertion_depths(60.0):
        model.step(d, -1.0, FT_SINGLE)
    offset, compliance = model.guide_response(61.0, FT_SINGLE)
    predicted = model.predict(61.0, np.array([-2.0, 0.5]), FT_SINGLE)
    force = float(model.lateral_force_for_tip(61.0, 1.5, FT_SINGLE))
    tip_force = float(model.tip_force_for_tip(61.0, 1.5, -2.0))
    for lateral, expected in zip((-2.0, 0.5), predicted):
        trial = model.copy()
        assert trial.step(61.0, lateral, FT_SINGLE) == pytest.approx(expected, abs=1e-9)
        assert trial.shape(SINGLE["guide_mm"]) == pytest.approx(offset + compliance * lateral, abs=1e-9)
    assert model.copy().step(61.0, force, FT_SINGLE) == pytest.approx(1.5, abs=1e-9)
    assert model.copy().step(61.0, -2.0, tip_force) == pytest.approx(1.5, abs=1e-9)
    assert model.depth_mm == 60.0  # nothing committed


# --------------------------------------------------------------------- thesis Section 6.5


def test_section_6_5_sensitivity_reductions():
    """Thesis Section 6.5 / Fig. 6.7b: with F_l held from d_l to 140 mm, the final tip falls by
    ~90 % for -3.5 N from 10 mm, ~40 % for -1.5 N from 10 mm, and almost not at all from 60 mm,
    versus the unsteered insertion. Measured: 90.6 %, 38.8 %, and -1.4 to -3.2 % from 60 mm."""
    response = InsertionResponse(DEPTH, **SINGLE)
    unsteered = response.simulate(0.0, FT_SINGLE).tip_mm[-1]
    forces, starts = (-1.5, -2.5, -3.5), (10.0, 15.0, 20.0, 30.0, 40.0, 50.0, 60.0)
    lateral = np.array([[lateral_force_profile(DEPTH, [(d, None, f)]) for d in starts] for f in forces])
    final = response.simulate(lateral, FT_SINGLE).tip_mm[..., -1]
    reduction = 100.0 * (1.0 - final / unsteered)
    assert reduction[2, 0] == pytest.approx(90.0, abs=5.0)
    assert reduction[0, 0] == pytest.approx(40.0, abs=5.0)
    assert np.all(np.abs(reduction[:, -1]) < 5.0)
    assert np.all(np.diff(reduction, axis=1) < 0)  # the reduction declines with d_l
    assert np.all(np.diff(reduction[:, :-1], axis=0) > 0)  # and grows with |F_l| (d_l <= 50 mm)


# ------------------------------------------------------------ identification and inverse model


def test_tip_force_identified_from_fe_trajectory(fe_scenario_1, fe_scenario_3):
    estimate = identify_tip_force(DEPTH, fe_scenario_1, **SINGLE)
    assert estimate.mean_N == pytest.approx(FT_SINGLE, rel=0.01)
    beyond = DEPTH >= 30.0
    assert np.allclose(estimate.tip_force_N[beyond], FT_SINGLE, rtol=0.01)

    lateral, tip_force = scenario_3_loads(DEPTH)
    signs = bevel_sign(DEPTH, [100.0])
    steered = identify_tip_force(DEPTH, fe_scenario_3, **SINGLE, lateral_force_N=lateral,
                                 bevel_sign=signs, from_depth_mm=50.0, to_depth_mm=120.0)
    assert steered.mean_N == pytest.approx(FT_SINGLE, rel=0.01)
    assert np.allclose(steered.tip_force_N, FT_SINGLE, rtol=0.01)
    assert (steered.from_depth_mm, steered.to_depth_mm) == (50.0, 120.0)


def test_tip_force_identification_with_surface_sample_and_wrong_force_is_detected(fe_scenario_1):
    depth = np.concatenate(([0.0], DEPTH))
    tip = np.concatenate(([0.0], fe_scenario_1))
    estimate = identify_tip_force(depth, tip, **SINGLE)
    assert math.isnan(estimate.tip_force_N[0])
    assert estimate.mean_N == pytest.approx(FT_SINGLE, rel=0.01)
    # a trajectory made with a larger tip force identifies as a larger force
    stronger = fe_insertion(DEPTH[:60], 0.0, 0.4, **SINGLE)
    assert identify_tip_force(DEPTH[:60], stronger, **SINGLE).mean_N == pytest.approx(0.4, rel=0.01)


def model_reset_to_fe_path(beam, rule):
    """An energy model of the Table 6.1 single-layer setup holding the FE beam's cut path."""
    model = InsertionModel(**SINGLE, path_rule=rule)
    depths, cut = beam.path
    model.reset(path_depth_mm=depths * 1e3, path_tip_mm=cut * 1e3)
    return model


@pytest.mark.parametrize("rule", RULES)
def test_inverse_model_gives_the_force_the_fe_beam_needs(rule):
    beam = fe_beam.FEBeam(**fe_kwargs(**SINGLE, path_rule=rule))
    for d in DEPTH[:40]:
        beam.step(d * 1e-3, 0.0, FT_SINGLE)
    model = model_reset_to_fe_path(beam, rule)
    for depth, desired in ((41.0, 0.0), (45.0, -0.5)):
        force = float(model.lateral_force_for_tip(depth, desired, FT_SINGLE))
        fe_force = beam.lateral_force_for_tip(depth * 1e-3, FT_SINGLE, desired * 1e-3)
        assert force == pytest.approx(fe_force, rel=0.005)
        reached = beam.solve(depth * 1e-3, force, FT_SINGLE) * 1e3
        assert reached == pytest.approx(desired, abs=0.01)
    assert model.depth_mm == 40.0  # nothing committed
    forces = model.lateral_force_for_tip(41.0, np.array([0.0, 0.5]), FT_SINGLE)
    assert forces.shape == (2,) and forces[1] > forces[0]


@pytest.mark.parametrize("rule", RULES)
def test_one_step_tip_force_identification_inverts_the_fe_step(rule):
    beam = fe_beam.FEBeam(**fe_kwargs(**SINGLE, path_rule=rule))
    for d in DEPTH[:30]:
        beam.step(d * 1e-3, -1.0, 0.25)
    tip = beam.solve(31e-3, -1.0, 0.25) * 1e3
    model = model_reset_to_fe_path(beam, rule)
    assert float(model.tip_force_for_tip(31.0, tip, -1.0)) == pytest.approx(0.25, rel=0.01)


def test_bordered_solve_against_dense_elimination():
    rng = np.random.default_rng(1)
    matrix = rng.normal(size=(5, 5)) + 5 * np.eye(5)
    rhs, direction, tip = rng.normal(size=5), rng.normal(size=5), 0.7
    g, load = bordered_solve(matrix, rhs, direction, tip)
    # closed form: g = A^-1 (rhs + load b), 1^T g = tip
    a_rhs, a_b = np.linalg.solve(matrix, rhs), np.linalg.solve(matrix, direction)
    expected = (tip - a_rhs.sum()) / a_b.sum()
    assert load == pytest.approx(expected)
    assert g == pytest.approx(a_rhs + expected * a_b)


# ------------------------------------------------------------------------------------ modes

# Textbook clamped-free eigenvalues (Blevins, Formulas for Natural Frequency, Table 8-1).
TEXTBOOK_BETA = [1.87510407, 4.69409113, 7.85475744, 10.99554073, 14.13716839, 17.27875953]


def printed_mode(x, beta, derivative=0):
    """Thesis (6.9)/(6.10), with the printed gamma and kappa, differentiated analytically."""
    gamma = (np.sin(beta) + np.sinh(beta)) / (np.cos(beta) + np.cosh(beta))
    kappa = np.sin(beta) - np.sinh(beta) - gamma * (np.cos(beta) - np.cosh(beta))
    b = beta * x
    terms = [(np.sin(b), np.sinh(b), np.cos(b), np.cosh(b)),
             (np.cos(b), np.cosh(b), -np.sin(b), np.sinh(b)),
             (-np.sin(b), np.sinh(b), -np.cos(b), np.cosh(b))][derivative]
    return beta**derivative * (terms[0] - terms[1] - gamma * (terms[2] - terms[3])) / kappa


def test_eigenvalues_are_the_roots_not_the_printed_1_857():
    beta = cantilever_eigenvalues(6)
    assert beta == pytest.approx(TEXTBOOK_BETA, abs=1e-7)
    assert abs(beta[0] - 1.857) > 0.01  # the thesis's printed beta_1 is a typo
    many = cantilever_eigenvalues(40)  # cos b cosh b = -1, in its well-conditioned form
    assert np.all(np.abs(np.cos(many) + 1.0 / np.cosh(many)) < 1e-13)
    assert np.all(np.abs(many - (np.arange(1, 41) - 0.5) * np.pi) < 0.31)
    assert np.all(np.diff(many) > 2.5)  # one root per interval, none skipped


def test_modes_equal_the_printed_form_and_are_orthogonal():
    x_gauss, w_gauss = np.polynomial.legendre.leggauss(80)
    x, w = 0.5 * (x_gauss + 1.0), 0.5 * w_gauss
    for derivative in (0, 1, 2):
        printed = np.stack([printed_mode(x, b, derivative) for b in TEXTBOOK_BETA], axis=-1)
        assert np.allclose(cantilever_modes(x, 6, derivative), printed, atol=1e-6)
    second = np.stack([printed_mode(x, b, 2) for b in TEXTBOOK_BETA], axis=-1)
    quadrature = (second * w[:, None]).T @ second
    assert np.allclose(strain_integrals(6), quadrature, rtol=1e-6, atol=1e-6 * quadrature.max())
    assert np.max(np.abs(quadrature - np.diag(np.diag(quadrature)))) < 1e-6 * quadrature.max()


def test_modes_are_normalised_and_stable_for_many_modes():
    n = 60
    ends = cantilever_modes(np.array([0.0, 1.0]), n)
    assert np.allclose(ends[1], 1.0) and np.allclose(ends[0], 0.0, atol=1e-12)
    assert np.allclose(cantilever_modes(np.array([0.0]), n, 1), 0.0, atol=1e-10)
    # free end: no moment, no shear (relative to the mode's scale b^2, b^3)
    beta = cantilever_eigenvalues(n)
    assert np.all(np.abs(cantilever_modes(np.array([1.0]), n, 2)[0]) < 1e-8 * beta**2)
    assert np.all(np.abs(cantilever_modes(np.array([1.0]), n, 3)[0]) < 1e-8 * beta**3)
    x = np.linspace(0.0, 1.0, 2001)
    values = cantilever_modes(x, n)
    assert np.all(np.isfinite(values)) and np.max(np.abs(values)) < 1.5
    # orthogonality of the high modes, by quadrature on a fine grid (trapezoid on the curvature)
    curvature = cantilever_modes(x, n, 2)[:, -3:]
    weights = np.full(x.size, x[1] - x[0])
    weights[[0, -1]] *= 0.5
    gram = (curvature * weights[:, None]).T @ curvature
    assert np.allclose(np.diag(gram), np.diag(strain_integrals(n))[-3:], rtol=1e-3)
    assert np.max(np.abs(gram - np.diag(np.diag(gram)))) < 1e-3 * gram.max()


# ------------------------------------------------------------------------- stepping behaviour


def test_predict_copy_and_state():
    model = InsertionModel(**SINGLE)
    model.reset(pre_insertion_mm=5.0)
    assert model.tip_path.depth_mm.tolist() == [0.0, 5.0]
    assert np.all(model.shape(np.array([0.0, 41.0])) == 0.0)
    predicted = model.predict(6.0, np.array([0.0, -1.0]), FT_SINGLE)
    assert model.depth_mm == 5.0 and predicted.shape == (2,)
    twin = model.copy()
    tip = model.step(6.0, -1.0, FT_SINGLE)
    assert tip == pytest.approx(predicted[1])
    assert twin.depth_mm == 5.0 and model.depth_mm == 6.0 and model.length_mm == 42.0
    assert twin.step(6.0, 0.0, FT_SINGLE) == pytest.approx(predicted[0])
    assert model.tip_path.tip_mm[-1] == model.tip_mm == pytest.approx(model.shape(42.0))


def test_reused_geometry_gives_the_same_insertions(monkeypatch):
    """``reuse_geometry``: an insertion through depths stepped before reuses their assembly (none
    made) and gives the numbers of a fresh model bit for bit, whatever its loads; other depths are
    assembled and kept while the kept Gauss points stay within _GEOMETRY_ROWS."""
    assembled = []
    assemble = energy._assemble
    monkeypatch.setattr(energy, "_assemble", lambda *args: assembled.append(1) or assemble(*args))

    def insert(model, depths, force):
        model.reset(5.0)
        rows = [(model.guide_response(d, FT_TWO), model.step(d, force, -FT_TWO)) for d in depths]
        return rows, model.shape(np.linspace(0.0, model.length_mm, 7)).tolist(), model.base_resultants()

    depths, other = np.arange(5.5, 70.0, 0.5), np.arange(5.7, 60.0, 0.5)
    reusing = InsertionModel(**TWO_LAYER, path_rule="tip_heading", reuse_geometry=True)
    fresh = InsertionModel(**TWO_LAYER, path_rule="tip_heading")
    insert(reusing, depths, -1.0)
    assembled.clear()
    assert insert(reusing, depths, 1.5) == insert(fresh, depths, 1.5)
    assert len(assembled) == depths.size  # the fresh model's only
    assert insert(reusing, other, 0.5) == insert(fresh, other, 0.5)
    monkeypatch.setattr(energy, "_GEOMETRY_ROWS", 2000)  # room for the first steps only
    bounded = InsertionModel(**TWO_LAYER, path_rule="tip_heading", reuse_geometry=True)
    insert(bounded, depths, -1.0)
    assembled.clear()
    assert insert(bounded, depths, 1.5) == insert(fresh, depths, 1.5)
    assert depths.size < len(assembled) < 2 * depths.size  # the first steps reused, not the later


def test_segment_points_are_the_points_of_the_segment():
    """The stepping model's per-segment Gauss points (``_Setup.segment_points``, on floats) are
    those of ``_Setup.points`` bit for bit: one piece in one layer or the next, a layer boundary
    inside (two pieces), a segment long enough to be split, the base-clamped bench."""
    template = energy._Setup(42.0, 33.0, [(0.0, 21.59), (50.0, 13.36), (50.7, 30.0)], 0.2, 8)
    clamped = energy._Setup(0.0, 0.0, [(0.0, 21.59), (50.0, 13.36)], 0.2, 8, free_length_mm=190.0)
    for setup in (template, clamped):
        for s_prev, s_new, segment in ((5e-3, 5.5e-3, 1), (49.5e-3, 50e-3, 90), (50e-3, 50.5e-3, 91),
                                       (50.5e-3, 51e-3, 92), (0.0, 5e-3, 0), (60.1e-3, 60.6e-3, 7)):
            expected = setup.points(np.array([s_prev, s_new]), first_segment=segment)
            for got, want in zip(setup.segment_points(s_prev, s_new, segment), expected):
                assert got.dtype == want.dtype and np.array_equal(got, want)


def test_deflections_of_models_at_one_plane_are_their_shapes():
    model = InsertionModel(**SINGLE)
    model.reset(pre_insertion_mm=5.0)
    model.step(20.0, -1.0, FT_SINGLE)
    before = model.copy()
    model.step(21.0, -1.0, FT_SINGLE)
    for z in (0.0, 30.0, 55.5, 56.9, 80.0):
        expected = [float(m.shape(np.array([min(z, m.length_mm)]))[0]) for m in (before, model)]
        assert deflections_mm((before, model), z) == expected
        assert [before.deflection_mm(z), model.deflection_mm(z)] == expected


def test_path_reset_needs_a_step_before_the_shape():
    model = InsertionModel(**SINGLE)
    model.reset(path_depth_mm=[0.0, 1.0, 2.0], path_tip_mm=[0.0, 0.01, 0.03])
    with pytest.raises(RuntimeError):
        model.shape(1.0)
    model.step(3.0, 0.0, FT_SINGLE)
    assert np.isfinite(model.shape(39.0))


# ---------------------------------------------------------------------------- invalid input


@pytest.mark.parametrize("kwargs, name", [
    (dict(tissue_mm=-1.0, guide_mm=0.0, layers=16.0), "tissue_mm"),
    (dict(tissue_mm=36.0, guide_mm=40.0, layers=16.0), "guide_mm"),
    (dict(tissue_mm=36.0, guide_mm=27.0, layers=-1.0), "layers"),
    (dict(tissue_mm=36.0, guide_mm=27.0, layers=[(5.0, 16.0)]), "layers"),
    (dict(tissue_mm=36.0, guide_mm=27.0, layers=[(0.0, 16.0), (0.0, 10.0)]), "layers"),
    (dict(tissue_mm=36.0, guide_mm=27.0, layers=[(0.0, 16.0, 1.0)]), "layers"),
    (dict(tissue_mm=36.0, guide_mm=27.0, layers=16.0, EI_Nm2=0.0), "EI_Nm2"),
    (dict(tissue_mm=36.0, guide_mm=27.0, layers=16.0, n_modes=0), "n_modes"),
    (dict(tissue_mm=36.0, guide_mm=27.0, layers=16.0, n_modes=4.0), "n_modes"),
    (dict(tissue_mm=36.0, guide_mm=27.0, layers=16.0, max_step_mm=0.0), "max_step_mm"),
    (dict(tissue_mm=36.0, guide_mm=27.0, layers=16.0, max_step_mm=float("nan")), "max_step_mm"),
])
def test_invalid_model_arguments(kwargs, name):
    with pytest.raises(ValueError, match=f"^{name}"):
        InsertionModel(**kwargs)
    with pytest.raises(ValueError, match=f"^{name}"):
        simulate_insertion(DEPTH, 0.0, 0.29, **kwargs)


def test_invalid_step_and_simulation_arguments():
    model = InsertionModel(**SINGLE)
    model.step(5.0, 0.0, 0.29)
    with pytest.raises(ValueError, match="^depth_mm"):
        model.step(5.0, 0.0, 0.29)
    with pytest.raises(ValueError, match="^lateral_force_N"):
        model.step(6.0, math.nan, 0.29)
    with pytest.raises(ValueError, match="^z_mm"):
        model.shape(42.0)
    with pytest.raises(ValueError, match="^pre_insertion_mm"):
        model.reset(-1.0)
    with pytest.raises(ValueError, match="^path_depth_mm"):
        model.reset(path_depth_mm=[1.0, 2.0], path_tip_mm=[0.0, 0.0])
    with pytest.raises(ValueError, match="^depth_mm"):
        simulate_insertion([1.0, 3.0, 2.0], 0.0, 0.29, **SINGLE)
    with pytest.raises(ValueError, match="^depth_mm"):
        simulate_insertion([1.0, 2.0], 0.0, 0.29, **SINGLE, pre_insertion_mm=1.0)
    with pytest.raises(ValueError, match="^tip_force_N"):
        simulate_insertion([1.0, 2.0], 0.0, [0.29, 0.29, 0.29], **SINGLE)
    with pytest.raises(ValueError, match="^step_mm"):
        insertion_depths(140.0, 0.0)
    with pytest.raises(ValueError, match="^x"):
        cantilever_modes(1.5, 4)


def test_invalid_identification_arguments():
    with pytest.raises(ValueError, match="^tip_mm must have the shape of depth_mm"):
        identify_tip_force([1.0, 2.0], [0.0], **SINGLE)
    with pytest.raises(ValueError, match="^bevel_sign"):
        identify_tip_force([1.0, 2.0], [0.0, 0.1], **SINGLE, bevel_sign=[1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="^to_depth_mm"):
        identify_tip_force([1.0, 2.0], [0.0, 0.1], **SINGLE, from_depth_mm=1.0, to_depth_mm=0.5)
    with pytest.raises(ValueError, match="^from_depth_mm"):
        identify_tip_force([1.0, 2.0], [0.0, 0.1], **SINGLE)  # default window starts at 30 mm


def test_agreement_with_fe_tightens_with_more_modes(fe_scenario_3):
    """The 0.1 mm tolerance above is loose; with 14 modes the trajectories agree within 5 um, so
    small assembly errors (a layer, a segment, a sign) do not hide under the truncation error."""
    lateral, tip_force = scenario_3_loads(DEPTH)
    steered = simulate_insertion(DEPTH, lateral, tip_force, **SINGLE, n_modes=14)
    assert np.max(np.abs(steered.tip_mm - fe_scenario_3)) < 0.005
    depth = insertion_depths(140.0, 3.0, start_mm=10.0)
    fe = fe_insertion(depth, 0.0, FT_TWO, **TWO_LAYER, pre_insertion_mm=10.0)
    layered = simulate_insertion(depth, 0.0, FT_TWO, **TWO_LAYER, pre_insertion_mm=10.0, n_modes=14)
    assert np.max(np.abs(layered.tip_mm - fe)) < 0.005


# ------------------------------------------------------------------ base-clamped bench (Ch. 3, 4)


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("stiffness, tip_force", [(45.0, 0.42), (10.0, 0.3)])
def test_base_clamped_insertion_matches_fe(stiffness, tip_force, rule):
    """Pre-inserted 10 mm; the bevel force builds up from 10 to 13.5 mm (both implementations).
    Measured max |error| [mm] with the default modes: tip_position 0.007 / 0.003, tip_heading
    0.032 / 0.016 (45 / 10 kPa)."""
    depths = insertion_depths(140.0, 1.0, 10.0)
    model = InsertionModel.base_clamped(190.0, stiffness, path_rule=rule, bevel_length_mm=3.5)
    model.reset(10.0)
    tips = np.array([model.step(d, 0.0, tip_force) for d in depths])
    reference = fe_base_clamped(190.0, stiffness, tip_force, depths, 10.0, rule, 3.5)
    assert np.max(np.abs(tips - reference)) < 0.05


@pytest.mark.parametrize("stiffness, tip_force, offset_mm", [(32.0, 0.0, 0.25), (10.0, 0.05, 0.15)])
def test_base_clamped_relaxation_rule_matches_fe_and_converges_in_the_step(stiffness, tip_force, offset_mm):
    """The default physics of the base-clamped benches (tip_relaxation, 3.5 mm, the bevel acting
    through the cutting offset; a tenth of the identified offsets, small deflections): against the
    FE beam within 1 % of the tip, and halving the insertion step moves the tip at 120 mm by less
    than 1 % (the issue's target for this bench)."""
    physics = dict(path_rule="tip_relaxation", bevel_length_mm=3.5, path_relaxation_mm=3.5, cutting_offset_mm=offset_mm)
    tips = {}
    for step in (1.0, 0.5):
        depths = insertion_depths(120.0, step, 5.0)
        model = InsertionModel.base_clamped(190.0, stiffness, **physics)
        model.reset(5.0)
        tips[step] = np.array([model.step(d, 0.0, tip_force) for d in depths])
    reference = fe_base_clamped(190.0, stiffness, tip_force, insertion_depths(120.0, 1.0, 5.0), 5.0, **physics)
    assert np.max(np.abs(tips[1.0] - reference)) <= 0.01 * np.max(np.abs(reference))
    assert abs(tips[0.5][-1] - tips[1.0][-1]) <= 0.01 * abs(tips[1.0][-1])


def base_clamped_from_entry(step_mm, rule, bevel_length_mm):
    """Tip [mm] at 120 mm of an insertion from the surface into 60 kPa, F_t = 0.365 N, L = 190 mm."""
    model = InsertionModel.base_clamped(190.0, 60.0, path_rule=rule, bevel_length_mm=bevel_length_mm)
    return [model.step(d, 0.0, 0.365) for d in insertion_depths(120.0, step_mm)][-1]


def test_base_clamped_heading_rule_converges_in_the_insertion_step():
    """Measured tip at 120 mm [mm] for 2, 1, 0.5, 0.25 mm steps: 3.763, 3.776, 3.783, 3.785 (the
    trapezoidal cut; the backward-Euler path gave 3.878, 3.833, 3.811, 3.799, first order); the FE
    beam gives 3.801 with 1 mm steps."""
    coarse, fine = (base_clamped_from_entry(step, "tip_heading", 3.5) for step in (1.0, 0.5))
    assert abs(fine - coarse) <= 0.01 * abs(coarse)
    assert coarse == pytest.approx(fe_base_clamped(190.0, 60.0, 0.365, insertion_depths(120.0), 0.0,
                                                   "tip_heading", 3.5)[-1], abs=0.05)


def test_base_clamped_tip_position_rule_does_not_converge_in_the_insertion_step():
    """The documented ill-posedness of the thesis's rule on this bench (conventions): nothing but
    the springs behind the tip restrains it, and they are tied to wherever the tip went, so a
    long free needle entering with the full tip force drifts by an amount set by the step.
    Measured tip at 120 mm [mm] for 2, 1, 0.5, 0.25 mm steps: 20.2, 30.0, 44.9, 64.1 (with the
    bevel ramp of 3.5 mm the entry is softer: 16.8, 18.6, 20.0, 20.7)."""
    coarse, fine = (base_clamped_from_entry(step, "tip_position", 0.0) for step in (1.0, 0.5))
    assert abs(fine - coarse) > 0.10 * abs(coarse)


def test_base_resultants_without_tissue_are_the_tip_load():
    model = InsertionModel.base_clamped(190.0, 0.0)
    model.step(50.0, 0.0, 0.3)
    force, moment = model.base_resultants()
    assert force == pytest.approx(0.3, rel=1e-12)
    assert moment == pytest.approx(0.3 * 0.190, rel=1e-12)


def test_base_resultants_equal_the_fe_clamp_reaction():
    """Against the FE beam's clamp reaction: the resultant of springs and tip load about the clamp."""
    depths = insertion_depths(100.0, 1.0, 10.0)
    model = InsertionModel.base_clamped(190.0, 45.0)
    model.reset(10.0)
    for d in depths:
        model.step(d, 0.0, 0.42)
    force, moment = model.base_resultants()
    beam = fe_beam.FEBeam(kind="base_clamped", EI_Nm2=EI, layers=[(0.0, 45e3)], free_length_m=0.19,
                          path_rule="tip_position", pre_insertion_m=10e-3, element_m=0.5e-3)
    for d in depths:
        beam.step(d * 1e-3, 0.0, 0.42)
    # EI w''(0) and -EI w'''(0) of the first Hermite element of the last FE solve
    fe_force, fe_moment = beam.clamp_reaction()
    assert moment == pytest.approx(fe_moment, rel=0.02)
    assert force == pytest.approx(fe_force, rel=0.05)


def test_base_clamped_depth_must_stay_inside_the_free_length():
    model = InsertionModel.base_clamped(190.0, 16.0)
    with pytest.raises(ValueError, match="free_length_mm"):
        model.step(190.0, 0.0, 0.3)
