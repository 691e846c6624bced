"""Stopping rules, sweeps, greedy policies and result assembly shared by the MCA backends.

Every helper that more than one backend uses lives here, so that no backend imports another.
"""

from __future__ import annotations

import math
import time

import numpy as np

from occtoolbox.chains.chain import TARGET, MarkovChain, build_chain
from occtoolbox.core.progress import Progress
from occtoolbox.errors import ArgumentError, ConvergenceError, ConvergenceWarning, warn_caller
from occtoolbox.solving.options import SolveOptions
from occtoolbox.solving.result import CONVERGED, SolveResult

from . import kernels

__all__ = ["STALL_UPDATES", "TIE_FACTOR", "SolveOptions", "StallWatch", "chain_for",
           "checked_chain", "checked_policy", "error_bound", "final_policy", "finish",
           "greedy_residual", "initial_value", "linear_tolerance", "policy_outcome",
           "sweep_orders", "value_iteration"]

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


#: Policy updates without a better error bound after which policy iteration gives up. Where some
#: policy never reaches the target (deterministic chains have them), its evaluation can accept an
#: exploding value and cycle with an infinite bound forever; value iteration has no such failure.
STALL_UPDATES = 25


class StallWatch:
    """Whether policy iteration has gone :data:`STALL_UPDATES` updates without a better bound."""

    def __init__(self, bound: float):
        self.best, self.at = bound, 0

    def stalled(self, bound: float, updates: int) -> bool:
        if bound < self.best:
            self.best, self.at = bound, updates
            return False
        return updates - self.at >= STALL_UPDATES

    @staticmethod
    def message(bound: float, instead: str) -> str:
        return (f"policy iteration stalled: no better error bound in {STALL_UPDATES} policy "
                f"updates (bound {bound:.3g}); {instead}.")


def linear_tolerance(V: np.ndarray, free: np.ndarray, rho: float, bound: float, chain,
                     options: SolveOptions) -> float:
    """The residual (cost per time) to which policy iteration evaluates its next policy: just
    accurate enough, a tenth of the current Bellman residual ``rho``, and near the end a residual
    whose error bound is a tenth of the tolerance."""
    vmax = max(float(np.abs(V[free]).max()), 1e-300) if free.any() else 1e-300
    c_min = chain.min_running_cost if chain.min_running_cost > 0 else chain.discount * vmax
    target_rho = 0.1 * options.limit(V, free) * max(c_min, 1e-300) / vmax
    return max(min(0.1 * rho, 0.1 * bound * c_min / vmax), target_rho)


def checked_policy(policy, n_states: int, n_controls: int) -> np.ndarray:
    """``policy`` as int64, refused unless it is one control index in ``[0, n_controls)`` per
    state."""
    policy = np.asarray(policy)
    if policy.shape != (n_states,) or not np.issubdtype(policy.dtype, np.integer):
        raise ArgumentError(f"policy must be integers of shape ({n_states},), got {policy.dtype} "
                            f"of shape {policy.shape}")
    if policy.size and (policy.min() < 0 or policy.max() >= n_controls):
        raise ArgumentError(f"policy entries must be in [0, {n_controls})")
    return policy.astype(np.int64)


def policy_outcome(U: np.ndarray, info, free: np.ndarray, tol: float) -> tuple:
    """``(converged, bound, message)`` of a Kolmogorov solve by a Krylov method: converged when
    the relative residual met ``tol`` and U is finite and nonnegative; the bound on
    ``max |U - U*|`` is ``rho max U / (1 - rho)``."""
    finite = bool(np.all(np.isfinite(U)))
    converged = info.converged and finite and bool((U[free] >= 0).all())
    bound = info.residual * float(np.max(U)) / max(1.0 - info.residual, 1e-300) if finite else None
    if converged:
        message = (f"relative residual {info.residual:.3g} <= tol {tol:g} after "
                   f"{info.iterations} GMRES iterations")
    else:
        message = (f"relative residual {info.residual:.3g} > tol {tol:g} after "
                   f"{info.iterations} iterations ({info.message}); check that the policy "
                   "reaches the target from every state, or raise max_iterations")
    return converged, bound, message


