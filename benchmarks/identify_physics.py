"""Identify the default tissue physics' free parameters of every bundled scenario from what the thesis
publishes (conventions, "Tissue physics": the ``tip_relaxation`` rule), and print them with the fit.

Usage: ``python benchmarks/identify_physics.py [template|base_clamped]``. Runs the energy model with
the bench physics (the model engine's twin of the testbed; 0.25 mm sub-steps) and changes nothing:
the printed values are what the scenario files carry, each with this script named as its source.

* Template benches (Chapters 5 to 8). The thesis identifies the bevel force ``F_t`` on the unsteered
  insertions (Section 6.3.1: scenario 1 for the single-layer plastisol, scenario 5 for the two-layer
  one; averages beyond 30 mm), and its model with that force follows the measured tip within Table
  6.2's errors (0.19-0.83 mm for scenario 1). The measurement itself is not published, so the
  thesis's model trajectory (its rule ``tip_position``, its ``F_t``, full force from entry) stands in
  for it: the bench's ``tissue.tip_force_N`` is the least-squares fit of the bench's unsteered tip to
  that trajectory from 30 mm to the final depth (the tip is linear in ``F_t``). Only the unsteered
  insertion is used; every steered scenario is validation.
* Base-clamped benches (Chapters 3, 4; agar, no published stiffness or force for Section 3.2.2 and
  4.2). The bevel acts through the cutting offset ``tissue.cutting_offset_mm`` (``delta``) with no
  tip force (a tip force on the 190 mm free needle throws the tip millimetres off the axis in the
  first 20 mm; the offset does not), identified on the published unsteered insertions, the tip
  kept within :data:`EARLY_LIMIT_MM` of the axis over the first 20 mm: Table 3.1's mean tip at 60
  and 120 mm gives ``K`` (the ratio, within a plausible range) and ``delta`` (the scale) for
  Section 3.2.2; where ``K`` is published (Section 3.3.3 indentation) ``delta`` alone is fitted to
  the one published deflection; for Section 4.2, ``K`` and ``delta`` whose Chapter 4 procedure fits
  the bicycle parameters of Table 4.1 to the unrotated insertion (:func:`bicycle_fit`; the rotated
  insertions of Table 4.2 are validation).

The relaxation length ``tissue.path_relaxation_mm = 3.5`` is not identified: scenario 1 fits any
length with its own ``F_t``, and the only published data it moves, the rotated insertions of Table
4.2, are kept as validation; it is set to the bevel's axial length, and :func:`sensitivity` prints
what it changes (``python benchmarks/identify_physics.py sensitivity``). Table 4.1 does not
identify it with ``K`` and ``delta`` (two published parameters, three unknowns: Tissue 1's fit is
as good for every length from 1 to 10 mm), and with ``K`` and ``delta`` identified again on Table
4.1 for each length, no length puts both Table 4.2 targeting errors within 2 mm (Tissue 2 swings
from +3.6 to -3.6 mm over 1 to 10 mm).
"""

from __future__ import annotations

import sys

import numpy as np

from needlesim.experiments.common import bench_model_3d, energy_model
from needlesim.scenario import load_scenario

SUB_STEP_MM = 0.25
TEMPLATE = {"ch5/scenario1": None, "ch6/scenario1": None, "ch6/scenario5": None, "ch7/steering": None,
            "ch8/identification-20mm": 0.29, "ch8/prediction-50mm": 0.25}
"""One scenario per template tissue (the others share its tissue and take its value), with the
thesis's force where the file does not carry it (Chapter 8: the Chapter 6 value for sample 1; 0.25 N,
which puts the unsteered tip at the measured 10.56 mm at 140 mm, for sample 2), over 0-140 mm."""
BASE_CLAMPED_TABLE_3_1 = {"ch3/sec322-tissue1-20mm_s": ((11.05, 29.6), np.arange(20.0, 60.01, 1.0)),
                          "ch3/sec322-tissue2-20mm_s": ((5.12, 12.15), np.arange(10.0, 60.01, 1.0))}
