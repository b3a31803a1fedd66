"""Episode parameters of the steering environments and their domain randomization.

An :class:`EpisodeParams` is the tissue and bench of one episode (what the engine simulates; the
controller never sees it, the env reports it in ``info`` as ground truth). :func:`draw_episode`
makes one from the nominal scenario, the :class:`Randomization` ranges, a seeded generator and the
``options`` of ``reset`` (explicit values there win over random draws).

Randomized quantities (units of :mod:`needlesim.conventions`; all draws uniform, in this order, from
one generator, so one seed gives one episode bit for bit):

=========================  ===================  =====================================================
quantity                   default range        notes
=========================  ===================  =====================================================
number of layers           1 to 3               integer; boundaries uniform in [10 mm, depth - 10 mm]
layer stiffness K          10 to 25 kPa         per layer (thesis phantoms: 13.4 to 21.6 kPa, Sec. 6.3)
tip force F_t              0.2 to 0.4 N         thesis identified 0.29 and 0.33 N (Sec. 6.3.1)
template to tissue c       30 to 42 mm          the guide keeps its distance c1 to the tissue surface
sensor noise scale         0.5 to 2             multiplies every noise standard deviation
=========================  ===================  =====================================================
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from needlesim import validation
from needlesim.scenario import Scenario

BOUNDARY_MARGIN_MM = 10.0
"""Smallest distance [mm] of a random layer boundary from the surface and from the final depth."""


@dataclass(frozen=True)
class EpisodeParams:
    """The tissue and bench of one episode.

    ``layers``: ``((start_mm, stiffness_kPa), ...)``, the first starting at 0; ``tip_force_N``:
    the bevel force magnitude F_t; ``template_to_tissue_mm``: c; ``guide_mm``: c2, template to
    actuated guide; ``noise_scale``: factor on every sensor noise standard deviation.
    """

    layers: tuple[tuple[float, float], ...]
    tip_force_N: float
    template_to_tissue_mm: float
    guide_mm: float
    noise_scale: float = 1.0

    def to_info(self) -> dict:
        """Plain dict for ``info`` (lists instead of tuples)."""
        return {"layers": [list(layer) for layer in self.layers], "tip_force_N": self.tip_force_N,
                "template_to_tissue_mm": self.template_to_tissue_mm, "guide_mm": self.guide_mm,
                "noise_scale": self.noise_scale}


def _range(name: str, value) -> tuple[float, float]:
    pair = validation.finite(name, value)
    if pair.shape != (2,) or not pair[0] <= pair[1]:
        raise ValueError(f"{name} must be a (low, high) pair with low <= high, got {value!r}")
    return float(pair[0]), float(pair[1])


@dataclass(frozen=True)
class Randomization:
    """Ranges of the domain randomization (``(low, high)``, inclusive; module docstring table)."""

    layer_count: tuple[int, int] = (1, 3)
    stiffness_kPa: tuple[float, float] = (10.0, 25.0)
    tip_force_N: tuple[float, float] = (0.2, 0.4)
    template_to_tissue_mm: tuple[float, float] = (30.0, 42.0)
    noise_scale: tuple[float, float] = (0.5, 2.0)

    def __post_init__(self):
        low, high = _range("layer_count", self.layer_count)
        if low != int(low) or high != int(high) or low < 1:
            raise ValueError(f"layer_count must be two integers >= 1, got {self.layer_count!r}")
        validation.nonnegative("stiffness_kPa", _range("stiffness_kPa", self.stiffness_kPa))
        validation.nonnegative("tip_force_N", _range("tip_force_N", self.tip_force_N))
        validation.positive("template_to_tissue_mm",
                            _range("template_to_tissue_mm", self.template_to_tissue_mm))
        validation.nonnegative("noise_scale", _range("noise_scale", self.noise_scale))

    @classmethod
    def from_value(cls, value) -> Randomization:
        """A :class:`Randomization` from ``None`` (defaults), an instance, or a dict of fields."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            names = {f.name for f in dataclasses.fields(cls)}
            unknown = sorted(set(value) - names)
            if unknown:
                raise ValueError(f"randomization has unknown keys {unknown}; known: {sorted(names)}")
            return cls(**value)
        raise ValueError(f"randomization must be None, a Randomization or a dict, got {value!r}")


