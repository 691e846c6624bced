"""Pictures of a controller: V, U, its error estimate or its policy on a 2-D slice of its grid.

A grid of any dimension is cut at one node of every axis but two (``slices``, in file units); the
two left free are the picture's axes, in file units. The target box and the avoid set are outlined
where the slice meets them, and closed-loop paths
(:func:`occtoolbox.verification.closed_loop.closed_loop_paths`) can be drawn over it. A 1-D grid is
drawn as a curve. :meth:`SegmentController.plot` and ``occtoolbox plot`` call
:func:`controller_figure`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from occtoolbox.core._io import new_figure
from occtoolbox.definition.sets import Box, HalfSpace
from occtoolbox.errors import ArgumentError

#: What can be drawn, and the colour map of each.
WHAT = {"V": "viridis", "U": "viridis", "error": "magma", "policy": "coolwarm"}


def _label(axis) -> str:
    return f"{axis.name} [{axis.units}]" if axis.units else axis.name


def field_of(controller, what: str) -> tuple[np.ndarray, str]:
    """The values drawn for ``what`` (one per grid state; for the policy, ``(states, controls)``)
    and their title."""
    if what not in WHAT:
        raise ArgumentError(f"what must be one of {list(WHAT)}, got {what!r}")
    if what == "V":
        return controller.value_grid, "V, the optimal cost-to-go"
    if what == "U":
        return controller.time_grid, "U, the expected time to the target as flown"
    if what == "error":
        if controller.error_grid is None:
            raise ArgumentError("the controller has no a posteriori error estimate (it was solved "
                                "with bk = 'kolmogorov'); solve with bk = 'kolmogorov-richardson', or "
                                "draw U")
        return controller.error_grid, "a posteriori error estimate of U"
    return controller.controls.values[controller.policy_grid], "policy"


def slice_index(grid, slices: Mapping[str, float] | None) -> tuple[tuple, list[int], dict]:
    """The index that cuts ``grid`` at the nearest node of every sliced axis, the free axes, and
    the node each slice fell on (file units). Every axis but two (one for a 1-D grid) must be
    sliced, at a value inside its range."""
    slices = dict(slices or {})
    for name in slices:
        grid.index(name)  # names the axes when it is not one
    want = 1 if grid.ndim == 1 else 2
    free = [d for d, a in enumerate(grid.axes) if a.name not in slices]
    if len(free) != want:
        missing = [grid.axes[d].name for d in free]
        raise ArgumentError(
            f"slice: a picture has {want} free ax{'is' if want == 1 else 'es'}, but "
            f"{len(free)} are left ({missing}); give --slice NAME=VALUE for all but {want} of "
            f"{list(grid.names)}")
    index: list = [slice(None)] * grid.ndim
    at = {}
    for name, value in slices.items():
        d = grid.index(name)
        axis = grid.axes[d]
        try:
            internal = float(axis.from_display(float(value)))
        except (TypeError, ValueError):
            raise ArgumentError(f"slice {name}: expected a number, got {value!r}") from None
        point = np.zeros((grid.ndim, 1))
        point[:, 0] = [a.lo for a in grid.axes]
        point[d, 0] = internal
        grid.require_inside(point, what=f"slice {name}={value}")
        k = int(np.unravel_index(grid.nearest_index(point)[0], grid.shape)[d])
        index[d] = k
        at[name] = float(axis.to_display(axis.points[k]))
    return tuple(index), free, at


def _sliced_box(region: Box, grid, free: list[int], at: Mapping[str, float]):
    """The box's extent on the free axes (file units), or None where the slice misses it."""
    bounds = {name: (lo, hi) for name, lo, hi in region.bounds}
    for name, value in at.items():
        if name in bounds:
            axis = grid.axes[grid.index(name)]
            lo, hi = bounds[name]
            centre = 0.5 * (lo + hi)
            if abs(axis.offset(np.array([axis.from_display(value)]), centre)[0]) > 0.5 * (hi - lo) + 1e-9:
                return None
    extent = []
    for d in free:
        axis = grid.axes[d]
        lo, hi = bounds.get(axis.name, (axis.lo, axis.hi))
        extent.append((float(axis.to_display(max(lo, axis.lo))),
                       float(axis.to_display(min(hi, axis.hi)))))
    return extent


def _outline(ax, problem, grid, free: list[int], at) -> None:
    from matplotlib.patches import Rectangle

    def draw(region, colour, label):
        if isinstance(region, Box):
            extent = _sliced_box(region, grid, free, at)
            if extent is None:
                return
            if len(free) == 1:
                ax.axvspan(*extent[0], color=colour, alpha=0.25, label=label)
                return
            (x0, x1), (y0, y1) = extent
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor=colour,
                                   linewidth=2, label=label))
        elif isinstance(region, HalfSpace):
            d = grid.index(region.axis)
            axis = grid.axes[d]
            edge = float(axis.to_display(region.value))
            lo, hi = float(axis.to_display(axis.lo)), float(axis.to_display(axis.hi))
            span = (lo, min(edge, hi)) if region.side == "le" else (max(edge, lo), hi)
            if d in free:
                k = free.index(d)
                fill = ax.axvspan if k == 0 else ax.axhspan
                fill(*span, facecolor="none", edgecolor=colour, hatch="//", linewidth=0,
                     label=label)
            elif span[0] <= at[region.axis] <= span[1]:
                ax.text(0.02, 0.02, f"the slice lies in the avoid set ({region.axis})",
                        transform=ax.transAxes, color=colour)

    if problem is None:
        return
    if problem.target is not None:
        draw(problem.target, "white" if len(free) == 2 else "tab:green", "target")
    for k, region in enumerate(problem.avoid):
        draw(region, "tab:red", "avoid" if k == 0 else None)


