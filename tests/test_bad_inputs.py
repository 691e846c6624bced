"""The bad-input catalogue: every class of careless or hostile input ends in one clear message, never
a traceback, a silently wrong number or a lost file. Classes follow the hardening issue (1-10)."""

from __future__ import annotations

import errno
import io
import json
import math
import os
import threading
import zipfile

import numpy as np
import pytest

from occtoolbox import (
    ArgumentError,
    Axis,
    ControllerFileError,
    DimensionError,
    DynamicsError,
    OcctError,
    OutputExistsError,
    OutputPathError,
    ProblemFileError,
    ResourceError,
    SegmentController,
    SimulationOptions,
    SwitchingSupervisor,
    conservative_switch_bound,
    load_problem,
    solve_segment,
    switch_bound,
)
from occtoolbox.cli import main
from occtoolbox.solving.segment import _digest

BROWNIAN = """
name = "b"
[parameters]
mu = 0.5
sigma = 1.0
[[axis]]
name = "x"
lo = 0.0
hi = 2.0
n = 21
[[control]]
name = "u"
lo = -0.5
hi = 0.5
n = 3
[drift]
x = "mu + u"
[diffusion]
x = "sigma"
[target]
x = [2.0, 2.0]
[costs]
running = 1
penalty = 0
"""


def one_line_error(capsys, argv, code=2) -> str:
    """Run the CLI in-process (an uncaught exception fails the test) and return its one-line error."""
    assert main(argv) == code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err


def strict_loads(text: str):
    """json.loads that refuses NaN and Infinity, as strict JSON readers do."""
    def refuse(name):
        raise AssertionError(f"non-standard JSON constant {name}")
    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def brownian(tmp_path_factory):
    folder = tmp_path_factory.mktemp("brownian")
    problem = folder / "b.toml"
    problem.write_text(BROWNIAN)
    controller, hjb, bk = solve_segment(load_problem(problem))
    assert hjb.success and bk.success
    return problem, controller.save(folder / "b.npz"), controller


@pytest.fixture()
def write(tmp_path):
    def _write(text: str, name: str = "p.toml"):
        f = tmp_path / name
        f.write_text(text)
        return f
    return _write


# ---------------------------------------------------------------- 1. non-finite states
@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "1e400", "NaN"])
@pytest.mark.parametrize("lookup", ["nearest", "linear"])
def test_non_finite_states_are_refused(capsys, brownian, value, lookup):
    _, controller_file, _ = brownian
    err = one_line_error(capsys, ["query", str(controller_file), "--state", f"x={value}",
                                  "--lookup", lookup, "--json"])
    assert "'x'" in err and "finite" in err


def test_json_errors_are_one_json_object_on_stdout(capsys, brownian):
    """With --json a failure prints one JSON object naming the error (no V or U as if computed),
    and the one-line message on stderr."""
    _, controller_file, _ = brownian
    assert main(["query", str(controller_file), "--state", "x=nan", "--json"]) == 2
    captured = capsys.readouterr()
    payload = strict_loads(captured.out)
    assert set(payload) == {"error", "type", "command"}
    assert payload["command"] == "query" and payload["type"] == "ArgumentError"
    assert payload["error"] in captured.err and len(captured.err.strip().splitlines()) == 1


@pytest.mark.parametrize("bad", [[math.nan], [math.inf], [[0.5, math.nan]]])
def test_library_lookups_refuse_non_finite_states(brownian, bad):
    _, _, controller = brownian
    for lookup in ("nearest", "linear"):
        for method in (controller.value, controller.expected_time, controller.control):
            with pytest.raises(ArgumentError, match="'x'"):
                method(bad, lookup=lookup)


def test_wrong_state_shape_is_a_dimension_error(brownian):
    _, _, controller = brownian
    with pytest.raises(DimensionError):
        controller.value([[1.0, 2.0], [3.0, 4.0]])


# ---------------------------------------------------------------- 2. path traversal
@pytest.mark.parametrize("name", ["../../../../somewhere/else/evil", "/tmp/absolute/evil", "..", "",
                                  "a/../../b", "ünïcødé name", "x" * 500])
def test_cache_names_stay_inside_the_cache(tmp_path, monkeypatch, name):
    from occtoolbox.solving.cache import cache_dir, cache_path

    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path / "cache"))
    problem = load_problem(_brownian_file(tmp_path))
    problem = problem.with_(name=name)
    path = cache_path(problem)
    assert path.resolve().parent == cache_dir().resolve()
    assert len(path.name) < 100 and "/" not in path.name and not path.name.startswith(".")


def _brownian_file(tmp_path):
    f = tmp_path / "b.toml"
    f.write_text(BROWNIAN)
    return f


# ---------------------------------------------------------------- 3. controller files
def _members(path) -> dict:
    with np.load(path) as data:
        return {k: data[k].copy() for k in data.files}


