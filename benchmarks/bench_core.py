"""Substeps/s of the compiled particle core vs the same step in plain numpy; batch-thread crossover.

Run: ``python benchmarks/bench_core.py`` (about 2-3 minutes; ``--quick``: well under a minute).

The scene: a 2-D chain of 10 particles (0.1 kg) joined by 9 damped springs
(k_s = 100 N/m, k_d = 0.5 N s/m, rest 0.2 m), gravity 9.81 m/s^2, drag 0.05 N s/m, the 4 walls of
a 2 m x 2 m box (k_r = 0.8), a random constant control force, h = 0.01 s. Each system starts
at 1 m height with random velocities of up to 2 m/s, so it falls and bounces off the walls.

Three things are printed:

1. Agreement: the numpy step below and the compiled kernels, run from the same start for
   ``--check-substeps`` substeps, must agree bit for bit for the explicit methods, which do the
   same arithmetic in the same order, and for implicit Euler to ``--tolerance`` relative to the
   state's scale (max abs difference of x over max(1 m, max |x|), of v over max(1 m/s,
   max |v|)): the numpy side solves each substep's linear system with ``np.linalg.solve``, the
   kernels by block Thomas elimination (a chain), and the two round differently. That
   difference is compared substep by substep, the numpy side restarting each substep from the
   kernels' state: over a run it grows, through the located impacts (a crossing time found on
   a state off by round-off), and once it tips a contact decision (an arrival held or bounced)
   the other way it is as large as the step. Each system's
   wall contacts, impacts and fixes must also be equal, and there must be impacts (the column
   "re-stepped" shows how many system-substeps went through the located-impact path). The
   script exits with status 1 if they do not agree.
2. Substeps per second for every integrator of ``particle_gym.physics.INTEGRATORS``: numpy vs
   compiled, for one system and for a batch of 1024 (compiled serial and ``parallel=True``),
   and the ratios. ``--substeps-per-call`` substeps are done per call (both sides), so the
   Python cost of one call is spread over them; the column "compiled, 1/call" shows the rate when
   every substep is its own ``ParticleSystem.step`` call.
3. Where threads over the batch start to pay: ``ParticleSystem(parallel=False)`` vs
   ``parallel=True`` (a Python thread per core, each stepping a part of the batch) at several
   ``num_envs``, for the env's two benchmark settings (default:
   ChainReach-v0's registered particles, integrator and substeps per call; heavy: 10 particles,
   rk4, 10 substeps per call), the chain of ``chain_model`` with that many particles.

The numpy version is this file's own vectorised implementation of the same forces, integrators
and wall contact model, written from the formulas (the kernels are not called): arrays of shape
(num_envs, n, d), spring forces gathered into the particles with 0/1 incidence-matrix matmuls
(faster here than ``np.add.at``, ``einsum`` or ``tensordot``), walls in a Python loop of 4. The
contact model (``particle_gym/physics/collisions.py``): pairs resting on a wall are held (the
inward normal part of their acceleration removed in every derivative evaluation), a system
with a particle that crossed a wall during a substep is stepped again alone from the substep's
start, stopping at each impact located in time, and then every system gets the arrival rules
(bounce above the walls' rest speed, else stop), the projection onto the plane and its new
holds. The re-stepping is a plain Python loop over the systems that need it.
"""

from __future__ import annotations

import argparse
import sys
import time
import types
from typing import NamedTuple

import numpy as np
from _common import (
    fmt_rate,
    load_average,
    machine_header,
    measure,
    measure_interleaved,
    print_table,
)

from particle_gym.physics import INTEGRATORS, ModelBuilder, ParticleSystem
from particle_gym.physics.collisions import (
    HOLD_SPEED,
    MAX_COLLISION_PASSES,
    MAX_EVENTS_PER_SUBSTEP,
    MAX_POLISH_ITERATIONS,
    MAX_RELOCATIONS,
    POLISH_ITERATIONS,
    POLISH_TOLERANCE,
    TOUCH,
)
from particle_gym.physics.forces import SPRING_MIN_LENGTH
from particle_gym.physics.lanes import LANE_WIDTH

H = 0.01  # s, the substep of the benchmark scene


def chain_model(n_particles: int = 10):
    """The benchmark chain: n particles, n - 1 springs, gravity, drag, a 2 m x 2 m box."""
    b = ModelBuilder(dim=2)
    for i in range(n_particles):
        b.add_particle([(i - (n_particles - 1) / 2.0) * 0.2, 1.0], mass=0.1)
    for i in range(n_particles - 1):
        b.add_spring(i, i + 1, stiffness=100.0, damping=0.5, rest_length=0.2)
    b.add_gravity([0.0, -9.81])
    b.add_drag(0.05)
    b.add_box(lower=[-1.0, 0.0], upper=[1.0, 2.0], restitution=0.8)
    return b.finalize()


def initial_state(model, num_envs: int, seed: int = 0):
    """(x, v, control), each (num_envs, n, d): positions jittered by 5 cm around the model's,
    velocities uniform in [-2, 2] m/s, control forces uniform in [-0.3, 0.3] N."""
    rng = np.random.default_rng(seed)
    shape = (num_envs, *model.initial_position.shape)
    x = model.initial_position + rng.uniform(-0.05, 0.05, shape)
    v = rng.uniform(-2.0, 2.0, shape)
    ctrl = rng.uniform(-0.3, 0.3, shape)
    return x, v, ctrl


# --- the same step, written plainly with numpy --------------------------------------------------


