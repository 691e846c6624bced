"""``kolmogorov``: expected time to the target under a fixed policy, eq. (25); and
``kolmogorov-richardson``, the same from two grids, extrapolated.

Solves ``(I - P_pi) U = dt_pi`` with only the target absorbing. Avoid states are ordinary states;
their action is the one-step greedy action w.r.t. V computed as if they were interior, which the HJB
solvers' policies already hold (solvers.common.final_policy). The stopping
rule is the scaled residual ``rho = max |((I - P) U - dt) / dt|``, which bounds the relative error:
``max |U - U*| <= rho * max U*`` (the residual integrates along the chain for at most U* time).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from occtoolbox.chains.chain import TARGET, policy_chain
from occtoolbox.chains.edges import derive_margins
from occtoolbox.core.progress import Progress
from occtoolbox.core.table_kernels import off_faces_all, table_lookups
from occtoolbox.definition.expressions import Expression
from occtoolbox.definition.problem import AUTO_MARGIN
from occtoolbox.definition.sets import Box, cells_outside
from occtoolbox.errors import AccuracyWarning, ArgumentError, warn_caller
from occtoolbox.solving.options import SolveOptions
from occtoolbox.solving.registry import PolicySolver, register

from . import linear
from .common import chain_for, checked_policy, finish, policy_outcome
from .linear import PolicySystem, hierarchy_for


class FlownLookup:
    """``policy`` as the controller flies it (``problem.settings.lookup``), as a function of the
    state, read where the table is read (``SegmentProblem.policy_read_states``: off the target's
    faces) and as the closed loop reads it (:func:`occtoolbox.core.table_kernels.table_lookups`):
    with ``"nearest"``, the control of the nearest node of the problem's grid (clipped at its
    edges, periodic axes wrapped); with ``"linear"``, the controls of the cell's corners
    interpolated (a heading along the shorter arc), clipped at the edges the same way."""

    def __init__(self, problem, policy):
        self._axes = problem.grid.lookup_arrays()
        self._band = problem.face_band
        self._linear = problem.settings.lookup == "linear"
        self._angles = np.array(problem.controls.periodic, dtype=np.bool_)
        self.table = np.ascontiguousarray(
            problem.controls.values[problem.flown_policy(np.asarray(policy, dtype=np.int64))].T)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=float)
        read = np.empty_like(x)
        off_faces_all(x, self._band, self._linear, read)
        out = np.empty((self.table.shape[0], x.shape[1]))
        table_lookups(self.table, read, *self._axes, self._linear, self._angles, out)
        return out


def flown_chain(problem, policy, grid):
    """The problem on ``grid`` and the chain of ``policy`` as it is flown there (:class:`FlownLookup`):
    nodes beyond the problem's edges keep the edge's controls, as the closed loop does, and nodes
    less than a node outside a target face read the last node outside it, as every lookup does.

    On the semi-Lagrangian chain the drift reads the lookup at every point of the path it follows,
    so a step that crosses into another lookup cell flies that cell's control from there on, as the
    closed loop does. Held for the whole step instead (the HJB's chain), every switching surface
    would sit where the nodes' steps end, up to ``courant`` cells from where it is flown; on a
    refined grid, whose nodes lie on the lookup cells' boundaries, it would sit on one side or the
    other as the coordinates' last bits fall."""
    on_grid = problem.with_(grid=grid)
    lookup = FlownLookup(problem, policy)
    chain = policy_chain(on_grid, lookup(on_grid.coordinates), along_path=lookup)
    on_grid.__dict__.pop("coordinates", None)  # 8 ndim bytes a state, not needed again
    return on_grid, chain


def _policy_solve(chain, policy, options: SolveOptions, value0, name: str,
                  overwrite_chain: bool = False):
    """U of one policy on one chain: ``(U, converged, iterations, residual, bound, message)``.
    ``overwrite_chain`` lets the system take the chain's probabilities (the chain is then spent)."""
    free = chain.free_mask(hjb=False)
    system = PolicySystem(chain, policy, free, np.zeros(chain.n_states), chain.dt, 0.0,
                          hierarchy_for(chain, free), overwrite_chain=overwrite_chain,
                          wide=linear.WIDE_MULTIGRID)
    progress = Progress(f"bk {name}", options.progress, callback=options.callback)
    U, info = system.solve(value0, options.tol, options.max_iterations, progress)
    progress.close(info.iterations, info.residual)
    converged, bound, message = policy_outcome(U, info, free, options.tol)
    return U, converged, info.iterations, info.residual, bound, message


def _evaluation(problem, policy, name: str) -> tuple:
    """The grid U is computed on, and what was found about its edges (for ``info``).

    That is the problem's grid, extended by the margins set by hand (``settings.bk_margin``), or
    by those derived from the policy where it is ``"auto"`` (:func:`occtoolbox.chains.edges.derive_margins`).
    """
    margins = problem.settings.bk_margin
    info: dict = {}
    if margins == AUTO_MARGIN:
        estimate = derive_margins(problem, policy)
        margins = estimate.margins
        info = {"bk_margin": [list(m) for m in margins], "edges": estimate.message,
                "edge_excursions": estimate.excursions, "unbounded_edges": list(estimate.unbounded)}
        if estimate.unbounded:
            warn_caller(f"{name}: {estimate.message}", AccuracyWarning)
        ok, why = _needs_expressions(problem)
        if margins and not ok:
            info["edges"] = (f"open edges found ({estimate.message}), but U treats them as "
                             f"reflecting: the margin {why}")
            warn_caller(f"{name}: {info['edges']}", AccuracyWarning)
            margins = ()
    return (problem.grid.extended(margins) if margins else problem.grid), info


def _checked_policy(problem, policy) -> np.ndarray:
    """``policy`` as int64, refused unless it is one control index per state of the grid, or, on
    a chain of several step lengths (``Scheme.courants``), one of the chain's actions."""
    return checked_policy(policy, problem.grid.size,
                          problem.controls.size * problem.scheme.step_lengths)


def _solve_on(problem, policy, chain, grid, options: SolveOptions, value0, name: str,
              as_flown: bool = False):
    """U of ``policy`` on ``grid`` (the problem's, or one extended beyond its edges), read back at
    the problem's nodes: ``(U, converged, iterations, residual, bound, message)``. On the problem's
    own grid that is the HJB's chain, each node's control held for its whole step, unless
    ``as_flown`` asks for the policy's chain as it is flown (:func:`flown_chain`)."""
    if grid is problem.grid and not as_flown:
        chain = chain_for(problem, chain)
        _require_target(chain)
        return _policy_solve(chain, policy, options, value0, name)
    policy = policy % problem.controls.size  # the flown law reads the controls alone
    on_grid, flown = flown_chain(problem, policy, grid)
    _require_target(flown)
    guess = None if value0 is None else problem.grid.interpolate_onto(value0, on_grid.grid)
    U, *rest = _policy_solve(flown, np.zeros(grid.size, dtype=np.int64), options, guess, name,
                             overwrite_chain=True)
    return (U[grid.nearest_index(problem.coordinates)], *rest)


def _needs_expressions(problem) -> tuple[bool, str]:
    sde = problem.sde
    if sde.drift_expressions is None or sde.diffusion_expressions is None:
        return False, ("needs dynamics written as expressions (a problem file): the grid it adds "
                       "evaluates them with one control value per state")
    if not isinstance(problem.costs.running, (int, float, Expression)):
        return False, "needs a running cost that is a number or an expression"
    return True, ""


@register
class Kolmogorov(PolicySolver):
    """Expected time to the target under a fixed policy, by GMRES on the policy's linear system.

    With ``settings.bk_margin`` the system is the policy as flown on the grid extended beyond the
    named edges (:func:`flown_chain`), and U is read back at the problem's nodes.

    On the semi-Lagrangian chain (the accurate configuration of a problem without noise) ``info``
    holds an a posteriori estimate of U's error per state, ``info["error_estimate"]``
    (:func:`coarse_estimate`): the grid's part, ``|U(h) - U(2h)|`` with ``U(2h)`` the same policy
    as flown on the grid with every step doubled (for a first-order scheme in its asymptotic range,
    the error of ``U(h)``), plus the lookup's part, ``|U - U_flown|``, where the chain held each
    node's control for its step and the closed loop reads the table along its path
    (:func:`flown_chain` on the same grid). The controller keeps it as ``error_grid``, and
    ``check`` reports how often it covers the closed loop (docs/validation.md, "U's error without
    noise").
    """

    name = "kolmogorov"
    kind = "policy"

    def can_solve(self, problem) -> tuple[bool, str]:
        if problem.settings.fixed_margins:
            ok, why = _needs_expressions(problem)
            return ok, (f"with bk_margin {why}" if not ok else "")
        return True, ""

    def solve(self, problem, policy, chain=None, *, options: SolveOptions | None = None,
              value0=None):
        """U for ``policy`` (a control index per state, avoid states included: the HJB solvers
        return the greedy action there, computed as if the state were interior)."""
        options = options or SolveOptions(tol=1e-6)
        if policy is None:
            raise ArgumentError("kolmogorov needs the policy (an index into the control set per state)")
        ok, why = self.can_solve(problem)
        if not ok:
            raise ArgumentError(f"{self.name} {why}; remove bk_margin")
        if chain is not None:
            chain = chain_for(problem, chain)  # refuses a chain of another problem
        actions = _checked_policy(problem, policy)
        # the HJB chain holds each action (a control, and a step length where the scheme offers
        # several); the grids flown here read the controls
        full_policy = actions % problem.controls.size
        start = time.perf_counter()
        grid, info = _evaluation(problem, full_policy, self.name)
        U, *rest = _solve_on(problem, actions, chain, grid, options, value0, self.name)
        converged, iterations, residual, bound, message = rest
        if converged and problem.scheme.name == "semi-lagrangian" and _needs_expressions(problem)[0]:
            estimate = coarse_estimate(problem, full_policy, grid, U, options, self.name)
            if estimate is not None:
                info["error_estimate"] = estimate
                message += ("; U_error is |U(h) - U(2h)| plus |U - U as flown| (the grid with "
                            "every step doubled; the table read along the paths)")
        finite = bool(np.all(np.isfinite(U)))
        return finish(self.name, U, full_policy, iterations, residual, time.perf_counter() - start,
                      converged, message, options, bound, info=info,
                      status=None if finite else "failed")


def coarse_estimate(problem, policy, grid, U, options: SolveOptions, name: str):
    """The a posteriori estimate of one-grid U's error at the problem's nodes: ``|U - U(2h)|``,
    ``U(2h)`` the policy as flown (:func:`flown_chain`) on ``grid`` with every step doubled
    (:meth:`~occtoolbox.definition.grid.Grid.coarsened`), interpolated multilinearly, plus, where
    U held each node's control for its step (``grid`` is the problem's own), ``|U - U_flown|``
    with the table read along the paths on the same grid. 0 in the target, NaN where U is
    infinite. ``None`` where the coarse grid is ``grid`` itself or loses the target, or a solve
    does not converge: no estimate rather than a wrong one. The coarse solve costs about a
    ``2^ndim``-th of the solve on ``grid``; the flown one about as much as that solve."""
    coarse = grid.coarsened()
    if coarse.size == grid.size:
        return None
    quiet = replace(options, on_failure="ignore")
    _, flown = flown_chain(problem, policy, coarse)
    if not (flown.status == TARGET).any():
        return None
    U_coarse, converged, *_ = _policy_solve(flown, np.zeros(coarse.size, dtype=np.int64), quiet,
                                            None, name, overwrite_chain=True)
    if not converged:
        return None
    with np.errstate(invalid="ignore"):
        estimate = np.abs(U - coarse.interpolate(U_coarse, problem.coordinates))
        if grid is problem.grid:
            U_flown, converged, *_ = _solve_on(problem, policy, None, grid, quiet, U, name,
                                               as_flown=True)
            if not converged:
                return None
            estimate += np.abs(U - U_flown)
    estimate[~np.isfinite(estimate)] = np.nan
    estimate[problem.target_mask] = 0.0
    return estimate


#: A state's U is flagged as uncertain where its two grids' values differ by more than this fraction
#: of U(h/2) and more than :data:`UNCERTAIN_OF_MAX` of max U. On the accurate file these are states
#: next to the target, where the closed loop measured U off by -56% to +20% (docs/validation.md).
UNCERTAIN = 0.10
UNCERTAIN_OF_MAX = 0.01


def _uncertain(problem, U_fine, U_coarse) -> np.ndarray:
    spread = np.abs(U_fine - U_coarse)
    free = ~(problem.target_mask | problem.avoid_mask)
    return free & (spread > UNCERTAIN * U_fine) & (spread > UNCERTAIN_OF_MAX * float(np.max(U_fine)))


def _cells_from_target(problem, mask) -> int:
    """The largest Chebyshev distance, in cells, from the states of ``mask`` to a target box (-1
    where the target is not a box)."""
    if not isinstance(problem.target, Box):
        return -1
    cells = cells_outside(problem.target, problem.grid, problem.coordinates[:, mask])
    return int(np.ceil(cells.max(initial=0.0) - 1e-9))


def _require_target(chain) -> None:
    if not (chain.status == TARGET).any():
        raise ArgumentError("the problem has no target states, so the expected time to the "
                            "target is infinite; the Kolmogorov solve needs a target")


@register
class RichardsonKolmogorov(PolicySolver):
    """U of a fixed policy from the problem's grid and the grid with every step halved, extrapolated.

    The policy is the controller as it is flown with nearest lookup: every node of the refined grid
    takes the control of its nearest node of the problem's grid. For that fixed feedback law the
    chain's U converges at first order in h (the upwind and semi-Lagrangian schemes both are first
    order), so ``2 U_{h/2} - U_h`` removes the leading error. The policy does not change between the
    two grids; that is what makes the extrapolation sound here, where extrapolating the HJB over
    grids, whose policies change with h, is not (docs/validation.md).

    Close to the target the two values can be far outside that asymptotic range (within a few
    cells of it, where the true U jumps at the target's faces). The correction is limited so that U is never
    below half the finer value: ``U = max(2 U_{h/2} - U_h, U_{h/2} / 2)``, continuous in both, so
    that solver tolerances cannot flip a state between two rules. ``info`` counts those states.

    Where the two values differ by more than :data:`UNCERTAIN` of U (and :data:`UNCERTAIN_OF_MAX`
    of max U), U is flagged as uncertain: an :class:`~occtoolbox.errors.AccuracyWarning` names how
    many such states there are and how far from the target they lie, and ``info["uncertain_index"]``
    lists them (flat indices).

    With ``settings.bk_margin`` both grids are extended beyond the named edges, as
    :class:`Kolmogorov` does. The refined grid holds one control per state
    (:func:`occtoolbox.chains.chain.policy_chain`), so it costs about ``2^ndim / K`` times the problem's
    chain. ``info`` reports the largest relative correction ``max |U_{h/2} - U_h| / max U``, an
    estimate of the error of ``U_h`` itself, and ``info["error_estimate"]``, the a posteriori
    estimate of the error of U per state, ``max(|U_{h/2} - U_h|, |U - U_{h/2}|)`` (the controller
    keeps it as ``error_grid``; docs/validation.md measures how often it covers the closed loop).
    """

    name = "kolmogorov-richardson"
    kind = "policy"

    def can_solve(self, problem) -> tuple[bool, str]:
        return _needs_expressions(problem)

    def reads_chain(self, problem) -> bool:
        # both grids' chains are built here, flown along their paths (flown_chain)
        return False

    def solve(self, problem, policy, chain=None, *, options: SolveOptions | None = None,
              value0=None):
        """U for ``policy`` (a control index per state of ``problem``'s grid), extrapolated."""
        ok, why = self.can_solve(problem)
        if not ok:
            raise ArgumentError(f"{self.name} {why}; use bk = 'kolmogorov'")
        options = options or SolveOptions(tol=1e-6)
        quiet = replace(options, on_failure="ignore")
        start = time.perf_counter()
        if policy is None:
            raise ArgumentError(f"{self.name} needs the policy (an index into the control set per "
                                "state)")
        # both grids fly the controls (of the HJB chain's actions, where it has step lengths)
        policy = _checked_policy(problem, policy) % problem.controls.size
        if chain is not None:
            chain = chain_for(problem, chain)  # refuses a chain of another problem
        grid, edge_info = _evaluation(problem, policy, self.name)
        # both grids fly the policy as the controller does (flown_chain), so that the two values
        # are one sequence in h; on the extended grid where there is a margin
        U_coarse, coarse_ok, coarse_iterations, coarse_residual, coarse_bound, coarse_message = (
            _solve_on(problem, policy, chain, grid, quiet, value0, self.name, as_flown=True))
        coarse_ok = coarse_ok and bool(np.all(np.isfinite(U_coarse)))
        fine_problem, fine_chain = flown_chain(problem, policy, grid.refined())
        fine_U, fine_ok, fine_iterations, fine_residual, fine_bound, fine_message = _policy_solve(
            fine_chain, np.zeros(fine_problem.grid.size, dtype=np.int64), quiet,
            problem.grid.interpolate_onto(U_coarse, fine_problem.grid), self.name,
            overwrite_chain=True)
        del fine_chain  # spent: its probabilities now hold the system's weights
        U_fine = fine_U[fine_problem.grid.nearest_index(problem.coordinates)]
        extrapolated = 2.0 * U_fine - U_coarse
        U = np.maximum(extrapolated, 0.5 * U_fine)
        limited = int(np.sum(extrapolated < 0.5 * U_fine))
        finite = bool(np.all(np.isfinite(U)))
        converged = coarse_ok and fine_ok and finite
        scale = max(float(np.max(U)), 1e-300) if finite else np.inf
        correction = float(np.max(np.abs(U_fine - U_coarse))) / scale if finite else np.inf
        # the linear solves' errors pass through the extrapolation as |2 e_fine - e_coarse|
        bound = (2.0 * fine_bound + coarse_bound
                 if coarse_bound is not None and fine_bound is not None else None)
        if converged:
            message = (f"U = 2 U(h/2) - U(h) on {grid.size:,} and {fine_problem.grid.size:,} "
                       f"states; the largest correction is {correction:.3g} of max U")
        elif not coarse_ok:
            message = f"the solve on the problem's grid failed: {coarse_message}"
        elif not fine_ok:
            message = f"the solve on the refined grid failed: {fine_message}"
        else:
            message = "the extrapolated U is not finite; use bk = 'kolmogorov'"
        uncertain = _uncertain(problem, U_fine, U_coarse) if finite else np.zeros(0, dtype=bool)
        # the a posteriori estimate of U's error per state: |U(h/2) - U(h)| estimates the error of
        # U(h/2) at first order, and so bounds that of the extrapolated U where the two grids are
        # in the asymptotic range; where the floor acts, the floor's own change is counted too
        estimate = np.maximum(np.abs(U_fine - U_coarse), np.abs(U - U_fine))
        estimate[problem.target_mask] = 0.0
        info = {"error_estimate": estimate, "U_h": U_coarse, "U_h2": U_fine, "correction": correction,
                "refined_states": fine_problem.grid.size,
                "coarse_iterations": coarse_iterations, "refined_iterations": fine_iterations,
                "limited_states": limited, "evaluation_states": grid.size,
                "uncertain_states": int(uncertain.sum()),
                "uncertain_index": np.flatnonzero(uncertain), **edge_info}
        if uncertain.any():
            info["uncertain_cells_from_target"] = _cells_from_target(problem, uncertain)
            # how far off such a U may be: its own a posteriori estimate, relative to U there
            relative = estimate[uncertain] / np.maximum(np.abs(U[uncertain]), 1e-300)
            info["uncertain_relative_error"] = {"median": float(np.median(relative)),
                                                "max": float(relative.max())}
            warn_caller(
                f"{self.name}: at {int(uncertain.sum()):,} states U(h) and U(h/2) differ by more "
                f"than {UNCERTAIN:.0%} of U (and {UNCERTAIN_OF_MAX:.0%} of max U), so U there is "
                f"far less accurate than elsewhere: its error estimate there is "
                f"{np.median(relative):.0%} of U at the median, up to {relative.max():.0%} "
                "(U_error per state)"
                + (f"; they lie within {info['uncertain_cells_from_target']} cells of the target"
                   if info["uncertain_cells_from_target"] >= 0 else "")
                + "; info['uncertain_index'] lists them (docs/validation.md, 'Near the target')",
                AccuracyWarning)
            if converged:
                message += f"; U is uncertain at {int(uncertain.sum()):,} states (AccuracyWarning)"
        return finish(self.name, U, policy, coarse_iterations + fine_iterations,
                      max(coarse_residual, fine_residual), time.perf_counter() - start, converged,
                      message, options, bound, info=info, status=None if finite else "failed")