def _save_members(path, arrays, compress=True):
    (np.savez_compressed if compress else np.savez)(path, **arrays)


def _with_meta(path, change, redigest=True):
    arrays = _members(path)
    meta = json.loads(arrays["meta"].tobytes())
    change(meta)
    if redigest:
        try:
            meta["digest"] = _digest(meta, arrays)
        except ValueError:  # NaN in the metadata: no canonical JSON, so no digest to forge
            pass
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    _save_members(path, arrays)


CRAFTED_META = {
    "missing description": lambda m: m.pop("description"),
    "description a list": lambda m: m.update(description=[1, 2]),
    "grid not a list": lambda m: m["description"].update(grid="r"),
    "axis with an unknown key": lambda m: m["description"]["grid"][0].update(colour="red"),
    "axis n a string": lambda m: m["description"]["grid"][0].update(n="21"),
    "axis lo NaN": lambda m: m["description"]["grid"][0].update(lo=float("nan")),
    "controls missing": lambda m: m["description"].pop("controls"),
    "control values ragged": lambda m: m["description"]["controls"].update(values=[[1], [1, 2]]),
    "definition a string": lambda m: m.update(definition="x"),
    "stages a list": lambda m: m.update(stages=[]),
    "version 99": lambda m: m.update(version=99),
    "format other": lambda m: m.update(format="pickle"),
    "extra key": lambda m: m.update(extra=1),
    "huge grid": lambda m: m["description"]["grid"][0].update(n=10**12),
    "definition nonsense": lambda m: m.update(definition={"axis": 5}),
}


@pytest.mark.parametrize("case", sorted(CRAFTED_META))
def test_crafted_metadata_is_refused(tmp_path, brownian, case):
    _, controller_file, _ = brownian
    f = tmp_path / "c.npz"
    f.write_bytes(controller_file.read_bytes())
    _with_meta(f, CRAFTED_META[case])
    with pytest.raises(ControllerFileError):
        SegmentController.load(f)


def test_deeply_nested_metadata_is_refused(tmp_path, brownian):
    _, controller_file, _ = brownian
    arrays = _members(controller_file)
    arrays["meta"] = np.frombuffer(("[" * 100_000 + "]" * 100_000).encode(), dtype=np.uint8)
    f = tmp_path / "deep.npz"
    _save_members(f, arrays)
    with pytest.raises(ControllerFileError):
        SegmentController.load(f)


def test_negative_policy_index_is_refused(tmp_path, brownian):
    _, controller_file, _ = brownian
    arrays = _members(controller_file)
    arrays["policy"][3] = -1  # would silently wrap to the last control
    meta = json.loads(arrays["meta"].tobytes())
    meta["digest"] = _digest(meta, arrays)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    f = tmp_path / "neg.npz"
    _save_members(f, arrays)
    with pytest.raises(ControllerFileError, match="policy indices"):
        SegmentController.load(f)


def test_zip_bomb_is_refused_before_inflating(tmp_path, brownian):
    """A small file whose array inflates to 400 MB is refused from the zip directory alone."""
    import tracemalloc

    _, controller_file, _ = brownian
    arrays = _members(controller_file)
    f = tmp_path / "bomb.npz"
    with zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED) as z:
        for name in ("policy", "U", "U_error", "meta"):  # every member of the current format
            buffer = io.BytesIO()
            np.save(buffer, arrays[name])
            z.writestr(f"{name}.npy", buffer.getvalue())
        buffer = io.BytesIO()
        np.save(buffer, np.zeros(50_000_000))
        z.writestr("V.npy", buffer.getvalue())
    assert f.stat().st_size < 1_000_000
    tracemalloc.start()
    with pytest.raises(ControllerFileError, match="more than"):
        SegmentController.load(f)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 50_000_000


@pytest.mark.parametrize("content", [b"", b"random bytes" * 100, b"PK\x03\x04" + b"\x00" * 50])
def test_non_controller_files_get_a_plain_message(tmp_path, capsys, content):
    f = tmp_path / "x.npz"
    f.write_bytes(content)
    err = one_line_error(capsys, ["query", str(f), "--state", "x=0"])
    assert "allow_pickle" not in err and "controller file" in err


def test_extra_member_and_pickled_array_are_refused(tmp_path, brownian):
    _, controller_file, _ = brownian
    arrays = _members(controller_file)
    f = tmp_path / "extra.npz"
    _save_members(f, {**arrays, "payload": np.arange(3)})
    with pytest.raises(ControllerFileError, match="members"):
        SegmentController.load(f)
    g = tmp_path / "pickled.npz"
    _save_members(g, {**arrays, "V": np.array([object()] * arrays["V"].size)})
    with pytest.raises(ControllerFileError):
        SegmentController.load(g)