def cubic_hermite(u, d0, m0, d1, m1):
    """p(u), u in [0, 1], of the cubic with p(0) = d0, p'(0) = m0, p(1) = d1, p'(1) = m1."""
    u2 = u * u
    u3 = u2 * u
    return ((2.0 * u3 - 3.0 * u2 + 1.0) * d0 + (u3 - 2.0 * u2 + u) * m0
            + (3.0 * u2 - 2.0 * u3) * d1 + (u3 - u2) * m1)


def hermite_root(d0, vn0, d1, vn1, span):
    """The earliest s in [0, span] (s) at which the cubic Hermite interpolant of a depth with
    d(0) = d0, d'(0) = vn0, d(span) = d1 < 0, d'(span) = vn1 turns negative: the first of 16
    samples below zero brackets it, Illinois false position narrows the bracket to round-off
    (as ``physics.collisions.hermite_root``)."""
    m0 = span * vn0
    m1 = span * vn1
    lo, p_lo = 0.0, d0
    hi, p_hi = 1.0, d1
    for k in range(1, 17):
        u = k / 16.0
        p = cubic_hermite(u, d0, m0, d1, m1)
        if p < 0.0:
            hi, p_hi = u, p
            break
        lo, p_lo = u, p
    side = 0
    for _ in range(40):
        if p_lo - p_hi <= 0.0:
            break
        mid = (lo * (-p_hi) + hi * p_lo) / (p_lo - p_hi)
        if not (lo < mid < hi):
            break
        p = cubic_hermite(mid, d0, m0, d1, m1)
        if p < 0.0:
            hi, p_hi = mid, p
            if side == -1:
                p_lo *= 0.5
            side = -1
        else:
            lo, p_lo = mid, p
            if side == 1:
                p_hi *= 0.5
            side = 1
        if hi - lo <= 1e-15:
            break
    return span * hi


class Tally(NamedTuple):
    """What a call of :meth:`NumpySystem.step` counts per system, each (num_envs,) int64: the
    wall ``contacts`` (impacts, and one per held pair and substep), the ``impacts``, the
    ``fixes`` (particles moved back from more than TOUCH behind a wall), and ``restepped``, the
    substeps the system was stepped again through located impacts."""

    contacts: np.ndarray
    impacts: np.ndarray
    fixes: np.ndarray
    restepped: np.ndarray

    @classmethod
    def zeros(cls, num_envs: int) -> Tally:
        return cls(*[np.zeros(num_envs, dtype=np.int64) for _ in range(4)])

    def of(self, e: int) -> Tally:
        """The counters of system ``e`` (views: adding to them adds to this tally)."""
        return Tally(*[a[e:e + 1] for a in self])


