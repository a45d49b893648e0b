"""Stepping a batch: blocks of systems in SIMD lanes, serial and threaded drivers written once.

**Lanes.** The forces, the explicit integrators and the walls are written for a block of W
systems stored lane-last, ``x[i, k, lane]`` = coordinate k of particle i in system ``lane``, so
that the innermost loop of every formula runs over the systems with unit stride and compiles to
SIMD instructions. Each lane does exactly the arithmetic a single system would, in the same order,
so a block's results are bitwise those of its systems stepped one by one. A single system is a
block of one lane (stepped in place); a batch is copied block by block into lane-last workspace
(:class:`Work`), stepped there and copied back. Padding lanes past the batch's last system repeat
it, and their results are dropped. W is :data:`LANE_WIDTH` for the explicit methods on batches of
at least ``LANE_WIDTH / 2`` systems, else 1 (implicit Euler always 1); W and d are compile-time
constants (``numba.literally``), as is the integrator.

**Drivers.** :func:`advance_block` steps one block of a batch; :func:`advance_batch` the blocks
of a workspace. It releases the GIL, so threads step a batch by calling it on disjoint parts of
the workspace (``Work.split``, ``threads.py``): systems are independent, so no two threads
touch the same particle, and the results are bitwise those of one thread.

Arrays of the batch: ``State`` x, v, control (num_envs, n, d), t (num_envs,).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import errors, literally, types
from numba.extending import overload

from particle_gym.physics.collisions import (
    MAX_EVENTS_PER_SUBSTEP,
    MAX_POLISH_ITERATIONS,
    MAX_RELOCATIONS,
    POLISH_ITERATIONS,
    POLISH_TOLERANCE,
    TOUCH,
    count_resting,
    earliest_crossing,
    nearest_wall_depths,
    settle_contacts,
)
from particle_gym.physics.forces import accelerations, dynamics, energy
from particle_gym.physics.implicit import ImplicitScratch, new_implicit_scratch, spring_bandwidth
from particle_gym.physics.integrators import INTEGRATORS
from particle_gym.physics.jit import INNER, LANE_FLAGS, kernel
from particle_gym.physics.model import NoWalls

# Systems per block for the explicit integrators: the measured optimum on the vector env
# (docs/benchmarks.md, "Lanes").
LANE_WIDTH = 64
CACHE_LINE = 64  # bytes: where the workspace's arrays start (aligned_zeros)


class State(NamedTuple):
    """The dynamic state of a batch.

    Attributes:
        x: (num_envs, n, d) positions, m.
        v: (num_envs, n, d) velocities, m/s.
        t: (num_envs,) time, s.
        control: (num_envs, n, d) control forces, N, held constant over a call.
    """

    x: np.ndarray
    v: np.ndarray
    t: np.ndarray
    control: np.ndarray


class Stepping(NamedTuple):
    """How far one call steps: ``num_substeps`` substeps of ``h`` seconds."""

    h: float
    num_substeps: int


class Lanes(NamedTuple):
    """One block of W systems, lane-last: x, v, ctrl (n, d, W); t (W,) s, advanced by the
    step; contacts, impacts, fixes (W,) int64, to which the call adds its wall contacts, those
    of them that were impacts, and the particles the last line of defence moved back from
    behind a wall (``collisions.settle_contacts``)."""

    x: np.ndarray
    v: np.ndarray
    ctrl: np.ndarray
    t: np.ndarray
    contacts: np.ndarray
    impacts: np.ndarray
    fixes: np.ndarray


class Scratch(NamedTuple):
    """A block's integrator workspace: f, a, x0, v0, xt, vt, acc_x, acc_v, v_start, x_start
    (n, d, W) (forces, accelerations, stage and start states, RK4's sums, the substep's starting
    state); t_stage (W,) stage time; tmp (3, W) for the force and wall loops; held
    (n_walls, n, W) and holds (1 + 2 n_walls n,) int64, the pairs the walls hold
    (``collisions.settle_contacts``); implicit, an
    :class:`~particle_gym.physics.implicit.ImplicitScratch` of one system (of zero size for the
    other integrators)."""

    f: np.ndarray
    a: np.ndarray
    x0: np.ndarray
    v0: np.ndarray
    xt: np.ndarray
    vt: np.ndarray
    acc_x: np.ndarray
    acc_v: np.ndarray
    v_start: np.ndarray
    x_start: np.ndarray
    t_stage: np.ndarray
    tmp: np.ndarray
    held: np.ndarray
    holds: np.ndarray
    implicit: ImplicitScratch


class Events(NamedTuple):
    """A block's workspace for stepping one of its systems again through located impacts
    (:func:`locate_impacts`): a :class:`Lanes` and a :class:`Scratch` of one lane (with the
    block's own ``implicit``), and the restart state start_x, start_v (n, d, 1)."""

    lanes: Lanes
    scratch: Scratch
    start_x: np.ndarray
    start_v: np.ndarray


# How a Work stores its blocks. Arrays of one shape are stacked into one array, so that an entry
# point called from Python unboxes fewer arrays (each costs its caller time on every call); the
# kernels see the named views of one block (block_lanes, block_scratch).
LANES_STACKED = ("x", "v", "ctrl")
SCRATCH_STACKED = ("f", "a", "x0", "v0", "xt", "vt", "acc_x", "acc_v", "v_start", "x_start")


class LanesStore(NamedTuple):
    """The :class:`Lanes` of every block: ``state`` (blocks, 3, n, d, W) x, v, ctrl stacked
    (LANES_STACKED); t (blocks, W); contacts, impacts, fixes (blocks, W) int64."""

    state: np.ndarray
    t: np.ndarray
    contacts: np.ndarray
    impacts: np.ndarray
    fixes: np.ndarray


class ScratchStore(NamedTuple):
    """The :class:`Scratch` of every block but its ``implicit``: ``stages`` (blocks, 10, n, d,
    W), the (n, d, W) arrays of SCRATCH_STACKED stacked; t_stage, tmp, held, holds with a
    leading block axis."""

    stages: np.ndarray
    t_stage: np.ndarray
    tmp: np.ndarray
    held: np.ndarray
    holds: np.ndarray


class EventsStore(NamedTuple):
    """The :class:`Events` of every block: its lanes and scratch (of one lane), and ``start``
    (blocks, 2, n, d, 1), start_x and start_v stacked."""

    lanes: LanesStore
    scratch: ScratchStore
    start: np.ndarray


def _sliced(bundle, index):
    """The named tuple ``bundle`` with every array (nested bundles too) indexed by ``index``;
    other fields (an implicit scratch's bandwidth) kept."""
    return type(bundle)(*[_sliced(a, index) if isinstance(a, tuple)
                          else a[index] if isinstance(a, np.ndarray) else a for a in bundle])


class Work(NamedTuple):
    """Workspace of a batch, allocated once (:func:`new_work`): the :class:`Lanes`, the
    :class:`Scratch` (its implicit-solve workspace apart, ``implicit``) and the :class:`Events`
    of every block, each array with a leading block axis (:class:`LanesStore`,
    :class:`ScratchStore`, :class:`EventsStore`). A call steps the blocks of its workspace:
    block b of ``work`` is block ``first_block + b`` of the batch (:meth:`split` cuts the
    workspace into parts for threads)."""

    lanes: LanesStore
    scratch: ScratchStore
    implicit: ImplicitScratch
    events: EventsStore
    first_block: int

    @property
    def num_blocks(self) -> int:
        return int(self.lanes.t.shape[0])

    def block_scratch(self, b: int) -> Scratch:
        """The :class:`Scratch` of block ``b`` (views), for inspection from Python."""
        s = _sliced(self.scratch, b)
        return Scratch(*s.stages, s.t_stage, s.tmp, s.held, s.holds, _sliced(self.implicit, b))

    def split(self, parts: int) -> list[Work]:
        """The workspace cut into up to ``parts`` contiguous runs of blocks (views)."""
        n = self.num_blocks
        edges = sorted({round(n * k / parts) for k in range(parts + 1)})
        return [Work(*[_sliced(bundle, slice(lo, hi)) for bundle in self[:4]],
                     self.first_block + lo)
                for lo, hi in zip(edges[:-1], edges[1:], strict=False)]


def lane_width(num_envs: int, integrator: str) -> int:
    """Systems per block: LANE_WIDTH for an explicit integrator on num_envs >= LANE_WIDTH / 2
    systems (a half-filled block still beats one-lane blocks, docs/benchmarks.md), else 1."""
    lanes = INTEGRATORS[integrator].lanes
    return LANE_WIDTH if lanes and 2 * num_envs >= LANE_WIDTH else 1


def aligned_zeros(shape: tuple[int, ...]) -> np.ndarray:
    """A zeroed C-contiguous float64 array of ``shape`` that starts on a 64-byte boundary (a
    cache line). numpy aligns its arrays to 16 bytes only, and the lane loops' SIMD loads and
    stores then straddle cache lines: measurably slower on the multi-stage methods
    (docs/benchmarks.md, section 6)."""
    size = math.prod(shape)
    buffer = np.zeros(size + CACHE_LINE // 8)
    start = (-buffer.ctypes.data % CACHE_LINE) // 8
    return buffer[start:start + size].reshape(shape)


def _new_lanes_and_scratch(blocks: int, num_particles: int, dim: int, width: int,
                           num_walls: int) -> tuple[LanesStore, ScratchStore]:
    # at W = LANE_WIDTH an (n, d, W) slice is a whole number of cache lines, so every stacked
    # array starts on one, as the stack does
    block = (num_particles, dim, width)
    lanes = LanesStore(aligned_zeros((blocks, len(LANES_STACKED), *block)),
                       aligned_zeros((blocks, width)),
                       *[np.zeros((blocks, width), dtype=np.int64) for _ in range(3)])
    scratch = ScratchStore(aligned_zeros((blocks, len(SCRATCH_STACKED), *block)),
                           aligned_zeros((blocks, width)), aligned_zeros((blocks, 3, width)),
                           aligned_zeros((blocks, num_walls, num_particles, width)),
                           np.zeros((blocks, 1 + 2 * num_walls * num_particles), dtype=np.int64))
    return lanes, scratch


def new_work(num_envs: int, num_particles: int, dim: int, integrator: str,
             spring_ij: np.ndarray, num_walls: int = 0) -> tuple[Work, int]:
    """(workspace, W) for stepping ``num_envs`` systems of ``num_particles`` with
    ``integrator`` between ``num_walls`` walls; ``spring_ij`` (n_springs, 2) decides implicit
    Euler's matrix structure."""
    width = lane_width(num_envs, integrator)
    blocks = -(-num_envs // width)
    if integrator == "implicit_euler":
        implicit = new_implicit_scratch(blocks, num_particles, dim, spring_bandwidth(spring_ij),
                                        num_walls)
    else:  # of zero size: the same type for every integrator
        implicit = new_implicit_scratch(blocks, 0, dim, 0)
    lanes, scratch = _new_lanes_and_scratch(blocks, num_particles, dim, width, num_walls)
    one_lanes, one_scratch = _new_lanes_and_scratch(blocks, num_particles, dim, 1, num_walls)
    events = EventsStore(one_lanes, one_scratch,
                         aligned_zeros((blocks, 2, num_particles, dim, 1)))
    return Work(lanes, scratch, implicit, events, 0), width


@kernel(inline="always", **LANE_FLAGS)
def block_lanes(lanes, b):
    """The :class:`Lanes` of block ``b`` of a :class:`LanesStore`."""
    s = lanes
    state = s.state[b]
    return Lanes(state[0], state[1], state[2], s.t[b], s.contacts[b], s.impacts[b],
                 s.fixes[b])


@kernel(inline="always", **LANE_FLAGS)
def block_scratch(scratch, b, implicit):
    """The :class:`Scratch` of block ``b`` of a :class:`ScratchStore`, with the implicit-solve
    workspace ``implicit``."""
    s = scratch
    st = s.stages[b]
    return Scratch(st[0], st[1], st[2], st[3], st[4], st[5], st[6], st[7], st[8], st[9],
                   s.t_stage[b], s.tmp[b], s.held[b], s.holds[b], implicit)


@kernel(inline="always", **LANE_FLAGS)
def block_implicit(implicit, b):
    """The :class:`~particle_gym.physics.implicit.ImplicitScratch` of block ``b``."""
    s = implicit
    return ImplicitScratch(s.rhs[b], s.g[b], s.diag[b], s.off[b], s.band[b], s.matrix_saved[b],
                           s.rhs_saved[b], s.constrained[b], s.bandwidth)


def run_substeps(model, lanes, stepping, scratch, events, method, width, dim):
    """``stepping.num_substeps`` substeps of ``stepping.h`` with integrator ``method`` on the
    block ``lanes`` (each array (n, d, W), lane-last), with the walls' contact model after each
    (``collisions.py``: the lanes whose systems crossed a wall are stepped again through their
    located impacts, :func:`locate_impacts`, with the block's ``events`` workspace); advances
    ``lanes.t`` and counts wall contacts, impacts and fixes into ``lanes``. ``method`` (an
    integrator's code), ``width`` = W and ``dim`` = d are compile-time constants. Compiled code
    only.

    A compiled function of its own, called once per block, into which LLVM inlines the
    integrator, the derivative evaluation and the forces.
    """
    raise TypeError("run_substeps is called from compiled code only")


def integrate(dyn, lanes, h, scratch, method, width, dim):
    """One substep of ``h`` with integrator ``method`` (its ``begin`` first) on the block
    ``lanes``, without the walls: how :func:`locate_impacts` steps a system to an impact and on.
    ``method``, ``width`` and ``dim`` are compile-time constants. Compiled code only."""
    raise TypeError("integrate is called from compiled code only")


def _substep_loop(info, with_walls: bool):
    """:func:`run_substeps` for the integrator of ``info`` (an ``IntegratorInfo``): its
    ``begin`` and ``substep`` are called from the loop (and inlined there by LLVM) and no other
    method is compiled at all. (The loop is a closure over the two functions: dispatching on the
    method's code inside one compiled body had numba type every method.) ``with_walls`` is a
    constant of the closure too: without walls numba prunes the branches of the contact model
    before typing them, so none of it is compiled. With walls the run-time test of their count
    stays: the loop is then the code it was without the constant, down to the step's machine
    code (without the test the machine code changed and the stock envs ran slower,
    docs/benchmarks.md, section 4)."""
    begin, substep = info.begin, info.substep

    def loop(model, lanes, stepping, scratch, events, method, width, dim):
        h = stepping.h
        t = lanes.t
        walls = model.walls
        has_walls = walls.normal.shape[0] > 0
        holds = scratch.holds
        nearest = scratch.tmp[2]
        dyn = dynamics(model, scratch.held, holds)
        if with_walls and has_walls:  # the holds of the call's starting state (nothing is counted)
            settle_contacts(walls, lanes.x, lanes.v, scratch.held, holds, lanes.contacts,
                            lanes.impacts, lanes.fixes, scratch.tmp, width, dim)
        begin(dyn, lanes, scratch, width, dim)
        for _ in range(stepping.num_substeps):
            if with_walls and has_walls:
                save_start(lanes.x, lanes.v, scratch.x_start, scratch.v_start, width, dim)
            substep(dyn, lanes, h, scratch, width, dim)
            if with_walls and has_walls:
                smallest = nearest_wall_depths(walls, lanes.x, nearest, scratch.tmp, width, dim)
                if smallest < -TOUCH:  # these lanes crossed a wall: step them again, located
                    for lane in range(width):
                        if nearest[lane] < -TOUCH:
                            locate_impacts(model, lanes, scratch, events, lane, h, method, dim)
                if smallest <= TOUCH or holds[0] != 0:  # (else nothing is on a wall)
                    settle_contacts(walls, lanes.x, lanes.v, scratch.held, holds, lanes.contacts,
                                    lanes.impacts, lanes.fixes, scratch.tmp, width, dim)
                    count_resting(scratch.held, holds, lanes.contacts)
            for lane in range(width):
                t[lane] += h

    return loop


@kernel(**LANE_FLAGS)
def save_start(x, v, x_start, v_start, width, dim):
    """x_start, v_start <- x, v (each (n, d, W)): the substep's starting state, for
    :func:`locate_impacts`."""
    width = literally(width)
    dim = literally(dim)
    for i in range(x.shape[0]):
        for k in range(dim):
            for lane in range(width):
                x_start[i, k, lane] = x[i, k, lane]
                v_start[i, k, lane] = v[i, k, lane]


def _one_substep(info):
    """:func:`integrate` for the integrator of ``info``."""
    begin, substep = info.begin, info.substep

    def one(dyn, lanes, h, scratch, method, width, dim):
        begin(dyn, lanes, scratch, width, dim)
        substep(dyn, lanes, h, scratch, width, dim)

    return one


# [integrator code][the model has walls]
_SUBSTEP_LOOPS = [(_substep_loop(info, False), _substep_loop(info, True))
                  for info in INTEGRATORS.values()]
_ONE_SUBSTEPS = [_one_substep(info) for info in INTEGRATORS.values()]


def _literal_constants(name, constants):
    if not all(isinstance(c, types.IntegerLiteral) for c in constants):
        raise errors.TypingError(f"{name}: method, width and dim must be compile-time "
                                 f"constants (numba.literally), got {constants}")


@overload(run_substeps, jit_options=dict(LANE_FLAGS, **INNER), prefer_literal=True)
def _run_substeps(model, lanes, stepping, scratch, events, method, width, dim):
    _literal_constants("run_substeps", (method, width, dim))
    walls = model.types[model.fields.index("walls")]
    return _SUBSTEP_LOOPS[method.literal_value][walls.instance_class is not NoWalls]


@overload(integrate, jit_options=dict(LANE_FLAGS, **INNER), prefer_literal=True)
def _integrate(dyn, lanes, h, scratch, method, width, dim):
    _literal_constants("integrate", (method, width, dim))
    return _ONE_SUBSTEPS[method.literal_value]


@kernel(inline="always", **LANE_FLAGS)
def restart(x, v, x_from, v_from):
    """x, v <- x_from, v_from (each (n, d, 1))."""
    for i in range(x.shape[0]):
        for k in range(x.shape[1]):
            x[i, k, 0] = x_from[i, k, 0]
            v[i, k, 0] = v_from[i, k, 0]


@kernel(**LANE_FLAGS)
def polish_crossing(dyn, one, scratch, x0, v0, t0, i, w, s, span, method, dim):
    """(s, d, v_n): the time s in [0, span] (s) at which particle i meets wall w when the system
    ``one`` (a :class:`Lanes` of one lane) is stepped from the restart state x0, v0 (n, d, 1)
    at time t0 by s, refined from the estimate ``s`` on the stepped depth d(s): one Newton step
    s <- s - d / v_n, then secant steps, until |d| <= POLISH_TOLERANCE: POLISH_ITERATIONS
    integrations at most, or MAX_POLISH_ITERATIONS while |d| > TOUCH. The steps are kept inside
    the bracket [lo, hi] of the crossing (d(lo) >= 0, d(hi) < 0; at first [0, span]): one that
    leaves it, or a slope that is not negative, bisects it instead (implicit Euler's one-step
    depth on stiff springs can be far from the interpolant's). Leaves the system stepped by the
    returned s in ``one``, with its particle i's depth d (m) and normal velocity v_n (m/s)
    there."""
    method = literally(method)
    dim = literally(dim)
    walls = dyn.walls
    x, v = one.x, one.v
    t = one.t
    s_before = 0.0
    depth_before = 0.0
    depth = 0.0
    vn = 0.0
    lo, hi = 0.0, span  # the restart state is not behind the wall, the whole step ends behind it
    for polish in range(MAX_POLISH_ITERATIONS):
        restart(x, v, x0, v0)
        t[0] = t0
        integrate(dyn, one, s, scratch, method, 1, dim)
        depth = 0.0
        vn = 0.0
        for k in range(dim):
            depth += (x[i, k, 0] - walls.point[w, k]) * walls.normal[w, k]
            vn += v[i, k, 0] * walls.normal[w, k]
        if (abs(depth) <= POLISH_TOLERANCE or polish == MAX_POLISH_ITERATIONS - 1
                or (polish >= POLISH_ITERATIONS - 1 and abs(depth) <= TOUCH)):
            break  # the system is at s
        if depth > 0.0:
            lo = max(lo, s)
        else:
            hi = min(hi, s)
        # Newton with d' = v_n first, then secant steps on the stepped depth (its slope in s is
        # the stepped solution's, off v_n by the method's error, e.g. on stiff springs)
        slope = vn if polish == 0 else (depth - depth_before) / (s - s_before)
        s_before, depth_before = s, depth
        if slope < 0.0 and lo < s - depth / slope < hi:
            s = s - depth / slope
        else:
            s = 0.5 * (lo + hi)
        if s == s_before:
            break
    return s, depth, vn


@kernel(**LANE_FLAGS)
def locate_impacts(model, lanes, scratch, events, lane, h, method, dim):
    """Step system ``lane`` of the block ``lanes`` through the substep of ``h`` seconds it has
    just taken again, from the substep's start (``scratch.x_start``, ``scratch.v_start``,
    ``lanes.t``), stopping at each wall impact (``collisions.py``):

    1. step the system by the rest of the substep (the block's integrator, one lane, in
       ``events``; the first time, the block's own step of the lane is taken); if no particle
       ends more than TOUCH behind a wall, that is the result;
    2. else take the earliest crossing: its time s on the cubic Hermite interpolant of the
       depth, polished on the depth of the system stepped from the restart state by s
       (:func:`polish_crossing`); if another particle is then behind a wall, it crossed first:
       locate that one instead (MAX_RELOCATIONS times at most);
    3. at the state stepped to s, apply the arrival rules (``collisions.settle_contacts``: the
       impact's response, the particle exactly on the plane, and any other arrival at that
       moment) and restart from there with the walls' new holds.

    After MAX_EVENTS_PER_SUBSTEP impacts the rest is stepped through and left to the last line
    of defence. The system's x, v (and the method's last accelerations, which Verlet carries to
    the next substep) are written back into the lane; impacts are counted into ``lanes``.
    ``method`` and ``dim`` are compile-time constants. A system stepped alone here gives the
    same numbers in a block of any width.
    """
    method = literally(method)
    dim = literally(dim)
    walls = model.walls
    n = lanes.x.shape[0]
    one = events.lanes
    x, v, t = one.x, one.v, one.t
    one_scratch = events.scratch
    held, holds = one_scratch.held, one_scratch.holds
    dyn = dynamics(model, held, holds)
    x0, v0 = events.start_x, events.start_v
    ctrl = one.ctrl
    for i in range(n):
        for k in range(dim):
            x0[i, k, 0] = scratch.x_start[i, k, lane]
            v0[i, k, 0] = scratch.v_start[i, k, lane]
            ctrl[i, k, 0] = lanes.ctrl[i, k, lane]
    impacts = lanes.impacts[lane:lane + 1]
    contacts = lanes.contacts[lane:lane + 1]
    fixes = lanes.fixes[lane:lane + 1]
    elapsed = 0.0
    a = one_scratch.a
    for event in range(MAX_EVENTS_PER_SUBSTEP + 1):
        remaining = h - elapsed
        settle_contacts(walls, x0, v0, held, holds, contacts, impacts, fixes,
                        one_scratch.tmp, 1, dim)
        if event == 0:  # the block's own step of the whole substep: no need to repeat it
            for i in range(n):
                for k in range(dim):
                    x[i, k, 0] = lanes.x[i, k, lane]
                    v[i, k, 0] = lanes.v[i, k, lane]
                    a[i, k, 0] = scratch.a[i, k, lane]
        else:
            restart(x, v, x0, v0)
            t[0] = lanes.t[lane] + elapsed
            integrate(dyn, one, remaining, one_scratch, method, 1, dim)
        if event == MAX_EVENTS_PER_SUBSTEP:
            break  # the cap: the last line of defence takes over
        s, pi, pw = earliest_crossing(walls, x0, v0, x, v, remaining, dim)
        if pi < 0:
            break
        for _ in range(MAX_RELOCATIONS):
            s, depth, vn = polish_crossing(dyn, one, one_scratch, x0, v0, lanes.t[lane] + elapsed,
                                           pi, pw, s, remaining, method, dim)
            # a pair already behind its wall at s crossed first (the interpolants' estimates
            # can misorder crossings close in time): locate that one instead
            s_first, qi, qw = earliest_crossing(walls, x0, v0, x, v, s, dim)
            if qi < 0:
                break
            s, pi, pw = s_first, qi, qw
        # the particle exactly on the plane, where the response applies
        for k in range(dim):
            x[pi, k, 0] -= depth * walls.normal[pw, k]
        if vn >= 0.0:
            # it meets the wall without heading into it (a grazing touch, or a particle on the
            # plane the forces push back in during the step): it stops there and is held
            for k in range(dim):
                v[pi, k, 0] -= vn * walls.normal[pw, k]
        settle_contacts(walls, x, v, held, holds, contacts, impacts, fixes,
                        one_scratch.tmp, 1, dim)
        restart(x0, v0, x, v)
        elapsed += s
    for i in range(n):
        for k in range(dim):
            lanes.x[i, k, lane] = x[i, k, 0]
            lanes.v[i, k, lane] = v[i, k, 0]
            scratch.a[i, k, lane] = a[i, k, 0]


@kernel(inline="always", **LANE_FLAGS)
def advance_block(model, state, stepping, work, block, method, width, dim):
    """Advance the systems of block ``block`` of ``work`` (block B = work.first_block + block of
    the batch: systems B * W .. B * W + W - 1) by ``stepping.num_substeps`` substeps of
    ``stepping.h`` with integrator ``method``, colliding with the walls after each.

    A block of one system steps in place; a wider one is copied lane-last into the workspace,
    stepped there and copied back (padding lanes repeat the last system). The systems' new times
    (s) are left in ``work.lanes.t[block]`` and their wall contacts and impacts in
    ``work.lanes.contacts[block]``, ``work.lanes.impacts[block]``; ``state.t`` itself is not
    written (the env step keeps the old time of a step it rolls back). Returns the number of
    systems in the block. ``method``, ``width`` and ``dim`` are the caller's compile-time
    constants; compiled into its caller (one level of compiled call less to compile).
    """
    x, v, ctrl = state.x, state.v, state.control
    num_envs, n = x.shape[0], x.shape[1]
    first = (work.first_block + block) * width
    count = min(width, num_envs - first)
    blk = work.lanes
    t, contacts, impacts = blk.t[block], blk.contacts[block], blk.impacts[block]
    fixes = blk.fixes[block]
    for lane in range(width):
        t[lane] = state.t[min(first + lane, num_envs - 1)]
        contacts[lane] = 0
        impacts[lane] = 0
        fixes[lane] = 0
    scratch = block_scratch(work.scratch, block, block_implicit(work.implicit, block))
    # one system stepped alone through its impacts uses the block's implicit-solve workspace
    start = work.events.start[block]
    events = Events(block_lanes(work.events.lanes, block),
                    block_scratch(work.events.scratch, block, scratch.implicit),
                    start[0], start[1])
    if width == 1:  # one system steps in place
        bx = x[first].reshape((n, dim, 1))
        bv = v[first].reshape((n, dim, 1))
        bc = ctrl[first].reshape((n, dim, 1))
    else:
        block_state = blk.state[block]
        bx, bv, bc = block_state[0], block_state[1], block_state[2]
        for lane in range(width):
            e = first + min(lane, count - 1)
            for i in range(n):
                for k in range(dim):
                    bx[i, k, lane] = x[e, i, k]
                    bv[i, k, lane] = v[e, i, k]
                    bc[i, k, lane] = ctrl[e, i, k]
    run_substeps(model, Lanes(bx, bv, bc, t, contacts, impacts, fixes), stepping, scratch,
                 events, method, width, dim)
    if width > 1:
        for lane in range(count):
            for i in range(n):
                for k in range(dim):
                    x[first + lane, i, k] = bx[i, k, lane]
                    v[first + lane, i, k] = bv[i, k, lane]
    return count


@kernel(**LANE_FLAGS)
def finite_and_slower_than(x, v, speed_limit):
    """True if every entry of x, v (n, d) is finite and every particle's speed is <=
    ``speed_limit`` (m/s)."""
    limit2 = speed_limit * speed_limit
    for i in range(x.shape[0]):
        speed2 = 0.0
        for k in range(x.shape[1]):
            if not (math.isfinite(x[i, k]) and math.isfinite(v[i, k])):
                return False
            speed2 += v[i, k] * v[i, k]
        if not speed2 <= limit2:
            return False
    return True


class Report(NamedTuple):
    """What :func:`advance_batch` reports per system: ``contacts``, ``impacts``, ``fixes``
    (num_envs,) int64, the wall contacts of the call, those of them that were impacts, and the
    particles the last line of defence moved back from behind a wall; ``healthy`` (num_envs,)
    bool, whether the state is finite with every speed <= ``speed_limit`` (m/s)."""

    contacts: np.ndarray
    impacts: np.ndarray
    fixes: np.ndarray
    healthy: np.ndarray
    speed_limit: float


@kernel(entry=True, nogil=True, **LANE_FLAGS)
def advance_batch(model, state, stepping, work, report, method, width, dim):
    """Advance the systems of the blocks of ``work`` in place by ``stepping`` and fill
    ``report`` for them. Releases the GIL: threads step disjoint parts (``Work.split``)."""
    method = literally(method)
    width = literally(width)
    dim = literally(dim)
    for block in range(work.lanes.t.shape[0]):
        count = advance_block(model, state, stepping, work, block, method, width, dim)
        first = (work.first_block + block) * width
        for lane in range(count):
            e = first + lane
            state.t[e] = work.lanes.t[block, lane]
            report.contacts[e] = work.lanes.contacts[block, lane]
            report.impacts[e] = work.lanes.impacts[block, lane]
            report.fixes[e] = work.lanes.fixes[block, lane]
            report.healthy[e] = finite_and_slower_than(state.x[e], state.v[e],
                                                       report.speed_limit)


@kernel(**LANE_FLAGS)
def system_accelerations(dyn, x, v, t, ctrl, f, a, tmp, dim):
    """``accelerations`` of one system (a block of one lane, (n, d, 1) arrays), compiled as a
    function of its own: inlined into the loop of ``batch_accelerations`` it took numba minutes
    to compile."""
    accelerations(dyn, x, v, t, ctrl, f, a, tmp, 1, dim)


@kernel(entry=True)
def batch_accelerations(model, state, f, a, dim):
    """Derivative evaluation over a batch: a[e] = f[e]/m (m/s^2) and the forces f[e] (N) for
    every system e at ``state`` (each (num_envs, n, d)); ``dim`` = d, compiled in."""
    dim = literally(dim)
    n = state.x.shape[1]
    tmp = np.zeros((3, 1))
    t = np.zeros(1)
    # the unconstrained accelerations: no wall holds a particle
    dyn = dynamics(model, np.zeros((model.walls.normal.shape[0], n, 1)), np.zeros(1, np.int64))
    for e in range(state.x.shape[0]):
        t[0] = state.t[e]
        system_accelerations(dyn, state.x[e].reshape((n, dim, 1)),
                             state.v[e].reshape((n, dim, 1)), t,
                             state.control[e].reshape((n, dim, 1)), f[e].reshape((n, dim, 1)),
                             a[e].reshape((n, dim, 1)), tmp, dim)


@kernel(entry=True)
def batch_energy(model, x, v, out):
    """Mechanical energy (J) of each system into ``out`` (num_envs, 3): kinetic, potential of the
    fields (gravity, attractors), spring potential; x, v (num_envs, n, d)."""
    for e in range(x.shape[0]):
        energy(model, x[e], v[e], out[e])
