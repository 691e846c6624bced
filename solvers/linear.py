"""Fixed-policy linear systems of the chain, solved by GMRES with an aggregation multigrid
preconditioner.

The system of a policy is ``(beta - L_pi) x = c`` on the free states, with ``L_pi`` the chain's
generator (rows of ``I - P`` divided by the holding time). It is an M-matrix with a 2*ndim-point
stencil. Its slow error modes are smooth and nearly constant (see the speed issue), which local
Gauss-Seidel sweeps remove slowly and coarse-grid corrections remove at once.

Coarse levels aggregate blocks of 2 cells per axis. The Galerkin operator ``Z^T A Z`` of block
aggregates has the fine stencil's shape again (a jump along one axis leaves its block only to the
neighbouring block along that axis), so every level is stored in the same (weights, neighbours,
diagonal) form and uses the same numba kernels. The coarsest level is solved by sparse LU. One
preconditioner application is a V-cycle with forward Gauss-Seidel before and backward after the
coarse correction: a fixed linear map, as GMRES needs. The stopping rule checks the true residual in
the max-norm, computed here, not the Krylov estimate.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from occtoolbox.chain import MarkovChain
from occtoolbox.progress import NO_PROGRESS, Progress

from . import kernels

#: The coarsest level has at most this many cells and is factorised by sparse LU.
COARSEST = 4_000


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
        Grid multi-index of each cell of the level (cells may be a subset of the grid).
    free : ndarray of bool (n_cells,)
        Cells taking part; others (fixed values) belong to no aggregate.
    """

    def __init__(self, shape, periodic, multi: np.ndarray, free: np.ndarray,
                 factors: tuple[int, ...] | None = None):
        ndim = len(shape)
        factors = factors or tuple(2 if n > 2 else 1 for n in shape)
        coarse_shape = tuple(-(-n // f) for n, f in zip(shape, factors, strict=True))
        cidx = multi // np.array(factors)[:, None]
        raw = np.where(free, np.ravel_multi_index(cidx, coarse_shape), -1)
        used, compressed = np.unique(raw[raw >= 0], return_inverse=True)
        agg = np.full(multi.shape[1], -1, dtype=np.int64)
        agg[raw >= 0] = compressed
        lookup = np.full(math.prod(coarse_shape), -1, dtype=np.int64)
        lookup[used] = np.arange(used.size)
        cmulti = np.array(np.unravel_index(used, coarse_shape)).reshape(ndim, -1)
        cn = np.empty((used.size, 2 * ndim), dtype=np.int64)
        for d, n_c in enumerate(coarse_shape):
            for col, step in ((2 * d, 1), (2 * d + 1, -1)):
                moved = cmulti.copy()
                k = cmulti[d] + step
                if periodic[d]:
                    moved[d] = np.mod(k, n_c)
                    cn[:, col] = lookup[np.ravel_multi_index(moved, coarse_shape)]
                else:
                    ok = (k >= 0) & (k < n_c)
                    moved[d] = np.clip(k, 0, n_c - 1)
                    cn[:, col] = np.where(ok, lookup[np.ravel_multi_index(moved, coarse_shape)], -1)
        self.agg = agg
        self.coarse_nbr = cn
        self.coarse_shape = coarse_shape
        self.coarse_multi = cmulti
        self.n_coarse = int(used.size)
        self.factors = factors


class Hierarchy:
    """The aggregation levels for one free-state pattern (reused across policies)."""

    def __init__(self, chain: MarkovChain, free: np.ndarray, coarsest: int = COARSEST):
        self.levels: list[Aggregation] = []
        shape, multi, cells = chain.shape, np.indices(chain.shape).reshape(len(chain.shape), -1), free
        while True:
            n_cells = int(cells.sum())
            if n_cells <= coarsest:
                break
            agg = Aggregation(shape, chain.periodic, multi, cells)
            if agg.n_coarse >= n_cells:  # nothing left to coarsen
                break
            self.levels.append(agg)
            shape, multi = agg.coarse_shape, agg.coarse_multi
            cells = np.ones(agg.n_coarse, dtype=bool)
            if all(n <= 1 for n in shape):
                break


def _coarsen(agg: Aggregation, weights, nbr, diag):
    """Galerkin coarse operator, in the same (weights, neighbours, diagonal) form."""
    J = nbr.shape[1]
    entries = np.zeros((agg.n_coarse, 1 + J))
    kernels.coarse_entries(weights, nbr, diag, agg.agg, agg.coarse_nbr, entries)
    cn = agg.coarse_nbr
    missing = cn < 0
    c_nbr = np.where(missing, np.arange(agg.n_coarse)[:, None], cn)
    c_weights = np.where(missing, 0.0, -entries[:, 1:])
    return np.ascontiguousarray(c_weights), np.ascontiguousarray(c_nbr), entries[:, 0].copy()


def _as_csc(weights, nbr, diag):
    n, J = weights.shape
    rows = np.repeat(np.arange(n), J)
    off = sp.csr_matrix((-weights.ravel(), (rows, nbr.ravel())), shape=(n, n))
    return (off + sp.diags(diag)).tocsc()


class PolicySystem:
    """Scaled linear system of one policy, with its multigrid preconditioner, ready to solve."""

    def __init__(self, chain: MarkovChain, policy: np.ndarray, free: np.ndarray,
                 boundary: np.ndarray, cost_dt: np.ndarray, discount: float,
                 hierarchy: Hierarchy | None):
        n, J = chain.n_states, chain.neighbours.shape[1]
        self.free = free
        self.boundary = boundary
        weights = np.empty((n, J))
        diag = np.empty(n)
        self.rhs = np.empty(n)
        kernels.policy_system(policy.astype(np.int64), chain.prob, chain.neighbours, chain.dt,
                              cost_dt, discount, free, boundary, weights, diag, self.rhs)
        # level 0 is the fine system; level k+1 the Galerkin operator of aggregation k
        self.ops = [(weights, chain.neighbours, diag)]
        self.aggs = hierarchy.levels if hierarchy is not None else []
        for agg in self.aggs:
            self.ops.append(_coarsen(agg, *self.ops[-1]))
        self.coarse_lu = splu(_as_csc(*self.ops[-1])) if self.aggs else None

    def apply(self, x: np.ndarray, out: np.ndarray | None = None, level: int = 0) -> np.ndarray:
        w, nbr, d = self.ops[level]
        out = np.empty_like(x) if out is None else out
        kernels.matvec(w, nbr, d, x, out)
        return out

    def _cycle(self, level: int, b: np.ndarray) -> np.ndarray:
        if level == len(self.aggs):
            if self.coarse_lu is None:  # single level: Gauss-Seidel only
                z = np.zeros_like(b)
                w, nbr, d = self.ops[level]
                kernels.gs_sweep(w, nbr, d, b, z, True)
                kernels.gs_sweep(w, nbr, d, b, z, False)
                return z
            return self.coarse_lu.solve(b)
        w, nbr, d = self.ops[level]
        agg = self.aggs[level]
        z = np.zeros_like(b)
        kernels.gs_sweep(w, nbr, d, b, z, True)
        res = b - self.apply(z, level=level)
        rc = np.empty(agg.n_coarse)
        kernels.restrict(agg.agg, res, agg.n_coarse, rc)
        kernels.prolong_add(agg.agg, self._cycle(level + 1, rc), z)
        kernels.gs_sweep(w, nbr, d, b, z, False)
        return z

    def precondition(self, r: np.ndarray) -> np.ndarray:
        return self._cycle(0, r)

    def residual(self, x: np.ndarray) -> np.ndarray:
        return self.rhs - self.apply(x)

    def solve(self, x0: np.ndarray | None, tol: float, maxiter: int,
              progress: Progress = NO_PROGRESS, restart: int = 30) -> tuple[np.ndarray, LinearSolveInfo]:
        """Solve to ``max |residual| <= tol`` (cost per unit time). Returns the solution with the fixed
        values put back, and the solve info."""
        start = time.perf_counter()
        n = self.rhs.shape[0]
        x = np.zeros(n) if x0 is None else np.where(self.free, x0, 0.0)
        basis = np.empty((restart + 1, n))
        iterations = 0
        res = self.residual(x)
        rnorm = float(np.abs(res).max())
        message = ""
        factor = 0.5
        stalled = 0
        while rnorm > tol and iterations < maxiter:
            r2 = float(np.linalg.norm(res))
            # One restart cycle aimed at the max-norm target (the 2-norm bounds the max-norm from
            # above, so the aim starts loose and tightens 10x whenever the true max-norm is missed).
            target = min(0.5, factor * tol / max(rnorm, 1e-300)) * r2
            dx, used, estimate = gmres_cycle(self.apply, self.precondition, res, basis,
                                             target, min(restart, maxiter - iterations))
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
            stalled = stalled + 1 if float(np.linalg.norm(res)) > 0.99 * r2 else 0
            if stalled >= 2:
                message = "GMRES stagnated (the residual's 2-norm fell by < 1% in two cycles)"
                break
        converged = rnorm <= tol
        if not converged and not message:
            message = f"stopped after {iterations} Krylov iterations"
        solution = np.where(self.free, x, self.boundary)
        return solution, LinearSolveInfo(iterations, rnorm, converged,
                                         time.perf_counter() - start, message)


def gmres_cycle(apply, precondition, r0: np.ndarray, basis: np.ndarray, target: float,
                steps: int) -> tuple[np.ndarray, int, float]:
    """One cycle of right-preconditioned GMRES for ``A dx = r0`` from ``dx = 0``.

    Right preconditioning makes the Givens estimate the true residual 2-norm of the unpreconditioned
    system. Classical Gram-Schmidt runs as two matrix-vector products over the stored basis (BLAS),
    repeated once when cancellation shows (Kahan-Parlett), which keeps the per-iteration overhead to
    the memory traffic of the basis. Returns ``dx``, the iterations used and the final residual estimate.
    """
    beta = float(np.linalg.norm(r0))
    if beta == 0.0:
        return np.zeros_like(r0), 0, 0.0
    H = np.zeros((steps + 1, steps))
    cs = np.zeros(steps)
    sn = np.zeros(steps)
    g = np.zeros(steps + 1)
    g[0] = beta
    basis[0] = r0 / beta
    k = 0
    estimate = beta
    while k < steps:
        w = apply(precondition(basis[k]))
        V = basis[: k + 1]
        before = float(np.linalg.norm(w))
        h = V @ w
        w -= h @ V
        hn = float(np.linalg.norm(w))
        if hn < 0.7 * before:  # cancellation: orthogonalise once more ("twice is enough")
            h2 = V @ w
            w -= h2 @ V
            h += h2
            hn = float(np.linalg.norm(w))
        H[: k + 1, k] = h
        H[k + 1, k] = hn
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
        if estimate <= target or hn == 0.0:
            break
        basis[k] = w / hn
    y = np.linalg.solve(np.triu(H[:k, :k]) + np.diag(np.where(np.diag(H[:k, :k]) == 0, 1.0, 0.0)),
                        g[:k])
    return precondition(y @ basis[:k]), k, estimate
