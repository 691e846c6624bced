"""Problem-definition files (TOML). See docs/problem-files.md for the format.

Every mistake raises :class:`~occtoolbox.errors.ProblemFileError` naming the file, the key and the fix.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

import numpy as np

from occtoolbox.definition.dynamics import SDE, ControlSet
from occtoolbox.definition.expressions import RESERVED, ExpressionError, parse
from occtoolbox.definition.grid import Axis, Grid, check_name, check_units
from occtoolbox.definition.problem import (
    AUTO_MARGIN,
    GENERATORS,
    LOOKUPS,
    Costs,
    SegmentProblem,
    SolverSettings,
    check_resources,
)
from occtoolbox.definition.scheme import PRECISIONS, SCHEME_NAMES, STORAGES, Scheme
from occtoolbox.definition.sets import Box, HalfSpace
from occtoolbox.errors import ArgumentError, OcctError, ProblemFileError

#: Deepest chain of problem files that extend one another.
MAX_EXTENDS = 8
#: Largest problem or scenario file read, in bytes: real files are a few KB.
MAX_FILE_BYTES = 1_000_000

TOP_KEYS = {
    "name", "description", "generator", "parameters", "axis", "control", "drift", "diffusion",
    "target", "avoid", "costs", "solver", "scheme",
}
AXIS_KEYS = {"name", "lo", "hi", "n", "step", "periodic", "units", "grade"}
GRADE_KEYS = {"centre", "width"}
CONTROL_KEYS = {"name", "lo", "hi", "n", "periodic"}
COST_KEYS = {"running", "penalty", "discount"}
SOLVER_KEYS = {"hjb", "bk", "tol", "bk_tol", "max_iterations", "bk_margin", "lookup"}
SCHEME_KEYS = {"accuracy", "name", "courant", "courants", "max_step", "substeps", "precision",
               "storage"}
#: The backends of an on-the-fly chain, unless ``[solver]`` names others (which are then checked
#: against the storage, and refused by name if they need stored arrays).
ON_THE_FLY_SOLVERS = {"hjb": "mca-mpi-otf", "bk": "kolmogorov-otf"}

#: ``[scheme] accuracy``: the keys each preset sets, unless the file sets them itself. A file that
#: names neither an accuracy nor a scheme gets ``"accurate"``; one that names only its scheme gets
#: that scheme with the library's defaults (the paper file names ``upwind``).
ACCURACY_PRESETS = {
    # semi-Lagrangian (far less numerical diffusion), U from two grids extrapolated, U computed
    # beyond the edges the flown paths cross, found from the policy, and the controller flown with
    # its controls interpolated, whose U the extrapolation gets right (docs/problem-files.md,
    # "Accuracy")
    "accurate": ({"name": "semi-lagrangian", "courant": 1.5},
                 {"bk": "kolmogorov-richardson", "bk_margin": AUTO_MARGIN, "lookup": "linear"}),
    # the paper's upwind chain and U on one grid: several times cheaper, biased by the numerical
    # diffusion (docs/validation.md)
    "fast": ({"name": "upwind"}, {"bk": "kolmogorov"}),
}
DEFAULT_ACCURACY = "accurate"
#: The accurate preset's U backend, and the one it takes instead for a deterministic problem (no
#: noise anywhere). With sigma = 0 the fine grid of kolmogorov-richardson flies the coarse grid's
#: policy, which is not optimal there, so the extrapolation adds error: on a boat in a current
#: (tests/test_deterministic.py) U was within 2% of the exact minimum time at 79% of random states
#: extrapolated and 95% on one grid.
DETERMINISTIC_BK = ("kolmogorov-richardson", "kolmogorov")
#: The lookup a deterministic problem of the accurate preset is flown with: one grid's U needs no
#: continuous feedback law, and on the boat the nearest node's flight is the closer to U (median
#: bias +0.15% and +0.11% against +0.62% and +0.52% interpolated, docs/validation.md).
DETERMINISTIC_LOOKUP = "nearest"


def read_toml(path: Path) -> dict:
    """Read a TOML file, turning I/O and syntax errors into one clear message."""
    path = Path(path)
    if path.is_dir():
        raise ProblemFileError(path, None, "is a folder, not a TOML file; give the file inside it")
    if path.is_symlink() and not path.exists():
        raise ProblemFileError(path, None, "is a symbolic link that leads to no file (a loop, or a "
                               "missing target); point it at a TOML file")
    if not path.is_file():
        raise ProblemFileError(path, None, "file not found (or not a regular file); check the path")
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ProblemFileError(path, None, f"file of {size:,} bytes is larger than the "
                                   f"{MAX_FILE_BYTES:,} a problem file may have; is it the right file?")
        with path.open("rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise ProblemFileError(path, None, f"cannot read the file: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProblemFileError(path, None, f"not UTF-8 text (byte {exc.start}); TOML files must be "
                               "UTF-8: save it as UTF-8 without a byte-order mark") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProblemFileError(path, None, f"invalid TOML: {exc}") from None
    except RecursionError:
        raise ProblemFileError(path, None, "invalid TOML: nesting too deep") from None


def check_keys(path, section: str, table: Mapping, allowed: set[str]) -> None:
    """Reject keys outside ``allowed``, naming the first unknown one."""
    extra = sorted(set(table) - allowed)
    if extra:
        key = f"{section}.{extra[0]}" if section else extra[0]
        raise ProblemFileError(path, key, f"unknown key; allowed keys are {sorted(allowed)}")


def number(path, key: str, value, *, positive=False, integer=False, nonnegative=False) -> float:
    """A finite number from a file, or an error naming the key."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ProblemFileError(path, key, f"expected a finite number, got {value!r}")
    if integer and int(value) != value:
        raise ProblemFileError(path, key, f"expected an integer, got {value!r}")
    if positive and value <= 0:
        raise ProblemFileError(path, key, f"must be positive, got {value!r}")
    if nonnegative and value < 0:
        raise ProblemFileError(path, key, f"must be >= 0, got {value!r}")
    return float(value)


