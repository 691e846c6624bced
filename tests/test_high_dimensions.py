"""Segments above 3-D: the whole pipeline (chain, HJB, Kolmogorov) on 4-D and 5-D grids.

References: the 1-D closed form of the Brownian exit time, which holds on any number of decoupled
axes; the first-order convergence of the upwind chain, fitted over two grids; the 1-D chain itself
(the decoupled axes change when the chain jumps, not where along x0 nor how long each x0 jump takes
on average, so U on every grid equals the 1-D chain's U at the same h); and Gauss-Seidel value
iteration on the same chain.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from occtoolbox import SolveOptions, build_chain, get_solver, solve_segment

from reference_problems import brownian_exact, brownian_exit_nd


def _max_error(ndim: int, n: int) -> tuple[float, float]:
    problem = brownian_exit_nd(ndim, n)
    controller, hjb, bk = solve_segment(problem)
    assert hjb.success and bk.success
    x = problem.coordinates
    h = problem.grid.axes[0].step
    return h, float(np.abs(controller.expected_time(x) - brownian_exact(x[0])).max())


def test_first_order_convergence_to_the_closed_form_in_4d():
    """U against the closed form on two 4-D grids (h halved): the fitted order of the upwind chain is
    1, as in 1-D."""
    (h1, e1), (h2, e2) = (_max_error(4, n) for n in (9, 17))
    order = math.log(e1 / e2) / math.log(h1 / h2)
    assert 0.75 <= order <= 1.25, (e1, e2, order)


@pytest.mark.parametrize("ndim, n", [(4, 9), (5, 7), (6, 6)])
def test_every_dimension_gives_the_1d_chain(ndim, n):
    """U on a 4-, 5- or 6-D grid equals the 1-D chain's U at the same h, state by state."""
    tight = SolveOptions(tol=1e-10, max_iterations=20_000)
    one, _, _ = solve_segment(brownian_exit_nd(1, n), options=tight, bk_options=tight)
    problem = brownian_exit_nd(ndim, n)
    many, hjb, bk = solve_segment(problem, options=tight, bk_options=tight)
    assert hjb.success and bk.success
    x = problem.coordinates
    expected = one.expected_time(x[:1])
    np.testing.assert_allclose(many.expected_time(x), expected, rtol=1e-7, atol=1e-7)


def test_policy_iteration_equals_value_iteration_in_4d():
    """mca-pi against Gauss-Seidel mca-vi on one 4-D chain: the same values to the tolerance."""
    problem = brownian_exit_nd(4, 9)
    chain = build_chain(problem)
    options = SolveOptions(tol=1e-9, max_iterations=20_000)
    pi = get_solver("mca-pi").solve(problem, chain, options=options)
    vi = get_solver("mca-vi").solve(problem, chain, options=options)
    assert pi.success and vi.success
    np.testing.assert_allclose(pi.value, vi.value, atol=1e-6)
    assert (np.asarray(pi.policy)[chain.free_mask()] == 2).all()  # u = u_max everywhere
