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
   kernels by block Thomas elimination (a chain), and the two round differently. The script
   exits with status 1 if they do not agree.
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
and collisions, written from the formulas (the kernels are not called): arrays of shape
(num_envs, n, d), spring forces gathered into the particles with 0/1 incidence-matrix matmuls
(faster here than ``np.add.at``, ``einsum`` or ``tensordot``), walls in a Python loop of 4.
"""

from __future__ import annotations

import argparse
import sys
import time
import types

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
from particle_gym.physics.collisions import MAX_COLLISION_PASSES, PENETRATION_TOLERANCE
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


class NumpySystem:
    """The particle step vectorised over (num_envs, n, d) numpy arrays, from the formulas.

    Same model, same integrator definitions (the textbook ones), same collision rule,
    but none of the compiled kernels. ``x, v, ctrl``: (num_envs, n, d); ``t``: (num_envs,).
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
        self.eps = model.contact_epsilon

    def accel(self, x, v, t, ctrl):
        """a = f/m (num_envs, n, d), m/s^2."""
        return self.forces(x, v, t, ctrl) * self.inv_mass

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

    def collide(self, x, v, v_start, h):
        """Walls, as ``physics.collisions.collide``; returns (x, v, contacts).

        First pass, wall by wall: contact if (X - P).N < eps and N.V < 0. The normal speed at the
        wall, V_N,wall^2 = (N.V)^2 - 2 a_N D with a_N = N.(V - V_start)/h and depth D = (X - P).N
        (only when D < 0), is reflected: N.V' = k_r V_N,wall; resting contact (V_N,wall^2 <= 0 or
        N.V >= 3 N.(V - V_start)) gets N.V' = 0. Behind the wall, D < 0: X' = X - D N. Then, if
        something was moved and there are 2 walls or more, repeated passes (V' = V - (1 + k_r)
        (N.V) N, projection; no contacts counted) while a particle is deeper than
        PENETRATION_TOLERANCE behind a wall, at most MAX_COLLISION_PASSES times. (In the
        benchmark's box the walls meet at right angles and these passes never change anything.)
        """
        contacts = 0
        moved = False
        walls = list(zip(self.wall_point, self.wall_normal, self.wall_restitution, strict=True))
        for p, nrm, kr in walls:
            depth = np.sum((x - p) * nrm, axis=-1)  # (num_envs, n)
            vn = np.sum(v * nrm, axis=-1)
            dvn = np.sum((v - v_start) * nrm, axis=-1)  # inbound change this substep
            near = depth < self.eps
            hit = near & (vn < 0.0)
            behind = near & (depth < 0.0)
            wall_speed2 = np.where(behind, vn * vn - 2.0 * (dvn / h) * depth, vn * vn)
            resting = (wall_speed2 <= 0.0) | (vn >= 3.0 * dvn)
            vn_new = np.where(resting, 0.0, kr * np.sqrt(np.maximum(wall_speed2, 0.0)))
            v = np.where(hit[..., None], v + (vn_new - vn)[..., None] * nrm, v)
            x = np.where(behind[..., None], x - depth[..., None] * nrm, x)
            contacts += int(hit.sum())
            moved = moved or bool(behind.any())
        if not moved:
            return x, v, contacts
        if len(walls) < 2:
            return x, v, contacts
        for _ in range(MAX_COLLISION_PASSES):
            penetrating = False
            for p, nrm, kr in walls:
                depth = np.sum((x - p) * nrm, axis=-1)
                behind = depth < -PENETRATION_TOLERANCE
                if not behind.any():
                    continue
                penetrating = True
                vn = np.sum(v * nrm, axis=-1)
                hit = behind & (vn < 0.0)
                v = np.where(hit[..., None], v - ((1.0 + kr) * vn)[..., None] * nrm, v)
                x = np.where(behind[..., None], x - depth[..., None] * nrm, x)
                # not counted: the first pass counted this substep's impacts
            if not penetrating:
                break
        return x, v, contacts

    def implicit_euler(self, x, v, t, ctrl, h):
        """Linearised backward Euler (Baraff & Witkin 1998), assembled densely and solved with
        ``np.linalg.solve``: (M - h df/dv - h^2 df/dx) dv = h (f0 + h df/dx v0),
        v <- v0 + dv, x <- x0 + h v.

        Spring s (l = x_a - x_b, u = l/|l|): df_a/dx_a = -K_s,
        K_s = ks [alpha I + (1 - alpha) u u^T], alpha = max(0, 1 - r/|l|); df_a/dv_a = -C_s,
        C_s = kd u u^T; drag adds k_drag I to -df/dv.
        With D = end_a - end_b (n, n_springs) the matrix is M + h k_drag I + sum_s D_s D_s^T (x)
        (h C_s + h^2 K_s) and h^2 df/dx v0 = -h^2 D (K_s (v_a - v_b)).
        """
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
        a_mat = a_mat.reshape(num_envs, n * d, n * d) + np.diag(
            np.repeat(self.mass[:, 0] + h * self.drag.sum(), d))
        dv = np.linalg.solve(a_mat, rhs.reshape(num_envs, n * d, 1)).reshape(num_envs, n, d)
        v = v + dv
        return x + h * v, v

    def step(self, x, v, t, ctrl, h, num_substeps):
        """Advance ``num_substeps`` substeps of ``h``; returns (x, v, t, contacts, healthy)."""
        acc = self.accel
        method = self.integrator
        contacts = 0
        if method == "verlet":
            a = acc(x, v, t, ctrl)
        for _ in range(num_substeps):
            v_start = v
            if method == "euler":  # y <- y + h f(y)
                a = acc(x, v, t, ctrl)
                x, v = x + h * v, v + h * a
            elif method == "semi_implicit_euler":  # v <- v + h a(x, v); x <- x + h v_new
                a = acc(x, v, t, ctrl)
                v = v + h * a
                x = x + h * v
            elif method == "midpoint":  # y <- y + h f(y + h/2 f(y))
                a = acc(x, v, t, ctrl)
                xm, vm = x + 0.5 * h * v, v + 0.5 * h * a
                am = acc(xm, vm, t + 0.5 * h, ctrl)
                x, v = x + h * vm, v + h * am
            elif method == "rk4":  # y <- y + h/6 (k1 + 2 k2 + 2 k3 + k4)
                a1 = acc(x, v, t, ctrl)
                x2, v2 = x + 0.5 * h * v, v + 0.5 * h * a1
                a2 = acc(x2, v2, t + 0.5 * h, ctrl)
                x3, v3 = x + 0.5 * h * v2, v + 0.5 * h * a2
                a3 = acc(x3, v3, t + 0.5 * h, ctrl)
                x4, v4 = x + h * v3, v + h * a3
                a4 = acc(x4, v4, t + h, ctrl)
                x = x + (h / 6.0) * ((v + 2.0 * v2 + 2.0 * v3) + v4)
                v = v + (h / 6.0) * ((a1 + 2.0 * a2 + 2.0 * a3) + a4)
            elif method == "verlet":
                # x += h v + h^2/2 a; v_half = v + h/2 a; a' = a(x, v_half + h/2 a, t + h);
                # v = v_half + h/2 a' (velocity-dependent forces see the predicted end velocity)
                x = x + (h * v + 0.5 * h * h * a)
                v = v + 0.5 * h * a
                a = acc(x, v + 0.5 * h * a, t + h, ctrl)
                v = v + 0.5 * h * a
            elif method == "implicit_euler":
                x, v = self.implicit_euler(x, v, t, ctrl, h)
            else:
                raise ValueError(f"integrator must be one of {list(INTEGRATORS)}, got {method!r}")
            t = t + h
            x, v, hits = self.collide(x, v, v_start, h)
            contacts += hits
        healthy = np.isfinite(x).all(axis=(1, 2)) & np.isfinite(v).all(axis=(1, 2))
        return x, v, t, contacts, healthy


