"""Pictures of a controller (occtoolbox.plots.slices, ``occtoolbox plot``): the PNG shows the data's range on
the slice, with the colour map's ends where the data's extremes are, and a path that starts at the
state it was given."""

from __future__ import annotations

import io
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.image
import matplotlib.pyplot as plt
import numpy as np
import pytest

from occtoolbox.cli import main
from occtoolbox.definition.problem_file import problem_from_dict
from occtoolbox.errors import ArgumentError
from occtoolbox.plots.slices import WHAT, slice_data
from occtoolbox.solving.segment import SegmentController, solve_segment
from occtoolbox.verification.closed_loop import closed_loop_paths

DPI = 100


def _boat(noise: float = 0.2) -> dict:
    """A boat at unit speed with 8 headings, in a current, to a box; a third axis (a parameter of
    nothing, the 'wind') makes the grid 3-D, so that a slice is needed."""
    return {"name": "boat3", "parameters": {"c": 0.5, "s": noise},
            "axis": [{"name": "x", "lo": -2.0, "hi": 2.0, "n": 21},
                     {"name": "y", "lo": -2.0, "hi": 2.0, "n": 21},
                     {"name": "w", "lo": 0.0, "hi": 1.0, "n": 3}],
            "control": [{"name": "h", "lo": -180, "hi": 135, "n": 8}],
            "drift": {"x": "cos(h*pi/180) + c*w", "y": "sin(h*pi/180)", "w": "0"},
            "diffusion": {"x": "s", "y": "s"},
            "target": {"x": [-0.3, 0.3], "y": [-0.3, 0.3]},
            "avoid": [{"x": [1.0, 1.4], "y": [-1.0, 1.0]}],
            "costs": {"running": 1, "penalty": 50},
            "scheme": {"accuracy": "fast"}, "solver": {"bk": "kolmogorov-richardson"}}


@pytest.fixture(scope="module")
def boat(tmp_path_factory):
    controller, _, _ = solve_segment(problem_from_dict(_boat()))
    path = tmp_path_factory.mktemp("plot") / "boat.npz"
    controller.save(path)
    return controller, path


def _image(figure) -> np.ndarray:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=DPI)
    buffer.seek(0)
    return matplotlib.image.imread(buffer)[..., :3]


def _inside_axes(figure, image: np.ndarray) -> np.ndarray:
    """The pixels of the picture's own axes (not the colour bar)."""
    figure.canvas.draw()
    box = figure.axes[0].get_window_extent()
    scale = DPI / figure.dpi
    height = image.shape[0]
    x0, x1 = int(box.x0 * scale) + 2, int(box.x1 * scale) - 2
    y0, y1 = height - int(box.y1 * scale) + 2, height - int(box.y0 * scale) - 2
    return image[y0:y1, x0:x1]


def _has_colour(pixels: np.ndarray, colour) -> bool:
    return bool((np.abs(pixels - np.asarray(colour)[:3]).max(axis=-1) < 0.02).any())


@pytest.mark.parametrize("what", ["U", "V", "error", "policy"])
def test_the_picture_spans_the_slice_and_nothing_else(boat, what):
    controller, _ = boat
    figure = controller.plot(what, {"w": 0.5})
    data, free, at, _ = slice_data(controller, what, {"w": 0.5})
    assert at == {"w": 0.5} and free == [0, 1] and data.shape == (21, 21)
    mesh = figure.axes[0].collections[0]
    assert mesh.get_clim() == (pytest.approx(np.nanmin(data)), pytest.approx(np.nanmax(data)))
    np.testing.assert_array_equal(np.asarray(mesh.get_array()).reshape(21, 21), data.T)
    # the PNG: the colour map's two ends both appear inside the axes, where the data's extremes are
    pixels = _inside_axes(figure, _image(figure))
    cmap = plt.get_cmap(WHAT[what])
    assert _has_colour(pixels, cmap(0.0)) and _has_colour(pixels, cmap(1.0))
    plt.close(figure)


def test_a_slice_elsewhere_shows_other_data(boat):
    controller, _ = boat
    low, *_ = slice_data(controller, "U", {"w": 0.0})
    high, *_ = slice_data(controller, "U", {"w": 1.0})
    assert not np.allclose(low, high)  # the current grows with w


def test_paths_start_at_the_state(boat):
    controller, _ = boat
    state = controller.parse_state("x=-1.5,y=1.2,w=0.5")
    paths = closed_loop_paths(controller, state, 5, seed_=4)
    assert paths.shape[:2] == (5, 3)
    np.testing.assert_array_equal(paths[:, :, 0], np.repeat(state.reshape(1, 3), 5, axis=0))
    # every path ends in the target box (the boat reaches it from there)
    assert (np.abs(paths[:, :2, -1]) <= 0.3 + 0.2).all()
    figure = controller.plot("U", {"w": 0.5}, paths=paths)
    ax = figure.axes[0]
    start = next(line for line in ax.lines if line.get_label() == "start")
    assert tuple(start.get_xydata()[0]) == (pytest.approx(-1.5), pytest.approx(1.2))
    # in the PNG, the start is drawn black at that point
    image = _image(figure)
    x, y = ax.transData.transform((-1.5, 1.2)) * DPI / figure.dpi
    row, col = image.shape[0] - int(round(y)), int(round(x))
    assert image[row - 1:row + 2, col - 1:col + 2].max() < 0.2
    plt.close(figure)


