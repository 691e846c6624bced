"""``kolmogorov-richardson``: U of a fixed policy from the problem's grid and the refined grid.

References: the chain of every control built by build_chain (for the one-policy chain on the refined
grid), the closed form of the Brownian exit time (for the extrapolation's order).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from occtoolbox import ArgumentError, DimensionError, SolveOptions, build_chain, get_solver, problem_from_dict
from occtoolbox.chains.chain import policy_chain
from occtoolbox.definition.problem_file import read_toml
from occtoolbox.problems import path

from reference_problems import SEMI_LAGRANGIAN, brownian_exit, coarse_intercept


@pytest.mark.parametrize("scheme", ["upwind", "semi-lagrangian"])
def test_policy_chain_equals_the_rows_of_the_full_chain(scheme):
    """The chain of the constant law u = u_k equals control k's part of build_chain, bit for bit."""
    problem = coarse_intercept(12, "policy chain", 30)
    if scheme != "upwind":
        problem = problem.with_(scheme=SEMI_LAGRANGIAN)
    full = build_chain(problem)
    for k in range(problem.controls.size):
        controls = np.repeat(problem.controls.values[k][:, None], problem.grid.size, axis=1)
        one = policy_chain(problem, controls)
        np.testing.assert_array_equal(one.prob[:, 0], full.prob[:, k])
        np.testing.assert_array_equal(one.dt[:, 0], full.dt[:, k])
        np.testing.assert_array_equal(one.control_neighbours(0), full.control_neighbours(k))
        np.testing.assert_array_equal(one.status, full.status)


def _one_control_brownian(n: int):
    data = read_toml(path("brownian_exit_1d.toml"))
    data["axis"][0]["n"] = n
    data["control"][0].update(lo=0.5, hi=0.5, n=1)  # u = u_max: U is the closed form
    return problem_from_dict(data)


def test_extrapolation_is_second_order_on_the_brownian_exit():
    """Upwind chain, the closed-form exit time: U(h) converges at order 1, 2 U(h/2) - U(h) at 2."""
    exact = lambda x: (2 - x) - (np.exp(-2 * x) - np.exp(-4)) / 2  # noqa: E731
    errors = {}
    for n in (21, 41, 81):
        problem = _one_control_brownian(n)
        chain = build_chain(problem)
        policy = np.zeros(n, dtype=np.int64)
        tight = SolveOptions(tol=1e-11)
        plain = get_solver("kolmogorov").solve(problem, policy, chain, options=tight)
        extrapolated = get_solver("kolmogorov-richardson").solve(problem, policy, chain,
                                                                 options=tight)
        assert plain.success and extrapolated.success, extrapolated.message
        x = problem.coordinates[0]
        errors[n] = (np.abs(plain.value - exact(x)).max(), np.abs(extrapolated.value - exact(x)).max())
        assert extrapolated.info["refined_states"] == 2 * n - 1
    plain_order = math.log2(errors[41][0] / errors[81][0])
    extrapolated_order = math.log2(errors[41][1] / errors[81][1])
    assert 0.8 <= plain_order <= 1.2 and extrapolated_order >= 1.8, errors
    assert errors[41][1] <= errors[41][0] / 10


def test_policy_chain_refuses_controls_of_the_wrong_shape():
    problem = _one_control_brownian(21)
    with pytest.raises(DimensionError, match=r"controls must have shape \(1, 21\), got \(1, 20\)"):
        policy_chain(problem, np.zeros((1, 20)))


def test_needs_expression_dynamics():
    problem = brownian_exit(21)  # Python callables
    solver = get_solver("kolmogorov-richardson")
    ok, why = solver.can_solve(problem)
    assert not ok and "expressions" in why
    with pytest.raises(ArgumentError, match=r"expressions.*bk = 'kolmogorov'"):
        solver.solve(problem, np.zeros(21, dtype=np.int64))


def test_the_kolmogorov_backend_enters_the_hash_only_when_it_is_not_the_default():
    """A cached controller solved with one Kolmogorov backend is not served for the other."""
    data = read_toml(path("brownian_exit_1d.toml"))
    default = problem_from_dict(data)
    data.setdefault("solver", {})["bk"] = "kolmogorov"
    assert problem_from_dict(data).hash == default.hash
    data["solver"]["bk"] = "kolmogorov-richardson"
    assert problem_from_dict(data).hash != default.hash


