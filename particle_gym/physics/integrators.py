"""Integrator names, their kernel codes and the facts about each that callers need.

The stepping itself is in ``kernels._advance_lanes`` (the explicit methods, one branch each) and
``kernels.implicit_euler_substep``, each written from its textbook definition on the phase-space
vector y = [x, v] (see the comments there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from particle_gym.physics import kernels


@dataclass(frozen=True)
class IntegratorInfo:
    """What an integrator costs and where it is stable.

    Attributes:
        code: the kernel's integer code.
        order: global order of accuracy on smooth problems.
        evals_per_substep: force evaluations per substep (Verlet adds one per call).
        stability_limit: largest stable h*omega on an undamped linear spring (inf: none needed,
            0: unstable for every h on an undamped spring).
    """

    code: int
    order: int
    evals_per_substep: int
    stability_limit: float


INTEGRATORS: dict[str, IntegratorInfo] = {
    # explicit Euler and midpoint amplify an undamped oscillation at every h > 0
    "euler": IntegratorInfo(kernels.EULER, 1, 1, 0.0),
    "semi_implicit_euler": IntegratorInfo(kernels.SEMI_IMPLICIT_EULER, 1, 1, 2.0),
    "midpoint": IntegratorInfo(kernels.MIDPOINT, 2, 2, 0.0),
    "rk4": IntegratorInfo(kernels.RK4, 4, 4, 2.0 * math.sqrt(2.0)),
    # order 2 also with velocity-dependent forces: they are evaluated at v + h a (kernels.py)
    "verlet": IntegratorInfo(kernels.VERLET, 2, 1, 2.0),
    # linearised backward Euler: one force evaluation plus one Jacobian assembly and one
    # symmetric positive definite solve per substep; stable at every h (A-stable, L-stable)
    "implicit_euler": IntegratorInfo(kernels.IMPLICIT_EULER, 1, 1, math.inf),
}
