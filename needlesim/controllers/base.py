"""Shared base of the baseline controllers: observations in, the env variant's action out.

A controller is reset with the env's first observation and reset ``info`` (it may read the bench
facts there, ``control_period_s``, ``speed_mm_s``, ``step_depths_mm``, ``max_force_N``, ``inputs``,
``rotation_ramp_mm`` and the nominal ``scenario``, never the episode's ground truth ``tissue``,
``tip_mm``, ``bevel_sign``) and then maps each observation to an action with :meth:`act`.
Subclasses implement :meth:`_reset` and :meth:`_command`, which returns the guide force [N] and a
rotation request; :meth:`act` packs them into the variant's action (inputs it lacks are dropped;
see :mod:`needlesim.envs.needle_steering`).
"""

from __future__ import annotations

import numpy as np

from needlesim.envs.needle_steering import OBSERVATIONS

DEPTH, TIP, TIP_AGE, BASE_FORCE, BASE_MOMENT, GUIDE_FORCE, BEVEL, ROTATIONS = range(len(OBSERVATIONS))
"""Observation row indices."""


class Controller:
    """Base class: ``reset(observation, info)``, then ``act(observation) -> action``."""

    def reset(self, observation, info: dict) -> None:
        self.inputs = tuple(info["inputs"])
        self.period_s = float(info["control_period_s"])
        self.speed_mm_s = float(info["speed_mm_s"])
        self.max_force_N = float(info["max_force_N"])
        self._reset(np.asarray(observation, dtype=float), info)

    def act(self, observation) -> np.ndarray:
        force, rotate = self._command(np.asarray(observation, dtype=float))
        force = float(np.clip(force, -self.max_force_N, self.max_force_N))
        command = {"lateral": force, "rotation": 1.0 if rotate else 0.0}
        return np.array([command[name] for name in self.inputs], dtype=np.float32)

    def _reset(self, observation: np.ndarray, info: dict) -> None:
        raise NotImplementedError

    def _command(self, observation: np.ndarray) -> tuple[float, bool]:
        raise NotImplementedError


class NoSteering(Controller):
    """The unsteered insertion: no guide force, no rotation (Table 6.3 control scenario 1)."""

    def _reset(self, observation, info):
        pass

    def _command(self, observation):
        return 0.0, False
