"""``mca-vi-otf``, ``mca-mpi-otf`` and ``kolmogorov-otf``: value iteration, modified policy
iteration and the Kolmogorov equation on the on-the-fly chain (``[scheme] storage =
"on-the-fly"``), which stores nothing per control.

Both sweep Gauss-Seidel, alternating forward and backward, with the transitions computed inside the
kernels (:mod:`occtoolbox.chains.on_the_fly_kernels`). ``mca-vi-otf`` is ``mca-vi`` on that chain,
sweep for sweep, with the same stopping rule. ``kolmogorov-otf`` iterates ``U = dt + P U`` of the
fixed policy until the relative residual ``max |(dt + P U - U) / dt|`` is below ``tol``, the rule of
``kolmogorov``, and reports the same bound ``rho max U / (1 - rho)``. Policy iteration and GMRES
would need the policy's matrix, ``2 ndim`` weights a state: more than this storage is for.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from occtoolbox.chains.on_the_fly import OnTheFlyChain, can_build
from occtoolbox.chains.states import INTERIOR, TARGET
from occtoolbox.core.progress import Progress
from occtoolbox.core.threads import adaptive_threads
from occtoolbox.errors import ArgumentError
from occtoolbox.solving.options import SolveOptions
from occtoolbox.solving.registry import HJBSolver, PolicySolver, register

from .common import checked_chain, finish, value_iteration

STORAGE = ("on-the-fly",)


def _chain(problem, chain) -> OnTheFlyChain:
    return checked_chain(problem, chain, OnTheFlyChain, "the problem's on-the-fly chain")


def greedy_residual(chain: OnTheFlyChain, V: np.ndarray):
    """Greedy policy w.r.t. V, the Bellman residual rate and the free mask (as
    :func:`solvers.common.greedy_residual` on the stored chain)."""
    policy = np.zeros(chain.n_states, dtype=np.int64)
    rate = np.empty(chain.n_states)
    chain.kernels.bellman_residual(V, chain.status, chain.discount, policy, rate, chain.geometry)
    return policy, rate, chain.free_mask(hjb=True)


def final_policy(chain: OnTheFlyChain, V: np.ndarray, tie: float) -> np.ndarray:
    """:func:`solvers.common.final_policy` on the on-the-fly chain: the same tie rule."""
    policy = np.zeros(chain.n_states, dtype=np.int64)
    chain.kernels.greedy_policy(np.asarray(V, float), chain.status, chain.discount,
                                max(tie, 1e-12), policy, chain.geometry)
    return policy


@register
class OnTheFlyValueIteration(HJBSolver):
    """Gauss-Seidel value iteration on the on-the-fly chain: ``mca-vi`` without stored arrays."""

    name = "mca-vi-otf"
    kind = "hjb"
    storages = STORAGE
    #: Sweeps of the policy alone after each Bellman sweep, per control (0: value iteration).
    evaluations_per_control = 0
    faster = "use method='mca-mpi-otf'"

    def can_solve(self, problem) -> tuple[bool, str]:
        return can_build(problem)

    def solve(self, problem, chain=None, *, options: SolveOptions | None = None, value0=None):
        chain = _chain(problem, chain)
        options = options or SolveOptions()
        per_control = self.evaluations_per_control
        # as many residual checks per unit of work as value iteration makes
        options = replace(options, check_every=max(1, options.check_every // (1 + per_control)))
        kernels = chain.kernels
        with adaptive_threads() as adapt_threads:
            def sweep(V, policy, forward):
                kernels.bellman_gs_sweep(V, policy, chain.status, chain.discount, forward,
                                         chain.geometry)

            def evaluate(V, policy, forward):
                kernels.evaluation_gs_sweep(V, policy, chain.status, chain.discount, forward,
                                            chain.geometry)

            return value_iteration(self.name, chain, sweep, lambda V: greedy_residual(chain, V),
                                   options, value0, adapt_threads,
                                   final=lambda V, tie: final_policy(chain, V, tie),
                                   evaluate=evaluate, evaluations=per_control * chain.n_controls,
                                   faster=self.faster)


@register
class OnTheFlyModifiedPolicyIteration(OnTheFlyValueIteration):
    """Modified policy iteration on the on-the-fly chain: each Gauss-Seidel Bellman sweep (every
    control, the policy improved) is followed by ``3 K`` Gauss-Seidel sweeps of the policy it left
    (one control a state each, so about the cost of three more Bellman sweeps). The stopping rule
    is ``mca-vi``'s error bound of the Bellman residual, checked as often in work as ``mca-vi``
    checks it (every ``check_every / 4`` Bellman sweeps), so the answer is as certain; it gets there
    in less work because the dynamics of one control cost a K-th of all of them.

    On the 20 x 36 x 36 intercept (K = 3, tol 1e-6), 1, 3 and 10 sweeps per control took 11.7,
    9.1 and 9.7 s against value iteration's 21.9 s, to the same V within the bounds."""

    name = "mca-mpi-otf"
    evaluations_per_control = 3
    faster = "where the stored chain fits, storage = \"stored\" and method='mca-pi'"