OPTION_KEYS = ("randomize", "layers", "tip_force_N", "template_to_tissue_mm", "noise_scale")
"""Keys ``reset(options=...)`` understands: ``randomize`` (bool, this episode only) and explicit
values of the :class:`EpisodeParams` fields (``layers`` as ``[(start_mm, stiffness_kPa), ...]``)."""


def nominal_episode(scenario: Scenario) -> EpisodeParams:
    """The scenario's own tissue and bench, noise scale 1."""
    layers = tuple((layer.start_mm, layer.stiffness_kPa) for layer in scenario.tissue.layers)
    return EpisodeParams(layers, scenario.tissue.tip_force_N, scenario.setup.template_to_tissue_mm,
                         scenario.setup.guide_mm)


def _layers(value, final_depth_mm: float) -> tuple[tuple[float, float], ...]:
    try:
        pairs = [tuple(float(v) for v in layer) for layer in value]
    except (TypeError, ValueError):
        raise ValueError(f"options['layers'] must be [(start_mm, stiffness_kPa), ...], got {value!r}") from None
    if not pairs or any(len(p) != 2 for p in pairs):
        raise ValueError(f"options['layers'] must be [(start_mm, stiffness_kPa), ...], got {value!r}")
    starts = validation.nonnegative("options['layers'] start_mm", [p[0] for p in pairs])
    validation.nonnegative("options['layers'] stiffness_kPa", [p[1] for p in pairs])
    if starts[0] != 0 or np.any(np.diff(starts) <= 0) or starts[-1] >= final_depth_mm:
        raise ValueError(f"options['layers'] starts must begin at 0, increase strictly and stay below "
                         f"the final depth {final_depth_mm} mm, got {starts.tolist()}")
    return tuple(pairs)


def draw_episode(scenario: Scenario, randomization: Randomization, randomize: bool,
                 rng: np.random.Generator, options: dict | None) -> EpisodeParams:
    """The episode's parameters: nominal, or drawn from ``randomization`` with ``rng`` when
    ``randomize`` (``options["randomize"]`` overrides it); explicit ``options`` values win."""
    if options is not None and not isinstance(options, Mapping):
        raise ValueError(f"options must be a mapping of reset options (keys: {', '.join(OPTION_KEYS)}), "
                         f"got {options!r}")
    options = dict(options or {})
    unknown = sorted(set(options) - set(OPTION_KEYS))
    if unknown:
        raise ValueError(f"options has unknown keys {unknown}; known: {list(OPTION_KEYS)}")
    randomize = options.pop("randomize", randomize)
    validation.one_of("options['randomize']", randomize, {False, True})
    nominal = nominal_episode(scenario)
    final = scenario.insertion.depth_mm
    c1 = scenario.setup.guide_to_tissue_mm
    if randomize:
        r = randomization
        count = int(rng.integers(r.layer_count[0], r.layer_count[1] + 1))
        margin = min(BOUNDARY_MARGIN_MM, 0.25 * final)
        starts = np.sort(rng.uniform(margin, final - margin, count - 1))
        stiffness = rng.uniform(*r.stiffness_kPa, count)
        layers = tuple(zip([0.0, *starts.tolist()], stiffness.tolist()))
        tip_force = float(rng.uniform(*r.tip_force_N))
        c = float(rng.uniform(*r.template_to_tissue_mm))
        params = EpisodeParams(layers, tip_force, c, max(c - c1, 0.0),
                               float(rng.uniform(*r.noise_scale)))
    else:
        params = nominal
    if "layers" in options:
        params = dataclasses.replace(params, layers=_layers(options["layers"], final))
    if "tip_force_N" in options:
        params = dataclasses.replace(params, tip_force_N=float(
            validation.nonnegative("options['tip_force_N']", options["tip_force_N"])))
    if "template_to_tissue_mm" in options:
        c = float(validation.positive("options['template_to_tissue_mm']",
                                      options["template_to_tissue_mm"]))
        params = dataclasses.replace(params, template_to_tissue_mm=c, guide_mm=max(c - c1, 0.0))
    if "noise_scale" in options:
        params = dataclasses.replace(params, noise_scale=float(
            validation.nonnegative("options['noise_scale']", options["noise_scale"])))
    return params
