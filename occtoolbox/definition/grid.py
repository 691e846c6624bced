"""Structured grids with named axes, periodic or bounded."""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field, replace

import numpy as np

from occtoolbox.core.checks import finite_points, integer, real
from occtoolbox.core.table_kernels import corner_table
from occtoolbox.definition.expressions import RESERVED
from occtoolbox.errors import ArgumentError

#: The closed list of axis units and their factor to internal units. Angles are radians inside the
#: library; ``""`` is a plain number (a length, a speed), stored as given.
UNITS = {"": 1.0, "rad": 1.0, "deg": math.pi / 180.0}
ANGLE_UNITS = {k: v for k, v in UNITS.items() if k}
_UNIT_ALIASES = {"degree": "deg", "degrees": "deg", "°": "deg", "radian": "rad", "radians": "rad",
                 "none": "", "1": ""}


def check_units(units, where: str) -> str:
    """``units`` if it is in :data:`UNITS`, else an error that suggests the nearest one."""
    if not isinstance(units, str):
        raise ArgumentError(f"{where}: units must be a string, one of {sorted(UNITS)}")
    if units in UNITS:
        return units
    guess = _UNIT_ALIASES.get(units.strip().lower())
    if guess is None:
        close = difflib.get_close_matches(units.strip().lower(), [u for u in UNITS if u], n=1)
        guess = close[0] if close else None
    hint = f"; did you mean {guess!r}?" if guess is not None else ""
    raise ArgumentError(f"{where}: unknown units {units!r}; use one of {sorted(UNITS)} "
                        f"(\"\" for plain numbers){hint}")


def check_name(name, what: str) -> str:
    """An identifier that shadows no constant or function of the expression language."""
    if not isinstance(name, str) or not name.isidentifier():
        raise ArgumentError(f"{what} name {name!r} must be an identifier (letters, digits, _)")
    if name in RESERVED:
        raise ArgumentError(f"{what} name {name!r} is reserved by the expression language "
                            f"({sorted(RESERVED)}); rename it")
    return name


def graded_coordinate(x, centre: float, width: float):
    """The internal coordinate ``asinh((x - centre) / width)`` of a graded axis (:attr:`Axis.grade`)."""
    return np.arcsinh((np.asarray(x, dtype=float) - centre) / width)


