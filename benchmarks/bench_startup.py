"""Start-up time: import + first gym.make + reset + step, with a cold and a warm numba cache.

Run: ``python benchmarks/bench_startup.py`` (about 2-3 minutes; ``--quick``: one repetition).

Each measurement is a fresh Python subprocess that times, with ``time.perf_counter``:
``import gymnasium, particle_gym`` -> ``gym.make(env_id)`` (or ``gym.make_vec(env_id, num_envs)``)
-> ``reset(seed=0)`` -> one ``step``. The subprocess's ``NUMBA_CACHE_DIR`` points at a temporary
directory: **cold** = a new, empty directory (every kernel is compiled, then written to it),
**warm** = a second run with the same directory (every kernel is loaded from it). Each repetition
uses its own fresh directory, cold run first, then the warm run. Python's own bytecode caches and
the OS file cache are warm in both (the package was imported before), so "cold" is cold for numba
only. ``to first step`` is the wall time from the parent starting the subprocess to the end of its
first step (interpreter start included; ``time.time`` on both sides); ``total`` is the
subprocess's whole wall time seen by the parent, which adds the interpreter's shutdown (with
numba imported, mostly its final garbage collection).

``--processes N`` (default 4) adds a scenario of N such processes started at once with one empty
cache, as a vector env's worker processes or a cluster's jobs start: its row is the process that
was ready last, the same in every column (and warm is N processes at once on the cache they wrote).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

from _common import load_average, machine_header, print_table

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import gymnasium as gym
t_gym = time.perf_counter()
import particle_gym  # noqa: F401
t1 = time.perf_counter()
env_id, num_envs = sys.argv[1], int(sys.argv[2])
env = gym.make(env_id) if num_envs == 0 else gym.make_vec(env_id, num_envs=num_envs)
t2 = time.perf_counter()
env.reset(seed=0)
t3 = time.perf_counter()
env.action_space.seed(0)
env.step(env.action_space.sample())
t4 = time.perf_counter()
wall_after_step = time.time()
print(json.dumps({"wall after step": wall_after_step, "import gymnasium": t_gym - t0,
                  "import particle_gym": t1 - t_gym, "make": t2 - t1, "reset": t3 - t2,
                  "step": t4 - t3, "in-process": t4 - t0}))
"""

PHASES = ["import gymnasium", "import particle_gym", "make", "reset", "step", "in-process",
          "to first step", "total"]


def run_child(cache_dir: str, env_id: str, num_envs: int) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    env.pop("NUMBA_DISABLE_JIT", None)
    wall_start, start = time.time(), time.perf_counter()
    out = subprocess.run([sys.executable, "-c", CHILD, env_id, str(num_envs)], env=env,
                         capture_output=True, text=True, check=True)
    total = time.perf_counter() - start
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["to first step"] = result.pop("wall after step") - wall_start
    result["total"] = total
    return result


def run_children(cache_dir: str, env_id: str, num_envs: int, processes: int) -> dict:
    """``processes`` children started at once on one cache; the result of the last one ready."""
    with ThreadPoolExecutor(processes) as pool:
        results = list(pool.map(lambda _: run_child(cache_dir, env_id, num_envs),
                                range(processes)))
    return max(results, key=lambda r: r["to first step"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one repetition, single env only")
    ap.add_argument("--env-id", default="particle_gym/ChainReach-v0")
    ap.add_argument("--repeats", type=int, default=3, help="cold/warm pairs per scenario")
    ap.add_argument("--vector", type=int, default=256,
                    help="num_envs of the gym.make_vec scenario (0: skip it)")
    ap.add_argument("--processes", type=int, default=4,
                    help="processes of the gym.make scenario of processes started at once "
                         "(0: skip it)")
    args = ap.parse_args(argv)
    if args.quick:
        args.repeats, args.vector, args.processes = 1, 0, 0

    print("# bench_startup: import + first make + reset + step")
    print(machine_header(("numpy", "numba", "gymnasium")))
    print(f"command: python benchmarks/bench_startup.py "
          f"{' '.join(sys.argv[1:] if argv is None else argv)}")
    print(f"protocol: {args.repeats} repetitions; each a fresh NUMBA_CACHE_DIR, cold run then warm "
          "run; median (min-max) in seconds")
    print()
    scenarios = [("gym.make", 0, 1)]
    if args.vector:
        scenarios.append((f"gym.make_vec({args.vector})", args.vector, 1))
    if args.processes:
        scenarios.append((f"{args.processes} x gym.make at once", 0, args.processes))
    rows = []
    for label, num_envs, processes in scenarios:
        runs = {"cold": [], "warm": []}
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory(prefix="numba-cache-") as cache:
                runs["cold"].append(run_children(cache, args.env_id, num_envs, processes))
                runs["warm"].append(run_children(cache, args.env_id, num_envs, processes))
            print(f"  {label}: cold {runs['cold'][-1]['total']:.2f} s, warm "
                  f"{runs['warm'][-1]['to first step']:.2f} s to the first step, "
                  f"{runs['warm'][-1]['total']:.2f} s in all (load {load_average()})",
                  file=sys.stderr, flush=True)
        for cache_state in ("cold", "warm"):
            cells = []
            for phase in PHASES:
                values = [r[phase] for r in runs[cache_state]]
                med = statistics.median(values)
                cells.append(f"{med:.3f}" if len(values) == 1 else
                             f"{med:.3f} ({min(values):.3f}-{max(values):.3f})")
            rows.append([label, cache_state, *cells])
    print_table(["scenario", "numba cache", *PHASES], rows)
    print()
    def median(label, cache_state, phase):
        row = next(r for r in rows if r[0] == label and r[1] == cache_state)
        return float(row[2 + PHASES.index(phase)].split()[0])

    # the start-up targets: cold figures in-process (import to first step), warm the whole process
    # from interpreter start to the first step
    checks = [("gym.make", "cold", "in-process", 6.0)]
    if args.vector:
        checks.append((f"gym.make_vec({args.vector})", "cold", "in-process", 10.0))
    checks.append(("gym.make", "warm", "to first step", 0.75))
    for label, cache_state, phase, bar in checks:
        value = median(label, cache_state, phase)
        print(f"{cache_state} {label} + reset + step, {phase}: {value:.2f} s "
              f"(bar <= {bar} s: {'met' if value <= bar else 'NOT MET'})")
    print(f"load average at end: {load_average()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
