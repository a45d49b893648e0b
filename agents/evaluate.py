"""Evaluate a run folder written by ``agents/train.py``.

    python agents/evaluate.py runs/ChainReach-v0_ppo_0_20260101-120000
    python agents/evaluate.py RUN --model best --episodes 200 --gif clip.gif
    python agents/evaluate.py RUN --video clip.mp4 --steps 400    # MP4 needs imageio-ffmpeg
    python agents/evaluate.py RUN --render                        # a pygame window

It loads the model and its ``VecNormalize`` statistics (frozen), runs ``--episodes`` episodes of
the deterministic policy, one per env seeded ``--seed, --seed + 1, ...`` (by default the seeds of
train.py's final evaluation, so the numbers reproduce its summary line), runs a uniform random
policy on the same seeds, and prints the same one-line summary.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import yaml
from stable_baselines3.common.vec_env import VecNormalize

import particle_gym  # noqa: F401  (registers the particle_gym/ ids)
from particle_gym.sb3 import make_vec_env

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train import (  # noqa: E402  (train.py is a script beside this one, not a package module)
    ALGOS,
    record_frames,
    run_episodes,
    summary_line,
    write_video,
)

MODELS = {"final": ("final_model.zip", "vecnormalize.pkl"),
          "best": ("best_model/best_model.zip", "best_model/vecnormalize.pkl")}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("run", type=Path, help="run folder written by agents/train.py")
    parser.add_argument("--model", default="final", choices=sorted(MODELS),
                        help="final_model.zip or best_model/best_model.zip")
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of the first episode (default: the run's seed + 10000, the "
                             "seeds of train.py's final evaluation)")
    parser.add_argument("--gif", type=Path, default=None, help="write a GIF of the agent here")
    parser.add_argument("--video", type=Path, default=None,
                        help="write an MP4 of the agent here (imageio with imageio-ffmpeg)")
    parser.add_argument("--steps", type=int, default=200, help="env steps in the GIF/MP4/window")
    parser.add_argument("--render", action="store_true", help="show the agent in a window")
    parser.add_argument("--num-threads", type=int, default=1, help="torch threads")
    args = parser.parse_args(argv)
    if not (args.run / "config.yml").is_file():
        parser.error(f"run must be a folder written by agents/train.py (with config.yml), "
                     f"got {str(args.run)!r}")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    return args


def load_run(run: Path, which: str = "final"):
    """(config dict, model, VecNormalize or None) of a run folder; the statistics are frozen
    (``training=False``) and rewards are left raw (``norm_reward=False``)."""
    with open(run / "config.yml") as f:
        config = yaml.safe_load(f)
    model_file, stats_file = MODELS[which]
    model = ALGOS[config["algo"]].load(run / model_file, device="cpu")
    vec_normalize = None
    if (run / stats_file).is_file():
        venv = make_vec_env(config["env"], n_envs=1, seed=0, **config["env_kwargs"])
        vec_normalize = VecNormalize.load(str(run / stats_file), venv)
        vec_normalize.training = False
        vec_normalize.norm_reward = False
    elif config["hyperparams"].get("normalize"):
        raise SystemExit(f"error: {run / stats_file} is missing, but the run used VecNormalize")
    return config, model, vec_normalize


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.num_threads)
    config, model, vec_normalize = load_run(args.run, args.model)
    env_id, env_kwargs = config["env"], config["env_kwargs"]
    seed = args.seed if args.seed is not None else config["seed"] + 10_000

    trained = run_episodes(env_id, env_kwargs, args.episodes, seed, model, vec_normalize)
    random = run_episodes(env_id, env_kwargs, args.episodes, seed)
    name = f"{type(model).__name__} {env_id.split('/')[-1]} seed {config['seed']} ({args.model})"
    print(summary_line(name, trained, random, seed))

    for path in (args.gif, args.video):
        if path is not None:
            frames, fps = record_frames(env_id, env_kwargs, model, vec_normalize, args.steps,
                                        seed)
            write_video(frames, path, fps)
            print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    if args.render:
        record_frames(env_id, env_kwargs, model, vec_normalize, args.steps, seed,
                      render_mode="human")
    return {"trained": trained, "random": random}


if __name__ == "__main__":
    main()
