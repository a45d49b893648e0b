"""Batch threads under load: serial vs threaded vs an online chooser (``AutoThreads``).

Run: ``python benchmarks/bench_threads.py`` (about 1 minute; ``--quick``: about 20 s).

The vector env ``--env-id`` (default ``particle_gym/ChainReach-v0``) at the heavy setting
(``n_particles=10, integrator="rk4", substeps=10``) and ``--num-envs`` (1024), under these
conditions, each timed side by side:

* ``quiet``: nothing else started by this script (other users of the machine are not stopped:
  see the load average printed with every row);
* ``hog``: one busy process (``python -c "while True: pass"``) holds a core;
* ``torch1`` / ``torch2``: another thread of this process runs a loop of 512 x 512 float32
  ``torch.mm`` (which releases the GIL) with torch limited to 1 or 2 threads.

Three ways to step, columns of the same table, timed in rounds: each round runs serial,
threaded and auto back to back for about ``--target-s`` seconds each (iteration counts
calibrated once per condition; the order rotates from round to round), ``--repeats`` rounds
per condition:

* ``serial``: ``gym.make_vec(..., parallel=False)``;
* ``threaded``: ``parallel=True`` (a Python thread per core, each stepping its share of the
  blocks of 64 envs in the same compiled, GIL-releasing function);
* ``auto``: ``parallel="auto"``, the default: the env times its serial and threaded paths while
  running (:class:`particle_gym.autothreads.AutoThreads`) and keeps the faster. One env lives
  through all conditions, as it would through changes of load.

Reported per condition: env-steps/s (best round, median beside it), the chooser's share of
threaded calls, its switches and the time its re-probes lost, and the median over the rounds of
``auto / max(serial, threaded)`` within the round (target >= 0.9): on a shared machine the load
changes from second to second, and a ratio inside one round is steadier than a ratio of bests.
The three run in one worker process, started for the run.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import threading
import time

from _common import calibrate, fmt_rate, load_average, machine_header, print_table, time_once

HEAVY = dict(n_particles=10, integrator="rk4", substeps=10)
CONDITIONS = ("quiet", "hog", "torch1", "torch2")
TARGET = 0.9


# --- worker: one threading layer, all conditions -------------------------------------------


class Load:
    """Context manager that creates a condition's competing load and removes it."""

    def __init__(self, condition: str):
        self.condition = condition
        self._hog = self._thread = None
        self._stop = threading.Event()

    def __enter__(self):
        if self.condition == "hog":
            self._hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            time.sleep(0.5)  # let it start spinning
        elif self.condition.startswith("torch"):
            import torch

            torch.set_num_threads(int(self.condition[-1]))
            a = torch.rand(512, 512)
            b = torch.rand(512, 512)

            def loop():
                while not self._stop.is_set():
                    torch.mm(a, b)

            self._thread = threading.Thread(target=loop, daemon=True)
            self._thread.start()
            time.sleep(0.5)
        return self

    def __exit__(self, *exc):
        if self._hog is not None:
            self._hog.kill()
            self._hog.wait()
        if self._thread is not None:
            self._stop.set()
            self._thread.join()


def worker(args) -> None:
    """Time the three ways under each condition; print one JSON line per condition."""
    import gymnasium as gym
    import numpy as np

    import particle_gym  # noqa: F401
    from particle_gym.autothreads import THREADED

    def make(parallel):
        envs = gym.make_vec(args.env_id, num_envs=args.num_envs, parallel=parallel, **HEAVY)
        envs.reset(seed=0)
        return envs

    serial, threaded, auto = make(False), make(True), make("auto")
    rng = np.random.default_rng(0)
    space = serial.single_action_space
    actions = rng.uniform(space.low, space.high,
                          size=(64, args.num_envs, *space.shape)).astype(space.dtype)

    def runner(step):
        counter = [0]

        def run(k: int) -> float:
            i = counter[0]
            start = time.perf_counter()
            for _ in range(k):
                step(actions[i % len(actions)])
                i += 1
            counter[0] = i
            return time.perf_counter() - start

        return run

    runs = [runner(serial.step), runner(threaded.step), runner(auto.step)]
    for env in (serial, threaded, auto):  # bind / load the kernels
        env.step(actions[0])
    chooser = auto.unwrapped.batch.step_runner.chooser
    for condition in args.conditions:
        with Load(condition):
            load_start = load_average()
            before = chooser.stats()
            ks = [calibrate(run, args.target_s) for run in runs]
            rounds = []  # [serial, threaded, auto] env-steps/s, run back to back
            for i in range(args.repeats):
                rates = [0.0] * len(runs)
                for j in (i + m for m in range(len(runs))):  # the order rotates round by round
                    j %= len(runs)
                    rates[j] = time_once(runs[j], ks[j])[0] * args.num_envs
                rounds.append(rates)
            after = chooser.stats()
        calls = {p: after["calls"][p] - before["calls"][p] for p in after["calls"]}
        seconds = sum(after["seconds"].values()) - sum(before["seconds"].values())
        print(json.dumps({
            "condition": condition, "load": load_start,
            "rounds": rounds,
            "threaded_share": calls[THREADED] / max(1, sum(calls.values())),
            "switches": after["switches"] - before["switches"],
            "lost_fraction": (after["lost_s"] - before["lost_s"]) / max(seconds, 1e-12),
        }), flush=True)


