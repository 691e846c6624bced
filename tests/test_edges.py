"""Open edges and their derived margins (occtoolbox.chains.edges), and the accuracy presets of a problem file.

The excursion of a Dubins car that leaves a bounded edge turning at a fixed rate has a closed form;
the margins derived from it must make U agree with the closed loop as flown beyond the edge, where
U without them is far off.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from occtoolbox.chains.edges import EXTRA_CELLS, derive_margins
from occtoolbox.definition.problem import AUTO_MARGIN
from occtoolbox.definition.problem_file import problem_from_dict
from occtoolbox.errors import AccuracyWarning, ProblemFileError
from occtoolbox.solving.segment import solve_segment
from occtoolbox.verification.closed_loop import closed_loop

RHO = 2.0  # turning radius: speed 1, turn rate 0.5


def _dubins(*, periodic_x=False, n=41, sigma=0.0, scheme=None, solver=None) -> dict:
    x_axis = ({"name": "x", "lo": -10.0, "hi": 10.0, "step": 0.5, "periodic": True} if periodic_x
              else {"name": "x", "lo": -10.0, "hi": 10.0, "n": n})
    data = {"name": "dubins_edges", "parameters": {"v": 1.0, "s": sigma},
            "axis": [x_axis, {"name": "y", "lo": -10.0, "hi": 10.0, "n": n},
                     {"name": "theta", "lo": -180, "hi": 180, "step": 10, "periodic": True,
                      "units": "deg"}],
            "control": [{"name": "w", "lo": -0.5, "hi": 0.5, "n": 3}],
            "drift": {"x": "v*cos(theta)", "y": "v*sin(theta)", "theta": "w"},
            "target": {"x": [-1.0, 1.0], "y": [-1.0, 1.0]},
            "costs": {"running": 1, "penalty": 0},
            "scheme": scheme or {}, "solver": {"tol": 1e-6, "bk_tol": 1e-8, **(solver or {})}}
    if sigma:
        data["diffusion"] = {"theta": "s"}
    return data


@pytest.mark.parametrize("turn", [0, 2])
def test_excursion_of_a_turning_car_matches_the_circle(turn):
    """A car on the edge y = +-10, heading theta0 out of the grid and turning at rate 0.5 either way,
    goes rho (1 + cos theta0) beyond it; the largest over the 10 degree headings is theta0 = 10
    degrees from the edge: rho (1 + cos 10 deg). x is periodic, so only y has edges."""
    problem = problem_from_dict(_dubins(periodic_x=True))
    estimate = derive_margins(problem, np.full(problem.grid.size, turn))
    expected = RHO * (1.0 + math.cos(math.radians(10.0)))
    assert estimate.unbounded == ()
    for key in ("y below", "y above"):
        assert estimate.excursions[key] == pytest.approx(expected, abs=1e-3)
    step = problem.grid.axes[1].step
    cells = math.ceil(expected / step) + EXTRA_CELLS
    assert estimate.margins == (("y", cells * step, cells * step),)
    assert "y -5/+5" in estimate.message


def test_a_car_that_flies_straight_out_never_returns_and_gets_no_margin():
    problem = problem_from_dict(_dubins(periodic_x=True))
    estimate = derive_margins(problem, np.ones(problem.grid.size, dtype=np.int64))  # w = 0
    assert estimate.margins == ()
    assert estimate.unbounded == ("y below", "y above")
    assert "bk_margin" in estimate.message and "do not come back" in estimate.message


def test_no_open_edge_where_the_drift_points_into_the_grid():
    data = {"axis": [{"name": "x", "lo": 0.0, "hi": 1.0, "n": 21}],
            "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 3}],
            "drift": {"x": "u"}, "target": {"x": [0.45, 0.55]}, "scheme": {"accuracy": "fast"}}
    problem = problem_from_dict(data)
    x = problem.coordinates[0]
    toward = np.where(x < 0.5, 2, 0)
    estimate = derive_margins(problem, toward)
    assert estimate.margins == () and estimate.unbounded == () and estimate.starts == 0
    assert "no edge is open" in estimate.message


def test_the_derived_margin_makes_u_agree_with_the_closed_loop_beyond_the_edges():
    """Noisy Dubins car (sigma = 0.3 on the heading), accurate configuration, started at or next to
    the edges heading out: the closed loop flies beyond them. With the derived margin U is within
    max(2%, CI95) of the closed loop at every state (measured: worst 1.1%); without it U was off by
    up to 17.6% (0 of 5 within; the slow test below)."""
    problem = problem_from_dict(_dubins(sigma=0.3))
    assert problem.settings.bk_margin == AUTO_MARGIN
    controller, _, bk = solve_segment(problem)
    assert bk.info["bk_margin"] and not bk.info["unbounded_edges"]
    result = closed_loop(controller, _EDGE_STATES, runs=4000, seed_=3)
    assert all(s.within for s in result.states), result


_EDGE_STATES = np.array([[0.0, 9.5, np.pi / 2], [5.0, 10.0, np.pi / 3], [-9.5, 0.0, np.pi],
                         [9.0, -9.0, -np.pi / 4], [3.0, 9.0, np.pi / 2]]).T


@pytest.mark.slow
def test_without_a_margin_u_is_off_beyond_the_edges():
    problem = problem_from_dict(_dubins(sigma=0.3, solver={"bk_margin": {}}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AccuracyWarning)
        controller, _, _ = solve_segment(problem)
    result = closed_loop(controller, _EDGE_STATES, runs=4000, seed_=3)
    assert sum(s.within for s in result.states) <= 2, result


# ---------------------------------------------------------------- presets


def _small(scheme=None, solver=None, target=True) -> dict:
    data = {"axis": [{"name": "x", "lo": 0.0, "hi": 1.0, "n": 11}],
            "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 3}],
            "drift": {"x": "u"}, "diffusion": {"x": "0.1"}}
    if target:
        data["target"] = {"x": [0.9, 1.0]}
    else:
        data["costs"] = {"running": "x**2", "discount": 0.5}
    if scheme is not None:
        data["scheme"] = scheme
    if solver is not None:
        data["solver"] = solver
    return data


@pytest.mark.parametrize(("scheme", "solver", "expected"), [
    (None, None, ("semi-lagrangian", 1.5, "kolmogorov-richardson", AUTO_MARGIN)),
    ({}, None, ("semi-lagrangian", 1.5, "kolmogorov-richardson", AUTO_MARGIN)),
    ({"precision": "single"}, None, ("semi-lagrangian", 1.5, "kolmogorov-richardson", AUTO_MARGIN)),
    ({"accuracy": "accurate", "courant": 3}, {"bk": "kolmogorov"},
     ("semi-lagrangian", 3.0, "kolmogorov", AUTO_MARGIN)),
    ({"accuracy": "fast"}, None, ("upwind", 3.0, "kolmogorov", ())),
    ({"name": "upwind"}, None, ("upwind", 3.0, "kolmogorov", ())),
    ({"name": "semi-lagrangian"}, None, ("semi-lagrangian", 3.0, "kolmogorov", ())),
    (None, {"bk_margin": {"x": [0, 0.2]}},
     ("semi-lagrangian", 1.5, "kolmogorov-richardson", (("x", 0.0, 0.2),))),
])
def test_accuracy_presets_fill_what_the_file_does_not_set(scheme, solver, expected):
    problem = problem_from_dict(_small(scheme, solver))
    got = (problem.scheme.name, problem.scheme.courant, problem.settings.bk_method,
           problem.settings.bk_margin)
    assert got == expected


def test_a_problem_without_a_target_gets_the_scheme_but_no_expected_time_keys():
    problem = problem_from_dict(_small(target=False))
    assert problem.scheme.name == "semi-lagrangian"
    assert problem.settings.bk_method == "kolmogorov" and problem.settings.bk_margin == ()


@pytest.mark.parametrize(("scheme", "solver", "key"), [
    ({"accuracy": "best"}, None, "scheme.accuracy"),
    ({"accuracy": 1}, None, "scheme.accuracy"),
    ({"accuracy": "fast", "name": "semi-lagrangian"}, None, "scheme.name"),
    ({"accuracy": "accurate", "name": "upwind"}, None, "scheme.name"),
    (None, {"bk_margin": "always"}, "solver.bk_margin"),
])
def test_bad_accuracy_keys_are_refused_by_name(scheme, solver, key):
    with pytest.raises(ProblemFileError, match=key.replace(".", r"\.")):
        problem_from_dict(_small(scheme, solver))


def test_the_shipped_paper_file_keeps_the_papers_chain(problems_dir):
    """The paper's file keeps the paper's upwind chain; the accurate file and the mixed fleet's
    kinds, which extend it, get the accurate configuration."""
    from occtoolbox.definition.problem_file import load_problem

    paper = load_problem(problems_dir / "multi_vehicle_intercept.toml")
    assert paper.scheme.name == "upwind" and paper.settings.bk_method == "kolmogorov"
    for name in ("multi_vehicle_intercept_accurate", "intercept_fast_erratic", "intercept_slow_calm"):
        problem = load_problem(problems_dir / f"{name}.toml")
        assert problem.scheme.name == "semi-lagrangian"
        assert problem.settings.bk_method == "kolmogorov-richardson"
        assert problem.settings.bk_margin == AUTO_MARGIN
