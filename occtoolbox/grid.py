"""Structured grids with named axes, periodic or bounded."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import ArgumentError, DimensionError

ANGLE_UNITS = {"deg": math.pi / 180.0, "rad": 1.0}


@dataclass(frozen=True)
class Axis:
    """One grid axis, in internal units (radians for angles).

    Parameters
    ----------
    name : str
        Identifier used in expressions and states.
    lo, hi : float
        Bounds. A bounded axis includes both; a periodic axis covers ``[lo, hi)``.
    n : int
        Number of points.
    periodic : bool
        Whether ``hi`` wraps to ``lo``.
    units : str
        Display units. ``"deg"`` values are converted to radians once, by :meth:`from_units`.
    """

    name: str
    lo: float
    hi: float
    n: int
    periodic: bool = False
    units: str = ""

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ArgumentError(f"axis name {self.name!r} must be an identifier")
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)):
            raise ArgumentError(f"axis '{self.name}': bounds must be finite")
        if self.hi <= self.lo:
            raise ArgumentError(
                f"axis '{self.name}': bounds are inverted or empty (lo={self.lo}, hi={self.hi}); "
                "give lo < hi"
            )
        if int(self.n) != self.n or self.n < 2:
            raise ArgumentError(f"axis '{self.name}': n must be an integer >= 2, got {self.n}")
        if self.periodic and self.units in ANGLE_UNITS:
            span = self.hi - self.lo
            if abs(span - 2 * math.pi) > 1e-9 * 2 * math.pi:
                raise ArgumentError(
                    f"axis '{self.name}': a periodic angle must span a full turn "
                    f"(360 deg), got {span / ANGLE_UNITS[self.units]:g} {self.units}"
                )

    @classmethod
    def from_units(
        cls,
        name: str,
        lo: float,
        hi: float,
        *,
        n: int | None = None,
        step: float | None = None,
        periodic: bool = False,
        units: str = "",
    ) -> Axis:
        """Build an axis from bounds in ``units`` and either ``n`` or ``step``."""
        scale = ANGLE_UNITS.get(units, 1.0)
        if (n is None) == (step is None):
            raise ArgumentError(f"axis '{name}': give exactly one of n or step")
        if hi <= lo:
            raise ArgumentError(
                f"axis '{name}': bounds are inverted or empty (lo={lo}, hi={hi}); give lo < hi"
            )
        if step is not None:
            if step <= 0:
                raise ArgumentError(f"axis '{name}': step must be positive, got {step}")
            cells = (hi - lo) / step
            if abs(cells - round(cells)) > 1e-9 * max(1.0, cells):
                raise ArgumentError(
                    f"axis '{name}': span {hi - lo:g} is not a whole number of steps {step:g}; "
                    "change lo, hi or step so that (hi - lo)/step is an integer"
                )
            n = round(cells) + (0 if periodic else 1)
        return cls(name, lo * scale, hi * scale, int(n), periodic, units)

    @property
    def step(self) -> float:
        """Grid spacing h."""
        return (self.hi - self.lo) / (self.n if self.periodic else self.n - 1)

    @property
    def points(self) -> np.ndarray:
        """Grid coordinates, internal units."""
        return self.lo + self.step * np.arange(self.n)

    @property
    def scale(self) -> float:
        """Factor from display units to internal units."""
        return ANGLE_UNITS.get(self.units, 1.0)

    def wrap(self, x: np.ndarray) -> np.ndarray:
        """Map coordinates of a periodic axis into ``[lo, hi)``; identity otherwise."""
        if not self.periodic:
            return x
        span = self.hi - self.lo
        return self.lo + np.mod(np.asarray(x, dtype=float) - self.lo, span)

    def to_dict(self) -> dict:
        return {
            "name": self.name, "lo": self.lo, "hi": self.hi, "n": self.n,
            "periodic": self.periodic, "units": self.units,
        }


@dataclass(frozen=True)
class Grid:
    """Tensor-product grid; states are flattened in C order (first axis slowest)."""

    axes: tuple[Axis, ...]
    _names: tuple[str, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.axes:
            raise ArgumentError("a grid needs at least one axis")
        object.__setattr__(self, "axes", tuple(self.axes))
        names = tuple(a.name for a in self.axes)
        if len(set(names)) != len(names):
            raise ArgumentError(f"axis names must be unique, got {names}")
        object.__setattr__(self, "_names", names)

    @property
    def names(self) -> tuple[str, ...]:
        return self._names

    @property
    def ndim(self) -> int:
        return len(self.axes)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(a.n for a in self.axes)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def steps(self) -> np.ndarray:
        return np.array([a.step for a in self.axes])

    @property
    def periodic(self) -> np.ndarray:
        return np.array([a.periodic for a in self.axes], dtype=bool)

    def index(self, name: str) -> int:
        try:
            return self._names.index(name)
        except ValueError:
            raise ArgumentError(f"no axis named {name!r}; axes are {self._names}") from None

    def coordinates(self) -> np.ndarray:
        """All grid points as an array of shape ``(ndim, size)``."""
        mesh = np.meshgrid(*[a.points for a in self.axes], indexing="ij")
        return np.stack([m.ravel() for m in mesh])

    def as_points(self, x) -> np.ndarray:
        """Validate a batch of states: returns shape ``(ndim, n)`` (a single state gives n = 1)."""
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:
            x = x[:, None]
        if x.ndim != 2 or x.shape[0] != self.ndim:
            raise DimensionError(
                f"states must have shape ({self.ndim},) or ({self.ndim}, n) for axes {self.names}, "
                f"got {x.shape}"
            )
        return x

    def nearest_index(self, x) -> np.ndarray:
        """Flat index of the nearest grid point; bounded axes are clipped, periodic ones wrap."""
        x = self.as_points(x)
        flat = np.zeros(x.shape[1], dtype=np.int64)
        for d, axis in enumerate(self.axes):
            k = np.rint((axis.wrap(x[d]) - axis.lo) / axis.step).astype(np.int64)
            k = np.mod(k, axis.n) if axis.periodic else np.clip(k, 0, axis.n - 1)
            flat = flat * axis.n + k
        return flat

    def interpolate(self, values: np.ndarray, x) -> np.ndarray:
        """Multilinear interpolation of grid ``values`` (flat) at states ``x``, periodic wrap."""
        x = self.as_points(x)
        values = np.asarray(values).reshape(self.shape)
        lower, weights = [], []
        for d, axis in enumerate(self.axes):
            t = (axis.wrap(x[d]) - axis.lo) / axis.step
            if not axis.periodic:
                t = np.clip(t, 0.0, axis.n - 1)
            k = np.floor(t).astype(np.int64)
            if not axis.periodic:
                k = np.minimum(k, axis.n - 2)
            lower.append(k)
            weights.append(t - k)
        out = np.zeros(x.shape[1])
        for corner in range(2 ** self.ndim):
            w = np.ones(x.shape[1])
            idx = []
            for d, axis in enumerate(self.axes):
                bit = (corner >> d) & 1
                k = lower[d] + bit
                idx.append(np.mod(k, axis.n) if axis.periodic else k)
                w = w * (weights[d] if bit else 1.0 - weights[d])
            out += w * values[tuple(idx)]
        return out

    def parse_state(self, text_or_mapping) -> np.ndarray:
        """A state from ``"r=204,phi=0,alpha=0"`` or a mapping, in the axes' display units."""
        if isinstance(text_or_mapping, str):
            items = {}
            for part in text_or_mapping.split(","):
                if "=" not in part:
                    raise ArgumentError(f"bad state component {part!r}; write name=value, e.g. "
                                        f"{','.join(n + '=0' for n in self.names)}")
                k, v = part.split("=", 1)
                try:
                    items[k.strip()] = float(v)
                except ValueError:
                    raise ArgumentError(f"state component {k.strip()!r}: {v!r} is not a number") from None
        else:
            items = dict(text_or_mapping)
        missing = [n for n in self.names if n not in items]
        extra = [k for k in items if k not in self.names]
        if missing or extra:
            raise ArgumentError(f"state must name exactly the axes {list(self.names)}; "
                                f"missing {missing}, unknown {extra}")
        return np.array([items[a.name] * a.scale for a in self.axes])

    def to_dict(self) -> list[dict]:
        return [a.to_dict() for a in self.axes]
