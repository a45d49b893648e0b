"""Compiled kernels: the one implementation of the particle dynamics.

Everything here is ``numba.njit(cache=True)``. Array shapes, with ``n`` particles, ``d`` = dim:

* ``x, v, f, a, ctrl``: (n, d) for one system; the batch drivers take (num_envs, n, d).
* ``params``: ``Model.kernel_arrays``, a tuple of the model's force arrays (see ``model.py``).
* ``walls``: ``Model.wall_arrays`` = (wall_point (n_walls, d), wall_normal (n_walls, d),
  wall_restitution (n_walls,), contact_epsilon).

The derivative evaluation follows the handout's derivEval loop: clear the force accumulators,
let each force object add its contribution, gather ``[v, f/m]``. For a particle system the
position part of the derivative is the velocity itself, so ``accelerations`` returns only
``a = f/m``; the integrators read ``dx/dt = v`` straight from their stage velocities.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# Integrator codes (the names users pass are mapped in ``integrators.py``).
EULER = 0
SEMI_IMPLICIT_EULER = 1
MIDPOINT = 2
RK4 = 3
VERLET = 4
IMPLICIT_EULER = 5

# Scratch slots, each (n, d), in ``scratch[env, slot]``.
_F, _X0, _V0, _XT, _VT, _ACC_X, _ACC_V, _A, _A2 = range(9)
NUM_SCRATCH_SLOTS = 9

# Below this spring length (m) the spring direction is undefined and the spring adds no force.
SPRING_MIN_LENGTH = 1e-12


@njit(cache=True)
def accumulate_forces(x, v, t, ctrl, params, f):
    """Clear ``f`` (n, d) and add every force object's contribution at state (x, v, t).

    Forces (handout, "Forces"): gravity f = m G; viscous drag f = -k v; damped spring
    f_a = -[ks(|l| - r) + kd (l_dot . l)/|l|] l/|l|, f_b = -f_a with l = x_a - x_b;
    point attractor f = -s m (x - c)/(|x - c|^2 + e^2)^1.5; wind f = base + amp sin(w t + phase);
    control f = ctrl (N, held constant over a call).
    """
    (mass, _inv_mass, gravity, drag, spring_ij, rest, ks, kd,
     att_c, att_s, att_e, wind_base, wind_amp, wind_w, wind_phase) = params
    n, d = x.shape
    # 1. clear the accumulators; the control force is the first contribution
    for i in range(n):
        for k in range(d):
            f[i, k] = ctrl[i, k]
    # 2. every force object adds its contribution
    for g in range(gravity.shape[0]):
        for i in range(n):
            for k in range(d):
                f[i, k] += mass[i] * gravity[g, k]
    for q in range(drag.shape[0]):
        for i in range(n):
            for k in range(d):
                f[i, k] -= drag[q] * v[i, k]
    for s in range(spring_ij.shape[0]):
        a = spring_ij[s, 0]
        b = spring_ij[s, 1]
        length2 = 0.0
        ldot_l = 0.0
        for k in range(d):
            lk = x[a, k] - x[b, k]
            length2 += lk * lk
            ldot_l += (v[a, k] - v[b, k]) * lk
        length = math.sqrt(length2)
        if length > SPRING_MIN_LENGTH:
            # scalar magnitude over |l|, so that f_a = -coef * l
            coef = (ks[s] * (length - rest[s]) + kd[s] * ldot_l / length) / length
            for k in range(d):
                fk = coef * (x[a, k] - x[b, k])
                f[a, k] -= fk
                f[b, k] += fk
    for c in range(att_s.shape[0]):
        e2 = att_e[c] * att_e[c]
        for i in range(n):
            r2 = 0.0
            for k in range(d):
                r2 += (x[i, k] - att_c[c, k]) ** 2
            scale = att_s[c] * mass[i] / ((r2 + e2) * math.sqrt(r2 + e2))
            for k in range(d):
                f[i, k] -= scale * (x[i, k] - att_c[c, k])
    for w in range(wind_w.shape[0]):
        s_t = math.sin(wind_w[w] * t + wind_phase[w])
        for i in range(n):
            for k in range(d):
                f[i, k] += wind_base[w, k] + wind_amp[w, k] * s_t


@njit(cache=True)
def accelerations(x, v, t, ctrl, params, f, a):
    """Derivative evaluation for one system: fill ``f`` (forces, N) and ``a = f/m`` (m/s^2)."""
    accumulate_forces(x, v, t, ctrl, params, f)
    inv_mass = params[1]
    n, d = x.shape
    # 3. gather: dv/dt = f/m (dx/dt = v needs no copy)
    for i in range(n):
        for k in range(d):
            a[i, k] = f[i, k] * inv_mass[i]


@njit(cache=True)
def collide(x, v, walls):
    """Point-plane collisions for one system (handout, "Bouncing off the walls").

    Detection: (X - P) . N < eps and N . V < 0. Response: V' = V_T - k_r V_N, i.e.
    V' = V - (1 + k_r)(N . V) N. Penetration fix: a particle behind the plane, (X - P) . N < 0,
    is moved back onto it along N. Returns the number of impacts.
    """
    point, normal, restitution, eps = walls
    n, d = x.shape
    contacts = 0
    for w in range(normal.shape[0]):
        for i in range(n):
            depth = 0.0
            vn = 0.0
            for k in range(d):
                depth += (x[i, k] - point[w, k]) * normal[w, k]
                vn += v[i, k] * normal[w, k]
            if depth < eps:
                if vn < 0.0:
                    impulse = (1.0 + restitution[w]) * vn
                    for k in range(d):
                        v[i, k] -= impulse * normal[w, k]
                    contacts += 1
                if depth < 0.0:
                    for k in range(d):
                        x[i, k] -= depth * normal[w, k]
    return contacts


@njit(cache=True)
def _axpy(out, base, h, rate):
    """out = base + h * rate, elementwise over (n, d)."""
    n, d = out.shape
    for i in range(n):
        for k in range(d):
            out[i, k] = base[i, k] + h * rate[i, k]


@njit(cache=True)
def advance_system(method, x, v, t, ctrl, h, num_substeps, params, walls, scratch):
    """Advance one system by ``num_substeps`` substeps of ``h`` seconds, colliding after each.

    ``x, v`` (n, d) are updated in place; ``scratch`` is (NUM_SCRATCH_SLOTS, n, d).
    Returns (new time, number of wall impacts).
    """
    n, d = x.shape
    f = scratch[_F]
    x0 = scratch[_X0]
    v0 = scratch[_V0]
    xt = scratch[_XT]
    vt = scratch[_VT]
    acc_x = scratch[_ACC_X]
    acc_v = scratch[_ACC_V]
    a = scratch[_A]
    a2 = scratch[_A2]
    contacts = 0
    if method == VERLET:
        # the first force evaluation of a call; later substeps reuse the last one
        accelerations(x, v, t, ctrl, params, f, a)
    for _ in range(num_substeps):
        if method == EULER:
            # y <- y + h f(y)
            accelerations(x, v, t, ctrl, params, f, a)
            for i in range(n):
                for k in range(d):
                    x[i, k] += h * v[i, k]
                    v[i, k] += h * a[i, k]
        elif method == SEMI_IMPLICIT_EULER:
            # v <- v + h a(x, v); x <- x + h v (the new v)
            accelerations(x, v, t, ctrl, params, f, a)
            for i in range(n):
                for k in range(d):
                    v[i, k] += h * a[i, k]
                    x[i, k] += h * v[i, k]
        elif method == MIDPOINT:
            # y <- y + h f(y + (h/2) f(y))
            accelerations(x, v, t, ctrl, params, f, a)
            _axpy(xt, x, 0.5 * h, v)
            _axpy(vt, v, 0.5 * h, a)
            accelerations(xt, vt, t + 0.5 * h, ctrl, params, f, a)
            for i in range(n):
                for k in range(d):
                    x[i, k] += h * vt[i, k]
                    v[i, k] += h * a[i, k]
        elif method == RK4:
            # k1 = f(y), k2 = f(y + h/2 k1), k3 = f(y + h/2 k2), k4 = f(y + h k3)
            # y <- y + h/6 (k1 + 2 k2 + 2 k3 + k4); position rates are the stage velocities
            x0[:, :] = x
            v0[:, :] = v
            accelerations(x0, v0, t, ctrl, params, f, a)
            for i in range(n):
                for k in range(d):
                    acc_x[i, k] = v0[i, k]
                    acc_v[i, k] = a[i, k]
                    xt[i, k] = x0[i, k] + 0.5 * h * v0[i, k]
                    vt[i, k] = v0[i, k] + 0.5 * h * a[i, k]
            accelerations(xt, vt, t + 0.5 * h, ctrl, params, f, a)
            for i in range(n):
                for k in range(d):
                    acc_x[i, k] += 2.0 * vt[i, k]
                    acc_v[i, k] += 2.0 * a[i, k]
                    xt[i, k] = x0[i, k] + 0.5 * h * vt[i, k]
                    vt[i, k] = v0[i, k] + 0.5 * h * a[i, k]
            accelerations(xt, vt, t + 0.5 * h, ctrl, params, f, a)
            for i in range(n):
                for k in range(d):
                    acc_x[i, k] += 2.0 * vt[i, k]
                    acc_v[i, k] += 2.0 * a[i, k]
                    xt[i, k] = x0[i, k] + h * vt[i, k]
                    vt[i, k] = v0[i, k] + h * a[i, k]
            accelerations(xt, vt, t + h, ctrl, params, f, a)
            for i in range(n):
                for k in range(d):
                    x[i, k] = x0[i, k] + (h / 6.0) * (acc_x[i, k] + vt[i, k])
                    v[i, k] = v0[i, k] + (h / 6.0) * (acc_v[i, k] + a[i, k])
        elif method == VERLET:
            # velocity Verlet: x <- x + h v + h^2/2 a; v_half = v + h/2 a;
            # a' = a(x, v_half, t + h) (velocity-dependent forces see the half-step velocity);
            # v <- v_half + h/2 a'; a' is reused as the next substep's a.
            for i in range(n):
                for k in range(d):
                    x[i, k] += h * v[i, k] + 0.5 * h * h * a[i, k]
                    v[i, k] += 0.5 * h * a[i, k]
            accelerations(x, v, t + h, ctrl, params, f, a2)
            for i in range(n):
                for k in range(d):
                    v[i, k] += 0.5 * h * a2[i, k]
                    a[i, k] = a2[i, k]
        t += h
        contacts += collide(x, v, walls)
    return t, contacts


@njit(cache=True)
def _check_finite_and_slow(x, v, speed_limit):
    """True if every entry of x, v is finite and every particle's speed is <= speed_limit."""
    n, d = x.shape
    limit2 = speed_limit * speed_limit
    for i in range(n):
        speed2 = 0.0
        for k in range(d):
            if not (math.isfinite(x[i, k]) and math.isfinite(v[i, k])):
                return False
            speed2 += v[i, k] * v[i, k]
        if not speed2 <= limit2:
            return False
    return True


