"""Compiled kernels: the one implementation of the particle dynamics.

Everything here is ``numba.njit(cache=True)``. Array shapes, with ``n`` particles, ``d`` = dim:

* per system: ``x, v, f, a, ctrl`` (n, d); the batch drivers take (num_envs, n, d).
* per block of W systems ("lanes", see below): (n, d, W), and ``t`` (W,).
* ``params``: ``Model.kernel_arrays``, a tuple of the model's force arrays (see ``model.py``).
* ``walls``: ``Model.wall_arrays`` = (wall_point (n_walls, d), wall_normal (n_walls, d),
  wall_restitution (n_walls,), contact_epsilon).

**Lanes.** The forces, the explicit integrators and the walls are written for a block of W
systems stored lane-last, ``x[i, k, lane]`` = coordinate k of particle i in system ``lane``, so
that the innermost loop of every formula runs over the systems with unit stride and compiles to
SIMD instructions (on the benchmark machine LLVM emits 256-bit AVX2 ones, 4 float64 systems per
instruction). Each lane does exactly the arithmetic a single system would, in the same order, so
a block's results are bitwise those of its systems stepped one by one. The block width and d
are compile-time constants (``numba.literally``), so loops over lanes and axes have constant
trip counts and a one-lane block carries no loop overhead. A single system is a block of one
lane (``advance_system``, ``accumulate_forces``); the batch drivers copy blocks of
``lane_width`` envs into lane-last scratch, step them, and copy them back.

The derivative evaluation follows the handout's derivEval loop: clear the force accumulators,
let each force object add its contribution, gather ``[v, f/m]``. For a particle system the
position part of the derivative is the velocity itself, so ``lane_accelerations`` returns only
``a = f/m``; the integrators read ``dx/dt = v`` straight from their stage velocities.

``_advance_lanes`` holds one branch per explicit integrator (euler, semi-implicit euler,
midpoint, rk4, velocity Verlet); ``implicit_euler_substep`` is the linearised backward Euler of
Baraff & Witkin with analytic spring and drag Jacobians, solved in O(n) for a chain, one system
at a time. After every substep ``collide_substep`` resolves the walls.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import literally, njit, prange

# Integrator codes (the names users pass are mapped in ``integrators.py``).
EULER = 0
SEMI_IMPLICIT_EULER = 1
MIDPOINT = 2
RK4 = 3
VERLET = 4
IMPLICIT_EULER = 5

# Scratch slots, each (n, d) for a system or (n, d, W) for a block, in ``scratch[slot]``.
_F, _X0, _V0, _XT, _VT, _ACC_X, _ACC_V, _A, _A2, _V_START = range(10)
NUM_SCRATCH_SLOTS = 10
# A block's scratch has GATHER_SLOTS more slots at its end: the block's copies of x, v and ctrl.
GATHER_SLOTS = 3
# Per-lane scratch, each (W,), in ``lane_scratch[block, slot]``: time, stage time, contacts of the
# call, and temporaries of the force and wall loops (up to three).
_LT, _LT_STAGE, _LCONTACTS, _LTMP = 0, 1, 2, 3
NUM_LANE_SLOTS = 6
# Systems per block for the explicit integrators (implicit_euler: 1). Measured on the vector env
# at 1024 envs of the 10-particle RK4 chain, 2 threads (docs/benchmarks.md): 404,000 / 458,000 /
# 541,000 / 538,000 env-steps/s at 16 / 32 / 64 / 128 lanes.
LANE_WIDTH = 64
# implicit_euler reuses slots the explicit methods use: f0 in _F, the right-hand side (then the
# solution dv) in _IMP_RHS, the forward-eliminated right-hand side g in _IMP_G, and for a chain
# the d x d diagonal blocks in _IMP_D .. _IMP_D + d - 1 and the off-diagonal blocks in
# _IMP_O .. _IMP_O + d - 1 (block i, entry [r, c] is scratch[slot + r, i, c]). Any other
# spring graph stores the lower band of the matrix from _IMP_BAND on: d (b + 1) slots for a
# block bandwidth b (see ``scratch_slots``).
_IMP_RHS, _IMP_G, _IMP_D, _IMP_O = 1, 2, 3, 6
_IMP_BAND = NUM_SCRATCH_SLOTS

# The innermost kernels (forces, gather, walls) take no reference counts (``_nrt=False``):
# they allocate nothing and only read and write the arrays they are handed, and numba's atomic
# reference counting of every array unpacked from ``params`` or passed into them cost more than
# the arithmetic (measured 2.7x on a 4-particle RK4 step, bitwise identical results; see
# docs/benchmarks.md, "Where the time goes"). A function marked so must not allocate arrays.
# ``error_model="numpy"``: a float division by zero gives inf/nan (caught by the divergence
# guard) instead of raising; numba's default check on every division keeps the lane loops from
# being vectorised.
_LANE_FLAGS = dict(cache=True, _nrt=False, error_model="numpy")

# Below this spring length (m) the spring direction is undefined and the spring adds no force.
SPRING_MIN_LENGTH = 1e-12


def lane_width(num_envs: int, method: int) -> int:
    """Systems per block: LANE_WIDTH for an explicit integrator on num_envs >= LANE_WIDTH / 2
    systems, else 1 (implicit_euler is solved one system at a time). A block of LANE_WIDTH lanes
    half filled still beats one-lane blocks: one 64-lane block steps 32 systems (RK4, 4 particles,
    3 substeps) in 22 us, 16 one-lane blocks take 30 us for 16 (docs/benchmarks.md, section 2)."""
    return LANE_WIDTH if method != IMPLICIT_EULER and 2 * num_envs >= LANE_WIDTH else 1


@njit(inline="always", **_LANE_FLAGS)
def spring_geometry(x, v, a, b, lane, dim):
    """(|l|^2 (m^2), l_dot . l (m^2/s)) of the spring between particles a and b in lane
    ``lane``, l = x_a - x_b, summed over the ``dim`` axes; shared by the spring force and the
    implicit solve's spring Jacobian. Inlined, so that a constant ``dim`` unrolls the sum."""
    length2 = 0.0
    ldot_l = 0.0
    for k in range(dim):
        lk = x[a, k, lane] - x[b, k, lane]
        length2 += lk * lk
        ldot_l += (v[a, k, lane] - v[b, k, lane]) * lk
    return length2, ldot_l


