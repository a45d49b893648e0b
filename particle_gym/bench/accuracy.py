"""Work-precision report: what each integrator and substep count costs and what it buys.

For every scene (``scenes.py``), every integrator and every substep count per action on a
sqrt(2)-spaced grid, the scene is run through ``ParticleSystem.step`` (one call per action, as
the envs do) and measured against a ``solve_ivp`` DOP853 reference (``reference.py``):

* final-time position error: max over particles and axes of |x(T) - x_ref(T)|, m;
* energy error: max over the action boundaries of |E - E_ref| / E_scale, E_scale = the largest
  kinetic energy of the reference trajectory (the energy in motion);
* force evaluations: evals per substep x substeps x actions (+1 per action for Verlet);
* wall time per simulated second: the minimum of ``repeats`` (>= 5) timed runs after a warm-up;
* failures: a non-finite state or a particle farther than 100 scene sizes from its start, or
  faster than 1e5 m/s, at any action boundary. They stay in the tables and plots.

From these: fitted convergence orders (least-squares slope of log error against log h where the
error is between 100x the reference's own error and 1e-2 m), the Pareto front of error against
wall time, and the cheapest integrator and substep count for 1e-2, 1e-3 and 1e-4 m.

Run ``python -m particle_gym.bench accuracy --help``.
"""

from __future__ import annotations

import csv
import datetime
import math
import os
import platform
import time
from dataclasses import asdict, dataclass

import numpy as np

from particle_gym.bench import reference as ref
from particle_gym.bench.scenes import Scene, all_scenes, bounce, swing
from particle_gym.physics import INTEGRATORS, ModelBuilder, ParticleSystem
from particle_gym.physics.substeps import auto_substeps

TARGETS = (1e-2, 1e-3, 1e-4)  # m
COLORS = {"euler": "#d62728", "semi_implicit_euler": "#ff7f0e", "midpoint": "#9467bd",
          "rk4": "#1f77b4", "verlet": "#2ca02c", "implicit_euler": "#8c564b"}
MARKERS = {"euler": "v", "semi_implicit_euler": "s", "midpoint": "D", "rk4": "o",
           "verlet": "^", "implicit_euler": "P"}


@dataclass
class Run:
    """One (scene, integrator, substeps) measurement."""

    scene: str
    integrator: str
    substeps: int
    h: float
    position_error: float
    energy_error: float
    evals: int
    seconds_per_sim_second: float
    status: str  # "ok", "nan" or "escape"

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def force_evaluations(integrator: str, substeps: int, actions: int) -> int:
    info = INTEGRATORS[integrator]
    extra = 1 if integrator == "verlet" else 0  # the first evaluation of each call
    return actions * (info.evals_per_substep * substeps + extra)


def _simulate(system: ParticleSystem, scene: Scene, substeps: int, record: bool):
    system.x[0] = scene.x0
    system.v[0] = scene.v0
    system.t[0] = 0.0
    h = scene.ctrl_dt / substeps
    xs, vs = [], []
    start = time.perf_counter()
    for k in range(scene.num_actions):
        system.control[0] = scene.controls[k]
        system.step(h, substeps)
        if record:
            xs.append(system.x[0].copy())
            vs.append(system.v[0].copy())
    return time.perf_counter() - start, xs, vs


def measure(scene: Scene, integrator: str, substeps: int, reference: ref.Reference,
            energy_scale: float, repeats: int, system: ParticleSystem | None = None) -> Run:
    system = system or ParticleSystem(scene.model, 1, integrator)
    _, xs, vs = _simulate(system, scene, substeps, record=True)  # warm-up and the errors
    status = "ok"
    with np.errstate(all="ignore"):
        for x, v in zip(xs, vs, strict=True):
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(v))):
                status = "nan"
                break
            if (np.abs(x - scene.x0).max() > 100.0 * scene.size or np.abs(v).max() > 1e5):
                status = "escape"
                break
    if status == "ok":
        position_error = float(np.abs(xs[-1] - reference.x[-1]).max())
        energy_error = max(
            abs(scene.energy(x, v) - scene.energy(xr, vr)) / energy_scale
            for x, v, xr, vr in zip(xs, vs, reference.x[1:], reference.v[1:], strict=True))
    else:
        position_error = energy_error = math.nan
    best = min(_simulate(system, scene, substeps, record=False)[0] for _ in range(repeats))
    return Run(scene.name, integrator, substeps, scene.ctrl_dt / substeps, position_error,
               float(energy_error), force_evaluations(integrator, substeps, scene.num_actions),
               best / scene.duration, status)


# --- analysis --------------------------------------------------------------------------------

def fitted_order(runs: list[Run], floor: float) -> tuple[float | None, int]:
    """Least-squares slope of log(error) against log(h) over the runs whose error lies in
    [max(1e-11, 100 floor), 1e-2] m; (None, k) with fewer than 3 such runs."""
    low = max(1e-11, 100.0 * floor)
    pts = [(r.h, r.position_error) for r in runs if r.ok and low <= r.position_error <= 1e-2]
    if len(pts) < 3:
        return None, len(pts)
    h, e = np.log(np.array(pts)).T
    return float(np.polyfit(h, e, 1)[0]), len(pts)