def test_cli_writes_the_png_and_reports_it(boat, tmp_path, capsys):
    _, path = boat
    out = tmp_path / "u.png"
    code = main(["plot", str(path), "--what", "U", "--slice", "w=0.5", "--paths", "3", "--state",
                 "x=-1.5,y=1.2,w=0.5", "--out", str(out), "--json", "--quiet"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0 and report["paths"] == 3 and report["slice"] == {"w": 0.5}
    controller = SegmentController.load(path)
    data, *_ = slice_data(controller, "U", {"w": 0.5})
    assert report["range"] == [pytest.approx(data.min()), pytest.approx(data.max())]
    assert matplotlib.image.imread(out).shape[0] > 200
    # an existing picture is kept unless --force
    assert main(["plot", str(path), "--slice", "w=0.5", "--out", str(out), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err


@pytest.mark.parametrize(("args", "says"), [
    (["--what", "U"], "--slice"),                              # 3-D grid, nothing sliced
    (["--slice", "w=0.5", "--slice", "x=0"], "free axes"),     # too many slices
    (["--slice", "w=7"], "slice w=7"),                         # outside the grid
    (["--slice", "q=1"], "no axis named 'q'"),
    (["--slice", "w"], "NAME=VALUE"),
    (["--slice", "w=0.5", "--paths", "3"], "--state"),
    (["--slice", "w=0.5", "--control", "h"], "what = 'policy'"),
])
def test_bad_plot_arguments_name_what_to_fix(boat, tmp_path, capsys, args, says):
    _, path = boat
    out = tmp_path / "bad.png"
    assert main(["plot", str(path), *args, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and len(err.splitlines()) == 1 and not out.exists()


def test_error_needs_an_estimate(tmp_path):
    data = _boat()
    data["solver"] = {}
    controller, _, _ = solve_segment(problem_from_dict(data))
    with pytest.raises(ArgumentError, match="kolmogorov-richardson"):
        controller.plot("error", {"w": 0.5})


def test_a_1d_controller_is_a_curve():
    data = {"axis": [{"name": "x", "lo": 0.0, "hi": 1.0, "n": 21}],
            "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 3}],
            "drift": {"x": "u"}, "diffusion": {"x": "0.1"}, "target": {"x": [0.9, 1.0]},
            "scheme": {"accuracy": "fast"}}
    controller, _, _ = solve_segment(problem_from_dict(data))
    figure = controller.plot("U")
    line = figure.axes[0].lines[0]
    np.testing.assert_array_equal(line.get_ydata(), controller.time_grid)
    plt.close(figure)


def test_result_files_get_the_mode_of_any_new_file(tmp_path):
    """Written atomically through a private temporary file, a result must still end up with the
    mode any new file gets (0666 less the umask), not mkstemp's 0600."""
    import os

    from occtoolbox.core._io import write_atomic

    mask = os.umask(0)
    os.umask(mask)
    plain = tmp_path / "plain.bin"
    plain.write_bytes(b"x")
    path = write_atomic(tmp_path / "a.bin", b"x")
    assert (path.stat().st_mode & 0o777) == (plain.stat().st_mode & 0o777) == 0o666 & ~mask


def test_notebook_reprs_are_small_escaped_tables(boat):
    """SegmentProblem, SegmentController, SolveResult and ClosedLoopResult show one small table in a
    notebook, and a name with markup in it is shown, not run."""
    from occtoolbox.verification.closed_loop import closed_loop

    data = _boat()
    data["name"] = "<b>boat</b>"
    problem = problem_from_dict(data)
    controller, hjb, _ = solve_segment(problem)
    check = closed_loop(controller, controller.parse_state("x=-1.5,y=1.2,w=0.5"), runs=50, seed_=1)
    for obj, says in ((problem, "21x21x3 = 1,323 states"), (controller, "U outside the target"),
                      (hjb, hjb.status), (check, "within max(2%, CI95)")):
        text = obj._repr_html_()
        assert text.startswith("<table>") and text.endswith("</table>") and text.count("<table") == 1
        assert says in text, (type(obj).__name__, text)
        assert "<b>boat</b>" not in text
    assert "&lt;b&gt;boat&lt;/b&gt;" in problem._repr_html_()


def test_bad_library_plot_arguments_raise_occtoolbox_errors(boat):
    from occtoolbox.verification.closed_loop import closed_loop

    controller, _ = boat
    state = controller.parse_state("x=-1.5,y=1.2,w=0.5")
    for call, says in (
            (lambda: controller.plot("value", {"w": 0.5}), "what must be one of"),
            (lambda: controller.plot("policy", {"w": 0.5}, control="v"), "control 'v'"),
            (lambda: controller.plot("U", {"w": "high"}), "expected a number"),
            (lambda: controller.plot("U", {"w": 0.5}, paths=np.zeros((2, 2, 5))), "paths must have"),
            (lambda: closed_loop_paths(controller, state, 0), "paths"),
            (lambda: closed_loop_paths(controller, np.zeros((3, 2)), 2), "one state"),
            (lambda: closed_loop(controller, state, runs=10, record=11), "record")):
        with pytest.raises(ArgumentError, match=says):
            call()
