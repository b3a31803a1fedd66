"""One function per experiment kind and engine: ``Scenario -> RunResult``.

``EXPERIMENTS`` maps ``scenario.experiment`` to the model-engine function; ``SIM_EXPERIMENTS`` to
the sim-engine one (the MuJoCo testbed with the models in lockstep; keyword arguments ``runs``,
``seed`` and ``testbed_options``). :func:`needlesim.runner.run` adds the engine name, the published
comparison and the scenario settings.
"""

from needlesim.experiments.bicycle import run_bicycle
from needlesim.experiments.control import run_control
from needlesim.experiments.estimation import run_estimation
from needlesim.experiments.identification import run_identification, run_prediction
from needlesim.experiments.insertion import run_insertion
from needlesim.experiments.planned import run_planned_steering
from needlesim.experiments.sim_bicycle import run_sim_bicycle
from needlesim.experiments.sim_control import run_sim_control
from needlesim.experiments.sim_estimation import run_sim_estimation
from needlesim.experiments.sim_identification import run_sim_identification, run_sim_prediction
from needlesim.experiments.sim_insertion import run_sim_insertion
from needlesim.experiments.sim_planned import run_sim_planned_steering

EXPERIMENTS = {
    "insertion": run_insertion,
    "identification": run_identification,
    "prediction": run_prediction,
    "control": run_control,
    "planned_steering": run_planned_steering,
    "estimation": run_estimation,
    "bicycle": run_bicycle,
}

SIM_EXPERIMENTS = {
    "insertion": run_sim_insertion,
    "estimation": run_sim_estimation,
    "control": run_sim_control,
    "identification": run_sim_identification,
    "prediction": run_sim_prediction,
    "planned_steering": run_sim_planned_steering,
    "bicycle": run_sim_bicycle,
}
