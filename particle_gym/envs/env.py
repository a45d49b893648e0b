"""The single Gymnasium env of any task: a view of a batch of one (``envs/batch.py``)."""

from __future__ import annotations

import numbers

import gymnasium as gym
import numpy as np

from particle_gym.envs.batch import RENDER_MODES, Batch
from particle_gym.envs.params import InvalidArgumentError
from particle_gym.envs.scene import Scene


def check_render_mode(render_mode, modes=RENDER_MODES):
    if render_mode is not None and render_mode not in modes:
        raise InvalidArgumentError(
            f"render_mode must be None or one of {list(modes)}, got {render_mode!r}")
    return render_mode


def real_array(name: str, value) -> np.ndarray:
    """``value`` as a numeric array (float64 unless it already is a real array); one that is not
    real numbers (None, a string, complex numbers) raises ``InvalidArgumentError`` (a
    ``ValueError`` and ``TypeError``) naming ``name``."""
    if isinstance(value, np.ndarray) and value.dtype.kind in "fiub":
        return value
    try:
        array = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"{name} must be an array of real numbers, got {value!r}") \
            from exc
    if array.dtype.kind not in "fiub":
        raise InvalidArgumentError(f"{name} must be an array of real numbers, got {value!r} "
                                   f"(dtype {array.dtype})")
    return array.astype(np.float64)


def as_action(action) -> np.ndarray:
    """``action`` as a numeric array (see :func:`real_array`)."""
    return real_array("action", action)


def check_seed(seed) -> int | None:
    """``seed`` as an int >= 0 (a numpy integer too), or None; anything else raises
    ``InvalidArgumentError`` naming it (where Gymnasium would raise its own ``Error``)."""
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise InvalidArgumentError(f"seed must be None or an integer in [0, inf), got {seed!r}")
    return int(seed)


class ParticleEnv(gym.Env):
    """A Gymnasium env of ``task`` (the task's docstring is its documentation page).

    Args:
        task: a :class:`~particle_gym.envs.task.Task` subclass or its "module:Class" path
            (``gym.make`` passes the registered one).
        scene: a :class:`~particle_gym.envs.scene.Scene` to run the task on instead of the
            task's default scene (whose arguments are then not accepted).
        render_mode: None, ``"rgb_array"`` or ``"human"``.
        **kwargs: the env's arguments (the Arguments table of the task's page).

    Attributes:
        batch: the :class:`~particle_gym.envs.batch.Batch` of one env this env is a view of.
        task: the task instance (``batch.task``).
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 20}

    def __init__(self, task, scene: Scene | None = None, render_mode: str | None = None,
                 **kwargs):
        self.render_mode = check_render_mode(render_mode)
        self.batch = Batch(task, 1, kwargs, scene=scene)
        self.task = self.batch.task
        self.params = self.batch.params
        self.action_space = self.batch.single_action_space
        self.observation_space = self.batch.single_observation_space
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.batch.env_params.ctrl_dt}
        self._renderer = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        # both checked before reseeding: a refused reset changes nothing
        seed = check_seed(seed)
        self.batch.check_options(options)
        super().reset(seed=seed)
        self.batch.reset_env(0, self.np_random, options)
        if self.render_mode == "human":
            self.render()
        return self.batch.observe()[0], {k: v[0] for k, v in self.batch.reset_info().items()}

    def step(self, action):
        obs, reward, terminated, info = self.batch.step_single(as_action(action))
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, False, info

    def get_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of (x, v), each (n_particles, dim) float64, m and m/s."""
        return self.batch.get_state(0)

    def set_state(self, x, v) -> None:
        """Set positions x (m) and velocities v (m/s), each (n_particles, dim): finite, x inside
        the box, every particle's speed |v_i| <= ``batch.speed_limit`` (a faster state would be
        outside ``observation_space``); checked before anything changes."""
        xs, vs = real_array("x", x), real_array("v", v)
        self.batch.set_state(0, xs, vs)  # shapes, finiteness, the box, speeds

    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "render() was called without a render_mode; pass render_mode='rgb_array' or "
                "'human' to gym.make")
            return None
        if self._renderer is None:
            from particle_gym.envs.rendering import Renderer

            self._renderer = Renderer(self.batch, self.render_mode, self.metadata["render_fps"])
        return self._renderer.render(0)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
