"""Stable-Baselines3 ``VecEnv`` over the native batch: one compiled physics call per step.

Stable-Baselines3 cannot train on a Gymnasium ``VectorEnv`` directly: it has its own ``VecEnv``
API (SB3 issues #1608 and #1745), and wrapping our single env N times in SB3's ``DummyVecEnv``
pays a Python round trip per sub-environment per step. :class:`ChainSB3VecEnv` speaks SB3's API
over our native :class:`~particle_gym.envs.vector.ParticleVectorEnv` in ``SAME_STEP`` autoreset
mode, so each step is one call into the compiled core for the whole batch; the only per-environment
Python work is building the list of info dicts SB3's API requires and resetting the envs that
just ended::

    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from particle_gym.sb3 import make_vec_env

    env = VecNormalize(VecMonitor(make_vec_env("particle_gym/ChainReach-v0", n_envs=64, seed=0)))
    PPO("MlpPolicy", env).learn(100_000)

What it reproduces of ``DummyVecEnv([lambda: gym.make(env_id), ...])`` (pinned by
``tests/test_sb3.py``, step for step and through episode ends):

* ``step`` returns ``(obs, rewards, dones, infos)``; ``dones = terminated | truncated``; an env
  that is done is reset in the same step: ``obs[i]`` is its new episode's first observation and
  ``infos[i]["terminal_observation"]`` its last one. ``infos[i]["TimeLimit.truncated"]`` is
  ``truncated and not terminated`` (what SB3's buffers use to bootstrap past a time limit);
  the reset's info goes to ``self.reset_infos[i]``, as in ``DummyVecEnv``.
* ``infos`` is a list of ``num_envs`` dicts with the single env's keys (``distance``,
  ``is_success``, ``energy``, ``n_contacts``, ``n_impacts``, ``n_resting``, ``diverged``, ...)
  in the single env's order. The values are Python scalars (``float``, ``bool``, ``int``)
  rather than the single env's numpy scalars: equal, and cheaper to build for a large batch.
* rewards are float32 (SB3's ``DummyVecEnv`` buffer type), dones bool.
* ``seed(s)`` stores seeds ``s, s+1, ..., s+N-1`` that the next ``reset()`` passes to env
  0..N-1, then forgets (``DummyVecEnv`` semantics); a ``reset()`` without stored seeds continues
  each env's own random stream. ``set_options`` works the same way, but every env must get the
  same options (the native vector env takes one options dict per reset).

Observation dtype: float32 by default. The physics runs in float64 and the single env returns
float64, but SB3 feeds float32 to its networks, stores float32 in its rollout buffer and returns
float32 from ``VecNormalize``; casting once here halves the replay buffer of SAC and the copies
on the way. ``obs_dtype=np.float64`` returns the float64 observations unchanged (bitwise those of
the single env). ``terminal_observation`` has the same dtype as the observations.

Subprocesses. ``make_vec_env(..., vec_env_cls=SubprocVecEnv, start_method=...)`` returns SB3's
own ``SubprocVecEnv`` (or ``DummyVecEnv``) over ``n_envs`` single envs, one per worker process,
with the same seeding, observation dtype and time limit as the native adapter. It works with
every start method however the calling script imports the package: the workers build their env
from ``"particle_gym:<env_id>"``, Gymnasium's ``module:id`` form, which imports ``particle_gym``
in the worker before the id is looked up. (A ``spawn`` or ``forkserver`` worker starts a fresh
interpreter that re-imports the main script without running its ``if __name__ == "__main__":``
block, so an id registered only there is unknown to it: SB3's own ``make_vec_env`` then fails
with ``NamespaceNotFound`` in each worker and only ``ConnectionResetError`` or ``EOFError`` in
the main process.) One env is built, reset and stepped in the calling process first, so a bad
argument raises its ``ValueError`` there, and the workers load the compiled kernels from the
numba cache rather than each compiling them. One native batch in one process is much faster
than single envs in subprocesses for these envs (a step takes microseconds, a round trip to a
worker much longer); subprocesses are for code that needs SB3's own VecEnv classes.

Importing this module requires stable-baselines3 (``pip install "particle-gym[train]"``);
``import particle_gym`` does not import it.
"""

