"""Stable-Baselines3 hyperparameters of the particle_gym tasks, in rl-baselines3-zoo's format.

The files ``ppo.yml`` and ``sac.yml`` beside this module ship with the package and are the one
source of the hyperparameters: ``agents/train.py`` reads them, and so does the zoo::

    python -m rl_zoo3.train --algo ppo --env particle_gym/ChainReach-v0 \\
        --gym-packages particle_gym -conf particle_gym/hyperparams/ppo.yml

(``-conf particle_gym.hyperparams.ppo``, the module beside the file, works from any folder: the
zoo imports it and reads its ``hyperparams`` dict.) From code::

    from importlib.resources import files
    text = (files("particle_gym") / "hyperparams" / "ppo.yml").read_text()

The format is the zoo's: a YAML mapping of env id -> entry, plus a ``default`` entry that both
the zoo and ``train.py`` use for an env id without one of its own (a new task). An entry holds
the script keys ``n_timesteps``, ``n_envs``, ``policy``, ``normalize`` (``true``, or a string
such as ``"{'norm_obs': True, 'norm_reward': False}"`` of ``VecNormalize`` keyword arguments),
optionally ``env_kwargs``, and the algorithm's constructor arguments. ``learning_rate`` and
``clip_range`` may be ``lin_<x>`` (decaying linearly from x to 0 over training). Some values are
Python expressions in strings, as the zoo writes them: ``policy_kwargs: "dict(net_arch=[128,
128], activation_fn=nn.Tanh)"``.

The zoo ``eval``s those strings with its whole module in scope. :func:`python_value` does not
evaluate code: it reads the expression's syntax tree and accepts only literals (numbers, strings,
``True``/``False``/``None``, lists, tuples, ``{...}`` dicts), ``dict(key=value, ...)`` and
``nn.<Name>`` (also spelt ``th.nn.<Name>`` or ``torch.nn.<Name>``) for a class of ``torch.nn``.
Anything else (``th.optim.Adam``, a function call, an operator) is refused with a
``ValueError`` naming the key and the expression, so a file that ``train.py`` accepts never runs
code; the zoo reads the same files, but it would also run whatever such a string holds.
"""

from __future__ import annotations

import ast
import difflib
import math
from importlib.resources import files
from pathlib import Path
from typing import Any

ALGOS = ("ppo", "sac")
DEFAULT_ENTRY = "default"
# keys whose value may be a linear schedule "lin_<initial value>" (the zoo's spelling)
SCHEDULE_KEYS = ("learning_rate", "clip_range", "clip_range_vf")
# the names that may stand for torch.nn in an expression (the zoo has `nn` and `th` in scope)
NN_PREFIXES = (("nn",), ("th", "nn"), ("torch", "nn"))


def path(algo: str) -> Path:
    """The shipped hyperparameter file of ``algo`` (``"ppo"`` or ``"sac"``), as a file path."""
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {list(ALGOS)}, got {algo!r}")
    return Path(str(files(__name__) / f"{algo}.yml"))


def read_table(file: str | Path) -> dict[str, dict[str, Any]]:
    """The YAML file ``file`` as a mapping env id -> entry (each entry a mapping).

    Raises ``ValueError`` naming the file if it is empty, not YAML, not a mapping of mappings, or
    if an entry's keys are not strings.
    """
    import yaml  # the train extra; not a dependency of the package's core

    file = Path(file)
    try:
        table = yaml.safe_load(file.read_text())
    except yaml.YAMLError as exc:
        problem = str(exc).replace("\n", " ")
        raise ValueError(f"{file} is not valid YAML: {problem}") from None
    if table is None:
        raise ValueError(f"{file} is empty: it must map env ids (and 'default') to hyperparameters")
    if not isinstance(table, dict):
        raise ValueError(f"{file} must be a mapping of env id -> hyperparameters, "
                         f"got a {type(table).__name__}")
    for env_id, entry in table.items():
        if not isinstance(entry, dict):
            raise ValueError(f"{file}: the entry {env_id!r} must be a mapping of hyperparameters, "
                             f"got {entry!r}")
        bad = [k for k in entry if not isinstance(k, str)]
        if bad:
            raise ValueError(f"{file}: the entry {env_id!r} has non-string keys {bad}")
    return table


def entry(table: dict[str, dict[str, Any]], env_id: str, file: str | Path = "the table"
          ) -> tuple[dict[str, Any], bool]:
    """(a copy of the entry of ``env_id``, False), or of ``default`` (True) if it has none, as
    the zoo chooses. Raises ``ValueError`` listing the entries if neither exists."""
    if env_id in table:
        return dict(table[env_id]), False
    if DEFAULT_ENTRY in table:
        return dict(table[DEFAULT_ENTRY]), True
    close = difflib.get_close_matches(env_id, list(table), n=1, cutoff=0.6)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ValueError(f"{file} has no entry for {env_id!r} and no {DEFAULT_ENTRY!r} entry{hint}; "
                     f"entries: {', '.join(map(str, table))}")


