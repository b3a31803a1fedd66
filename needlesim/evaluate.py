"""Evaluate a controller on the steering env over a fixed seed set (a table of metrics).

``evaluate("mpc", episodes=10, seed=0)`` runs episodes with seeds ``seed, seed + 1, ...`` of the
controller's default env variant (:data:`needlesim.controllers.DEFAULT_ENV`, or ``env_id``), with
domain randomization on unless ``randomize=False`` is passed among the env keyword arguments.

The controller is a built-in name (:data:`needlesim.controllers.CONTROLLERS`) or an outside
policy named ``"module:attribute"`` (``needlesim evaluate mypackage.policies:make_policy``): the
attribute (a dotted path inside the module is allowed) is a callable, called with the
``controller_kwargs`` once per episode, that returns the episode's policy: an object with
``act(observation) -> action`` and optionally ``reset(observation, info)`` (called after each
``env.reset``), or a plain function ``act(observation) -> action``; a
:class:`needlesim.controllers.base.Controller` subclass is such a callable. The policy sees the
env's own conventions (normalized by default: the reset ``info`` carries the scales, and
``Controller`` converts through them). Its default env is ``needlesim/NeedleSteering-v0``. Every
episode imports the policy by that string in the process that runs it (a local worker or a Ray
task), so nothing live is pickled: the module must be importable there (installed, on
``PYTHONPATH``, or on Ray shipped with the job's ``runtime_env``). Same seeds, metrics and table
as the baselines. A bad name, a module or attribute that is missing, an object without ``act``,
a factory that returns neither an ``act`` object nor a function, an outside policy whose import,
factory, ``reset`` or ``act`` raises (or calls ``exit``), an ``env_id`` that is not a needlesim env,
or an action of the wrong shape or not finite (naming the episode's seed and step) raise
``ValueError``, one line each.

Where the episodes run (``executor``, as for sweeps and the report): ``"local"``, local processes (:mod:`concurrent.futures`;
``workers=1`` runs in this process), or ``"ray"``, one Ray task per episode
(``ray.remote(run_episode)``, Ray schedules them on the cluster's CPUs; ``workers`` is then
ignored). Ray is an optional extra (``pip install ".[ray]"`` in the clone); ``ray_address`` (None: a
local instance, or the ``RAY_ADDRESS`` environment variable's cluster) is passed to ``ray.init``
when Ray is not initialised yet, and that instance is shut down at the end; an instance the caller
started is used as it is. On a cluster every node needs needlesim installed. Both engines give the
same rows (each episode is seeded). The env's own engine (``"sim"``/``"model"``) is ``env_engine``
(``--engine`` on the command line, as for ``run``).
Per episode, from
the env's ground truth at the final depth: ``tip_final_mm`` (signed), ``abs_tip_final_mm``,
``area_mm2``, ``max_abs_shape_mm``, ``rotations``, ``peak_abs_force_N`` and the episode ``return``.
The result holds the rows and their mean and standard deviation (population, ``ddof = 0``);
:meth:`Evaluation.table` formats them.
"""

from __future__ import annotations

import contextlib
import importlib
import re
import signal
import threading
from dataclasses import dataclass

import gymnasium
import numpy as np

import needlesim.envs  # noqa: F401  (registers the env ids)
from needlesim import validation
from needlesim.controllers import CONTROLLERS, DEFAULT_ENV, make_controller
from needlesim.parallel import EXECUTORS, map_jobs

METRICS = ("abs_tip_final_mm", "tip_final_mm", "area_mm2", "max_abs_shape_mm", "rotations",
           "peak_abs_force_N", "return")
"""Per-episode metrics, in table order."""


@dataclass(frozen=True)
class Evaluation:
    """Rows (one dict per episode, with its ``seed``), their ``mean`` and ``std`` per metric."""

    controller: str
    env_id: str
    seeds: tuple[int, ...]
    rows: tuple[dict, ...]
    mean: dict
    std: dict

    def table(self) -> str:
        """A plain-text table: one line per metric, mean +- std over the episodes."""
        lines = [(f"{self.controller} on {self.env_id}, {len(self.seeds)} episodes "
                  f"(seeds {self.seeds[0]}..{self.seeds[-1]})"),
                 f"{'metric':<20} {'mean':>10} {'std':>10}"]
        lines += [f"{name:<20} {self.mean[name]:>10.3f} {self.std[name]:>10.3f}" for name in METRICS]
        return "\n".join(lines)


