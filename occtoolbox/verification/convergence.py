"""Grid-convergence study: U at given states on a sequence of grids, the observed order of
convergence, and an extrapolated value with its uncertainty.

Each level scales every axis step of the problem by ``coarsest / 2**i`` (``i = 0 .. levels - 1``) and
solves the HJB and Kolmogorov equations there. With three or more levels the observed order ``p``
follows from the three finest, by the fixed-point formula of Celik et al. (2008, "Procedure for
estimation and reporting of uncertainty due to discretization in CFD applications", J. Fluids Eng.
130) which allows refinement ratios that are not exactly 2. The extrapolated value is Richardson's,
``U_1 + (U_1 - U_2) / (r^p - 1)``, and its uncertainty Roache's grid convergence index,
``F_s |U_1 - U_2| / (r^p - 1)`` with the safety factor ``F_s = 1.25``. Where the three levels do not
converge monotonically, or the order is far from the scheme's (both schemes are first order), the
study says so, extrapolates with the formal order 1 and widens the safety factor to 3.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from occtoolbox.core.checks import integer, real
from occtoolbox.definition.grid import Grid
from occtoolbox.definition.problem import SegmentProblem
from occtoolbox.errors import ArgumentError, OcctError, ResourceError
from occtoolbox.solving.segment import solve_segment

#: Both chain schemes converge at first order in h.
FORMAL_ORDER = 1.0
#: Roache's safety factors: three grids with a credible observed order, or otherwise.
SAFETY_CONFIDENT, SAFETY_CAUTIOUS = 1.25, 3.0
#: An observed order outside this range is not trusted for extrapolation.
ORDER_RANGE = (0.5, 3.0)


def scaled_problem(problem: SegmentProblem, factor: float) -> SegmentProblem:
    """The problem with every axis step multiplied by about ``factor`` (``0.5`` halves it).

    Bounded axes keep their end points, periodic axes their period; the step is rounded so that a
    whole number of cells fits.

    Raises
    ------
    ArgumentError
        If an axis would have fewer than 3 points, or the target would hold no grid point.
    """
    factor = real("factor", factor, positive=True)
    axes = []
    for axis in problem.grid.axes:
        cells = (axis.hi - axis.lo) / (axis.step * factor)
        n = max(round(cells), 1) + (0 if axis.periodic else 1)
        if n < 3:
            raise ArgumentError(f"a step {factor:g} times the file's leaves axis '{axis.name}' with "
                                f"{n} points; use a finer coarsest level")
        axes.append(replace(axis, n=n))
    scaled = replace(problem, grid=Grid(tuple(axes)))
    if scaled.target is not None and not scaled.target_mask.any():
        raise ArgumentError(f"at {factor:g} times the file's step the target holds no grid point; "
                            "use a finer coarsest level")
    return scaled


@dataclass(frozen=True)
class Level:
    """One solved grid of the study."""

    factor: float
    shape: tuple[int, ...]
    h: float  # mean step relative to the file's, geometric over axes
    U: np.ndarray  # at the study's states
    hjb_seconds: float
    bk_seconds: float
    hjb_iterations: int
    converged: bool

    def to_dict(self) -> dict:
        return {"factor": self.factor, "shape": list(self.shape), "h": self.h,
                "states": math.prod(self.shape), "U": self.U.tolist(),
                "hjb_seconds": round(self.hjb_seconds, 3), "bk_seconds": round(self.bk_seconds, 3),
                "hjb_iterations": self.hjb_iterations, "converged": self.converged}


@dataclass(frozen=True)
class StateConvergence:
    """Convergence of U at one state."""

    state: dict
    U: tuple[float, ...]  # coarsest to finest
    order: float | None
    extrapolated: float | None
    uncertainty: float | None
    note: str

    def to_dict(self) -> dict:
        return {"state": self.state, "U": list(self.U), "order": self.order,
                "extrapolated": self.extrapolated, "uncertainty": self.uncertainty,
                "note": self.note}


@dataclass(frozen=True)
class ConvergenceStudy:
    """Result of :func:`grid_convergence`."""

    problem: str
    scheme: str
    levels: tuple[Level, ...]
    states: tuple[StateConvergence, ...]
    skipped: tuple[str, ...] = ()
    seconds: float = 0.0
    options: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"problem": self.problem, "scheme": self.scheme,
                "levels": [lv.to_dict() for lv in self.levels],
                "states": [s.to_dict() for s in self.states], "skipped": list(self.skipped),
                "seconds": round(self.seconds, 3)}

    def report(self) -> str:
        """The study as text: a line per level, per skipped level and per state."""
        rows = [f"{self.problem} ({self.scheme} scheme): {len(self.levels)} levels, "
                f"{self.seconds:.1f} s"]
        for lv in self.levels:
            rows.append(f"  level h = {lv.h:.3g} x file: grid {'x'.join(map(str, lv.shape))}, "
                        f"HJB {lv.hjb_seconds:.1f} s ({lv.hjb_iterations} iterations), "
                        f"Kolmogorov {lv.bk_seconds:.1f} s")
        rows.extend(f"  skipped {why}" for why in self.skipped)
        for s in self.states:
            state = ",".join(f"{k}={v:.4g}" for k, v in s.state.items())
            est = ("n/a" if s.extrapolated is None else
                   f"{s.extrapolated:.5g} +- {s.uncertainty:.2g}")
            order = "n/a" if s.order is None else f"{s.order:.2f}"
            rows.append(f"{state}: U = {', '.join(f'{u:.5g}' for u in s.U)} (coarse to fine); "
                        f"order {order}; extrapolated {est} ({s.note})")
        return "\n".join(rows)

    def __repr__(self) -> str:
        return f"ConvergenceStudy(\n{self.report()}\n)"


def observed_order(u1: float, u2: float, u3: float, r21: float, r32: float
                   ) -> tuple[float | None, str]:
    """Observed order from the finest (``u1``) to the coarsest (``u3``) of three levels, refinement
    ratios ``r21 = h2 / h1`` and ``r32 = h3 / h2`` (Celik et al. 2008, eqs. 3-5)."""
    e21, e32 = u2 - u1, u3 - u2
    if e21 == 0.0 or e32 == 0.0:
        return None, "two levels agree exactly: no order can be observed"
    ratio = e32 / e21
    if ratio < 0:
        return None, "oscillatory: the change reverses sign between levels"
    sign = 1.0
    p = abs(math.log(abs(ratio))) / math.log(r21)
    for _ in range(100):
        q = math.log((r21**p - sign) / (r32**p - sign)) if r21**p != sign and r32**p != sign else 0.0
        new = abs(math.log(abs(ratio)) + q) / math.log(r21)
        if abs(new - p) < 1e-10:
            p = new
            break
        p = new
    if abs(e32) < abs(e21):  # reported negative: the error grows as h shrinks
        return -p, "diverging: the change grows as h shrinks"
    return p, "monotone"


def extrapolate(U: list[float], h: list[float]) -> tuple[float | None, float | None, float | None,
                                                          str]:
    """Order, Richardson value and GCI uncertainty from U on levels of decreasing h."""
    if len(U) < 2:
        return None, None, None, "one level: nothing to extrapolate"
    u1, u2 = U[-1], U[-2]
    r21 = h[-2] / h[-1]
    order, note = None, "two levels: formal order assumed"
    if len(U) >= 3:
        order, note = observed_order(u1, u2, U[-3], r21, h[-3] / h[-2])
    credible = (order is not None and note == "monotone"
                and ORDER_RANGE[0] <= order <= ORDER_RANGE[1])
    p = order if credible else FORMAL_ORDER
    safety = SAFETY_CONFIDENT if credible else SAFETY_CAUTIOUS
    if len(U) >= 3 and not credible:
        note += "; not in the asymptotic range: formal order 1 and a safety factor of 3 used"
    denom = r21**p - 1.0
    value = u1 + (u1 - u2) / denom
    return order, value, safety * abs(u1 - u2) / denom, note


def grid_convergence(problem: SegmentProblem, states, levels: int = 3, coarsest: float = 1.0,
                     method: str | None = None, progress: bool = False) -> ConvergenceStudy:
    """Solve ``problem`` on ``levels`` grids, from ``coarsest`` times the file's step down by halves,
    and report U at ``states`` on each, the observed order and the extrapolated value.

    Parameters
    ----------
    problem : SegmentProblem
    states : array, shape (ndim,) or (ndim, n)
        States in internal units; U is interpolated multilinearly there.
    levels : int
        Number of grids (at least 2 for an extrapolation, 3 for an observed order).
    coarsest : float
        Step of the coarsest level, in multiples of the file's (4 with 3 levels ends at the file's
        own grid).
    method : str, optional
        HJB solver; default from the problem.

    Notes
    -----
    Levels that do not fit in memory are skipped and named in ``skipped``: the study then ends at
    the finest level that fits. If not even the coarsest fits, it raises
    :class:`~occtoolbox.errors.ResourceError`. Every level's U is its own chain's (the plain ``kolmogorov``
    backend), whatever the problem's ``bk``.
    """
    levels = integer("levels", levels, minimum=1, maximum=8)
    coarsest = real("coarsest", coarsest, positive=True)
    x = problem.grid.as_points(states)
    start = time.perf_counter()
    solved: list[Level] = []
    skipped: list[str] = []
    for i in range(levels):
        factor = coarsest / 2**i
        try:
            level_problem = scaled_problem(problem, factor)
            # each level's own chain: the extrapolating backend would solve every level on a grid
            # twice as fine, a two-grid estimate inside the study of grids
            one_grid = "kolmogorov-otf" if problem.scheme.on_the_fly else "kolmogorov"
            controller, hjb, bk = solve_segment(level_problem, method=method, bk_method=one_grid,
                                                progress=progress)
        except ResourceError as exc:
            if not solved:  # nothing to report: a study of no grid is not a result
                raise ResourceError(f"no level of the study fits: the coarsest ({factor:g} x the "
                                    f"file's step) is already too large ({exc}); use a larger "
                                    "--coarsest") from None
            skipped.append(f"{factor:g} x step: {exc}")
            break
        if not (hjb.success and bk.success):
            raise OcctError(f"the level at {factor:g} times the file's step did not converge "
                            f"({hjb.message}; {bk.message}); a study needs every level solved")
        steps = level_problem.grid.steps / problem.grid.steps
        solved.append(Level(
            factor, level_problem.grid.shape, float(np.exp(np.mean(np.log(steps)))),
            controller.expected_time(x, lookup="linear"), hjb.seconds, bk.seconds, hjb.iterations,
            hjb.success and bk.success))
    h = [lv.h for lv in solved]
    results = []
    for j in range(x.shape[1]):
        U = [float(lv.U[j]) for lv in solved]
        order, value, unc, note = extrapolate(U, h)
        state = {a.name: float(a.to_display(x[d, j])) for d, a in enumerate(problem.grid.axes)}
        results.append(StateConvergence(state, tuple(U), order, value, unc, note))
    return ConvergenceStudy(problem.name, problem.scheme.name, tuple(solved), tuple(results),
                            tuple(skipped), time.perf_counter() - start,
                            {"levels": levels, "coarsest": coarsest, "method": method})


def plot(study: ConvergenceStudy, path) -> None:
    """U against the relative step h per state, with the extrapolated value and its uncertainty at
    h = 0."""

    from occtoolbox.core._io import new_figure, save_figure

    fig, ax = new_figure(figsize=(6.4, 4.2))
    h = [lv.h for lv in study.levels]
    for s in study.states:
        label = ", ".join(f"{k}={v:.3g}" for k, v in s.state.items())
        (line,) = ax.plot(h, s.U, "o-", label=label)
        if s.extrapolated is not None:
            ax.errorbar([0.0], [s.extrapolated], yerr=[s.uncertainty], fmt="s",
                        color=line.get_color(), capsize=3)
    ax.set_xlabel("step h (multiples of the file's)")
    ax.set_ylabel("U (expected time)")
    ax.set_xlim(left=-0.05 * max([*h, 1.0]))
    ax.set_title(f"{study.problem}: grid convergence ({study.scheme})")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