@register
class OnTheFlyKolmogorov(PolicySolver):
    """Expected time to the target of a fixed policy on the on-the-fly chain, by Gauss-Seidel."""

    name = "kolmogorov-otf"
    kind = "policy"
    storages = STORAGE

    def can_solve(self, problem) -> tuple[bool, str]:
        if problem.settings.bk_margin:
            return False, ("bk_margin computes U on a larger grid's stored chain; remove bk_margin "
                           "from [solver]")
        return can_build(problem)

    def solve(self, problem, policy, chain=None, *, options: SolveOptions | None = None,
              value0=None):
        """U for ``policy``; ``value0`` is a start (V is a good one for minimum time)."""
        options = options or SolveOptions(tol=1e-6)
        chain = _chain(problem, chain)
        policy = np.asarray(policy)
        if policy.shape != (chain.n_states,) or not np.issubdtype(policy.dtype, np.integer):
            raise ArgumentError(f"policy must be integers of shape ({chain.n_states},), got "
                                f"{policy.dtype} of shape {policy.shape}")
        if policy.size and (policy.min() < 0 or policy.max() >= chain.n_controls):
            raise ArgumentError(f"policy entries must be in [0, {chain.n_controls})")
        policy = policy.astype(np.int64)
        with adaptive_threads() as adapt_threads:
            return self._solve(chain, policy, options, value0, adapt_threads)

    def _solve(self, chain, policy, options, value0, adapt_threads):
        start = time.perf_counter()
        target = chain.status == TARGET
        U = np.zeros(chain.n_states) if value0 is None else np.array(value0, dtype=float)
        # V holds the penalty on the avoid set, where U is a time like anywhere else
        U[(chain.status != INTERIOR) | ~np.isfinite(U)] = 0.0
        free = ~target
        progress = Progress(f"bk {self.name}", options.progress, callback=options.callback)
        rate = np.zeros(chain.n_states)
        sweeps, rho = 0, np.inf
        while sweeps < options.max_iterations:
            adapt_threads()
            for _ in range(min(options.check_every, options.max_iterations - sweeps)):
                chain.kernels.policy_gs_sweep(U, policy, chain.status, sweeps % 2 == 0,
                                              chain.geometry)
                sweeps += 1
            chain.kernels.policy_residual(U, policy, chain.status, rate, chain.geometry)
            rho = float(np.abs(rate[free]).max()) if free.any() else 0.0
            progress.update(sweeps, rho)
            if not np.isfinite(rho) or rho <= options.tol:
                break
        del rate
        progress.close(sweeps, rho)
        finite = bool(np.all(np.isfinite(U)))
        converged = bool(rho <= options.tol and finite and (U[free] >= 0).all())
        bound = rho * float(np.max(U)) / max(1.0 - rho, 1e-300) if finite else None
        message = (f"relative residual {rho:.3g} <= tol {options.tol:g} after {sweeps} sweeps"
                   if converged else
                   f"relative residual {rho:.3g} > tol {options.tol:g} after {sweeps} sweeps; "
                   "check that the policy reaches the target from every state, or raise "
                   "max_iterations")
        return finish(self.name, U, policy, sweeps, rho, time.perf_counter() - start, converged,
                      message, options, bound)
