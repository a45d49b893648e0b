"""Automatic substeps: the fewest substeps per action that keep an integrator stable.

``auto_substeps(model, integrator, ctrl_dt)`` bounds the scene's stiffest frequency and its
damping rates once, from the model alone, and returns the smallest substep count whose step
h = ctrl_dt / substeps is at most ``safety`` times the largest step at which the integrator is
stable on every mode the bounds allow.

Derivation
----------
Linearise the dynamics about a state: M x'' = -K x - C x' (M = diag(m), K = -df/dx,
C = -df/dv). Every integrator here is linear on this system and built from M^-1 K and M^-1 C
only, so an eigenvalue mu of its one-step map solves det(a(mu) M + b(mu) C + e(mu) K) = 0 for
scalar polynomials a, b, e. With u the eigenvector's position part and u* M u = 1, mu solves the
*scalar* equation a(mu) + b(mu) c + e(mu) k = 0, which is the same method applied to the scalar
test equation x'' = -k x - c x' with (k, c) = (u* K u, u* C u) in the numerical ranges of
M^-1/2 K M^-1/2 and M^-1/2 C M^-1/2. So the method is stable on the scene if it is stable on
the scalar test equation for every (k, c) in the box [0, omega_max^2] x [damping_min,
damping_max] (``FrequencyBounds``), whatever the mode shapes.

The bounds (block Gershgorin on the mass-normalised matrices; a spring s between i and j adds
ks_s u u^T (+ the transverse tension term ks_s (1 - r/L)(I - u u^T), no larger than ks_s while
L >= r/2) to blocks ii and jj and minus that to ij, with norm <= ks_s):

* omega_max^2 = max_i [ sum_{s at i} ks_s (1/m_i + 1/sqrt(m_i m_j)) + sum_c |s_c| / e_c^3 ]
  (the second sum: an attractor's acceleration gradient is at most |s|/e^3, at its centre);
* damping_max = max_i [ sum_{s at i} kd_s (1/m_i + 1/sqrt(m_i m_j)) + k_drag / m_i ]
  (the spring damping force -kd (l' . u) u has df/dv = -kd u u^T; drag -k_drag I);
* damping_min = k_drag / max_i m_i (spring damping is only positive semi-definite, so drag is
  the damping every mode is guaranteed; u* C u >= k_drag u* u >= k_drag / m_max).

Left out: the damping force's df/dx (proportional to the stretch rate, small near rest),
walls (impulses, no stiffness), gravity, wind and control (no Jacobian).

Stability on the scalar test equation (the amplification matrices are in ``amplification``):

* semi_implicit_euler: mu^2 + (q + z^2 - 2) mu + 1 - q = 0 (z = h sqrt(k), q = h c); Jury's test
  gives z^2 + 2 q <= 4, worst at the box corner (omega_max, damping_max):
  h_max = 4 / (damping_max + sqrt(damping_max^2 + 4 omega_max^2)), 2/omega on an undamped spring.
* verlet (v + h a seen by damping, see ``integrators.verlet``): h omega <= 2 undamped, h c <= 1
  on pure damping; in between the box is checked numerically.
* rk4: h omega <= 2 sqrt 2 undamped, h c <= 2.785 on the real axis.
* euler: |1 + h lambda| <= 1 needs h k <= c for every mode: h_max = min(damping_min /
  omega_max^2, 2 / damping_max). Without drag there is no stable step for undamped springs.
* midpoint: |1 + w + w^2/2| = sqrt(1 + (h omega)^4 / 4) > 1 on an undamped spring; with drag the
  guaranteed damping_min must outweigh it, roughly h^3 omega^4 / 8 <= damping_min / 2.
  Without drag there is no stable step.
* implicit_euler: (I - h J)^-1 has spectral radius < 1 for every h > 0 and every damped or
  undamped mode (A- and L-stable). It damps numerically: an undamped mode keeps
  1 / sqrt(1 + (h omega)^2) of its amplitude per substep (see docs/accuracy.md). The walls are
  inside its solve (particles they hold stay on the plane within the solve, impacts are located
  in time; ``physics/collisions.py``), so ``auto`` takes 1 substep: through the env with springs
  of 1e5 to 1e7 N/m and 1 substep per 50 ms action, 1e4 random actions never diverge
  (tests/test_contacts.py).

``stable_step`` finds h_max for the box by bisection on the exact amplification matrices, over a
grid of (k, c) that includes the box corners (where the closed forms above put the worst case).
For euler and midpoint the result is a real stability limit too, but it rests on drag alone: it is
tiny for stiff scenes and there is none without drag; ``auto_substeps`` then raises a
``ValueError`` rather than return an unstable or absurd count (above ``max_substeps``).
Accuracy is not part of ``auto``: it buys stability only (see docs/accuracy.md for the error).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from particle_gym.physics.integrators import INTEGRATORS
from particle_gym.physics.model import Model
from particle_gym.physics.validation import check_choice, check_int, check_positive, check_real


@dataclass(frozen=True)
class FrequencyBounds:
    """Bounds on the linearised modes of a scene (see the module docstring).

    Attributes:
        omega_max: rad/s, >= every undamped modal frequency sqrt(u* K u / u* M u).
        damping_max: 1/s, >= every modal damping rate u* C u / u* M u.
        damping_min: 1/s, <= every modal damping rate (drag only).
    """

    omega_max: float
    damping_max: float
    damping_min: float


def frequency_bounds(model: Model) -> FrequencyBounds:
    """Gershgorin bounds on the stiffest frequency and the damping rates of ``model``."""
    m = model.particles.mass
    n = m.shape[0]
    stiff = np.zeros(n)
    damp = np.zeros(n)
    for (i, j), ks, kd in zip(model.spring_ij, model.spring_stiffness, model.spring_damping,
                              strict=True):
        cross = 1.0 / math.sqrt(m[i] * m[j])
        # row i of M^-1/2 K M^-1/2: diagonal ks/m_i plus off-diagonal ks/sqrt(m_i m_j)
        stiff[i] += ks * (1.0 / m[i] + cross)
        stiff[j] += ks * (1.0 / m[j] + cross)
        damp[i] += kd * (1.0 / m[i] + cross)
        damp[j] += kd * (1.0 / m[j] + cross)
    a = model.attractors
    stiff += float(np.sum(np.abs(a.strength) / a.softening ** 3))
    k_drag = float(model.drag.coefficient.sum())
    damp += k_drag / m
    return FrequencyBounds(omega_max=float(math.sqrt(stiff.max())),
                           damping_max=float(damp.max()),
                           damping_min=k_drag / float(m.max()))


def stiffest_frequency(model: Model) -> float:
    """Upper bound (rad/s) on the scene's stiffest undamped frequency, omega_max."""
    return frequency_bounds(model).omega_max


