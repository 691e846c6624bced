"""Numba kernels shared by the MCA solvers. They read the chain arrays of
:class:`occtoolbox.chain.MarkovChain` directly; no Python loop over states runs outside them.

Kernels are grouped so that a faster implementation (parallel, float32, GPU) can replace one
without touching the solvers that call it.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

INF = np.inf


@njit(cache=True, nogil=True, inline="always")
def _bellman_min(V, prob, nbr, dt, cost_dt, beta, s, default_k):
    """min over controls of ``(c dt + sum p V[nbr]) / (1 + beta dt)`` at state ``s``.

    Returns the minimum, its control (``default_k`` if no control moves) and the shortest finite
    holding time over controls.
    """
    K = dt.shape[1]
    J = nbr.shape[1]
    best = INF
    best_k = default_k
    dt_min = INF
    for k in range(K):
        if not dt[s, k] < INF:
            continue
        if dt[s, k] < dt_min:
            dt_min = dt[s, k]
        acc = cost_dt[s, k]
        for j in range(J):
            acc += prob[s, k, j] * V[nbr[s, j]]
        if beta > 0.0:
            acc /= 1.0 + beta * dt[s, k]
        if acc < best:
            best = acc
            best_k = k
    return best, best_k, dt_min


@njit(cache=True, nogil=True)
def bellman_gs_sweep(V, policy, prob, nbr, dt, cost_dt, beta, order):
    """One Gauss-Seidel Bellman sweep over ``order`` (free states); returns max |change|."""
    change = 0.0
    for idx in range(order.shape[0]):
        s = order[idx]
        best, best_k, _ = _bellman_min(V, prob, nbr, dt, cost_dt, beta, s, policy[s])
        diff = abs(best - V[s])
        if diff > change:
            change = diff
        V[s] = best
        policy[s] = best_k
    return change


@njit(cache=True, parallel=True, nogil=True)
def bellman_residual(V, prob, nbr, dt, cost_dt, beta, free, policy_out, rate_out):
    """Jacobi Bellman operator: ``rate_out = (T V - V) / dt`` and the greedy ``policy_out``.

    ``rate_out`` is in cost per unit time (the generator residual). For the lower error bound the rate
    is also reported w.r.t. the shortest holding time over controls, see ``error_bound``.
    Returns nothing; non-free states get rate 0.
    """
    n = dt.shape[0]
    for s in prange(n):
        if not free[s]:
            rate_out[s] = 0.0
            continue
        best, best_k, dt_min = _bellman_min(V, prob, nbr, dt, cost_dt, beta, s, 0)
        policy_out[s] = best_k
        r = best - V[s]
        # An increase is measured against the greedy action's holding time (upper bound), a decrease
        # against the shortest one over controls (lower bound): see solvers.common.error_bound.
        rate_out[s] = r / dt[s, best_k] if r > 0 else r / dt_min


@njit(cache=True, parallel=True, nogil=True)
def policy_system(policy, prob, nbr, dt, cost_dt, beta, free, boundary, weights, diag, rhs):
    """Scaled linear system of a fixed policy, ``diag*x - sum(weights*x[nbr]) = rhs`` on free states.

    Rows are divided by the holding time, so the residual is in cost per unit time: the generator
    form ``(beta - L) x = c``. Couplings to fixed (non-free) states move to ``rhs``; non-free rows are
    identity rows with ``rhs = 0`` (the solution there is zero and the fixed values are added back).
    """
    n = policy.shape[0]
    J = nbr.shape[1]
    for s in prange(n):
        if not free[s]:
            diag[s] = 1.0
            rhs[s] = 0.0
            for j in range(J):
                weights[s, j] = 0.0
            continue
        k = policy[s]
        h = dt[s, k]
        acc = cost_dt[s, k] / h
        for j in range(J):
            t = nbr[s, j]
            w = prob[s, k, j] / h
            if free[t]:
                weights[s, j] = w
            else:
                weights[s, j] = 0.0
                acc += w * boundary[t]
        diag[s] = 1.0 / h + beta
        rhs[s] = acc


@njit(cache=True, parallel=True, nogil=True)
def matvec(weights, nbr, diag, x, out):
    n, J = weights.shape
    for s in prange(n):
        acc = diag[s] * x[s]
        for j in range(J):
            acc -= weights[s, j] * x[nbr[s, j]]
        out[s] = acc


@njit(cache=True, nogil=True)
def gs_sweep(weights, nbr, diag, b, x, forward):
    """Gauss-Seidel sweep for ``diag*x - W x = b`` in flat order (forward) or reverse."""
    n, J = weights.shape
    for i in range(n):
        s = i if forward else n - 1 - i
        acc = b[s]
        for j in range(J):
            acc += weights[s, j] * x[nbr[s, j]]
        x[s] = acc / diag[s]


@njit(cache=True, nogil=True)
def coarse_entries(weights, nbr, diag, agg, coarse_nbr, entries):
    """Galerkin coarse operator ``Z^T A Z`` of block aggregates.

    A fine jump along direction j leaves its aggregate only to the aggregate neighbour in the same
    direction, so the coarse stencil has the fine stencil's shape: ``entries[a, 0]`` is the diagonal
    and ``entries[a, 1 + j]`` the coupling to ``coarse_nbr[a, j]``.
    """
    n, J = weights.shape
    entries[:] = 0.0
    for s in range(n):
        a = agg[s]
        if a < 0:
            continue
        entries[a, 0] += diag[s]
        for j in range(J):
            w = weights[s, j]
            if w == 0.0:
                continue
            b = agg[nbr[s, j]]
            if b == a:
                entries[a, 0] -= w
            elif b >= 0:
                entries[a, 1 + j] -= w


@njit(cache=True, nogil=True)
def restrict(agg, r, n_coarse, out):
    out[:] = 0.0
    for s in range(r.shape[0]):
        a = agg[s]
        if a >= 0:
            out[a] += r[s]


@njit(cache=True, parallel=True, nogil=True)
def prolong_add(agg, xc, x):
    for s in prange(x.shape[0]):
        a = agg[s]
        if a >= 0:
            x[s] += xc[a]


@njit(cache=True, parallel=True, nogil=True)
def greedy_policy(V, prob, nbr, dt, cost_dt, beta, states, delta, policy_out):
    """Greedy control at ``states``, with ties within ``delta`` going to the lowest index.

    Controls whose values differ by less than the solve's error bound are equally optimal as far as
    the solve can tell; a fixed tie rule makes the policy, and hence U, independent of which solver
    produced V. Used for the final policy of every HJB solver and for avoid states in Kolmogorov.
    """
    K = dt.shape[1]
    J = nbr.shape[1]
    for i in prange(states.shape[0]):
        s = states[i]
        best = _bellman_min(V, prob, nbr, dt, cost_dt, beta, s, 0)[0]
        for k in range(K):
            if not dt[s, k] < INF:
                continue
            acc = cost_dt[s, k]
            for j in range(J):
                acc += prob[s, k, j] * V[nbr[s, j]]
            if beta > 0.0:
                acc /= 1.0 + beta * dt[s, k]
            if acc <= best + delta:
                policy_out[s] = k
                break


@njit(cache=True, nogil=True)
def _reach_pass(reach, policy, prob, nbr, dt, free, any_action, forward):
    n = reach.shape[0]
    K = dt.shape[1]
    J = nbr.shape[1]
    changed = 0
    for i in range(n):
        s = i if forward else n - 1 - i
        if reach[s] or not free[s]:
            continue
        for k in range(K):
            if not any_action and k != policy[s]:
                continue
            if not dt[s, k] < INF:
                continue
            hit = False
            for j in range(J):
                if prob[s, k, j] > 0.0 and reach[nbr[s, j]]:
                    hit = True
                    break
            if hit:
                reach[s] = True
                if any_action:
                    policy[s] = k
                changed += 1
                break
    return changed


@njit(cache=True, nogil=True)
def reaching_states(policy, prob, nbr, dt, free, any_action):
    """States from which the absorbing (non-free) set is reachable.

    With ``any_action`` the search may use every control and rewrites ``policy`` at the states it
    adds, which turns an improper policy into a proper one wherever that is possible. Alternating
    in-place passes propagate reachability far in each pass.
    """
    reach = ~free
    forward = True
    while True:
        changed = _reach_pass(reach, policy, prob, nbr, dt, free, False, forward)
        if any_action:
            changed += _reach_pass(reach, policy, prob, nbr, dt, free, True, forward)
        if changed == 0:
            break
        forward = not forward
    return reach