def test_a_bad_cache_entry_is_solved_again(tmp_path, monkeypatch, capsys):
    from occtoolbox.solving.cache import cache_path, cached_controller

    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path / "cache"))
    problem = load_problem(_brownian_file(tmp_path))
    path = cache_path(problem)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"garbage")
    controller, hit, _ = cached_controller(problem)
    assert not hit and "solving again" in capsys.readouterr().err
    assert SegmentController.load(path, problem=problem).time_grid.max() == controller.time_grid.max()


# ---------------------------------------------------------------- 4. names and units
@pytest.mark.parametrize("edit, key", [
    (lambda t: t.replace('name = "x"', 'name = "pi"').replace('x = "mu + u"', 'pi = "mu + u"')
     .replace('x = "sigma"', 'pi = "sigma"').replace("x = [2.0, 2.0]", "pi = [2.0, 2.0]"),
     "axis[0].name"),
    (lambda t: t.replace("mu = 0.5", "mu = 0.5\npi = 3"), "parameters.pi"),
    (lambda t: t.replace("mu = 0.5", "mu = 0.5\nx = 3"), "axis[0].name"),
    (lambda t: t.replace('name = "u"', 'name = "mu"').replace('"mu + u"', '"mu + mu"'),
     "control[0].name"),
    (lambda t: t.replace('name = "u"', 'name = "sin"'), "control[0].name"),
    (lambda t: t.replace("mu = 0.5", "exp = 0.5"), "parameters.exp"),
    (lambda t: t.replace("n = 21", 'n = 21\nunits = "degree"'), "axis[0].units"),
    (lambda t: t.replace("n = 21", 'n = 21\nunits = "meters"'), "axis[0].units"),
    (lambda t: t.replace("n = 21", "n = 21\nunits = 5"), "axis[0].units"),
])
def test_shadowing_names_and_unknown_units_are_refused(write, capsys, edit, key):
    f = write(edit(BROWNIAN))
    with pytest.raises(ProblemFileError) as info:
        load_problem(f)
    assert info.value.key == key and str(f) in str(info.value)
    err = one_line_error(capsys, ["solve", str(f), "--quiet"])
    assert key in err


def test_unit_near_miss_suggests_the_unit(write):
    f = write(BROWNIAN.replace("n = 21", 'n = 21\nunits = "degrees"'))
    with pytest.raises(ProblemFileError, match="did you mean 'deg'"):
        load_problem(f)


def test_library_problem_refuses_colliding_names(tmp_path):
    problem = load_problem(_brownian_file(tmp_path))
    from occtoolbox import SDE

    sde = SDE(problem.sde.drift, problem.sde.diffusion, {"x": 1.0})
    with pytest.raises(ArgumentError, match="also a"):
        problem.with_(sde=sde)


# ---------------------------------------------------------------- 5. resources
@pytest.mark.parametrize("edit", [
    lambda t: t.replace("n = 21", "n = 8000000000"),
    lambda t: t.replace("n = 3", "n = 100000000"),
])
def test_huge_grids_and_control_sets_are_refused_before_allocation(write, capsys, edit):
    import tracemalloc

    f = write(edit(BROWNIAN))
    tracemalloc.start()
    with pytest.raises(ProblemFileError, match=r"needs about .* available"):
        load_problem(f)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 50_000_000
    assert "use fewer" in one_line_error(capsys, ["solve", str(f), "--quiet"])


def test_memory_limit_is_configurable(write, monkeypatch):
    monkeypatch.setenv("OCCTOOLBOX_MEMORY_LIMIT", "1000")
    with pytest.raises(ProblemFileError, match="OCCTOOLBOX_MEMORY_LIMIT"):
        load_problem(write(BROWNIAN))
    monkeypatch.setenv("OCCTOOLBOX_MEMORY_LIMIT", "lots")
    with pytest.raises(OcctError, match="OCCTOOLBOX_MEMORY_LIMIT must be a number"):
        load_problem(write(BROWNIAN))


def test_simulations_too_long_or_too_large_are_refused(small_files, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path / "cache"))
    with pytest.raises(ResourceError, match="raise dt"):
        SimulationOptions(dt=1e-9)
    _, scenario = small_files
    err = one_line_error(capsys, ["simulate", str(scenario), "--runs", "10000000", "--quiet"])
    assert "vehicle-steps" in err and "fewer runs" in err
    tiny = scenario.read_text().replace("dt = 1.0", "dt = 0.0000001")
    (tmp_path / "tiny.toml").write_text(tiny)
    err = one_line_error(capsys, ["simulate", str(tmp_path / "tiny.toml"), "--quiet"])
    assert "steps" in err


# ---------------------------------------------------------------- 6. one line, not a traceback
@pytest.mark.parametrize("encoding", ["utf-16", "latin-1"])
def test_non_utf8_files(tmp_path, capsys, encoding):
    f = tmp_path / "p.toml"
    f.write_bytes(BROWNIAN.replace('"b"', '"bé"').encode(encoding))
    assert "UTF-8" in one_line_error(capsys, ["solve", str(f), "--quiet"])


