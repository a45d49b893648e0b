"""Train a Stable-Baselines3 agent on a particle_gym task.

    python agents/train.py                                    # PPO on ChainReach-v0, seed 0
    python agents/train.py --env particle_gym/ChainBounce-v0 --seed 1
    python agents/train.py --algo sac --n-timesteps 50000 --hyperparams learning_rate:1e-3
    python agents/train.py --resume runs/ChainReach-v0_ppo_0_<timestamp>   # after a Ctrl-C

The script reads top to bottom: arguments, hyperparameters, the training env (our native batch
through ``particle_gym.sb3``, optionally wrapped in ``VecNormalize``), a separate evaluation env,
the model, the callbacks (evaluation, checkpoints), learning, saving, and a final evaluation of
the trained policy against a random policy on the same episode seeds.

The hyperparameters are the package's rl-baselines3-zoo files
(``particle_gym/hyperparams/<algo>.yml``, keyed by env id; ``--conf-file`` reads another file in
the same format), the same files ``python -m rl_zoo3.train -conf ...`` reads. An env id without
an entry of its own gets the file's ``default`` entry, and the script says so. String values that
the zoo evaluates as Python (``policy_kwargs: "dict(net_arch=[64, 64], activation_fn=nn.Tanh)"``,
``normalize: "{'norm_obs': True, 'norm_reward': False}"``) are read from their syntax tree,
never run: literals, ``dict(...)`` and ``nn.<Name>`` only (``particle_gym.hyperparams``).

Everything is checked before anything is written: the arguments, every hyperparameter (its name
against the algorithm's constructor, its type against the constructor's default), the env
keyword arguments (the envs and the model are built first); a bad one ends the script with one
line naming it. Then everything lands in one run folder::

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

Ctrl-C (SIGINT) during training stops it cleanly: the model and its statistics at that step are
saved as ``final_model.zip`` and ``vecnormalize.pkl``, ``interrupted.yml`` records the step, and
the script prints where they are and the commands that evaluate or resume the run; it exits
with status 130 without the final evaluation. ``--resume`` continues from the saved model and
statistics in a new run folder (SAC without its replay buffer, which is not saved).
"""

from __future__ import annotations

import argparse
import difflib
import inspect
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CheckpointCallback,
    EvalCallback,
    ProgressBarCallback,
)
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize

import particle_gym  # noqa: F401  (registers the particle_gym/ ids)
from particle_gym import hyperparams as zoo_format
from particle_gym.sb3 import make_vec_env

ALGOS = {"ppo": PPO, "sac": SAC}
DEFAULT_ALGO = "ppo"
DEFAULT_ENV = "particle_gym/ChainReach-v0"
# keys of a hyperparameter entry that configure this script rather than the SB3 model
SCRIPT_KEYS = ("n_timesteps", "n_envs", "normalize", "policy", "env_kwargs")
# keys the zoo reads that this script does not implement (rl_zoo3.train does)
ZOO_ONLY_KEYS = ("env_wrapper", "vec_env_wrapper", "callback", "frame_stack", "monitor_kwargs",
                 "replay_buffer_class", "noise_type", "noise_std")
# constructor arguments the script sets itself
SET_BY_SCRIPT = ("self", "policy", "env", "seed", "verbose", "tensorboard_log", "device",
                 "_init_setup_model")
# constructor arguments whose string value is a zoo Python expression for a dict
EXPRESSION_KEYS = ("policy_kwargs", "replay_buffer_kwargs", "rollout_buffer_kwargs")
EXIT_INTERRUPTED = 128 + signal.SIGINT  # the shell's status for a process ended by Ctrl-C


