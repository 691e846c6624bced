"""A JSON Schema of problem files, so that an editor checks a file as it is typed.

:func:`problem_schema` builds it from the loader's own tables of keys and choices
(:mod:`occtoolbox.definition.problem_file`), so the two cannot drift apart;
``problems/problem.schema.json`` is its output, shipped beside the problem files
(``tests/test_schema.py`` checks that it is current).
An editor with a TOML language server (Even Better TOML / Taplo) reads a first line such as
``#:schema ./problem.schema.json``. The loader stays the judge: it also checks what a schema
cannot, such as expressions, names that shadow one another and the grid's size.

    occtoolbox schema problem > problems/problem.schema.json
"""

from __future__ import annotations

import json

from occtoolbox.definition.grid import UNITS
from occtoolbox.definition.problem import AUTO_MARGIN, GENERATORS, LOOKUPS
from occtoolbox.definition.problem_file import (
    ACCURACY_PRESETS,
    AXIS_KEYS,
    CONTROL_KEYS,
    COST_KEYS,
    SCHEME_KEYS,
    SOLVER_KEYS,
    TOP_KEYS,
)
from occtoolbox.definition.scheme import MAX_COURANTS, PRECISIONS, SCHEME_NAMES, STORAGES

SCHEMA_URL = "https://occtoolbox.example/{}.schema.json"
SCHEMA_ID = SCHEMA_URL.format("problem")
DRAFT = "https://json-schema.org/draft/2020-12/schema"
NUMBER = {"type": "number"}
POSITIVE = {"type": "number", "exclusiveMinimum": 0}
INTERVAL = {"type": "array", "items": NUMBER, "minItems": 2, "maxItems": 2,
            "description": "[lo, hi] in the axis' units"}
EXPRESSION = {"anyOf": [NUMBER, {"type": "string"}],
              "description": "a number, or an expression of the axes, controls and parameters"}
IDENTIFIER = {"type": "string", "pattern": "^[A-Za-z_][A-Za-z0-9_]*$"}


def object_schema(properties: dict, keys: set[str], required: tuple[str, ...] = (), **extra) -> dict:
    """A table with exactly the loader's ``keys``, each described in ``properties``."""
    missing = keys - set(properties)
    if missing:  # pragma: no cover - a key added to the loader needs its schema here
        raise AssertionError(f"schema lacks {sorted(missing)}")
    return {"type": "object", "additionalProperties": False, "properties": properties,
            **({"required": list(required)} if required else {}), **extra}


