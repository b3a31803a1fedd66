"""Thesis Section 9.1 future work: model-predictive control with on-line tissue identification.

:class:`AdaptiveModelPredictive` is :class:`~needlesim.controllers.mpc.ModelPredictive` (same
cost, candidates, receding horizon and per-step tip-force estimate) whose energy model is
re-identified during the insertion: the stiffness of the tissue, one factor ``s`` on the nominal
scenario's layer stiffnesses (``K = s K_nominal`` for a single-layer phantom), and the tip force
``F_t``, from the ultrasound tip frames seen so far (thesis Section 6.3.1: the model's tip against
the measured tip identifies ``F_t``; Section 8.3: the model with the identified ``K`` and ``F_t``
predicts the rest of the insertion). The MPC then plans on the model of the identified stiffness.

Why not the Chapter 8 energy balance (eq. 8.6) for ``K``: it needs the needle's shape inside the
tissue (a scan along the shaft) under a held guide displacement, and the env observes the tip
only. ``K`` is identified here by output error instead, as the MPC identifies ``F_t``.

Model (the MPC's: Chapter 6 energy model, eq. 6.14, thesis tissue physics, nominal geometry).
For a stiffness factor ``s`` the tip is affine in the loads, so at the frame depths ``d_i``::

    u(d_i; s, F_t) = a_s(d_i) + F_t b_s(d_i)

``a_s``: the guide forces this controller applied so far, no tip force; ``b_s``: a unit tip force
with the bevel signs of the rotations so far (ramped as the env does); both from one batched
replay of the :class:`~needlesim.models.energy.InsertionResponse` of stiffness ``s``. Identification
(a regularised least-squares fit over the measured tips ``m_i``)::

    J(s, F_t) = sum_i (m_i - a_s(d_i) - F_t b_s(d_i))^2
                + lambda (F_t - F_t,nom)^2 + mu (ln s)^2                         [mm^2]

with ``lambda`` the MPC's ``prior_weight`` [mm^2/N^2] and ``mu`` ``stiffness_prior_weight`` [mm^2]
(both only matter while few frames are in). For a given ``s`` the optimal ``F_t`` is the closed
form ``(b.(m - a) + lambda F_t,nom) / (b.b + lambda)`` (clipped to ``[0, 3 F_t,nom]`` as the MPC
does). ``a_s`` and ``b_s`` are replayed on the grid ``stiffness_scales`` (one response per grid
point, assembled at the first reset) and interpolated between grid points by the cubic Lagrange
polynomial in ``ln s`` through the four nearest (measured on ch6/control4's geometry, tips up to
14 mm: within 2.5e-4 mm of the exact replay from 5 to 45 kPa on the default grid, 1e-3 mm at 4.5
kPa next to its end, against 0.014 mm for linear interpolation), so ``J`` is minimised over
``ln s`` on a ``SEARCH_STEP`` (0.5 %) lattice spanning the grid without assembling anything. The
MPC's model (``self.response``) is then re-assembled at the identified ``s`` when it has moved by
more than ``REBUILD_STEP`` (5 %) from the factor of the model in use; the MPC's own per-step
``F_t`` estimate runs on that model.

When: first at depth ``first_identification_mm``, then every ``identify_every_mm`` of insertion,
over the frames the MPC has recorded up to the previous control step. An extra identification
whenever the newest frame left the current model's prediction by more than a threshold was tried
and dropped: on the benchmark's wide randomisation (10 model-engine episodes) it changed the final
tip by 0.01 mm (0.43 +- 0.37 against 0.42 +- 0.36 mm) for 25 % more time (its check costs one
replay per step, and a tissue the model cannot fit, layered or at another template distance,
keeps triggering it).

Cost (benchmarks/adaptive_baselines.py measures it): the grid's responses are assembled at the
first reset on a geometry (cached in the module, for the next controllers too), each
identification replays every grid point once, and a moved estimate costs one assembly.

Only observations and the reset ``info`` bench facts are used (the base class's contract).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from needlesim import validation
from needlesim.controllers.base import DEPTH
from needlesim.controllers.mpc import ModelPredictive
from needlesim.models.energy import InsertionResponse
from needlesim.models.profiles import bevel_sign

DEFAULT_STIFFNESS_SCALES = tuple(np.geomspace(0.25, 3.0, 12).tolist())
"""Stiffness factors on the nominal layers searched by default (ratio 1.25 between neighbours;
4.1 to 49 kPa around the 16.24 kPa of ch6/control4)."""

SEARCH_STEP = np.log(1.005)
"""Lattice spacing of the stiffness search in ``ln s`` (0.5 %)."""

REBUILD_STEP = np.log(1.05)
"""The MPC's model is re-assembled when the identified ``s`` leaves it by more than this in
``ln s`` (5 %)."""


SHAPE_SKIP_MM = 1e3
"""Shape spacing [mm] of the identification's replays: only their tips are used, so the final
shape is sampled at its two ends."""


def lagrange_weights(nodes: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``(x.size, nodes.size)`` weights of the cubic Lagrange interpolation at ``x`` through the
    four nearest of the increasing ``nodes`` (at least 4; the end stencils extrapolate)."""
    start = np.clip(np.searchsorted(nodes, x) - 2, 0, nodes.size - 4)
    stencil = start[:, None] + np.arange(4)
    at = nodes[stencil]                                            # (X, 4)
    weights = np.ones_like(at)
    for j in range(4):
        for m in range(4):
            if m != j:
                weights[:, j] *= (x - at[:, m]) / (at[:, j] - at[:, m])
    full = np.zeros((x.size, nodes.size))
    np.put_along_axis(full, stencil, weights, axis=1)
    return full


