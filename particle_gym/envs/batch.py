"""The chain tasks, written once over a batch of systems.

A ``ChainBatch`` owns one :class:`~particle_gym.physics.system.ParticleSystem` of ``num_envs``
chains and the task logic (reset distribution, control mapping, observation, reward, episode end)
as array code over the batch axis. The single Gymnasium env is a batch of one
(``envs/chain.py``); the native vector env is a batch of N (``envs/vector.py``). There is no
second copy of the dynamics or of a reward.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from particle_gym.physics import INTEGRATORS, ModelBuilder, ParticleSystem, kernels
from particle_gym.physics import system as physics_system
from particle_gym.physics.substeps import auto_substeps
from particle_gym.physics.validation import (
    check_choice,
    check_int,
    check_nonnegative,
    check_positive,
    check_real,
)

RENDER_MODES = ("human", "rgb_array")


class InvalidArgumentError(ValueError, TypeError):
    """An unknown or out-of-range keyword argument. A ``ValueError`` (and, for an unknown
    name, what Python would raise anyway, a ``TypeError``)."""


@dataclass(frozen=True)
class ChainParams:
    """Keyword arguments every chain env accepts; validated once in ``__post_init__``.

    See the Arguments table in each env's docstring for meaning and units.
    """

    n_particles: int = 4
    dim: int = 2
    particle_mass: float = 0.1
    spring_stiffness: float = 100.0
    spring_damping: float = 0.5
    rest_length: float = 0.2
    gravity: float = 9.81
    drag: float = 0.05
    restitution: float = 0.8
    box_size: float | tuple = 2.0
    ctrl_dt: float = 0.05
    substeps: int | str = 3
    integrator: str = "rk4"
    max_force: float = 1.5
    actuated: str = "all"
    reset_noise_scale: float = 0.05

    def __post_init__(self):
        check_int("n_particles", self.n_particles, 2, 1000)
        check_choice("dim", self.dim, (2, 3))
        check_positive("particle_mass", self.particle_mass)
        check_nonnegative("spring_stiffness", self.spring_stiffness)
        check_nonnegative("spring_damping", self.spring_damping)
        check_positive("rest_length", self.rest_length)
        check_nonnegative("gravity", self.gravity)
        check_nonnegative("drag", self.drag)
        check_real("restitution", self.restitution, 0.0, 1.0)
        box = self.box_size
        if np.isscalar(box):
            box = (box,) * self.dim
        try:
            box = tuple(float(b) for b in box)
        except (TypeError, ValueError) as exc:
            raise InvalidArgumentError(
                f"box_size must be {self.dim} positive lengths (m), got {self.box_size!r}") from exc
        if len(box) != self.dim or not all(math.isfinite(b) and b > 0 for b in box):
            raise InvalidArgumentError(
                f"box_size must be {self.dim} positive finite lengths (m), got {self.box_size!r}")
        object.__setattr__(self, "box_size", box)
        chain_length = (self.n_particles - 1) * self.rest_length
        if chain_length >= box[0]:
            raise InvalidArgumentError(
                f"rest_length * (n_particles - 1) must be < box_size[0] = {box[0]:g} m so the "
                "chain "
                f"starts straight inside the box, got {chain_length:g} m")
        check_positive("ctrl_dt", self.ctrl_dt)
        if self.substeps != "auto":
            try:
                check_int("substeps", self.substeps, 1, 100_000)
            except ValueError:
                raise InvalidArgumentError(
                    f"substeps must be an integer in [1, 100000] or 'auto', got {self.substeps!r}"
                ) from None
        check_choice("integrator", self.integrator, INTEGRATORS)
        check_nonnegative("max_force", self.max_force)
        check_choice("actuated", self.actuated, ("head", "all"))
        check_nonnegative("reset_noise_scale", self.reset_noise_scale)

    @classmethod
    def from_kwargs(cls, **kwargs):
        """Build from keyword arguments; an unknown name raises ``InvalidArgumentError``."""
        names = [f.name for f in dataclasses.fields(cls)]
        for key in kwargs:
            if key not in names:
                close = difflib.get_close_matches(key, names, n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise InvalidArgumentError(
                    f"{key!r} is not an argument of {cls.__name__.removesuffix('Params')}"
                    f"{hint} Valid arguments: {', '.join(names)}")
        try:
            return cls(**kwargs)
        except ValueError as exc:
            raise InvalidArgumentError(str(exc)) from None


class ChainBatch:
    """``num_envs`` spring-linked chains in a box, stepped by one compiled call.

    The chain: particles 0..n-1, damped springs between neighbours, gravity along -y, viscous
    drag, and the 2 d walls of the box ``[-w/2, w/2] x [0, h] (x [-D/2, D/2])``.

    Subclasses define the task: ``_reset_task``, ``_task_observation``, ``_reward``.
    """

    params_class = ChainParams

    def __init__(self, num_envs: int, params: ChainParams):
        self.params = p = params
        self.num_envs = num_envs
        d = p.dim
        half = np.array(p.box_size) / 2.0
        self.box_lower = -half
        self.box_upper = half.copy()
        self.box_lower[1] = 0.0
        self.box_upper[1] = p.box_size[1]
        self.builder = b = ModelBuilder(dim=d)
        # straight horizontal chain centred on x = 0 at the middle height (reset moves it)
        x_start = (np.arange(p.n_particles) - (p.n_particles - 1) / 2.0) * p.rest_length
        for xi in x_start:
            pos = np.zeros(d)
            pos[0] = xi
            pos[1] = p.box_size[1] / 2.0
            b.add_particle(pos, mass=p.particle_mass)
        for i in range(p.n_particles - 1):
            b.add_spring(i, i + 1, p.spring_stiffness, p.spring_damping, p.rest_length)
        if p.gravity > 0:
            g = np.zeros(d)
            g[1] = -p.gravity
            b.add_gravity(g)
        if p.drag > 0:
            b.add_drag(p.drag)
        b.add_box(self.box_lower, self.box_upper, p.restitution)
        self.model = b.finalize()

        self.actuated_index = np.arange(p.n_particles if p.actuated == "all" else 1)
        self.n_actuated = len(self.actuated_index)
        self.action_dim = self.n_actuated * d
        # substeps="auto": the fewest that keep the integrator stable on this scene (issue 6)
        if p.substeps == "auto":
            try:
                self.substeps = auto_substeps(self.model, p.integrator, p.ctrl_dt)
            except ValueError as exc:
                raise InvalidArgumentError(str(exc)) from None
        else:
            self.substeps = p.substeps
        self.h = p.ctrl_dt / self.substeps
        self.speed_limit = self._speed_limit()
        self.system = ParticleSystem(self.model, num_envs, p.integrator)
        self.single_action_space = spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)
        # Finite bounds: positions stay in the box (collisions), speeds stay <= speed_limit
        # (a faster state is diverged and is never returned).
        low, high = self._observation_bounds()
        self.single_observation_space = spaces.Box(low, high, dtype=np.float64)
        # step buffers, allocated once
        self._action_shape = (num_envs, self.action_dim)
        self._x_before = np.empty_like(self.system.x)
        self._v_before = np.empty_like(self.system.v)
        self.last_action = np.zeros(self._action_shape)
        self._contacts = np.zeros(num_envs, dtype=np.int64)
        self._diverged = np.zeros(num_envs, dtype=np.bool_)
        self._energy = np.zeros((num_envs, 3))
        self.energy_budget = np.zeros(num_envs)
        self.energy_slack = self._energy_slack()
        # read at construction, so a changed physics.system.PARALLEL_MIN_ENVS takes effect
        self._parallel = num_envs >= physics_system.PARALLEL_MIN_ENVS
        self._step_kernel = self._pick_step_kernel()

    # --- limits ----------

    def _speed_limit(self) -> float:
        """Speed (m/s) beyond which a state is called diverged.

        a_max bounds the acceleration the forces can give a particle anywhere in the box:
        gravity + control + a spring stretched across the box diagonal L, on both sides. A particle
        accelerated at a_max across the box reaches sqrt(2 a_max L); we allow 10 times that.
        """
        p = self.params
        diag = float(np.linalg.norm(p.box_size))
        a_max = (p.gravity + p.max_force / p.particle_mass
                 + 2 * p.spring_stiffness * diag / p.particle_mass)
        return 10.0 * math.sqrt(2.0 * a_max * diag) + 1.0

    def _pick_step_kernel(self):
        if self._parallel:
            return kernels.control_and_advance_batch_parallel
        return kernels.control_and_advance_batch

    def __getstate__(self):
        # numba dispatchers pickle as code and would recompile without the cache: drop and re-pick
        state = self.__dict__.copy()
        del state["_step_kernel"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._step_kernel = self._pick_step_kernel()

    def _energy_slack(self) -> float:
        """J: allowance over the energy budget for integration error. The work of lifting the
        whole chain the box height plus one box diagonal of control work (and 1 mJ)."""
        p = self.params
        diag = float(np.linalg.norm(p.box_size))
        return (p.n_particles * p.particle_mass * p.gravity * p.box_size[1]
                + self.n_actuated * p.max_force * diag + 1e-3)

    def _observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.params.n_particles
        vmax = np.full(n * self.params.dim, self.speed_limit)
        low = [np.tile(self.box_lower, n), -vmax, self._task_bounds()[0]]
        high = [np.tile(self.box_upper, n), vmax, self._task_bounds()[1]]
        return np.concatenate(low), np.concatenate(high)

    def _task_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(0), np.zeros(0)

    # --- task hooks ----------

    def _check_options(self, options: dict | None) -> None:
        """Validate reset ``options`` before anything is changed (raise ``ValueError``)."""

    def _reset_task(self, env_index: int, rng: np.random.Generator, options: dict | None):
        """Draw the task state (e.g. a target) of one env after its chain was reset."""

    def _task_observation(self) -> np.ndarray:
        return np.zeros((self.num_envs, 0))

    def _reward(self, action: np.ndarray):
        """Return (reward (num_envs,), terminated (num_envs,), info dict of (num_envs,) arrays)."""
        raise NotImplementedError

    # --- the batch API used by both envs ----------

    def initial_chain(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """A random starting chain (x, v), each (n, d): the straight chain at ``start_height``
        plus uniform noise of half-width ``reset_noise_scale`` (m on x, m/s on v)."""
        p = self.params
        x = self.model.initial_position.copy()
        x[:, 1] = self.start_height
        s = p.reset_noise_scale
        x += rng.uniform(-s, s, size=x.shape)
        v = rng.uniform(-s, s, size=x.shape)
        x = np.clip(x, self.box_lower, self.box_upper)
        return x, v

    start_height = 0.1

    def reset_env(self, env_index: int, rng: np.random.Generator, options: dict | None = None):
        """Reset one env in place from its own random stream ``rng``."""
        self._check_options(options)
        x, v = self.initial_chain(rng)
        self.system.x[env_index] = x
        self.system.v[env_index] = v
        self.system.t[env_index] = 0.0
        self.last_action[env_index] = 0.0
        self._reset_task(env_index, rng, options)
        self._restart_energy_budget(env_index)

    def _restart_energy_budget(self, env_index: int) -> None:
        sys, i = self.system, env_index
        kernels.batch_energy(sys.x[i:i + 1], sys.v[i:i + 1], sys._params, self._energy[i:i + 1])
        self.energy_budget[i] = self._energy[i].sum()

    def check_action(self, action, single: bool = False) -> np.ndarray:
        """``action`` as a (num_envs, action_dim) float64 array (clipping happens in the step).

        ``single``: the action of a single env, shape (action_dim,), for a batch of one.
        Raises ``ValueError`` on a wrong shape or a non-finite entry; nothing is changed then.
        """
        a = np.asarray(action, dtype=np.float64)
        want = (self.action_dim,) if single else self._action_shape
        if a.shape != want:
            raise ValueError(f"action must have shape {want}, got shape {a.shape}")
        if single:
            a = a.reshape(self._action_shape)
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {action!r}")
        return a

    def step(self, action: np.ndarray):
        """Apply ``action`` (num_envs, action_dim), clipped to [-1, 1], advance ctrl_dt, score.

        One compiled call (``physics.kernels.control_and_advance_batch``) maps the action to
        control forces, runs the integrator with collisions, and puts a system that turned
        non-finite, too fast or too energetic back to its state before the step, reporting it
        ``diverged`` (and terminated).
        Returns (obs, reward, terminated, info), each leading with the batch axis.
        """
        p = self.params
        sys = self.system
        self._step_kernel(sys._method, sys.x, sys.v, sys.t, sys.control, action,
                          self.actuated_index, p.max_force, self.h, self.substeps, sys._params,
                          sys._walls, sys._scratch, sys._lane_scratch, self.speed_limit,
                          self.energy_slack,
                          self._x_before, self._v_before, self.last_action, self._contacts,
                          self._diverged, self._energy, self.energy_budget)
        reward, terminated, info = self._reward(self.last_action)
        diverged = self._diverged.copy()
        info["energy"] = self._energy.sum(axis=1)
        info["n_contacts"] = self._contacts.copy()
        info["diverged"] = diverged
        return self.observe(), reward, terminated | diverged, info

    def observe(self) -> np.ndarray:
        """(num_envs, obs_dim): positions, velocities, then the task's entries."""
        b = self.num_envs
        sys = self.system
        return np.concatenate(
            [sys.x.reshape(b, -1), sys.v.reshape(b, -1), self._task_observation()], axis=1)

    def reset_info(self) -> dict:
        """Info of a reset: ``energy`` (J) and the ``substeps`` per step in use."""
        return {"energy": self._energy.sum(axis=1),
                "substeps": np.full(self.num_envs, self.substeps)}

    # --- state access (the handout's get/set state, per env) ----------

    def get_state(self, env_index: int) -> tuple[np.ndarray, np.ndarray]:
        return self.system.x[env_index].copy(), self.system.v[env_index].copy()

    def set_state(self, env_index: int, x, v) -> None:
        """Set env ``env_index``'s chain; x, v (n, d) finite, x inside the box (checked)."""
        shape = self.system.x.shape[1:]
        xs = np.asarray(x, dtype=np.float64)
        vs = np.asarray(v, dtype=np.float64)
        for name, arr in (("x", xs), ("v", vs)):
            if arr.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got shape {arr.shape}")
            if not np.isfinite(arr).all():
                raise ValueError(f"{name} must be finite, got {arr!r}")
        if np.any(xs < self.box_lower) or np.any(xs > self.box_upper):
            raise ValueError(
                f"x must lie inside the box [{self.box_lower}, {self.box_upper}] m, got {xs!r}")
        self.system.x[env_index] = xs
        self.system.v[env_index] = vs
        self._restart_energy_budget(env_index)


