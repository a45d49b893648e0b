"""Two checkouts of the package side by side: a benchmark's figures for each, and their ratios.

Run: ``python benchmarks/bench_commits.py BASELINE_DIR [--rounds 3] [-- ARGS OF bench_core.py]``
(``BASELINE_DIR``: another checkout, for example ``git worktree add ../before <commit>``).

Runs ``benchmarks/bench_core.py --only speed`` (or the script and arguments after ``--``) of the
baseline checkout and of this one alternately, ``--rounds`` times each, each run in its own
process with that checkout first on ``PYTHONPATH``, so both see the same machine, load and
thermal state. Every numeric cell of the printed markdown tables is kept per (table row,
column); the best of the rounds (the largest: the figures are rates) is reported for both, and
the ratio this / baseline. Only rows and columns both checkouts print are compared.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys

from _common import load_average, print_table

HERE = pathlib.Path(__file__).resolve().parent.parent


def number(cell: str) -> float | None:
    text = cell.strip().strip("()").replace(",", "").rstrip("x")
    try:
        return float(text)
    except ValueError:
        return None


# numeric columns that name a case (a row of the table), not a measurement
KEY_COLUMNS = frozenset({"num_envs", "substeps"})


def table_cells(output: str) -> dict[tuple[str, str], float]:
    """(row key, column) -> value of every numeric cell of every markdown table in ``output``;
    a row's key is its leading cells that are not numbers or are in a KEY_COLUMNS column, joined
    by ' / '."""
    cells, header = {}, None
    for line in output.splitlines():
        if not line.startswith("|"):
            header = None
            continue
        parts = [p.strip() for p in line.strip().strip("|").split("|")]
        if header is None:
            header = parts
            continue
        if set(line) <= set("|- "):
            continue
        leading = 0
        while leading < len(parts) and (number(parts[leading]) is None
                                        or header[leading] in KEY_COLUMNS):
            leading += 1
        key = " / ".join(parts[:leading])
        for column, value in zip(header[leading:], parts[leading:], strict=False):
            x = number(value)
            if x is not None:
                cells[(key, column)] = x
    return cells


def run(checkout: pathlib.Path, script: str, args: list[str]) -> str:
    env = dict(os.environ, PYTHONPATH=str(checkout))
    proc = subprocess.run([sys.executable, str(checkout / "benchmarks" / script), *args],
                          cwd=checkout, env=env, capture_output=True, text=True, check=True)
    return proc.stdout


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra = []
    if "--" in argv:
        at = argv.index("--")
        argv, extra = argv[:at], argv[at + 1:]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("baseline", type=pathlib.Path, help="the other checkout")
    ap.add_argument("--rounds", type=int, default=3, help="runs of each checkout, alternating")
    ap.add_argument("--script", default="bench_core.py")
    args = ap.parse_args(argv)
    extra = extra or ["--only", "speed"]
    base_dir = args.baseline.resolve()

    print(f"# bench_commits: {args.script} {' '.join(extra)}, baseline {base_dir} vs {HERE}")
    print(f"command: python benchmarks/bench_commits.py {' '.join(sys.argv[1:])}")
    print(f"load average at start: {load_average()}")
    best = {"baseline": {}, "this": {}}
    for r in range(args.rounds):
        for name, checkout in (("baseline", base_dir), ("this", HERE)):
            print(f"  round {r + 1}: {name} (load {load_average()})", file=sys.stderr, flush=True)
            for cell, value in table_cells(run(checkout, args.script, extra)).items():
                best[name][cell] = max(value, best[name].get(cell, value))
    common = [c for c in best["this"] if c in best["baseline"]]
    rows = [[key, column, f"{best['baseline'][(key, column)]:,.6g}",
             f"{best['this'][(key, column)]:,.6g}",
             f"{best['this'][(key, column)] / best['baseline'][(key, column)]:.3f}"]
            for key, column in common if best["baseline"][(key, column)] > 0]
    print()
    print_table(["row", "column", "baseline (best)", "this (best)", "this / baseline"], rows)
    print(f"\nload average at end: {load_average()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
