"""Duty-cycled spinning: the effective path curvature against the duty cycle, on both engines.

Minhas et al. (IEEE EMBC 2007) and Engh et al. (Neurosurgery 67(4), 2010): a bevel-tip needle
that alternates a dwell (bevel fixed) with a full-turn spin, the spin taking a fraction ``DC`` (the
duty cycle) of each period, follows a path whose curvature is about ``(1 - DC)`` times the bevel's
natural curvature, the spin's bevel force averaging to zero over a turn. This benchmark measures
that law on the bench of ``scenarios/beyond/duty-cycle.toml`` (ch6/scenario1: template-clamped
18G needle, single-layer plastisol, a 10 mm spin period counted from the 5 mm pre-insertion,
135 mm deep, bevel toward +y in every dwell) for DC = 0, 0.1, ..., 1 on the energy model
(:class:`~needlesim.models.energy_3d.InsertionModel3D` stepped quasi-statically through the
steering schedule, the model engine's needle without its bench's guide PID and sensors) and on the
MuJoCo testbed (:class:`~needlesim.testbed.Testbed`, its own
steering each physics step, as the sim engine runs it).

The measure. On this bench the needle is no free bevel-tip needle riding an arc: it is clamped
at the template 36 mm above the tissue and held by the tissue springs along its cut, so the tip's
trajectory bends under the clamp's moment as much as under the bevel's cut (at DC 0 the tip path
is far from a circle; the circle through it changes with the window). What the bevel steers is
the cut path, the path the needle leaves in the tissue in fixed tissue coordinates (conventions,
"Tissue coordinates"): its curvature is what duty cycling scales. The measure is therefore the
curvature of the cut path's in-plane (bevel-plane, y) deflection against depth: ``2 c`` of the
least-squares quadratic ``y = a + b s + c s^2`` over whole spin periods well inside the tissue,
``s`` = 25 to 125 mm below the surface (10 periods, which starts 20 mm past the pre-insertion,
away from the entry transient, and stops 10 mm short of the final tip, whose last period the cut
is still forming; a window of whole periods weighs every phase of dwell and spin alike). The
quadratic's curvature is the mean ``d^2 y / d s^2`` over the window, the small-slope curvature of
the path (slopes here under 0.1). Normalised by the DC 0 value (the bevel's natural curvature on
this bench) it is compared with ``1 - DC``; the deviation is the normalised value minus the law.

The sim also reports the torsion lag: during every spin phase of its run, the tip's roll angle
(the angle of the bevel direction from the rod's material frame, conventions ``(-sin phi, cos
phi)``) against the base's (the servo joint), unwrapped, as the mean over the spin phases of
``base - tip`` [deg] at each duty cycle's spin rate ``360 v / (DC P)``, and the base's own lag
behind the servo's command.

Run: ``python benchmarks/duty_cycle.py [--plot docs/duty_cycle.png] [--segments 40]``; about
1.5 s of sim per duty cycle at 40 segments.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from needlesim.experiments.common import bench_model_3d, schedule_3d, step_depths
from needlesim.scenario import load_scenario
from needlesim.steering import SteeringSchedule, spin_rate_deg_s

DUTY_CYCLES = tuple(round(0.1 * k, 1) for k in range(11))
WINDOW_MM = (25.0, 125.0)
"""The cut path's depth window of the fit [mm below the surface]: 10 whole spin periods."""


def bench_scenario(duty_cycle: float, path_rule: str | None = None):
    """The duty-cycle sweep's scenario at one duty cycle (scenarios/beyond/duty-cycle.toml)."""
    overrides = {"steering.spin_period_mm": 10.0, "insertion.depth_mm": 135.0, "steering.duty_cycle": duty_cycle}
    if path_rule is not None:
        overrides["tissue.path_rule"] = path_rule
    return load_scenario("ch6/scenario1", overrides)