def _section(path, data: Mapping, key: str, kind: type, *, required=True):
    if key not in data:
        if required:
            raise ProblemFileError(path, key, f"missing section [{key}]; add it (see docs/problem-files.md)")
        return kind()
    value = data[key]
    if not isinstance(value, kind):
        raise ProblemFileError(path, key, f"expected a {'table' if kind is dict else 'list of tables'}")
    return value


def load_problem(path: str | Path) -> SegmentProblem:
    """Parse a problem file into a :class:`SegmentProblem`."""
    path = Path(path)
    data = read_toml(path)
    return problem_from_dict(data, path)


def problem_from_dict(data: Mapping, path: str | Path = "<dict>") -> SegmentProblem:
    """Build a problem from the parsed contents of a problem file (``path`` is used in messages)."""
    if not isinstance(data, Mapping):
        raise ProblemFileError(path, None, "expected a table of keys (the contents of a TOML file)")
    data = _extended(data, path)
    check_keys(path, "", data, TOP_KEYS)
    generator = data.get("generator", "ito")
    if not isinstance(generator, str) or generator not in GENERATORS:
        raise ProblemFileError(path, "generator", f"must be one of {list(GENERATORS)}, got {generator!r}")
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise ProblemFileError(path, key, f"must be a string, got {data[key]!r}")

    definition = data  # as written: a saved controller parses it again
    data, grades = _graded(path, data)
    params = _parameters(path, _section(path, data, "parameters", dict, required=False))
    grid = _grid(path, _section(path, data, "axis", list), params)
    if grades:
        grid = Grid(tuple(replace(a, grade=grades.get(a.name)) for a in grid.axes))
    controls = _controls(path, _section(path, data, "control", list), grid, params,
                         _storage(path, data))
    names = set(grid.names) | set(controls.names) | set(params)

    drift_table = _section(path, data, "drift", dict)
    diffusion_table = _section(path, data, "diffusion", dict, required=False)
    drift = _field(path, "drift", drift_table, grid, names, required=True)
    diffusion = _field(path, "diffusion", diffusion_table, grid, names, required=False)
    sde = SDE.from_expressions(grid.names, controls.names, drift, diffusion, params)

    costs = _costs(path, _section(path, data, "costs", dict, required=False), names)
    # A discounted problem may have no target (an infinite-horizon cost); otherwise it is required.
    has_target = "target" in data or costs.discount <= 0
    target = _box(path, "target", _section(path, data, "target", dict), grid) if has_target else None
    avoid_entries = data.get("avoid", [])
    if isinstance(avoid_entries, dict):
        avoid_entries = [avoid_entries]
    if not isinstance(avoid_entries, list):
        raise ProblemFileError(path, "avoid", "expected [[avoid]] tables")
    avoid = tuple(_avoid(path, f"avoid[{i}]", e, grid) for i, e in enumerate(avoid_entries))
    solver = _section(path, data, "solver", dict, required=False)
    scheme_table, solver_table = _with_accuracy(
        path, _section(path, data, "scheme", dict, required=False), solver,
        has_target=target is not None)
    settings = _settings(path, solver_table, grid)
    scheme = _scheme(path, scheme_table)

    try:
        problem = SegmentProblem(
            grid, sde, controls, target, avoid, costs, generator, settings,
            name=str(data.get("name", Path(str(path)).stem)), source=str(path), definition=definition,
            scheme=scheme,
        )
    except ArgumentError as exc:
        raise ProblemFileError(path, None, str(exc)) from None
    # an on-the-fly chain checks the diffusion in its own pass, without holding every coordinate
    deterministic = not scheme.on_the_fly and _check_diffusion(path, problem, diffusion_table)
    if deterministic and solver_table.get("bk") == DETERMINISTIC_BK[0] and "bk" not in (solver or {}):
        # the accurate preset's two-grid U assumes an error expansion in h that a deterministic
        # problem's U lacks: there one grid's U is the closer (DETERMINISTIC_BK)
        problem = replace(problem, settings=_settings(
            path, {**solver_table, "bk": DETERMINISTIC_BK[1],
                   "lookup": (solver or {}).get("lookup", DETERMINISTIC_LOOKUP)}, grid))
    if target is not None and (problem.target_mask | problem.avoid_mask).all():
        raise ProblemFileError(path, "avoid", "the avoid set covers every grid state outside the "
                               "target, so no state is left to control; shrink the [[avoid]] entries")
    if target is not None and not problem.target_mask.any():
        raise ProblemFileError(
            path, "target", "the target box contains no grid point; widen it or refine the grid"
        )
    return problem


