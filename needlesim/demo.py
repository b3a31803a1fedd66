"""``needlesim demo``: a short tour of the Chapter 3 to 5 models that prints what they give.

1. Chapter 3: a tissue load that is linear along the inserted part (a uniform and a triangular
   part, as Model 5 assumes) acts on the base-clamped needle; its base force and moment, computed
   from the load, go into the estimators, whose tip estimates are compared with the exact tip.
2. Chapter 4: the optimal rotation depths of Table 4.1, from the published bicycle parameters.
3. Chapter 5: the tip heading change that a -2.5 N guide force produces at 10, 20 and 30 mm depth
   (Figure 5.2b): the earlier the force, the larger the change.
"""

from __future__ import annotations

from needlesim.conventions import MM
from needlesim.models import bicycle, lateral, quasistatic


def _chapter3() -> list[str]:
    free_mm, inserted_mm = 190.0, 100.0
    # q(z) = q0 + q1 (z - a)/b on the inserted part (N/m), plus nothing at the tip.
    load = quasistatic.SingularityLoad((-6.0, 15.0), 0.0, inserted_mm * MM, free_mm * MM)
    F_b, M_b = load.base_force_N, load.base_moment_Nm
    exact = load.deflection_m(free_mm * MM) / MM
    lines = [
        "Chapter 3: force/torque-based tip estimate (base-clamped, L = 190 mm, 100 mm inserted)",
        f"  linear tissue load q = -6 + 15 (z-a)/b N/m -> F_b = {F_b:.4f} N, M_b = {M_b * 1e3:.3f} N mm",
        f"  exact tip deflection (eq. 3.23): {exact:7.3f} mm",
    ]
    for model in (3, 4, 5):
        estimate = quasistatic.estimate_tip(F_b, M_b, inserted_mm, free_mm, model=model)
        lines.append(f"  Model {model} estimate:            {estimate:7.3f} mm (error {estimate - exact:+.3f} mm)")
    return lines


def _chapter4() -> list[str]:
    lines = ["Chapter 4: optimal rotation depth for a target on the axis at 160 mm (Table 4.1 parameters)"]
    for tissue, l_mm, phi, theta0, published in ((1, 33.33, 0.03, 0.04, 63.0), (2, 27.36, 0.03, 0.09, 55.0)):
        depth = bicycle.optimal_rotation_depth(l_mm, phi, theta0, 160.0, grid_mm=1.0)
        tip = bicycle.tip_trajectory(160.0, l_mm, phi, theta0, rotations_mm=(depth,))
        lines.append(
            f"  Tissue {tissue}: rotate at {depth:5.1f} mm (thesis {published:.0f} mm), tip at 160 mm: {tip:+.2f} mm"
        )
    return lines


def _chapter5() -> list[str]:
    lines = ["Chapter 5: tip heading change from F_l = -2.5 N at the guide (c = 50 mm, c1 = 9 mm, K = 11 kPa)"]
    for depth in (10.0, 20.0, 30.0):
        solution = lateral.solve_lateral_load(depth, -2.5, guide_mm=41.0, tissue_mm=50.0, stiffness_kPa=11.0)
        lines.append(
            f"  depth {depth:4.0f} mm: tip {solution.tip_deflection_mm:+6.2f} mm, "
            f"slope {solution.tip_slope_rad * 1e3:+6.1f} mrad"
        )
    return lines


def demo_report() -> str:
    """The demo's text (printed by ``needlesim demo``)."""
    return "\n".join(_chapter3() + [""] + _chapter4() + [""] + _chapter5())
