"""Kernels of the on-the-fly upwind chain: every sweep recomputes the transitions it reads.

This module is a template. :mod:`occtoolbox.chains.on_the_fly` writes its text, followed by a
problem's ``_fields`` (generated from the problem's expressions), into a module of the cache
folder, where it replaces the placeholder below; numba's cache then keeps the compiled
kernels for the next process. Nothing here is called from this module itself.

A transition is computed as :func:`occtoolbox.chains.kernels.upwind_step` and
:func:`occtoolbox.chains.kernels.neighbour_table` compute it, operation for operation, and each
Bellman or Kolmogorov update adds the jumps in the stored chain's order, so that the numbers equal
the stored chain's (tests/test_on_the_fly.py).

``geometry`` is ``(shape, periodic, steps, nodes, offsets, controls, factor, table)``: the grid's
shape, which axes wrap, the node spacing, every axis' nodes one after another (``offsets[d]`` is
where axis ``d`` starts), the control values ``(K, m)``, the coefficient of sigma^2 in the
generator, and the parts of the dynamics that depend on the control alone, one row per control.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

INF = np.inf
INTERIOR, TARGET, AVOID = 0, 1, 2
#: States per task of the parallel kernels, each with its own scratch arrays.
CHUNK = 4096


@njit(inline="always", error_model="numpy")
def _fields(x, geometry, k_lo, k_hi, b, s, c):  # pragma: no cover - replaced when generated
    """Drift ``b[k]``, diffusion ``s[k]`` and running cost ``c[k]`` at the state ``x`` for the
    controls ``k_lo <= k < k_hi``; the parts that do not depend on the control are computed once."""
    raise NotImplementedError("the template's placeholder: use the generated module")


@njit(cache=True, error_model="numpy")
def _control_table(controls, table):  # pragma: no cover - replaced when generated
    """The parts of the dynamics that depend on the control alone, one row per control."""
    raise NotImplementedError("the template's placeholder: use the generated module")


@njit(inline="always", error_model="numpy")
def _locate(s, geometry, x, nbr, at_lo, at_hi):
    """Coordinates of state ``s`` into ``x``, its ``+-`` neighbours per axis into ``nbr`` (itself at
    a bounded edge) and whether it sits on a bounded axis' lower or upper edge."""
    shape, periodic, nodes, offsets = geometry[0], geometry[1], geometry[3], geometry[4]
    rest = s
    stride = 1
    for d in range(shape.shape[0] - 1, -1, -1):
        m = shape[d]
        i = rest % m
        rest //= m
        x[d] = nodes[offsets[d] + i]
        if i + 1 < m:
            nbr[2 * d] = s + stride
        elif periodic[d]:
            nbr[2 * d] = s - (m - 1) * stride
        else:
            nbr[2 * d] = s
        if i > 0:
            nbr[2 * d + 1] = s - stride
        elif periodic[d]:
            nbr[2 * d + 1] = s + (m - 1) * stride
        else:
            nbr[2 * d + 1] = s
        at_hi[d] = (not periodic[d]) and i == m - 1
        at_lo[d] = (not periodic[d]) and i == 0
        stride *= m


@njit(inline="always", error_model="numpy")
def _jumps(k, geometry, at_lo, at_hi, b, sig, cost, prob):
    """Jump probabilities of control ``k`` at the located state, whose fields are in ``b``, ``sig``
    and ``cost``, into ``prob``; returns the holding time (``inf`` where nothing moves) and the
    running cost times it."""
    h, factor = geometry[2], geometry[6]
    ndim = h.shape[0]
    for d in range(ndim - 1, -1, -1):
        diff = factor * sig[k, d] ** 2 / h[d] ** 2
        up = diff + max(b[k, d], 0.0) / h[d]
        down = diff + max(-b[k, d], 0.0) / h[d]
        if at_hi[d]:
            up = 0.0
        if at_lo[d]:
            down = 0.0
        prob[2 * d] = up
        prob[2 * d + 1] = down
    total = 0.0
    for j in range(2 * ndim):
        total += prob[j]
    if not total > 0.0:
        for j in range(2 * ndim):
            prob[j] = 0.0
        return INF, INF
    for j in range(2 * ndim):
        prob[j] = prob[j] / total
    dt = 1.0 / total
    return dt, cost[k] * dt