def pareto_front(runs: list[Run]) -> list[Run]:
    """Runs no other run beats in both wall time and position error (ascending time)."""
    front, best = [], math.inf
    for r in sorted((r for r in runs if r.ok), key=lambda r: (r.seconds_per_sim_second,
                                                               r.position_error)):
        if r.position_error < best:
            front.append(r)
            best = r.position_error
    return front


def cheapest(runs: list[Run], target: float) -> Run | None:
    """The fastest run with a position error <= ``target`` (m)."""
    ok = [r for r in runs if r.ok and r.position_error <= target]
    return min(ok, key=lambda r: r.seconds_per_sim_second) if ok else None


# --- reference checks --------------------------------------------------------------------------

def oscillator_check(zeta: float) -> float:
    """max relative error of the DOP853 reference on a damped two-particle spring against
    its closed form u(t) at the action boundaries (u in units of the initial stretch)."""
    ks, m, u0, t_end = 1e3, 0.1, 0.02, 1.0
    omega = math.sqrt(2.0 * ks / m)
    kd = zeta * omega * m  # u'' + (2 kd/m) u' + omega^2 u = 0, 2 kd/m = 2 zeta omega
    b = ModelBuilder(dim=2)
    b.add_particle([-0.5 * (0.2 + u0), 0.0], m)
    b.add_particle([0.5 * (0.2 + u0), 0.0], m)
    b.add_spring(0, 1, stiffness=ks, damping=kd, rest_length=0.2)
    model = b.finalize()
    actions = int(round(t_end / 0.05))
    scene = Scene("oscillator", "", model, model.initial_position.copy(), np.zeros((2, 2)),
                  np.zeros((actions, 2, 2)), 0.05)
    r = ref.solve(scene)
    t = 0.05 * np.arange(actions + 1)
    u = r.x[:, 1, 0] - r.x[:, 0, 0] - 0.2
    exact = np.array([_damped(ti, zeta, omega, u0) for ti in t])
    return float(np.abs(u - exact).max() / u0)


def _damped(t, zeta, omega, u0):
    """u(t) of u'' + 2 zeta omega u' + omega^2 u = 0, u(0) = u0, u'(0) = 0."""
    if zeta < 1.0:
        g, wd = zeta * omega, omega * math.sqrt(1.0 - zeta * zeta)
        return math.exp(-g * t) * u0 * (math.cos(wd * t) + g / wd * math.sin(wd * t))
    if zeta == 1.0:
        return u0 * (1.0 + omega * t) * math.exp(-omega * t)
    s = omega * math.sqrt(zeta * zeta - 1.0)
    l1, l2 = -zeta * omega + s, -zeta * omega - s
    a = -l2 * u0 / (l1 - l2)
    return a * math.exp(l1 * t) + (u0 - a) * math.exp(l2 * t)


def _check_scene(model, x0, v0, controls, ctrl_dt: float = 0.05, name: str = "check") -> Scene:
    """A scene for a closed-form check; controls (num_actions, n, d) N."""
    x0 = np.array(x0, dtype=np.float64).reshape(model.num_particles, model.dim)
    v0 = np.array(v0, dtype=np.float64).reshape(model.num_particles, model.dim)
    return Scene(name, "", model, x0, v0, np.asarray(controls, dtype=np.float64), ctrl_dt)


def drop_check(kr: float = 0.8, h0: float = 1.0, rest_speed: float = ref.REST_SPEED,
               t_end: float = 5.0) -> dict:
    """A ball dropped from ``h0`` (m) at rest onto a floor of restitution ``kr``, against the
    closed form. Impact n (n = 0, 1, ...) comes at speed u_n = k_r^n sqrt(2 g h0) and time
    t_0 = sqrt(2 h0 / g), t_(n+1) = t_n + 2 u_(n+1) / g; it is a bounce while u_n >
    ``rest_speed`` (N of them), then arrival N ends in contact and the ball lies still.

    Returns {"bounces", "expected_bounces", "rests" (entries into contact), "lifts",
    "apex_error": max relative error of the apex after every bounce against k_r^(2(n+1)) h0,
    the apex being y + |v|^2/(2 g) (energy per unit mass over g, constant in flight) right after
    the bounce and at every action boundary of the flight that follows it,
    "time_error": max |t - closed form| (s) over the bounces and the final arrival,
    "rest_offset": max |y| and |v| (m, m/s) at the action boundaries after the arrival}.
    """
    g = 9.81
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, h0], 1.0)
    b.add_gravity([0.0, -g])
    b.add_wall([0.0, 0.0], [0.0, 1.0], restitution=kr)
    model = b.finalize()
    actions = int(round(t_end / 0.05))
    r = ref.solve(_check_scene(model, [0.0, h0], [0.0, 0.0], np.zeros((actions, 1, 2))),
                  rest_speed=rest_speed)
    u0 = math.sqrt(2.0 * g * h0)
    expected, times = 0, [math.sqrt(2.0 * h0 / g)]
    while u0 * kr ** expected > rest_speed:
        expected += 1
        times.append(times[-1] + 2.0 * u0 * kr ** expected / g)
    bounces = r.events_of("bounce")
    rests = r.events_of("rest")
    located = [e.t for e in bounces + rests[:1]]
    time_error = (max(abs(a - b) for a, b in zip(located, times, strict=False))
                  if located else math.inf)
    t = 0.05 * np.arange(actions + 1)
    apex_error = 0.0
    for n, e in enumerate(bounces):
        exact = kr ** (2 * (n + 1)) * h0
        apex = [e.normal_velocity_after ** 2 / (2.0 * g)]  # y = 0, v_x = 0 at the bounce
        t_next = bounces[n + 1].t if n + 1 < len(bounces) else (rests[0].t if rests else t_end)
        flight = (t > e.t) & (t < t_next)
        apex += list(r.x[flight, 0, 1] + (r.v[flight, 0] ** 2).sum(axis=1) / (2.0 * g))
        apex_error = max(apex_error, float(np.abs(np.array(apex) / exact - 1.0).max()))
    after = t > rests[0].t if rests else np.zeros(actions + 1, dtype=bool)
    rest_offset = (float(max(np.abs(r.x[after, 0, 1]).max(), np.abs(r.v[after]).max()))
                   if after.any() else math.inf)
    return {"bounces": len(bounces), "expected_bounces": expected, "rests": len(rests),
            "lifts": r.liftoffs, "apex_error": apex_error, "time_error": time_error,
            "rest_offset": rest_offset}


