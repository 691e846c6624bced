"""Exports (xarray, netCDF, zarr), packaging conventions and readable reprs (issue 12)."""

from __future__ import annotations

import importlib.metadata
import json
from pathlib import Path

import numpy as np
import pytest

from occtoolbox import (
    MissingDependencyError,
    OutputExistsError,
    SimulationOptions,
    SolveOptions,
    SwitchingSupervisor,
    __version__,
    get_solver,
    load_problem,
    load_scenario,
    simulate,
    solve_segment,
)
from occtoolbox.cli import main
from occtoolbox.problems import path as shipped

ROOT = Path(__file__).resolve().parents[1]
xr = pytest.importorskip("xarray", reason="the export extra is not installed")


@pytest.fixture(scope="module")
def controller():
    return solve_segment(load_problem(shipped("brownian_exit_1d.toml")))[0]


def test_to_xarray_holds_the_controller_in_display_units(small_intercept_controller):
    c = small_intercept_controller
    ds = c.to_xarray()
    assert ds["U"].dims == c.grid.names and ds["U"].shape == c.grid.shape
    np.testing.assert_array_equal(ds["U"].values.ravel(), c.time_grid)
    np.testing.assert_array_equal(ds["V"].values.ravel(), c.value_grid)
    np.testing.assert_array_equal(ds["policy"].values.ravel(), c.policy_grid)
    np.testing.assert_array_equal(ds["control_u"].values.ravel(), c.u_values)
    phi = c.grid.axes[c.grid.index("phi")]
    assert ds["phi"].attrs["units"] == "deg" and ds["phi"].attrs["periodic"] == 1
    np.testing.assert_allclose(ds["phi"].values, np.degrees(phi.points))
    # a lookup through the dataset's coordinates gives the controller's own value
    x = c.parse_state("r=101,phi=30,alpha=90")  # away from the periodic seam, which sel() ignores
    got = float(ds["U"].sel(r=101, phi=30, alpha=90, method="nearest"))
    assert got == pytest.approx(float(c.expected_time(x)[0]))
    assert ds.attrs["problem_hash"] == c.problem_hash
    assert json.loads(ds.attrs["description"])["name"] == c.description["name"]


