"""Deterministic problems against their exact minimum time (issue 23, item 3), and the accurate
preset's choice of one-grid U for them."""

from __future__ import annotations

import numpy as np
import pytest

from occtoolbox import closed_loop, load_problem, problem_from_dict, solve_segment
from occtoolbox.definition.problem import SegmentProblem
from occtoolbox.definition.problem_file import read_toml
from occtoolbox.problems import path

from reference_problems import boat_current_time, double_integrator_time, states_outside_box


def test_the_boats_closed_form_gives_the_hand_worked_times():
    # downstream to the face x = -0.5 at ground speed 1.5; upstream to x = 0.5 at 0.5; across the
    # current to the corner (0.5, 0.5): (0.5 - 0.5 t)^2 + 2.5^2 = t^2
    across = (-0.5 + np.sqrt(0.25 + 19.5)) / 1.5
    x = np.array([[-3.0, 3.0, 0.0, 0.2], [0.0, 0.0, 3.0, 0.1]])
    assert np.allclose(boat_current_time(x), [2.5 / 1.5, 2.5 / 0.5, across, 0.0], rtol=1e-6)


@pytest.fixture(scope="module")
def boat():
    problem = load_problem(path("boat_current_2d.toml"))
    controller, hjb, bk = solve_segment(problem)
    assert hjb.success and bk.success
    return controller


def _random_free_states(count: int, seed: int) -> np.ndarray:
    return states_outside_box(3.5, 0.5, count, seed)


@pytest.mark.parametrize("seed", [1, 2])
def test_the_boats_v_and_u_are_within_2_percent_of_the_exact_time(boat, seed):
    """The shipped file with the default (accurate) configuration: at >= 90% of 200 seeded random
    states, V and U (linear lookup) are within 2% of T*."""
    x = _random_free_states(200, seed)
    exact = boat_current_time(x)
    for values in (boat.value(x, "linear"), boat.expected_time(x, "linear")):
        within = np.abs(values / exact - 1.0) <= 0.02
        assert within.mean() >= 0.90, (within.mean(), np.median(values / exact - 1.0))


@pytest.mark.parametrize("seed", [3, 4])
def test_the_boats_u_is_what_the_controller_flies(boat, seed):
    """As flown (the policy by nearest lookup; dt 0.002 places an arrival within 1.6% of the
    shortest time sampled, 0.128, and within 0.1% of the median), a
    deterministic closed loop takes U (linear lookup) to within 2% from at least 19 of 20 random
    states (issue 23, item 2's target). Nearest lookup of U itself is off by up to half a cell's
    crossing time, which near the box is far more than 2%: 15-17 of 20 here."""
    x = _random_free_states(20, seed)
    check = closed_loop(boat, x, runs=2, dt=0.002, seed=1)
    flown = np.array([s.mc_mean for s in check.states])
    U = boat.expected_time(x, "linear")
    assert np.all(np.isfinite(flown))
    assert np.sum(np.abs(U / flown - 1.0) <= 0.02) >= 19, np.round(U / flown - 1.0, 4)


def test_the_boats_error_estimate_covers_its_flown_error(boat):
    """One-grid U without noise carries an a posteriori estimate, |U(h) - U(2h)| plus |U - U as
    flown|: it covers |U - MC| at >= 36 of 40 seeded random nodes, flown at dt 0.0005 (issue 23,
    item 5; measured 37 of 40: the one it misses at these seeds is a straight path that U and the
    estimate get exactly, while the flight arrives up to a step's crossing late, 3.3e-4)."""
    from occtoolbox.verification.closed_loop import sample_states

    assert boat.error_grid is not None and np.all(boat.error_grid >= 0)
    x = np.concatenate([sample_states(boat, 20, seed) for seed in (1, 2)], axis=1)
    check = closed_loop(boat, x, runs=2, dt=0.0005, seed=23)
    assert sum(bool(s.covered) for s in check.states) >= 36, [
        (s.state, s.U, s.mc_mean, s.U_error) for s in check.states if not s.covered]


def _boat_dict(sigma: float, **solver) -> dict:
    data = {"axis": [{"name": "x", "lo": -2.0, "hi": 2.0, "n": 21},
                     {"name": "y", "lo": -2.0, "hi": 2.0, "n": 21}],
            "control": [{"name": "h", "lo": -3.0, "hi": 3.0, "n": 8}],
            "drift": {"x": "0.5 + cos(h)", "y": "sin(h)"},
            "diffusion": {"x": sigma, "y": sigma},
            "target": {"x": [-0.5, 0.5], "y": [-0.5, 0.5]}}
    return {**data, **({"solver": solver} if solver else {})}


def test_the_accurate_preset_takes_one_grid_u_for_a_deterministic_problem():
    assert problem_from_dict(_boat_dict(0.0)).settings.bk_method == "kolmogorov"
    assert problem_from_dict(_boat_dict(0.2)).settings.bk_method == "kolmogorov-richardson"
    chosen = problem_from_dict(_boat_dict(0.0, bk="kolmogorov-richardson"))
    assert chosen.settings.bk_method == "kolmogorov-richardson"  # the file's own key wins


