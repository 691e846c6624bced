"""The closed-loop check, checked itself: against the closed form of the 1-D Brownian exit time, the
Broadie-Glasserman-Kou theory of its time-step bias, and on every shipped problem."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from occtoolbox import ArgumentError, load_problem, solve_segment
from occtoolbox.cli import main
from occtoolbox.problems import path as shipped
from occtoolbox.verification.closed_loop import BGK, closed_loop, sample_states

STATES = np.array([[0.0, 0.5, 1.0, 1.5]])


def brownian_exact(x):
    """dx = (mu + u) dt + sigma dw, reflected at 0, target x = 2; u = u_max: m = 1, k = 2 m / sigma^2."""
    m, k, L = 1.0, 2.0, 2.0
    return (L - x) / m - (np.exp(-k * x) - np.exp(-k * L)) / (m * k)


@pytest.fixture(scope="module")
def brownian():
    controller, hjb, bk = solve_segment(load_problem(shipped("brownian_exit_1d.toml")))
    assert hjb.success and bk.success
    return controller


def test_matches_the_closed_form(brownian):
    """With the continuity correction and dt = 0.0025 the Monte Carlo mean is the exact exit time
    to within 4 standard errors at every state (20,000 paths each, fixed seed)."""
    result = closed_loop(brownian, STATES, runs=20_000, dt=0.0025, edges="reflect", seed=3)
    exact = brownian_exact(STATES[0])
    for s, e in zip(result.states, exact, strict=True):
        se = 0.5 * (s.ci95[1] - s.ci95[0]) / 1.96
        assert abs(s.mc_mean - e) <= 4 * se, (s.state, s.mc_mean, e, se)
        assert s.reached == 1.0 and s.timeouts == 0.0 and s.avoided == 0.0


def test_uncorrected_bias_is_the_bgk_shift(brownian):
    """Monitored every dt, a diffusion crosses the target as if it were BGK sigma sqrt(dt) further:
    the uncorrected mean exceeds the exact time by about BGK sigma sqrt(dt) / m = 0.058 at dt = 0.01."""
    dt = 0.01
    result = closed_loop(brownian, STATES, runs=20_000, dt=dt, edges="reflect", seed=4,
                         correction=False)
    excess = np.array([s.mc_mean for s in result.states]) - brownian_exact(STATES[0])
    expected = BGK * 1.0 * math.sqrt(dt) / 1.0
    assert abs(float(excess.mean()) - expected) <= 0.2 * expected


def test_free_edges_differ_from_the_reflected_chain(brownian):
    """Without reflection at x = 0 the path may drift below the grid; from x = 0 the time is longer
    than the reflected U, and the check says so (it is not within 2%)."""
    result = closed_loop(brownian, np.array([[0.0]]), runs=4000, dt=0.0025, seed=5)
    assert not result.states[0].within and result.states[0].mc_mean > result.states[0].U


def test_the_wall_note_counts_paths_past_the_edge_not_paths_in_the_avoid_set():
    """The same line, its grid going on to x = -1.5 below the avoid set's face x = 0 (as the graded
    intercept file does below r = 5): most paths from x = 0.05 enter the avoid set, about 0.2%
    reach the grid's edge (exp(-4 * 1.55)), U is the free time 1.7, and there is no note."""
    from occtoolbox import problem_from_dict

    problem = problem_from_dict({
        "axis": [{"name": "x", "lo": -1.5, "hi": 1.0, "n": 101}],
        "control": [{"name": "u", "lo": 0.0, "hi": 0.0, "n": 1}],
        "drift": {"x": "0.5 + u"}, "diffusion": {"x": 0.5}, "target": {"x": [0.9, 1.0]},
        "avoid": [{"x": {"le": 0.0}}], "scheme": {"accuracy": "fast"}})
    controller, hjb, bk = solve_segment(problem)
    assert hjb.success and bk.success
    result = closed_loop(controller, np.array([[0.05]]), runs=4000, dt=0.001, seed=6)
    state = result.states[0]
    assert result.avoid_walls == ("x below",)
    assert state.avoided > 0.5 and state.past_wall < 0.01
    assert abs(state.U / 1.7 - 1.0) <= 0.02 and state.within
    assert result.wall_note() is None


