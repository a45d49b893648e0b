"""Train a Stable-Baselines3 agent on a particle_gym task.

    python agents/train.py                                    # PPO on ChainReach-v0, seed 0
    python agents/train.py --env particle_gym/ChainBounce-v0 --seed 1
    python agents/train.py --algo sac --n-timesteps 50000 --hyperparams learning_rate:1e-3

The script reads top to bottom: arguments, hyperparameters (``agents/hyperparams/<algo>.yml``,
keyed by env id), the training env (our native batch through ``particle_gym.sb3``, optionally
wrapped in ``VecNormalize``), a separate evaluation env, the model, the callbacks (evaluation,
checkpoints), learning, saving, and a final evaluation of the trained policy against a random
policy on the same episode seeds. Everything lands in one run folder::

    runs/<env>_<algo>_<seed>_<timestamp>/
        config.yml              the exact configuration used (arguments + hyperparameters)
        final_model.zip         the model after the last step
        best_model/best_model.zip, best_model/vecnormalize.pkl   best on the periodic evaluation
        vecnormalize.pkl        observation/reward statistics of the final model (if normalize)
        checkpoints/            periodic model (+ statistics) snapshots
        evaluations.npz         the periodic evaluations (SB3's EvalCallback format)
        learning_curve.png      episode return and success rate against timesteps
        final_evaluation.yml    the numbers of the final summary line
        agent.gif               a short clip of the trained agent (skipped if rendering fails)
"""

from __future__ import annotations

import argparse
import difflib
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize

import particle_gym  # noqa: F401  (registers the particle_gym/ ids)
from particle_gym.sb3 import make_vec_env

ALGOS = {"ppo": PPO, "sac": SAC}
HYPERPARAMS_DIR = Path(__file__).resolve().parent / "hyperparams"
ACTIVATIONS = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU, "elu": torch.nn.ELU}
# keys of a hyperparameter entry that configure this script rather than the SB3 model
SCRIPT_KEYS = ("n_timesteps", "n_envs", "normalize", "policy")


# --- arguments ---------------------------------------------------------------------------------


def parse_key_values(pairs: list[str] | None, flag: str) -> dict:
    """``["a:1", "b:[1, 2]", "c:relu"]`` -> ``{"a": 1, "b": [1, 2], "c": "relu"}``.

    Each value is read as YAML (numbers, lists, ``{k: v}`` mappings, true/false); a string that
    looks like a float in scientific notation (``1e-3``, which YAML 1.1 leaves a string) becomes
    a float.
    """
    out = {}
    for pair in pairs or []:
        key, sep, text = pair.partition(":")
        if not sep or not key:
            raise SystemExit(f"error: {flag} expects key:value pairs, got {pair!r}")
        value = yaml.safe_load(text)
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                pass
        out[key] = value
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--algo", default="ppo", choices=sorted(ALGOS), help="RL algorithm")
    parser.add_argument("--env", default="particle_gym/ChainReach-v0", help="registered env id")
    parser.add_argument("--n-timesteps", type=int, default=None,
                        help="training steps (default: n_timesteps of the hyperparameter file)")
    parser.add_argument("--seed", type=int, default=0, help="seed of training, model and envs")
    parser.add_argument("--n-envs", type=int, default=None,
                        help="parallel training envs (default: n_envs of the hyperparameter file)")
    parser.add_argument("--env-kwargs", nargs="*", metavar="KEY:VALUE",
                        help="env keyword arguments, e.g. n_particles:5 max_force:2.0")
    parser.add_argument("--hyperparams", nargs="*", metavar="KEY:VALUE",
                        help="override hyperparameters, e.g. learning_rate:1e-3 n_epochs:5")
    parser.add_argument("--log-folder", default="runs", help="folder that receives the run folder")
    parser.add_argument("--tensorboard-log", default=None, help="TensorBoard log folder (optional)")
    parser.add_argument("--eval-freq", type=int, default=25_000,
                        help="evaluate the deterministic policy every this many steps (<= 0: no)")
    parser.add_argument("--eval-episodes", type=int, default=20,
                        help="episodes per periodic evaluation")
    parser.add_argument("--save-freq", type=int, default=100_000,
                        help="save a checkpoint every this many steps (<= 0: never)")
    parser.add_argument("--final-episodes", type=int, default=100,
                        help="episodes of the final trained-vs-random evaluation")
    parser.add_argument("--gif-steps", type=int, default=200,
                        help="env steps in agent.gif (0: no GIF)")
    parser.add_argument("--num-threads", type=int, default=1,
                        help="torch threads (the machine is shared; 1 is fastest for small MLPs)")
    parser.add_argument("--no-progress-bar", action="store_true", help="hide the progress bar")
    parser.add_argument("--verbose", type=int, default=0, help="SB3 verbosity (0, 1, 2)")
    args = parser.parse_args(argv)

    if args.env not in gym.registry:
        ids = [i for i in gym.registry if i.startswith("particle_gym/")] or list(gym.registry)
        close = difflib.get_close_matches(args.env, list(gym.registry), n=1, cutoff=0.3)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        parser.error(f"unknown env id {args.env!r}.{hint} particle_gym ids: {', '.join(ids)}")
    args.env_kwargs = parse_key_values(args.env_kwargs, "--env-kwargs")
    args.hyperparams = parse_key_values(args.hyperparams, "--hyperparams")
    return args


