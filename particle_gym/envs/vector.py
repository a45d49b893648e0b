"""The native Gymnasium vector env of any task: the whole batch in one compiled call per step.

``gym.make_vec(id, num_envs=N)`` returns a :class:`ParticleVectorEnv`. It follows the
conventions of Gymnasium's ``SyncVectorEnv`` over N single envs, which it reproduces bitwise
(tests/test_vector.py):

* sub-environment i has its own random stream: ``reset(seed=s)`` seeds env i with ``s + i`` (a
  list gives one seed or None per env), and ``np_random_seed`` / ``np_random`` are the per-env
  seeds / generators, as Sync returns them;
* the three autoreset modes: NEXT_STEP (Gymnasium's default: the step after an episode ends
  resets that env and returns reward 0), SAME_STEP (the ending step returns the new episode's
  first observation, the last one in ``info["final_obs"]`` and its info in
  ``info["final_info"]``) and DISABLED (ended envs are reset by the user with
  ``reset(options={"reset_mask": mask})``);
* infos in vector form: ``key`` -> (num_envs,) array and ``_key`` -> the mask of the envs that
  have it, a key present exactly when some env's info has it.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from particle_gym.envs.batch import RENDER_MODES, Batch
from particle_gym.envs.env import as_action, check_render_mode, real_array
from particle_gym.envs.params import InvalidArgumentError, integer


def _merge(infos: dict, values: dict, mask: np.ndarray) -> dict:
    """Add per-env ``values`` (key -> (num_envs,) array) for the envs of ``mask`` to the
    vector-form ``infos``, as Gymnasium's ``VectorEnv._add_info`` does env by env."""
    if not mask.any():
        return infos
    for key, value in values.items():
        if key in infos:
            infos[key] = np.where(mask, value, infos[key])
            infos["_" + key] = infos["_" + key] | mask
        else:
            infos[key] = np.where(mask, value, np.zeros((), dtype=value.dtype))
            infos["_" + key] = mask.copy()
    return infos


def _check_seed(seed) -> int | None:
    if seed is None:
        return None
    try:
        return integer("seed", seed, 0)
    except InvalidArgumentError:
        raise InvalidArgumentError(f"each seed must be None or an integer >= 0, got {seed!r}") \
            from None


