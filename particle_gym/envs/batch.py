"""The chain tasks, written once over a batch of systems.

A ``ChainBatch`` owns one :class:`~particle_gym.physics.system.ParticleSystem` of ``num_envs``
chains and the task logic (reset distribution, control mapping, observation, reward, episode end)
over the batch axis: compiled loops over the envs write observation, reward and info into the
buffers ``obs`` and ``out``. The single Gymnasium env is a batch of one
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
from numba import njit

from particle_gym.physics import INTEGRATORS, ModelBuilder, ParticleSystem, kernels
from particle_gym.physics.substeps import auto_substeps
from particle_gym.physics.validation import (
    check_choice,
    check_int,
    check_nonnegative,
    check_positive,
    check_real,
)

RENDER_MODES = ("human", "rgb_array")

# Columns of ``ChainBatch.out`` (num_envs, OUT_TASK + len(task_info_names)), the per-env results
# of a step, written by the task's compiled scoring function: reward, terminated (0/1), the
# info entries every chain env has (energy J, wall contacts, diverged 0/1, is_success 0/1), then
# the task's own info entries.
OUT_REWARD, OUT_TERMINATED, OUT_ENERGY, OUT_CONTACTS, OUT_DIVERGED, OUT_SUCCESS = range(6)
OUT_TASK = 6


@njit(cache=True)
def _observe_chain(e, x, v, obs) -> int:
    """Row e of ``obs``: positions, then velocities, particle-major; returns the next column."""
    n, d = x.shape[1], x.shape[2]
    j = 0
    for i in range(n):
        for k in range(d):
            obs[e, j] = x[e, i, k]
            obs[e, n * d + j] = v[e, i, k]
            j += 1
    return 2 * n * d


@njit(cache=True)
def _score_chain(e, action, ctrl_cost_weight, contacts, diverged, energy, out) -> float:
    """The columns of ``out`` row e every chain env has; returns the control reward
    -ctrl_cost_weight * sum(action**2) of the clipped action."""
    squares = 0.0
    for j in range(action.shape[1]):
        squares += action[e, j] * action[e, j]
    out[e, OUT_ENERGY] = energy[e, 0] + energy[e, 1] + energy[e, 2]
    out[e, OUT_CONTACTS] = contacts[e]
    out[e, OUT_DIVERGED] = diverged[e]
    return -ctrl_cost_weight * squares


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
    parallel: bool | str = "auto"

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
        if not (self.parallel == "auto" or isinstance(self.parallel, bool)):
            raise InvalidArgumentError(
                f"parallel must be 'auto', True or False, got {self.parallel!r}")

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

    Subclasses define the task: ``_reset_task``, ``task_info_names``, ``_observe``,
    ``_score_call_arguments`` (and may write ``_info`` out for speed).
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
        self.system = ParticleSystem(self.model, num_envs, p.integrator, parallel=p.parallel)
        self.single_action_space = spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)
        # Finite bounds: positions stay in the box (collisions), speeds stay <= speed_limit
        # (a faster state is diverged and is never returned).
        low, high = self._observation_bounds()
        self.single_observation_space = spaces.Box(low, high, dtype=np.float64)
        # outputs of a step, rewritten in place by every step (obs also by ``observe``)
        self.obs = np.zeros((num_envs, len(low)))
        self.out = np.zeros((num_envs, OUT_TASK + len(self.task_info_names)))
        # step buffers, allocated once
        self._action_shape = (num_envs, self.action_dim)
        self._x_before = np.empty_like(self.system.x)
        self._v_before = np.empty_like(self.system.v)
        self._action = np.zeros(self._action_shape)  # the raw action of the step, float64
        self.last_action = np.zeros(self._action_shape)  # ... clipped to [-1, 1]
        self._contacts = np.zeros(num_envs, dtype=np.int64)
        self._diverged = np.zeros(num_envs, dtype=np.bool_)
        self._energy = np.zeros((num_envs, 3))
        self.energy_budget = np.zeros(num_envs)
        self.energy_slack = self._energy_slack()
        self._step_call = self._score_call = None  # bound at the first step (_bind_kernels)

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

    @property
    def _parallel(self) -> bool:
        """Threads over the batch: the system's choice (parallel="auto": system.use_threads)."""
        return self.system.parallel

    def _bind_kernels(self) -> None:
        """The two compiled calls of a step with their arguments, bound at the first step.

        Every argument is an array this batch owns and updates in place, or a constant (numbers
        as float / int, so that an int keyword argument does not compile another variant), so the
        argument tuples are built once and the compiled functions are looked up for their types
        once (``kernels.compiled_entry``), not on every step. The tuples hold the arrays
        themselves: the batch updates them in place (``a[...] = ...``) and never rebinds them.
        """
        p = self.params
        sys = self.system
        step = (kernels.control_and_advance_batch_parallel if self._parallel
                else kernels.control_and_advance_batch)
        self._step_args = (
            sys._method, sys.x, sys.v, sys.t, sys.control, self._action, self.actuated_index,
            float(p.max_force), float(self.h), int(self.substeps), sys._params, sys._walls,
            sys._scratch, sys._lane_scratch, float(self.speed_limit), float(self.energy_slack),
            self._x_before, self._v_before, self.last_action, self._contacts, self._diverged,
            self._energy, self.energy_budget, sys._lane_width, sys.x.shape[2])
        score, self._score_args = self._score_call_arguments()
        last = len(self._step_args) - 1
        self._step_call = kernels.compiled_entry(step, self._step_args, (last - 1, last))
        self._score_call = kernels.compiled_entry(score, self._score_args)

    def __getstate__(self):
        # compiled entry points do not pickle: drop them, the next step binds them again
        state = self.__dict__.copy()
        state["_step_call"] = state["_score_call"] = None
        return state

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

    task_info_names: tuple[str, ...] = ()  # the task's own info entries (columns of ``out``)

    def _observe(self) -> None:
        """Write the observation of every env into ``self.obs``."""
        raise NotImplementedError

    def _score_call_arguments(self) -> tuple:
        """(compiled function, its arguments) that write ``self.obs`` and the rows of
        ``self.out`` after a step."""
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

    def advance(self, action, single: bool = False) -> None:
        """Apply ``action`` (num_envs, action_dim), clipped to [-1, 1], advance ctrl_dt, and
        score: the results are left in ``self.obs`` and ``self.out`` (see ``OUT_*``).

        ``single``: the action of a single env, shape (action_dim,), for a batch of one.
        A wrong shape or a non-finite entry raises ``ValueError`` and changes nothing.
        Two compiled calls. ``physics.kernels.control_and_advance_batch`` refuses a non-finite
        action, maps the action to control forces, runs the integrator with collisions, and puts
        a system that turned non-finite, too fast or too energetic back to its state before the
        step, reporting it ``diverged`` (and terminated). The task's scoring function writes
        observation, reward and info.
        """
        a = action if isinstance(action, np.ndarray) else np.asarray(action, dtype=np.float64)
        if single and self.num_envs != 1:
            raise ValueError(f"single=True needs a batch of one env, this one has {self.num_envs}")
        want = (self.action_dim,) if single else self._action_shape
        if a.shape != want:
            raise ValueError(f"action must have shape {want}, got shape {a.shape}")
        if single:
            self._action[0] = a  # a copy, cast to float64, into the buffer the kernel reads
        else:
            self._action[...] = a
        if self._step_call is None:
            self._bind_kernels()
        if not self._step_call(*self._step_args):
            raise ValueError(f"action must be finite, got {action!r}")
        self._score_call(*self._score_args)

    def step(self, action: np.ndarray):
        """``advance``, then (obs, reward, terminated, info) as new arrays leading with the batch
        axis; info holds ``energy``, ``n_contacts``, ``diverged``, ``is_success`` and the task's
        ``task_info_names``."""
        self.advance(action)
        out = self.out
        info = {name: out[:, OUT_TASK + j].copy() for j, name in enumerate(self.task_info_names)}
        info["is_success"] = out[:, OUT_SUCCESS] > 0.0
        info["energy"] = out[:, OUT_ENERGY].copy()
        info["n_contacts"] = out[:, OUT_CONTACTS].astype(np.int64)
        info["diverged"] = out[:, OUT_DIVERGED] > 0.0
        return self.obs.copy(), out[:, OUT_REWARD].copy(), out[:, OUT_TERMINATED] > 0.0, info

    def step_single(self, action):
        """``step`` of a batch of one, as a single env returns it: (obs (obs_dim,), reward float,
        terminated bool, info of Python scalars). ``action``: (action_dim,)."""
        self.advance(action, single=True)
        row = self.out[0].tolist()
        return self.obs[0].copy(), row[OUT_REWARD], row[OUT_TERMINATED] > 0.0, self._info(row)

    def _info(self, row: list) -> dict:
        """The info dict of a single env from its row of ``out`` (as a list)."""
        info = dict(zip(self.task_info_names, row[OUT_TASK:], strict=True))
        info["is_success"] = row[OUT_SUCCESS] > 0.0
        info["energy"] = row[OUT_ENERGY]
        info["n_contacts"] = int(row[OUT_CONTACTS])
        info["diverged"] = row[OUT_DIVERGED] > 0.0
        return info

    def observe(self) -> np.ndarray:
        """(num_envs, obs_dim), a new array: positions, velocities, then the task's entries."""
        self._observe()
        return self.obs.copy()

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

    task_info_names = ("distance", "reward_distance", "reward_ctrl")

    def _info(self, row):
        # ChainBatch._info, written out for speed (a dict display; a single env's every step)
        return {"distance": row[OUT_TASK], "reward_distance": row[OUT_TASK + 1],
                "reward_ctrl": row[OUT_TASK + 2], "is_success": row[OUT_SUCCESS] > 0.0,
                "energy": row[OUT_ENERGY], "n_contacts": int(row[OUT_CONTACTS]),
                "diverged": row[OUT_DIVERGED] > 0.0}

    def _observe(self):
        _reach_observe(self.system.x, self.system.v, self.target, self.obs)

    def _score_call_arguments(self):
        p = self.params
        return _reach_score, (self.system.x, self.system.v, self.target, self.last_action,
                              float(p.ctrl_cost_weight), float(p.success_radius), self._contacts,
                              self._diverged, self._energy, self.obs, self.out)

    def distance(self):
        """(num_envs,) m, tail-to-target distance of the current state (rewrites ``obs``)."""
        self._observe()
        n, d = self.params.n_particles, self.params.dim
        return np.sqrt((self.obs[:, 2 * n * d + d:] ** 2).sum(axis=1))