def amplification(integrator: str, h: float, k, c) -> np.ndarray:
    """One-step map of ``integrator`` on x'' = -k x - c x', as the kernel codes it
    (``IntegratorInfo.amplification``).

    ``k`` (1/s^2) and ``c`` (1/s) broadcast to a shape S; returns (*S, m, m) with m = 2 for the
    state (x, v), m = 3 for verlet, whose state carries the stored acceleration (x, v, a).
    """
    check_choice("integrator", integrator, INTEGRATORS)
    k, c = np.broadcast_arrays(np.asarray(k, dtype=float), np.asarray(c, dtype=float))
    return INTEGRATORS[integrator].amplification(h, k, c)


def spectral_radius(integrator: str, h: float, k, c) -> np.ndarray:
    """max |eigenvalue| of ``amplification(integrator, h, k, c)``, shape of the broadcast k, c."""
    return np.abs(np.linalg.eigvals(amplification(integrator, h, k, c))).max(axis=-1)



# a grid over the (k, c) box, corners included; fractions of the box sides
_K_FRACTIONS = np.linspace(0.0, 1.0, 49)
_C_FRACTIONS = np.linspace(0.0, 1.0, 25)
# |mu| <= 1 + this counts as stable (|mu| = 1 exactly on the unit circle for symplectic methods;
# the computed eigenvalues carry ~1e-15 of round-off)
_RADIUS_TOLERANCE = 1e-12