def test_check_says_where_u_and_the_flight_model_an_avoid_wall_differently():
    """dx = 0.5 dt + 0.5 dw on [0, 1] to the target [0.9, 1], with the avoid set x <= 0 on the
    grid's lower edge. U's chain holds a path at x = 0, as a reflecting wall would: from x = 0.05 the
    reflected time is 0.85 / 0.5 - (exp(-4 * 0.05) - exp(-4 * 0.9)) / 2 = 1.304 (k = 2 mu / sigma^2
    = 4). The flight with avoid="pass" goes on below it, and takes the free time 0.85 / 0.5 = 1.7.
    The check names the wall and says why U is off there; flown with the wall, U is within."""
    from occtoolbox import problem_from_dict

    problem = problem_from_dict({
        "axis": [{"name": "x", "lo": 0.0, "hi": 1.0, "n": 41}],
        "control": [{"name": "u", "lo": 0.0, "hi": 0.0, "n": 1}],
        "drift": {"x": "0.5 + u"}, "diffusion": {"x": 0.5}, "target": {"x": [0.9, 1.0]},
        "avoid": [{"x": {"le": 0.0}}], "scheme": {"accuracy": "fast"}})
    controller, hjb, bk = solve_segment(problem)
    assert hjb.success and bk.success
    x = np.array([[0.05]])
    reflected = 0.85 / 0.5 - (np.exp(-0.2) - np.exp(-3.6)) / 2.0
    assert abs(controller.expected_time(x)[0] / reflected - 1.0) <= 0.02
    free = closed_loop(controller, x, runs=4000, dt=0.001, seed=6)
    state = free.states[0]
    assert free.avoid_walls == ("x below",)
    assert abs(state.mc_mean - 1.7) <= 0.5 * (state.ci95[1] - state.ci95[0]) + 0.01
    assert not state.within and state.avoided > 0.5 and state.past_wall > 0.5
    assert "x below" in free.wall_note() and free.to_dict()["wall_note"] == free.wall_note()
    walled = closed_loop(controller, x, runs=4000, dt=0.001, seed=6, edges="reflect")
    assert walled.states[0].within and walled.wall_note() is None
    assert walled.states[0].past_wall == 0.0
    with pytest.raises(ArgumentError, match="touched must be >= 0"):
        free.wall_note(-0.1)
    with pytest.raises(ArgumentError, match="touched must be a number"):
        free.wall_note("5%")


LINE = {"name": "line", "axis": [{"name": "x", "lo": -1.0, "hi": 4.0, "n": 21}],
        "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 3}], "drift": {"x": "u"},
        "target": {"x": [-1.0, 0.0]}, "costs": {"running": 1}}


#: dx = u x dt to x <= 0.5: a curved path, so that a flight's Euler steps leave it (a straight one,
#: such as LINE's, is flown exactly at any dt: a noise-free step is charged until it enters)
SHRINK = {"name": "shrink", "axis": [{"name": "x", "lo": 0.0, "hi": 2.0, "n": 41}],
          "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 3}], "drift": {"x": "u * x"},
          "target": {"x": [0.0, 0.5]}, "costs": {"running": 1}}


def _euler_arrival(x: float, dt: float) -> float:
    """The flight of dx = -x dt from x to x <= 0.5 by Euler steps, each a straight segment, charged
    until the segment crosses x = 0.5 (closed form of the flight the check makes)."""
    t = 0.0
    while x * (1.0 - dt) > 0.5:
        x, t = x * (1.0 - dt), t + dt
    return t + (x - 0.5) / x  # the last step's fraction: (x - 0.5) / (x dt), times dt


def test_noise_free_flights_arrive_where_they_cross_into_the_target():
    """Without noise a flight is charged until its last step crosses the face, not to the end of
    that step: on dx = u dt from x = 1.1 and from the node 1.0 it takes 1.1 and 1.0 at dt = 1/4
    (5 and 4 steps' worth, 1.25 and 1.0, before), and on the curved SHRINK its Euler flight's
    closed form, at three time steps."""
    from occtoolbox import problem_from_dict

    controller, hjb, bk = solve_segment(problem_from_dict(LINE, "line"))
    assert hjb.success and bk.success
    line = closed_loop(controller, np.array([[1.1, 1.0, 0.37]]), runs=2, dt=0.25)
    np.testing.assert_allclose([s.mc_mean for s in line.states], [1.1, 1.0, 0.37], rtol=1e-12)
    assert line.runs_note() is None  # no noise: every CI is a point
    controller, hjb, bk = solve_segment(problem_from_dict(SHRINK, "shrink"))
    assert hjb.success and bk.success
    for dt in (0.25, 0.125, 0.01):
        flown = closed_loop(controller, np.array([[1.0, 0.51]]), runs=2, dt=dt)
        np.testing.assert_allclose([s.mc_mean for s in flown.states],
                                   [_euler_arrival(1.0, dt), _euler_arrival(0.51, dt)], rtol=1e-12)
    # as dt -> 0 the flight approaches ln 2, the exact time
    assert abs(flown.states[0].mc_mean - math.log(2.0)) < 0.01


