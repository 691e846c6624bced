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


@njit(cache=True, error_model="numpy")
def grid_lookup(values, X, i, lo, step, n, periodic, linear):
    """Nearest or multilinear value of the flat table ``values`` at state ``X[:, i]``.

    Bounded axes are clipped to the grid, periodic ones wrapped.
    """
    if not linear:
        return values[nearest_index(X, i, lo, step, n, periodic)]
    flats, weights = corner_arrays(X.shape[0])
    cell_corners(X, i, lo, step, n, periodic, flats, weights)
    return corner_sum(values, flats, weights, 0)


#: A linear lookup of an angle takes the heaviest corner's value where the weighted unit vectors
#: of the corners sum to at most this length (opposite headings with equal weights). The C export
#: writes the same number.
ANGLE_CANCELLED = 1e-12


@njit(cache=True, error_model="numpy")
def angle_lookup(values, X, i, lo, step, n, periodic, linear):
    """:func:`grid_lookup` of an angle table (radians, ``ControlSet.periodic``): a linear lookup is
    the direction of the corners' weighted unit vectors (the heaviest corner's value where they
    cancel), wrapped into ``[-pi, pi)``, as ``SegmentController.control`` computes it."""
    if not linear:
        return values[nearest_index(X, i, lo, step, n, periodic)]
    flats, weights = corner_arrays(X.shape[0])
    cell_corners(X, i, lo, step, n, periodic, flats, weights)
    return corner_angle(values, flats, weights)


@njit(cache=True, nogil=True, error_model="numpy")
def table_lookups(table, X, lo, step, n, periodic, linear, angles, out):
    """``out[c, i]``: row ``c`` of ``table`` (one flat table per control component) at state
    ``X[:, i]``, read as the closed loop reads it (:func:`grid_lookup`, or :func:`angle_lookup`
    where ``angles[c]``), the cell's corners found once for all rows. Serial and free of the GIL:
    its callers (the semi-Lagrangian chain's blocks) already run in threads."""
    flats, weights = corner_arrays(X.shape[0])
    for i in range(X.shape[1]):
        if not linear:
            flat = nearest_index(X, i, lo, step, n, periodic)
            for c in range(table.shape[0]):
                out[c, i] = table[c, flat]
            continue
        cell_corners(X, i, lo, step, n, periodic, flats, weights)
        for c in range(table.shape[0]):
            out[c, i] = (corner_angle(table[c], flats, weights) if angles[c]
                         else corner_sum(table[c], flats, weights, 0))


@njit(cache=True, error_model="numpy")
def corner_arrays(ndim):
    """Work arrays for :func:`cell_corners`: flat indices and weights of ``2 ** ndim`` corners."""
    return np.empty(2 ** ndim, dtype=np.int64), np.empty(2 ** ndim)


@njit(cache=True, error_model="numpy")
def cell_corners(X, i, lo, step, n, periodic, flats, weights):
    """Flat indices and multilinear weights of the ``2 ** ndim`` corners of the cell around
    ``X[:, i]``, into ``flats`` and ``weights`` (bit ``d`` of a corner's number picks the upper
    node on axis ``d``). Bounded axes are clipped to the grid (a state on the last node is the
    upper corner of the last cell, weight 1), periodic ones wrapped.

    Each axis's cell and fraction are found once, and each corner's weight is the product of its
    axes' factors in axis order; tests/test_controller.py holds it to that per-corner definition.
    Tables on one grid share them: a caller interpolating several tables computes them once.
    """
    flats[0] = 0
    weights[0] = 1.0
    count = 1
    for d in range(X.shape[0]):
        t = (X[d, i] - lo[d]) / step[d]
        if periodic[d]:
            t = t % n[d]
            k = int(math.floor(t))
            upper = (k + 1) % n[d]
        else:
            t = min(max(t, 0.0), n[d] - 1.0)
            k = min(int(math.floor(t)), n[d] - 2)
            upper = k + 1
        w = t - k
        for j in range(count):  # corner j + count: corner j with bit d set (the upper node)
            flat = flats[j] * n[d]
            flats[j + count] = flat + upper
            weights[j + count] = weights[j] * w
            flats[j] = flat + k
            weights[j] = weights[j] * (1.0 - w)
        count *= 2


@njit(cache=True, error_model="numpy")
def corner_sum(values, flats, weights, start):
    """The multilinear value of the table at ``values[start:]`` from :func:`cell_corners`'
    corners (zero weights skipped, as a clipped edge gives them, so they read nothing)."""
    acc = 0.0
    for corner in range(flats.shape[0]):
        if weights[corner] != 0.0:
            acc += weights[corner] * values[start + flats[corner]]
    return acc