@pytest.mark.parametrize("fmt", ["netcdf", "zarr"])
def test_cli_export_round_trips(controller, tmp_path, fmt, capsys):
    pytest.importorskip("h5netcdf" if fmt == "netcdf" else "zarr")
    src = tmp_path / "b.npz"
    controller.save(src)
    out = tmp_path / ("b.nc" if fmt == "netcdf" else "b.zarr")
    assert main(["export", str(src), "--format", fmt, "--out", str(out), "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["file"] == str(out) and set(payload["variables"]) == {"U", "V", "policy",
                                                                          "control_u"}
    ds = xr.open_dataset(out) if fmt == "netcdf" else xr.open_zarr(out)
    np.testing.assert_array_equal(ds["U"].values, controller.time_grid)
    assert ds.attrs["problem_hash"] == controller.problem_hash
    ds.close()
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(["export", str(src), "--format", fmt, "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing left behind
    assert main(["export", str(src), "--format", fmt, "--out", str(out), "--force"]) == 0


def test_zarr_force_never_deletes_a_users_folder(controller, tmp_path, capsys):
    """``export --format zarr --force`` onto a folder of the user's files (not a store occtoolbox
    wrote, even one with a ``.zattrs`` of its own) is refused in one line, and every file stays."""
    pytest.importorskip("zarr")
    src = tmp_path / "b.npz"
    controller.save(src)
    for name, files in (("notes", {"a.txt": "my notes", "sub/b.csv": "1,2"}),
                        ("other.zarr", {".zattrs": '{"title": "someone else\'s store"}',
                                        ".zgroup": '{"zarr_format": 2}'})):
        folder = tmp_path / name
        for rel, text in files.items():
            (folder / rel).parent.mkdir(parents=True, exist_ok=True)
            (folder / rel).write_text(text)
        assert main(["export", str(src), "--format", "zarr", "--out", str(folder), "--force"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "did not export" in err[0] and str(folder) in err[0]
        for rel, text in files.items():
            assert (folder / rel).read_text() == text
        assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_export_without_xarray_says_which_extra(controller, monkeypatch, tmp_path):
    import builtins

    real_import = builtins.__import__

    def no_xarray(name, *args, **kwargs):
        if name == "xarray":
            raise ImportError("no xarray")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_xarray)
    with pytest.raises(MissingDependencyError, match=r"occtoolbox\[export\]"):
        controller.to_xarray()


def test_export_refuses_an_existing_file(controller, tmp_path):
    from occtoolbox.export.formats import export_controller

    target = tmp_path / "mine.nc"
    target.write_text("a user's file")
    with pytest.raises(OutputExistsError):
        export_controller(controller, target)
    assert target.read_text() == "a user's file"


@pytest.mark.parametrize("fmt", ["netcdf", "zarr", "c"])
def test_an_empty_output_path_is_refused_not_read_as_the_working_folder(controller, tmp_path,
                                                                          monkeypatch, capsys, fmt):
    """Path("") is ".": an empty --out wrote the C files into the working folder."""
    from occtoolbox.cli import main
    from occtoolbox.errors import ArgumentError
    from occtoolbox.export.formats import export_controller

    monkeypatch.chdir(tmp_path)
    controller.save(tmp_path / "c.npz")
    assert main(["export", "c.npz", "--format", fmt, "--out", ""]) == 2
    assert "output path is empty" in capsys.readouterr().err
    with pytest.raises(ArgumentError, match="--out"):
        export_controller(controller, " ", fmt)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz"]


# ----------------------------------------------------------------------------- packaging
def test_version_is_single_sourced():
    assert importlib.metadata.version("occtoolbox") == __version__
    text = (ROOT / "pyproject.toml").read_text()
    assert 'dynamic = ["version"]' in text and __version__ not in text


def test_citation_file_cites_toolbox_and_paper():
    yaml = pytest.importorskip("yaml")
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software" and cff["authors"]
    titles = [r["title"] for r in cff["references"]]
    assert any(t.startswith("Markov inequality rule for switching") for t in titles)
    assert "version" not in cff  # the version lives in occtoolbox/_version.py only


def test_packaging_files_are_shipped():
    import occtoolbox

    assert (Path(occtoolbox.__file__).parent / "py.typed").is_file()
    for name in ("LICENSE", "CHANGELOG.md", "CITATION.cff", "mkdocs.yml"):
        assert (ROOT / name).is_file(), name
    assert "MIT" in (ROOT / "LICENSE").read_text()


def test_cache_folder_comes_from_platformdirs(monkeypatch, tmp_path):
    import platformdirs

    from occtoolbox.solving.cache import cache_dir

    monkeypatch.delenv("OCCTOOLBOX_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == Path(platformdirs.user_cache_dir("occtoolbox", appauthor=False))
    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path / "mine"))
    assert cache_dir() == tmp_path / "mine" / "occtoolbox"


# ----------------------------------------------------------------------------- reprs
def test_reprs_are_short_and_say_what_matters(small_intercept_controller):
    problem = load_problem(shipped("multi_vehicle_intercept.toml"))
    scenario = load_scenario(shipped("five_vehicle_scenario.toml"))
    c = small_intercept_controller
    result = simulate(c, scenario, SimulationOptions(runs=20, seed=1))
    supervisor = SwitchingSupervisor(0.05)
    supervisor.start([[3.0, 2.0]])
    solved = get_solver("mca-vi").solve(c.problem, options=SolveOptions(tol=1e-3))
    objects = {
        "problem": (problem, "100x72x72"), "grid": (problem.grid, "518,400 states"),
        "controller": (c, "U in"), "sde": (problem.sde, "v_A=1"),
        "controls": (problem.controls, "3 values"), "scenario": (scenario, "5 vehicles"),
        "simulation": (result, "20 runs"), "log": (result.log, "switches"),
        "supervisor": (supervisor, "p=0.05"), "solver": (get_solver("mca-pi"), "mca-pi"),
        "result": (solved, "mca-vi"),
    }
    for name, (obj, expected) in objects.items():
        text = repr(obj)
        assert len(text) <= 300, (name, len(text), text)
        assert expected in text, (name, text)