def _extended(data: Mapping, path, chain: tuple = ()) -> dict:
    """``data`` with its ``extends = "other.toml"`` resolved: the other file's keys, with this file's
    over them. Tables merge key by key, arrays (``[[axis]]``, ``[[avoid]]``, ...) and values replace.
    ``name`` and ``description`` are not inherited: they say which file this is. The other file's
    path is relative to this one's; it may extend a third, up to :data:`MAX_EXTENDS` deep."""
    if "extends" not in data:
        return dict(data)
    base_name = data["extends"]
    if not isinstance(base_name, str) or not base_name.strip():
        raise ProblemFileError(path, "extends", "must be the path of another problem file, relative "
                               f"to this one, e.g. \"multi_vehicle_intercept.toml\"; got {base_name!r}")
    here = Path(str(path)).resolve()
    base_path = (here.parent / base_name).resolve()
    if base_path == here or base_path in chain:
        raise ProblemFileError(path, "extends", f"{base_name} leads back to this file: the files "
                               "extend each other in a cycle; make one of them stand alone")
    if len(chain) >= MAX_EXTENDS:
        raise ProblemFileError(path, "extends", f"more than {MAX_EXTENDS} files extend one another; "
                               "write one of them out in full")
    base = _extended(read_toml(base_path), base_path, (*chain, here))
    for key in ("name", "description"):
        base.pop(key, None)
    return _merge(base, {k: v for k, v in data.items() if k != "extends"})