"""Table 3.1's mean tip [mm] at 60 and 120 mm (both speeds, three model rows) per tissue, and the
stiffness searched [kPa]: at least 10 kPa for 22.5 g/l (the softer Section 4.2 agars, 8.3 and 13.33 g/l,
come out at 2-3 kPa in :func:`bicycle_fit`), at least 20 kPa for 45 g/l."""
EARLY_LIMIT_MM = 1.9
"""The largest tip excursion over the first 20 mm a fit may have (2 mm with a margin for the sim; a bevel-tip needle entering
perpendicularly stays near the axis: Chapter 2's pre-insertion guarantees the perpendicular entry)."""
BASE_CLAMPED_ONE_POINT = {"ch3/sec333-tissue1": (140.0, 14.0), "ch3/sec333-tissue2": (140.0, 14.0),
                          "ch3/sec333-tissue3": (140.0, 14.0)}
"""(depth, tip) [mm] published per bench where ``K`` is given (Section 3.3.3)."""
TABLE_4_1 = {"ch4/sec42-tissue1": dict(l_mm=(33.33, 11.94), phi_rad=(0.03, 0.003), theta0_rad=(0.04, 0.02)),
             "ch4/sec42-tissue2": dict(l_mm=(27.36, 7.37), phi_rad=(0.03, 0.009), theta0_rad=(0.09, 0.02))}
"""Table 4.1: the bicycle parameters (mean, standard deviation over six trials) the thesis fitted to its
estimated unrotated tip trajectories, per agar tissue (8.3 and 13.33 g/l)."""
BICYCLE_STIFFNESS_GRID_KPA = (0.3, 0.5, 0.7, 1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 7.0, 10.0)
"""Spring-bed stiffness searched for the Section 4.2 agars [kPa]: softer than the 22.5 g/l agar of Section 3.2.2
(10 kPa there) down to a thirtieth of it, so that the fit's minimum lies inside the grid for every relaxation
length :func:`sensitivity` tries (at 5 mm Tissue 2's is 0.7 kPa; the files' 3.0 / 2.0 kPa at 3.5 mm are the same
on the grid from 1 kPa)."""


def bench_tip(name, depths_mm, tip_force_N, cutting_offset_mm, stiffness_kPa=None, relaxation_mm=None):
    """The bench physics' unsteered tip [mm] at ``depths_mm`` (the model engine's needle,
    ``bench_model_3d``, in 0.25 mm sub-steps) with the scenario's tissue but the bevel force,
    cutting offset and, where given, a single layer's stiffness and the relaxation length."""
    overrides = {"tissue.tip_force_N": tip_force_N, "tissue.cutting_offset_mm": cutting_offset_mm}
    if stiffness_kPa is not None:
        overrides["tissue.layers"] = [{"start_mm": 0.0, "stiffness_kPa": float(stiffness_kPa)}]
    if relaxation_mm is not None:
        overrides["tissue.path_relaxation_mm"] = relaxation_mm
    scenario = load_scenario(name, overrides)
    model = bench_model_3d(scenario, max_step_mm=SUB_STEP_MM)
    return np.array([model.step(d, (0.0, 0.0), tip_force_N)[1] for d in depths_mm])


def thesis_tip(scenario, depths_mm, tip_force_N):
    """The thesis's model (``energy_model``: ``tip_position``, full force from entry) unsteered."""
    model = energy_model(scenario)
    model.reset(scenario.insertion.pre_insertion_mm)
    return np.array([model.step(d, 0.0, tip_force_N) for d in depths_mm])


def template_force(name, thesis_force_N=None, relaxation_mm=None):
    """``(F_t, rms [mm], thesis tip at the end, bench tip at the end)`` for one template scenario
    (``thesis_force_N`` None: the file's ``models_tip_force_N``), over its depth or 140 mm."""
    scenario = load_scenario(name)
    final = max(scenario.insertion.depth_mm, 140.0)
    depths = np.arange(scenario.insertion.pre_insertion_mm + 1.0, final + 1e-9, 1.0)
    reference = thesis_tip(scenario, depths, scenario.tissue.models_tip_force_N if thesis_force_N is None
                           else thesis_force_N)
    unit = bench_tip(name, depths, 1.0, 0.0, relaxation_mm=relaxation_mm)
    window = depths >= 30.0
    force = float(reference[window] @ unit[window] / (unit[window] @ unit[window]))
    rms = float(np.sqrt(np.mean((force * unit[window] - reference[window]) ** 2)))
    return force, rms, reference[-1], force * unit[-1]


