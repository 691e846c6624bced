"""Numba kernels shared by the MCA solvers. They read the chain arrays of
:class:`occtoolbox.chains.chain.MarkovChain` directly; no Python loop over states runs outside them.

Kernels are grouped so that a faster implementation (parallel, float32, GPU) can replace one
without touching the solvers that call it.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange
from numba.extending import overload

INF = np.inf


def jump_target(nbr, s, k, j):
    """Where jump ``j`` of state ``s`` under control ``k`` goes: ``nbr[s, j]`` for a stencil shared by
    all controls (the upwind chain), ``nbr[s, k, j]`` for per-control neighbours (semi-Lagrangian).
    Resolved when a kernel is compiled, so the upwind kernels run as before."""
    return nbr[s, j] if nbr.ndim == 2 else nbr[s, k, j]


@overload(jump_target, inline="always")
def _jump_target(nbr, s, k, j):
    if nbr.ndim == 2:
        return lambda nbr, s, k, j: nbr[s, j]
    return lambda nbr, s, k, j: nbr[s, k, j]


@njit(cache=True, nogil=True, inline="always")
def _bellman_min(V, prob, nbr, dt, cost_dt, beta, s, default_k):
    """min over controls of ``(c dt + sum p V[nbr]) / (1 + beta dt)`` at state ``s``.

    Returns the minimum, its control (``default_k`` if no control moves) and the shortest finite
    holding time over controls.
    """
    K = dt.shape[1]
    J = prob.shape[2]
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
            acc += prob[s, k, j] * V[jump_target(nbr, s, k, j)]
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
    """Scaled linear system of a fixed policy, ``diag*x - sum(weights*x[nbr_pi]) = rhs`` on free
    states, where ``nbr_pi`` is :meth:`occtoolbox.chains.chain.MarkovChain.policy_neighbours`.

    Rows are divided by the holding time, so the residual is in cost per unit time: the generator
    form ``(beta - L) x = c``. Couplings to fixed (non-free) states move to ``rhs``; non-free rows are
    identity rows with ``rhs = 0`` (the solution there is zero and the fixed values are added back).
    """
    n = policy.shape[0]
    J = prob.shape[2]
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
            t = jump_target(nbr, s, k, j)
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


@njit(cache=True, nogil=True, inline="always")
def _gs_range(weights, nbr, inv_diag, b, x, lo, hi, forward):
    J = weights.shape[1]
    for i in range(hi - lo):
        s = lo + i if forward else hi - 1 - i
        acc = b[s]
        for j in range(J):
            acc += weights[s, j] * x[nbr[s, j]]
        x[s] = acc * inv_diag[s]


@njit(cache=True, nogil=True)
def gs_sweep(weights, nbr, inv_diag, b, x, forward):
    """Gauss-Seidel sweep for ``diag*x - W x = b`` in flat order (forward) or reverse."""
    _gs_range(weights, nbr, inv_diag, b, x, 0, b.shape[0], forward)


@njit(cache=True, parallel=True, nogil=True)
def gs_sweep_blocks(weights, nbr, inv_diag, b, x, starts, forward):
    """Gauss-Seidel over contiguous blocks ``starts[i]:starts[i+1]`` in two colours.

    The caller guarantees that a state's neighbours lie in its own block or a cyclically adjacent
    one, and that the number of blocks is even. Blocks of one colour then never read each other's
    values, so they run in parallel and the result does not depend on the thread count. Within a
    block the sweep is ordinary Gauss-Seidel; the backward sweep reverses the block order and the
    colour order, so a forward-backward pair is symmetric in the Gauss-Seidel sense.
    """
    pairs = (starts.shape[0] - 1) // 2
    for phase in range(2):
        colour = phase if forward else 1 - phase
        for k in prange(pairs):
            blk = 2 * k + colour
            _gs_range(weights, nbr, inv_diag, b, x, starts[blk], starts[blk + 1], forward)


@njit(cache=True, parallel=True, nogil=True)
def line_factor(weights, nbr, diag, line_start, stride, length, col, factors, sm_corner, sm_denom):
    """Factor the tridiagonal (cyclic where periodic) line blocks of ``diag*x - W x`` along one axis.

    Line ``L`` holds states ``line_start[L] + a*stride``, ``a < length``; ``col`` is the stencil
    column of the ``+1`` neighbour and ``col + 1`` that of the ``-1`` one. Couplings to the state
    itself (walls) join the diagonal. A periodic line's corner couplings are handled by
    Sherman-Morrison with ``gamma = -d_0``: ``factors[:, 3]`` solves the modified system for the
    rank-one vector and ``sm_denom`` is ``1 + v.q``. Per state ``factors`` holds, side by side so
    that a sweep reads them as one stream, the lower coefficient, the inverse pivot, the Thomas upper
    ratio and that vector.
    """
    J = weights.shape[1]
    for L in prange(line_start.shape[0]):
        base = line_start[L]
        d0 = 0.0
        corner_lo = 0.0
        corner_up = 0.0
        prev_c = 0.0
        for a in range(length):
            s = base + a * stride
            dd = diag[s]
            for j in range(J):
                if nbr[s, j] == s:
                    dd -= weights[s, j]
            lo = 0.0 if nbr[s, col + 1] == s else -weights[s, col + 1]
            up = 0.0 if nbr[s, col] == s else -weights[s, col]
            if a == 0:
                corner_lo = lo  # couples to the line's last state (periodic wrap)
                lo = 0.0
                d0 = dd
                dd = 2.0 * dd  # d_0 - gamma with gamma = -d_0
            if a == length - 1:
                corner_up = up  # couples to the line's first state
                up = 0.0
                dd -= corner_lo * corner_up / (-d0)
            m = dd - lo * prev_c
            factors[s, 0] = lo
            factors[s, 1] = 1.0 / m
            prev_c = up / m
            factors[s, 2] = prev_c
        # q solves the modified system for u = (gamma, 0, ..., 0, corner_up)
        gamma = -d0
        prev = 0.0
        for a in range(length):
            s = base + a * stride
            u = gamma if a == 0 else (corner_up if a == length - 1 else 0.0)
            prev = (u - factors[s, 0] * prev) * factors[s, 1]
            factors[s, 3] = prev
        for a in range(length - 2, -1, -1):
            s = base + a * stride
            factors[s, 3] -= factors[s, 2] * factors[s + stride, 3]
        last = base + (length - 1) * stride
        sm_corner[L] = corner_lo / gamma
        sm_denom[L] = 1.0 + factors[base, 3] + sm_corner[L] * factors[last, 3]


@njit(cache=True, parallel=True, nogil=True)
def line_pack(weights, nbr, col, off_weights, off_nbr):
    """The couplings off the line (every stencil column but ``col`` and ``col + 1``) as compact
    rows for :func:`line_gs_sweep`, a wall's coupling to the state itself as weight 0."""
    n, J = nbr.shape
    for s in prange(n):
        k = 0
        for j in range(J):
            if j == col or j == col + 1:
                continue
            t = nbr[s, j]
            off_nbr[s, k] = t
            off_weights[s, k] = 0.0 if t == s else weights[s, j]
            k += 1