class NumpySystem:
    """The particle step vectorised over (num_envs, n, d) numpy arrays, from the formulas.

    Same model, same integrator definitions (the textbook ones), same wall contact model, but
    none of the compiled kernels. ``x, v, ctrl``: (num_envs, n, d); ``t``: (num_envs,);
    ``held``: (n_walls, num_envs, n) 1.0 for a pair (wall w, particle i) the wall holds, else
    0.0 (None: no walls).

    The contact model, after every substep (walls in order, particles independent):

    * held pairs (depth d = (X - P) . N <= TOUCH, v_n = V . N <= HOLD_SPEED) lose the inward
      normal part of the acceleration in every derivative evaluation of the substep,
      a <- a - min(a . N, 0) N (:meth:`hold`);
    * the systems with a particle more than TOUCH behind a wall are stepped again, one at a
      time, from the substep's start through their impacts (:meth:`locate_impacts`);
    * then every system gets the instantaneous rules (:meth:`settle`): arrival (bounce or
      stop), projection onto the plane, the new hold mask.

    The operations are those of the kernels in the same order, so the explicit methods agree
    bit for bit (numpy's float64 elementwise operations round like the scalar code).
    """

    def __init__(self, model, integrator: str):
        self.integrator = integrator
        self.mass = model.particle_mass[:, None]  # (n, 1) kg
        self.inv_mass = model.particle_inv_mass[:, None]  # (n, 1) 1/kg
        self.gravity = np.array(model.gravity_acceleration)  # (n_gravity, d) m/s^2
        self.drag = np.array(model.drag_coefficient)  # (n_drag,) N s/m
        self.ia = np.array(model.spring_ij[:, 0])
        self.ib = np.array(model.spring_ij[:, 1])
        self.rest = np.array(model.spring_rest_length)
        self.ks = np.array(model.spring_stiffness)
        self.kd = np.array(model.spring_damping)
        n, s = model.num_particles, model.num_springs
        # 0/1 incidence matrices (n, n_springs): particle i is end a (or b) of spring s
        self.end_a = np.zeros((n, s))
        self.end_a[self.ia, np.arange(s)] = 1.0
        self.end_b = np.zeros((n, s))
        self.end_b[self.ib, np.arange(s)] = 1.0
        self.wall_point = np.array(model.wall_point)
        self.wall_normal = np.array(model.wall_normal)
        self.wall_restitution = np.array(model.wall_restitution)
        self.rest_speed = float(model.walls.rest_speed)
        self.num_walls = self.wall_normal.shape[0]
        # one position pass suffices unless two walls meet at an angle other than 0 or 90 deg
        self.one_pass = True
        for a in range(self.num_walls):
            for b in range(a + 1, self.num_walls):
                dot = 0.0
                for k in range(self.wall_normal.shape[1]):
                    dot += self.wall_normal[a, k] * self.wall_normal[b, k]
                if not (dot == 0.0 or abs(dot) == 1.0):
                    self.one_pass = False

    # --- forces ---------------------------------------------------------------------------------

    def accel(self, x, v, t, ctrl, held=None):
        """a = f/m (num_envs, n, d), m/s^2, with the walls' hold on the ``held`` pairs."""
        a = self.forces(x, v, t, ctrl) * self.inv_mass
        if held is not None and held.any():
            a = self.hold(a, held)
        return a

    def hold(self, a, held):
        """The held pairs' contact force: a <- a - min(a . N, 0) N, walls in turn."""
        for w, nrm in enumerate(self.wall_normal):
            inward = np.minimum(self.along(a, w), 0.0) * held[w]
            a = a - inward[..., None] * nrm
        return a

    def forces(self, x, v, t, ctrl):
        """f (num_envs, n, d), N: ctrl + sum_g m G - sum_q k_q v + springs."""
        f = ctrl.copy()
        for g in self.gravity:
            f = f + self.mass * g
        for k in self.drag:
            f = f - k * v
        # damped spring: l = x_a - x_b, f_a = -[ks(|l| - r) + kd (l_dot . l)/|l|] l/|l|, f_b = -f_a
        l_vec = x[:, self.ia] - x[:, self.ib]  # (num_envs, n_springs, d)
        length = np.sqrt(np.sum(l_vec * l_vec, axis=-1))
        ldot_l = np.sum((v[:, self.ia] - v[:, self.ib]) * l_vec, axis=-1)
        ok = length > SPRING_MIN_LENGTH
        safe = np.where(ok, length, 1.0)
        coef = np.where(ok, (self.ks * (length - self.rest) + self.kd * ldot_l / safe) / safe, 0.0)
        f_spring = coef[..., None] * l_vec  # (num_envs, n_springs, d), the force on end b
        # f_b += f_s, f_a -= f_s: in a chain each particle is end b of spring i - 1 (added first,
        # as in the kernel's loop over springs) and end a of spring i, so each matmul row has one
        # term and the sums are rounded in the same order as the compiled loop
        return (f + self.end_b @ f_spring) - self.end_a @ f_spring

    # --- walls ------------------------------------------------------------------------------------

    def along(self, u, w):
        """u . N_w (num_envs, n) of vectors u (num_envs, n, d), summed from 0.0 in axis order
        (as the kernels do)."""
        nrm = self.wall_normal[w]
        out = 0.0
        for k in range(u.shape[-1]):
            out = out + u[..., k] * nrm[k]
        return out

    def depth(self, x, w):
        """(X - P_w) . N_w (num_envs, n), m: negative behind wall w."""
        p, nrm = self.wall_point[w], self.wall_normal[w]
        out = 0.0
        for k in range(x.shape[-1]):
            out = out + (x[..., k] - p[k]) * nrm[k]
        return out

    def settle(self, x, v, tally, count_holds):
        """The instantaneous rules, as ``physics.collisions.settle_contacts``; returns
        (x, v, held) and adds to ``tally`` (a :class:`Tally` of these systems).

        Wall by wall: one more than TOUCH behind is a fix; within TOUCH and heading in
        (v_n < 0) it arrives: v_n <- -k_r v_n if -v_n > rest_speed (an impact), else v_n <- 0;
        one behind the plane, or arrived, is put on it (X <- X - d N); the pair is held if then
        d <= TOUCH and v_n <= HOLD_SPEED (with ``count_holds`` a contact). If a particle was
        behind a wall and two walls meet at an angle other than 0 or 90 degrees, passes of
        reflection (V <- V - (1 + k_r) v_n N when v_n < 0) and projection, not counted, repeat
        while any particle is more than TOUCH behind a wall (at most MAX_COLLISION_PASSES;
        never in the benchmark's box)."""
        held = np.zeros((self.num_walls, *x.shape[:2]))
        moved = False
        for w, (nrm, kr) in enumerate(zip(self.wall_normal, self.wall_restitution, strict=True)):
            d = self.depth(x, w)  # (num_envs, n)
            vn = self.along(v, w)
            tally.fixes[:] += (d < -TOUCH).sum(axis=1)
            arrive = (d < TOUCH) & (vn < 0.0)
            bounce = arrive & (-vn > self.rest_speed)
            vn_new = np.where(bounce, -kr * vn, 0.0)  # V' = V_T - k_r V_N, or held from now on
            tally.impacts[:] += bounce.sum(axis=1)
            tally.contacts[:] += bounce.sum(axis=1)
            v = np.where(arrive[..., None], v + (vn_new - vn)[..., None] * nrm, v)
            vn = np.where(arrive, vn_new, vn)
            onto = arrive | (d < 0.0)
            moved = moved or bool((d < 0.0).any())
            x = np.where(onto[..., None], x - d[..., None] * nrm, x)
            d = np.where(onto, 0.0, d)
            hold = (d <= TOUCH) & (vn <= HOLD_SPEED)
            held[w] = hold
            if count_holds:
                tally.contacts[:] += hold.sum(axis=1)
        if not moved or self.num_walls < 2 or self.one_pass:
            return x, v, held
        for _ in range(MAX_COLLISION_PASSES):
            penetrating = False
            for w, (nrm, kr) in enumerate(zip(self.wall_normal, self.wall_restitution,
                                              strict=True)):
                d = self.depth(x, w)
                behind = d < -TOUCH
                if not behind.any():
                    continue
                penetrating = True
                vn = self.along(v, w)
                hit = behind & (vn < 0.0)
                v = np.where(hit[..., None], v - ((1.0 + kr) * vn)[..., None] * nrm, v)
                x = np.where(behind[..., None], x - d[..., None] * nrm, x)
            if not penetrating:
                break
        return x, v, held

    def crossed(self, x):
        """(num_envs,) bool: a particle more than TOUCH behind a wall (it crossed it)."""
        out = np.zeros(x.shape[0], dtype=bool)
        for w in range(self.num_walls):
            out |= (self.depth(x, w) < -TOUCH).any(axis=1)
        return out

    def earliest_crossing(self, x0, v0, x1, v1, span):
        """(s, i, w) of one system (arrays (1, n, d)): the earliest Hermite crossing time over
        the pairs more than TOUCH behind their wall at (x1, v1), in wall-then-particle order
        on ties; i = -1 if none crossed."""
        first, first_i, first_w = span, -1, -1
        for w in range(self.num_walls):
            d0, d1 = self.depth(x0, w)[0], self.depth(x1, w)[0]
            vn0, vn1 = self.along(v0, w)[0], self.along(v1, w)[0]
            for i in np.flatnonzero(d1 < -TOUCH):
                s = hermite_root(float(d0[i]), float(vn0[i]), float(d1[i]), float(vn1[i]), span)
                if first_i < 0 or s < first:
                    first, first_i, first_w = s, int(i), w
        return first, first_i, first_w

    def polish_crossing(self, x0, v0, t_at, ctrl, held, pi, pw, s, span):
        """(s, d, v_n, x, v, a), as ``physics.lanes.polish_crossing``: the time s in [0, span]
        at which particle pi meets wall pw on the state integrated from (x0, v0) by s (one
        Newton step, then secant steps, kept inside the crossing's bracket or else bisecting
        it; until |d| <= POLISH_TOLERANCE: POLISH_ITERATIONS integrations at most, or
        MAX_POLISH_ITERATIONS while |d| > TOUCH), and the
        state there."""
        nrm, pnt = self.wall_normal[pw], self.wall_point[pw]
        s_before = 0.0
        depth_before = 0.0
        lo, hi = 0.0, span  # the bracket of the crossing: d(lo) >= 0, d(hi) < 0
        for polish in range(MAX_POLISH_ITERATIONS):
            x, v, a = self.integrate(x0, v0, t_at, ctrl, s, held)
            depth = 0.0
            vn = 0.0
            for k in range(x.shape[-1]):
                depth += (x[0, pi, k] - pnt[k]) * nrm[k]
                vn += v[0, pi, k] * nrm[k]
            if (abs(depth) <= POLISH_TOLERANCE or polish == MAX_POLISH_ITERATIONS - 1
                    or (polish >= POLISH_ITERATIONS - 1 and abs(depth) <= TOUCH)):
                break
            if depth > 0.0:
                lo = max(lo, s)
            else:
                hi = min(hi, s)
            slope = vn if polish == 0 else (depth - depth_before) / (s - s_before)
            s_before, depth_before = s, depth
            if slope < 0.0 and lo < s - depth / slope < hi:  # Newton / secant inside the bracket
                s = s - depth / slope
            else:
                s = 0.5 * (lo + hi)
            if s == s_before:
                break
        return s, depth, vn, x, v, a

    def locate_impacts(self, x0, v0, t, ctrl, h, tally, stepped):
        """Step one system (x0, v0, ctrl (1, n, d): the substep's start; t (1,)) through the
        substep of ``h`` again, stopping at each impact, as ``physics.lanes.locate_impacts``;
        returns (x, v, a) at its end (a: the last accelerations, Verlet's carried ones).
        ``stepped``: (x, v, a) of the batch's own step of the whole substep for this system.

        From the restart state (settled first, not counting holds: its hold mask is the one
        of the integration) the rest of the substep is integrated (the first time, it is
        ``stepped``); if a particle ends more
        than TOUCH behind a wall, the earliest crossing time s is found on the cubic Hermite
        interpolant of the depth and polished on the depth of the state integrated to s
        (:meth:`polish_crossing`); a pair then found behind its wall crossed first and is
        located instead (MAX_RELOCATIONS times at most). There a particle not heading in
        (v_n >= 0, a grazing touch) is stopped on the plane, the rules of :meth:`settle` apply,
        and the state is the next restart. After MAX_EVENTS_PER_SUBSTEP impacts the rest of the
        substep is stepped through."""
        nrm_all = self.wall_normal
        elapsed = 0.0
        for event in range(MAX_EVENTS_PER_SUBSTEP + 1):
            remaining = h - elapsed
            x0, v0, held = self.settle(x0, v0, tally, False)
            t_at = t + elapsed
            if event == 0:
                x, v, a = stepped
            else:
                x, v, a = self.integrate(x0, v0, t_at, ctrl, remaining, held)
            if event == MAX_EVENTS_PER_SUBSTEP:
                break  # the cap: the last line of defence takes over
            s, pi, pw = self.earliest_crossing(x0, v0, x, v, remaining)
            if pi < 0:
                break
            for _ in range(MAX_RELOCATIONS):
                s, depth, vn, x, v, a = self.polish_crossing(x0, v0, t_at, ctrl, held, pi, pw, s,
                                                             remaining)
                # a pair already behind its wall at s crossed first: locate that one instead
                s_first, qi, qw = self.earliest_crossing(x0, v0, x, v, s)
                if qi < 0:
                    break
                s, pi, pw = s_first, qi, qw
            nrm = nrm_all[pw]
            x, v = x.copy(), v.copy()
            for k in range(x.shape[-1]):  # the particle exactly on the plane
                x[0, pi, k] -= depth * nrm[k]
            if vn >= 0.0:  # it meets the wall without heading in: stopped there, held
                for k in range(x.shape[-1]):
                    v[0, pi, k] -= vn * nrm[k]
            x, v, _ = self.settle(x, v, tally, False)
            x0, v0 = x, v
            elapsed += s
        return x, v, a

    # --- integrators ------------------------------------------------------------------------------

    def implicit_euler(self, x, v, t, ctrl, h, held=None):
        """Linearised backward Euler (Baraff & Witkin 1998), assembled densely and solved with
        ``np.linalg.solve``: (M - h df/dv - h^2 df/dx) dv = h (f0 + h df/dx v0),
        v <- v0 + dv, x <- x0 + h v.

        Spring s (l = x_a - x_b, u = l/|l|): df_a/dx_a = -K_s,
        K_s = ks [alpha I + (1 - alpha) u u^T], alpha = max(0, 1 - r/|l|); df_a/dv_a = -C_s,
        C_s = kd u u^T; drag adds k_drag I to -df/dv.
        With D = end_a - end_b (n, n_springs) the matrix is M + h k_drag I + sum_s D_s D_s^T (x)
        (h C_s + h^2 K_s) and h^2 df/dx v0 = -h^2 D (K_s (v_a - v_b)).

        With held pairs the step is solved free first; each held particle the solution moves
        into its wall, (v0 + dv) . N < 0, then has its block row and column projected with
        S = I - N N^T and N N^T added to its diagonal block, rhs_i <- S rhs_i, and the system
        is solved again (its dv stays in the plane), until the solution moves no other held
        particle in (the set of filtered pairs only grows), whatever the spring graph.
        """
        a_mat, rhs = self.implicit_system(x, v, t, ctrl, h)
        dv = self.solve(a_mat, rhs)
        if held is not None and held.any():
            filtered = np.zeros(held.shape, dtype=bool)  # (n_walls, num_envs, n)
            for _ in range(held.size):
                added = np.stack([(held[w] != 0.0) & (self.along(v + dv, w) < 0.0)
                                  & ~filtered[w] for w in range(self.num_walls)])
                if not added.any():
                    break
                filtered |= added
                dv = self.solve(*self.constrain_to_walls(a_mat, rhs, filtered))
        v = v + dv
        return x + h * v, v

    def implicit_system(self, x, v, t, ctrl, h):
        """(A (num_envs, n, d, n, d), rhs (num_envs, n, d)) of one implicit Euler substep."""
        num_envs, n, d = x.shape
        f0 = self.forces(x, v, t, ctrl)
        l_vec = x[:, self.ia] - x[:, self.ib]  # (num_envs, n_springs, d)
        dv_ab = v[:, self.ia] - v[:, self.ib]
        length2 = np.sum(l_vec * l_vec, axis=-1)
        length = np.sqrt(length2)
        ok = length > SPRING_MIN_LENGTH
        safe2 = np.where(ok, length2, 1.0)
        alpha = np.where(ok, np.maximum(0.0, 1.0 - self.rest / np.where(ok, length, 1.0)), 0.0)
        ldv = np.sum(l_vec * dv_ab, axis=-1)
        ks = np.where(ok, self.ks, 0.0)
        kd = np.where(ok, self.kd, 0.0)
        k_dv = ks[..., None] * (alpha[..., None] * dv_ab
                                + ((1.0 - alpha) * ldv / safe2)[..., None] * l_vec)
        rhs = h * f0 - h * h * ((self.end_a - self.end_b) @ k_dv)
        beta = h * h * ks * alpha
        gam = (h * kd + h * h * ks * (1.0 - alpha)) / safe2
        eye = np.eye(d)
        blocks = (beta[..., None, None] * eye
                  + gam[..., None, None] * l_vec[..., :, None] * l_vec[..., None, :])
        inc = self.end_a - self.end_b
        a_mat = np.einsum("is,js,esrc->eirjc", inc, inc, blocks)
        # + M + h k_drag I on the diagonal
        a_mat = a_mat + np.diag(np.repeat(self.mass[:, 0] + h * self.drag.sum(), d)).reshape(
            n, d, n, d)
        return a_mat, rhs

    @staticmethod
    def solve(a_mat, rhs):
        num_envs, n, d = rhs.shape
        return np.linalg.solve(a_mat.reshape(num_envs, n * d, n * d),
                               rhs.reshape(num_envs, n * d, 1)).reshape(num_envs, n, d)

    def constrain_to_walls(self, a_mat, rhs, filtered):
        """Baraff & Witkin's filtering of the pairs marked in ``filtered`` (n_walls, num_envs,
        n) (see :meth:`implicit_euler`), pair by pair, walls in turn."""
        a_mat, rhs = a_mat.copy(), rhs.copy()
        for w, nrm in enumerate(self.wall_normal):
            on = filtered[w]  # (num_envs, n)
            for i in np.flatnonzero(on.any(axis=0)):
                m = on[:, i].astype(float)  # (num_envs,) 1.0 where filtered
                row = np.einsum("r,erjc->ejc", nrm, a_mat[:, i])  # N^T (block row i)
                a_mat[:, i] -= m[:, None, None, None] * nrm[:, None, None] * row[:, None]
                col = np.einsum("eirc,c->eir", a_mat[:, :, :, i], nrm)  # (block column i) N
                a_mat[:, :, :, i] -= m[:, None, None, None] * col[..., None] * nrm
                a_mat[:, i, :, i] += m[:, None, None] * np.outer(nrm, nrm)
                s = np.einsum("k,ek->e", nrm, rhs[:, i])
                rhs[:, i] -= (m * s)[:, None] * nrm
        return a_mat, rhs

    def substep(self, x, v, t, ctrl, h, held, a=None):
        """One substep of ``h`` without the walls (their holds ``held`` act in every derivative
        evaluation); returns (x, v, a), a the accelerations Verlet carries to its next substep
        (``a`` in: the carried ones, for Verlet only)."""
        method = self.integrator

        def acc(x_at, v_at, t_at):
            return self.accel(x_at, v_at, t_at, ctrl, held)

        if method == "euler":  # y <- y + h f(y)
            a = acc(x, v, t)
            x, v = x + h * v, v + h * a
        elif method == "semi_implicit_euler":  # v <- v + h a(x, v); x <- x + h v_new
            a = acc(x, v, t)
            v = v + h * a
            x = x + h * v
        elif method == "midpoint":  # y <- y + h f(y + h/2 f(y))
            a = acc(x, v, t)
            xm, vm = x + 0.5 * h * v, v + 0.5 * h * a
            a = acc(xm, vm, t + 0.5 * h)
            x, v = x + h * vm, v + h * a
        elif method == "rk4":  # y <- y + h/6 (k1 + 2 k2 + 2 k3 + k4)
            a1 = acc(x, v, t)
            x2, v2 = x + 0.5 * h * v, v + 0.5 * h * a1
            a2 = acc(x2, v2, t + 0.5 * h)
            x3, v3 = x + 0.5 * h * v2, v + 0.5 * h * a2
            a3 = acc(x3, v3, t + 0.5 * h)
            x4, v4 = x + h * v3, v + h * a3
            a = acc(x4, v4, t + h)
            x = x + (h / 6.0) * ((v + 2.0 * v2 + 2.0 * v3) + v4)
            v = v + (h / 6.0) * ((a1 + 2.0 * a2 + 2.0 * a3) + a)
        elif method == "verlet":
            # x += h v + h^2/2 a; v_half = v + h/2 a; a' = a(x, v_half + h/2 a, t + h);
            # v = v_half + h/2 a' (velocity-dependent forces see the predicted end velocity)
            x = x + (h * v + 0.5 * h * h * a)
            v = v + 0.5 * h * a
            a = acc(x, v + 0.5 * h * a, t + h)
            v = v + 0.5 * h * a
        elif method == "implicit_euler":
            x, v = self.implicit_euler(x, v, t, ctrl, h, held)
        else:
            raise ValueError(f"integrator must be one of {list(INTEGRATORS)}, got {method!r}")
        return x, v, a

    def begin(self, x, v, t, ctrl, held):
        """The accelerations a method needs before its first substep (Verlet's a(x, v, t));
        None for the others."""
        return self.accel(x, v, t, ctrl, held) if self.integrator == "verlet" else None

    def integrate(self, x, v, t, ctrl, h, held):
        """:meth:`begin`, then one :meth:`substep` of ``h``: how a system is stepped to an
        impact and on."""
        return self.substep(x, v, t, ctrl, h, held, self.begin(x, v, t, ctrl, held))

    def step(self, x, v, t, ctrl, h, num_substeps):
        """Advance ``num_substeps`` substeps of ``h``; returns (x, v, t, tally, healthy), tally
        a :class:`Tally` of the call.

        With walls: the starting state is settled first (its holds; nothing is counted but
        arrivals), then after every substep the systems that crossed a wall are stepped again
        through their impacts (Verlet's carried accelerations are then those of that path)
        and every system is settled, counting its holds."""
        num_envs = x.shape[0]
        tally = Tally.zeros(num_envs)
        walls = self.num_walls > 0
        held = None
        if walls:
            x, v, held = self.settle(x, v, tally, False)
        a = self.begin(x, v, t, ctrl, held)
        for _ in range(num_substeps):
            x_start, v_start = x, v
            x, v, a = self.substep(x, v, t, ctrl, h, held, a)
            if walls:
                restep = np.flatnonzero(self.crossed(x))
                if restep.size:
                    x, v = x.copy(), v.copy()
                    a = None if a is None else a.copy()
                for e in restep:
                    one = slice(e, e + 1)
                    stepped = (x[one].copy(), v[one].copy(),
                               None if a is None else a[one].copy())
                    xe, ve, ae = self.locate_impacts(x_start[one], v_start[one], t[one],
                                                     ctrl[one], h, tally.of(e), stepped)
                    x[e], v[e] = xe[0], ve[0]
                    if a is not None:
                        a[e] = ae[0]
                    tally.restepped[e] += 1
                x, v, held = self.settle(x, v, tally, True)
            t = t + h
        healthy = np.isfinite(x).all(axis=(1, 2)) & np.isfinite(v).all(axis=(1, 2))
        return x, v, t, tally, healthy


