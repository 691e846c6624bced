"""casadi-mintime: global minimum time or an honest "uncertain" (issue 9, item 4).

References: the Euclidean shortest path around a box (closed form), OMPL's Dubins shortest paths
for the intercept of a stationary vehicle, and synthetic attempt lists for the status rules.
"""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

from occtoolbox import get_solver, problem_from_dict
from occtoolbox.cli import main
from occtoolbox.solving.result import CONVERGED, UNCERTAIN

needs_casadi = pytest.mark.skipif(importlib.util.find_spec("casadi") is None, reason="casadi missing")

# A point steering its heading directly (speed 1) from (-3, 0) to a small box at (3, 0), around
# the avoid box [-1, 1]^2. The shortest path is the taut string over a corner:
# (-3, 0) -> (-1, 1) -> (1, 1) -> (2.9, 0.1), of length sqrt(5) + 2 + sqrt(1.9^2 + 0.9^2).
AROUND_A_BOX = {
    "name": "around_a_box",
    "axis": [{"name": "x", "lo": -5, "hi": 5, "n": 41}, {"name": "y", "lo": -5, "hi": 5, "n": 41}],
    "control": [{"name": "th", "lo": -math.pi, "hi": math.pi, "n": 17}],
    "drift": {"x": "cos(th)", "y": "sin(th)"},
    "target": {"x": [2.9, 3.1], "y": [-0.1, 0.1]},
    "avoid": [{"x": [-1, 1], "y": [-1, 1]}],
    "costs": {"running": 1, "penalty": 100},
}
TAUT_STRING = math.sqrt(5) + 2 + math.hypot(1.9, 0.9)


@pytest.mark.slow  # about 60 s on 2 cores: the default suite keeps to 10 minutes
@needs_casadi
def test_box_avoid_set_matches_the_taut_string():
    from occtoolbox.solvers.casadi_mintime import resimulate
    from occtoolbox.solving.options import MinTimeOptions

    problem = problem_from_dict(AROUND_A_BOX)
    solver = get_solver("casadi-mintime")
    assert solver.can_solve(problem) == (True, "")
    r = solver.solve(problem, x0=np.array([-3.0, 0.0]), options=MinTimeOptions(intervals=40))
    T = float(r.value)
    # never shorter than the string (the path stays out of the box), at most 0.5% longer
    assert TAUT_STRING * (1 - 1e-4) <= T <= TAUT_STRING * 1.005, (T, TAUT_STRING)
    assert r.residual <= 1e-6  # target and avoid violation, re-integrated on a finer step
    path = resimulate(problem, np.array([-3.0, 0.0]), T, r.info["trajectory"]["u"])
    inside = (np.abs(path[0, :-1]) < 1 - 1e-6) & (np.abs(path[1, :-1]) < 1 - 1e-6)
    assert not inside.any()
    assert r.status == CONVERGED, r.message


@pytest.mark.slow  # 2-5 minutes on 2 cores: the default suite keeps to 10
@needs_casadi
def test_stationary_vehicle_intercept_against_ompl():
    """Three random states of the paper's intercept with v_G = 0 against OMPL's Dubins shortest
    path to the tail sector: never below it, and within 0.5% unless the status is "uncertain" (the
    first of these states is a miss the solver flags; the 30-state run is the slow test below)."""
    from occtoolbox.verification import validation as val

    checks = val.dubins_intercept_case(quick=True)
    assert len(checks) == 3 and all(c.passed for c in checks), [(c.quantity, c.note) for c in checks]
    within = [c for c in checks if "MISSED" not in c.note]
    assert len(within) >= 2 and all(c.error <= 5e-3 for c in within)


@needs_casadi
@pytest.mark.slow
def test_thirty_stationary_vehicle_intercepts_against_ompl():
    from occtoolbox.verification import validation as val

    checks = val.dubins_intercept_case(quick=False)
    assert len(checks) == 30
    assert all(c.passed for c in checks), [(c.quantity, c.error, c.note) for c in checks if not c.passed]
    missed = [c for c in checks if "MISSED" in c.note]
    print(f"{30 - len(missed)} of 30 within 0.5% of OMPL; misses (all flagged): "
          f"{[(c.quantity, round(c.error, 3)) for c in missed]}")


def _attempts(*values):
    return [{"guess": f"g{i}", "T": v} if v is not None else {"guess": f"g{i}"}
            for i, v in enumerate(values)]


