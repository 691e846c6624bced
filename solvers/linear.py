"""Fixed-policy linear systems of the chain, solved by GMRES with an aggregation multigrid
preconditioner.

The system of a policy is ``(beta - L_pi) x = c`` on the free states, with ``L_pi`` the chain's
generator (rows of ``I - P`` divided by the holding time). It is an M-matrix with a 2*ndim-point
stencil. Its slow error modes are smooth and nearly constant (see the speed issue), which local
Gauss-Seidel sweeps remove slowly and coarse-grid corrections remove at once.

Coarse levels aggregate blocks of 2 cells per axis. The Galerkin operator ``Z^T A Z`` of block
aggregates has the fine stencil's shape again (a jump along one axis leaves its block only to the
neighbouring block along that axis), so every level is stored in the same (weights, neighbours,
diagonal) form and uses the same numba kernels. Every level is a full grid (cells without free fine
cells are identity rows), and the coarsest is solved by sparse LU.

One preconditioner application is a V-cycle: forward line Gauss-Seidel sweeps along the most strongly
coupled axis (the paper problem's heading diffusion), the coarse correction, then as many backward
sweeps. It is a fixed linear map, as GMRES needs. Smoothing runs in parallel over slabs of planes in
two colours, so results do not depend on the thread count. The stopping rule checks the true
residual in the max-norm, computed here, not the Krylov estimate.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from occtoolbox.chains.chain import MarkovChain
from occtoolbox.core.progress import NO_PROGRESS, Progress
from occtoolbox.core.threads import adaptive_threads

from . import kernels

#: The coarsest level has at most this many cells and is factorised by sparse LU.
COARSEST = 4_000
#: Multigrid for the semi-Lagrangian chain's Kolmogorov systems too (:func:`wide_levels`), which
#: otherwise are preconditioned by Gauss-Seidel on the fine level alone. Policy iteration does not
#: use it: its systems start from the last policy's values and converge in a few sweeps, where
#: building the levels again for every policy would cost more than it saves.
WIDE_MULTIGRID = True
#: Gram-Schmidt runs a second pass only when the new vector's norm fell below this fraction of its
#: norm before orthogonalisation. Kahan's 1/sqrt(2) triggered on nearly every step here and cost a
#: third of the solve (3.5 s vs 2.5 s before the line smoother) with the same iterations; GMRES
#: tolerates the small loss of orthogonality because every cycle ends on the true residual.
REORTH = 0.1
#: Smoothing sweeps before and after the coarse correction, on the finest level and on the others.
#: Measured on the paper grid's Kolmogorov system: 1/1 sweeps need 29 GMRES iterations (0.95 s),
#: 2/2 need 18 (0.60 s) and 2 fine / 3 coarse need 14 (0.46 s).
FINE_SWEEPS = 2
COARSE_SWEEPS = 3


class KrylovWorkspace:
    """One Krylov basis kept between solves in this process.

    A fresh 100 MB array costs page faults on first touch: measured 0.15-0.2 s of a 0.7 s Kolmogorov
    solve on the paper grid. Successive solves of the same size (policy iteration's evaluations, the
    Kolmogorov solve after the HJB, a parameter sweep) reuse one basis instead. A solve takes the
    basis and gives it back; a concurrent solve in another thread gets a fresh array. Call
    :meth:`release` to return the memory.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._basis: np.ndarray | None = None

    def take(self, rows: int, n: int) -> np.ndarray:
        with self._lock:
            basis, self._basis = self._basis, None
        if basis is None or basis.shape[0] < rows or basis.shape[1] != n:
            basis = np.empty((rows, n))
        return basis

    def give(self, basis: np.ndarray) -> None:
        with self._lock:
            self._basis = basis

    def release(self) -> None:
        with self._lock:
            self._basis = None


KRYLOV_WORKSPACE = KrylovWorkspace()


@dataclass
class LinearSolveInfo:
    iterations: int
    residual: float
    converged: bool
    seconds: float
    message: str


