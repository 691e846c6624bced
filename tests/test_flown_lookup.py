"""``[solver] lookup``: the feedback law U is the expected time of, and every flight's default.

The accurate preset of a noisy problem flies its controls interpolated (``"linear"``): with the
nearest node's piecewise-constant law, the two grids' errors of the accurate intercept fell by 1.69
per halving instead of 2, and the first-order extrapolation kept about +1% of bias; with the
interpolated law they fell by 2.00 and 2.15 and the bias was -0.00% and -0.54% (docs/validation.md,
"The lookup U is computed for"; the slow test in tests/test_semi_lagrangian.py holds it).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from occtoolbox import problem_from_dict, solve_segment
from occtoolbox.cli import main
from occtoolbox.definition.problem_file import read_toml
from occtoolbox.errors import ArgumentError, ProblemFileError
from occtoolbox.problems import path as shipped
from occtoolbox.solvers.kolmogorov import FlownLookup, flown_chain
from occtoolbox.verification.closed_loop import closed_loop


def _small_accurate(**solver) -> dict:
    """The accurate intercept file on a coarse grid (20 x 24 x 24), with ``solver`` keys added."""
    data = read_toml(shipped("multi_vehicle_intercept_accurate.toml"))
    for axis in data["axis"]:
        axis.update({"r": {"n": 20}, "phi": {"step": 15}, "alpha": {"step": 15}}[axis["name"]])
    data["solver"] = {**data.get("solver", {}), **solver}
    return data


@pytest.fixture(scope="module")
def linear_controller():
    with pytest.warns(Warning):  # U is uncertain next to the target on so coarse a grid
        controller, hjb, bk = solve_segment(problem_from_dict(_small_accurate(), "small"))
    assert hjb.success and bk.success
    return controller


def test_the_accurate_preset_flies_a_noisy_problem_interpolated_and_a_deterministic_one_nearest():
    noisy = problem_from_dict(_small_accurate(), "noisy")
    assert noisy.settings.bk_method == "kolmogorov-richardson" and noisy.settings.lookup == "linear"
    assert noisy.describe()["lookup"] == "linear"  # a controller of the other law is not served
    nearest = problem_from_dict(_small_accurate(lookup="nearest"), "asked")
    assert nearest.settings.lookup == "nearest" and "lookup" not in nearest.describe()
    assert nearest.hash != noisy.hash
    data = _small_accurate()
    data["parameters"]["sigma"] = 0.0
    deterministic = problem_from_dict(data, "sigma 0")
    assert (deterministic.settings.bk_method, deterministic.settings.lookup) == ("kolmogorov",
                                                                                  "nearest")
    asked = problem_from_dict({**data, "solver": {**data["solver"], "lookup": "linear"}}, "asked")
    assert asked.settings.lookup == "linear"  # a file's own key wins
    paper = problem_from_dict(read_toml(shipped("multi_vehicle_intercept.toml")), "paper")
    assert paper.settings.lookup == "nearest" and "lookup" not in paper.describe()


def test_a_lookup_that_is_not_one_is_named_by_its_key():
    with pytest.raises(ProblemFileError, match=r"solver\.lookup.*nearest.*linear.*'cubic'"):
        problem_from_dict(_small_accurate(lookup="cubic"), "bad")
    from occtoolbox.definition.problem import SolverSettings

    with pytest.raises(ArgumentError, match="lookup must be one of"):
        SolverSettings(lookup="bilinear")


def test_the_flown_chain_reads_the_controls_as_the_controller_does(linear_controller):
    """The law the Kolmogorov chains fly equals ``SegmentController.control`` with the
    controller's lookup, at random states and at states within a cell of the target's faces."""
    c = linear_controller
    problem = c.problem
    lookup = FlownLookup(problem, c.policy_grid)
    rng = np.random.default_rng(5)
    grid = problem.grid
    lo = np.array([a.lo for a in grid.axes])
    hi = np.array([a.hi for a in grid.axes])
    x = lo[:, None] + (hi - lo)[:, None] * rng.random((3, 2000))
    near = np.array([[5.0 + 12 * t for t in rng.random(500)],
                     np.radians(rng.uniform(-30, 30, 500)), np.radians(rng.uniform(-40, 40, 500))])
    for states in (x, near):
        np.testing.assert_allclose(lookup(states)[0], c.control(states, "linear"), rtol=0,
                                   atol=1e-15)
    assert not np.allclose(c.control(x, "linear"), c.control(x, "nearest"))
    # at the refined grid's nodes the chain holds the interpolated controls, not a node's
    fine_problem, chain = flown_chain(problem, c.policy_grid, grid.refined())
    assert chain.n_controls == 1 and fine_problem.grid.size == chain.n_states


def test_every_flight_defaults_to_the_controllers_lookup(linear_controller, tmp_path, capsys):
    c = linear_controller
    assert c.lookup == "linear"
    x = np.array([[100.0], [0.3], [2.0]])
    assert closed_loop(c, x, runs=20, dt=0.2, seed=1).lookup == "linear"
    assert closed_loop(c, x, runs=20, dt=0.2, seed=1, lookup="nearest").lookup == "nearest"
    np.testing.assert_array_equal(c.control(x), c.control(x, "linear"))
    saved = c.save(tmp_path / "c.npz")
    from occtoolbox.solving.segment import SegmentController

    assert SegmentController.load(saved).lookup == "linear"
    assert main(["query", str(saved), "--state", "r=100,phi=17,alpha=115", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["lookup"] == "linear"
    assert payload["u"] == pytest.approx(float(c.control(c.parse_state("r=100,phi=17,alpha=115"))[0]))
    assert main(["check", str(saved), "--state", "r=100,phi=17,alpha=115", "--runs", "20", "--dt",
                 "0.2", "--json", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["settings"]["lookup"] == "linear"
    assert main(["export", str(saved), "--format", "c", "--out", str(tmp_path / "c"), "--json",
                 "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["lookup"] == "linear"
    xr = pytest.importorskip("xarray")
    assert xr is not None and c.to_xarray().attrs["lookup"] == "linear"


def test_a_simulation_that_flies_another_lookup_than_u_assumes_says_so(linear_controller):
    import warnings

    from occtoolbox.errors import AccuracyWarning
    from occtoolbox.intercept.scenario import SimulationOptions, load_scenario
    from occtoolbox.intercept.simulate import simulate

    scenario = load_scenario(shipped("five_vehicle_scenario.toml"))
    with pytest.warns(AccuracyWarning, match=r"\[simulation\] lookup = 'linear'"):
        simulate(linear_controller, scenario, SimulationOptions(runs=2, max_time=20,
                                                                lookup="nearest"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", AccuracyWarning)
        for lookup in ("linear", None):  # named, or the controller's own
            result = simulate(linear_controller, scenario,
                              SimulationOptions(runs=2, max_time=20, lookup=lookup))
            assert result.lookup == "linear"


def test_a_bad_lookup_in_a_file_is_one_line_from_the_command_line(tmp_path, capsys):
    text = shipped("multi_vehicle_intercept_accurate.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[solver]\n", "[solver]\nlookup = \"cubic\"\n", 1))
    assert main(["solve", str(bad), "--out", str(tmp_path / "c.npz"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "solver.lookup" in err[0] and "Traceback" not in err[0], err
    assert not (tmp_path / "c.npz").exists()
