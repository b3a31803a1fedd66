"""One function per experiment kind, ``Scenario -> RunResult``, on either engine.

``EXPERIMENTS`` maps ``scenario.experiment`` to its function, ``run_X(scenario, engine="model",
runs=1, seed=0, bench_options=None, recorder=None)``: each experiment is one procedure written on
the bench interface (:mod:`needlesim.bench`, driven by :mod:`needlesim.experiments.bench_run`), run
on the engine's bench (``"model"``: the energy-model bench; ``"sim"``: the MuJoCo testbed) with the
thesis's models in lockstep. :func:`needlesim.runner.run` adds the published comparison and the
scenario settings.
"""

from collections.abc import Iterator, Mapping
from importlib import import_module

_WHERE = {
    "insertion": "insertion:run_insertion",
    "identification": "identification:run_identification",
    "prediction": "identification:run_prediction",
    "control": "control:run_control",
    "planned_steering": "planned:run_planned_steering",
    "estimation": "estimation:run_estimation",
    "bicycle": "bicycle:run_bicycle",
}


class _Experiments(Mapping):
    """``scenario.experiment`` -> its function, each module imported when its function is first looked
    up (the experiments import scipy's optimisers and filters and the models; ``import needlesim`` and
    ``needlesim list`` need none of them)."""

    def __getitem__(self, kind: str):
        module, function = _WHERE[kind].split(":")
        return getattr(import_module(f"needlesim.experiments.{module}"), function)

    def __iter__(self) -> Iterator[str]:
        return iter(_WHERE)

    def __len__(self) -> int:
        return len(_WHERE)


EXPERIMENTS = _Experiments()