@pytest.mark.parametrize("edit, error, key", [
    (lambda t: t.replace("sigma = 1.0", 'sigma = "10**10**10"'), ProblemFileError, "parameters.sigma"),
    (lambda t: t.replace("sigma = 1.0", 'sigma = "1/0"'), ProblemFileError, "parameters.sigma"),
    (lambda t: t.replace("sigma = 1.0", 'sigma = "0/0"'), ProblemFileError, "parameters.sigma"),
    (lambda t: t.replace('x = "mu + u"', 'x = "mu + u + 1/0"'), DynamicsError, None),
    (lambda t: t.replace('x = "mu + u"', 'x = "mu + u*10**10**10"'), DynamicsError, None),
    (lambda t: t.replace('x = "sigma"', 'x = "sigma/(x - x)"'), ProblemFileError, "diffusion.x"),
    (lambda t: t.replace("running = 1", 'running = "1/(x - x)"'), DynamicsError, None),
    (lambda t: t.replace("running = 1", 'running = "log(x - 3)"'), DynamicsError, None),
])
def test_overflow_and_division_by_zero(write, capsys, edit, error, key):
    f = write(edit(BROWNIAN))
    with pytest.raises(error) as info:
        from occtoolbox import build_chain

        build_chain(load_problem(f))
    if key:
        assert info.value.key == key
    else:
        assert "x=" in str(info.value)  # names the state
    one_line_error(capsys, ["solve", str(f), "--quiet"])


def test_long_sums_evaluate(write):
    terms = " + ".join(["0.001"] * 1000)
    problem = load_problem(write(BROWNIAN.replace('x = "mu + u"', f'x = "{terms} + u"')))
    b, _ = problem.sde.evaluate(problem.coordinates, np.array([0.5]))
    np.testing.assert_allclose(b, 1.5)


@pytest.mark.parametrize("argv, fragment", [
    (["simulate", "SCEN", "--seed", "-1"], "--seed"),
    (["simulate", "SCEN", "--runs", "many"], "--runs"),
    (["mintime", "PROB", "--state", "x=nan,v=0"], "finite"),
    (["mintime", "PROB", "--state", "x=1,v=0", "--intervals", "0"], "--intervals"),
])
def test_bad_arguments(small_files, capsys, problems_dir, argv, fragment):
    _, scenario = small_files
    argv = [str(scenario) if a == "SCEN" else
            str(problems_dir / "double_integrator_2d.toml") if a == "PROB" else a for a in argv]
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse's own exit, with our one-line message
        code = stop.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and fragment in err


def test_output_paths_are_checked_before_the_solve(tmp_path, capsys, monkeypatch):
    import occtoolbox.solving.segment

    def no_solve(*args, **kwargs):
        raise AssertionError("the solve ran before the output path was checked")
    monkeypatch.setattr(occtoolbox.solving.segment, "solve_segment", no_solve)
    f = _brownian_file(tmp_path)
    err = one_line_error(capsys, ["solve", str(f), "--out", str(tmp_path / "nodir" / "x.npz")])
    assert "does not exist" in err
    (tmp_path / "adir").mkdir()
    err = one_line_error(capsys, ["solve", str(f), "--out", str(tmp_path / "adir"), "--force"])
    assert "is a folder" in err
    assert list((tmp_path / "adir").iterdir()) == [] and not (tmp_path / "adir.tmp").exists()


def test_reproduce_out_naming_a_file(tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("mine")
    err = one_line_error(capsys, ["reproduce", "--out", str(f)])
    assert "not a folder" in err and f.read_text() == "mine"


def test_reproduce_with_no_captured_run_writes_every_output(small_files, tmp_path, capsys,
                                                             monkeypatch):
    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path / "cache"))
    _, scenario = small_files
    never = tmp_path / "never.toml"
    never.write_text(scenario.read_text().replace("max_time = 5000.0", "max_time = 3.0"))
    out = tmp_path / "out"
    assert main(["reproduce", "--scenario", str(never), "--out", str(out), "--runs", "20", "--json",
                 "--quiet"]) == 0
    payload = strict_loads(capsys.readouterr().out)
    assert payload["switching"]["uncaptured"] == 20 and payload["switching"]["mean_time"] is None
    for name in ("fig3_switch_bound.png", "fig4_trajectories.png", "fig5_expected_times.png",
                 "fig6_switch_histogram.png", "results.json"):
        assert (out / name).stat().st_size > 0
    strict_loads((out / "results.json").read_text())


def test_ctrl_c_exits_130_with_one_line(tmp_path, monkeypatch, capsys):
    import occtoolbox.solving.segment

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(occtoolbox.solving.segment, "solve_segment", interrupted)
    f = _brownian_file(tmp_path)
    assert main(["solve", str(f), "--out", str(tmp_path / "x.npz")]) == 130
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "interrupted" in err
    assert list(tmp_path.iterdir()) == [f]


