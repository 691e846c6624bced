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
from dataclasses import dataclass, field

import numpy as np

from occtoolbox.errors import ArgumentError

FUNCTIONS = ("sin", "cos", "tan", "atan2", "sqrt", "exp", "log", "abs", "min", "max")
CONSTANTS = {"pi": math.pi}
#: Names a problem may not give to an axis, control or parameter: they would shadow a constant or a
#: function of the language (an axis called ``pi`` would read as 3.14159 everywhere).
RESERVED = frozenset(CONSTANTS) | frozenset(FUNCTIONS)
#: Longest expression accepted, in characters (a guard against pathological input, far above any
#: real drift).
MAX_LENGTH = 20_000

_BINARY = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.Pow: operator.pow,
}
_UNARY = {ast.USub: operator.neg, ast.UAdd: operator.pos}
_ARITY = {"atan2": 2, "min": 2, "max": 2}


class ExpressionError(ArgumentError):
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


# Postfix program instructions: (CONST, value), (NAME, name), (BINARY, op), (UNARY, op), (CALL, name).
CONST, NAME, BINARY, UNARY, CALL = range(5)


@dataclass(frozen=True)
class Expression:
    """A validated expression, the free names it uses, and its compiled postfix program.

    Evaluation runs the program on an explicit stack, so a long sum needs no recursion, and numeric
    evaluation is in float64 under ``errstate(all='ignore')``: ``1/0`` or ``10**10**10`` give inf
    or NaN, which the callers report with the state where it happened, never a Python exception.
    """

    source: str
    tree: ast.Expression = field(repr=False, compare=False)
    names: frozenset[str]
    program: tuple = field(default=(), repr=False, compare=False)

    def evaluate(self, env: Mapping[str, object], library: Mapping[str, Callable] | None = None):
        """Evaluate with ``env`` binding every free name (arrays, floats or CasADi symbols)."""
        if library is None:
            with np.errstate(all="ignore"):
                return _run(self.program, env, _numpy_library(), numeric=True)
        return _run(self.program, env, library, numeric=False)

    def to_casadi(self, env: Mapping[str, object]):
        """Evaluate on CasADi symbols (requires casadi)."""
        return self.evaluate(env, _casadi_library())

    def evaluate_reusing(self, env: Mapping[str, object], varying: frozenset[str], memo: dict):
        """Numeric :meth:`evaluate`, reusing from ``memo`` the parts that do not involve ``varying``.

        Call it once per control with ``varying`` the control names and one ``memo`` for all: a part
        such as ``v*cos(phi)`` in ``-u + v*cos(phi)`` is then computed for the first control only.
        The reused arrays are the ones a fresh evaluation would compute, operation for operation, so
        the results are identical to :meth:`evaluate`'s.
        """
        skip = _invariant_subtrees(self.program, varying)
        with np.errstate(all="ignore"):
            return _run(self.program, env, _numpy_library(), numeric=True, skip=skip, memo=memo,
                        key=self.source)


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
    if len(source) > MAX_LENGTH:
        raise ExpressionError(f"expression of {len(source):,} characters is longer than the "
                              f"{MAX_LENGTH:,} allowed; introduce parameters for repeated parts")
    try:
        tree = ast.parse(source.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"bad syntax in {_short(source)}: {exc.msg}") from None
    except (ValueError, RecursionError, MemoryError) as exc:  # null bytes, absurd nesting
        raise ExpressionError(f"cannot parse {_short(source)}: {type(exc).__name__}: {exc}") from None
    allowed = frozenset(allowed)
    names: set[str] = set()
    pending = [tree.body]  # an explicit stack: no recursion limit on long expressions
    while pending:
        node = pending.pop()
        _check(node, allowed, names, source)
        if isinstance(node, ast.BinOp):
            pending += [node.left, node.right]
        elif isinstance(node, ast.UnaryOp):
            pending.append(node.operand)
        elif isinstance(node, ast.Call):
            pending += node.args
    return Expression(source, tree, frozenset(names), _compile(tree.body))


def _short(source: str, limit: int = 80) -> str:
    text = repr(source)
    return text if len(text) <= limit else text[:limit] + "...'"