@njit(cache=True)
def advance_batch(method, x, v, t, ctrl, h, num_substeps, params, walls, scratch,
                  speed_limit,
                  # outputs
                  contacts, healthy):
    """Advance every system of the batch; ``x, v, ctrl`` are (num_envs, n, d), ``t`` (num_envs,).

    ``scratch`` is (num_envs, NUM_SCRATCH_SLOTS, n, d). Writes the wall impacts of each system
    into ``contacts`` (num_envs,) and into ``healthy`` (num_envs,) whether its state stayed finite
    with every speed <= ``speed_limit`` (m/s).
    """
    for e in range(x.shape[0]):
        t[e], contacts[e] = advance_system(method, x[e], v[e], t[e], ctrl[e], h, num_substeps,
                                           params, walls, scratch[e])
        healthy[e] = _check_finite_and_slow(x[e], v[e], speed_limit)


@njit(cache=True, parallel=True)
def advance_batch_parallel(method, x, v, t, ctrl, h, num_substeps, params, walls, scratch,
                           speed_limit, contacts, healthy):
    """``advance_batch`` with the batch axis split over threads (systems are independent)."""
    for e in prange(x.shape[0]):
        t[e], contacts[e] = advance_system(method, x[e], v[e], t[e], ctrl[e], h, num_substeps,
                                           params, walls, scratch[e])
        healthy[e] = _check_finite_and_slow(x[e], v[e], speed_limit)