def test_ctrl_c_in_a_real_process(tmp_path):
    """SIGINT to a running `occtoolbox solve`: exit 130, one line, no traceback, nothing written."""
    import signal
    import subprocess
    import sys
    import time

    f = tmp_path / "p.toml"
    from occtoolbox.problems import path as shipped

    f.write_text(shipped("multi_vehicle_intercept.toml").read_text())
    out = tmp_path / "c.npz"
    proc = subprocess.Popen([sys.executable, "-m", "occtoolbox", "solve", str(f), "--out", str(out)],
                            stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            cwd=tmp_path)  # not the checkout, whose occtoolbox/ lacks solvers/
    first = proc.stderr.readline()  # the first progress line: the solve is under way
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    err = first + err
    if proc.returncode == 0:  # pragma: no cover - finished before the signal on a fast machine
        pytest.skip("the solve finished before the signal")
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].endswith(
        "after the last complete file")
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["p.toml"]


# ---------------------------------------------------------------- 7. writes
def test_a_users_tmp_file_is_never_touched(tmp_path, brownian):
    _, _, controller = brownian
    mine = tmp_path / "c.npz.tmp"
    mine.write_text("my notes")
    controller.save(tmp_path / "c.npz")
    controller.save(tmp_path / "c.npz", overwrite=True)
    assert mine.read_text() == "my notes"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz", "c.npz.tmp"]


@pytest.mark.parametrize("overwrite", [False, True])
def test_concurrent_saves(tmp_path, brownian, overwrite):
    """Eight threads save to one path: with overwrite all succeed and the file is whole; without,
    exactly one wins and every other gets OutputExistsError."""
    _, _, controller = brownian
    target = tmp_path / "race.npz"
    outcomes = []
    barrier = threading.Barrier(8)

    def save():
        barrier.wait()
        try:
            controller.save(target, overwrite=overwrite)
            outcomes.append("ok")
        except OutputExistsError:
            outcomes.append("exists")
    threads = [threading.Thread(target=save) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert outcomes.count("ok") == (8 if overwrite else 1)
    np.testing.assert_array_equal(SegmentController.load(target).time_grid, controller.time_grid)
    assert [p.name for p in tmp_path.iterdir()] == ["race.npz"]


# ---------------------------------------------------------------- 8. strict JSON
def test_json_has_no_nan_or_infinity(small_files, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path / "cache"))
    _, scenario = small_files
    assert main(["simulate", str(scenario), "--runs", "1", "--json", "--quiet"]) == 0
    payload = strict_loads(capsys.readouterr().out)
    assert payload["ci95"] == [None, None] or all(math.isfinite(v) for v in payload["ci95"])


def test_strict_json_helper():
    from occtoolbox.core._io import dumps

    text = dumps({"a": math.nan, "b": [math.inf, -math.inf, 1.5], "c": np.float64("nan"),
                  "d": np.array([1.0, np.nan]), "e": np.int64(3)})
    assert strict_loads(text) == {"a": None, "b": [None, None, 1.5], "c": None, "d": [1.0, None],
                                  "e": 3}


# ---------------------------------------------------------------- 9. messages that say what is wrong
def test_avoid_everything_and_zero_cost_are_refused(write, capsys):
    everything = write(BROWNIAN.replace("penalty = 0", "penalty = 10\n[[avoid]]\nx = [0, 1.95]"))
    with pytest.raises(ProblemFileError, match="covers every grid state"):
        load_problem(everything)
    zero = write(BROWNIAN.replace("running = 1", "running = 0"))
    assert "costs.running" in one_line_error(capsys, ["solve", str(zero), "--quiet"])


def test_unconverged_solves_are_not_saved(write, capsys, tmp_path):
    f = write(BROWNIAN.replace("penalty = 0", 'penalty = 0\n[solver]\nhjb = "mca-vi"\n'
                                              "max_iterations = 1"))
    out = tmp_path / "x.npz"
    err = one_line_error(capsys, ["solve", str(f), "--out", str(out), "--quiet"])
    assert "did not converge" in err and "--allow-unconverged" in err and not out.exists()
    assert main(["solve", str(f), "--out", str(out), "--quiet", "--allow-unconverged",
                 "--json"]) == 1
    assert strict_loads(capsys.readouterr().out)["usable"] is False and out.exists()


