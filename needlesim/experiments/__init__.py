"""One function per experiment kind, ``Scenario -> RunResult``, on either engine.

``EXPERIMENTS`` maps ``scenario.experiment`` to its function, ``run_X(scenario, engine="model",
runs=1, seed=0, bench_options=None, recorder=None)``: each experiment is one procedure written on
the bench interface (:mod:`needlesim.bench`, driven by :mod:`needlesim.experiments.bench_run`), run
on the engine's bench (``"model"``: the energy-model bench; ``"sim"``: the MuJoCo testbed) with the
thesis's models in lockstep. :func:`needlesim.runner.run` adds the published comparison and the
scenario settings.
"""

from needlesim.experiments.bicycle import run_bicycle
from needlesim.experiments.control import run_control
from needlesim.experiments.estimation import run_estimation
from needlesim.experiments.identification import run_identification, run_prediction
from needlesim.experiments.insertion import run_insertion
from needlesim.experiments.planned import run_planned_steering

EXPERIMENTS = {
    "insertion": run_insertion,
    "identification": run_identification,
    "prediction": run_prediction,
    "control": run_control,
    "planned_steering": run_planned_steering,
    "estimation": run_estimation,
    "bicycle": run_bicycle,
}
