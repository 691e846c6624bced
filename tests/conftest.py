"""Shared fixtures. Reference problems live in reference_problems.py with their expected values."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))

if importlib.util.find_spec("occtoolbox.solvers") is None:  # pragma: no cover - set-up guard
    raise RuntimeError("occtoolbox is not installed: run `pip install '.[test]'` (see README.md)")


@pytest.fixture(scope="session")
def problems_dir() -> Path:
    from occtoolbox.problems import path

    return path("multi_vehicle_intercept.toml").parent


@pytest.fixture(scope="session")
def small_intercept():
    """The paper's segment on a coarse grid (20 x 24 x 24): same physics, seconds to solve."""
    from reference_problems import coarse_intercept

    return coarse_intercept(20, "small_intercept")


@pytest.fixture(scope="session")
def small_intercept_controller(small_intercept):
    from occtoolbox import solve_segment

    controller, hjb, bk = solve_segment(small_intercept)
    assert hjb.success and bk.success
    return controller


@pytest.fixture()
def small_files(tmp_path, problems_dir):
    """A coarse copy of the paper problem and of the shipped scenario."""
    from reference_problems import coarse_intercept_text

    problem = tmp_path / "small.toml"
    problem.write_text(coarse_intercept_text())
    scen = (problems_dir / "five_vehicle_scenario.toml").read_text()
    scen = scen.replace('problem = "multi_vehicle_intercept.toml"', 'problem = "small.toml"')
    scen = scen.replace("runs = 1000", "runs = 60")
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(scen)
    return problem, scenario
