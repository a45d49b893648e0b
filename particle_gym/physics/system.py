"""Dynamic state of a batch of particle systems and the handout's solver interface.

``ParticleSystem`` owns the state arrays, each with a leading batch axis (``num_envs`` systems
sharing one :class:`~particle_gym.physics.model.Model`), preallocated once:

* ``x``: (num_envs, n, d) positions, m
* ``v``: (num_envs, n, d) velocities, m/s
* ``t``: (num_envs,) time, s
* ``control``: (num_envs, n, d) control forces, N, held constant over a ``step`` call

The solver interface of the handout: :attr:`dim` (phase-space dimension of one system),
:meth:`get_state` / :meth:`set_state` (the phase-space vector ``y = [x, v]`` per system) and
:meth:`deriv_eval` (``dy/dt = [v, f/m]``). Any ODE solver can drive a system through these three
(the tests drive it with ``scipy.integrate.solve_ivp``); :meth:`step` runs the package's own
compiled integrators with collisions after every substep.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from particle_gym.autothreads import AutoThreads
from particle_gym.physics import lanes
from particle_gym.physics.integrators import INTEGRATORS
from particle_gym.physics.jit import bind
from particle_gym.physics.model import Model
from particle_gym.physics.threads import BlockThreads, available_cores
from particle_gym.physics.validation import check_choice, check_int, check_positive

# Batches at least this large are stepped with threads over the batch axis, if they make two
# blocks or more (the threads share out blocks of lanes.lane_width systems): threads pay from
# about 8 one-lane blocks on an idle machine but stall when another process holds a core
# (docs/benchmarks.md, section 2), so small batches stay serial.
PARALLEL_MIN_ENVS = 64


def use_threads(num_envs: int, integrator: str) -> bool:
    """``parallel="auto"``: threads for num_envs >= PARALLEL_MIN_ENVS in two blocks or more."""
    blocks = -(-num_envs // lanes.lane_width(num_envs, integrator))
    return num_envs >= PARALLEL_MIN_ENVS and blocks >= 2


class ParticleSystem:
    """A batch of ``num_envs`` independent systems of one ``model``.

    Args:
        model: the static description.
        num_envs: batch size, >= 1.
        integrator: a key of :data:`~particle_gym.physics.integrators.INTEGRATORS`.
        parallel: ``True`` (threads), ``False`` (serial), or ``"auto"``: for a batch that
            ``use_threads`` would thread, both paths, with :class:`~particle_gym.autothreads.
            AutoThreads` timing them while running and keeping the faster (they give bitwise
            the same results); else serial.
        speed_limit: m/s; a system whose state turns non-finite or any of whose particles ends a
            step faster than this is reported unhealthy by :meth:`step`.
    """

    def __init__(self, model: Model, num_envs: int = 1, integrator: str = "rk4",
                 parallel: bool | str = "auto", speed_limit: float = math.inf):
        self.model = model
        self.num_envs = check_int("num_envs", num_envs, 1)
        self.integrator = check_choice("integrator", integrator, INTEGRATORS)
        auto = isinstance(parallel, str) and parallel == "auto"
        if auto:
            parallel = use_threads(self.num_envs, integrator)
        if not isinstance(parallel, (bool, np.bool_)):
            raise ValueError(f"parallel must be True, False or \"auto\", got {parallel!r}")
        self.parallel = bool(parallel)
        # "auto" times threads against serial, for a batch that use_threads would thread
        self.auto = auto and self.parallel
        self.speed_limit = math.inf if speed_limit == math.inf else check_positive(
            "speed_limit", speed_limit)
        n, d = model.num_particles, model.dim
        shape = (self.num_envs, n, d)
        self.x = np.empty(shape)
        self.v = np.empty(shape)
        self.t = np.zeros(self.num_envs)
        self.control = np.zeros(shape)
        self.x[:] = model.particles.position
        self.v[:] = model.particles.velocity
        # the integrator's workspace, for blocks of lane_width systems (lanes.py, "Lanes"), and
        # its parts for threads
        self.work, self.lane_width = lanes.new_work(self.num_envs, n, d, integrator,
                                                    model.spring_ij, model.num_walls)
        self.parts = self.work.split(available_cores() if self.parallel else 1)
        self.threads = BlockThreads(len(self.parts) - 1) if len(self.parts) > 1 else None
        self.contacts = np.zeros(self.num_envs, dtype=np.int64)
        self.impacts = np.zeros(self.num_envs, dtype=np.int64)
        self.fixes = np.zeros(self.num_envs, dtype=np.int64)
        self.healthy = np.ones(self.num_envs, dtype=np.bool_)
        self._force = np.zeros(shape)
        self._accel = np.zeros(shape)
        # where deriv_eval and forces evaluate: x, v (num_envs, n, d), t (num_envs,)
        self._eval_x, self._eval_v, self._eval_t = (np.zeros(shape), np.zeros(shape),
                                                    np.zeros(self.num_envs))
        self._forces_call = None  # the compiled derivative evaluation, bound at the first call
        self._forces_control = None
        self._advance = None  # the compiled step, bound at the first ``step``
        self._run_advance = None
        self._bound_state = None
        self._step_key = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_advance"] = state["_run_advance"] = None  # compiled entry points do not pickle
        state["_bound_state"] = None
        state["_forces_call"] = state["_forces_control"] = None
        return state

    @property
    def state(self) -> lanes.State:
        """The state arrays as the kernels take them (the arrays themselves, not copies)."""
        return lanes.State(self.x, self.v, self.t, self.control)

    # --- the handout's solver interface -------------------------------------------------------

    @property
    def dim(self) -> int:
        """Phase-space dimension of one system: 2 n d."""
        return 2 * self.x.shape[1] * self.x.shape[2]

    def get_state(self) -> np.ndarray:
        """Copy of the phase-space state, (num_envs, 2 n d): ``[x.ravel(), v.ravel()]`` each."""
        b = self.num_envs
        return np.concatenate([self.x.reshape(b, -1), self.v.reshape(b, -1)], axis=1)

    def set_state(self, y, t=None) -> None:
        """Set the phase-space state from ``y`` (num_envs, 2 n d), or (2 n d,) for one system."""
        y = np.asarray(y, dtype=np.float64).reshape(self.num_envs, self.dim)
        half = self.dim // 2
        self.x[:] = y[:, :half].reshape(self.x.shape)
        self.v[:] = y[:, half:].reshape(self.v.shape)
        if t is not None:
            self.t[:] = t

    def deriv_eval(self, y=None, t=None) -> np.ndarray:
        """dy/dt = [v, f/m] at ``y`` (num_envs, 2 n d) or (2 n d,), or at the current state.

        Runs the derivEval loop of the handout: clear the force accumulators, let every force
        object add its contribution (with the current ``control``), gather ``[v, f/m]``.
        Returns an array of the shape of ``y``.
        """
        if y is None:
            x, v = self.x, self.v
            out_shape = (self.num_envs, self.dim)
        else:
            y = np.asarray(y, dtype=np.float64)
            out_shape = y.shape
            y2 = y.reshape(self.num_envs, self.dim)
            half = self.dim // 2
            x = y2[:, :half].reshape(self.x.shape)
            v = y2[:, half:].reshape(self.v.shape)
        self.forces(x, v, t)
        v = self._eval_v
        b = self.num_envs
        return np.concatenate([v.reshape(b, -1), self._accel.reshape(b, -1)], axis=1).reshape(
            out_shape)

    def forces(self, x=None, v=None, t=None) -> np.ndarray:
        """The forces f (num_envs, n, d) N at positions ``x``, velocities ``v`` (each
        (num_envs, n, d)) and times ``t`` (num_envs,), by default the current state, with the
        current ``control``. Returns an internal buffer (valid until the next call)."""
        # copied into buffers of the state's own types, so that one compiled specialisation
        # serves every call (a read-only or strided argument would compile another)
        self._eval_x[...] = self.x if x is None else x
        self._eval_v[...] = self.v if v is None else v
        self._eval_t[...] = self.t if t is None else t
        call = self._forces_call
        if call is None or self._forces_control is not self.control:
            call = self._bind_forces()
        call()
        return self._force

    def _bind_forces(self):
        """The compiled derivative evaluation with its arguments bound (``jit.bind``): called
        through the dispatcher, each call would resolve the model's types again and, since d is
        compiled in (``numba.literally``), retype the function to find that out. Bound again if
        ``control`` was replaced."""
        state = lanes.State(self._eval_x, self._eval_v, self._eval_t, self.control)
        args = (self.model, state, self._force, self._accel, self.model.dim)
        entry = bind(lanes.batch_accelerations, args, literal_args=(4,),
                     what=f"the derivative evaluation, dim={self.model.dim}")
        self._forces_call = functools.partial(entry, *args)
        self._forces_control = self.control
        return self._forces_call

    # --- the package's own integrators -----------------------------------------------------------

    def step(self, h: float, num_substeps: int = 1) -> None:
        """Advance every system by ``num_substeps`` substeps of ``h`` seconds.

        The walls' contact model (``physics/collisions.py``) runs after every substep: impacts
        located in time, resting contact held. Afterwards ``self.contacts`` (num_envs,) holds
        each system's wall contacts during this call, ``self.impacts`` (num_envs,) those of them
        that were impacts (the rest were resting contacts: a held particle counts one per
        substep), ``self.fixes`` (num_envs,) how often the last line of defence moved a particle
        back from behind a wall (past the cap of located impacts per substep), and
        ``self.healthy`` (num_envs,) whether its state is finite with all speeds <=
        ``speed_limit``. ``h`` and ``num_substeps`` are trusted here (the hot path); callers
        validate them once.
        """
        run = self._run_advance
        bound = self._bound_state
        if (run is None or (h, num_substeps) != self._step_key or self.x is not bound.x
                or self.v is not bound.v or self.t is not bound.t
                or self.control is not bound.control):
            run = self._bind_step(h, num_substeps)
        run.call()

    def _bind_step(self, h: float, num_substeps: int) -> Runner:
        """The runner of ``step`` for these h and num_substeps and the current state arrays;
        the compiled function is looked up once for the argument types (``jit.bind``), and again
        if a state array was replaced (the integrator, the lane width and d are compiled in)."""
        state = self.state
        stepping = lanes.Stepping(float(h), int(num_substeps))
        report = lanes.Report(self.contacts, self.impacts, self.fixes, self.healthy,
                              float(self.speed_limit))

        def args(part):
            return (self.model, state, stepping, part, report, INTEGRATORS[self.integrator].code,
                    self.lane_width, self.model.dim)

        if self._advance is None or self._bound_state is None or any(
                a is not b for a, b in zip(state, self._bound_state, strict=True)):
            self._advance = bind(lanes.advance_batch, args(self.work), (5, 6, 7),
                                 what=self.describe())
            self._run_advance = self.runner(self._advance, args)
        else:  # the same arrays with another h or num_substeps: keep the runner (its timings)
            self._run_advance.rebind(args)
        self._bound_state = state
        self._step_key = (h, num_substeps)
        return self._run_advance

    def runner(self, entry, args_of, combine=None) -> Runner:
        """A :class:`Runner` calling the compiled ``entry`` over the whole batch the way
        ``parallel`` says: once on ``args_of(self.work)`` (serial), on ``args_of(part)`` for
        every part at once (threads), or either, as :class:`~particle_gym.autothreads.
        AutoThreads` finds faster (``"auto"``). ``combine`` reduces the per-part results of a
        threaded call to the result of a serial one (None: results are dropped)."""
        return Runner(self, entry, args_of, combine)

    def describe(self) -> str:
        """One line naming what this system compiles: integrator, d, lanes, threads."""
        threads = f", {len(self.parts)} threads" if self.threads else ""
        return (f"integrator={self.integrator}, dim={self.model.dim}, "
                f"{self.lane_width} lane{'s' if self.lane_width > 1 else ''}"
                f"{threads}{' or serial (auto)' if self.auto else ''}")

    def energy(self) -> np.ndarray:
        """(num_envs, 3) J: kinetic, gravitational (+ attractor) potential, spring potential."""
        out = np.empty((self.num_envs, 3))
        lanes.batch_energy(self.model, self.x, self.v, out)
        return out


class Runner:
    """Calls one compiled batch entry point serially, threaded, or as AutoThreads picks; made by
    :meth:`ParticleSystem.runner`. ``runner.call()`` (or ``runner()``) steps the batch and
    returns the entry's result (serial) or ``combine`` of the per-part results (threaded).
    ``call`` is the fastest path to that: for a serial runner, the entry point with its
    arguments bound (``functools.partial``)."""

    def __init__(self, system: ParticleSystem, entry, args_of, combine=None):
        self.system, self.entry, self.combine = system, entry, combine
        self.chooser = None
        self.rebind(args_of)
        if system.threads is not None and system.auto:
            self.chooser = AutoThreads(self._serial, self._threaded)
        self._choose()

    def _choose(self) -> None:
        if self.system.threads is None:
            self.call = self._serial
        elif self.chooser is not None:
            self.call = self.chooser
        else:
            self.call = self._threaded

    def rebind(self, args_of) -> None:
        """New argument tuples (same types): ``args_of(work)`` for the whole batch and for each
        part."""
        self._serial = functools.partial(self.entry, *args_of(self.system.work))
        self.parts = [args_of(part) for part in self.system.parts]
        if self.chooser is not None:  # the chooser keeps its timings, with the new serial call
            self.chooser.replace_paths(self._serial, self._threaded)
        self._choose()

    def _threaded(self):
        results = self.system.threads.run(self.entry, self.parts)
        return None if self.combine is None else self.combine(results)

    def __call__(self):
        return self.call()
