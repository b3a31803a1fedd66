"""Benchmark of needlesim.models.bicycle (thesis Chapter 4): median wall times.

Run: python benchmarks/bench_bicycle.py
"""


import numpy as np

from needlesim.models.bicycle import fit_bicycle, optimal_rotation_depth, tip_trajectory
from timing import median_seconds

L_MM, PHI_RAD, THETA0_RAD = 33.33, 0.03, 0.04  # Table 4.1, Tissue 1



def main():
    depth = np.linspace(0.0, 160.0, 100)
    fit_depth = np.arange(8.0, 107.0 + 1e-9, 0.5)
    fit_tip = tip_trajectory(fit_depth, L_MM, PHI_RAD, THETA0_RAD)
    fit_tip = fit_tip + np.random.default_rng(0).normal(0.0, 0.4, fit_depth.shape)

    cases = {
        "tip_trajectory, 100 depths, no rotation": (
            lambda: tip_trajectory(depth, L_MM, PHI_RAD, THETA0_RAD), 2000),
        "tip_trajectory, 100 depths, 1 rotation": (
            lambda: tip_trajectory(depth, L_MM, PHI_RAD, THETA0_RAD, (63.0,)), 2000),
        "optimal_rotation_depth, 160 mm, 2 mm grid (81 candidates)": (
            lambda: optimal_rotation_depth(L_MM, PHI_RAD, THETA0_RAD, 160.0), 2000),
        "fit_bicycle, 199 samples, smoothed": (
            lambda: fit_bicycle(fit_depth, fit_tip), 200),
    }
    base = None
    for name, (call, repeats) in cases.items():
        call()  # warm-up
        median = median_seconds(call, repeats)
        base = base or median
        print(f"{name:60s} median {median * 1e6:9.1f} us  ({median / base:6.1f} x first)")


if __name__ == "__main__":
    main()
