"""``mca-lp``: the discrete MCA Bellman equation as a linear program, solved with cvxpy.

maximise sum(V) subject to ``(1 + beta dt_u) V <= c dt_u + P_u V`` for every free state and control.
Its solution is the fixed point of the Bellman operator (the largest V below all of them), an
independent check on value and policy iteration for small grids. cvxpy is imported only here.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from occtoolbox.core._io import stdout_to_stderr
from occtoolbox.errors import ArgumentError
from occtoolbox.solving.options import SolveOptions
from occtoolbox.solving.registry import HJBSolver, register

from .common import chain_for, error_bound, finish, greedy_residual

#: Constraint rows (free states x controls) above which the LP is refused.
MAX_ROWS = 60_000
PREFERRED = ("HIGHS", "CLARABEL", "SCS")


@register
class LinearProgram(HJBSolver):
    """The MCA Bellman equation as one LP (small grids only): an independent check on VI and PI."""

    name = "mca-lp"
    kind = "hjb"
    requires = ("cvxpy",)
    install_hint = "install it with pip install 'occtoolbox[lp]'"

    def can_solve(self, problem) -> tuple[bool, str]:
        free = ~(problem.target_mask | problem.avoid_mask)  # the chain's INTERIOR states
        # a row per state and action: a control, with its step length where the scheme offers several
        rows = int(free.sum()) * problem.controls.size * problem.scheme.step_lengths
        if rows > MAX_ROWS:
            return False, (f"the LP would have {rows:,} constraints (limit {MAX_ROWS:,}); an LP this "
                           "size can take hours. Use method='mca-pi' or 'mca-vi'")
        return True, ""

    def solve(self, problem, chain=None, *, options: SolveOptions | None = None, value0=None):
        """The LP's optimum (``value0`` is not used: the LP needs no start)."""
        import cvxpy as cp

        ok, why = self.can_solve(problem)
        if not ok:
            raise ArgumentError(why)
        options = options or SolveOptions()
        chain = chain_for(problem, chain)
        start = time.perf_counter()
        free = chain.free_mask(hjb=True)
        boundary = chain.boundary_values(hjb=True)
        idx = np.flatnonzero(free)
        col = np.full(chain.n_states, -1)
        col[idx] = np.arange(idx.size)
        rows, cols, data, rhs = [], [], [], []
        r = 0
        for k in range(chain.n_controls):
            moving = np.isfinite(chain.dt[idx, k])
            s = idx[moving]
            nr = s.size
            row_ids = r + np.arange(nr)
            disc = 1.0 + chain.discount * chain.dt[s, k]
            rows.append(row_ids)
            cols.append(col[s])
            data.append(disc)
            b = chain.cost_dt[s, k].copy()
            neighbours = chain.control_neighbours(k)
            for j in range(chain.prob.shape[2]):
                t = neighbours[s, j]
                p = chain.prob[s, k, j]
                inside = free[t] & (p > 0)
                rows.append(row_ids[inside])
                cols.append(col[t[inside]])
                data.append(-p[inside])
                b += np.where(~free[t], p * boundary[t], 0.0)
            rhs.append(b)
            r += nr
        A = sp.csr_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(r, idx.size))
        V = cp.Variable(idx.size)
        lp = cp.Problem(cp.Maximize(cp.sum(V)), [A @ V <= np.concatenate(rhs)])
        installed = cp.installed_solvers()
        solver = next((s for s in PREFERRED if s in installed), None)
        if solver is None:
            raise ArgumentError(f"no LP solver among {PREFERRED} is installed for cvxpy")
        with stdout_to_stderr():  # HiGHS prints a banner on stdout, which --json keeps clean
            lp.solve(solver=solver)
        value = boundary.copy()
        converged = lp.status == cp.OPTIMAL and V.value is not None
        if V.value is not None:
            value[idx] = V.value
        policy, rate, _ = greedy_residual(chain, value)
        residual = float(np.abs(rate[free]).max()) if free.any() else 0.0
        bound = error_bound(rate, value, free, chain.min_running_cost, chain.discount)
        if options.callback is not None:  # one "iteration": the LP solve
            options.callback(1, residual, bound)
        message = (f"{solver} status {lp.status}; Bellman residual {residual:.3g}, error bound "
                   f"{bound:.3g}" + ("" if converged else "; the LP was not solved to optimality"))
        return finish(self.name, value, policy, 1, residual, time.perf_counter() - start, converged,
                      message, options, bound, chain=chain, info={"lp_solver": solver, "rows": r},
                      status=None if converged else "failed")