def fail(message: str) -> None:
    """End the script with one line on stderr (exit status 1)."""
    raise SystemExit(f"train.py: error: {message}")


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
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise SystemExit(f"error: {flag} {pair!r}: the value is not valid YAML") from None
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                pass
        out[key] = value
    return out


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends an argument's default to its help unless the help already states it."""

    def _get_help_string(self, action):
        if "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                     formatter_class=HelpFormatter)
    parser.add_argument("--algo", default=None, choices=sorted(ALGOS),
                        help=f"RL algorithm (default: {DEFAULT_ALGO})")
    parser.add_argument("--env", default=None, help=f"registered env id (default: {DEFAULT_ENV})")
    parser.add_argument("--n-timesteps", type=int, default=None,
                        help="training steps (default: n_timesteps of the hyperparameter file); "
                             "with --resume, the total to reach")
    parser.add_argument("--seed", type=int, default=0, help="seed of training, model and envs")
    parser.add_argument("--n-envs", type=int, default=None,
                        help="parallel training envs (default: n_envs of the hyperparameter file)")
    parser.add_argument("--env-kwargs", nargs="*", metavar="KEY:VALUE",
                        help="env keyword arguments, e.g. n_particles:5 max_force:2.0")
    parser.add_argument("--hyperparams", nargs="*", metavar="KEY:VALUE",
                        help="override hyperparameters, e.g. learning_rate:1e-3 n_epochs:5")
    parser.add_argument("-conf", "--conf-file", type=Path, default=None,
                        help="hyperparameter file in rl-baselines3-zoo's format (default: the "
                             "package's particle_gym/hyperparams/<algo>.yml)")
    parser.add_argument("--resume", type=Path, default=None, metavar="RUN",
                        help="continue the run folder RUN (its final_model.zip and statistics, "
                             "e.g. after Ctrl-C) in a new run folder, to its n_timesteps")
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

    for name, low in (("n_timesteps", 1), ("n_envs", 1), ("eval_episodes", 1),
                      ("final_episodes", 1), ("gif_steps", 0), ("num_threads", 1), ("seed", 0)):
        value = getattr(args, name)
        if value is not None and value < low:
            parser.error(f"--{name.replace('_', '-')} must be >= {low}, got {value}")
    if args.resume is not None:
        given = [flag for flag, value in (("--algo", args.algo), ("--env", args.env),
                                          ("--n-envs", args.n_envs),
                                          ("--env-kwargs", args.env_kwargs),
                                          ("--hyperparams", args.hyperparams),
                                          ("--conf-file", args.conf_file)) if value is not None]
        if given:
            parser.error(f"--resume continues a run with its own configuration; it takes no "
                         f"{', '.join(given)}")
        if not (args.resume / "config.yml").is_file():
            parser.error(f"--resume must be a run folder written by agents/train.py (with "
                         f"config.yml), got {str(args.resume)!r}")
        return args
    args.algo = args.algo or DEFAULT_ALGO
    args.env = args.env or DEFAULT_ENV
    if args.env not in gym.registry:
        ids = [i for i in gym.registry if i.startswith("particle_gym/")] or list(gym.registry)
        close = difflib.get_close_matches(args.env, list(gym.registry), n=1, cutoff=0.3)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        parser.error(f"unknown env id {args.env!r}.{hint} particle_gym ids: {', '.join(ids)}")
    if args.conf_file is not None and not args.conf_file.is_file():
        parser.error(f"--conf-file: no such file {str(args.conf_file)!r}")
    args.env_kwargs = parse_key_values(args.env_kwargs, "--env-kwargs")
    args.hyperparams = parse_key_values(args.hyperparams, "--hyperparams")
    return args


# --- hyperparameters -----------------------------------------------------------------------------


def load_hyperparams(algo: str, env_id: str, overrides: dict,
                     conf_file: Path | None = None) -> tuple[dict, bool]:
    """(the entry of ``env_id`` in the hyperparameter file, updated with ``overrides``; whether
    it is the file's ``default`` entry because ``env_id`` has none). The file is ``conf_file``
    or the package's ``particle_gym/hyperparams/<algo>.yml``. ``ValueError`` if the file is
    empty or malformed or has neither entry."""
    path = conf_file if conf_file is not None else zoo_format.path(algo)
    table = zoo_format.read_table(path)
    hp, used_default = zoo_format.entry(table, env_id, path)
    hp.update(overrides)
    return hp, used_default


class HyperparameterError(ValueError):
    """A bad hyperparameter: ``key`` and a message naming it, its value and what is valid."""

    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key = key


def _constructor_defaults(algo: type[BaseAlgorithm]) -> dict:
    """name -> default of the algorithm's constructor arguments the hyperparameters may set."""
    return {name: p.default for name, p in inspect.signature(algo.__init__).parameters.items()
            if name not in SET_BY_SCRIPT}


def _check_type(key: str, value, default, algo_name: str) -> None:
    """``value`` has the type of the constructor's ``default`` (bool, int or float; an int is a
    float too); arguments whose default is None or a string are not checked here."""
    want = None
    if isinstance(default, bool):
        ok, want = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        ok, want = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif isinstance(default, float):
        ok, want = isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
    if want is not None and not ok:
        raise HyperparameterError(key, f"{key} must be {want} ({algo_name}'s default is "
                                       f"{default!r}), got {value!r}")