@njit(**_LANE_FLAGS)
def lane_forces(x, v, t, ctrl, params, f, tmp, width, dim):
    """Clear ``f`` (n, d, W) and add every force object's contribution at state (x, v, t).

    ``x, v, ctrl, f``: (n, d, W); ``t``: (W,) s; ``tmp``: (>= 3, W) workspace.
    Forces (handout, "Forces"): gravity f = m G; viscous drag f = -k v; damped spring
    f_a = -[ks(|l| - r) + kd (l_dot . l)/|l|] l/|l|, f_b = -f_a with l = x_a - x_b;
    point attractor f = -s m (x - c)/(|x - c|^2 + e^2)^1.5; wind f = base + amp sin(w t + phase);
    control f = ctrl (N, held constant over a call).
    """
    (mass, _inv_mass, gravity, drag, spring_ij, rest, ks, kd,
     att_c, att_s, att_e, wind_base, wind_amp, wind_w, wind_phase) = params
    width = literally(width)
    d = literally(dim)
    n = x.shape[0]
    # 1. clear the accumulators; the control force is the first contribution
    for i in range(n):
        for k in range(d):
            for lane in range(width):
                f[i, k, lane] = ctrl[i, k, lane]
    # 2. every force object adds its contribution
    for g in range(gravity.shape[0]):
        for i in range(n):
            for k in range(d):
                weight = mass[i] * gravity[g, k]
                for lane in range(width):
                    f[i, k, lane] += weight
    for q in range(drag.shape[0]):
        for i in range(n):
            for k in range(d):
                for lane in range(width):
                    f[i, k, lane] -= drag[q] * v[i, k, lane]
    for s in range(spring_ij.shape[0]):
        a = spring_ij[s, 0]
        b = spring_ij[s, 1]
        for lane in range(width):
            length2, ldot_l = spring_geometry(x, v, a, b, lane, d)
            length = math.sqrt(length2)
            # scalar magnitude over |l|, so that f_a = -coef * l (no force when |l| ~ 0)
            coef = (ks[s] * (length - rest[s]) + kd[s] * ldot_l / length) / length
            if not length > SPRING_MIN_LENGTH:
                coef = 0.0
            for k in range(d):
                fk = coef * (x[a, k, lane] - x[b, k, lane])
                f[a, k, lane] -= fk
                f[b, k, lane] += fk
    r2, scale = tmp[0], tmp[1]
    for c in range(att_s.shape[0]):
        e2 = att_e[c] * att_e[c]
        for i in range(n):
            for lane in range(width):
                r2[lane] = 0.0
            for k in range(d):
                for lane in range(width):
                    r2[lane] += (x[i, k, lane] - att_c[c, k]) ** 2
            for lane in range(width):
                scale[lane] = att_s[c] * mass[i] / ((r2[lane] + e2) * math.sqrt(r2[lane] + e2))
            for k in range(d):
                for lane in range(width):
                    f[i, k, lane] -= scale[lane] * (x[i, k, lane] - att_c[c, k])
    s_t = tmp[0]
    for w in range(wind_w.shape[0]):
        for lane in range(width):
            s_t[lane] = math.sin(wind_w[w] * t[lane] + wind_phase[w])
        for i in range(n):
            for k in range(d):
                for lane in range(width):
                    f[i, k, lane] += wind_base[w, k] + wind_amp[w, k] * s_t[lane]


@njit(**_LANE_FLAGS)
def lane_accelerations(x, v, t, ctrl, params, f, a, tmp, width, dim):
    """Derivative evaluation for a block: fill ``f`` (forces, N) and ``a = f/m`` (m/s^2),
    all (n, d, W)."""
    width = literally(width)
    d = literally(dim)
    lane_forces(x, v, t, ctrl, params, f, tmp, width, dim)
    inv_mass = params[1]
    n = x.shape[0]
    # 3. gather: dv/dt = f/m (dx/dt = v needs no copy)
    for i in range(n):
        for k in range(d):
            for lane in range(width):
                a[i, k, lane] = f[i, k, lane] * inv_mass[i]


# One system is a block of one lane. These helpers reshape its (n, d) arrays (C-contiguous) to
# (n, d, 1) and pick the specialisation for its d; ``lanes`` is a (NUM_LANE_SLOTS, 1) workspace.

@njit(cache=True, _nrt=False)
def _system_accelerations(x, v, t, ctrl, params, f, a, lanes):
    """``lane_accelerations`` of one system at time t (s): fill f (N) and a = f/m (m/s^2)."""
    n, d = x.shape
    lanes[_LT_STAGE, 0] = t
    tmp = lanes[_LTMP:_LTMP + 3]
    if d == 2:
        lane_accelerations(x.reshape((n, 2, 1)), v.reshape((n, 2, 1)), lanes[_LT_STAGE],
                           ctrl.reshape((n, 2, 1)), params, f.reshape((n, 2, 1)),
                           a.reshape((n, 2, 1)), tmp, 1, 2)
    else:
        lane_accelerations(x.reshape((n, 3, 1)), v.reshape((n, 3, 1)), lanes[_LT_STAGE],
                           ctrl.reshape((n, 3, 1)), params, f.reshape((n, 3, 1)),
                           a.reshape((n, 3, 1)), tmp, 1, 3)


@njit(cache=True, _nrt=False)
def _system_collide(x, v, v_start, h, walls, lanes):
    """``collide_substep`` of one system; its contacts are added to ``lanes[_LCONTACTS, 0]``."""
    n, d = x.shape
    tmp = lanes[_LTMP:_LTMP + 3]
    if d == 2:
        collide_substep(x.reshape((n, 2, 1)), v.reshape((n, 2, 1)), v_start.reshape((n, 2, 1)),
                        h, walls, lanes[_LCONTACTS], tmp, 1, 2)
    else:
        collide_substep(x.reshape((n, 3, 1)), v.reshape((n, 3, 1)), v_start.reshape((n, 3, 1)),
                        h, walls, lanes[_LCONTACTS], tmp, 1, 3)


@njit(cache=True)
def accumulate_forces(x, v, t, ctrl, params, f):
    """The forces f (n, d) N on one system at state x, v (n, d) and time t (s)."""
    _system_accelerations(x, v, t, ctrl, params, f, np.empty_like(f),
                          np.zeros((NUM_LANE_SLOTS, 1)))


@njit(cache=True)
def accelerations(x, v, t, ctrl, params, f, a):
    """Derivative evaluation for one system: fill ``f`` (N) and ``a = f/m`` (m/s^2), (n, d)."""
    _system_accelerations(x, v, t, ctrl, params, f, a, np.zeros((NUM_LANE_SLOTS, 1)))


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


# Where walls meet at less than 90 degrees, moving a particle onto one wall can put it behind
# another; ``collide_substep`` then repeats the pass (alternating projections onto the walls'
# half-spaces converge) until no particle is deeper than PENETRATION_TOLERANCE behind a wall.
MAX_COLLISION_PASSES = 64
PENETRATION_TOLERANCE = 1e-12  # m; a projection leaves a round-off depth of ~1e-16 |x|


