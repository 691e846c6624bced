"""Options, stopping rules and result assembly shared by the MCA backends."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from occtoolbox.chain import TARGET
from occtoolbox.checks import boolean, choice, integer, real
from occtoolbox.errors import ArgumentError, ConvergenceError, ConvergenceWarning
from occtoolbox.result import CONVERGED, SolveResult

from . import kernels

ON_FAILURE = ("warn", "raise", "ignore")
#: Controls whose values differ by less than this times the requested tolerance count as tied.
TIE_FACTOR = 4.0


@dataclass(frozen=True)
class SolveOptions:
    """Stopping rules and reporting for one solve.

    Parameters
    ----------
    tol : float
        HJB: bound on max |V - V*| (cost units). Kolmogorov: bound on max |U - U*| / max U*.
    max_iterations : int
        Sweeps (VI), policy updates (PI) or Krylov iterations (Kolmogorov).
    on_failure : {'warn', 'raise', 'ignore'}
        What a solve that did not converge does besides setting ``status``.
    progress : bool
        Show a progress line on stderr.
    check_every : int
        Value iteration computes the error bound every this many sweeps.
    rel_tol : float
        HJB solvers also stop once the bound is at most ``rel_tol * max |V|``. The default 0 makes
        ``tol`` the only criterion; the coarse-to-fine start uses a relative one, because its
        coarse grids need only give a good first policy, not an accurate value.
    """

    tol: float = 1e-4
    max_iterations: int = 100_000
    on_failure: str = "warn"
    progress: bool = False
    check_every: int = 25
    rel_tol: float = 0.0

    def __post_init__(self) -> None:
        real("tol", self.tol, positive=True)
        integer("max_iterations", self.max_iterations, minimum=1)
        choice("on_failure", self.on_failure, ON_FAILURE)
        boolean("progress", self.progress)
        integer("check_every", self.check_every, minimum=1)
        if not 0 <= real("rel_tol", self.rel_tol) < 1:
            raise ArgumentError(f"rel_tol must be a number in [0, 1), got {self.rel_tol!r}")

    def limit(self, value: np.ndarray, free: np.ndarray) -> float:
        """The error bound at which an HJB solve stops: ``max(tol, rel_tol * max |V|)``."""
        if self.rel_tol == 0 or not free.any():
            return self.tol
        return max(self.tol, self.rel_tol * float(np.max(np.abs(value[free]))))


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
            warnings.warn(f"{method}: {message}", ConvergenceWarning, stacklevel=3)
    return result
