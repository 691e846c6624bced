"""The fixed-policy linear solver: line smoother, parallel blocks and GMRES against direct solves."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from occtoolbox import build_chain
from occtoolbox.solvers import kernels
from occtoolbox.solvers.linear import Hierarchy, LineSmoother, PolicySystem, smoother_blocks


def grid_stencil(shape, periodic, rng, line_only=False, shift=0.05):
    """A random diagonally dominant M-matrix ``diag*x - W x`` with a 2*ndim-point stencil."""
    n, ndim = int(np.prod(shape)), len(shape)
    multi = np.indices(shape).reshape(ndim, -1)
    nbr = np.empty((n, 2 * ndim), dtype=np.int32)
    weights = rng.uniform(0.1, 1.0, (n, 2 * ndim))
    for d in range(ndim):
        for col, step in ((2 * d, 1), (2 * d + 1, -1)):
            moved = multi.copy()
            k = multi[d] + step
            wall = (k < 0) | (k >= shape[d])
            moved[d] = np.mod(k, shape[d]) if periodic[d] else np.clip(k, 0, shape[d] - 1)
            nbr[:, col] = np.ravel_multi_index(moved, shape)
            if not periodic[d]:
                weights[wall, col] = 0.0
            if line_only and d != ndim - 1:
                weights[:, col] = 0.0
    diag = weights.sum(axis=1) + shift
    return weights, nbr, diag


def dense(weights, nbr, diag):
    n, J = weights.shape
    A = np.diag(diag).astype(float)
    for j in range(J):
        np.subtract.at(A, (np.arange(n), nbr[:, j]), weights[:, j])
    return A


@pytest.mark.parametrize("periodic", [True, False])
def test_line_sweep_solves_decoupled_lines_exactly(periodic):
    """With couplings only along the line axis, one line sweep is a direct solve (Thomas, and
    Sherman-Morrison for the periodic wrap)."""
    rng = np.random.default_rng(0)
    shape = (6, 9)
    weights, nbr, diag = grid_stencil(shape, (False, periodic), rng, line_only=True)
    b = rng.normal(size=weights.shape[0])
    x = np.zeros_like(b)
    LineSmoother(weights, nbr, diag, shape, 1, None).sweep(weights, nbr, b, x, True)
    np.testing.assert_allclose(x, np.linalg.solve(dense(weights, nbr, diag), b), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("forward", [True, False])
def test_line_sweep_is_block_gauss_seidel(forward):
    """With couplings across lines, the line processed last has zero residual after the sweep, and
    repeated sweeps converge to the direct solution."""
    rng = np.random.default_rng(1)
    shape = (5, 4, 7)
    weights, nbr, diag = grid_stencil(shape, (False, True, True), rng, shift=1.0)
    b = rng.normal(size=weights.shape[0])
    smoother = LineSmoother(weights, nbr, diag, shape, 2, None)
    x = np.zeros_like(b)
    smoother.sweep(weights, nbr, b, x, forward)
    A = dense(weights, nbr, diag)
    last = slice(weights.shape[0] - 7, None) if forward else slice(0, 7)
    np.testing.assert_allclose((b - A @ x)[last], 0.0, atol=1e-12)
    for _ in range(60):
        smoother.sweep(weights, nbr, b, x, forward)
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-10, atol=1e-10)


def test_smoother_blocks_refuse_far_neighbours():
    """Parallel blocks are only valid when neighbours lie in the same or an adjacent block."""
    first = np.repeat(np.arange(40), 1000)
    near = np.stack([np.clip(np.arange(40_000) + 1000, 0, 39_999)] * 2, axis=1)
    assert smoother_blocks(first, 40, near) is not None
    far = np.stack([np.mod(np.arange(40_000) + 20_000, 40_000)] * 2, axis=1)
    assert smoother_blocks(first, 40, far) is None


def assembled(system):
    w, nbr, d = system.ops[0]
    n, J = w.shape
    rows = np.repeat(np.arange(n), J)
    return (sp.diags(d) - sp.csr_matrix((w.ravel(), (rows, nbr.ravel())), shape=(n, n))).tocsc()


def test_gmres_matches_direct_solve(small_intercept_controller, small_intercept):
    """The preconditioned GMRES solution of the Kolmogorov system equals SuperLU's to its bound."""
    chain = build_chain(small_intercept)
    free = chain.free_mask(hjb=False)
    policy = small_intercept_controller.policy_grid.ravel()
    system = PolicySystem(chain, policy, free, np.zeros(chain.n_states), chain.dt, 0.0,
                          Hierarchy(chain, free))
    U, info = system.solve(None, 1e-10, 500)
    assert info.converged
    exact = spsolve(assembled(system), system.rhs)
    # |U - U*| <= A^-1 |r| <= rho U* (A^-1 >= 0), plus SuperLU's own rounding
    assert np.abs(U - exact).max() <= (info.residual + 1e-12) * exact.max()


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 threads")
def test_parallel_solve_is_deterministic():
    """The two-colour block smoothers and the chunked Gram-Schmidt reductions give bitwise-equal
    solutions at 1 and 2 threads, on a grid large enough (23,040 states) to use the parallel paths."""
    from occtoolbox import SolveOptions, get_solver

    from reference_problems import coarse_intercept

    problem = coarse_intercept(40, "parallel_check")
    chain = build_chain(problem)
    hierarchy = Hierarchy(chain, chain.free_mask(hjb=True))
    assert hierarchy.blocks[0] is not None and kernels.CHUNK < chain.n_states
    before = numba.get_num_threads()
    out = []
    try:
        for threads in (1, 2, 2):
            numba.set_num_threads(threads)
            hjb = get_solver("mca-pi").solve(problem, options=SolveOptions(tol=1e-6))
            bk = get_solver("kolmogorov").solve(problem, policy=hjb.policy)
            out.append((hjb.value, hjb.policy, bk.value))
    finally:
        numba.set_num_threads(before)
    for other in out[1:]:
        for a, b in zip(out[0], other, strict=True):
            np.testing.assert_array_equal(a, b)
