"""The closed-loop check: does U(x) equal the expected time the controller really takes?

:func:`closed_loop` simulates the problem's own SDE ``dx = f(x, u) dt + g(x, u) dw`` by
Euler-Maruyama under the controller's lookup-table policy, from given states, and compares the Monte
Carlo mean time to the target with U. The drift and diffusion are the problem file's expressions,
compiled once into a numba kernel that advances every path by one step; noise comes from numpy's
generator, so results depend on the seed only, not on the thread count.

Conventions (the same as the Kolmogorov equation that defines U):

- the target is tested on the unclipped state after every step; a target or avoid face lying on a
  bounded edge of the grid extends beyond that edge;
- bounded axes are clipped only for the lookup (``edges="free"``, the physical closed loop), or the
  path is reflected at the edge as the Markov chain is (``edges="reflect"``; a problem with
  ``[solver] bk_margin`` computes U beyond such edges, for the free closed loop);
- the avoid set is not absorbing for U, so paths go on through it (``avoid="pass"``) and the fraction
  that touched it is reported; ``avoid="stop"`` ends them there instead (the HJB's convention).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
from numba import njit, prange

from occtoolbox.core._html import html_table
from occtoolbox.core.checks import MAX_SEED, boolean, choice, finite_points, integer, real, seed
from occtoolbox.core.progress import Progress
from occtoolbox.core.table_kernels import angle_lookup, grid_lookup, in_box, off_faces
from occtoolbox.definition.expressions import python_source
from occtoolbox.definition.problem import LOOKUPS
from occtoolbox.definition.sets import BGK, box_arrays, face_band, segment_entry
from occtoolbox.errors import ArgumentError, DynamicsError, ResourceError

EDGES = ("free", "reflect")
#: The fraction of a state's paths touching an avoid wall from which ``check`` says that U and the
#: flight model that edge differently (:meth:`ClosedLoopResult.wall_note`).
WALL_TOUCHED = 0.05
AVOID_MODES = ("pass", "stop")
#: ``StateCheck.covered`` compares with this relative slack for rounding.
ROUNDING = 1e-12
#: Path status codes.
RUNNING, REACHED, STOPPED, NONFINITE = 0, 1, 2, 3
#: Largest time step accepted, as a multiple of :func:`default_dt` (a quarter of a cell per step):
#: 40 times that crosses ten cells in one step.
MAX_DT_FACTOR = 40.0
#: Largest Monte Carlo accepted, in path-steps (an upper bound: finished paths stop).
MAX_PATH_STEPS = 5e11
#: ``closed_loop(dt_check=True)``: a state's flown mean has settled in the time step where halving dt
#: moves it by at most this fraction, or by no more than the two flights' CIs combined (the
#: accuracy issue asks for a time-step bias under 0.5%).
DT_SETTLED = 0.005
#: The normal quantile of a two-sided 95% confidence interval.
Z95 = 1.96

_KERNELS: dict = {}


def compile_step(problem):
    """A numba kernel advancing paths by one Euler-Maruyama step under a tabulated policy.

    Cached per (expressions, parameters, names): two controllers of one problem share it.
    """
    sde = problem.sde
    if sde.drift_expressions is None or sde.diffusion_expressions is None:
        raise ArgumentError("the closed-loop check needs dynamics written as expressions (a problem "
                            "file), not Python callables")
    names = problem.grid.names
    controls = problem.controls.names
    key = (tuple(e.source for e in sde.drift_expressions),
           tuple(e.source for e in sde.diffusion_expressions),
           tuple(sorted(sde.params.items())), names, controls, problem.controls.periodic)
    if key in _KERNELS:
        return _KERNELS[key]
    ndim = len(names)
    lines = ["def step(X, active, noise, dt, sqdt, lo, step_, n, periodic, table, linear,",
             "         reflect, edge_lo, edge_hi, t_lo, t_hi, span, tol, sigma_out, out, band, read):",
             "    for q in prange(active.shape[0]):",
             "        i = active[q]",
             # the table is read off the target's faces (face_band), at column q of read
             "        off_faces(X, i, band, linear, read, q)"]
    for d, name in enumerate(names):
        lines.append(f"        v_{name} = X[{d}, i]")
    for name, value in sorted(sde.params.items()):
        lines.append(f"        v_{name} = {float(value)!r}")
    for c, (name, angle) in enumerate(zip(controls, problem.controls.periodic, strict=True)):
        lookup = "angle_lookup" if angle else "grid_lookup"  # a heading along the shorter arc
        lines.append(f"        v_{name} = {lookup}(table[{c}], read, q, lo, step_, n, periodic, linear)")
    for d, (b, s) in enumerate(zip(sde.drift_expressions, sde.diffusion_expressions, strict=True)):
        lines.append(f"        b{d} = {python_source(b)}")
        lines.append(f"        s{d} = {python_source(s)}")
        lines.append(f"        sigma_out[{d}, q] = abs(s{d})")
    for d in range(ndim):
        lines.append(f"        y{d} = X[{d}, i] + b{d} * dt + s{d} * sqdt * noise[{d}, q]")
    finite = " and ".join(f"math.isfinite(y{d})" for d in range(ndim))
    lines.append(f"        if not ({finite}):")
    lines.append("            out[q] = 1")
    lines.append("            continue")
    lines.append("        out[q] = 0")
    for d in range(ndim):
        lines.append(f"        X[{d}, i] = y{d}")
    lines.append("        _settle(X, i, lo, step_, n, periodic, reflect, edge_lo, edge_hi, t_lo, t_hi, "
                 "span, tol)")
    source = "\n".join(lines)
    kernel = _kernel_from_file(source)
    if kernel is None:  # no folder to keep it in: compiled in this process only
        namespace = {"math": math, "prange": prange, "grid_lookup": grid_lookup,
                     "angle_lookup": angle_lookup, "off_faces": off_faces, "_settle": _settle}
        exec(compile(source, f"<closed-loop step of {problem.name}>", "exec"), namespace)
        kernel = njit(parallel=True, error_model="numpy", cache=False)(namespace["step"])
    _KERNELS[key] = kernel
    return kernel


_KERNEL_FILE = '''"""The closed-loop step of the problems with these dynamics, generated by occtoolbox
{version}: do not edit."""
import math

from numba import njit, prange

from occtoolbox.core.table_kernels import angle_lookup, grid_lookup, off_faces
from occtoolbox.verification.closed_loop import _settle


@njit(parallel=True, error_model="numpy", cache=True)
{source}
'''


def _kernel_from_file(source: str):
    """The step kernel, defined in a file of the cache folder rather than by ``exec``, so that
    numba's on-disk cache keeps its machine code for the next process
    (:func:`occtoolbox.core.generated.load_generated`). ``None`` where the folder cannot be written.
    Problems with the same dynamics share one file: it does not name them.
    """
    import inspect

    from occtoolbox._version import __version__
    from occtoolbox.core import table_kernels
    from occtoolbox.core.generated import load_generated

    text = _KERNEL_FILE.format(version=__version__, source=source)
    callees = inspect.getsource(table_kernels) + inspect.getsource(_settle.py_func)
    module = load_generated("occtoolbox_closed_loop_step", text, callees)
    return None if module is None else module.step


@njit(cache=True, error_model="numpy")
def _settle(X, i, lo, step, n, periodic, reflect, edge_lo, edge_hi, t_lo, t_hi, span, tol):
    """Wrap periodic coordinates; with ``reflect``, mirror bounded ones at the grid's edges unless
    the step ended in the target (which is tested on the unreflected state)."""
    ndim = X.shape[0]
    for d in range(ndim):
        if periodic[d]:
            X[d, i] = lo[d] + (X[d, i] - lo[d]) % (step[d] * n[d])
    if not reflect or in_box(X, i, t_lo, t_hi, periodic, span, tol):
        return
    for d in range(ndim):
        if not periodic[d]:
            if X[d, i] < edge_lo[d]:
                X[d, i] = 2.0 * edge_lo[d] - X[d, i]
            if X[d, i] > edge_hi[d]:
                X[d, i] = 2.0 * edge_hi[d] - X[d, i]


def _arrival_fraction(grid, target, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Where each noise-free step from ``start`` to ``end`` (in the target) crossed into it, as a
    fraction of the step (:func:`occtoolbox.definition.sets.segment_entry` on the target's arrays;
    periodic coordinates, wrapped after the step, unwrapped the short way)."""
    end = end.copy()
    for d, axis in enumerate(grid.axes):
        if axis.periodic:
            end[d] = start[d] + axis.offset(end[d] - start[d], 0.0)
    return segment_entry(grid, *target, start, end)