# --- 1. agreement -------------------------------------------------------------------------------


def check_agreement(model, num_envs: int, substeps: int, tolerance: float) -> list[list[str]]:
    """Run both implementations ``substeps`` substeps (in calls of 10) from the same start."""
    rows = []
    for name in INTEGRATORS:
        x0, v0, ctrl = initial_state(model, num_envs, seed=1)
        sys_c = ParticleSystem(model, num_envs, name, parallel=False)
        sys_c.x[:], sys_c.v[:], sys_c.control[:] = x0, v0, ctrl
        ref = NumpySystem(model, name)
        x, v, t = x0.copy(), v0.copy(), np.zeros(num_envs)
        contacts_c = contacts_np = 0
        for _ in range(substeps // 10):
            sys_c.step(H, 10)
            contacts_c += int(sys_c.contacts.sum())
            x, v, t, hits, _ = ref.step(x, v, t, ctrl, H, 10)
            contacts_np += hits
        dx = float(np.abs(sys_c.x - x).max())
        dv = float(np.abs(sys_c.v - v).max())
        bitwise = np.array_equal(sys_c.x, x) and np.array_equal(sys_c.v, v)
        # relative to the state's scale (at least 1 m, 1 m/s): the implicit solves of the two
        # sides round differently (see the module docstring); the explicit methods must match
        # bit for bit
        close = (dx <= tolerance * max(1.0, float(np.abs(x).max()))
                 and dv <= tolerance * max(1.0, float(np.abs(v).max())))
        ok = (bitwise or (name == "implicit_euler" and close)) and contacts_c == contacts_np > 0
        rows.append([name, str(num_envs), str(substeps), f"{dx:.1e}", f"{dv:.1e}",
                     "yes" if bitwise else "no", f"{contacts_c} / {contacts_np}",
                     "ok" if ok else "FAIL"])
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
                 "bitwise", "contacts compiled / numpy", f"<= {args.tolerance:g}"], rows)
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
