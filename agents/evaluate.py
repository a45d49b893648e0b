"""Evaluate a run folder written by ``agents/train.py`` (or by ``python -m rl_zoo3.train``).

    python agents/evaluate.py runs/ChainReach-v0_ppo_0_20260101-120000
    python agents/evaluate.py RUN --model best --episodes 200 --gif clip.gif
    python agents/evaluate.py RUN --model checkpoints/model_100000_steps.zip
    python agents/evaluate.py RUN --video clip.mp4 --steps 400    # MP4 needs imageio-ffmpeg
    python agents/evaluate.py RUN --render                        # a pygame window
    python agents/evaluate.py logs/ppo/particle_gym-ChainReach-v0_1   # a zoo run

It loads the model and its ``VecNormalize`` statistics (frozen), runs ``--episodes`` episodes of
the deterministic policy, one per env seeded ``--seed, --seed + 1, ...`` (by default the seeds of
train.py's final evaluation, so the numbers reproduce its summary line), runs a uniform random
policy on the same seeds, and prints the same one-line summary.

``--model`` is ``final`` (``final_model.zip``, also what train.py saves on Ctrl-C), ``best``
(``best_model/best_model.zip``) or the path of a model file, e.g. a checkpoint
(``checkpoints/model_<N>_steps.zip``, evaluated with ``model_vecnormalize_<N>_steps.pkl``).

A zoo run folder (``<log folder>/<algo>/<env>_<n>/``) is recognised by its
``<env>/args.yml``: ``final`` is ``<env>.zip``, ``best`` is ``best_model.zip``, and both use
``<env>/vecnormalize.pkl`` (the zoo keeps one statistics file, the last saved).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
import yaml
from stable_baselines3.common.vec_env import VecNormalize

import particle_gym  # noqa: F401  (registers the particle_gym/ ids)
from particle_gym.sb3 import make_vec_env

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train import (  # noqa: E402  (train.py is a script beside this one, not a package module)
    ALGOS,
    HelpFormatter,
    normalize_kwargs,
    record_frames,
    run_episodes,
    summary_line,
    write_video,
)

MODELS = {"final": ("final_model.zip", "vecnormalize.pkl"),
          "best": ("best_model/best_model.zip", "best_model/vecnormalize.pkl")}


@dataclass
class Run:
    """What evaluating a run folder needs, whichever script wrote it."""

    folder: Path
    algo: str
    env_id: str
    env_kwargs: dict
    seed: int
    normalized: bool
    models: dict[str, tuple[Path, Path]]   # name -> (model file, statistics file)
    kind: str                              # "train.py" or "rl_zoo3"


class _ZooLoader(yaml.SafeLoader):
    """SafeLoader that also reads the ``!!python/object/apply:collections.OrderedDict`` the zoo
    writes into args.yml and config.yml, as a dict (no other Python tag is constructed)."""


def _ordered_dict(loader: yaml.SafeLoader, node: yaml.Node) -> dict:
    (pairs,) = loader.construct_sequence(node, deep=True)
    return {key: value for key, value in pairs}


_ZooLoader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict",
                           _ordered_dict)


def _zoo_params_dir(folder: Path) -> Path | None:
    """``folder/<env>/`` holding the zoo's args.yml, or None."""
    found = sorted(folder.glob("*/args.yml"))
    return found[0].parent if found else None


def read_run(folder: Path) -> Run:
    """The :class:`Run` of a train.py or zoo run folder; ``ValueError`` if it is neither."""
    if (folder / "config.yml").is_file():
        config = yaml.safe_load((folder / "config.yml").read_text())
        models = {name: (folder / model, folder / stats) for name, (model, stats) in MODELS.items()}
        return Run(folder, config["algo"], config["env"], config["env_kwargs"] or {},
                   config["seed"], normalize_kwargs(config["hyperparams"]) is not None, models,
                   "train.py")
    params = _zoo_params_dir(folder)
    if params is not None:
        args = yaml.load((params / "args.yml").read_text(), Loader=_ZooLoader)  # noqa: S506
        hp = yaml.load((params / "config.yml").read_text(), Loader=_ZooLoader)  # noqa: S506
        stats = params / "vecnormalize.pkl"
        models = {"final": (folder / f"{params.name}.zip", stats),
                  "best": (folder / "best_model.zip", stats)}
        seed = args["seed"] if args["seed"] >= 0 else 0
        return Run(folder, args["algo"], args["env"], args["env_kwargs"] or {}, seed,
                   bool(hp.get("normalize")), models, "rl_zoo3")
    raise ValueError(f"run must be a folder written by agents/train.py (with config.yml) or by "
                     f"rl_zoo3.train (with <env>/args.yml), got {str(folder)!r}")


