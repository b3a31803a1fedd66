"""Learning baselines: SAC and PPO (stable-baselines3) trained on the model engine, evaluated on both.

Needs the optional extra: ``pip install ".[rl]"`` in the clone (stable-baselines3 and torch; README).

Train, save and evaluate (10 seeds from 0 on the model and the sim engine, as the baselines)::

    python examples/train_sb3.py --out out/sb3 --sac-steps 20000 --ppo-steps 200000

The output folder gets ``sac.zip`` and ``ppo.zip`` (the SB3 models) and ``train_sb3.json`` (the
arguments, training steps and wall times [s], and each evaluation's mean and std per metric of
:data:`needlesim.evaluate.METRICS`: tip [mm], area [mm^2], rotations, peak force [N], return). An
existing folder is replaced only if it is a previous output of this script holding nothing else
(it is written atomically, as needlesim's result folders are); anything else is refused.

Evaluate saved policies again through the outside-policy path of ``needlesim evaluate``: the
factories :func:`make_sac_policy` and :func:`make_ppo_policy` load ``sac.zip`` / ``ppo.zip`` from
the folder in the ``NEEDLESIM_SB3_DIR`` environment variable (default ``out/sb3``, relative to the
current directory)::

    NEEDLESIM_SB3_DIR=out/sb3 PYTHONPATH=examples needlesim evaluate train_sb3:make_sac_policy --engine sim

Training: the env is ``needlesim/NeedleSteering-v0`` on the model engine with domain randomization
and sensor noise (the evaluation's settings, normalized actions and observations), SB3's default
hyperparameters but for :data:`HYPERPARAMETERS`. PPO's reward is scaled by a running estimate of
the return's standard deviation (``VecNormalize(norm_obs=False, norm_reward=True)``; the
observations are already normalized, so the saved model alone is the policy). SAC keeps the raw
reward, which did better (20k steps, model engine, seeds 0 to 9, abs final tip: 7.3 mm with the
scaled reward, 7.0 mm raw, 3.8 mm raw with the learning rate 1e-3 instead of 3e-4). The training
env's first reset is seeded with ``TRAIN_SEED_OFFSET + seed``, so it never replays an evaluation
seed's episode. One torch thread: a run is deterministic for its seed as far as SB3 is (same
machine, same versions).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import gymnasium
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import needlesim.envs  # noqa: F401  (registers the env ids)
from needlesim.evaluate import evaluate
from needlesim.results import OutputError, claim_out_dir, write_result_dir

ENV_ID = "needlesim/NeedleSteering-v0"
ALGORITHMS = {"sac": SAC, "ppo": PPO}
MODEL_DIR_VARIABLE = "NEEDLESIM_SB3_DIR"
DEFAULT_MODEL_DIR = "out/sb3"
"""Where the policy factories look for the models when ``NEEDLESIM_SB3_DIR`` is not set."""
RESULT_NAME = "train_sb3.json"
"""The file that marks a folder as this script's output."""
HYPERPARAMETERS = {"sac": {"learning_rate": 1e-3}, "ppo": {}}
"""Keyword arguments of each algorithm that differ from SB3's defaults (module docstring)."""
NORMALIZED_REWARD = ("ppo",)
"""The algorithms trained on ``VecNormalize``'s scaled reward (module docstring)."""
TRAIN_SEED_OFFSET = 1_000_000
"""Added to ``--seed`` for the training env's first reset (evaluation seeds are small)."""


class SB3Policy:
    """A saved SB3 model as a needlesim policy: ``act(observation)`` is its deterministic action
    (normalized, the env's default convention)."""

    def __init__(self, model):
        self.model = model

    def act(self, observation):
        action, _state = self.model.predict(observation, deterministic=True)
        return action


def load_policy(algorithm: str, folder: str | Path | None = None) -> SB3Policy:
    """The policy saved as ``<folder>/<algorithm>.zip`` (``folder`` None: ``NEEDLESIM_SB3_DIR``,
    else :data:`DEFAULT_MODEL_DIR`)."""
    torch.set_num_threads(1)  # one per evaluation process (they run one per core)
    folder = Path(folder or os.environ.get(MODEL_DIR_VARIABLE, DEFAULT_MODEL_DIR))
    path = folder / f"{algorithm}.zip"
    if not path.is_file():
        raise ValueError(f"no saved {algorithm.upper()} model at {path}; train one with examples/train_sb3.py "
                         f"or set {MODEL_DIR_VARIABLE} to its output folder")
    return SB3Policy(ALGORITHMS[algorithm].load(path, device="cpu"))