def base_clamped_fit(name, targets, stiffness_grid_kPa):
    """``(K [kPa], delta [mm], tips at 60 / 120 mm, tip max over the first 20 mm)`` minimising the
    largest relative error at 60 and 120 mm (the tip is linear in ``delta``) over the stiffness
    grid, among the fits that keep the tip within :data:`EARLY_LIMIT_MM` over the first 20 mm."""
    scenario = load_scenario(name)
    depths = np.arange(scenario.insertion.pre_insertion_mm + 1.0, 120.0 + 1e-9, 1.0)
    target = np.array(targets)
    best = None
    for K in stiffness_grid_kPa:
        unit = bench_tip(name, depths, 0.0, 1.0, stiffness_kPa=K)
        ratio = np.array([unit[np.argmin(abs(depths - 60.0))], unit[-1]]) / target
        delta = 2.0 / ratio.sum() if ratio.min() > 0 else 0.0  # equal and opposite relative errors
        early = delta * float(np.abs(unit[depths <= 20.0]).max())
        error = float(np.max(np.abs(delta * ratio - 1.0)))
        if early <= EARLY_LIMIT_MM and (best is None or error < best[0]):
            best = (error, float(K), delta, delta * ratio * target, early)
    return best[1:]


def base_clamped_offset(name, depth_mm, tip_mm):
    """``(delta [mm], tip max over the first 20 mm)`` for the published tip at one depth."""
    scenario = load_scenario(name)
    depths = np.arange(scenario.insertion.pre_insertion_mm + 1.0, depth_mm + 1e-9, 1.0)
    unit = bench_tip(name, depths, 0.0, 1.0)
    delta = tip_mm / float(unit[-1])
    return delta, delta * float(np.abs(unit[depths <= 20.0]).max())


def bicycle_fit(name, stiffness_grid_kPa=BICYCLE_STIFFNESS_GRID_KPA, relaxation_mm=None):
    """``(K [kPa], delta [mm], fit, chi2, tip max over the first 20 mm)`` whose Chapter 4 procedure (the
    scenario's own estimator, noise and bicycle fit on the model engine, seed 0) fits the bicycle
    parameters closest to Table 4.1: ``kappa = tan(phi) / l`` and ``theta_0`` weighted by their standard
    deviations (``kappa``'s from those of ``l`` and ``phi``), among the fits within :data:`EARLY_LIMIT_MM`
    over the first 20 mm. Only the unrotated insertion is identification data; the rotation depth follows
    from the fitted parameters as Table 4.1's does from its own, and the rotated insertion (Table 4.2's
    targeting error) is validation. ``relaxation_mm`` None: the file's relaxation length."""
    import needlesim

    relaxation = {} if relaxation_mm is None else {"tissue.path_relaxation_mm": float(relaxation_mm)}

    published = TABLE_4_1[name]
    (l, l_sd), (phi, phi_sd), (theta0, theta0_sd) = (published[k] for k in ("l_mm", "phi_rad", "theta0_rad"))
    kappa = np.tan(phi) / l
    target = np.array([kappa, theta0])
    sd = np.array([kappa * np.hypot(l_sd / l, phi_sd / phi), theta0_sd])

    def fitted(K, delta):
        overrides = {"tissue.layers": [{"start_mm": 0.0, "stiffness_kPa": float(K)}],
                     "tissue.cutting_offset_mm": float(delta), **relaxation}
        bicycle = needlesim.run(name, engine="model", overrides=overrides).metrics["bicycle"]
        return np.array([bicycle["kappa_per_mm"], bicycle["theta0_rad"]])

    scenario = load_scenario(name)
    depths = np.arange(scenario.insertion.pre_insertion_mm + 1.0, 20.0 + 1e-9, 1.0)
    best = None
    for K in stiffness_grid_kPa:
        unit = fitted(K, 1.0) / sd  # the fit is linear in delta up to the sensor noise: one refinement
        delta = float(unit @ (target / sd) / (unit @ unit))
        got = fitted(K, delta)
        chi2 = float(np.sum(((got - target) / sd) ** 2))
        early = delta * float(np.abs(bench_tip(name, depths, 0.0, 1.0, stiffness_kPa=K,
                                               relaxation_mm=relaxation_mm)).max())
        if early <= EARLY_LIMIT_MM and (best is None or chi2 < best[3]):
            best = (float(K), delta, got, chi2, early)
    return best


