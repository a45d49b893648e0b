"""Where a cold compile goes: numba's compile time per function, exclusive of its callees.

Run: ``python benchmarks/profile_compile.py [--env-id ID] [--num-envs N] [--passes NAME ...]``
(about as long as one cold ``gym.make`` + reset + step; run it alone on the machine).

The process points ``NUMBA_CACHE_DIR`` at a new empty directory (so every kernel is compiled),
makes the env (``gym.make``, or ``gym.make_vec`` with ``--num-envs``), resets it and takes one
step, while a listener on numba's ``numba:compile`` events (``numba.core.event``) times each
function's compile. A function's compile includes those of the functions it calls that were not
compiled yet; "exclusive" subtracts them, so the column adds up to the total. ``numba:llvm_lock``
events give the time spent in LLVM. ``--passes`` prints, for the named functions, the compiler
passes that took longest (numba's ``pipeline_times`` metadata; a pass's time again includes the
compiles it triggers, typing most of all).
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import tempfile
import time

from _common import load_average, machine_header

if __name__ == "__main__":  # before numba is imported: compile everything
    os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="profile_compile-")

from numba.core import event  # noqa: E402


class CompileTimes(event.Listener):
    """Inclusive and exclusive compile seconds per function name, and the LLVM lock's total."""

    def __init__(self):
        self.open = []  # [name, start, seconds of nested compiles]
        self.inclusive = collections.Counter()
        self.exclusive = collections.Counter()
        self.count = collections.Counter()
        self.dispatchers = {}
        self.llvm_seconds = 0.0
        self._llvm_start = 0.0

    @staticmethod
    def _name(ev) -> str:
        dispatcher = (ev.data or {}).get("dispatcher")
        return getattr(getattr(dispatcher, "py_func", None), "__qualname__", str(dispatcher))

    def on_start(self, ev):
        if ev.kind == "numba:llvm_lock":
            self._llvm_start = time.perf_counter()
            return
        name = self._name(ev)
        self.dispatchers[name] = (ev.data or {}).get("dispatcher")
        self.open.append([name, time.perf_counter(), 0.0])

    def on_end(self, ev):
        now = time.perf_counter()
        if ev.kind == "numba:llvm_lock":
            self.llvm_seconds += now - self._llvm_start
            return
        name, start, nested = self.open.pop()
        seconds = now - start
        self.inclusive[name] += seconds
        self.exclusive[name] += seconds - nested
        self.count[name] += 1
        if self.open:
            self.open[-1][2] += seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env-id", default="particle_gym/ChainReach-v0")
    ap.add_argument("--num-envs", type=int, default=0, help="0: gym.make, else gym.make_vec")
    ap.add_argument("--top", type=int, default=20)
    ap.add_argument("--passes", nargs="*", default=[], metavar="NAME",
                    help="functions (qualified names as printed) whose slowest passes to show")
    args = ap.parse_args()

    times = CompileTimes()
    event.register("numba:compile", times)
    event.register("numba:llvm_lock", times)
    import gymnasium as gym

    import particle_gym  # noqa: F401

    print("# profile_compile: numba compile time per function, cold cache")
    print(machine_header())
    print("command: python benchmarks/profile_compile.py", " ".join(sys.argv[1:]))
    start = time.perf_counter()
    env = (gym.make(args.env_id) if args.num_envs == 0
           else gym.make_vec(args.env_id, num_envs=args.num_envs))
    env.reset(seed=0)
    env.action_space.seed(0)
    env.step(env.action_space.sample())
    total = time.perf_counter() - start
    print(f"\nmake + reset + step: {total:.2f} s, of which LLVM (numba:llvm_lock) "
          f"{times.llvm_seconds:.2f} s\n")
    print("| function | exclusive s | inclusive s | compiles |")
    print("|---|---|---|---|")
    for name, seconds in times.exclusive.most_common(args.top):
        print(f"| `{name}` | {seconds:.2f} | {times.inclusive[name]:.2f} | {times.count[name]} |")
    for name in args.passes:
        dispatcher = times.dispatchers.get(name)
        if dispatcher is None:
            print(f"\n{name}: not compiled in this run")
            continue
        for metadata in dispatcher.get_metadata().values():
            passes = metadata["pipeline_times"]["nopython"]
            slowest = sorted(((t.init + t.run + t.finalize, p) for p, t in passes.items()),
                             reverse=True)[:4]
            print(f"\n{name}: " + ", ".join(f"{p} {s:.2f} s" for s, p in slowest))
    print("\nload average at end:", load_average())


if __name__ == "__main__":
    main()
