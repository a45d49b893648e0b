"""Overlay the learning curves of several run folders (one line per seed) in one PNG.

    python agents/plot_runs.py runs/ChainReach-v0_ppo_* --out docs/training/chainreach_ppo.png

Top: mean episode return of each periodic evaluation (deterministic policy); bottom: its success
rate; x: training timesteps. The legend gives each run's seed and final 100-episode figures.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of agents/train.py")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--title", default=None, help="figure title (default: env and algo)")
    args = parser.parse_args(argv)

    fig, (ax_r, ax_s) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    title = args.title
    for run in sorted(args.runs):
        config = yaml.safe_load((run / "config.yml").read_text())
        final = yaml.safe_load((run / "final_evaluation.yml").read_text())["trained"]
        data = np.load(run / "evaluations.npz")
        label = (f"seed {config['seed']}: final {final['return_mean']:.1f} return, "
                 f"{100 * final['success_rate']:.0f} % success")
        ax_r.plot(data["timesteps"], data["results"].mean(axis=1), label=label)
        if "successes" in data:
            ax_s.plot(data["timesteps"], 100 * data["successes"].mean(axis=1))
        title = title or f"{config['algo'].upper()} on {config['env']}"
    ax_r.set_ylabel("mean episode return")
    ax_r.legend(fontsize=8)
    ax_r.set_title(title)
    ax_s.set_ylabel("success rate (%)")
    ax_s.set_ylim(-5, 105)
    ax_s.set_xlabel("timesteps")
    for ax in (ax_r, ax_s):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