def chain_for(problem, chain: MarkovChain | None) -> MarkovChain:
    """The chain a backend works on: the one it was handed (checked to be ``problem``'s), or a new one.

    ``solve_segment`` builds the chain once and hands it to every backend; a backend called on its own
    builds it here. These backends read stored arrays: a problem whose ``[scheme] storage`` is
    ``"on-the-fly"`` is refused (the ``-otf`` backends take it).
    """
    if problem.scheme.on_the_fly:
        raise ArgumentError(f"the problem {problem.name!r} has [scheme] storage = \"on-the-fly\", "
                            "which this backend cannot read; use method 'mca-vi-otf' and bk "
                            "'kolmogorov-otf', or storage = \"stored\"")
    return checked_chain(problem, chain, MarkovChain, "a MarkovChain")


def checked_chain(problem, chain, kind: type, what: str):
    """``chain`` if it is a ``kind`` built for ``problem`` (``build_chain(problem)`` if ``None``);
    anything else is refused, saying what was expected (``what``)."""
    if chain is None:
        return build_chain(problem)
    if not isinstance(chain, kind):
        raise ArgumentError(f"chain must be {what} (occtoolbox.build_chain(problem)), got "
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

    With a ``chain``, the returned policy is :func:`final_policy` of ``value``. On a chain of
    several step lengths (``Scheme.courants``) the policy holds the controls, and
    ``info["actions"]`` the chain's actions (control and step length) they came from.
    """
    if chain is not None and value is not None and np.size(value) == chain.n_states:
        policy = final_policy(chain, value, TIE_FACTOR * options.tol)
    if chain is not None and chain.step_lengths > 1 and policy is not None:
        # the policy is the controls; the step lengths picked with them stay in info, for the
        # Kolmogorov solve on the same chain (solve_segment hands them on)
        info = {**(info or {}), "actions": policy}
        policy = chain.control_of(policy)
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


def value_iteration(name: str, chain, sweep, greedy, options: SolveOptions, value0, adapt_threads,
                    final=None, evaluate=None, evaluations: int = 0,
                    faster: str = "use method='mca-pi'") -> SolveResult:
    """Gauss-Seidel value iteration, alternating forward and backward sweeps, on any chain storage.

    ``sweep(V, policy, forward)`` runs one sweep in place; ``greedy(V)`` gives the greedy policy,
    the Bellman residual rate and the free mask. The stopping rule is :func:`error_bound` of that
    residual, every ``options.check_every`` sweeps. ``final(V, tie)`` gives the returned policy
    (default: :func:`final_policy` on the stored chain). With ``evaluate(V, policy, forward)``, each
    sweep is followed by ``evaluations`` sweeps of the policy it left (modified policy iteration);
    the stopping rule is the same. ``faster`` is what a message that it did not converge
    suggests besides more iterations.
    """
    start = time.perf_counter()
    V = initial_value(chain) if value0 is None else np.array(value0, dtype=float)
    policy = np.zeros(chain.n_states, dtype=np.int64)
    progress = Progress(f"hjb {name}", options.progress, callback=options.callback)
    bound = np.inf
    sweeps = 0
    rate = np.zeros(chain.n_states)
    free = chain.free_mask(hjb=True)
    while sweeps < options.max_iterations:
        adapt_threads()
        for _ in range(min(options.check_every, options.max_iterations - sweeps)):
            sweep(V, policy, sweeps % 2 == 0)
            for e in range(evaluations):
                evaluate(V, policy, (sweeps + e) % 2 == 1)
            sweeps += 1
        policy, rate, free = greedy(V)
        bound = error_bound(rate, V, free, chain.min_running_cost, chain.discount)
        progress.update(sweeps, float(np.abs(rate[free]).max()) if free.any() else 0.0,
                        f"bound {bound:.2e}", bound=bound)
        if not np.all(np.isfinite(V[free])):
            break
        if bound <= options.limit(V, free):
            break
    residual = float(np.abs(rate[free]).max()) if free.any() else 0.0
    del rate, policy  # the final policy is made anew: do not hold two
    progress.close(sweeps, residual, f"bound {bound:.2e}")
    limit = options.limit(V, free)
    converged = bound <= limit
    done = f"{sweeps} sweeps" + (f" (and {sweeps * evaluations} of the policy alone)"
                                 if evaluations else "")
    message = (f"error bound {bound:.3g} <= tol {limit:g} after {done}" if converged else
               f"error bound {bound:.3g} > tol {limit:g} after {done}; raise max_iterations, "
               f"loosen tol, or {faster}")
    if final is None:
        return finish(name, V, None, sweeps, residual, time.perf_counter() - start, converged,
                      message, options, bound, chain=chain)
    policy = final(V, TIE_FACTOR * options.tol)
    return finish(name, V, policy, sweeps, residual, time.perf_counter() - start, converged,
                  message, options, bound)