def _stable_on_box(integrator: str, h: float, bounds: FrequencyBounds) -> bool:
    k = bounds.omega_max ** 2 * _K_FRACTIONS[:, None]
    c = bounds.damping_min + (bounds.damping_max - bounds.damping_min) * _C_FRACTIONS[None, :]
    radius = spectral_radius(integrator, h, k, c)
    return bool(np.all(radius <= 1.0 + _RADIUS_TOLERANCE))


def stable_step(integrator: str, bounds: FrequencyBounds) -> float:
    """Largest h (s) at which ``integrator`` is stable on every mode ``bounds`` allows.

    ``math.inf`` when every step is stable (implicit_euler, or a scene without springs, drag or
    attractors), 0.0 when none is (euler and midpoint on undamped springs without drag).
    """
    check_choice("integrator", integrator, INTEGRATORS)
    if INTEGRATORS[integrator].stability_limit == math.inf:
        return math.inf
    rate = bounds.omega_max + bounds.damping_max
    if rate == 0.0:
        return math.inf
    if (INTEGRATORS[integrator].stability_limit == 0.0 and bounds.omega_max > 0.0
            and bounds.damping_min == 0.0):
        # no interval of the imaginary axis in the stability region, and an undamped mode is
        # possible: |1 + i h omega| > 1 (euler), |1 + i h omega - (h omega)^2 / 2| > 1 (midpoint)
        # for every h > 0. (A tolerance on |mu| would otherwise accept tiny steps.)
        return 0.0
    lo, hi = 1.0 / rate, 1.0 / rate
    if _stable_on_box(integrator, lo, bounds):
        while _stable_on_box(integrator, hi, bounds):
            lo, hi = hi, 2.0 * hi
            if hi * rate > 1e12:
                return math.inf
    else:
        while not _stable_on_box(integrator, lo, bounds):
            hi, lo = lo, 0.5 * lo
            if lo * rate < 1e-15:
                return 0.0
    for _ in range(60):  # bisection in log h to 1e-9 relative
        mid = math.sqrt(lo * hi)
        if _stable_on_box(integrator, mid, bounds):
            lo = mid
        else:
            hi = mid
        if hi / lo < 1.0 + 1e-9:
            break
    return lo


def auto_substeps(model: Model, integrator: str, ctrl_dt: float, safety: float = 0.5,
                  max_substeps: int = 100_000) -> int:
    """Fewest substeps per ``ctrl_dt`` (s) that keep ``integrator`` stable on ``model``.

    The substep h = ctrl_dt / substeps is at most ``safety`` (in (0, 1]) times
    ``stable_step(integrator, frequency_bounds(model))``; implicit_euler, stable at every h
    (see the module docstring), and scenes with nothing stiff take 1. Raises ``ValueError``
    when no step is stable (euler or midpoint without drag) or more than ``max_substeps`` would
    be needed.
    """
    check_choice("integrator", integrator, INTEGRATORS)
    check_positive("ctrl_dt", ctrl_dt)
    check_real("safety", safety, 0.0, 1.0, low_open=True)
    check_int("max_substeps", max_substeps, 1)
    if integrator == "implicit_euler":
        return 1
    bounds = frequency_bounds(model)
    h_max = stable_step(integrator, bounds)
    if h_max == math.inf:
        return 1
    where = (f"(stiffest frequency bound {bounds.omega_max:.4g} rad/s, damping rates "
             f"{bounds.damping_min:.4g}..{bounds.damping_max:.4g} 1/s)")
    if h_max == 0.0:
        raise ValueError(
            f"substeps='auto': {integrator} is unstable at every step size on this scene "
            f"{where}: undamped springs need drag to be stable with it. Use semi_implicit_euler, "
            "verlet, rk4 or implicit_euler, or give substeps as an integer")
    substeps = max(1, math.ceil(ctrl_dt / (safety * h_max) * (1.0 - 1e-12)))
    if substeps > max_substeps:
        raise ValueError(
            f"substeps='auto': {integrator} needs {substeps} substeps per ctrl_dt = {ctrl_dt:g} s "
            f"to be stable on this scene {where}, more than max_substeps = {max_substeps}. Use "
            "semi_implicit_euler, verlet, rk4 or implicit_euler, or give substeps as an integer")
    return substeps