def _expression_dict(key: str, value) -> dict:
    """A zoo expression string (or a mapping already) -> dict; ``HyperparameterError`` if not."""
    if isinstance(value, str):
        try:
            value = zoo_format.python_value(value, key)
        except ValueError as exc:
            raise HyperparameterError(key, str(exc)) from None
    if not isinstance(value, dict):
        raise HyperparameterError(key, f"{key} must be a dict such as \"dict(a=1)\", got {value!r}")
    return value


def model_kwargs(hp: dict, algo: type[BaseAlgorithm]) -> dict:
    """SB3 constructor kwargs of ``algo`` from a hyperparameter entry (the script's own keys
    stripped), every key and value checked: ``lin_<x>`` becomes a linear schedule, the zoo's
    expression strings become dicts and ``nn.<Name>`` torch classes.

    Raises:
        HyperparameterError: a key the algorithm does not take (with the closest one), a value of
            the wrong type, an expression that is not accepted, a zoo-only key.
    """
    defaults = _constructor_defaults(algo)
    kwargs = {}
    for key, value in hp.items():
        if key in SCRIPT_KEYS:
            continue
        if key in ZOO_ONLY_KEYS:
            raise HyperparameterError(key, f"{key} is an rl_zoo3 option that agents/train.py does "
                                           "not implement (python -m rl_zoo3.train reads it)")
        if key not in defaults:
            close = difflib.get_close_matches(key, list(defaults), n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise HyperparameterError(key, f"{key!r} is not an argument of {algo.__name__}{hint}; "
                                           f"its arguments: {', '.join(defaults)}")
        if key in zoo_format.SCHEDULE_KEYS and value is not None:
            try:
                value = zoo_format.schedule_value(key, value)
            except ValueError as exc:
                raise HyperparameterError(key, str(exc)) from None
        elif key in EXPRESSION_KEYS and value is not None:
            value = _expression_dict(key, value)
        else:
            _check_type(key, value, defaults[key], algo.__name__)
        kwargs[key] = value
    activation = (kwargs.get("policy_kwargs") or {}).get("activation_fn")
    if activation is not None and not (isinstance(activation, type)
                                       and issubclass(activation, torch.nn.Module)):
        raise HyperparameterError(
            "policy_kwargs", "policy_kwargs activation_fn must be a torch.nn class such as "
            f"nn.Tanh (write policy_kwargs as a string, \"dict(activation_fn=nn.Tanh)\"), got "
            f"{activation!r}")
    return kwargs


def normalize_kwargs(hp: dict) -> dict | None:
    """``VecNormalize`` kwargs of ``hp["normalize"]`` as the zoo reads it: false/absent -> None;
    true -> {}; a mapping, or a string of one (``"{'norm_obs': True, 'norm_reward': False}"``)
    -> its options. ``gamma`` is the algorithm's, if the entry has one."""
    normalize = hp.get("normalize", False)
    if isinstance(normalize, str):
        normalize = _expression_dict("normalize", normalize)
    if normalize is False or normalize is None:
        return None
    if normalize is True:
        kwargs = {}
    elif isinstance(normalize, dict):
        kwargs = dict(normalize)
        allowed = [n for n in inspect.signature(VecNormalize.__init__).parameters
                   if n not in ("self", "venv", "training")]
        unknown = [k for k in kwargs if k not in allowed]
        if unknown:
            raise HyperparameterError("normalize", f"normalize: {unknown} not VecNormalize "
                                                   f"options; options: {', '.join(allowed)}")
    else:
        raise HyperparameterError("normalize", "normalize must be true, false or a dict of "
                                               f"VecNormalize options, got {normalize!r}")
    if "gamma" in hp:
        kwargs["gamma"] = hp["gamma"]
    return kwargs


def script_settings(hp: dict, args: argparse.Namespace) -> tuple[int, int, str, dict]:
    """(n_timesteps, n_envs, policy, env kwargs) from the entry and the command line (which wins),
    checked; ``HyperparameterError`` naming the key otherwise."""
    n_timesteps = args.n_timesteps if args.n_timesteps is not None else hp.get("n_timesteps")
    if (isinstance(n_timesteps, bool) or not isinstance(n_timesteps, (int, float))
            or n_timesteps < 1 or n_timesteps != int(n_timesteps)):
        raise HyperparameterError("n_timesteps", f"n_timesteps must be a whole number >= 1, got "
                                                 f"{n_timesteps!r}")
    n_envs = args.n_envs if args.n_envs is not None else hp.get("n_envs", 1)
    if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
        raise HyperparameterError("n_envs", f"n_envs must be an integer >= 1, got {n_envs!r}")
    algo = ALGOS[args.algo]
    policy = hp.get("policy", "MlpPolicy")
    if policy not in algo.policy_aliases:
        raise HyperparameterError("policy", f"policy must be one of {list(algo.policy_aliases)} "
                                            f"for {algo.__name__}, got {policy!r}")
    env_kwargs = hp.get("env_kwargs") or {}
    if not isinstance(env_kwargs, dict):
        raise HyperparameterError("env_kwargs", f"env_kwargs must be a mapping, got {env_kwargs!r}")
    return int(n_timesteps), n_envs, policy, {**env_kwargs, **args.env_kwargs}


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
                 vec_normalize: VecNormalize | None = None, obs_dtype=np.float32) -> dict:
    """One episode in each of ``n_episodes`` envs seeded ``seed, seed + 1, ...``.

    Args:
        policy: a SB3 model (deterministic actions) or None for uniform random actions (the
            action space is seeded with ``seed`` too, so the random baseline is reproducible).
        vec_normalize: the model's observation statistics (frozen); applied to what the policy
            sees, never to the rewards reported.
        obs_dtype: of the observations the policy sees: float32 (what train.py trains on) or
            float64 (the single env's, what rl_zoo3 trains on).

    Returns:
        dict of (n_episodes,) arrays: ``returns`` (raw episode return), ``lengths``, ``successes``
        (``info["is_success"]`` at the episode's last step).
    """
    venv = make_vec_env(env_id, n_envs=n_episodes, seed=seed, obs_dtype=obs_dtype, **env_kwargs)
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