def bounce_check(kr: float = 0.8, h0: float = 1.0) -> float:
    """max relative error of the reference's apex heights after every bounce of a ball dropped
    from ``h0`` against k_r^(2n) h0 (``drop_check``)."""
    return drop_check(kr, h0)["apex_error"]


def sliding_check(drag: float = 0.0, t_end: float = 1.0) -> dict:
    """A block of three 0.1 kg particles joined by damped springs at their rest length
    (ks = 100 N/m, kd = 0.5 N s/m, 0.2 m), lying at rest on a floor under gravity and viscous
    drag ``drag`` (N s/m), each pushed by F = (0.3, 0.5) N (the vertical part below m g =
    0.981 N, so every particle stays pressed). The push per unit mass is uniform, so the springs
    stay at rest length and every particle slides by s(t) along x:
    m s'' = F_x - k s', s = F_x t^2 / (2 m) for k = 0, else (F_x / k) (t - (m / k)(1 - e^(-k t/m))).

    Returns {"position_error": max |x - x0 - (s, 0)| (m) over the action boundaries,
    "height": max |y| (m; exactly 0 in the model), "in_contact": every particle in contact with
    the floor at every action boundary from t = 0, "events": events after t = 0}.
    """
    m, fx, fy = 0.1, 0.3, 0.5
    b = ModelBuilder(dim=2)
    for i in range(3):
        b.add_particle([0.2 * i, 0.0], m)
    for i in range(2):
        b.add_spring(i, i + 1, stiffness=100.0, damping=0.5, rest_length=0.2)
    b.add_gravity([0.0, -9.81])
    if drag > 0.0:
        b.add_drag(drag)
    b.add_wall([0.0, 0.0], [0.0, 1.0], restitution=0.8)
    model = b.finalize()
    actions = int(round(t_end / 0.05))
    controls = np.tile([fx, fy], (actions, 3, 1))
    x0 = model.initial_position.copy()
    r = ref.solve(_check_scene(model, x0, np.zeros((3, 2)), controls))
    t = 0.05 * np.arange(actions + 1)
    if drag > 0.0:
        s = fx / drag * (t - m / drag * (1.0 - np.exp(-drag * t / m)))
    else:
        s = fx * t ** 2 / (2.0 * m)
    exact = x0[None, :, :] + np.stack([s, np.zeros_like(s)], axis=1)[:, None, :]
    floor = frozenset((i, 0) for i in range(3))
    return {"position_error": float(np.abs(r.x - exact).max()),
            "height": float(np.abs(r.x[:, :, 1]).max()),
            "in_contact": all(c == floor for c in r.contacts),
            "events": sum(e.t > 0.0 for e in r.events)}


def incline_check(theta_deg: float = 30.0, speed_up: float = 1.0, t_end: float = 0.6) -> dict:
    """A 0.1 kg particle on a frictionless plane inclined at ``theta_deg`` under gravity, started
    at s0 = 1 m along it moving up the slope at ``speed_up`` (m/s): it slows, turns and slides
    down, in contact throughout, s(t) = s0 + u t - g sin(theta) t^2 / 2 along
    (cos theta, sin theta) (the normal acceleration -g cos(theta) always presses it on).

    Returns {"position_error" (m), "velocity_error" (m/s): max over the action boundaries,
    "depth": max |d| (m) off the plane, "in_contact": in contact at every boundary,
    "events": events after t = 0}.
    """
    g, th = 9.81, math.radians(theta_deg)
    along = np.array([math.cos(th), math.sin(th)])
    normal = np.array([-math.sin(th), math.cos(th)])
    b = ModelBuilder(dim=2)
    b.add_particle(along, 0.1)
    b.add_gravity([0.0, -g])
    b.add_wall([0.0, 0.0], normal, restitution=0.5)
    model = b.finalize()
    actions = int(round(t_end / 0.05))
    r = ref.solve(_check_scene(model, along, speed_up * along, np.zeros((actions, 1, 2))))
    t = 0.05 * np.arange(actions + 1)
    s = 1.0 + speed_up * t - 0.5 * g * math.sin(th) * t ** 2
    u = speed_up - g * math.sin(th) * t
    return {"position_error": float(np.abs(r.x[:, 0] - s[:, None] * along).max()),
            "velocity_error": float(np.abs(r.v[:, 0] - u[:, None] * along).max()),
            "depth": float(np.abs(r.x[:, 0] @ model.wall_normal[0]).max()),
            "in_contact": all(c == frozenset({(0, 0)}) for c in r.contacts),
            "events": sum(e.t > 0.0 for e in r.events)}


