"""export --format c (issue 24, item 3): the generated C99, compiled with the system compiler (or
ziglang's) and called through ctypes, looks up the same controls as SegmentController.control at
10,000 seeded states (edges, half-cell ties and the periodic seam included), and a closed loop
flown with it captures at the same times as one flown with Python's lookup."""

from __future__ import annotations

import ctypes
import importlib.util
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from occtoolbox.cli import main
from occtoolbox.definition.problem_file import problem_from_dict
from occtoolbox.errors import ArgumentError, OutputExistsError
from occtoolbox.export.c import HEADER, SOURCE
from occtoolbox.export.formats import export_controller
from occtoolbox.solving.segment import solve_segment

#: Strict ISO C99, every warning an error, and no contraction into fused multiply-adds, so that
#: linear lookups round as Python's do.
FLAGS = ["-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-Werror", "-ffp-contract=off",
         "-fPIC", "-shared"]


def _compiler() -> list[str] | None:
    for name in ("cc", "gcc", "clang"):
        if shutil.which(name):
            return [name]
    if importlib.util.find_spec("ziglang") is not None:
        return [sys.executable, "-m", "ziglang", "cc"]
    return None


COMPILER = _compiler()
pytestmark = pytest.mark.skipif(COMPILER is None, reason="no C compiler (cc, gcc, clang) and no "
                                "ziglang (pip install ziglang)")

LINE = {"axis": [{"name": "x", "lo": 0.0, "hi": 1.0, "n": 11}],
        "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 3}],
        "drift": {"x": "u"}, "diffusion": {"x": "0.1"}, "target": {"x": [0.9, 1.0]},
        "scheme": {"accuracy": "fast"}}
#: Two control components and a periodic axis: a unicycle's heading and forward position.
HEADING = {"axis": [{"name": "s", "lo": -2.0, "hi": 2.0, "n": 17},
                    {"name": "theta", "lo": -180, "hi": 180, "step": 30, "periodic": True,
                     "units": "deg"}],
           "control": [{"name": "v", "lo": 0.5, "hi": 1.0, "n": 2},
                       {"name": "w", "lo": -1.0, "hi": 1.0, "n": 3}],
           "drift": {"s": "v*cos(theta)", "theta": "w"}, "diffusion": {"theta": "0.2"},
           "target": {"s": [1.5, 2.0]}, "scheme": {"accuracy": "fast"}}
#: A boat whose control is a heading (an angle, interpolated along the shorter arc).
BOAT = {"axis": [{"name": "x", "lo": -2.0, "hi": 2.0, "n": 21},
                 {"name": "y", "lo": -2.0, "hi": 2.0, "n": 21}],
        "control": [{"name": "h", "lo": -np.pi, "hi": np.pi * 7 / 8, "n": 16, "periodic": True}],
        "drift": {"x": "0.5 + cos(h)", "y": "sin(h)"}, "diffusion": {"x": "0.1", "y": "0.1"},
        "target": {"x": [-0.3, 0.3], "y": [-0.3, 0.3]}, "scheme": {"accuracy": "fast"}}
#: A Dubins car to a box, 3-D, with noise on the heading.
DUBINS = {"parameters": {"v": 1.0},
          "axis": [{"name": "x", "lo": -6.0, "hi": 6.0, "n": 25},
                   {"name": "y", "lo": -6.0, "hi": 6.0, "n": 25},
                   {"name": "theta", "lo": -180, "hi": 180, "step": 20, "periodic": True,
                    "units": "deg"}],
          "control": [{"name": "w", "lo": -1.0, "hi": 1.0, "n": 3}],
          "drift": {"x": "v*cos(theta)", "y": "v*sin(theta)", "theta": "w"},
          "diffusion": {"theta": "0.3"},
          "target": {"x": [2.0, 3.0], "y": [-1.0, 1.0]}, "scheme": {"accuracy": "fast"}}