@njit(cache=True, parallel=True)
def _inside(X, active, lo, hi, periodic, span, tol, widen, out):
    """Whether each active path lies in the box ``[lo, hi]`` (periodic axes modulo ``span``), each
    face moved out by ``widen[d, q]`` (the continuity correction; zeros for none)."""
    ndim = X.shape[0]
    for q in prange(active.shape[0]):
        i = active[q]
        ok = True
        for d in range(ndim):
            x = X[d, i]
            w = widen[d, q] + tol[d]
            if periodic[d]:
                off = (x - lo[d] + w) % span[d]
                if not off <= hi[d] - lo[d] + 2.0 * w:
                    ok = False
                    break
            elif not (lo[d] - w <= x <= hi[d] + w):
                ok = False
                break
        out[q] = ok


@njit(cache=True, parallel=True)
def _mark_beyond(X, active, d, edge, upper, out):
    """Set ``out[i]`` for each active path ``i`` beyond ``edge`` on axis ``d`` (above it if
    ``upper``): the paths that passed a grid edge lying in the avoid set."""
    for q in prange(active.shape[0]):
        i = active[q]
        if (X[d, i] > edge) if upper else (X[d, i] < edge):
            out[i] = True


@dataclass(frozen=True)
class StateCheck:
    """The closed-loop check at one state."""

    state: dict
    U: float
    mc_mean: float
    ci95: tuple[float, float]
    bias: float
    reached: float
    avoided: float
    timeouts: float
    runs: int
    U_error: float = math.nan
    #: Fraction of paths that went beyond a grid edge lying in the avoid set (``avoid_walls``),
    #: where U's chains hold a path that this flight does not.
    past_wall: float = 0.0
    #: With ``closed_loop(dt_check=True)``: the mean and 95% CI of a second, independent flight of
    #: the state at dt / 2 (NaN without it).
    half_dt_mean: float = math.nan
    half_dt_ci95: tuple[float, float] = (math.nan, math.nan)

    @property
    def dt_change(self) -> float:
        """``MC(dt) / MC(dt / 2) - 1``: how far the flown mean moved when dt was halved (NaN
        without the dt check)."""
        if not (math.isfinite(self.half_dt_mean) and self.half_dt_mean > 0):
            return math.nan
        return self.mc_mean / self.half_dt_mean - 1.0

    @property
    def dt_settled(self) -> bool | None:
        """Whether the flown mean has settled in the time step: halving dt moved it by at most
        max(:data:`DT_SETTLED` of it, the two CI half-widths combined). ``None`` without the dt
        check."""
        if math.isnan(self.half_dt_mean):
            return None
        moved = abs(self.mc_mean - self.half_dt_mean)
        noise = math.hypot(0.5 * (self.ci95[1] - self.ci95[0]),
                           0.5 * (self.half_dt_ci95[1] - self.half_dt_ci95[0]))
        return bool(math.isfinite(moved) and moved <= max(DT_SETTLED * self.half_dt_mean, noise))

    @property
    def within(self) -> bool:
        """|U - MC| <= max(2% of MC, the CI half-width): the accuracy target of the trust issue."""
        return self.within_of(0.02)

    @property
    def relative_half_width(self) -> float:
        """The CI95 half-width as a fraction of MC (NaN where MC or its CI is not finite)."""
        half = 0.5 * (self.ci95[1] - self.ci95[0])
        if not (math.isfinite(half) and math.isfinite(self.mc_mean) and self.mc_mean > 0):
            return math.nan
        return half / self.mc_mean

    def within_of(self, tol: float, half_dt: bool = False) -> bool:
        """|U - MC| <= max(``tol`` MC, the CI half-width); with ``half_dt``, MC and its CI are the
        dt / 2 flight's (``closed_loop(dt_check=True)``; False without it)."""
        mean, ci95 = (self.half_dt_mean, self.half_dt_ci95) if half_dt else (self.mc_mean, self.ci95)
        half = 0.5 * (ci95[1] - ci95[0])
        return bool(math.isfinite(mean) and abs(self.U - mean) <= max(tol * mean, half))

    @property
    def covered(self) -> bool | None:
        """Whether the controller's a posteriori error estimate covers the measured error:
        ``|U - MC| <= U_error + the CI half-width``, up to rounding (:data:`ROUNDING` of MC: a
        noise-free flight's CI is 0, and an exact U and its estimate of 1e-15 then differ from MC
        in the last bits) (``None`` without an estimate)."""
        if not math.isfinite(self.U_error):
            return None
        half = 0.5 * (self.ci95[1] - self.ci95[0])
        return bool(math.isfinite(self.mc_mean) and abs(self.U - self.mc_mean)
                    <= self.U_error + half + ROUNDING * abs(self.mc_mean))

    def to_dict(self) -> dict:
        return {"state": self.state, "U": self.U, "mc_mean": self.mc_mean, "ci95": list(self.ci95),
                "bias": self.bias, "reached": self.reached, "avoided": self.avoided,
                "timeouts": self.timeouts, "runs": self.runs, "within": self.within,
                "U_error": self.U_error if math.isfinite(self.U_error) else None,
                "covered": self.covered, "past_wall": self.past_wall,
                **({} if self.dt_settled is None else {
                    "half_dt_mean": self.half_dt_mean, "half_dt_ci95": list(self.half_dt_ci95),
                    "dt_change": self.dt_change, "dt_settled": self.dt_settled})}


