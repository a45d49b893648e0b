"""The Task interface: what the agent sees and is paid for, apart from what is simulated.

A task is one class (one module, plus one registration line in ``particle_gym/registration.py``)
that says:

* ``Params``: a dataclass of its own arguments (declared with :func:`~particle_gym.envs.params.arg`:
  unit, range, meaning; the env checks them and the docs table is generated from them), and
  ``defaults``, the shared arguments whose default it changes;
* ``scene``: the scene it runs on by default (a function from the scene's params to a
  :class:`~particle_gym.envs.scene.Scene`; the chain in a box unless said otherwise);
* ``info``: its named reward terms and info entries (name, dtype), written per env into a
  structured array by its compiled scoring function, so every info dict is built from names;
* ``reset_env``: the starting state of one env (and the task's own state, e.g. a target; and
  ``start_time``, its clock), and ``options``, the reset options it accepts;
* ``observation_bounds``: the bounds of its own observation entries (after positions and
  velocities, which every task observes first);
* ``scoring``: the compiled function, and its arguments, that writes observations, rewards,
  termination and info after every step;
* ``energy_slack``: what the divergence guard allows beyond the energy the forces can supply
  (the work of the control and of the scene's winds is counted by the guard itself);
* ``draw``: its markers on a rendered frame (a target, a line).

The class's docstring is the env's documentation page; its ``## Arguments`` section is generated
(``{arguments}`` in the docstring is replaced by the table of every argument of the env).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from particle_gym.envs.params import EnvParams, InvalidArgumentError, Params, arguments_table
from particle_gym.envs.scene import ChainSceneParams, Scene, chain_scene
from particle_gym.physics.jit import LANE_FLAGS, kernel

# The outputs every task writes per env per step; the task's own ``info`` entries go between
# ``terminated`` and ``is_success`` (info dicts list them first).
LEADING_OUTPUTS = (("reward", np.float64), ("terminated", np.bool_))
COMMON_INFO = (("is_success", np.bool_), ("energy", np.float64), ("n_contacts", np.int64),
               ("n_impacts", np.int64), ("n_resting", np.int64), ("n_fixes", np.int64),
               ("diverged", np.bool_))


@dataclass(frozen=True)
class NoParams(Params):
    """A task without arguments of its own."""


class Task:
    """Base class of the tasks; see the module docstring for what a subclass declares.

    An instance holds the task's per-env state for a batch of ``num_envs`` envs of ``scene``.

    Args:
        params: the task's own arguments (an instance of ``Params``).
        scene: the scene the batch simulates.
        env: the shared integration and control arguments.
        num_envs: batch size.

    Attributes:
        speed_limit: m/s beyond which a state is called diverged (``speed_limit``).
    """

    Params: type[Params] = NoParams
    defaults: dict = {}
    scene = staticmethod(chain_scene)
    scene_params: type[Params] | None = ChainSceneParams
    info: tuple = ()
    options: tuple[str, ...] = ()

    def __init__(self, params: Params, scene: Scene, env: EnvParams, num_envs: int):
        self.params = params
        self.scene = scene
        self.env = env
        self.num_envs = num_envs
        # m/s: a faster state is diverged (and never returned), so velocities are bounded by it
        self.speed_limit = speed_limit(scene, env.max_force)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.__doc__ and "{arguments}" in cls.__doc__:
            classes = [c for c in (cls.scene_params, EnvParams, cls.Params) if c is not None]
            table = arguments_table(classes, cls.defaults, extra_rows=[
                ("render_mode", "str or None", "None", "-", "None, \"rgb_array\", \"human\"",
                 "how render() draws")])
            indent = " " * 4
            cls.__doc__ = cls.__doc__.replace(
                "{arguments}", table.replace("\n", "\n" + indent))

    # --- what a subclass provides -----------------------------------------------------------------

    @classmethod
    def output_dtype(cls) -> np.dtype:
        """The structured dtype of one env's step results: reward, terminated, the task's
        ``info`` entries, then is_success, energy (J), n_contacts, n_impacts, n_resting,
        n_fixes, diverged."""
        return np.dtype([*LEADING_OUTPUTS, *cls.info, *COMMON_INFO])

    @classmethod
    def info_names(cls) -> tuple[str, ...]:
        """The keys of every step's info dict, in order."""
        return tuple(name for name, _ in (*cls.info, *COMMON_INFO))

    def check_options(self, options: dict | None) -> None:
        """Refuse unknown or bad reset ``options`` before anything changes (``ValueError``): None
        or a dict whose keys are among ``options``."""
        if options is not None and not isinstance(options, Mapping):
            known = ", ".join(repr(o) for o in self.options) or "none"
            raise InvalidArgumentError(f"options must be None or a dict (keys: {known}), got "
                                       f"{options!r}")
        if options:
            unknown = sorted(set(options) - set(self.options))
            if unknown:
                known = ", ".join(repr(o) for o in self.options) or "none"
                raise InvalidArgumentError(f"options has unknown key(s) {unknown}; "
                                           f"{type(self).__name__} accepts {known}")

    def reset_env(self, env: int, rng: np.random.Generator, options: dict | None,
                  x: np.ndarray, v: np.ndarray) -> None:
        """Write env ``env``'s starting positions ``x`` and velocities ``v`` (n, d) in place and
        draw the task's own state for it. Default: the scene's start plus uniform noise of
        half-width ``reset_noise_scale`` (m on x, m/s on v), positions clipped into the box."""
        s = self.env.reset_noise_scale
        x[:] = self.scene.model.particles.position
        x += rng.uniform(-s, s, size=x.shape)
        v[:] = rng.uniform(-s, s, size=x.shape)
        np.clip(x, self.scene.lower, self.scene.upper, out=x)

    def start_time(self, env: int, rng: np.random.Generator) -> float:
        """The time (s) env ``env`` starts at (the phase of a time-dependent force); 0."""
        return 0.0

    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of the task's own observation entries."""
        return np.zeros(0), np.zeros(0)

    def observe(self, batch) -> None:
        """Write every env's observation into ``batch.obs`` (after a reset)."""
        raise NotImplementedError

    def scoring(self, batch) -> tuple:
        """(compiled function, its arguments) that writes ``batch.obs`` and ``batch.out`` after
        a step; see :class:`~particle_gym.envs.batch.Batch` for the arrays."""
        raise NotImplementedError

    def energy_slack(self) -> float:
        """J the divergence guard allows above the energy the forces can supply: the work of
        lifting every particle across the box along gravity, plus a box diagonal of work by
        each actuated particle's largest force, plus 1 mJ."""
        scene = self.scene
        g = float(np.linalg.norm(scene.gravity))
        up = scene.gravity / g if g > 0 else np.zeros(scene.dim)
        height = float(abs((scene.upper - scene.lower) @ up))
        mass = float(scene.model.particles.mass.sum())
        return (mass * g * height + len(scene.actuated) * self.env.max_force * scene.diagonal
                + 1e-3)

    def draw(self, canvas, env: int) -> None:
        """Draw the task's markers for env ``env`` (see ``rendering.Canvas``)."""


