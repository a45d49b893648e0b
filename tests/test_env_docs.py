"""Each env's documentation page is its task's docstring, whose Arguments table is generated
from the env's argument declarations: checked here against the code, so that a default
documented as 0.1 for a weight whose code default is 1 (as Gymnasium's Reacher-v5 shipped)
cannot happen, and the hand-written sections against what the env does.

The env's keyword arguments are the fields of its scene's, the shared and the task's argument
dataclasses (with the task's changed defaults) plus ``render_mode``.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re

import gymnasium as gym
import pytest

import particle_gym

ENV_IDS = list(particle_gym.ENVS)
SECTIONS = ["Description", "Action Space", "Observation Space", "Rewards", "Starting State",
            "Episode End", "Arguments", "Version History"]


# --- helpers -----------------------------------------------------------------------------------

def env_class(env_id):
    """The class whose docstring is the env's page: the task."""
    return type(gym.make(env_id).unwrapped.task)


def sections(doc: str) -> dict[str, str]:
    """``## Title`` -> the text up to the next ``## `` heading, in order."""
    out = {}
    title = None
    for line in doc.splitlines():
        heading = re.match(r"^##\s+(.+?)\s*$", line)
        if heading:
            title = heading.group(1)
            assert title not in out, f"section {title!r} appears twice"
            out[title] = ""
        elif title is not None:
            out[title] += line + "\n"
    return out


def markdown_table(text: str) -> tuple[list[str], list[list[str]]]:
    """The first markdown table in ``text``: (header cells, rows of cells), cells stripped."""
    lines = [line.strip() for line in text.splitlines()]
    rows = [line for line in lines if line.startswith("|")]
    assert len(rows) >= 3, "no markdown table"

    def cells(line):
        return [cell.strip() for cell in line.strip("|").split("|")]

    header, separator, *body = rows
    assert all(re.fullmatch(r":?-{3,}:?", c) for c in cells(separator)), separator
    table = [cells(row) for row in body]
    for row in table:
        assert len(row) == len(cells(header)), row
    return cells(header), table


def column(header: list[str], *names: str) -> int:
    lowered = [h.lower() for h in header]
    for name in names:
        if name in lowered:
            return lowered.index(name)
    raise AssertionError(f"no column {names} in {header}")


def real_arguments(cls) -> dict[str, tuple[object, str]]:
    """name -> (default, annotation as written) of every keyword argument of the env of task
    ``cls``."""
    from particle_gym.envs import EnvParams

    args = {}
    for params in (cls.scene_params, EnvParams, cls.Params):
        for field in dataclasses.fields(params):
            default = cls.defaults.get(field.name, field.default)
            annotation = field.type if isinstance(field.type, str) else field.type.__name__
            args[field.name] = (default, annotation)
    args["render_mode"] = (None, "str | None")
    return args


def type_words(text: str) -> set[str]:
    """"str | None" and "str or None" -> {"str", "None"}."""
    return set(re.findall(r"[A-Za-z_]+", text)) - {"or", "Optional", "typing"}


def documented_arguments(cls) -> dict[str, dict[str, str]]:
    """name -> {"type": ..., "default": ..., "unit": ...} from the Arguments table."""
    header, rows = markdown_table(sections(inspect.getdoc(cls))["Arguments"])
    name_col = column(header, "parameter", "argument", "name")
    type_col = column(header, "type")
    default_col = column(header, "default")
    unit_col = column(header, "unit")
    documented = {}
    for row in rows:
        name = row[name_col].strip("`")
        assert name not in documented, f"{name} documented twice"
        documented[name] = {"type": row[type_col], "default": row[default_col].strip("`"),
                            "unit": row[unit_col]}
    return documented


# --- the page's structure ----------------------------------------------------------------------

@pytest.mark.parametrize("env_id", ENV_IDS)
def test_docstring_has_the_gymnasium_sections_in_order(env_id):
    doc = inspect.getdoc(env_class(env_id))
    assert doc, "no docstring"
    found = list(sections(doc))
    missing = [s for s in SECTIONS if s not in found]
    assert missing == [], f"missing sections {missing}; found {found}"
    assert [s for s in found if s in SECTIONS] == SECTIONS
    for title in SECTIONS:
        assert sections(doc)[title].strip(), f"section {title!r} is empty"


# --- the Arguments table against the code ------------------------------------------------------