@dataclass(frozen=True)
class ClosedLoopResult:
    """Per-state results of :func:`closed_loop` and the settings that produced them."""

    states: tuple[StateCheck, ...]
    dt: float
    lookup: str
    edges: str
    avoid: str
    seed: int
    max_time: float
    seconds: float
    options: dict = field(default_factory=dict)
    #: Bounded grid edges that lie in the avoid set ("r below"): U's chains hold a path there (see
    #: :meth:`wall_note`), while a flight with ``avoid="pass"`` goes on beyond them.
    avoid_walls: tuple[str, ...] = ()
    #: The recorded paths (``closed_loop(record=N)``): shape ``(N, ndim, steps + 1)``, internal units.
    paths: np.ndarray | None = field(default=None, repr=False, compare=False)
    #: How U and its error estimate were read at the states (``closed_loop(value_lookup=...)``).
    value_lookup: str = "linear"

    def _repr_html_(self) -> str:
        worst = max((abs(s.bias) for s in self.states if math.isfinite(s.bias)), default=math.nan)
        return html_table(f"ClosedLoopResult: {len(self.states)} states", [
            ("within max(2%, CI95)", f"{sum(s.within for s in self.states)} of {len(self.states)}"),
            ("estimate covers", "no estimate" if self.covered is None else
             f"{self.covered} of {len(self.states)}"),
            ("worst |bias|", f"{100 * worst:.2f}%"), ("dt", f"{self.dt:g}"),
            ("settled when dt was halved", "not checked" if self.dt_settled is None else
             f"{self.dt_settled} of {len(self.states)}"),
            ("lookup", self.lookup), ("edges", self.edges), ("seed", self.seed),
            ("seconds", f"{self.seconds:.1f}")])

    @property
    def covered(self) -> int | None:
        """States whose U error estimate covers the measured error (``None`` without estimates)."""
        flags = [s.covered for s in self.states if s.covered is not None]
        return sum(flags) if flags else None

    @property
    def mean_bias(self) -> tuple[float, float]:
        """The relative bias of U averaged over the states, and its standard error:
        ``(mean of U / MC - 1, sqrt(sum se_i^2) / n)``, ``se_i`` that state's bias's standard error
        from its CI (states without a finite bias left out; NaNs where none is left).

        Each state's verdict (:attr:`StateCheck.within`) weighs its bias against its own CI, which
        a few thousand runs make as wide as the 2% it is judged by; then a U that is off by 1% at
        every state fails at a few states of 20 or none, as the noise falls. The mean over the
        states has a standard error ``sqrt(n)`` times smaller, so it measures a bias common to
        them that the count cannot (docs/validation.md, "How many runs the check needs").
        """
        rows = [(s.bias, (1.0 + s.bias) * s.relative_half_width / Z95) for s in self.states
                if math.isfinite(s.bias) and math.isfinite(s.relative_half_width)]
        if not rows:
            return math.nan, math.nan
        bias, se = np.array(rows).T
        return float(bias.mean()), float(math.sqrt(float(np.sum(se**2))) / bias.size)

    @property
    def dt_settled(self) -> int | None:
        """States whose flown mean settled when dt was halved (``None`` without the dt check)."""
        flags = [s.dt_settled for s in self.states if s.dt_settled is not None]
        return sum(flags) if flags else None

    def to_dict(self) -> dict:
        bias, bias_se = self.mean_bias
        return {"states": [s.to_dict() for s in self.states],
                "settings": {"dt": self.dt, "lookup": self.lookup, "value_lookup": self.value_lookup,
                             "edges": self.edges, "avoid": self.avoid, "seed": self.seed,
                             "max_time": self.max_time},
                "within": sum(s.within for s in self.states), "covered": self.covered,
                "mean_bias": bias, "mean_bias_se": bias_se,
                "runs_note": self.runs_note(),
                "avoid_walls": list(self.avoid_walls), "wall_note": self.wall_note(),
                "dt_settled": self.dt_settled, "dt_note": self.dt_note(),
                "seconds": round(self.seconds, 3)}

    def dt_note(self) -> str | None:
        """One line on the states whose flown mean moved when dt was halved, or None (also None
        without the dt check).

        There the flight measures its own time step, not the controller: a feedback law that
        switches on a cell boundary chatters across it at a rate set by dt, so the mean can move by
        several percent between dt and dt / 2 although each flight's CI is narrow
        (docs/validation.md, "The time step")."""
        moved = [s for s in self.states if s.dt_settled is False]
        if not moved:
            return None
        changes = np.abs([s.dt_change for s in moved])
        return (f"at {len(moved)} of {len(self.states)} states the flown mean moved by more than "
                f"max({DT_SETTLED:.1%}, CI95) when dt was halved (median {np.median(changes):.1%}, "
                f"up to {changes.max():.1%}): there dt = {self.dt:g} is too large for the flight to "
                f"measure the controller; check again with a dt of {self.dt / 4:.3g} or less")

    def runs_note(self, tol: float = 0.02) -> str | None:
        """One line where the states' CI95 half-widths are more than half of ``tol`` (the 2% a state
        is judged by) at the median, or None.

        A state is within when ``|U - MC| <= max(tol MC, CI95)``. Once its CI is about as wide as
        ``tol``, a U that is off by half of ``tol`` at every state is within at all of 20 states
        on one seed and outside at several on the next (docs/validation.md, "How many runs the
        check needs"); four times the runs halve the CI."""
        tol = real("tol", tol, positive=True)
        half = [s.relative_half_width for s in self.states if math.isfinite(s.relative_half_width)]
        if not half or float(np.median(half)) <= 0.5 * tol:
            return None
        runs = max(s.runs for s in self.states)
        return (f"the CI95 half-widths (median {np.median(half):.1%} of MC) are more than half the "
                f"{tol:.0%} a state is judged by, so which states are within is partly chance; "
                f"the mean bias is the firmer figure, and four times the runs (--runs "
                f"{4 * runs}) halve the CIs")

    def wall_note(self, touched: float = WALL_TOUCHED) -> str | None:
        """One line on the states outside max(2%, CI95) whose paths crossed an avoid wall, or None.

        Where the avoid set lies on a bounded edge of the grid (the paper's r <= 5), the chains of U
        end there and hold a path that reaches the edge on it, while this flight, with
        ``avoid="pass"`` and free edges, goes on beyond it. At states from which at least
        ``touched`` of the paths went beyond such an edge (``StateCheck.past_wall``), U and the
        flight then differ in what they model, not only in accuracy. That difference can be most
        of the error (the accurate intercept's near-target states) or none of it
        (docs/validation.md, "Near the target")."""
        touched = real("touched", touched, nonnegative=True)
        if not self.avoid_walls or self.avoid != "pass" or self.edges == "reflect":
            return None
        crossed = [s for s in self.states if not s.within and s.past_wall >= touched]
        if not crossed:
            return None
        walls = ", ".join(self.avoid_walls)
        return (f"{len(crossed)} of the states outside max(2%, CI95) have at least {touched:.0%} of "
                f"their paths going beyond the grid's edge in the avoid set ({walls}): U's "
                "chains hold a path on that edge, this flight goes on beyond it, so part of the "
                "difference there may be that; --edges reflect (edges='reflect') flies with walls "
                "at the grid's edges, closer to what the chains model, to tell the two apart")

    def __repr__(self) -> str:
        inside = sum(s.within for s in self.states)
        worst = max((abs(s.bias) for s in self.states if math.isfinite(s.bias)), default=math.nan)
        settled = ("" if self.dt_settled is None else
                   f", {self.dt_settled} settled when dt was halved")
        return (f"ClosedLoopResult({len(self.states)} states, dt={self.dt:g}, {self.lookup} lookup: "
                f"{inside} within max(2%, CI95), worst |bias| {worst:.3g}{settled})")