@njit(cache=True)
def _reach_observe_env(e, x, v, target, obs) -> float:
    """Row e of the ChainReach observation: x, v, target, target - x_tail; returns the
    tail-to-target distance |target - x_tail| (m)."""
    d = x.shape[2]
    j = _observe_chain(e, x, v, obs)
    distance2 = 0.0
    for k in range(d):
        offset = target[e, k] - x[e, x.shape[1] - 1, k]
        obs[e, j + k] = target[e, k]
        obs[e, j + d + k] = offset
        distance2 += offset * offset
    return math.sqrt(distance2)


@njit(cache=True)
def _reach_observe(x, v, target, obs):
    for e in range(x.shape[0]):
        _reach_observe_env(e, x, v, target, obs)


@njit(cache=True)
def _reach_score(x, v, target, action, ctrl_cost_weight, success_radius, contacts, diverged,
                 energy, obs, out):
    """ChainReach after a step: reward = -distance - ctrl_cost_weight * sum(action**2);
    success (and terminated) when distance < success_radius; terminated also when diverged."""
    for e in range(x.shape[0]):
        distance = _reach_observe_env(e, x, v, target, obs)
        reward_ctrl = _score_chain(e, action, ctrl_cost_weight, contacts, diverged, energy, out)
        success = distance < success_radius
        out[e, OUT_REWARD] = -distance + reward_ctrl
        out[e, OUT_TERMINATED] = success or diverged[e]
        out[e, OUT_SUCCESS] = success
        out[e, OUT_TASK] = distance
        out[e, OUT_TASK + 1] = -distance
        out[e, OUT_TASK + 2] = reward_ctrl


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

    task_info_names = ("height", "apex_height", "reward_height", "reward_ctrl")

    def _observe(self):
        _bounce_observe(self.system.x, self.system.v, self.mass_fraction,
                        self.params.target_height, self.obs)

    def _score_call_arguments(self):
        p = self.params
        return _bounce_score, (self.system.x, self.system.v, self.mass_fraction,
                               float(p.target_height), float(p.box_size[1]), float(p.gravity),
                               self.last_action, float(p.ctrl_cost_weight), self._contacts,
                               self._diverged, self._energy, self.reached, self.obs, self.out)