@njit(cache=True, error_model="numpy")
def corner_angle(values, flats, weights):
    """:func:`angle_lookup`'s linear value from :func:`cell_corners`' corners."""
    cos_sum = 0.0
    sin_sum = 0.0
    heaviest = values[flats[0]]
    most = -1.0
    for corner in range(flats.shape[0]):
        value = values[flats[corner]]
        cos_sum += weights[corner] * math.cos(value)
        sin_sum += weights[corner] * math.sin(value)
        if weights[corner] > most:
            most = weights[corner]
            heaviest = value
    angle = (heaviest if math.hypot(cos_sum, sin_sum) <= ANGLE_CANCELLED
             else math.atan2(sin_sum, cos_sum))
    return (angle + math.pi) % (2 * math.pi) - math.pi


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


@njit(cache=True, nogil=True, inline="always")
def _cell(z, lo, step, n, periodic, span):
    """The lower node ``k`` of the cell that holds ``z`` on one axis, and ``z`` in cells from
    ``lo`` (wrapped on a periodic axis, clipped to the grid on a bounded one)."""
    if periodic:
        t = (lo + (z - lo) % span - lo) / step
        return int(math.floor(t)), t
    t = min(max((z - lo) / step, 0.0), n - 1.0)
    return min(int(math.floor(t)), n - 2), t


