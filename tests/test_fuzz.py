"""Property-based fuzzing: generated expressions, states, problem and scenario files and controller
metadata either work or raise an occtoolbox.errors type, never anything else.

The default suite runs 520 examples in all; ``-m slow`` runs the same properties with 10,500.
"""

from __future__ import annotations

import copy
import json
import math
import tempfile
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from occtoolbox import OcctError, SegmentController, load_problem, problem_from_dict, solve_segment
from occtoolbox.expressions import FUNCTIONS, parse
from occtoolbox.grid import Axis, Grid
from occtoolbox.intercept import load_scenario
from occtoolbox.segment import _digest

PROBLEM = """
name = "b"
[parameters]
mu = 0.5
sigma = "1.0 + 0*pi"
[[axis]]
name = "x"
lo = 0.0
hi = 2.0
n = 11
[[axis]]
name = "th"
lo = -180
hi = 180
step = 90
periodic = true
units = "deg"
[[control]]
name = "u"
lo = -0.5
hi = 0.5
n = 3
[drift]
x = "mu + u"
th = "0"
[diffusion]
x = "sigma"
th = "0.1"
[target]
x = [1.8, 2.0]
[[avoid]]
x = { le = 0.1 }
[costs]
running = 1
penalty = 10
[solver]
tol = 1e-6
"""

SCENARIO = """
problem = "p.toml"
[pursuer]
x = 0.0
y = 0.0
heading_deg = 0.0
[[vehicle]]
x = 50.0
y = 0.0
heading_deg = 90.0
[switching]
p = 0.05
[simulation]
dt = 1.0
runs = 10
seed = 1
"""

TOKENS = ["x", "y", "u", "pi", "1", "2.5", "1e308", "0", "-", "+", "*", "/", "**", "(", ")", ",", " ",
          *FUNCTIONS, "__import__", ".", "[", "]", "lambda", ":", "'", "=", "<", "if", "nan", "1e999"]
expressions = st.one_of(st.lists(st.sampled_from(TOKENS), max_size=25).map("".join),
                        st.text(max_size=40))
scalars = st.one_of(st.none(), st.booleans(), st.integers(-5, 300), st.sampled_from([10**12, -10**12]),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12), expressions)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.text(max_size=8), inner,
                                                                       max_size=4)), max_leaves=8)