class Aggregation:
    """Blocks of ``factors`` cells of a structured level, and the coarse level's neighbour table.

    Parameters
    ----------
    shape, periodic : level grid shape and periodic flags
    multi : ndarray (ndim, n_cells)
        Grid multi-index of each cell of the level (every cell of the grid, in C order).
    free : ndarray of bool (n_cells,)
        Cells taking part; others (fixed values, or coarse cells with no free fine cell) belong to
        no aggregate.
    """

    def __init__(self, shape, periodic, multi: np.ndarray, free: np.ndarray,
                 factors: tuple[int, ...] | None = None):
        ndim = len(shape)
        factors = factors or tuple(2 if n > 2 else 1 for n in shape)
        coarse_shape = tuple(-(-n // f) for n, f in zip(shape, factors, strict=True))
        cidx = multi // np.array(factors)[:, None]
        n_coarse = math.prod(coarse_shape)
        # Every coarse cell exists, so each level is a full grid (line smoothing needs whole lines);
        # cells with no free fine cell are inactive: identity rows outside every aggregate.
        agg = np.where(free, np.ravel_multi_index(cidx, coarse_shape), -1).astype(np.int64)
        active = np.zeros(n_coarse, dtype=bool)
        active[agg[agg >= 0]] = True
        cmulti = np.array(np.unravel_index(np.arange(n_coarse), coarse_shape)).reshape(ndim, -1)
        cn = np.empty((n_coarse, 2 * ndim), dtype=np.int64)
        for d, n_c in enumerate(coarse_shape):
            for col, step in ((2 * d, 1), (2 * d + 1, -1)):
                moved = cmulti.copy()
                k = cmulti[d] + step
                if periodic[d]:
                    moved[d] = np.mod(k, n_c)
                    cn[:, col] = np.ravel_multi_index(moved, coarse_shape)
                else:
                    ok = (k >= 0) & (k < n_c)
                    moved[d] = np.clip(k, 0, n_c - 1)
                    cn[:, col] = np.where(ok, np.ravel_multi_index(moved, coarse_shape), -1)
        self.agg = agg
        self.coarse_nbr = cn
        self.coarse_shape = coarse_shape
        self.coarse_multi = cmulti
        self.active = active
        self.n_coarse = n_coarse
        self.factors = factors


#: Levels with at least this many cells are smoothed by the two-colour block Gauss-Seidel in
#: parallel; smaller ones serially (thread start-up would cost more than the sweep).
PARALLEL_CELLS = 20_000
#: Number of blocks (slabs along the first axis) of the parallel smoother. Fixed, not the thread
#: count, so that results do not depend on how many threads run.
SMOOTHER_BLOCKS = 8


def smoother_blocks(first_index: np.ndarray, n_first: int, nbr: np.ndarray,
                    weights: np.ndarray | None = None) -> np.ndarray | None:
    """Block starts for :func:`kernels.gs_sweep_blocks`, or None where the level is smoothed serially.

    Blocks are slabs of whole planes along the first axis (cells are ordered by it). They are valid
    only if every neighbour lies in the same or a cyclically adjacent block, which is checked here;
    with ``weights``, jumps of weight 0 (which a sweep multiplies away) are not counted.
    """
    n = first_index.shape[0]
    if n < PARALLEL_CELLS or n_first < 4 or np.any(np.diff(first_index) < 0):
        return None
    blocks = SMOOTHER_BLOCKS if n_first >= SMOOTHER_BLOCKS else 4
    edges = np.round(np.linspace(0, n_first, blocks + 1)).astype(np.int64)
    starts = np.searchsorted(first_index, edges, side="left").astype(np.int64)
    starts[-1] = n
    block_of = np.searchsorted(starts, np.arange(n), side="right") - 1
    weights = np.empty((0, 0)) if weights is None else weights
    return starts if kernels.blocks_are_adjacent(block_of, nbr, blocks, weights) else None


class Hierarchy:
    """The aggregation levels for one free-state pattern (reused across policies).

    Holds, per level, the neighbour table (int32, halving the smoother's index traffic) and the
    parallel smoother's blocks.
    """

    def __init__(self, chain: MarkovChain, free: np.ndarray, coarsest: int = COARSEST):
        self.levels: list[Aggregation] = []
        shape, multi, cells = chain.shape, np.indices(chain.shape).reshape(len(chain.shape), -1), free
        self.neighbours = [chain.neighbours.astype(np.int32, copy=False)]
        self.blocks = [smoother_blocks(multi[0], shape[0], chain.neighbours)]
        # level 0 holds every grid state (fixed ones as identity rows), so it is a full grid
        self.shapes: list[tuple[int, ...]] = [tuple(chain.shape)]
        while True:
            n_cells = int(cells.sum())
            if n_cells <= coarsest:
                break
            agg = Aggregation(shape, chain.periodic, multi, cells)
            if int(agg.active.sum()) >= n_cells:  # nothing left to coarsen
                break
            self.levels.append(agg)
            cn = agg.coarse_nbr
            # a missing neighbour points at the cell itself, with weight 0
            c_nbr = np.where(cn < 0, np.arange(agg.n_coarse)[:, None], cn).astype(np.int32)
            self.neighbours.append(np.ascontiguousarray(c_nbr))
            shape, multi = agg.coarse_shape, agg.coarse_multi
            self.blocks.append(smoother_blocks(multi[0], shape[0], c_nbr))
            self.shapes.append(shape)
            cells = agg.active
            if all(n <= 1 for n in shape):
                break
        self.line_axis = strongest_axis(chain)


def hierarchy_for(chain: MarkovChain, free: np.ndarray) -> Hierarchy | None:
    """The multigrid levels of ``chain``, or None where its stencil is not the shared
    nearest-neighbour one that this hierarchy and line smoothing need (the semi-Lagrangian chain):
    a system of one policy then builds its own levels (``PolicySystem(wide=True)``,
    :func:`wide_levels`) or is preconditioned by Gauss-Seidel on the fine level alone."""
    return Hierarchy(chain, free) if chain.structured else None


def _coarsen(agg: Aggregation, weights, nbr, diag, coarse_nbr):
    """Galerkin coarse operator, in the same (weights, neighbours, diagonal) form."""
    J = nbr.shape[1]
    entries = np.zeros((agg.n_coarse, 1 + J))
    kernels.coarse_entries(weights, nbr, diag, agg.agg, agg.coarse_nbr, entries)
    c_weights = np.where(agg.coarse_nbr < 0, 0.0, -entries[:, 1:])
    diag = np.where(agg.active, entries[:, 0], 1.0)  # inactive cells: identity rows
    return np.ascontiguousarray(c_weights), coarse_nbr, diag


def _galerkin_wide(agg: Aggregation, periodic: np.ndarray, weights, nbr, diag):
    """Galerkin coarse operator of a stencil of any shape (:func:`kernels.galerkin_wide`), in the
    padded (weights, neighbours, diagonal) form every level uses."""
    starts = np.zeros(agg.n_coarse + 1, dtype=np.int64)
    np.cumsum(np.bincount(agg.agg[agg.agg >= 0], minlength=agg.n_coarse), out=starts[1:])
    order = np.empty(int(starts[-1]), dtype=np.int64)
    kernels.rows_by_aggregate(agg.agg, starts, order)
    cmulti = np.ascontiguousarray(agg.coarse_multi, dtype=np.int64)
    cshape = np.array(agg.coarse_shape, dtype=np.int64)
    radius = np.zeros(len(cshape), dtype=np.int64)
    kernels.galerkin_radius(weights, nbr, agg.agg, cmulti, cshape, periodic, radius)
    counts = np.zeros(agg.n_coarse, dtype=np.int64)
    none = np.empty((0, 0))
    kernels.galerkin_wide(weights, nbr, diag, agg.agg, order, starts, cmulti, cshape, periodic,
                          radius, 0, none, none.astype(np.int32), np.empty(0), counts)
    width = max(1, int(counts.max()))
    c_weights = np.empty((agg.n_coarse, width))
    c_nbr = np.empty((agg.n_coarse, width), dtype=np.int32)
    c_diag = np.empty(agg.n_coarse)
    kernels.galerkin_wide(weights, nbr, diag, agg.agg, order, starts, cmulti, cshape, periodic,
                          radius, width, c_weights, c_nbr, c_diag, counts)
    return c_weights, c_nbr, c_diag


def wide_levels(chain: MarkovChain, free: np.ndarray, weights, nbr, diag,
                coarsest: int = COARSEST) -> tuple[list[Aggregation], list[tuple]]:
    """Aggregation levels for a fixed policy's system on a stencil wider than nearest neighbours
    (the semi-Lagrangian chain): blocks of 2 cells per axis, as for the upwind chain, with Galerkin
    operators computed for whatever couplings the stencil has. Returns the aggregations and the
    operators of levels 1, 2, ...; the last is small enough for sparse LU."""
    shape = tuple(chain.shape)
    periodic = np.array(chain.periodic, dtype=np.bool_)
    multi = np.indices(shape).reshape(len(shape), -1)
    cells = free
    aggs, ops = [], []
    op = (weights, nbr, diag)
    while int(cells.sum()) > coarsest:
        agg = Aggregation(shape, chain.periodic, multi, cells)
        if int(agg.active.sum()) >= int(cells.sum()):  # nothing left to coarsen
            break
        op = _galerkin_wide(agg, periodic, *op)
        aggs.append(agg)
        ops.append(op)
        shape, multi, cells = agg.coarse_shape, agg.coarse_multi, agg.active
        if all(n <= 1 for n in shape):
            break
    return aggs, ops


def _as_csc(weights, nbr, diag):
    n, J = weights.shape
    rows = np.repeat(np.arange(n), J)
    off = sp.csr_matrix((-weights.ravel(), (rows, nbr.ravel())), shape=(n, n))
    return (off + sp.diags(diag)).tocsc()


def compact_pays(columns: int) -> bool:
    """Whether :class:`LineSmoother`'s compact rows sweep faster than the stencil of ``columns``
    columns: where the ``columns - 2`` couplings off the line are a power of two, a row fills
    whole cache lines (on a 3-D grid 4 weights, 32 bytes: the paper sweep 4.6 -> 3.8-4.1 ms). On a
    4-D grid the 6 of them straddle cache lines, and the strided line sweep read more of them than
    the stencil's 8: 51 ms against 36 (``benchmarks/solve_paper_grid.py``, ``line_sweep_ms``).
    A stored 5-D chain's 8 (whole lines, like the 4-D stencil's) was not measured: the 5-D file
    is on the fly, whose solvers read the stencil anyway."""
    off = columns - 2
    return off > 0 and off & (off - 1) == 0


class LineSmoother:
    """Line Gauss-Seidel along one axis of a full-grid level (see :func:`kernels.line_factor`).

    Strong coupling along one axis (the paper problem's heading diffusion is 8-14 times its other
    couplings) makes point Gauss-Seidel a poor smoother; solving whole lines along that axis removes
    the anisotropy. On the paper grid it cut the Kolmogorov solve from 86 to 36 GMRES iterations.

    With ``compact`` (the default) the smoother keeps its own copy of the couplings off the line
    (:func:`kernels.line_pack`), ``12 (J - 2)`` bytes a state for a stencil of ``J`` columns, and
    sweeps about 1.45 times faster with the same results to the bit, where that pays
    (:func:`compact_pays`); without it, it reads the level's stencil and stores only its factors
    (the on-the-fly solvers' memory budget).
    """

    def __init__(self, weights, nbr, diag, shape: tuple[int, ...], axis: int,
                 state_blocks: np.ndarray | None, compact: bool = True):
        n = diag.shape[0]
        idx = np.arange(n).reshape(shape)
        self.line_start = np.ascontiguousarray(np.take(idx, 0, axis=axis).ravel().astype(np.int64))
        self.stride = math.prod(shape[axis + 1:])
        self.length = shape[axis]
        self.col = 2 * axis
        if state_blocks is None or axis == 0:
            self.blocks = np.array([0, self.line_start.size], dtype=np.int64)
        else:
            self.blocks = np.searchsorted(self.line_start, state_blocks).astype(np.int64)
        self.factors = np.empty((n, 4))
        self.corner, self.denom = np.empty(self.line_start.size), np.empty(self.line_start.size)
        kernels.line_factor(weights, nbr, diag, self.line_start, self.stride, self.length, self.col,
                            self.factors, self.corner, self.denom)
        self.rows: tuple[np.ndarray, np.ndarray] | None = None
        J = nbr.shape[1]
        if compact and compact_pays(J):
            self.rows = (np.empty((n, J - 2)), np.empty((n, J - 2), dtype=np.int32))
            kernels.line_pack(weights, nbr, self.col, *self.rows)

    def sweep(self, weights, nbr, b, x, forward: bool) -> None:
        """One sweep on ``A x = b`` in place; ``weights`` and ``nbr`` are the level's stencil."""
        skip = self.col
        if self.rows is not None:
            (weights, nbr), skip = self.rows, -1
        kernels.line_gs_sweep(weights, nbr, skip, self.factors, b, x, self.line_start, self.stride,
                              self.length, self.corner, self.denom, self.blocks, forward)


def strongest_axis(chain: MarkovChain) -> int:
    """The axis whose jump rates (stencil columns 2d and 2d+1, summed over states and controls) are
    largest: the direction the line smoother solves exactly."""
    per_column = np.empty(chain.neighbours.shape[1])
    kernels.column_rates(chain.prob, chain.dt, per_column)
    return int(np.argmax(per_column[0::2] + per_column[1::2]))


#: Lines shorter than this are smoothed point-wise.
MIN_LINE = 3


class PolicySystem:
    """Scaled linear system of one policy, with its multigrid preconditioner, ready to solve.

    ``overwrite_chain`` lets the system take a one-control chain's probabilities as its weights;
    ``wide`` builds Galerkin levels for a stencil wider than nearest neighbours; ``lean`` keeps the
    line smoothers from copying the couplings they sweep (:class:`LineSmoother`'s ``compact``),
    for solvers held to a memory budget a state.
    """

    def __init__(self, chain: MarkovChain, policy: np.ndarray, free: np.ndarray,
                 boundary: np.ndarray, cost_dt: np.ndarray, discount: float,
                 hierarchy: Hierarchy | None, overwrite_chain: bool = False,
                 wide: bool = False, lean: bool = False):
        n, J = chain.n_states, chain.prob.shape[2]
        self.free = free
        self.boundary = boundary
        # a one-control float64 chain can hold the weights in place of its probabilities, as
        # scipy's overwrite_a does: on a refined grid that saves n J 8 bytes (0.56 GB on 4.1 M states)
        in_place = (overwrite_chain and chain.n_controls == 1 and chain.prob.dtype == np.float64
                    and chain.prob.flags.c_contiguous)
        weights = chain.prob[:, 0] if in_place else np.empty((n, J))
        diag = np.empty(n)
        self.rhs = np.empty(n)
        kernels.policy_system(policy.astype(np.int64), chain.prob, chain.neighbours, chain.dt,
                              cost_dt, discount, free, boundary, weights, diag, self.rhs)
        # level 0 is the fine system; level k+1 the Galerkin operator of aggregation k
        if hierarchy is None:
            nbr = chain.policy_neighbours(policy)
            self.ops = [(weights, nbr, diag)]
            # the semi-Lagrangian chain's jumps stay within a few planes, so the two-colour blocks
            # run its Gauss-Seidel sweeps in parallel where they are valid (checked, skipping the
            # zero-weight target jump); its coarse levels are Galerkin operators of its own stencil
            stride = n // chain.shape[0]
            self.blocks = [smoother_blocks(np.arange(n) // stride, chain.shape[0], nbr, weights)]
            self.aggs, coarse = (wide_levels(chain, free, weights, nbr, diag) if wide
                                 else ([], []))
            self.ops += coarse
            for agg, (c_weights, c_nbr, _) in zip(self.aggs, coarse, strict=True):
                self.blocks.append(smoother_blocks(agg.coarse_multi[0], agg.coarse_shape[0], c_nbr,
                                                   c_weights))
        else:
            self.ops = [(weights, hierarchy.neighbours[0], diag)]
            self.aggs, self.blocks = hierarchy.levels, hierarchy.blocks
            for agg, c_nbr in zip(self.aggs, hierarchy.neighbours[1:], strict=True):
                self.ops.append(_coarsen(agg, *self.ops[-1], c_nbr))
        self.inv_diag = [1.0 / d for _, _, d in self.ops]
        self.lines: list[LineSmoother | None] = [None] * len(self.ops)
        if hierarchy is not None:
            axis = hierarchy.line_axis
            for level, shape in enumerate(hierarchy.shapes):
                if shape[axis] >= MIN_LINE:
                    w, nbr, d = self.ops[level]
                    self.lines[level] = LineSmoother(w, nbr, d, shape, axis, self.blocks[level],
                                                     compact=not lean)
        # the coarsest level is factorised; with a hierarchy but no coarse level (a small problem)
        # that is the fine system itself, and the preconditioner is a direct solve
        self.coarse_lu = (splu(_as_csc(*self.ops[-1])) if hierarchy is not None or self.aggs
                          else None)
        # per level: right-hand side, solution and residual work arrays; level 0's right-hand side
        # and solution are the caller's
        self._work = [(None, None, np.empty(n))] + [tuple(np.empty(len(d)) for _ in range(3))
                                                      for _, _, d in self.ops[1:]]

    def apply(self, x: np.ndarray, out: np.ndarray | None = None, level: int = 0) -> np.ndarray:
        w, nbr, d = self.ops[level]
        out = np.empty_like(x) if out is None else out
        kernels.matvec(w, nbr, d, x, out)
        return out

    def _smooth(self, level: int, b: np.ndarray, z: np.ndarray, forward: bool) -> None:
        w, nbr, _ = self.ops[level]
        starts = self.blocks[level]
        if self.lines[level] is not None:
            self.lines[level].sweep(w, nbr, b, z, forward)
        elif starts is None:
            kernels.gs_sweep(w, nbr, self.inv_diag[level], b, z, forward)
        else:
            kernels.gs_sweep_blocks(w, nbr, self.inv_diag[level], b, z, starts, forward)

    def _cycle(self, level: int, b: np.ndarray, z: np.ndarray) -> np.ndarray:
        """V-cycle for ``A_level z = b`` from ``z = 0``, written into ``z``."""
        if level == len(self.aggs):
            if self.coarse_lu is None:  # single level: Gauss-Seidel only
                z[:] = 0.0
                self._smooth(level, b, z, True)
                self._smooth(level, b, z, False)
                return z
            z[:] = self.coarse_lu.solve(b)
            return z
        w, nbr, d = self.ops[level]
        agg = self.aggs[level]
        z[:] = 0.0
        sweeps = FINE_SWEEPS if level == 0 else COARSE_SWEEPS
        for _ in range(sweeps):
            self._smooth(level, b, z, True)
        res = self._work[level][2]
        kernels.residual(w, nbr, d, b, z, res)
        rc, zc, _ = self._work[level + 1]
        kernels.restrict(agg.agg, res, agg.n_coarse, rc)
        kernels.prolong_add(agg.agg, self._cycle(level + 1, rc, zc), z)
        for _ in range(sweeps):
            self._smooth(level, b, z, False)
        return z

    def precondition(self, r: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        return self._cycle(0, r, np.empty_like(r) if out is None else out)

    def residual(self, x: np.ndarray) -> np.ndarray:
        w, nbr, d = self.ops[0]
        out = np.empty_like(x)
        kernels.residual(w, nbr, d, self.rhs, x, out)
        return out

    def solve(self, x0: np.ndarray | None, tol: float, maxiter: int,
              progress: Progress = NO_PROGRESS, restart: int = 30) -> tuple[np.ndarray, LinearSolveInfo]:
        """Solve to ``max |residual| <= tol`` (cost per unit time). Returns the solution with the fixed
        values put back, and the solve info. Before each restart cycle the thread count follows the
        free cores (:mod:`occtoolbox.core.threads`)."""
        with adaptive_threads() as adapt_threads:
            return self._solve(x0, tol, maxiter, progress, restart, adapt_threads)

    def _solve(self, x0, tol, maxiter, progress, restart, adapt_threads):
        start = time.perf_counter()
        n = self.rhs.shape[0]
        x = np.zeros(n) if x0 is None else np.where(self.free, x0, 0.0)
        basis = KRYLOV_WORKSPACE.take(restart + 1, n)
        iterations = 0
        res = self.residual(x)
        rnorm = float(np.abs(res).max())
        message = ""
        factor = 0.5
        stalled = 0
        while rnorm > tol and iterations < maxiter:
            adapt_threads()
            r2 = math.sqrt(kernels.norm2(res))
            # One restart cycle aimed at the max-norm target (the 2-norm bounds the max-norm from
            # above, so the aim starts loose and tightens 10x whenever the true max-norm is missed).
            target = min(0.5, factor * tol / max(rnorm, 1e-300)) * r2
            dx, used, estimate = gmres_cycle(self.apply, self.precondition, res, basis,
                                             target, min(restart, maxiter - iterations), 0.9 * tol)
            iterations += used
            if not np.all(np.isfinite(dx)):
                message = "GMRES produced non-finite values; the policy may never reach the target"
                break
            x += dx
            res = self.residual(x)
            rnorm = float(np.abs(res).max())
            progress.update(iterations, rnorm)
            if estimate <= target:
                factor *= 0.1
            # A full cycle that does not lower the 2-norm by 1%, twice running, is stagnation.
            stalled = stalled + 1 if math.sqrt(kernels.norm2(res)) > 0.99 * r2 else 0
            if stalled >= 2:
                message = "GMRES stagnated (the residual's 2-norm fell by < 1% in two cycles)"
                break
        KRYLOV_WORKSPACE.give(basis)
        converged = rnorm <= tol
        if not converged and not message:
            message = f"stopped after {iterations} Krylov iterations"
        solution = np.where(self.free, x, self.boundary)
        return solution, LinearSolveInfo(iterations, rnorm, converged,
                                         time.perf_counter() - start, message)


def gmres_cycle(apply, precondition, r0: np.ndarray, basis: np.ndarray, target: float,
                steps: int, max_tol: float | None = None) -> tuple[np.ndarray, int, float]:
    """One cycle of right-preconditioned GMRES for ``A dx = r0`` from ``dx = 0``.

    Right preconditioning makes the Givens estimate the true residual 2-norm of the unpreconditioned
    system. Classical Gram-Schmidt runs as two passes over the stored basis (numba kernels with
    fixed-order reductions, so results do not depend on the thread count, and no BLAS threads compete
    with numba's), repeated once on severe cancellation.

    The cycle stops when the estimate reaches ``target``. With ``max_tol`` it then also forms the
    residual vector ``V (beta e1 - H y)`` and goes on, with a tighter target, until that vector's
    max-norm is at most ``max_tol``: the max-norm is what the caller's stopping rule tests, and
    continuing keeps the Krylov space a restart would discard. Returns ``dx``, the iterations used
    and the final residual estimate.
    """
    beta = math.sqrt(kernels.norm2(r0))
    if beta == 0.0:
        return np.zeros_like(r0), 0, 0.0
    H = np.zeros((steps + 1, steps))
    raw = np.zeros((steps + 1, steps))  # H before the rotations, for the residual vector
    cs = np.zeros(steps)
    sn = np.zeros(steps)
    g = np.zeros(steps + 1)
    g[0] = beta
    kernels.scale_into(r0, 1.0 / beta, basis[0])
    z = np.empty_like(r0)
    scratch = None  # the residual vector of the max-norm test, then the combined update
    h = np.empty(steps + 1)
    h2 = np.empty(steps + 1)
    k = 0
    estimate = beta
    while k < steps:
        w = apply(precondition(basis[k], z), basis[k + 1])
        before = math.sqrt(kernels.norm2(w))
        kernels.basis_dots(basis, k + 1, w, h)
        hn = math.sqrt(kernels.basis_subtract(basis, k + 1, h, w))
        if hn < REORTH * before:  # severe cancellation: orthogonalise once more
            kernels.basis_dots(basis, k + 1, w, h2)
            hn = math.sqrt(kernels.basis_subtract(basis, k + 1, h2, w))
            h[: k + 1] += h2[: k + 1]
        H[: k + 1, k] = h[: k + 1]
        H[k + 1, k] = hn
        raw[: k + 2, k] = H[: k + 2, k]
        for i in range(k):  # apply the earlier rotations to the new column
            a, b = H[i, k], H[i + 1, k]
            H[i, k] = cs[i] * a + sn[i] * b
            H[i + 1, k] = -sn[i] * a + cs[i] * b
        denom = math.hypot(H[k, k], H[k + 1, k])
        cs[k], sn[k] = (1.0, 0.0) if denom == 0.0 else (H[k, k] / denom, H[k + 1, k] / denom)
        H[k, k] = denom
        H[k + 1, k] = 0.0
        g[k + 1] = -sn[k] * g[k]
        g[k] = cs[k] * g[k]
        estimate = abs(float(g[k + 1]))
        k += 1
        if hn == 0.0:
            break
        kernels.scale_into(w, 1.0 / hn, w)
        if estimate <= target:
            if max_tol is None:
                break
            y = _least_squares(H, g, k)
            coeffs = -raw[: k + 1, :k] @ y
            coeffs[0] += beta
            scratch = np.empty_like(r0) if scratch is None else scratch
            kernels.basis_combine(basis, coeffs, scratch)
            worst = float(np.abs(scratch).max())
            if worst <= max_tol:
                break
            target = estimate * max(max_tol / worst, 1e-3)
    y = _least_squares(H, g, k)
    combined = np.empty_like(r0) if scratch is None else scratch
    kernels.basis_combine(basis, y, combined)
    # into z, which the cycle no longer needs: one vector fewer at the moment the basis is fullest
    return precondition(combined, z), k, estimate


def _least_squares(H: np.ndarray, g: np.ndarray, k: int) -> np.ndarray:
    """The GMRES coefficients from the rotated (upper-triangular) Hessenberg matrix."""
    R = np.triu(H[:k, :k])
    return np.linalg.solve(R + np.diag(np.where(np.diag(R) == 0, 1.0, 0.0)), g[:k])