@njit(cache=True, parallel=True, nogil=True)
def corner_table(x, lo, step, n, periodic, span, index_out, weight_out):
    """:meth:`occtoolbox.definition.grid.Grid.corner_weights` for every column of ``x``, in parallel.

    The arithmetic is that method's numpy arithmetic, operation for operation (the periodic wrap
    ``lo + (x - lo) mod span`` before the division by the step, the clip, the product of the axes'
    factors in axis order), so the results are identical; tests/test_chain.py holds them to it.
    """
    ndim, count = x.shape
    for chunk in prange((count + CORNER_CHUNK - 1) // CORNER_CHUNK):
        # work arrays once a chunk: allocating them per point cost as much as the weights
        lower = np.empty(ndim, dtype=np.int64)
        frac = np.empty(ndim)
        for i in range(chunk * CORNER_CHUNK, min((chunk + 1) * CORNER_CHUNK, count)):
            for d in range(ndim):
                k, t = _cell(x[d, i], lo[d], step[d], n[d], periodic[d], span[d])
                lower[d] = k
                frac[d] = t - k
            _corner_rows(i, lower, frac, n, periodic, index_out, weight_out, True)


#: Points per task of :func:`corner_table` and :func:`face_corner_table`.
CORNER_CHUNK = 2048


@njit(cache=True, nogil=True, inline="always")
def _corner_rows(i, lower, frac, n, periodic, index_out, weight_out, weigh):
    """Row ``i``'s corner indices from the cell's lower nodes, and, if ``weigh``, its multilinear
    weights from the fractions ``frac`` (the product of the axes' factors in axis order); else 0."""
    ndim = lower.shape[0]
    for corner in range(index_out.shape[1]):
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
        weight_out[i, corner] = w if weigh else 0.0


@njit(cache=True, parallel=True, nogil=True)
def face_corner_table(x, lo, step, n, periodic, span, node_in, box_lo, box_hi, tol, index_out,
                      weight_out, face_out):
    """:func:`corner_table` with the target box's faces where they are, not at its nodes.

    A point outside the box whose cell holds box nodes would read them at the value they have,
    zero, as if the box reached out to them: up to a cell too far. On each axis where the point
    lies outside the box and its cell straddles a face (one node in the box's range ``node_in[d]``,
    one not), the face replaces the inner node: the point is interpolated between the outer node
    (weight ``c / (a + c)``, with ``a`` and ``c`` its distances to that node and to the face) and
    the face (``a / (a + c)``). A corner of that product that lies in the box (faces on the
    straddled axes, box nodes on the others) is the target, and its weight goes to ``face_out``;
    any other lies off the grid on the straddled axes and is split onto their two nodes linearly.
    Weights stay non-negative, sum to one and keep the point's mean, so the chain stays locally
    consistent (a Dirichlet condition at the face, as Shortley and Weller's stencil puts it).
    Points with no straddled axis get :func:`corner_table`'s weights and ``face_out`` 0.
    """
    ndim, count = x.shape
    for chunk in prange((count + CORNER_CHUNK - 1) // CORNER_CHUNK):
        # work arrays once a chunk: allocating them per point cost more than the weights
        lower = np.empty(ndim, dtype=np.int64)
        frac = np.empty(ndim)
        inner = np.empty(ndim, dtype=np.int64)  # bit of the node in the box's range; -1: none
        keep_out = np.empty(ndim)  # weight of the outer node against the face
        split_in = np.empty(ndim)  # share of a face corner that goes to the inner node
        for i in range(chunk * CORNER_CHUNK, min((chunk + 1) * CORNER_CHUNK, count)):
            _face_corners(x, i, lo, step, n, periodic, span, node_in, box_lo, box_hi, tol,
                          index_out, weight_out, face_out, lower, frac, inner, keep_out, split_in)


@njit(cache=True, nogil=True, inline="always")
def _face_corners(x, i, lo, step, n, periodic, span, node_in, box_lo, box_hi, tol, index_out,
                  weight_out, face_out, lower, frac, inner, keep_out, split_in):
    """Row ``i`` of :func:`face_corner_table`, in the work arrays ``lower`` ... ``split_in``."""
    ndim = x.shape[0]
    corners = index_out.shape[1]
    straddled = 0
    for d in range(ndim):
        inner[d] = -1
        k, t = _cell(x[d, i], lo[d], step[d], n[d], periodic[d], span[d])
        lower[d] = k
        f = t - k
        frac[d] = f
        k1 = (k + 1) % n[d] if periodic[d] else k + 1
        in0 = node_in[d, k]
        in1 = node_in[d, k1]
        if in0 == in1 or not (box_lo[d] > -math.inf or box_hi[d] < math.inf):
            continue
        z = lo[d] + t * step[d]
        width = box_hi[d] - box_lo[d]
        if periodic[d]:
            off = (z - box_lo[d]) % span[d]
            if off <= width + tol[d] or off >= span[d] - tol[d]:
                continue  # inside the box's range on this axis
        elif box_lo[d] - tol[d] <= z <= box_hi[d] + tol[d]:
            continue
        if in1:  # the face lies above the point: the inner node's lower face
            x1 = lo[d] + (k + 1) * step[d]
            rel = (x1 - box_lo[d]) % span[d] if periodic[d] else x1 - box_lo[d]
            a = f * step[d]
            b = (1.0 - f) * step[d]
            c = (x1 - rel) - z
        else:  # below it: the inner node's upper face
            x0 = lo[d] + k * step[d]
            rel = (x0 - box_lo[d]) % span[d] if periodic[d] else x0 - box_lo[d]
            a = (1.0 - f) * step[d]
            b = f * step[d]
            c = z - (x0 + (width - rel))
        if not (0.0 < c < b - tol[d]):
            continue  # the face on the inner node: the plain weights are exact
        inner[d] = 1 if in1 else 0
        keep_out[d] = c / (a + c)
        split_in[d] = (a + c) / (a + b)
        straddled += 1
    face_out[i] = 0.0
    # no face in the point's cell: corner_table's weights
    _corner_rows(i, lower, frac, n, periodic, index_out, weight_out, straddled == 0)
    if straddled == 0:
        return
    # corner patterns: on a straddled axis bit 1 is the face and 0 the outer node; elsewhere
    # the bit is the node, as in corner_table
    for pattern in range(corners):
        w = 1.0
        on_box = straddled > 0
        for d in range(ndim):
            bit = (pattern >> d) & 1
            if inner[d] >= 0:
                w = w * ((1.0 - keep_out[d]) if bit else keep_out[d])
                if not bit:
                    on_box = False
            else:
                w = w * (frac[d] if bit else 1.0 - frac[d])
                kk = lower[d] + bit
                if periodic[d]:
                    kk = kk % n[d]
                if not node_in[d, kk]:
                    on_box = False
        if w == 0.0:
            continue
        if on_box:
            face_out[i] += w
            continue
        # a face corner off the box: split onto both nodes of each straddled axis it uses
        for sub in range(corners):
            ww = w
            corner = 0
            skip = False
            for d in range(ndim):
                bit = (pattern >> d) & 1
                if inner[d] >= 0:
                    outer_bit = 1 - inner[d]
                    if bit:
                        to_inner = (sub >> d) & 1
                        ww = ww * (split_in[d] if to_inner else 1.0 - split_in[d])
                        corner |= (inner[d] if to_inner else outer_bit) << d
                    else:
                        if (sub >> d) & 1:
                            skip = True  # one sub-pattern per outer choice
                        corner |= outer_bit << d
                else:
                    if (sub >> d) & 1:
                        skip = True
                    corner |= bit << d
            if not skip:
                weight_out[i, corner] += ww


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