@njit(cache=True)
def batch_accelerations(x, v, t, ctrl, params, f, a):
    """Derivative evaluation over a batch: ``a[e] = f[e]/m`` for every system e."""
    for e in range(x.shape[0]):
        accelerations(x[e], v[e], t[e], ctrl[e], params, f[e], a[e])


@njit(cache=True)
def batch_energy(x, v, params, out):
    """Mechanical energy (J) of each system into ``out`` (num_envs, 3): kinetic, gravitational
    plus attractor potential, spring potential.

    KE = sum 1/2 m |v|^2; U_grav = -sum m G . x; U_att = -sum s m / sqrt(|x - c|^2 + e^2);
    U_spring = sum 1/2 ks (|l| - r)^2.
    """
    (mass, _inv_mass, gravity, _drag, spring_ij, rest, ks, _kd,
     att_c, att_s, att_e, _wb, _wa, _ww, _wp) = params
    num_envs, n, d = x.shape
    for e in range(num_envs):
        kinetic = 0.0
        potential = 0.0
        spring = 0.0
        for i in range(n):
            for k in range(d):
                kinetic += 0.5 * mass[i] * v[e, i, k] ** 2
                for g in range(gravity.shape[0]):
                    potential -= mass[i] * gravity[g, k] * x[e, i, k]
            for c in range(att_s.shape[0]):
                r2 = 0.0
                for k in range(d):
                    r2 += (x[e, i, k] - att_c[c, k]) ** 2
                potential -= att_s[c] * mass[i] / math.sqrt(r2 + att_e[c] ** 2)
        for s in range(spring_ij.shape[0]):
            length2 = 0.0
            for k in range(d):
                length2 += (x[e, spring_ij[s, 0], k] - x[e, spring_ij[s, 1], k]) ** 2
            spring += 0.5 * ks[s] * (math.sqrt(length2) - rest[s]) ** 2
        out[e, 0] = kinetic
        out[e, 1] = potential
        out[e, 2] = spring


def new_scratch(num_envs: int, num_particles: int, dim: int) -> np.ndarray:
    """Workspace for ``advance_batch``: (num_envs, NUM_SCRATCH_SLOTS, n, d) float64, once."""
    return np.zeros((num_envs, NUM_SCRATCH_SLOTS, num_particles, dim))
