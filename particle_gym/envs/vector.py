"""Native Gymnasium vector envs: the whole batch in one compiled call per step.

``gym.make_vec("particle_gym/ChainReach-v0", num_envs=N)`` returns a :class:`ChainReachVectorEnv`.
Each sub-environment i has its own random stream: ``reset(seed=s)`` seeds env i with ``s + i``, so
the vector env reproduces, bitwise and through episode ends, N single envs reset with seeds
``s, s+1, ..., s+N-1`` and fed the same actions.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from particle_gym.envs.batch import (
    RENDER_MODES,
    BounceBatch,
    ChainBatch,
    InvalidArgumentError,
    ReachBatch,
)
from particle_gym.envs.chain import check_render_mode
from particle_gym.physics.validation import check_int


def merge_infos(step_info: dict, step_mask: np.ndarray, other: dict, other_mask: np.ndarray):
    """Vector-form infos (``key`` -> (num_envs,) array, ``_key`` -> mask) of two sources.

    Values of ``other`` replace those of ``step_info`` where ``other_mask`` is set.
    """
    out = {}
    for key, value in step_info.items():
        out[key] = value
        out["_" + key] = step_mask.copy()
    for key, value in other.items():
        if key in out:
            merged = out[key].copy()
            merged[other_mask] = value[other_mask]
            out[key] = merged
            out["_" + key] = out["_" + key] | other_mask
        else:
            out[key] = value
            out["_" + key] = other_mask.copy()
    return out


VALID_AUTORESET = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)


class ChainVectorEnv(VectorEnv):
    """A batch of ``num_envs`` chain envs stepped together; takes the single env's arguments.

    Args:
        num_envs: number of sub-environments.
        max_episode_steps: truncation length (``gym.make_vec`` passes the registered value);
            None: never truncate.
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` (Gymnasium's default: the step after an
            episode ends resets that env and returns reward 0) or ``AutoresetMode.SAME_STEP``
            (the ending step returns the new episode's first observation, with the last one in
            ``info["final_obs"]`` and its info in ``info["final_info"]``). Strings accepted.
        render_mode: None or ``"rgb_array"``: ``render()`` returns a tuple of frames, one per
            sub-environment (each ``(H, W, 3)`` uint8).
        **kwargs: the chain arguments of the single env (see its docstring).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20,
                "autoreset_mode": AutoresetMode.NEXT_STEP}
    batch_class: type[ChainBatch] = ChainBatch

    def __init__(self, num_envs: int = 1, max_episode_steps: int | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 render_mode: str | None = None, **kwargs):
        self.num_envs = check_int("num_envs", num_envs, 1)
        if max_episode_steps is not None:
            max_episode_steps = check_int("max_episode_steps", max_episode_steps, 1)
        self.max_episode_steps = max_episode_steps
        try:
            self.autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            self.autoreset_mode = None
        if self.autoreset_mode not in VALID_AUTORESET:
            raise InvalidArgumentError(
                f"autoreset_mode must be one of {[m.value for m in VALID_AUTORESET]}, "
                f"got {autoreset_mode!r}")
        if render_mode == "human":
            raise InvalidArgumentError(
                "render_mode must be None or 'rgb_array' for a vector env, got 'human'")
        self.render_mode = check_render_mode(render_mode)
        params = self.batch_class.params_class.from_kwargs(**kwargs)
        self.batch = self.batch_class(self.num_envs, params)
        self.single_action_space = self.batch.single_action_space
        self.single_observation_space = self.batch.single_observation_space
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.metadata = {**self.metadata, "render_fps": 1.0 / params.ctrl_dt,
                         "autoreset_mode": self.autoreset_mode}
        self._rngs: list[np.random.Generator] = []
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=np.bool_)
        self._renderer = None

    @property
    def params(self):
        return self.batch.params

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        """Reset every sub-environment. ``seed``: an int s seeds env i with s + i; a list gives
        one seed (or None) per env; None keeps the current streams (fresh ones the first time)."""
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or a list of {self.num_envs} seeds, "
                                 f"got {len(seeds)} seeds")
        self.batch._check_options(options)  # before reseeding: a refused reset changes nothing
        super().reset(seed=seeds[0])
        if not self._rngs:
            self._rngs = [None] * self.num_envs
        for i, s in enumerate(seeds):
            if s is not None or self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random(s)
        for i in range(self.num_envs):
            self.batch.reset_env(i, self._rngs[i], options)
        self._elapsed[:] = 0
        self._needs_reset[:] = False
        info = self.batch.reset_info()
        return self.batch.observe(), merge_infos({}, self._needs_reset, info,
                                                 np.ones(self.num_envs, np.bool_))

    def _reset_envs(self, mask: np.ndarray) -> None:
        for i in np.flatnonzero(mask):
            self.batch.reset_env(i, self._rngs[i])
        self._elapsed[mask] = 0

    def step(self, actions):
        if not self._rngs:
            raise gym.error.ResetNeeded("call reset() before step()")
        obs, reward, terminated, info = self.batch.step(actions)
        self._elapsed += 1
        truncated = (self._elapsed >= self.max_episode_steps) if self.max_episode_steps else (
            np.zeros(self.num_envs, dtype=np.bool_))
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            resetting = self._needs_reset
            if resetting.any():
                # these envs ended last step: this step starts their next episode instead
                self._reset_envs(resetting)
                obs = self.batch.observe()
                reward[resetting] = 0.0
                terminated[resetting] = False
                truncated[resetting] = False
                infos = merge_infos(info, ~resetting, self.batch.reset_info(), resetting)
            else:
                infos = merge_infos(info, ~resetting, {}, resetting)
            self._needs_reset = terminated | truncated
        else:  # SAME_STEP
            done = terminated | truncated
            infos = merge_infos(info, ~done, {}, done)
            if done.any():
                final_obs = np.full(self.num_envs, None, dtype=object)
                for i in np.flatnonzero(done):
                    final_obs[i] = obs[i].copy()
                final_info = merge_infos(info, done, {}, done)
                self._reset_envs(done)
                obs = self.batch.observe()
                infos = merge_infos(info, ~done, self.batch.reset_info(), done)
                infos["final_obs"] = final_obs
                infos["_final_obs"] = done.copy()
                infos["final_info"] = final_info
                infos["_final_info"] = done.copy()
        return obs, reward, terminated, truncated, infos

    def get_state(self, env_index: int):
        """Copies of (x, v) of sub-environment ``env_index``, each (n_particles, dim)."""
        return self.batch.get_state(env_index)

    def set_state(self, env_index: int, x, v):
        self.batch.set_state(env_index, x, v)

    def render(self):
        """A tuple of ``num_envs`` frames (H, W, 3) uint8 in ``rgb_array`` mode."""
        if self.render_mode is None:
            gym.logger.warn("render() was called without a render_mode; pass "
                            "render_mode='rgb_array' to gym.make_vec")
            return None
        if self._renderer is None:
            from particle_gym.envs.rendering import ChainRenderer

            self._renderer = ChainRenderer(self.batch, "rgb_array", self.metadata["render_fps"])
        return tuple(self._renderer.render(i) for i in range(self.num_envs))

    def close_extras(self, **kwargs):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class ChainReachVectorEnv(ChainVectorEnv):
    """Native vector env of :class:`~particle_gym.envs.chain.ChainReachEnv`."""

    batch_class = ReachBatch


class ChainBounceVectorEnv(ChainVectorEnv):
    """Native vector env of :class:`~particle_gym.envs.chain.ChainBounceEnv`."""

    batch_class = BounceBatch


__all__ = ["ChainBounceVectorEnv", "ChainReachVectorEnv", "ChainVectorEnv", "RENDER_MODES"]