OUTSIDE_ENV = "needlesim/NeedleSteering-v0"
"""The env variant an outside policy is evaluated on by default."""

_POLICY_NAME = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")


MAX_EPISODES = 10_000
"""Most episodes of one evaluation (its rows are kept in memory, a row per episode)."""


def _needlesim_env(env_id) -> str:
    """``env_id`` if it names a registered needlesim env, else ValueError listing them."""
    spec = gymnasium.registry.get(env_id) if isinstance(env_id, str) else None
    if spec is None or not str(spec.entry_point).startswith("needlesim."):
        ours = sorted(name for name, s in gymnasium.registry.items() if str(s.entry_point).startswith("needlesim."))
        raise ValueError(f"env_id must be a needlesim env, one of {', '.join(ours)}, got {env_id!r}")
    return env_id


def make_policy(controller: str, **kwargs):
    """The policy ``controller`` names: a built-in controller (with ``kwargs``) or the object an
    outside ``"module:attribute"`` callable returns (called with ``kwargs``; module docstring)."""
    if not isinstance(controller, str) or ":" not in controller:
        if controller not in CONTROLLERS:
            raise ValueError(f"controller_name must be one of {sorted(CONTROLLERS)} or module:attribute "
                             f"(an outside policy), got {controller!r}")
        return make_controller(controller, **kwargs)
    if not _POLICY_NAME.match(controller):
        raise ValueError(f"controller_name: an outside policy is module:attribute (e.g. "
                         f"mypackage.policies:make_policy), got {controller!r}")
    module_name, attribute = controller.split(":")
    try:
        target = importlib.import_module(module_name)
    except ImportError as error:
        raise ValueError(f"controller_name {controller!r}: cannot import {module_name!r} ({error}; is its "
                         "folder on PYTHONPATH?)") from None
    except (Exception, SystemExit) as error:   # the module's own code failed
        raise ValueError(f"controller_name {controller!r}: importing {module_name!r} raised "
                         f"{_raised(error)}") from None
    for part in attribute.split("."):
        if not hasattr(target, part):
            raise ValueError(f"controller_name {controller!r}: {module_name!r} has no attribute {attribute!r}")
        target = getattr(target, part)
    if not callable(target):
        raise ValueError(f"controller_name {controller!r}: {attribute!r} must be a callable returning a "
                         f"policy (a function or class), got {type(target).__name__}")
    try:
        policy = target(**kwargs)
    except (Exception, SystemExit) as error:   # builtins:exit included: a policy factory must return
        raise ValueError(f"controller_name {controller!r}: {attribute}() raised {_raised(error)}") from None
    if callable(getattr(policy, "act", None)):
        return policy
    if callable(policy):
        return _FunctionPolicy(policy)
    raise ValueError(f"controller_name {controller!r}: {attribute}() returned "
                     f"{type(policy).__name__}, which has no act(observation) method and is not a function")


def _raised(error: BaseException) -> str:
    """``TypeName: message`` of an outside policy's exception, on one line."""
    message = " ".join(str(error).split())
    return f"{type(error).__name__}: {message}" if message else type(error).__name__


class _FunctionPolicy:
    """A plain function ``act(observation) -> action`` as a policy (module docstring)."""

    def __init__(self, act):
        self.act = act


ACT_TIMEOUT_S = 60.0
"""Longest one call of a policy's ``act`` (or ``reset``) may take [s] before its episode fails with
one line naming the step (a policy that sleeps or waits on something that never comes would hold
the evaluation forever); enforced with a real-time timer where the episode runs in a process's
main thread (local workers, Ray tasks, the CLI), else not."""


class _TookTooLong(BaseException):
    """The time limit of :func:`_time_limit` (a BaseException, so a policy's own ``except Exception``
    does not swallow it)."""