def make_sac_policy(folder: str | Path | None = None) -> SB3Policy:
    """The saved SAC policy (``needlesim evaluate train_sb3:make_sac_policy``; :func:`load_policy`)."""
    return load_policy("sac", folder)


def make_ppo_policy(folder: str | Path | None = None) -> SB3Policy:
    """The saved PPO policy (``needlesim evaluate train_sb3:make_ppo_policy``; :func:`load_policy`)."""
    return load_policy("ppo", folder)


def train(algorithm: str, steps: int, seed: int, path: Path) -> tuple[int, float]:
    """Train ``algorithm`` for ``steps`` env steps on the model engine, save it to ``path`` (.zip);
    the env steps it took (PPO rounds up to whole rollouts of 2048) and the wall time [s]."""
    env = DummyVecEnv([lambda: gymnasium.make(ENV_ID, engine="model", randomize=True)])
    if algorithm in NORMALIZED_REWARD:
        env = VecNormalize(env, norm_obs=False, norm_reward=True)
    model = ALGORITHMS[algorithm]("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **HYPERPARAMETERS[algorithm])
    env.seed(TRAIN_SEED_OFFSET + seed)  # after the model's own seeding, which seeds the env with seed
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall_s = time.perf_counter() - start
    model.save(path)
    env.close()
    return model.num_timesteps, wall_s


def check_own_folder(out: Path) -> None:
    """Refuse an existing ``out`` that is not this script's output (:data:`RESULT_NAME`); what is
    inside is checked by :func:`needlesim.results.check_out_dir`."""
    if out.exists() and not (out / RESULT_NAME).is_file():
        raise OutputError(f"--out {out} exists and is not an output folder of train_sb3.py (no {RESULT_NAME}); "
                          "give a new path")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Train SAC and PPO on the model engine; evaluate them on both engines.")
    parser.add_argument("--out", type=Path, default=Path(DEFAULT_MODEL_DIR), help="output folder (default: out/sb3)")
    parser.add_argument("--sac-steps", type=int, default=20_000, help="SAC training env steps (0: skip SAC)")
    parser.add_argument("--ppo-steps", type=int, default=200_000, help="PPO training env steps (0: skip PPO)")
    parser.add_argument("--seed", type=int, default=0, help="training seed (SB3's, torch's and the env's)")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per engine")
    parser.add_argument("--eval-seed", type=int, default=0, help="first evaluation seed (the baselines': 0)")
    parser.add_argument("--engines", nargs="+", default=["model", "sim"], choices=["model", "sim"],
                        help="engines to evaluate on (default: both)")
    parser.add_argument("--workers", type=int, default=None, help="evaluation processes (default: one per core)")
    args = parser.parse_args(argv)
    steps = {"sac": args.sac_steps, "ppo": args.ppo_steps}
    try:
        if min(steps.values()) < 0 or max(steps.values()) == 0:
            raise ValueError("--sac-steps and --ppo-steps must be >= 0, and one of them > 0")
        if args.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {args.seed}")
        check_own_folder(args.out)
        torch.set_num_threads(1)
        result = {"arguments": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}}
        with claim_out_dir(args.out, "--out"), tempfile.TemporaryDirectory(prefix="train_sb3-") as work:
            for algorithm in [name for name in ALGORITHMS if steps[name] > 0]:
                done, wall_s = train(algorithm, steps[algorithm], args.seed, Path(work) / f"{algorithm}.zip")
                print(f"{algorithm}: trained {done} steps in {wall_s:.0f} s", flush=True)
                result[algorithm] = {"steps": done, "train_wall_s": wall_s}
                for engine in args.engines:
                    print(f"{algorithm} on the {engine} engine:", flush=True)
                    start = time.perf_counter()
                    evaluation = evaluate(f"train_sb3:make_{algorithm}_policy", episodes=args.episodes,
                                          seed=args.eval_seed, env_engine=engine, workers=args.workers,
                                          controller_kwargs={"folder": work})
                    result[algorithm][engine] = {"mean": evaluation.mean, "std": evaluation.std,
                                                 "eval_wall_s": time.perf_counter() - start}
            write_result_dir(result, args.out, RESULT_NAME, key="--out",
                             write_files=lambda folder: [shutil.copy(Path(work) / f"{name}.zip", folder)
                                                         for name in ALGORITHMS if name in result])
    except ValueError as error:
        print(f"train_sb3.py: error: {error}", file=sys.stderr)
        return 2
    print(f"wrote {args.out / RESULT_NAME}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