from __future__ import annotations

import functools
import multiprocessing
import warnings
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

try:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
    from stable_baselines3.common.vec_env.base_vec_env import (
        VecEnv,
        VecEnvIndices,
        VecEnvObs,
        VecEnvStepReturn,
    )
except ImportError as exc:  # pragma: no cover - exercised only without the extra installed
    raise ImportError(
        "particle_gym.sb3 requires stable-baselines3, which is not installed. Install the "
        "training extra: pip install \"particle-gym[train]\" (or pip install stable-baselines3)"
    ) from exc

import particle_gym  # noqa: F401  (registers the particle_gym/ ids)
from particle_gym.physics.validation import check_int

OBS_DTYPES = (np.float32, np.float64)
# single-env methods that act on one sub-environment: vector-env method taking env_index first
PER_ENV_METHODS = ("get_state", "set_state", "render")


def _check_obs_dtype(obs_dtype) -> np.dtype:
    try:
        dtype = np.dtype(obs_dtype)
    except TypeError:
        dtype = None
    if dtype not in [np.dtype(d) for d in OBS_DTYPES]:
        raise ValueError(f"obs_dtype must be one of ['float32', 'float64'], got {obs_dtype!r}")
    return dtype


def _same_options(a: dict, b: dict) -> bool:
    """``a == b`` for reset-options dicts whose values may be arrays."""
    if a.keys() != b.keys():
        return False
    for key in a:
        try:
            if not np.array_equal(np.asarray(a[key]), np.asarray(b[key])):
                return False
        except (TypeError, ValueError):
            if a[key] != b[key]:
                return False
    return True


def _masked_rows(info: dict, rows, skip=()) -> list[dict]:
    """Per-env dicts ``{key: info[key][i]}`` for each i in ``rows`` where ``info["_key"][i]``.

    ``info`` is a Gymnasium vector-form info dict (``key`` -> (num_envs,) array, ``_key`` -> mask).
    """
    out = []
    for i in rows:
        out.append({key: value[i].item() if isinstance(value, np.ndarray) else value[i]
                    for key, value in info.items()
                    if not key.startswith("_") and key not in skip and info["_" + key][i]})
    return out


