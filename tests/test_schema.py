"""The JSON Schemas of problem, scenario and study files (issue 24, item 4): current with the
loaders' own key tables, valid, passed by every shipped file, and failing a bad file at the key the
loader names."""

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
SCENARIOS = sorted(p.name for p in SHIPPED_SCHEMA.parent.glob("*scenario*.toml"))
STUDIES = sorted(p.name for p in SHIPPED_SCHEMA.parent.glob("studies/*.toml"))


@pytest.fixture(scope="module")
def validator():
    schema = json.loads(SHIPPED_SCHEMA.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def test_the_shipped_schema_is_the_generated_one():
    assert json.loads(SHIPPED_SCHEMA.read_text()) == problem_schema(), \
        "regenerate: occtoolbox schema problem > problems/problem.schema.json"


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


# ---------------------------------------------------------------- scenario and study files
def _validator(kind: str):
    schema = json.loads(path(f"{kind}.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@pytest.mark.parametrize("kind", ["problem", "scenario", "study"])
def test_occtoolbox_schema_prints_the_shipped_file(kind, capsys):
    from occtoolbox.cli import main

    assert main(["schema", kind]) == 0
    assert capsys.readouterr().out == path(f"{kind}.schema.json").read_text(), \
        f"regenerate: occtoolbox schema {kind} > problems/{kind}.schema.json"


@pytest.mark.parametrize("kind, name, line", [
    *[("scenario", n, "#:schema ./scenario.schema.json") for n in SCENARIOS],
    *[("study", n, "#:schema ../study.schema.json") for n in STUDIES]])
def test_every_shipped_scenario_and_study_file_passes(kind, name, line):
    file = SHIPPED_SCHEMA.parent / ("studies/" + name if kind == "study" else name)
    text = file.read_text()
    assert text.splitlines()[0] == line  # editors find the schema
    errors = [e.message for e in _validator(kind).iter_errors(tomllib.loads(text))]
    assert not errors, errors


def test_each_schema_refuses_the_other_kinds():
    problem = tomllib.loads(path("multi_vehicle_intercept.toml").read_text())
    scenario = tomllib.loads(path("five_vehicle_scenario.toml").read_text())
    study = tomllib.loads((SHIPPED_SCHEMA.parent / "studies" / "p_sweep.toml").read_text())
    for kind, others in (("scenario", (problem, study)), ("study", (problem, scenario))):
        assert all(list(_validator(kind).iter_errors(o)) for o in others), kind


def _toml(data: dict) -> str:
    """TOML of the small files below: scalars and lists, then tables, then arrays of tables."""
    def value(v):
        return str(v).lower() if isinstance(v, bool) else json.dumps(v)

    def tables(v):
        return isinstance(v, list) and bool(v) and isinstance(v[0], dict)

    lines = [f"{k} = {value(v)}" for k, v in data.items() if not isinstance(v, dict) and not tables(v)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += [f"[{k}]", *(f'"{kk}" = {value(vv)}' for kk, vv in v.items())]
        elif tables(v):
            for entry in v:
                lines += [f"[[{k}]]", *(f"{kk} = {value(vv)}" for kk, vv in entry.items())]
    return "\n".join(lines) + "\n"


SCENARIO = {"problem": "p.toml", "pursuer": {"x": 0.0, "y": 0.0, "heading_deg": 0.0},
            "vehicle": [{"x": 100.0, "y": 0.0, "heading_deg": 90.0}]}
STUDY = {"name": "s", "base": str(path("five_vehicle_scenario.toml")), "draws": 2, "runs": 10,
         "axes": {"p": [0.05, 0.1]}}
BASES = {"scenario": SCENARIO, "study": STUDY}


def _load(kind: str, file):
    from occtoolbox.intercept import load_scenario
    from occtoolbox.intercept.study import load_study

    return {"scenario": load_scenario, "study": load_study}[kind](file)


@pytest.mark.parametrize("kind, edit, where, key", [
    ("scenario", {"vehicles": 3}, [], None),
    ("scenario", {"switching": {"p": 1.5}}, ["switching", "p"], "switching.p"),
    ("scenario", {"simulation": {"lookup": "cubic"}}, ["simulation", "lookup"], "simulation.lookup"),
    ("scenario", {"simulation": {"runs": 0}}, ["simulation", "runs"], "simulation.runs"),
    ("scenario", {"simulation": {"steering_tau": 0.0}}, ["simulation", "steering_tau"],
     "simulation.steering_tau"),
    ("scenario", {"switching": {"enabled": "yes"}}, ["switching", "enabled"], "switching.enabled"),
    ("scenario", {"vehicle": [{"x": 100.0, "y": 0.0}]}, ["vehicle", 0], "vehicle[0].heading_deg"),
    ("scenario", {"pursuer": {"x": 0.0, "y": 0.0, "heading_deg": 0.0, "speed": 1.0}}, ["pursuer"],
     "pursuer.speed"),
    ("study", {"cells": 4}, [], None),
    ("study", {"draws": 0}, ["draws"], "draws"),
    ("study", {"runs": 1}, ["runs"], "runs"),
    ("study", {"name": "a/../b"}, ["name"], "name"),
    ("study", {"axes": {"p": [1.5]}}, ["axes", "p"], "axes.p"),
    ("study", {"axes": {"lookup": ["cubic"]}}, ["axes", "lookup"], "axes.lookup"),
    ("study", {"axes": {"dt": [0.0]}}, ["axes", "dt"], "axes.dt"),
    ("study", {"axes": {"speed": [1.0]}}, ["axes"], "axes.speed"),
    ("study", {"axes": {"parameters.v_G": []}}, ["axes", "parameters.v_G"], "axes.parameters.v_G"),
])
def test_a_bad_scenario_or_study_fails_the_schema_where_the_loader_refuses_it(tmp_path, kind, edit,
                                                                               where, key):
    (tmp_path / "p.toml").write_text("")  # the scenario loader checks only that the file exists
    data = {**BASES[kind], **edit}
    errors = list(_validator(kind).iter_errors(data))
    assert errors and any(list(e.absolute_path)[:len(where)] == where for e in errors), \
        [(list(e.absolute_path), e.message) for e in errors]
    (tmp_path / "s.toml").write_text(_toml(data))
    assert tomllib.loads((tmp_path / "s.toml").read_text()) == data
    with pytest.raises(ProblemFileError) as refused:
        _load(kind, tmp_path / "s.toml")
    assert (f"'{key}" if key else "unknown key") in str(refused.value), str(refused.value)


def test_an_unknown_kind_of_file_is_refused_by_name(capsys):
    from occtoolbox.cli import main

    with pytest.raises(SystemExit) as refused:
        main(["schema", "fleet"])
    assert refused.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'fleet'" in err and "problem" in err and "study" in err
