"""Cross-solver validation: CasADi, LP and Riccati references, and the validate command."""

from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

from occtoolbox import ArgumentError, SolverNotFoundError, get_solver, load_problem, problem_from_dict
from occtoolbox.cli import main
from occtoolbox.verification import validation as val

needs_casadi = pytest.mark.skipif(importlib.util.find_spec("casadi") is None, reason="casadi missing")


def assert_all_pass(checks):
    failed = [c for c in checks if c.passed is False]
    assert not failed, val.format_table(failed)
    assert any(c.passed for c in checks)


def test_brownian_lp_vi_pi_and_closed_form():
    assert_all_pass(val.brownian_case(quick=True))


def test_lqr_against_riccati():
    assert_all_pass(val.lqr_case(quick=True))


@pytest.mark.slow  # 2-5 minutes on 2 cores: the default suite keeps to 10
@needs_casadi
def test_double_integrator_casadi_and_mca():
    assert_all_pass(val.double_integrator_case(quick=True))


@pytest.mark.slow  # 2-5 minutes on 2 cores: the default suite keeps to 10
@needs_casadi
def test_dubins_casadi_ompl_closed_form():
    checks = val.dubins_case(quick=True)
    assert_all_pass(checks)
    assert all(c.passed is not None for c in checks)  # ompl is a test dependency: nothing skipped


def test_cs_closed_form_by_hand():
    # straight ahead: no turn needed
    assert val.dubins_cs_length(7.0, 0.0, 2.0) == pytest.approx(7.0)
    # a point on the left turning circle's far side: half a turn then nothing
    assert val.dubins_cs_length(0.0, 4.0 + 1e-12, 2.0) == pytest.approx(math.pi * 2.0, rel=1e-5)


@needs_casadi
@pytest.mark.slow
def test_intercept_mca_converges_to_casadi():
    report = val.Report()
    assert_all_pass(val.intercept_case(quick=False, report=report))


@pytest.mark.slow  # 2-5 minutes on 2 cores: the default suite keeps to 10
@needs_casadi
def test_intercept_quick_case():
    report = val.Report()
    checks = val.intercept_case(quick=True, report=report)
    assert_all_pass(checks)
    assert len(report.convergence["cases"]) == 3
    # a T* the solver cannot confirm is reported, not used as a reference; two of the three are
    # confirmed on the quick grids, (60, -45, 90) only with the 518,400-state policy (slow test)
    assert sum(c.passed is True for c in checks) >= 2


@needs_casadi
def test_casadi_failure_is_a_status_not_a_number(problems_dir):
    from occtoolbox.definition.problem_file import read_toml

    data = read_toml(problems_dir / "dubins_point.toml")
    data["control"][0].update(lo=0.0, hi=0.0)  # cannot turn: a point behind is unreachable
    data["target"] = {"x": [-10.0, -10.0], "y": [3.0, 3.0]}
    r = get_solver("casadi-mintime").solve(problem_from_dict(data), x0=np.zeros(3))
    assert r.status == "failed" and not r.success
    assert np.isnan(r.value) and "no initial guess converged" in r.message
    assert r.info["converged_guesses"] == 0


def test_missing_casadi_says_how_to_install(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "casadi" else real(name, *a))
    with pytest.raises(SolverNotFoundError, match=r"pip install 'occtoolbox\[casadi\]'"):
        get_solver("casadi-mintime")


def test_casadi_refuses_callable_dynamics():
    from reference_problems import brownian_exit

    ok, why = get_solver("casadi-mintime").can_solve(brownian_exit(11))
    assert not ok and "expressions" in why


def test_lp_refuses_large_grids(problems_dir):
    problem = load_problem(problems_dir / "multi_vehicle_intercept.toml")
    with pytest.raises(ArgumentError, match=r"constraints .* can take hours"):
        get_solver("mca-lp").solve(problem)


def test_lp_matches_value_iteration_on_double_integrator(problems_dir):
    from occtoolbox import SolveOptions

    problem = load_problem(problems_dir / "double_integrator_2d.toml")
    lp = get_solver("mca-lp").solve(problem)
    vi = get_solver("mca-vi").solve(problem, options=SolveOptions(tol=1e-9, max_iterations=10**6))
    assert lp.success
    assert np.abs(lp.value - vi.value).max() <= 1e-6


@pytest.mark.slow  # about 30 s on 2 cores: the default suite keeps to 10 minutes
@needs_casadi
def test_mintime_cli_json(problems_dir, capsys, tmp_path):
    plot = tmp_path / "path.png"
    code = main(["mintime", str(problems_dir / "double_integrator_2d.toml"), "--state", "x=0.5,v=0.2",
                 "--json", "--plot", str(plot)])
    data = json.loads(capsys.readouterr().out)
    assert code == 0 and data["status"] == "converged"
    assert set(data) >= {"T", "status", "converged_guesses", "trajectory"}
    assert data["trajectory"][0]["x"] == pytest.approx(0.5) and "u" in data["trajectory"][0]
    # the shipped file's target is a box around the origin: reached before the origin itself
    assert 0.5 * val._di_exact(0.5, 0.2) < data["T"] < val._di_exact(0.5, 0.2)
    end = data["trajectory"][-1]
    assert abs(end["x"]) <= 0.05 + 1e-6 and abs(end["v"]) <= 0.05 + 1e-6
    assert plot.stat().st_size > 5000
    assert main(["mintime", str(problems_dir / "double_integrator_2d.toml"), "--state", "x=0.5,v=0.2",
                 "--plot", str(plot)]) == 2  # refuses to overwrite the plot


@pytest.mark.slow
def test_validate_cli_quick_json(capsys):
    code = main(["validate", "--quick", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == 0 and data["passed"]