# --- driver: one worker per layer, the tables -----------------------------------------------


def run_worker(args) -> list[dict]:
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--env-id", args.env_id,
           "--num-envs", str(args.num_envs), "--target-s", str(args.target_s),
           "--repeats", str(args.repeats), "--conditions", *args.conditions]
    print(f"  running (load {load_average()})", file=sys.stderr, flush=True)
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        print(f"  worker failed: {proc.stderr.strip().splitlines()[-1:]}", file=sys.stderr,
              flush=True)
        return []
    return [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="0.15 s x 5 rounds: a smoke test")
    ap.add_argument("--env-id", default="particle_gym/ChainReach-v0")
    ap.add_argument("--num-envs", type=int, default=1024)
    ap.add_argument("--target-s", type=float, default=0.25, help="seconds per timed run")
    ap.add_argument("--repeats", type=int, default=11, help="rounds per condition")
    ap.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=CONDITIONS)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.quick:
        args.target_s, args.repeats = 0.15, 5
    if args.worker:
        worker(args)
        return 0
    if importlib.util.find_spec("torch") is None:
        skipped = [c for c in args.conditions if c.startswith("torch")]
        args.conditions = [c for c in args.conditions if not c.startswith("torch")]
        if skipped:
            print(f"  torch is not installed: conditions {skipped} skipped", file=sys.stderr)

    print("# bench_threads: batch threads under load (serial / threaded / auto)")
    print(machine_header(("numpy", "numba", "gymnasium", "torch")))
    print(f"command: python benchmarks/bench_threads.py "
          f"{' '.join(sys.argv[1:] if argv is None else argv)}")
    print(f"env: {args.env_id}, num_envs {args.num_envs}, {HEAVY}; protocol: {args.repeats} "
          f"rounds of serial, threaded, auto, each ~{args.target_s} s, per condition")
    print()
    header = ["condition", "load avg (1 min)", "serial", "threaded", "auto",
              "auto: threaded calls", "switches", "re-probe loss", "auto / max (best)",
              "auto / max (rounds)", "target"]
    rows = []
    worst = None
    for r in run_worker(args):
        columns = list(zip(*r["rounds"], strict=True))  # serial, threaded, auto
        s, t, a = (max(col) for col in columns)
        sm, tm, am = (statistics.median(col) for col in columns)
        # per round: auto against the better of the two timed just before it
        ratio = statistics.median(ra / max(rs, rt) for rs, rt, ra in r["rounds"])
        worst = ratio if worst is None else min(worst, ratio)
        rows.append([r["condition"], r["load"].split(",")[0],
                     f"{fmt_rate(s)} ({fmt_rate(sm)})", f"{fmt_rate(t)} ({fmt_rate(tm)})",
                     f"{fmt_rate(a)} ({fmt_rate(am)})", f"{100 * r['threaded_share']:.0f} %",
                     str(r["switches"]), f"{100 * r['lost_fraction']:.1f} %",
                     f"{a / max(s, t):.2f}", f"{ratio:.2f}",
                     "met" if ratio >= TARGET else "NOT MET"])
    print_table(header, rows)
    print()
    print("env-steps/s = num_envs x vector steps/s, best run (median). auto / max (best): of "
          "the best runs; auto / max (rounds): median over the rounds of auto / max(serial, "
          "threaded) within the round (the three run back to back), the figure the target is "
          "judged on. auto: threaded calls = share of the auto env's steps on its threaded path; "
          "re-probe loss = time its re-probes cost against staying on its path, as a share of "
          "its time (AutoThreads.stats).")
    print(f"load average at end: {load_average()}")
    if worst is not None:
        print(f"Target: auto >= {TARGET} x max(serial, threaded) in every row: worst "
              f"{worst:.2f} -> {'MET' if worst >= TARGET else 'NOT MET'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
