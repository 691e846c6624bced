"""The backends of the on-the-fly chain (``[scheme] storage = "on-the-fly"``), which stores nothing
per control.

- ``mca-vi-otf``, ``mca-mpi-otf`` and ``kolmogorov-otf`` sweep Gauss-Seidel, alternating forward and
  backward, with the transitions computed inside the kernels
  (:mod:`occtoolbox.chains.on_the_fly_kernels`): about 60 bytes a state. ``mca-vi-otf`` is
  ``mca-vi`` on that chain, sweep for sweep, with the same stopping rule; ``mca-mpi-otf`` adds
  sweeps of the policy alone. ``kolmogorov-otf`` iterates ``U = dt + P U`` of the fixed policy until
  the relative residual ``max |(dt + P U - U) / dt|`` is below ``tol``, the rule of ``kolmogorov``,
  and reports the same bound ``rho max U / (1 - rho)``.
- ``mca-pi-otf`` and ``kolmogorov-otf-gmres`` hold the rows of one policy at a time
  (:class:`PolicyRows`, ``2 ndim + 2`` numbers a state) and solve its linear system with the stored
  solvers' multigrid GMRES: a few hundred bytes a state, for far fewer passes over the dynamics.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from occtoolbox.chains.chain import MarkovChain
from occtoolbox.chains.on_the_fly import OnTheFlyChain, can_build
from occtoolbox.chains.states import INTERIOR, TARGET
from occtoolbox.core.checks import MEMORY_FRACTION, available_memory, format_count, require_memory
from occtoolbox.core.progress import NO_PROGRESS, Progress
from occtoolbox.core.threads import adaptive_threads
from occtoolbox.definition.problem import ON_THE_FLY_BYTES, solve_bytes
from occtoolbox.solving.options import SolveOptions
from occtoolbox.solving.registry import HJBSolver, PolicySolver, register

from . import linear
from .common import (
    TIE_FACTOR,
    StallWatch,
    checked_chain,
    checked_policy,
    error_bound,
    finish,
    linear_tolerance,
    policy_outcome,
    value_iteration,
)
from .mca_pi import CASCADE_REL_TOL, cascade_start, coarser_problem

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
        policy = checked_policy(policy, chain.n_states, chain.n_controls)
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


def row_bytes(ndim: int) -> int:
    """Peak bytes a state of a solve by :class:`PolicyRows`: the rows (``2 ndim + 2`` float64 and
    ``2 ndim`` int32), the Krylov basis (``RESTART + 1`` vectors), the multigrid's and GMRES's
    work arrays and the solver's own (about 14 vectors), and the on-the-fly chain's
    :data:`~occtoolbox.definition.problem.ON_THE_FLY_BYTES`."""
    return (2 * ndim + 2) * 8 + 2 * ndim * 4 + (RESTART + 1) * 8 + 14 * 8 + ON_THE_FLY_BYTES


class PolicyRows:
    """The chain of one policy at a time, computed from the on-the-fly chain into buffers that every
    policy reuses: probabilities ``(n, 1, J)``, an int32 neighbour table, holding time and cost.

    With the multigrid levels of the first policy (they depend on the free states and the stencil,
    not on the policy), each :meth:`system` is a :class:`solvers.linear.PolicySystem` that takes the
    probabilities in place. About ``(2 ndim + 2) 8 + 2 ndim 4`` bytes a state: on the 5-D intercept
    136 against the stored chain's 872.
    """

    def __init__(self, chain: OnTheFlyChain):
        n, J = chain.n_states, 2 * len(chain.shape)
        require_memory(f"policy iteration on the fly ({format_count(n)} states: each policy's "
                       "rows, its multigrid and the Krylov basis)", n * row_bytes(len(chain.shape)),
                       "use method='mca-mpi-otf' and bk='kolmogorov-otf', which need "
                       f"{ON_THE_FLY_BYTES} bytes a state, or fewer grid points")
        self.source = chain
        self.prob = np.empty((n, 1, J))
        self.neighbours = np.empty((n, J), dtype=np.int32)
        self.dt = np.empty((n, 1))
        self.cost_dt = np.empty((n, 1))
        self.hierarchy: linear.Hierarchy | None = None
        self._filled = False

    def chain(self, policy: np.ndarray) -> MarkovChain:
        """The one-control chain of ``policy`` (its arrays are this object's buffers)."""
        src = self.source
        src.kernels.policy_rows(policy, src.geometry, not self._filled, self.prob, self.neighbours,
                                self.dt, self.cost_dt)
        self._filled = True
        return MarkovChain(self.prob, self.neighbours, self.dt, self.cost_dt, src.status,
                           src.penalty, src.discount, src.min_running_cost, src.shape, src.periodic,
                           src.problem_hash)

    def system(self, policy: np.ndarray, free: np.ndarray, boundary: np.ndarray, hjb: bool):
        """The scaled linear system of ``policy`` (the HJB's, or with ``hjb=False`` the Kolmogorov
        equation's: cost ``dt`` and no discount), with multigrid levels built once."""
        chain = self.chain(policy)
        if self.hierarchy is None:
            self.hierarchy = linear.hierarchy_for(chain, free)
        zero = np.zeros(chain.n_states, dtype=np.int64)
        return linear.PolicySystem(chain, zero, free, boundary,
                                   chain.cost_dt if hjb else chain.dt,
                                   chain.discount if hjb else 0.0, self.hierarchy,
                                   overwrite_chain=True, lean=True)


#: Krylov vectors per GMRES cycle of the on-the-fly policy solves: the basis is ``RESTART + 1``
#: vectors, the largest array of these solvers, so fewer than the stored solvers' 30.
RESTART = 10
#: Bellman sweeps when a policy's evaluation fails, before the next policy is tried.
FALLBACK_SWEEPS = 4
MAX_FALLBACKS = 20


def _cascade(problem, options: SolveOptions) -> np.ndarray | None:
    """``mca-pi``'s coarse-to-fine start, its levels stored; None where the grid cannot be halved
    or its first coarse level's stored solve would not fit in memory (the 5-D intercept's, 33 x 36
    x 36 x 3 x 5, needs about 1.1 GB by :func:`~occtoolbox.definition.problem.solve_bytes`)."""
    stored = problem.with_(scheme=replace(problem.scheme, storage="stored"))
    coarse = coarser_problem(stored)
    if coarse is None:
        return None
    needed = solve_bytes(coarse.grid.size, coarse.grid.ndim, coarse.controls.size)
    if needed > MEMORY_FRACTION * available_memory():
        return None
    return cascade_start(stored, options)


@register
class OnTheFlyPolicyIteration(HJBSolver):
    """Policy iteration on the on-the-fly chain: each policy is improved greedily from the computed
    transitions and evaluated by multigrid GMRES on its own rows (:class:`PolicyRows`), which are a
    K-th of the stored chain. It starts from ``mca-pi``'s coarse-to-fine cascade, whose coarse
    levels are stored (each a ``2^ndim``-th of the grid; where there is none, or it does not fit,
    from a rough ``mca-mpi-otf`` solve), and stops on value iteration's error bound, as ``mca-pi``
    does. Memory is the policy's rows, the multigrid and the Krylov basis: about 400 bytes a state
    in 5-D, against 60 for ``mca-mpi-otf``, for far fewer sweeps."""

    name = "mca-pi-otf"
    kind = "hjb"
    storages = STORAGE

    def can_solve(self, problem) -> tuple[bool, str]:
        return can_build(problem)

    def solve(self, problem, chain=None, *, options: SolveOptions | None = None, value0=None):
        chain = _chain(problem, chain)
        options = options or SolveOptions()
        start = time.perf_counter()  # the cascade is part of the solve's time
        if value0 is None:
            value0 = _cascade(problem, options)
        if value0 is None:  # no coarse level: a rough start by modified PI, as the cascade's own
            rough = SolveOptions(tol=max(options.tol, 1e-2), max_iterations=200_000,
                                 on_failure="ignore", check_every=50, rel_tol=CASCADE_REL_TOL)
            value0 = OnTheFlyModifiedPolicyIteration().solve(problem, chain, options=rough).value
        with adaptive_threads() as adapt_threads:
            return self._solve(chain, options, value0, adapt_threads, start)

    def _solve(self, chain, options, value0, adapt_threads, start):
        free = chain.free_mask(hjb=True)
        boundary = chain.boundary_values(hjb=True)
        V = boundary.copy() if value0 is None else np.where(free, value0, boundary)
        rows = PolicyRows(chain)
        progress = Progress(f"hjb {self.name}", options.progress, callback=options.callback)
        policy, rate, _ = greedy_residual(chain, V)
        bound = error_bound(rate, V, free, chain.min_running_cost, chain.discount)
        rho = float(np.abs(rate[free]).max()) if free.any() else 0.0
        updates = krylov = fallbacks = 0
        watch = StallWatch(bound)
        message = ""
        while bound > options.limit(V, free) and updates < options.max_iterations:
            adapt_threads()
            if watch.stalled(bound, updates):
                message = watch.message(bound, "use method='mca-mpi-otf'")
                break
            system = rows.system(policy, free, boundary, hjb=True)
            V_new, info = system.solve(V, linear_tolerance(V, free, rho, bound, chain, options),
                                       maxiter=2000, progress=NO_PROGRESS, restart=RESTART)
            del system
            krylov += info.iterations
            updates += 1
            if info.converged and np.all(np.isfinite(V_new)):
                V = V_new
            else:  # a nearly improper policy: improve V by Bellman sweeps instead, then retry
                fallbacks += 1
                if fallbacks > MAX_FALLBACKS:
                    message = f"policy evaluation failed {fallbacks} times: {info.message}."
                    break
                for i in range(FALLBACK_SWEEPS):
                    chain.kernels.bellman_gs_sweep(V, policy, chain.status, chain.discount,
                                                   i % 2 == 0, chain.geometry)
            del V_new
            policy, rate, _ = greedy_residual(chain, V)
            rho = float(np.abs(rate[free]).max()) if free.any() else 0.0
            bound = error_bound(rate, V, free, chain.min_running_cost, chain.discount)
            progress.update(updates, rho, f"bound {bound:.2e} krylov {krylov}", bound=bound)
        progress.close(updates, rho, f"bound {bound:.2e} krylov {krylov}")
        del rows, rate, policy
        limit = options.limit(V, free)
        converged = bound <= limit
        done = f"{updates} policy updates ({krylov} Krylov iterations)"
        message = (f"error bound {bound:.3g} <= tol {limit:g} after {done}" if converged else
                   f"error bound {bound:.3g} > tol {limit:g} after {done}. {message} Raise "
                   "max_iterations, or check that every state can reach the target").strip()
        policy = final_policy(chain, V, TIE_FACTOR * options.tol)
        return finish(self.name, V, policy, updates, rho, time.perf_counter() - start, converged,
                      message, options, bound,
                      info={"krylov_iterations": krylov, "fallbacks": fallbacks})


@register
class OnTheFlyKolmogorovGMRES(PolicySolver):
    """Expected time to the target of a fixed policy on the on-the-fly chain, by ``kolmogorov``'s
    multigrid GMRES on the policy's own rows (:class:`PolicyRows`): ``kolmogorov-otf``'s answer in
    a few dozen Krylov iterations instead of thousands of sweeps, for :func:`row_bytes` a state
    (400 in 5-D)."""

    name = "kolmogorov-otf-gmres"
    kind = "policy"
    storages = STORAGE

    def can_solve(self, problem) -> tuple[bool, str]:
        return OnTheFlyKolmogorov().can_solve(problem)

    def solve(self, problem, policy, chain=None, *, options: SolveOptions | None = None,
              value0=None):
        """U for ``policy``; ``value0`` is a start (V is a good one for minimum time)."""
        options = options or SolveOptions(tol=1e-6)
        chain = _chain(problem, chain)
        policy = checked_policy(policy, chain.n_states, chain.n_controls)
        start = time.perf_counter()
        free = chain.status != TARGET
        guess = None
        if value0 is not None:  # V holds the penalty on the avoid set, where U is a time
            guess = np.where((chain.status == INTERIOR) & np.isfinite(value0), value0, 0.0)
        with adaptive_threads():
            system = PolicyRows(chain).system(policy, free, np.zeros(chain.n_states), hjb=False)
            progress = Progress(f"bk {self.name}", options.progress, callback=options.callback)
            U, info = system.solve(guess, options.tol, options.max_iterations, progress,
                                   restart=RESTART)
        del system
        progress.close(info.iterations, info.residual)
        converged, bound, message = policy_outcome(U, info, free, options.tol)
        return finish(self.name, U, policy, info.iterations, info.residual,
                      time.perf_counter() - start, converged, message, options, bound)
