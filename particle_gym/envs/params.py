"""Env arguments: declared once with their unit, range and meaning; checked and converted once.

Every argument an env accepts is a field of a frozen dataclass (:class:`EnvParams` for the
physics and control settings every env has, a scene's params such as
:class:`~particle_gym.envs.scene.ChainSceneParams`, a task's own params) declared with
:func:`arg`: its default, unit, valid range and one line of meaning. From that one declaration

* the value is checked and converted at construction (``__post_init__``): a number of the wrong
  type, out of range or not finite raises :class:`InvalidArgumentError` (a ``ValueError``)
  naming the parameter, its valid range and the value, and the stored value is the converted
  one (a float, an int), never the raw input;
* the Arguments table of the env's documentation page is generated (:func:`arguments_table`).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from particle_gym.physics import INTEGRATORS


class InvalidArgumentError(ValueError, TypeError):
    """An unknown or out-of-range keyword argument. A ``ValueError`` (and, for an unknown
    name, what Python would raise anyway, a ``TypeError``)."""


def _interval(low, high, low_open, high_open) -> str:
    left = "(" if low_open or math.isinf(low) else "["
    right = ")" if high_open or math.isinf(high) else "]"
    return f"{left}{low:g}, {high:g}{right}"


def real(name: str, value, low: float = -math.inf, high: float = math.inf,
         low_open: bool = False, high_open: bool = False) -> float:
    """``value`` as a finite float in the interval, else InvalidArgumentError naming ``name``.
    Strings, booleans and complex numbers are refused, not converted; -0.0 is stored as 0.0."""
    interval = _interval(low, high, low_open, high_open)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise InvalidArgumentError(f"{name} must be a real number in {interval}, got {value!r} "
                                   f"of type {type(value).__name__}")
    number = float(value) + 0.0  # + 0.0 turns -0.0 into 0.0 (numpy's uniform refuses -0.0 > 0.0)
    if not math.isfinite(number):
        raise InvalidArgumentError(f"{name} must be a finite number in {interval}, got {value!r}")
    too_low = number <= low if low_open else number < low
    too_high = number >= high if high_open else number > high
    if too_low or too_high:
        raise InvalidArgumentError(f"{name} must be in {interval}, got {value!r}")
    return number


def integer(name: str, value, low: int, high: int | None = None) -> int:
    """``value`` as an int in [low, high] (None: unbounded); a float, even 2.0, is refused."""
    interval = f"[{low}, inf)" if high is None else f"[{low}, {high}]"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise InvalidArgumentError(f"{name} must be an integer in {interval}, got {value!r} "
                                   f"of type {type(value).__name__}")
    if value < low or (high is not None and value > high):
        raise InvalidArgumentError(f"{name} must be an integer in {interval}, got {value!r}")
    return int(value)


def choice(name: str, value, choices) -> Any:
    """``value`` if it is one of ``choices`` (compared by type and value, so True is not 1)."""
    for c in choices:
        if type(value) is type(c) and value == c:
            return c
    raise InvalidArgumentError(f"{name} must be one of {list(choices)}, got {value!r}")


@dataclass(frozen=True)
class Arg:
    """What the docs table and the check know of an argument.

    Attributes:
        unit: SI unit ("-" for none).
        doc: one line of meaning.
        check: ``(name, value, params) -> converted value``; raises InvalidArgumentError.
        type_name: the type column of the docs table.
        range_text: the valid range as the docs table states it.
        bounds: (low, high, low_open, high_open) of a real or integer argument checked by its
            bounds (None for a choice or a custom check), for tests and tools that probe the
            edges of the range.
    """

    unit: str
    doc: str
    check: Callable
    type_name: str
    range_text: str
    bounds: tuple | None = None


def arg(default, unit: str, doc: str, *, low=None, high=None, low_open=False, high_open=False,
        choices=None, kind: type | None = None, check: Callable | None = None,
        type_name: str | None = None, range_text: str | None = None):
    """A dataclass field for an env argument (see the module docstring).

    ``kind`` (float or int, default: the default's type) with ``low`` / ``high`` bounds, or
    ``choices``, or a custom ``check(name, value, params)``; ``type_name`` and ``range_text``
    override what the docs table shows.
    """
    kind = kind or type(default)
    bounds = None
    if check is None:
        if choices is not None:
            check = lambda name, value, params: choice(name, value, choices)  # noqa: E731
            range_text = range_text or ", ".join(repr(c) for c in choices)
        elif kind is int:
            lo = -(2 ** 62) if low is None else low
            check = lambda name, value, params: integer(name, value, lo, high)  # noqa: E731
            range_text = range_text or (f"[{lo}, {high}]" if high is not None else f">= {lo}")
            bounds = (lo, high, False, False)
        else:
            lo = -math.inf if low is None else low
            hi = math.inf if high is None else high
            check = lambda name, value, params: real(  # noqa: E731
                name, value, lo, hi, low_open, high_open)
            range_text = range_text or _interval(lo, hi, low_open, high_open)
            bounds = (lo, hi, low_open, high_open)
    meta = Arg(unit, doc, check, type_name or kind.__name__, range_text or "", bounds)
    return field(default=default, metadata={"arg": meta})


@dataclass(frozen=True)
class Params:
    """Base of every argument dataclass: converts and checks each field at construction, then
    calls ``validate()`` for the checks that involve several fields."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            meta = f.metadata.get("arg")
            if meta is not None:
                object.__setattr__(self, f.name, meta.check(f.name, getattr(self, f.name), self))
        self.validate()

    def validate(self) -> None:
        """Checks across fields (override)."""

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]