@dataclass(frozen=True)
class ChainReachParams(ChainParams):
    """ChainReach arguments: the chain contract plus the reach task's own."""

    success_radius: float = 0.1
    ctrl_cost_weight: float = 0.05

    def __post_init__(self):
        super().__post_init__()
        check_positive("success_radius", self.success_radius)
        check_nonnegative("ctrl_cost_weight", self.ctrl_cost_weight)


class ReachBatch(ChainBatch):
    """Bring the last particle (the tail) to a target drawn at reset inside the box."""

    params_class = ChainReachParams

    def __init__(self, num_envs: int, params: ChainReachParams):
        super().__init__(num_envs, params)
        self.target = np.zeros((num_envs, params.dim))
        margin = 0.1 * np.array(params.box_size)
        self.target_low = self.box_lower + margin
        self.target_high = self.box_upper - margin

    def _check_options(self, options):
        if options and "target" in options:
            try:
                target = np.asarray(options["target"], dtype=np.float64)
            except (TypeError, ValueError):
                target = np.full(self.params.dim + 1, np.nan)  # rejected below
            if target.shape != (self.params.dim,) or not np.isfinite(target).all():
                raise ValueError(f"options['target'] must be {self.params.dim} finite numbers (m), "
                                 f"got {options['target']!r}")
            if np.any(target < self.box_lower) or np.any(target > self.box_upper):
                raise ValueError(f"options['target'] must lie inside the box "
                                 f"[{self.box_lower}, {self.box_upper}] m, got {target}")

    def _reset_task(self, env_index, rng, options):
        # the draw happens even when a target is given, so the random stream stays in step
        target = rng.uniform(self.target_low, self.target_high)
        if options and "target" in options:
            target = np.asarray(options["target"], dtype=np.float64)
        self.target[env_index] = target

    def _task_bounds(self):
        size = np.array(self.params.box_size)
        return (np.concatenate([self.box_lower, -size]), np.concatenate([self.box_upper, size]))

    def _tail_offset(self):
        return self.target - self.system.x[:, -1, :]

    def _task_observation(self):
        return np.concatenate([self.target, self._tail_offset()], axis=1)

    def _reward(self, action):
        p = self.params
        distance = self.distance()
        reward_distance = -distance
        reward_ctrl = -p.ctrl_cost_weight * (action ** 2).sum(axis=1)
        success = distance < p.success_radius
        info = {"distance": distance, "is_success": success,
                "reward_distance": reward_distance, "reward_ctrl": reward_ctrl}
        return reward_distance + reward_ctrl, success, info

    def distance(self):
        """(num_envs,) m, tail-to-target distance."""
        return np.sqrt((self._tail_offset() ** 2).sum(axis=1))


