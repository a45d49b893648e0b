"""One compiled call per env step: action -> control -> physics -> divergence guard -> energy.

The physics is ``physics.kernels.advance_system``; this module only adds the env's bookkeeping
around it so that a step of the whole batch costs one dispatch from Python (the per-call Python
overhead, not the physics, dominates a small chain's step).
"""

from __future__ import annotations

from numba import njit, prange

from particle_gym.physics import kernels


@njit(cache=True)
def _step_env(e, method, x, v, t, control, action, actuated, max_force, h, num_substeps, params,
              walls, scratch, speed_limit, energy_slack, x_before, v_before, clipped, contacts,
              diverged, energy, energy_budget):
    n, d = x.shape[1], x.shape[2]
    # control force on each actuated particle: max_force * clip(action, -1, 1)
    for j in range(actuated.shape[0]):
        for k in range(d):
            a = min(1.0, max(-1.0, action[e, j * d + k]))
            clipped[e, j * d + k] = a
            control[e, actuated[j], k] = max_force * a
    x_before[e] = x[e]
    v_before[e] = v[e]
    t_end, contacts[e] = kernels.advance_system(method, x[e], v[e], t[e], control[e], h,
                                                num_substeps, params, walls, scratch[e])
    healthy = kernels._check_finite_and_slow(x[e], v[e], speed_limit)
    if healthy:
        kernels.batch_energy(x[e:e + 1], v[e:e + 1], params, energy[e:e + 1])
        # Energy budget: only the control force can add energy (gravity and springs conserve
        # it; drag, damping and walls dissipate), so E(t) <= E(reset) + W_control. The control
        # is constant over the step: W = sum_i F_i . (x_i(t + dt) - x_i(t)).
        work = 0.0
        for i in range(n):
            for k in range(d):
                work += control[e, i, k] * (x[e, i, k] - x_before[e, i, k])
        budget = energy_budget[e] + work
        total = energy[e, 0] + energy[e, 1] + energy[e, 2]
        # "far beyond": more than twice the budget plus a slack for integration error
        healthy = total <= 2.0 * max(budget, 0.0) + energy_slack
        if healthy:
            energy_budget[e] = budget
    if healthy:
        t[e] = t_end
    else:
        # never hand a non-finite or runaway state to the user: restore the step's start
        x[e] = x_before[e]
        v[e] = v_before[e]
        contacts[e] = 0  # the rolled-back step had no impacts
        kernels.batch_energy(x[e:e + 1], v[e:e + 1], params, energy[e:e + 1])
    diverged[e] = not healthy


@njit(cache=True)
def step_batch(method, x, v, t, control, action, actuated, max_force, h, num_substeps, params,
               walls, scratch, speed_limit, energy_slack, x_before, v_before, clipped, contacts,
               diverged, energy, energy_budget):
    """Step every env of the batch; arrays lead with the batch axis (see ``ChainBatch.step``).

    Inputs: ``action`` (num_envs, n_actuated * d) raw actions (finite, checked by the caller),
    ``actuated`` (n_actuated,) particle indices, ``max_force`` N, ``speed_limit`` m/s,
    ``energy_slack`` J. Outputs: ``clipped`` actions, ``contacts`` (num_envs,), ``diverged``
    (num_envs,), ``energy`` (num_envs, 3) J; ``energy_budget`` (num_envs,) J is updated in place.
    A system is diverged when its state is non-finite, a speed exceeds ``speed_limit``, or its
    energy exceeds twice its budget plus ``energy_slack``.
    """
    for e in range(x.shape[0]):
        _step_env(e, method, x, v, t, control, action, actuated, max_force, h, num_substeps,
                  params, walls, scratch, speed_limit, energy_slack, x_before, v_before,
                  clipped, contacts, diverged, energy, energy_budget)


@njit(cache=True, parallel=True)
def step_batch_parallel(method, x, v, t, control, action, actuated, max_force, h, num_substeps,
                        params, walls, scratch, speed_limit, energy_slack, x_before, v_before,
                        clipped, contacts, diverged, energy, energy_budget):
    """``step_batch`` with the batch axis split over threads."""
    for e in prange(x.shape[0]):
        _step_env(e, method, x, v, t, control, action, actuated, max_force, h, num_substeps,
                  params, walls, scratch, speed_limit, energy_slack, x_before, v_before,
                  clipped, contacts, diverged, energy, energy_budget)
