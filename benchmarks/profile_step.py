"""Where a step's time goes, under Linux ``perf``: the compiled functions named in the profile.

Run (Linux, ``perf`` installed; the numba cache must be empty so that the step is compiled in
this process and its functions' addresses are known)::

    NUMBA_CACHE_DIR=$(mktemp -d) perf record -D 40000 -o step.data \\
        python benchmarks/profile_step.py [--num-envs 1] [--steps 300000] [--serial] [ENV ARGS]
    perf report -i step.data --no-children --sort sym

The script builds the env (``gym.make`` for ``--num-envs 1``, else ``gym.make_vec``), takes one
step so that the step kernel is compiled, and writes ``/tmp/perf-<pid>.map``: the address, size
and name of every function in the compiled step's library, which ``perf report`` reads to name
samples in JIT code (without it they are anonymous addresses). Then it steps random actions
(pre-drawn) for ``--steps`` env steps and prints the time per step. ``-D`` (ms) makes ``perf``
start recording after the compile; set it above the compile time printed by a first run.
Extra arguments ``name=value`` are passed to the env (for example ``integrator=verlet``,
``n_particles=10``, ``substeps=10``).
"""

from __future__ import annotations

import argparse
import ast
import os
import time

import gymnasium as gym

import particle_gym  # noqa: F401  (registers the ids)
from particle_gym.envs import step as env_step
from particle_gym.physics import system as physics_system


def write_perf_map(dispatcher, path: str) -> int:
    """Write a perf map of every function defined in ``dispatcher``'s compiled libraries (a
    function's size is taken as the distance to the next one); returns how many."""
    entries = []
    for compiled in dispatcher.overloads.values():
        library = compiled.library
        for function in library._final_module.functions:  # empty when loaded from the cache
            if not function.is_declaration:
                address = library.get_pointer_to_function(function.name)
                if address:
                    entries.append((address, function.name))
    entries.sort()
    with open(path, "w") as out:
        for (address, name), (after, _) in zip(entries, entries[1:] + [(entries[-1][0] + 4096,
                                                                        "")], strict=True):
            out.write(f"{address:x} {after - address:x} {name}\n")
    return len(entries)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env-id", default="particle_gym/ChainReach-v0")
    ap.add_argument("--num-envs", type=int, default=1)
    ap.add_argument("--steps", type=int, default=300_000, help="env steps to time")
    ap.add_argument("--serial", action="store_true", help="no batch threads (vector env)")
    ap.add_argument("env_args", nargs="*", help="name=value arguments of the env")
    args = ap.parse_args(argv)
    kwargs = {}
    for item in args.env_args:
        name, _, text = item.partition("=")
        try:
            kwargs[name] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            kwargs[name] = text
    if args.serial:
        physics_system.PARALLEL_MIN_ENVS = 2**62
    start = time.perf_counter()
    if args.num_envs == 1:
        env = gym.make(args.env_id, **kwargs)
    else:
        env = gym.make_vec(args.env_id, num_envs=args.num_envs, **kwargs)
    env.reset(seed=0)
    env.action_space.seed(0)
    env.step(env.action_space.sample())
    print(f"built and compiled in {time.perf_counter() - start:.1f} s")
    path = f"/tmp/perf-{os.getpid()}.map"
    count = write_perf_map(env_step.env_step, path)
    if count == 0:
        print("the step was loaded from the numba cache: no function addresses (set "
              "NUMBA_CACHE_DIR to an empty directory)")
    else:
        print(f"perf map of {count} compiled functions: {path}")
    actions = [env.action_space.sample() for _ in range(1000)]
    rounds = max(1, args.steps // (len(actions) * args.num_envs))
    single = args.num_envs == 1
    start = time.perf_counter()
    for _ in range(rounds):
        for action in actions:
            if single:
                *_, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    env.reset()
            else:
                env.step(action)
    elapsed = time.perf_counter() - start
    print(f"{elapsed / (rounds * len(actions)) * 1e6:.2f} us per step of {args.num_envs} "
          f"env(s), {rounds * len(actions)} steps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