# --- 1. agreement -------------------------------------------------------------------------------


def check_agreement(model, num_envs: int, substeps: int, tolerance: float) -> list[list[str]]:
    """Run both implementations ``substeps`` substeps (in calls of 10) from the same start.

    The largest difference over the calls is reported; implicit Euler runs in calls of one
    substep, the numpy side restarting from the kernels' state (module docstring). Besides the
    states, each
    system's wall contacts, impacts and fixes must be the same on
    both sides, and there must be impacts (so that the located-impact path was exercised: the
    column "re-stepped" counts the system-substeps the numpy side stepped again through them).
    """
    rows = []
    for name in INTEGRATORS:
        x0, v0, ctrl = initial_state(model, num_envs, seed=1)
        sys_c = ParticleSystem(model, num_envs, name, parallel=False)
        sys_c.x[:], sys_c.v[:], sys_c.control[:] = x0, v0, ctrl
        ref = NumpySystem(model, name)
        x, v, t = x0.copy(), v0.copy(), np.zeros(num_envs)
        counts_c = np.zeros((3, num_envs), dtype=np.int64)  # contacts, impacts, fixes
        counts_np = np.zeros((3, num_envs), dtype=np.int64)
        restepped = 0
        dx = dv = 0.0
        bitwise = True
        # implicit Euler substep by substep, from the kernels' state (module docstring)
        per_call = 1 if name == "implicit_euler" else 10
        for _ in range(substeps // per_call):
            sys_c.step(H, per_call)
            counts_c += np.stack([sys_c.contacts, sys_c.impacts, sys_c.fixes])
            x, v, t, tally, _ = ref.step(x, v, t, ctrl, H, per_call)
            counts_np += np.stack([tally.contacts, tally.impacts, tally.fixes])
            restepped += int(tally.restepped.sum())
            dx = max(dx, float(np.abs(sys_c.x - x).max()))
            dv = max(dv, float(np.abs(sys_c.v - v).max()))
            bitwise = bitwise and np.array_equal(sys_c.x, x) and np.array_equal(sys_c.v, v)
            if name == "implicit_euler":
                x, v = sys_c.x.copy(), sys_c.v.copy()
        # relative to the state's scale (at least 1 m, 1 m/s): the implicit solves of the two
        # sides round differently (see the module docstring); the explicit methods must match
        # bit for bit
        close = (dx <= tolerance * max(1.0, float(np.abs(x).max()))
                 and dv <= tolerance * max(1.0, float(np.abs(v).max())))
        counted = np.array_equal(counts_c, counts_np) and counts_c[1].sum() > 0
        ok = (bitwise or (name == "implicit_euler" and close)) and counted
        c, p = counts_c.sum(axis=1), counts_np.sum(axis=1)
        rows.append([name, str(num_envs), str(substeps), f"{dx:.1e}", f"{dv:.1e}",
                     "yes" if bitwise else "no", f"{c[0]} / {p[0]}", f"{c[1]} / {p[1]}",
                     f"{c[2]} / {p[2]}", str(restepped), "ok" if ok else "FAIL"])
    return rows


# --- 2. substeps per second ---------------------------------------------------------------------


def compiled_run(model, name, num_envs, parallel, per_call):
    """(run, setup) for :func:`measure`: ``run(k)`` times k calls of ``per_call`` substeps of a
    new ``ParticleSystem``; ``setup()`` restores bench_core's initial states, so that every
    timed run follows the same trajectory."""
    x0, v0, ctrl = initial_state(model, num_envs)
    system = ParticleSystem(model, num_envs, name, parallel=parallel)

    def setup():
        system.x[:], system.v[:], system.control[:], system.t[:] = x0, v0, ctrl, 0.0

    def run(k):  # k calls of per_call substeps
        start = time.perf_counter()
        for _ in range(k):
            system.step(H, per_call)
        return time.perf_counter() - start

    return run, setup


def rate_compiled(model, name, num_envs, parallel, per_call, args):
    """(best, median) substeps/s of one compiled system or batch."""
    run, setup = compiled_run(model, name, num_envs, parallel, per_call)
    r = measure(run, args.target_s, args.repeats, setup)
    return r.best * per_call, r.median * per_call


def rates_serial_threaded(model, name, num_envs, per_call, args):
    """Best substeps/s of a batch serial and threaded (``parallel=True``), timed alternately
    run by run, so that a slow spell of the shared machine touches both rather than one."""
    pairs = [compiled_run(model, name, num_envs, parallel, per_call) for parallel in (False, True)]
    serial, threaded = measure_interleaved([run for run, _ in pairs], args.target_s, args.repeats,
                                           [setup for _, setup in pairs])
    return serial.best * per_call, threaded.best * per_call


def rate_numpy(model, name, num_envs, per_call, args):
    x0, v0, ctrl = initial_state(model, num_envs)
    ref = NumpySystem(model, name)
    t0 = np.zeros(num_envs)

    def run(k):
        x, v, t = x0, v0, t0
        start = time.perf_counter()
        for _ in range(k):
            x, v, t, _, _ = ref.step(x, v, t, ctrl, H, per_call)
        return time.perf_counter() - start

    r = measure(run, args.target_s, args.repeats)
    return r.best * per_call, r.median * per_call


def substep_table(model, args, batch: int):
    """Rows of substeps/s (best of repeats) for every integrator."""
    rows = []
    ratios = {}
    for name in INTEGRATORS:
        k = args.substeps_per_call
        np1, _ = rate_numpy(model, name, 1, k, args)
        c1, c1_med = rate_compiled(model, name, 1, False, k, args)
        c1_call, _ = rate_compiled(model, name, 1, False, 1, args)
        npb, _ = rate_numpy(model, name, batch, k, args)
        cb, cbp = rates_serial_threaded(model, name, batch, k, args)
        ratios[name] = (c1 / np1, cb / npb, cbp / npb)
        rows.append([name, fmt_rate(np1), fmt_rate(c1), f"({fmt_rate(c1_med)})", fmt_rate(c1_call),
                     f"{c1 / np1:.0f}x", fmt_rate(npb), fmt_rate(cb), fmt_rate(cbp),
                     f"{cb / npb:.1f}x", f"{cbp / npb:.1f}x", f"{cbp / cb:.2f}"])
        print(f"  {name}: done (load {load_average()})", file=sys.stderr, flush=True)
    return rows, ratios


# --- 3. serial vs parallel crossover -------------------------------------------------------------


def crossover_table(args, settings):
    """Serial vs parallel=True (a Python thread per core over parts of the batch, the same
    compiled step) at each size."""
    rows = []
    suggestions = {}
    for label, n_particles, name, per_call in settings:
        model = chain_model(n_particles)
        speedups = []
        for num_envs in args.sizes:
            serial, par = rates_serial_threaded(model, name, num_envs, per_call, args)
            speedups.append(par / serial)
            # system-steps/s: num_envs systems each advanced by one call of per_call substeps
            rows.append([label, str(num_envs), fmt_rate(serial * num_envs / per_call),
                         fmt_rate(par * num_envs / per_call), f"{par / serial:.2f}",
                         f"{1e6 * per_call / serial:.1f}", f"{1e6 * per_call / par:.1f}"])
        # smallest size from which parallel wins at every larger measured size
        crossover = None
        for i, num_envs in enumerate(args.sizes):
            if all(s > 1.0 for s in speedups[i:]):
                crossover = num_envs
                break
        suggestions[label] = crossover
        print(f"  crossover {label}: done (load {load_average()})", file=sys.stderr, flush=True)
    return rows, suggestions


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="short runs (0.05 s x 3 repeats), fewer sizes: a smoke test, noisy")
    ap.add_argument("--target-s", type=float, default=0.25,
                    help="seconds per timed run (default 0.25)")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per figure; best is shown")
    ap.add_argument("--batch", type=int, default=1024, help="batch size of the batched columns")
    ap.add_argument("--substeps-per-call", type=int, default=50,
                    help="substeps per step() call in the substeps/s table (default 50)")
    ap.add_argument("--sizes", type=int, nargs="+",
                    default=[1, 4, 8, 16, 32, 64, 256, 1024],
                    help="num_envs of the serial-vs-parallel table")
    ap.add_argument("--check-substeps", type=int, default=100,
                    help="substeps of the agreement check (default 100 = 1 s simulated)")
    ap.add_argument("--tolerance", type=float, default=1e-12,
                    help="max abs difference allowed in the agreement check (m, m/s)")
    ap.add_argument("--only", choices=["check", "speed", "crossover"], nargs="+",
                    default=["check", "speed", "crossover"],
                    help="sections to run (default all three; the check always runs)")
    args = ap.parse_args(argv)
    if args.quick:
        args.target_s, args.repeats = 0.05, 3
        args.sizes = [1, 16, 64, 1024]

    from particle_gym.physics.threads import available_cores

    print("# bench_core: compiled particle core vs plain numpy")
    print(machine_header(("numpy", "numba")))
    print(f"threads for parallel=True: {available_cores()} (one per core)")
    cli = " ".join(sys.argv[1:] if argv is None else argv)
    print(f"command: python benchmarks/bench_core.py {cli}")
    print()
    model = chain_model(10)

    print(f"## 1. Agreement, compiled vs numpy after {args.check_substeps} substeps of h = {H} s")
    print()
    # 1 and 16 systems step as one-lane blocks, LANE_WIDTH + 6 as a full block of LANE_WIDTH
    # lanes and a padded one (physics/lanes.py, "Lanes")
    rows = check_agreement(model, 1, args.check_substeps, args.tolerance)
    rows += check_agreement(model, 16, args.check_substeps, args.tolerance)
    rows += check_agreement(model, LANE_WIDTH + 6, args.check_substeps, args.tolerance)
    print_table(["integrator", "num_envs", "substeps", "max abs dx (m)", "max abs dv (m/s)",
                 "bitwise", "contacts c / np", "impacts c / np", "fixes c / np",
                 "re-stepped", f"<= {args.tolerance:g}"], rows)
    agree = all(r[-1] == "ok" for r in rows)
    print()
    if not agree:
        print("AGREEMENT CHECK FAILED: the numpy figures would not measure the same step",
              file=sys.stderr)
        return 1

    if "speed" in args.only:
        speed_section(model, args)
    if "crossover" in args.only:
        crossover_section(args)
    print(f"load average at end: {load_average()}")
    return 0


