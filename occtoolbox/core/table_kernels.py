"""Compiled reads of gridded tables, shared by the simulators (closed-loop check, intercept).

Each function reads one state, column ``i`` of ``X`` (shape ``(ndim, paths)``), and takes the grid
as arrays: ``lo``, ``step``, ``n`` and ``periodic`` per axis. (A column index rather than a view of
the column: numba reference-counts every view, atomically, which costs more in parallel loops than
the lookup itself.) Tables are flat in C order, as ``Grid`` stores them.
These are the compiled forms of ``SegmentController`` lookups and ``Box.contains``; the tests hold
them to those.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True, error_model="numpy")
def nearest_index(X, i, lo, step, n, periodic):
    """Flat index of the grid node nearest to ``X[:, i]``; bounded axes clipped, periodic wrapped.

    Tables on one grid share it: a caller reading several of them computes it once.
    """
    flat = 0
    for d in range(X.shape[0]):
        k = int(np.rint((X[d, i] - lo[d]) / step[d]))
        k = k % n[d] if periodic[d] else min(max(k, 0), n[d] - 1)
        flat = flat * n[d] + k
    return flat


@njit(cache=True, nogil=True, error_model="numpy")
def nearest_indices(X, lo, step, n, periodic, out):
    """:func:`nearest_index` of every column of ``X`` into ``out``. Serial and free of the GIL:
    its callers (the semi-Lagrangian chain's blocks) already run in threads."""
    for i in range(X.shape[1]):
        out[i] = nearest_index(X, i, lo, step, n, periodic)


@njit(cache=True, error_model="numpy")
def grid_lookup(values, X, i, lo, step, n, periodic, linear):
    """Nearest or multilinear value of the flat table ``values`` at state ``X[:, i]``.

    Bounded axes are clipped to the grid, periodic ones wrapped.
    """
    ndim = X.shape[0]
    if not linear:
        return values[nearest_index(X, i, lo, step, n, periodic)]
    acc = 0.0
    for corner in range(2 ** ndim):
        flat, weight = corner_weight(X, i, lo, step, n, periodic, corner)
        if weight != 0.0:
            acc += weight * values[flat]
    return acc


#: A linear lookup of an angle takes the heaviest corner's value where the weighted unit vectors
#: of the corners sum to at most this length (opposite headings with equal weights). The C export
#: writes the same number.
ANGLE_CANCELLED = 1e-12


@njit(cache=True, error_model="numpy")
def angle_lookup(values, X, i, lo, step, n, periodic, linear):
    """:func:`grid_lookup` of an angle table (radians, ``ControlSet.periodic``): a linear lookup is
    the direction of the corners' weighted unit vectors (the heaviest corner's value where they
    cancel), wrapped into ``[-pi, pi)``, as ``SegmentController.control`` computes it."""
    ndim = X.shape[0]
    if not linear:
        return values[nearest_index(X, i, lo, step, n, periodic)]
    cos_sum = 0.0
    sin_sum = 0.0
    heaviest = values[corner_weight(X, i, lo, step, n, periodic, 0)[0]]
    most = -1.0
    for corner in range(2 ** ndim):
        flat, weight = corner_weight(X, i, lo, step, n, periodic, corner)
        cos_sum += weight * math.cos(values[flat])
        sin_sum += weight * math.sin(values[flat])
        if weight > most:
            most = weight
            heaviest = values[flat]
    angle = (heaviest if math.hypot(cos_sum, sin_sum) <= ANGLE_CANCELLED
             else math.atan2(sin_sum, cos_sum))
    return (angle + math.pi) % (2 * math.pi) - math.pi


@njit(cache=True, nogil=True, error_model="numpy")
def table_lookups(table, X, lo, step, n, periodic, linear, angles, out):
    """``out[c, i]``: row ``c`` of ``table`` (one flat table per control component) at state
    ``X[:, i]``, read as the closed loop reads it (:func:`grid_lookup`, or :func:`angle_lookup`
    where ``angles[c]``). Serial and free of the GIL: its callers (the semi-Lagrangian chain's
    blocks) already run in threads."""
    for i in range(X.shape[1]):
        for c in range(table.shape[0]):
            if angles[c]:
                out[c, i] = angle_lookup(table[c], X, i, lo, step, n, periodic, linear)
            else:
                out[c, i] = grid_lookup(table[c], X, i, lo, step, n, periodic, linear)


@njit(cache=True, error_model="numpy")
def corner_weight(X, i, lo, step, n, periodic, corner):
    """Flat index and multilinear weight of one of the ``2 ** ndim`` cell corners around ``X[:, i]``
    (bit ``d`` of ``corner`` picks the upper node on axis ``d``).

    Tables on one grid share them: a caller interpolating several tables computes them once.
    """
    weight = 1.0
    flat = 0
    for d in range(X.shape[0]):
        t = (X[d, i] - lo[d]) / step[d]
        if periodic[d]:
            t = t % n[d]
            k = int(math.floor(t))
        else:
            t = min(max(t, 0.0), n[d] - 1.0)
            k = min(int(math.floor(t)), n[d] - 2)
        w = t - k
        if (corner >> d) & 1:
            k += 1
            if periodic[d]:
                k = k % n[d]
        else:
            w = 1.0 - w
        flat = flat * n[d] + k
        weight *= w
    return flat, weight


@njit(cache=True, error_model="numpy")
def in_box(X, i, lo, hi, periodic, span, tol):
    """Whether ``X[:, i]`` lies in the closed box ``[lo, hi]`` widened by ``tol`` (periodic axes modulo
    ``span``; infinite bounds for axes the box leaves free)."""
    for d in range(X.shape[0]):
        if periodic[d]:
            if hi[d] - lo[d] >= span[d]:  # the whole circle, or an axis the box leaves free
                continue
            off = (X[d, i] - lo[d]) % span[d]
            if not (off <= hi[d] - lo[d] + tol[d] or off >= span[d] - tol[d]):
                return False
        elif not (lo[d] - tol[d] <= X[d, i] <= hi[d] + tol[d]):
            return False
    return True


@njit(cache=True, parallel=True, nogil=True)
def corner_table(x, lo, step, n, periodic, span, index_out, weight_out):
    """:meth:`occtoolbox.definition.grid.Grid.corner_weights` for every column of ``x``, in parallel.

    The arithmetic is that method's numpy arithmetic, operation for operation (the periodic wrap
    ``lo + (x - lo) mod span`` before the division by the step, the clip, the product of the axes'
    factors in axis order), so the results are identical; tests/test_chain.py holds them to it.
    """
    ndim, count = x.shape
    corners = index_out.shape[1]
    for i in prange(count):
        lower = np.empty(ndim, dtype=np.int64)
        frac = np.empty(ndim)
        for d in range(ndim):
            if periodic[d]:
                t = (lo[d] + (x[d, i] - lo[d]) % span[d] - lo[d]) / step[d]
                k = int(math.floor(t))
            else:
                t = min(max((x[d, i] - lo[d]) / step[d], 0.0), n[d] - 1.0)
                k = min(int(math.floor(t)), n[d] - 2)
            lower[d] = k
            frac[d] = t - k
        for corner in range(corners):
            w = 1.0
            flat = 0
            for d in range(ndim):
                bit = (corner >> d) & 1
                k = lower[d] + bit
                if periodic[d]:
                    k = k % n[d]
                flat = flat * n[d] + k
                w = w * (frac[d] if bit else 1.0 - frac[d])
            index_out[i, corner] = flat
            weight_out[i, corner] = w


@njit(cache=True, error_model="numpy")
def off_faces(X, i, band, linear, out, j):
    """Column ``j`` of ``out``: the state ``X[:, i]`` where the policy table is read for it.

    ``band`` is :func:`occtoolbox.definition.sets.face_band`'s array. Where the lookup (nearest, or
    multilinear with ``linear``) at the state would read a target node, each coordinate that lies
    between a face and the last node outside it is moved onto that node; every other state is
    copied as it is.
    """
    ndim = X.shape[0]
    reads_target = True
    for d in range(ndim):
        off = X[d, i] - band[0, d]
        if band[1, d] < math.inf:
            off = (off + 0.5 * band[1, d]) % band[1, d] - 0.5 * band[1, d]
        out[d, j] = X[d, i]
        # does the lookup read a node of the box on this axis? (ties count: then rather move)
        if linear:
            if not (band[2, d] < off < band[7, d]):
                reads_target = False
        elif not (band[3, d] <= off <= band[6, d]):
            reads_target = False
    if not reads_target:
        return
    for d in range(ndim):
        off = X[d, i] - band[0, d]
        if band[1, d] < math.inf:
            off = (off + 0.5 * band[1, d]) % band[1, d] - 0.5 * band[1, d]
        if band[2, d] < off < band[4, d]:
            out[d, j] = (X[d, i] - off) + band[2, d]  # exactly the node on a bounded axis
        elif band[5, d] < off < band[7, d]:
            out[d, j] = (X[d, i] - off) + band[7, d]


@njit(cache=True, nogil=True, error_model="numpy")
def off_faces_all(X, band, linear, out):
    """:func:`off_faces` of every column of ``X`` into ``out`` (serial, free of the GIL)."""
    for i in range(X.shape[1]):
        off_faces(X, i, band, linear, out, i)