def _path_segments(paths: np.ndarray, grid, free: list[int]) -> list[np.ndarray]:
    """Each path on the free axes, in file units, split where it wraps a periodic axis."""
    out = []
    for path in paths:
        xy = np.stack([grid.axes[d].to_display(path[d]) for d in free])
        breaks = np.zeros(xy.shape[1], dtype=bool)
        for k, d in enumerate(free):
            axis = grid.axes[d]
            if axis.periodic:
                breaks[1:] |= np.abs(np.diff(xy[k])) > 0.5 * (axis.hi - axis.lo) / axis.scale
        starts = np.flatnonzero(breaks)
        out.extend(np.split(xy, starts, axis=1))
    return out


def slice_data(controller, what: str, slices: Mapping[str, float] | None = None,
               control: str | None = None) -> tuple[np.ndarray, list[int], dict, str]:
    """The values of ``what`` on the slice (an array over the free axes), the free axes, the node
    each slice fell on (file units) and a title."""
    values, title = field_of(controller, what)
    if what == "policy":
        names = controller.controls.names
        if control is not None and control not in names:
            raise ArgumentError(f"control {control!r} is not one of {list(names)}")
        c = names.index(control) if control is not None else 0
        values = values[:, c]
        title = f"policy: {names[c]}"
    elif control is not None:
        raise ArgumentError("control names the policy's component to draw; use it with what = "
                            "'policy'")
    index, free, at = slice_index(controller.grid, slices)
    data = np.asarray(values, dtype=float).reshape(controller.grid.shape)[index]
    return data, free, at, title


def controller_figure(controller, what: str = "U", slices: Mapping[str, float] | None = None,
                      paths: np.ndarray | None = None, control: str | None = None):
    """A matplotlib Figure of ``what`` on a slice of the controller's grid.

    Parameters
    ----------
    controller : SegmentController
    what : {'U', 'V', 'error', 'policy'}
    slices : mapping, optional
        ``{axis: value}`` in file units for every axis but two (one on a 1-D grid); each is cut at
        its nearest node, which the title gives.
    paths : array, shape (n_paths, ndim, n_steps), optional
        Closed-loop paths in internal units (:func:`occtoolbox.verification.closed_loop.closed_loop_paths`),
        drawn on the free axes; a dot marks each start.
    control : str, optional
        For ``what='policy'`` with several control components: the one to draw (default the first).

    Returns
    -------
    matplotlib.figure.Figure
        Its first axes hold the picture; the colour bar's limits are the data's range on the slice.
    """
    grid = controller.grid
    data, free, at, title = slice_data(controller, what, slices, control)
    where = ", ".join(f"{k} = {v:g}" for k, v in at.items())
    fig, ax = new_figure(figsize=(6.4, 5.0))  # no backend chosen: a notebook shows it inline
    if len(free) == 1:
        axis = grid.axes[free[0]]
        ax.plot(axis.to_display(axis.points), data, color="tab:blue")
        ax.set_xlabel(_label(axis))
        ax.set_ylabel(what)
    else:
        a, b = (grid.axes[d] for d in free)
        finite = data[np.isfinite(data)]
        if finite.size == 0:
            no_target = what == "U" and controller.problem is not None and \
                controller.problem.target is None
            raise ArgumentError("the problem has no target, so U is infinite everywhere; plot V or "
                                "the policy" if no_target else
                                f"{what} is NaN or infinite everywhere on the slice {where}")
        vmin, vmax = float(finite.min()), float(finite.max())
        mesh = ax.pcolormesh(a.to_display(a.points), b.to_display(b.points), data.T, shading="nearest",
                             cmap=WHAT[what], vmin=vmin, vmax=vmax)
        fig.colorbar(mesh, ax=ax, label=what)
        ax.set_xlabel(_label(a))
        ax.set_ylabel(_label(b))
    _outline(ax, controller.problem, grid, free, at)
    if paths is not None and len(free) == 2:
        paths = np.asarray(paths, dtype=float)
        if paths.ndim != 3 or paths.shape[1] != grid.ndim:
            raise ArgumentError(f"paths must have shape (n_paths, {grid.ndim}, n_steps), got "
                                f"{paths.shape}")
        for segment in _path_segments(paths, grid, free):
            ax.plot(segment[0], segment[1], color="black", linewidth=0.8, alpha=0.8)
        start = np.array([grid.axes[d].to_display(paths[0, d, 0]) for d in free])
        ax.plot(*start, "o", color="black", markersize=6, label="start")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=8)
    name = controller.description.get("name", "controller") if controller.description else ""
    ax.set_title(f"{name}: {title}" + (f"\n{where}" if where else ""), fontsize=10)
    return fig
