"""Grid-convergence study: observed order, Richardson value and its uncertainty against closed forms."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from occtoolbox.cli import main
from occtoolbox.definition.problem import SolverSettings
from occtoolbox.definition.scheme import Scheme
from occtoolbox.errors import ArgumentError, ResourceError
from occtoolbox.verification.convergence import extrapolate, grid_convergence, observed_order, scaled_problem

from reference_problems import brownian_exact, brownian_exit


@pytest.mark.parametrize("p", [1.0, 2.0, 1.5])
def test_order_and_value_of_a_synthetic_sequence(p):
    """U(h) = 3 + 0.7 h^p on h = 1, 0.5, 0.25 (and uneven ratios): order p and value 3 come back."""
    for h in ([1.0, 0.5, 0.25], [1.0, 0.55, 0.26]):
        U = [3 + 0.7 * x**p for x in h]
        order, value, unc, note = extrapolate(U, h)
        assert note == "monotone"
        assert abs(order - p) < 1e-8
        assert abs(value - 3.0) < 1e-8
        assert unc == pytest.approx(1.25 * abs(U[-1] - U[-2]) / ((h[-2] / h[-1]) ** p - 1))


def test_unreliable_sequences_are_flagged():
    order, note = observed_order(1.0, 1.2, 0.9, 2.0, 2.0)
    assert order is None and "oscillatory" in note
    order, value, unc, note = extrapolate([1.0, 1.1, 1.5], [1.0, 0.5, 0.25])
    assert "diverging" in note and "safety factor of 3" in note and order < 0
    assert unc == pytest.approx(3.0 * 0.4 / 1.0)
    order, value, unc, note = extrapolate([2.0, 1.5], [1.0, 0.5])
    assert order is None and value == pytest.approx(1.0) and unc == pytest.approx(1.5)
    assert extrapolate([2.0], [1.0])[1] is None


@pytest.mark.parametrize("scheme", ["upwind", "semi-lagrangian"])
def test_brownian_study_brackets_the_exact_time(scheme):
    """On the 1-D exit time (closed form) the observed order is about 1 for both schemes and the
    exact value lies within the extrapolation's uncertainty; for the upwind chain, whose error is
    smooth in h, the extrapolation is closer than the finest level. (The semi-Lagrangian finest level
    happens to be within 3e-5 at x = 1 while its order there is still 1.3, so the extrapolation
    overshoots it, though within its uncertainty.)"""
    # tight: controls within 4 tol of each other count as tied, and near the reflecting wall, where
    # V is flat, a loose tol ties them on fine grids and moves U there by 5e-4
    problem = brownian_exit(21).with_(scheme=Scheme(scheme),
                                      settings=SolverSettings(tol=1e-10, bk_tol=1e-11))
    x = np.array([[0.0, 1.0]])
    study = grid_convergence(problem, x, levels=4, coarsest=1.0)
    assert [lv.shape for lv in study.levels] == [(21,), (41,), (81,), (161,)]
    exact = brownian_exact(x[0])
    for s, e in zip(study.states, exact, strict=True):
        assert 0.6 <= s.order <= 1.6, s
        assert abs(s.extrapolated - e) <= s.uncertainty, (s, e)
        if scheme == "upwind":
            assert abs(s.extrapolated - e) < abs(s.U[-1] - e)


def test_scaled_problem_keeps_bounds_and_refuses_to_lose_the_target():
    problem = brownian_exit(41)
    finer = scaled_problem(problem, 0.5)
    assert finer.grid.shape == (81,) and finer.grid.axes[0].hi == 2.0
    with pytest.raises(ArgumentError, match="points"):
        scaled_problem(problem, 50.0)


def test_levels_that_do_not_fit_are_skipped(monkeypatch):
    # about 550 bytes per state: 41 and 81 states fit in 0.8 x 70 kB, 161 do not
    monkeypatch.setenv("OCCTOOLBOX_MEMORY_LIMIT", str(70_000))
    study = grid_convergence(brownian_exit(41), np.array([[0.5]]), levels=4, coarsest=1.0)
    assert [lv.shape for lv in study.levels] == [(41,), (81,)] and len(study.skipped) == 1
    assert "needs about" in study.skipped[0]


def test_a_study_whose_coarsest_level_does_not_fit_is_refused(monkeypatch, capsys, tmp_path):
    """With no level solved there is no study: one line naming --coarsest, exit 2, and no plot
    (it used to exit 0 and write an empty one)."""
    from occtoolbox.problems import path

    # 41 and 81 states fit in 0.8 x 70 kB (the file loads), 161 do not
    monkeypatch.setenv("OCCTOOLBOX_MEMORY_LIMIT", str(70_000))
    with pytest.raises(ResourceError, match="--coarsest"):
        grid_convergence(brownian_exit(41), np.array([[0.5]]), levels=2, coarsest=0.25)
    png = tmp_path / "c.png"
    code = main(["converge", str(path("brownian_exit_1d.toml")), "--state", "x=0.5", "--levels", "2",
                 "--coarsest", "0.25", "--plot", str(png)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--coarsest" in err[0] and not png.exists()


def test_cli_converge_json(capsys, tmp_path):
    from occtoolbox.problems import path

    png = tmp_path / "conv.png"
    code = main(["converge", str(path("brownian_exit_1d.toml")), "--state", "x=0.5", "--levels",
                 "3", "--coarsest", "2", "--json", "--quiet", "--plot", str(png)])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert [lv["states"] for lv in out["levels"]] == [21, 41, 81]
    (state,) = out["states"]
    assert math.isfinite(state["extrapolated"]) and state["order"] > 0
    assert png.stat().st_size > 1000
    assert main(["converge", str(path("brownian_exit_1d.toml")), "--state", "x=0.5", "--plot",
                 str(png), "--quiet"]) == 2  # the plot exists: refused before any solve


@pytest.mark.parametrize("argv, message", [
    (["--state", "y=1"], "y"),
    (["--state", "x=0.5", "--levels", "0"], "levels"),
    (["--state", "x=0.5", "--coarsest", "-2"], "coarsest"),
    (["--state", "x=0.5", "--coarsest", "80"], "points"),
])
def test_cli_converge_bad_arguments(argv, message, capsys):
    """Each mistake gives one line naming the argument, and exit code 2."""
    from occtoolbox.problems import path

    with pytest.raises(SystemExit) as exc:  # argparse errors exit; library errors return 2
        code = main(["converge", str(path("brownian_exit_1d.toml")), "--quiet", *argv])
        raise SystemExit(code)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