def liftoff_check(amplitude: float = 2.0, frequency: float = 0.5, t_end: float = 1.0) -> dict:
    """A 0.1 kg particle at rest on a floor under gravity and an upward wind
    f_y = A sin(omega t) (A = ``amplitude`` N, omega = 2 pi ``frequency``). It stays in contact
    until the unconstrained normal acceleration A sin(omega t) / m - g turns positive, at
    t_L = asin(m g / A) / omega, then flies: with y(t_L) = y'(t_L) = 0,
    y = -(A / (m omega^2)) (sin omega t - sin omega t_L) + (A / (m omega)) cos(omega t_L)
    (t - t_L) - g (t - t_L)^2 / 2 (positive to t_end for the defaults).

    Returns {"lift_time_error": |t_lift - t_L| (s), "lifts", "position_error": max |y - y(t)|
    (m) over the action boundaries after t_L, "resting_height": max |y| before t_L (m)}.
    """
    m, g = 0.1, 9.81
    omega = 2.0 * math.pi * frequency
    b = ModelBuilder(dim=2)
    b.add_particle([0.0, 0.0], m)
    b.add_gravity([0.0, -g])
    b.add_wind([0.0, 0.0], [0.0, amplitude], frequency)
    b.add_wall([0.0, 0.0], [0.0, 1.0], restitution=0.8)
    model = b.finalize()
    actions = int(round(t_end / 0.05))
    r = ref.solve(_check_scene(model, [0.0, 0.0], [0.0, 0.0], np.zeros((actions, 1, 2))))
    t_lift = math.asin(m * g / amplitude) / omega
    lifts = r.events_of("lift")
    t = 0.05 * np.arange(actions + 1)
    tau = t - t_lift
    y = (-(amplitude / (m * omega ** 2)) * (np.sin(omega * t) - math.sin(omega * t_lift))
         + amplitude / (m * omega) * math.cos(omega * t_lift) * tau - 0.5 * g * tau ** 2)
    after = t > t_lift
    return {"lift_time_error": abs(lifts[0].t - t_lift) if lifts else math.inf,
            "lifts": len(lifts),
            "position_error": float(np.abs(r.x[after, 0, 1] - y[after]).max()),
            "resting_height": float(np.abs(r.x[~after, 0, 1]).max())}


def contact_checks() -> list[tuple[str, str]]:
    """The contact checks above as (what, result) rows of the report."""
    drop = drop_check()
    rows = [("ball dropped from 1 m on a floor, k_r = 0.8, vs closed form",
             f"{drop['bounces']} bounces (closed form {drop['expected_bounces']}), then at rest "
             f"(|y|, |v| <= {drop['rest_offset']:.1e}); max relative apex error "
             f"{drop['apex_error']:.1e}, impact times within {drop['time_error']:.1e} s")]
    for drag in (0.0, 0.05):
        r = sliding_check(drag)
        rows.append((f"3-particle block pushed along a floor, drag {drag:g} N s/m",
                     f"max position error {r['position_error']:.1e} m, max |y| "
                     f"{r['height']:.1e} m, in contact throughout: {r['in_contact']}"))
    r = incline_check()
    rows.append(("particle sliding on a frictionless 30 degree incline",
                 f"max position error {r['position_error']:.1e} m, max depth "
                 f"{r['depth']:.1e} m"))
    r = liftoff_check()
    rows.append(("particle lifted off a floor by a growing wind A sin(omega t)",
                 f"lift-off time error {r['lift_time_error']:.1e} s (the 1e-9 m/s^2 "
                 f"lift-off threshold), max position error {r['position_error']:.1e} m"))
    return rows


# --- plots and report --------------------------------------------------------------------------