@njit(cache=True, _nrt=False)
def _normals_orthogonal_or_parallel(normal):
    """True if every two wall normals (unit, (n_walls, d)) are orthogonal or parallel, as in a
    box. Moving a particle onto wall j along N_j changes its depth behind wall i by
    -D_j (N_j . N_i): nothing for orthogonal walls, and for parallel ones it leaves the particle
    on plane j, in front of i unless the walls face each other with no gap. One pass is then
    enough."""
    for a in range(normal.shape[0]):
        for b in range(a + 1, normal.shape[0]):
            dot = 0.0
            for k in range(normal.shape[1]):
                dot += normal[a, k] * normal[b, k]
            if not (dot == 0.0 or abs(dot) == 1.0):
                return False
    return True


@njit(inline="always", **_LANE_FLAGS)
def _wall_depths(x, i, point, normal, w, depth, width, dim):
    """Signed depth (X - P) . N (m) of particle i in front of wall w, for every lane into
    ``depth`` (W,); negative behind the wall. Inlined, so constant ``width``, ``dim`` carry over."""
    for lane in range(width):
        depth[lane] = 0.0
    for k in range(dim):
        for lane in range(width):
            depth[lane] += (x[i, k, lane] - point[w, k]) * normal[w, k]


@njit(**_LANE_FLAGS)
def collide_substep(x, v, v_start, h, walls, contacts, tmp, width, dim):
    """Collisions at the end of a substep of ``h`` seconds: ``collide`` with the impact speed
    taken at the wall, a resting-contact rule, and repeated position passes until no particle
    is behind a wall.

    Lanes: ``x, v, v_start`` (n, d, W), ``v_start`` the velocity at the start of the substep;
    ``contacts`` (W,) is incremented by each lane's contacts, ``tmp`` (>= 3, W) workspace.
    Detection and penetration fix as in ``collide``; the response is the handout's
    V' = V_T - k_r V_N with V_N the normal velocity *at the wall*:

    * A particle found a depth D behind the wall crossed it during the substep; under the normal
      acceleration a_N = N.(V - V_start)/h it was slower (or faster) there:
      V_N,wall^2 = (N.V)^2 - 2 a_N D. Reflecting N.V itself and moving the particle back onto the
      plane would hand it the energy m a_N D of the lift for free, enough to keep a low bounce
      hopping for ever (measured: 4 mm hops at h = 10 ms, k_r = 0.8, rk4). Without forces
      (a_N = 0) this is exactly V' = V_T - k_r V_N.
    * Resting contact gets k_r = 0, V' = V_T: if V_N,wall^2 <= 0 (the forces alone pushed it in),
      or if its inbound speed at the start of the substep was at most twice what the substep
      added, -N.V <= 3 (-N.(V - V_start)) (a chain lying on the floor, pressed by gravity;
      "twice" because explicit Euler's position lags a substep, so its resting particle reaches
      the wall with two substeps' worth of speed). Without the rule such a particle is thrown
      back at k_r g h after every substep (jitter, a contact every substep). A ball dropped from
      H is a real impact while sqrt(2 g H) > 3 g h, i.e. H > 4.5 g h^2 (4 mm at h = 10 ms,
      4e-5 m at 1 ms); lower bounces end in rest.

    Contacts are counted resting ones included; at most one per particle and wall in the first
    pass, the repeated position passes add none.
    """
    width = literally(width)
    d = literally(dim)
    point, normal, restitution, eps = walls
    n = x.shape[0]
    depth = tmp[0]
    moved = False
    for w in range(normal.shape[0]):
        for i in range(n):
            # detection for all lanes at once; the response only where a lane is near the wall
            _wall_depths(x, i, point, normal, w, depth, width, d)
            for lane in range(width):
                if depth[lane] < eps:
                    vn = 0.0
                    dvn = 0.0
                    for k in range(d):
                        vn += v[i, k, lane] * normal[w, k]
                        dvn += (v[i, k, lane] - v_start[i, k, lane]) * normal[w, k]
                    if vn < 0.0:
                        # normal speed at the wall: V_N,wall^2 = V_N^2 - 2 a_N D (D < 0 behind it)
                        wall_speed2 = vn * vn
                        if depth[lane] < 0.0:
                            wall_speed2 -= 2.0 * (dvn / h) * depth[lane]
                        if wall_speed2 <= 0.0 or vn >= 3.0 * dvn:
                            vn_new = 0.0  # resting contact
                        else:
                            vn_new = restitution[w] * math.sqrt(wall_speed2)  # V' = V_T - k_r V_N
                        for k in range(d):
                            v[i, k, lane] += (vn_new - vn) * normal[w, k]
                        contacts[lane] += 1.0
                    if depth[lane] < 0.0:
                        moved = True
                        for k in range(d):
                            x[i, k, lane] -= depth[lane] * normal[w, k]
    if not moved or normal.shape[0] < 2 or _normals_orthogonal_or_parallel(normal):
        return  # nothing was moved, or no move onto one wall can push a particle behind another
    for _ in range(MAX_COLLISION_PASSES):
        penetrating = False
        for w in range(normal.shape[0]):
            for i in range(n):
                _wall_depths(x, i, point, normal, w, depth, width, d)
                for lane in range(width):
                    if depth[lane] < -PENETRATION_TOLERANCE:
                        penetrating = True
                        vn = 0.0
                        for k in range(d):
                            vn += v[i, k, lane] * normal[w, k]
                        if vn < 0.0:
                            # not counted again: the impacts of this substep were counted above
                            impulse = (1.0 + restitution[w]) * vn
                            for k in range(d):
                                v[i, k, lane] -= impulse * normal[w, k]
                        for k in range(d):
                            x[i, k, lane] -= depth[lane] * normal[w, k]
        if not penetrating:
            break



# --- implicit Euler (Baraff & Witkin, "Large Steps in Cloth Simulation", 1998) ----------------

def spring_bandwidth(spring_ij: np.ndarray) -> int:
    """Block bandwidth b = max |i - j| over the springs (0 without springs); b <= 1 is a chain."""
    if spring_ij.shape[0] == 0:
        return 0
    return int(np.abs(spring_ij[:, 0] - spring_ij[:, 1]).max())


def scratch_slots(method: int, spring_ij: np.ndarray, dim: int) -> int:
    """Scratch slots ``advance_system`` needs: NUM_SCRATCH_SLOTS, except implicit_euler on a
    spring graph that is not a chain, whose banded matrix takes d (b + 1) more slots."""
    b = spring_bandwidth(spring_ij)
    if method == IMPLICIT_EULER and b > 1:
        return _IMP_BAND + dim * (b + 1)
    return NUM_SCRATCH_SLOTS


