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
