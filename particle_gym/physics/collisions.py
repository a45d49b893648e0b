"""Point-plane walls (handout, "Bouncing off the walls"): the contact model of the kernels.

A wall w is the plane through P_w with unit normal N_w pointing into the allowed half-space and
restitution k_w in [0, 1]. Particle i's depth in front of it is d = (x_i - P_w) . N_w (m) and
its normal velocity v_n = v_i . N_w (m/s). The model (the same as the reference solutions',
``particle_gym/bench/reference.py``):

* **Free flight** between contacts: the integrator's dynamics.
* **Arrival** (d = 0, v_n < 0): faster than the walls' ``rest_speed``, -v_n > rest_speed, it is
  an *impact*: the handout's response V' = V_T - k_w V_N, with the particle exactly on the plane.
  At most ``rest_speed`` it ends the normal motion instead, v_n <- 0: the particle is *held*.
* **Held** (d <= TOUCH and v_n <= HOLD_SPEED): the wall takes away the inward normal part of the
  particle's acceleration, a <- a - min(a . N, 0) N, inside every derivative evaluation
  (:func:`hold_on_walls`, Witkin's contact force), so every stage of the integrator sees the
  constrained dynamics; a particle lying on the floor neither sinks nor jitters, one pulled
  along it slides (there is no friction). It leaves as soon as the forces pull it off (a . N > 0).

**Impacts are located in time.** After a substep, a block's lanes with a particle more than
TOUCH behind a wall crossed it during the substep (:func:`nearest_wall_depths`); only those are
stepped again, one system at a time (``lanes.locate_impacts``): from the substep's start, the
earliest crossing time is found on the cubic Hermite interpolant of the particle's depth
(:func:`hermite_root`) and polished (Newton, then secant steps) on the depth of the system
re-integrated to it with the same integrator (a particle then found behind a wall crossed first
and is located instead), the response is applied there, and the rest of the substep is
integrated (several impacts per substep, at most MAX_EVENTS_PER_SUBSTEP). The other lanes keep
their SIMD step.

**The last line of defence** (:func:`settle_contacts`, after every substep, for every lane): a
particle within TOUCH of a wall heading in gets the arrival rule there; one still behind a wall
(the event cap was reached) is moved back onto the plane and counted in ``fixes``. Where walls
meet at less than 90 degrees the position passes repeat until no particle is behind any.

Shapes as in ``forces.py``: ``x, v`` (n, d, W); ``held`` (n_walls, n, W) 1.0 for a held pair,
else 0.0; ``contacts``, ``impacts``, ``fixes`` (W,) int64; ``tmp`` (>= 3, W). ``width`` and
``dim`` are compile-time constants. A model without walls runs its loops zero times.
"""

from __future__ import annotations

import math

from numba import literally

from particle_gym.physics.jit import LANE_FLAGS, kernel

# m: a particle this close to a plane is on it (and one deeper behind it crossed it)
TOUCH = 1e-12
# m/s: a particle on a plane moving outward at most this fast is still held by it
HOLD_SPEED = 1e-9
# m/s: the default rest speed of the walls: an arrival at most this fast ends in contact instead
# of a bounce. Box2D's velocity threshold for elastic collisions (b2_velocityThreshold) is the
# same 1 m/s for metre-sized scenes; below it, bounces of a few centimetres would follow one
# another (a chain pushed about on the floor by random actions made ~12 times the impacts at
# 0.1 m/s), each one a located impact stepped one system at a time.
REST_SPEED = 1.0
# located impacts per substep and system; past the cap the rest of the substep is stepped
# through and the last line of defence moves the particle back (counted in ``fixes``)
MAX_EVENTS_PER_SUBSTEP = 16
# a located impact is given up for an earlier crossing found behind it at most this often
MAX_RELOCATIONS = 8
# steps polishing a located impact time (each one integration), and the depth (m) that ends them;
# past POLISH_ITERATIONS the polish goes on only while the depth is more than TOUCH off, up to
# MAX_POLISH_ITERATIONS (implicit Euler's one-step depth on stiff springs can need them)
POLISH_ITERATIONS = 8
MAX_POLISH_ITERATIONS = 32
POLISH_TOLERANCE = 1e-14
# Where walls meet at less than 90 degrees, moving a particle onto one wall can put it behind
# another; the position passes then repeat (alternating projections onto the walls'
# half-spaces converge) until no particle is deeper than TOUCH behind a wall.
MAX_COLLISION_PASSES = 64


