"""``[solver] bk_margin``: U of the policy as flown beyond a grid edge that is not a wall.

References: the closed form of the 1-D Brownian exit time with its wall moved out by the margin, the
closed-loop Monte Carlo with free edges (which is what the margin models), and the unextended grid's
nodes (which the extended grid must contain exactly).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from occtoolbox import (
    ArgumentError,
    Axis,
    Grid,
    ProblemFileError,
    SolveOptions,
    SolverSettings,
    build_chain,
    get_solver,
    problem_from_dict,
    solve_segment,
)
from occtoolbox.definition.problem_file import read_toml
from occtoolbox.problems import path
from occtoolbox.verification.closed_loop import closed_loop

L, M, K = 2.0, 1.0, 2.0  # target x = L; drift m = mu + u_max = 1; k = 2 m / sigma^2


def exit_time(x, wall):
    """dx = m dt + sigma dw reflected at ``wall`` (<= 0), target x = L: the exit time's closed form."""
    return (L - x) / M - (np.exp(-K * (x - wall)) - np.exp(-K * (L - wall))) / (M * K)


def brownian(n: int = 41, margin=None, bk: str = "kolmogorov"):
    data = read_toml(path("brownian_exit_1d.toml"))
    data["axis"][0]["n"] = n
    data["control"][0].update(lo=0.5, hi=0.5, n=1)  # u = u_max everywhere: U has the closed form
    data["solver"]["bk"] = bk
    if margin is not None:
        data["solver"]["bk_margin"] = {"x": margin}
    return problem_from_dict(data)


def test_extended_grid_holds_every_node_and_rounds_up_to_whole_cells():
    grid = Grid((Axis("r", 5.0, 204.0, 100), Axis("a", -math.pi, math.pi, 72, periodic=True)))
    ext = grid.extended([("r", 0.0, 20.0)])
    step = grid.steps[0]
    assert ext.axes[0].n == 100 + math.ceil(20.0 / step)  # 20 / 2.0101 -> 10 cells
    assert ext.axes[0].hi == pytest.approx(204.0 + 10 * step, rel=1e-14)
    assert ext.axes[1] == grid.axes[1]
    x = grid.coordinates()
    idx = ext.nearest_index(x)
    np.testing.assert_allclose(ext.coordinates()[:, idx], x, rtol=0, atol=1e-12)
    with pytest.raises(ArgumentError, match="periodic"):
        grid.extended([("a", 0.0, 1.0)])


@pytest.mark.parametrize("bk", ["kolmogorov", "kolmogorov-richardson"])
def test_margin_moves_the_wall_as_the_closed_form_says(bk):
    """With 3 of margin below x = 0, U is the exit time with the wall at -3, to the scheme's own
    error at this h (first order, or second extrapolated); without it, U is the wall at 0's: at
    x = 0 the two differ by 0.49, about 25% of U."""
    tight = SolveOptions(tol=1e-11)
    errors = {}
    for margin, wall in ((None, 0.0), ([3.0, 0.0], -3.0)):
        problem = brownian(margin=margin, bk=bk)
        policy = np.zeros(problem.grid.size, dtype=np.int64)
        result = get_solver(bk).solve(problem, policy, build_chain(problem), options=tight)
        assert result.success, result.message
        x = problem.coordinates[0]
        errors[wall] = float(np.abs(result.value - exit_time(x, wall)).max())
        assert result.value.shape == (41,)
    # measured: 3.9e-4 (first order) and 1.4e-5 (extrapolated), against 6.9e-3 and 2.2e-4 at the
    # wall at 0 without a margin, where the reflection's boundary layer dominates
    assert errors[-3.0] <= errors[0.0], errors
    assert errors[-3.0] <= (2e-3 if bk == "kolmogorov" else 1e-4), errors
    assert exit_time(0.0, -3.0) - exit_time(0.0, 0.0) > 0.45