def test_a_heading_control_is_interpolated_along_the_shorter_arc():
    """Between nodes whose headings are -pi and pi - pi/16 (one step apart across the seam), a
    linear lookup halfway gives pi - pi/32, not their mean near 0; a control that is no angle still
    gets the mean."""
    from occtoolbox import SegmentController

    for periodic, expected in ((True, np.pi - np.pi / 32), (False, -np.pi / 32)):
        data = {"axis": [{"name": "x", "lo": 0.0, "hi": 1.0, "n": 2}],
                "control": [{"name": "h", "lo": -np.pi, "hi": np.pi * 15 / 16, "n": 32,
                             "periodic": periodic}],
                "drift": {"x": "cos(h)"}, "target": {"x": [1.0, 1.0]}}
        problem = problem_from_dict(data)
        controller = SegmentController(problem.grid, problem.controls, np.zeros(2),
                                       np.array([0, 31]), np.ones(2), problem.hash,
                                       problem.describe())
        assert np.isclose(controller.control(np.array([[0.5]]), "linear")[0], expected), periodic
    with pytest.raises(Exception, match=r"control\[0\]\.periodic"):
        problem_from_dict({**data, "control": [{**data["control"][0], "periodic": "yes"}]})


def test_the_boat_flown_with_linear_lookups_arrives(boat):
    """With the heading interpolated across its seam as an average, paths near the seam steered
    away and never arrived (check --lookup linear: 15 of 20 within, NaN times); along the shorter
    arc every path arrives, at U within 2% from at least 19 of 20 states."""
    x = _random_free_states(20, seed=3)
    check = closed_loop(boat, x, runs=2, dt=0.002, seed=1, lookup="linear")
    flown = np.array([s.mc_mean for s in check.states])
    assert np.all(np.isfinite(flown))
    U = boat.expected_time(x, "linear")
    assert np.sum(np.abs(U / flown - 1.0) <= 0.02) >= 19, np.round(U / flown - 1.0, 4)


def test_check_flies_two_runs_of_a_problem_without_noise(boat, tmp_path, capsys):
    from occtoolbox.cli import main

    saved = boat.save(tmp_path / "boat.npz")
    assert boat.problem.deterministic
    assert main(["check", str(saved), "--sample", "3", "--dt", "0.01"]) == 0
    assert "2 runs per state (no noise: every run is the same)" in capsys.readouterr().out


def test_the_double_integrators_closed_form_is_the_best_one_switch_path():
    """Against a search over every bang-bang path with at most one switch (2 ms steps in both arcs,
    each path's first entry into the box found along it), from a state on either side of the
    switching curve, one just outside a face, and one moving away from the box."""
    x = np.array([[0.5, -0.3, 0.06, 0.3], [0.2, 0.4, -0.05, 0.5]])
    exact = double_integrator_time(x)
    t = np.arange(0.0, 3.0, 0.002)
    for i in range(x.shape[1]):
        best = np.inf
        for sign in (1.0, -1.0):
            # first arc u = sign for t1, then u = -sign: the state along the second arc
            x1 = x[0, i] + x[1, i] * t + sign * t**2 / 2
            v1 = x[1, i] + sign * t
            xs = x1[:, None] + v1[:, None] * t[None] - sign * t[None] ** 2 / 2
            vs = v1[:, None] - sign * t[None]
            inside = (np.abs(xs) <= 0.05) & (np.abs(vs) <= 0.05)
            hit = inside.any(axis=1)
            first = (t[:, None] + t[None])[hit, np.argmax(inside[hit], axis=1)]
            best = min(best, float(first.min(initial=np.inf)))
        assert abs(best - exact[i]) <= 0.005, (x[:, i], best, exact[i])


def _double_integrator(n: int) -> SegmentProblem:
    data = read_toml(path("double_integrator_2d.toml"))
    data["parameters"]["sigma"] = 0.0
    data["axis"][0]["n"] = data["axis"][1]["n"] = n
    del data["scheme"]  # the default, accurate, configuration
    return problem_from_dict(data)


def test_the_double_integrator_without_noise_converges_at_half_order():
    """V of the box-target double integrator without noise (the default configuration) on 101^2,
    201^2 and 401^2 grids, against the closed form at 100 seeded random states: the median error
    falls at an order of about 1/2, not 1. The minimum time is only Holder-1/2 at the box's corners
    and along the switching curves that end there, which every optimal path rides into the box, so
    the error made there is paid from every state (docs/validation.md, "The double integrator without noise").
    The policy is better than its value: flown from the same states, it is within 2% of T* at more
    of them than V is."""
    x = states_outside_box(0.8, 0.05, 100, seed=5)
    exact = double_integrator_time(x)
    errors, steps = [], []
    for n in (101, 201, 401):
        problem = _double_integrator(n)
        controller, hjb, bk = solve_segment(problem)
        assert hjb.success and bk.success
        errors.append(float(np.median(controller.value(x, "linear") / exact - 1.0)))
        steps.append(problem.grid.steps[0])
    assert errors[0] > errors[1] > errors[2] > 0, errors
    order = float(np.polyfit(np.log(steps), np.log(errors), 1)[0])
    assert 0.3 <= order <= 0.8, (order, errors)
    flown = np.array([s.mc_mean for s in closed_loop(controller, x, runs=2, dt=5e-4,
                                                     seed=1).states])
    within_flown = np.mean(np.abs(flown / exact - 1.0) <= 0.02)
    within_V = np.mean(np.abs(controller.value(x, "linear") / exact - 1.0) <= 0.02)
    assert within_flown > within_V, (within_flown, within_V)
