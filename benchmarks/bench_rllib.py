"""RLlib sampling rate per env runner: RLlib's default SyncVectorEnv vs the native vector env.

Run: ``python benchmarks/bench_rllib.py`` (needs ``pip install "particle-gym[rllib]"``; about
2 minutes; ``--quick``: ~1 minute).

What is timed is what a PPO env runner does between two weight updates: ``runner.sample()``, i.e.
the RLModule's exploration forward pass (torch, one call per vector step), RLlib's connectors and
episode bookkeeping, and the env steps. The cases (``particle_gym:particle_gym/ChainReach-v0``,
default env arguments, PPO's default 256x256 model):

* ``sync``: ``gym_env_vectorize_mode="sync"`` (RLlib's default): a ``SyncVectorEnv`` looping over
  ``num_envs_per_env_runner`` single envs;
* ``native``: ``gym_env_vectorize_mode="vector_entry_point"``: one native vector env, stepped in
  one compiled call; above 64 envs (two 64-lane blocks or more, where ``parallel="auto"`` turns
  numba's threads on) once with ``"auto"`` and once with ``parallel=False``
  (``particle_gym.rllib.EnvCreator``'s default in a 1-CPU runner).

Protocol: a local Ray instance on 127.0.0.1; one PPO algorithm per case, each with one remote env
runner of 1 CPU (``num_cpus_per_env_runner=1``, RLlib's default) and all built before timing.
The numba cache is warmed in the driver first. In each runner: one warm-up ``sample()``, then a
run samples repeatedly (``num_timesteps`` = 20 vector steps per call) until ``--target-s``
seconds have passed; its rate is env steps (timesteps in the returned episodes) per second, timed
inside the runner. ``--repeats`` rounds time every case once each, so that a slow spell of the
shared machine touches all cases of a round; the figure is the best run, the median beside it.
Then, for comparison, the runner's env alone: ``runner.env.step`` (the env as RLlib wraps it) with
a fixed random action, ``--repeats`` rounds of ``--target-s``/4 seconds, best run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

from _common import fmt_rate, load_average, machine_header, print_table

ENV = "particle_gym:particle_gym/ChainReach-v0"


def timed_sample(runner, target_s: float):
    """(env steps, seconds) of sampling for at least ``target_s`` seconds, inside ``runner``."""
    chunk = 20 * runner.num_envs
    steps, start = 0, time.perf_counter()
    while True:
        steps += sum(len(e) for e in runner.sample(num_timesteps=chunk, explore=True))
        elapsed = time.perf_counter() - start
        if elapsed >= target_s:
            return steps, elapsed


def timed_env_steps(runner, target_s: float):
    """(env steps, seconds) of ``runner.env.step`` alone (the env as RLlib wraps it, in
    ``DictInfoToList``) with one fixed random action, for at least ``target_s`` seconds. Run
    after the sampling rounds: it leaves the runner's episodes out of step with its env."""
    env = runner.env
    env.reset(seed=0)
    actions = env.action_space.sample()
    steps, start = 0, time.perf_counter()
    while True:
        for _ in range(20):
            env.step(actions)
        steps += 20 * runner.num_envs
        elapsed = time.perf_counter() - start
        if elapsed >= target_s:
            return steps, elapsed


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--num-envs", type=int, nargs="+", default=[8, 64, 256],
                        help="num_envs_per_env_runner values")
    parser.add_argument("--target-s", type=float, default=2.0, help="seconds per timed run")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="--target-s 1 --repeats 3")
    args = parser.parse_args(argv)
    if args.quick:
        args.target_s, args.repeats = 1.0, 3

    # bind Ray to the loopback address; no usage reports
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import gymnasium as gym
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig

    cases = []  # (label, mode, num_envs, env_config)
    for n in args.num_envs:
        cases.append((f"sync, {n} envs", "sync", n, {}))
        if n > 64:  # two 64-lane blocks or more: parallel="auto" starts numba's threads
            cases.append((f"native, {n} envs, parallel='auto' (threads)", "vector_entry_point",
                          n, {"parallel": "auto"}))
            cases.append((f"native, {n} envs, parallel=False", "vector_entry_point", n,
                          {"parallel": False}))
        else:
            cases.append((f"native, {n} envs", "vector_entry_point", n, {}))

    print(machine_header(("numpy", "numba", "gymnasium", "ray", "torch")))
    print(f"target {args.target_s} s per run, {args.repeats} rounds; command: python "
          f"benchmarks/bench_rllib.py {' '.join(argv if argv is not None else sys.argv[1:])}")
    # warm the numba cache for every variant the runners will load
    for _, _, n, env_config in cases:
        warm = gym.make_vec(ENV, num_envs=n, vectorization_mode="vector_entry_point", **env_config)
        warm.reset(seed=0)
        warm.step(warm.action_space.sample())
    single = gym.make(ENV)
    single.reset(seed=0)
    single.step(single.action_space.sample())

    ray.init(num_cpus=len(cases), include_dashboard=False, log_to_driver=False)
    algos = []
    for _, mode, n, env_config in cases:
        config = (PPOConfig().environment(ENV, env_config=env_config)
                  .env_runners(num_env_runners=1, num_envs_per_env_runner=n,
                               gym_env_vectorize_mode=mode))
        algos.append(config.build_algo())
    for algo in algos:  # warm-up: compiles torch's paths, loads the kernels
        algo.env_runner_group.foreach_env_runner(lambda r: timed_sample(r, 0.2),
                                                 local_env_runner=False)
    rates: list[list[float]] = [[] for _ in cases]
    for _ in range(args.repeats):
        for i, algo in enumerate(algos):
            [(steps, seconds)] = algo.env_runner_group.foreach_env_runner(
                lambda r: timed_sample(r, args.target_s), local_env_runner=False)
            rates[i].append(steps / seconds)
    step_rates: list[list[float]] = [[] for _ in cases]
    for _ in range(args.repeats):
        for i, algo in enumerate(algos):
            [(steps, seconds)] = algo.env_runner_group.foreach_env_runner(
                lambda r: timed_env_steps(r, args.target_s / 4), local_env_runner=False)
            step_rates[i].append(steps / seconds)
    print(f"load average at end: {load_average()}")
    rows = []
    base, base_step = {}, {}
    for (label, mode, n, _), r, e in zip(cases, rates, step_rates, strict=True):
        if mode == "sync":
            base[n], base_step[n] = max(r), max(e)
        rows.append([label, fmt_rate(max(r)), fmt_rate(statistics.median(r)),
                     f"{max(r) / base[n]:.2f}x", fmt_rate(max(e)), f"{max(e) / base_step[n]:.2f}x"])
    print_table(["runner env (1 CPU)", "sample() env steps/s, best", "median", "vs sync",
                 "env.step alone, best", "vs sync"], rows)
    for algo in algos:
        algo.stop()
    ray.shutdown()


if __name__ == "__main__":
    main()