def graded_value(y, centre: float, width: float):
    """The inverse of :func:`graded_coordinate`."""
    return centre + width * np.sinh(np.asarray(y, dtype=float))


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
    grade : (float, float), optional
        ``(centre, width)`` of a graded axis (``[[axis]] grade`` of a problem file,
        :mod:`occtoolbox.definition.grading`): its internal coordinate is
        ``asinh((x - centre) / width)`` of the displayed ``x``, uniform in the former and crowded
        toward ``centre`` in the latter. Bounded axes without units only.
    """

    name: str
    lo: float
    hi: float
    n: int
    periodic: bool = False
    units: str = ""
    grade: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        check_name(self.name, "axis")
        object.__setattr__(self, "lo", real(f"axis '{self.name}': lo", self.lo))
        object.__setattr__(self, "hi", real(f"axis '{self.name}': hi", self.hi))
        if self.hi <= self.lo:
            raise ArgumentError(
                f"axis '{self.name}': bounds are inverted or empty (lo={self.lo}, hi={self.hi}); "
                "give lo < hi"
            )
        object.__setattr__(self, "n", integer(f"axis '{self.name}': n", self.n, minimum=2))
        if not isinstance(self.periodic, bool):
            raise ArgumentError(f"axis '{self.name}': periodic must be True or False")
        check_units(self.units, f"axis '{self.name}'")
        if self.periodic and self.units in ANGLE_UNITS:
            span = self.hi - self.lo
            if abs(span - 2 * math.pi) > 1e-9 * 2 * math.pi:
                raise ArgumentError(
                    f"axis '{self.name}': a periodic angle must span a full turn "
                    f"(360 deg), got {span / ANGLE_UNITS[self.units]:g} {self.units}"
                )
        if self.grade is not None:
            if self.periodic or self.units:
                raise ArgumentError(f"axis '{self.name}': only a bounded axis without units can be "
                                    "graded")
            if not (isinstance(self.grade, (tuple, list)) and len(self.grade) == 2):
                raise ArgumentError(f"axis '{self.name}': grade is (centre, width), got "
                                    f"{self.grade!r}")
            centre = real(f"axis '{self.name}': grade centre", self.grade[0])
            width = real(f"axis '{self.name}': grade width", self.grade[1], positive=True)
            object.__setattr__(self, "grade", (centre, width))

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
        scale = UNITS[check_units(units, f"axis '{name}'")]
        lo, hi = real(f"axis '{name}': lo", lo), real(f"axis '{name}': hi", hi)
        if (n is None) == (step is None):
            raise ArgumentError(f"axis '{name}': give exactly one of n or step")
        if hi <= lo:
            raise ArgumentError(
                f"axis '{name}': bounds are inverted or empty (lo={lo}, hi={hi}); give lo < hi"
            )
        if step is not None:
            step = real(f"axis '{name}': step", step, positive=True)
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
        """Factor from display units to internal units (of an axis that is not graded)."""
        return UNITS[self.units]

    def from_display(self, value):
        """Internal coordinates of ``value`` in display units (degrees, or a graded axis's ``x``)."""
        if self.grade is None:
            return value * self.scale
        return graded_coordinate(value, *self.grade)

    def to_display(self, value):
        """Display units of internal coordinates ``value``: the inverse of :meth:`from_display`."""
        if self.grade is None:
            return value / self.scale
        return graded_value(value, *self.grade)

    def wrap(self, x: np.ndarray) -> np.ndarray:
        """Map coordinates of a periodic axis into ``[lo, hi)``; identity otherwise."""
        if not self.periodic:
            return x
        span = self.hi - self.lo
        return self.lo + np.mod(np.asarray(x, dtype=float) - self.lo, span)

    def offset(self, x: np.ndarray, centre: float) -> np.ndarray:
        """``x - centre``, on a periodic axis the shorter way round (in ``[-span/2, span/2)``)."""
        a = x - centre
        if not self.periodic:
            return a
        span = self.hi - self.lo
        return np.mod(a + 0.5 * span, span) - 0.5 * span

    def to_dict(self) -> dict:
        out = {
            "name": self.name, "lo": self.lo, "hi": self.hi, "n": self.n,
            "periodic": self.periodic, "units": self.units,
        }
        if self.grade is not None:  # only then: the hashes of other problems stay as they were
            out["grade"] = list(self.grade)
        return out


@dataclass(frozen=True, repr=False)
class Grid:
    """Tensor-product grid; states are flattened in C order (first axis slowest)."""

    axes: tuple[Axis, ...]
    _names: tuple[str, ...] = field(init=False, repr=False)

    def __repr__(self) -> str:
        parts = []
        for a in self.axes:
            lo, hi = a.to_display(a.lo), a.to_display(a.hi)
            units = f" {a.units}" if a.units else " graded" if a.grade else ""
            parts.append(f"{a.name} [{lo:.4g}, {hi:.4g}{')' if a.periodic else ']'}{units} x{a.n}")
        return f"Grid({'; '.join(parts)}: {self.size:,} states)"

    def __post_init__(self) -> None:
        if not isinstance(self.axes, (tuple, list)) or not self.axes:
            raise ArgumentError("a grid needs at least one axis")
        object.__setattr__(self, "axes", tuple(self.axes))
        if not all(isinstance(a, Axis) for a in self.axes):
            raise ArgumentError("grid axes must be Axis objects")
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
        return math.prod(self.shape)  # exact: numpy's int64 product could overflow

    @property
    def steps(self) -> np.ndarray:
        return np.array([a.step for a in self.axes])

    @property
    def periodic(self) -> np.ndarray:
        return np.array([a.periodic for a in self.axes], dtype=bool)

    def lookup_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(lo, step, n, periodic)`` per axis, the arrays the compiled table reads of
        :mod:`occtoolbox.core.table_kernels` take the grid as."""
        return (np.array([a.lo for a in self.axes]), self.steps,
                np.array([a.n for a in self.axes], dtype=np.int64), self.periodic)

    def corner_arrays(self) -> tuple[np.ndarray, ...]:
        """:meth:`lookup_arrays` and each axis' span ``hi - lo``: the grid as
        :func:`occtoolbox.core.table_kernels.corner_table` and its face-aware twin take it."""
        return (*self.lookup_arrays(), np.array([a.hi - a.lo for a in self.axes]))

    def refined(self) -> Grid:
        """The grid with every step halved; it contains every node of this one (a bounded axis of
        ``n`` nodes gets ``2n - 1``, a periodic one ``2n``)."""
        return Grid(tuple(replace(a, n=2 * a.n if a.periodic else 2 * a.n - 1)
                          for a in self.axes))

    def coarsened(self) -> Grid:
        """The grid with every step about doubled over the same intervals: a bounded axis of
        ``n >= 5`` nodes gets ``n // 2 + 1`` (every other node where ``n`` is odd, a step
        ``2 (n - 1) / n`` times this one's where it is even), a periodic axis of an even ``n >= 8``
        gets ``n / 2``; other axes are kept. It nests in this grid only where every ``n`` is odd
        (bounded) or even (periodic)."""
        axes = []
        for a in self.axes:
            if a.periodic:
                n = a.n // 2 if a.n % 2 == 0 and a.n >= 8 else a.n
            else:
                n = a.n // 2 + 1 if a.n >= 5 else a.n
            axes.append(replace(a, n=n))
        return Grid(tuple(axes))

    def extended(self, margins) -> Grid:
        """The grid with whole cells added beyond bounded edges: ``margins`` holds ``(axis, below,
        above)`` triples in internal units, each rounded up to a whole number of steps. The steps
        are unchanged, so the grid contains every node of this one."""
        extra = {name: (below, above) for name, below, above in margins}
        axes = []
        for a in self.axes:
            if a.name not in extra:
                axes.append(a)
                continue
            if a.periodic:
                raise ArgumentError(f"axis {a.name!r} is periodic; it has no edge to extend")
            below, above = (math.ceil(m / a.step - 1e-9) for m in extra[a.name])
            axes.append(replace(a, lo=a.lo - below * a.step, hi=a.hi + above * a.step,
                                n=a.n + below + above))
        return Grid(tuple(axes))

    def index(self, name: str) -> int:
        try:
            return self._names.index(name)
        except ValueError:
            raise ArgumentError(f"no axis named {name!r}; axes are {self._names}") from None

    def coordinates(self) -> np.ndarray:
        """All grid points as an array of shape ``(ndim, size)``."""
        mesh = np.meshgrid(*[a.points for a in self.axes], indexing="ij")
        return np.stack([m.ravel() for m in mesh])

    def coordinates_of(self, flat: np.ndarray) -> np.ndarray:
        """The grid points of the flat indices ``flat``, shape ``(ndim, len(flat))``: the columns
        :meth:`coordinates` has there, without building all of them."""
        index = np.unravel_index(np.asarray(flat, dtype=np.int64), self.shape)
        return np.stack([a.points[i] for a, i in zip(self.axes, index, strict=True)])

    def as_points(self, x) -> np.ndarray:
        """Validate a batch of states: returns shape ``(ndim, n)`` (a single state gives n = 1).

        Raises DimensionError for a wrong shape and ArgumentError, naming the axis, for a NaN or
        infinite component: a non-finite state has no nearest grid point."""
        return finite_points(x, self.names)

    def nearest_index(self, x) -> np.ndarray:
        """Flat index of the nearest grid point; bounded axes are clipped, periodic ones wrap."""
        x = self.as_points(x)
        flat = np.zeros(x.shape[1], dtype=np.int64)
        for d, axis in enumerate(self.axes):
            k = np.rint((axis.wrap(x[d]) - axis.lo) / axis.step).astype(np.int64)
            k = np.mod(k, axis.n) if axis.periodic else np.clip(k, 0, axis.n - 1)
            flat = flat * axis.n + k
        return flat

    def corner_weights(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Flat indices and multilinear weights of the ``2^ndim`` grid points around each state of
        ``x``, both of shape ``(n, 2^ndim)``; periodic axes wrap, bounded ones are clipped. Corner
        ``c`` takes the upper point on axis ``d`` where bit ``d`` of ``c`` is set.

        Computed by :func:`occtoolbox.core.table_kernels.corner_table` (numba, in parallel): the
        semi-Lagrangian chain calls it for every branch point of every state.
        """
        x = np.ascontiguousarray(self.as_points(x), dtype=float)
        n, corners = x.shape[1], 2 ** self.ndim
        index = np.empty((n, corners), dtype=np.int64)
        weight = np.empty((n, corners))
        corner_table(x, *self.corner_arrays(), index, weight)
        return index, weight

    def interpolate(self, values: np.ndarray, x) -> np.ndarray:
        """Multilinear interpolation of grid ``values`` (flat) at states ``x``, periodic wrap."""
        index, weight = self.corner_weights(x)
        values = np.asarray(values).reshape(self.shape).ravel()  # refuses a wrong size
        out = np.zeros(index.shape[0])
        for corner in range(index.shape[1]):  # summed corner by corner, in a fixed order
            out += weight[:, corner] * values[index[:, corner]]
        return out

    def interpolate_onto(self, values: np.ndarray, grid: Grid, chunk: int = 1 << 16) -> np.ndarray:
        """:meth:`interpolate` at every node of ``grid``, a chunk of nodes at a time, so that the
        nodes' coordinates are never all held (a fine grid's are ``8 ndim`` bytes a state)."""
        out = np.empty(grid.size)
        for lo in range(0, grid.size, chunk):
            flat = np.arange(lo, min(grid.size, lo + chunk))
            out[lo:lo + flat.size] = self.interpolate(values, grid.coordinates_of(flat))
        return out

    def on_edge(self, x: np.ndarray, d: int, upper: bool) -> np.ndarray:
        """Whether each point of ``x`` (internal units, ``(ndim, n)``) lies on the lower (or, with
        ``upper``, the upper) edge of axis ``d``, to 1e-9 of a step."""
        axis = self.axes[d]
        return np.isclose(x[d], axis.hi if upper else axis.lo, rtol=0.0, atol=1e-9 * axis.step)

    def require_inside(self, x, what: str = "state") -> np.ndarray:
        """``x`` (internal units, shape ``(ndim,)`` or ``(ndim, n)``) as points, refused with an
        :class:`ArgumentError` naming the axis where a state lies beyond a bounded edge.

        Lookups clip there (r beyond R_max reads R_max), which is right for a flown controller and
        wrong for a number reported at that state: U and V beyond an edge are not the grid's."""
        points = self.as_points(x)
        for d, axis in enumerate(self.axes):
            if axis.periodic:
                continue
            tol = 1e-9 * axis.step
            bad = (points[d] < axis.lo - tol) | (points[d] > axis.hi + tol)
            if bad.any():
                v = float(axis.to_display(points[d, int(np.argmax(bad))]))
                units = f" {axis.units}" if axis.units else ""
                raise ArgumentError(
                    f"{what} component {axis.name}={v:.6g}{units} is outside the grid's "
                    f"[{float(axis.to_display(axis.lo)):.6g}, {float(axis.to_display(axis.hi)):.6g}]"
                    f"{units}; give a state "
                    "inside the grid (U and V are not known beyond it)")
        return points

    def parse_state(self, text_or_mapping) -> np.ndarray:
        """A state from ``"r=204,phi=0,alpha=0"`` or a mapping, in the axes' display units."""
        example = ",".join(n + "=0" for n in self.names)
        if isinstance(text_or_mapping, str):
            items = {}
            for part in text_or_mapping.split(","):
                if "=" not in part:
                    raise ArgumentError(f"bad state component {part[:40]!r}; write name=value, e.g. "
                                        f"{example}")
                k, v = (t.strip() for t in part.split("=", 1))
                if k in items:
                    raise ArgumentError(f"state component {k[:40]!r} is given twice; e.g. {example}")
                try:
                    items[k] = float(v)
                except ValueError:
                    raise ArgumentError(f"state component {k[:40]!r}: {v[:40]!r} is not a number") \
                        from None
        elif hasattr(text_or_mapping, "items"):
            items = dict(text_or_mapping)
        else:
            raise ArgumentError(f"a state is a string such as {example!r} or a mapping, got "
                                f"{type(text_or_mapping).__name__}")
        missing = [n for n in self.names if n not in items]
        extra = [str(k)[:40] for k in items if k not in self.names]
        if missing or extra:
            raise ArgumentError(f"state must name exactly the axes {list(self.names)}; "
                                f"missing {missing}, unknown {extra}")
        values = []
        for a in self.axes:
            v = real(f"state component '{a.name}'", items[a.name])  # refuses nan, inf, 1e400
            values.append(float(a.from_display(v)))
        return np.array(values)

    def to_dict(self) -> list[dict]:
        return [a.to_dict() for a in self.axes]
