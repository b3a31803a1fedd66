"""Benchmark of the steering environments (needlesim.envs) and the baseline controllers.

Run: python benchmarks/bench_envs.py

Targets (issue 12): the model-engine env at >= 3000 env steps per second on one core (default
0.1 s control period: 270 steps per 140 mm episode of ch6/control4, the full sensor chain: F/T and
guide sensors with the guide PID at 100 Hz, ultrasound image and tracker at 20 Hz); the sim-engine
env (MuJoCo testbed, 40 segments) at >= 20x real time per episode on one core (simulated seconds
per wall second, the testbed's build at reset included). The model env's figure is a warm env's:
its bench reuses the energy model's assembly of earlier episodes (the same depths every episode of
a scenario; ``InsertionModel(reuse_geometry=True)``); also timed, a new env's first episode, which
assembles every step, and episodes with randomized tissue (``randomize=True``: a new bench each,
which assembles every step; its reset, the bench's build, timed apart and with the steps). Measured
on the 2-core development host, whose load moves these absolute figures by tens of percent within
an hour (six runs of the warm figure in one hour: 2234 to 3255 steps/s, medians of 15 episodes;
the sim env 18.8x real time at the slowest moment, 22x on a quiet host): compare code with
``benchmarks/ab_envs.py`` (episodes alternating between two processes, a same-moment ratio).
Against 2711d84 this gives 1.15 to 1.20 warm (3100 to 3200 steps/s where 2711d84 gave 2700 to
2800), 1.16 for a first episode and 1.13 to 1.17 randomized (about 2000 to 2250 steps/s); the sim
env unchanged (0.93 and 1.01 in two runs of 6 and 10 pairs). What made it: the F/T sensor filters
the true load and the noise apart (the template's chuck carries exactly 0: its filter stays at
rest, the noise is filtered in blocks; ``bench_sensors.py``), the energy model's modes with three
transcendental functions per point instead of four (the assembly of a new geometry a third
faster), its step matrix factored once per kept geometry through LAPACK directly, and its per-step
arithmetic on floats. The ultrasound frames (image in the tracker's ROI, tracker, the needle's
cross-section between two solutions) are now 45 % of a warm step (5580 steps/s with
``bench_options={"ultrasound": False}`` against 3090 at the same moment).
``python benchmarks/bench_envs.py model`` runs only these model-env lines. Also timed: whole
episodes with random actions, gymnasium.vector with 1 worker (sync) and 2 workers (async
processes) on both engines, the sim reset (testbed reused: same tissue; rebuilt: randomized
tissue), and one episode of each baseline controller on the model engine (per-step cost included).
The 3D env (needlesim/NeedleSteering3D-v0, both lateral axes: 2-axis guide force and roll rate)
is timed on both engines, warm, zero and random actions, with the planar model env beside it
(``python benchmarks/bench_envs.py 3d`` runs only that part).
"""

import statistics
import sys
import time

import gymnasium
import numpy as np
from timing import median_seconds

import needlesim.envs  # noqa: F401
from needlesim.controllers import DEFAULT_ENV, make_controller

ENV_ID = "needlesim/NeedleSteering-v0"
ENV_3D_ID = "needlesim/NeedleSteering3D-v0"
TARGET_STEPS_S = 3000.0


def episode(env, action_for):
    env.reset(seed=0)
    done, steps = False, 0
    while not done:
        _, _, done, _, _ = env.step(action_for())
        steps += 1
    return steps


def first_episode_seconds(action_for):
    """Wall time [s] of the first episode of a new model-engine env (its making and the bench's build
    at the first reset not timed)."""
    env = gymnasium.make(ENV_ID, engine="model").unwrapped
    env.reset(seed=0)
    return median_seconds(lambda: episode(env, action_for), 1)


def randomized_seconds(action_for, episodes):
    """Median wall times [s] of the steps of a model-engine episode with randomized tissue (a new
    bench each, which assembles every step) and of its reset (the bench's build), over
    ``episodes`` seeds."""
    env = gymnasium.make(ENV_ID, engine="model", randomize=True).unwrapped
    steps, resets = [], []
    for seed in range(episodes):
        start = time.perf_counter()
        env.reset(seed=seed)
        middle = time.perf_counter()
        done = False
        while not done:
            _, _, done, _, _ = env.step(action_for())
        resets.append(middle - start)
        steps.append(time.perf_counter() - middle)
    return statistics.median(steps), statistics.median(resets)


def vector_steps_per_s(num_envs, mode, engine, steps):
    envs = gymnasium.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode=mode, engine=engine)
    envs.reset(seed=0)
    zero = np.zeros((num_envs, 2), np.float32)
    seconds = median_seconds(lambda: [envs.step(zero) for _ in range(steps)], 3)
    envs.close()
    return num_envs * steps / seconds


def controller_episode(name):
    env = gymnasium.make(DEFAULT_ENV[name], engine="model", randomize=True).unwrapped
    controller = make_controller(name)

    def run():
        obs, info = env.reset(seed=0)
        controller.reset(obs, info)
        done = False
        while not done:
            obs, _, done, _, _ = env.step(controller.act(obs))
    run()  # warm caches (plans, responses)
    return median_seconds(run, 5)