def test_local_optima_group_and_sort():
    from occtoolbox.solvers.casadi_mintime import local_optima

    optima = local_optima(_attempts(253.9, 118.56, None, 118.5600001, 253.9000002, 300.0), 1e-4)
    assert [round(o["T"], 2) for o in optima] == [118.56, 253.9, 300.0]
    assert [len(o["guesses"]) for o in optima] == [2, 2, 1]


@pytest.mark.parametrize(("values", "rollout", "status", "says"), [
    ((118.56, 118.56, 253.9), None, CONVERGED, "confirmed by 2 guesses"),
    ((118.56, 253.9), 120.0, CONVERGED, "within 2%"),
    ((118.56, 253.9, 253.9), 150.0, UNCERTAIN, "may be a local optimum"),
    ((253.9, 253.9), 118.56, UNCERTAIN, "missed the global one"),   # two guesses, but the
])                                                                  # rollout is faster
def test_status_is_converged_only_when_confirmed(values, rollout, status, says):
    from occtoolbox.solvers.casadi_mintime import _confirm, local_optima
    from occtoolbox.solving.options import MinTimeOptions

    optima = local_optima(_attempts(*values), 1e-4)
    got, message = _confirm(optima[0]["T"], optima, rollout, MinTimeOptions())
    assert got == status and says in message, message


def test_coarse_deterministic_problem(problems_dir):
    from occtoolbox import load_problem
    from occtoolbox.solvers.casadi_mintime import coarse_deterministic

    problem = load_problem(problems_dir / "multi_vehicle_intercept.toml")
    coarse = coarse_deterministic(problem, 40_000)
    assert coarse.grid.shape == (50, 36, 36)        # halved once: 64,800 states
    assert coarse.target_mask.any()
    _, s = coarse.sde.evaluate(coarse.coordinates[:, :100], problem.controls.values[0])
    assert not s.any()                              # sigma = 0
    # a point target keeps its axes' resolution, so that the target still holds a node
    dubins = load_problem(problems_dir / "dubins_point.toml")
    small = coarse_deterministic(dubins, 10_000)
    assert small.grid.shape[:2] == dubins.grid.shape[:2] and small.target_mask.any()


@needs_casadi
@pytest.mark.parametrize(("state", "words"), [("x=0,y=0", "avoid set"), ("x=3,y=0", "target")])
def test_mintime_refuses_a_start_in_the_avoid_set_or_target(tmp_path, capsys, state, words):
    """From inside the avoid set no path avoids it (IPOPT used to report `converged` and a T*); from
    the target T* is 0. Both: one line naming the start, exit 2, no T* printed."""
    lines = ['name = "around_a_box"', "[[axis]]", 'name = "x"', "lo = -5", "hi = 5", "n = 41",
             "[[axis]]", 'name = "y"', "lo = -5", "hi = 5", "n = 41", "[[control]]", 'name = "th"',
             "lo = -3.14159", "hi = 3.14159", "n = 17", "[drift]", 'x = "cos(th)"', 'y = "sin(th)"',
             "[target]", "x = [2.9, 3.1]", "y = [-0.1, 0.1]", "[[avoid]]", "x = [-1, 1]", "y = [-1, 1]",
             "[costs]", "running = 1", "penalty = 100"]
    f = tmp_path / "box.toml"
    f.write_text("\n".join(lines) + "\n")
    code = main(["mintime", str(f), "--state", state])
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert code == 2 and captured.out == "" and len(err) == 1 and words in err[0], err


@pytest.mark.slow  # about 28 s on 2 cores: the default suite keeps to 10 minutes
@needs_casadi
def test_mintime_cli_reports_local_optima(problems_dir, capsys):
    code = main(["mintime", str(problems_dir / "double_integrator_2d.toml"), "--state",
                 "x=0.5,v=0.2", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0 and data["status"] == "converged"
    assert data["local_optima"][0]["T"] == pytest.approx(data["T"])
    assert len(data["local_optima"][0]["guesses"]) >= 2 or "within" in data["message"]
    assert data["rollout"]["states"] > 0 and data["violation"] <= 1e-6


@pytest.mark.parametrize(("field", "value", "says"), [
    ("agree", 1.5, "agree must lie in (0, 1)"), ("same", 0.0, "same"),
    ("rollout_states", 2, "rollout_states"), ("switch_fractions", (0.2, 1.0), "switch_fractions"),
    ("rollout", "yes", "rollout"), ("sharpness", -1.0, "sharpness"),
])
def test_bad_mintime_options_are_refused(field, value, says):
    from occtoolbox import ArgumentError
    from occtoolbox.solving.options import MinTimeOptions

    with pytest.raises(ArgumentError) as info:
        MinTimeOptions(**{field: value})
    assert says in str(info.value), str(info.value)