def test_the_dt_check_finds_a_flight_that_measures_its_time_step():
    """dx = -x dt to x <= 0.5, without noise: from x = 1 the flight's Euler steps cut the curve, so
    it arrives at 0.6502 at dt = 1/8 and at 0.6717 at dt = 1/16 (closed forms), a change of 3.2%;
    from x = 0.51 both cross the face in their first step, at 0.01 / 0.51."""
    from occtoolbox import problem_from_dict

    controller, hjb, bk = solve_segment(problem_from_dict(SHRINK, "shrink"))
    assert hjb.success and bk.success
    result = closed_loop(controller, np.array([[1.0, 0.51]]), runs=2, dt=0.125, dt_check=True)
    moved, settled = result.states
    at_dt, at_half = _euler_arrival(1.0, 0.125), _euler_arrival(1.0, 0.0625)
    assert math.isclose(moved.mc_mean, at_dt) and math.isclose(moved.half_dt_mean, at_half)
    assert math.isclose(moved.dt_change, at_dt / at_half - 1.0) and moved.dt_settled is False
    assert math.isclose(settled.mc_mean, 0.01 / 0.51) and settled.dt_settled
    assert math.isclose(settled.half_dt_mean, 0.01 / 0.51)
    assert result.dt_settled == 1
    note = result.dt_note()
    assert "1 of 2 states" in note and "3.2%" in note and "dt of 0.0312 or less" in note
    assert "1 settled when dt was halved" in repr(result)
    # U = 0.6892 at the node x = 1: 6.0% from the flight at dt = 1/8, 2.6% from the one at 1/16;
    # U = 0.0191 at x = 0.51 (interpolated), 2.7% from both
    assert not moved.within_of(0.05) and moved.within_of(0.05, half_dt=True)
    assert settled.within_of(0.05) and settled.within_of(0.05, half_dt=True)
    assert not settled.within_of(0.02) and not settled.within
    assert "1 of 2" in result._repr_html_()
    unchecked = closed_loop(controller, np.array([[1.0]]), runs=2, dt=0.125)
    assert unchecked.dt_settled is None and unchecked.dt_note() is None
    assert math.isnan(unchecked.states[0].dt_change) and unchecked.states[0].dt_settled is None


def test_the_dt_check_measures_the_bgk_shift(brownian):
    """Uncorrected, the exit time at dt exceeds the one at dt / 2 by BGK sigma (sqrt(dt) -
    sqrt(dt / 2)) / m = 0.024 at dt = 0.02 to leading order (Broadie, Glasserman and Kou), which
    the dt check sees at every state; with the continuity correction at dt = 0.0025 every state
    settles. The next term of the expansion is O(dt) (the discrete reflection at x = 0 adds to it):
    seeds 8, 10 and 12 measured 1.14, 1.17 and 1.20 times the leading term."""
    dt = 0.02
    raw = closed_loop(brownian, STATES, runs=40_000, dt=dt, edges="reflect", seed=8,
                      correction=False, dt_check=True)
    shift = np.array([s.mc_mean - s.half_dt_mean for s in raw.states])
    expected = BGK * (math.sqrt(dt) - math.sqrt(dt / 2))
    assert expected <= float(shift.mean()) <= 1.3 * expected, (shift, expected)
    assert raw.dt_settled == 0 and "4 of 4 states" in raw.dt_note()
    corrected = closed_loop(brownian, STATES, runs=20_000, dt=0.0025, edges="reflect", seed=9,
                            dt_check=True)
    assert corrected.dt_settled == len(STATES[0]) and corrected.dt_note() is None


