"""The a posteriori error estimate of U: against closed forms, through the controller file, and in
the commands that report it (``solve``, ``query --json``, ``check``)."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from occtoolbox import SegmentController, problem_from_dict, solve_segment
from occtoolbox.cli import main
from occtoolbox.definition.problem_file import read_toml
from occtoolbox.problems import path
from occtoolbox.solving.segment import FORMAT_VERSION
from occtoolbox.verification.closed_loop import closed_loop

from reference_problems import brownian_exact


def _brownian(n: int, scheme: str | None = None) -> dict:
    data = read_toml(path("brownian_exit_1d.toml"))
    data["axis"][0]["n"] = n
    data["solver"]["bk"] = "kolmogorov-richardson"
    if scheme:
        data["scheme"] = {"name": scheme}
    return data


#: The semi-Lagrangian chain's error on the Brownian exit does not fall with h (max 0.024, 0.022 and
#: 0.021 at n = 21, 41 and 81, about 1% of U): it is not first order there, so the estimate, which
#: assumes first order, misses it at 1, 3 and 35 of the 21, 41 and 81 states.
SL_NOT_FIRST_ORDER = pytest.mark.xfail(strict=True, reason="the semi-Lagrangian chain is not first "
                                       "order on the 1-D Brownian exit")


@pytest.mark.parametrize("scheme", [None, pytest.param("semi-lagrangian", marks=SL_NOT_FIRST_ORDER)])
@pytest.mark.parametrize("n", [21, 41, 81])
def test_estimate_covers_the_closed_form_error(n, scheme):
    """Brownian exit with drift (closed form), upwind chain: the estimate covers |U - exact| at
    >= 90% of the states and at every state up to 1.5x, and it is within 20x of the worst true error
    (an estimate, not a vacuous bound; measured 0.36, 1.31 and 0.35 for the worst ratio
    error / estimate at n = 21, 41 and 81, and about 8x for max estimate / max error)."""
    controller, hjb, bk = solve_segment(problem_from_dict(_brownian(n, scheme)))
    assert hjb.success and bk.success
    x = controller.problem.coordinates[0]
    error = np.abs(controller.time_grid - brownian_exact(x))
    estimate = controller.error_grid
    assert estimate is not None and estimate.shape == error.shape
    assert np.mean(error <= estimate + 1e-12) >= 0.9
    assert np.all(error <= 1.5 * estimate + 1e-12), np.max(error / np.maximum(estimate, 1e-300))
    assert estimate.max() <= 20 * max(error.max(), 1e-3)


def test_no_estimate_from_the_one_grid_backend():
    """``kolmogorov`` on the upwind chain solves one grid: no estimate, and every report says so
    rather than a number (on the semi-Lagrangian chain it gives one: tests/test_deterministic.py)."""
    controller, _, _ = solve_segment(problem_from_dict(read_toml(path("brownian_exit_1d.toml"))))
    assert controller.error_grid is None
    assert controller.expected_time_error(np.array([1.0])) is None
    assert controller.summary()["U_error"] is None
    result = closed_loop(controller, np.array([[1.0]]), runs=200, dt=0.01, edges="reflect")
    assert result.states[0].covered is None and result.covered is None


def test_estimate_survives_the_file_and_reaches_the_commands(tmp_path, capsys):
    """solve --json summarises the estimate; the file keeps it bit for bit; query --json and check
    --json report it per state; a check with an estimate says whether it covers the error."""
    problem_file = tmp_path / "exit.toml"
    data = _brownian(41)
    lines = [f'name = "{data["name"]}"', "[parameters]", "mu = 0.5", "sigma = 1.0",
             "[[axis]]", 'name = "x"', "lo = 0.0", "hi = 2.0", "n = 41",
             "[[control]]", 'name = "u"', "lo = -0.5", "hi = 0.5", "n = 3",
             "[drift]", 'x = "mu + u"', "[diffusion]", 'x = "sigma"', "[target]", "x = [2.0, 2.0]",
             "[costs]", "running = 1", "penalty = 0", "[scheme]", 'accuracy = "fast"',
             "[solver]", 'hjb = "mca-pi"', 'bk = "kolmogorov-richardson"', "tol = 1e-8",
             "bk_tol = 1e-10"]
    problem_file.write_text("\n".join(lines) + "\n")
    out = tmp_path / "exit.npz"
    assert main(["solve", str(problem_file), "--out", str(out), "--json", "--quiet"]) == 0
    solved = json.loads(capsys.readouterr().out)
    summary = solved["U_error"]
    assert summary["max"] > 0 and 0 < summary["relative_median"] < 0.2

    controller = SegmentController.load(out)
    fresh, _, _ = solve_segment(problem_from_dict(data))
    np.testing.assert_array_equal(controller.error_grid, fresh.error_grid)
    with zipfile.ZipFile(out) as archive:
        assert "U_error.npy" in archive.namelist()
    assert FORMAT_VERSION == 3

    assert main(["query", str(out), "--state", "x=1.0", "--json"]) == 0
    queried = json.loads(capsys.readouterr().out)
    k = int(np.argmin(np.abs(controller.grid.axes[0].points - 1.0)))
    assert queried["U_error"] == pytest.approx(controller.error_grid[k])
    assert queried["U"] == pytest.approx(controller.time_grid[k])

    assert main(["check", str(out), "--state", "x=1.0", "--state", "x=0.5", "--runs", "2000",
                 "--dt", "0.0025", "--edges", "reflect", "--json", "--quiet"]) == 0
    checked = json.loads(capsys.readouterr().out)
    assert checked["covered"] == 2
    for row in checked["states"]:
        assert row["U_error"] > 0 and row["covered"] is True


def test_version_2_files_still_load(tmp_path, small_intercept_controller):
    """A file written before the estimate existed (format v2: no U_error member, the digest over
    V, policy and U) loads, with no estimate."""
    from occtoolbox.solving import segment

    target = tmp_path / "v2.npz"
    c = small_intercept_controller
    arrays = {"V": c.value_grid.astype("<f8"), "policy": c.policy_grid.astype("<i4"),
              "U": c.time_grid.astype("<f8")}
    meta = {"format": segment.FORMAT, "version": 2, "problem_hash": c.problem_hash,
            "description": segment._jsonable(c.description),
            "definition": segment._jsonable(c.problem.definition), "source": c.problem.source,
            "stages": segment._jsonable({k: dict(v) for k, v in c.stages.items()})}
    meta["digest"] = segment._digest(meta, arrays)
    np.savez(target, **arrays, meta=np.frombuffer(segment._canonical(meta), dtype=np.uint8))
    loaded = SegmentController.load(target)
    assert loaded.error_grid is None
    np.testing.assert_array_equal(loaded.time_grid, c.time_grid)


def test_bad_error_estimates_are_refused(tmp_path, small_intercept_controller):
    """A negative estimate given to the controller is an ArgumentError; a file whose U_error member
    was edited to hold one is refused on load with one ControllerFileError naming the array."""
    from dataclasses import replace

    from occtoolbox.errors import ArgumentError, ControllerFileError
    from occtoolbox.solving import segment

    c = small_intercept_controller
    with pytest.raises(ArgumentError, match="error_grid"):
        replace(c, error_grid=np.full(c.grid.size, -1.0))
    target = tmp_path / "bad.npz"
    arrays = {"V": c.value_grid.astype("<f8"), "policy": c.policy_grid.astype("<i4"),
              "U": c.time_grid.astype("<f8"), "U_error": np.full(c.grid.size, -1.0)}
    meta = {"format": segment.FORMAT, "version": 3, "problem_hash": c.problem_hash,
            "description": segment._jsonable(c.description),
            "definition": segment._jsonable(c.problem.definition), "source": c.problem.source,
            "stages": segment._jsonable({k: dict(v) for k, v in c.stages.items()})}
    meta["digest"] = segment._digest(meta, arrays)  # a consistent digest: only the values are bad
    np.savez(target, **arrays, meta=np.frombuffer(segment._canonical(meta), dtype=np.uint8))
    with pytest.raises(ControllerFileError, match="U_error"):
        SegmentController.load(target)


def test_an_uncertain_flag_says_how_far_off_u_may_be():
    """The warning on states whose two grids disagree gives the estimate's size there, relative to
    U, and info holds the same numbers, computed from the per-state estimate."""
    import warnings

    from occtoolbox.errors import AccuracyWarning

    problem = problem_from_dict(_brownian(41, "semi-lagrangian"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, _, bk = solve_segment(problem)
    flagged = bk.info["uncertain_index"]
    assert flagged.size > 0
    relative = bk.info["error_estimate"][flagged] / bk.value[flagged]
    assert bk.info["uncertain_relative_error"] == {"median": pytest.approx(np.median(relative)),
                                                   "max": pytest.approx(relative.max())}
    text = next(str(w.message) for w in caught if issubclass(w.category, AccuracyWarning))
    assert f"up to {relative.max():.0%}" in text and f"{np.median(relative):.0%} of U" in text
