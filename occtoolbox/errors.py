"""Typed errors, in the manner of python-control: one class per kind of mistake."""

from __future__ import annotations

import sys
import warnings


class OcctError(Exception):
    """Base class of every error occtoolbox raises on purpose."""


class ArgumentError(OcctError, ValueError):
    """An argument has a bad value (out of range, wrong type, inconsistent)."""


class DimensionError(OcctError, ValueError):
    """Arrays or states have the wrong shape or number of components."""


class SolverNotFoundError(OcctError, LookupError):
    """No solver is registered under that name, or its optional dependency is missing."""


class MissingDependencyError(OcctError, ImportError):
    """An optional package a feature needs is not installed; the message names the pip extra."""


class ProblemFileError(OcctError, ValueError):
    """A problem or scenario file is invalid; the message names the file, the key and the fix."""

    def __init__(self, path, key: str | None, message: str) -> None:
        self.path = str(path)
        self.key = key
        where = f"{self.path}" + (f", key '{key}'" if key else "")
        super().__init__(f"{where}: {message}")


class DynamicsError(OcctError, ArithmeticError):
    """User dynamics produced NaN/inf or an inconsistent Markov chain."""


class ConvergenceError(OcctError, RuntimeError):
    """A solver stopped before reaching its tolerance (raised when on_failure='raise')."""

    def __init__(self, message: str, result=None) -> None:
        super().__init__(message)
        self.result = result


class ConvergenceWarning(UserWarning):
    """A solver stopped before reaching its tolerance (issued when on_failure='warn')."""


class AccuracyWarning(UserWarning):
    """A number was computed to tolerance but is known to be less accurate than that at some states
    (for example U where the two grids of ``kolmogorov-richardson`` disagree); the message says
    where and how far."""


class ControllerFileError(OcctError, OSError):
    """A saved controller is corrupt, tampered with, stale, or does not match the problem."""


class OutputExistsError(OcctError, FileExistsError):
    """Refusing to overwrite a user's existing output without --force / overwrite=True."""


class OutputPathError(OcctError, OSError):
    """An output path cannot be written (missing folder, a folder where a file is wanted, ...)."""


class ResourceError(OcctError, MemoryError):
    """A computation would need more memory or time than is available; the message says how to
    shrink it. Raised before anything is allocated."""


class UnusableResultError(OcctError, RuntimeError):
    """A solve finished but its result must not be used (not converged, target unreachable)."""


def warn_caller(message: str, category: type[Warning] = ConvergenceWarning) -> None:
    """``warnings.warn`` attributed to the first frame outside occtoolbox (its solvers included), so
    that the warning names the user's line, not the library's internals."""
    frame, level = sys._getframe(1), 2
    while frame is not None and frame.f_globals.get("__name__", "").partition(".")[0] == "occtoolbox":
        frame, level = frame.f_back, level + 1
    warnings.warn(message, category, stacklevel=level)