def _merge(base: Mapping, over: Mapping) -> dict:
    merged = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def _parameters(path, table: Mapping) -> dict[str, float]:
    """The file's parameters as numbers. An expression may use any other parameter, in any order:
    a controller file stores its problem with sorted keys, so a parameter may come back before
    the one it uses. A cycle is refused, naming the parameters in it."""
    for key in table:
        try:
            check_name(key, "parameter")
        except ArgumentError as exc:
            raise ProblemFileError(path, f"parameters.{key}", str(exc)) from None
    params: dict[str, float] = {}
    pending = dict(table)
    while pending:
        done = [key for key, value in pending.items() if _parameter(path, key, value, params, pending)]
        if not done:
            raise ProblemFileError(path, f"parameters.{next(iter(pending))}",
                                   f"the parameters {sorted(pending)} are defined by each other, in "
                                   "a cycle; give one of them a number")
        for key in done:
            del pending[key]
    return {key: params[key] for key in table}


def _parameter(path, key: str, value, params: dict, pending: Mapping) -> bool:
    """Evaluate parameter ``key`` into ``params``; False if it uses one still ``pending``."""
    if not isinstance(value, str):
        params[key] = number(path, f"parameters.{key}", value)
        return True
    try:
        expr = parse(value, params)
    except ExpressionError as exc:
        later = {name: 0.0 for name in pending if name != key}
        try:
            parse(value, {**params, **later})
        except ExpressionError:
            raise ProblemFileError(path, f"parameters.{key}", f"{exc}; a parameter may use other "
                                   "parameters and pi") from None
        return False  # it uses a parameter not evaluated yet
    result = expr.evaluate(params)
    if not (np.ndim(result) == 0 and math.isfinite(float(result))):
        raise ProblemFileError(path, f"parameters.{key}", f"{value!r} evaluates to "
                               f"{float(result)}, not a finite number (overflow or division "
                               "by zero); fix the expression")
    params[key] = float(result)
    return True


def _graded(path, data: dict) -> tuple[dict, dict]:
    """``data`` rewritten in the graded coordinates of the axes that set ``grade`` (with the
    ``grade`` keys removed), and axis name -> ``(centre, width)`` of those axes
    (:mod:`occtoolbox.definition.grading`)."""
    from occtoolbox.definition.grading import GradingError, graded

    entries = data.get("axis")
    if not isinstance(entries, list) or not any(isinstance(e, dict) and "grade" in e
                                                for e in entries):
        return data, {}
    grades, plain = {}, []
    for i, entry in enumerate(entries):
        if not (isinstance(entry, dict) and "grade" in entry):
            plain.append(entry)
            continue
        key = f"axis[{i}].grade"
        spec = entry["grade"]
        if not isinstance(spec, dict):
            raise ProblemFileError(path, key, "expected { centre = ..., width = ... }")
        check_keys(path, key, spec, GRADE_KEYS)
        if set(spec) != GRADE_KEYS:
            raise ProblemFileError(path, key, "give both centre and width: the nodes crowd toward "
                                   "centre, where their spacing is width times that of the "
                                   "uniform grid of asinh((x - centre) / width)")
        grades[entry.get("name")] = (number(path, f"{key}.centre", spec["centre"]),
                                     number(path, f"{key}.width", spec["width"], positive=True))
        plain.append({k: v for k, v in entry.items() if k != "grade"})
    try:
        rewritten, _ = graded({**data, "axis": plain}, grades)
    except GradingError as exc:
        raise ProblemFileError(path, exc.key, exc.reason) from None
    if "name" in data:
        rewritten["name"] = data["name"]
    return rewritten, grades


