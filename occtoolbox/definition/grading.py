"""A grid graded toward a point, by a change of variables.

The chains need a uniform tensor grid. A grid whose nodes crowd toward a point ``c`` of an axis is
the uniform grid of another coordinate, ``y = asinh((x - c) / w)``: its spacing in ``x`` is
``w dy`` at ``c`` and ``sqrt(w^2 + (x - c)^2) dy`` away from it. :func:`graded` rewrites a problem
file's contents in ``y``: by Ito's lemma, with ``psi(x) = asinh((x - c) / w)``,

    dy = (psi'(x) b(x, u) + k psi''(x) g(x, u)^2) dt + psi'(x) g(x, u) dw,

``k`` the generator's coefficient of ``g^2`` (1/2 for ``"ito"``, 1 for ``"paper"``). The target and
avoid sets are mapped through ``psi`` (it increases, so a box stays a box) and the axis bounds too.
Every solver and the closed loop then run on the rewritten problem unchanged, since they read the
same expressions.

States of the rewritten problem are in ``y`` on the graded axes: :meth:`Grading.to_grid` maps states
``x`` there and :meth:`Grading.to_state` back. A problem file asks for the same with ``[[axis]]
grade = { centre = c, width = w }``; its axes then keep their grade
(:attr:`occtoolbox.definition.grid.Axis.grade`), so that states given to the CLI, the plots and
``check``'s report are in ``x``. Where the value changes fastest near one point (a
target's corners, where a deterministic minimum time is only Holder-1/2), the cells there are
smaller at the same number of nodes (docs/validation.md, "The double integrator without noise").
"""

from __future__ import annotations

import ast
import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from occtoolbox.definition.expressions import ExpressionError, parse
from occtoolbox.definition.grid import graded_coordinate, graded_value
from occtoolbox.definition.problem import AUTO_MARGIN, DIFFUSION_FACTORS
from occtoolbox.errors import ArgumentError


class GradingError(ArgumentError):
    """What :func:`graded` cannot rewrite; ``key`` is the problem-file key at fault."""

    def __init__(self, key: str, message: str):
        super().__init__(f"graded: {key}: {message}")
        self.key = key
        self.reason = message


@dataclass(frozen=True)
class Grading:
    """The axes graded by :func:`graded`: ``axes`` holds ``(index, centre, width)`` per graded axis,
    ``index`` its place among the problem's axes."""

    axes: tuple[tuple[int, float, float], ...]

    def to_grid(self, x) -> np.ndarray:
        """States ``x`` (rows the problem's axes, internal units) in the rewritten problem's
        coordinates: ``asinh((x - centre) / width)`` on each graded axis."""
        y = np.array(x, dtype=float, copy=True)
        for d, centre, width in self.axes:
            y[d] = graded_coordinate(y[d], centre, width)
        return y

    def to_state(self, y) -> np.ndarray:
        """The inverse of :meth:`to_grid`."""
        x = np.array(y, dtype=float, copy=True)
        for d, centre, width in self.axes:
            x[d] = graded_value(x[d], centre, width)
        return x