class ChainTask(Task):
    """A task that starts the package's chain lying straight at ``start_height`` (m); on a scene
    of your own (``Scene.chain`` False) the particles start where its builder put them."""

    start_height = 0.1

    def reset_env(self, env, rng, options, x, v):
        s = self.env.reset_noise_scale
        x[:] = self.scene.model.particles.position
        if self.scene.chain:
            x[:, 1] = self.start_height
        x += rng.uniform(-s, s, size=x.shape)
        v[:] = rng.uniform(-s, s, size=x.shape)
        np.clip(x, self.scene.lower, self.scene.upper, out=x)


def uniform_in(rng: np.random.Generator, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """A point drawn uniformly from the box [low, high) (arrays of one shape): the very numbers
    ``rng.uniform(low, high)`` draws (numpy defines it as low + (high - low) U, U ~ [0, 1)
    drawn in order), without the broadcasting set-up that makes that call slow for arrays."""
    return low + (high - low) * rng.random(np.shape(low))


# --- compiled helpers every task's scoring uses -------------------------------------------------

# m: the collision pass moves a particle behind a wall back onto it, x' = x - ((x - P) . N) N,
# which in floating point can leave it an ulp of its overshoot outside (when x - P is not exact:
# a strong push in a small box). A coordinate at most this far outside the box is put exactly on
# the wall, in the state itself, so state and observation lie inside the box; a deeper one is a
# fault of the physics and is left for the tests to see.
WALL_ROUND_OFF = 1e-9


@kernel(**LANE_FLAGS)
def snap_onto_box(e, x, lower, upper) -> None:
    """Put every coordinate of env e's positions ``x`` (num_envs, n, d) m that lies at most
    WALL_ROUND_OFF outside the box ``lower``, ``upper`` (d,) m exactly onto the box face."""
    n, d = x.shape[1], x.shape[2]
    for i in range(n):
        for k in range(d):
            if lower[k] - WALL_ROUND_OFF <= x[e, i, k] < lower[k]:
                x[e, i, k] = lower[k]
            elif upper[k] < x[e, i, k] <= upper[k] + WALL_ROUND_OFF:
                x[e, i, k] = upper[k]


@kernel(**LANE_FLAGS)
def observe_particles(e, x, v, obs) -> int:
    """Row e of ``obs``: positions, then velocities, particle-major; returns the next column."""
    n, d = x.shape[1], x.shape[2]
    j = 0
    for i in range(n):
        for k in range(d):
            obs[e, j] = x[e, i, k]
            obs[e, n * d + j] = v[e, i, k]
            j += 1
    return 2 * n * d


@kernel(**LANE_FLAGS)
def control_cost(e, action, weight) -> float:
    """-weight * sum(action**2) of env e's clipped action."""
    squares = 0.0
    for j in range(action.shape[1]):
        squares += action[e, j] * action[e, j]
    return -weight * squares


@kernel(**LANE_FLAGS)
def record_common(e, step, out, success) -> None:
    """The entries every task reports: is_success, energy (J), n_contacts = n_impacts +
    n_resting (the wall contacts of the step: impacts and resting contacts), n_fixes (the
    walls' last line of defence), diverged."""
    row = out[e]
    row.is_success = success
    row.energy = step.energy[e, 0] + step.energy[e, 1] + step.energy[e, 2]
    row.n_contacts = step.contacts[e]
    row.n_impacts = step.impacts[e]
    row.n_resting = step.contacts[e] - step.impacts[e]
    row.n_fixes = step.fixes[e]
    row.diverged = step.diverged[e]


def speed_limit(scene: Scene, max_force: float) -> float:
    """Speed (m/s) beyond which a state is called diverged.

    a_max bounds the acceleration the forces can give a particle anywhere in the box: gravity,
    the largest control force on the lightest particle, and the springs at that particle
    stretched across the box diagonal L (at least two); a particle accelerated at a_max across
    the box reaches sqrt(2 a_max L); we allow 10 times that.
    """
    model = scene.model
    diag = scene.diagonal
    m = float(model.particles.mass.min())
    ks = 0.0
    if model.num_springs:
        per_particle = np.zeros(model.num_particles)
        np.add.at(per_particle, model.springs.ij.ravel(), np.repeat(model.springs.stiffness, 2))
        ks = max(2 * float(model.springs.stiffness.max()), float(per_particle.max()))
    g = float(np.linalg.norm(scene.gravity))
    a_max = g + max_force / m + ks * diag / m
    return 10.0 * math.sqrt(2.0 * a_max * diag) + 1.0