@pytest.fixture(scope="module", params=["line", "heading", "boat", "dubins"])
def compiled(request, tmp_path_factory):
    """A solved controller, its generated C folder, and the shared library built from it."""
    data = {"line": LINE, "heading": HEADING, "boat": BOAT, "dubins": DUBINS}[request.param]
    controller = solve_segment(problem_from_dict(data))[0]
    folder = tmp_path_factory.mktemp(f"c-{request.param}")
    written = export_controller(controller, folder / "src", "c")
    library = folder / "libocc.so"
    subprocess.run([*COMPILER, *FLAGS, "-o", str(library), str(folder / "src" / SOURCE), "-lm"],
                   check=True, capture_output=True)
    lib = ctypes.CDLL(str(library))
    for name in ("occ_control_nearest", "occ_control_linear", "occ_control"):
        getattr(lib, name).argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        getattr(lib, name).restype = ctypes.c_int
    return controller, written, lib


def _call(function, x: np.ndarray, components: int) -> tuple[np.ndarray, np.ndarray]:
    """The C lookup at each column of ``x``: controls ``(n, components)`` and return codes."""
    rows = np.ascontiguousarray(x.T, dtype=np.float64)
    u = np.zeros((rows.shape[0], components))
    codes = np.array([function(rows.ctypes.data + rows.strides[0] * i,
                               u.ctypes.data + u.strides[0] * i) for i in range(rows.shape[0])])
    return u, codes


def _states(grid, count: int, seed: int) -> np.ndarray:
    """Seeded states: uniform over each axis and two cells beyond a bounded one (beyond a whole
    turn either side of a periodic one), then the edges, half-cell ties and the periodic seam."""
    rng = np.random.default_rng(seed)
    columns = []
    for axis in grid.axes:
        span = axis.hi - axis.lo
        reach = span if axis.periodic else 2 * axis.step
        column = rng.uniform(axis.lo - reach, axis.hi + reach, count)
        special = np.concatenate([
            [axis.lo, axis.hi, np.nextafter(axis.hi, -np.inf), np.nextafter(axis.lo, np.inf)],
            axis.lo + (np.arange(axis.n) + 0.5) * axis.step,  # ties: round half to even
            axis.lo + span * np.array([-2.0, -1.0, 1.0, 2.0]),  # the seam, turns away
        ])
        column[rng.choice(count, special.size, replace=False)] = special
        columns.append(column)
    return np.array(columns)


def _assert_c_equals_python(controller, lib, x: np.ndarray) -> None:
    """Both C lookups at the columns of ``x`` against ``SegmentController.control``: nearest bit
    for bit, linear to 1e-12."""
    components = controller.controls.values.shape[1]
    for lookup, function in (("nearest", lib.occ_control_nearest),
                             ("linear", lib.occ_control_linear)):
        python = controller.control(x, lookup).reshape(x.shape[1], components)
        c, codes = _call(function, x, components)
        assert not codes.any()
        if lookup == "nearest":
            assert np.array_equal(c, python)
        else:
            assert np.abs(c - python).max() <= 1e-12


def test_nearest_equals_python_bit_for_bit_and_linear_to_1e_12(compiled):
    controller, _, lib = compiled
    x = _states(controller.grid, 10_000, seed=7)
    _assert_c_equals_python(controller, lib, x)
    components = controller.controls.values.shape[1]
    default, _ = _call(lib.occ_control, x[:, :100], components)
    assert np.array_equal(default, controller.control(x[:, :100]).reshape(100, components))


def test_non_finite_states_are_refused_and_u_left_as_it_was(compiled):
    controller, _, lib = compiled
    for bad in (np.nan, np.inf, -np.inf):
        x = np.array([[axis.lo for axis in controller.grid.axes]]).T
        x[-1, 0] = bad
        for function in (lib.occ_control_nearest, lib.occ_control_linear):
            u, codes = _call(function, x, controller.controls.values.shape[1])
            assert codes[0] == 1 and np.all(u == 0.0)


def test_the_size_report_counts_the_tables(compiled):
    controller, written, _ = compiled
    size = written["bytes"]
    values = controller.controls.values.size
    assert size["index"] == controller.grid.size  # fewer than 256 controls: one byte a state
    assert size["values"] == 8 * values and size["total_float32"] == size["index"] + 4 * values
    source = (written["file"] + "/" + SOURCE)
    text = open(source).read()
    assert "malloc" not in text and "#include <math.h>" in text
    code = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    called = set(re.findall(r"(?<![\w.])([a-z_]\w*)\s*\(", code))
    ours = {name for name in called if name.startswith("occ_")}
    assert called - ours - {"if", "for", "sizeof"} <= {"floor", "fmod", "cos", "sin", "hypot", "atan2"}, (
        called - ours)


