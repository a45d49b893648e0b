"""A batch of envs of one task: the one implementation both env classes are views of.

A :class:`Batch` owns a :class:`~particle_gym.physics.ParticleSystem` of ``num_envs`` copies of
a scene, an instance of the task, and the buffers of a step; a step is two compiled calls for the
whole batch (``envs.step.env_step``, then the task's scoring) that leave the observations in
``obs`` (num_envs, obs_dim) and everything else, by name, in the structured array ``out``
(num_envs,) of dtype ``task.output_dtype()``. The single Gymnasium env is a batch of one
(``envs/env.py``), the native vector env a batch of N (``envs/vector.py``). There is no second
copy of the dynamics or of a reward.
"""

from __future__ import annotations

import functools
import importlib

import numpy as np
from gymnasium import spaces

from particle_gym.envs import step as env_step
from particle_gym.envs.params import EnvParams, InvalidArgumentError, split_kwargs
from particle_gym.envs.scene import Scene
from particle_gym.envs.task import Task
from particle_gym.physics import INTEGRATORS, ParticleSystem
from particle_gym.physics.jit import PackedArgs, bind
from particle_gym.physics.lanes import Stepping, batch_energy
from particle_gym.physics.substeps import auto_substeps

RENDER_MODES = ("human", "rgb_array")


def info_builder(names: tuple[str, ...]):
    """A function ``row -> {names[j]: row[2 + j]}``: a single env's info dict from its output
    record as a tuple (``out.item(0)``: reward, terminated, then the info entries in order).

    Generated as a dict display with constant keys, which Python builds in one instruction;
    ``dict(zip(names, row[2:]))`` was a measurable part of a small chain's step (measured in
    docs/benchmarks.md, "Arguments unboxed once, and the single env's Python"). ``names`` must
    be strings (their ``repr`` is the generated code's literal).
    """
    if not all(type(name) is str for name in names):
        raise TypeError(f"info names must be str, got {names!r}")
    entries = ", ".join(f"{name!r}: row[{2 + j}]" for j, name in enumerate(names))
    return eval(f"lambda row: {{{entries}}}", {})  # the code is str literals and indices only


def resolve_task(task) -> type[Task]:
    """A Task subclass from itself or from its ``"module:Class"`` path."""
    if isinstance(task, str):
        module, _, name = task.partition(":")
        try:
            task = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError) as exc:
            raise InvalidArgumentError(f"task must be a Task subclass or 'module:Class', got "
                                       f"{task!r} ({exc})") from None
    if not (isinstance(task, type) and issubclass(task, Task)):
        raise InvalidArgumentError(f"task must be a Task subclass or 'module:Class', got "
                                   f"{task!r}")
    return task


class Arguments:
    """Every validated argument of an env, read by name: ``env.unwrapped.params.ctrl_dt``.
    The scene's, the shared ones and the task's (see the Arguments table of the task's page)."""

    def __init__(self, *parts):
        self._parts = tuple(p for p in parts if p is not None)

    def __getattr__(self, name):
        for part in self.__dict__.get("_parts", ()):
            if name in part.names():
                return getattr(part, name)
        raise AttributeError(f"{name!r} is not an argument of this env")

    def asdict(self) -> dict:
        return {n: getattr(p, n) for p in self._parts for n in p.names()}

    def __eq__(self, other):
        return isinstance(other, Arguments) and self.asdict() == other.asdict()

    def __hash__(self):
        return hash(tuple(self.asdict().items()))

    def __repr__(self):
        return "Arguments(" + ", ".join(f"{k}={v!r}" for k, v in self.asdict().items()) + ")"


