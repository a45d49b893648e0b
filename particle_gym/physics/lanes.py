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

from particle_gym.physics.collisions import collide
from particle_gym.physics.forces import accelerations, dynamics, energy
from particle_gym.physics.implicit import ImplicitScratch, new_implicit_scratch, spring_bandwidth
from particle_gym.physics.integrators import INTEGRATORS
from particle_gym.physics.jit import LANE_FLAGS, kernel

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
    step; contacts, impacts (W,), the wall contacts of the call and those of them that were
    impacts (``collisions.collide``) added."""

    x: np.ndarray
    v: np.ndarray
    ctrl: np.ndarray
    t: np.ndarray
    contacts: np.ndarray
    impacts: np.ndarray


class Scratch(NamedTuple):
    """A block's integrator workspace: f, a, x0, v0, xt, vt, acc_x, acc_v, v_start
    (n, d, W) (forces, accelerations, stage and start states, RK4's sums, the substep's starting
    velocity); t_stage (W,) stage time; tmp (3, W) for the force and wall loops; implicit, an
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
    t_stage: np.ndarray
    tmp: np.ndarray
    implicit: ImplicitScratch


class Work(NamedTuple):
    """Workspace of a batch, allocated once (:func:`new_work`): a :class:`Lanes` and a
    :class:`Scratch` per block, each array with a leading block axis. A call steps the blocks
    of its workspace: block b of ``work`` is block ``first_block + b`` of the batch
    (:meth:`split` cuts the workspace into parts for threads)."""

    lanes: Lanes
    scratch: Scratch
    first_block: int

    @property
    def num_blocks(self) -> int:
        return int(self.lanes.t.shape[0])

    def block_scratch(self, b: int) -> Scratch:
        """The :class:`Scratch` of block ``b`` (views), for inspection from Python."""
        implicit = self.scratch.implicit
        implicit = ImplicitScratch(*[a[b] for a in implicit[:-1]], implicit.bandwidth)
        return Scratch(*[a[b] for a in self.scratch[:-1]], implicit)

    def split(self, parts: int) -> list[Work]:
        """The workspace cut into up to ``parts`` contiguous runs of blocks (views)."""
        n = self.num_blocks
        edges = sorted({round(n * k / parts) for k in range(parts + 1)})
        out = []
        for lo, hi in zip(edges[:-1], edges[1:], strict=False):
            implicit = self.scratch.implicit
            implicit = ImplicitScratch(*[a[lo:hi] for a in implicit[:-1]], implicit.bandwidth)
            out.append(Work(Lanes(*[a[lo:hi] for a in self.lanes]),
                            Scratch(*[a[lo:hi] for a in self.scratch[:-1]], implicit),
                            self.first_block + lo))
        return out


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