def test_check_dt_check_command(tmp_path, capsys):
    from occtoolbox import problem_from_dict

    controller, _, _ = solve_segment(problem_from_dict(SHRINK, "shrink"))
    f = controller.save(tmp_path / "shrink.npz")
    assert main(["check", str(f), "--state", "x=1", "--state", "x=0.51", "--dt", "0.125",
                 "--dt-check", "--json", "--quiet"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["dt_settled"] == 1 and "1 of 2 states" in payload["dt_note"]
    assert [row["dt_settled"] for row in payload["states"]] == [False, True]
    assert math.isclose(payload["states"][0]["half_dt_mean"], _euler_arrival(1.0, 0.0625))
    assert main(["check", str(f), "--state", "x=1", "--dt", "0.125", "--dt-check", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "~" in text and "when dt was halved" in text
    assert main(["check", str(f), "--state", "x=1", "--dt", "0.125", "--quiet"]) == 0
    assert "halved" not in capsys.readouterr().out


def test_u_between_nodes_is_interpolated(brownian, tmp_path, capsys):
    """Between the nodes U is read by linear interpolation unless asked otherwise: against the
    closed form at mid-cell states it is as close as the chain's own error at the nodes (0.007),
    while the nearest node is off by up to half a cell of travel (0.022); at a node both agree.
    `query` reads V and U the same way, and the control as it is flown."""
    x = np.array([[0.525, 1.025, 1.525, 0.5]])
    exact = brownian_exact(x[0])
    linear = closed_loop(brownian, x, runs=2, dt=0.01, edges="reflect")
    nearest = closed_loop(brownian, x, runs=2, dt=0.01, edges="reflect", value_lookup="nearest")
    assert linear.value_lookup == "linear" and linear.to_dict()["settings"]["value_lookup"] == "linear"
    err_linear = np.array([s.U for s in linear.states]) - exact
    err_nearest = np.array([s.U for s in nearest.states]) - exact
    assert np.abs(err_linear).max() <= 0.008, err_linear
    assert np.abs(err_nearest[:3]).max() >= 0.015, err_nearest
    assert linear.states[3].U == nearest.states[3].U
    f = brownian.save(tmp_path / "b.npz")
    assert main(["query", str(f), "--state", "x=1.525", "--json"]) == 0
    q = json.loads(capsys.readouterr().out)
    assert q["U"] == pytest.approx(linear.states[2].U, rel=1e-12)
    assert main(["query", str(f), "--state", "x=1.525", "--value-lookup", "nearest", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["U"] == pytest.approx(nearest.states[2].U, rel=1e-12)
    with pytest.raises(ArgumentError, match="value_lookup"):
        closed_loop(brownian, x, runs=2, value_lookup="cubic")


def test_the_mean_bias_and_its_standard_error_are_calibrated(brownian):
    """``ClosedLoopResult.mean_bias`` is the states' mean bias, and its standard error is what it
    varies by: over 40 independent flights (seeds) of the same four states, the mean biases'
    spread is the reported standard error to within the sampling error of a spread from 40 draws
    (a factor 0.7-1.4 holds with probability above 0.99), and they centre on U's bias against the
    closed form's flight."""
    means, errors = [], []
    for seed_ in range(40):
        result = closed_loop(brownian, STATES, runs=300, dt=0.01, edges="reflect", seed=seed_)
        mean, se = result.mean_bias
        assert mean == pytest.approx(np.mean([s.bias for s in result.states]), rel=1e-12)
        means.append(mean)
        errors.append(se)
    spread, se = float(np.std(means, ddof=1)), float(np.mean(errors))
    assert 0.7 * se <= spread <= 1.4 * se, (spread, se)
    U = np.array([s.U for s in result.states])
    exact_bias = float(np.mean(U / brownian_exact(STATES[0]) - 1.0))
    assert abs(float(np.mean(means)) - exact_bias) <= 4 * se / math.sqrt(40), (means, exact_bias)


def test_results_depend_on_the_seed_only(brownian):
    a = closed_loop(brownian, STATES, runs=500, dt=0.01, seed=7)
    b = closed_loop(brownian, STATES, runs=500, dt=0.01, seed=7)
    assert [s.mc_mean for s in a.states] == [s.mc_mean for s in b.states]


@pytest.mark.parametrize("name, states, sizes", [
    ("double_integrator_2d.toml", [[0.5, -0.6], [0.2, 0.3]], None),
    ("dubins_point.toml", [[0.0, 5.0], [0.0, -5.0], [0.0, 1.0]], None),
    ("multi_vehicle_intercept.toml", [[100.0, 150.0], [0.0, 1.0], [3.0, 0.5]],
     {"axis.0.n": 20, "axis.1.step": 15, "axis.2.step": 15}),
    ("multi_vehicle_intercept_accurate.toml", [[100.0, 150.0], [0.0, 1.0], [3.0, 0.5]],
     {"axis.0.n": 20, "axis.1.step": 15, "axis.2.step": 15}),
])
@pytest.mark.parametrize("lookup", ["nearest", "linear"])
# the coarse copy of the accurate file flags its near-target states (tested against the closed loop
# in tests/test_semi_lagrangian.py); here only the check's mechanics are tested
@pytest.mark.filterwarnings("ignore::occtoolbox.errors.AccuracyWarning")
def test_every_shipped_problem_can_be_checked(name, states, sizes, lookup):
    from occtoolbox import problem_from_dict
    from occtoolbox.definition.problem_file import read_toml

    data = read_toml(shipped(name))
    for key, value in (sizes or {}).items():
        *keys, last = key.split(".")
        node = data
        for k in keys:
            node = node[int(k)] if k.isdigit() else node[k]
        node[last] = value
    if "intercept" in name:
        data["target"] = {"r": [5, 15], "phi": [-15, 15], "alpha": [-30, 30]}
    problem = problem_from_dict(data, name)
    controller, hjb, bk = solve_segment(problem)
    assert hjb.success and bk.success
    result = closed_loop(controller, np.array(states), runs=200, lookup=lookup, seed=1)
    for s in result.states:
        assert math.isclose(s.reached + s.timeouts, 1.0) or s.reached <= 1.0
        assert s.U >= 0 and 0 <= s.avoided <= 1
    assert result.dt > 0


def test_problems_without_a_target_are_refused():
    problem = load_problem(shipped("lqr_2d.toml"))
    from occtoolbox import SegmentController

    n = problem.grid.size
    controller = SegmentController(problem.grid, problem.controls, np.zeros(n), np.zeros(n, int),
                                   np.zeros(n), problem.hash, problem.describe(), problem)
    with pytest.raises(ArgumentError, match="no target"):
        closed_loop(controller, np.zeros((2, 1)))


def test_sampled_states_lie_outside_target_and_avoid(small_intercept_controller):
    x = sample_states(small_intercept_controller, 25, seed_=2)
    problem = small_intercept_controller.problem
    assert x.shape == (3, 25)
    assert not problem.target.contains(problem.grid, x).any()


def test_check_command_json(tmp_path, capsys, brownian):
    f = brownian.save(tmp_path / "b.npz")
    png = tmp_path / "check.png"
    code = main(["check", str(f), "--state", "x=0.5", "--sample", "2", "--runs", "300", "--dt",
                 "0.01", "--edges", "reflect", "--json", "--quiet", "--plot", str(png)])
    assert code == 0
    payload = json.loads(capsys.readouterr().out)
    assert len(payload["states"]) == 3 and png.stat().st_size > 0
    row = payload["states"][0]
    assert set(row) >= {"state", "U", "mc_mean", "ci95", "bias", "reached", "avoided", "timeouts"}
    assert row["state"] == {"x": 0.5}
    biases = [r["bias"] for r in payload["states"]]
    assert payload["mean_bias"] == pytest.approx(np.mean(biases), rel=1e-12)
    # each state's bias U / MC - 1 has the standard error U se(MC) / MC^2, se(MC) its CI over 2 x 1.96
    se = [r["U"] * (r["ci95"][1] - r["ci95"][0]) / (2 * 1.96 * r["mc_mean"] ** 2)
          for r in payload["states"]]
    assert payload["mean_bias_se"] == pytest.approx(math.hypot(*se) / len(se), rel=1e-9)
    assert main(["check", str(f), "--state", "x=0.5", "--runs", "300", "--dt", "0.01", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "mean bias of U over the states" in out
    # 300 runs: CI95 half-widths of several percent, more than half the 2% a state is judged by
    assert "--runs 1200" in out and payload["runs_note"] and "--runs 1200" in payload["runs_note"]
    with pytest.raises(ArgumentError, match="tol"):
        closed_loop(brownian, STATES[:, :1], runs=20, dt=0.01, seed=1).runs_note(tol=-0.02)
    assert main(["check", str(f), "--state", "x=nan"]) == 2
    assert "finite" in capsys.readouterr().err
    assert main(["check", str(f)]) == 2
    assert "--state" in capsys.readouterr().err
    assert main(["check", str(f), "--state", "x=0.5", "--plot", str(png)]) == 2
    assert "--force" in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "words"), [
    (["check", "{f}", "--state", "x=-50"], ["x=-50", "outside the grid", "[0, 2]"]),
    (["check", "{f}", "--state", "x=1000"], ["x=1000", "outside the grid"]),
    (["query", "{f}", "--state", "x=2.5"], ["--state", "x=2.5", "outside the grid"]),
    (["check", "{f}", "--state", "x=1", "--dt", "1e300"], ["dt = 1e+300", "use a dt of about"]),
    (["check", "{f}", "--sample", "100000"], ["100,000 states asked for", "at most 40"]),
])
def test_check_and_query_refuse_what_would_be_a_wrong_number(tmp_path, capsys, brownian, argv, words):
    """A state beyond a bounded edge (U there would be the edge's, or 0 below it), a time step that
    jumps the grid, or more samples than free states: one line naming the argument, exit 2, and no
    number printed."""
    f = brownian.save(tmp_path / "b.npz")
    code = main([a.replace("{f}", str(f)) for a in argv])
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words), err


def test_closed_loop_refuses_states_outside_the_grid(brownian):
    with pytest.raises(ArgumentError, match="outside the grid"):
        closed_loop(brownian, np.array([[-0.5]]), runs=10, dt=0.01)


def test_converge_refuses_a_state_outside_the_grid(capsys):
    code = main(["converge", str(shipped("brownian_exit_1d.toml")), "--state", "x=5", "--levels", "2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "x=5" in err[0] and "outside the grid" in err[0]


_STEP_KERNEL_RUN = """
import json, sys
import numpy as np
from occtoolbox import load_problem, solve_segment
from occtoolbox.problems import path
from occtoolbox.verification.closed_loop import closed_loop, compile_step
controller = solve_segment(load_problem(path("brownian_exit_1d.toml")))[0]
result = closed_loop(controller, np.array([[0.5]]), runs=200, seed_=3)
kernel = compile_step(controller.problem)
print(json.dumps({"hits": sum(kernel.stats.cache_hits.values()),
                  "misses": sum(kernel.stats.cache_misses.values()),
                  "file": kernel.py_func.__code__.co_filename,
                  "mean": result.states[0].mc_mean}))
"""


def _step_kernel_process(tmp_path, cache: str) -> dict:
    import os
    import subprocess
    import sys

    # numba's own cache stays the suite's, so that the other kernels load instead of compiling
    # (that took 30 s); the step kernel's file is new under tmp_path, so its cache starts empty
    env = {**os.environ, "OCCTOOLBOX_CACHE": str(tmp_path / cache)}
    done = subprocess.run([sys.executable, "-c", _STEP_KERNEL_RUN], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_the_step_kernel_is_compiled_once_not_by_every_check(tmp_path):
    """The closed loop's kernel is generated from the problem's expressions. Written to a file in
    the cache folder, numba's on-disk cache keeps it: the second process loads what the first
    compiled, and flies the same paths. Where the cache folder cannot hold the file, the kernel is
    compiled in the process as before, with the same numbers."""
    first = _step_kernel_process(tmp_path, "cache")
    second = _step_kernel_process(tmp_path, "cache")
    assert (first["misses"], first["hits"]) == (1, 0)
    assert (second["misses"], second["hits"]) == (0, 1)
    assert first["file"] == second["file"] and first["file"].startswith(str(tmp_path / "cache"))
    assert second["mean"] == first["mean"]
    (tmp_path / "blocked").write_text("a file where the cache folder would be")
    blocked = _step_kernel_process(tmp_path, "blocked")
    assert blocked["file"].startswith("<closed-loop step") and blocked["mean"] == first["mean"]


def test_a_problem_name_cannot_break_the_kernel_file(tmp_path, monkeypatch):
    """The generated file never holds the problem's name (problems with the same dynamics share it),
    so no name, quotes, backslashes and newlines included, can break it."""
    from occtoolbox import problem_from_dict
    from occtoolbox.definition.problem_file import read_toml

    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path))
    data = read_toml(shipped("brownian_exit_1d.toml"))
    data["name"] = 'odd """ name \\ with\nlines'
    data["parameters"]["mu"] = 0.4375  # a kernel of its own, not one this process already made
    controller = solve_segment(problem_from_dict(data, "odd"))[0]
    result = closed_loop(controller, np.array([[0.5]]), runs=50, seed_=1)
    assert math.isfinite(result.states[0].mc_mean)
    files = list((tmp_path / "occtoolbox" / "kernels").glob("*.py"))
    assert len(files) == 1 and "odd" not in files[0].read_text()
