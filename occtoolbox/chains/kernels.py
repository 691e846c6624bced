"""Numba kernels of the upwind chain build (the numpy version costs 8 s on 200 x 144 x 144)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True, nogil=True)
def upwind_step(b, sigma, h, factor, shape, periodic, prob, dt):
    """Rates ``factor sigma^2 / h^2 + b^+- / h`` to the ``2 ndim`` neighbours of every state for one
    control, written as jump probabilities ``prob (n, 2 ndim)`` and holding times ``dt (n,)``.

    The outward rate at a bounded edge is dropped (reflection); ``dt = inf`` where nothing moves.
    The arithmetic is the numpy build's, operation for operation, so the results are identical.
    """
    ndim, n = b.shape
    for s in prange(n):
        rates = np.empty(2 * ndim)
        rest = s + 0  # a copy: the loop index itself must not be rebound
        total = 0.0
        for d in range(ndim - 1, -1, -1):
            i = rest % shape[d]
            rest //= shape[d]
            diff = factor * sigma[d, s] ** 2 / h[d] ** 2
            up = diff + max(b[d, s], 0.0) / h[d]
            down = diff + max(-b[d, s], 0.0) / h[d]
            if not periodic[d]:
                if i == shape[d] - 1:
                    up = 0.0
                if i == 0:
                    down = 0.0
            rates[2 * d] = up
            rates[2 * d + 1] = down
        for j in range(2 * ndim):
            total += rates[j]
        if total > 0.0:
            dt[s] = 1.0 / total
            for j in range(2 * ndim):
                prob[s, j] = rates[j] / total
        else:
            dt[s] = np.inf
            for j in range(2 * ndim):
                prob[s, j] = 0.0


@njit(cache=True, parallel=True, nogil=True)
def neighbour_table(shape, periodic, out):
    """Flat indices of the ``+-`` neighbours along each axis (the state itself at a bounded edge)."""
    ndim = shape.shape[0]
    n = out.shape[0]
    for s in prange(n):
        rest = s + 0
        stride = 1
        for d in range(ndim - 1, -1, -1):
            i = rest % shape[d]
            rest //= shape[d]
            m = shape[d]
            if i + 1 < m:
                out[s, 2 * d] = s + stride
            elif periodic[d]:
                out[s, 2 * d] = s - (m - 1) * stride
            else:
                out[s, 2 * d] = s
            if i > 0:
                out[s, 2 * d + 1] = s - stride
            elif periodic[d]:
                out[s, 2 * d + 1] = s + (m - 1) * stride
            else:
                out[s, 2 * d + 1] = s
            stride *= m


#: States per chunk of the chunked reductions below (partial results per chunk, then combined).
CHUNK = 16_384


@njit(cache=True, parallel=True, nogil=True)
def probability_extremes(prob, dt):
    """Smallest and largest probability, and the largest ``|row sum - 1|`` over moving rows, in one
    parallel pass (numpy's three reductions took 0.75 s on 4.1 M states)."""
    n, K, J = prob.shape
    chunks = (n + CHUNK - 1) // CHUNK
    lo = np.full(chunks, np.inf)
    hi = np.full(chunks, -np.inf)
    err = np.zeros(chunks)
    for c in prange(chunks):
        a, b, e = np.inf, -np.inf, 0.0
        for s in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            for k in range(K):
                total = 0.0
                for j in range(J):
                    p = prob[s, k, j]
                    a = min(a, p)
                    b = max(b, p)
                    total += p
                if dt[s, k] < np.inf:
                    e = max(e, abs(total - 1.0))
        lo[c], hi[c], err[c] = a, b, e
    return lo.min(), hi.max(), err.max()
