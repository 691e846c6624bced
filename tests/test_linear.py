"""The fixed-policy linear solver: line smoother, parallel blocks and GMRES against direct solves."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from occtoolbox import build_chain
from occtoolbox.solvers import kernels
from occtoolbox.solvers.linear import (
    Hierarchy,
    LineSmoother,
    PolicySystem,
    compact_pays,
    smoother_blocks,
)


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


@pytest.mark.parametrize("axis", [1, 2])
def test_compact_line_sweep_equals_the_lean_one_to_the_bit(axis):
    """The compact rows of the off-line couplings (the default) give the same sweeps, bit for bit,
    as reading the level's whole stencil, walls that couple a state to itself included."""
    rng = np.random.default_rng(2)
    shape = (6, 8, 10)
    weights, nbr, diag = grid_stencil(shape, (False, True, False), rng, shift=0.5)
    walls = nbr == np.arange(nbr.shape[0])[:, None]
    weights[walls] = rng.uniform(0.1, 1.0, int(walls.sum()))  # reflecting walls: self-couplings
    diag = weights.sum(axis=1) + 0.5
    b = rng.normal(size=weights.shape[0])
    blocks = smoother_blocks(np.indices(shape).reshape(3, -1)[0], shape[0], nbr)
    compact = LineSmoother(weights, nbr, diag, shape, axis, blocks)
    lean = LineSmoother(weights, nbr, diag, shape, axis, blocks, compact=False)
    assert compact.rows is not None and lean.rows is None
    x_compact, x_lean = np.zeros_like(b), np.zeros_like(b)
    for forward in (True, False, True, False):
        compact.sweep(weights, nbr, b, x_compact, forward)
        lean.sweep(weights, nbr, b, x_lean, forward)
        assert np.array_equal(x_compact, x_lean)
    A = dense(weights, nbr, diag)
    assert np.abs(b - A @ x_compact).max() < 0.5 * np.abs(b).max()  # and it does smooth


def test_compact_rows_only_where_a_row_fills_whole_cache_lines():
    """2-D, 3-D and 5-D stencils (2, 4, 8 couplings off the line) get compact rows; a 4-D one (6
    of them, which straddle cache lines and swept 1.4 times slower) reads its stencil."""
    assert [compact_pays(2 * ndim) for ndim in (1, 2, 3, 4, 5, 6)] == [
        False, True, True, False, True, False]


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


# ------------------------------------------------------------ multigrid for wide stencils
def wide_stencil(shape, periodic, rng, reach=3, J=9):
    """A random M-matrix whose jumps reach up to ``reach`` cells along every axis (as the
    semi-Lagrangian chain's do), a few of them of weight 0, with some cells fixed."""
    n, ndim = int(np.prod(shape)), len(shape)
    multi = np.indices(shape).reshape(ndim, -1)
    nbr = np.empty((n, J), dtype=np.int64)
    for j in range(J):
        moved = multi + rng.integers(-reach, reach + 1, (ndim, n))
        for d in range(ndim):
            moved[d] = np.mod(moved[d], shape[d]) if periodic[d] else np.clip(moved[d], 0,
                                                                                shape[d] - 1)
        nbr[:, j] = np.ravel_multi_index(moved, shape)
    weights = rng.uniform(0.1, 1.0, (n, J)) * (rng.random((n, J)) > 0.1)
    free = rng.random(n) > 0.05
    diag = weights.sum(axis=1) + 0.01
    weights[~free], diag[~free] = 0.0, 1.0  # fixed cells: identity rows
    return weights, nbr, diag, free


@pytest.mark.parametrize("periodic", [(True, False, True), (False, False, False)])
def test_wide_galerkin_operator_is_the_aggregation_product(periodic):
    """The coarse operator of a wide stencil equals Z^T A Z over the free cells, Z the block
    aggregation, computed by scipy; coarse cells without a free fine cell are identity rows."""
    from occtoolbox.solvers.linear import Aggregation, _galerkin_wide

    rng = np.random.default_rng(5)
    shape = (9, 8, 7)
    weights, nbr, diag, free = wide_stencil(shape, periodic, rng)
    n = weights.shape[0]
    agg = Aggregation(shape, periodic, np.indices(shape).reshape(3, -1), free)
    c_weights, c_nbr, c_diag = _galerkin_wide(agg, np.array(periodic), weights, nbr, diag)
    A = sp.csr_matrix(dense(weights, nbr, diag))
    keep = np.flatnonzero(free)
    Z = sp.csr_matrix((np.ones(keep.size), (keep, agg.agg[keep])), shape=(n, agg.n_coarse))
    mask = sp.diags(free.astype(float))
    expected = (Z.T @ (mask @ A @ mask) @ Z).toarray()
    inactive = ~agg.active
    expected[inactive, inactive] = 1.0
    np.testing.assert_allclose(dense(c_weights, c_nbr, c_diag), expected, rtol=1e-12, atol=1e-12)


def test_semi_lagrangian_systems_get_a_multigrid_that_changes_nothing_but_the_iterations(monkeypatch):
    """U of one policy on the semi-Lagrangian chain, with the wide multigrid and with Gauss-Seidel
    alone: the same to within the stopping tolerance, in fewer GMRES iterations."""
    import tomllib

    from occtoolbox import SolveOptions, get_solver, problem_from_dict
    from occtoolbox.solvers import linear

    from reference_problems import coarse_intercept_text

    data = tomllib.loads(coarse_intercept_text().replace('accuracy = "fast"', 'accuracy = "accurate"'))
    data["solver"]["bk"] = "kolmogorov"
    data["solver"].pop("bk_margin", None)
    problem = problem_from_dict(data, "coarse-sl")
    assert problem.scheme.name == "semi-lagrangian"
    chain = build_chain(problem)
    policy = get_solver("mca-pi").solve(problem, chain, options=SolveOptions(tol=1e-6)).policy
    solve = get_solver("kolmogorov").solve
    tol = 1e-9
    with_mg = solve(problem, policy, chain, options=SolveOptions(tol=tol))
    monkeypatch.setattr(linear, "WIDE_MULTIGRID", False)
    without = solve(problem, policy, chain, options=SolveOptions(tol=tol))
    assert with_mg.success and without.success
    scale = float(np.max(without.value))
    assert np.max(np.abs(with_mg.value - without.value)) <= 4 * tol * scale
    assert with_mg.iterations < without.iterations