# ---------------------------------------------------------------- 10. library values
@pytest.mark.parametrize("call, error", [
    (lambda: conservative_switch_bound(10, 1, 0.05), ArgumentError),
    (lambda: conservative_switch_bound(1, 10, 1.5), ArgumentError),
    (lambda: switch_bound(math.nan, 1, 0.05), ArgumentError),
    (lambda: SwitchingSupervisor(enabled="false"), ArgumentError),
    (lambda: SwitchingSupervisor(p="0.05"), ArgumentError),
    (lambda: SwitchingSupervisor(threshold=-1), ArgumentError),
    (lambda: SimulationOptions(max_time=math.inf), ArgumentError),
    (lambda: SimulationOptions(seed=-1), ArgumentError),
    (lambda: SimulationOptions(runs=2.5), ArgumentError),
    (lambda: SimulationOptions(lookup="cubic"), ArgumentError),
    (lambda: Axis(1, 0, 1, 3), ArgumentError),
    (lambda: Axis("x", "0", 1, 3), ArgumentError),
    (lambda: Axis("x", 0, 1, 2.5), ArgumentError),
])
def test_library_values_are_validated(call, error):
    with pytest.raises(error):
        call()


def test_switch_bound_when_no_switch_is_needed():
    assert switch_bound(10.0, 20.0, 0.05) == 0  # U(0) below the threshold: switching never starts
    assert conservative_switch_bound(1.0, 10.0, 0.05) == 1 + math.ceil(math.log(0.1) / math.log(0.95))


def test_old_names_of_expected_times_still_work_with_a_warning():
    """Expected times are U or times, never u (issue 12); the old keywords and log fields remain for
    one release, with a DeprecationWarning, and give the same results."""
    sup = SwitchingSupervisor(p=0.1)
    with pytest.warns(DeprecationWarning, match="'u0' is now 'times'"):
        sup.start(u0=[[10.0, 20.0], [5.0, 1.0]])
    with pytest.warns(DeprecationWarning, match="'u' is now 'times'"):
        active = sup.update(1.0, u=[[10.0, 8.0], [5.0, 1.0]])
    assert active.tolist() == [1, 1]
    with pytest.warns(DeprecationWarning, match="U_from"):
        assert sup.log.u_from == sup.log.U_from == [10.0]
    with pytest.warns(DeprecationWarning, match="'u_min' is now 'U_min'"):
        assert conservative_switch_bound(u_min=1.0, u_max=10.0, p=0.05) == \
            conservative_switch_bound(1.0, 10.0, 0.05)


def test_supervisor_update_arguments():
    sup = SwitchingSupervisor(p=0.1)
    sup.start([[10.0, 20.0], [5.0, 1.0]])
    with pytest.raises(ArgumentError, match="t must be a number"):
        sup.update(t="x", times=[[10.0, 20.0], [5.0, 1.0]])
    with pytest.raises(DimensionError, match="running"):
        sup.update(1.0, [[10.0, 20.0], [5.0, 1.0]], running=np.ones(3, dtype=bool))
    with pytest.raises(ArgumentError):
        sup.update(1.0, [[math.nan, 20.0], [5.0, 1.0]])


def test_every_constructor_error_is_an_occtoolbox_error():
    from occtoolbox import Box, ControlSet, Costs, Grid, HalfSpace, SolverSettings

    calls = [lambda: Grid(()), lambda: Grid("x"), lambda: Box(5), lambda: HalfSpace("r", "lt", 1),
             lambda: ControlSet("u", [[1.0]]), lambda: ControlSet(("u",), "abc"),
             lambda: Costs(penalty="big"), lambda: SolverSettings(tol="small"),
             lambda: SolverSettings(max_iterations=0)]
    for call in calls:
        with pytest.raises(OcctError):
            call()


def test_output_errors_are_typed(tmp_path, brownian):
    _, _, controller = brownian
    with pytest.raises(OutputPathError):
        controller.save(tmp_path / "missing" / "c.npz")
    with pytest.raises(OutputPathError):
        controller.save(tmp_path)


# ---------------------------------------------------------------- 11. library types
def _line_controller():
    from occtoolbox.definition.problem_file import problem_from_dict
    from occtoolbox.solving.segment import solve_segment

    data = {"axis": [{"name": "x", "lo": 0.0, "hi": 1.0, "n": 11}],
            "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 3}],
            "drift": {"x": "u"}, "diffusion": {"x": "0.1"}, "target": {"x": [0.9, 1.0]},
            "scheme": {"accuracy": "fast"}}
    return solve_segment(problem_from_dict(data))[0]