def problem_schema() -> dict:
    """The JSON Schema (draft 2020-12) of a problem file, as plain data."""
    axis = object_schema({
        "name": IDENTIFIER, "lo": NUMBER, "hi": NUMBER,
        "n": {"type": "integer", "minimum": 2, "description": "number of grid points"},
        "step": {**POSITIVE, "description": "grid step, in the axis' units (instead of n)"},
        "periodic": {"type": "boolean", "description": "hi wraps to lo (an angle)"},
        "units": {"enum": sorted(UNITS), "description": "'deg' axes are written in degrees"},
        "grade": {"type": "object", "additionalProperties": False,
                  "required": ["centre", "width"],
                  "properties": {"centre": NUMBER, "width": POSITIVE},
                  "description": "nodes crowded toward centre: the uniform grid of "
                                 "asinh((x - centre) / width); bounded axes without units, n given"},
    }, AXIS_KEYS, ("name", "lo", "hi"),
        anyOf=[{"required": ["n"]}, {"required": ["step"]}])
    control = object_schema({
        "name": IDENTIFIER, "lo": NUMBER, "hi": NUMBER,
        "n": {"type": "integer", "minimum": 1, "description": "evenly spaced values in [lo, hi]"},
        "periodic": {"type": "boolean", "description": "an angle in radians: linear lookups "
                     "interpolate it along the shorter arc"},
    }, CONTROL_KEYS, ("name", "lo", "hi", "n"))
    one_side = {"type": "object", "minProperties": 1, "maxProperties": 1,
                "properties": {"le": NUMBER, "ge": NUMBER}, "additionalProperties": False}
    costs = object_schema({
        "running": {**EXPRESSION, "description": "cost per unit time; 1 is minimum time"},
        "penalty": {**NUMBER, "description": "M, paid on entering the avoid set"},
        "discount": {"type": "number", "minimum": 0, "description": "beta; > 0 needs no target"},
    }, COST_KEYS)
    margin = {"anyOf": [{"const": AUTO_MARGIN},
                        {"type": "object", "additionalProperties": {
                            "type": "array", "items": {"type": "number", "minimum": 0},
                            "minItems": 2, "maxItems": 2}}],
              "description": "'auto', or { axis = [below, above] } in the axis' units"}
    solver = object_schema({
        "hjb": {"type": "string", "description": "a registered HJB backend, e.g. 'mca-pi'"},
        "bk": {"enum": ["kolmogorov", "kolmogorov-richardson", "kolmogorov-otf",
                         "kolmogorov-otf-gmres"]},
        "tol": POSITIVE, "bk_tol": POSITIVE,
        "max_iterations": {"type": "integer", "minimum": 1},
        "bk_margin": margin,
        "lookup": {"enum": list(LOOKUPS), "description": "how the controller is flown, whose U "
                   "is computed: 'nearest' node or 'linear' interpolation of the controls "
                   "(the accurate preset of a noisy problem: 'linear')"},
    }, SOLVER_KEYS)
    scheme = object_schema({
        "accuracy": {"enum": list(ACCURACY_PRESETS)},
        "name": {"enum": list(SCHEME_NAMES)},
        "courant": POSITIVE, "max_step": POSITIVE,
        "courants": {"type": "array", "items": {"type": "number", "exclusiveMinimum": 0,
                                                "maximum": 50},
                     "minItems": 1, "maxItems": MAX_COURANTS,
                     "description": "several step lengths: every control held for each, the HJB "
                                    "picks (semi-lagrangian, stored)"},
        "substeps": {"type": "integer", "minimum": 1},
        "precision": {"enum": list(PRECISIONS)},
        "storage": {"enum": list(STORAGES), "description": "'on-the-fly' computes the upwind "
                    "chain's transitions in every sweep instead of storing them: ~60 bytes a state"},
    }, SCHEME_KEYS)
    properties = {
        "extends": {"type": "string", "description": "another problem file, relative to this one, "
                    "whose keys this file's override (tables merge, arrays replace)"},
        "name": {"type": "string"}, "description": {"type": "string"},
        "generator": {"enum": list(GENERATORS)},
        "parameters": {"type": "object", "propertyNames": IDENTIFIER,
                       "additionalProperties": EXPRESSION},
        "axis": {"type": "array", "minItems": 1, "items": axis},
        "control": {"type": "array", "minItems": 1, "items": control},
        "drift": {"type": "object", "additionalProperties": EXPRESSION,
                  "description": "one expression per axis"},
        "diffusion": {"type": "object", "additionalProperties": EXPRESSION,
                      "description": "the diagonal of g, >= 0; missing axes have none"},
        "target": {"type": "object", "additionalProperties": INTERVAL,
                   "description": "a closed box: axis = [lo, hi]; unnamed axes are free"},
        "avoid": {"type": "array", "items": {
            "type": "object", "minProperties": 1,
            "additionalProperties": {"anyOf": [INTERVAL, one_side]}}},
        "costs": costs, "solver": solver, "scheme": scheme,
    }
    top = object_schema(properties, TOP_KEYS | {"extends"},
                 # a file that extends another may leave these to it
                 **{"if": {"not": {"required": ["extends"]}},
                    "then": {"required": ["axis", "control", "drift"]}})
    return {"$schema": DRAFT, "$id": SCHEMA_ID,
            "title": "occtoolbox problem file",
            "description": "A segment problem: dx = f(x, u) dt + g(x, u) dw on a grid, with a "
                           "target box and an avoid set (docs/problem-files.md).", **top}


def to_json(schema: dict) -> str:
    """The text of a shipped ``*.schema.json`` file."""
    return json.dumps(schema, indent=2, sort_keys=False) + "\n"


def main() -> None:
    print(to_json(problem_schema()), end="")


if __name__ == "__main__":
    main()
