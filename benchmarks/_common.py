"""Shared helpers of the benchmark scripts: timing, machine description, table printing.

Timing protocol (every script): a warm-up call, a calibration that picks how many iterations
fill ``target_s`` seconds, then ``repeats`` timed runs of that many iterations (interleaved
round by round across the cases of ``bench_throughput.py``); a rate is reported as the **best**
(fastest) run, with the median next to it. The best run is the one
least disturbed by other processes, which matters on the shared 2-core machine these were written
on; the median shows how noisy the machine was.
"""

from __future__ import annotations

import datetime
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class Rate:
    """Iterations per second of one measurement: ``best`` (fastest run) and ``median`` by wall
    clock, and ``cpu_best``: iterations per second of this process's CPU time (all its threads)
    in the run with the least CPU time."""

    best: float
    median: float
    cpu_best: float
    iterations: int
    repeats: int


def calibrate(run: Callable[[int], float], target_s: float,
              setup: Callable[[], None] | None = None) -> int:
    """Warm up ``run`` (one iteration), then the iteration count that fills ~``target_s``."""
    if setup is not None:
        setup()
    run(1)  # warm-up (compilation, caches)
    k = 1
    while True:  # grow k until one run takes >= 1/10 of the target
        if setup is not None:
            setup()
        elapsed = run(k)
        if elapsed >= 0.1 * target_s or k >= 1 << 24:
            break
        k *= 4 if elapsed < 0.01 * target_s else 2
    return max(1, int(k * target_s / max(elapsed, 1e-9)))


def time_once(run: Callable[[int], float], k: int,
              setup: Callable[[], None] | None = None) -> tuple[float, float]:
    """(iterations per wall-clock second, iterations per CPU second) of one ``run(k)``."""
    if setup is not None:
        setup()
    cpu0 = time.process_time()
    wall = run(k)
    return k / wall, k / max(time.process_time() - cpu0, 1e-9)


def measure(run: Callable[[int], float], target_s: float = 0.3, repeats: int = 5,
            setup: Callable[[], None] | None = None) -> Rate:
    """Rate (iterations/s) of ``run(k)``, which performs k iterations and returns its seconds.

    ``setup()`` (untimed) runs before every call of ``run``, e.g. to restore an initial state so
    that every repeat times the same trajectory.
    """
    k = calibrate(run, target_s, setup)
    samples = [time_once(run, k, setup) for _ in range(repeats)]
    return _rate(samples, k)


def measure_interleaved(runs: list[Callable[[int], float]], target_s: float = 0.3,
                        repeats: int = 5,
                        setups: list[Callable[[], None] | None] | None = None) -> list[Rate]:
    """:func:`measure` for several ``runs`` at once, in rounds: every round times each run once,
    so a slow spell of the machine touches all of them rather than one (ratios between them
    are what the benchmarks report). ``setups[i]`` (untimed) runs before every call of
    ``runs[i]``."""
    setups = setups or [None] * len(runs)
    ks = [calibrate(run, target_s, setup) for run, setup in zip(runs, setups, strict=True)]
    samples: list[list[tuple[float, float]]] = [[] for _ in runs]
    for _ in range(repeats):
        for i, run in enumerate(runs):
            samples[i].append(time_once(run, ks[i], setups[i]))
    return [_rate(s, k) for s, k in zip(samples, ks, strict=True)]


def _rate(samples: list[tuple[float, float]], k: int) -> Rate:
    wall = [w for w, _ in samples]
    return Rate(max(wall), statistics.median(wall), max(c for _, c in samples), k, len(samples))


def timed(fn: Callable[[], object]) -> Callable[[int], float]:
    """Wrap a zero-argument ``fn`` into ``run(k)`` for :func:`measure`."""

    def run(k: int) -> float:
        start = time.perf_counter()
        for _ in range(k):
            fn()
        return time.perf_counter() - start

    return run


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_header(packages: tuple[str, ...] = ("numpy", "numba", "gymnasium")) -> str:
    """Date, CPU, core count, load average and package versions, one per line."""
    import importlib.metadata as md

    versions = []
    for name in packages:
        try:
            versions.append(f"{name} {md.version(name)}")
        except md.PackageNotFoundError:
            versions.append(f"{name} (not installed)")
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, check=False, cwd=root).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "particle_gym"],
                           capture_output=True, text=True, check=False, cwd=root).stdout.split("\n")
    dirty = [line[3:] for line in dirty if line.strip()]
    if dirty:
        commit += f" + uncommitted changes in {', '.join(dirty)}"
    import particle_gym

    package_dir = os.path.dirname(os.path.dirname(os.path.abspath(particle_gym.__file__)))
    # a clean ``git archive`` export records its commit in EXPORTED_COMMIT
    marker = os.path.join(package_dir, "EXPORTED_COMMIT")
    if os.path.exists(marker):
        with open(marker) as fh:
            commit = f"{fh.read().strip()} (clean export at {package_dir})"
    elif os.path.realpath(package_dir) != os.path.realpath(root):
        commit = f"unknown (package imported from {package_dir}, not from {root})"
    return "\n".join([
        f"date: {datetime.datetime.now().isoformat(timespec='seconds')}",
        f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, {platform.system()} "
        f"{platform.release()}",
        f"python {platform.python_version()}; " + "; ".join(versions),
        f"git commit: {commit or 'unknown'}",
        f"load average (1, 5, 15 min) at start: {load}",
    ])


def load_average() -> str:
    return ", ".join(f"{x:.2f}" for x in os.getloadavg())


def print_table(header: list[str], rows: list[list[str]], out=sys.stdout) -> None:
    """A GitHub-markdown table with right-aligned numeric columns."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = "| " + " | ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)) + " |"
    print(line, file=out)
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|", file=out)
    for r in rows:
        cells = [str(c).ljust(w) if i == 0 else str(c).rjust(w)
                 for i, (c, w) in enumerate(zip(r, widths, strict=True))]
        print("| " + " | ".join(cells) + " |", file=out)
    out.flush()


def fmt_rate(x: float) -> str:
    """A rate with 3 significant figures and a thousands separator (e.g. 1,234,000)."""
    if x >= 1000:
        return f"{float(f'{x:.3g}'):,.0f}"
    return f"{x:.3g}"
