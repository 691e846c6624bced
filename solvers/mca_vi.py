"""``mca-vi``: Gauss-Seidel value iteration on the Markov chain (the reference solver)."""

from __future__ import annotations

import time

import numpy as np

from occtoolbox.core.progress import Progress
from occtoolbox.core.threads import adaptive_threads
from occtoolbox.solving.options import SolveOptions
from occtoolbox.solving.registry import HJBSolver, register

from . import kernels
from .common import chain_for, error_bound, finish, greedy_residual, initial_value, sweep_orders


@register
class ValueIteration(HJBSolver):
    """Gauss-Seidel value iteration, alternating forward and backward sweeps.

    Stops when the error bound of :func:`solvers.common.error_bound`, computed from the Jacobi
    Bellman residual every ``check_every`` sweeps, is below ``tol``. The change between successive
    sweeps is *not* used: with a contraction modulus near 1 it understates the error by orders of
    magnitude.
    """

    name = "mca-vi"
    kind = "hjb"

    def solve(self, problem, chain=None, *, options: SolveOptions | None = None, value0=None):
        chain = chain_for(problem, chain)
        with adaptive_threads() as adapt_threads:
            return self._solve(chain, options or SolveOptions(), value0, adapt_threads)

    def _solve(self, chain, options, value0, adapt_threads):
        start = time.perf_counter()
        V = initial_value(chain) if value0 is None else np.array(value0, dtype=float)
        policy = np.zeros(chain.n_states, dtype=np.int64)
        forward, backward = sweep_orders(chain)
        progress = Progress(f"hjb {self.name}", options.progress, callback=options.callback)
        bound = np.inf
        sweeps = 0
        rate = np.zeros(chain.n_states)
        free = chain.free_mask(hjb=True)
        while sweeps < options.max_iterations:
            adapt_threads()
            for _ in range(min(options.check_every, options.max_iterations - sweeps)):
                order = forward if sweeps % 2 == 0 else backward
                kernels.bellman_gs_sweep(V, policy, chain.prob, chain.neighbours, chain.dt,
                                         chain.cost_dt, chain.discount, order)
                sweeps += 1
            policy, rate, free = greedy_residual(chain, V)
            bound = error_bound(rate, V, free, chain.min_running_cost, chain.discount)
            progress.update(sweeps, float(np.abs(rate[free]).max()) if free.any() else 0.0,
                            f"bound {bound:.2e}", bound=bound)
            if not np.all(np.isfinite(V[free])):
                break
            if bound <= options.limit(V, free):
                break
        residual = float(np.abs(rate[free]).max()) if free.any() else 0.0
        progress.close(sweeps, residual, f"bound {bound:.2e}")
        limit = options.limit(V, free)
        converged = bound <= limit
        message = (f"error bound {bound:.3g} <= tol {limit:g} after {sweeps} sweeps"
                   if converged else
                   f"error bound {bound:.3g} > tol {limit:g} after {sweeps} sweeps; raise "
                   "max_iterations, loosen tol, or use method='mca-pi'")
        return finish(self.name, V, policy, sweeps, residual, time.perf_counter() - start,
                      converged, message, options, bound, chain=chain)
