"""The goal env's methods on the env ``gymnasium.make`` returns.

Gymnasium 1.x wrappers no longer forward attributes to the env they wrap, so on
``gymnasium.make("needlesim/NeedleSteeringGoal-v0")`` (the env inside ``PassiveEnvChecker``,
``OrderEnforcing`` and ``TimeLimit``) ``env.compute_reward`` would not exist, and the checks and
learners that call it on the env they are given (stable-baselines3's ``check_env``, hindsight
relabelling) would fail. The goal id's spec therefore names :class:`GoalMethods` in its
``additional_wrappers``, which ``gymnasium.make`` applies outermost: it forwards the goal
interface to the env itself and changes nothing else.
"""

from __future__ import annotations

import gymnasium


class GoalMethods(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """Forwards ``compute_reward(achieved_goal, desired_goal, info)`` to the wrapped goal env
    (:meth:`needlesim.envs.needle_steering_goal.NeedleSteeringGoalEnv.compute_reward`)."""

    def __init__(self, env: gymnasium.Env):
        gymnasium.utils.RecordConstructorArgs.__init__(self)
        gymnasium.Wrapper.__init__(self, env)

    def compute_reward(self, achieved_goal, desired_goal, info):
        """The goal env's reward for these goals (one transition or a batch)."""
        return self.env.unwrapped.compute_reward(achieved_goal, desired_goal, info)
