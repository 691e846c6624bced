"""``mca-pi``: inexact policy iteration; policies are evaluated by multigrid-preconditioned GMRES."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from occtoolbox.chains.chain import build_chain
from occtoolbox.core.progress import NO_PROGRESS, Progress
from occtoolbox.core.threads import adaptive_threads
from occtoolbox.definition.sets import Box
from occtoolbox.errors import DynamicsError
from occtoolbox.solving.options import SolveOptions
from occtoolbox.solving.registry import HJBSolver, register

from . import kernels
from .common import (
    StallWatch,
    chain_for,
    error_bound,
    finish,
    greedy_residual,
    initial_value,
    linear_tolerance,
    sweep_orders,
)
from .linear import PolicySystem, hierarchy_for
from .mca_vi import ValueIteration


def make_proper(chain, policy: np.ndarray, free: np.ndarray) -> int:
    """Rewrite ``policy`` where it can never reach an absorbing state; returns states changed.

    Raises
    ------
    DynamicsError
        If some state cannot reach an absorbing state under any control.
    """
    before = policy.copy()
    reach = kernels.reaching_states(policy, chain.prob, chain.neighbours, chain.dt, free, False)
    if reach.all():
        return 0
    reach = kernels.reaching_states(policy, chain.prob, chain.neighbours, chain.dt, free, True)
    if not reach.all():
        s = int(np.argmin(reach))
        raise DynamicsError(
            f"state index {s} (grid index {np.unravel_index(s, chain.shape)}) cannot reach the "
            "target or avoid set under any control; its cost is infinite. Enlarge the control set "
            "or the target, or add diffusion"
        )
    return int((before != policy).sum())


#: Gauss-Seidel value-iteration sweeps after each interpolation from the coarser level.
WARMUP_SWEEPS = 4
#: The cascade solves grids of at most this many states by value iteration.
COARSEST_STATES = 10_000
#: When a policy evaluation fails, this many value-iteration sweeps run before the next try.
FALLBACK_SWEEPS = 50
MAX_FALLBACKS = 20
#: The coarse levels of the cascade stop at an error bound of this fraction of max |V|: they only
#: have to give a good first policy. On the paper grid, 1e-3 instead of an absolute 1e-2 cut the
#: cascade from 1.7 s to 1.2 s with the same fine-level iterations (10 updates, 26 Krylov).
CASCADE_REL_TOL = 1e-3


def coarser_problem(problem):
    """The same problem on its grid with every step doubled (:meth:`Grid.coarsened`), or None if
    the grid cannot be coarsened or no coarse node lies in the target, even widened by half a
    coarse step a side (a target between the coarse nodes is widened so).

    The cascade interpolates from level to level, so the grids need not nest. Keeping an even
    bounded axis whole, as the cascade once did, left the paper grid's first coarse level
    (100 x 36 x 36) at a quarter of the fine grid's states instead of an eighth, and it took a
    third of the HJB's time.
    """
    grid = problem.grid.coarsened()
    if grid.size == problem.grid.size:
        return None
    coarse = replace(problem, grid=grid)
    if coarse.target is not None and not coarse.target_mask.any():
        # a target narrower than a coarse cell (a point between the coarse nodes) is widened by
        # half a coarse step a side, to the nodes around it: a level of the cascade only has to
        # give policy iteration a first policy, and the fine level alone decides V. Without it
        # the 181 x 181 x 96 Dubins point had no cascade and ran for over 20 minutes
        half = {axis.name: 0.5 * axis.step for axis in grid.axes}
        coarse = replace(coarse, target=Box(tuple(
            (name, lo - half[name], hi + half[name]) for name, lo, hi in problem.target.bounds)))
        if not coarse.target_mask.any():
            return None
    return coarse


def cascade_start(problem, options: SolveOptions, chain=None) -> np.ndarray | None:
    """Initial value from the coarsest-to-next levels, each solved by PI to a loose relative bound.

    A poor first policy (one that lets the pursuer fly away, say) makes its evaluation nearly
    singular. Interpolating a coarse solution gives policy iteration a good first policy. The coarsest
    level starts from the boundary values; its policies are made proper and, where an evaluation
    fails, improved by value-iteration sweeps (see PolicyIteration). On the paper grid PI there
    took 0.87 s of cascade against 1.26 s with value iteration, with the same fine-level result.
    """
    levels = [problem]
    while levels[-1].grid.size > COARSEST_STATES:
        coarse = coarser_problem(levels[-1])
        if coarse is None:
            break
        levels.append(coarse)
    quiet = SolveOptions(tol=max(options.tol, 1e-2), max_iterations=200_000, on_failure="ignore",
                         check_every=50, rel_tol=CASCADE_REL_TOL)
    # a grid that cannot be coarsened is its own coarsest level: reuse its chain, not a second copy
    V = _cascade_level(levels[-1], quiet, None, chain if len(levels) == 1 else None)
    if V is None or len(levels) == 1:
        return V
    for i in range(len(levels) - 2, 0, -1):
        V = _cascade_level(levels[i], quiet, levels[i + 1].grid.interpolate_onto(V, levels[i].grid))
        if V is None:  # no warm start rather than a wrong one
            return None
    return levels[1].grid.interpolate_onto(V, levels[0].grid)


def _cascade_level(problem, options: SolveOptions, value0, chain=None) -> np.ndarray | None:
    """One cascade level: policy iteration, and value iteration where PI fails.

    Without a good first policy, PI can cycle among nearly improper policies whose evaluations are
    singular; value iteration has no such failure. The coarsest level of the 4-D speed intercept
    (34 x 18 x 18 x 3) needs it: PI stalls there with an infinite bound, while VI reaches the
    cascade's tolerance in 550 sweeps (1.2 s).
    """
    chain = build_chain(problem) if chain is None else chain
    result = PolicyIteration().iterate(problem, chain, options, value0=value0)
    if not result.success:
        result = ValueIteration().solve(problem, chain, options=options, value0=value0)
    return result.value if result.success else None


@register
class PolicyIteration(HJBSolver):
    """Inexact policy iteration.

    Each policy is evaluated by :class:`solvers.linear.PolicySystem` to a residual that tightens with
    the outer error bound, then improved greedily. It stops on the same error bound as value iteration
    (from the Bellman residual of the current value), so both methods meet the same criterion.
    """

    name = "mca-pi"
    kind = "hjb"

    def solve(self, problem, chain=None, *, options: SolveOptions | None = None, value0=None):
        """Policy iteration; without ``value0`` it starts from the coarse-to-fine cascade."""
        chain = chain_for(problem, chain)
        options = options or SolveOptions()
        return self.iterate(problem, chain, options, value0, cascade=value0 is None)

    def iterate(self, problem, chain, options: SolveOptions, value0=None, cascade: bool = False):
        """Policy iteration on ``chain`` from ``value0`` (or the cascade's start, with ``cascade``)."""
        with adaptive_threads() as adapt_threads:
            return self._solve(problem, options, value0, chain, cascade, adapt_threads)

    def _solve(self, problem, options, value0, chain, cascade, adapt_threads):
        start = time.perf_counter()
        free = chain.free_mask(hjb=True)
        boundary = chain.boundary_values(hjb=True)
        if value0 is None and cascade:
            value0 = cascade_start(problem, options, chain)
        V = initial_value(chain) if value0 is None else np.where(free, value0, boundary)
        policy = np.zeros(chain.n_states, dtype=np.int64)
        forward, backward = sweep_orders(chain)
        for i in range(WARMUP_SWEEPS):
            kernels.bellman_gs_sweep(V, policy, chain.prob, chain.neighbours, chain.dt,
                                     chain.cost_dt, chain.discount, forward if i % 2 == 0 else backward)
        hierarchy = hierarchy_for(chain, free)
        progress = Progress(f"hjb {self.name}", options.progress, callback=options.callback)
        policy, rate, _ = greedy_residual(chain, V)
        bound = error_bound(rate, V, free, chain.min_running_cost, chain.discount)
        rho = float(np.abs(rate[free]).max()) if free.any() else 0.0
        updates = 0
        krylov = 0
        message = ""
        repaired = 0
        fallbacks = 0
        watch = StallWatch(bound)
        while bound > options.limit(V, free) and updates < options.max_iterations:
            adapt_threads()
            if watch.stalled(bound, updates):
                message = watch.message(bound, "a policy that never reaches the target makes its "
                                        "evaluation singular: use method='mca-vi'")
                break
            if chain.discount == 0:  # with discounting every policy has a finite cost
                repaired += make_proper(chain, policy, free)
            lin_tol = linear_tolerance(V, free, rho, bound, chain, options)
            system = PolicySystem(chain, policy, free, boundary, chain.cost_dt, chain.discount,
                                  hierarchy)
            V_new, info = system.solve(V, lin_tol, maxiter=2000, progress=NO_PROGRESS)
            del system  # freed before the next policy's is built, not after
            krylov += info.iterations
            updates += 1
            if not (info.converged and np.all(np.isfinite(V_new))):
                # A nearly improper policy makes its evaluation ill-conditioned: do not accept the
                # iterate; improve V with value-iteration sweeps instead and try again.
                fallbacks += 1
                if fallbacks > MAX_FALLBACKS:
                    message = f"policy evaluation failed {fallbacks} times: {info.message}."
                    break
                for i in range(FALLBACK_SWEEPS):
                    kernels.bellman_gs_sweep(V, policy, chain.prob, chain.neighbours, chain.dt,
                                             chain.cost_dt, chain.discount,
                                             forward if i % 2 == 0 else backward)
                policy, rate, _ = greedy_residual(chain, V)
                rho = float(np.abs(rate[free]).max()) if free.any() else 0.0
                bound = error_bound(rate, V, free, chain.min_running_cost, chain.discount)
                continue
            V = V_new
            policy, rate, _ = greedy_residual(chain, V)
            rho = float(np.abs(rate[free]).max()) if free.any() else 0.0
            bound = error_bound(rate, V, free, chain.min_running_cost, chain.discount)
            progress.update(updates, rho, f"bound {bound:.2e} krylov {krylov}", bound=bound)
        progress.close(updates, rho, f"bound {bound:.2e} krylov {krylov}")
        limit = options.limit(V, free)
        converged = bound <= limit
        if converged:
            message = (f"error bound {bound:.3g} <= tol {limit:g} after {updates} policy "
                       f"updates ({krylov} Krylov iterations)")
        else:
            message = (f"error bound {bound:.3g} > tol {limit:g} after {updates} policy "
                       f"updates. {message} Raise max_iterations, or check that every state can "
                       "reach the target (an improper policy has infinite cost)").strip()
        return finish(self.name, V, policy, updates, rho, time.perf_counter() - start, converged,
                      message, options, bound, chain=chain,
                      info={"krylov_iterations": krylov, "repaired_states": repaired,
                            "fallbacks": fallbacks,
                            "levels": 1 + (len(hierarchy.levels) if hierarchy else 0)})