class ParticleVectorEnv(VectorEnv):
    """A batch of ``num_envs`` envs of ``task`` stepped together; takes the single env's
    arguments.

    Args:
        task: a Task subclass or its "module:Class" path (``gym.make_vec`` passes it).
        num_envs: number of sub-environments.
        max_episode_steps: truncation length (``gym.make_vec`` passes the registered value);
            None: never truncate.
        autoreset_mode: an ``AutoresetMode`` or its value (see the module docstring).
        render_mode: None, ``"rgb_array"`` (``render()`` returns a tuple of frames, one per
            sub-environment, each ``(H, W, 3)`` uint8) or ``"human"`` (one window tiling the
            first sub-environments, drawn by every reset and step; ``render()`` returns None).
        scene: a :class:`~particle_gym.envs.scene.Scene` instead of the task's default.
        **kwargs: the env's arguments (the Arguments table of the task's page).
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 20,
                "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, task, num_envs: int = 1, max_episode_steps: int | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 render_mode: str | None = None, scene=None, **kwargs):
        self._renderer = None  # first: close() must work on a half-built env
        self.num_envs = integer("num_envs", num_envs, 1)
        if max_episode_steps is not None:
            max_episode_steps = integer("max_episode_steps", max_episode_steps, 1)
        self.max_episode_steps = max_episode_steps
        try:
            self.autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise InvalidArgumentError(
                f"autoreset_mode must be one of {[m.value for m in AutoresetMode]}, got "
                f"{autoreset_mode!r}") from None
        self.render_mode = check_render_mode(render_mode)
        self.batch = Batch(task, self.num_envs, kwargs, scene=scene)
        self.task = self.batch.task
        self.params = self.batch.params
        self.single_action_space = self.batch.single_action_space
        self.single_observation_space = self.batch.single_observation_space
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.batch.env_params.ctrl_dt,
                         "autoreset_mode": self.autoreset_mode}
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self._seeds: list[int | None] = [None] * self.num_envs
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)
        self._ended = np.zeros(self.num_envs, dtype=np.bool_)  # episode over, not yet reset
        self._started = False
        self._renderer = None

    # --- seeding ---------------------------------------------------------------------------------

    @property
    def np_random_seed(self) -> tuple[int, ...]:
        """Each sub-environment's seed (-1 where it is unknown), as ``SyncVectorEnv`` gives."""
        for i in range(self.num_envs):
            if self._rngs[i] is None:
                self._rngs[i], self._seeds[i] = seeding.np_random()
        return tuple(-1 if s is None else s for s in self._seeds)

    @property
    def np_random(self) -> tuple[np.random.Generator, ...]:
        """Each sub-environment's random generator."""
        self.np_random_seed  # noqa: B018 - creates the missing ones
        return tuple(self._rngs)

    # --- reset and step --------------------------------------------------------------------------

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        """Reset every sub-environment, or those of ``options["reset_mask"]`` (a (num_envs,)
        bool array). ``seed``: an int s seeds env i with s + i; a list gives one seed (or None)
        per env; None keeps the current streams (fresh ones the first time). Everything is
        checked before anything changes."""
        n = self.num_envs
        if seed is None:
            seeds = [None] * n
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [_check_seed(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise InvalidArgumentError(f"seed must be an int or a list of {n} seeds, got "
                                           f"{len(seeds)} seeds")
            seeds = [_check_seed(s) for s in seeds]
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is None:
            mask = np.ones(n, dtype=np.bool_)
        elif not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (n,)
                  and mask.any()):
            raise InvalidArgumentError(f"options['reset_mask'] must be a bool numpy array of "
                                       f"shape ({n},) with at least one True, got {mask!r}")
        elif not self._started and not mask.all():
            raise InvalidArgumentError("the first reset must reset every env: call reset() "
                                       "without a reset_mask first")
        self.batch.check_options(options or None)
        for i in np.flatnonzero(mask):
            if seeds[i] is not None or self._rngs[i] is None:
                self._rngs[i], self._seeds[i] = seeding.np_random(seeds[i])
        self._reset_envs(mask, options or None)
        self._ended[mask] = False
        self._started = True
        if self.render_mode == "human":
            self.render()
        return self.batch.observe(), _merge({}, self.batch.reset_info(), mask)

    def _reset_envs(self, mask: np.ndarray, options: dict | None = None) -> None:
        """Reset the envs of ``mask`` from their own random streams, in one batch call."""
        envs = np.flatnonzero(mask)
        self.batch.reset_envs(envs, [self._rngs[i] for i in envs], options)
        self._elapsed[mask] = 0

    def step(self, actions):
        if not self._started:
            raise gym.error.ResetNeeded("call reset() before step()")
        raw, actions = actions, as_action(actions)
        if actions.ndim == 0:  # SyncVectorEnv cannot iterate over it either: a TypeError
            raise InvalidArgumentError(
                f"actions must be an array of shape {self.action_space.shape} (one action per "
                f"env), got the scalar {raw!r}")
        if self.autoreset_mode == AutoresetMode.DISABLED and self._ended.any():
            ended = np.flatnonzero(self._ended).tolist()
            raise gym.error.ResetNeeded(
                f"envs {ended} ended (autoreset_mode=DISABLED): reset them with "
                "reset(options={'reset_mask': mask}) before the next step")
        obs, reward, terminated, info = self.batch.step(actions)
        self._elapsed += 1
        truncated = (self._elapsed >= self.max_episode_steps) if self.max_episode_steps else (
            np.zeros(self.num_envs, dtype=np.bool_))
        done = terminated | truncated
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            resetting = self._ended
            infos = _merge({}, info, ~resetting)
            if resetting.any():
                # these envs ended last step: this step starts their next episode instead
                self._reset_envs(resetting)
                obs = self.batch.observe()
                reward[resetting] = 0.0
                terminated[resetting] = False
                truncated[resetting] = False
                done = terminated | truncated
                infos = _merge(infos, self.batch.reset_info(), resetting)
        elif self.autoreset_mode == AutoresetMode.SAME_STEP:
            infos = _merge({}, info, ~done)
            if done.any():
                final_obs = np.full(self.num_envs, None, dtype=object)
                for i in np.flatnonzero(done):
                    final_obs[i] = obs[i].copy()
                final_info = _merge({}, info, done)
                self._reset_envs(done)
                obs = self.batch.observe()
                infos = _merge(infos, self.batch.reset_info(), done)
                infos["final_obs"] = final_obs
                infos["_final_obs"] = done.copy()
                infos["final_info"] = final_info
                infos["_final_info"] = done.copy()
        else:  # DISABLED
            infos = _merge({}, info, np.ones(self.num_envs, dtype=np.bool_))
        self._ended = done
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, infos

    # --- state access and drawing -----------------------------------------------------------------

    def _env_index(self, env_index) -> int:
        """``env_index`` as an index in [0, num_envs): an integer in [-num_envs, num_envs - 1],
        negative ones counted from the end, else ``InvalidArgumentError`` (a ``ValueError``)
        naming it."""
        return integer("env_index", env_index, -self.num_envs, self.num_envs - 1) % self.num_envs

    def get_state(self, env_index: int):
        """Copies of (x, v) of sub-environment ``env_index`` (an integer in [-num_envs,
        num_envs - 1]), each (n_particles, dim) float64, m and m/s."""
        return self.batch.get_state(self._env_index(env_index))

    def set_state(self, env_index: int, x, v):
        """Set sub-environment ``env_index``'s positions x (m) and velocities v (m/s), each
        (n_particles, dim), and restart its energy budget from them.

        ``env_index`` in [-num_envs, num_envs - 1] (negative counts from the end); x finite and
        inside the box; v finite with every particle's speed ``|v_i| <= speed_limit`` (a faster
        state is one the divergence guard calls diverged, and outside ``observation_space``).
        Everything is checked before anything is written: a refused call changes nothing.
        """
        self.batch.set_state(self._env_index(env_index), real_array("x", x), real_array("v", v))

    def render(self):
        """``rgb_array``: a tuple of ``num_envs`` frames (H, W, 3) uint8. ``human``: one window
        tiling the first sub-environments (None is returned)."""
        if self.render_mode is None:
            gym.logger.warn("render() was called without a render_mode; pass "
                            "render_mode='rgb_array' or 'human' to gym.make_vec")
            return None
        if self._renderer is None:
            from particle_gym.envs.rendering import Renderer

            self._renderer = Renderer(self.batch, self.render_mode, self.metadata["render_fps"])
        if self.render_mode == "human":
            return self._renderer.render_tiled()
        return tuple(self._renderer.render(i) for i in range(self.num_envs))

    def close_extras(self, **kwargs):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