def test_margin_matches_the_closed_loop_with_free_edges():
    """The closed loop flies on below x = 0 with the edge's control (nearest lookup clips): its Monte
    Carlo mean at x = 0 and 0.5 is the controller's U with a margin, within max(2%, CI95) as the
    trust target asks, and far outside it without one."""
    states = np.array([[0.0, 0.5]])
    within = {}
    for margin in (None, [4.0, 0.0]):
        controller, hjb, bk = solve_segment(brownian(margin=margin, bk="kolmogorov-richardson"))
        assert hjb.success and bk.success
        result = closed_loop(controller, states, runs=8000, dt=0.0025, edges="free", seed=11)
        within["margin" if margin else "none"] = [s.within for s in result.states]
        for s in result.states:
            half = 0.5 * (s.ci95[1] - s.ci95[0])
            assert s.reached == 1.0 and half < 0.02 * s.mc_mean
    assert within["margin"] == [True, True]
    assert within["none"] == [False, False]  # the chain's wall at 0 is not the flown loop's


def test_margin_enters_the_hash_and_is_read_in_file_units():
    plain = brownian()
    assert brownian(margin=[0.0, 0.0]).hash != plain.hash  # named, so it is part of the problem
    assert brownian(margin=[1.0, 0.0]).hash != brownian(margin=[2.0, 0.0]).hash
    data = read_toml(path("multi_vehicle_intercept_accurate.toml"))
    data["solver"]["bk_margin"] = {"r": [0, 20]}
    assert problem_from_dict(data).settings.bk_margin == (("r", 0.0, 20.0),)
    data["solver"]["bk_margin"] = {"alpha": [0, 20]}  # periodic: no edge
    with pytest.raises(ProblemFileError, match=r"bk_margin\.alpha.*periodic"):
        problem_from_dict(data)


@pytest.mark.parametrize("value, match", [
    ({"y": [0, 1]}, r"bk_margin\.y.*no axis named 'y'"),
    ({"x": [1]}, r"bk_margin\.x.*\[below, above\]"),
    ({"x": [-1, 0]}, r"bk_margin\.x.*>= 0"),
    ({"x": ["a", 0]}, r"bk_margin\.x.*finite number"),
    ([0, 1], r"bk_margin.*table of axis = \[below, above\]"),
])
def test_bad_margins_in_a_file_name_the_key(value, match):
    data = read_toml(path("brownian_exit_1d.toml"))
    data["solver"]["bk_margin"] = value
    with pytest.raises(ProblemFileError, match=match):
        problem_from_dict(data)


def test_a_margin_on_a_periodic_axis_is_refused():
    data = read_toml(path("multi_vehicle_intercept_accurate.toml"))
    data["solver"]["bk_margin"] = {"phi": [0, 10]}
    with pytest.raises(ProblemFileError, match=r"bk_margin\.phi.*periodic"):
        problem_from_dict(data)


def test_settings_validate_margins():
    with pytest.raises(ArgumentError, match="must be >= 0"):
        SolverSettings(bk_margin=(("x", -1.0, 0.0),))
    with pytest.raises(ArgumentError, match=r"\(axis, below, above\)"):
        SolverSettings(bk_margin=(("x", 1.0),))
    with pytest.raises(ArgumentError, match="twice"):
        SolverSettings(bk_margin=(("x", 1.0, 0.0), ("x", 0.0, 1.0)))
    problem = brownian()
    with pytest.raises(ArgumentError, match="no axis named 'y'"):
        problem.with_(settings=SolverSettings(bk_margin=(("y", 1.0, 0.0),)))


def test_a_margin_needs_expression_dynamics():
    from reference_problems import brownian_exit

    problem = brownian_exit(21)  # Python callables: the margin's nodes cannot be evaluated per state
    problem = problem.with_(settings=SolverSettings(bk_margin=((problem.grid.names[0], 1.0, 0.0),)))
    ok, why = get_solver("kolmogorov").can_solve(problem)
    assert not ok and "expressions" in why


def test_a_bad_margin_in_a_file_is_one_line_from_the_cli(tmp_path, capsys):
    """The CLI names the file and key, says how to fix it, and prints no traceback."""
    from occtoolbox.cli import main

    text = path("brownian_exit_1d.toml").read_text().replace(
        "[solver]", "[solver]\nbk_margin = { y = [0, 1] }")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    assert main(["solve", str(bad), "--out", str(tmp_path / "b.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert "bad.toml" in err and "solver.bk_margin.y" in err and "no axis named 'y'" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]
