"""Reference solutions: ``scipy.integrate.solve_ivp(method="DOP853")`` with located contact events.

The reference follows the same continuous-time contact model as the integrators, solved to
rtol = atol = 1e-12 (by default) with every change of contact located in time.

**The contact model.** A wall w is the plane through P_w with unit normal N_w pointing into the
allowed half-space and restitution k_w in [0, 1]. For particle i, its depth is
d = (x_i - P_w) . N_w (m, >= 0 where it is allowed) and its normal velocity v_n = v_i . N_w.

* Free flight: x_i'' = f_i(x, v, t) / m_i, with f from the physics (springs, gravity, drag,
  wind, attractors and the action's control force; ``_accelerations``).
* Arrival at a wall (d = 0 with v_n < 0): a fast arrival, -v_n > ``rest_speed``, is an impact:
  the particle bounces, v_n <- -k_w v_n, its tangential velocity unchanged (the handout's
  V' = V_T - k_r V_N). A slow arrival, -v_n <= ``rest_speed``, ends the normal motion instead:
  v_n <- 0 and the particle is in *contact* with the wall from then on.
* Contact (i, w): the particle stays on the plane. The wall takes away the inward normal part of
  its acceleration (a_n = a_i . N_w; if a_n < 0, a_i <- a_i - a_n N_w: the normal force of
  Witkin's contact treatment) and of its velocity. There is no friction, so the tangential motion
  is free: the particle slides. The contact ends when the unconstrained a_n turns positive (the
  forces pull the particle off the plane); it is then free again, and its next arrival is again
  an impact or a slow arrival. A particle may be in contact with several walls at once (a corner)
  and any number of particles may be in contact (a chain lying on the floor); the other particles
  feel a contact only through the forces (the springs).

**How it is solved.** Between events the contact set C is fixed and the right-hand side
dy/dt = [v, a] (y = [x, v], (2 n d,)) is smooth: for each contact (i, w) the normal component of
a_i is removed (all of it: while (i, w) is in C the unconstrained a_n stays below the lift-off
threshold, so this is the model's "if a_n < 0") and the inward normal component of v_i in dx/dt.
The solve restarts at every action boundary (the control force is piecewise constant) and at two
kinds of terminal events:

(a) a free particle reaches a wall: the smallest depth over the (particle, wall) pairs not in C
    crosses -TOUCH downwards; the time is then polished to d = 0 by Newton on d (d' = v_n) after
    integrating again from the last accepted step (solve_ivp's event state comes from the dense
    output, good to ~1e-10 only);
(b) a contact's unconstrained a_n crosses LIFT_ACCEL (1e-9 m/s^2, above the round-off of a_n)
    upwards; the time is polished by Newton on a_n (its time derivative by a finite difference
    along the solution).

At each restart (t = 0, an action boundary, an event) the state is *resolved*, repeatedly until
nothing changes: every contact is put back exactly on its plane with no normal velocity; a contact
whose unconstrained a_n exceeds LIFT_ACCEL (under the new control, at an action boundary) ends;
every free pair within TOUCH of its plane heading in (v_n < 0, or v_n = 0 with a_n < 0) bounces
or enters contact as above, so simultaneous arrivals are all handled at once. At t = 0 a particle
on a plane (|d| <= TOUCH) with |v_n| <= rest_speed starts in contact (v_n <- 0), as does an
impact located at t = 0 that is slow. A particle with k_w = 0 comes out of an impact with
v_n = 0 on the plane and so enters contact too.

Refused, with :class:`ReferenceUnavailable`: more than MAX_EVENTS_PER_ACTION events in one action
(a cascade the model allows only near pathological parameters), and a particle in contact with
two walls whose normals are not orthogonal (the contact force would need a small LCP; the removal
of each normal component in turn is exact only for orthogonal normals, which covers boxes).

Every call into the physics goes through ``_accelerations``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp

from particle_gym.bench.scenes import Scene
from particle_gym.physics.collisions import REST_SPEED as COLLISIONS_REST_SPEED
from particle_gym.physics.jit import bind
from particle_gym.physics.lanes import State, batch_accelerations

# m/s: an arrival at most this fast ends in contact instead of a bounce, by default (a model's
# walls carry their own, which ``solve`` follows unless given another)
REST_SPEED = COLLISIONS_REST_SPEED
# m: a particle this close to a plane is on it (simultaneous arrivals, a start on a plane); also
# the shift of the arrival event, so that a particle just put on a plane does not fire it again
TOUCH = 1e-12
# m/s^2: a contact ends when the unconstrained normal acceleration exceeds this (above the
# ~1e-13 m/s^2 round-off of a_n, so a contact with a_n = 0, e.g. a side wall, does not flicker)
LIFT_ACCEL = 1e-9
# events (bounces, arrivals, lift-offs) allowed in one action before the solve gives up
MAX_EVENTS_PER_ACTION = 500
# |N_a . N_b| below this: two walls a particle touches at once count as orthogonal
ORTHOGONAL = 1e-9


class ReferenceUnavailable(RuntimeError):
    """The contact model cannot be followed here (an event cascade, a non-orthogonal corner)."""


@dataclass(frozen=True)
class ContactEvent:
    """One located change of contact.

    Attributes:
        t: s.
        kind: "bounce" (an impact faster than rest_speed), "rest" (a slow arrival, or a start on
            a plane at t = 0: the particle enters contact) or "lift" (a contact ends).
        particle, wall: indices into the model.
        normal_velocity_before, normal_velocity_after: v_n = v . N_wall (m/s) just before and
            after the event (< 0 heading into the wall).
    """

    t: float
    kind: str
    particle: int
    wall: int
    normal_velocity_before: float
    normal_velocity_after: float


@dataclass
class Reference:
    """The reference trajectory at the action boundaries.

    Attributes:
        x, v: (num_actions + 1, n, d) positions (m) and velocities (m/s) at t = k ctrl_dt; row 0
            is the scene's initial state as given.
        rtol: the solver tolerance (rtol = atol).
        rest_speed: m/s, the arrival speed at or below which a particle enters contact.
        events: every located event in time order (see :class:`ContactEvent`).
        contacts: num_actions + 1 frozensets of (particle, wall) pairs: entry k < num_actions is
            the contact set in force from t = k ctrl_dt on (after the events located there, under
            action k's control); the last entry is the set at the end.
    """

    x: np.ndarray
    v: np.ndarray
    rtol: float
    rest_speed: float = REST_SPEED
    events: list = field(default_factory=list)
    contacts: list = field(default_factory=list)

    def events_of(self, kind: str) -> list:
        return [e for e in self.events if e.kind == kind]

    @property
    def impacts(self) -> int:
        """Bounces (impacts faster than rest_speed)."""
        return len(self.events_of("bounce"))

    @property
    def resting_arrivals(self) -> int:
        """Entries into contact (slow arrivals and starts on a plane)."""
        return len(self.events_of("rest"))

    @property
    def liftoffs(self) -> int:
        return len(self.events_of("lift"))


class _Evaluator:
    """The compiled derivative evaluation of one model, bound once (numba's type dispatch on a
    model's bundles costs far more than a small system's forces), with its own buffers."""

    def __init__(self, model):
        n, d = model.num_particles, model.dim
        self.state = State(np.zeros((1, n, d)), np.zeros((1, n, d)), np.zeros(1),
                           np.zeros((1, n, d)))
        self.f, self.a = np.zeros((1, n, d)), np.zeros((1, n, d))
        self.args = (model, self.state, self.f, self.a, d)
        self.call = bind(batch_accelerations, self.args, literal_args=(4,))


_EVALUATORS: dict[int, tuple] = {}


def _accelerations(model, x: np.ndarray, v: np.ndarray, t: float, ctrl: np.ndarray) -> np.ndarray:
    """The physics: unconstrained accelerations a = f(x, v, t) / m (n, d) m/s^2 of one system
    at positions x (n, d) m, velocities v (n, d) m/s, time t s, control force ctrl (n, d) N.
    The only call into ``particle_gym.physics`` from the reference."""
    entry = _EVALUATORS.get(id(model))
    if entry is None or entry[0] is not model:
        entry = _EVALUATORS[id(model)] = (model, _Evaluator(model))
    ev = entry[1]
    ev.state.x[0] = x
    ev.state.v[0] = v
    ev.state.t[0] = t
    ev.state.control[0] = ctrl
    ev.call(*ev.args)
    return ev.a[0].copy()


class _Segment:
    """The ODE between two events: the control ``ctrl`` (n, d) N and the contact set fixed."""

    def __init__(self, model, ctrl: np.ndarray, contacts: set):
        self.model = model
        self.ctrl = ctrl
        self.n, self.d = model.initial_position.shape
        self.normal = model.wall_normal
        self.offset = (model.wall_point * model.wall_normal).sum(axis=1)  # P_w . N_w
        pairs = sorted(contacts)
        self.pairs = pairs
        self.ci = np.array([i for i, _ in pairs], dtype=np.int64)
        self.cn = (self.normal[[w for _, w in pairs]] if pairs
                   else np.zeros((0, self.d)))
        self.free = np.ones((self.n, model.num_walls), dtype=bool)
        for i, w in pairs:
            self.free[i, w] = False
        self.impact_event = self._impact_event() if self.free.any() else None
        self.lift_event = self._lift_event() if pairs else None

    def split(self, y: np.ndarray):
        half = self.n * self.d
        return y[:half].reshape(self.n, self.d), y[half:].reshape(self.n, self.d)

    def rhs(self, t: float, y: np.ndarray) -> np.ndarray:
        x, v = self.split(y)
        a = _accelerations(self.model, x, v, t, self.ctrl)
        dx = v
        if self.pairs:
            # the wall's normal force: a_i <- a_i - (a_i . N) N; and no inward velocity in dx/dt
            an = (a[self.ci] * self.cn).sum(axis=1)
            np.subtract.at(a, self.ci, an[:, None] * self.cn)
            vn = np.minimum((v[self.ci] * self.cn).sum(axis=1), 0.0)
            dx = v.copy()
            np.subtract.at(dx, self.ci, vn[:, None] * self.cn)
        return np.concatenate([dx.ravel(), a.ravel()])

    def depth(self, x: np.ndarray) -> np.ndarray:
        """(n, num_walls) m: d = x_i . N_w - P_w . N_w."""
        return x @ self.normal.T - self.offset[None, :]

    def contact_normal_accelerations(self, t: float, y: np.ndarray) -> np.ndarray:
        """(len(pairs),) m/s^2: the unconstrained a_n of every contact."""
        x, v = self.split(y)
        a = _accelerations(self.model, x, v, t, self.ctrl)
        return (a[self.ci] * self.cn).sum(axis=1)

    def _impact_event(self):
        def event(t, y):
            x, _ = self.split(y)
            return float(self.depth(x)[self.free].min()) + TOUCH

        event.terminal = True
        event.direction = -1.0
        return event

    def _lift_event(self):
        def event(t, y):
            return float(self.contact_normal_accelerations(t, y).max()) - LIFT_ACCEL

        event.terminal = True
        event.direction = 1.0
        return event


def _advance(rhs, t0: float, t1: float, y0: np.ndarray, rtol: float) -> np.ndarray:
    """y(t1) from y(t0) by DOP853 (t1 < t0 allowed)."""
    if t1 == t0:
        return y0.copy()
    sol = solve_ivp(rhs, (t0, t1), y0, method="DOP853", rtol=rtol, atol=rtol)
    if sol.status != 0:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    return sol.y[:, -1].copy()


def _polish_impact(seg: _Segment, t: float, y: np.ndarray, t_lo: float, t_hi: float,
                   rtol: float):
    """Newton on the depth of the deepest free pair, t <- t - d / v_n, within [t_lo, t_hi]."""
    for _ in range(5):
        x, v = seg.split(y)
        depth = np.where(seg.free, seg.depth(x), np.inf)
        i, w = np.unravel_index(np.argmin(depth), depth.shape)
        vn = float(v[i] @ seg.normal[w])
        if abs(depth[i, w]) < 1e-15 or vn >= 0.0:
            break
        t_new = min(max(t - depth[i, w] / vn, t_lo), t_hi)
        y = _advance(seg.rhs, t, t_new, y, rtol)
        t = float(t_new)
    return t, y


def _polish_lift(seg: _Segment, t: float, y: np.ndarray, t_lo: float, t_hi: float,
                 rtol: float):
    """Newton on phi = a_n - LIFT_ACCEL of the contact about to end; phi' by a forward
    difference along the constrained solution, dt = 1e-7 s. Returns (t, y, contact index)."""
    k = 0
    for _ in range(5):
        an = seg.contact_normal_accelerations(t, y)
        k = int(np.argmax(an))
        phi = an[k] - LIFT_ACCEL
        step = 1e-7
        ahead = seg.contact_normal_accelerations(t + step, y + step * seg.rhs(t, y))[k]
        slope = (ahead - an[k]) / step
        if not slope > 0.0:
            break
        t_new = min(max(t - phi / slope, t_lo), t_hi)
        if abs(t_new - t) < 1e-15 * max(1.0, abs(t)):
            break
        y = _advance(seg.rhs, t, t_new, y, rtol)
        t = float(t_new)
    return t, y, seg.pairs[k]


def _resolve(model, x, v, t, ctrl, contacts: set, rest_speed: float, initial: bool,
             lifted: set, events: list) -> None:
    """Apply the model's instantaneous rules at time t, in place on x, v (n, d) and
    ``contacts``, until nothing changes; ``lifted``: pairs whose contact just ended at a located
    lift-off (they may not re-enter now); new events are appended to ``events``."""
    normal, restitution = model.wall_normal, model.wall_restitution
    offset = (model.wall_point * model.wall_normal).sum(axis=1)
    for i, w in lifted:
        if (i, w) in contacts:
            contacts.discard((i, w))
            vn = float(v[i] @ normal[w])
            events.append(ContactEvent(t, "lift", i, w, vn, vn))
    lifted = set(lifted)
    for _ in range(4 * (x.shape[0] * model.num_walls + 1)):
        # contacts exactly on their planes, without normal velocity
        for i, w in contacts:
            x[i] -= (float(x[i] @ normal[w]) - offset[w]) * normal[w]
            v[i] -= float(v[i] @ normal[w]) * normal[w]
        a = _accelerations(model, x, v, t, ctrl)
        changed = False
        for i, w in sorted(contacts):
            an = float(a[i] @ normal[w])
            if an > LIFT_ACCEL:
                contacts.discard((i, w))
                lifted.add((i, w))
                events.append(ContactEvent(t, "lift", i, w, 0.0, 0.0))
                changed = True
        depth = x @ normal.T - offset[None, :]
        for i, w in np.argwhere(depth <= TOUCH):
            i, w = int(i), int(w)
            if (i, w) in contacts or (i, w) in lifted:
                continue
            vn = float(v[i] @ normal[w])
            an = float(a[i] @ normal[w])
            at_rest_on_start = initial and abs(vn) <= rest_speed
            if not (vn < 0.0 or (vn == 0.0 and an < 0.0) or at_rest_on_start):
                continue
            x[i] -= depth[i, w] * normal[w]  # exactly on the plane
            if -vn > rest_speed:
                v[i] -= (1.0 + restitution[w]) * vn * normal[w]  # v_n <- -k_w v_n
                events.append(ContactEvent(t, "bounce", i, w, vn, -float(restitution[w]) * vn))
                if restitution[w] > 0.0:
                    changed = True
                    continue
            else:
                v[i] -= vn * normal[w]  # v_n <- 0
                events.append(ContactEvent(t, "rest", i, w, vn, 0.0))
            for j, u in contacts:
                if j == i and abs(float(normal[u] @ normal[w])) > ORTHOGONAL:
                    raise ReferenceUnavailable(
                        f"particle {i} in contact with walls {u} and {w} at t = {t:.6f} s, "
                        f"whose normals are not orthogonal (N_{u} . N_{w} = "
                        f"{float(normal[u] @ normal[w]):.3g})")
            contacts.add((i, w))
            changed = True
        if not changed:
            return
    raise ReferenceUnavailable(f"the contact rules did not settle at t = {t:.6f} s")


def _check(scene: Scene, rtol: float, rest_speed: float) -> None:
    if not (isinstance(rtol, (int, float)) and 0.0 < rtol < 1.0):
        raise ValueError(f"rtol must be a number in (0, 1), got {rtol!r}")
    if not (isinstance(rest_speed, (int, float)) and math.isfinite(rest_speed)
            and rest_speed >= 0.0):
        raise ValueError(f"rest_speed must be a finite number >= 0 (m/s), got {rest_speed!r}")
    model = scene.model
    if model.num_walls:
        depth = (scene.x0 @ model.wall_normal.T
                 - (model.wall_point * model.wall_normal).sum(axis=1)[None, :])
        i, w = np.unravel_index(np.argmin(depth), depth.shape)
        if depth[i, w] < -TOUCH:
            raise ValueError(
                f"scene.x0 must lie in the allowed half-space of every wall (depth >= "
                f"-{TOUCH:g} m), got particle {i} at depth {depth[i, w]:.3g} m behind wall {w}")


def solve(scene: Scene, rtol: float = 1e-12, rest_speed: float | None = None) -> Reference:
    """The reference trajectory of ``scene`` at rtol = atol = ``rtol``, following the contact
    model of the module docstring with the rest speed ``rest_speed`` (m/s; by default that of
    the scene's walls, the one the integrators follow)."""
    if rest_speed is None:
        rest_speed = scene.model.walls.rest_speed
    _check(scene, rtol, rest_speed)
    model = scene.model
    x = np.array(scene.x0, dtype=np.float64)
    v = np.array(scene.v0, dtype=np.float64)
    xs, vs = [x.copy()], [v.copy()]
    contacts: set = set()
    events: list = []
    log: list = []
    t = 0.0
    for k in range(scene.num_actions):
        ctrl = np.ascontiguousarray(scene.controls[k], dtype=np.float64)
        t_end = (k + 1) * scene.ctrl_dt
        lifted: set = set()
        count = len(events)
        first = True
        while True:
            if model.num_walls:
                _resolve(model, x, v, t, ctrl, contacts, rest_speed, t == 0.0, lifted, events)
            if first:
                log.append(frozenset(contacts))
                first = False
            if len(events) - count > MAX_EVENTS_PER_ACTION:
                raise ReferenceUnavailable(
                    f"scene {scene.name}: more than {MAX_EVENTS_PER_ACTION} contact events in "
                    f"action {k} (t = {t:.6f} s); the last: {events[-3:]}")
            lifted = set()
            y = np.concatenate([x.ravel(), v.ravel()])
            if t >= t_end:
                break
            seg = _Segment(model, ctrl, contacts)
            kinds = [(e, name) for e, name in ((seg.impact_event, "impact"),
                                               (seg.lift_event, "lift")) if e is not None]
            sol = solve_ivp(seg.rhs, (t, t_end), y, method="DOP853", rtol=rtol, atol=rtol,
                            events=[e for e, _ in kinds] or None)
            if sol.status < 0:
                raise RuntimeError(f"solve_ivp failed in scene {scene.name}: {sol.message}")
            if sol.status == 0:
                y = sol.y[:, -1]
                t = t_end
                x, v = (a.copy() for a in seg.split(y))
                break
            # the earliest event (solve_ivp stops at the first terminal one)
            t_event, fired = min((float(te[0]), name) for (_, name), te
                                 in zip(kinds, sol.t_events, strict=True) if len(te))
            t_prev, y_prev = float(sol.t[-2]), sol.y[:, -2]
            y = _advance(seg.rhs, t_prev, t_event, y_prev, rtol)
            if fired == "impact":
                t, y = _polish_impact(seg, t_event, y, t_prev, t_end, rtol)
            else:
                t, y, pair = _polish_lift(seg, t_event, y, t_prev, t_end, rtol)
                lifted = {pair}
            x, v = (a.copy() for a in seg.split(y))
        xs.append(x.copy())
        vs.append(v.copy())
    log.append(frozenset(contacts))
    return Reference(np.array(xs), np.array(vs), rtol, rest_speed, events, log)