def schedule_value(key: str, value: Any) -> float | LinearSchedule:
    """A number as a float, ``"lin_<x>"`` as :class:`LinearSchedule` (x); else ``ValueError``."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, str) and value.startswith("lin_"):
        try:
            return LinearSchedule(float(value.removeprefix("lin_")))
        except ValueError:
            pass
    hint = ""
    if isinstance(value, str):
        try:
            float(value)
            hint = (f" (YAML reads {value} as text: write !!float {value}, or a number with a "
                    "decimal point)")
        except ValueError:
            pass
    raise ValueError(f"{key} must be a number or 'lin_<initial value>', got {value!r}{hint}")


class LinearSchedule:
    """``progress_remaining * initial``: from ``initial`` at the start of training (progress
    remaining 1) to 0 at the end, the zoo's ``lin_<x>``. A class (not a closure) so that a saved
    model pickles it by reference."""

    def __init__(self, initial: float):
        if not math.isfinite(initial):
            raise ValueError(f"a linear schedule's initial value must be finite, got {initial}")
        self.initial = float(initial)

    def __call__(self, progress_remaining: float) -> float:
        return progress_remaining * self.initial

    def __repr__(self) -> str:
        return f"LinearSchedule({self.initial})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, LinearSchedule) and other.initial == self.initial


def python_value(text: str, key: str) -> Any:
    """The value of the zoo-style Python expression ``text`` (the value of hyperparameter ``key``),
    read from its syntax tree without running code; see the module docstring for what it accepts.

    >>> python_value("dict(net_arch=[64, 64], log_std_init=-0.5)", "policy_kwargs")
    {'net_arch': [64, 64], 'log_std_init': -0.5}
    """
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ValueError(f"{key}: {text!r} is not a Python expression ({exc.msg})") from None
    return _node_value(tree.body, key, text)


def _node_value(node: ast.AST, key: str, text: str) -> Any:
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float, str, bool,
                                                                   type(None))):
        return node.value
    if (isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd))
            and isinstance(node.operand, ast.Constant)
            and isinstance(node.operand.value, (int, float))
            and not isinstance(node.operand.value, bool)):
        value = node.operand.value
        return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, (ast.List, ast.Tuple)):
        items = [_node_value(item, key, text) for item in node.elts]
        return items if isinstance(node, ast.List) else tuple(items)
    if isinstance(node, ast.Dict) and None not in node.keys:
        keys = [_node_value(k, key, text) for k in node.keys]
        if not all(isinstance(k, (str, int, float, bool, tuple)) for k in keys):
            raise _refused(node, key, text, "dict keys must be literals")
        return dict(zip(keys, (_node_value(v, key, text) for v in node.values), strict=True))
    if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict"
            and not node.args and all(kw.arg is not None for kw in node.keywords)):
        return {kw.arg: _node_value(kw.value, key, text) for kw in node.keywords}
    if isinstance(node, ast.Attribute):
        return _torch_nn_class(node, key, text)
    raise _refused(node, key, text)


def _torch_nn_class(node: ast.Attribute, key: str, text: str) -> type:
    """``nn.Tanh`` (or ``th.nn.Tanh``, ``torch.nn.Tanh``) -> the class ``torch.nn.Tanh``."""
    parts = []
    current: ast.AST = node
    while isinstance(current, ast.Attribute):
        parts.append(current.attr)
        current = current.value
    if not isinstance(current, ast.Name):
        raise _refused(node, key, text)
    parts.append(current.id)
    *prefix, name = reversed(parts)
    if tuple(prefix) not in NN_PREFIXES:
        raise _refused(node, key, text, "only classes of torch.nn (nn.<Name>) may be named")
    import torch

    value = getattr(torch.nn, name, None)
    if not isinstance(value, type) or name.startswith("_"):
        raise ValueError(f"{key}: {text!r}: torch.nn has no class {name!r}")
    return value


def _refused(node: ast.AST, key: str, text: str, why: str = "") -> ValueError:
    reason = why or ("allowed: numbers, strings, True/False/None, lists, tuples, {...}, "
                     "dict(key=value, ...) and nn.<Name>")
    return ValueError(f"{key}: {text!r}: {ast.unparse(node)!r} is not accepted ({reason})")


__all__ = ["ALGOS", "DEFAULT_ENTRY", "LinearSchedule", "entry", "path", "python_value",
           "read_table", "schedule_value"]