@dataclass
class Setup:
    """Everything a run needs, built and checked before the run folder exists."""

    algo: str
    env_id: str
    env_kwargs: dict
    hp: dict                 # the entry as recorded in config.yml (n_timesteps, n_envs resolved)
    n_timesteps: int         # the total to reach (counted from 0, also when resuming)
    n_envs: int
    norm_kwargs: dict | None
    env: VecEnv
    eval_env: VecEnv
    model: BaseAlgorithm
    source: str              # where the hyperparameters came from, for config.yml
    resumed_from: Path | None = None


def _origin(key: str, args: argparse.Namespace, source: str) -> str:
    if key in ("n_timesteps", "n_envs") and getattr(args, key) is not None:
        return f"--{key.replace('_', '-')} {getattr(args, key)}"
    if key in (args.hyperparams or {}):
        return f"--hyperparams {key}:{args.hyperparams[key]}"
    return source


def prepare(args: argparse.Namespace) -> Setup:
    """Read and check the hyperparameters, then build the envs and the model: a bad value of any
    of them ends the script here, with one line naming it, before anything is written."""
    if args.resume is not None:
        return prepare_resume(args)
    path = args.conf_file if args.conf_file is not None else zoo_format.path(args.algo)
    try:
        hp, used_default = load_hyperparams(args.algo, args.env, args.hyperparams, args.conf_file)
    except ValueError as exc:
        fail(str(exc))
    entry_name = zoo_format.DEFAULT_ENTRY if used_default else args.env
    source = f"{path} [{entry_name}]"
    if used_default:
        print(f"{args.env} has no entry in {path}: using its {zoo_format.DEFAULT_ENTRY!r} "
              "hyperparameters")
    algo = ALGOS[args.algo]
    try:
        n_timesteps, n_envs, policy, env_kwargs = script_settings(hp, args)
        norm_kwargs = normalize_kwargs(hp)
        kwargs = model_kwargs(hp, algo)
    except HyperparameterError as exc:
        fail(f"{_origin(exc.key, args, source)}: {exc}")
    hp.update(n_timesteps=n_timesteps, n_envs=n_envs)  # config.yml records what ran

    # envs: training on seeds seed.., periodic evaluation on seed + 1000.., final on seed + 10000..
    try:
        env = make_env(args.env, n_envs, args.seed, env_kwargs, norm_kwargs, training=True)
        eval_env = make_env(args.env, min(args.eval_episodes, 10), args.seed + 1000, env_kwargs,
                            norm_kwargs, training=False)
    except (ValueError, TypeError) as exc:
        fail(f"env keyword arguments {env_kwargs}: {exc}")
    try:
        model = algo(policy, env, seed=args.seed, verbose=args.verbose,
                     tensorboard_log=args.tensorboard_log, **kwargs)
    except (ValueError, TypeError, AssertionError, KeyError) as exc:
        fail(f"{algo.__name__} refused the hyperparameters of {source} "
             f"(with overrides {args.hyperparams or 'none'}): {type(exc).__name__}: {exc}")
    return Setup(args.algo, args.env, env_kwargs, hp, n_timesteps, n_envs, norm_kwargs, env,
                 eval_env, model, source)