class ChainSB3VecEnv(VecEnv):
    """SB3 ``VecEnv`` view of a native Gymnasium vector env in ``SAME_STEP`` autoreset mode.

    Build it with :func:`make_vec_env`. Sub-environment i is env i of the native batch; they all
    share one batch object, so attributes read with :meth:`get_attr` are common to every index.

    Args:
        vector_env: a :class:`~particle_gym.envs.vector.ParticleVectorEnv` (or any Gymnasium
            ``VectorEnv`` with ``Box`` spaces and ``metadata["autoreset_mode"] == SAME_STEP`` that
            accepts a list of per-env seeds in ``reset``).
        obs_dtype: ``np.float32`` (default, what SB3 computes in) or ``np.float64``.

    Attributes:
        vector_env: the wrapped native vector env.
        observation_space: the single env's ``Box`` with dtype ``obs_dtype``; observations are
            (num_envs, obs_dim).
        action_space: the single env's ``Box(-1, 1, (action_dim,), float32)``.
    """

    def __init__(self, vector_env: VectorEnv, obs_dtype=np.float32):
        if not isinstance(vector_env, VectorEnv):
            raise ValueError(f"vector_env must be a gymnasium.vector.VectorEnv, got {vector_env!r}")
        mode = vector_env.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(f"vector_env must use autoreset_mode=AutoresetMode.SAME_STEP (SB3 "
                             f"resets in the step that ends an episode), got {mode!r}")
        single_obs = vector_env.single_observation_space
        if not isinstance(single_obs, spaces.Box):
            raise ValueError(
                f"vector_env's single_observation_space must be a Box, got {single_obs}")
        self.vector_env = vector_env
        self.obs_dtype = _check_obs_dtype(obs_dtype)
        # float32 rounding is monotone, so an observation inside the float64 bounds stays inside
        # the rounded bounds
        observation_space = spaces.Box(single_obs.low.astype(self.obs_dtype),
                                       single_obs.high.astype(self.obs_dtype),
                                       dtype=self.obs_dtype)
        super().__init__(vector_env.num_envs, observation_space, vector_env.single_action_space)
        self.metadata = {**self.metadata, "render_fps": vector_env.metadata.get("render_fps", 30)}
        self._actions: np.ndarray | None = None

    # --- the SB3 VecEnv API -----------------------------------------------------------------------

    def reset(self) -> VecEnvObs:
        """Reset every env with the seeds / options stored by ``seed`` / ``set_options`` (then
        forgotten). Returns obs (num_envs, obs_dim); the infos go to ``self.reset_infos``."""
        options = self._options[0]
        if not all(_same_options(o, options) for o in self._options[1:]):
            raise ValueError("set_options: every env must get the same options (the native vector "
                             f"env takes one options dict per reset), got {self._options!r}")
        obs, info = self.vector_env.reset(seed=list(self._seeds), options=options or None)
        self.reset_infos = _masked_rows(info, range(self.num_envs))
        self._reset_seeds()
        self._reset_options()
        return obs.astype(self.obs_dtype)

    def step_async(self, actions: np.ndarray) -> None:
        """Store ``actions`` (num_envs, action_dim) for :meth:`step_wait`."""
        if actions is None:
            raise ValueError(f"actions must be an array of shape ({self.num_envs}, "
                             f"{self.action_space.shape[0]}), got None")
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        """One native batch step. Returns obs (num_envs, obs_dim) ``obs_dtype``, rewards
        (num_envs,) float32, dones (num_envs,) bool, and a list of num_envs info dicts."""
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async(actions)")
        actions, self._actions = self._actions, None
        obs, reward, terminated, truncated, info = self.vector_env.step(actions)
        dones = terminated | truncated
        # SB3 bootstraps the value past a time limit only, never past a true termination
        time_limit = truncated & ~terminated
        if dones.any():
            # envs that ended: their last step's info is in final_info, their reset's in info
            # (where the step's keys are missing altogether if every env ended)
            final_info = info["final_info"]
            keys = [k for k in final_info if not k.startswith("_")]
            columns = [np.where(dones, final_info[k], info[k]) if k in info else final_info[k]
                       for k in keys]
        else:
            keys = [k for k in info if not k.startswith("_")]
            columns = [info[k] for k in keys]
        names = [*keys, "TimeLimit.truncated"]
        rows = zip(*(c.tolist() for c in columns), time_limit.tolist(), strict=True)
        infos = [dict(zip(names, row, strict=True)) for row in rows]
        if dones.any():
            done_index = np.flatnonzero(dones)
            reset_rows = _masked_rows(info, done_index, skip=("final_obs", "final_info"))
            for i, reset_info in zip(done_index, reset_rows, strict=True):
                infos[i]["terminal_observation"] = np.asarray(info["final_obs"][i],
                                                              dtype=self.obs_dtype)
                self.reset_infos[i] = reset_info
        return obs.astype(self.obs_dtype), reward.astype(np.float32), dones, infos

    def close(self) -> None:
        self.vector_env.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One (H, W, 3) uint8 frame per env in ``rgb_array`` mode (else Nones and a warning)."""
        if self.render_mode != "rgb_array":
            warnings.warn(f"The render mode is {self.render_mode}, but get_images() needs "
                          "render_mode='rgb_array' (pass it to make_vec_env)", stacklevel=2)
            return [None] * self.num_envs
        return list(self.vector_env.render())

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """SB3's ``VecEnv.render``: the frames of :meth:`get_images` tiled into one image."""
        return super().render(mode=mode)

    # --- attribute and method access --------------------------------------------------------------

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """``[value] * len(indices)``: ``observation_space`` / ``action_space`` are this VecEnv's
        per-env spaces, anything else is read from the native vector env (e.g. ``render_mode``,
        ``params``, ``max_episode_steps``, ``spec``) and is shared by every env. Raises
        ``AttributeError`` for an unknown name."""
        index = list(self._get_indices(indices))
        if attr_name in ("observation_space", "action_space"):
            value = getattr(self, attr_name)
        else:
            value = getattr(self.vector_env, attr_name)
        return [value for _ in index]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the native vector env; it is shared, so ``indices`` must be None
        or every env (``ValueError`` otherwise)."""
        index = sorted(self._get_indices(indices))
        if index != list(range(self.num_envs)):
            raise ValueError(f"set_attr: the {self.num_envs} envs share one batch, so indices must "
                             f"be None or all of range({self.num_envs}), got {indices!r}")
        setattr(self.vector_env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                   **method_kwargs) -> list[Any]:
        """Call a single-env method on each env of ``indices``; one of ``get_state()`` ->
        (x, v), ``set_state(x, v)`` (each (n_particles, dim), m and m/s) and ``render()`` ->
        frame. Raises ``AttributeError`` for other names."""
        index = list(self._get_indices(indices))
        if method_name == "render":
            frames = self.get_images()
            return [frames[i] for i in index]
        if method_name not in PER_ENV_METHODS:
            raise AttributeError(f"env_method: method_name must be one of {list(PER_ENV_METHODS)} "
                                 f"(per-env methods of the native batch), got {method_name!r}")
        method = getattr(self.vector_env, method_name)
        return [method(i, *method_args, **method_kwargs) for i in index]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper],
                       indices: VecEnvIndices = None) -> list[bool]:
        """All False: no ``gym.Wrapper`` surrounds the sub-environments (the time limit is
        applied inside the native vector env; use ``VecMonitor``, not ``Monitor``)."""
        return [False for _ in self._get_indices(indices)]


def worker_env_id(env_id: str) -> str:
    """``env_id`` in Gymnasium's ``module:id`` form, ``"particle_gym:<env_id>"``, so that
    ``gym.make`` imports the package in whatever process it runs; an id that names its module
    already is returned as it is."""
    return env_id if ":" in env_id else f"particle_gym:{env_id}"


class CastObservation(gym.ObservationWrapper):
    """A single env's observations as ``dtype``, with the bounds of :class:`ChainSB3VecEnv`'s
    observation space (the float64 bounds rounded to ``dtype``)."""

    def __init__(self, env: gym.Env, dtype):
        super().__init__(env)
        self.dtype = np.dtype(dtype)
        space = env.observation_space
        self.observation_space = spaces.Box(space.low.astype(self.dtype),
                                            space.high.astype(self.dtype), dtype=self.dtype)

    def observation(self, observation):
        return np.asarray(observation, dtype=self.dtype)


def _make_single_env(env_id: str, obs_dtype: np.dtype, action_seed: int | None,
                     env_kwargs: dict) -> gym.Env:
    """A worker's env (module-level, so that a worker unpickles it by reference)."""
    env = gym.make(worker_env_id(env_id), **env_kwargs)
    if obs_dtype != env.observation_space.dtype:
        env = CastObservation(env, obs_dtype)
    if action_seed is not None:
        env.action_space.seed(action_seed)
    return env