def _grid(path, entries: list, params: Mapping) -> Grid:
    axes = []
    for i, entry in enumerate(entries):
        key = f"axis[{i}]"
        if not isinstance(entry, dict):
            raise ProblemFileError(path, key, "each [[axis]] must be a table")
        check_keys(path, key, entry, AXIS_KEYS)
        for required in ("name", "lo", "hi"):
            if required not in entry:
                raise ProblemFileError(path, f"{key}.{required}", "missing; every axis needs name, lo, hi "
                                       "and one of n or step")
        name = entry["name"]
        try:
            check_name(name, "axis")
        except ArgumentError as exc:
            raise ProblemFileError(path, f"{key}.name", str(exc)) from None
        try:
            check_units(entry.get("units", ""), f"axis '{name}'")
        except ArgumentError as exc:
            raise ProblemFileError(path, f"{key}.units", str(exc)) from None
        if name in params:
            raise ProblemFileError(path, f"{key}.name", f"axis '{name}' has the name of a parameter, "
                                   "which it would shadow in every expression; rename one of them")
        units = entry.get("units", "")
        lo = number(path, f"{key}.lo", entry["lo"])
        hi = number(path, f"{key}.hi", entry["hi"])
        n = entry.get("n")
        step = entry.get("step")
        if n is not None:
            n = int(number(path, f"{key}.n", n, positive=True, integer=True))
        if step is not None:
            step = number(path, f"{key}.step", step, positive=True)
        periodic = entry.get("periodic", False)
        if not isinstance(periodic, bool):
            raise ProblemFileError(path, f"{key}.periodic", "must be true or false")
        try:
            axes.append(Axis.from_units(name, lo, hi, n=n, step=step, periodic=periodic,
                                        units=units))
        except ArgumentError as exc:
            raise ProblemFileError(path, f"{key} ({entry['name']})", str(exc)) from None
    if not axes:
        raise ProblemFileError(path, "axis", "at least one [[axis]] is required")
    try:
        return Grid(tuple(axes))
    except ArgumentError as exc:
        raise ProblemFileError(path, "axis", str(exc)) from None


def _storage(path, data: Mapping) -> str:
    """``[scheme] storage``, read before the controls: it decides the memory a solve needs."""
    table = data.get("scheme", {})
    storage = table.get("storage", "stored") if isinstance(table, Mapping) else "stored"
    if not isinstance(storage, str) or storage not in STORAGES:
        raise ProblemFileError(path, "scheme.storage", f"must be one of {list(STORAGES)}, got "
                               f"{storage!r}")
    return storage


def _controls(path, entries: list, grid: Grid, params, storage: str = "stored") -> ControlSet:
    bounds, periodic = {}, []
    for i, entry in enumerate(entries):
        key = f"control[{i}]"
        if not isinstance(entry, dict):
            raise ProblemFileError(path, key, "each [[control]] must be a table")
        check_keys(path, key, entry, CONTROL_KEYS)
        for required in ("name", "lo", "hi", "n"):
            if required not in entry:
                raise ProblemFileError(path, f"{key}.{required}", "missing; a control needs name, lo, hi, n")
        name = entry["name"]
        if not isinstance(name, str) or not name.isidentifier() or name in grid.names \
                or name in params or name in RESERVED or name in bounds:
            raise ProblemFileError(path, f"{key}.name", f"{name!r} must be an identifier distinct "
                                   f"from axis, parameter and other control names and from "
                                   f"{sorted(RESERVED)}")
        lo = number(path, f"{key}.lo", entry["lo"])
        hi = number(path, f"{key}.hi", entry["hi"])
        if hi < lo:
            raise ProblemFileError(path, f"{key}", f"bounds inverted (lo={lo:g} > hi={hi:g}); swap them")
        n = int(number(path, f"{key}.n", entry["n"], positive=True, integer=True))
        if not isinstance(entry.get("periodic", False), bool):
            raise ProblemFileError(path, f"{key}.periodic", "must be true or false (true: an angle "
                                   "in radians, interpolated along the shorter arc)")
        periodic.append(entry.get("periodic", False))
        bounds[name] = (lo, hi, n)
    if not bounds:
        raise ProblemFileError(path, "control", "at least one [[control]] is required")
    count = math.prod(n for _, _, n in bounds.values())
    try:  # the chain's size, before the control values are built
        check_resources(grid, count, storage)
    except OcctError as exc:
        key = "axis" if grid.size * 3 >= count else "control"  # name the larger factor
        raise ProblemFileError(path, key, str(exc)) from None
    try:
        return ControlSet.from_bounds(bounds, tuple(periodic))
    except OcctError as exc:
        raise ProblemFileError(path, "control", str(exc)) from None