@dataclass(frozen=True)
class ChainBounceParams(ChainParams):
    """ChainBounce arguments: the chain contract plus the bounce task's own."""

    max_force: float = 0.5
    target_height: float = 1.5
    start_height: float = 0.5
    ctrl_cost_weight: float = 0.01
    restitution: float = 0.85

    def __post_init__(self):
        super().__post_init__()
        check_real("target_height", self.target_height, 0.0, self.box_size[1], low_open=True)
        check_real("start_height", self.start_height, 0.0, self.box_size[1])
        check_nonnegative("ctrl_cost_weight", self.ctrl_cost_weight)


class BounceBatch(ChainBatch):
    """Pump the chain's bounces off the floor until its centre of mass reaches a target height.

    The control force is too weak to lift the chain (by default max_force = 0.5 N < the 0.98 N
    weight of a particle), so height can only be gained by bouncing: pushing along the velocity
    adds energy on every flight and the floor's restitution returns most of it.
    """

    params_class = ChainBounceParams

    def __init__(self, num_envs: int, params: ChainBounceParams):
        super().__init__(num_envs, params)
        self.start_height = params.start_height
        self.reached = np.zeros(num_envs, dtype=np.bool_)
        self.mass_fraction = self.model.particle_mass / self.model.particle_mass.sum()

    def _reset_task(self, env_index, rng, options):
        self.reached[env_index] = False

    def _task_bounds(self):
        p = self.params
        return (np.array([0.0, -self.speed_limit, 0.0]),
                np.array([p.box_size[1], self.speed_limit, p.box_size[1]]))

    def com(self):
        """(num_envs, d) centre of mass (m) and its velocity (m/s)."""
        w = self.mass_fraction[None, :, None]
        return (w * self.system.x).sum(axis=1), (w * self.system.v).sum(axis=1)

    def apex_height(self):
        """Height (m) the centre of mass would reach in free flight: y + max(v_y, 0)^2 / (2 g)."""
        (x, v), g = self.com(), self.params.gravity
        rise = np.maximum(v[:, 1], 0.0) ** 2 / (2.0 * g) if g > 0 else 0.0
        return x[:, 1] + rise

    def _task_observation(self):
        x, v = self.com()
        return np.stack([x[:, 1], v[:, 1],
                         np.full(self.num_envs, self.params.target_height)], axis=1)

    def _reward(self, action):
        p = self.params
        x, _ = self.com()
        apex = np.minimum(self.apex_height(), p.box_size[1])
        reward_height = apex / p.target_height
        reward_ctrl = -p.ctrl_cost_weight * (action ** 2).sum(axis=1)
        self.reached |= x[:, 1] >= p.target_height
        info = {"height": x[:, 1], "apex_height": apex, "is_success": self.reached.copy(),
                "reward_height": reward_height, "reward_ctrl": reward_ctrl}
        return reward_height + reward_ctrl, np.zeros(self.num_envs, dtype=np.bool_), info