@contextlib.contextmanager
def _time_limit(seconds: float):
    """Raise :class:`_TookTooLong` in the block after ``seconds`` of wall time (main thread only)."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "setitimer"):
        yield
        return

    def expired(signum, frame):
        raise _TookTooLong

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def run_episode(controller: str, seed: int, env_id: str, env_kwargs: dict,
                controller_kwargs: dict, act_timeout_s: float | None = None) -> dict:
    """One episode of ``controller`` (a built-in name or ``module:attribute``) on ``env_id`` with
    ``seed``, run to the final depth (no episode time limit; each ``act`` call at most
    ``act_timeout_s``, default :data:`ACT_TIMEOUT_S`); the metrics of :data:`METRICS`."""
    act_timeout_s = ACT_TIMEOUT_S if act_timeout_s is None else act_timeout_s
    agent = make_policy(controller, **controller_kwargs)
    env = gymnasium.make(env_id, max_episode_steps=-1, **env_kwargs)
    try:
        observation, info = env.reset(seed=seed)
        where = f"{controller} on {env_id}, episode seed {seed}"
        if callable(getattr(agent, "reset", None)):
            try:
                with _time_limit(act_timeout_s):
                    agent.reset(observation, info)
            except _TookTooLong:
                raise ValueError(f"{where}: its reset() did not return within {act_timeout_s:g} s") from None
            except (Exception, SystemExit) as error:
                raise ValueError(f"{where}: its reset() raised {_raised(error)}") from None
        total, done, step = 0.0, False, 0
        while not done:
            try:
                with _time_limit(act_timeout_s):
                    action = agent.act(observation)
            except _TookTooLong:
                raise ValueError(f"{where}, step {step + 1}: its act() did not return within {act_timeout_s:g} s "
                                 "(needlesim.evaluate.ACT_TIMEOUT_S)") from None
            except (Exception, SystemExit) as error:
                raise ValueError(f"{where}, step {step + 1}: its act() raised {_raised(error)}") from None
            step += 1
            try:
                observation, reward, terminated, truncated, info = env.step(action)
            except ValueError as error:
                raise ValueError(f"{where}, step {step}: {error}") from None
            total += reward
            done = terminated or truncated
    finally:
        env.close()
    final = info["final"]
    row = {name: float(final[name]) for name in ("tip_final_mm", "area_mm2", "max_abs_shape_mm",
                                                 "rotations", "peak_abs_force_N")}
    row.update(seed=seed, abs_tip_final_mm=abs(row["tip_final_mm"]), **{"return": total})
    return row


def _run_job(args) -> dict:
    return run_episode(*args)


def evaluate(controller_name: str, episodes: int = 10, seed: int = 0, *, env_id: str | None = None,
             workers: int | None = None, controller_kwargs: dict | None = None, verbose: bool = True,
             executor: str = "local", ray_address: str | None = None, env_engine: str | None = None,
             act_timeout_s: float | None = None, **env_kwargs) -> Evaluation:
    """Run ``controller_name`` (a name of :data:`needlesim.controllers.CONTROLLERS` or an outside
    policy's ``"module:attribute"``, module docstring) for ``episodes`` seeds from ``seed``; print
    the table when ``verbose``; return the :class:`Evaluation`.

    ``env_kwargs`` go to ``gymnasium.make`` (``scenario=...``, ``sensor_noise=...``; ``randomize``
    defaults to True here); ``env_engine``: the env's ``engine`` (None: its default).
    ``executor``: ``"local"`` or ``"ray"`` (module docstring); ``workers``: local processes (default
    ``min(episodes, cpu count)``); ``ray_address``: for ``ray.init`` (executor ``"ray"`` only).
    ``act_timeout_s``: the longest one ``act`` or ``reset`` call may take (None:
    :data:`ACT_TIMEOUT_S` as this process reads it), carried with each episode to its worker.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or not 1 <= episodes <= MAX_EPISODES:
        raise ValueError(f"episodes must be an integer within [1, {MAX_EPISODES}], got {episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    validation.one_of("executor", executor, EXECUTORS)
    act_timeout_s = ACT_TIMEOUT_S if act_timeout_s is None else float(validation.positive("act_timeout_s", act_timeout_s))
    controller_kwargs = dict(controller_kwargs or {})
    make_policy(controller_name, **controller_kwargs)          # a bad name fails here, before any job
    env_id = _needlesim_env(env_id or DEFAULT_ENV.get(controller_name, OUTSIDE_ENV))
    env_kwargs = {"randomize": True, **env_kwargs}
    if env_engine is not None:
        env_kwargs["engine"] = env_engine
    seeds = tuple(range(seed, seed + episodes))
    jobs = [(controller_name, s, env_id, env_kwargs, controller_kwargs, act_timeout_s) for s in seeds]
    rows = map_jobs(_run_job, jobs, executor=executor, workers=workers, ray_address=ray_address)
    rows.sort(key=lambda row: row["seed"])
    values = {name: np.array([row[name] for row in rows]) for name in METRICS}
    result = Evaluation(controller_name, env_id, seeds, tuple(rows),
                        {name: float(v.mean()) for name, v in values.items()},
                        {name: float(v.std()) for name, v in values.items()})
    if verbose:
        print(result.table())
    return result
