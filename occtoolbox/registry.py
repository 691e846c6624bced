"""Solver registry: backends are chosen by name, as in ``solve_ivp(method=...)``.

Each backend subclasses :class:`Solver`, declares ``name``, ``kind`` and the optional modules it needs,
and registers itself with :func:`register`. Optional dependencies are imported only inside ``solve``.
"""

from __future__ import annotations

import importlib
import importlib.util
from abc import ABC, abstractmethod
from typing import ClassVar

from .errors import SolverNotFoundError

_REGISTRY: dict[str, type[Solver]] = {}

#: Solver kinds: 'hjb' gives V and a policy; 'policy' gives U for a fixed policy; 'mintime' solves the
#: deterministic minimum-time problem from one initial state.
KINDS = ("hjb", "policy", "mintime")


class Solver(ABC):
    """Base class of every backend, with cvxpy-style capability flags."""

    name: ClassVar[str]
    kind: ClassVar[str]
    requires: ClassVar[tuple[str, ...]] = ()
    install_hint: ClassVar[str] = ""

    @classmethod
    def is_installed(cls) -> bool:
        """Whether the optional modules this backend needs can be imported."""
        return all(importlib.util.find_spec(m) is not None for m in cls.requires)

    def can_solve(self, problem) -> tuple[bool, str]:
        """Whether this backend accepts ``problem``; the string says why not."""
        return True, ""

    @abstractmethod
    def solve(self, problem, **kwargs):
        """Run the backend; returns a :class:`~occtoolbox.result.SolveResult`."""


def register(cls: type[Solver]) -> type[Solver]:
    if cls.kind not in KINDS:
        raise ValueError(f"unknown solver kind {cls.kind!r}")
    _REGISTRY[cls.name] = cls
    return cls


def _load_builtin() -> None:
    importlib.import_module("occtoolbox.solvers")


def get_solver(name: str, kind: str | None = None) -> Solver:
    """Instantiate the solver registered as ``name``.

    Raises
    ------
    SolverNotFoundError
        If no solver has that name, it is of another kind, or its optional dependency is missing.
    """
    _load_builtin()
    if name not in _REGISTRY:
        raise SolverNotFoundError(
            f"no solver named {name!r}; available: {sorted(_REGISTRY)}"
        )
    cls = _REGISTRY[name]
    if kind is not None and cls.kind != kind:
        same = sorted(n for n, c in _REGISTRY.items() if c.kind == kind)
        raise SolverNotFoundError(f"solver {name!r} is a {cls.kind!r} solver; use one of {same}")
    if not cls.is_installed():
        raise SolverNotFoundError(
            f"solver {name!r} needs {', '.join(cls.requires)}, which is not installed; "
            f"{cls.install_hint or 'install it with pip'}"
        )
    return cls()


def available_solvers(kind: str | None = None, installed_only: bool = True) -> list[str]:
    """Names of registered solvers, optionally of one kind and installed."""
    _load_builtin()
    return sorted(
        n for n, c in _REGISTRY.items()
        if (kind is None or c.kind == kind) and (not installed_only or c.is_installed())
    )