# --- hyperparameters -----------------------------------------------------------------------------


def load_hyperparams(algo: str, env_id: str, overrides: dict) -> dict:
    """The entry of ``env_id`` in ``hyperparams/<algo>.yml``, updated with ``overrides``."""
    path = HYPERPARAMS_DIR / f"{algo}.yml"
    with open(path) as f:
        table = yaml.safe_load(f)
    if env_id not in table:
        known = ", ".join(k for k in table if not k.startswith("."))
        raise SystemExit(f"error: no hyperparameters for {env_id!r} in {path}; entries: {known}")
    hp = dict(table[env_id])
    hp.update(overrides)
    return hp


def linear_schedule(initial: float):
    """Learning rate decreasing linearly from ``initial`` to 0 (``progress`` goes 1 -> 0)."""
    def schedule(progress_remaining: float) -> float:
        return progress_remaining * initial
    return schedule


def model_kwargs(hp: dict) -> dict:
    """SB3 constructor kwargs from a hyperparameter entry: strips the script's own keys and turns
    ``lin_<x>`` learning rates into schedules and activation names into torch modules."""
    kwargs = {k: v for k, v in hp.items() if k not in SCRIPT_KEYS}
    lr = kwargs.get("learning_rate")
    if isinstance(lr, str) and lr.startswith("lin_"):
        kwargs["learning_rate"] = linear_schedule(float(lr.removeprefix("lin_")))
    policy_kwargs = dict(kwargs.get("policy_kwargs") or {})
    if isinstance(policy_kwargs.get("activation_fn"), str):
        policy_kwargs["activation_fn"] = ACTIVATIONS[policy_kwargs["activation_fn"]]
    if policy_kwargs:
        kwargs["policy_kwargs"] = policy_kwargs
    return kwargs


def normalize_kwargs(hp: dict) -> dict | None:
    """``normalize: true`` or a mapping of ``VecNormalize`` options -> kwargs; falsy -> None."""
    normalize = hp.get("normalize", False)
    if not normalize:
        return None
    kwargs = dict(normalize) if isinstance(normalize, dict) else {}
    kwargs.setdefault("gamma", hp.get("gamma", 0.99))
    return kwargs


# --- envs ----------------------------------------------------------------------------------------


def make_env(env_id: str, n_envs: int, seed: int, env_kwargs: dict,
             norm_kwargs: dict | None, training: bool) -> VecEnv:
    """Our native batch of ``n_envs`` envs as an SB3 VecEnv with episode statistics (VecMonitor)
    and, if ``norm_kwargs``, observation/reward normalisation. Sub-env i is seeded ``seed + i``.

    An evaluation env (``training=False``) freezes the statistics and reports raw rewards; its
    statistics are copied from the training env by EvalCallback before each evaluation."""
    venv = VecMonitor(make_vec_env(env_id, n_envs=n_envs, seed=seed, **env_kwargs))
    if norm_kwargs is not None:
        if training:
            venv = VecNormalize(venv, **norm_kwargs)
        else:
            venv = VecNormalize(venv, training=False, norm_obs=norm_kwargs.get("norm_obs", True),
                                norm_reward=False)
    return venv


class SaveVecNormalizeCallback(BaseCallback):
    """On a new best evaluation, save the training env's VecNormalize statistics beside the best
    model, so ``best_model/`` loads on its own."""

    def __init__(self, save_path: Path):
        super().__init__()
        self.save_path = Path(save_path)

    def _on_step(self) -> bool:
        vec_normalize = self.model.get_vec_normalize_env()
        if vec_normalize is not None:
            vec_normalize.save(str(self.save_path / "vecnormalize.pkl"))
        return True


# --- evaluation, plots, GIF (also used by agents/evaluate.py) ------------------------------------


