"""Implicit Euler (Baraff & Witkin, "Large Steps in Cloth Simulation", 1998), one system at a time.

One linearised backward-Euler substep (their eq. 6), in place on x, v:

    (M - h df/dv - h^2 df/dx) dv = h (f0 + h df/dx v0);   v <- v0 + dv;   x <- x0 + h v.

df/dx, df/dv: the springs' and the drag's Jacobians (``add_spring_jacobians``); gravity, wind
and control have none; the attractor's is left out (its force is explicit, in f0). The matrix is
symmetric positive definite for every state, so the solve never fails and no step size is
unstable. A chain (every spring between neighbours i, i + 1) gives a block-tridiagonal matrix,
solved in O(n) by block Thomas; any other spring graph of block bandwidth b a banded Cholesky.
Particles that walls hold are kept on their planes inside the solve, in either storage
(Baraff & Witkin's constraints by filtering, their section 5: :func:`implicit_euler`).

The system is a block of one lane (``lanes.x`` (n, d, 1)); ``scratch.implicit`` is an
:class:`ImplicitScratch`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from particle_gym.physics.forces import SPRING_MIN_LENGTH, accelerations, spring_geometry
from particle_gym.physics.jit import LANE_FLAGS, kernel


class ImplicitScratch(NamedTuple):
    """Workspace of one implicit solve (n particles, d dims).

    Attributes:
        rhs: (n, d) the right-hand side, then the solution dv.
        g: (n, d) the forward-eliminated right-hand side of block Thomas.
        diag: (d, n, d) diagonal blocks of a chain's matrix, block i entry [r, c] at [r, i, c].
        off: (d, n, d) the blocks (i, i + 1) likewise.
        band: (d (b + 1), n d) the lower band of any other spring graph's matrix
            (band[k, R] = A[R, R - k]); (1, 1) and unused for a chain.
        matrix_saved, rhs_saved: a chain's diagonal blocks (d, n, d), or any other graph's band
            as (d (b + 1), n, d), and the right-hand side (n, d), kept across the free solve
            when walls hold particles (the solve overwrites them).
        constrained: (n_walls, n) 1.0 for a held pair (i, w) that the filtered solve keeps on
            its wall in this substep (:func:`add_constraints`).
        bandwidth: b = max |i - j| over the springs (0 without springs; <= 1 is a chain).
    """

    rhs: np.ndarray
    g: np.ndarray
    diag: np.ndarray
    off: np.ndarray
    band: np.ndarray
    matrix_saved: np.ndarray
    rhs_saved: np.ndarray
    constrained: np.ndarray
    bandwidth: int


def spring_bandwidth(spring_ij: np.ndarray) -> int:
    """Block bandwidth b = max |i - j| over the springs (0 without springs); b <= 1 is a chain."""
    if spring_ij.shape[0] == 0:
        return 0
    return int(np.abs(spring_ij[:, 0] - spring_ij[:, 1]).max())


def new_implicit_scratch(blocks: int, n: int, d: int, bandwidth: int,
                         num_walls: int = 0) -> ImplicitScratch:
    """An :class:`ImplicitScratch` whose arrays lead with a ``blocks`` axis (one per system)."""
    band = (d * (bandwidth + 1), n * d) if bandwidth > 1 else (1, 1)
    saved_rows = d * (bandwidth + 1) if bandwidth > 1 else d
    return ImplicitScratch(np.zeros((blocks, n, d)), np.zeros((blocks, n, d)),
                           np.zeros((blocks, d, n, d)), np.zeros((blocks, d, n, d)),
                           np.zeros((blocks, *band)), np.zeros((blocks, saved_rows, n, d)),
                           np.zeros((blocks, n, d)), np.zeros((blocks, num_walls, n)), bandwidth)


@kernel(inline="always", **LANE_FLAGS)
def total_drag(drag):
    """Sum of the drag coefficients (N s/m); -df/dv of the drag is this times I."""
    c = 0.0
    for q in range(drag.coefficient.shape[0]):
        c += drag.coefficient[q]
    return c


@kernel(inline="always", **LANE_FLAGS)
def add_spring_jacobians(springs, x, v, h, work, dim):
    """Add the springs to rhs = h (f0 + h df/dx v0) and to A = M - h df/dv - h^2 df/dx.

    Spring s between a and b, l = x_a - x_b, L = |l|, u = l/L (df_a/dx_a = -K_s, df_a/dv_a = -C_s):
      K_s = ks [alpha I + (1 - alpha) u u^T],  alpha = max(0, 1 - r/L)   (elastic part; the exact
            Jacobian has alpha = 1 - r/L, negative in compression: clamped so K_s stays PSD),
      C_s = kd u u^T                                   (the damping force's d/dx is left out),
    and with H_s = h C_s + h^2 K_s the spring adds H_s to blocks (a, a), (b, b) and -H_s to
    (a, b), (b, a). A spring shorter than SPRING_MIN_LENGTH adds nothing (as in the force).
    ``x, v``: (n, d, 1), one system as a block of one lane.
    """
    rhs = work.rhs
    chain = work.bandwidth <= 1
    bnd = work.band
    for s in range(springs.ij.shape[0]):
        a = springs.ij[s, 0]
        b = springs.ij[s, 1]
        ks = springs.stiffness[s]
        length2, ldv = spring_geometry(x, v, a, b, 0, dim)
        length = math.sqrt(length2)
        if length <= SPRING_MIN_LENGTH:
            continue
        alpha = max(0.0, 1.0 - springs.rest_length[s] / length)
        # rhs: h^2 df/dx v0 = -h^2 K_s (v_a - v_b) on a, + on b
        for k in range(dim):
            kv = ks * (alpha * (v[a, k, 0] - v[b, k, 0])
                       + (1.0 - alpha) * (x[a, k, 0] - x[b, k, 0]) * ldv / length2)
            rhs[a, k] -= h * h * kv
            rhs[b, k] += h * h * kv
        # H_s[r, c] = beta delta_rc + gam l_r l_c
        beta = h * h * ks * alpha
        gam = (h * springs.damping[s] + h * h * ks * (1.0 - alpha)) / length2
        lo = min(a, b)
        hi = max(a, b)
        for r in range(dim):
            lr = x[a, r, 0] - x[b, r, 0]
            for c in range(dim):
                hrc = gam * lr * (x[a, c, 0] - x[b, c, 0])
                if r == c:
                    hrc += beta
                if chain:
                    work.diag[r, a, c] += hrc
                    work.diag[r, b, c] += hrc
                    work.off[r, lo, c] -= hrc  # block (lo, lo + 1)
                else:
                    if r >= c:  # lower triangle of the diagonal blocks
                        bnd[r - c, a * dim + r] += hrc
                        bnd[r - c, b * dim + r] += hrc
                    bnd[(hi - lo) * dim + r - c, hi * dim + r] -= hrc  # block (hi, lo)


@kernel(**LANE_FLAGS)
def assemble(dyn, lanes, h, scratch, dim):
    """Forces f0 at the substep's start and the linear system of the substep into
    ``scratch.implicit``: rhs = h (f0 + h df/dx v0), A = M - h df/dv - h^2 df/dx."""
    work = scratch.implicit
    n = lanes.x.shape[0]
    f = scratch.f.reshape((n, dim))
    accelerations(dyn, lanes.x, lanes.v, lanes.t, lanes.ctrl, scratch.f, scratch.a,
                  scratch.tmp, 1, dim)
    c_drag = total_drag(dyn.drag)
    mass = dyn.mass
    if work.bandwidth <= 1:
        for r in range(dim):
            for i in range(n):
                for c in range(dim):
                    work.diag[r, i, c] = 0.0
                    work.off[r, i, c] = 0.0
        for i in range(n):
            for r in range(dim):
                work.diag[r, i, r] = mass[i] + h * c_drag
    else:
        work.band[:, :] = 0.0
        for i in range(n):
            for r in range(dim):
                work.band[0, i * dim + r] = mass[i] + h * c_drag
    for i in range(n):
        for k in range(dim):
            work.rhs[i, k] = h * f[i, k]
    add_spring_jacobians(dyn.springs, lanes.x, lanes.v, h, work, dim)


@kernel(**LANE_FLAGS)
def invert_block(blocks, i, d):
    """In-place Gauss-Jordan inverse of the SPD block ``blocks[r, i, c]`` (no pivoting needed:
    the pivots of an SPD matrix are positive)."""
    for p in range(d):
        inv = 1.0 / blocks[p, i, p]
        blocks[p, i, p] = 1.0
        for c in range(d):
            blocks[p, i, c] *= inv
        for r in range(d):
            if r != p:
                fac = blocks[r, i, p]
                blocks[r, i, p] = 0.0
                for c in range(d):
                    blocks[r, i, c] -= fac * blocks[p, i, c]


@kernel(**LANE_FLAGS)
def solve_block_tridiagonal(work, n, d):
    """Block Thomas on the SPD block-tridiagonal A: diagonal blocks D_i, blocks O_i at (i, i + 1)
    and O_i^T at (i + 1, i). Solves A z = rhs in place, O(n d^4).

    Forward: D'_i = D_i - O_{i-1}^T D'_{i-1}^-1 O_{i-1}, y_i = b_i - O_{i-1}^T g_{i-1},
    g_i = D'_i^-1 y_i. Back: z_{n-1} = g_{n-1}, z_i = g_i - D'_i^-1 O_i z_{i+1}.
    """
    rhs, g, diag, off = work.rhs, work.g, work.diag, work.off
    for i in range(n):
        if i > 0:
            for r in range(d):
                for c in range(d):
                    s = 0.0
                    for p in range(d):
                        for q in range(d):
                            s += off[p, i - 1, r] * diag[p, i - 1, q] * off[q, i - 1, c]
                    diag[r, i, c] -= s
            for r in range(d):
                s = 0.0
                for p in range(d):
                    s += off[p, i - 1, r] * g[i - 1, p]
                rhs[i, r] -= s
        invert_block(diag, i, d)
        for r in range(d):
            s = 0.0
            for c in range(d):
                s += diag[r, i, c] * rhs[i, c]
            g[i, r] = s
    for r in range(d):
        rhs[n - 1, r] = g[n - 1, r]
    for i in range(n - 2, -1, -1):
        for r in range(d):
            s = 0.0
            for p in range(d):
                op = 0.0
                for q in range(d):
                    op += off[p, i, q] * rhs[i + 1, q]
                s += diag[r, i, p] * op
            rhs[i, r] = g[i, r] - s


@kernel(**LANE_FLAGS)
def solve_banded_cholesky(work, n, d):
    """Cholesky A = L L^T of the SPD matrix stored as its lower band (band[k, R] = A[R, R - k],
    half-bandwidth p = d (b + 1) - 1), then L y = rhs, L^T z = y; in place, O(n d p^2)."""
    p = d * (work.bandwidth + 1) - 1
    size = n * d
    bnd = work.band
    z = work.rhs.reshape(size)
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


@kernel(inline="always", **LANE_FLAGS)
def project_rows(blocks, i, normal, w, d):
    """blocks[:, i, :] <- (I - N N^T) blocks[:, i, :], N = normal[w] (the d x d block i of
    ``blocks``, entry [r, c] at [r, i, c])."""
    for c in range(d):
        s = 0.0
        for r in range(d):
            s += normal[w, r] * blocks[r, i, c]
        for r in range(d):
            blocks[r, i, c] -= normal[w, r] * s


@kernel(inline="always", **LANE_FLAGS)
def project_columns(blocks, i, normal, w, d):
    """blocks[:, i, :] <- blocks[:, i, :] (I - N N^T), N = normal[w]."""
    for r in range(d):
        s = 0.0
        for c in range(d):
            s += blocks[r, i, c] * normal[w, c]
        for c in range(d):
            blocks[r, i, c] -= s * normal[w, c]


@kernel(**LANE_FLAGS)
def add_constraints(dyn, v0, dv, constrained, n, d):
    """Mark ``constrained[w, i] = 1.0`` for each pair (i, w) a wall holds (``dyn.held``) that a
    solution ``dv`` (n, d) of the step would move into the wall, (v0_i + dv_i) . N_w < 0 (v0
    (n, d) m/s), and that is not marked yet; returns how many were marked. (A held particle
    the solution does not move in is pulled off by the forces: free in this step.)"""
    normal = dyn.walls.normal
    added = 0
    for w in range(normal.shape[0]):
        for i in range(n):
            if dyn.held[w, i, 0] == 0.0 or constrained[w, i] != 0.0:
                continue
            inward = 0.0
            for k in range(d):
                inward += (v0[i, k] + dv[i, k]) * normal[w, k]
            if inward < 0.0:
                constrained[w, i] = 1.0
                added += 1
    return added


@kernel(inline="always", **LANE_FLAGS)
def project_rhs(rhs, i, normal, w, d):
    """rhs[i] <- (I - N N^T) rhs[i], N = normal[w] (row i of the (n, d) right-hand side)."""
    s = 0.0
    for k in range(d):
        s += normal[w, k] * rhs[i, k]
    for k in range(d):
        rhs[i, k] -= normal[w, k] * s


@kernel(**LANE_FLAGS)
def constrain_to_walls(dyn, constrained, work, n, d):
    """Baraff & Witkin's constraints by filtering (their section 5), for a chain's matrix: each
    pair (i, w) marked in ``constrained`` has particle i's velocity change dv_i kept in wall
    w's plane by solving (S A S + (I - S)) dv = S rhs, S_i = I - N N^T (a product over its
    walls, which are orthogonal in a corner) and S_j = I for the others: the row and column of
    block i are projected and N N^T is added to its diagonal block. The matrix stays symmetric
    positive definite and block-tridiagonal, and the particle's neighbours feel the wall in the
    same solve."""
    normal = dyn.walls.normal
    for w in range(normal.shape[0]):
        for i in range(n):
            if constrained[w, i] == 0.0:
                continue
            project_rows(work.diag, i, normal, w, d)
            project_columns(work.diag, i, normal, w, d)
            if i + 1 < n:
                project_rows(work.off, i, normal, w, d)  # block (i, i + 1)
            if i > 0:
                project_columns(work.off, i - 1, normal, w, d)  # block (i - 1, i)
            for r in range(d):
                for c in range(d):
                    work.diag[r, i, c] += normal[w, r] * normal[w, c]
            project_rhs(work.rhs, i, normal, w, d)


@kernel(inline="always", **LANE_FLAGS)
def band_entry(bnd, row, col):
    """A[row, col] of the symmetric matrix whose lower band ``bnd`` holds (band[k, R] =
    A[R, R - k]); the entry must lie within the band."""
    if row >= col:
        return bnd[row - col, row]
    return bnd[col - row, col]


@kernel(**LANE_FLAGS)
def constrain_band_to_walls(dyn, constrained, work, n, d):
    """:func:`constrain_to_walls` for any other spring graph's banded matrix (lower band
    ``work.band``, half-bandwidth p = d (b + 1) - 1).

    For a marked pair (i, w) let e be the n d vector that is N_w on block i and 0 elsewhere,
    S = I - e e^T and u = A e (``work.g``; nonzero on blocks i - b .. i + b only). Then
    S A S + e e^T = A - e u^T - u e^T + (e^T u + 1) e e^T: only entries in block row or column i
    change, all within the band, so the matrix keeps its band and stays symmetric positive
    definite; rhs_i <- (I - N N^T) rhs_i."""
    normal = dyn.walls.normal
    bnd = work.band
    p = d * (work.bandwidth + 1) - 1
    size = n * d
    u = work.g.reshape(size)
    for w in range(normal.shape[0]):
        for i in range(n):
            if constrained[w, i] == 0.0:
                continue
            first = i * d  # block i's rows and columns: first .. first + d - 1
            lo = max(0, first + d - 1 - p)  # blocks i - b .. i + b: rows lo .. hi - 1
            hi = min(size, first + p + 1)
            ue = 0.0  # e^T u = e^T A e
            for r in range(lo, hi):
                s = 0.0
                for k in range(d):
                    s += band_entry(bnd, r, first + k) * normal[w, k]
                u[r] = s
            for k in range(d):
                ue += normal[w, k] * u[first + k]
            # entries (R, C), R >= C, with R in block i: both e_R and (where C is in block i) e_C;
            # C from block i - b (the blocks before it are no spring's)
            for r in range(d):
                row = first + r
                for col in range(lo, row + 1):
                    e_col = normal[w, col - first] if col >= first else 0.0
                    bnd[row - col, row] += (-normal[w, r] * u[col] - u[row] * e_col
                                            + (ue + 1.0) * normal[w, r] * e_col)
            # entries (R, C) with C in block i and R in blocks i + 1 .. i + b: e_R = 0
            for c in range(d):
                col = first + c
                for row in range(first + d, hi):
                    bnd[row - col, row] -= u[row] * normal[w, c]
            project_rhs(work.rhs, i, normal, w, d)


@kernel(inline="always", **LANE_FLAGS)
def solve(work, n, d):
    """Solve A dv = rhs in place (``work.rhs``): block Thomas for a chain, else banded Cholesky;
    either overwrites the matrix's factored storage."""
    if work.bandwidth <= 1:
        solve_block_tridiagonal(work, n, d)
    else:
        solve_banded_cholesky(work, n, d)