@njit(cache=True)
def _spring_band(spring_ij):
    b = 0
    for s in range(spring_ij.shape[0]):
        b = max(b, abs(spring_ij[s, 0] - spring_ij[s, 1]))
    return b


@njit(cache=True)
def _implicit_rhs_and_springs(x, v, t, ctrl, h, params, scratch, band, lanes):
    """Fill rhs = h (f0 + h df/dx v0) and the matrix A = M - h df/dv - h^2 df/dx.

    Spring s between a and b, l = x_a - x_b, L = |l|, u = l/L (df_a/dx_a = -K_s, df_a/dv_a = -C_s):
      K_s = ks [alpha I + (1 - alpha) u u^T],  alpha = max(0, 1 - r/L)   (elastic part; the exact
            Jacobian has alpha = 1 - r/L, negative in compression: clamped so K_s stays PSD),
      C_s = kd u u^T                                   (the damping force's d/dx is left out),
    and with H_s = h C_s + h^2 K_s the spring adds H_s to blocks (a, a), (b, b) and -H_s to
    (a, b), (b, a). A spring shorter than SPRING_MIN_LENGTH adds nothing (as in the force).
    Drag adds h k_drag I to every diagonal block. ``band`` <= 1: block-tridiagonal storage,
    else the lower band of half-bandwidth p = d (band + 1) - 1 from slot _IMP_BAND.
    ``lanes``: (NUM_LANE_SLOTS, 1) workspace (the system as one lane for the force kernels).
    """
    (mass, _inv_mass, _gravity, drag, spring_ij, rest, ks, kd,
     _ac, _as, _ae, _wb, _wa, _ww, _wp) = params
    n, d = x.shape
    f = scratch[_F]
    rhs = scratch[_IMP_RHS]
    _system_accelerations(x, v, t, ctrl, params, f, scratch[_A], lanes)
    c_drag = 0.0
    for q in range(drag.shape[0]):
        c_drag += drag[q]
    chain = band <= 1
    width = d * (band + 1)
    if chain:
        bnd = scratch[_IMP_D:_IMP_D + 1].reshape((1, n * d))  # unused; keeps the type defined
        for r in range(d):
            for i in range(n):
                for c in range(d):
                    scratch[_IMP_D + r, i, c] = 0.0
                    scratch[_IMP_O + r, i, c] = 0.0
        for i in range(n):
            for r in range(d):
                scratch[_IMP_D + r, i, r] = mass[i] + h * c_drag
    else:
        bnd = scratch[_IMP_BAND:_IMP_BAND + width].reshape((width, n * d))
        bnd[:, :] = 0.0
        for i in range(n):
            for r in range(d):
                bnd[0, i * d + r] = mass[i] + h * c_drag
    for i in range(n):
        for k in range(d):
            rhs[i, k] = h * f[i, k]
    for s in range(spring_ij.shape[0]):
        a = spring_ij[s, 0]
        b = spring_ij[s, 1]
        length2, ldv = spring_geometry(x.reshape((n, d, 1)), v.reshape((n, d, 1)), a, b, 0, d)
        length = math.sqrt(length2)
        if length <= SPRING_MIN_LENGTH:
            continue
        alpha = max(0.0, 1.0 - rest[s] / length)
        # rhs: h^2 df/dx v0 = -h^2 K_s (v_a - v_b) on a, + on b
        for k in range(d):
            kv = ks[s] * (alpha * (v[a, k] - v[b, k])
                          + (1.0 - alpha) * (x[a, k] - x[b, k]) * ldv / length2)
            rhs[a, k] -= h * h * kv
            rhs[b, k] += h * h * kv
        # H_s[r, c] = beta delta_rc + gam l_r l_c
        beta = h * h * ks[s] * alpha
        gam = (h * kd[s] + h * h * ks[s] * (1.0 - alpha)) / length2
        lo = min(a, b)
        hi = max(a, b)
        for r in range(d):
            lr = x[a, r] - x[b, r]
            for c in range(d):
                hrc = gam * lr * (x[a, c] - x[b, c])
                if r == c:
                    hrc += beta
                if chain:
                    scratch[_IMP_D + r, a, c] += hrc
                    scratch[_IMP_D + r, b, c] += hrc
                    scratch[_IMP_O + r, lo, c] -= hrc  # block (lo, lo + 1)
                else:
                    if r >= c:  # lower triangle of the diagonal blocks
                        bnd[r - c, a * d + r] += hrc
                        bnd[r - c, b * d + r] += hrc
                    bnd[(hi - lo) * d + r - c, hi * d + r] -= hrc  # block (hi, lo)


@njit(cache=True)
def _invert_block(scratch, slot, i, d):
    """In-place Gauss-Jordan inverse of the SPD block ``scratch[slot + r, i, c]`` (no pivoting
    needed: the pivots of an SPD matrix are positive)."""
    for p in range(d):
        inv = 1.0 / scratch[slot + p, i, p]
        scratch[slot + p, i, p] = 1.0
        for c in range(d):
            scratch[slot + p, i, c] *= inv
        for r in range(d):
            if r != p:
                fac = scratch[slot + r, i, p]
                scratch[slot + r, i, p] = 0.0
                for c in range(d):
                    scratch[slot + r, i, c] -= fac * scratch[slot + p, i, c]


@njit(cache=True)
def _solve_block_tridiagonal(scratch, n, d):
    """Block Thomas on the SPD block-tridiagonal A: diagonal blocks D_i, blocks O_i at (i, i + 1)
    and O_i^T at (i + 1, i). Solves A z = rhs in place, O(n d^4).

    Forward: D'_i = D_i - O_{i-1}^T D'_{i-1}^-1 O_{i-1}, y_i = b_i - O_{i-1}^T g_{i-1},
    g_i = D'_i^-1 y_i. Back: z_{n-1} = g_{n-1}, z_i = g_i - D'_i^-1 O_i z_{i+1}.
    """
    rhs = scratch[_IMP_RHS]
    g = scratch[_IMP_G]
    for i in range(n):
        if i > 0:
            for r in range(d):
                for c in range(d):
                    s = 0.0
                    for p in range(d):
                        for q in range(d):
                            s += (scratch[_IMP_O + p, i - 1, r] * scratch[_IMP_D + p, i - 1, q]
                                  * scratch[_IMP_O + q, i - 1, c])
                    scratch[_IMP_D + r, i, c] -= s
            for r in range(d):
                s = 0.0
                for p in range(d):
                    s += scratch[_IMP_O + p, i - 1, r] * g[i - 1, p]
                rhs[i, r] -= s
        _invert_block(scratch, _IMP_D, i, d)
        for r in range(d):
            s = 0.0
            for c in range(d):
                s += scratch[_IMP_D + r, i, c] * rhs[i, c]
            g[i, r] = s
    for r in range(d):
        rhs[n - 1, r] = g[n - 1, r]
    for i in range(n - 2, -1, -1):
        for r in range(d):
            s = 0.0
            for p in range(d):
                op = 0.0
                for q in range(d):
                    op += scratch[_IMP_O + p, i, q] * rhs[i + 1, q]
                s += scratch[_IMP_D + r, i, p] * op
            rhs[i, r] = g[i, r] - s


