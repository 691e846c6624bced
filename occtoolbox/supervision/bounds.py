"""Theorem 1's switch-count bounds, eq. (9): pure formulas of expected times, used by the supervisor,
the controller summary and the figures alike."""

from __future__ import annotations

import functools
import math
import warnings

from occtoolbox.core.checks import probability, real
from occtoolbox.errors import ArgumentError


def renamed_keywords(**renames: str):
    """Accept a function's old keyword names for one release, with a :class:`DeprecationWarning`.

    ``@renamed_keywords(u0="U0")`` lets ``f(u0=3)`` call ``f(U0=3)``.
    """

    def wrap(func):
        @functools.wraps(func)
        def inner(*args, **kwargs):
            for old, new in renames.items():
                if old in kwargs:
                    warnings.warn(f"{func.__qualname__}: keyword '{old}' is now '{new}' (expected "
                                  "times are U or times, never u)", DeprecationWarning, stacklevel=2)
                    kwargs[new] = kwargs.pop(old)
            return func(*args, **kwargs)

        return inner

    return wrap


def check_p(p: float) -> float:
    return probability("switching level p", p)


@renamed_keywords(u0="U0")
def switch_bound(U0: float, threshold: float, p: float) -> int:
    """Theorem 1(b), eq. (9): ``s^b = 1 + ceil(ln(U_threshold / U(0)) / ln(1 - p))``.

    If ``U(0) <= threshold`` switching never starts and the bound is 0.
    """
    check_p(p)
    U0 = real("U(0)", U0, positive=True)
    threshold = real("threshold", threshold, positive=True)
    if U0 <= threshold:
        return 0
    return 1 + math.ceil(math.log(threshold / U0) / math.log(1.0 - p))


@renamed_keywords(u_min="U_min", u_max="U_max")
def conservative_switch_bound(U_min: float, U_max: float, p: float) -> int:
    """The conservative bound of Fig. 3, eq. (9) with U(0) = max U and threshold = min U > 0."""
    U_min = real("U_min", U_min, positive=True)
    U_max = real("U_max", U_max, positive=True)
    if U_min > U_max:
        raise ArgumentError(f"U_min = {U_min:g} exceeds U_max = {U_max:g}; the arguments are "
                            "(U_min, U_max, p): did you swap them?")
    return switch_bound(U_max, U_min, p)