def _paths(obj, prefix=()):
    """Every key path of a nested dict/list document."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, (*prefix, i))


@st.composite
def mutated(draw, document: dict):
    """The document with 1-3 random edits: a value replaced, a key deleted or a key added."""
    doc = copy.deepcopy(document)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(doc) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        node = doc
        for k in path[:-1]:
            node = node[k]
        action = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        if action == "replace":
            node[path[-1]] = draw(values)
        elif action == "delete":
            del node[path[-1]]
        elif isinstance(node, dict):
            node[draw(st.text(max_size=8))] = draw(values)
        else:
            node.append(draw(values))
    return doc


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return '""'


def to_toml(doc: dict) -> str:
    """A TOML text for a mutated document (None becomes the empty string; tables become inline)."""
    return "\n".join(f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in doc.items()
                     if v is not None) + "\n"


# ---------------------------------------------------------------- properties
def expression_property(source):
    try:
        expr = parse(source, ["x", "y", "u"])
    except OcctError:
        return
    env = {"x": np.linspace(-1, 1, 4), "y": 0.5, "u": np.array([0.1])}
    expr.evaluate(env)  # must not raise: non-finite results are reported by the callers


GRID = Grid((Axis.from_units("r", 5, 204, n=10), Axis.from_units("phi", -180, 180, step=45,
                                                                  periodic=True, units="deg")))


def state_property(text):
    try:
        x = GRID.parse_state(text)
    except OcctError:
        return
    assert np.all(np.isfinite(x))
    GRID.nearest_index(x)
    GRID.interpolate(np.zeros(GRID.size), x)


BASE = tomllib.loads(PROBLEM)


def problem_property(doc):
    try:
        problem = problem_from_dict(doc, "fuzz.toml")
    except OcctError:
        return
    assert problem.grid.size >= 1


def _load_or_refuse(load, doc, name: str, beside: str | None = None) -> None:
    """Write ``doc`` as TOML (with the base problem file beside it, if asked) and load it: a
    refusal must be an OcctError, anything else fails the property."""
    with tempfile.TemporaryDirectory() as folder:
        if beside is not None:
            (Path(folder) / "p.toml").write_text(beside)
        f = Path(folder) / name
        f.write_text(to_toml(doc))
        try:
            load(f)
        except OcctError:
            pass


def problem_text_property(doc):
    _load_or_refuse(load_problem, doc, "p.toml")


SCENARIO_BASE = tomllib.loads(SCENARIO)


def scenario_property(doc):
    _load_or_refuse(load_scenario, doc, "s.toml", beside=PROBLEM)


_SAVED: dict = {}


def _saved_controller() -> bytes:
    if "bytes" not in _SAVED:
        controller, hjb, bk = solve_segment(problem_from_dict(BASE, "fuzz.toml"))
        assert hjb.success and bk.success
        with tempfile.TemporaryDirectory() as folder:
            f = controller.save(Path(folder) / "c.npz")
            _SAVED["bytes"] = f.read_bytes()
            with np.load(f) as data:
                _SAVED["arrays"] = {k: data[k].copy() for k in data.files}
    return _SAVED["bytes"]


def metadata_property(meta, redigest):
    _saved_controller()
    arrays = dict(_SAVED["arrays"])
    if redigest:
        try:
            meta["digest"] = _digest(meta, arrays)
        except (ValueError, TypeError, AttributeError, RecursionError):
            pass
    try:
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    except (ValueError, TypeError):
        return
    with tempfile.TemporaryDirectory() as folder:
        f = Path(folder) / "c.npz"
        np.savez_compressed(f, **arrays)
        try:
            SegmentController.load(f)
        except OcctError:
            pass


def _meta_documents():
    _saved_controller()
    return json.loads(_SAVED["arrays"]["meta"].tobytes())


# ---------------------------------------------------------------- the same properties, two sizes
FAST = dict(deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)


def _cases(examples: dict):
    """(name, test) pairs for a dict of example counts per property."""
    meta_base = None

    def meta_strategy():
        nonlocal meta_base
        meta_base = meta_base or _meta_documents()
        return st.tuples(mutated(meta_base), st.booleans())

    return {
        "expressions": (given(expressions), expression_property, examples["expressions"]),
        "states": (given(st.one_of(expressions, st.text(max_size=30),
                                   st.builds(lambda a, b: f"r={a},phi={b}", scalars, scalars))),
                   state_property, examples["states"]),
        "problem dicts": (given(mutated(BASE)), problem_property, examples["problems"]),
        "problem files": (given(mutated(BASE)), problem_text_property, examples["files"]),
        "scenario files": (given(mutated(SCENARIO_BASE)), scenario_property, examples["files"]),
        "controller metadata": (None, metadata_property, examples["metadata"], meta_strategy),
    }


DEFAULT = {"expressions": 150, "states": 120, "problems": 100, "files": 50, "metadata": 50}
SLOW = {"expressions": 3000, "states": 2500, "problems": 2000, "files": 1000, "metadata": 1000}
assert sum(DEFAULT.values()) + DEFAULT["files"] == 520
assert sum(SLOW.values()) + SLOW["files"] == 10_500


def _run(name: str, examples: dict) -> None:
    case = _cases(examples)[name]
    if name == "controller metadata":
        _, prop, n, strategy = case

        @settings(max_examples=n, **FAST)
        @given(strategy())
        def test(pair):
            prop(*pair)
    else:
        decorator, prop, n = case

        @settings(max_examples=n, **FAST)
        @decorator
        def test(value):
            prop(value)
    test()


NAMES = ["expressions", "states", "problem dicts", "problem files", "scenario files",
         "controller metadata"]


@pytest.mark.parametrize("name", NAMES)
def test_fuzz(name):
    _run(name, DEFAULT)


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_fuzz_slow(name):
    _run(name, SLOW)