@njit(cache=True)
def _solve_banded_cholesky(scratch, n, d, band):
    """Cholesky A = L L^T of the SPD matrix stored as its lower band (bnd[k, R] = A[R, R - k],
    half-bandwidth p = d (band + 1) - 1), then L y = rhs, L^T z = y; in place, O(n d p^2)."""
    width = d * (band + 1)
    p = width - 1
    size = n * d
    bnd = scratch[_IMP_BAND:_IMP_BAND + width].reshape((width, size))
    z = scratch[_IMP_RHS].reshape(size)
    for j in range(size):
        s = bnd[0, j]
        for k in range(max(0, j - p), j):
            s -= bnd[j - k, j] * bnd[j - k, j]
        ljj = math.sqrt(s)
        bnd[0, j] = ljj
        for i in range(j + 1, min(size, j + p + 1)):
            s = bnd[i - j, i]
            for k in range(max(0, i - p), j):
                s -= bnd[i - k, i] * bnd[j - k, j]
            bnd[i - j, i] = s / ljj
    for i in range(size):  # L y = b
        s = z[i]
        for k in range(max(0, i - p), i):
            s -= bnd[i - k, i] * z[k]
        z[i] = s / bnd[0, i]
    for i in range(size - 1, -1, -1):  # L^T z = y
        s = z[i]
        for k in range(i + 1, min(size, i + p + 1)):
            s -= bnd[k - i, k] * z[k]
        z[i] = s / bnd[0, i]


@njit(cache=True)
def implicit_euler_substep(x, v, t, ctrl, h, params, scratch, band, lanes):
    """One linearised backward-Euler substep (Baraff & Witkin 1998, eq. 6), in place on x, v.

    (M - h df/dv - h^2 df/dx) dv = h (f0 + h df/dx v0);  v <- v0 + dv;  x <- x0 + h v.
    df/dx, df/dv: the springs' and the drag's Jacobians (see ``_implicit_rhs_and_springs``);
    gravity, wind and control have none; the attractor's is left out (its force is explicit,
    in f0). ``band`` is ``spring_bandwidth``: <= 1 takes the O(n) block-tridiagonal solve,
    larger the banded Cholesky (scratch needs ``scratch_slots`` slots). The matrix is symmetric
    positive definite for every state, so the solve never fails and no step size is unstable.
    """
    n, d = x.shape
    _implicit_rhs_and_springs(x, v, t, ctrl, h, params, scratch, band, lanes)
    if band <= 1:
        _solve_block_tridiagonal(scratch, n, d)
    else:
        _solve_banded_cholesky(scratch, n, d, band)
    dv = scratch[_IMP_RHS]
    for i in range(n):
        for k in range(d):
            v[i, k] += dv[i, k]
            x[i, k] += h * v[i, k]