def test_uncertain_states_are_those_whose_two_grids_disagree():
    """The flag: |U(h/2) - U(h)| above 10% of U(h/2) and 1% of max U, free states only; and the
    Chebyshev distance in cells from the target box, periodic axes wrapped."""
    from occtoolbox.solvers.kolmogorov import _cells_from_target, _uncertain

    problem = coarse_intercept(12, "uncertain", 30)
    n = problem.grid.size
    fine = np.full(n, 100.0)
    coarse = fine.copy()
    free = np.flatnonzero(~(problem.target_mask | problem.avoid_mask))
    coarse[free[:5]] = 115.0  # 15%: flagged
    coarse[free[5:10]] = 105.0  # 5%: not flagged
    blocked = np.flatnonzero(problem.avoid_mask)[:3]
    coarse[blocked] = 200.0  # not free: never flagged
    mask = _uncertain(problem, fine, coarse)
    assert set(np.flatnonzero(mask)) == set(free[:5])
    small = fine * 1e-3  # 15% of a U that is 1e-3 of max U elsewhere: below 1% of max U
    small[0] = 100.0
    assert not _uncertain(problem, small, small * 1.15)[1:].any()
    target = np.zeros(n, dtype=bool)
    target[np.flatnonzero(problem.target_mask)[:1]] = True
    assert _cells_from_target(problem, target) == 0
    x, grid = problem.coordinates, problem.grid
    r, phi, alpha = (grid.index(name) for name in ("r", "phi", "alpha"))
    on_box = (np.abs(x[phi]) < 0.1) & (np.abs(x[alpha]) < 0.1)  # phi = alpha = 0: inside in both
    # r = 59.27: (59.27 - 15) / 18.09 = 2.45 cells above the box's r face
    assert _cells_from_target(problem, on_box & np.isclose(x[r], 5 + 3 * grid.steps[r])) == 3
    # phi = -pi at r = 5: 5 cells of pi/6 from the face at -pi/6, across the wrap as well
    assert _cells_from_target(problem, np.isclose(x[r], 5.0) & np.isclose(x[phi], -np.pi)
                              & (np.abs(x[alpha]) < 0.1)) == 5


def _switching_line():
    """x' = -u to a target at x <= 0.05, on 11 nodes of [0, 1], u in {0.5, 1}, no noise."""
    return problem_from_dict({
        "name": "switching line", "axis": [{"name": "x", "lo": 0.0, "hi": 1.0, "n": 11}],
        "control": [{"name": "u", "lo": 0.5, "hi": 1.0, "n": 2}], "drift": {"x": "-u"},
        "target": {"x": [0.0, 0.05]}, "costs": {"running": 1, "penalty": 0},
        "scheme": {"name": "semi-lagrangian", "courant": 1.5}})


def test_the_flown_chain_switches_control_where_its_path_crosses_into_another_cell():
    """The policy u = 1 at x <= 0.3 and u = 0.5 beyond, flown with nearest lookup, switches at
    x = 0.35. From the node x = 0.4 the chain's step (0.3 time, courant 1.5 cells at u = 0.5) runs
    at 0.5 to x = 0.35, then at 1 for 0.2: it ends at 0.15, not at 0.25 where holding the node's
    control would end it. The chain follows it by the midpoint rule in 4 substeps of 0.075, each
    reading the control at its midpoint: 0.4 -> 0.3625 -> 0.2875 -> 0.2125 -> 0.1375 (worked by
    hand; the exact path ends at 0.15)."""
    from occtoolbox.solvers.kolmogorov import FlownLookup, flown_chain

    problem = _switching_line()
    x = problem.coordinates[0]
    policy = np.where(x <= 0.3 + 1e-9, 1, 0)
    lookup = FlownLookup(problem, policy)
    np.testing.assert_array_equal(lookup(problem.coordinates)[0], np.where(x <= 0.3 + 1e-9, 1.0, 0.5))
    np.testing.assert_array_equal(lookup(np.array([[0.349, 0.351, 1.7]]))[0], [1.0, 0.5, 0.5])
    _, chain = flown_chain(problem, policy, problem.grid)
    node = 4  # x = 0.4
    row = chain.prob[node, 0]
    ends = x[chain.neighbours[node, 0]]
    assert math.isclose(row.sum(), 1.0)
    assert math.isclose(chain.dt[node, 0], 0.3)
    assert math.isclose(float(row @ ends), 0.1375)
    held = policy_chain(problem, problem.controls.values[policy].T)
    assert math.isclose(float(held.prob[node, 0] @ x[held.neighbours[node, 0]]), 0.25)


def test_a_flown_chain_of_one_control_is_the_chain_of_that_control():
    """Where every lookup cell holds the same control, reading it along the path changes nothing:
    the flown chain equals build_chain's part for that control, bit for bit."""
    from occtoolbox.solvers.kolmogorov import flown_chain

    problem = coarse_intercept(12, "flown constant", 30).with_(scheme=SEMI_LAGRANGIAN)
    full = build_chain(problem)
    for k in range(problem.controls.size):
        _, one = flown_chain(problem, np.full(problem.grid.size, k), problem.grid)
        np.testing.assert_array_equal(one.prob[:, 0], full.prob[:, k])
        np.testing.assert_array_equal(one.control_neighbours(0), full.control_neighbours(k))
