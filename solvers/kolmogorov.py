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

from occtoolbox.chain import TARGET, policy_chain
from occtoolbox.errors import ArgumentError
from occtoolbox.expressions import Expression
from occtoolbox.options import SolveOptions
from occtoolbox.progress import Progress
from occtoolbox.registry import PolicySolver, register

from .common import chain_for, finish
from .linear import PolicySystem, hierarchy_for


@register
class Kolmogorov(PolicySolver):
    """Expected time to the target under a fixed policy, by GMRES on the policy's linear system."""

    name = "kolmogorov"
    kind = "policy"

    def solve(self, problem, policy, chain=None, *, options: SolveOptions | None = None,
              value0=None):
        """U for ``policy`` (a control index per state, avoid states included: the HJB solvers
        return the greedy action there, computed as if the state were interior)."""
        options = options or SolveOptions(tol=1e-6)
        if policy is None:
            raise ArgumentError("kolmogorov needs the policy (an index into the control set per state)")
        chain = chain_for(problem, chain)
        policy = np.asarray(policy)
        if policy.shape != (chain.n_states,):
            raise ArgumentError(f"policy must have shape ({chain.n_states},), got {policy.shape}")
        if policy.min() < 0 or policy.max() >= chain.n_controls:
            raise ArgumentError(f"policy entries must be in [0, {chain.n_controls})")
        if not (chain.status == TARGET).any():
            raise ArgumentError("the problem has no target states, so the expected time to the "
                                "target is infinite; the Kolmogorov solve needs a target")
        start = time.perf_counter()
        full_policy = policy.astype(np.int64)
        free = chain.free_mask(hjb=False)
        boundary = np.zeros(chain.n_states)
        system = PolicySystem(chain, full_policy, free, boundary, chain.dt, 0.0,
                              hierarchy_for(chain, free))
        progress = Progress(f"bk {self.name}", options.progress, callback=options.callback)
        U, info = system.solve(value0, options.tol, options.max_iterations, progress)
        progress.close(info.iterations, info.residual)
        finite = bool(np.all(np.isfinite(U)))
        converged = info.converged and finite and (U[free] >= 0).all()
        bound = info.residual * float(np.max(U)) / max(1.0 - info.residual, 1e-300) if finite else None
        if converged:
            message = (f"relative residual {info.residual:.3g} <= tol {options.tol:g} after "
                       f"{info.iterations} GMRES iterations")
        else:
            message = (f"relative residual {info.residual:.3g} > tol {options.tol:g} after "
                       f"{info.iterations} iterations ({info.message}); check that the policy "
                       "reaches the target from every state, or raise max_iterations")
        return finish(self.name, U, full_policy, info.iterations, info.residual,
                      time.perf_counter() - start, converged, message, options, bound,
                      status=None if finite else "failed")


@register
class RichardsonKolmogorov(PolicySolver):
    """U of a fixed policy from the problem's grid and the grid with every step halved, extrapolated.

    The policy is the controller as it is flown with nearest lookup: every node of the refined grid
    takes the control of its nearest node of the problem's grid. For that fixed feedback law the
    chain's U converges at first order in h (the upwind and semi-Lagrangian schemes both are first
    order), so ``2 U_{h/2} - U_h`` removes the leading error. The policy does not change between the
    two grids; that is what makes the extrapolation sound here, where extrapolating the HJB over
    grids, whose policies change with h, is not (docs/validation.md).

    The refined grid holds one control per state (:func:`occtoolbox.chain.policy_chain`), so it
    costs about ``2^ndim / K`` times the problem's chain. ``info`` reports the largest relative
    correction ``max |U_{h/2} - U_h| / max U``, an estimate of the error of ``U_h`` itself.
    """

    name = "kolmogorov-richardson"
    kind = "policy"

    def can_solve(self, problem) -> tuple[bool, str]:
        sde = problem.sde
        if sde.drift_expressions is None or sde.diffusion_expressions is None:
            return False, ("needs dynamics written as expressions (a problem file): the refined grid "
                           "evaluates them with one control value per state")
        if not isinstance(problem.costs.running, (int, float, Expression)):
            return False, "needs a running cost that is a number or an expression"
        return True, ""

    def solve(self, problem, policy, chain=None, *, options: SolveOptions | None = None,
              value0=None):
        """U for ``policy`` (a control index per state of ``problem``'s grid), extrapolated."""
        ok, why = self.can_solve(problem)
        if not ok:
            raise ArgumentError(f"{self.name} {why}; use bk = 'kolmogorov'")
        options = options or SolveOptions(tol=1e-6)
        quiet = replace(options, on_failure="ignore")
        start = time.perf_counter()
        coarse = Kolmogorov().solve(problem, policy, chain, options=quiet, value0=value0)
        fine_problem = problem.with_(grid=problem.grid.refined())
        x_fine = fine_problem.coordinates
        flown = np.asarray(policy, dtype=np.int64)[problem.grid.nearest_index(x_fine)]
        fine_chain = policy_chain(fine_problem, problem.controls.values[flown].T)
        fine = Kolmogorov().solve(fine_problem, np.zeros(fine_problem.grid.size, dtype=np.int64),
                                  fine_chain, options=quiet,
                                  value0=problem.grid.interpolate(coarse.value, x_fine))
        U_coarse = coarse.value
        U_fine = fine.value[fine_problem.grid.nearest_index(problem.coordinates)]
        U = 2.0 * U_fine - U_coarse
        # near the target a state's two values can be far from the asymptotic range; never hand out
        # a negative time: keep the finer value there, and say how many
        kept = U < 0
        U = np.where(kept, U_fine, U)
        finite = bool(np.all(np.isfinite(U)))
        converged = coarse.success and fine.success and finite
        scale = max(float(np.max(U)), 1e-300) if finite else np.inf
        correction = float(np.max(np.abs(U_fine - U_coarse))) / scale if finite else np.inf
        # the linear solves' errors pass through the extrapolation as |2 e_fine - e_coarse|
        bound = (2.0 * fine.error_bound + coarse.error_bound
                 if coarse.error_bound is not None and fine.error_bound is not None else None)
        if converged:
            message = (f"U = 2 U(h/2) - U(h) on {problem.grid.size:,} and {fine_problem.grid.size:,} "
                       f"states; the largest correction is {correction:.3g} of max U")
        elif not coarse.success:
            message = f"the solve on the problem's grid failed: {coarse.message}"
        elif not fine.success:
            message = f"the solve on the refined grid failed: {fine.message}"
        else:
            message = "the extrapolated U is not finite; use bk = 'kolmogorov'"
        info = {"correction": correction, "refined_states": fine_problem.grid.size,
                "coarse_iterations": coarse.iterations, "refined_iterations": fine.iterations,
                "unextrapolated_states": int(kept.sum())}
        return finish(self.name, U, np.asarray(policy, dtype=np.int64),
                      coarse.iterations + fine.iterations, max(coarse.residual, fine.residual),
                      time.perf_counter() - start, converged, message, options, bound, info=info,
                      status=None if finite else "failed")