def default_dt(problem, samples: int = 20_000, fraction: float = 0.25) -> float:
    """A time step of ``fraction`` of the median time a path takes to cross one cell.

    The crossing rate ``sum_i |b_i| / h_i + sigma_i^2 / h_i^2`` is evaluated at up to ``samples``
    grid states for every control; on the paper grid this gives about 0.05.
    """
    grid = problem.grid
    rng = np.random.default_rng(0)
    idx = rng.choice(grid.size, size=min(samples, grid.size), replace=False)
    x = np.stack(np.unravel_index(idx, grid.shape))
    pts = np.stack([a.points[x[d]] for d, a in enumerate(grid.axes)])
    h = grid.steps[:, None]
    rates = []
    for u in problem.controls.values:
        b, s = problem.sde.evaluate(pts, u)
        rates.append(np.sum(np.abs(b) / h + s**2 / h**2, axis=0))
    rate = np.median(np.concatenate(rates))
    if not (np.isfinite(rate) and rate > 0):
        raise DynamicsError("cannot choose a time step: the drift and diffusion are zero or not "
                            "finite on the grid; pass dt")
    return float(fraction / rate)


def closed_loop(controller, states, runs: int = 4000, dt: float | None = None,
                lookup: str | None = None, seed_: int = 0, max_time: float | None = None,
                edges: str = "free", avoid: str = "pass", correction: bool = True,
                progress: bool = False, record: int = 0, dt_check: bool = False,
                value_lookup: str = "linear", **kwargs) -> ClosedLoopResult:
    """Monte Carlo of the closed loop from ``states``, against the controller's U.

    Parameters
    ----------
    controller : SegmentController
        With its problem definition (every controller solved or loaded from a problem file has it).
    states : array, shape (ndim,) or (ndim, n)
        Initial states in internal units (radians).
    runs : int
        Paths per state.
    dt : float, optional
        Euler-Maruyama step; default :func:`default_dt`.
    lookup : {'nearest', 'linear'}, optional
        How the policy is read between grid points; default the controller's own
        (:attr:`~occtoolbox.solving.segment.SegmentController.lookup`, the one its U is for).
    seed_ : int
        Seed of the noise (also accepted as ``seed=``).
    max_time : float, optional
        Paths still running then count as timeouts; default ``10 * max U``.
    edges : {'free', 'reflect'}
    avoid : {'pass', 'stop'}
    correction : bool
        Move the target's faces out by ``0.5826 sigma_d sqrt(dt)`` (see :data:`BGK`).
    record : int
        Keep every step of the first ``record`` paths from the first state (``result.paths``, for
        pictures); a path that ended keeps its last state.
    dt_check : bool
        Fly every state a second time at ``dt / 2``, with independent noise (seed + 1), and report
        whether its mean moved (``StateCheck.dt_settled``, ``ClosedLoopResult.dt_note``). It costs
        twice the first flight.
    value_lookup : {'linear', 'nearest'}
        How U and its error estimate are read at the states. U at a node is the expected time from
        that node; between nodes, multilinear interpolation is the better estimate of the time
        from the state itself (on the 301² graded double integrator's near-box states, drawn off its
        nodes: 19 of 20 within 5% of the flight against 14 for the nearest node). At grid nodes the
        two agree.

    Returns
    -------
    ClosedLoopResult
    """
    if "seed" in kwargs:
        seed_ = kwargs.pop("seed")
    if kwargs:
        raise ArgumentError(f"unknown arguments {sorted(kwargs)}")
    from occtoolbox.solving.segment import SegmentController

    if not isinstance(controller, SegmentController):
        raise ArgumentError(f"controller must be a SegmentController (solve_segment or "
                            f"SegmentController.load), got {type(controller).__name__}")
    problem = controller.problem
    if problem is None:
        raise ArgumentError("the controller carries no problem definition; solve it from a problem "
                            "file to check it")
    if problem.target is None:
        raise ArgumentError("the problem has no target, so there is no time to the target to check")
    grid = problem.grid
    x0 = grid.require_inside(finite_points(states, grid.names))
    runs = integer("runs", runs, minimum=2, maximum=10**7)
    lookup = controller.lookup if lookup is None else choice("lookup", lookup, LOOKUPS)
    choice("edges", edges, EDGES)
    choice("avoid", avoid, AVOID_MODES)
    seed_ = seed("seed", seed_)
    correction = boolean("correction", correction)
    record = integer("record", record, minimum=0, maximum=runs)
    dt_check = boolean("dt_check", dt_check)
    choice("value_lookup", value_lookup, ("nearest", "linear"))
    suggested = default_dt(problem)
    dt = suggested if dt is None else real("dt", dt, positive=True)
    if dt > MAX_DT_FACTOR * suggested:
        # a step that jumps many cells at once measures the time step, not the controller
        raise ArgumentError(f"dt = {dt:g} is more than {MAX_DT_FACTOR:g} times the step at which a "
                            f"path crosses a quarter of a cell ({suggested:.3g}); use a dt of about "
                            f"{suggested:.3g} or less")
    U_max = float(np.max(controller.time_grid))
    max_time = real("max_time", max_time, positive=True) if max_time is not None else \
        max(10.0 * U_max, 100.0 * dt)
    steps = int(math.ceil(max_time / dt))
    paths = runs * x0.shape[1]
    if float(paths) * steps > MAX_PATH_STEPS:
        raise ResourceError(f"{paths:,} paths x {steps:,} steps is more than {MAX_PATH_STEPS:.0e} "
                            "path-steps; use fewer runs or states, a larger dt or a smaller max_time")

    start = time.perf_counter()
    kernel = compile_step(problem)
    axes = grid.axes
    lo, step, n, periodic = grid.lookup_arrays()
    # one contiguous row per control, so that each lookup reads a flat table
    table = np.ascontiguousarray(controller.controls.values[controller.policy_grid].T, dtype=float)
    edge_lo = np.array([a.lo for a in axes])
    edge_hi = np.array([a.hi for a in axes])
    span = np.array([a.hi - a.lo for a in axes])
    tol = 1e-9 * step
    target = box_arrays(grid, problem.target) if problem.target is not None else None
    avoid_boxes = [box_arrays(grid, r) for r in problem.avoid]
    # no target: a box nothing lies in, so reflection is never skipped
    t_lo, t_hi = target if target is not None else (np.full(grid.ndim, np.inf),
                                                    np.full(grid.ndim, -np.inf))

    X = np.repeat(x0, runs, axis=1)
    X = np.ascontiguousarray(X)
    band = face_band(grid, problem.target)
    read = np.empty_like(X)  # where each path reads the policy table (off_faces)
    t_end = np.full(paths, np.nan)
    status = np.zeros(paths, dtype=np.int8)
    touched = np.zeros(paths, dtype=bool)
    active = np.arange(paths, dtype=np.int64)
    rng = np.random.default_rng(seed_)
    sqdt = math.sqrt(dt)
    flag = np.zeros(paths, dtype=np.bool_)
    bad = np.zeros(paths, dtype=np.int8)
    bar = Progress("check", progress, quantity="paths left")

    sigma = np.zeros((grid.ndim, paths))  # each path's |g| of its last step, per axis
    before = X[:, :0]  # the active paths' states before the last step
    no_widening = np.zeros((grid.ndim, paths))

    def mark(region, into, widen):
        lo_, hi_ = region
        _inside(X, active, lo_, hi_, periodic, span, tol, widen, into)
        return into[: active.size]

    trace = [X[:, :record].copy()] if record else None
    # the grid edges in the avoid set, and the paths that went beyond one (StateCheck.past_wall)
    walls_named = avoid_walls(problem)
    walls = [(grid.index(wall.split()[0]), wall.split()[1] == "above") for wall in walls_named]
    past = np.zeros(paths, dtype=bool)
    k = 0
    while active.size and k <= steps:
        t = k * dt
        if target is not None:
            widen = BGK * sqdt * sigma[:, : active.size] if correction else no_widening
            hit = mark(target, flag, widen).copy()
            status[active[hit]] = REACHED
            t_end[active[hit]] = t
            # a step without noise on any axis is a straight segment: a path arrives where it
            # crossed into the target, not at the end of that step, as the chain charges its steps
            straight = hit & ~np.any(sigma[:, : active.size] > 0.0, axis=0)
            if k and straight.any():
                t_end[active[straight]] -= dt * (1.0 - _arrival_fraction(
                    grid, target, before[:, straight], X[:, active[straight]]))
        else:
            hit = np.zeros(active.size, dtype=bool)
        for region in avoid_boxes:
            inside = mark(region, flag, no_widening) & ~hit
            touched[active[inside]] = True
            if avoid == "stop":
                status[active[inside]] = STOPPED
                t_end[active[inside]] = t
                hit |= inside
        active = active[~hit]
        if not active.size or k == steps:
            break
        noise = rng.standard_normal((grid.ndim, active.size))
        before = X[:, active]  # a copy: fancy indexing
        kernel(X, active, noise, dt, sqdt, lo, step, n, periodic, table, lookup == "linear",
               edges == "reflect", edge_lo, edge_hi, t_lo, t_hi, span, tol, sigma, bad, band, read)
        if bad[: active.size].any():
            q = int(np.argmax(bad[: active.size]))
            i = active[q]
            where = ", ".join(f"{a.name}={float(a.to_display(X[d, i])):.6g}{' ' + a.units if a.units else ''}"
                              for d, a in enumerate(axes))
            raise DynamicsError(f"the drift or diffusion is NaN or infinite at {where} (t = {t:g}) "
                                "in the closed loop; fix the dynamics there")
        for d, upper in walls:
            _mark_beyond(X, active, d, edge_hi[d] if upper else edge_lo[d], upper, past)
        if trace is not None and active[0] < record:  # active stays sorted
            trace.append(X[:, :record].copy())
        k += 1
        bar.update(k, float(active.size))
    bar.close(k, float(active.size))

    results = []
    U = controller.expected_time(x0, lookup=value_lookup)
    U_error = controller.expected_time_error(x0, lookup=value_lookup)
    U_error = np.full(x0.shape[1], np.nan) if U_error is None else U_error
    for j in range(x0.shape[1]):
        sl = slice(j * runs, (j + 1) * runs)
        reached = status[sl] == REACHED
        times = t_end[sl][reached]
        if times.size >= 2:
            mean = float(times.mean())
            half = Z95 * float(times.std(ddof=1)) / math.sqrt(times.size)
        else:
            mean, half = (float(times.mean()) if times.size else math.nan), math.inf
        state = {a.name: float(a.to_display(x0[d, j])) for d, a in enumerate(axes)}
        results.append(StateCheck(
            state, float(U[j]), mean, (mean - half, mean + half),
            (float(U[j]) - mean) / mean if mean > 0 else math.nan,
            float(reached.mean()), float(touched[sl].mean()),
            float(np.mean(status[sl] == RUNNING)), runs, float(U_error[j]), float(past[sl].mean())))
    recorded = None if trace is None else np.stack(trace, axis=-1).transpose(1, 0, 2)
    seconds = time.perf_counter() - start
    if dt_check:
        finer = closed_loop(controller, x0, runs=runs, dt=dt / 2, lookup=lookup,
                            seed_=(seed_ + 1) % (MAX_SEED + 1), max_time=max_time, edges=edges,
                            avoid=avoid, correction=correction, progress=progress,
                            value_lookup=value_lookup)
        results = [replace(s, half_dt_mean=f.mc_mean, half_dt_ci95=f.ci95)
                   for s, f in zip(results, finer.states, strict=True)]
        seconds += finer.seconds
    return ClosedLoopResult(tuple(results), dt, lookup, edges, avoid, seed_, max_time, seconds,
                            {"correction": correction, "dt_check": dt_check}, walls_named, recorded,
                            value_lookup)