def plot_scene(scene: Scene, runs: list[Run], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    ok = [r for r in runs if r.ok]
    top = 10.0 ** math.ceil(math.log10(max([r.position_error for r in ok] + [1e-2]) * 10.0))
    bottom = 10.0 ** math.floor(math.log10(max(min([r.position_error for r in ok] + [1.0]),
                                               1e-16)))
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2), sharey=True)
    panels = ((axes[0], "evals", "force evaluations"),
              (axes[1], "seconds_per_sim_second", "wall time per simulated second (s)"))
    for ax, key, label in panels:
        for name in INTEGRATORS:
            mine = [r for r in runs if r.integrator == name]
            good = [r for r in mine if r.ok]
            bad = [r for r in mine if not r.ok]
            if good:
                ax.loglog([getattr(r, key) for r in good], [r.position_error for r in good],
                          marker=MARKERS[name], color=COLORS[name], label=name, ms=4, lw=1.2)
            if bad:
                ax.scatter([getattr(r, key) for r in bad], [top] * len(bad), marker="x",
                           color=COLORS[name], s=30)
        ax.axhline(top, color="0.6", lw=0.6, ls=":")
        ax.scatter([], [], marker="x", color="0.4", s=30,
                   label="failed (NaN / escape), drawn on the top line")
        for target in TARGETS:
            ax.axhline(target, color="0.85", lw=0.6, zorder=0)
        ax.set_xlabel(label)
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.grid(True, which="major", color="0.92")
        ax.set_ylim(bottom, top * 3.0)
    front = pareto_front(runs)
    if front:
        axes[1].step([r.seconds_per_sim_second for r in front],
                     [r.position_error for r in front], where="post", color="k", ls="--", lw=0.9,
                     label="Pareto front")
    axes[0].set_ylabel("final-time max position error (m)")
    handles, labels = axes[1].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=5, frameon=False)
    fig.suptitle(f"{scene.name}: {scene.title}", fontsize=10)
    fig.tight_layout(rect=(0.0, 0.08, 1.0, 1.0))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _fmt(x: float, unit: str = "") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.2g}{unit}" if abs(x) < 1e-2 or abs(x) >= 1e3 else f"{x:.3g}{unit}"


def _matrix(runs: list[Run], scene: Scene, integrators, value) -> list[str]:
    rows = ["| substeps | h (s) | " + " | ".join(integrators) + " |",
            "|---:|---:|" + "---:|" * len(integrators)]
    by = {(r.integrator, r.substeps): r for r in runs}
    for n in scene.substeps:
        cells = []
        for name in integrators:
            r = by.get((name, n))
            cells.append("" if r is None else (value(r) if r.ok else f"**{r.status}**"))
        rows.append(f"| {n} | {scene.ctrl_dt / n:.3g} | " + " | ".join(cells) + " |")
    return rows


def machine_line() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import numba

    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy "
            f"{np.__version__}, numba {numba.__version__}; "
            f"{datetime.date.today().isoformat()}")


# The envs' default: the cheapest run on env_default reaching RECOMMEND_TARGET, among the
# integrators that substeps="auto" keeps stable on any stiffness (an env user may raise
# spring_stiffness): euler and midpoint rest on drag alone and are left out.
RECOMMEND_TARGET = 1e-3  # m, over 1 s: 1/50 of the envs' 5 cm reset noise, 1/100 of the
#                          0.1 m success radius of ChainReach
RECOMMEND_FROM = ("semi_implicit_euler", "verlet", "rk4", "implicit_euler")


# wall times within this factor of the fastest count as equal (repeated runs on the shared
# machine vary by ~5 %); the tie goes to the smaller error
TIME_TIE = 1.10


def recommend(runs: list[Run]) -> Run | None:
    """The fastest candidate run meeting RECOMMEND_TARGET; near-ties (TIME_TIE) go to the one
    with the smaller error."""
    fastest = cheapest([r for r in runs if r.integrator in RECOMMEND_FROM], RECOMMEND_TARGET)
    if fastest is None:
        return None
    ties = [r for r in runs if r.ok and r.integrator in RECOMMEND_FROM
            and r.position_error <= RECOMMEND_TARGET
            and r.seconds_per_sim_second <= TIME_TIE * fastest.seconds_per_sim_second]
    return min(ties, key=lambda r: r.position_error)


