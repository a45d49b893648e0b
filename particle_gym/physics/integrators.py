"""The integrators, one function each, and the table of what each costs and where it is stable.

Each explicit method advances a block of W systems (``lanes``: x, v, ctrl (n, d, W) and t (W,),
see ``lanes.py``) by one substep of ``h`` seconds in place, written from its textbook definition
on the phase-space vector y = [x, v] with dy/dt = [v, a(x, v, t)] (``forces.accelerations`` of
the model's ``dyn``, a ``forces.Dynamics``). Each is compiled once per lane width and d, and
LLVM inlines it into every driver that calls it (``forceinline``: a call of a function taking
the driver's bundles costs as much as a small chain's substep); it calls the derivative
evaluation from one place, inlined the same way. (numba's own inliner, ``inline="always"``,
gave the same machine code but typed the method again at every call site: most of a cold
compile.) A function that numba inlines must not assign to an element of a bundle's array
through the bundle (``scratch.t_stage[lane] = ...``): numba's inliner loses such writes. Bind
the array to a name first (``t_stage = scratch.t_stage``); the golden trajectories catch it.
``scratch`` is the block's named workspace. Implicit Euler (``implicit.py``) solves one system
per block.

:data:`INTEGRATORS` maps each name to an :class:`IntegratorInfo`: its order, force evaluations
per substep, stability limit and one-step amplification matrix on the linear test equation; the
automatic substep rule (``substeps.py``) and the accuracy report read them from there.
The substep loop (``lanes.run_substeps``) is compiled per method from the ``substep`` and
``begin`` of its entry, so only the methods in use are ever compiled.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from particle_gym.physics.forces import accelerations
from particle_gym.physics.implicit import implicit_euler
from particle_gym.physics.jit import LANE_FLAGS, kernel

# --- the methods ----------------------------------------------------------------------------


@kernel(forceinline=True, **LANE_FLAGS)
def euler(dyn, lanes, h, scratch, width, dim):
    """Explicit Euler: y <- y + h f(y)."""
    x, v, a = lanes.x, lanes.v, scratch.a
    accelerations(dyn, x, v, lanes.t, lanes.ctrl, scratch.f, a, scratch.tmp, width, dim)
    for i in range(x.shape[0]):
        for k in range(dim):
            for lane in range(width):
                x[i, k, lane] += h * v[i, k, lane]
                v[i, k, lane] += h * a[i, k, lane]


@kernel(forceinline=True, **LANE_FLAGS)
def semi_implicit_euler(dyn, lanes, h, scratch, width, dim):
    """Semi-implicit (symplectic) Euler: v <- v + h a(x, v); x <- x + h v (the new v)."""
    x, v, a = lanes.x, lanes.v, scratch.a
    accelerations(dyn, x, v, lanes.t, lanes.ctrl, scratch.f, a, scratch.tmp, width, dim)
    for i in range(x.shape[0]):
        for k in range(dim):
            for lane in range(width):
                v[i, k, lane] += h * a[i, k, lane]
                x[i, k, lane] += h * v[i, k, lane]


@kernel(forceinline=True, **LANE_FLAGS)
def midpoint(dyn, lanes, h, scratch, width, dim):
    """Explicit midpoint: y <- y + h f(y + (h/2) f(y)). (Stages in a loop around one
    derivative evaluation, which is compiled in once; stage 0 evaluates at y itself, the
    later stages at the stage state in ``scratch.xt``, ``scratch.vt``.)"""
    x, v, a = lanes.x, lanes.v, scratch.a
    xt, vt = scratch.xt, scratch.vt
    n = x.shape[0]
    t, t_stage = lanes.t, scratch.t_stage
    for stage in range(2):
        if stage == 0:
            x_at, v_at, t_at = lanes.x, lanes.v, t
        else:
            x_at, v_at, t_at = scratch.xt, scratch.vt, t_stage
        accelerations(dyn, x_at, v_at, t_at, lanes.ctrl, scratch.f, scratch.a,
                      scratch.tmp, width, dim)
        if stage == 0:
            for i in range(n):
                for k in range(dim):
                    for lane in range(width):
                        xt[i, k, lane] = x[i, k, lane] + 0.5 * h * v[i, k, lane]
                        vt[i, k, lane] = v[i, k, lane] + 0.5 * h * a[i, k, lane]
            for lane in range(width):
                t_stage[lane] = t[lane] + 0.5 * h
        else:
            for i in range(n):
                for k in range(dim):
                    for lane in range(width):
                        x[i, k, lane] += h * vt[i, k, lane]
                        v[i, k, lane] += h * a[i, k, lane]


@kernel(forceinline=True, **LANE_FLAGS)
def rk4(dyn, lanes, h, scratch, width, dim):
    """Classical Runge-Kutta:
    k1 = f(y), k2 = f(y + h/2 k1), k3 = f(y + h/2 k2), k4 = f(y + h k3),
    y <- y + h/6 (k1 + 2 k2 + 2 k3 + k4); the position rates are the stage velocities.
    (Stages in a loop around one derivative evaluation, which is compiled in once; stage 0
    evaluates at y itself, the later stages at the stage state in ``scratch.xt``,
    ``scratch.vt``.)"""
    x, v, a = lanes.x, lanes.v, scratch.a
    x0, v0, xt, vt = scratch.x0, scratch.v0, scratch.xt, scratch.vt
    acc_x, acc_v = scratch.acc_x, scratch.acc_v
    n = x.shape[0]
    t, t_stage = lanes.t, scratch.t_stage
    for i in range(n):
        for k in range(dim):
            for lane in range(width):
                x0[i, k, lane] = x[i, k, lane]
                v0[i, k, lane] = v[i, k, lane]
    for stage in range(4):
        if stage == 0:
            x_at, v_at, t_at = lanes.x, lanes.v, t
        else:
            x_at, v_at, t_at = scratch.xt, scratch.vt, t_stage
        accelerations(dyn, x_at, v_at, t_at, lanes.ctrl, scratch.f, scratch.a,
                      scratch.tmp, width, dim)
        if stage == 0:  # k1 = f(y)
            for i in range(n):
                for k in range(dim):
                    for lane in range(width):
                        acc_x[i, k, lane] = v0[i, k, lane]
                        acc_v[i, k, lane] = a[i, k, lane]
                        xt[i, k, lane] = x0[i, k, lane] + 0.5 * h * v0[i, k, lane]
                        vt[i, k, lane] = v0[i, k, lane] + 0.5 * h * a[i, k, lane]
            for lane in range(width):
                t_stage[lane] = t[lane] + 0.5 * h
        elif stage == 1:  # k2 = f(y + h/2 k1)
            for i in range(n):
                for k in range(dim):
                    for lane in range(width):
                        acc_x[i, k, lane] += 2.0 * vt[i, k, lane]
                        acc_v[i, k, lane] += 2.0 * a[i, k, lane]
                        xt[i, k, lane] = x0[i, k, lane] + 0.5 * h * vt[i, k, lane]
                        vt[i, k, lane] = v0[i, k, lane] + 0.5 * h * a[i, k, lane]
        elif stage == 2:  # k3 = f(y + h/2 k2)
            for i in range(n):
                for k in range(dim):
                    for lane in range(width):
                        acc_x[i, k, lane] += 2.0 * vt[i, k, lane]
                        acc_v[i, k, lane] += 2.0 * a[i, k, lane]
                        xt[i, k, lane] = x0[i, k, lane] + h * vt[i, k, lane]
                        vt[i, k, lane] = v0[i, k, lane] + h * a[i, k, lane]
            for lane in range(width):
                t_stage[lane] = t[lane] + h
        else:  # k4 = f(y + h k3)
            for i in range(n):
                for k in range(dim):
                    for lane in range(width):
                        x[i, k, lane] = x0[i, k, lane] + (h / 6.0) * (acc_x[i, k, lane]
                                                                      + vt[i, k, lane])
                        v[i, k, lane] = v0[i, k, lane] + (h / 6.0) * (acc_v[i, k, lane]
                                                                      + a[i, k, lane])


@kernel(**LANE_FLAGS)
def verlet_begin(dyn, lanes, scratch, width, dim):
    """Velocity Verlet's first force evaluation of a call, a = a(x, v, t) into ``scratch.a``;
    later substeps reuse the last one."""
    accelerations(dyn, lanes.x, lanes.v, lanes.t, lanes.ctrl, scratch.f, scratch.a,
                  scratch.tmp, width, dim)


@kernel(inline="always", **LANE_FLAGS)
def nothing_to_begin(dyn, lanes, scratch, width, dim):
    """What a method without a per-call start (all but Verlet) does before its substeps."""
    return None


@kernel(forceinline=True, **LANE_FLAGS)
def verlet(dyn, lanes, h, scratch, width, dim):
    """Velocity Verlet: x <- x + h v + h^2/2 a;  v_half = v + h/2 a;
    a' = a(x, v_pred, t + h) with v_pred = v_half + h/2 a = v + h a;  v <- v_half + h/2 a';
    a' is evaluated into ``scratch.a`` (a is not read after the first loop) and is the next
    substep's a.

    Position-only forces never read v_pred: the method is then exactly velocity Verlet
    (symplectic, order 2). Velocity-dependent forces (spring damping, drag) see the
    Euler-predicted end velocity v_pred, off the true v(t + h) by O(h^2), so the order stays 2
    (at v_half, off by O(h), it would fall to 1); this is the lambda = 1 member of Groot &
    Warren's (1997) modified velocity Verlet. Cost: on pure damping (a = -c v) the real-axis
    stability limit is h c <= 1 (2 at v_half).
    """
    x, v, a, vt = lanes.x, lanes.v, scratch.a, scratch.vt
    n = x.shape[0]
    t, t_stage = lanes.t, scratch.t_stage
    for i in range(n):
        for k in range(dim):
            for lane in range(width):
                x[i, k, lane] += h * v[i, k, lane] + 0.5 * h * h * a[i, k, lane]
                v[i, k, lane] += 0.5 * h * a[i, k, lane]
                vt[i, k, lane] = v[i, k, lane] + 0.5 * h * a[i, k, lane]
    for lane in range(width):
        t_stage[lane] = t[lane] + h
    accelerations(dyn, x, vt, t_stage, lanes.ctrl, scratch.f, a, scratch.tmp, width, dim)
    for i in range(n):
        for k in range(dim):
            for lane in range(width):
                v[i, k, lane] += 0.5 * h * a[i, k, lane]


# --- amplification on the linear test equation x'' = -k x - c x' ------------------------------


def _exponential_sum(order: int):
    """One-step map of an explicit Runge-Kutta method of ``order`` <= 4 stages on a linear
    system: the truncated exponential sum_p (h J)^p / p!, J = [[0, 1], [-k, -c]]."""
    def amplification(h, k, c):
        hj = _h_jacobian(h, k, c)
        out = term = np.broadcast_to(np.eye(2), hj.shape)
        for p in range(1, order + 1):
            term = term @ hj / p
            out = out + term
        return out
    return amplification


def _h_jacobian(h, k, c):
    zero = np.zeros_like(k)
    return np.stack([np.stack([zero, h * np.ones_like(k)], axis=-1),
                     np.stack([-h * k, -h * c], axis=-1)], axis=-2)


def _semi_implicit_euler_amplification(h, k, c):
    # v' = v + h (-k x - c v), x' = x + h v'
    one = np.ones_like(k)
    return np.stack([np.stack([one - h * h * k, h * (one - h * c)], axis=-1),
                     np.stack([-h * k, one - h * c], axis=-1)], axis=-2)


def _verlet_amplification(h, k, c):
    # state (x, v, a): x' = x + h v + h^2/2 a, v_half = v + h/2 a, a' = -k x' - c (v + h a),
    # v' = v_half + h/2 a'; columns are the images of unit x, v, a
    one, zero = np.ones_like(k), np.zeros_like(k)
    cols = []
    for x, v, a in ((one, zero, zero), (zero, one, zero), (zero, zero, one)):
        x1 = x + h * v + 0.5 * h * h * a
        a1 = -k * x1 - c * (v + h * a)
        v1 = v + 0.5 * h * a + 0.5 * h * a1
        cols.append(np.stack([x1, v1, a1], axis=-1))
    return np.stack(cols, axis=-1)


def _implicit_euler_amplification(h, k, c):
    # on a linear system the linearisation is exact: backward Euler (I - h J)^-1
    hj = _h_jacobian(h, k, c)
    return np.linalg.inv(np.broadcast_to(np.eye(2), hj.shape) - hj)


# --- the table ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class IntegratorInfo:
    """What an integrator costs and where it is stable.

    Attributes:
        code: the compile-time code the kernels dispatch on (its index in INTEGRATORS).
        order: global order of accuracy on smooth problems.
        evals_per_substep: force evaluations per substep.
        evals_per_call: extra force evaluations per ``step`` call (Verlet's first one).
        stability_limit: largest stable h*omega on an undamped linear spring (inf: none needed,
            0: unstable for every h on an undamped spring).
        lanes: True if it steps W systems at once (SIMD lanes), False for one system per block.
        amplification: ``(h, k, c) -> (..., m, m)`` one-step map on x'' = -k x - c x', as the
            kernel codes it (m = 2 for the state (x, v), 3 for Verlet's (x, v, a)); k, c
            broadcast to a common shape.
        substep: the compiled function (dyn, lanes, h, scratch, width, dim).
        begin: the compiled function (dyn, lanes, scratch, width, dim) run once per call before
            the substeps (Verlet's first force evaluation; :func:`nothing_to_begin` for the
            others).
    """

    code: int
    order: int
    evals_per_substep: int
    evals_per_call: int
    stability_limit: float
    lanes: bool
    amplification: Callable
    substep: object
    begin: object


INTEGRATORS: dict[str, IntegratorInfo] = {
    # explicit Euler and midpoint amplify an undamped oscillation at every h > 0
    "euler": IntegratorInfo(0, 1, 1, 0, 0.0, True, _exponential_sum(1), euler,
                            nothing_to_begin),
    "semi_implicit_euler": IntegratorInfo(1, 1, 1, 0, 2.0, True,
                                          _semi_implicit_euler_amplification,
                                          semi_implicit_euler, nothing_to_begin),
    "midpoint": IntegratorInfo(2, 2, 2, 0, 0.0, True, _exponential_sum(2), midpoint,
                               nothing_to_begin),
    "rk4": IntegratorInfo(3, 4, 4, 0, 2.0 * math.sqrt(2.0), True, _exponential_sum(4), rk4,
                          nothing_to_begin),
    # order 2 also with velocity-dependent forces: they are evaluated at v + h a (see verlet)
    "verlet": IntegratorInfo(4, 2, 1, 1, 2.0, True, _verlet_amplification, verlet,
                             verlet_begin),
    # linearised backward Euler: one force evaluation plus one Jacobian assembly and one
    # symmetric positive definite solve per substep; stable at every h (A-stable, L-stable)
    "implicit_euler": IntegratorInfo(5, 1, 1, 0, math.inf, False,
                                     _implicit_euler_amplification, implicit_euler,
                                     nothing_to_begin),
}
assert [info.code for info in INTEGRATORS.values()] == list(range(len(INTEGRATORS)))