def avoid_walls(problem) -> tuple[str, ...]:
    """The bounded edges of the problem's grid whose nodes lie in its avoid set, as
    ``"<axis> below"`` / ``"<axis> above"``: where U's chains end at the avoid set."""
    if not problem.avoid:
        return ()
    grid, x, avoid = problem.grid, problem.coordinates, problem.avoid_mask
    walls = []
    for d, axis in enumerate(grid.axes):
        if axis.periodic:
            continue
        for label in ("below", "above"):
            if (avoid & grid.on_edge(x, d, upper=label == "above")).any():
                walls.append(f"{axis.name} {label}")
    return tuple(walls)


def closed_loop_paths(controller, state, count: int, *, dt: float | None = None, seed_: int = 0,
                      lookup: str | None = None, max_time: float | None = None) -> np.ndarray:
    """``count`` closed-loop paths from one state, as :func:`closed_loop` flies them, for pictures
    (:meth:`occtoolbox.solving.segment.SegmentController.plot`): shape ``(count, ndim, steps + 1)``, internal
    units; a path that ended keeps its last state."""
    count = integer("paths", count, minimum=1, maximum=1000)
    x0 = finite_points(state, controller.grid.names)
    if x0.shape[1] != 1:
        raise ArgumentError(f"paths start from one state, got {x0.shape[1]}")
    result = closed_loop(controller, x0, runs=max(count, 2), dt=dt, lookup=lookup, seed_=seed_,
                         max_time=max_time, record=count)
    return result.paths


