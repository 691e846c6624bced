"""``mca-vi``: Gauss-Seidel value iteration on the Markov chain (the reference solver)."""

from __future__ import annotations

from occtoolbox.core.threads import adaptive_threads
from occtoolbox.solving.options import SolveOptions
from occtoolbox.solving.registry import HJBSolver, register

from . import kernels
from .common import chain_for, greedy_residual, sweep_orders, value_iteration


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
        forward, backward = sweep_orders(chain)

        def sweep(V, policy, ascending):
            kernels.bellman_gs_sweep(V, policy, chain.prob, chain.neighbours, chain.dt,
                                     chain.cost_dt, chain.discount, forward if ascending else backward)

        return value_iteration(self.name, chain, sweep, lambda V: greedy_residual(chain, V),
                               options, value0, adapt_threads)
