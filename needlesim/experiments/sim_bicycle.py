"""``experiment = "bicycle"`` on the sim engine (thesis Chapter 4): fit, rotate and check on the testbed.

The Chapter 4 procedure of :func:`~needlesim.experiments.bicycle.run_chapter4` (fit the bicycle to
the Model 3 estimate of an unrotated insertion, choose the rotation depth, insert again with one
rotation, targeting error and prediction errors), with the two insertions made on the base-clamped
MuJoCo testbed: each one a fresh :class:`~needlesim.testbed.Testbed` of the trial's tissue and
noise seed, driven by :func:`~needlesim.experiments.sim_bench.run_sampled`. The estimator is fed
the *measured* base force and moment ``M_R`` (noisy, filtered, averaged over each model step, as
in :mod:`~needlesim.experiments.sim_estimation`); the ground truth is the testbed's tip. The
rotated insertion is the scenario with ``steering.rotations_mm`` set to the chosen depth, so
:func:`run_sampled` turns the rotation stage there (its encoder gives ``series.bevel_sign``).
"""

from __future__ import annotations

import dataclasses

from needlesim.experiments.bicycle import run_chapter4
from needlesim.experiments.sim_bench import aggregate_runs, make_testbed, run_sampled, trial_scenarios
from needlesim.results import RunResult
from needlesim.scenario import Scenario


def _one_bicycle(nominal: Scenario, trial: Scenario, seed: int, testbed_options: dict | None,
                 recorder=None) -> RunResult:
    steps = []

    def insert(depth_mm, rotations_mm):
        steering = dataclasses.replace(trial.steering, rotations_mm=tuple(rotations_mm))
        testbed = make_testbed(dataclasses.replace(trial, steering=steering), seed, testbed_options,
                               recorder if rotations_mm else None)
        sampled = run_sampled(testbed, depth_mm)
        steps.append(sampled.physics_steps)
        return sampled

    result = run_chapter4(nominal, insert, "sim")
    result.metrics["physics_steps"] = sum(steps)
    return result


def run_sim_bicycle(scenario: Scenario, runs: int = 1, seed: int = 0,
                    testbed_options: dict | None = None, recorder=None) -> RunResult:
    """The Chapter 4 procedure on the base-clamped testbed (module docstring); ``runs``, ``seed``,
    ``testbed_options`` as in :func:`~needlesim.experiments.sim_insertion.run_sim_insertion`;
    ``recorder`` logs the first trial's rotated insertion."""
    trials = trial_scenarios(scenario, runs, seed)
    return aggregate_runs([_one_bicycle(scenario, trial, s, testbed_options, recorder if i == 0 else None)
                           for i, (trial, s) in enumerate(trials)], trials)