def test_library_entry_points_refuse_the_wrong_types_with_occtoolbox_errors(tmp_path, problems_dir):
    import dataclasses

    from occtoolbox.errors import ArgumentError
    from occtoolbox.export.formats import export_controller
    from occtoolbox.intercept.study import load_study, run_study
    from occtoolbox.verification.closed_loop import closed_loop

    spec = load_study(problems_dir / "studies" / "p_sweep.toml")
    controller = _line_controller()
    out = tmp_path / "out"
    calls = {
        "closed_loop(None)": (lambda: closed_loop(None, np.zeros(1)), "SegmentController"),
        "load_study(None)": (lambda: load_study(None), "path of a study file"),
        "run_study(str)": (lambda: run_study(str(problems_dir / "studies" / "p_sweep.toml"),
                                             out=out), "StudySpec"),
        "run_study(workers='2')": (lambda: run_study(spec, out=out, workers="2"), "workers"),
        "run_study(workers=-1)": (lambda: run_study(spec, out=out, workers=-1), "workers"),
        "export_controller(str)": (lambda: export_controller(str(tmp_path / "c.npz"),
                                                             tmp_path / "c.nc"), "SegmentController"),
        "V of strings": (lambda: dataclasses.replace(controller, value_grid=np.full(11, "a")),
                         "real numbers"),
    }
    for label, (call, says) in calls.items():
        with pytest.raises(ArgumentError, match=says):
            call()
        assert not out.exists(), label


@pytest.mark.parametrize("fill", [np.nan, -1.0])
def test_to_xarray_refuses_a_u_that_is_not_a_time(fill):
    pytest.importorskip("xarray")
    import dataclasses

    from occtoolbox.errors import ArgumentError

    controller = _line_controller()
    U = controller.time_grid.copy()
    U[3] = fill
    with pytest.raises(ArgumentError, match="solve it again"):
        dataclasses.replace(controller, time_grid=U).to_xarray()


def test_a_leftover_solvers_folder_is_named_not_reported_as_no_solvers(monkeypatch, tmp_path):
    """A site-packages folder left by an uninstalled regular install (numba's caches) imports as an
    empty namespace package and shadows an editable install; the registry says so."""
    import types

    from occtoolbox.errors import SolverNotFoundError
    from occtoolbox.solving import registry

    ghost = types.ModuleType("occtoolbox.solvers")
    ghost.__path__ = [str(tmp_path / "occtoolbox" / "solvers")]
    monkeypatch.setattr(registry.importlib, "import_module", lambda name: ghost)
    with pytest.raises(SolverNotFoundError, match=r"empty folder .*occtoolbox/solvers.*delete"):
        registry.get_solver("mca-pi")


@pytest.mark.parametrize(("argv", "says"), [
    (["solve", "{dir}"], "is a folder, not a TOML file"),
    (["check", "{dir}", "--sample", "2"], "is a folder, not a controller file"),
    (["query", "{dir}", "--state", "x=1"], "is a folder, not a controller file"),
    (["plot", "{npz}", "--out", "{dir}"], "such as {dir}/plot.png"),
    (["check", "{npz}", "--sample", "2", "--plot", "{dir}"], "such as {dir}/plot.png"),
])
def test_a_folder_where_a_file_belongs_is_called_a_folder(tmp_path, capsys, argv, says):
    from occtoolbox.definition.problem_file import problem_from_dict
    from occtoolbox.solving.segment import solve_segment

    folder = tmp_path / "results"
    folder.mkdir()
    data = {"axis": [{"name": "x", "lo": 0.0, "hi": 1.0, "n": 11}],
            "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 3}],
            "drift": {"x": "u"}, "diffusion": {"x": "0.1"}, "target": {"x": [0.9, 1.0]},
            "scheme": {"accuracy": "fast"}}
    npz = tmp_path / "line.npz"
    solve_segment(problem_from_dict(data))[0].save(npz)
    names = {"dir": str(folder), "npz": str(npz)}
    err = one_line_error(capsys, [a.format(**names) for a in argv])
    assert says.format(**names) in err
    assert list(folder.iterdir()) == []


@pytest.mark.parametrize("command", ["solve", "study", "mintime"])
def test_a_symlink_loop_as_a_problem_or_study_file_is_named(tmp_path, capsys, command):
    loop = tmp_path / "loop.toml"
    (tmp_path / "other.toml").symlink_to(loop)
    loop.symlink_to(tmp_path / "other.toml")
    argv = [command, str(loop)] + (["--state", "x=1"] if command == "mintime" else [])
    err = one_line_error(capsys, argv)
    assert "symbolic link that leads to no file" in err and "loop.toml" in err


FORCE_CASES = {
    "solve": ["solve", "{problem}", "--out", "{mine}/data.npz", "--force"],
    "check": ["check", "{controller}", "--sample", "2", "--plot", "{mine}/notes.png", "--force"],
    "plot": ["plot", "{controller}", "--out", "{mine}/notes.png", "--force"],
    "converge": ["converge", "{problem}", "--state", "x=1", "--plot", "{mine}/notes.png", "--force"],
    "mintime": ["mintime", "{problem}", "--state", "x=1", "--plot", "{mine}/notes.png", "--force"],
    "validate": ["validate", "--quick", "--plot", "{mine}/notes.png", "--force"],
    "export": ["export", "{controller}", "--out", "{mine}/table.nc", "--force"],
    "reproduce": ["reproduce", "--out", "{mine}", "--force"],
}