def _unparse(node: ast.AST) -> str:
    try:
        text = ast.unparse(node)
    except (RecursionError, ValueError):
        return type(node).__name__
    return text if len(text) <= 60 else text[:57] + "..."


def _check(node: ast.AST, allowed: frozenset[str], names: set[str], source: str) -> None:
    """Check one node of the tree (the caller visits its operands)."""
    if isinstance(node, ast.Constant):
        if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
            raise ExpressionError(f"only numeric constants are allowed in {_short(source)}")
    elif isinstance(node, ast.Name):
        if node.id in CONSTANTS:
            return
        if node.id not in allowed:
            raise ExpressionError(
                f"unknown name '{node.id}' in {_short(source)}; allowed names are "
                f"{sorted(allowed | CONSTANTS.keys())}"
            )
        names.add(node.id)
    elif isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
        return
    elif isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
        return
    elif isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            raise ExpressionError(
                f"function '{_unparse(node.func)}' is not allowed in {_short(source)}; use one of "
                f"{list(FUNCTIONS)}"
            )
        if node.keywords:
            raise ExpressionError(f"keyword arguments are not allowed in {_short(source)}")
        arity = _ARITY.get(node.func.id, 1)
        if len(node.args) != arity:
            raise ExpressionError(
                f"'{node.func.id}' takes {arity} argument(s), got {len(node.args)} in {_short(source)}"
            )
    else:
        raise ExpressionError(
            f"construct '{_unparse(node)}' is not allowed in {_short(source)}; use numbers, names, "
            f"+ - * / **, and {list(FUNCTIONS)}"
        )


def _compile(root: ast.AST) -> tuple:
    """Post-order program of a checked tree, built without recursion."""
    program = []
    stack: list[tuple[ast.AST, bool]] = [(root, False)]
    while stack:
        node, expanded = stack.pop()
        if isinstance(node, ast.Constant):
            program.append((CONST, float(node.value)))
        elif isinstance(node, ast.Name):
            program.append((NAME, node.id))
        elif expanded:
            if isinstance(node, ast.BinOp):
                program.append((BINARY, _BINARY[type(node.op)]))
            elif isinstance(node, ast.UnaryOp):
                program.append((UNARY, _UNARY[type(node.op)]))
            else:
                program.append((CALL, node.func.id, len(node.args)))
        else:
            stack.append((node, True))
            if isinstance(node, ast.BinOp):
                children = [node.left, node.right]
            elif isinstance(node, ast.UnaryOp):
                children = [node.operand]
            else:
                children = list(node.args)
            stack.extend((child, False) for child in reversed(children))
    return tuple(program)


def _invariant_subtrees(program: tuple, varying: frozenset[str]) -> dict[int, int]:
    """Largest subtrees of a postfix program that use no name in ``varying``, as ``{start: end}``
    instruction ranges (a subtree's instructions are contiguous and end with its root)."""
    start: list[int] = []   # per instruction: the first instruction of its subtree
    fixed: list[bool] = []  # per instruction: its subtree uses no varying name
    stack: list[int] = []
    parent_fixed: dict[int, bool] = {}
    for i, instruction in enumerate(program):
        code = instruction[0]
        arity = 0 if code in (CONST, NAME) else 1 if code == UNARY else 2 if code == BINARY \
            else instruction[2]
        operands = stack[len(stack) - arity:] if arity else []
        del stack[len(stack) - arity:]
        start.append(start[operands[0]] if operands else i)
        fixed.append(all(fixed[j] for j in operands) and
                     not (code == NAME and instruction[1] in varying))
        for j in operands:
            parent_fixed[j] = fixed[i]
        stack.append(i)
    # a lone constant or name costs nothing to redo; only computed parts are worth keeping
    return {start[i]: i for i in range(len(program))
            if fixed[i] and not parent_fixed.get(i, False) and start[i] < i}