def speed_section(model, args) -> None:

    print(f"## 2. Substeps per second, 10-particle chain, {args.substeps_per_call} substeps per "
          f"call (best of {args.repeats}; median in brackets)")
    print()
    rows, ratios = substep_table(model, args, args.batch)
    b = args.batch
    print_table(["integrator", "numpy 1", "compiled 1", "(median)", "compiled 1, 1/call",
                 "compiled/numpy 1", f"numpy {b}", f"compiled {b}", f"compiled {b} par",
                 f"ser/numpy {b}", f"par/numpy {b}", "par/ser"], rows)
    print()
    print(f"Batched columns are substeps/s of the whole batch; multiply by {b} for "
          "system-substeps/s.")
    rk4 = ratios.get("rk4", (float("nan"),))[0]
    print(f"Target: compiled single-system rk4 >= 50x numpy: measured {rk4:.0f}x -> "
          f"{'MET' if rk4 >= 50 else 'NOT MET'}")
    print()


def crossover_section(args) -> None:
    print(f"## 3. Serial vs parallel=True over the batch (best of {args.repeats})")
    print()
    from particle_gym.envs import ChainSceneParams, EnvParams

    # the env's registered defaults (as in bench_throughput.py) and the heavy setting
    dflt = types.SimpleNamespace(n_particles=ChainSceneParams().n_particles,
                                 integrator=EnvParams().integrator, substeps=EnvParams().substeps)
    settings = [(f"default: {dflt.n_particles} particles, {dflt.integrator}, {dflt.substeps} "
                 "substeps/call", dflt.n_particles, dflt.integrator, dflt.substeps),
                ("heavy: 10 particles, rk4, 10 substeps/call", 10, "rk4", 10)]
    rows, suggestions = crossover_table(args, settings)
    print_table(["setting", "num_envs", "serial sys-steps/s", "parallel sys-steps/s",
                 "par/ser", "serial us/call", "parallel us/call"], rows)
    print()
    for label, n in suggestions.items():
        print(f"parallel pays from num_envs = {n} on ({label})" if n else
              f"parallel never paid at the measured sizes ({label})")
    print()


if __name__ == "__main__":
    sys.exit(main())
