"""Solver registry and the backend contract: backends are chosen by name, as in ``solve_ivp(method=...)``.

The contract
------------
A backend is one module in ``solvers/`` holding one class that subclasses the base class of its kind
and is decorated with :func:`register`; ``solvers/__init__.py`` imports the module. That is all.

Every backend of a kind has the same ``solve`` signature (checked by ``tests/test_contract.py``):

- ``hjb``: ``solve(problem, chain=None, *, options=None, value0=None)``, giving V and a policy;
- ``policy``: ``solve(problem, policy, chain=None, *, options=None, value0=None)``, giving U;
- ``mintime``: ``solve(problem, x0, *, options=None, guess_policies=())``, giving T*.

Rules, in the manner of scipy's ``OdeSolver``:

- ``problem`` is a :class:`~occtoolbox.definition.problem.SegmentProblem`; ``chain`` its
  :class:`~occtoolbox.chains.chain.MarkovChain`, built by the caller once and shared (the backend builds it
  only when it is not given). A chain of another problem raises
  :class:`~occtoolbox.errors.ArgumentError`.
- ``options`` is a :class:`~occtoolbox.solving.options.SolveOptions` (hjb, policy) or a
  :class:`~occtoolbox.solving.options.MinTimeOptions` (mintime); ``None`` means the defaults.
- The result is one :class:`~occtoolbox.solving.result.SolveResult`, assembled by
  ``solvers.common.finish`` (MCA kinds) so that ``options.on_failure`` acts alike everywhere;
  ``status`` is ``'converged'`` only when the stopping rule was met.
- ``options.callback`` is called once per iteration, ``options.progress`` draws a line on stderr.
- Optional dependencies are listed in ``requires`` and imported inside ``solve`` only.
- ``can_solve(problem)`` returns ``(False, why)`` for problems the backend cannot take;
  :func:`get_solver` with ``problem=`` refuses them with that message before any work.
- ``storages`` names the chain storages (``[scheme] storage``) the backend works on: the MCA
  backends read stored arrays, the ``-otf`` ones compute transitions on the fly. :func:`get_solver`
  refuses a problem of another storage, as it refuses what ``can_solve`` refuses.
"""

from __future__ import annotations

import importlib
import importlib.util
from abc import ABC, abstractmethod
from typing import ClassVar

from occtoolbox.errors import SolverNotFoundError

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
    #: Chain storages the backend works on (``Scheme.storage``); ``None``: it uses no chain.
    storages: ClassVar[tuple[str, ...] | None] = ("stored",)

    @classmethod
    def is_installed(cls) -> bool:
        """Whether the optional modules this backend needs can be imported."""
        return all(importlib.util.find_spec(m) is not None for m in cls.requires)

    def can_solve(self, problem) -> tuple[bool, str]:
        """Whether this backend accepts ``problem``; the string says why not."""
        return True, ""

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} ({self.kind})>"


class HJBSolver(Solver):
    """Solves the HJB equation of the chain: cost-to-go V and a greedy policy."""

    kind = "hjb"

    @abstractmethod
    def solve(self, problem, chain=None, *, options=None, value0=None):
        """V and the policy; ``value0`` is an optional starting value on the grid."""


class PolicySolver(Solver):
    """Solves the backward Kolmogorov equation of a fixed policy: expected time U."""

    kind = "policy"

    @abstractmethod
    def solve(self, problem, policy, chain=None, *, options=None, value0=None):
        """U under ``policy`` (a control index per grid state)."""

    def reads_chain(self, problem) -> bool:
        """Whether :meth:`solve` reads the chain it is handed. A backend that builds its own chains
        says no, and ``solve_segment`` lets the HJB's chain go before calling it."""
        return True


class MinTimeSolver(Solver):
    """Deterministic (sigma = 0) minimum time from one initial state."""

    kind = "mintime"
    storages = None

    @abstractmethod
    def solve(self, problem, x0, *, options=None, guess_policies=()):
        """T* from ``x0`` (internal units); ``guess_policies`` adds feedback laws as initial guesses."""


#: The base class each kind's backends derive from.
CONTRACTS: dict[str, type[Solver]] = {"hjb": HJBSolver, "policy": PolicySolver,
                                      "mintime": MinTimeSolver}


def register(cls: type[Solver]) -> type[Solver]:
    """Class decorator: make a backend available to :func:`get_solver` under ``cls.name``."""
    if getattr(cls, "kind", None) not in KINDS:
        raise ValueError(f"unknown solver kind {getattr(cls, 'kind', None)!r}; one of {KINDS}")
    if not issubclass(cls, CONTRACTS[cls.kind]):
        raise TypeError(f"{cls.__name__} is a {cls.kind!r} backend and must subclass "
                        f"{CONTRACTS[cls.kind].__name__}")
    _REGISTRY[cls.name] = cls
    return cls


def _load_builtin() -> None:
    # The one import against the direction of dependencies: names resolve to backends at run time.
    package = importlib.import_module("occtoolbox.solvers")
    if getattr(package, "__file__", None) is None:
        # a folder without __init__.py imports as an empty namespace package: numba's caches that an
        # uninstalled regular install left in site-packages shadow an editable install this way
        where = ", ".join(map(str, getattr(package, "__path__", []))) or "site-packages"
        raise SolverNotFoundError(
            f"occtoolbox.solvers is an empty folder ({where}), not the package: it is left over from "
            "an earlier install; delete that folder and install occtoolbox again")


def get_solver(name: str, kind: str | None = None, problem=None) -> Solver:
    """Instantiate the solver registered as ``name``.

    Parameters
    ----------
    kind : {'hjb', 'policy', 'mintime'}, optional
        Refuse a solver of another kind.
    problem : SegmentProblem, optional
        Refuse a solver that cannot take this problem (its ``can_solve``), saying why.

    Raises
    ------
    SolverNotFoundError
        If no solver has that name, it is of another kind, its optional dependency is missing, or it
        cannot solve ``problem``.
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
    solver = cls()
    if problem is not None:
        ok, why = _takes_storage(cls, problem)
        if ok:
            ok, why = solver.can_solve(problem)
        if not ok:
            others = [n for n in available_solvers(cls.kind) if n != name
                      and _takes_storage(_REGISTRY[n], problem)[0]
                      and _REGISTRY[n]().can_solve(problem)[0]]
            raise SolverNotFoundError(
                f"solver {name!r} cannot solve {getattr(problem, 'name', 'this problem')!r}: {why}"
                + (f" (these can: {', '.join(others)})" if others else ""))
    return solver


def _takes_storage(cls: type[Solver], problem) -> tuple[bool, str]:
    storage = getattr(getattr(problem, "scheme", None), "storage", "stored")
    if cls.storages is None or storage in cls.storages:
        return True, ""
    needs = " or ".join(repr(s) for s in cls.storages)
    return False, (f"it works on chains with storage {needs}, and the problem's [scheme] storage is "
                   f"{storage!r}")


def available_solvers(kind: str | None = None, installed_only: bool = True) -> list[str]:
    """Names of registered solvers, optionally of one kind and installed."""
    _load_builtin()
    return sorted(
        n for n, c in _REGISTRY.items()
        if (kind is None or c.kind == kind) and (not installed_only or c.is_installed())
    )