def path_curvature_per_m(depth_mm, y_mm, window=WINDOW_MM) -> float:
    """``2 c`` of the least-squares ``y = a + b s + c s^2`` over ``window`` [1/m] (module docstring)."""
    depth_mm, y_mm = np.asarray(depth_mm, float), np.asarray(y_mm, float)
    inside = (depth_mm >= window[0]) & (depth_mm <= window[1])
    if np.count_nonzero(inside) < 10:
        raise ValueError(f"only {np.count_nonzero(inside)} path points within {window} mm")
    c = np.polyfit(depth_mm[inside], y_mm[inside], 2)[0]
    return 2.0 * c * 1e3  # 1/mm -> 1/m


def run_model(duty_cycle: float, path_rule: str | None = None) -> dict:
    """The quasi-static 3D insertion (the grid and model of
    :func:`needlesim.experiments.common.schedule_3d` and :func:`~needlesim.experiments.common.bench_model_3d`)
    at one duty cycle; its cut path and tip trajectory in
    tissue coordinates [mm]."""
    scenario = bench_scenario(duty_cycle, path_rule)
    depth, roll, fx, fy = schedule_3d(scenario, step_depths(scenario))
    model = bench_model_3d(scenario)
    for k in range(depth.size):
        model.step(depth[k], (fx[k], fy[k]), scenario.tissue.tip_force_N, roll[k])
    path, tip = model.tip_path, model.tip_trajectory
    return {"path": (path.depth_mm, path.x_mm, path.y_mm), "tip": (tip.depth_mm, tip.x_mm, tip.y_mm)}


def run_sim(duty_cycle: float, n_segments: int | None = None) -> dict:
    """The testbed's insertion with the scenario's own steering at one duty cycle: its cut path
    (tissue coordinates) [mm], its tip trajectory, and per step the commanded, base and tip roll
    angles [deg] and whether the schedule is in a spin phase."""
    from needlesim.testbed import Testbed

    scenario = bench_scenario(duty_cycle)
    options = {} if n_segments is None else {"n_segments": n_segments}
    bench = Testbed(scenario, ultrasound=False, **options)
    bench.reset(seed=0)
    final = scenario.insertion.depth_mm
    bench.set_depth_command(final)
    schedule = SteeringSchedule.of(scenario)
    period, dwell = schedule.spin_period_mm, (1.0 - duty_cycle) * schedule.spin_period_mm
    rows, tip_unwrapped = [], 0.0
    while bench.depth_mm < final - 1e-9:
        bench.apply_steering()
        bench.step()
        depth = bench.depth_mm
        bevel = bench.bevel_direction
        tip_angle = math.degrees(math.atan2(-bevel[0], bevel[1]))
        base = bench.sensors["rotation_deg"]
        # unwrap the tip's angle next to the base's (the lag is far below 180 degrees)
        tip_unwrapped = tip_angle + 360.0 * round((base - tip_angle) / 360.0)
        run = depth - schedule.start_mm
        spinning = duty_cycle > 0 and run >= 0 and (run % period) > dwell + 0.05 * duty_cycle * period \
            and (run % period) < period - 0.05 * duty_cycle * period
        rows.append((depth, *bench.tip_position_mm[:2], bench.rotation_command_deg, base,
                     tip_unwrapped, spinning))
    a = np.array(rows, dtype=float)
    return {"path": bench.tip_path_mm(), "tip": (a[:, 0], a[:, 1], a[:, 2]), "command_deg": a[:, 3],
            "base_deg": a[:, 4], "tip_deg": a[:, 5], "spinning": a[:, 6].astype(bool),
            "spin_rate_deg_s": spin_rate_deg_s(duty_cycle, period, scenario.insertion.speed_mm_s)}