def test_every_command_with_force_is_covered():
    """study has its own test (tests/test_study.py: a folder that is not a study is never cleared)."""
    from occtoolbox.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    forcing = {name for name, command in sub.choices.items()
               if any("--force" in a.option_strings for a in command._actions)}
    assert forcing == {*FORCE_CASES, "study"}


@pytest.mark.parametrize("command", sorted(FORCE_CASES))
def test_force_never_replaces_a_file_occtoolbox_did_not_write(brownian, tmp_path, capsys, command):
    """--force replaces only the toolbox's own files, recognised by their content (the PNG
    Software text, the controller format, the netCDF and JSON occtoolbox_version): a user's PNG,
    npz or HDF5 file of the same name is refused in one line and left as it was."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    problem, controller, _ = brownian
    mine = tmp_path / "mine"
    mine.mkdir()
    fig = plt.figure()
    for name in ("notes.png", "fig3_switch_bound.png"):
        fig.savefig(mine / name)  # matplotlib's own PNG, not occtoolbox's
    plt.close(fig)
    np.savez(mine / "data.npz", x=np.arange(3))
    (mine / "table.nc").write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(100))
    before = {p.name: p.read_bytes() for p in mine.iterdir()}
    argv = [a.format(problem=problem, controller=controller, mine=mine)
            for a in FORCE_CASES[command]]
    err = one_line_error(capsys, argv)
    assert "is not a file occtoolbox wrote" in err and "--force" in err, err
    assert {p.name: p.read_bytes() for p in mine.iterdir()} == before


def test_force_does_replace_the_toolboxs_own_files(brownian, tmp_path, capsys):
    from occtoolbox.core._io import is_own_file

    problem = brownian[0]
    out, picture = tmp_path / "c.npz", tmp_path / "v.png"
    for _ in range(2):  # the second run replaces what the first wrote
        assert main(["solve", str(problem), "--out", str(out), "--force", "--quiet"]) == 0
        assert main(["plot", str(out), "--out", str(picture), "--force"]) == 0
    assert is_own_file(out) and is_own_file(picture)
    capsys.readouterr()


@pytest.mark.parametrize("code", [errno.EROFS, errno.ENOSPC, errno.EACCES])
def test_a_cache_that_cannot_be_written_costs_a_note_not_the_solve(tmp_path, monkeypatch, capsys,
                                                                   code):
    from occtoolbox.solving.cache import cached_controller

    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path / "cache"))

    def refuse(self, path, overwrite=False):
        raise OSError(code, os.strerror(code), str(path))

    monkeypatch.setattr(SegmentController, "save", refuse)
    problem = load_problem(_brownian_file(tmp_path))
    controller, hit, _ = cached_controller(problem)
    err = capsys.readouterr().err
    assert not hit and controller.time_grid.max() > 0
    assert "could not cache" in err and os.strerror(code) in err and "OCCTOOLBOX_CACHE" in err


def test_sizes_beyond_any_float_are_reported_not_overflowed(tmp_path, capsys):
    """converge --coarsest 1e-300 sized a grid past the float range: the memory message raised
    OverflowError (found by the slow fuzz suite); it is one line."""
    from occtoolbox.core.checks import format_bytes, format_count

    err = one_line_error(capsys, ["converge", str(_brownian_file(tmp_path)), "--state", "x=1",
                                  "--levels", "2", "--coarsest", "1e-300"])
    assert "e+301 states" in err and "--coarsest" in err
    assert format_count(10**400) == "more than 1e308" and format_count(12345) == "12,345"
    assert format_bytes(10**400) == "more than 1e308 B" and format_bytes(2048) == "2 KB"


@pytest.mark.parametrize("scheme, key, says", [
    ('courants = [2, 1]', "scheme", "must increase"),
    ('courants = [1, 60]', "scheme", "at most 50"),
    ('courants = []', "scheme.courants", "list of Courant numbers"),
    ('courants = "long"', "scheme.courants", "list of Courant numbers"),
    ('courants = [1, "x"]', "scheme.courants[1]", "finite number"),
    ('name = "upwind"\ncourants = [1, 2]', "scheme", "semi-lagrangian"),
])
def test_bad_step_lengths_are_refused_in_one_line(write, capsys, scheme, key, says):
    """``[scheme] courants`` that is not an increasing list of Courant numbers in (0, 50], or that
    is set on the upwind chain, is refused naming the file and the key, with no traceback."""
    name = "" if "name" in scheme else 'name = "semi-lagrangian"\n'
    f = write(BROWNIAN + f"[scheme]\n{name}{scheme}\n")
    with pytest.raises(ProblemFileError) as info:
        load_problem(f)
    assert info.value.key == key and str(f) in str(info.value) and says in str(info.value)
    err = one_line_error(capsys, ["solve", str(f), "--quiet"])
    assert key in err and says in err