def prepare_resume(args: argparse.Namespace) -> Setup:
    """The Setup of ``--resume RUN``: RUN's configuration, model and statistics."""
    run = args.resume
    config = yaml.safe_load((run / "config.yml").read_text())
    model_path, stats_path = run / "final_model.zip", run / "vecnormalize.pkl"
    if not model_path.is_file():
        fail(f"--resume {run}: no final_model.zip there (a run saves it at its end or on Ctrl-C)")
    args.algo, args.env = config["algo"], config["env"]
    hp = dict(config["hyperparams"])
    n_timesteps = args.n_timesteps if args.n_timesteps is not None else config["n_timesteps"]
    n_envs, env_kwargs = config["n_envs"], config["env_kwargs"]
    norm_kwargs = normalize_kwargs(hp)
    if norm_kwargs is not None and not stats_path.is_file():
        fail(f"--resume {run}: the run used VecNormalize but has no vecnormalize.pkl")
    venv = make_env(args.env, n_envs, args.seed, env_kwargs, None, training=True)
    env = VecNormalize.load(str(stats_path), venv) if norm_kwargs is not None else venv
    eval_env = make_env(args.env, min(args.eval_episodes, 10), args.seed + 1000, env_kwargs,
                        norm_kwargs, training=False)
    model = ALGOS[args.algo].load(model_path, env=env, tensorboard_log=args.tensorboard_log,
                                  verbose=args.verbose)
    if model.num_timesteps >= n_timesteps:
        fail(f"--resume {run}: the model already has {model.num_timesteps} of the "
             f"{n_timesteps} steps (--n-timesteps sets a larger total)")
    hp.update(n_timesteps=n_timesteps)
    print(f"resuming {run} at step {model.num_timesteps:,} of {n_timesteps:,}")
    return Setup(args.algo, args.env, env_kwargs, hp, n_timesteps, n_envs, norm_kwargs, env,
                 eval_env, model, config.get("hyperparams_source", str(run)), resumed_from=run)


def save_model(model: BaseAlgorithm, run_dir: Path) -> list[Path]:
    """``final_model.zip`` (+ ``vecnormalize.pkl`` if the model normalises) in ``run_dir``; a
    second Ctrl-C while they are written is ignored, so neither file is left half-written."""
    in_main_thread = threading.current_thread() is threading.main_thread()  # signal's condition
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if in_main_thread else None
    try:
        paths = [run_dir / "final_model.zip"]
        model.save(paths[0])
        vec_normalize = model.get_vec_normalize_env()
        if vec_normalize is not None:
            paths.append(run_dir / "vecnormalize.pkl")
            vec_normalize.save(str(paths[1]))
    finally:
        if in_main_thread:
            signal.signal(signal.SIGINT, previous)
    return paths


def report_interrupt(model: BaseAlgorithm, run_dir: Path, n_timesteps: int,
                     seconds: float) -> None:
    """After Ctrl-C in ``learn``: save the model, record the step, print what to do next."""
    paths = save_model(model, run_dir)
    step = int(model.num_timesteps)
    with open(run_dir / "interrupted.yml", "w") as f:
        yaml.safe_dump({"timesteps": step, "n_timesteps": n_timesteps,
                        "learn_seconds": round(seconds, 1)}, f, sort_keys=False)
    print(f"\ninterrupted (Ctrl-C) at step {step:,} of {n_timesteps:,}; saved the model at "
          f"that step: {', '.join(map(str, paths))}")
    others = [p for p in (run_dir / "best_model" / "best_model.zip", run_dir / "checkpoints")
              if p.exists()]
    if others:
        print(f"also there: {', '.join(map(str, others))}")
    print(f"evaluate it: python agents/evaluate.py {run_dir}")
    print(f"resume it:   python agents/train.py --resume {run_dir}")


