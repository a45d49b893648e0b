"""Fill the compile cache ahead of time: ``python -m particle_gym.compile``.

The physics kernels are compiled on first use for each combination of integrator, spatial
dimension ``dim`` and lane width (1 for a single env or a small batch, ``LANE_WIDTH`` for a
batch of at least half a block), and cached on disk (``physics.jit``). A fresh install, a new
Docker image, a CI runner or a new cluster node therefore pays the compile at its first step.
This command pays it ahead, for example in a Dockerfile (``RUN python -m particle_gym.compile``)
or a cluster start-up script, by building, resetting and stepping one env of every combination
asked for. It needs the cache directory to be the one the later runs use: run it as the same
user, with the same ``NUMBA_CACHE_DIR`` if one is set. A cache is valid only for the same
package version, numba, Python and CPU.

Examples::

    python -m particle_gym.compile                        # every registered env, its defaults
    python -m particle_gym.compile --envs particle_gym/ChainReach-v0 \\
        --integrators rk4 implicit_euler --dims 2 3 --num-envs 1 256

The combinations are compiled ``--jobs`` at a time (default: one per core this process may run
on, at most 8), each in a worker process of its own: numba compiles in one thread, and the
cache takes several processes writing at once. Progress goes to stderr, one line per
combination as it finishes; the exit status is 1 if any failed.
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed

import gymnasium as gym

import particle_gym
from particle_gym.envs.params import EnvParams
from particle_gym.physics import jit
from particle_gym.physics.integrators import INTEGRATORS
from particle_gym.physics.lanes import lane_width
from particle_gym.physics.threads import available_cores

# at most this many worker processes by default: each compiling process holds a few hundred MB
# (docs/benchmarks.md, section 4), too much to start one per core on a large node unasked
MAX_DEFAULT_JOBS = 8


def combinations(env_ids: Sequence[str], integrators: Sequence[str | None],
                 dims: Sequence[int | None], num_envs: Sequence[int]) -> list[tuple]:
    """The distinct ``(env_id, integrator, dim, num_envs)`` to warm: one per compiled lane width
    (``num_envs`` that give the same width compile the same code). None: the env's default."""
    out, seen = [], set()
    for env_id in env_ids:
        for integrator in integrators:
            width_of = integrator or EnvParams().integrator  # the envs' default
            for dim in dims:
                for n in num_envs:
                    key = (env_id, integrator, dim, lane_width(n, width_of))
                    if key not in seen:
                        seen.add(key)
                        out.append((env_id, integrator, dim, n))
    return out


def warm(env_id: str, integrator: str | None, dim: int | None, num_envs: int) -> None:
    """Build, reset and step one env (``num_envs`` 1: ``gym.make``, else the native vector env)."""
    kwargs = {k: v for k, v in (("integrator", integrator), ("dim", dim)) if v is not None}
    if num_envs == 1:
        env = gym.make(env_id, **kwargs)
    else:
        env = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                           **kwargs)
    env.reset(seed=0)
    env.action_space.seed(0)
    env.step(env.action_space.sample())
    env.close()


def _warm_and_time(combination: tuple) -> str:
    """:func:`warm` one ``(env_id, integrator, dim, num_envs)``; its time, or why it failed."""
    t0 = time.perf_counter()
    try:
        warm(*combination)
    except Exception as exc:  # noqa: BLE001 - reported, the others still run
        return f"FAILED: {type(exc).__name__}: {exc}"
    return f"{time.perf_counter() - t0:.1f} s"


def _bar(done: int, total: int, width: int = 24) -> str:
    filled = round(width * done / total)
    return "[" + "#" * filled + "." * (width - filled) + f"] {done}/{total}"


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m particle_gym.compile",
                                 description="Compile and cache the physics kernels ahead of use.")
    ap.add_argument("--envs", nargs="+", default=sorted(particle_gym.ENVS), metavar="ID",
                    choices=sorted(particle_gym.ENVS), help="env ids (default: all registered)")
    ap.add_argument("--integrators", nargs="+", default=[None], choices=sorted(INTEGRATORS),
                    metavar="NAME", help=f"integrators, of {', '.join(INTEGRATORS)} "
                    "(default: each env's own)")
    ap.add_argument("--dims", nargs="+", type=int, default=[None], choices=(2, 3),
                    help="spatial dimensions (default: each env's own)")
    ap.add_argument("--num-envs", nargs="+", type=_positive, default=[1, 256], metavar="N",
                    help="batch sizes: 1 is gym.make, more is gym.make_vec (default: 1 256)")
    ap.add_argument("--jobs", type=_positive, default=min(available_cores(), MAX_DEFAULT_JOBS),
                    metavar="N", help="combinations compiled at once, each in a process of its "
                    f"own (default: one per core, at most {MAX_DEFAULT_JOBS}; here %(default)s; "
                    "1: in this process)")
    args = ap.parse_args(argv)

    jit.suppress_compile_notice()  # the notice would tell the user to run this command
    todo = combinations(args.envs, args.integrators, args.dims, args.num_envs)
    where = jit.CACHE_DIR if jit.CACHE_DIR is not None else "memory only (nothing is kept)"
    # without a cache directory each process would compile into its own memory, for nothing
    jobs = 1 if jit.CACHE_DIR is None else min(args.jobs, len(todo))
    print(f"particle_gym {particle_gym.__version__}: compiling {len(todo)} combinations "
          f"into {where}" + (f" in {jobs} worker processes" if jobs > 1 else ""),
          file=sys.stderr)
    failed = 0
    start = time.perf_counter()
    for done, (combination, status) in enumerate(_run(todo, jobs), start=1):
        env_id, integrator, dim, n = combination
        what = (f"{env_id} integrator={integrator or 'default'} dim={dim or 'default'} "
                f"num_envs={n}")
        failed += status.startswith("FAILED")
        print(f"{_bar(done, len(todo))} {what}: {status}", file=sys.stderr, flush=True)
    print(f"done in {time.perf_counter() - start:.1f} s"
          f"{f', {failed} failed' if failed else ''}", file=sys.stderr)
    return 1 if failed else 0


def _run(todo: list[tuple], jobs: int):
    """(combination, status) for every combination of ``todo``, as each finishes: in this
    process for ``jobs`` = 1, else in ``jobs`` worker processes (started with ``spawn``: a
    fresh interpreter, whatever this process imported or started)."""
    if jobs == 1:
        for combination in todo:
            yield combination, _warm_and_time(combination)
        return
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(jobs, mp_context=context,
                             initializer=jit.suppress_compile_notice) as pool:
        futures = {pool.submit(_warm_and_time, c): c for c in todo}
        for future in as_completed(futures):
            try:
                status = future.result()
            except Exception as exc:  # noqa: BLE001 - a worker that died: reported too
                status = f"FAILED: {type(exc).__name__}: {exc}"
            yield futures[future], status


if __name__ == "__main__":
    sys.exit(main())
