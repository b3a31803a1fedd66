"""Same-moment comparison of the steering env's speed between this checkout and another one.

Run: python benchmarks/ab_envs.py OTHER_CHECKOUT [warm|first|randomized|sim] [PAIRS]

On a shared host the absolute figures of ``bench_envs.py`` swing with the load by tens of percent
within an hour; a ratio measured at the same moment does not. Two worker processes, one importing
``needlesim`` from this checkout and one from ``OTHER_CHECKOUT`` (e.g. a ``git worktree`` of an
older commit), run zero-action episodes of ``needlesim/NeedleSteering-v0`` in turn, alternating
which goes first; each pair of episodes gives one ratio of their steps per second (this one's over
the other's: above 1, this checkout is faster). Printed: each side's median and best steps per second and the median ratio.

Episodes (each side warmed by one episode first): ``warm`` (default) the model engine's env
reused, as ``bench_envs.py``'s headline figure; ``first`` a new model env each episode (its first
episode, which assembles every step); ``randomized`` randomized tissue (a new bench each episode);
``sim`` the sim engine's env. ``PAIRS``: episodes per side (default 30; 6 for ``sim``).
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

from timing import Worker, alternate, serve

KINDS = ("warm", "first", "randomized", "sim")
ENV_ID = "needlesim/NeedleSteering-v0"


def worker(kind: str) -> None:
    """Answer each input line with one timed episode: ``steps seconds``."""
    import gymnasium
    import numpy as np

    import needlesim
    import needlesim.envs  # noqa: F401

    def make():
        return gymnasium.make(ENV_ID, engine="sim" if kind == "sim" else "model",
                              randomize=kind == "randomized").unwrapped

    env, seed = make(), 0
    zero = np.zeros(env.action_space.shape, np.float32)

    def episode():
        nonlocal env, seed
        if kind == "first":
            env = make()
        seed += kind == "randomized"
        env.reset(seed=seed)
        start, done, steps = time.perf_counter(), False, 0
        while not done:
            _, _, done, _, _ = env.step(zero)
            steps += 1
        return steps, time.perf_counter() - start

    episode()
    print(f"ready {Path(needlesim.__file__).parent.parent}", flush=True)
    serve(episode)


def start_worker(checkout: Path, kind: str) -> Worker:
    """A worker importing ``needlesim`` from ``checkout``."""
    worker = Worker([sys.executable, str(Path(__file__).resolve()), "--worker", kind],
                    env=dict(os.environ, PYTHONPATH=str(checkout)))
    if Path(worker.imported).resolve() != checkout.resolve():
        raise SystemExit(f"the worker for {checkout} imported needlesim from {worker.imported or 'nowhere'}")
    return worker


def main(argv: list[str]) -> None:
    if len(argv) == 2 and argv[0] == "--worker":
        worker(argv[1])
        return
    if not 1 <= len(argv) <= 3 or (len(argv) > 1 and argv[1] not in KINDS):
        raise SystemExit(f"usage: python benchmarks/ab_envs.py OTHER_CHECKOUT [{'|'.join(KINDS)}] [PAIRS]")
    other, kind = Path(argv[0]), argv[1] if len(argv) > 1 else "warm"
    if not (other / "needlesim" / "__init__.py").is_file():
        raise SystemExit(f"OTHER_CHECKOUT: no needlesim package in {other}")
    pairs = int(argv[2]) if len(argv) > 2 else (6 if kind == "sim" else 30)
    if pairs < 1:
        raise SystemExit(f"PAIRS must be >= 1, got {pairs}")
    sides = {"this": start_worker(Path(__file__).resolve().parent.parent, kind), "other": start_worker(other, kind)}
    rates_this, rates_other, ratios = alternate(sides["this"], sides["other"], pairs)
    for side in sides.values():
        side.close()
    for name, rates in (("this", rates_this), ("other", rates_other)):
        print(f"{name} ({kind}): median {statistics.median(rates):.0f} steps/s, best {max(rates):.0f}")
    print(f"speed ratio this / other: median {statistics.median(ratios):.3f} over {pairs} pairs")


if __name__ == "__main__":
    main(sys.argv[1:])
