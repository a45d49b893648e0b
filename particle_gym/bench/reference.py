"""Reference solutions: ``scipy.integrate.solve_ivp(method="DOP853")`` on the scene's ODE.

The right-hand side is ``dy/dt = [v, f/m]`` with f from ``kernels.accelerations`` (the same force
code the integrators use, checked against an independent oracle in tests/test_physics_forces.py).
Controls are piecewise constant, so the solve restarts at every action boundary. Walls are
located as events: the integration stops where a particle reaches a wall, the handout's response
V' = V_T - k_r V_N is applied there, at the exact time and place, and the solve continues. The
integrators instead find a wall at the end of the substep in which it was crossed, so on scenes
with walls they converge to this reference at first order at best.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from particle_gym.bench.scenes import Scene
from particle_gym.physics import kernels

# an impact slower than this (m/s) means resting contact, which an event-located solve cannot
# follow (the bounces accumulate: Zeno); the scenes are built to avoid it
MIN_IMPACT_SPEED = 1e-3


class ReferenceUnavailable(RuntimeError):
    """The event-located solve met resting contact."""


@dataclass
class Reference:
    """States at every action boundary: x, v (num_actions + 1, n, d); impacts located."""

    x: np.ndarray
    v: np.ndarray
    impacts: int
    rtol: float


def _rhs(scene: Scene, ctrl: np.ndarray):
    n, d = scene.x0.shape
    half = n * d
    params = scene.model.kernel_arrays
    f = np.empty((n, d))
    a = np.empty((n, d))

    def rhs(t, y):
        x = y[:half].reshape(n, d)
        v = y[half:].reshape(n, d)
        kernels.accelerations(x, v, t, ctrl, params, f, a)
        return np.concatenate([y[half:], a.ravel()])

    return rhs


def _wall_event(scene: Scene):
    n, d = scene.x0.shape
    point, normal = scene.model.wall_point, scene.model.wall_normal
    offset = (point * normal).sum(axis=1)

    def event(t, y):
        # the deepest particle-wall distance, shifted by 1e-12 m so that a particle just
        # reflected on the plane (distance 0) does not fire the event again at the restart;
        # the impact time is then polished to distance 0 by Newton
        x = y[:n * d].reshape(n, d)
        return float((x @ normal.T - offset[None, :]).min()) + 1e-12

    event.terminal = True
    event.direction = -1.0
    return event


def _advance(rhs, t0, t1, y0, rtol):
    """y(t1) from y(t0) by DOP853 (t1 < t0 allowed)."""
    if t1 == t0:
        return y0.copy()
    sol = solve_ivp(rhs, (t0, t1), y0, method="DOP853", rtol=rtol, atol=rtol)
    if sol.status != 0:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    return sol.y[:, -1].copy()


def solve(scene: Scene, rtol: float = 1e-12) -> Reference:
    """The reference trajectory of ``scene`` at rtol = atol = ``rtol``."""
    n, d = scene.x0.shape
    half = n * d
    y = np.concatenate([scene.x0.ravel(), scene.v0.ravel()])
    xs, vs = [scene.x0.copy()], [scene.v0.copy()]
    model = scene.model
    event = _wall_event(scene) if scene.has_walls else None
    offset = (model.wall_point * model.wall_normal).sum(axis=1)
    impacts = 0
    t = 0.0
    for k in range(scene.num_actions):
        rhs = _rhs(scene, np.ascontiguousarray(scene.controls[k]))
        t_end = (k + 1) * scene.ctrl_dt
        while True:
            sol = solve_ivp(rhs, (t, t_end), y, method="DOP853", rtol=rtol, atol=rtol,
                            events=event)
            if sol.status < 0:
                raise RuntimeError(f"solve_ivp failed in scene {scene.name}: {sol.message}")
            if sol.status == 0:
                y = sol.y[:, -1]
                t = t_end
                break
            # a particle reached a wall. solve_ivp's event state comes from the dense output,
            # good to ~1e-10 only: integrate again from the last accepted step to the event
            # time, then polish the time by Newton on the depth (d' = N.V)
            t_prev, y_prev = float(sol.t[-2]), sol.y[:, -2]
            t = float(sol.t_events[0][0])
            y = _advance(rhs, t_prev, t, y_prev, rtol)
            for _ in range(3):
                x = y[:half].reshape(n, d)
                v = y[half:].reshape(n, d)
                depth = x @ model.wall_normal.T - offset[None, :]
                i, w = np.unravel_index(np.argmin(depth), depth.shape)
                vn = float(v[i] @ model.wall_normal[w])
                if abs(depth[i, w]) < 1e-14 or vn >= 0.0:
                    break
                t_new = t - depth[i, w] / vn
                y = _advance(rhs, t, t_new, y, rtol)
                t = t_new
            x = y[:half].reshape(n, d)
            v = y[half:].reshape(n, d)
            depth = x @ model.wall_normal.T - offset[None, :]
            vn_all = v @ model.wall_normal.T
            # V' = V_T - k_r V_N for every particle at a wall (|depth| <= 1e-9 m) heading in
            hits = np.argwhere((depth <= 1e-9) & (vn_all < 0.0))
            if len(hits) == 0:
                raise RuntimeError(f"scene {scene.name}: wall event at t = {t} without impact")
            for i, w in hits:
                normal = model.wall_normal[w]
                vn = float(v[i] @ normal)
                if -vn < MIN_IMPACT_SPEED:
                    raise ReferenceUnavailable(
                        f"scene {scene.name}: impact at {-vn:.2e} m/s at t = {t:.4f} s (resting "
                        "contact)")
                v[i] -= (1.0 + model.wall_restitution[w]) * vn * normal
                x[i] -= depth[i, w] * normal  # exactly on the plane
                impacts += 1
        xs.append(y[:half].reshape(n, d).copy())
        vs.append(y[half:].reshape(n, d).copy())
    return Reference(np.array(xs), np.array(vs), impacts, rtol)
