"""Target and avoid sets: closed boxes and half-spaces on named axes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occtoolbox.core.checks import choice, real
from occtoolbox.definition.grid import Grid
from occtoolbox.errors import ArgumentError

#: Monitoring a diffusion only at the ends of steps of length dt misses crossings in between: on average
#: the discretely watched path hits a barrier as if it were ``BGK * sigma * sqrt(dt)`` further away
#: (Broadie, Glasserman and Kou, 1997; the constant is -zeta(1/2)/sqrt(2 pi)). Moving a target's faces
#: out by that much turns the O(sqrt(dt)) bias of the hitting time into O(dt). Used by the closed-loop
#: check and by the semi-Lagrangian chain, both of which look at the state once per step.
BGK = 0.5826

#: Closed sets are tested with this tolerance times the axis step, so that grid points lying exactly
#: on a face (such as phi = +-10 deg on a 5 deg grid) count as inside despite rounding.
BOUNDARY_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Box:
    """Closed box ``lo_k <= x_k <= hi_k`` on the named axes; unnamed axes are unconstrained.

    ``bounds`` maps an axis name to ``(lo, hi)`` in internal units. On a periodic axis the interval is
    taken modulo the period, so ``(-10 deg, 10 deg)`` contains ``359 deg``.
    """

    bounds: tuple[tuple[str, float, float], ...]

    def __post_init__(self) -> None:
        if not isinstance(self.bounds, (tuple, list)) or not all(
                isinstance(b, (tuple, list)) and len(b) == 3 and isinstance(b[0], str)
                for b in self.bounds):
            raise ArgumentError("box bounds must be (axis name, lo, hi) triples")
        bounds = tuple((name, real(f"box lo on '{name}'", lo), real(f"box hi on '{name}'", hi))
                       for name, lo, hi in self.bounds)
        object.__setattr__(self, "bounds", bounds)
        for name, lo, hi in bounds:
            if hi < lo:
                raise ArgumentError(
                    f"box on '{name}' is empty (lo={lo:g} > hi={hi:g}); give lo <= hi"
                )

    @classmethod
    def of(cls, **bounds: tuple[float, float]) -> Box:
        return cls(tuple((k, float(v[0]), float(v[1])) for k, v in bounds.items()))

    def contains(self, grid: Grid, x: np.ndarray, widen: np.ndarray | None = None) -> np.ndarray:
        """Boolean mask of the states ``x`` (shape ``(ndim, n)``) inside the closed box.

        ``widen`` (shape ``(ndim, n)``, optional) moves each face out by that much per state.
        """
        x = grid.as_points(x)
        inside = np.ones(x.shape[1], dtype=bool)
        for name, lo, hi in self.bounds:
            d = grid.index(name)
            axis = grid.axes[d]
            tol = BOUNDARY_TOLERANCE * axis.step
            if widen is not None:
                tol = tol + widen[d]
            if axis.periodic:
                span = axis.hi - axis.lo
                offset = np.mod(x[d] - lo, span)
                inside &= (offset <= hi - lo + tol) | (offset >= span - tol)
            else:
                inside &= (x[d] >= lo - tol) & (x[d] <= hi + tol)
        return inside

    def to_dict(self) -> dict:
        return {"type": "box", "bounds": [[n, lo, hi] for n, lo, hi in self.bounds]}


@dataclass(frozen=True)
class HalfSpace:
    """One side of an axis: ``x_axis <= value`` (side='le') or ``x_axis >= value`` (side='ge')."""

    axis: str
    side: str
    value: float

    def __post_init__(self) -> None:
        choice("half-space side", self.side, ("le", "ge"))
        object.__setattr__(self, "value", real(f"half-space value on '{self.axis}'", self.value))

    def contains(self, grid: Grid, x: np.ndarray) -> np.ndarray:
        x = grid.as_points(x)
        d = grid.index(self.axis)
        tol = BOUNDARY_TOLERANCE * grid.axes[d].step
        if self.side == "le":
            return x[d] <= self.value + tol
        return x[d] >= self.value - tol

    def to_dict(self) -> dict:
        return {"type": "halfspace", "axis": self.axis, "side": self.side, "value": self.value}


Region = Box | HalfSpace


def face_sources(grid: Grid, inside: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nodes of ``inside`` (a flat mask) that border a node outside it, and for each the node
    outside to copy a control from.

    A node borders the outside when a face neighbour (one step along one axis; periodic axes wrap,
    bounded ones end at the grid's edge) lies outside ``inside``. Its source is the node reached by
    stepping outward on every axis where that leaves ``inside``, upward first: for a box, that node
    is outside (it is so on every axis stepped along), and it is the node diagonally across an
    edge or corner of the box. These are the only nodes of a box that a nearest or multilinear
    lookup at a state outside the box reads: such a state is beyond a face on some axis, so the
    node it reads is one step inside of a node outside on that axis.

    Returns
    -------
    faces, sources : ndarray of int64
        Flat indices, of equal length.
    """
    inside = np.asarray(inside, dtype=bool)
    nodes = np.flatnonzero(inside)
    k = np.stack(np.unravel_index(nodes, grid.shape)) if nodes.size else \
        np.zeros((grid.ndim, 0), dtype=np.int64)
    source = k.copy()
    for d, axis in enumerate(grid.axes):
        for sign in (1, -1):
            j = k.copy()
            j[d] += sign
            if axis.periodic:
                j[d] %= axis.n
                on_grid = np.ones(nodes.size, dtype=bool)
            else:
                on_grid = (j[d] >= 0) & (j[d] < axis.n)
                j[d] = np.clip(j[d], 0, axis.n - 1)
            leaves = on_grid & ~inside[np.ravel_multi_index(tuple(j), grid.shape)]
            step_here = leaves & (source[d] == k[d])  # upward wins where both sides leave
            source[d] = np.where(step_here, j[d], source[d])
    moved = np.any(source != k, axis=0)
    return nodes[moved], np.ravel_multi_index(tuple(source[:, moved]), grid.shape).astype(np.int64)


def cells_outside(box: Box, grid: Grid, x: np.ndarray) -> np.ndarray:
    """Chebyshev distance of the states ``x`` (shape ``(ndim, n)``) from ``box``, in cells of each
    axis (0 inside; periodic axes measured the short way round)."""
    x = grid.as_points(x)
    cells = np.zeros(x.shape[1])
    for name, lo, hi in box.bounds:
        d = grid.index(name)
        axis = grid.axes[d]
        outside = np.maximum(np.abs(axis.offset(x[d], 0.5 * (lo + hi))) - 0.5 * (hi - lo), 0.0)
        cells = np.maximum(cells, outside / axis.step)
    return cells


def union_contains(regions: tuple[Region, ...], grid: Grid, x: np.ndarray) -> np.ndarray:
    """Mask of states inside any of ``regions`` (all False for an empty tuple)."""
    x = grid.as_points(x)
    mask = np.zeros(x.shape[1], dtype=bool)
    for region in regions:
        mask |= region.contains(grid, x)
    return mask