def _check_vec_env_cls(vec_env_cls, start_method):
    sb3_classes = (DummyVecEnv, SubprocVecEnv)
    if vec_env_cls is not None and not (
            isinstance(vec_env_cls, type) and issubclass(vec_env_cls, sb3_classes)):
        raise ValueError(f"vec_env_cls must be None (one native batch), DummyVecEnv or "
                         f"SubprocVecEnv (or a subclass), got {vec_env_cls!r}")
    if start_method is None:
        return
    if vec_env_cls is None or not issubclass(vec_env_cls, SubprocVecEnv):
        raise ValueError(f"start_method is for vec_env_cls=SubprocVecEnv, got start_method="
                         f"{start_method!r} with vec_env_cls={vec_env_cls!r}")
    methods = multiprocessing.get_all_start_methods()
    if start_method not in methods:
        raise ValueError(f"start_method must be None or one of {methods}, got {start_method!r}")


def _sb3_vec_env(env_id: str, n_envs: int, seed: int | None, obs_dtype: np.dtype,
                 vec_env_cls: type, start_method: str | None, env_kwargs: dict) -> VecEnv:
    """SB3's ``vec_env_cls`` over ``n_envs`` single envs made from the module-form id."""
    # validate the arguments here, and load (or compile once) the kernels into the numba cache
    probe = _make_single_env(env_id, obs_dtype, None, env_kwargs)
    probe.reset(seed=0)
    probe.step(np.zeros(probe.action_space.shape, probe.action_space.dtype))
    probe.close()
    env_fns = [functools.partial(_make_single_env, env_id, obs_dtype,
                                 None if seed is None else seed + i, env_kwargs)
               for i in range(n_envs)]
    if issubclass(vec_env_cls, SubprocVecEnv):
        return vec_env_cls(env_fns, start_method=start_method)
    return vec_env_cls(env_fns)