class Batch:
    """``num_envs`` envs of ``task`` on one scene, stepped by one compiled call.

    Args:
        task: a :class:`~particle_gym.envs.task.Task` subclass (or its "module:Class" path).
        num_envs: batch size.
        kwargs: the env's arguments: the scene's (unless ``scene`` is given), the shared ones
            (:class:`~particle_gym.envs.params.EnvParams`) and the task's own.
        scene: a prebuilt :class:`~particle_gym.envs.scene.Scene` instead of the task's default.

    Attributes:
        task, scene, system: the task instance, the scene, the physics.
        env_params, scene_params, task_params: the validated arguments (``params``: all of
            them, read by name).
        substeps, h: substeps per step and the substep (s).
        speed_limit: m/s beyond which a state is diverged.
        obs: (num_envs, obs_dim) the observations of the last step or ``observe``.
        out: (num_envs,) structured, the named results of the last step.
    """

    def __init__(self, task, num_envs: int, kwargs: dict, scene: Scene | None = None):
        task_class = resolve_task(task)
        classes = [EnvParams, task_class.Params]
        if scene is None and task_class.scene_params is not None:
            classes.insert(0, task_class.scene_params)
        params = split_kwargs(kwargs, *classes, defaults=task_class.defaults,
                              owner=task_class.__name__)
        if scene is None:
            self.scene_params = params.pop(0)
            scene = task_class.scene(self.scene_params)
        else:
            self.scene_params = None
        self.env_params, self.task_params = params
        self.params = Arguments(self.scene_params, self.env_params, self.task_params)
        self.scene = scene
        self.num_envs = num_envs
        p = self.env_params
        model = scene.model
        self.task = task_class(self.task_params, scene, p, num_envs)
        if p.substeps == "auto":
            try:
                self.substeps = auto_substeps(model, p.integrator, p.ctrl_dt)
            except ValueError as exc:
                raise InvalidArgumentError(str(exc)) from None
        else:
            self.substeps = p.substeps
        self.h = p.ctrl_dt / self.substeps
        self.speed_limit = self.task.speed_limit
        self.system = ParticleSystem(model, num_envs, p.integrator, parallel=p.parallel)
        d = scene.dim
        self.action_dim = len(scene.actuated) * d
        self.single_action_space = spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)
        # Finite bounds: positions stay in the box (the walls), speeds stay <= speed_limit
        # (a faster state is diverged and is never returned).
        n = scene.num_particles
        vmax = np.full(n * d, self.speed_limit)
        task_low, task_high = self.task.observation_bounds()
        low = np.concatenate([np.tile(scene.lower, n), -vmax, task_low])
        high = np.concatenate([np.tile(scene.upper, n), vmax, task_high])
        self.single_observation_space = spaces.Box(low, high, dtype=np.float64)
        self.obs = np.zeros((num_envs, len(low)))
        self.out = np.zeros(num_envs, dtype=task_class.output_dtype())
        self.info_names = task_class.info_names()
        self._action_shapes = ((num_envs, self.action_dim), (self.action_dim,))
        self.buffers = env_step.new_buffers(num_envs, n, d, self.action_dim)
        self.config = env_step.StepConfig(Stepping(float(self.h), int(self.substeps)),
                                          scene.actuated, float(p.max_force),
                                          float(self.speed_limit),
                                          float(self.task.energy_slack()))
        # bound at the first step
        self._step_call = self._score_call = self.step_runner = self._single_info = None
        self._energy_call = None  # bound at the first reset

    @property
    def parallel(self) -> bool:
        """Threads over the batch: the system's choice (parallel="auto": system.use_threads)."""
        return self.system.parallel

    def _bind(self) -> None:
        """The two compiled calls of a step with their arguments, and the single env's info
        builder, bound at the first step.

        Every argument is an array this batch owns and updates in place, or a constant, so the
        argument tuples are built once and the compiled functions looked up for their types once
        (``physics.jit.bind``), not on every step. The tuples hold the arrays themselves: the
        batch updates them in place (``a[...] = ...``) and never rebinds them. The env step's
        bundles are packed (``physics.jit.PackedArgs``: unboxed once, here, instead of 64 arrays
        at every call), one PackedArgs for the whole workspace and one per thread's part.
        """
        sys = self.system
        code = INTEGRATORS[sys.integrator].code

        def args(part):  # the whole workspace, or one part of it for a thread
            packed = PackedArgs((sys.model, sys.state, self.config, self.buffers, part))
            return packed, code, sys.lane_width, self.scene.dim

        what = f"{type(self.task).__name__}: {sys.describe()}"
        self._step_call = bind(env_step.env_step, args(sys.work), (1, 2, 3), what=what)
        # every part checks the whole action first, so all refuse or none does
        self.step_runner = sys.runner(self._step_call, args, combine=all)
        score, score_args = self.task.scoring(self)
        self._score_call = functools.partial(bind(score, score_args, what=what), *score_args)
        self._single_info = info_builder(self.info_names)

    def __getstate__(self):
        # compiled entry points (and the generated info builder) do not pickle: drop them, the
        # next step binds them again
        state = self.__dict__.copy()
        for name in ("_step_call", "_score_call", "step_runner", "_single_info", "_energy_call"):
            state[name] = None
        return state

    # --- reset -------------------------------------------------------------------------------

    def check_options(self, options: dict | None) -> None:
        self.task.check_options(options)

    def reset_env(self, env: int, rng: np.random.Generator, options: dict | None = None) -> None:
        """Reset env ``env`` in place from its own random stream ``rng`` (options checked)."""
        self.reset_envs([env], [rng], options)

    def reset_envs(self, envs, rngs, options: dict | None = None) -> None:
        """Reset the envs ``envs`` (indices) in place, env ``envs[j]`` from its own random stream
        ``rngs[j]`` (options checked once); their energy budgets restart in one compiled call."""
        self.task.check_options(options)
        sys = self.system
        for env, rng in zip(envs, rngs, strict=True):
            self.task.reset_env(env, rng, options, sys.x[env], sys.v[env])
            sys.t[env] = self.task.start_time(env, rng)
        self.buffers.clipped[envs] = 0.0
        self._restart_energy_budgets(envs)

    def _restart_energy_budgets(self, envs) -> None:
        sys, b = self.system, self.buffers
        envs = np.asarray(envs, dtype=np.intp)
        energy = np.empty((len(envs), 3))
        x, v = sys.x[envs], sys.v[envs]
        if self._energy_call is None:  # looked up once for these types (every reset's are)
            self._energy_call = bind(batch_energy, (sys.model, x, v, energy),
                                     what=f"{type(self.task).__name__}: {sys.describe()}")
        self._energy_call(sys.model, x, v, energy)
        b.energy[envs] = energy
        b.energy_budget[envs] = energy.sum(axis=1)

    def reset_info(self) -> dict:
        """Info of a reset: ``energy`` (J) and the ``substeps`` per step in use, per env."""
        return {"energy": self.buffers.energy.sum(axis=1),
                "substeps": np.full(self.num_envs, self.substeps)}

    # --- step --------------------------------------------------------------------------------

    def advance(self, action, single: bool = False) -> None:
        """Apply ``action`` (num_envs, action_dim), clipped to [-1, 1], advance ctrl_dt, and
        score: the results are left in ``obs`` and ``out``.

        ``single``: the action of a single env, shape (action_dim,), for a batch of one.
        A wrong shape or a non-finite entry raises ``ValueError`` and changes nothing.
        """
        a = action if isinstance(action, np.ndarray) else np.asarray(action, dtype=np.float64)
        if single and self.num_envs != 1:
            raise ValueError(f"single=True needs a batch of one env, this one has {self.num_envs}")
        want = self._action_shapes[single]
        if a.shape != want:
            raise ValueError(f"action must have shape {want}, got shape {a.shape}")
        if single:
            self.buffers.action[0] = a  # a copy, cast to float64, into the buffer the kernel reads
        else:
            self.buffers.action[...] = a
        if self._step_call is None:
            self._bind()
        if not self.step_runner.call():
            raise ValueError(f"action must be finite, got {action!r}")
        self._score_call()

    def step(self, action: np.ndarray):
        """``advance``, then (obs, reward, terminated, info) as new arrays leading with the batch
        axis; info holds the task's info entries by name."""
        self.advance(action)
        out = self.out
        info = {name: out[name].copy() for name in self.info_names}
        return self.obs.copy(), out["reward"].copy(), out["terminated"].copy(), info

    def step_single(self, action):
        """``step`` of a batch of one, as a single env returns it: (obs (obs_dim,), reward float,
        terminated bool, info of Python scalars). ``action``: (action_dim,)."""
        self.advance(action, single=True)
        row = self.out.item(0)
        return self.obs[0].copy(), row[0], row[1], self._single_info(row)

    def observe(self) -> np.ndarray:
        """(num_envs, obs_dim), a new array: positions, velocities, then the task's entries."""
        self.task.observe(self)
        return self.obs.copy()

    # --- state access (the handout's get/set state, per env) ----------

    def get_state(self, env: int) -> tuple[np.ndarray, np.ndarray]:
        return self.system.x[env].copy(), self.system.v[env].copy()

    def set_state(self, env: int, x, v) -> None:
        """Set env ``env``'s particles and restart its energy budget. x (n, d) m, finite and
        inside the box; v (n, d) m/s, finite, every particle's speed ``|v_i| <= speed_limit``
        (a faster state is one the divergence guard calls diverged, and outside the observation
        space). Everything is checked before anything is written."""
        shape = self.system.x.shape[1:]
        xs = np.asarray(x, dtype=np.float64)
        vs = np.asarray(v, dtype=np.float64)
        for name, arr in (("x", xs), ("v", vs)):
            if arr.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got shape {arr.shape}")
            if not np.isfinite(arr).all():
                raise ValueError(f"{name} must be finite, got {arr!r}")
        lo, hi = self.scene.lower, self.scene.upper
        if np.any(xs < lo) or np.any(xs > hi):
            raise ValueError(f"x must lie inside the box [{lo}, {hi}] m, got {xs!r}")
        # the guard's test per particle: |v_i|^2 <= speed_limit^2
        too_fast = np.flatnonzero(~((vs * vs).sum(axis=1) <= self.speed_limit ** 2))
        if too_fast.size:
            i = int(too_fast[0])
            raise ValueError(f"v: every particle's speed must be <= speed_limit = "
                             f"{self.speed_limit:g} m/s, got {np.linalg.norm(vs[i]):g} m/s for "
                             f"particle {i} (particles {too_fast.tolist()} too fast)")
        self.system.x[env] = xs
        self.system.v[env] = vs
        self._restart_energy_budgets([env])
