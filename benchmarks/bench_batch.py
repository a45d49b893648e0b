"""Batched stepping alone: substeps/s of a batch, serial and threaded, every explicit integrator.

Run: ``python benchmarks/bench_batch.py [--num-envs 1024] [--repeats 7]`` (about a minute).

The batch rows of ``bench_core.py`` with less around them, for comparing two checkouts side by
side (``bench_commits.py BASELINE --script bench_batch.py``; copy this file into the baseline's
``benchmarks/`` if it has none: it needs only ``bench_core.chain_model``, ``initial_state``,
``H`` and ``ParticleSystem``, which every checkout since the lanes have). For each integrator a
``ParticleSystem`` of ``--num-envs`` copies of bench_core's 10-particle chain, with bench_core's
random initial states and substep ``H``, is reset to those states before every timed run; a run
is ``--calls`` calls of ``step(H, --per-call)``; the best of ``--repeats`` runs is reported, in
system-substeps per second, serial (``parallel=False``) and threaded (``parallel=True``), the
two timed alternately so that a slow spell touches both.
"""

from __future__ import annotations

import argparse
import time

from _common import fmt_rate, load_average, machine_header, print_table
from bench_core import H, chain_model, initial_state

from particle_gym.physics import ParticleSystem

EXPLICIT = ("euler", "semi_implicit_euler", "midpoint", "rk4", "verlet")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-envs", type=int, default=1024)
    ap.add_argument("--per-call", type=int, default=50, help="substeps per step call")
    ap.add_argument("--calls", type=int, default=3, help="step calls per timed run")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()

    print("# bench_batch: substeps/s of a batch, serial and threaded")
    print(machine_header())
    print("command: python benchmarks/bench_batch.py "
          f"--num-envs {args.num_envs} --per-call {args.per_call} --calls {args.calls} "
          f"--repeats {args.repeats}")
    model = chain_model(10)
    x0, v0, ctrl = initial_state(model, args.num_envs)
    rows = []
    for name in EXPLICIT:
        systems = {mode: ParticleSystem(model, args.num_envs, name, parallel=mode == "threaded")
                   for mode in ("serial", "threaded")}
        best = dict.fromkeys(systems, 0.0)
        for system in systems.values():
            system.step(H, args.per_call)  # compile or load
        for _ in range(args.repeats):
            for mode, system in systems.items():
                system.x[:], system.v[:], system.control[:], system.t[:] = x0, v0, ctrl, 0.0
                start = time.perf_counter()
                for _ in range(args.calls):
                    system.step(H, args.per_call)
                seconds = time.perf_counter() - start
                rate = args.num_envs * args.per_call * args.calls / seconds
                best[mode] = max(best[mode], rate)
        rows.append([name, fmt_rate(best["serial"]), fmt_rate(best["threaded"]),
                     f"{best['threaded'] / best['serial']:.2f}"])
    print()
    print_table(["integrator", "serial", "threaded", "threaded/serial"], rows)
    print("\nsystem-substeps per second, best of", args.repeats, "runs")
    print("load average at end:", load_average())


if __name__ == "__main__":
    main()