def graded(data: Mapping, axes: Mapping[str, tuple[float, float]]) -> tuple[dict, Grading]:
    """The problem file's contents ``data`` rewritten on grids graded toward points.

    Parameters
    ----------
    data : mapping
        The contents of a problem file, as :func:`occtoolbox.definition.problem_file.read_toml`
        returns them (no ``extends``).
    axes : mapping
        Axis name -> ``(centre, width)``: the nodes crowd toward ``centre``, where their spacing is
        ``width`` times the uniform spacing of ``y``; far from it (``|x - centre| >> width``) it
        grows like ``|x - centre|``. Bounded axes without units only; each keeps its ``n``.

    Returns
    -------
    (dict, Grading)
        The rewritten contents, for :func:`occtoolbox.problem_from_dict`, and the map between its
        states and those of ``data``.

    Raises
    ------
    GradingError
        An :class:`~occtoolbox.errors.ArgumentError` whose ``key`` names the problem-file key that
        cannot be graded, and why.
    """
    if "extends" in data:
        raise GradingError("extends", "resolve it first (give the full contents of the file)")
    out = copy.deepcopy(dict(data))
    names = [a.get("name") for a in out.get("axis", [])]
    generator = out.get("generator", "ito")
    if generator not in DIFFUSION_FACTORS:
        raise GradingError("generator", f"must be one of {list(DIFFUSION_FACTORS)}, got "
                           f"{generator!r}")
    factor = DIFFUSION_FACTORS[generator]
    if "bk_margin" in out.get("solver", {}) and out["solver"]["bk_margin"] != AUTO_MARGIN:
        raise GradingError("solver.bk_margin", "is in the axes' units, which grading changes; "
                           "remove it (the derived margin is computed on the graded grid)")
    graded_axes = []
    for name, spec in axes.items():
        if name not in names:
            raise GradingError("axis", f"no axis named {name!r}; axes are {names}")
        d = names.index(name)
        centre, width = _centre_width(f"axis[{d}].grade", name, spec)
        axis = out["axis"][d]
        if axis.get("periodic") or axis.get("units"):
            raise GradingError(f"axis[{d}].grade", f"axis {name!r} is periodic or has units; only "
                               "bounded axes in plain units can be graded")
        if "n" not in axis:
            raise GradingError(f"axis[{d}].step", f"axis {name!r} gives a step; give its number of "
                               "nodes n")
        for key in ("lo", "hi"):
            axis[key] = _psi(_number(f"axis[{d}].{key}", axis[key]), centre, width)
        graded_axes.append((d, centre, width))
    grading = Grading(tuple(graded_axes))
    known = set(names) | {c.get("name") for c in out.get("control", [])} | set(out.get("parameters", {}))
    state = {names[d]: _state_of(names[d], centre, width) for d, centre, width in graded_axes}

    def rewrite(key: str, source):
        try:
            return _substitute(parse(source, known).tree.body, state)
        except ExpressionError as exc:
            raise GradingError(key, str(exc)) from None

    drift = {k: rewrite(f"drift.{k}", v) for k, v in out.get("drift", {}).items()}
    diffusion = {k: rewrite(f"diffusion.{k}", v) for k, v in out.get("diffusion", {}).items()}
    for d, _, width in graded_axes:
        name = names[d]
        slope = f"(1/({width!r}*{_cosh(name)}))"  # psi'(x) = 1 / (w cosh y)
        b = drift.get(name, "0")
        if name in diffusion:
            g = diffusion[name]
            curvature = f"({_sinh(name)}/({width!r}**2*{_cosh(name)}**3))"  # -psi''(x)
            drift[name] = f"{slope}*({b}) - {factor!r}*{curvature}*({g})**2"
            diffusion[name] = f"{slope}*({g})"
        else:
            drift[name] = f"{slope}*({b})"
    out["drift"] = drift
    if diffusion:
        out["diffusion"] = diffusion
    costs = out.get("costs", {})
    if isinstance(costs.get("running"), str):
        costs["running"] = rewrite("costs.running", costs["running"])
    if "target" in out:
        out["target"] = _mapped_box(out["target"], names, graded_axes, "target")
    out["avoid"] = [_mapped_avoid(entry, names, graded_axes) for entry in out.get("avoid", [])]
    if not out["avoid"]:
        del out["avoid"]
    if "name" in out:
        out["name"] = f"{out['name']}_graded"
    return out, grading


def _centre_width(key: str, name: str, spec) -> tuple[float, float]:
    if not (isinstance(spec, (tuple, list)) and len(spec) == 2):
        raise GradingError(key, f"axis {name!r} needs (centre, width), got {spec!r}")
    centre = _number(f"{key}.centre", spec[0])
    width = _number(f"{key}.width", spec[1])
    if width <= 0:
        raise GradingError(f"{key}.width", f"must be > 0, got {width:g}")
    return centre, width


def _number(key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise GradingError(key, f"must be a finite number, got {value!r}")
    return float(value)


def _psi(x: float, centre: float, width: float) -> float:
    return float(graded_coordinate(x, centre, width))


def _sinh(y: str) -> str:
    return f"((exp({y}) - exp(-{y}))/2)"


def _cosh(y: str) -> str:
    return f"((exp({y}) + exp(-{y}))/2)"


def _state_of(y: str, centre: float, width: float) -> str:
    """The expression of ``x`` in the graded coordinate ``y``."""
    return f"({centre!r} + {width!r}*{_sinh(y)})"


class _Substitute(ast.NodeTransformer):
    def __init__(self, state: Mapping[str, ast.AST]):
        self.state = state

    def visit_Name(self, node: ast.Name) -> ast.AST:
        return copy.deepcopy(self.state[node.id]) if node.id in self.state else node


def _substitute(tree: ast.AST, state: Mapping[str, str]) -> str:
    """The source of ``tree`` with each graded axis's name replaced by ``x`` in ``y``."""
    trees = {k: ast.parse(v, mode="eval").body for k, v in state.items()}
    return "(" + ast.unparse(_Substitute(trees).visit(copy.deepcopy(tree))) + ")"


def _mapped_box(table: Mapping, names, graded_axes, what: str) -> dict:
    out = dict(table)
    for d, centre, width in graded_axes:
        name = names[d]
        if name in out:
            value = out[name]
            if not (isinstance(value, list) and len(value) == 2):
                raise GradingError(f"{what}.{name}", f"must be [lo, hi], got {value!r}")
            out[name] = [_psi(_number(f"{what}.{name}", v), centre, width) for v in value]
    return out


def _mapped_avoid(entry: Mapping, names, graded_axes) -> dict:
    sides = {k: v for k, v in entry.items() if isinstance(v, dict)}
    if not sides:
        return _mapped_box(entry, names, graded_axes, "avoid")
    out = copy.deepcopy(dict(entry))
    for d, centre, width in graded_axes:
        side = out.get(names[d])
        if isinstance(side, dict):
            out[names[d]] = {k: _psi(_number(f"avoid.{names[d]}.{k}", v), centre, width)
                             for k, v in side.items()}
    return out