@njit(**_LANE_FLAGS)
def _advance_lanes(method, x, v, ctrl, h, num_substeps, params, walls, scratch, lanes, width,
                   dim):
    """Advance a block of W systems by ``num_substeps`` substeps of ``h`` seconds with an explicit
    integrator, colliding after each.

    ``width`` = W and ``dim`` = d are compile-time constants (``numba.literally``: one
    specialisation per pair, whose loops over lanes and axes have constant trip counts).
    ``x, v, ctrl``: (n, d, W) C-contiguous, updated in place; ``scratch``: (>= NUM_SCRATCH_SLOTS,
    n, d, W); ``lanes``: (NUM_LANE_SLOTS, W), whose ``_LT`` row holds each system's time (s) and is
    advanced, and whose ``_LCONTACTS`` row gets the wall contacts of the call added.
    """
    width = literally(width)
    d = literally(dim)
    n = x.shape[0]
    size = n * d * width
    t = lanes[_LT]
    t_stage = lanes[_LT_STAGE]
    contacts = lanes[_LCONTACTS]
    tmp = lanes[_LTMP:_LTMP + 3]
    f = scratch[_F]
    a = scratch[_A]
    # the elementwise updates run over flat views of the (n, d, W) blocks
    xf = x.reshape(size)
    vf = v.reshape(size)
    x0 = scratch[_X0].reshape(size)
    v0 = scratch[_V0].reshape(size)
    xt = scratch[_XT]
    vt = scratch[_VT]
    xtf = xt.reshape(size)
    vtf = vt.reshape(size)
    acc_x = scratch[_ACC_X].reshape(size)
    acc_v = scratch[_ACC_V].reshape(size)
    af = a.reshape(size)
    a2 = scratch[_A2]
    a2f = a2.reshape(size)
    v_start = scratch[_V_START]
    v_startf = v_start.reshape(size)
    if method == VERLET:
        # the first force evaluation of a call; later substeps reuse the last one
        lane_accelerations(x, v, t, ctrl, params, f, a, tmp, width, dim)
    for _ in range(num_substeps):
        for j in range(size):
            v_startf[j] = vf[j]
        if method == EULER:
            # y <- y + h f(y)
            lane_accelerations(x, v, t, ctrl, params, f, a, tmp, width, dim)
            for j in range(size):
                xf[j] += h * vf[j]
                vf[j] += h * af[j]
        elif method == SEMI_IMPLICIT_EULER:
            # v <- v + h a(x, v); x <- x + h v (the new v)
            lane_accelerations(x, v, t, ctrl, params, f, a, tmp, width, dim)
            for j in range(size):
                vf[j] += h * af[j]
                xf[j] += h * vf[j]
        elif method == MIDPOINT:
            # y <- y + h f(y + (h/2) f(y))
            lane_accelerations(x, v, t, ctrl, params, f, a, tmp, width, dim)
            for j in range(size):
                xtf[j] = xf[j] + 0.5 * h * vf[j]
                vtf[j] = vf[j] + 0.5 * h * af[j]
            for lane in range(width):
                t_stage[lane] = t[lane] + 0.5 * h
            lane_accelerations(xt, vt, t_stage, ctrl, params, f, a, tmp, width, dim)
            for j in range(size):
                xf[j] += h * vtf[j]
                vf[j] += h * af[j]
        elif method == RK4:
            # k1 = f(y), k2 = f(y + h/2 k1), k3 = f(y + h/2 k2), k4 = f(y + h k3)
            # y <- y + h/6 (k1 + 2 k2 + 2 k3 + k4); position rates are the stage velocities
            for j in range(size):
                x0[j] = xf[j]
                v0[j] = vf[j]
            lane_accelerations(x, v, t, ctrl, params, f, a, tmp, width, dim)
            for j in range(size):
                acc_x[j] = v0[j]
                acc_v[j] = af[j]
                xtf[j] = x0[j] + 0.5 * h * v0[j]
                vtf[j] = v0[j] + 0.5 * h * af[j]
            for lane in range(width):
                t_stage[lane] = t[lane] + 0.5 * h
            lane_accelerations(xt, vt, t_stage, ctrl, params, f, a, tmp, width, dim)
            for j in range(size):
                acc_x[j] += 2.0 * vtf[j]
                acc_v[j] += 2.0 * af[j]
                xtf[j] = x0[j] + 0.5 * h * vtf[j]
                vtf[j] = v0[j] + 0.5 * h * af[j]
            lane_accelerations(xt, vt, t_stage, ctrl, params, f, a, tmp, width, dim)
            for j in range(size):
                acc_x[j] += 2.0 * vtf[j]
                acc_v[j] += 2.0 * af[j]
                xtf[j] = x0[j] + h * vtf[j]
                vtf[j] = v0[j] + h * af[j]
            for lane in range(width):
                t_stage[lane] = t[lane] + h
            lane_accelerations(xt, vt, t_stage, ctrl, params, f, a, tmp, width, dim)
            for j in range(size):
                xf[j] = x0[j] + (h / 6.0) * (acc_x[j] + vtf[j])
                vf[j] = v0[j] + (h / 6.0) * (acc_v[j] + af[j])
        elif method == VERLET:
            # velocity Verlet: x <- x + h v + h^2/2 a;  v_half = v + h/2 a;
            # a' = a(x, v_pred, t + h) with v_pred = v_half + h/2 a = v + h a;
            # v <- v_half + h/2 a'; a' is reused as the next substep's a.
            # Position-only forces never read v_pred: the method is then exactly velocity
            # Verlet (symplectic, order 2). Velocity-dependent forces (spring damping, drag) see
            # the Euler-predicted end velocity v_pred, off the true v(t + h) by O(h^2), so the
            # order stays 2 (at v_half, off by O(h), it would fall to 1); this is the
            # lambda = 1 member of Groot & Warren's (1997) modified velocity Verlet. Cost: on
            # pure damping (a = -c v) the real-axis stability limit is h c <= 1 (2 at v_half).
            for j in range(size):
                xf[j] += h * vf[j] + 0.5 * h * h * af[j]
                vf[j] += 0.5 * h * af[j]
                vtf[j] = vf[j] + 0.5 * h * af[j]
            for lane in range(width):
                t_stage[lane] = t[lane] + h
            lane_accelerations(x, vt, t_stage, ctrl, params, f, a2, tmp, width, dim)
            for j in range(size):
                vf[j] += 0.5 * h * a2f[j]
                af[j] = a2f[j]
        for lane in range(width):
            t[lane] += h
        collide_substep(x, v, v_start, h, walls, contacts, tmp, width, dim)


@njit(cache=True)
def _advance_implicit(x, v, t, ctrl, h, num_substeps, params, walls, scratch, lanes):
    """``advance_system`` for implicit_euler: one system, x, v (n, d), scratch (slots, n, d),
    lanes (NUM_LANE_SLOTS, 1) workspace whose ``_LCONTACTS`` entry gets the contacts added."""
    n, d = x.shape
    # the structure of the matrix is decided once per call, not per substep
    band = _spring_band(params[4])
    if band > 1 and scratch.shape[0] < _IMP_BAND + d * (band + 1):
        raise ValueError("scratch too small for implicit_euler on a non-chain spring graph: "
                         "allocate it with new_scratch(..., slots=scratch_slots(...))")
    v_start = scratch[_V_START]
    for _ in range(num_substeps):
        for i in range(n):
            for k in range(d):
                v_start[i, k] = v[i, k]
        implicit_euler_substep(x, v, t, ctrl, h, params, scratch, band, lanes)
        t += h
        _system_collide(x, v, v_start, h, walls, lanes)
    return t, int(lanes[_LCONTACTS, 0])


@njit(cache=True)
def advance_system(method, x, v, t, ctrl, h, num_substeps, params, walls, scratch):
    """Advance one system by ``num_substeps`` substeps of ``h`` seconds, colliding after each.

    ``x, v, ctrl`` (n, d) C-contiguous, ``x, v`` updated in place; ``scratch`` is
    (NUM_SCRATCH_SLOTS, n, d), or (``scratch_slots(...)``, n, d) for implicit_euler on a spring
    graph that is not a chain. Collisions: ``collide_substep`` (the handout's response with the
    impact speed at the wall, resting contact, no particle left behind a wall).
    Returns (new time, number of wall contacts).
    """
    n, d = x.shape
    lanes = np.zeros((NUM_LANE_SLOTS, 1))
    if method == IMPLICIT_EULER:
        return _advance_implicit(x, v, t, ctrl, h, num_substeps, params, walls, scratch, lanes)
    lanes[_LT, 0] = t
    slots = scratch.shape[0]
    if d == 2:
        _advance_lanes(method, x.reshape((n, 2, 1)), v.reshape((n, 2, 1)),
                       ctrl.reshape((n, 2, 1)), h, num_substeps, params, walls,
                       scratch.reshape((slots, n, 2, 1)), lanes, 1, 2)
    else:
        _advance_lanes(method, x.reshape((n, 3, 1)), v.reshape((n, 3, 1)),
                       ctrl.reshape((n, 3, 1)), h, num_substeps, params, walls,
                       scratch.reshape((slots, n, 3, 1)), lanes, 1, 3)
    return lanes[_LT, 0], int(lanes[_LCONTACTS, 0])