def _run(program: tuple, env: Mapping[str, object], lib: Mapping[str, Callable], numeric: bool,
         skip: Mapping[int, int] | None = None, memo: dict | None = None, key: str = ""):
    stack: list = []
    push = stack.append
    pc = 0
    ends = {end: begin for begin, end in skip.items()} if skip else {}
    while pc < len(program):
        if skip and pc in skip and (key, pc) in memo:
            push(memo[key, pc])
            pc = skip[pc] + 1
            continue
        instruction = program[pc]
        pc += 1
        code = instruction[0]
        if code == CONST:
            push(np.float64(instruction[1]) if numeric else instruction[1])
        elif code == NAME:
            name = instruction[1]
            value = CONSTANTS[name] if name in CONSTANTS else env[name]
            if numeric and isinstance(value, (int, float)):
                value = np.float64(value)  # float64 arithmetic overflows to inf, never raises
            push(value)
        elif code == BINARY:
            right = stack.pop()
            push(instruction[1](stack.pop(), right))
        elif code == UNARY:
            push(instruction[1](stack.pop()))
        else:
            arity = instruction[2]
            args = stack[-arity:]
            del stack[-arity:]
            push(lib[instruction[1]](*args))
        if pc - 1 in ends:
            memo[key, ends[pc - 1]] = stack[-1]
    return stack[0]


_OPS = {"add": "+", "sub": "-", "mul": "*", "truediv": "/", "pow": "**", "neg": "-", "pos": "+"}
_FUNCS = {"sin": "math.sin", "cos": "math.cos", "tan": "math.tan", "atan2": "math.atan2",
          "sqrt": "math.sqrt", "exp": "math.exp", "log": "math.log", "abs": "abs", "min": "min",
          "max": "max"}


def python_source(expr: Expression, prefix: str = "v_", varying: frozenset[str] = frozenset(),
                  hoisted: dict[str, str] | None = None, fixed: frozenset[str] = frozenset(),
                  tabulated: dict[str, str] | None = None) -> str:
    """Python source of a checked expression for generated numba code, every free name prefixed
    (``x`` -> ``v_x``), the functions as :mod:`math`'s (the code must import math).

    Built from the validated postfix program, so only numbers, prefixed identifiers, arithmetic
    and the whitelisted math functions can appear. Generated loops can compute parts once:

    - with ``hoisted``, every largest computed part that uses no name in ``varying`` (as
      :meth:`Expression.evaluate_reusing` finds them) is replaced by a name ``w_<i>``, and
      ``hoisted`` maps its source to that name;
    - with ``tabulated``, every largest computed part that uses no name in ``fixed`` but some
      name in ``varying`` is replaced by ``t_[k, <i>]`` (column ``i`` of a table with a row ``k``
      per value of the varying names), and ``tabulated`` maps its source to ``<i>``.

    Equal parts share one entry; the sources in both maps hold no ``w_`` or ``t_`` name.
    """
    def ends_of(names: frozenset[str]) -> dict[int, int]:
        return {end: begin for begin, end in _invariant_subtrees(expr.program, names).items()}

    hoist = ends_of(varying) if hoisted is not None else {}
    table = ends_of(fixed) if tabulated is not None else {}
    raw: list[str] = []   # the plain source of every operand
    stack: list[str] = []  # the same with hoisted and tabulated parts replaced
    for i, instruction in enumerate(expr.program):
        code = instruction[0]
        if code in (CONST, NAME):
            if code == CONST:
                value = instruction[1]
                text = (repr(value) if math.isfinite(value) else
                        ("math.nan" if math.isnan(value) else "math.inf"))
            else:
                text = "math.pi" if instruction[1] == "pi" else prefix + instruction[1]
            raw.append(text)
            stack.append(text)
            continue
        arity = 1 if code == UNARY else 2 if code == BINARY else instruction[2]
        for operands in (raw, stack):
            args = operands[len(operands) - arity:]
            del operands[len(operands) - arity:]
            if code == BINARY:
                operands.append(f"({args[0]} {_OPS[instruction[1].__name__]} {args[1]})")
            elif code == UNARY:
                operands.append(f"({_OPS[instruction[1].__name__]}{args[0]})")
            else:
                operands.append(f"{_FUNCS[instruction[1]]}({', '.join(args)})")
        if i in hoist:
            stack[-1] = hoisted.setdefault(raw[-1], f"w_{len(hoisted)}")
        elif i in table:
            stack[-1] = f"t_[k, {tabulated.setdefault(raw[-1], str(len(tabulated)))}]"
    return stack[0]