def _substeps(name, value, params):
    if isinstance(value, str):
        if value == "auto":
            return value
        raise InvalidArgumentError(f"{name} must be an integer in [1, 100000] or 'auto', "
                                   f"got {value!r}")
    try:
        return integer(name, value, 1, 100_000)
    except InvalidArgumentError:
        raise InvalidArgumentError(f"{name} must be an integer in [1, 100000] or 'auto', got "
                                   f"{value!r}") from None


def _parallel(name, value, params):
    return choice(name, value, ("auto", True, False))


@dataclass(frozen=True)
class EnvParams(Params):
    """The arguments every env has: the integration and the control."""

    ctrl_dt: float = arg(0.05, "s", "simulated time per step (action)", low=0.0, high=10.0,
                         low_open=True)
    substeps: int | str = arg(8, "-", "integrator substeps per step, or \"auto\" (the fewest "
                              "that keep the integrator stable)", check=_substeps,
                              type_name="int or str", range_text="[1, 100000] or \"auto\"")
    integrator: str = arg("rk4", "-", "the integration method", choices=tuple(INTEGRATORS))
    max_force: float = arg(1.5, "N", "force on an actuated particle at action 1", low=0.0,
                           high=1e4)
    reset_noise_scale: float = arg(0.05, "m, m/s", "half-width of the uniform reset noise",
                                   low=0.0, high=1.0)
    parallel: bool | str = arg("auto", "-", "threads over a vector env's batch: \"auto\", True, "
                               "False", check=_parallel, type_name="bool or str",
                               range_text="\"auto\", True, False")


def split_kwargs(kwargs: dict, *classes: type[Params], defaults: dict | None = None,
                 owner: str = "this env") -> list[Params]:
    """Build one instance of each of ``classes`` from ``kwargs`` (each takes the names it
    declares), with ``defaults`` (a task's changed defaults) under the user's values. An unknown
    name raises InvalidArgumentError listing the valid ones (and the closest)."""
    names = [n for cls in classes for n in cls.names()]
    for key in kwargs:
        if key not in names:
            close = difflib.get_close_matches(key, names, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise InvalidArgumentError(f"{key!r} is not an argument of {owner}{hint} Valid "
                                       f"arguments: {', '.join(names)}")
    merged = {**(defaults or {}), **kwargs}
    return [cls(**{k: v for k, v in merged.items() if k in cls.names()}) for cls in classes]


def arguments_table(classes: list[type[Params]], defaults: dict | None = None,
                    extra_rows: list[tuple] = ()) -> str:
    """The Markdown Arguments table of ``classes``' fields (defaults overridden by
    ``defaults``), then ``extra_rows`` (name, type, default, unit, range, description)."""
    rows = []
    for cls in classes:
        for f in dataclasses.fields(cls):
            meta = f.metadata.get("arg")
            if meta is None:
                continue
            default = (defaults or {}).get(f.name, f.default)
            rows.append((f.name, meta.type_name, repr(default), meta.unit, meta.range_text,
                         meta.doc))
    rows += list(extra_rows)
    header = ("Parameter", "Type", "Default", "Unit", "Range", "Description")
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]

    def line(cells):
        return "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    return "\n".join([line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|",
                      *[line(r) for r in rows]])