def run_episodes(env_id: str, env_kwargs: dict, n_episodes: int, seed: int, policy=None,
                 vec_normalize: VecNormalize | None = None) -> dict:
    """One episode in each of ``n_episodes`` envs seeded ``seed, seed + 1, ...``.

    Args:
        policy: a SB3 model (deterministic actions) or None for uniform random actions (the
            action space is seeded with ``seed`` too, so the random baseline is reproducible).
        vec_normalize: the model's observation statistics (frozen); applied to what the policy
            sees, never to the rewards reported.

    Returns:
        dict of (n_episodes,) arrays: ``returns`` (raw episode return), ``lengths``, ``successes``
        (``info["is_success"]`` at the episode's last step).
    """
    venv = make_vec_env(env_id, n_envs=n_episodes, seed=seed, **env_kwargs)
    venv.action_space.seed(seed)
    obs = venv.reset()
    returns = np.zeros(n_episodes)
    lengths = np.zeros(n_episodes, dtype=np.int64)
    successes = np.zeros(n_episodes, dtype=bool)
    active = np.ones(n_episodes, dtype=bool)
    while active.any():
        if policy is None:
            actions = np.stack([venv.action_space.sample() for _ in range(n_episodes)])
        else:
            seen = vec_normalize.normalize_obs(obs) if vec_normalize is not None else obs
            actions, _ = policy.predict(seen, deterministic=True)
        obs, rewards, dones, infos = venv.step(actions)
        returns[active] += rewards[active]
        lengths[active] += 1
        for i in np.flatnonzero(dones & active):
            successes[i] = bool(infos[i].get("is_success", False))
            active[i] = False
    venv.close()
    return {"returns": returns, "lengths": lengths, "successes": successes}


def summary_line(name: str, trained: dict, random: dict, seed: int) -> str:
    n = len(trained["returns"])

    def part(res):
        return (f"return {res['returns'].mean():.1f} ± {res['returns'].std():.1f}, "
                f"success {100 * res['successes'].mean():.0f} %")

    return (f"{name}: trained {part(trained)} | random {part(random)} "
            f"({n} episodes, seeds {seed}..{seed + n - 1})")


def plot_learning_curve(npz_path: Path, png_path: Path, title: str) -> None:
    """Mean ± std episode return and success rate of the periodic evaluations vs timesteps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = np.load(npz_path)
    steps, results = data["timesteps"], data["results"]
    fig, (ax_r, ax_s) = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    mean, std = results.mean(axis=1), results.std(axis=1)
    ax_r.plot(steps, mean, color="C0")
    ax_r.fill_between(steps, mean - std, mean + std, color="C0", alpha=0.25)
    ax_r.set_ylabel("episode return")
    ax_r.set_title(title)
    if "successes" in data:
        ax_s.plot(steps, 100 * data["successes"].mean(axis=1), color="C2")
    ax_s.set_ylim(-5, 105)
    ax_s.set_ylabel("success rate (%)")
    ax_s.set_xlabel("timesteps")
    for ax in (ax_r, ax_s):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def record_frames(env_id: str, env_kwargs: dict, policy, vec_normalize, n_steps: int,
                  seed: int, render_mode: str = "rgb_array") -> tuple[list[np.ndarray], float]:
    """Run the deterministic policy in a single env for ``n_steps`` steps (resetting at episode
    ends). Returns the rendered frames, each (H, W, 3) uint8 (none in ``human`` mode, which draws
    to a window), and the env's ``render_fps`` (real time)."""
    env = gym.make(env_id, render_mode=render_mode, **env_kwargs)
    frames = []
    try:
        obs, _ = env.reset(seed=seed)
        for _ in range(n_steps):
            seen = obs[None] if vec_normalize is None else vec_normalize.normalize_obs(obs[None])
            action, _ = policy.predict(seen, deterministic=True)
            if render_mode == "rgb_array":
                frames.append(env.render())
            obs, _, terminated, truncated, _ = env.step(action[0])
            if terminated or truncated:
                obs, _ = env.reset()
        fps = float(env.metadata["render_fps"])
    finally:
        env.close()
    return frames, fps


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> None:
    """GIF or MP4 (by the suffix of ``path``) of the frames, with imageio."""
    import imageio.v2 as imageio

    if path.suffix == ".gif":
        imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps)


def save_gif(path: Path, env_id: str, env_kwargs: dict, policy, vec_normalize, n_steps: int,
             seed: int, frame_skip: int = 2) -> None:
    """agent.gif: every ``frame_skip``-th frame, played in real time. Rendering failures (no
    renderer, no pygame) are reported and skipped: the run folder is complete without it."""
    try:
        frames, fps = record_frames(env_id, env_kwargs, policy, vec_normalize, n_steps, seed)
        write_video(frames[::frame_skip], path, fps / frame_skip)
        print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    except Exception as exc:  # noqa: BLE001 - any rendering failure must not lose the trained run
        print(f"skipped the GIF: rendering failed ({type(exc).__name__}: {exc})")


