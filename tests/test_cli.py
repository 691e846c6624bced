"""The command line: JSON output, refusal to overwrite, one-line errors, figures."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from occtoolbox.cli import main
from occtoolbox.definition.problem_file import read_toml


def run_json(capsys, argv):
    code = main(argv)
    out = capsys.readouterr().out
    return code, json.loads(out)  # exactly one JSON object on stdout


def test_solve_and_query_json(tmp_path, capsys, problems_dir):
    out = tmp_path / "b.npz"
    code, data = run_json(capsys, ["solve", str(problems_dir / "brownian_exit_1d.toml"), "--out",
                                   str(out), "--json", "--quiet"])
    assert code == 0 and out.is_file()
    assert {"states", "hjb", "bk", "U_max", "U_min", "switch_bound"} <= set(data)
    assert set(data["hjb"]) == {"method", "iterations", "residual", "seconds"}
    assert data["states"] == 41
    code, q = run_json(capsys, ["query", str(out), "--state", "x=0", "--json"])
    assert code == 0 and set(q) == {"V", "U", "U_error", "u", "lookup"}
    assert q["U_error"] is None  # the one-grid kolmogorov gives no estimate
    assert q["U"] == pytest.approx(data["U_max"])
    assert q["u"] == pytest.approx(0.5)
    # refuses to overwrite without --force
    code = main(["solve", str(problems_dir / "brownian_exit_1d.toml"), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "--force" in err and str(out) in err
    assert main(["solve", str(problems_dir / "brownian_exit_1d.toml"), "--out", str(out), "--quiet",
                 "--force", "--json"]) == 0


def test_bad_problem_file_gives_one_line_error(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text("name = 'x'\n")
    assert main(["solve", str(f), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(f) in err and "axis" in err


def test_query_lookup_and_bad_state(tmp_path, capsys, problems_dir):
    out = tmp_path / "b.npz"
    main(["solve", str(problems_dir / "brownian_exit_1d.toml"), "--out", str(out), "--quiet"])
    capsys.readouterr()
    code, _q = run_json(capsys, ["query", str(out), "--state", "x=0.025", "--lookup", "linear",
                                "--json"])
    assert code == 0
    assert main(["query", str(out), "--state", "y=1"]) == 2
    assert "missing ['x']" in capsys.readouterr().err


def test_simulate_json(small_files, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path / "cache"))
    _problem, scenario = small_files
    code, s = run_json(capsys, ["simulate", str(scenario), "--json", "--quiet", "--runs", "40"])
    assert code == 0
    assert set(s) == {"runs", "mean_time", "ci95", "switch_histogram", "max_switches", "uncaptured",
                      "lookup"}
    assert s["lookup"] == "nearest"  # the scenario's [simulation] lookup
    assert s["runs"] == 40 and sum(s["switch_histogram"]) + s["uncaptured"] == 40
    code, n = run_json(capsys, ["simulate", str(scenario), "--json", "--quiet", "--runs", "40",
                                "--no-switching"])
    assert n["max_switches"] == 0
    assert list((tmp_path / "cache" / "occtoolbox").glob("*.npz"))  # cached by hash


def test_reproduce_writes_figures_and_refuses_overwrite(small_files, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path / "cache"))
    _, scenario = small_files
    out = tmp_path / "figs"
    code, r = run_json(capsys, ["reproduce", "--out", str(out), "--scenario", str(scenario),
                                "--json", "--quiet"])
    assert code == 0
    for name in ("fig3_switch_bound.png", "fig4_trajectories.png", "fig5_expected_times.png",
                 "fig6_switch_histogram.png"):
        f = out / name
        assert f.stat().st_size > 5000 and f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "results.json").read_text())["switching"]["runs"] == 60
    assert r["cache"]["hit"] is False and r["theorem_a_holds"]
    # the fixed scenario over 5 seeds, the first being the table's own run
    assert r["seeds"]["seeds"] == [r["seeds"]["seeds"][0] + k for k in range(5)]
    assert r["seeds"]["switching"]["means"][0] == r["switching"]["mean_time"]
    # Theorem 1(b) with the threshold: no run switches more often than its bound (9)
    assert r["threshold"]["bound_holds"] and r["threshold"]["max_switches"] <= \
        r["threshold"]["switch_bound"]
    assert r["ensemble"] is None  # only for the shipped scenario, whose problem it uses
    before = (out / "results.json").read_bytes()
    assert main(["reproduce", "--out", str(out), "--scenario", str(scenario), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "results.json").read_bytes() == before


def test_python_dash_m_entry_point(problems_dir):
    proc = subprocess.run([sys.executable, "-m", "occtoolbox", "--help"], capture_output=True,
                          text=True, check=True)
    assert "solve" in proc.stdout and "reproduce" in proc.stdout


def test_read_toml_sees_shipped_scenario(problems_dir):
    assert read_toml(problems_dir / "five_vehicle_scenario.toml")["switching"]["p"] == 0.05


def test_bad_command_arguments_give_one_line_errors(small_files, capsys, problems_dir, tmp_path,
                                                   monkeypatch):
    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path / "cache"))
    _, scenario = small_files
    with pytest.raises(SystemExit) as stop:
        main(["simulate", str(scenario), "--runs", "0", "--quiet"])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--runs: 0 is outside [1," in err
    assert main(["mintime", str(problems_dir / "double_integrator_2d.toml"), "--state", "x=1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "missing ['v']" in err


@pytest.mark.slow
def test_reproduce_reports_the_ensemble_and_keeps_the_table(tmp_path, monkeypatch):
    """The shipped reproduction: the seed-2017 table is unchanged, and the paper-conditioned
    ensemble of 20 draws is reported next to the paper's ratio. (The table is the one since the
    lookups stopped reading target nodes from outside the box, docs/switching.md: 514.61 and
    718.45; 514.90 and 719.50 after the target-face fix, 525.23 and 732.98 before it.)"""
    from occtoolbox.intercept.reproduce import PAPER_RATIO, reproduce

    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path / "cache"))
    r = reproduce(tmp_path / "out").to_dict()
    assert round(r["switching"]["mean_time"], 2) == 514.61
    assert round(r["no_switching"]["mean_time"], 2) == 718.45
    ens = r["ensemble"]
    assert ens["draws"] == 20 and len(ens["ratios"]) == 20 and ens["uncaptured"] == 0
    assert ens["iqr"][0] <= ens["median_ratio"] <= ens["iqr"][1]
    assert ens["paper_ratio"] == pytest.approx(PAPER_RATIO)


def test_a_discounted_problem_without_a_target_solves_to_v_and_a_policy(tmp_path, capsys):
    """lqr_2d.toml has no target: solve saves V and the policy, with U infinite by definition (no
    Kolmogorov solve), and V agrees with python-control's Riccati solution to first order in h."""
    import numpy as np

    control = pytest.importorskip("control")
    from occtoolbox import SegmentController
    from occtoolbox.problems import path

    out = tmp_path / "lqr.npz"
    assert main(["solve", str(path("lqr_2d.toml")), "--out", str(out), "--quiet", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["usable"] and payload["switch_bound"] is None
    controller = SegmentController.load(out)
    assert np.all(np.isposinf(controller.time_grid))
    data = read_toml(path("lqr_2d.toml"))
    beta, s = data["costs"]["discount"], data["parameters"]["s"]
    A, B = np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]])
    P, _, _ = control.care(A - 0.5 * beta * np.eye(2), B, np.eye(2), np.eye(1))
    probe = np.array(np.meshgrid(np.linspace(-0.5, 0.5, 5), np.linspace(-0.5, 0.5, 5))).reshape(2, -1)
    exact = np.einsum("in,ij,jn->n", probe, P, probe) + s**2 * P[1, 1] / beta
    h = float(controller.grid.steps[0])
    assert np.abs(controller.grid.interpolate(controller.value_grid, probe) - exact).max() <= h
    assert main(["plot", str(out), "--what", "U", "--out", str(tmp_path / "u.png")]) == 2
    assert "no target" in capsys.readouterr().err
    assert main(["check", str(out), "--sample", "2"]) == 2
    assert "no target" in capsys.readouterr().err
