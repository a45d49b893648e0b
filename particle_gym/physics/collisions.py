"""Point-plane walls (handout, "Bouncing off the walls"), for a block of W systems lane-last.

Shapes as in ``forces.py``: ``x, v, v_start`` (n, d, W), ``contacts``, ``impacts`` (W,), ``tmp``
(>= 3, W);
``width`` and ``dim`` are compile-time constants. A model without walls runs its loops zero
times.
"""

from __future__ import annotations

import math

from numba import literally

from particle_gym.physics.jit import LANE_FLAGS, kernel

# Where walls meet at less than 90 degrees, moving a particle onto one wall can put it behind
# another; ``collide`` then repeats the pass (alternating projections onto the walls'
# half-spaces converge) until no particle is deeper than PENETRATION_TOLERANCE behind a wall.
MAX_COLLISION_PASSES = 64
PENETRATION_TOLERANCE = 1e-12  # m; a projection leaves a round-off depth of ~1e-16 |x|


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


@kernel(**LANE_FLAGS)
def collide(walls, x, v, v_start, h, contacts, impacts, tmp, width, dim):
    """Collisions at the end of a substep of ``h`` seconds: the handout's detection and response
    with the impact speed taken at the wall, a resting-contact rule, and repeated position passes
    until no particle is behind a wall. ``contacts`` (W,) is incremented by each lane's contacts,
    ``impacts`` (W,) by those of them that were impacts (the rest were resting contacts).

    Detection: (X - P) . N < eps and N . V < 0. Penetration fix: a particle behind the plane,
    (X - P) . N < 0, is moved back onto it along N. Response: V' = V_T - k_r V_N, with V_N the
    normal velocity *at the wall*:

    * A particle found a depth D behind the wall crossed it during the substep; under the normal
      acceleration a_N = N.(V - V_start)/h it was slower (or faster) there:
      V_N,wall^2 = (N.V)^2 - 2 a_N D. Reflecting N.V itself and moving the particle back onto the
      plane would hand it the energy m a_N D of the lift for free, enough to keep a low bounce
      hopping for ever. Without forces (a_N = 0) this is exactly V' = V_T - k_r V_N.
    * Resting contact gets k_r = 0, V' = V_T: if V_N,wall^2 <= 0 (the forces alone pushed it in),
      or if its inbound speed at the start of the substep was at most twice what the substep
      added, -N.V <= 3 (-N.(V - V_start)) (a chain lying on the floor, pressed by gravity;
      "twice" because explicit Euler's position lags a substep, so its resting particle reaches
      the wall with two substeps' worth of speed). Without the rule such a particle is thrown
      back at k_r g h after every substep (jitter, a contact every substep). A ball dropped from
      H is a real impact while sqrt(2 g H) > 3 g h, i.e. H > 4.5 g h^2 (4 mm at h = 10 ms,
      4e-5 m at 1 ms); lower bounces end in rest.

    A contact is a particle found moving into a wall (within ``contact_epsilon`` of it, N.V < 0):
    at most one per particle and wall in the first pass, the repeated position passes add none.
    It is an impact if it was reflected with the wall speed above (even at k_r = 0), and a resting
    contact if the resting rule stopped it; a chain lying on the floor makes resting contacts
    only, one per particle on the floor per substep.
    """
    width = literally(width)
    dim = literally(dim)
    normal = walls.normal
    n = x.shape[0]
    depth = tmp[0]
    moved = False
    for w in range(normal.shape[0]):
        for i in range(n):
            # detection for all lanes at once; the response only where a lane is near the wall
            wall_depths(x, i, walls, w, depth, width, dim)
            for lane in range(width):
                if depth[lane] < walls.contact_epsilon:
                    vn = 0.0
                    dvn = 0.0
                    for k in range(dim):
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
                            # V' = V_T - k_r V_N
                            vn_new = walls.restitution[w] * math.sqrt(wall_speed2)
                            impacts[lane] += 1
                        for k in range(dim):
                            v[i, k, lane] += (vn_new - vn) * normal[w, k]
                        contacts[lane] += 1
                    if depth[lane] < 0.0:
                        moved = True
                        for k in range(dim):
                            x[i, k, lane] -= depth[lane] * normal[w, k]
    if not moved or normal.shape[0] < 2 or normals_orthogonal_or_parallel(normal):
        return  # nothing was moved, or no move onto one wall can push a particle behind another
    for _ in range(MAX_COLLISION_PASSES):
        penetrating = False
        for w in range(normal.shape[0]):
            for i in range(n):
                wall_depths(x, i, walls, w, depth, width, dim)
                for lane in range(width):
                    if depth[lane] < -PENETRATION_TOLERANCE:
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
