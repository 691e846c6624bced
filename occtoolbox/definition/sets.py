"""Target and avoid sets: closed boxes and half-spaces on named axes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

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


def box_arrays(grid: Grid, region: Region) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis bounds ``(lo, hi)`` of a box or half-space, infinite on the axes it leaves free.

    A face on a bounded grid edge (or beyond it) extends to infinity, so that a state the lookup
    clips to the edge counts as inside. The compiled simulators take a region as these arrays.
    """
    lo = np.full(grid.ndim, -np.inf)
    hi = np.full(grid.ndim, np.inf)
    if isinstance(region, Box):
        for name, a, b in region.bounds:
            d = grid.index(name)
            lo[d], hi[d] = a, b
    elif isinstance(region, HalfSpace):
        d = grid.index(region.axis)
        if region.side == "le":
            hi[d] = region.value
        else:
            lo[d] = region.value
    for d, axis in enumerate(grid.axes):
        if axis.periodic:
            if np.isinf(lo[d]):
                lo[d], hi[d] = axis.lo, axis.hi
            continue
        tol = BOUNDARY_TOLERANCE * axis.step
        if lo[d] <= axis.lo + tol:
            lo[d] = -np.inf
        if hi[d] >= axis.hi - tol:
            hi[d] = np.inf
    return lo, hi


def segment_entry(grid: Grid, lo: np.ndarray, hi: np.ndarray, start: np.ndarray,
                  end: np.ndarray) -> np.ndarray:
    """Where the straight segments from ``start`` (outside the box ``[lo, hi]``, per axis, infinite
    where it leaves an axis free) to ``end`` (inside) enter it, as a fraction of each segment.

    A segment that ends inside a box entered it where it crossed the last of the faces it had to
    cross (the slab method). On a periodic axis the face is the one the segment moves toward,
    measured from the box's lower face modulo the period; ``end`` is unwrapped (``end - start`` is
    the move itself).
    """
    fraction = np.zeros(start.shape[1])
    for d, axis in enumerate(grid.axes):
        if not (np.isfinite(lo[d]) or np.isfinite(hi[d])):
            continue
        delta = end[d] - start[d]
        if axis.periodic:
            span = axis.hi - axis.lo
            if hi[d] - lo[d] >= span:
                continue
            a = np.mod(start[d] - lo[d], span)  # from the lower face, upward
            outside = a > hi[d] - lo[d]
            gap = np.where(delta > 0, span - a, a - (hi[d] - lo[d]))
        else:
            below = start[d] < lo[d]
            outside = below | (start[d] > hi[d])
            gap = np.where(below, lo[d] - start[d], start[d] - hi[d])
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(outside & (delta != 0), gap / np.abs(delta), 0.0)
        fraction = np.maximum(fraction, np.clip(f, 0.0, 1.0))
    return fraction


#: Rows of :func:`face_band`'s array, per axis.
BAND_ROWS = ("centre", "span", "node_below", "nearest_below", "face_below", "face_above",
             "nearest_above", "node_above")


class TargetFaces(NamedTuple):
    """A target box as :func:`occtoolbox.core.table_kernels.face_corner_table` reads it."""

    node_in: np.ndarray  # (ndim, largest n): whether each axis' nodes lie in the box's range
    lo: np.ndarray  # the box's bounds per axis (box_arrays: infinite where it leaves an axis free)
    hi: np.ndarray
    tol: np.ndarray  # the boundary tolerance per axis


def target_faces(grid: Grid, target: Box) -> TargetFaces:
    """The target's bounds and which nodes of each axis lie in its range, with
    :meth:`Box.contains`'s tolerance, for interpolation that keeps the faces where they are."""
    lo, hi = box_arrays(grid, target)
    node_in = np.zeros((grid.ndim, max(a.n for a in grid.axes)), dtype=np.bool_)
    for d, axis in enumerate(grid.axes):
        tol = BOUNDARY_TOLERANCE * axis.step
        points = axis.points
        if axis.periodic:
            span = axis.hi - axis.lo
            offset = np.mod(points - lo[d], span)
            node_in[d, :axis.n] = (offset <= hi[d] - lo[d] + tol) | (offset >= span - tol)
        else:
            node_in[d, :axis.n] = (points >= lo[d] - tol) & (points <= hi[d] + tol)
    return TargetFaces(node_in, lo, hi, BOUNDARY_TOLERANCE * np.asarray(grid.steps, dtype=float))