# --- the run -------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> Path:
    start = time.perf_counter()
    args = parse_args(argv)
    torch.set_num_threads(args.num_threads)

    hp = load_hyperparams(args.algo, args.env, args.hyperparams)
    n_timesteps = int(args.n_timesteps if args.n_timesteps is not None else hp["n_timesteps"])
    n_envs = int(args.n_envs if args.n_envs is not None else hp.get("n_envs", 1))
    hp.update(n_timesteps=n_timesteps, n_envs=n_envs)  # config.yml records what ran
    norm_kwargs = normalize_kwargs(hp)

    env_name = args.env.split("/")[-1]
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = Path(args.log_folder) / f"{env_name}_{args.algo}_{args.seed}_{stamp}"
    run_dir.mkdir(parents=True, exist_ok=False)
    config = {"algo": args.algo, "env": args.env, "seed": args.seed, "n_timesteps": n_timesteps,
              "n_envs": n_envs, "env_kwargs": args.env_kwargs, "hyperparams": hp,
              "eval_freq": args.eval_freq, "eval_episodes": args.eval_episodes,
              "command": " ".join(["python", "agents/train.py", *sys.argv[1:]])
              if argv is None else " ".join(["train.main", *argv])}
    with open(run_dir / "config.yml", "w") as f:
        yaml.safe_dump(config, f, sort_keys=False)
    print(f"run folder: {run_dir}")

    # envs: training on seeds seed.., periodic evaluation on seed + 1000.., final on seed + 10000..
    env = make_env(args.env, n_envs, args.seed, args.env_kwargs, norm_kwargs, training=True)
    eval_env = make_env(args.env, min(args.eval_episodes, 10), args.seed + 1000, args.env_kwargs,
                        norm_kwargs, training=False)

    algo = ALGOS[args.algo]
    model = algo(hp.get("policy", "MlpPolicy"), env, seed=args.seed, verbose=args.verbose,
                 tensorboard_log=args.tensorboard_log, **model_kwargs(hp))

    callbacks = []
    if args.eval_freq > 0:
        best_dir = run_dir / "best_model"
        # EvalCallback counts calls, one per vectorised step of n_envs env steps
        callbacks.append(EvalCallback(
            eval_env, n_eval_episodes=args.eval_episodes,
            eval_freq=max(args.eval_freq // n_envs, 1), log_path=str(run_dir),
            best_model_save_path=str(best_dir), deterministic=True, verbose=args.verbose,
            callback_on_new_best=SaveVecNormalizeCallback(best_dir)))
    if args.save_freq > 0:
        callbacks.append(CheckpointCallback(
            save_freq=max(args.save_freq // n_envs, 1), save_path=str(run_dir / "checkpoints"),
            name_prefix="model", save_vecnormalize=True))

    learn_start = time.perf_counter()
    model.learn(total_timesteps=n_timesteps, callback=callbacks,
                progress_bar=not args.no_progress_bar)
    learn_seconds = time.perf_counter() - learn_start

    model.save(run_dir / "final_model.zip")
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        vec_normalize.save(str(run_dir / "vecnormalize.pkl"))
    if (run_dir / "evaluations.npz").exists():
        plot_learning_curve(run_dir / "evaluations.npz", run_dir / "learning_curve.png",
                            f"{algo.__name__} on {env_name}, seed {args.seed}")

    final_seed = args.seed + 10_000
    trained = run_episodes(args.env, args.env_kwargs, args.final_episodes, final_seed, model,
                           vec_normalize)
    random = run_episodes(args.env, args.env_kwargs, args.final_episodes, final_seed)
    if args.gif_steps > 0:
        save_gif(run_dir / "agent.gif", args.env, args.env_kwargs, model, vec_normalize,
                 args.gif_steps, final_seed)
    env.close()
    eval_env.close()

    wall_seconds = time.perf_counter() - start
    results = {"episodes": args.final_episodes, "seeds": [final_seed,
                                                          final_seed + args.final_episodes - 1]}
    for name, res in (("trained", trained), ("random", random)):
        results[name] = {"return_mean": float(res["returns"].mean()),
                         "return_std": float(res["returns"].std()),
                         "success_rate": float(res["successes"].mean()),
                         "length_mean": float(res["lengths"].mean())}
    results.update(learn_seconds=round(learn_seconds, 1), wall_seconds=round(wall_seconds, 1))
    with open(run_dir / "final_evaluation.yml", "w") as f:
        yaml.safe_dump(results, f, sort_keys=False)
    print(summary_line(f"{algo.__name__} {env_name} seed {args.seed}", trained, random, final_seed)
          + f" | wall time {wall_seconds / 60:.1f} min")
    return run_dir


if __name__ == "__main__":
    main()