def _field(path, section: str, table: Mapping, grid: Grid, names: set[str], *, required: bool):
    extra = sorted(set(table) - set(grid.names))
    if extra:
        raise ProblemFileError(path, f"{section}.{extra[0]}", f"not an axis; axes are {list(grid.names)}")
    exprs = []
    for axis in grid.names:
        if axis not in table:
            if required:
                raise ProblemFileError(path, f"{section}.{axis}",
                                       "missing; give the drift of every axis (use 0 for none)")
            exprs.append(parse("0", names))
            continue
        try:
            exprs.append(parse(table[axis], names))
        except ExpressionError as exc:
            raise ProblemFileError(path, f"{section}.{axis}", str(exc)) from None
    return tuple(exprs)


def _interval(path, key: str, value, axis: Axis) -> tuple[float, float]:
    if not (isinstance(value, list) and len(value) == 2):
        raise ProblemFileError(path, key, f"expected [lo, hi] in {axis.units or 'axis units'}")
    lo = number(path, key, value[0]) * axis.scale
    hi = number(path, key, value[1]) * axis.scale
    if hi < lo:
        raise ProblemFileError(path, key, f"empty interval [{value[0]}, {value[1]}]; give lo <= hi")
    return lo, hi


def _axis_of(path, key: str, name: str, grid: Grid) -> Axis:
    if name not in grid.names:
        raise ProblemFileError(path, key, f"'{name}' is not an axis; axes are {list(grid.names)}")
    return grid.axes[grid.index(name)]


def _box(path, section: str, table: Mapping, grid: Grid) -> Box:
    if not table:
        raise ProblemFileError(path, section, "empty box; give at least one axis interval [lo, hi]")
    bounds = []
    for name, value in table.items():
        axis = _axis_of(path, f"{section}.{name}", name, grid)
        bounds.append((name, *_interval(path, f"{section}.{name}", value, axis)))
    # in grid order, so that the problem (and its hash) does not depend on the order of the keys
    return Box(tuple(sorted(bounds, key=lambda b: grid.index(b[0]))))


def _avoid(path, section: str, table, grid: Grid):
    if not isinstance(table, dict) or not table:
        raise ProblemFileError(path, section, "an [[avoid]] entry needs axis intervals or one side "
                               "such as r = { le = 5 }")
    sides = {k: v for k, v in table.items() if isinstance(v, dict)}
    if sides:
        if len(table) != 1:
            raise ProblemFileError(path, section, "a one-sided avoid entry names exactly one axis; "
                                   "use separate [[avoid]] entries")
        (name, spec), = sides.items()
        axis = _axis_of(path, f"{section}.{name}", name, grid)
        if len(spec) != 1 or next(iter(spec)) not in ("le", "ge"):
            raise ProblemFileError(path, f"{section}.{name}", "expected { le = value } or { ge = value }")
        side, value = next(iter(spec.items()))
        return HalfSpace(name, side, number(path, f"{section}.{name}.{side}", value) * axis.scale)
    return _box(path, section, table, grid)