def new_work(num_envs: int, num_particles: int, dim: int, integrator: str,
             spring_ij: np.ndarray) -> tuple[Work, int]:
    """(workspace, W) for stepping ``num_envs`` systems of ``num_particles`` with
    ``integrator``; ``spring_ij`` (n_springs, 2) decides implicit Euler's matrix structure."""
    width = lane_width(num_envs, integrator)
    blocks = -(-num_envs // width)
    block = (blocks, num_particles, dim, width)
    lanes = Lanes(aligned_zeros(block), aligned_zeros(block), aligned_zeros(block),
                  aligned_zeros((blocks, width)),
                  np.zeros((blocks, width), dtype=np.int64),
                  np.zeros((blocks, width), dtype=np.int64))
    if integrator == "implicit_euler":
        implicit = new_implicit_scratch(blocks, num_particles, dim, spring_bandwidth(spring_ij))
    else:  # of zero size: the same type for every integrator
        implicit = new_implicit_scratch(blocks, 0, dim, 0)
    scratch = Scratch(*[aligned_zeros(block) for _ in range(9)], aligned_zeros((blocks, width)),
                      aligned_zeros((blocks, 3, width)), implicit)
    return Work(lanes, scratch, 0), width


@kernel(**LANE_FLAGS)
def block_scratch(scratch, b):
    """The :class:`Scratch` of block ``b``."""
    s = scratch
    return Scratch(s.f[b], s.a[b], s.x0[b], s.v0[b], s.xt[b], s.vt[b], s.acc_x[b],
                   s.acc_v[b], s.v_start[b], s.t_stage[b], s.tmp[b],
                   ImplicitScratch(s.implicit.rhs[b], s.implicit.g[b], s.implicit.diag[b],
                                   s.implicit.off[b], s.implicit.band[b], s.implicit.bandwidth))


def run_substeps(model, lanes, stepping, scratch, method, width, dim):
    """``stepping.num_substeps`` substeps of ``stepping.h`` with integrator ``method`` on the
    block ``lanes`` (each array (n, d, W), lane-last), colliding with the walls after each;
    advances ``lanes.t`` and counts wall contacts and impacts into ``lanes.contacts``,
    ``lanes.impacts`` (W,). ``method`` (an integrator's code), ``width`` = W and ``dim`` = d
    are compile-time constants. Compiled code only.

    A compiled function of its own, called once per block: the integrator, the derivative
    evaluation and the forces are inlined into this small body. Inlined into the larger
    ``advance_block`` they took numba several times as long to compile.
    """
    raise TypeError("run_substeps is called from compiled code only")


def _substep_loop(info):
    """:func:`run_substeps` for the integrator of ``info`` (an ``IntegratorInfo``): its
    ``begin`` and ``substep`` are compiled into the loop (inlined where they are marked so) and
    no other method is compiled at all. (The loop is a closure over the two functions so that
    numba inlines them before typing: dispatching on the method's code inside one compiled body
    had numba compile the integrator twice, once to type the dispatch and once inlined.)"""
    begin, substep = info.begin, info.substep

    def loop(model, lanes, stepping, scratch, method, width, dim):
        h = stepping.h
        t = lanes.t
        size = lanes.v.size
        vf, v_start = lanes.v.reshape(size), scratch.v_start.reshape(size)
        dyn = dynamics(model)
        begin(dyn, lanes, scratch, width, dim)
        for _ in range(stepping.num_substeps):
            for j in range(size):
                v_start[j] = vf[j]
            substep(dyn, lanes, h, scratch, width, dim)
            for lane in range(width):
                t[lane] += h
            collide(model.walls, lanes.x, lanes.v, scratch.v_start, h, lanes.contacts,
                    lanes.impacts, scratch.tmp, width, dim)

    return loop


_SUBSTEP_LOOPS = [_substep_loop(info) for info in INTEGRATORS.values()]


@overload(run_substeps, jit_options=LANE_FLAGS, prefer_literal=True)
def _run_substeps(model, lanes, stepping, scratch, method, width, dim):
    constants = (method, width, dim)
    if not all(isinstance(c, types.IntegerLiteral) for c in constants):
        raise errors.TypingError("run_substeps: method, width and dim must be compile-time "
                                 f"constants (numba.literally), got {constants}")
    return _SUBSTEP_LOOPS[method.literal_value]


@kernel(**LANE_FLAGS)
def advance_block(model, state, stepping, work, block, method, width, dim):
    """Advance the systems of block ``block`` of ``work`` (block B = work.first_block + block of
    the batch: systems B * W .. B * W + W - 1) by ``stepping.num_substeps`` substeps of
    ``stepping.h`` with integrator ``method``, colliding with the walls after each.

    A block of one system steps in place; a wider one is copied lane-last into the workspace,
    stepped there and copied back (padding lanes repeat the last system). The systems' new times
    (s) are left in ``work.lanes.t[block]`` and their wall contacts and impacts in
    ``work.lanes.contacts[block]``, ``work.lanes.impacts[block]``; ``state.t`` itself is not
    written (the env step keeps the old time of a step it rolls back). Returns the number of
    systems in the block.
    """
    method = literally(method)
    width = literally(width)
    dim = literally(dim)
    x, v, ctrl = state.x, state.v, state.control
    num_envs, n = x.shape[0], x.shape[1]
    first = (work.first_block + block) * width
    count = min(width, num_envs - first)
    blk = work.lanes
    t, contacts, impacts = blk.t[block], blk.contacts[block], blk.impacts[block]
    for lane in range(width):
        t[lane] = state.t[min(first + lane, num_envs - 1)]
        contacts[lane] = 0
        impacts[lane] = 0
    scratch = block_scratch(work.scratch, block)
    if width == 1:  # one system steps in place
        bx = x[first].reshape((n, dim, 1))
        bv = v[first].reshape((n, dim, 1))
        bc = ctrl[first].reshape((n, dim, 1))
    else:
        bx, bv, bc = blk.x[block], blk.v[block], blk.ctrl[block]
        for lane in range(width):
            e = first + min(lane, count - 1)
            for i in range(n):
                for k in range(dim):
                    bx[i, k, lane] = x[e, i, k]
                    bv[i, k, lane] = v[e, i, k]
                    bc[i, k, lane] = ctrl[e, i, k]
    run_substeps(model, Lanes(bx, bv, bc, t, contacts, impacts), stepping, scratch, method,
                 width, dim)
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
    """What :func:`advance_batch` reports per system: ``contacts``, ``impacts`` (num_envs,)
    int64, the wall contacts of the call and those of them that were impacts; ``healthy``
    (num_envs,) bool, whether the state is finite with every speed <= ``speed_limit`` (m/s)."""

    contacts: np.ndarray
    impacts: np.ndarray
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
    dyn = dynamics(model)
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