@njit(cache=True, _nrt=False)
def _advance_block(block, method, x, v, t, ctrl, h, num_substeps, params, walls, scratch,
                   lane_scratch, width, dim):
    """Advance the envs of block ``block`` (envs block * W .. block * W + W - 1 of the batch).

    Their new times (s) are left in ``lane_scratch[block, _LT]`` and their wall contacts in
    ``lane_scratch[block, _LCONTACTS]``, lane by lane; ``t`` itself is not written (the env step
    keeps the old time of a step it rolls back). A block wider than one env is copied into the
    scratch's gather slots lane-last, stepped there and copied back; lanes past the batch's last
    env step a copy of it, whose result is dropped. ``width`` (1 or LANE_WIDTH, the lanes of
    ``lane_scratch``) and ``dim`` (the d of x) are compile-time constants.
    """
    width = literally(width)
    d = literally(dim)
    num_envs, n = x.shape[0], x.shape[1]
    first = block * width
    count = min(width, num_envs - first)
    lanes = lane_scratch[block]
    blk = scratch[block]
    for lane in range(width):
        lanes[_LT, lane] = t[min(first + lane, num_envs - 1)]
        lanes[_LCONTACTS, lane] = 0.0
    if method == IMPLICIT_EULER:  # one env per block (lane_width)
        slots = blk.shape[0]
        t_end, _ = _advance_implicit(x[first], v[first], t[first], ctrl[first], h,
                                        num_substeps, params, walls,
                                        blk.reshape((slots, n, d)), lanes)
        lanes[_LT, 0] = t_end
    elif width == 1:  # one env steps in place
        _advance_lanes(method, x[first].reshape((n, d, 1)), v[first].reshape((n, d, 1)),
                       ctrl[first].reshape((n, d, 1)), h, num_substeps, params, walls, blk,
                       lanes, 1, dim)
    elif width == LANE_WIDTH:
        g = blk.shape[0] - GATHER_SLOTS
        bx = blk[g]
        bv = blk[g + 1]
        bc = blk[g + 2]
        for lane in range(width):
            e = first + min(lane, count - 1)
            for i in range(n):
                for k in range(d):
                    bx[i, k, lane] = x[e, i, k]
                    bv[i, k, lane] = v[e, i, k]
                    bc[i, k, lane] = ctrl[e, i, k]
        _advance_lanes(method, bx, bv, bc, h, num_substeps, params, walls, blk, lanes, width,
                       dim)
        for lane in range(count):
            for i in range(n):
                for k in range(d):
                    x[first + lane, i, k] = bx[i, k, lane]
                    v[first + lane, i, k] = bv[i, k, lane]
    else:
        raise ValueError("width must be 1 or LANE_WIDTH (new_scratch)")


@njit(cache=True, _nrt=False)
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


@njit(cache=True, _nrt=False)
def _advance_block_and_check(block, method, x, v, t, ctrl, h, num_substeps, params, walls,
                             scratch, lane_scratch, speed_limit, contacts, healthy, width, dim):
    """``advance_batch`` for one block of envs."""
    width = literally(width)
    dim = literally(dim)
    _advance_block(block, method, x, v, t, ctrl, h, num_substeps, params, walls, scratch,
                   lane_scratch, width, dim)
    for e in range(block * width, min(block * width + width, x.shape[0])):
        lane = e - block * width
        t[e] = lane_scratch[block, _LT, lane]
        contacts[e] = int(lane_scratch[block, _LCONTACTS, lane])
        healthy[e] = _check_finite_and_slow(x[e], v[e], speed_limit)


@njit(cache=True)
def advance_batch(method, x, v, t, ctrl, h, num_substeps, params, walls, scratch, lane_scratch,
                  speed_limit,
                  # outputs
                  contacts, healthy,
                  # compile-time constants
                  width, dim):
    """Advance every system of the batch; ``x, v, ctrl`` are (num_envs, n, d), ``t`` (num_envs,).

    ``scratch, lane_scratch`` come from ``new_scratch`` (blocks of ``lane_width`` systems).
    Writes the wall impacts of each system into ``contacts`` (num_envs,) and into ``healthy``
    (num_envs,) whether its state stayed finite with every speed <= ``speed_limit`` (m/s).
    ``width`` is the lanes of ``lane_scratch`` and ``dim`` the d of x, both compiled in.
    """
    width = literally(width)
    dim = literally(dim)
    for block in range(lane_scratch.shape[0]):
        _advance_block_and_check(block, method, x, v, t, ctrl, h, num_substeps, params, walls,
                                 scratch, lane_scratch, speed_limit, contacts, healthy, width,
                                 dim)


@njit(cache=True, parallel=True)
def advance_batch_parallel(method, x, v, t, ctrl, h, num_substeps, params, walls, scratch,
                           lane_scratch, speed_limit, contacts, healthy, width, dim):
    """``advance_batch`` with the blocks split over threads (systems are independent)."""
    width = literally(width)
    dim = literally(dim)
    for block in prange(lane_scratch.shape[0]):
        _advance_block_and_check(block, method, x, v, t, ctrl, h, num_substeps, params, walls,
                                 scratch, lane_scratch, speed_limit, contacts, healthy, width,
                                 dim)


@njit(cache=True)
def batch_accelerations(x, v, t, ctrl, params, f, a):
    """Derivative evaluation over a batch: ``a[e] = f[e]/m`` for every system e."""
    for e in range(x.shape[0]):
        accelerations(x[e], v[e], t[e], ctrl[e], params, f[e], a[e])


@njit(cache=True, _nrt=False)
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


