"""Stopping rules, sweeps, greedy policies and result assembly shared by the MCA backends.

Every helper that more than one backend uses lives here, so that no backend imports another.
"""

from __future__ import annotations

import math

import numpy as np

from occtoolbox.chains.chain import TARGET, MarkovChain, build_chain
from occtoolbox.errors import ArgumentError, ConvergenceError, ConvergenceWarning, warn_caller
from occtoolbox.solving.options import SolveOptions
from occtoolbox.solving.result import CONVERGED, SolveResult

from . import kernels

__all__ = ["TIE_FACTOR", "SolveOptions", "chain_for", "error_bound", "final_policy", "finish",
           "greedy_residual", "initial_value", "sweep_orders"]

#: Controls whose values differ by less than this times the requested tolerance count as tied.
TIE_FACTOR = 4.0


def error_bound(rate: np.ndarray, value: np.ndarray, free: np.ndarray, min_cost: float,
                discount: float) -> float:
    """Bound on ``max |V - V*|`` from the Bellman (or linear) residual ``rate`` (cost per time).

    With ``rho = max |rate|`` every policy's expected (discounted) time to absorption T satisfies
    ``T <= min(max V / (c_min - rho), 1 / beta)``, and ``|V - V*| <= rho * T`` (the residual is
    integrated along the chain for at most T). Returns ``inf`` when no bound exists (``c_min = 0``
    and no discounting, or ``rho >= c_min``).
    """
    rho = float(np.max(np.abs(rate[free]))) if free.any() else 0.0
    vmax = float(np.max(np.abs(value[free]))) if free.any() else 0.0
    horizon = math.inf
    if min_cost > rho:
        horizon = vmax / (min_cost - rho)
    if discount > 0:
        horizon = min(horizon, 1.0 / discount)
    if rho == 0.0:
        return 0.0
    return rho * horizon


def chain_for(problem, chain: MarkovChain | None) -> MarkovChain:
    """The chain a backend works on: the one it was handed (checked to be ``problem``'s), or a new one.

    ``solve_segment`` builds the chain once and hands it to every backend; a backend called on its own
    builds it here.
    """
    if chain is None:
        return build_chain(problem)
    if not isinstance(chain, MarkovChain):
        raise ArgumentError(f"chain must be a MarkovChain (occtoolbox.build_chain(problem)), got "
                            f"{type(chain).__name__}")
    if chain.problem_hash != problem.hash or chain.shape != problem.grid.shape:
        raise ArgumentError(f"the chain given was built for another problem (hash "
                            f"{chain.problem_hash[:12] or '?'}, not {problem.hash[:12]} of "
                            f"{problem.name!r}); pass build_chain(problem), or no chain")
    return chain


def initial_value(chain: MarkovChain) -> np.ndarray:
    """The HJB's start: boundary values on absorbing states, 0 elsewhere."""
    return chain.boundary_values(hjb=True)


def sweep_orders(chain: MarkovChain) -> tuple[np.ndarray, np.ndarray]:
    """Forward and backward Gauss-Seidel orders over the HJB's free states."""
    free = np.flatnonzero(chain.free_mask(hjb=True)).astype(np.int64)
    return free, free[::-1].copy()


def greedy_residual(chain: MarkovChain, V: np.ndarray):
    """Greedy policy w.r.t. V, the Bellman residual rate (T V - V) / dt, and the free mask."""
    policy = np.zeros(chain.n_states, dtype=np.int64)
    rate = np.empty(chain.n_states)
    free = chain.free_mask(hjb=True)
    kernels.bellman_residual(V, chain.prob, chain.neighbours, chain.dt, chain.cost_dt,
                             chain.discount, free, policy, rate)
    return policy, rate, free


def final_policy(chain, value: np.ndarray, tie: float) -> np.ndarray:
    """Greedy policy w.r.t. ``value`` on every non-target state, with controls whose values lie within
    ``tie`` of the best counted as tied and the lowest index chosen (see kernels.greedy_policy).

    The tie width comes from the *requested* tolerance, not the achieved bound, so that two solvers
    asked for the same tolerance apply the same rule. Avoid states get the action they would take if
    they were interior, as the Kolmogorov equation needs."""
    policy = np.zeros(chain.n_states, dtype=np.int64)
    states = np.flatnonzero(chain.status != TARGET).astype(np.int64)
    kernels.greedy_policy(np.asarray(value, float), chain.prob, chain.neighbours, chain.dt,
                          chain.cost_dt, chain.discount, states, max(tie, 1e-12), policy)
    return policy


def finish(method: str, value, policy, iterations: int, residual: float, seconds: float,
           converged: bool, message: str, options: SolveOptions, bound=None, info=None,
           status: str | None = None, chain=None) -> SolveResult:
    """Assemble the result and apply ``options.on_failure`` when it did not converge.

    With a ``chain``, the returned policy is :func:`final_policy` of ``value``.
    """
    if chain is not None and value is not None and np.size(value) == chain.n_states:
        policy = final_policy(chain, value, TIE_FACTOR * options.tol)
    result = SolveResult(
        method=method, value=value, policy=policy, iterations=int(iterations),
        residual=float(residual), seconds=float(seconds),
        status=CONVERGED if converged else (status or "max_iterations"), message=message,
        error_bound=None if bound is None else float(bound), info=info or {},
    )
    if not converged:
        if options.on_failure == "raise":
            raise ConvergenceError(f"{method}: {message}", result)
        if options.on_failure == "warn":
            warn_caller(f"{method}: {message}", ConvergenceWarning)
    return result