@kernel(**LANE_FLAGS)
def normals_orthogonal_or_parallel(normal):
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


@kernel(inline="always", **LANE_FLAGS)
def wall_depths(x, i, walls, w, depth, width, dim):
    """Signed depth (X - P) . N (m) of particle i in front of wall w, for every lane into
    ``depth`` (W,); negative behind the wall. Inlined, so constant ``width``, ``dim`` carry over."""
    for lane in range(width):
        depth[lane] = 0.0
    for k in range(dim):
        for lane in range(width):
            depth[lane] += (x[i, k, lane] - walls.point[w, k]) * walls.normal[w, k]


@kernel(inline="always", **LANE_FLAGS)
def normal_speeds(v, i, walls, w, speed, width, dim):
    """Normal velocity V . N (m/s) of particle i at wall w, for every lane into ``speed`` (W,)."""
    for lane in range(width):
        speed[lane] = 0.0
    for k in range(dim):
        for lane in range(width):
            speed[lane] += v[i, k, lane] * walls.normal[w, k]


@kernel(**LANE_FLAGS)
def hold_on_walls(walls, held, holds, a, tmp, width, dim):
    """The held particles' contact force: a_i <- a_i - min(a_i . N_w, 0) N_w for every held
    pair (i, w) (``held`` (n_walls, n, W); ``holds`` lists the pairs held in some lane, see
    :func:`settle_contacts`), in place on ``a`` (n, d, W) m/s^2. Walls in turn: exact where a
    particle is held by several walls whose normals are orthogonal (a box's corner). Called
    from the derivative evaluation while some pair is held."""
    width = literally(width)
    dim = literally(dim)
    inward = tmp[0]
    for listed in range(holds[0]):
        w, i = holds[1 + 2 * listed], holds[2 + 2 * listed]
        normal_speeds(a, i, walls, w, inward, width, dim)
        for lane in range(width):
            inward[lane] = min(inward[lane], 0.0) * held[w, i, lane]
        for k in range(dim):
            for lane in range(width):
                a[i, k, lane] -= inward[lane] * walls.normal[w, k]


@kernel(**LANE_FLAGS)
def nearest_wall_depths(walls, x, nearest, tmp, width, dim):
    """The smallest depth (m) over every particle and wall of each lane into ``nearest`` (W,):
    below -TOUCH the lane crossed a wall during the substep, above TOUCH no particle is on or
    behind one. Branch-free, so the lane loops stay SIMD. Returns the smallest over the lanes."""
    width = literally(width)
    dim = literally(dim)
    depth = tmp[0]
    for lane in range(width):
        nearest[lane] = math.inf
    for w in range(walls.normal.shape[0]):
        for i in range(x.shape[0]):
            wall_depths(x, i, walls, w, depth, width, dim)
            for lane in range(width):
                nearest[lane] = min(nearest[lane], depth[lane])
    smallest = math.inf
    for lane in range(width):
        smallest = min(smallest, nearest[lane])
    return smallest


@kernel(inline="always", **LANE_FLAGS)
def cubic_hermite(u, d0, m0, d1, m1):
    """p(u), u in [0, 1], of the cubic with p(0) = d0, p'(0) = m0, p(1) = d1, p'(1) = m1:
    p = (2u^3 - 3u^2 + 1) d0 + (u^3 - 2u^2 + u) m0 + (3u^2 - 2u^3) d1 + (u^3 - u^2) m1."""
    u2 = u * u
    u3 = u2 * u
    return ((2.0 * u3 - 3.0 * u2 + 1.0) * d0 + (u3 - 2.0 * u2 + u) * m0
            + (3.0 * u2 - 2.0 * u3) * d1 + (u3 - u2) * m1)