def make_vec_env(env_id: str = "particle_gym/ChainReach-v0", n_envs: int = 8,
                 seed: int | None = None, max_episode_steps: int | None = None,
                 obs_dtype=np.float32, vec_env_cls: type | None = None,
                 start_method: str | None = None, **env_kwargs) -> VecEnv:
    """An SB3 ``VecEnv`` of ``n_envs`` envs ``env_id``: one native batch (default), or SB3's
    ``vec_env_cls`` over single envs that every worker process can build.

    The counterpart of ``stable_baselines3.common.env_util.make_vec_env(env_id, n_envs, seed)``:
    with a ``seed``, the first ``reset()`` seeds env i with ``seed + i`` and the action space is
    seeded with ``seed``.

    Args:
        env_id: a registered id with a native vector entry point (``particle_gym/ChainReach-v0``,
            ``particle_gym/ChainBounce-v0``).
        n_envs: number of environments, >= 1.
        seed: None, or an integer >= 0.
        max_episode_steps: truncation length in steps; None: the registered value (200), as for
            ``gym.make``.
        obs_dtype: ``np.float32`` (default) or ``np.float64``; see the module docstring.
        vec_env_cls: None (default): a :class:`ChainSB3VecEnv` over one native batch. SB3's
            ``SubprocVecEnv`` or ``DummyVecEnv`` (or a subclass): that class over ``n_envs``
            single envs ``gym.make("particle_gym:<env_id>")`` (see "Subprocesses" in the module
            docstring), seeded alike (env i's first reset with ``seed + i``, its action space
            with ``seed + i``, the VecEnv's with ``seed``); wrap it in ``VecMonitor`` as the
            native one (no ``Monitor`` is added).
        start_method: for ``SubprocVecEnv``: None (SB3's default: ``"forkserver"`` where
            available, else ``"spawn"``) or one of ``multiprocessing.get_all_start_methods()``.
        **env_kwargs: the single env's arguments (``render_mode``, ``n_particles``, ...).
    """
    n_envs = check_int("n_envs", n_envs, 1)
    obs_dtype = _check_obs_dtype(obs_dtype)
    if seed is not None:
        seed = check_int("seed", seed, 0)
    if max_episode_steps is not None:
        env_kwargs["max_episode_steps"] = check_int("max_episode_steps", max_episode_steps, 1)
    _check_vec_env_cls(vec_env_cls, start_method)
    if vec_env_cls is not None:
        env = _sb3_vec_env(env_id, n_envs, seed, obs_dtype, vec_env_cls, start_method, env_kwargs)
        if seed is not None:
            env.seed(seed)
            env.action_space.seed(seed)
        return env
    vector_env = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point",
                              autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs)
    env = ChainSB3VecEnv(vector_env, obs_dtype=obs_dtype)
    if seed is not None:
        env.seed(seed)
        env.action_space.seed(seed)
    return env


__all__ = ["CastObservation", "ChainSB3VecEnv", "make_vec_env", "worker_env_id"]
