"""One validation layer for arguments, options and states.

Every public constructor, lookup and command-line argument goes through these helpers, so that a bad
value raises one :mod:`occtoolbox.errors` type whose message names the argument and says how to fix
it. Non-finite numbers are refused everywhere: a NaN from a broken sensor must never read as a
capture.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Sequence

import numpy as np

from occtoolbox.errors import ArgumentError, DimensionError, ResourceError

#: Largest seed accepted (numpy's generators take any non-negative integer; 2**63 keeps seeds
#: representable in every JSON reader and in int64 columns).
MAX_SEED = 2**63 - 1


def real(name: str, value, *, positive: bool = False, nonnegative: bool = False,
         finite: bool = True) -> float:
    """A real number (not a bool or a string), optionally positive or non-negative, finite."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ArgumentError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    value = float(value)
    if math.isnan(value) or (finite and math.isinf(value)):
        raise ArgumentError(f"{name} must be a finite number, got {value!r}")
    if positive and not value > 0:
        raise ArgumentError(f"{name} must be positive, got {value!r}")
    if nonnegative and not value >= 0:
        raise ArgumentError(f"{name} must be >= 0, got {value!r}")
    return value


def integer(name: str, value, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """An integer (floats with an integral value are accepted; bools are not) within bounds."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ArgumentError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
    if isinstance(value, numbers.Integral):
        value = int(value)
    else:
        if not math.isfinite(value) or int(value) != value:
            raise ArgumentError(f"{name} must be an integer, got {value!r}")
        value = int(value)
    if minimum is not None and value < minimum:
        raise ArgumentError(f"{name} must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ArgumentError(f"{name} must be <= {maximum:,}, got {value:,}")
    return value


def seed(name: str, value) -> int:
    """A random seed: a non-negative integer."""
    return integer(name, value, minimum=0, maximum=MAX_SEED)


def probability(name: str, value) -> float:
    """A number in the open interval (0, 1)."""
    value = real(name, value)
    if not 0.0 < value < 1.0:
        raise ArgumentError(f"{name} must lie in (0, 1), got {value!r}")
    return value


def boolean(name: str, value) -> bool:
    """``True`` or ``False`` only: the string ``"false"`` is truthy in Python, so it is refused."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ArgumentError(f"{name} must be True or False, got {value!r} ({type(value).__name__})")


def choice(name: str, value, allowed: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ArgumentError(f"{name} must be one of {list(allowed)}, got {value!r}")
    return value


def finite_points(x, names: Sequence[str]) -> np.ndarray:
    """States as a float array of shape ``(ndim, n)``, every component finite.

    Raises
    ------
    DimensionError
        If the shape does not match the axes.
    ArgumentError
        If a component is NaN or infinite; the message names the axis.
    """
    try:
        x = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ArgumentError(f"states must be numbers for the axes {tuple(names)}, got {x!r}") from None
    if x.ndim == 1:
        x = x[:, None]
    ndim = len(names)
    if x.ndim != 2 or x.shape[0] != ndim:
        raise DimensionError(
            f"states must have shape ({ndim},) or ({ndim}, n) for axes {tuple(names)}, got {x.shape}"
        )
    bad = ~np.isfinite(x)
    if bad.any():
        d, s = np.argwhere(bad)[0]
        raise ArgumentError(
            f"state component '{names[d]}' is {x[d, s]} (state {s}); states must be finite: "
            "check the sensor or the --state value"
        )
    return x


# --------------------------------------------------------------------------- resources
#: Fraction of the available memory that one computation may plan to use.
MEMORY_FRACTION = 0.8


def available_memory() -> int:
    """Bytes this process may allocate: ``OCCTOOLBOX_MEMORY_LIMIT`` if set, else what the system
    reports as available (Linux ``MemAvailable``; physical memory elsewhere)."""
    limit = os.environ.get("OCCTOOLBOX_MEMORY_LIMIT")
    if limit:
        try:
            return int(float(limit))
        except ValueError:
            raise ArgumentError(f"OCCTOOLBOX_MEMORY_LIMIT must be a number of bytes, got {limit!r}") \
                from None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - exotic platforms
        return 8 * 2**30


def format_count(n: int) -> str:
    """A count with thousands separators, or in scientific notation past 10^15 (a grid sized from
    a step of 1e-300 has a thousand digits)."""
    if n < 10**15:
        return f"{n:,}"
    return f"{float(n):.3g}" if n < 10**308 else "more than 1e308"


def format_bytes(n: float) -> str:
    try:
        n = float(n)  # a size counted in Python ints can pass any float (a step of 1e-300)
    except OverflowError:
        n = math.inf
    if not math.isfinite(n):
        return "more than 1e308 B"
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1024 or unit == "TB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.3g} TB"  # pragma: no cover


def require_memory(what: str, needed: float, how_to_shrink: str) -> None:
    """Refuse, before any allocation, a computation whose estimate exceeds the memory budget."""
    budget = MEMORY_FRACTION * available_memory()
    if needed > budget:
        raise ResourceError(
            f"{what} needs about {format_bytes(needed)}, more than the {format_bytes(budget)} "
            f"available; {how_to_shrink} (or set OCCTOOLBOX_MEMORY_LIMIT to the bytes you allow)"
        )