def new_scratch(num_envs: int, num_particles: int, dim: int,
                slots: int = NUM_SCRATCH_SLOTS, lanes: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Workspace for ``advance_batch``, allocated once: (scratch, lane_scratch).

    ``scratch`` is (num_blocks, slots + GATHER_SLOTS, n, d, lanes) and ``lane_scratch``
    (num_blocks, NUM_LANE_SLOTS, lanes) float64, with num_blocks = ceil(num_envs / lanes).
    ``lanes`` is ``lane_width(num_envs, method)``; ``slots`` >= NUM_SCRATCH_SLOTS, and
    ``scratch_slots(method, spring_ij, dim)`` gives what a model and integrator need (more only
    for implicit_euler on a spring graph that is not a chain).
    """
    if slots < NUM_SCRATCH_SLOTS:
        raise ValueError(f"slots must be >= {NUM_SCRATCH_SLOTS}, got {slots}")
    if lanes not in (1, LANE_WIDTH):
        raise ValueError(f"lanes must be 1 or LANE_WIDTH = {LANE_WIDTH}, got {lanes}")
    blocks = -(-num_envs // lanes)
    return (np.zeros((blocks, slots + GATHER_SLOTS, num_particles, dim, lanes)),
            np.zeros((blocks, NUM_LANE_SLOTS, lanes)))


# --- the env step: action -> control -> physics -> divergence guard -> energy ----------------
# One compiled call per env step for the whole batch (the per-call Python overhead, not the
# physics, dominates a small chain's step). It lives here, beside the kernels it calls, because
# numba's cache only notices changes to a function's own file.

# m/s: velocity components smaller than this are set to zero after an env step (``_step_block``)
VELOCITY_FLUSH = 1e-200


@njit(cache=True, _nrt=False)
def _all_finite(a):
    """True if every entry of the 2-d array ``a`` is finite."""
    for e in range(a.shape[0]):
        for j in range(a.shape[1]):
            if not math.isfinite(a[e, j]):
                return False
    return True


@njit(cache=True, _nrt=False)
def _step_block(
        block, method, x, v, t, control, action, actuated, max_force, h, num_substeps, params,
        walls, scratch, lane_scratch, speed_limit, energy_slack, x_before, v_before, clipped,
        contacts, diverged, energy, energy_budget, width, dim):
    """The envs of block ``block`` in ``control_and_advance_batch``."""
    width = literally(width)
    d = literally(dim)
    num_envs, n = x.shape[0], x.shape[1]
    first = block * width
    last = min(first + width, num_envs)
    for e in range(first, last):
        # control force on each actuated particle: max_force * clip(action, -1, 1)
        for j in range(actuated.shape[0]):
            for k in range(d):
                a = min(1.0, max(-1.0, action[e, j * d + k]))
                clipped[e, j * d + k] = a
                control[e, actuated[j], k] = max_force * a
        for i in range(n):
            for k in range(d):
                x_before[e, i, k] = x[e, i, k]
                v_before[e, i, k] = v[e, i, k]
    _advance_block(block, method, x, v, t, control, h, num_substeps, params, walls, scratch,
                   lane_scratch, width, dim)
    for e in range(first, last):
        t_end = lane_scratch[block, _LT, e - first]
        contacts[e] = int(lane_scratch[block, _LCONTACTS, e - first])
        healthy = _check_finite_and_slow(x[e], v[e], speed_limit)
        if healthy:
            batch_energy(x[e:e + 1], v[e:e + 1], params, energy[e:e + 1])
            # Energy budget: only the control force can add energy (gravity and springs conserve
            # it; drag, damping and walls dissipate), so E(t) <= E(reset) + W_control. The
            # control is constant over the step: W = sum_i F_i . (x_i(t + dt) - x_i(t)).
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
            # A chain at rest keeps a velocity that drag shrinks geometrically for ever; its
            # square (in the energy) turns subnormal below 1e-154 m/s, the velocity itself below
            # 1e-308, and subnormal arithmetic is many times slower (measured: a resting chain's
            # step went from 8.5 to 17 us). VELOCITY_FLUSH is far below any physical speed.
            for i in range(n):
                for k in range(d):
                    if abs(v[e, i, k]) < VELOCITY_FLUSH:
                        v[e, i, k] = 0.0
        else:
            # never hand a non-finite or runaway state to the user: restore the step's start
            for i in range(n):
                for k in range(d):
                    x[e, i, k] = x_before[e, i, k]
                    v[e, i, k] = v_before[e, i, k]
            contacts[e] = 0  # the rolled-back step had no impacts
            batch_energy(x[e:e + 1], v[e:e + 1], params, energy[e:e + 1])
        diverged[e] = not healthy


@njit(cache=True)
def control_and_advance_batch(
        method, x, v, t, control, action, actuated, max_force, h, num_substeps, params, walls,
        scratch, lane_scratch, speed_limit, energy_slack,
        # outputs and state kept between calls
        x_before, v_before, clipped, contacts, diverged, energy, energy_budget,
        # compile-time constants
        width, dim):
    """Step every env of the batch; arrays lead with the batch axis (``envs.batch.ChainBatch``).

    Returns False, having changed nothing, if an entry of ``action`` is not finite; else True.
    Inputs: ``action`` (num_envs, n_actuated * d) raw actions,
    ``actuated`` (n_actuated,) particle indices, ``max_force`` N, ``speed_limit`` m/s,
    ``energy_slack`` J; ``scratch, lane_scratch`` from ``new_scratch``. Outputs: ``clipped``
    actions, ``contacts`` (num_envs,), ``diverged`` (num_envs,), ``energy`` (num_envs, 3) J;
    ``energy_budget`` (num_envs,) J is updated in place.
    A system is diverged when its state is non-finite, a speed exceeds ``speed_limit``, or its
    energy exceeds twice its budget plus ``energy_slack``. ``width`` is the lanes of
    ``lane_scratch`` and ``dim`` the d of x, both compiled in (``numba.literally``).
    """
    width = literally(width)
    dim = literally(dim)
    if not _all_finite(action):
        return False
    for block in range(lane_scratch.shape[0]):
        _step_block(
            block, method, x, v, t, control, action, actuated, max_force, h, num_substeps,
            params, walls, scratch, lane_scratch, speed_limit, energy_slack, x_before, v_before,
            clipped, contacts, diverged, energy, energy_budget, width, dim)
    return True


@njit(cache=True, parallel=True)
def control_and_advance_batch_parallel(
        method, x, v, t, control, action, actuated, max_force, h, num_substeps, params, walls,
        scratch, lane_scratch, speed_limit, energy_slack,
        # outputs and state kept between calls
        x_before, v_before, clipped, contacts, diverged, energy, energy_budget,
        # compile-time constants
        width, dim):
    """``control_and_advance_batch`` with the blocks split over threads."""
    width = literally(width)
    dim = literally(dim)
    if not _all_finite(action):
        return False
    for block in prange(lane_scratch.shape[0]):
        _step_block(
            block, method, x, v, t, control, action, actuated, max_force, h, num_substeps,
            params, walls, scratch, lane_scratch, speed_limit, energy_slack, x_before, v_before,
            clipped, contacts, diverged, energy, energy_budget, width, dim)
    return True


def compiled_entry(dispatcher, args: tuple, literal_args: tuple = ()):
    """The compiled function ``dispatcher`` runs for ``args``, to be called with arguments of
    exactly these types (the same arrays, updated in place, and the same constants); the
    arguments at the indices ``literal_args`` are compiled in as constants (``numba.literally``).

    A numba dispatcher resolves the types of its arguments on every call: for the env step
    kernel's arguments (two of them tuples of arrays) that took 1.0 us of a 3.9 us call
    (docs/benchmarks.md). ``Dispatcher.compile(signature)`` compiles, or loads from the cache, the
    specialisation for the types of ``args`` and returns its entry point, which skips that step;
    any other return falls back to the dispatcher itself.

    The entry point checks an argument's item size but not its dtype or layout: a caller must keep
    passing the very arrays it bound (updated in place) or rebind when one is replaced.
    """
    signature = tuple(numba.types.literal(a) if i in literal_args else numba.typeof(a)
                      for i, a in enumerate(args))
    entry = dispatcher.compile(signature)
    return entry if callable(entry) else dispatcher