def _costs(path, table: Mapping, names: set[str]) -> Costs:
    check_keys(path, "costs", table, COST_KEYS)
    running = table.get("running", 1.0)
    if isinstance(running, str):
        try:
            running = parse(running, names)
        except ExpressionError as exc:
            raise ProblemFileError(path, "costs.running", str(exc)) from None
    else:
        running = number(path, "costs.running", running)
        if running < 0:
            raise ProblemFileError(path, "costs.running", "running cost must be >= 0")
    penalty = number(path, "costs.penalty", table.get("penalty", 1000.0))
    discount = number(path, "costs.discount", table.get("discount", 0.0), nonnegative=True)
    if isinstance(running, float) and running == 0 and discount <= 0:
        raise ProblemFileError(path, "costs.running", "a running cost of 0 with no discount makes "
                               "every policy cost 0; use running = 1 for minimum time")
    try:
        return Costs(running, penalty, discount)
    except ArgumentError as exc:
        raise ProblemFileError(path, "costs", str(exc)) from None


def _with_accuracy(path, scheme: Mapping, solver: Mapping, has_target: bool) -> tuple[dict, dict]:
    """The ``[scheme]`` and ``[solver]`` tables with the accuracy preset's keys filled in where the
    file does not set them (:data:`ACCURACY_PRESETS`)."""
    check_keys(path, "scheme", scheme, SCHEME_KEYS)
    check_keys(path, "solver", solver, SOLVER_KEYS)
    if scheme.get("storage") == "on-the-fly":
        if "accuracy" not in scheme and "name" not in scheme:
            raise ProblemFileError(path, "scheme.storage", "\"on-the-fly\" computes the upwind chain "
                                   "only; add accuracy = \"fast\" to [scheme]")
        solver = {**ON_THE_FLY_SOLVERS, **solver}
    accuracy = scheme.get("accuracy", None if "name" in scheme else DEFAULT_ACCURACY)
    scheme = {k: v for k, v in scheme.items() if k != "accuracy"}
    if accuracy is None:
        return scheme, dict(solver)
    if not isinstance(accuracy, str) or accuracy not in ACCURACY_PRESETS:
        raise ProblemFileError(path, "scheme.accuracy",
                               f"must be one of {list(ACCURACY_PRESETS)}, got {accuracy!r}")
    preset_scheme, preset_solver = ACCURACY_PRESETS[accuracy]
    if "name" in scheme and scheme["name"] != preset_scheme["name"]:
        raise ProblemFileError(path, "scheme.name",
                               f"accuracy = {accuracy!r} uses the {preset_scheme['name']!r} scheme, "
                               f"not {scheme['name']!r}; remove one of the two keys")
    if not has_target:  # no expected time to compute, so the preset's U keys do not apply
        preset_solver = {}
    if scheme.get("storage") == "on-the-fly":  # the preset's U backend needs stored arrays
        preset_solver = {k: v for k, v in preset_solver.items() if k not in ("bk", "lookup")}
    return {**preset_scheme, **scheme}, {**preset_solver, **solver}


def _settings(path, table: Mapping, grid: Grid) -> SolverSettings:
    check_keys(path, "solver", table, SOLVER_KEYS)
    kwargs = {}
    if "bk_margin" in table:
        kwargs["bk_margin"] = _margins(path, table["bk_margin"], grid)
    for key, field_ in (("hjb", "hjb_method"), ("bk", "bk_method")):
        if key in table:
            if not isinstance(table[key], str):
                raise ProblemFileError(path, f"solver.{key}", "must be a solver name (a string)")
            kwargs[field_] = table[key]
    for key in ("tol", "bk_tol"):
        if key in table:
            kwargs[key] = number(path, f"solver.{key}", table[key], positive=True)
    if "max_iterations" in table:
        kwargs["max_iterations"] = int(number(path, "solver.max_iterations", table["max_iterations"],
                                               positive=True, integer=True))
    if "lookup" in table:
        if table["lookup"] not in LOOKUPS:
            raise ProblemFileError(path, "solver.lookup", f"must be one of {list(LOOKUPS)} (how the "
                                   f"controller is flown), got {table['lookup']!r}")
        kwargs["lookup"] = table["lookup"]
    return SolverSettings(**kwargs)