@njit(inline="always", error_model="numpy")
def _control_value(V, k, beta, geometry, scratch):
    """``(dt, (c dt + sum p V[nbr]) / (1 + beta dt))`` of control ``k`` at the located state whose
    fields are in ``scratch``, the jumps added in the stored chain's order; ``dt = inf`` where the
    control does not move the state."""
    _, nbr, at_lo, at_hi, b, sig, cost, prob = scratch
    dt, acc = _jumps(k, geometry, at_lo, at_hi, b, sig, cost, prob)
    if not dt < INF:
        return dt, INF
    for j in range(nbr.shape[0]):
        acc += prob[j] * V[nbr[j]]
    if beta > 0.0:
        acc /= 1.0 + beta * dt
    return dt, acc


@njit(inline="always", error_model="numpy")
def _bellman(V, s, beta, default_k, geometry, scratch):
    """min over controls of ``(c dt + sum p V[nbr]) / (1 + beta dt)`` at ``s``, its control, the
    shortest finite holding time and the minimiser's: :func:`solvers.kernels._bellman_min` of the
    stored chain. Leaves every control's fields in ``scratch``."""
    x, nbr, at_lo, at_hi, b, sig, cost, _ = scratch
    controls = geometry[5]
    _locate(s, geometry, x, nbr, at_lo, at_hi)
    _fields(x, geometry, 0, controls.shape[0], b, sig, cost)
    best = INF
    best_k = default_k
    dt_min = INF
    best_dt = INF
    for k in range(controls.shape[0]):
        dt, acc = _control_value(V, k, beta, geometry, scratch)
        if not dt < INF:
            continue
        if dt < dt_min:
            dt_min = dt
        if acc < best:
            best = acc
            best_k = k
            best_dt = dt
    return best, best_k, dt_min, best_dt


@njit(inline="always")
def _scratch(geometry):
    """Work arrays of one thread: coordinates, neighbours, edge flags, fields, probabilities."""
    ndim, K = geometry[0].shape[0], geometry[5].shape[0]
    J = 2 * ndim
    return (np.empty(ndim), np.empty(J, dtype=np.int64), np.empty(ndim, dtype=np.bool_),
            np.empty(ndim, dtype=np.bool_), np.empty((K, ndim)), np.empty((K, ndim)),
            np.empty(K), np.empty(J))


@njit(cache=True, nogil=True, error_model="numpy")
def bellman_gs_sweep(V, policy, status, beta, forward, geometry):
    """One Gauss-Seidel Bellman sweep over the interior states, ascending or descending; returns the
    largest change (:func:`solvers.kernels.bellman_gs_sweep` in the same order)."""
    n = status.shape[0]
    scratch = _scratch(geometry)
    change = 0.0
    for q in range(n):
        s = q if forward else n - 1 - q
        if status[s] != INTERIOR:
            continue
        best, best_k, _, _ = _bellman(V, s, beta, policy[s], geometry, scratch)
        diff = abs(best - V[s])
        if diff > change:
            change = diff
        V[s] = best
        policy[s] = best_k
    return change


@njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def bellman_residual(V, status, beta, policy_out, rate_out, geometry):
    """Greedy policy and the Bellman residual rate ``(T V - V) / dt`` on interior states
    (:func:`solvers.kernels.bellman_residual`); 0 elsewhere."""
    n = status.shape[0]
    for c in prange((n + CHUNK - 1) // CHUNK):
        scratch = _scratch(geometry)
        for s in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            if status[s] != INTERIOR:
                rate_out[s] = 0.0
                continue
            best, best_k, dt_min, best_dt = _bellman(V, s, beta, 0, geometry, scratch)
            policy_out[s] = best_k
            r = best - V[s]
            rate_out[s] = r / best_dt if r > 0 else r / dt_min


@njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def greedy_policy(V, status, beta, delta, policy_out, geometry):
    """Greedy control at every non-target state, ties within ``delta`` to the lowest index
    (:func:`solvers.kernels.greedy_policy`)."""
    n = status.shape[0]
    for c in prange((n + CHUNK - 1) // CHUNK):
        scratch = _scratch(geometry)
        for s in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            if status[s] == TARGET:
                continue
            best = _bellman(V, s, beta, 0, geometry, scratch)[0]
            for k in range(geometry[5].shape[0]):
                dt, acc = _control_value(V, k, beta, geometry, scratch)
                if dt < INF and acc <= best + delta:
                    policy_out[s] = k
                    break


@njit(inline="always", error_model="numpy")
def _expected(U, s, k, geometry, scratch):
    """``(dt + sum p U[nbr], dt)`` of control ``k`` at ``s``: one row of the Kolmogorov equation."""
    x, nbr, at_lo, at_hi, b, sig, cost, prob = scratch
    _locate(s, geometry, x, nbr, at_lo, at_hi)
    _fields(x, geometry, k, k + 1, b, sig, cost)
    dt, _ = _jumps(k, geometry, at_lo, at_hi, b, sig, cost, prob)
    acc = dt
    if dt < INF:
        for j in range(nbr.shape[0]):
            acc += prob[j] * U[nbr[j]]
    return acc, dt


@njit(cache=True, nogil=True, error_model="numpy")
def policy_gs_sweep(U, policy, status, forward, geometry):
    """One Gauss-Seidel sweep of ``U = dt + P U`` of a fixed policy over the non-target states (the
    target is 0); returns the largest change relative to U."""
    n = status.shape[0]
    scratch = _scratch(geometry)
    change = 0.0
    for q in range(n):
        s = q if forward else n - 1 - q
        if status[s] == TARGET:
            continue
        new, _ = _expected(U, s, policy[s], geometry, scratch)
        diff = abs(new - U[s]) / max(abs(new), 1e-300)
        if diff > change:
            change = diff
        U[s] = new
    return change


@njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def policy_residual(U, policy, status, rate_out, geometry):
    """Residual of the Kolmogorov equation per unit holding time, ``(dt + P U - U) / dt``, at the
    non-target states; 0 on the target. Its largest magnitude is the stopping rule of
    :mod:`solvers.kolmogorov`."""
    n = status.shape[0]
    for c in prange((n + CHUNK - 1) // CHUNK):
        scratch = _scratch(geometry)
        for s in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            if status[s] == TARGET:
                rate_out[s] = 0.0
                continue
            new, dt = _expected(U, s, policy[s], geometry, scratch)
            rate_out[s] = (new - U[s]) / dt if dt < INF else INF


@njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def survey(status, geometry, found):
    """One pass over every state and control before any solve: ``found`` gets, per chunk, the first
    state with a non-finite drift, diffusion or cost (``[0]``, ``[1]`` its control, ``[2]`` its
    axis, ``[3]`` what: 0 drift, 1 diffusion, 2 cost) or a negative diffusion or cost (``[4]``,
    ``[5]`` 1 diffusion, 2 cost), the first non-target state no control moves (``[6]``); -1 where
    none. Returns per chunk the smallest running cost over moving controls (``inf`` if none) and
    whether some cost is positive."""
    n = status.shape[0]
    chunks = (n + CHUNK - 1) // CHUNK
    controls = geometry[5]
    K = controls.shape[0]
    lowest = np.full(chunks, INF)
    positive = np.zeros(chunks, dtype=np.bool_)
    for c in prange(chunks):
        x, nbr, at_lo, at_hi, b, sig, cost, prob = _scratch(geometry)
        for s in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            _locate(s, geometry, x, nbr, at_lo, at_hi)
            _fields(x, geometry, 0, K, b, sig, cost)
            moves = False
            for k in range(K):
                if found[c, 0] < 0:
                    for d in range(x.shape[0]):
                        if found[c, 0] < 0 and not math.isfinite(b[k, d]):
                            found[c, 0], found[c, 1], found[c, 2], found[c, 3] = s, k, d, 0
                        if found[c, 0] < 0 and not math.isfinite(sig[k, d]):
                            found[c, 0], found[c, 1], found[c, 2], found[c, 3] = s, k, d, 1
                    if found[c, 0] < 0 and not math.isfinite(cost[k]):
                        found[c, 0], found[c, 1], found[c, 2], found[c, 3] = s, k, 0, 2
                if found[c, 4] < 0:
                    for d in range(x.shape[0]):
                        if found[c, 4] < 0 and sig[k, d] < 0:
                            found[c, 4], found[c, 5] = s, 1
                    if found[c, 4] < 0 and cost[k] < 0:
                        found[c, 4], found[c, 5] = s, 2
                dt, _ = _jumps(k, geometry, at_lo, at_hi, b, sig, cost, prob)
                if dt < INF:
                    moves = True
                    if cost[k] < lowest[c]:
                        lowest[c] = cost[k]
                    if cost[k] > 0:
                        positive[c] = True
            if not moves and status[s] != TARGET and found[c, 6] < 0:
                found[c, 6] = s
    return lowest, positive


@njit(cache=True, nogil=True, error_model="numpy")
def transitions(states, geometry, prob_out, nbr_out, dt_out, cost_dt_out):
    """The rows of the stored chain at ``states``: probabilities ``(m, K, J)``, neighbours
    ``(m, J)``, holding times and costs ``(m, K)``, for tests and for looking at one state."""
    x, nbr, at_lo, at_hi, b, sig, cost, prob = _scratch(geometry)
    controls = geometry[5]
    for i in range(states.shape[0]):
        _locate(states[i], geometry, x, nbr, at_lo, at_hi)
        _fields(x, geometry, 0, controls.shape[0], b, sig, cost)
        nbr_out[i] = nbr
        for k in range(controls.shape[0]):
            dt_out[i, k], cost_dt_out[i, k] = _jumps(k, geometry, at_lo, at_hi, b, sig, cost, prob)
            prob_out[i, k] = prob


@njit(cache=True, nogil=True, error_model="numpy")
def evaluation_gs_sweep(V, policy, status, beta, forward, geometry):
    """One Gauss-Seidel sweep of ``V = (c dt + P V) / (1 + beta dt)`` under the fixed ``policy`` over
    the interior states: the evaluation step of modified policy iteration, one control a state."""
    n = status.shape[0]
    scratch = _scratch(geometry)
    x, nbr, at_lo, at_hi, b, sig, cost, _ = scratch
    for q in range(n):
        s = q if forward else n - 1 - q
        if status[s] != INTERIOR:
            continue
        k = policy[s]
        _locate(s, geometry, x, nbr, at_lo, at_hi)
        _fields(x, geometry, k, k + 1, b, sig, cost)
        dt, acc = _control_value(V, k, beta, geometry, scratch)
        if dt < INF:
            V[s] = acc


@njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def policy_rows(policy, geometry, neighbours, prob_out, nbr_out, dt_out, cost_dt_out):
    """The stored chain's rows of one feedback law: at every state ``s`` the probabilities
    ``(n, 1, J)``, holding time and cost ``(n, 1)`` of control ``policy[s]``, and with
    ``neighbours`` the neighbour table ``(n, J)``, which no policy changes. Policy iteration's
    linear solves need these: ``2 ndim + 2`` numbers a state, a K-th of the stored chain."""
    n = policy.shape[0]
    for c in prange((n + CHUNK - 1) // CHUNK):
        x, nbr, at_lo, at_hi, b, sig, cost, prob = _scratch(geometry)
        for s in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            k = policy[s]
            _locate(s, geometry, x, nbr, at_lo, at_hi)
            _fields(x, geometry, k, k + 1, b, sig, cost)
            dt_out[s, 0], cost_dt_out[s, 0] = _jumps(k, geometry, at_lo, at_hi, b, sig, cost, prob)
            for j in range(nbr.shape[0]):
                prob_out[s, 0, j] = prob[j]
                if neighbours:
                    nbr_out[s, j] = nbr[j]
