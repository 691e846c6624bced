"""A small, safe expression language for drift, diffusion and cost.

Expressions are parsed with :mod:`ast` and checked against a whitelist: numbers, names, ``+ - * / **``,
unary minus, and the functions in :data:`FUNCTIONS`. Nothing is ever passed to ``eval``. One parsed
expression evaluates on numpy arrays or compiles to CasADi symbols through the same tree walk, so a
problem file defines every solver's model once.
"""

from __future__ import annotations

import ast
import math
import operator
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np

FUNCTIONS = ("sin", "cos", "tan", "atan2", "sqrt", "exp", "log", "abs", "min", "max")
CONSTANTS = {"pi": math.pi}

_BINARY = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.Pow: operator.pow,
}
_UNARY = {ast.USub: operator.neg, ast.UAdd: operator.pos}
_ARITY = {"atan2": 2, "min": 2, "max": 2}


class ExpressionError(ValueError):
    """An expression is malformed or uses a name or construct outside the language."""


def _numpy_library() -> dict[str, Callable]:
    return {
        "sin": np.sin, "cos": np.cos, "tan": np.tan, "atan2": np.arctan2, "sqrt": np.sqrt,
        "exp": np.exp, "log": np.log, "abs": np.abs, "min": np.minimum, "max": np.maximum,
    }


def _casadi_library() -> dict[str, Callable]:
    import casadi  # optional backend: imported only when compiling to CasADi

    return {
        "sin": casadi.sin, "cos": casadi.cos, "tan": casadi.tan, "atan2": casadi.atan2,
        "sqrt": casadi.sqrt, "exp": casadi.exp, "log": casadi.log, "abs": casadi.fabs,
        "min": casadi.fmin, "max": casadi.fmax,
    }


@dataclass(frozen=True)
class Expression:
    """A validated expression and the free names it uses."""

    source: str
    tree: ast.Expression
    names: frozenset[str]

    def evaluate(self, env: Mapping[str, object], library: Mapping[str, Callable] | None = None):
        """Evaluate with ``env`` binding every free name (arrays, floats or CasADi symbols)."""
        lib = _numpy_library() if library is None else library
        return _walk(self.tree.body, env, lib)

    def to_casadi(self, env: Mapping[str, object]):
        """Evaluate on CasADi symbols (requires casadi)."""
        return self.evaluate(env, _casadi_library())


def parse(source: str, allowed: Iterable[str]) -> Expression:
    """Parse ``source`` and check every name against ``allowed`` (plus ``pi``).

    Raises
    ------
    ExpressionError
        With a message that says what is wrong and what is allowed.
    """
    if isinstance(source, (int, float)) and not isinstance(source, bool):
        source = repr(float(source))
    if not isinstance(source, str):
        raise ExpressionError(f"expected an expression string or a number, got {type(source).__name__}")
    try:
        tree = ast.parse(source.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"bad syntax in {source!r}: {exc.msg}") from None
    allowed = frozenset(allowed)
    names: set[str] = set()
    _check(tree.body, allowed, names, source)
    return Expression(source, tree, frozenset(names))


def _check(node: ast.AST, allowed: frozenset[str], names: set[str], source: str) -> None:
    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
            raise ExpressionError(f"only numeric constants are allowed in {source!r}")
    elif isinstance(node, ast.Name):
        if node.id in CONSTANTS:
            return
        if node.id not in allowed:
            raise ExpressionError(
                f"unknown name '{node.id}' in {source!r}; allowed names are "
                f"{sorted(allowed | CONSTANTS.keys())}"
            )
        names.add(node.id)
    elif isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
        _check(node.left, allowed, names, source)
        _check(node.right, allowed, names, source)
    elif isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
        _check(node.operand, allowed, names, source)
    elif isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            called = ast.unparse(node.func)
            raise ExpressionError(
                f"function '{called}' is not allowed in {source!r}; use one of {list(FUNCTIONS)}"
            )
        if node.keywords:
            raise ExpressionError(f"keyword arguments are not allowed in {source!r}")
        arity = _ARITY.get(node.func.id, 1)
        if len(node.args) != arity:
            raise ExpressionError(
                f"'{node.func.id}' takes {arity} argument(s), got {len(node.args)} in {source!r}"
            )
        for arg in node.args:
            _check(arg, allowed, names, source)
    else:
        raise ExpressionError(
            f"construct '{ast.unparse(node)}' is not allowed in {source!r}; use numbers, names, "
            f"+ - * / **, and {list(FUNCTIONS)}"
        )


def _walk(node: ast.AST, env: Mapping[str, object], lib: Mapping[str, Callable]):
    if isinstance(node, ast.Constant):
        return float(node.value)
    if isinstance(node, ast.Name):
        return CONSTANTS[node.id] if node.id in CONSTANTS else env[node.id]
    if isinstance(node, ast.BinOp):
        return _BINARY[type(node.op)](_walk(node.left, env, lib), _walk(node.right, env, lib))
    if isinstance(node, ast.UnaryOp):
        return _UNARY[type(node.op)](_walk(node.operand, env, lib))
    if isinstance(node, ast.Call):
        return lib[node.func.id](*[_walk(a, env, lib) for a in node.args])
    raise ExpressionError(f"unexpected node {ast.dump(node)}")  # unreachable after _check
