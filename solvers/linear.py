"""Fixed-policy linear systems of the chain, solved by GMRES with a two-level preconditioner.

The system of a policy is ``(beta - L_pi) x = c`` on the free states, with ``L_pi`` the chain's
generator (rows of ``I - P`` divided by the holding time). Its slow error modes are smooth and
nearly constant (see the speed issue), which local Gauss-Seidel sweeps remove slowly and a coarse
correction on block aggregates removes at once. The preconditioner is therefore: forward Gauss-Seidel,
aggregation coarse-grid correction with the Galerkin operator ``Z^T A Z`` (solved by sparse LU), and
backward Gauss-Seidel. GMRES runs on top, and the stopping rule checks the true residual in the
max-norm, computed here, not the Krylov estimate.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import LinearOperator, gmres, splu

from occtoolbox.chain import MarkovChain
from occtoolbox.progress import NO_PROGRESS, Progress

from . import kernels

#: Coarse grids are kept at or below this many aggregates (sparse LU stays cheap).
MAX_COARSE = 12_000


@dataclass
class LinearSolveInfo:
    iterations: int
    residual: float
    converged: bool
    seconds: float
    message: str


def aggregate_factors(shape: tuple[int, ...], max_coarse: int = MAX_COARSE) -> tuple[int, ...]:
    """Smallest equal-ish block sizes whose coarse grid has at most ``max_coarse`` cells."""
    factors = [1] * len(shape)
    while math.prod(-(-n // f) for n, f in zip(shape, factors, strict=True)) > max_coarse:
        # grow the factor of the axis with the most coarse cells
        d = max(range(len(shape)), key=lambda i: -(-shape[i] // factors[i]))
        factors[d] *= 2
    return tuple(factors)


class Aggregation:
    """Block aggregates of the free states and their coarse neighbour table."""

    def __init__(self, chain: MarkovChain, free: np.ndarray, factors: tuple[int, ...] | None = None):
        shape = chain.shape
        factors = factors or aggregate_factors(shape)
        coarse_shape = tuple(-(-n // f) for n, f in zip(shape, factors, strict=True))
        idx = np.indices(shape).reshape(len(shape), -1)
        cidx = idx // np.array(factors)[:, None]
        raw = np.ravel_multi_index(cidx, coarse_shape)
        raw = np.where(free, raw, -1)
        used, compressed = np.unique(raw[raw >= 0], return_inverse=True)
        agg = np.full(chain.n_states, -1, dtype=np.int64)
        agg[raw >= 0] = compressed
        lookup = np.full(math.prod(coarse_shape), -1, dtype=np.int64)
        lookup[used] = np.arange(used.size)
        cmulti = np.array(np.unravel_index(used, coarse_shape))
        cn = np.empty((used.size, 2 * len(shape)), dtype=np.int64)
        for d, n_c in enumerate(coarse_shape):
            for col, step in ((2 * d, 1), (2 * d + 1, -1)):
                moved = cmulti.copy()
                k = cmulti[d] + step
                if chain.periodic[d]:
                    moved[d] = np.mod(k, n_c)
                    cn[:, col] = lookup[np.ravel_multi_index(moved, coarse_shape)]
                else:
                    ok = (k >= 0) & (k < n_c)
                    moved[d] = np.clip(k, 0, n_c - 1)
                    cn[:, col] = np.where(ok, lookup[np.ravel_multi_index(moved, coarse_shape)], -1)
        self.agg = agg
        self.coarse_nbr = cn
        self.n_coarse = int(used.size)
        self.factors = factors

    def coarse_matrix(self, weights, nbr, diag) -> sp.csr_matrix:
        J = nbr.shape[1]
        entries = np.zeros((self.n_coarse, 1 + J))
        kernels.coarse_entries(weights, nbr, diag, self.agg, self.coarse_nbr, entries)
        rows = np.repeat(np.arange(self.n_coarse), 1 + J)
        cols = np.concatenate([np.arange(self.n_coarse)[:, None], self.coarse_nbr], axis=1).ravel()
        data = entries.ravel()
        keep = (cols >= 0) & (data != 0)
        return sp.csr_matrix((data[keep], (rows[keep], cols[keep])),
                             shape=(self.n_coarse, self.n_coarse))


class PolicySystem:
    """Scaled linear system of one policy, with its preconditioner, ready to solve."""

    def __init__(self, chain: MarkovChain, policy: np.ndarray, free: np.ndarray,
                 boundary: np.ndarray, cost_dt: np.ndarray, discount: float,
                 aggregation: Aggregation | None):
        n, J = chain.n_states, chain.neighbours.shape[1]
        self.chain = chain
        self.free = free
        self.boundary = boundary
        self.weights = np.empty((n, J))
        self.diag = np.empty(n)
        self.rhs = np.empty(n)
        kernels.policy_system(policy.astype(np.int64), chain.prob, chain.neighbours, chain.dt,
                              cost_dt, discount, free, boundary, self.weights, self.diag, self.rhs)
        self.aggregation = aggregation
        self.coarse_lu = None
        if aggregation is not None and aggregation.n_coarse > 0:
            Ac = aggregation.coarse_matrix(self.weights, chain.neighbours, self.diag).tocsc()
            self.coarse_lu = splu(Ac)
        self._work = np.empty(n)
        self._coarse_r = np.empty(max(1, aggregation.n_coarse if aggregation else 1))

    def apply(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        out = np.empty_like(x) if out is None else out
        kernels.matvec(self.weights, self.chain.neighbours, self.diag, x, out)
        return out

    def precondition(self, r: np.ndarray) -> np.ndarray:
        """Two-level cycle for ``A z = r`` from ``z = 0`` (a fixed linear map of r)."""
        nbr = self.chain.neighbours
        z = np.zeros_like(r)
        kernels.gs_sweep(self.weights, nbr, self.diag, r, z, True)
        if self.coarse_lu is not None:
            res = r - self.apply(z, self._work)
            kernels.restrict(self.aggregation.agg, res, self.aggregation.n_coarse, self._coarse_r)
            zc = self.coarse_lu.solve(self._coarse_r)
            kernels.prolong_add(self.aggregation.agg, zc, z)
        kernels.gs_sweep(self.weights, nbr, self.diag, r, z, False)
        return z

    def residual(self, x: np.ndarray) -> np.ndarray:
        return self.rhs - self.apply(x)

    def solve(self, x0: np.ndarray | None, tol: float, maxiter: int,
              progress: Progress = NO_PROGRESS, restart: int = 40) -> tuple[np.ndarray, LinearSolveInfo]:
        """Solve to ``max |residual| <= tol`` (cost per unit time). Returns the free-state solution
        with fixed values added back, and the solve info."""
        start = time.perf_counter()
        n = self.rhs.shape[0]
        x = np.zeros(n) if x0 is None else np.where(self.free, x0, 0.0)
        A = LinearOperator((n, n), matvec=self.apply, dtype=float)
        M = LinearOperator((n, n), matvec=self.precondition, dtype=float)
        iterations = 0
        res = self.residual(x)
        rnorm = float(np.abs(res).max())
        message = ""
        while rnorm > tol and iterations < maxiter:
            count = [0]

            def callback(_, count=count):
                count[0] += 1

            bnorm = float(np.linalg.norm(res))
            # Ask GMRES for a 2-norm reduction that implies the max-norm target, then verify.
            rtol = min(0.5, 0.5 * tol / max(rnorm, 1e-300))
            dx, info = gmres(A, res, rtol=rtol, atol=0.0, restart=restart,
                             maxiter=max(1, min(maxiter - iterations, 200) // restart + 1), M=M,
                             callback=callback, callback_type="pr_norm")
            if not np.all(np.isfinite(dx)):
                message = "GMRES produced non-finite values; the policy may never reach the target"
                break
            iterations += max(count[0], 1)
            x += dx
            res = self.residual(x)
            new = float(np.abs(res).max())
            progress.update(iterations, new)
            if new > 0.9 * rnorm and bnorm > 0 and info != 0:
                rnorm = new
                message = f"GMRES stagnated (info={info})"
                break
            rnorm = new
        converged = rnorm <= tol
        if not converged and not message:
            message = f"stopped after {iterations} Krylov iterations"
        solution = np.where(self.free, x, self.boundary)
        return solution, LinearSolveInfo(iterations, rnorm, converged,
                                         time.perf_counter() - start, message)