def main(argv: list[str] | None = None) -> Path:
    start = time.perf_counter()
    args = parse_args(argv)
    torch.set_num_threads(args.num_threads)
    setup = prepare(args)
    model, n_envs = setup.model, setup.n_envs

    env_name = setup.env_id.split("/")[-1]
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = Path(args.log_folder) / f"{env_name}_{setup.algo}_{args.seed}_{stamp}"
    run_dir.mkdir(parents=True, exist_ok=False)
    config = {"algo": setup.algo, "env": setup.env_id, "seed": args.seed,
              "n_timesteps": setup.n_timesteps, "n_envs": n_envs, "env_kwargs": setup.env_kwargs,
              "hyperparams": setup.hp, "hyperparams_source": setup.source,
              "eval_freq": args.eval_freq, "eval_episodes": args.eval_episodes,
              "command": " ".join(["python", "agents/train.py", *sys.argv[1:]])
              if argv is None else " ".join(["train.main", *argv])}
    if setup.resumed_from is not None:
        config.update(resumed_from=str(setup.resumed_from),
                      resumed_at_timesteps=int(model.num_timesteps))
    with open(run_dir / "config.yml", "w") as f:
        yaml.safe_dump(config, f, sort_keys=False)
    print(f"run folder: {run_dir}")

    callbacks = []
    if args.eval_freq > 0:
        best_dir = run_dir / "best_model"
        # EvalCallback counts calls, one per vectorised step of n_envs env steps
        callbacks.append(EvalCallback(
            setup.eval_env, n_eval_episodes=args.eval_episodes,
            eval_freq=max(args.eval_freq // n_envs, 1), log_path=str(run_dir),
            best_model_save_path=str(best_dir), deterministic=True, verbose=args.verbose,
            callback_on_new_best=SaveVecNormalizeCallback(best_dir)))
    if args.save_freq > 0:
        callbacks.append(CheckpointCallback(
            save_freq=max(args.save_freq // n_envs, 1), save_path=str(run_dir / "checkpoints"),
            name_prefix="model", save_vecnormalize=True))
    progress = None if args.no_progress_bar else ProgressBarCallback()
    if progress is not None:
        callbacks.append(progress)

    learn_start = time.perf_counter()
    print(f"training {type(model).__name__} for {setup.n_timesteps - model.num_timesteps:,} steps "
          f"(Ctrl-C stops and saves)", flush=True)
    try:
        model.learn(total_timesteps=setup.n_timesteps - model.num_timesteps, callback=callbacks,
                    reset_num_timesteps=setup.resumed_from is None)
    except KeyboardInterrupt:
        if progress is not None and getattr(progress, "pbar", None) is not None:
            progress.pbar.close()
        report_interrupt(model, run_dir, setup.n_timesteps, time.perf_counter() - learn_start)
        setup.env.close()
        setup.eval_env.close()
        raise SystemExit(EXIT_INTERRUPTED) from None
    learn_seconds = time.perf_counter() - learn_start

    save_model(model, run_dir)
    vec_normalize = model.get_vec_normalize_env()
    algo = ALGOS[setup.algo]
    if (run_dir / "evaluations.npz").exists():
        plot_learning_curve(run_dir / "evaluations.npz", run_dir / "learning_curve.png",
                            f"{algo.__name__} on {env_name}, seed {args.seed}")

    final_seed = args.seed + 10_000
    trained = run_episodes(setup.env_id, setup.env_kwargs, args.final_episodes, final_seed, model,
                           vec_normalize)
    random = run_episodes(setup.env_id, setup.env_kwargs, args.final_episodes, final_seed)
    if args.gif_steps > 0:
        save_gif(run_dir / "agent.gif", setup.env_id, setup.env_kwargs, model, vec_normalize,
                 args.gif_steps, final_seed)
    setup.env.close()
    setup.eval_env.close()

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
    try:
        main()
    except KeyboardInterrupt:  # before training started or after the model was saved
        print("\ninterrupted (Ctrl-C)", file=sys.stderr)
        raise SystemExit(EXIT_INTERRUPTED) from None
