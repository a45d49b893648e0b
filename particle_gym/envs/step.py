"""The env step, compiled: action -> control forces -> physics -> divergence guard -> energy.

One compiled call per env step for the whole batch (the per-call Python overhead, not the
physics, dominates a small chain's step). The physics (``physics.lanes.advance_block``) only
integrates; what makes it an env step is here:

* **Clipping.** The control force on actuated particle j along axis k is
  ``max_force * clip(action[j * d + k], -1, 1)``.
* **Divergence guard.** A system is *diverged* when its state is not finite, a speed exceeds
  ``speed_limit``, or its energy exceeds twice its budget plus ``energy_slack``. The budget starts
  at the energy of the reset and grows by the work of the energy sources: the control force,
  constant over the step, W = sum_i F_i . dx_i, and the scene's winds (uniform, time-dependent),
  W = (F_w(t0) + F_w(t1))/2 . sum_i dx_i. Everything else either conserves energy (gravity,
  springs, attractors) or dissipates it (drag, damping, walls with k_r <= 1).
* **Rollback.** A diverged system is put back to its state before the step (a non-finite or
  runaway state is never handed to the user) and reported with no contacts.
* **Velocity flush.** Velocity components below VELOCITY_FLUSH are set to zero after a healthy
  step: drag shrinks a resting chain's velocity geometrically for ever, and subnormal floats are
  many times slower to compute with.

Arrays lead with the batch axis; ``config`` is a :class:`StepConfig`, ``buffers`` a
:class:`StepBuffers`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import literally

from particle_gym.physics.forces import energy
from particle_gym.physics.jit import LANE_FLAGS, kernel, unpack
from particle_gym.physics.lanes import Stepping, advance_block, finite_and_slower_than

# m/s: velocity components smaller than this are set to zero after an env step; far below any
# physical speed, above where its square (in the energy) turns subnormal (1e-154)
VELOCITY_FLUSH = 1e-200


class StepConfig(NamedTuple):
    """The constants of an env step.

    Attributes:
        stepping: substeps of the physics per step.
        actuated: (n_actuated,) int64 particle indices, in action order.
        max_force: N, the force at action 1.
        speed_limit: m/s.
        energy_slack: J.
    """

    stepping: Stepping
    actuated: np.ndarray
    max_force: float
    speed_limit: float
    energy_slack: float


class StepBuffers(NamedTuple):
    """The arrays of an env step, allocated once.

    Attributes:
        action: (num_envs, n_actuated * d) the raw actions (input).
        clipped: (num_envs, n_actuated * d) the actions clipped to [-1, 1] (output).
        x_before, v_before: (num_envs, n, d) the state at the step's start (for the rollback).
        contacts: (num_envs,) int64 wall contacts of the step (output).
        impacts: (num_envs,) int64 those of the contacts that were impacts; the others were
            resting contacts (``physics/collisions.py``) (output).
        fixes: (num_envs,) int64 particles the walls' last line of defence moved back from
            behind a wall during the step (0 unless a substep reached the cap of located
            impacts, ``physics/collisions.py``) (output).
        diverged: (num_envs,) bool (output).
        energy: (num_envs, 3) J kinetic, field potential, spring potential (output).
        energy_budget: (num_envs,) J, carried from step to step.
    """

    action: np.ndarray
    clipped: np.ndarray
    x_before: np.ndarray
    v_before: np.ndarray
    contacts: np.ndarray
    impacts: np.ndarray
    fixes: np.ndarray
    diverged: np.ndarray
    energy: np.ndarray
    energy_budget: np.ndarray


def new_buffers(num_envs: int, num_particles: int, dim: int, action_dim: int) -> StepBuffers:
    shape = (num_envs, num_particles, dim)
    return StepBuffers(np.zeros((num_envs, action_dim)), np.zeros((num_envs, action_dim)),
                       np.zeros(shape), np.zeros(shape),
                       *[np.zeros(num_envs, dtype=np.int64) for _ in range(3)],
                       np.zeros(num_envs, dtype=np.bool_),
                       np.zeros((num_envs, 3)), np.zeros(num_envs))


@kernel(**LANE_FLAGS)
def all_finite(a):
    """True if every entry of the 2-d array ``a`` is finite."""
    for e in range(a.shape[0]):
        for j in range(a.shape[1]):
            if not math.isfinite(a[e, j]):
                return False
    return True


@kernel(inline="always", **LANE_FLAGS)
def wind_work(winds, t0, t1, x, x_before):
    """J, the work of the uniform winds on one system over [t0, t1] (trapezoid in time):
    (F_w(t0) + F_w(t1))/2 . sum_i (x_i - x_before_i)."""
    work = 0.0
    for w in range(winds.angular_frequency.shape[0]):
        s0 = math.sin(winds.angular_frequency[w] * t0 + winds.phase[w])
        s1 = math.sin(winds.angular_frequency[w] * t1 + winds.phase[w])
        for k in range(x.shape[1]):
            force = winds.base[w, k] + winds.amplitude[w, k] * 0.5 * (s0 + s1)
            for i in range(x.shape[0]):
                work += force * (x[i, k] - x_before[i, k])
    return work


@kernel(**LANE_FLAGS)
def guard(model, state, config, buffers, e, t_end):
    """The divergence guard of env e after its physics (see the module docstring): returns
    whether it is healthy, updating its energy budget and energy."""
    x, v, control = state.x, state.v, state.control
    n, d = x.shape[1], x.shape[2]
    if not finite_and_slower_than(x[e], v[e], config.speed_limit):
        return False
    energy(model, x[e], v[e], buffers.energy[e])
    # the control force is constant over the step: W = sum_i F_i . (x_i(t + dt) - x_i(t))
    work = 0.0
    for i in range(n):
        for k in range(d):
            work += control[e, i, k] * (x[e, i, k] - buffers.x_before[e, i, k])
    budget = buffers.energy_budget[e] + work + wind_work(
        model.winds, state.t[e], t_end, x[e], buffers.x_before[e])
    total = buffers.energy[e, 0] + buffers.energy[e, 1] + buffers.energy[e, 2]
    # "far beyond": more than twice the budget plus a slack for integration error
    if not total <= 2.0 * max(budget, 0.0) + config.energy_slack:
        return False
    buffers.energy_budget[e] = budget
    return True


@kernel(entry=True, nogil=True, **LANE_FLAGS)
def env_step(packed, method, width, dim):
    """Step the envs of the blocks of ``work``, where ``packed`` is a
    :class:`~particle_gym.physics.jit.PackedArgs` of ``(model, state, config, buffers, work)``
    (``Work.split`` parts run on threads: it releases the GIL); see :func:`step_envs`.

    The entry point of a step: the whole call tree below it is optimised and compiled to machine
    code here, once (``physics.jit``, "inner kernels"), and its arguments are unboxed once, when
    they are packed (``physics.jit``, "packed arguments").
    """
    model, state, config, buffers, work = unpack(packed)
    return step_envs(model, state, config, buffers, work, method, width, dim)


@kernel(forceinline=True, **LANE_FLAGS)
def step_envs(model, state, config, buffers, work, method, width, dim):
    """Step the envs of the blocks of ``work``.

    Returns False, having changed nothing, if an entry of ``buffers.action`` is not finite; else
    True, with the results in ``buffers`` and the new state in ``state``. ``method`` (the
    integrator's code), ``width`` (the lanes of ``work``) and ``dim`` are compiled in. Inlined
    by LLVM into :func:`env_step` (``forceinline``): called, the unpacked bundles went through
    the call by value, hundreds of scalars (docs/benchmarks.md, "Arguments unboxed once").
    """
    method = literally(method)
    width = literally(width)
    d = literally(dim)
    if not all_finite(buffers.action):
        return False
    x, v, control = state.x, state.v, state.control
    num_envs, n = x.shape[0], x.shape[1]
    for block in range(work.lanes.t.shape[0]):
        first = (work.first_block + block) * width
        last = min(first + width, num_envs)
        for e in range(first, last):
            # control force on each actuated particle: max_force * clip(action, -1, 1)
            for j in range(config.actuated.shape[0]):
                for k in range(d):
                    a = min(1.0, max(-1.0, buffers.action[e, j * d + k]))
                    buffers.clipped[e, j * d + k] = a
                    control[e, config.actuated[j], k] = config.max_force * a
            for i in range(n):
                for k in range(d):
                    buffers.x_before[e, i, k] = x[e, i, k]
                    buffers.v_before[e, i, k] = v[e, i, k]
        advance_block(model, state, config.stepping, work, block, method, width, d)
        for e in range(first, last):
            t_end = work.lanes.t[block, e - first]
            buffers.contacts[e] = work.lanes.contacts[block, e - first]
            buffers.impacts[e] = work.lanes.impacts[block, e - first]
            buffers.fixes[e] = work.lanes.fixes[block, e - first]
            healthy = guard(model, state, config, buffers, e, t_end)
            if healthy:
                state.t[e] = t_end
                for i in range(n):
                    for k in range(d):
                        if abs(v[e, i, k]) < VELOCITY_FLUSH:
                            v[e, i, k] = 0.0
            else:
                # never hand a non-finite or runaway state to the user: restore the step's start
                for i in range(n):
                    for k in range(d):
                        x[e, i, k] = buffers.x_before[e, i, k]
                        v[e, i, k] = buffers.v_before[e, i, k]
                buffers.contacts[e] = 0  # the rolled-back step had no contacts
                buffers.impacts[e] = 0
                buffers.fixes[e] = 0
                energy(model, x[e], v[e], buffers.energy[e])
            buffers.diverged[e] = not healthy
    return True
