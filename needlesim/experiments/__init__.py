"""One function per experiment kind: ``Scenario -> RunResult`` on the model engine.

``EXPERIMENTS`` maps ``scenario.experiment`` to that function; :func:`needlesim.runner.run` adds the
engine name, the published comparison and the scenario settings.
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
