"""``python -m particle_gym.bench <command>``: the package's measurements.

Commands:
  accuracy   work-precision report of every integrator (docs/accuracy.md + docs/accuracy/*.png)
"""

from __future__ import annotations

import argparse
import shlex
import sys


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(
        prog="python -m particle_gym.bench",
        description="Measurements of particle_gym behind one command line.")
    sub = parser.add_subparsers(dest="command", metavar="command", required=True)
    acc = sub.add_parser(
        "accuracy", help="work-precision report: error, energy error, force evaluations and wall "
        "time of every integrator on a sqrt(2) grid of substeps, against solve_ivp DOP853",
        description="Work-precision report of every integrator (particle_gym.bench.accuracy). "
        "Writes OUT/accuracy.md, OUT/accuracy/<scene>.png and OUT/accuracy/results.csv.")
    acc.add_argument("--quick", action="store_true",
                     help="a small version for CI and tests: 4 short scenes, substeps 2/4/8/16, "
                     "1 timed run, no reference checks (seconds once numba's cache is warm)")
    acc.add_argument("--out", default="docs", help="output directory (default: docs)")
    acc.add_argument("--scenes", nargs="+", metavar="NAME",
                     help="only these scenes (swing, swing_stiff, damped_0.1, damped_1, "
                     "damped_10, bounce, env_free, env_default, drag_floor; with --quick: "
                     "swing, bounce, env_free, env_default)")
    acc.add_argument("--integrators", nargs="+", metavar="NAME",
                     help="only these integrators (default: all of physics.INTEGRATORS)")
    acc.add_argument("--repeats", type=int, default=None,
                     help="timed runs per point after the warm-up; the minimum is reported "
                     "(default 5, 1 with --quick)")
    args = parser.parse_args(argv)
    if args.command == "accuracy":
        from particle_gym.bench import accuracy

        repeats = args.repeats if args.repeats is not None else (1 if args.quick else 5)
        if repeats < 1:
            parser.error(f"--repeats must be >= 1, got {repeats}")
        command = "python -m particle_gym.bench " + " ".join(shlex.quote(a) for a in argv)
        try:
            accuracy.run(args.scenes, args.integrators, args.quick, repeats, args.out, command)
        except ValueError as exc:
            parser.error(str(exc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