@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_argument_is_documented_and_every_row_is_an_argument(env_id):
    cls = env_class(env_id)
    real = set(real_arguments(cls))
    documented = set(documented_arguments(cls))
    assert real - documented == set(), "arguments missing from the table"
    assert documented - real == set(), "rows that are not arguments"


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_documented_defaults_equal_the_real_defaults(env_id):
    cls = env_class(env_id)
    real = real_arguments(cls)
    wrong = {}
    for name, row in documented_arguments(cls).items():
        try:
            documented = ast.literal_eval(row["default"])
        except (ValueError, SyntaxError):
            pytest.fail(f"{name}: default {row['default']!r} is not a Python literal")
        actual = real[name][0]
        if documented != actual or type(documented) is not type(actual):
            wrong[name] = (row["default"], actual)
    assert wrong == {}, "documented default != real default: {name: (doc, code)}"


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_documented_types_match_the_annotations(env_id):
    cls = env_class(env_id)
    real = real_arguments(cls)
    wrong = {name: (row["type"], real[name][1])
             for name, row in documented_arguments(cls).items()
             if type_words(row["type"]) != type_words(real[name][1])}
    assert wrong == {}, "documented type != annotation: {name: (doc, code)}"


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_real_defaults_make_a_working_env(env_id):
    """Passing every documented default explicitly builds the same env as passing none."""
    cls = env_class(env_id)
    kwargs = {name: ast.literal_eval(row["default"])
              for name, row in documented_arguments(cls).items()}
    explicit, implicit = gym.make(env_id, **kwargs), gym.make(env_id)
    assert explicit.unwrapped.params == implicit.unwrapped.params
    assert explicit.observation_space == implicit.observation_space
    assert explicit.action_space == implicit.action_space


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_every_argument_row_has_a_unit(env_id):
    rows = documented_arguments(env_class(env_id))
    assert {name for name, row in rows.items() if not row["unit"]} == set()


# --- the other sections against the code ---------------------------------------------------------

def _evaluate_index(expression: str, n: int, d: int) -> int:
    """An index expression of the observation table, e.g. "2 n d + 2d-1", with juxtaposition
    meaning multiplication; names: n (n_particles), d (dim)."""
    tokens = re.findall(r"\d+|[A-Za-z_]+|[-+*/()]", expression)
    assert "".join(tokens) == re.sub(r"\s+", "", expression), expression
    names = {"n": n, "d": d, "n_particles": n, "dim": d}
    python = []
    for token in tokens:
        operand = token[0].isalnum() or token == "("
        if python and operand and (python[-1][0].isalnum() or python[-1] == ")"):
            python.append("*")
        if token[0].isalpha():
            assert token in names, f"unknown name {token!r} in {expression!r}"
            token = str(names[token])
        python.append(token)
    return int(eval("".join(python), {"__builtins__": {}}))  # digits and + - * / ( ) only


@pytest.mark.parametrize("kwargs", [{}, {"n_particles": 5, "dim": 3, "box_size": 2.0},
                                    {"n_particles": 2}])
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_observation_table_covers_the_observation_exactly(env_id, kwargs):
    """The rows' index ranges, evaluated for the env's n and d, tile 0 .. obs_dim - 1 in order,
    and each row has a unit."""
    env = gym.make(env_id, **kwargs)
    p = env.unwrapped.params
    header, rows = markdown_table(sections(inspect.getdoc(env_class(env_id)))[
        "Observation Space"])
    index_col = column(header, "index", "num")
    unit_col = column(header, "unit")
    next_index = 0
    for row in rows:
        parts = [part for part in re.split(r"\.\.|–|—", row[index_col]) if part.strip()]
        first = _evaluate_index(parts[0], p.n_particles, p.dim)
        last = _evaluate_index(parts[-1], p.n_particles, p.dim)
        assert first == next_index, (row, first, next_index)
        assert last >= first, row
        assert row[unit_col], f"row without unit: {row}"
        next_index = last + 1
    assert next_index == env.observation_space.shape[0]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_rewards_section_names_the_reward_arguments_and_info_terms(env_id):
    """The reward formula is written with the argument names: every ``*_weight`` argument
    appears in it, and so does every ``reward_*`` term the info reports."""
    cls = env_class(env_id)
    text = sections(inspect.getdoc(cls))["Rewards"]
    weights = [name for name in real_arguments(cls) if "weight" in name]
    assert weights, "no reward weight arguments found"
    assert [w for w in weights if w not in text] == []
    env = gym.make(env_id)
    env.reset(seed=0)
    *_, info = env.step(env.action_space.sample())
    terms = [key for key in info if key.startswith("reward_")]
    assert terms and [t for t in terms if t not in text] == []
    assert [key for key in info if key not in text] == [], "info keys not documented"


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_episode_end_states_the_registered_time_limit(env_id):
    text = sections(inspect.getdoc(env_class(env_id)))["Episode End"]
    limit = gym.spec(env_id).max_episode_steps
    assert re.search(rf"\b{limit}\b", text), f"max_episode_steps = {limit} not stated"