def lag_deg(sim: dict) -> tuple[float, float]:
    """Mean lag over the spin phases (their middle 90 %) [deg]: tip behind base, base behind command."""
    on = sim["spinning"]
    if not np.any(on):
        return math.nan, math.nan
    return (float(np.mean(sim["base_deg"][on] - sim["tip_deg"][on])),
            float(np.mean(sim["command_deg"][on] - sim["base_deg"][on])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plot", default=None, help="write the figure here (PNG)")
    parser.add_argument("--segments", type=int, default=None, help="testbed rod segments (default: scenario's)")
    parser.add_argument("--no-sim", action="store_true", help="the energy model only")
    args = parser.parse_args()

    rows = []
    started = time.perf_counter()
    for dc in DUTY_CYCLES:
        model = run_model(dc)
        k_model = path_curvature_per_m(model["path"][0], model["path"][2])
        k_model_tip = path_curvature_per_m(model["tip"][0], model["tip"][2])
        if args.no_sim:
            k_sim = k_sim_tip = lag_tip = lag_base = rate = math.nan
        else:
            sim = run_sim(dc, args.segments)
            k_sim = path_curvature_per_m(sim["path"][0], sim["path"][2])
            k_sim_tip = path_curvature_per_m(sim["tip"][0], sim["tip"][2])
            lag_tip, lag_base = lag_deg(sim)
            rate = sim["spin_rate_deg_s"]
        rows.append((dc, k_sim, k_model, k_sim_tip, k_model_tip, lag_tip, lag_base, rate))
    elapsed = time.perf_counter() - started
    r = np.array(rows)
    n_sim, n_model = r[:, 1] / r[0, 1], r[:, 2] / r[0, 2]
    n_sim_tip, n_model_tip = r[:, 3] / r[0, 3], r[:, 4] / r[0, 4]
    law = 1.0 - r[:, 0]

    print(f"Cut-path curvature (2c of a quadratic over s = {WINDOW_MM[0]:g}-{WINDOW_MM[1]:g} mm), "
          f"normalised by DC 0, against 1 - DC ({elapsed:.1f} s)\n")
    print("| DC | sim [1/m] | model [1/m] | sim / DC 0 | model / DC 0 | 1 - DC | sim dev. | model dev. "
          "| spin rate [deg/s] | tip behind base [deg] | base behind command [deg] |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for i, (dc, ks, km, _, _, lt, lb, rate) in enumerate(rows):
        print(f"| {dc:.1f} | {ks:.3f} | {km:.3f} | {n_sim[i]:.3f} | {n_model[i]:.3f} | {law[i]:.1f} "
              f"| {n_sim[i] - law[i]:+.3f} | {n_model[i] - law[i]:+.3f} | {rate:.0f} | {lt:+.3f} | {lb:.2f} |")
    print("\nTip trajectory instead (same fit), normalised: sim "
          + ", ".join(f"{v:.3f}" for v in n_sim_tip) + "; model " + ", ".join(f"{v:.3f}" for v in n_model_tip))
    for name, n in (("sim", n_sim), ("model", n_model)):
        dev = n - law
        print(f"{name}: max |deviation| {np.max(np.abs(dev)):.3f}, rms {np.sqrt(np.mean(dev ** 2)):.3f}")

    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6.0, 4.2))
        ax.plot(r[:, 0], law, "k--", label="linear law, 1 - DC")
        ax.plot(r[:, 0], n_model, "o-", color="C0", label=f"energy model, cut path (DC 0: {r[0, 2]:.2f} 1/m)")
        ax.plot(r[:, 0], n_model_tip, ":", color="C0", label="energy model, tip trajectory")
        if not args.no_sim:
            ax.plot(r[:, 0], n_sim, "s-", color="C1", label=f"MuJoCo testbed, cut path (DC 0: {r[0, 1]:.2f} 1/m)")
            ax.plot(r[:, 0], n_sim_tip, ":", color="C1", label="MuJoCo testbed, tip trajectory")
        ax.set_xlabel("duty cycle (spin fraction of each 10 mm period)")
        ax.set_ylabel("path curvature / curvature at DC 0")
        ax.set_title("Duty-cycled spinning, ch6/scenario1 bench")
        ax.axhline(0.0, color="0.8", lw=0.8)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
