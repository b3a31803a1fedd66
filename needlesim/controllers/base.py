"""Shared base of the baseline controllers: observations in, the env variant's action out.

A controller is reset with the env's first observation and reset ``info`` (it may read the bench
facts there, ``control_period_s``, ``speed_mm_s``, ``step_depths_mm``, ``max_force_N``, ``inputs``,
``rotation_ramp_mm`` and the nominal ``scenario``, never the episode's ground truth ``tissue``,
``tip_mm``, ``bevel_sign``) and then maps each observation to an action with :meth:`act`.
Subclasses work in physical units: :meth:`_reset` and :meth:`_command` get the observation in the
units of :data:`~needlesim.envs.needle_steering.OBSERVATIONS` (mm, s, N, N m), and
:meth:`_command` returns the guide force [N] and a rotation request. The base converts through the
scales the env publishes in the reset ``info`` (``physical = offset + scale * value`` per row:
``observation_scale``/``observation_offset`` in, ``action_scale``/``action_offset`` out), so a
controller works with either ``observation_units``/``action_units``; :meth:`act` packs the command
into the variant's action (inputs it lacks are dropped; see :mod:`needlesim.envs.needle_steering`).
"""

from __future__ import annotations

import numpy as np

from needlesim.envs.needle_steering import OBSERVATIONS, command_action

DEPTH, TIP, TIP_AGE, BASE_FORCE, BASE_MOMENT, GUIDE_FORCE, BEVEL, ROTATIONS = range(len(OBSERVATIONS))
"""Observation row indices."""


class Controller:
    """Base class: ``reset(observation, info)``, then ``act(observation) -> action``."""

    def reset(self, observation, info: dict) -> None:
        self.inputs = tuple(info["inputs"])
        self.period_s = float(info["control_period_s"])
        self.speed_mm_s = float(info["speed_mm_s"])
        self.max_force_N = float(info["max_force_N"])
        self._observation_scale = np.asarray(info["observation_scale"], dtype=float)
        self._observation_offset = np.asarray(info["observation_offset"], dtype=float)
        self._action_scale = np.asarray(info["action_scale"], dtype=float)
        self._action_offset = np.asarray(info["action_offset"], dtype=float)
        self._reset(self._physical(observation), info)

    def act(self, observation) -> np.ndarray:
        force, rotate = self._command(self._physical(observation))
        force = float(np.clip(force, -self.max_force_N, self.max_force_N))
        return command_action(force, rotate, self.inputs, self._action_scale, self._action_offset)

    def _physical(self, observation) -> np.ndarray:
        """The observation in physical units (mm, s, N, N m; module docstring)."""
        return self._observation_offset + self._observation_scale * np.asarray(observation, dtype=float)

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