@njit(cache=True, nogil=True, inline="always")
def _line_solve(weights, nbr, skip, factors, b, x, base, stride, length, corner, denom, y):
    J = weights.shape[1]
    prev = 0.0
    for a in range(length):
        s = base + a * stride
        acc = b[s]
        if skip < 0:  # compact rows: off the line only, walls as weight 0, so no test per entry
            for j in range(J):
                acc += weights[s, j] * x[nbr[s, j]]
        else:
            for j in range(J):
                if j == skip or j == skip + 1:
                    continue
                t = nbr[s, j]
                if t != s:
                    acc += weights[s, j] * x[t]
        prev = (acc - factors[s, 0] * prev) * factors[s, 1]
        y[a] = prev
    for a in range(length - 2, -1, -1):
        y[a] -= factors[base + a * stride, 2] * y[a + 1]
    f = (y[0] + corner * y[length - 1]) / denom
    for a in range(length):
        s = base + a * stride
        x[s] = y[a] - f * factors[s, 3]


@njit(cache=True, parallel=True, nogil=True)
def line_gs_sweep(weights, nbr, skip, factors, b, x, line_start, stride, length, sm_corner,
                  sm_denom, blocks, forward):
    """Line Gauss-Seidel: solve each line exactly with the others' latest values.

    ``weights`` and ``nbr`` are either the level's whole stencil, with ``skip`` the column of the
    line's ``+1`` neighbour (that column and the next are the line's own), or the compact
    off-line rows of :func:`line_pack`, with ``skip = -1``: those read about a third fewer bytes
    and test nothing per entry, which made a sweep of the paper grid about 1.45 times faster.
    ``blocks`` are line-index starts of an even number of blocks (see :func:`gs_sweep_blocks`); the
    two colours run in turn, the blocks of a colour in parallel.
    """
    n_blocks = blocks.shape[0] - 1
    pairs = max(n_blocks // 2, 1)
    colours = 2 if n_blocks >= 2 else 1
    for phase in range(colours):
        colour = phase if forward else colours - 1 - phase
        for k in prange(pairs):
            blk = 2 * k + colour if colours == 2 else 0
            lo = blocks[blk]
            hi = blocks[blk + 1]
            y = np.empty(length)
            for i in range(hi - lo):
                L = lo + i if forward else hi - 1 - i
                _line_solve(weights, nbr, skip, factors, b, x, line_start[L], stride, length,
                            sm_corner[L], sm_denom[L], y)


@njit(cache=True, parallel=True, nogil=True)
def blocks_are_adjacent(block_of, nbr, n_blocks, weights):
    """True if every neighbour of every cell lies in the cell's block or a cyclically adjacent one.

    Jumps of weight 0 are skipped where ``weights`` has the shape of ``nbr`` (the semi-Lagrangian
    chain points its target jump at one fixed, non-free state); pass an empty array to test all.
    Checked in a fixed number of chunks in parallel (a chunk stops at its first far neighbour)."""
    n, J = nbr.shape
    weighted = weights.shape[0] == n
    chunks = 64
    far = np.zeros(chunks, dtype=np.bool_)
    for c in prange(chunks):
        for s in range(c * n // chunks, (c + 1) * n // chunks):
            b = block_of[s]
            for j in range(J):
                if weighted and weights[s, j] == 0.0:
                    continue
                step = (block_of[nbr[s, j]] - b) % n_blocks
                if step != 0 and step != 1 and step != n_blocks - 1:
                    far[c] = True
                    break
            if far[c]:
                break
    return not far.any()


@njit(cache=True, nogil=True)
def column_rates(prob, dt, out):
    """``out[j] = sum over states and usable controls of prob[s, k, j] / dt[s, k]``."""
    n, K, J = prob.shape
    out[:] = 0.0
    for s in range(n):
        for k in range(K):
            if dt[s, k] < INF:
                inv = 1.0 / dt[s, k]
                for j in range(J):
                    out[j] += prob[s, k, j] * inv


#: Chunk length of the deterministic reductions: partial sums per chunk, then summed in order, so the
#: result does not depend on the thread count.
CHUNK = 16_384


@njit(cache=True, parallel=True, nogil=True)
def basis_dots(basis, k, w, out):
    """``out[:k] = basis[:k] @ w`` (the Gram-Schmidt coefficients), deterministic."""
    n = w.shape[0]
    chunks = (n + CHUNK - 1) // CHUNK
    part = np.zeros((chunks, k))
    for c in prange(chunks):
        lo = c * CHUNK
        hi = min(n, lo + CHUNK)
        for i in range(k):
            acc = 0.0
            for s in range(lo, hi):
                acc += basis[i, s] * w[s]
            part[c, i] = acc
    for i in range(k):
        acc = 0.0
        for c in range(chunks):
            acc += part[c, i]
        out[i] = acc


@njit(cache=True, nogil=True, inline="always")
def _square_sum(w, lo, hi):
    acc = 0.0
    for s in range(lo, hi):
        acc += w[s] * w[s]
    return acc


@njit(cache=True, nogil=True, inline="always")
def _ordered_sum(part):
    total = 0.0
    for c in range(part.shape[0]):
        total += part[c]
    return total


@njit(cache=True, parallel=True, nogil=True)
def basis_subtract(basis, k, h, w):
    """``w -= h[:k] @ basis[:k]``; returns the new ``|w|^2``, deterministic."""
    n = w.shape[0]
    chunks = (n + CHUNK - 1) // CHUNK
    part = np.zeros(chunks)
    for c in prange(chunks):
        lo = c * CHUNK
        hi = min(n, lo + CHUNK)
        for i in range(k):
            coefficient = h[i]
            for s in range(lo, hi):
                w[s] -= coefficient * basis[i, s]
        part[c] = _square_sum(w, lo, hi)
    return _ordered_sum(part)


@njit(cache=True, parallel=True, nogil=True)
def norm2(w):
    """``|w|^2``, deterministic."""
    n = w.shape[0]
    chunks = (n + CHUNK - 1) // CHUNK
    part = np.zeros(chunks)
    for c in prange(chunks):
        part[c] = _square_sum(w, c * CHUNK, min(n, (c + 1) * CHUNK))
    return _ordered_sum(part)


@njit(cache=True, parallel=True, nogil=True)
def basis_combine(basis, y, out):
    """``out = y @ basis[:len(y)]``."""
    k = y.shape[0]
    n = out.shape[0]
    for s in prange(n):
        acc = 0.0
        for i in range(k):
            acc += y[i] * basis[i, s]
        out[s] = acc


@njit(cache=True, parallel=True, nogil=True)
def scale_into(w, factor, out):
    for s in prange(w.shape[0]):
        out[s] = w[s] * factor


@njit(cache=True, parallel=True, nogil=True)
def residual(weights, nbr, diag, b, x, out):
    """``out = b - (diag*x - W x)``."""
    n, J = weights.shape
    for s in prange(n):
        acc = b[s] - diag[s] * x[s]
        for j in range(J):
            acc += weights[s, j] * x[nbr[s, j]]
        out[s] = acc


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
    J = prob.shape[2]
    for i in prange(states.shape[0]):
        s = states[i]
        best = _bellman_min(V, prob, nbr, dt, cost_dt, beta, s, 0)[0]
        for k in range(K):
            if not dt[s, k] < INF:
                continue
            acc = cost_dt[s, k]
            for j in range(J):
                acc += prob[s, k, j] * V[jump_target(nbr, s, k, j)]
            if beta > 0.0:
                acc /= 1.0 + beta * dt[s, k]
            if acc <= best + delta:
                policy_out[s] = k
                break


@njit(cache=True, nogil=True)
def _reach_pass(reach, policy, prob, nbr, dt, free, any_action, forward):
    n = reach.shape[0]
    K = dt.shape[1]
    J = prob.shape[2]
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
                if prob[s, k, j] > 0.0 and reach[jump_target(nbr, s, k, j)]:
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




@njit(cache=True, nogil=True, inline="always")
def _coarse_offset(a, b, d, cmulti, cshape, periodic):
    """Offset along axis ``d`` from coarse cell ``a`` to ``b``; the shorter way round a periodic
    axis."""
    delta = cmulti[d, b] - cmulti[d, a]
    if periodic[d]:
        n = cshape[d]
        if delta > n // 2:
            delta -= n
        elif delta < -((n - 1) // 2):
            delta += n
    return delta


@njit(cache=True, nogil=True)
def rows_by_aggregate(agg, starts, order):
    """The fine rows of each aggregate, ``order[starts[a]:starts[a + 1]]`` (a counting sort)."""
    fill = starts[:-1].copy()
    for s in range(agg.shape[0]):
        a = agg[s]
        if a >= 0:
            order[fill[a]] = s
            fill[a] += 1


@njit(cache=True, parallel=True, nogil=True)
def galerkin_radius(weights, nbr, agg, cmulti, cshape, periodic, radius):
    """Largest coarse offset per axis, ``radius[d]``, of the aggregated stencil: the window
    :func:`galerkin_wide` collects each coarse row in. Each of a fixed number of chunks of rows
    keeps its own maxima (a maximum does not depend on the order it is taken in)."""
    n, J = weights.shape
    ndim = cmulti.shape[0]
    chunks = 64
    local = np.zeros((chunks, ndim), dtype=np.int64)
    for c in prange(chunks):
        for s in range(c * n // chunks, (c + 1) * n // chunks):
            a = agg[s]
            if a < 0:
                continue
            for j in range(J):
                if weights[s, j] == 0.0:
                    continue
                b = agg[nbr[s, j]]
                if b < 0 or b == a:
                    continue
                for d in range(ndim):
                    delta = abs(_coarse_offset(a, b, d, cmulti, cshape, periodic))
                    if delta > local[c, d]:
                        local[c, d] = delta
    for d in range(ndim):
        radius[d] = local[:, d].max()


@njit(cache=True, parallel=True, nogil=True)
def galerkin_wide(weights, nbr, diag, agg, order, starts, cmulti, cshape, periodic, radius,
                  width, c_weights, c_nbr, c_diag, counts):
    """Galerkin coarse operator ``Z^T A Z`` of block aggregates for a stencil of any shape (the
    semi-Lagrangian chain's jumps reach several cells): each coarse row gathers the couplings of
    its fine rows (``order[starts[a]:starts[a + 1]]``) in a dense window of coarse offsets, then
    writes them packed, padded with weight 0 on itself. With ``width`` 0 only ``counts`` (the
    couplings per coarse row) is written, to size the arrays. Each of a fixed number of chunks of
    rows keeps one window and clears only the slots it used."""
    ndim = cmulti.shape[0]
    size = 1
    for d in range(ndim):
        size *= 2 * radius[d] + 1
    n_coarse = starts.shape[0] - 1
    J = weights.shape[1]
    chunks = 64
    for c in prange(chunks):
        table = np.zeros(size)
        column = np.empty(size, dtype=np.int64)
        touched = np.empty(size, dtype=np.int64)
        for a in range(c * n_coarse // chunks, (c + 1) * n_coarse // chunks):
            used = 0
            acc = 0.0
            for q in range(starts[a], starts[a + 1]):
                s = order[q]
                acc += diag[s]
                for j in range(J):
                    w = weights[s, j]
                    if w == 0.0:
                        continue
                    b = agg[nbr[s, j]]
                    if b < 0:
                        continue  # a fixed fine cell: the correction there is 0
                    if b == a:
                        acc -= w
                        continue
                    slot = 0
                    stride = 1
                    for d in range(ndim):
                        slot += ((_coarse_offset(a, b, d, cmulti, cshape, periodic) + radius[d])
                                 * stride)
                        stride *= 2 * radius[d] + 1
                    if table[slot] == 0.0:
                        touched[used] = slot
                        column[slot] = b
                        used += 1
                    table[slot] += w
            counts[a] = used
            if width > 0:
                c_diag[a] = acc if starts[a] < starts[a + 1] else 1.0  # no free cell: identity
                for k in range(width):
                    if k < used:
                        c_weights[a, k] = table[touched[k]]
                        c_nbr[a, k] = column[touched[k]]
                    else:
                        c_weights[a, k] = 0.0
                        c_nbr[a, k] = a
            for k in range(used):
                table[touched[k]] = 0.0
