"""Env steps per second: our single and vector envs vs MuJoCo Swimmer-v5 and CartPole-v1.

Run: ``python benchmarks/bench_throughput.py`` (about 1-2 minutes; ``--quick``: ~20 s).

Side by side in one run:

* ours (``--env-id``, default ``particle_gym/ChainReach-v0``) through ``gym.make`` with its default
  wrappers (TimeLimit, OrderEnforcing, PassiveEnvChecker), at the default settings and at the
  heavy setting ``n_particles=10, integrator="rk4", substeps=10``;
* ours through ``gym.make_vec`` (the native vector env) at num_envs 1, 16, 256, 1024, same two
  settings, and again with the batch threads off at the sizes where ``parallel="auto"`` turns
  them on (``--no-serial-vector`` skips these rows);
* Gymnasium's MuJoCo ``Swimmer-v5`` through ``gym.make`` and through
  ``gym.vector.SyncVectorEnv`` of ``--swimmer-vec`` (16) copies, and ``CartPole-v1`` through
  ``gym.make`` and its native ``CartPoleVectorEnv`` (``gym.make_vec``), when installed
  (``pip install -e ".[bench]"`` brings MuJoCo; without it there are no Swimmer rows and no
  target check).

Protocol: every env is built first; random actions are drawn before the timed loop (a cyclic
buffer, uniform in the action box, or 0/1 for CartPole); each env is reset once, stepped once as
a warm-up (which also compiles or loads the kernels) and calibrated to about ``--target-s``
seconds per run; then ``--repeats`` rounds time every env once each, so that a slow spell of the
shared machine touches all rows of a round rather than one (the ratios are what matter).
Episode ends are part of the loop, as in a rollout: a single env is reset by the loop when it
terminates or truncates, a vector env resets its sub-envs itself (autoreset). Env steps/s of a
vector env = num_envs x vector steps/s. The figure shown is the best run; the median is beside it.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time

import gymnasium as gym
import numpy as np
from _common import fmt_rate, load_average, machine_header, measure_interleaved, print_table

import particle_gym  # noqa: F401  (registers the ids)

HEAVY = dict(n_particles=10, integrator="rk4", substeps=10)
ACTION_BUFFER_BYTES = 32 * 2**20  # cap of the pre-drawn action buffer


def action_buffer(space: gym.Space, batch: int | None, rng: np.random.Generator) -> np.ndarray:
    """Pre-drawn actions: (k, [batch,] action shape), k <= 1000, within ACTION_BUFFER_BYTES."""
    shape = () if batch is None else (batch,)
    if isinstance(space, gym.spaces.Discrete):
        per = int(np.prod(shape or (1,))) * 8
        k = int(max(8, min(1000, ACTION_BUFFER_BYTES // per)))
        return rng.integers(space.start, space.start + space.n, size=(k, *shape))
    per = int(np.prod(shape or (1,))) * int(np.prod(space.shape)) * 4
    k = int(max(8, min(1000, ACTION_BUFFER_BYTES // per)))
    return rng.uniform(space.low, space.high, size=(k, *shape, *space.shape)).astype(space.dtype)


def single_runner(env: gym.Env, actions: np.ndarray):
    """run(k): k env steps, resetting on episode end; returns seconds."""
    n_buf = len(actions)
    counter = [0]

    def run(k: int) -> float:
        i = counter[0]
        step, reset = env.step, env.reset
        start = time.perf_counter()
        for _ in range(k):
            _, _, terminated, truncated, _ = step(actions[i % n_buf])
            if terminated or truncated:
                reset()
            i += 1
        elapsed = time.perf_counter() - start
        counter[0] = i
        return elapsed

    return run


def vector_runner(envs: gym.vector.VectorEnv, actions: np.ndarray):
    """run(k): k vector steps (each num_envs env steps; autoreset inside); returns seconds."""
    n_buf = len(actions)
    counter = [0]

    def run(k: int) -> float:
        i = counter[0]
        step = envs.step
        start = time.perf_counter()
        for _ in range(k):
            step(actions[i % n_buf])
            i += 1
        elapsed = time.perf_counter() - start
        counter[0] = i
        return elapsed

    return run


def single_case(make, rng):
    """(env, run) for a single env: reset, actions drawn, runner built."""
    env = make()
    env.reset(seed=0)
    return env, single_runner(env, action_buffer(env.action_space, None, rng))


def vector_case(make, num_envs, rng):
    """(env, run) for a vector env of ``num_envs``."""
    envs = make()
    envs.reset(seed=0)
    return envs, vector_runner(envs, action_buffer(envs.single_action_space, num_envs, rng))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="0.1 s x 3 repeats, num_envs 1 and 1024 only: a smoke test, noisy")
    ap.add_argument("--env-id", default="particle_gym/ChainReach-v0")
    ap.add_argument("--target-s", type=float, default=0.4, help="seconds per timed run")
    ap.add_argument("--repeats", type=int, default=7, help="timed runs per figure; best is shown")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 16, 256, 1024],
                    help="num_envs of our vector env")
    ap.add_argument("--swimmer-vec", type=int, default=16,
                    help="copies of Swimmer-v5 in SyncVectorEnv")
    ap.add_argument("--cartpole-vec", type=int, nargs="+", default=[16, 1024],
                    help="num_envs of CartPole's native vector env")
    ap.add_argument("--serial-vector", action=argparse.BooleanOptionalAction, default=True,
                    help="also time our vector env at num_envs >= PARALLEL_MIN_ENVS with the batch "
                         "threads off, to see what parallel=auto gains or loses (default: on)")
    args = ap.parse_args(argv)
    if args.quick:
        args.target_s, args.repeats, args.sizes = 0.1, 3, [1, 1024]
        args.cartpole_vec = [1024]

    import numba

    print("# bench_throughput: env steps per second")
    print(machine_header(("numpy", "numba", "gymnasium", "mujoco")))
    print(f"numba threads: {numba.get_num_threads()}")
    print(f"command: python benchmarks/bench_throughput.py "
          f"{' '.join(sys.argv[1:] if argv is None else argv)}")
    print(f"protocol: best of {args.repeats} runs of ~{args.target_s} s (median beside it)")
    print()
    rng = np.random.default_rng(0)
    cases = []  # [label, setting, api, num_envs, env, run]

    def add(label, setting, api, num_envs, case):
        cases.append([label, setting, api, num_envs, *case])

    have_mujoco = importlib.util.find_spec("mujoco") is not None
    if have_mujoco:
        add("Swimmer-v5", "-", "gym.make", 1, single_case(lambda: gym.make("Swimmer-v5"), rng))
    env_id = args.env_id
    short = env_id.split("/")[-1]
    for setting, kwargs in (("default", {}), ("heavy", HEAVY)):
        add(short, setting, "gym.make", 1,
            single_case(lambda kw=kwargs: gym.make(env_id, **kw), rng))
    for setting, kwargs in (("default", {}), ("heavy", HEAVY)):
        for n in args.sizes:
            add(short, setting, "gym.make_vec (native)", n,
                vector_case(lambda kw=kwargs, n=n: gym.make_vec(env_id, num_envs=n, **kw), n, rng))
    if args.serial_vector:
        # the same vector env with the batch threads off: PARALLEL_MIN_ENVS, which the batch reads
        # when it is built, raised in this process only (a measurement aid, not an API)
        import particle_gym.physics.system as batch_module

        saved = batch_module.PARALLEL_MIN_ENVS
        batch_module.PARALLEL_MIN_ENVS = 1 << 62
        try:
            for setting, kwargs in (("default", {}), ("heavy", HEAVY)):
                for n in [n for n in args.sizes if n >= saved]:
                    envs, run = vector_case(
                        lambda kw=kwargs, n=n: gym.make_vec(env_id, num_envs=n, **kw), n, rng)
                    if getattr(envs.unwrapped.batch, "parallel", True):
                        raise RuntimeError("--serial-vector could not switch the threads off")
                    add(short, setting, "gym.make_vec, serial", n, (envs, run))
        finally:
            batch_module.PARALLEL_MIN_ENVS = saved
    if have_mujoco:
        m = args.swimmer_vec
        add("Swimmer-v5", "-", "SyncVectorEnv", m, vector_case(
            lambda: gym.vector.SyncVectorEnv([lambda: gym.make("Swimmer-v5")] * m), m, rng))
    add("CartPole-v1", "-", "gym.make", 1, single_case(lambda: gym.make("CartPole-v1"), rng))
    for n in args.cartpole_vec:
        add("CartPole-v1", "-", "gym.make_vec (native)", n, vector_case(
            lambda n=n: gym.make_vec("CartPole-v1", num_envs=n,
                                     vectorization_mode="vector_entry_point"), n, rng))

    print(f"  {len(cases)} cases built, timing in {args.repeats} interleaved rounds "
          f"(load {load_average()})", file=sys.stderr, flush=True)
    rates = measure_interleaved([c[5] for c in cases], args.target_s, args.repeats)
    rows = []  # [label, setting, api, num_envs, best, median, per CPU-second] in env steps
    for (label, setting, api, n, env, _), r in zip(cases, rates, strict=True):
        rows.append([label, setting, api, n, r.best * n, r.median * n, r.cpu_best * n])
        env.close()

    swimmer = next((r[4] for r in rows if r[0] == "Swimmer-v5" and r[3] == 1), None)
    swimmer_cpu = next((r[6] for r in rows if r[0] == "Swimmer-v5" and r[3] == 1), None)
    header = ["env", "setting", "API", "num_envs", "env-steps/s (best)", "(median)",
              "per CPU-s"]
    if swimmer:
        header += ["vs Swimmer-v5 single", "(per CPU-s)"]
    table = []
    for label, setting, api, n, best, median, cpu in rows:
        row = [label, setting, api, str(n), fmt_rate(best), f"({fmt_rate(median)})",
               fmt_rate(cpu)]
        if swimmer:
            row += [f"{best / swimmer:.2f}x", f"({cpu / swimmer_cpu:.2f}x)"]
        table.append(row)
    print_table(header, table)
    print()
    print(f"default = the registered defaults; heavy = {HEAVY}")
    print("per CPU-s: env steps per second of this process's CPU time (all threads), best run; "
          "less sensitive than wall time to other processes on the machine, and for threaded "
          "rows lower than the wall-clock rate by the parallel speed-up")
    print(f"load average at end: {load_average()}")
    if swimmer:
        ours1 = next(r[4] for r in rows if r[0] == short and r[1] == "default" and r[3] == 1
                     and r[2] == "gym.make")
        print(f"Target: single env (default) >= 5x Swimmer-v5 single: {ours1 / swimmer:.2f}x -> "
              f"{'MET' if ours1 >= 5 * swimmer else 'NOT MET'}")
        big = [r for r in rows if r[0] == short and r[1] == "heavy" and r[3] == 1024]
        if big:
            ratio = big[0][4] / swimmer
            print(f"Target: vector env at 1024, heavy >= 20x Swimmer-v5 single: {ratio:.1f}x -> "
                  f"{'MET' if ratio >= 20 else 'NOT MET'}")
    else:
        print("mujoco is not installed: no Swimmer-v5 rows, no target check")
    return 0


if __name__ == "__main__":
    sys.exit(main())