@njit(cache=True)
def _bounce_observe_env(e, x, v, mass_fraction, target_height, obs):
    """Row e of the ChainBounce observation: x, v, then the centre of mass's height y (m) and
    vertical velocity v_y (m/s), and target_height; returns (y, v_y)."""
    j = _observe_chain(e, x, v, obs)
    y = 0.0
    vy = 0.0
    for i in range(x.shape[1]):
        y += mass_fraction[i] * x[e, i, 1]
        vy += mass_fraction[i] * v[e, i, 1]
    obs[e, j] = y
    obs[e, j + 1] = vy
    obs[e, j + 2] = target_height
    return y, vy


@njit(cache=True)
def _bounce_observe(x, v, mass_fraction, target_height, obs):
    for e in range(x.shape[0]):
        _bounce_observe_env(e, x, v, mass_fraction, target_height, obs)


@njit(cache=True)
def _bounce_score(x, v, mass_fraction, target_height, box_height, gravity, action,
                  ctrl_cost_weight, contacts, diverged, energy, reached, obs, out):
    """ChainBounce after a step: reward = min(apex, box_height) / target_height
    - ctrl_cost_weight * sum(action**2), with apex = y + max(v_y, 0)^2 / (2 g) the height the
    centre of mass would reach in free flight; success once y >= target_height in the episode
    (``reached``); terminated only when diverged."""
    for e in range(x.shape[0]):
        y, vy = _bounce_observe_env(e, x, v, mass_fraction, target_height, obs)
        apex = y
        if gravity > 0.0:
            apex += max(vy, 0.0) ** 2 / (2.0 * gravity)
        apex = min(apex, box_height)
        reward_height = apex / target_height
        reward_ctrl = _score_chain(e, action, ctrl_cost_weight, contacts, diverged, energy, out)
        reached[e] = reached[e] or y >= target_height
        out[e, OUT_REWARD] = reward_height + reward_ctrl
        out[e, OUT_TERMINATED] = diverged[e]
        out[e, OUT_SUCCESS] = reached[e]
        out[e, OUT_TASK] = y
        out[e, OUT_TASK + 1] = apex
        out[e, OUT_TASK + 2] = reward_height
        out[e, OUT_TASK + 3] = reward_ctrl