def recommendation(scenes, runs_by_scene) -> list[str]:
    """The envs' default integrator and substeps, chosen on ``env_default`` (the envs' chain
    with its walls), with what it gives on ``env_free`` (the same without walls)."""
    if "env_default" not in runs_by_scene:
        return []
    runs = runs_by_scene["env_default"]
    best = recommend(runs)
    lines = ["## Recommended default for the chain envs", ""]
    if best is None:
        return lines + [f"No run of {RECOMMEND_FROM} reached {RECOMMEND_TARGET:g} m on "
                        "`env_default`.", ""]
    lines += [
        "Rule: on `env_default` (the envs' default chain with random actions and its walls), "
        f"the fastest run (runs within {TIME_TIE - 1:.0%} of the fastest wall time count as "
        "tied, the tie going to the smaller error: repeated timings on the shared machine vary "
        f"by ~5 %) with a final-time position error <= {RECOMMEND_TARGET:g} m after 1 s (a "
        "fiftieth of the envs' 5 cm reset noise, a hundredth of ChainReach's 0.1 m success "
        "radius), among the integrators that `substeps=\"auto\"` keeps stable at any stiffness "
        f"({', '.join(RECOMMEND_FROM)}; euler and midpoint need drag to be stable at all). "
        "The rule includes the walls: their impacts are located in time, so the integrator "
        "and the substeps decide their error as they decide the free flight's.", "",
        f"**Recommended: `integrator=\"{best.integrator}\"`, `substeps={best.substeps}`** "
        f"(h = {best.h:.3g} s): position error {_fmt(best.position_error)} m, energy error "
        f"{_fmt(best.energy_error)}, {best.evals} force evaluations, "
        f"{_fmt(best.seconds_per_sim_second * 1e3)} ms per simulated second.", "",
        "Each candidate at its cheapest run meeting the target on `env_default` (with its 4 "
        "wall impacts), and the same integrator and substeps on `env_free`:", "",
        "| integrator | substeps | `env_default` error (m) | energy error | ms per simulated s "
        "| `env_free` error (m) |", "|---|---:|---:|---:|---:|---:|"]
    free = {(r.integrator, r.substeps): r for r in runs_by_scene.get("env_free", [])}
    for name in RECOMMEND_FROM:
        r = cheapest([r for r in runs if r.integrator == name], RECOMMEND_TARGET)
        if r is None:
            lines.append(f"| {name} | none on the grid | | | | |")
            continue
        f = free.get((name, r.substeps))
        ferr = "-" if f is None else (_fmt(f.position_error) if f.ok else f.status)
        lines.append(f"| {name} | {r.substeps} | {_fmt(r.position_error)} | "
                     f"{_fmt(r.energy_error)} | {_fmt(r.seconds_per_sim_second * 1e3)} | "
                     f"{ferr} |")
    # the envs' current default, for comparison
    from particle_gym.envs import EnvParams

    default = EnvParams()
    key = (default.integrator, default.substeps)
    now = {(r.integrator, r.substeps): r for r in runs}.get(key)
    now_free = free.get(key)
    if now is not None and now.ok:
        free_error = _fmt(now_free.position_error) if now_free and now_free.ok else "-"
        lines += ["", f"The envs' default is `integrator=\"{key[0]}\"`, `substeps={key[1]}`: "
                  f"`env_default` error {_fmt(now.position_error)} m, "
                  f"{_fmt(now.seconds_per_sim_second * 1e3)} ms per simulated second; "
                  f"`env_free` error {free_error} m."]
    lines.append("")
    return lines


def _lookup(runs_by_scene, scene, integrator, substeps):
    for r in runs_by_scene.get(scene, []):
        if r.integrator == integrator and r.substeps == substeps:
            return r
    return None


def notes(runs_by_scene) -> list[str]:
    """What the tables say about each method, with the figures quoted from them."""
    lines = ["## Reading the results", ""]
    r1 = _lookup(runs_by_scene, "env_free", "implicit_euler", 1)
    r8 = _lookup(runs_by_scene, "env_free", "rk4", 1)
    if r1 is not None and r1.ok:
        extra = (f" (rk4 at 1 substep: {_fmt(r8.position_error)} m)"
                 if r8 is not None and r8.ok else "")
        implicit = (f" On `env_free` at 1 substep of 50 ms its error is "
                    f"{_fmt(r1.position_error)} m{extra}.")
    else:
        implicit = ""
    lines += [
        "* **Walls keep the integrator's order.** An impact is located inside its substep: the "
        "crossing time on the cubic Hermite interpolant of the depth, polished on the depth "
        "of the system integrated to it with the same method, the response applied there "
        "and the rest of the substep integrated (`physics/collisions.py`). A particle that "
        "arrives slower than the rest speed (0.1 m/s) is held on the plane by removing the "
        "inward normal part of its acceleration inside every derivative evaluation, the "
        "reference's contact model. So `bounce`, `env_default` and `drag_floor` converge at "
        "each method's order (the fitted orders above). The energy error at an action "
        "boundary still jumps by an impact's loss (1 - k_r^2) m v_N^2 / 2 when a coarse run's "
        "impact falls on the other side of the boundary than the reference's; read it on the "
        "wall scenes as a failure indicator only.",
        "* **Velocity Verlet** evaluates velocity-dependent forces (spring damping, drag) at the "
        "Euler-predicted end velocity v + h a: order 2 with damping (the `damped_*` rows), where "
        "the half-step velocity v + h/2 a measured order 1. The price is a real-axis stability "
        "limit h c <= 1 (2 at the half step, 2 for semi-implicit Euler), which "
        "`substeps=\"auto\"` accounts for: on `damped_10` verlet needs about twice the "
        "substeps of semi-implicit Euler.",
        "* **Implicit Euler** is stable at every step but damps numerically: an undamped mode "
        "keeps 1/sqrt(1 + (h omega)^2) of its amplitude per substep, so slow swings lose "
        "energy at first order in h and stiff modes vanish within a substep. It is the only "
        "method that runs `swing_stiff` at a few substeps, but its error there is large; "
        "it pays where the stiff modes are not the point and a large step is."
        + implicit + " Its walls are inside the solve: a particle a wall holds keeps its "
        "velocity change in the plane (Baraff & Witkin's constraint filtering), so its "
        "neighbours feel the wall in the same step, and `substeps=\"auto\"` gives it 1 "
        "substep at any stiffness (`physics/substeps.py`).",
        "* **Explicit Euler and midpoint** have no stable step on an undamped spring: on the "
        "undamped scenes auto refuses them and they fail or drift at small counts. With drag "
        "(the env scenes) they are stable at small enough steps, and midpoint is then on the "
        "Pareto front (next table).",
        "* **`substeps=\"auto\"` buys stability, not accuracy**: compare its counts (the "
        "auto table) with the error tables.",
        "",
        "Points each integrator has on each scene's Pareto front (wall time against error):",
        "",
        "| scene | " + " | ".join(INTEGRATORS) + " |",
        "|---|" + "---:|" * len(INTEGRATORS),
    ]
    for scene, runs in runs_by_scene.items():
        front = pareto_front(runs)
        lines.append(f"| `{scene}` | " + " | ".join(
            str(sum(r.integrator == name for r in front)) for name in INTEGRATORS) + " |")
    lines.append("")
    return lines