def model_files(run: Run, which: str) -> tuple[Path, Path]:
    """(model file, statistics file) of ``which``: a name of ``run.models`` or a path to a .zip
    (absolute, or relative to the run folder or to the current folder). ``ValueError`` naming
    what exists if the model file does not."""
    if which in run.models:
        model, stats = run.models[which]
    else:
        model = Path(which)
        if not model.is_absolute() and not model.is_file():
            model = run.folder / which
        # a checkpoint model_<N>_steps.zip has its statistics in model_vecnormalize_<N>_steps.pkl
        name = model.name
        if name.endswith("_steps.zip"):
            stats_name = name.replace("model_", "model_vecnormalize_", 1)
            stats_name = stats_name.removesuffix(".zip") + ".pkl"
        else:
            stats_name = "vecnormalize.pkl"
        stats = model.with_name(stats_name)
        if stats_name == "vecnormalize.pkl" and not stats.is_file():
            stats = run.models["final"][1]
    if not model.is_file():
        available = [f"{name} ({path.relative_to(run.folder)})"
                     for name, (path, _) in run.models.items() if path.is_file()]
        checkpoints = sorted(p.relative_to(run.folder) for p in run.folder.rglob("*_steps.zip"))
        available += [str(p) for p in checkpoints]
        hint = (f"; available: {', '.join(available)}" if available
                else "; the run folder holds no model (was the run stopped before it saved one?)")
        raise ValueError(f"--model {which}: {model} does not exist{hint}")
    return model, stats


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                     formatter_class=HelpFormatter)
    parser.add_argument("run", type=Path,
                        help="run folder written by agents/train.py or by rl_zoo3.train")
    parser.add_argument("--model", default="final",
                        help="final, best, or the path of a model .zip (e.g. a checkpoint)")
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
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    try:
        args.run_info = read_run(args.run)
        args.files = model_files(args.run_info, args.model)
    except ValueError as exc:
        parser.error(str(exc))
    return args


def load_run(run: Run, which: str = "final"):
    """(model, VecNormalize or None) of ``which`` model of ``run``; the statistics are frozen
    (``training=False``) and rewards are left raw (``norm_reward=False``)."""
    model_file, stats_file = model_files(run, which)
    model = ALGOS[run.algo].load(model_file, device="cpu")
    vec_normalize = None
    if stats_file.is_file():
        venv = make_vec_env(run.env_id, n_envs=1, seed=0,
                            obs_dtype=model.observation_space.dtype, **run.env_kwargs)
        vec_normalize = VecNormalize.load(str(stats_file), venv)
        vec_normalize.training = False
        vec_normalize.norm_reward = False
    elif run.normalized:
        raise SystemExit(f"error: {stats_file} is missing, but the run used VecNormalize")
    return model, vec_normalize


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.num_threads)
    run = args.run_info
    model, vec_normalize = load_run(run, args.model)
    env_id, env_kwargs = run.env_id, run.env_kwargs
    seed = args.seed if args.seed is not None else run.seed + 10_000
    interrupted = run.folder / "interrupted.yml"
    if args.model == "final" and interrupted.is_file():
        step = yaml.safe_load(interrupted.read_text())["timesteps"]
        print(f"(the run was stopped by Ctrl-C; its final model is the one of step {step:,})")

    trained = run_episodes(env_id, env_kwargs, args.episodes, seed, model, vec_normalize,
                           obs_dtype=model.observation_space.dtype)
    random = run_episodes(env_id, env_kwargs, args.episodes, seed)
    label = args.model if args.model in run.models else Path(args.model).name
    name = f"{type(model).__name__} {env_id.split('/')[-1]} seed {run.seed} ({label})"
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