def _response(depth_mm: np.ndarray, layers, scale: float, geometry: dict) -> InsertionResponse:
    """The MPC's energy model (module docstring) with the ``layers`` stiffnesses times ``scale``."""
    return InsertionResponse(depth_mm, layers=[(start, k * scale) for start, k in layers], **geometry)


@functools.lru_cache(maxsize=4)
def _grid_responses(depth_bytes: bytes, layers: tuple, scales: tuple,
                    geometry: tuple) -> tuple[InsertionResponse, ...]:
    """One response per grid factor, cached per geometry across controllers (``evaluate`` makes a
    controller per episode; the grid is the reset's cost)."""
    depth = np.frombuffer(depth_bytes)
    return tuple(_response(depth, layers, scale, dict(geometry)) for scale in scales)


@dataclass(frozen=True)
class Identification:
    """One on-line identification: at insertion depth ``depth_mm`` [mm], over ``frames`` ultrasound
    frames, the stiffness factor ``stiffness_scale`` on the nominal layers, the identified layers
    ``layers`` (``((start_mm, stiffness_kPa), ...)``), tip force ``tip_force_N`` [N] and the fit's
    root-mean-square tip residual ``rms_mm`` [mm]."""

    depth_mm: float
    frames: int
    stiffness_scale: float
    layers: tuple[tuple[float, float], ...]
    tip_force_N: float
    rms_mm: float