def write_report(path: str, figdir: str, scenes, runs_by_scene, checks, floors, command,
                 integrators, elapsed) -> str:
    rel = os.path.relpath(figdir, os.path.dirname(path) or ".")
    lines = [
        "# Accuracy: speed against error of every integrator",
        "",
        f"Produced by `{command}` ({elapsed / 60:.1f} min on {machine_line()}). "
        "Wall times are from a shared 2-core machine: read them as ratios.",
        "",
        "What each integrator and substep count costs (force evaluations, wall time) and what it "
        "buys (position and energy error against a reference), on the scenes of "
        "`particle_gym/bench/scenes.py`, in the manner of SciML's DiffEqDevTools work-precision "
        "diagrams. Method: `particle_gym/bench/accuracy.py` (docstring). Every run goes through "
        "`ParticleSystem.step(ctrl_dt / substeps, substeps)` once per action (ctrl_dt = 0.05 s) "
        "with the action's control force, exactly as the envs step.",
        "",
        "## References and their checks",
        "",
        "`scipy.integrate.solve_ivp(method=\"DOP853\", rtol=atol=1e-12)` on dy/dt = [v, f/m], "
        "restarted at every action boundary and at every located contact event: impacts "
        "(V' = V_T - k_r V_N above the rest speed), slow arrivals into sliding contact and "
        "lift-offs (`particle_gym/bench/reference.py`).",
        "",
        "| check | result |",
        "|---|---|",
    ]
    for name, value in checks or [("closed-form checks", "skipped (--quick)")]:
        lines.append(f"| {name} | {value} |")
    lines += ["", "| scene | what | duration | bounces / contact entries / lift-offs | "
              "reference 1e-12 vs 1e-13 (m) |",
              "|---|---|---:|---:|---:|"]
    for s in scenes:
        lines.append(f"| `{s.name}` | {s.title} | {s.duration:g} s | {floors[s.name][1]} | "
                     f"{floors[s.name][0]:.1e} |")
    lines += ["", "The integrators follow the same contact model: impacts located in time, "
              "slow arrivals held on the plane (`particle_gym/physics/collisions.py`).", ""]

    # orders
    lines += ["## Fitted convergence orders", "",
              "Slope of log(position error) against log(h), over the runs with an error between "
              "100x the reference's own (1e-12 vs 1e-13) difference and 1e-2 m; `-` where fewer "
              "than 3 runs qualify (n = runs used).", "",
              "| scene | " + " | ".join(integrators) + " |", "|---|" + "---:|" * len(integrators)]
    for s in scenes:
        cells = []
        for name in integrators:
            order, k = fitted_order([r for r in runs_by_scene[s.name] if r.integrator == name],
                                    floors[s.name][0])
            cells.append("-" if order is None else f"{order:.2f} (n={k})")
        lines.append(f"| `{s.name}` | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Nominal orders: " + ", ".join(
        f"{n} {INTEGRATORS[n].order}" for n in integrators) + ".")
    lines.append("")

    # cheapest
    lines += ["## Cheapest integrator for an error target", "",
              "The fastest run (wall time per simulated second) whose final-time position error "
              "is at most the target, over all integrators and substep counts of the grid.", "",
              "| scene | " + " | ".join(f"<= {t:g} m" for t in TARGETS) + " |",
              "|---|" + "---|" * len(TARGETS)]
    for s in scenes:
        cells = []
        for t in TARGETS:
            r = cheapest(runs_by_scene[s.name], t)
            cells.append("none on the grid" if r is None else
                         f"{r.integrator} x{r.substeps} ({_fmt(r.seconds_per_sim_second * 1e3)}"
                         f" ms/s, {r.evals} evals, err {_fmt(r.position_error)})")
        lines.append(f"| `{s.name}` | " + " | ".join(cells) + " |")
    lines.append("")

    # recommendation for the envs
    lines += recommendation(scenes, runs_by_scene)

    lines += notes(runs_by_scene)

    # auto substeps per scene
    lines += ["## `substeps=\"auto\"` on these scenes", "",
              "`particle_gym.physics.substeps.auto_substeps(model, integrator, ctrl_dt)`: the "
              "fewest substeps that keep the integrator stable (safety 0.5) by the Gershgorin "
              "bound on the stiffest frequency; the error it gives is read from the tables below.",
              "", "| scene | " + " | ".join(integrators) + " |",
              "|---|" + "---:|" * len(integrators)]
    for s in scenes:
        cells = []
        for name in integrators:
            try:
                cells.append(str(auto_substeps(s.model, name, s.ctrl_dt)))
            except ValueError:
                cells.append("refused")
        lines.append(f"| `{s.name}` | " + " | ".join(cells) + " |")
    lines.append("")

    # per scene
    for s in scenes:
        runs = runs_by_scene[s.name]
        lines += [f"## Scene `{s.name}`", "", s.title + ".", "",
                  f"![{s.name}]({rel}/{s.name}.png)", ""]
        front = pareto_front(runs)
        lines.append("Pareto front (wall time, error): " + ", ".join(
            f"{r.integrator} x{r.substeps} ({_fmt(r.seconds_per_sim_second * 1e3)} ms/s, "
            f"{_fmt(r.position_error)} m)" for r in front) + ".")
        lines += ["", "Final-time max position error (m):", ""]
        lines += _matrix(runs, s, integrators, lambda r: _fmt(r.position_error))
        lines += ["", "Max energy error |E - E_ref| / E_scale over the action boundaries "
                  f"(E_scale = {floors[s.name][2]:.3g} J, the largest kinetic energy of the "
                  "reference):", ""]
        lines += _matrix(runs, s, integrators, lambda r: _fmt(r.energy_error))
        lines += ["", "Wall time per simulated second (ms), min of the timed runs:", ""]
        lines += _matrix(runs, s, integrators, lambda r: _fmt(r.seconds_per_sim_second * 1e3))
        lines.append("")
    return "\n".join(lines) + "\n"