@kernel(inline="always", **LANE_FLAGS)
def copy_values(source, target):
    """target <- source, entry by entry in memory order (both C-contiguous, of one size)."""
    size = source.size
    flat_source = source.reshape(size)
    flat_target = target.reshape(size)
    for k in range(size):
        flat_target[k] = flat_source[k]


@kernel(inline="always", **LANE_FLAGS)
def save_system(work):
    """Keep the parts of the linear system that a solve overwrites (the right-hand side and a
    chain's diagonal blocks, or the band) in ``rhs_saved`` and ``matrix_saved``."""
    copy_values(work.rhs, work.rhs_saved)
    if work.bandwidth <= 1:
        copy_values(work.diag, work.matrix_saved)
    else:
        copy_values(work.band, work.matrix_saved)


@kernel(inline="always", **LANE_FLAGS)
def restore_system(work):
    """Undo a solve: what :func:`save_system` kept, back in place."""
    copy_values(work.rhs_saved, work.rhs)
    if work.bandwidth <= 1:
        copy_values(work.matrix_saved, work.diag)
    else:
        copy_values(work.matrix_saved, work.band)


@kernel(**LANE_FLAGS)
def implicit_euler(dyn, lanes, h, scratch, width, dim):
    """One linearised backward-Euler substep of one system (``width`` = 1), in place.

    With walls holding particles, the step is solved free first; the held particles that the
    solution moves into their walls are then kept on the planes (:func:`add_constraints`,
    :func:`constrain_to_walls` for a chain's matrix, :func:`constrain_band_to_walls` for any
    other graph's) and the filtered system is solved again, until no other held particle is
    moved in (the set only grows: keeping one particle on its wall can push a neighbour that the
    free solution pulled off into its own). The held particles left free are pulled off and
    leave."""
    n = lanes.x.shape[0]
    work = scratch.implicit
    assemble(dyn, lanes, h, scratch, dim)
    if dyn.holds[0] != 0:
        # the free solve overwrites the matrix's factored part and the right-hand side (not a
        # chain's ``off``): keep them for the filtered solve instead of assembling again
        save_system(work)
        solve(work, n, dim)  # free
        rhs = work.rhs
        v0 = lanes.v.reshape((n, dim))
        trial_dv = scratch.xt.reshape((n, dim))  # (the explicit methods' stage state; free here)
        constrained = work.constrained
        for w in range(constrained.shape[0]):
            for i in range(n):
                constrained[w, i] = 0.0
        for _ in range(constrained.size + 1):  # each round but the last marks a pair or more
            for i in range(n):
                for k in range(dim):
                    trial_dv[i, k] = rhs[i, k]
            if add_constraints(dyn, v0, trial_dv, constrained, n, dim) == 0:
                break  # the last solution moves no free held particle into its wall
            restore_system(work)
            if work.bandwidth <= 1:
                constrain_to_walls(dyn, constrained, work, n, dim)
            else:
                constrain_band_to_walls(dyn, constrained, work, n, dim)
            solve(work, n, dim)
    else:
        solve(work, n, dim)
    x = lanes.x.reshape((n, dim))
    v = lanes.v.reshape((n, dim))
    for i in range(n):
        for k in range(dim):
            v[i, k] += work.rhs[i, k]
            x[i, k] += h * v[i, k]
