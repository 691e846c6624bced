"""Open edges: where a controller, flown as a lookup table, leaves its grid, and how far it goes.

A chain reflects at the grid's bounded edges. A flown path does not: it passes the edge and flies on
with the edge's controls (nearest lookup clips), until the dynamics bring it back or it reaches the
target. Where the policy's drift points out of the grid at an edge, the chain's U is then too short
near that edge (docs/method.md, "Open edges"). ``[solver] bk_margin`` fixes it by computing U on a
grid extended beyond such edges; :func:`derive_margins` finds those edges and the extension from
the problem and its policy, so that a user need not know the key.

The estimate is deterministic: every node on a bounded edge where the flown drift points outward
starts a noise-free path of the controller as flown, and the path's largest excursion beyond each
edge is measured until it is back on the grid or in the target. Noise widens the excursion by
``NOISE_SIGMAS`` standard deviations of the diffusion over the longest time a path spent outside,
and :data:`EXTRA_CELLS` cells are added for the cell the lookup rounds to. A path still outside after
:data:`HORIZON_TRAVERSALS` crossings of the grid never comes back: no margin can hold it, and the
estimate says so, naming ``solver.bk_margin``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from occtoolbox.definition.sets import union_contains

#: Excursions shorter than this many cells take no margin (nearest lookup reads the edge's node).
MIN_EXCURSION = 0.5
#: Outward drifts below this fraction of the largest on the edge are rounding, not outward.
ROUNDING = 1e-9
#: Standard deviations of the noise added to the deterministic excursion.
NOISE_SIGMAS = 3.0
#: Whole cells added beyond the measured excursion.
EXTRA_CELLS = 2
#: A path still outside after this many crossings of the grid (in median cell-crossing times) is
#: taken never to return.
HORIZON_TRAVERSALS = 4
#: Steps per cell crossing of the fastest starting path.
STEPS_PER_CELL = 2


@dataclass(frozen=True)
class EdgeEstimate:
    """The open edges of a flown controller and the margins that hold its paths.

    Attributes
    ----------
    margins : tuple of (axis, below, above)
        Internal units, whole cells, for :meth:`occtoolbox.definition.grid.Grid.extended`; empty where no path
        leaves the grid.
    excursions : dict
        ``"axis below"`` / ``"axis above"`` -> the largest noise-free excursion beyond that edge.
    unbounded : tuple of str
        Edges ("axis below" / "axis above") that paths leave and do not come back to, or only after
        going further out than the grid is wide; they get no margin.
    starts : int
        Edge nodes whose flown drift points out of the grid.
    """

    margins: tuple[tuple[str, float, float], ...]
    excursions: dict
    unbounded: tuple[str, ...]
    starts: int

    @property
    def message(self) -> str:
        """One line for the user."""
        if self.unbounded:
            return (f"paths of the controller leave the grid at {', '.join(self.unbounded)} and do "
                    "not come back, so no margin beyond the edge holds them; widen the grid there, "
                    "or set [solver] bk_margin by hand")
        if not self.margins:
            return "no edge is open: the flown drift points into the grid at every bounded edge"
        parts = [f"{name} -{below:g}/+{above:g}" for name, below, above in self.margins]
        return (f"U computed beyond the open edges, {', '.join(parts)} (derived from "
                f"{self.starts:,} outward edge nodes; set [solver] bk_margin to override)")


def derive_margins(problem, policy: np.ndarray) -> EdgeEstimate:
    """Open edges and margins of ``policy`` (a control index per state of ``problem``'s grid).

    The paths are simulated for every outward edge node at once (vectorised over paths, a Python
    loop over time steps only). About 1.4 s on the paper grid (2,588 starts) on 2 cores.
    """
    grid = problem.grid
    bounded = [d for d, axis in enumerate(grid.axes) if not axis.periodic]
    empty = EdgeEstimate((), {}, (), 0)
    if not bounded or problem.target is None:
        return empty
    flown = problem.flown_policy(np.asarray(policy, dtype=np.int64))
    controls = problem.controls.values
    x_all = problem.coordinates
    # an edge node in the avoid set is not a start: there the model ends, not the grid (the paper's
    # r = 5 edge lies in the collision set r <= 5, where the relative dynamics turn singular)
    outside_target = ~(problem.target_mask | problem.avoid_mask)
    starts = np.zeros(grid.size, dtype=bool)
    for d in bounded:
        for side in (-1.0, 1.0):
            on_edge = outside_target & grid.on_edge(x_all, d, upper=side > 0)
            index = np.flatnonzero(on_edge)
            if index.size:
                b, _ = problem.sde.evaluate(x_all[:, index], controls[flown[index]].T)
                # outward by more than rounding: sin(pi) is 1.2e-16, not 0
                floor = ROUNDING * float(np.max(np.abs(b[d]), initial=0.0))
                starts[index[side * b[d] > floor]] = True
    index = np.flatnonzero(starts)
    if index.size == 0:
        return empty
    x = x_all[:, index].copy()
    steps = grid.steps[:, None]
    b, s = problem.sde.evaluate(x, controls[flown[index]].T)
    # the noise's standard deviation per sqrt(time) where the paths leave (evaluating it along them
    # would double the cost); the 'paper' generator's sigma^2 d2 doubles the variance
    sigma = np.abs(s).max(axis=1, initial=0.0) * math.sqrt(2.0 * problem.diffusion_factor)
    rate = float(np.max(np.sum(np.abs(b) / steps, axis=0)))
    dt = 1.0 / (STEPS_PER_CELL * rate)
    horizon = HORIZON_TRAVERSALS * sum(a.n for a in grid.axes) / max(float(np.median(
        np.sum(np.abs(b) / steps, axis=0))), 1e-300)
    lo = np.array([a.lo for a in grid.axes])[:, None]
    hi = np.array([a.hi for a in grid.axes])[:, None]
    below = np.zeros(grid.ndim)
    above = np.zeros(grid.ndim)
    time_out = np.zeros(x.shape[1])
    longest_out = 0.0
    active = np.ones(x.shape[1], dtype=bool)
    left = np.zeros(x.shape[1], dtype=bool)
    t = 0.0
    while active.any() and t < horizon:
        xa = x[:, active]
        u = controls[flown[grid.nearest_index(problem.policy_read_states(xa, "nearest"))]].T
        mid = xa + 0.5 * dt * _drift(problem, xa, u)  # midpoint: a turning path's curvature
        xa = xa + dt * _drift(problem, mid, u)
        for d, axis in enumerate(grid.axes):
            if axis.periodic:
                xa[d] = axis.wrap(xa[d])
        x[:, active] = xa
        t += dt
        beyond_lo = np.maximum(lo - xa, 0.0)
        beyond_hi = np.maximum(xa - hi, 0.0)
        below = np.maximum(below, beyond_lo.max(axis=1, initial=0.0))
        above = np.maximum(above, beyond_hi.max(axis=1, initial=0.0))
        out = (beyond_lo > 0).any(axis=0) | (beyond_hi > 0).any(axis=0)
        ids = np.flatnonzero(active)
        time_out[ids[out]] += dt
        left[ids[out]] = True
        # a path ends in the target, back on the grid, or in the avoid set (a collision: the model
        # ends there, and the penalty, not the time, is what the path costs)
        ended = problem.target.contains(grid, xa) | union_contains(problem.avoid, grid, xa)
        done = ended | (left[ids] & ~out)
        active[ids[done]] = False
        longest_out = max(longest_out, float(time_out[ids].max(initial=0.0)))
    excursions, unbounded, margins = {}, [], []
    still_out = active & left
    for d in bounded:
        axis = grid.axes[d]
        noise = NOISE_SIGMAS * sigma[d] * math.sqrt(longest_out)
        pair = []
        for label, reach, edge in (("below", below[d], axis.lo), ("above", above[d], axis.hi)):
            key = f"{axis.name} {label}"
            if reach < MIN_EXCURSION * axis.step:
                reach = 0.0  # the lookup rounds it to the edge's node: no margin
            else:
                excursions[key] = float(reach)
            if still_out.any():
                stuck = x[d, still_out]
                if (stuck < edge if label == "below" else stuck > edge).any():
                    unbounded.append(key)
            cells = math.ceil((reach + noise) / axis.step - 1e-9) + EXTRA_CELLS if reach > 0 else 0
            if cells > axis.n - 1 and key not in unbounded:
                unbounded.append(key)  # wider than the grid itself: widen the grid instead
            pair.append(0.0 if key in unbounded else cells * axis.step)
        if any(pair):
            margins.append((axis.name, *pair))
    return EdgeEstimate(tuple(margins), excursions, tuple(unbounded), int(index.size))


def _drift(problem, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    sde = problem.sde
    return np.broadcast_to(np.asarray(sde.drift(x, u, sde.params), dtype=float), x.shape)