def sim_figures():
    env = gymnasium.make(ENV_ID, engine="sim").unwrapped
    zero = np.zeros(2, np.float32)
    times = []

    def run():
        steps = episode(env, lambda: zero)
        times.append(env._backend.time_s)
        return steps
    steps = run()
    seconds = median_seconds(run, 3)
    rtf = times[-1] / seconds
    print(f"sim env (40 segments), zero actions: {steps} steps per episode, {seconds:.2f} s median per "
          f"episode, {steps / seconds:.0f} steps/s, {rtf:.1f}x real time (target >= 20x; "
          f"{rtf / 20:.2f}x)")
    print(f"sim env reset, testbed reused: {median_seconds(lambda: env.reset(seed=0), 10) * 1e3:.1f} ms median")
    randomized = gymnasium.make(ENV_ID, engine="sim", randomize=True).unwrapped
    seeds = iter(range(10**6))
    print(f"sim env reset, randomized (testbed rebuilt): "
          f"{median_seconds(lambda: randomized.reset(seed=next(seeds)), 10) * 1e3:.1f} ms median")
    for num_envs, mode in ((1, "sync"), (2, "async")):
        print(f"sim gymnasium.vector, {num_envs} worker(s) ({mode}): "
              f"{vector_steps_per_s(num_envs, mode, 'sim', 100):.0f} env steps/s in total")


def figures_3d():
    """The 3D env on both engines (warm: its second and later episodes), zero and random actions,
    the planar model env's zero-action figure beside it (the same moment, the same host)."""
    planar = gymnasium.make(ENV_ID, engine="model").unwrapped
    zero2 = np.zeros(2, np.float32)
    steps = episode(planar, lambda: zero2)
    print(f"planar model env, zero actions: {steps / median_seconds(lambda: episode(planar, lambda: zero2), 15):.0f} steps/s")
    for engine, repeats in (("model", 15), ("sim", 3)):
        env = gymnasium.make(ENV_3D_ID, engine=engine).unwrapped
        zero = np.zeros(3, np.float32)
        steps = episode(env, lambda: zero)
        seconds = median_seconds(lambda: episode(env, lambda: zero), repeats)
        simulated = env._backend.time_s
        env.action_space.seed(0)
        random_seconds = median_seconds(lambda: episode(env, env.action_space.sample), repeats)
        print(f"3D env ({engine}): {steps} steps per episode; zero actions {steps / seconds:.0f} steps/s "
              f"({simulated / seconds:.1f}x real time), random actions {steps / random_seconds:.0f} steps/s")


def model_figures():
    """The planar model env, zero actions: warm, a new env's first episode, randomized tissue;
    returns the warm env and its steps per episode."""
    env = gymnasium.make(ENV_ID, engine="model").unwrapped
    zero = np.zeros(2, np.float32)
    steps = episode(env, lambda: zero)
    seconds = median_seconds(lambda: episode(env, lambda: zero), 15)
    rate = steps / seconds
    print(f"env, zero actions: {steps} steps per episode, {seconds * 1e3:.1f} ms median per episode, "
          f"{rate:.0f} steps/s (target >= {TARGET_STEPS_S:.0f}; {rate / TARGET_STEPS_S:.2f}x)")
    first = statistics.median(first_episode_seconds(lambda: zero) for _ in range(5))
    print(f"env, zero actions, a new env's first episode (assembles every step): {steps / first:.0f} steps/s")
    randomized, reset = randomized_seconds(lambda: zero, 5)
    print(f"env, zero actions, randomized tissue (a new bench each episode, assembles every step): "
          f"{steps / randomized:.0f} steps/s, {steps / (randomized + reset):.0f} with its reset "
          f"({reset * 1e3:.1f} ms median)")
    return env, steps


def main():
    if sys.argv[1:] == ["3d"]:
        figures_3d()
        return
    if sys.argv[1:] == ["model"]:
        model_figures()
        return
    figures_3d()
    sim_figures()
    env, steps = model_figures()
    env.action_space.seed(0)
    seconds = median_seconds(lambda: episode(env, env.action_space.sample), 15)
    print(f"env, random actions: {steps / seconds:.0f} steps/s")
    print(f"env reset: {median_seconds(lambda: env.reset(seed=0), 50) * 1e6:.0f} us median")
    for num_envs, mode in ((1, "sync"), (2, "async")):
        print(f"gymnasium.vector, {num_envs} worker(s) ({mode}): "
              f"{vector_steps_per_s(num_envs, mode, 'model', 540):.0f} env steps/s in total")
    for name in ("none", "bangbang", "planned", "mpc"):
        seconds = controller_episode(name)
        print(f"controller {name:<9} one episode (warm): {seconds * 1e3:.0f} ms median, "
              f"{seconds / steps * 1e3:.2f} ms per step")


if __name__ == "__main__":
    main()