def sensitivity():
    """What the relaxation length changes: the template fit (scenario 1 fits any length with its
    own ``F_t``), and the Chapter 4 rotated insertions (Table 4.2, validation) on the model engine,
    with the agar stiffness and offset identified again on Table 4.1 for each length
    (:func:`bicycle_fit`, as the files' values were for theirs): after the rotation the path follows
    the turned cutting point over that length, but the fit to the unrotated insertion moves ``K``
    and ``delta`` with it, so the length alone does not set the targeting error."""
    from needlesim.runner import run

    for relaxation in (2.0, 3.5, 5.0, 10.0):
        force, rms, _, _ = template_force("ch6/scenario1", relaxation_mm=relaxation)
        print(f"path_relaxation_mm = {relaxation:4.1f}: ch6/scenario1 F_t = {force:.3f} N (rms {rms:.3f} mm)")
    for relaxation in (1.0, 2.0, 3.5, 5.0, 10.0):
        cells = []
        for name in TABLE_4_1:
            K, delta, _, chi2, _ = bicycle_fit(name, relaxation_mm=relaxation)
            overrides = {"tissue.path_relaxation_mm": relaxation, "tissue.cutting_offset_mm": delta,
                         "tissue.layers": [{"start_mm": 0.0, "stiffness_kPa": K}]}
            metrics = run(name, engine="model", overrides=overrides).metrics
            cells.append(f"{name} K = {K:.1f} kPa, cutting_offset_mm = {delta:.3f} (chi2 {chi2:.2f}), rotation at "
                         f"{metrics['rotation_depth_mm']:.0f} mm, targeting error {metrics['targeting_error_mm']:+.2f} mm")
        print(f"path_relaxation_mm = {relaxation:4.1f}: " + "; ".join(cells))


def main(argv):
    what = argv[1] if len(argv) > 1 else "all"
    if what in ("all", "template"):
        for name, thesis_force in TEMPLATE.items():
            force, rms, thesis, bench = template_force(name, thesis_force)
            print(f"{name}: tissue.tip_force_N = {force:.3f} N (rms {rms:.3f} mm from 30 mm; final tip thesis "
                  f"{thesis:.2f}, bench {bench:.2f} mm)")
    if what in ("all", "base_clamped"):
        for name, (targets, grid) in BASE_CLAMPED_TABLE_3_1.items():
            K, delta, at, early = base_clamped_fit(name, targets, grid)
            print(f"{name}: stiffness_kPa = {K:.0f}, cutting_offset_mm = {delta:.3f} (tip at 60 / 120 mm "
                  f"{at[0]:.2f} / {at[1]:.2f}, Table 3.1 {targets[0]} / {targets[1]}; max over the first 20 mm {early:.2f})")
        for name, (depth, tip) in BASE_CLAMPED_ONE_POINT.items():
            delta, early = base_clamped_offset(name, depth, tip)
            print(f"{name}: cutting_offset_mm = {delta:.3f} (tip {tip} mm at {depth} mm; max over the first 20 mm {early:.2f})")
        for name in TABLE_4_1:
            K, delta, (kappa, theta0), chi2, early = bicycle_fit(name)
            print(f"{name}: stiffness_kPa = {K:.1f}, cutting_offset_mm = {delta:.3f} (bicycle kappa = {kappa:.2e} /mm, "
                  f"theta_0 = {theta0:.3f} rad, chi2 {chi2:.2f} against Table 4.1; max over the first 20 mm {early:.2f})")
    if what in ("all", "sensitivity"):
        sensitivity()


if __name__ == "__main__":
    main(sys.argv)