def run(scene_names=None, integrators=None, quick=False, repeats=5, out="docs",
        command="python -m particle_gym.bench accuracy", log=print) -> dict:
    """Measure, write ``out``/accuracy.md, ``out``/accuracy/*.png and results.csv.

    Returns {"runs": {scene: [Run]}, "report": path}.
    """
    started = time.perf_counter()
    integrators = list(integrators or INTEGRATORS)
    scenes = all_scenes(quick)
    if scene_names:
        unknown = set(scene_names) - {s.name for s in scenes}
        if unknown:
            raise ValueError(f"unknown scene(s) {sorted(unknown)}; valid: "
                             f"{[s.name for s in scenes]}")
        scenes = [s for s in scenes if s.name in scene_names]
    figdir = os.path.join(out, "accuracy")
    os.makedirs(figdir, exist_ok=True)

    checks = []
    if not quick:
        for zeta in (0.1, 1.0, 10.0):
            err = oscillator_check(zeta)
            checks.append((f"DOP853 vs closed form, damped two-particle spring, zeta = {zeta:g}",
                           f"max error {err:.1e} of the initial stretch"))
            log(f"reference check: oscillator zeta={zeta}: {err:.2e}")
        checks += contact_checks()
        for name, value in checks[3:]:
            log(f"reference check: {name}: {value}")

    runs_by_scene, floors = {}, {}
    for s in scenes:
        t0 = time.perf_counter()
        reference = ref.solve(s, 1e-12)
        finer = ref.solve(s, 1e-13)
        floor = float(np.abs(reference.x[-1] - finer.x[-1]).max())
        events = f"{reference.impacts} / {reference.resting_arrivals} / {reference.liftoffs}"
        floors[s.name] = (floor, events, max(s.kinetic(v) for v in reference.v))
        energy_scale = max(s.kinetic(v) for v in reference.v)
        log(f"{s.name}: reference in {time.perf_counter() - t0:.1f} s, {events} bounces / "
            f"contact entries / lift-offs, 1e-12 vs 1e-13 differ by {floor:.1e} m, energy scale "
            f"{energy_scale:.3g} J")
        runs = []
        for name in integrators:
            system = ParticleSystem(s.model, 1, name)
            for n in s.substeps:
                r = measure(s, name, n, reference, energy_scale, repeats, system)
                runs.append(r)
                log(f"  {name:20s} x{n:<5d} err {r.position_error:9.2e} m  energy "
                    f"{r.energy_error:9.2e}  {r.seconds_per_sim_second * 1e3:9.3f} ms/s  "
                    f"{r.status}")
        runs_by_scene[s.name] = runs
        plot_scene(s, runs, os.path.join(figdir, f"{s.name}.png"))

    with open(os.path.join(figdir, "results.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(asdict(next(iter(runs_by_scene.values()))[0])))
        writer.writeheader()
        for runs in runs_by_scene.values():
            for r in runs:
                writer.writerow(asdict(r))
    elapsed = time.perf_counter() - started
    report = write_report(os.path.join(out, "accuracy.md"), figdir, scenes, runs_by_scene,
                          checks, floors, command, integrators, elapsed)
    path = os.path.join(out, "accuracy.md")
    with open(path, "w") as f:
        f.write(report)
    log(f"wrote {path} and {figdir}/ in {elapsed:.0f} s")
    return {"runs": runs_by_scene, "report": path}


__all__ = ["Run", "bounce", "cheapest", "fitted_order", "pareto_front", "run", "swing"]