def _fly(controller, control, seed: int, paths: int = 40, dt: float = 0.02, steps: int = 3000):
    """Euler-Maruyama paths of the controller's SDE from seeded free states, each step's control
    from ``control(X)``; the step at which each path first lies in the target (-1: never)."""
    problem = controller.problem
    grid = problem.grid
    rng = np.random.default_rng(seed)
    free = np.flatnonzero(~problem.target_mask)
    X = problem.coordinates[:, rng.choice(free, paths)].copy()
    X += rng.uniform(-0.5, 0.5, X.shape) * grid.steps[:, None]
    captured = np.full(paths, -1)
    values = controller.controls.values
    for step in range(steps):
        active = np.flatnonzero(captured < 0)
        if active.size == 0:
            break
        inside = problem.target.contains(grid, X[:, active])
        captured[active[inside]] = step
        active = active[~inside]
        u = control(X[:, active])
        noise = rng.standard_normal((grid.ndim, paths))[:, : active.size]
        for k in range(values.shape[0]):  # the SDE at each control in use
            chosen = np.flatnonzero(np.all(u == values[k], axis=1))
            if chosen.size:
                b, s = problem.sde.evaluate(X[:, active[chosen]], values[k])
                X[:, active[chosen]] += b * dt + s * np.sqrt(dt) * noise[:, chosen]
        X = np.array([axis.wrap(row) for axis, row in zip(grid.axes, X, strict=True)])
    return captured


def test_a_closed_loop_flown_in_c_captures_when_pythons_does(compiled):
    controller, _, lib = compiled
    components = controller.controls.values.shape[1]
    python = _fly(controller, lambda X: controller.control(X).reshape(X.shape[1], components), 3)
    in_c = _fly(controller, lambda X: _call(lib.occ_control_nearest, X, components)[0], 3)
    assert (python >= 0).mean() >= 0.9  # the loop does capture: the comparison is not vacuous
    assert np.array_equal(python, in_c)


def test_the_cli_writes_both_files_and_force_replaces_only_its_own(compiled, tmp_path, capsys):
    import json

    controller, _, _ = compiled
    saved = controller.save(tmp_path / "c.npz")
    out = tmp_path / "c-src"
    argv = ["export", str(saved), "--format", "c", "--lookup", "linear", "--out", str(out), "--json"]
    assert main(argv) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["lookup"] == "linear"
    assert sorted(p.name for p in out.iterdir()) == sorted([HEADER, SOURCE])
    assert "return occ_control_linear(x, u);" in (out / SOURCE).read_text()
    assert main(argv) == 2 and "--force" in capsys.readouterr().err
    assert main([*argv, "--force"]) == 0
    capsys.readouterr()
    (out / HEADER).write_text("/* my own header */\n")
    assert main([*argv, "--force"]) == 2
    assert "is not a file occtoolbox wrote" in capsys.readouterr().err
    assert (out / HEADER).read_text() == "/* my own header */\n"
    with pytest.raises(ArgumentError, match="format 'c' only"):
        export_controller(controller, tmp_path / "x.nc", "netcdf", lookup="linear")
    with pytest.raises(OutputExistsError):
        export_controller(controller, out, "c")


def test_lookups_beside_the_target_equal_pythons(compiled):
    """Within 1.5 cells outside the target box, where both lookups read the table off its faces
    (``occ_read_state``), C equals Python: nearest bit for bit, linear to 1e-12."""
    controller, _, lib = compiled
    problem, grid = controller.problem, controller.grid
    rng = np.random.default_rng(3)
    bounds = {name: (lo, hi) for name, lo, hi in problem.target.bounds}
    x = np.array([rng.uniform(bounds[a.name][0] - 1.5 * a.step, bounds[a.name][1] + 1.5 * a.step,
                              20_000) if a.name in bounds else rng.uniform(a.lo, a.hi, 20_000)
                  for a in grid.axes])
    x = x[:, ~problem.target.contains(grid, x)][:, :5000]
    assert np.any(problem.policy_read_states(x, "linear") != x)  # the rule is exercised
    _assert_c_equals_python(controller, lib, x)