def face_corner_weights(grid: Grid, faces: TargetFaces, x: np.ndarray):
    """:meth:`Grid.corner_weights` of the points ``x`` with the target's faces where they are
    (:func:`occtoolbox.core.table_kernels.face_corner_table`): corner indices and weights, both
    ``(n, 2^ndim)``, and the weight ``(n,)`` that goes to the target at its faces."""
    from occtoolbox.core.table_kernels import face_corner_table

    x = np.ascontiguousarray(grid.as_points(x), dtype=float)
    n, corners = x.shape[1], 2 ** grid.ndim
    index = np.empty((n, corners), dtype=np.int64)
    weight = np.empty((n, corners))
    face = np.empty(n)
    face_corner_table(x, *grid.corner_arrays(), faces.node_in, faces.lo, faces.hi, faces.tol,
                      index, weight, face)
    return index, weight, face


def face_band(grid: Grid, target: Region | None) -> np.ndarray:
    """Where a lookup of the policy table next to ``target`` would read the target's nodes.

    A state outside the target but less than a cell from one of its faces can have target nodes
    among the nodes a lookup reads (the nearest, or a multilinear cell's corners of non-zero
    weight). Their control was chosen by no solver (the target absorbs), and no one node's control
    serves every state around it: beside a corner of a box, a state on the line of one face wants
    to fly along that line and one off the corner across it. So where a lookup at a state outside
    would read a target node, it reads the table at the state moved, on each axis where it lies
    between a face and the last node outside that face, onto that node
    (:func:`occtoolbox.core.table_kernels.off_faces`): the nodes read are then all outside, and
    they are the nodes beside the state on its own side of each face. Every other read is left
    as it is.

    Returns
    -------
    ndarray, shape (8, ndim)
        Per axis (rows named by :data:`BAND_ROWS`): the box's centre and the period (``inf`` on a
        bounded axis), then, as offsets from the centre (the shorter way round on a periodic
        axis), the last node below the box, the half-way point between it and the first node in
        the box less the boundary tolerance (below which the nearest node is outside), the lower
        face (less the tolerance), the upper face, and the same two points above. Infinite where there is no
        such face or node, so that a problem without a target reads the table where the state is.
    """
    band = np.empty((len(BAND_ROWS), grid.ndim))
    band[0], band[1] = 0.0, np.inf
    band[2:5] = -np.inf
    band[5:8] = np.inf
    if target is None:
        return band
    lo, hi = box_arrays(grid, target)
    for d, axis in enumerate(grid.axes):
        tol = BOUNDARY_TOLERANCE * axis.step
        span = axis.hi - axis.lo
        if axis.periodic:
            if hi[d] - lo[d] >= span - tol:
                continue  # the whole circle: no face
            centre = 0.5 * (lo[d] + hi[d])
            band[0, d], band[1, d] = centre, span
            nodes = axis.offset(axis.points, centre)
            faces = (lo[d] - centre - tol, hi[d] - centre + tol)
        else:
            nodes = axis.points
            faces = (lo[d] - tol, hi[d] + tol)
        below = nodes[nodes < faces[0]]
        above = nodes[nodes > faces[1]]
        inside = nodes[(nodes >= faces[0]) & (nodes <= faces[1])]
        if not inside.size:
            band[3, d], band[6, d] = np.inf, -np.inf  # no node of the box on this axis to read
        if np.isfinite(faces[0]) and below.size:
            band[2, d], band[4, d] = below.max(), faces[0]
            if inside.size:  # less the tolerance: where rint might round either way, move
                band[3, d] = 0.5 * (below.max() + inside.min()) - tol
        if np.isfinite(faces[1]) and above.size:
            band[5, d], band[7, d] = faces[1], above.min()
            if inside.size:
                band[6, d] = 0.5 * (inside.max() + above.min()) + tol
    return band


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
