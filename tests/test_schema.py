"""The JSON Schema of problem files (issue 24, item 4): current with the loader's own key tables,
valid, passed by every shipped problem file, and failing a bad file at the key the loader names."""

from __future__ import annotations

import json
import tomllib

import pytest

from occtoolbox.definition.problem_file import problem_from_dict
from occtoolbox.definition.schema import problem_schema
from occtoolbox.errors import ProblemFileError
from occtoolbox.problems import path

jsonschema = pytest.importorskip("jsonschema", reason="the schema tests need jsonschema (test extra)")

SHIPPED_SCHEMA = path("problem.schema.json")
PROBLEMS = sorted(p.name for p in SHIPPED_SCHEMA.parent.glob("*.toml") if "scenario" not in p.name)


@pytest.fixture(scope="module")
def validator():
    schema = json.loads(SHIPPED_SCHEMA.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def test_the_shipped_schema_is_the_generated_one():
    assert json.loads(SHIPPED_SCHEMA.read_text()) == problem_schema(), \
        "regenerate: python -m occtoolbox.definition.schema > problems/problem.schema.json"


@pytest.mark.parametrize("name", PROBLEMS)
def test_every_shipped_problem_file_passes(validator, name):
    text = path(name).read_text()
    assert text.startswith("#:schema ./problem.schema.json\n")  # editors find the schema
    errors = [e.message for e in validator.iter_errors(tomllib.loads(text))]
    assert not errors, errors


def test_a_scenario_file_is_not_a_problem_file(validator):
    data = tomllib.loads(path("five_vehicle_scenario.toml").read_text())
    assert list(validator.iter_errors(data))


BASE = {"axis": [{"name": "x", "lo": 0.0, "hi": 1.0, "n": 11}],
        "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 3}],
        "drift": {"x": "u"}, "target": {"x": [0.9, 1.0]}}


@pytest.mark.parametrize("edit, where, key", [
    ({"axes": []}, [], None),
    ({"control": [{**BASE["control"][0], "periodic": "yes"}]}, ["control", 0, "periodic"],
     "control[0].periodic"),
    ({"scheme": {"accuracy": "precise"}}, ["scheme", "accuracy"], "scheme.accuracy"),
    ({"solver": {"bk_margin": "manual"}}, ["solver", "bk_margin"], "solver.bk_margin"),
    ({"axis": [{"name": "x", "lo": 0.0, "hi": 1.0}]}, ["axis", 0], "axis[0]"),
    ({"costs": {"discount": -1.0}}, ["costs", "discount"], "costs.discount"),
])
def test_a_bad_file_fails_the_schema_where_the_loader_refuses_it(validator, edit, where, key):
    data = {**BASE, **edit}
    errors = list(validator.iter_errors(data))
    assert errors and any(list(e.absolute_path) == where for e in errors), \
        [(list(e.absolute_path), e.message) for e in errors]
    with pytest.raises(ProblemFileError) as refused:
        problem_from_dict(data)
    assert key is None or f"'{key}" in str(refused.value), str(refused.value)
    assert key is not None or "unknown key" in str(refused.value)


def test_a_file_that_extends_another_needs_no_axes_of_its_own(validator):
    assert not list(validator.iter_errors({"extends": "multi_vehicle_intercept.toml",
                                           "parameters": {"v_G": 0.7}}))
    assert list(validator.iter_errors({"parameters": {"v_G": 0.7}}))