class AdaptiveModelPredictive(ModelPredictive):
    """The MPC on an on-line identified energy model (module docstring).

    ``stiffness_scales``: grid of stiffness factors on the nominal layers (> 0, increasing, at least
    4; the search spans it); ``stiffness_prior_weight`` [mm^2] on ``(ln s)^2``;
    ``first_identification_mm``: depth [mm] of the first identification; ``identify_every_mm``
    [mm]: insertion between identifications. Other keyword arguments go to
    :class:`~needlesim.controllers.mpc.ModelPredictive`.

    After each step: ``stiffness_scale`` and ``layers_estimate`` (identified layers, kPa) of the
    newest identification (its tip force is ``identifications[-1].tip_force_N``), ``model_scale``
    (the factor of the MPC's model), ``tip_force_estimate_N`` (the MPC's per-step estimate on that
    model) and ``identifications`` (the list of :class:`Identification`).
    """

    def __init__(self, stiffness_scales=DEFAULT_STIFFNESS_SCALES,
                 stiffness_prior_weight: float = 0.1, first_identification_mm: float = 15.0,
                 identify_every_mm: float = 5.0, **mpc_kwargs):
        super().__init__(**mpc_kwargs)
        scales = validation.strictly_increasing("stiffness_scales", np.atleast_1d(stiffness_scales),
                                                min_samples=4, check=validation.positive)
        self.stiffness_scales = tuple(float(v) for v in scales)
        self.stiffness_prior_weight = float(validation.nonnegative("stiffness_prior_weight",
                                                                   stiffness_prior_weight))
        self.first_identification_mm = float(validation.nonnegative("first_identification_mm",
                                                                    first_identification_mm))
        self.identify_every_mm = float(validation.positive("identify_every_mm", identify_every_mm))

    def _reset(self, observation, info):
        super()._reset(observation, info)
        scenario = info["scenario"]
        self.nominal_layers = tuple((layer.start_mm, layer.stiffness_kPa)
                                    for layer in scenario.tissue.layers)
        self._geometry = (("tissue_mm", scenario.setup.template_to_tissue_mm),
                          ("guide_mm", scenario.setup.guide_mm), ("EI_Nm2", scenario.needle.EI_Nm2),
                          ("pre_insertion_mm", self.pre_mm))
        self.bank = _grid_responses(self.depths.tobytes(), self.nominal_layers,
                                    self.stiffness_scales, self._geometry)
        x = np.log(self.stiffness_scales)
        self._search_x = np.append(np.arange(x[0], x[-1], SEARCH_STEP), x[-1])
        self._search_weights = lagrange_weights(x, self._search_x)
        self.stiffness_scale = 1.0
        self.model_scale = 1.0                  # the factor of self.response (the nominal model)
        self.layers_estimate = self.nominal_layers
        self.identifications: list[Identification] = []
        self._next_identification_mm = self.first_identification_mm

    def _replay_at_frames(self, response: InsertionResponse) -> tuple[np.ndarray, np.ndarray]:
        """``a`` [mm] and ``b`` [mm/N] of the module docstring at the recorded frame depths."""
        k, S = self.step, self.depths.size
        lateral = np.zeros((2, S))
        lateral[0, :k] = self.forces[:k]
        tip_force = np.zeros((2, S))
        tip_force[1] = bevel_sign(self.depths, self.rotation_depths, max(self.ramp_mm, 1e-9))
        tips = response.simulate(lateral, tip_force, shape_spacing_mm=SHAPE_SKIP_MM).tip_mm
        axis = np.concatenate(([0.0, self.pre_mm] if self.pre_mm > 0 else [0.0], self.depths))
        padded = np.concatenate((np.zeros((2, axis.size - S)), tips), axis=1)
        return (np.interp(self.frames_depth, axis, padded[0]),
                np.interp(self.frames_depth, axis, padded[1]))

    def _identify(self, depth: float) -> None:
        measured = np.asarray(self.frames_tip)
        replays = np.array([self._replay_at_frames(r) for r in self.bank])  # (grid, 2, frames)
        a = self._search_weights @ replays[:, 0]                  # (search, frames)
        b = self._search_weights @ replays[:, 1]
        lam, nominal = self.prior_weight, self.nominal_tip_force_N
        tip_force = np.clip((np.einsum("sn,sn->s", b, measured - a) + lam * nominal)
                            / (np.einsum("sn,sn->s", b, b) + lam), 0.0, 3.0 * nominal)
        residual = measured - a - tip_force[:, None] * b
        cost = (np.einsum("sn,sn->s", residual, residual) + lam * (tip_force - nominal) ** 2
                + self.stiffness_prior_weight * self._search_x ** 2)
        i = int(np.argmin(cost))
        scale = float(np.exp(self._search_x[i]))
        self.stiffness_scale = scale
        self.layers_estimate = tuple((start, k * scale) for start, k in self.nominal_layers)
        if abs(np.log(scale / self.model_scale)) > REBUILD_STEP:
            self.response = _response(self.depths, self.nominal_layers, scale, dict(self._geometry))
            self.model_scale = scale
        self.identifications.append(Identification(
            depth, measured.size, scale, self.layers_estimate, float(tip_force[i]),
            float(np.sqrt(np.mean(residual[i] ** 2)))))
        self._next_identification_mm = depth + self.identify_every_mm

    def _command(self, observation):
        depth = float(observation[DEPTH])
        if (self.step < self.depths.size and self.frames_depth
                and depth >= self._next_identification_mm - 1e-9):
            self._identify(depth)
        return super()._command(observation)