def sample_states(controller, count: int, seed_: int = 0) -> np.ndarray:
    """``count`` grid states drawn uniformly from the states outside the target and avoid set."""
    problem = controller.problem
    count = integer("sample", count, minimum=1, maximum=100_000)
    free = np.flatnonzero(~(problem.target_mask | problem.avoid_mask))
    if free.size == 0:
        raise ArgumentError("no grid state lies outside the target and the avoid set")
    if count > free.size:
        raise ArgumentError(f"sample: {count:,} states asked for, but only {free.size:,} grid states "
                            f"lie outside the target and the avoid set; give at most {free.size:,}")
    rng = np.random.default_rng(seed_)
    pick = rng.choice(free, size=count, replace=False)
    return problem.coordinates[:, np.sort(pick)]


def plot(result: ClosedLoopResult, path) -> None:
    """U against the Monte Carlo mean, with 95% CI bars and the 2% band."""

    from occtoolbox.core._io import new_figure, save_figure

    mc = np.array([s.mc_mean for s in result.states])
    U = np.array([s.U for s in result.states])
    half = np.array([0.5 * (s.ci95[1] - s.ci95[0]) for s in result.states])
    fig, ax = new_figure(figsize=(5.5, 5))
    ok = np.array([s.within for s in result.states])
    ax.errorbar(mc[ok], U[ok], xerr=half[ok], fmt="o", color="tab:blue", ms=4, capsize=2,
                label="within max(2%, CI95)")
    ax.errorbar(mc[~ok], U[~ok], xerr=half[~ok], fmt="o", color="tab:red", ms=4, capsize=2,
                label="outside")
    finite = np.isfinite(mc)
    top = float(max(np.nanmax(U), np.nanmax(mc[finite]) if finite.any() else 1.0)) * 1.05
    line = np.array([0.0, top])
    ax.plot(line, line, color="black", lw=1)
    ax.fill_between(line, 0.98 * line, 1.02 * line, color="gray", alpha=0.2, label="±2%")
    ax.set_xlabel("closed-loop Monte Carlo mean time")
    ax.set_ylabel("controller's U")
    ax.set_title(f"Closed-loop check: {ok.sum()} of {ok.size} within (dt = {result.dt:g}, "
                 f"{result.lookup})", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, path)