@kernel(**LANE_FLAGS)
def hermite_root(d0, vn0, d1, vn1, span):
    """The earliest time s in [0, span] (s) at which the cubic Hermite interpolant of a depth
    with d(0) = d0, d'(0) = vn0, d(span) = d1 < 0, d'(span) = vn1 (m, m/s) turns negative: the
    first of 16 samples below zero brackets it, and the Illinois variant of false position
    narrows the bracket to round-off. Its error is the interpolant's, O(span^4); the caller
    polishes it on the integrated solution."""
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
        mid = (lo * (-p_hi) + hi * p_lo) / (p_lo - p_hi)  # the secant's zero in the bracket
        if not (lo < mid < hi):
            break
        p = cubic_hermite(mid, d0, m0, d1, m1)
        if p < 0.0:
            hi, p_hi = mid, p
            if side == -1:
                p_lo *= 0.5  # Illinois: halve the end that stays, so both ends move
            side = -1
        else:
            lo, p_lo = mid, p
            if side == 1:
                p_hi *= 0.5
            side = 1
        if hi - lo <= 1e-15:
            break
    return span * hi


@kernel(**LANE_FLAGS)
def earliest_crossing(walls, x0, v0, x1, v1, span, dim):
    """(s, i, w): the earliest crossing time s in [0, span] (s) over the pairs (i, w) more than
    TOUCH behind their wall at (x1, v1), estimated from both ends of one system's step
    (x0, v0) -> (x1, v1) (each (n, d, 1)) with :func:`hermite_root`; i = -1 if none crossed."""
    first, first_i, first_w = span, -1, -1
    for w in range(walls.normal.shape[0]):
        for i in range(x1.shape[0]):
            d0 = 0.0
            d1 = 0.0
            vn0 = 0.0
            vn1 = 0.0
            for k in range(dim):
                normal = walls.normal[w, k]
                d0 += (x0[i, k, 0] - walls.point[w, k]) * normal
                d1 += (x1[i, k, 0] - walls.point[w, k]) * normal
                vn0 += v0[i, k, 0] * normal
                vn1 += v1[i, k, 0] * normal
            if d1 < -TOUCH:
                s = hermite_root(d0, vn0, d1, vn1, span)
                if first_i < 0 or s < first:
                    first, first_i, first_w = s, i, w
    return first, first_i, first_w


