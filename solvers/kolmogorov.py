"""``kolmogorov``: expected time to the target under a fixed policy, eq. (25).

Solves ``(I - P_pi) U = dt_pi`` with only the target absorbing. Avoid states are ordinary states;
their action is the one-step greedy action w.r.t. V computed as if they were interior, which the HJB
solvers' policies already hold (solvers.common.final_policy). The stopping
rule is the scaled residual ``rho = max |((I - P) U - dt) / dt|``, which bounds the relative error:
``max |U - U*| <= rho * max U*`` (the residual integrates along the chain for at most U* time).
"""

from __future__ import annotations

import time

import numpy as np

from occtoolbox.chain import TARGET
from occtoolbox.errors import ArgumentError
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