def _margins(path, table, grid: Grid) -> tuple[tuple[str, float, float], ...] | str:
    """``bk_margin = { r = [below, above] }``, in the axes' file units, to internal units; or
    ``"auto"``, derived from the policy (:mod:`occtoolbox.chains.edges`)."""
    key = "solver.bk_margin"
    if table == AUTO_MARGIN:
        return AUTO_MARGIN
    if not isinstance(table, Mapping):
        raise ProblemFileError(path, key, f"must be {AUTO_MARGIN!r} or a table of axis = "
                               "[below, above], e.g. { r = [0, 20] }")
    margins = []
    for name, pair in table.items():
        if name not in grid.names:
            raise ProblemFileError(path, f"{key}.{name}", f"no axis named {name!r}; axes are "
                                   f"{list(grid.names)}")
        axis = grid.axes[grid.index(name)]
        if axis.periodic:
            raise ProblemFileError(path, f"{key}.{name}", "the axis is periodic and has no edge; "
                                   "give margins for bounded axes only")
        if not isinstance(pair, list) or len(pair) != 2:
            raise ProblemFileError(path, f"{key}.{name}", f"must be [below, above], got {pair!r}")
        below, above = (number(path, f"{key}.{name}", v, nonnegative=True) for v in pair)
        margins.append((name, below * axis.scale, above * axis.scale))
    return tuple(margins)


def _scheme(path, table: Mapping) -> Scheme:
    check_keys(path, "scheme", table, SCHEME_KEYS)
    name = table.get("name", "upwind")
    if not isinstance(name, str) or name not in SCHEME_NAMES:
        raise ProblemFileError(path, "scheme.name", f"must be one of {list(SCHEME_NAMES)}, got {name!r}")
    kwargs: dict = {"name": name}
    for key in ("courant", "max_step"):
        if key in table:
            kwargs[key] = number(path, f"scheme.{key}", table[key], positive=True)
    if "substeps" in table:
        kwargs["substeps"] = int(number(path, "scheme.substeps", table["substeps"], positive=True,
                                        integer=True))
    if "precision" in table:
        precision = table["precision"]
        if not isinstance(precision, str) or precision not in PRECISIONS:
            raise ProblemFileError(path, "scheme.precision",
                                   f"must be one of {list(PRECISIONS)}, got {precision!r}")
        kwargs["precision"] = precision
    if "storage" in table:
        kwargs["storage"] = table["storage"]  # checked by _storage
    if "courants" in table:
        courants = table["courants"]
        if not isinstance(courants, list) or not courants:
            raise ProblemFileError(path, "scheme.courants", "must be a list of Courant numbers, "
                                   f"e.g. [1, 2, 4, 8, 16, 32]; got {courants!r}")
        kwargs["courants"] = tuple(number(path, f"scheme.courants[{i}]", c, positive=True)
                                   for i, c in enumerate(courants))
    try:
        return Scheme(**kwargs)
    except ArgumentError as exc:
        raise ProblemFileError(path, "scheme", str(exc)) from None


def _check_diffusion(path, problem: SegmentProblem, table: Mapping) -> bool:
    """Diffusion coefficients must be >= 0 everywhere; find the first offending state. Returns
    whether they are all 0: a deterministic problem."""
    x = problem.coordinates
    memo: dict = {}  # the diffusion alone, its control-free parts once for all controls
    deterministic = True
    for u in problem.controls.values:
        sigma = np.broadcast_to(problem.sde.diffusion(x, u, problem.sde.params, memo), x.shape)
        deterministic = deterministic and not sigma.any()
        bad = ~(np.isfinite(sigma) & (sigma >= 0))
        if bad.any():
            d, s = np.argwhere(bad)[0]
            axis = problem.grid.names[d]
            state = ", ".join(f"{n}={v:.6g}" for n, v in zip(problem.grid.names, x[:, s], strict=True))
            raise ProblemFileError(
                path, f"diffusion.{axis}",
                f"diffusion is {sigma[d, s]:.6g} (negative, NaN or infinite) at {state}, "
                f"u={u.tolist()}; "
                "write the standard deviation sigma >= 0 (for example abs(...))",
            )
    return deterministic
