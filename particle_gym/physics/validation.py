"""Argument checks shared by the model builder and the environments.

Every check raises ``ValueError`` naming the parameter, the valid range and the value, e.g.
``ValueError: restitution must be in [0, 1], got 1.5``. They run once, at construction.
"""

from __future__ import annotations

import math

import numpy as np


def check_finite_array(name: str, value, shape: tuple | None = None) -> np.ndarray:
    """Return ``value`` as a float64 array, checking its shape and that every entry is finite."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be an array of finite numbers, got {value!r}") from exc
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return arr


def check_real(name: str, value, low: float = -math.inf, high: float = math.inf,
               low_open: bool = False, high_open: bool = False) -> float:
    """Return ``value`` as a float in the interval given by ``low``, ``high`` and openness flags."""
    # an infinite bound is never attained (non-finite values are rejected): show it open
    left = "(" if low_open or math.isinf(low) else "["
    right = ")" if high_open or math.isinf(high) else "]"
    interval = f"{left}{low:g}, {high:g}{right}"
    try:
        number = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real number in {interval}, got {value!r}") from exc
    if isinstance(value, bool) or not math.isfinite(number):
        raise ValueError(f"{name} must be a finite real number in {interval}, got {value!r}")
    too_low = number <= low if low_open else number < low
    too_high = number >= high if high_open else number > high
    if too_low or too_high:
        raise ValueError(f"{name} must be in {interval}, got {value!r}")
    return number


def check_positive(name: str, value) -> float:
    """A finite number > 0."""
    return check_real(name, value, low=0.0, low_open=True)


def check_nonnegative(name: str, value) -> float:
    """A finite number >= 0."""
    return check_real(name, value, low=0.0)


def check_int(name: str, value, low: int, high: int | None = None) -> int:
    """An integer in [low, high] (high=None: unbounded)."""
    interval = f"[{low}, inf)" if high is None else f"[{low}, {high}]"
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer in {interval}, got {value!r}")
    if value < low or (high is not None and value > high):
        raise ValueError(f"{name} must be an integer in {interval}, got {value!r}")
    return int(value)


def check_choice(name: str, value, choices) -> str:
    """One of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {sorted(choices)}, got {value!r}")
    return value
