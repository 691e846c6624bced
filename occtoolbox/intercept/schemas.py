"""JSON Schemas of the application's files, scenario and study, beside the problem file's
(:mod:`occtoolbox.definition.schema`), built the same way: from the loaders' own tables of keys
and choices, so that the schema and the loader cannot drift apart.

``problems/scenario.schema.json`` and ``problems/study.schema.json`` are their output
(``occtoolbox schema scenario`` and ``occtoolbox schema study`` print them; ``tests/test_schema.py``
checks that the shipped ones are current). The loaders stay the judges: they also check that the
files they name exist and what a distribution's bounds allow.
"""

from __future__ import annotations

from occtoolbox.definition.schema import DRAFT, NUMBER, POSITIVE, SCHEMA_URL, object_schema
from occtoolbox.solving.segment import LOOKUPS

from . import scenario, study

FILE = {"type": "string", "minLength": 1, "description": "a file, relative to this one"}
NATURAL = {"type": "integer", "minimum": 0}


def _pose(extra: dict | None = None, keys: set[str] = scenario.POSE_KEYS) -> dict:
    return object_schema({"x": NUMBER, "y": NUMBER,
                          "heading_deg": {**NUMBER, "description": "degrees, 0 = east"},
                          **(extra or {})}, keys, tuple(sorted(scenario.POSE_KEYS)))


def scenario_schema() -> dict:
    """The JSON Schema (draft 2020-12) of a scenario file, as plain data."""
    switching = object_schema({
        "p": {"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 1,
              "description": "Theorem 1's p: switch when U of another vehicle is below p times "
                             "the current one's"},
        "threshold": {**POSITIVE, "description": "Theorem 1(b): switch only past this margin"},
        "enabled": {"type": "boolean", "description": "false: keep the first choice"},
    }, scenario.SWITCHING_KEYS)
    simulation = object_schema({
        "dt": POSITIVE, "max_time": POSITIVE,
        "runs": {"type": "integer", "minimum": 1}, "seed": NATURAL,
        "lookup": {"enum": list(LOOKUPS)},
        "steering_tau": {**POSITIVE, "description": "every vehicle steers with an "
                         "Ornstein-Uhlenbeck turn rate of this correlation time, sigma_omega = "
                         "sigma / steering_tau (the same long-run heading diffusion), whatever its "
                         "segment models"},
    }, scenario.SIMULATION_KEYS)
    vehicle = _pose({"problem": {**FILE, "description": "this vehicle's own segment problem "
                                 "file, relative to this one"}}, scenario.VEHICLE_KEYS)
    properties = {
        "problem": {**FILE, "description": "the segment problem file of every vehicle that names "
                    "none of its own, relative to this one"},
        "description": {"type": "string"},
        "pursuer": _pose(),
        "vehicle": {"type": "array", "minItems": 1, "items": vehicle},
        "switching": switching, "simulation": simulation,
    }
    top = object_schema(properties, scenario.SCENARIO_KEYS, ("pursuer", "vehicle"),
                        # a shared problem, or one per vehicle
                        anyOf=[{"required": ["problem"]},
                               {"properties": {"vehicle": {"items": {"required": ["problem"]}}}}])
    return {"$schema": DRAFT, "$id": SCHEMA_URL.format("scenario"),
            "title": "occtoolbox scenario file",
            "description": "A pursuer and N ground vehicles, each with its segment problem, and "
                           "the switching rule (docs/problem-files.md, 'Scenario files').", **top}


def study_schema() -> dict:
    """The JSON Schema (draft 2020-12) of a study file, as plain data."""
    distribution = {"anyOf": [
        NUMBER,
        {"type": "object", "additionalProperties": False, "minProperties": 1, "maxProperties": 1,
         "properties": {"uniform": {"type": "array", "items": NUMBER, "minItems": 2, "maxItems": 2,
                                    "description": "[lo, hi]"},
                        "fixed": NUMBER}}],
        "description": "a number, {uniform = [lo, hi]} or {fixed = value}"}
    if set(study.DISTRIBUTIONS) != {"uniform", "fixed"}:  # pragma: no cover - keep in step
        raise AssertionError("study schema lacks a distribution")
    pose = {k: distribution for k in sorted(study.VEHICLE_KEYS)}
    draws = object_schema({
        "vehicles": {"type": "integer", "minimum": 1},
        **pose,
        "conditions": {"type": "array", "items": {"enum": list(study.CONDITIONS)}},
        "vehicle": {"type": "array", "items": object_schema(pose, study.VEHICLE_KEYS),
                    "description": "per vehicle, in order: what differs from [scenario]"},
    }, study.SCENARIO_KEYS, ("vehicles",))

    def values(items: dict) -> dict:
        return {"type": "array", "minItems": 1, "items": items}

    plain = {
        "p": values({"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 1}),
        "threshold": values({"type": "number", "minimum": 0}),
        "lookup": values({"enum": list(LOOKUPS)}),
        "dt": values(POSITIVE),
        "vehicles": values({"type": "integer", "minimum": 1}),
    }
    parameter = values({"anyOf": [NUMBER, {"type": "string"}]})
    axes = object_schema(
        {**plain, "parameters": {"type": "object", "additionalProperties": parameter,
                                 "description": "parameters.NAME = [...] unquoted"}},
        study.PLAIN_AXES | {"parameters"},
        patternProperties={r"^parameters\.[A-Za-z_][A-Za-z0-9_]*$": parameter},
        description="the swept axes: each cell of the study is one value of each")
    properties = {
        "name": {"type": "string", "pattern": f"^{study.NAME_PATTERN.pattern}$",
                 "description": "names the default output folder, occtoolbox-study-NAME"},
        "description": {"type": "string"},
        "base": {**FILE, "description": "the base scenario file, relative to this one"},
        "draws": {"type": "integer", "minimum": 1}, "runs": {"type": "integer", "minimum": 2},
        "seed": NATURAL, "axes": axes, "scenario": draws,
    }
    top = object_schema(properties, study.STUDY_KEYS, ("base",))
    return {"$schema": DRAFT, "$id": SCHEMA_URL.format("study"),
            "title": "occtoolbox study file",
            "description": "A sweep of scenarios, with switching and without, over axes of cells "
                           "(docs/switching.md, 'Studies').", **top}
