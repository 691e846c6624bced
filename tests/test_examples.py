"""Every example of the gallery (docs/examples/) in quick mode, each against its reference."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"
sys.path.insert(0, str(EXAMPLES))


def load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def assert_closed_loop_agrees(rows):
    """U within max(2% of the Monte Carlo mean, the 95% CI half-width) of the closed loop."""
    for row in rows:
        half = row["ci95"][1] - row["mc_mean"]
        assert row["reached"] == 1.0, row
        assert abs(row["U"] - row["mc_mean"]) <= max(0.02 * row["mc_mean"], half), row


def test_zermelo_river(tmp_path):
    result = load("zermelo_river").run(quick=True, out=tmp_path / "z.png")
    assert result["hjb"] == result["bk"] == "converged"
    assert_closed_loop_agrees(result["checks"])
    assert (tmp_path / "z.png").stat().st_size > 10_000


def test_noisy_double_integrator(tmp_path):
    module = load("double_integrator")
    # the closed form the example quotes for sigma = 0: from rest at x, T* = 2 sqrt(|x|)
    assert module.minimum_time(0.6, 0.0) == pytest.approx(2 * 0.6**0.5)
    assert module.minimum_time(0.0, 1.0) == pytest.approx(1 + 2**0.5)
    result = module.run(quick=True, out=tmp_path / "di.png")
    assert result["hjb"] == result["bk"] == "converged"
    assert_closed_loop_agrees(result["checks"])


def test_dubins_car_around_an_obstacle(tmp_path):
    result = load("dubins_obstacle").run(quick=True, out=tmp_path / "d.png")
    assert result["hjb"] == result["bk"] == "converged"
    assert_closed_loop_agrees(result["checks"])


def test_intercept_with_the_supervisor_from_the_command_line(tmp_path):
    """Run as a user would; Theorem 1(a) and (b) must hold in every run."""
    out = subprocess.run([sys.executable, str(EXAMPLES / "intercept_switching.py"), "--quick",
                          "--out", str(tmp_path / "i.png")], capture_output=True, text=True,
                         timeout=600, check=True)
    result = json.loads(out.stdout)
    assert result["theorem_a_holds"] and result["theorem_b_holds"]
    assert result["max_switches"] <= result["switch_bound"]
    assert result["switching"]["uncaptured"] == result["no_switching"]["uncaptured"] == 0
    assert sum(result["switching"]["switch_histogram"][1:]) > 0  # the supervisor did switch
    assert (tmp_path / "i.png").is_file()
