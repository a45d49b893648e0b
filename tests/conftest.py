"""Shared test fixtures: a seeded random generator and a factory for chain scenes; the number of
pytest-xdist workers (capped)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from particle_gym.physics import ModelBuilder

# `-n auto` (pyproject.toml): pytest-xdist's worker per core, at most this many. Each worker is
# a process that imports numba, torch and gymnasium and compiles its own scenes, so beyond a few
# the memory grows while the longest test file still sets the run's length.
MAX_AUTO_WORKERS = 8


@pytest.hookimpl(hookwrapper=True)
def pytest_xdist_auto_num_workers(config):
    """pytest-xdist's own count for ``-n auto``, capped at MAX_AUTO_WORKERS unless
    ``PYTEST_XDIST_AUTO_NUM_WORKERS`` asks for a number."""
    outcome = yield
    if not os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        outcome.force_result(min(outcome.get_result(), MAX_AUTO_WORKERS))


@pytest.fixture
def rng() -> np.random.Generator:
    """A fresh generator with a fixed seed, so every test is reproducible."""
    return np.random.default_rng(20261214)


def _chain_builder(dim: int = 2, num_particles: int = 5, *, gravity: bool = True,
                   drag: bool = True, attractor: bool = True, wind: bool = True,
                   walls: bool = True, cross_spring: bool = True) -> ModelBuilder:
    """A chain of ``num_particles`` (masses 0.1..0.3 kg, 0.25 m apart along x, 1 m up) linked by
    damped springs (ks 40..80 N/m, kd 0.1..0.3 N s/m) to its neighbours, plus optionally one
    spring between non-neighbours (0 and 2), gravity (0, -9.81) m/s^2, drag 0.05 N s/m, an
    attractor at (0.5, 1.5) m, a 1.3 Hz wind and a box [-1, 2] x [0, 3] m (k_r = 0.7).
    Returned unfinalised so a test can add more."""
    b = ModelBuilder(dim=dim)
    up = np.zeros(dim)
    up[1] = 1.0
    for i in range(num_particles):
        x = up.copy()
        x[0] = 0.25 * i
        b.add_particle(x, mass=0.1 + 0.2 * i / max(num_particles - 1, 1))
    for i in range(num_particles - 1):
        b.add_spring(i, i + 1, stiffness=40.0 + 10.0 * i, damping=0.1 + 0.05 * i)
    if cross_spring and num_particles >= 3:
        b.add_spring(0, 2, stiffness=30.0, damping=0.2, rest_length=0.45)
    if gravity:
        b.add_gravity(-9.81 * up)
    if drag:
        b.add_drag(0.05)
    if attractor:
        c = 1.5 * up
        c[0] = 0.5
        b.add_attractor(c, strength=0.8, softening=0.2)
    if wind:
        base = np.zeros(dim)
        base[0] = 0.3
        amp = np.full(dim, 0.2)
        b.add_wind(base, amp, frequency=1.3, phase=0.4)
    if walls:
        lo = np.full(dim, -1.0)
        lo[1] = 0.0
        b.add_box(lo, np.full(dim, 2.0) + up, restitution=0.7)
    return b


@pytest.fixture
def chain_builder():
    """The factory ``_chain_builder(dim, num_particles, *, gravity, drag, attractor, wind,
    walls, cross_spring) -> ModelBuilder`` (each flag defaults to True)."""
    return _chain_builder