@kernel(**LANE_FLAGS)
def settle_contacts(walls, x, v, held, holds, contacts, impacts, fixes, tmp, width, dim):
    """The instantaneous rules at the end of a substep (or at a located impact), for every pair
    and lane, in place on x, v (n, d, W):

    * a particle within TOUCH of a wall heading in (v_n < 0) arrives: it is put exactly on the
      plane, and bounces, v_n <- -k_w v_n, if -v_n > rest_speed (an impact: ``impacts`` and
      ``contacts`` + 1), else stops, v_n <- 0;
    * one behind a wall is moved back onto the plane (the last line of defence; ``fixes`` + 1
      if it was more than TOUCH behind);
    * ``held`` (n_walls, n, W) is set for the pairs now held (d <= TOUCH, v_n <= HOLD_SPEED)
      (:func:`count_resting` counts them as contacts); ``holds`` (1 + 2 n_walls n,) int64 lists
      the pairs held in some lane: holds[0] of them, then each pair's wall w and particle i
      (holds[1 + 2 j], holds[2 + 2 j]) in wall-then-particle order. (Stored apart, not as
      w n + i: the divmod that took them apart ran for every held pair in every derivative
      evaluation.)

    Where walls meet at less than 90 degrees and a particle was moved, the position passes
    repeat as described in the module docstring. A pair apart from its wall in every lane, or
    lying still on it in every lane where it is near (a chain resting on the floor), takes the
    branch-free SIMD path."""
    width = literally(width)
    dim = literally(dim)
    normal = walls.normal
    rest_speed = walls.rest_speed
    n = x.shape[0]
    depth, speed = tmp[0], tmp[1]
    moved = False
    holds[0] = 0
    for w in range(normal.shape[0]):
        for i in range(n):
            wall_depths(x, i, walls, w, depth, width, dim)
            near = 0
            for lane in range(width):
                near += depth[lane] <= TOUCH
            if near == 0:  # the pair is apart in every lane (the common case)
                for lane in range(width):
                    held[w, i, lane] = 0.0
                continue
            normal_speeds(v, i, walls, w, speed, width, dim)
            acting = 0  # lanes where the pair arrives or is behind the plane
            for lane in range(width):
                acting += (depth[lane] < 0.0) | ((depth[lane] < TOUCH) & (speed[lane] < 0.0))
            count = 0
            if acting == 0:  # apart, leaving or lying still on the plane: only the holds
                for lane in range(width):
                    hold = (depth[lane] <= TOUCH) & (speed[lane] <= HOLD_SPEED)
                    held[w, i, lane] = 1.0 if hold else 0.0
                    count += hold
            else:
                for lane in range(width):
                    d = depth[lane]
                    vn = speed[lane]
                    if d < -TOUCH:
                        fixes[lane] += 1
                    arrives = d < TOUCH and vn < 0.0
                    if arrives:
                        if -vn > rest_speed:
                            vn_new = -walls.restitution[w] * vn  # V' = V_T - k_r V_N
                            impacts[lane] += 1
                            contacts[lane] += 1
                        else:
                            vn_new = 0.0  # a slow arrival: held from now on
                        for k in range(dim):
                            v[i, k, lane] += (vn_new - vn) * normal[w, k]
                        vn = vn_new
                    if arrives or d < 0.0:  # exactly onto the plane
                        moved = moved or d < 0.0
                        for k in range(dim):
                            x[i, k, lane] -= d * normal[w, k]
                        d = 0.0
                    hold = d <= TOUCH and vn <= HOLD_SPEED
                    held[w, i, lane] = 1.0 if hold else 0.0
                    count += hold
            if count > 0:
                listed = holds[0]
                holds[1 + 2 * listed] = w
                holds[2 + 2 * listed] = i
                holds[0] = listed + 1
    if not moved or normal.shape[0] < 2 or normals_orthogonal_or_parallel(normal):
        return
    for _ in range(MAX_COLLISION_PASSES):
        penetrating = False
        for w in range(normal.shape[0]):
            for i in range(n):
                wall_depths(x, i, walls, w, depth, width, dim)
                for lane in range(width):
                    if depth[lane] < -TOUCH:
                        penetrating = True
                        vn = 0.0
                        for k in range(dim):
                            vn += v[i, k, lane] * normal[w, k]
                        if vn < 0.0:
                            # not counted again: the impacts of this substep were counted above
                            impulse = (1.0 + walls.restitution[w]) * vn
                            for k in range(dim):
                                v[i, k, lane] -= impulse * normal[w, k]
                        for k in range(dim):
                            x[i, k, lane] -= depth[lane] * normal[w, k]
        if not penetrating:
            break


@kernel(**LANE_FLAGS)
def count_resting(held, holds, contacts):
    """contacts[lane] += the pairs held in each lane (``held`` (n_walls, n, W), listed in
    ``holds``, as :func:`settle_contacts` leaves them): a substep's resting contacts."""
    for listed in range(holds[0]):
        w, i = holds[1 + 2 * listed], holds[2 + 2 * listed]
        for lane in range(contacts.shape[0]):
            contacts[lane] += held[w, i, lane] > 0.0
